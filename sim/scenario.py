"""Scenarios as data: the robot's start pose, the EE trajectory, the obstacles and a scripted base profile.

A scenario is a TOML file (`sim/scenarios/<name>.toml`, or any path):

    name = "linear"
    duration_s = 40.0                      # sim time of a full run [s]

    [start]
    base = [0.0, 0.0, 0.0]                 # x [m], y [m], yaw [rad] in the world
    q = [0.0, -0.6, 0.0, -2.4, 0.0, 1.8, 0.785]   # arm joints [rad]; the IK seed when ik = true
    ik = true                              # solve q so the EE sits on the first waypoint

    [robots.tiago.start]                   # optional, per robot (its `name`): its own start, same keys as
    base = [-0.05, 0.0, 0.0]               # [start]; the EE path stays the scenario's (world frame), so
    q = [2.08, 0.24, 1.14, 1.56, -1.55, -1.0, -0.5]   # every robot tracks the same path
    ik = true

    [trajectory]                           # world frame
    generator = "lspb"                     # lspb | bspline | catmull_rom
    blend_s = 2.0                          # LSPB blend [s]
    waypoints = [                          # t_s [s], pos_m [m], and rpy_rad or quat_wxyz
      { t_s = 1.0, pos_m = [0.6, 0.0, 0.8], rpy_rad = [3.14159265, 0.0, 0.0] },
      ...
    ]

    [base_profile]                         # scripted (v, ω) for runs without an MPC
    knots = [[0.0, 0.0, 0.0], [4.0, 0.1, 0.0], ...]   # [t_s, v_mps, omega_radps], linear in between

    [tool]                                 # optional: what the flange carries (the plant gets it when a
    name = "spray_gun"                     # fidelity profile says the tool is unmodelled; sim/fidelity.py)
    mass_kg = 0.6
    com_m = [0.0, 0.0, 0.06]               # its centre of mass in the flange frame [m]
    inertia_kgm2 = [3e-3, 3e-3, 1e-3]      # principal moments about its CoM, flange-aligned [kg m²]

    [[obstacles]]                          # boxes (half sizes) and cylinders (radius, half height)
    name = "wall"
    type = "box"
    pos_m = [2.0, 1.2, 1.0]
    size_m = [2.0, 0.05, 1.0]
    yaw_rad = 0.0

`load_scenario(name_or_path)` parses and checks it (errors name the file, the field and what is valid);
`Scenario.build_spec()` / `build_model()` add the obstacles to the robot's MjSpec.
"""

from __future__ import annotations

import copy
import hashlib
import math
import pickle
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from sim.errors import SimError
from sim.kinematics import ArmKinematics, T_world_base
from sim.model import OBSTACLE_CONAFFINITY, OBSTACLE_CONTYPE, build_spec
from sim.robot import Robot, load_robot
from sim.trajectory import GENERATORS, Trajectory, Waypoint, matrix_to_quat, quat_from_rpy, quat_to_matrix

SCENARIOS: tuple[str, ...] = ("linear", "spray", "inspection")
OBSTACLE_TYPES: tuple[str, ...] = ("box", "cylinder")


class ScenarioError(SimError):
    """A scenario file that is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle. Box: `size_m` = half sizes (3,); cylinder: `size_m` = (radius, half height)."""

    name: str
    type: str
    pos_m: np.ndarray
    size_m: np.ndarray
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Tool:
    """A rigid tool on the flange: mass [kg], CoM (3,) [m] and principal inertias (3,) [kg m²] about the
    CoM, both in the flange frame."""

    name: str
    mass_kg: float
    com_m: np.ndarray
    inertia_kgm2: np.ndarray


