"""`irmpc replay` writes an .rrd that `rerun rrd verify` accepts, with the entities and rows expected."""

import collections
import os
import subprocess
import sys

import pytest

from schemas import codec, registry
from services.bus.probe import SCRIPTED_OBSTACLES, scripted_tick
from services.errors import ServicesError
from services.recorder.core import McapRecorder
from services.replay import ARM_JOINTS, DEFAULT_URDF, read_recording, replay
from tests.procs import ROOT

ROBOT = "replay1"
TICKS = 2000  # 2 s of sim time at 1 kHz
RERUN = os.path.join(os.path.dirname(sys.executable), "rerun")


def _record(path, robot: str = ROBOT, ticks: int = TICKS) -> collections.Counter:
    sent = collections.Counter()
    seq = collections.Counter()
    with McapRecorder(path) as rec:
        for k in range(ticks):
            for name, msg in scripted_tick(k, 1, list(SCRIPTED_OBSTACLES)):
                if "header" in msg.DESCRIPTOR.fields_by_name:
                    msg.header.seq = seq[name]
                seq[name] += 1
                payload, enc = codec.encode(msg)
                rec.write(
                    registry.key(robot, name), payload, enc, recv_ns=1_700_000_000_000_000_000 + k * 1_000_000
                )
                sent[name] += 1
    return sent


def _rows(rrd) -> tuple[dict[str, int], set[str], object]:
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    rows: dict[str, int] = collections.defaultdict(int)
    paths = set()
    for chunk in reader.stream().to_chunks():
        paths.add(chunk.entity_path)
        if not chunk.is_static:
            # sim time is the only timeline (before: log_time too, and the viewer showed that one)
            assert chunk.timeline_names == ["sim_time"], (chunk.entity_path, chunk.timeline_names)
            rows[chunk.entity_path] += chunk.num_rows
    return rows, paths, reader


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    mcap_path, rrd = tmp / "session.mcap", tmp / "session.rrd"
    sent = _record(mcap_path)
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "replay", str(mcap_path), "--rrd", str(rrd), "--json"],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    return sent, rrd, run.stdout


def test_rrd_verifies(replayed):
    _, rrd, _ = replayed
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_entities_and_rows(replayed):
    sent, rrd, _ = replayed
    rows, paths, reader = _rows(rrd)
    robot_rows = TICKS // 10  # robot poses at 100 Hz of sim time
    expected = {
        "/world/base/position": robot_rows,
        "/world/ee/actual": robot_rows,
        "/world/ee/reference": robot_rows,
        "/metrics/ee_error_um": sent["sim/state"],
        "/metrics/manipulability": sent["arm/torque"],
        "/world/mpc/plan": sent["mpc/plan"],
        "/world/mpc/reference": sent["mpc/plan"],
        "/metrics/solve_ms/mpc": sent["mpc/plan"],
        "/metrics/solve_ms/irm": sent["irm/answer"],
        "/world/ee/horizon": sent["arm/ee_horizon"],
        "/world/irm/map": sent["irm/grid"],
        "/world/obstacles": sent["sim/scene"],
        "/metrics/run/ee_pos_err_rms_m": sent["run/metrics"],
        "/world/base/follow": robot_rows,  # the camera's tracked entity
    }
    if DEFAULT_URDF.is_file():
        expected["/world/robot/base_tf"] = robot_rows
        expected.update({f"/world/robot/joints/{j}": robot_rows for j in ARM_JOINTS})
        geometry = [p for p in paths if "/visual_geometries/" in p]
        assert any("panda_link7" in p for p in geometry) and any("base_link" in p for p in geometry), sorted(
            paths
        )
    for entity, n in expected.items():
        assert rows.get(entity) == n, (entity, rows.get(entity), n)
    assert {"/world/base/path", "/world/ee/actual_path", "/world/ee/reference_path", "/world"} <= paths
    assert reader.blueprints(), "no blueprint in the .rrd"


