"""Replay a recording into Rerun: `irmpc replay FILE.mcap [--rrd OUT.rrd | --spawn | --connect URL]`.

What it shows, on the `sim_time` timeline (seconds of simulation time; the only timeline: no log time):

- `/world/robot/...`: the robot the recording is of (`replay_robot`: `--robot`, else the one the
  recorder named in the file's metadata, else the Panda), posed from the recorded states: the base
  (world -> the URDF's root link) in `/world/robot/base_tf`, each of its arm joints in
  `/world/robot/joints/<joint>` (Rerun's named-frame transforms, from its kinematic URDF: the Panda's
  sim/robot/panda_scout.urdf, another robot's as its robot file composes it, mount and held joints
  included); its geometry static, in each link's frame, under `/world/robot/<URDF robot name>`: the
  Panda's real meshes (one Asset3D per link, services/display_robot, built by `make meshes`) and the
  URDF's shapes for the Scout base; another robot's the meshes its own URDF names
  (services/display_robot/robot_meshes.py); shapes throughout when the meshes are not built (said once);
- `/world/base/position` and the whole base path `/world/base/path`, and `/world/base/follow`, the
  near-transparent box around the robot that the camera tracks; the MPC plans `/world/mpc/plan`
  and their IRM references `/world/mpc/reference`;
- the EE: `/world/ee/actual` (and path), `/world/ee/reference`, the horizons `/world/ee/horizon`;
- the IRM map as a heat map on the ground, `/world/irm/map`; obstacles, `/world/obstacles`;
- the EE reference `/world/ee/reference` (points) and `/world/ee/reference_path` (a line), bright green;
- time series: `/metrics/ee_error_um` (µm, as in the tables), `/metrics/manipulability`,
  `/metrics/solve_ms/{mpc,irm}` (two distinct colours), and every RunMetrics value under
  `/metrics/run/<name>`; the run's figures (`metrics.json` beside the recording, as `irmpc run` writes it)
  as a table, `/metrics/run/figures`.

A blueprint lays them out: the 3-D scene (two thirds of the width, the camera following the robot's base,
the collision geometry hidden) beside the time series, the time panel on sim time.
"""

from __future__ import annotations

import json
import logging
import tempfile
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from google.protobuf.message import Message
from mcap.exceptions import McapError
from mcap.reader import make_reader

from schemas import codec
from schemas import foxglove as fg
from schemas.errors import SchemaError
from schemas.registry import parse_key
from services.errors import ServicesError
from services.sim.core import true_base_pose, true_ee_pose, true_q
from sim.errors import SimError
from sim.robot import Robot, load_robot, shipped_robots
from sim.robot.files import DEFAULT_ROBOT

log = logging.getLogger("irmpc.replay")

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_URDF = ROOT / "sim" / "robot" / "panda_scout.urdf"
TIMELINE = "sim_time"
ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
WORLD = "world"
ROBOT_PREFIX = "world/robot"
DEFAULT_DISPLAY: Path = Path("<default display dir>")  # sentinel: services.display_robot.default_dir()
# sentinel: the replayed robot's own URDF (_Logger.kinematic_urdf)
OWN_URDF: Path = Path("<the robot's own URDF>")
PANDA_ROBOT = DEFAULT_ROBOT  # the Panda on the Scout: drawn with services/display_robot's meshes
RECORDING_META = "irmpc.recording"  # the recorder's metadata record (services/recorder/service.py)


@dataclass
class Recording:
    """The decoded messages of one bus namespace (`robot`: the `<robot>` key chunk) from an MCAP file, by topic (`<module>/<topic>`), in log-time
    order."""

    path: Path
    robot: str
    by_topic: dict[str, list[Message]] = field(default_factory=lambda: defaultdict(list))
    skipped: int = 0  # rejected or undecodable messages left out
    # the same, by reason: `rejected` (kept raw by the recorder), `undecodable`, `duplicate` (a message
    # an earlier segment already held; see read_run)
    skipped_by_reason: dict[str, int] = field(default_factory=dict)
    # the recorder's metadata (RECORDING_META: `robot`, the namespace; `robot_model` and `robot_hash`, the
    # robot's name and model hash, since recorders loaded the run's robot); {} in a file without it
    meta: dict[str, str] = field(default_factory=dict)

    def skip(self, reason: str, n: int = 1) -> None:
        if n:
            self.skipped += n
            self.skipped_by_reason[reason] = self.skipped_by_reason.get(reason, 0) + n

    def get(self, topic_name: str) -> list[Message]:
        return self.by_topic.get(topic_name, [])