@dataclass(frozen=True)
class BaseProfile:
    """A scripted base command: (v [m/s], ω [rad/s]) linear between knots (t_s, v, ω), held after the last."""

    knots: np.ndarray  # (k, 3)

    def command(self, t_s: float) -> tuple[float, float]:
        k = self.knots
        if len(k) == 0:
            return 0.0, 0.0
        return float(np.interp(t_s, k[:, 0], k[:, 1])), float(np.interp(t_s, k[:, 0], k[:, 2]))

    def integrate(self, base_xy_yaw: np.ndarray, t_s: float, dt_s: float = 0.001) -> np.ndarray:
        """The base pose at t_s if it followed the profile exactly from t = 0 (unicycle, Euler)."""
        x, y, yaw = (float(v) for v in base_xy_yaw)
        for i in range(int(round(t_s / dt_s))):
            v, w = self.command(i * dt_s)
            x += v * math.cos(yaw) * dt_s
            y += v * math.sin(yaw) * dt_s
            yaw += w * dt_s
        return np.array([x, y, yaw])


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: start pose, trajectory (world frame), obstacles, base profile."""

    name: str
    source: str
    duration_s: float
    base_start: np.ndarray  # (3,) x m, y m, yaw rad
    q_start: np.ndarray  # (7,) rad (already solved by IK when the file asks for it)
    trajectory: Trajectory
    obstacles: tuple[Obstacle, ...] = ()
    base_profile: BaseProfile = field(default_factory=lambda: BaseProfile(np.zeros((0, 3))))
    description: str = ""
    tool: Tool | None = None  # None: nothing on the flange beyond the nominal model

    def build_spec(self, robot: Robot | None = None, timestep_s: float = 0.001) -> mujoco.MjSpec:
        """The robot's MjSpec with this scenario's obstacles in the world body."""
        spec = build_spec(robot, timestep_s)
        for ob in self.obstacles:
            if ob.type == "box":
                gtype, size = mujoco.mjtGeom.mjGEOM_BOX, list(ob.size_m)
            else:
                gtype, size = mujoco.mjtGeom.mjGEOM_CYLINDER, [ob.size_m[0], ob.size_m[1], 0.0]
            geom = spec.worldbody.add_geom(
                name=f"obstacle_{ob.name}",
                type=gtype,
                size=size,
                pos=list(ob.pos_m),
                quat=[math.cos(ob.yaw_rad / 2), 0.0, 0.0, math.sin(ob.yaw_rad / 2)],
                rgba=[0.6, 0.3, 0.3, 1.0],
            )
            geom.contype, geom.conaffinity = OBSTACLE_CONTYPE, OBSTACLE_CONAFFINITY
        return spec

    def build_model(self, robot: Robot | None = None, timestep_s: float = 0.001) -> mujoco.MjModel:
        return self.build_spec(robot, timestep_s).compile()


def scenario_path(name_or_path: str | Path) -> Path:
    """A packaged scenario's file (`linear`, `spray`, `inspection`) or a path to a TOML file."""
    text = str(name_or_path)
    if text in SCENARIOS:
        return Path(str(resources.files("sim").joinpath("scenarios", f"{text}.toml")))
    p = Path(text)
    if p.suffix == ".toml" and p.is_file():
        return p
    raise ScenarioError(f"unknown scenario {text!r}; valid: {', '.join(SCENARIOS)} or a path to a .toml file")


def _vec(table: dict, key: str, n: int, where: str) -> np.ndarray:
    if key not in table:
        raise ScenarioError(f"{where}: missing {key!r} ({n} numbers)")
    try:
        v = np.array(table[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ScenarioError(f"{where}: {key!r} must be {n} numbers, got {table[key]!r}") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ScenarioError(f"{where}: {key!r} must be {n} finite numbers, got {table[key]!r}")
    return v


def solve_ik(
    kin: ArmKinematics,
    T_world_ee: np.ndarray,
    base_xy_yaw: np.ndarray,
    q_seed: np.ndarray,
    *,
    iters: int = 500,
    tol_m: float = 1e-9,
) -> np.ndarray:
    """Damped least-squares IK for the EE at a world pose with the base at (x, y, yaw); joint limits kept.

    Raises ScenarioError when it does not converge (the pose is out of reach from that base pose).
    """
    robot = kin.robot
    T_world_armbase = T_world_base(*base_xy_yaw) @ robot.T_base_armbase
    T_target = np.linalg.inv(T_world_armbase) @ T_world_ee
    q = np.array(q_seed, dtype=float)
    lo, hi = robot.q_lower + 1e-3, robot.q_upper - 1e-3
    err = np.full(6, np.inf)
    for _ in range(iters):
        T = kin.fk(q)
        err = np.zeros(6)
        err[:3] = T_target[:3, 3] - T[:3, 3]
        R_err = T_target[:3, :3] @ T[:3, :3].T
        qe = matrix_to_quat(R_err)
        err[3:] = 2.0 * qe[1:] * (1.0 if qe[0] >= 0 else -1.0)
        if np.linalg.norm(err) < tol_m:
            break
        J = kin.jacobian(q)
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), err)
        step = float(np.abs(dq).max())
        if step > 0.2:  # small steps: stay on the seed's branch
            dq *= 0.2 / step
        q = np.clip(q + dq, lo, hi)
    if np.linalg.norm(err[:3]) > 1e-6 or np.linalg.norm(err[3:]) > 1e-6:
        raise ScenarioError(
            f"IK did not reach the first waypoint from base {np.round(base_xy_yaw, 3).tolist()} "
            f"(residual {np.linalg.norm(err[:3]):.2e} m, {np.linalg.norm(err[3:]):.2e} rad): out of reach"
        )
    return q