def test_ee_error_is_in_micrometres_as_in_the_tables(tmp_path):
    from rerun.chunk import RrdReader

    mcap_path = tmp_path / "s.mcap"
    _record(mcap_path, ticks=300)
    replay(mcap_path, rrd=tmp_path / "s.rrd", urdf=None)
    states = read_recording(mcap_path).get("sim/state")
    refs = [m for m in read_recording(mcap_path).get("arm/torque") if m.HasField("T_world_ee_ref")]
    by_t = {m.header.sim_time_ns: m.T_world_ee_ref for m in refs}
    s = next(s for s in states if s.header.sim_time_ns in by_t)
    r = by_t[s.header.sim_time_ns]
    want_um = (
        1e6 * ((s.T_world_ee.x - r.x) ** 2 + (s.T_world_ee.y - r.y) ** 2 + (s.T_world_ee.z - r.z) ** 2) ** 0.5
    )
    table = RrdReader(tmp_path / "s.rrd").stream().to_chunks()
    values = []
    for chunk in table:
        if chunk.entity_path == "/metrics/ee_error_um" and not chunk.is_static:
            values += chunk.to_record_batch().column("Scalars:scalars").to_pylist()
    assert values and any(abs(v[0] - want_um) < 1e-6 * max(1.0, want_um) for v in values), (
        want_um,
        values[:3],
    )


def test_run_figures_beside_the_recording_are_shown_in_the_tables_units(tmp_path):
    mcap_path = tmp_path / "run.mcap"
    _record(mcap_path, ticks=200)
    (tmp_path / "metrics.json").write_text(
        '{"scenario": "linear", "planner": "irm-grid", "ee_pos_rms_m": 5.68e-7}'
    )
    summary = replay(mcap_path, rrd=tmp_path / "run.rrd", urdf=None)
    assert summary.rows["metrics/run/figures"] == 1  # before: the "run metrics" panel had nothing to show
    from services.replay import figures_markdown

    assert "| EE pos RMS [µm] | 0.568 |" in figures_markdown({"ee_pos_rms_m": 5.68e-7})


def test_blueprint_follows_the_base_hides_collisions_and_shows_sim_time():
    import rerun.blueprint as rrb
    from rerun.urdf import UrdfTree

    from services.replay import FOLLOW, ROBOT_NAME, TIMELINE, blueprint

    assert UrdfTree.from_file_path(DEFAULT_URDF).name == ROBOT_NAME
    bp = blueprint()
    view = bp.root_container.contents[0]
    assert isinstance(view, rrb.Spatial3DView)
    props = repr(view.properties)
    # the camera tracks the base's box: an entity that holds data (base_link's entity holds none, and
    # the camera stood still while the base drove off)
    assert f"/{FOLLOW}" in props
    assert f"- /world/robot/{ROBOT_NAME}/collision_geometries/**" in repr(view.contents)
    assert bp.time_panel.timeline == TIMELINE


def test_the_tracked_box_encloses_the_robot_and_is_drawn(tmp_path):
    """Rerun tracks the bounding-box centre of what it draws: the box's two corners move with the base,
    are not fully transparent (those are not drawn, so not bounded) and enclose the robot."""
    import numpy as np
    from rerun.chunk import RrdReader

    from services.replay import FOLLOW

    mcap_path = tmp_path / "s.mcap"
    _record(mcap_path, ticks=300)
    replay(mcap_path, rrd=tmp_path / "s.rrd", urdf=None)
    states = {s.header.sim_time_ns: s for s in read_recording(mcap_path).get("sim/state")}
    (chunk,) = [
        c for c in RrdReader(tmp_path / "s.rrd").stream().to_chunks() if c.entity_path == f"/{FOLLOW}"
    ]
    batch = chunk.to_record_batch()
    t_ns = batch.column("sim_time").cast("int64").to_pylist()
    for t, corners, colors in zip(
        t_ns,
        batch.column("Points3D:positions").to_pylist(),
        batch.column("Points3D:colors").to_pylist(),
        strict=True,
    ):
        s = states[t]
        centre = np.mean(corners, axis=0)
        assert np.allclose(centre[:2], [s.base_x, s.base_y], atol=1e-6)
        lo, hi = np.array(corners)
        assert np.all(hi - lo >= [1.5, 1.5, 1.1])  # the base (0.93 x 0.70 m) and the arm above it
        assert all(c & 0xFF > 0 for c in colors)  # alpha > 0: drawn, so bounded