def read_recording(path: Path | str, robot: str | None = None) -> Recording:
    """Decode every message of `robot` (the only robot in the file when None)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such recording: {path}")
    rows: dict[str, list[tuple[str, Message]]] = defaultdict(list)
    skipped: dict[str, int] = defaultdict(int)
    with open(path, "rb") as f:
        try:
            reader = make_reader(f)
            items = list(reader.iter_messages(log_time_order=True))
            meta = next((dict(m.metadata) for m in reader.iter_metadata() if m.name == RECORDING_META), {})
        except (McapError, EOFError, ValueError) as exc:
            raise ServicesError(
                f"{path} does not read as a complete MCAP file ({exc}); if its recorder was killed, "
                f"mend it first: irmpc record recover {path} -o GOOD.mcap"
            ) from None
    for schema, channel, message in items:
        if schema is None or channel.message_encoding != "protobuf":
            skipped["rejected"] += 1  # rejected input, kept raw by the recorder
            continue
        try:
            robot_name, topic_name = parse_key(channel.topic)
            msg = codec.decode_as(codec.message_type(schema.name), message.data, key=channel.topic)
        except SchemaError:
            skipped["undecodable"] += 1
            continue
        rows[robot_name].append((topic_name, msg))
    if robot is None:
        robots = sorted(rows)
        if len(robots) > 1:
            raise ServicesError(
                f"{path} holds several robots; pick one with --namespace: {', '.join(robots)}"
            )
        robot = robots[0] if robots else ""
    elif robot not in rows:
        raise ServicesError(
            f"no robot {robot!r} in {path}; it has: {', '.join(sorted(rows)) or 'no messages'}"
        )
    rec = Recording(path=path, robot=robot, meta=meta)
    for reason, n in sorted(skipped.items()):
        rec.skip(reason, n)
    for topic_name, msg in rows.get(robot, []):
        rec.by_topic[topic_name].append(msg)
    return rec


def _identity(msg: Message) -> tuple:
    """What makes a message one publication: its publisher's (source, seq, wall time) when it has a
    stamped header (a restarted publisher counts seq from 0 again, at another wall time), else its
    bytes."""
    if "header" in msg.DESCRIPTOR.fields_by_name and msg.header.wall_time_ns:
        h = msg.header
        return (h.source, h.seq, h.wall_time_ns)
    return (msg.SerializeToString(deterministic=True),)


def read_segments(
    paths: list[Path], robot: str | None = None, counts: dict[str, int] | None = None
) -> tuple[Recording, list[Path]]:
    """The messages of every recording in `paths`, in that order, as one; and the files read (a file
    without a footer, a killed recorder's, is mended into `<stem>.recovered.mcap` first). A message
    that an earlier file already had (a restarted recorder fetches what its publishers cached, which
    overlaps what the killed one wrote) is left out, counted in `skipped_by_reason["duplicate"]` and,
    when given, `counts["duplicates"]`. The states are then put in sim-time order (stable: one file's
    order stays), so that what a later segment fetched from a cache lands where it was published."""
    from services.recorder.core import recover

    merged: Recording | None = None
    read: list[Path] = []
    seen: dict[str, set[tuple]] = {}
    duplicates = 0
    for path in paths:
        path = Path(path)
        try:
            rec = read_recording(path, robot)
        except ServicesError:
            mended = path.with_name(path.stem + ".recovered.mcap")
            recover(path, mended)
            rec = read_recording(mended, robot)
            path = mended
        robot = rec.robot
        read.append(path)
        if len(paths) > 1:
            for topic, msgs in rec.by_topic.items():
                mine = seen.setdefault(topic, set())
                kept = []
                for m in msgs:
                    ident = _identity(m)
                    if ident in mine:
                        duplicates += 1
                        continue
                    mine.add(ident)
                    kept.append(m)
                rec.by_topic[topic] = kept
        if merged is None:
            merged = rec
        else:
            for reason, n in rec.skipped_by_reason.items():
                merged.skip(reason, n)
            for topic, msgs in rec.by_topic.items():
                merged.by_topic[topic].extend(msgs)
    if merged is None:
        raise ServicesError("no recording to read")
    merged.skip("duplicate", duplicates)
    if len(paths) > 1:
        merged.by_topic["sim/state"].sort(key=lambda m: m.header.sim_time_ns)
    if counts is not None:
        counts["duplicates"] = duplicates
    return merged, read


def read_run(path: Path | str, robot: str | None = None) -> Recording:
    """A run's recording as one: `path` (`run.mcap`) and its later segments (`run.1.mcap`, ...:
    services.recorder.core.segments_of), merged by `read_segments`."""
    from services.recorder.core import segments_of

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such recording: {path}")
    segments = segments_of(path) if path in segments_of(path) else [path]
    return read_segments(segments, robot)[0]


def replay_robot(rec: Recording, spec: str | Path | None = None) -> Robot:
    """The robot `rec` is a recording of: `spec` (--robot NAME|FILE) when given, else the one its recorder
    named in its metadata (`robot_model`, a shipped robot's name), else the Panda on the Scout (a recording
    from before recorders named it). Refused, with a ServicesError that says why, when `spec` is not the
    recorded robot, or the robot does not fit the recording: the model hash its recorder wrote, the joint
    count of its states, or the model hash its IRM answers were computed for."""
    recorded = rec.meta.get("robot_model", "")
    shipped = shipped_robots()
    if spec is None and recorded and recorded not in shipped:
        raise ServicesError(
            f"{rec.path} is a recording of robot {recorded!r}, not a shipped robot ({', '.join(shipped)}): "
            f"give its robot file with --robot FILE.toml"
        )
    flag = f"--robot {spec}" if spec is not None else f"robot {recorded or PANDA_ROBOT!r} (the recording's)"
    try:
        robot = load_robot(spec if spec is not None else (recorded or None))
    except SimError as exc:
        raise ServicesError(f"{flag}: {exc}") from None
    if recorded and robot.name != recorded:
        raise ServicesError(
            f"{rec.path} is a recording of robot {recorded!r} (its recorder's metadata), "
            f"not of {robot.name!r} ({flag}): leave --robot out, or name {recorded}"
        )
    recorded_hash = rec.meta.get("robot_hash", "")
    if recorded_hash and robot.model_hash != recorded_hash:
        raise ServicesError(
            f"{rec.path} was recorded with robot {recorded or robot.name!r} model {recorded_hash} (its "
            f"recorder's metadata); {flag} is model {robot.model_hash}, a robot file changed since "
            f"(URDF, mount or tool): replay with the robot file it was recorded with (--robot FILE.toml)"
        )
    counts = sorted({len(s.q) for s in rec.get("sim/state")})
    if counts and counts != [robot.n_joints]:
        raise ServicesError(
            f"{rec.path}: its states carry {' or '.join(map(str, counts))} joint angles; robot "
            f"{robot.name!r} ({flag}) has {robot.n_joints} ({', '.join(robot.arm_joint_names)}): "
            f"name the recording's robot with --robot (shipped: {', '.join(shipped)})"
        )
    hashes = sorted({a.robot_hash for a in rec.get("irm/answer") if a.robot_hash})
    if hashes and robot.model_hash not in hashes:
        raise ServicesError(
            f"{rec.path}: its IRM answers are for robot model {', '.join(hashes)}; robot {robot.name!r} "
            f"({flag}) is model {robot.model_hash}: name the recording's robot with --robot "
            f"(shipped: {', '.join(shipped)})"
        )
    return robot


def urdf_robot_name(urdf_text: str) -> str:
    """The URDF's robot name: Rerun's URDF loader logs its geometry under ROBOT_PREFIX/<name>."""
    import xml.etree.ElementTree as ET

    return ET.fromstring(urdf_text).get("name", "")


FOLLOW = "world/base/follow"  # the camera's tracked entity (blueprint)
FOLLOW_BOX = (np.array([-0.9, -0.9, 0.0]), np.array([0.9, 0.9, 1.2]))  # around the base [m]
EE_ERROR = "metrics/ee_error_um"
RUN_FIGURES = "metrics/run/figures"
METRICS_FILE = "metrics.json"  # the run's figures beside its run.mcap (services/experiments/runner.py)
ROBOT_NAME = "panda_scout"  # the Panda's URDF's robot name: its geometry is under ROBOT_PREFIX/ROBOT_NAME
COLORS = {  # RGB, one hue per thing, told apart on the dark background
    "base_path": (80, 160, 255),
    "ee_actual": (255, 140, 40),
    "ee_reference": (60, 255, 120),
    "ee_horizon": (200, 255, 80),
    "mpc_plan": (255, 60, 200),
    "mpc_reference": (255, 230, 60),
    "solve_mpc": (255, 60, 200),
    "solve_irm": (40, 200, 255),
}


def blueprint(robot_name: str = ROBOT_NAME) -> object:
    """The layout: the 3-D scene, following the base, beside EE error, manipulability and solve times."""
    import rerun.blueprint as rrb

    robot = f"/{ROBOT_PREFIX}/{robot_name}"
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                name="robot, plan and IRM map",
                origin=f"/{WORLD}",
                contents=[f"+ /{WORLD}/**", f"- {robot}/collision_geometries/**"],
                # the camera follows the base's box (FOLLOW): its centre, from this direction and
                # distance (Rerun keeps the eye's offset from the look target, or 1.5 x the box's
                # bounding-sphere radius when the data is there first; both are ~2.1 m)
                eye_controls=rrb.EyeControls3D(
                    position=(-1.25, -1.48, 1.45),
                    look_target=(0.0, 0.0, 0.6),
                    tracking_entity=f"/{FOLLOW}",
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="EE position error [µm]", origin=f"/{EE_ERROR}"),
                rrb.TimeSeriesView(name="manipulability", origin="/metrics/manipulability"),
                rrb.TimeSeriesView(name="solve times [ms]: mpc, irm", origin="/metrics/solve_ms"),
                rrb.TextDocumentView(name="run metrics", origin=f"/{RUN_FIGURES}"),
            ),
            column_shares=[2, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="expanded"),
    )


def _times_s(stamps_ns: Iterable[int]) -> np.ndarray:
    return np.asarray(list(stamps_ns), dtype=np.int64) * 1e-9


def _positions(poses: Iterable[object]) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in poses], dtype=np.float64).reshape(-1, 3)


def _decimate(times_ns: np.ndarray, rate_hz: float) -> np.ndarray:
    """Indices that keep at most one sample per 1/rate_hz of sim time."""
    if rate_hz <= 0 or times_ns.size == 0:
        return np.arange(times_ns.size)
    bins = np.floor(times_ns * 1e-9 * rate_hz).astype(np.int64)
    _, first = np.unique(bins, return_index=True)
    return np.sort(first)


def _heat_colors(scores: np.ndarray) -> np.ndarray:
    """RGBA uint8 for scores in [0, 1]: dark blue (0) through green to yellow (1)."""
    s = np.clip(np.asarray(scores, dtype=np.float64), 0.0, 1.0)[:, None]
    lo, mid, hi = np.array([40, 20, 90]), np.array([30, 160, 120]), np.array([250, 230, 40])
    rgb = np.where(s < 0.5, lo + (mid - lo) * (s / 0.5), mid + (hi - mid) * ((s - 0.5) / 0.5))
    alpha = np.where(s[:, 0] > 0, 200, 60)
    return np.concatenate([rgb, alpha[:, None]], axis=1).astype(np.uint8)


FIGURE_ROWS: tuple[tuple[str, str, float, str], ...] = (  # key, label, scale, format: the tables' units
    ("ee_pos_rms_m", "EE pos RMS [µm]", 1e6, ".3f"),
    ("ee_pos_max_m", "EE pos max [µm]", 1e6, ".2f"),
    ("ee_rot_rms_rad", "EE rot RMS [µrad]", 1e6, ".2f"),
    ("manip_mean", "manip. mean", 1.0, ".4f"),
    ("manip_min", "manip. min", 1.0, ".4f"),
    ("base_path_m", "base path [m]", 1.0, ".2f"),
    ("collisions", "collisions", 1.0, "g"),
    ("ticks", "ticks", 1.0, "g"),
)


def figures_markdown(figures: dict) -> str:
    """The run's figures (metrics.json) as a markdown table, in the units of the README's tables."""
    head = (
        f"**{figures.get('scenario', '?')} / {figures.get('planner', '?')}**, seed {figures.get('seed', '?')}"
    )
    rows = ["| figure | value |", "|---|---|"]
    for key, label, scale, fmt in FIGURE_ROWS:
        value = figures.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            rows.append(f"| {label} | {value * scale:{fmt}} |")
    if "success" in figures:
        rows.append(f"| success | {figures['success']} |")
    return head + "\n\n" + "\n".join(rows) + "\n"


def _visual_shapes(urdf_text: str) -> list[tuple[str, int, str]]:
    """(link, index, geometry tag) of every <visual> in a URDF, in the order Rerun's loader names them
    (`visual_geometries/<link>/visual_<index>`)."""
    import xml.etree.ElementTree as ET

    out = []
    for link in ET.fromstring(urdf_text).iter("link"):
        for i, visual in enumerate(link.findall("visual")):
            geometry = visual.find("geometry")
            kind = geometry[0].tag if geometry is not None and len(geometry) else ""
            out.append((link.get("name", ""), i, kind))
    return out


class _Logger:
    """Logs a Recording to the current Rerun stream, counting rows per entity."""

    def __init__(
        self,
        rec: Recording,
        robot: Robot | None,
        urdf: Path | None,
        robot_hz: float,
        figures: dict | None = None,
        display_dir: Path | None = None,
    ) -> None:
        """`urdf`: the URDF to draw `robot` from (OWN_URDF: the robot's own; None: no robot)."""
        self.rec = rec
        self.robot = robot
        self.figures = figures or {}
        self.draw = urdf is not None and robot is not None
        self.urdf = None if urdf is None or urdf == OWN_URDF else urdf
        self.robot_hz = robot_hz
        self.display_dir = display_dir
        self.geometry = "none"  # how the robot was drawn: meshes, shapes (the URDF's) or none
        self.rows: dict[str, int] = defaultdict(int)

    def _columns(self, entity: str, times_s: np.ndarray, columns: object) -> None:
        import rerun as rr

        if len(times_s) == 0:
            return
        rr.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=times_s)], columns=columns)
        self.rows[entity] += len(times_s)

    def _at(self, entity: str, t_ns: int, archetype: object) -> None:
        import rerun as rr

        rr.set_time(TIMELINE, duration=t_ns * 1e-9)
        rr.log(entity, archetype)
        self.rows[entity] += 1

    def _static(self, entity: str, archetype: object) -> None:
        import rerun as rr

        rr.log(entity, archetype, static=True)
        self.rows[entity] += 1

    def log_all(self) -> None:
        import rerun as rr

        self._static(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        self.log_states()
        self.log_ee_reference()
        self.log_plans()
        self.log_irm()
        self.log_obstacles()
        self.log_run_metrics()

    # -- robot and base ----------------------------------------------------------------------------

    def log_states(self) -> None:
        import rerun as rr

        states = self.rec.get("sim/state")
        if not states:
            log.warning("no sim/state in %s: no robot, base or EE path", self.rec.path)
            return
        t_ns = np.array([s.header.sim_time_ns for s in states], dtype=np.int64)
        keep = _decimate(t_ns, self.robot_hz)
        ts = t_ns[keep] * 1e-9
        base = np.array([true_base_pose(s) for s in states])[keep]  # (n, 3) the truth
        base_xyz = np.column_stack([base[:, 0], base[:, 1], np.zeros(len(base))])
        self._columns("world/base/position", ts, rr.Points3D.columns(positions=base_xyz))
        # what the camera follows (the blueprint's tracking entity): two points at the corners of a box
        # around the robot, all but transparent (Rerun tracks an entity's bounding-box centre, and
        # bounds only what it draws: the base_link entity itself holds no data, and a fully
        # transparent point is not drawn)
        lo, hi = base_xyz + FOLLOW_BOX[0], base_xyz + FOLLOW_BOX[1]
        n = len(ts)
        self._columns(
            FOLLOW,
            ts,
            rr.Points3D.columns(
                positions=np.stack([lo, hi], axis=1).reshape(-1, 3),
                colors=[(255, 255, 255, 1)] * 2 * n,
                radii=[1e-3] * 2 * n,
            ).partition([2] * n),
        )
        self._static("world/base/path", rr.LineStrips3D([base_xyz], colors=[COLORS["base_path"]], radii=0.01))
        ee = _positions(true_ee_pose(s) for s in states)[keep]
        n = len(ts)
        actual = rr.Points3D.columns(positions=ee, colors=[COLORS["ee_actual"]] * n, radii=[0.012] * n)
        self._columns("world/ee/actual", ts, actual)
        self._static("world/ee/actual_path", rr.LineStrips3D([ee], colors=[COLORS["ee_actual"]], radii=0.006))
        self.log_robot(ts, base, [states[i] for i in keep])
        self.log_ee_error(states)

    def log_robot(self, ts: np.ndarray, base: np.ndarray, states: list[Message]) -> None:
        """The robot posed from the states: the base (world -> the URDF's root link) and each of the
        robot's arm joints, in its display URDF (`display_urdf`), whose geometry is logged static."""
        import rerun as rr

        if not self.draw or self.robot is None:
            return
        if self.urdf is not None and not self.urdf.is_file():
            log.warning("robot description %s not found: replaying without the robot's geometry", self.urdf)
            return
        from rerun.urdf import UrdfTree

        with tempfile.TemporaryDirectory() as tmp:
            urdf = Path(tmp) / f"{self.robot.name}.urdf"
            urdf.write_text(self.display_urdf())
            self.log_geometry(urdf)
            tree = UrdfTree.from_file_path(urdf, entity_path_prefix=ROBOT_PREFIX)
        root = tree.root_link().name
        half = base[:, 2] / 2
        quat_xyzw = np.column_stack([np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)])
        trans = np.column_stack([base[:, 0], base[:, 1], np.zeros(len(base))])
        self._columns(
            f"{ROBOT_PREFIX}/base_tf",
            ts,
            rr.Transform3D.columns(
                translation=trans,
                quaternion=quat_xyzw,
                parent_frame=[f"tf#/{WORLD}"] * len(ts),
                child_frame=[root] * len(ts),
            ),
        )
        joints = self.robot.arm_joint_names
        q = np.array([true_q(s) for s in states]).reshape(len(states), len(joints))  # (n, n_joints) the truth
        for j, name in enumerate(joints):
            joint = tree.get_joint_by_name(name)
            if joint is None:
                log.warning(
                    "the URDF of %s has no joint %s; it has: %s",
                    self.robot.name,
                    name,
                    [x.name for x in tree.joints()],
                )
                continue
            self._columns(
                f"{ROBOT_PREFIX}/joints/{name}",
                ts,
                joint.compute_transform_columns(q[:, j].tolist(), clamp=False),
            )

    def urdf_name(self) -> str:
        """The robot's name in its URDF (its geometry's entity, ROBOT_PREFIX/<name>); the Panda's when the
        robot is not drawn or its URDF cannot be read."""
        try:
            return urdf_robot_name(self.kinematic_urdf()) if self.draw else ROBOT_NAME
        except (OSError, SyntaxError):  # ET.ParseError is a SyntaxError
            return ROBOT_NAME

    def kinematic_urdf(self) -> str:
        """The URDF the robot is posed in: `urdf` when one was given, else the robot's own (the Panda's
        file; for another robot the one its robot file composes, with its mount and held joints)."""
        assert self.robot is not None
        if self.urdf is not None:
            return self.urdf.read_text()
        if self.robot.name == PANDA_ROBOT:
            return Path(self.robot.urdf_file or DEFAULT_URDF).read_text()
        return self.robot.urdf_text

    def display_urdf(self) -> str:
        """The kinematic URDF with the geometry to draw, and `geometry` set to how (said once when the
        meshes are missing): the Panda's meshes (services/display_robot) or the URDF's shapes; for another
        robot the meshes its own URDF names (services/display_robot/robot_meshes.py, built into
        `<display dir>/<robot name>/` by `make meshes`) or shapes."""
        from services.display_robot import display_urdf_text, load_description, missing_meshes
        from services.display_robot.robot_meshes import missing_robot_meshes, robot_display_urdf

        assert self.robot is not None
        kinematic = self.kinematic_urdf()
        if self.robot.name == PANDA_ROBOT:
            self.geometry = "shapes"
            if self.display_dir is None:
                return kinematic
            desc = load_description()
            missing = missing_meshes(desc, self.display_dir)
            if missing:
                log.warning(
                    "no Panda meshes for %s in %s (`make meshes` builds them): drawing the robot "
                    "with the URDF's shapes",
                    ", ".join(missing),
                    self.display_dir,
                )
                return kinematic
            self.geometry = "meshes"
            return display_urdf_text(kinematic, desc, self.display_dir)
        own = self.urdf or (Path(self.robot.urdf_file) if self.robot.urdf_file else None)
        source = own.read_text() if own is not None else kinematic
        urdf_dir = own.parent if own is not None else None
        mesh_dir = self.display_dir / self.robot.name if self.display_dir is not None else None
        b = self.robot.base
        shown = robot_display_urdf(
            kinematic,
            source,
            urdf_dir=urdf_dir,
            mesh_dir=mesh_dir,
            base_link=self.robot.base_link,
            base_lwh=(b.length_m, b.width_m, b.height_m),
        )
        self.geometry = shown.geometry
        missing = missing_robot_meshes(source, urdf_dir, mesh_dir)
        if shown.geometry == "shapes" and mesh_dir is not None and missing:
            log.warning(
                "%d of the meshes the URDF of %s names are not in %s (e.g. %s; `make meshes` builds them): "
                "drawing the robot with shapes",
                len(missing),
                self.robot.name,
                mesh_dir,
                missing[0],
            )
        return shown.text

    def log_geometry(self, urdf: Path) -> None:
        """The display URDF's geometry, static, each part in its link's frame (Rerun's URDF loader), its
        boxes and cylinders filled."""
        import rerun as rr

        rr.log_file_from_path(urdf, entity_path_prefix=ROBOT_PREFIX, static=True)
        text = urdf.read_text()
        self.rows[f"{ROBOT_PREFIX}/geometry"] += 1
        # the loader draws boxes and cylinders as wireframes (the base looked like a cage): fill them
        fill = {"box": rr.Boxes3D, "cylinder": rr.Cylinders3D}
        name = urdf_robot_name(text)
        for link, i, kind in _visual_shapes(text):
            if kind in fill:
                entity = f"{ROBOT_PREFIX}/{name}/visual_geometries/{link}/visual_{i}"
                rr.log(entity, fill[kind].from_fields(fill_mode="solid"), static=True)

    # -- EE reference and error --------------------------------------------------------------------

    def _reference(self) -> tuple[np.ndarray, np.ndarray]:
        """(times [ns], positions (n, 3)) of the EE reference: the arm's tracked reference when it
        reports one, else the horizons (each until the next one starts)."""
        torques = [m for m in self.rec.get("arm/torque") if m.HasField("T_world_ee_ref")]
        if torques:
            t = np.array([m.header.sim_time_ns for m in torques], dtype=np.int64)
            return t, _positions(m.T_world_ee_ref for m in torques)
        times: list[int] = []
        poses: list[object] = []
        horizons = self.rec.get("arm/ee_horizon")
        for i, h in enumerate(horizons):
            end = horizons[i + 1].header.sim_time_ns if i + 1 < len(horizons) else None
            for t_k, p in zip(h.sim_time_ns, h.T_world_ee, strict=False):
                if end is None or t_k < end:
                    times.append(t_k)
                    poses.append(p)
        return np.array(times, dtype=np.int64), _positions(poses)

    def log_ee_reference(self) -> None:
        import rerun as rr

        t_ref, p_ref = self._reference()
        if t_ref.size:
            keep = _decimate(t_ref, self.robot_hz)
            n = int(keep.size)
            color = COLORS["ee_reference"]
            self._columns(
                "world/ee/reference",
                t_ref[keep] * 1e-9,
                rr.Points3D.columns(positions=p_ref[keep], colors=[color] * n, radii=[0.015] * n),
            )
            order = np.argsort(t_ref, kind="stable")
            self._static(
                "world/ee/reference_path", rr.LineStrips3D([p_ref[order]], colors=[color], radii=0.005)
            )
        for h in self.rec.get("arm/ee_horizon"):
            pts = _positions(h.T_world_ee)
            if len(pts) >= 2:
                self._at(
                    "world/ee/horizon",
                    h.header.sim_time_ns,
                    rr.LineStrips3D([pts], colors=[COLORS["ee_horizon"]], radii=0.004),
                )

    def log_ee_error(self, states: list[Message]) -> None:
        import rerun as rr

        t_ref, p_ref = self._reference()
        if t_ref.size < 1:
            return
        order = np.argsort(t_ref, kind="stable")
        t_ref, p_ref = t_ref[order], p_ref[order]
        t = np.array([s.header.sim_time_ns for s in states], dtype=np.int64)
        inside = (t >= t_ref[0]) & (t <= t_ref[-1])
        if not inside.any():
            return
        t = t[inside]
        p = _positions(true_ee_pose(s) for s, ok in zip(states, inside, strict=True) if ok)
        ref = np.column_stack([np.interp(t, t_ref, p_ref[:, k]) for k in range(3)])
        err_um = 1e6 * np.linalg.norm(p - ref, axis=1)  # µm, the tables' unit
        self._static(EE_ERROR, rr.SeriesLines(colors=[COLORS["ee_actual"]], names=["EE position error [µm]"]))
        self._columns(EE_ERROR, t * 1e-9, rr.Scalars.columns(scalars=err_um))
        torques = [m for m in self.rec.get("arm/torque") if m.manipulability > 0]
        if torques:
            tm = np.array([m.header.sim_time_ns for m in torques], dtype=np.int64)
            self._columns(
                "metrics/manipulability",
                tm * 1e-9,
                rr.Scalars.columns(scalars=np.array([m.manipulability for m in torques])),
            )

    # -- MPC, IRM, obstacles, metrics --------------------------------------------------------------

    def log_plans(self) -> None:
        import rerun as rr

        plans = self.rec.get("mpc/plan")
        for plan in plans:
            n = min(len(plan.x), len(plan.y))
            if n >= 2:
                pts = np.column_stack([plan.x[:n], plan.y[:n], np.full(n, 0.02)])
                self._at(
                    "world/mpc/plan",
                    plan.header.sim_time_ns,
                    rr.LineStrips3D([pts], colors=[COLORS["mpc_plan"]], radii=0.012),
                )
            m = min(len(plan.ref_x), len(plan.ref_y))
            if m:
                refs = np.column_stack([plan.ref_x[:m], plan.ref_y[:m], np.full(m, 0.02)])
                self._at(
                    "world/mpc/reference",
                    plan.header.sim_time_ns,
                    rr.Points3D(refs, radii=0.02, colors=[COLORS["mpc_reference"]]),
                )
        if plans:
            t = _times_s(p.header.sim_time_ns for p in plans)
            self._static("metrics/solve_ms/mpc", rr.SeriesLines(colors=[COLORS["solve_mpc"]], names=["mpc"]))
            self._columns("metrics/solve_ms/mpc", t, rr.Scalars.columns(scalars=[p.solve_ms for p in plans]))
        answers = self.rec.get("irm/answer")
        if answers:
            t = _times_s(a.header.sim_time_ns for a in answers)
            self._static("metrics/solve_ms/irm", rr.SeriesLines(colors=[COLORS["solve_irm"]], names=["irm"]))
            self._columns(
                "metrics/solve_ms/irm", t, rr.Scalars.columns(scalars=[a.compute_ms for a in answers])
            )

    def log_irm(self) -> None:
        import rerun as rr

        for ans in self.rec.get("irm/answer"):
            g = ans.map
            if not g.nx or not g.ny:
                continue
            try:
                scores = fg.map_scores_xy(g)  # (ny, nx)
            except ValueError as exc:
                log.warning("skipping an IRM map at %d ns: %s", ans.header.sim_time_ns, exc)
                continue
            iy, ix = np.mgrid[0 : int(g.ny), 0 : int(g.nx)]
            centers = np.column_stack(
                [
                    g.x0 + (ix.ravel() + 0.5) * g.resolution,
                    g.y0 + (iy.ravel() + 0.5) * g.resolution,
                    np.zeros(ix.size),
                ]
            )
            half = np.tile([g.resolution / 2, g.resolution / 2, 0.001], (ix.size, 1))
            self._at(
                "world/irm/map",
                ans.header.sim_time_ns,
                rr.Boxes3D(
                    centers=centers, half_sizes=half, colors=_heat_colors(scores.ravel()), fill_mode="solid"
                ),
            )

    def log_obstacles(self) -> None:
        import rerun as rr

        for scene in self.rec.get("sim/scene"):
            centers, half, labels = [], [], []
            for entity in scene.entities:
                for cube in entity.cubes:
                    p = cube.pose.position
                    centers.append((p.x, p.y, p.z))
                    half.append((cube.size.x / 2, cube.size.y / 2, cube.size.z / 2))
                    labels.append(entity.id)
            if centers:
                t = codec.sim_time_ns(scene) or 0
                self._at(
                    "world/obstacles",
                    t,
                    rr.Boxes3D(centers=centers, half_sizes=half, labels=labels, colors=[(200, 80, 60)]),
                )

    def log_run_metrics(self) -> None:
        import rerun as rr

        series: dict[str, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
        for m in self.rec.get("run/metrics"):
            for name, value in m.values.items():
                series[name][0].append(m.header.sim_time_ns * 1e-9)
                series[name][1].append(value)
        for name, (t, v) in sorted(series.items()):
            entity = f"metrics/run/{rr.escape_entity_path_part(name)}"
            self._columns(entity, np.array(t), rr.Scalars.columns(scalars=v))
        if self.figures:
            self._static(
                RUN_FIGURES, rr.TextDocument(figures_markdown(self.figures), media_type="text/markdown")
            )


@dataclass
class ReplaySummary:
    recording: str
    robot: str
    messages: dict[str, int]
    rows: dict[str, int]
    skipped: int
    output: str
    robot_geometry: str = "none"  # meshes (the robot's, services/display_robot), shapes or none
    robot_model: str = ""  # the robot replayed (replay_robot: its name); "" when none was


def replay(
    path: Path | str,
    *,
    rrd: Path | str | None = None,
    spawn: bool = False,
    connect: str | None = None,
    urdf: Path | str | None = OWN_URDF,
    namespace: str | None = None,
    robot_hz: float = 100.0,
    figures: dict | None = None,
    display_dir: Path | str | None = DEFAULT_DISPLAY,
    robot: str | Path | None = None,
) -> ReplaySummary:
    """Replay `path` into Rerun: to an .rrd file, a spawned viewer, or a viewer at `connect` (exactly
    one). `namespace`: the recording's bus namespace to replay (None: its only one). `robot`: the robot
    the recording is of (a shipped robot's NAME or a robot file; None: the one its recorder named, else
    the Panda; `replay_robot` refuses one that does not fit). `urdf`: the URDF to draw it from (OWN_URDF:
    its own; None: no robot). `robot_hz` caps the rate of robot poses logged (0: every state). `figures`:
    the run's metrics (default: `metrics.json` beside the recording, when there is one). `display_dir`:
    the built meshes (services/display_robot: the Panda's, and another robot's in `<dir>/<robot name>`;
    None: shapes)."""
    import rerun as rr

    chosen = [
        name for name, on in (("--rrd", rrd is not None), ("--spawn", spawn), ("--connect", connect)) if on
    ]
    if len(chosen) != 1:
        raise ServicesError(
            f"replay needs exactly one of --rrd OUT.rrd, --spawn, --connect URL; got {chosen or 'none'}"
        )
    rec = read_run(path, namespace)  # with the run's later segments, if a recorder was restarted
    if figures is None:
        beside = Path(path).with_name(METRICS_FILE)
        figures = json.loads(beside.read_text()) if beside.is_file() else {}
    try:
        the_robot: Robot | None = replay_robot(rec, robot)
    except ServicesError as exc:
        if urdf is not None:
            raise
        log.warning("%s (the robot is not drawn)", exc)
        the_robot = None
    if display_dir is DEFAULT_DISPLAY:
        from services.display_robot import default_dir

        display_dir = default_dir()
    logger = _Logger(
        rec,
        the_robot,
        Path(urdf) if urdf is not None and the_robot is not None else None,
        robot_hz,
        figures,
        Path(display_dir) if display_dir is not None else None,
    )
    rr.init(f"irmpc_replay_{rec.robot or 'robot'}", spawn=False)
    rr.set_log_time_enabled(False)  # sim time is the timeline: log time is when the replay ran
    bp = blueprint(logger.urdf_name())
    if rrd is not None:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        rr.save(str(rrd), default_blueprint=bp)
        output = str(rrd)
    elif spawn:
        rr.spawn(default_blueprint=bp)
        output = "viewer (spawned)"
    else:
        rr.connect_grpc(connect, default_blueprint=bp)
        output = f"viewer at {connect}"
    try:
        logger.log_all()
    finally:
        rr.disconnect()
    return ReplaySummary(
        recording=str(path),
        robot=rec.robot,
        messages={k: len(v) for k, v in sorted(rec.by_topic.items())},
        rows=dict(sorted(logger.rows.items())),
        skipped=rec.skipped,
        output=output,
        robot_geometry=logger.geometry,
        robot_model=the_robot.name if the_robot is not None else "",
    )