def parse_scenario(data: dict, source: str = "<data>", robot: Robot | None = None) -> Scenario:
    """Build a Scenario from parsed TOML `data` (see the module docstring for the fields)."""
    robot = robot or load_robot()
    where = source
    for section in ("start", "trajectory"):
        if not isinstance(data.get(section), dict):
            raise ScenarioError(f"{where}: missing table [{section}]")
    start, traj = data["start"], data["trajectory"]
    start_where = f"{where} [start]"
    robots = data.get("robots", {})
    if not isinstance(robots, dict) or not all(isinstance(v, dict) for v in robots.values()):
        raise ScenarioError(f"{where}: [robots.<name>] must be tables, one per robot name")
    own = robots.get(robot.name, {})
    unknown = sorted(set(own) - {"start"})
    if unknown:
        raise ScenarioError(
            f"{where} [robots.{robot.name}]: unknown key(s) {', '.join(unknown)}; valid: start"
        )
    if "start" in own:
        if not isinstance(own["start"], dict):
            raise ScenarioError(f"{where} [robots.{robot.name}.start] must be a table (base, q, ik)")
        start, start_where = own["start"], f"{where} [robots.{robot.name}.start]"
    elif isinstance(start.get("q"), list) and len(start["q"]) != robot.n_joints:
        given = (
            f"this scenario gives starts for: {', '.join(sorted(robots))}"
            if robots
            else "it gives none other"
        )
        raise ScenarioError(
            f"{where}: [start] is for a {len(start['q'])}-joint arm and robot {robot.name} has "
            f"{robot.n_joints}; {given} (add [robots.{robot.name}.start])"
        )
    base = _vec(start, "base", 3, start_where)
    q_seed = _vec(start, "q", robot.n_joints, start_where)
    generator = traj.get("generator", "lspb")
    if generator not in GENERATORS:
        raise ScenarioError(f"{where} [trajectory]: generator {generator!r}; valid: {', '.join(GENERATORS)}")
    raw = traj.get("waypoints")
    if not isinstance(raw, list) or len(raw) < 2:
        raise ScenarioError(f"{where} [trajectory]: waypoints must be a list of at least 2 tables")
    waypoints = []
    for i, w in enumerate(raw):
        wh = f"{where} [trajectory] waypoint {i}"
        if not isinstance(w, dict) or "t_s" not in w:
            raise ScenarioError(f"{wh}: needs t_s, pos_m and rpy_rad or quat_wxyz")
        pos = _vec(w, "pos_m", 3, wh)
        if "quat_wxyz" in w:
            quat = _vec(w, "quat_wxyz", 4, wh)
        elif "rpy_rad" in w:
            quat = quat_from_rpy(*_vec(w, "rpy_rad", 3, wh))
        else:
            raise ScenarioError(f"{wh}: needs rpy_rad or quat_wxyz")
        waypoints.append(Waypoint(float(w["t_s"]), pos, quat))
    trajectory = Trajectory(waypoints, generator, blend_s=float(traj.get("blend_s", 1.0)))

    obstacles = []
    for i, ob in enumerate(data.get("obstacles", [])):
        wh = f"{where} obstacle {i}"
        kind = ob.get("type")
        if kind not in OBSTACLE_TYPES:
            raise ScenarioError(f"{wh}: type {kind!r}; valid: {', '.join(OBSTACLE_TYPES)}")
        size = _vec(ob, "size_m", 3 if kind == "box" else 2, wh)
        if np.any(size <= 0):
            raise ScenarioError(f"{wh}: size_m must be positive, got {size.tolist()}")
        obstacles.append(
            Obstacle(
                name=str(ob.get("name", f"obstacle{i}")),
                type=kind,
                pos_m=_vec(ob, "pos_m", 3, wh),
                size_m=size,
                yaw_rad=float(ob.get("yaw_rad", 0.0)),
            )
        )

    knots = np.array(data.get("base_profile", {}).get("knots", []), dtype=float).reshape(-1, 3)
    if len(knots) and (np.any(np.diff(knots[:, 0]) <= 0) or not np.all(np.isfinite(knots))):
        raise ScenarioError(f"{where} [base_profile]: knots [t_s, v, omega] need finite, increasing times")

    tool = None
    if "tool" in data:
        t, wh = data["tool"], f"{where} [tool]"
        if not isinstance(t, dict) or not isinstance(t.get("name"), str):
            raise ScenarioError(f"{wh}: needs name, mass_kg, com_m and inertia_kgm2")
        mass = t.get("mass_kg")
        if isinstance(mass, bool) or not isinstance(mass, int | float) or not 0 < mass < math.inf:
            raise ScenarioError(f"{wh}: mass_kg must be a positive number, got {mass!r}")
        inertia = _vec(t, "inertia_kgm2", 3, wh)
        a, b, c = inertia
        if min(a, b, c) <= 0 or a > b + c or b > a + c or c > a + b:
            raise ScenarioError(f"{wh}: inertia_kgm2 must be positive and obey the triangle inequality")
        tool = Tool(t["name"], float(mass), _vec(t, "com_m", 3, wh), inertia)

    duration = float(data.get("duration_s", trajectory.t_end_s + 1.0))
    if not duration > 0:
        raise ScenarioError(f"{where}: duration_s must be > 0, got {duration}")
    kin = ArmKinematics(robot)
    if start.get("ik", False):
        w0 = waypoints[0]
        T0 = np.eye(4)
        T0[:3, :3] = quat_to_matrix(np.asarray(w0.quat_wxyz) / np.linalg.norm(w0.quat_wxyz))
        T0[:3, 3] = w0.pos_m
        try:
            q_start = solve_ik(kin, T0, base, q_seed)
        except ScenarioError as exc:
            hint = "" if "start" in own else f"; this scenario has no [robots.{robot.name}.start]: add one"
            raise ScenarioError(f"{start_where}, robot {robot.name}: {exc}{hint}") from None
    else:
        q_start = robot.check_q(q_seed)
    if np.any(q_start < robot.q_lower) or np.any(q_start > robot.q_upper):
        raise ScenarioError(f"{where}: start q {np.round(q_start, 3).tolist()} is outside the joint limits")
    return Scenario(
        name=str(data.get("name", Path(source).stem)),
        source=source,
        duration_s=duration,
        base_start=base,
        q_start=q_start,
        trajectory=trajectory,
        obstacles=tuple(obstacles),
        base_profile=BaseProfile(knots),
        description=str(data.get("description", "")),
        tool=tool,
    )


def load_scenario(name_or_path: str | Path, robot: Robot | None = None) -> Scenario:
    """Load `linear`, `spray`, `inspection` or a TOML file; ScenarioError says what is wrong. A file parsed
    before in this process, with the same text and for the same robot, is not parsed (nor its IK solved)
    again: the scenario comes back as a copy (nothing a caller does to it reaches the next one)."""
    path = scenario_path(name_or_path)
    robot = robot or load_robot()
    text = path.read_text()
    # the robot's whole content (a pickle's bytes are equal only for equal robots): the IK reads its chain
    key = (str(path), text, hashlib.sha256(pickle.dumps(robot, protocol=5)).digest())
    scenario = _PARSED.get(key)
    if scenario is None:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
        scenario = _PARSED[key] = parse_scenario(data, str(path), robot)
    return copy.deepcopy(scenario)


# Every service of an in-process run loads the scenario (3 times a run, each with its IK: ~2.5 ms): a
# process parses a file once per robot, and again when its text changes. What is kept is never handed out.
# key: the path as named, the file's text, the robot's pickle's digest; value: the scenario parsed
_PARSED: dict[tuple[str, str, bytes], Scenario] = {}