def test_replay_without_robot_description_still_shows_the_rest(tmp_path):
    mcap_path = tmp_path / "s.mcap"
    _record(mcap_path, ticks=300)
    summary = replay(mcap_path, rrd=tmp_path / "s.rrd", urdf=tmp_path / "missing.urdf")
    assert "world/robot/base_tf" not in summary.rows and summary.rows["world/base/position"] == 30
    assert summary.robot == ROBOT and summary.messages["sim/state"] == 300


def test_replay_errors_are_clear(tmp_path):
    two = tmp_path / "two.mcap"
    with McapRecorder(two) as rec:
        for robot in ("a", "b"):
            for name, msg in scripted_tick(0):
                rec.write(registry.key(robot, name), *codec.encode(msg))
    with pytest.raises(ServicesError, match="pick one with --namespace: a, b"):
        read_recording(two)
    assert read_recording(two, "b").robot == "b"
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(two.read_bytes()[:-200])
    with pytest.raises(ServicesError, match="irmpc record recover"):
        read_recording(truncated)
    with pytest.raises(ServicesError, match="exactly one of"):
        replay(two, namespace="a")


def _hue_name(rgba: int) -> str:
    """The colour name of a packed 0xRRGGBBAA, by hue."""
    import colorsys

    r, g, b = ((rgba >> s) & 0xFF for s in (24, 16, 8))
    h = colorsys.rgb_to_hsv(r / 255, g / 255, b / 255)[0] * 360
    for name, lo, hi in (
        ("orange", 15, 45),
        ("yellow", 45, 70),
        ("green", 70, 170),
        ("cyan", 170, 205),
        ("blue", 205, 260),
        ("magenta", 280, 340),
    ):
        if lo <= h < hi:
            return name
    return "red" if h >= 340 or h < 15 else "purple"


def test_colours_are_as_the_readme_says(replayed):
    """Each colour the README's replay section names is the one the .rrd holds (solve times: mpc
    magenta, irm cyan; before, two near-identical blues)."""
    from rerun.chunk import RrdReader

    _, rrd, _ = replayed
    readme = " ".join((ROOT / "README.md").read_text().split())
    documented = {  # entity, colour component: the README's words for it
        "/metrics/solve_ms/mpc": ("SeriesLines:colors", "magenta", "solve times (mpc magenta"),
        "/metrics/solve_ms/irm": ("SeriesLines:colors", "cyan", "irm cyan)"),
        "/world/base/path": ("LineStrips3D:colors", "blue", "the base path (blue)"),
        "/world/mpc/plan": ("LineStrips3D:colors", "magenta", "MPC plan (magenta"),
        "/world/mpc/reference": ("Points3D:colors", "yellow", "its IRM references yellow"),
        "/world/ee/reference_path": ("LineStrips3D:colors", "green", "the EE reference (green line)"),
        "/world/ee/actual_path": ("LineStrips3D:colors", "orange", "actual path (orange)"),
    }
    logged: dict[str, set[str]] = collections.defaultdict(set)
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.entity_path in documented:
            column = documented[chunk.entity_path][0]
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                for row in batch.column(column).to_pylist():
                    logged[chunk.entity_path] |= {_hue_name(c) for c in row or []}
    for entity, (_, colour, words) in documented.items():
        assert words in readme, (entity, words)
        assert logged[entity] == {colour}, (entity, logged[entity], colour)
