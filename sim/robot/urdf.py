"""A URDF and its parsed, typed view: `Robot`, `JointSpec`, `BaseSpec`, the chain parser (`robot_from_urdf`,
`parse_urdf`) and the Panda-Scout's names. The package docstring (sim/robot/__init__.py) says what a robot is."""

from __future__ import annotations

import hashlib
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from sim.errors import SimError

URDF_NAME = "panda_scout.urdf"
ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
ARM_BASE_LINK = "panda_link0"
FLANGE_LINK = "panda_flange"
BASE_LINK = "base_link"
BASE_KINDS: tuple[str, ...] = ("skid_steer", "diff_drive", "omni")
"""skid_steer and diff_drive: the unicycle model (v, ω); omni: holonomic (vx, vy, ω)."""
SCOUT_MODEL = "AgileX Scout 2.0 (skid-steer, unicycle model)"


def urdf_path() -> Path:
    """Path of the packaged URDF (the single source of truth for the robot)."""
    return Path(str(resources.files("sim.robot").joinpath(URDF_NAME)))


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a 3x3 rotation matrix: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def make_transform(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a URDF origin (xyz in m, rpy in rad)."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(rpy)
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


@dataclass(frozen=True)
class JointSpec:
    """One revolute arm joint. `T_parent_joint`: the joint frame in its parent link's frame (4x4)."""

    name: str
    T_parent_joint: np.ndarray
    axis: np.ndarray
    lower_rad: float
    upper_rad: float
    velocity_radps: float
    effort_nm: float


@dataclass(frozen=True)
class JointFriction:
    """A robot's identified joint friction (the robot file's `[friction]`): the sigmoid model of Gaz et al.,
    RA-L 2019, per arm joint, τ_f,i(q̇) = φ1,i / (1 + exp(−φ2,i (q̇i + φ3,i))) − φ1,i / (1 + exp(−φ2,i φ3,i)).
    φ1 [N·m], φ2 [s/rad], φ3 [rad/s], one value per arm joint; `source`: where the values come from. The
    plant's only (the fidelity profile's `friction` component, sim/physics.py), never the controllers'."""

    phi1: tuple[float, ...]
    phi2: tuple[float, ...]
    phi3: tuple[float, ...]
    source: str = ""

    def torque(self, qd_radps: np.ndarray) -> np.ndarray:
        """τ_f(q̇) (n,) [N·m]: the torque friction takes from the motor (the plant gets −τ_f)."""
        p1, p2, p3 = (np.asarray(v) for v in (self.phi1, self.phi2, self.phi3))
        return p1 / (1.0 + np.exp(-p2 * (qd_radps + p3))) - p1 / (1.0 + np.exp(-p2 * p3))


@dataclass(frozen=True)
class IrmBuildDefaults:
    """How `irmpc irm build` builds this robot's map unless told otherwise (the robot file's `[irm]`).

    `angle_res_rad`: the orientation bin (None: irm_model's π/8). `erode_orientation`: 0 (off) or the
    number of a voxel's 6 orientation neighbours (one bin about each body axis, both ways) that must be
    reachable for it to stay reachable (irm_model.grid.erode_orientation; 6: all). `train_data_scale`:
    `irmpc irm train`'s dataset counts and time budget times this (a finer map has more voxels to learn).
    Build and training settings, not the model: they do not enter `Robot.model_hash`, and a map or a
    network records the ones it was made with."""

    angle_res_rad: float | None = None
    erode_orientation: int = 0
    train_data_scale: float = 1.0


@dataclass(frozen=True)
class BaseSpec:
    """The mobile base: footprint (m), mass (kg), motion limits and kind; the defaults are the AgileX Scout 2.0.

    Footprint, height, mass and top speed are from the Scout 2.0 data sheet. The yaw-rate and both
    acceleration limits are not published; these are this project's conservative choices for a 62 kg
    skid-steer base carrying an arm. `kind` is one of BASE_KINDS; for an omni base v_max_mps and a_max_mps2
    bound the planar speed and acceleration in any direction.
    """

    length_m: float = 0.930
    width_m: float = 0.699
    height_m: float = 0.349
    mass_kg: float = 62.0
    v_max_mps: float = 1.5
    omega_max_radps: float = 1.0
    a_max_mps2: float = 1.0
    alpha_max_radps2: float = 2.0
    kind: str = "skid_steer"
    model: str = SCOUT_MODEL


@dataclass(frozen=True)
class Robot:
    """The parsed robot: arm chain, EE frame, mount and base. Arrays are float64, joints from the arm base out.

    The defaults of the fields after `base` are the Panda on the Scout's (sim/robot/panda_scout.urdf).
    `T_link7_flange`: the flange in the last arm joint's frame (link 7 on the Panda).
    """

    name: str
    urdf_text: str
    joints: tuple[JointSpec, ...]
    T_base_armbase: np.ndarray
    T_link7_flange: np.ndarray
    T_flange_tool: np.ndarray
    base: BaseSpec = field(default_factory=BaseSpec)
    base_link: str = BASE_LINK
    arm_base_link: str = ARM_BASE_LINK
    flange_link: str = FLANGE_LINK
    arm_links: tuple[str, ...] = tuple(f"panda_link{i}" for i in range(1, 8))
    """the links the arm's joints move (each joint's child), from the arm base out"""
    home_rad: tuple[float, ...] | None = None
    """the home posture; None: Franka's 'ready' pose"""
    urdf_file: str = ""
    """where the URDF came from ("": the packaged panda_scout.urdf)"""
    robot_file: str = ""
    """the robot file it was loaded from ("": a URDF loaded directly)"""
    friction: JointFriction | None = None
    """the arm's identified joint friction (the robot file's [friction]); None: none identified, so the
    fidelity profile's friction component is off for this robot"""
    irm: IrmBuildDefaults = field(default_factory=IrmBuildDefaults)
    """the robot file's `[irm]`: its map's build defaults"""
    planner_offset_m: float | None = None
    """the `offset` base planner's EE distance ahead of the base [m] (the robot file's planner.offset_m);
    None: the horizontal reach at the home posture (services.planner.simple.default_offset_m). Not part of
    `model_hash`: a planner setting, not the model"""

    @property
    def arm_joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def q_lower(self) -> np.ndarray:
        return np.array([j.lower_rad for j in self.joints])

    @property
    def q_upper(self) -> np.ndarray:
        return np.array([j.upper_rad for j in self.joints])

    @property
    def qd_max(self) -> np.ndarray:
        return np.array([j.velocity_radps for j in self.joints])

    @property
    def tau_max(self) -> np.ndarray:
        return np.array([j.effort_nm for j in self.joints])

    @property
    def T_link7_ee(self) -> np.ndarray:
        """The EE frame (flange, then tool) in link 7's frame."""
        return self.T_link7_flange @ self.T_flange_tool

    @property
    def q_home(self) -> np.ndarray:
        """A comfortable, well-conditioned configuration (rad): the robot file's, or Franka's 'ready' pose."""
        if self.home_rad is not None:
            return np.array(self.home_rad, dtype=np.float64)
        return np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

    @property
    def model_hash(self) -> str:
        """sha256 (first 16 hex) of the URDF text and the tool frame: what an IRM or a network is built for."""
        h = hashlib.sha256(self.urdf_text.encode())
        h.update(np.ascontiguousarray(self.T_flange_tool, dtype=np.float64).tobytes())
        return h.hexdigest()[:16]

    def check_q(self, q: np.ndarray) -> np.ndarray:
        """Return q as a float64 (n_joints,) array or raise SimError saying what is wrong."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n_joints,):
            raise SimError(f"q must have {self.n_joints} joint angles (rad), got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise SimError(f"q must be finite, got {q.tolist()}")
        return q

    def summary(self) -> dict:
        """A JSON-ready description: joints, limits, EE frame, base and mount."""
        return {
            "name": self.name,
            "model_hash": self.model_hash,
            "urdf": self.urdf_file or str(urdf_path()),
            "robot_file": self.robot_file,
            "base_link": self.base_link,
            "arm_base_link": self.arm_base_link,
            "n_joints": self.n_joints,
            "arm_joints": [
                {
                    "name": j.name,
                    "lower_rad": j.lower_rad,
                    "upper_rad": j.upper_rad,
                    "velocity_radps": j.velocity_radps,
                    "effort_nm": j.effort_nm,
                }
                for j in self.joints
            ],
            "ee_frame": {
                "link": self.flange_link,
                "T_link7_flange": self.T_link7_flange.tolist(),
                "T_flange_tool": self.T_flange_tool.tolist(),
            },
            "T_base_armbase": self.T_base_armbase.tolist(),
            "q_home_rad": self.q_home.tolist(),
            "base": {
                "model": self.base.model,
                "kind": self.base.kind,
                "length_m": self.base.length_m,
                "width_m": self.base.width_m,
                "height_m": self.base.height_m,
                "mass_kg": self.base.mass_kg,
                "v_max_mps": self.base.v_max_mps,
                "omega_max_radps": self.base.omega_max_radps,
                "a_max_mps2": self.base.a_max_mps2,
                "alpha_max_radps2": self.base.alpha_max_radps2,
            },
            # `irmpc irm build`'s defaults for this robot (None / 0: irm_model's own)
            "irm_build": {
                "angle_res_rad": self.irm.angle_res_rad,
                "erode_orientation": self.irm.erode_orientation,
                "train_data_scale": self.irm.train_data_scale,
            },
        }


def _origin(elem: ET.Element | None) -> np.ndarray:
    if elem is None:
        return np.eye(4)
    xyz = np.array([float(v) for v in elem.get("xyz", "0 0 0").split()])
    rpy = np.array([float(v) for v in elem.get("rpy", "0 0 0").split()])
    return make_transform(xyz, rpy)


MOVABLE_JOINT_TYPES: tuple[str, ...] = ("revolute", "continuous", "prismatic")
ARM_JOINT_TYPES: tuple[str, ...] = ("revolute", "continuous")
_LIMIT_ATTRS: tuple[tuple[str, str], ...] = (
    ("lower", "lower_rad"),
    ("upper", "upper_rad"),
    ("velocity", "velocity_radps"),
    ("effort", "effort_nm"),
)


def _axis(joint: ET.Element) -> np.ndarray:
    elem = joint.find("axis")
    axis = np.array([float(v) for v in (elem.get("xyz", "1 0 0") if elem is not None else "1 0 0").split()])
    norm = float(np.linalg.norm(axis))
    if axis.shape != (3,) or not norm > 0:
        raise SimError(f"joint {joint.get('name')}: <axis xyz> must be 3 numbers not all zero, got {axis}")
    return axis / norm


def _z_to_axis(axis: np.ndarray) -> np.ndarray | None:
    """A rotation (3x3) that takes z to `axis`; None for +z. Exact for the coordinate axes."""
    x, y, z = (float(v) for v in axis)
    exact = {
        (0.0, 0.0, 1.0): None,
        (0.0, 0.0, -1.0): [[1, 0, 0], [0, -1, 0], [0, 0, -1]],
        (0.0, 1.0, 0.0): [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
        (0.0, -1.0, 0.0): [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
        (1.0, 0.0, 0.0): [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
        (-1.0, 0.0, 0.0): [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
    }
    if (x, y, z) in exact:
        R = exact[(x, y, z)]
        return None if R is None else np.array(R, dtype=np.float64)
    # Rodrigues: rotate z onto the axis about z × axis
    k = np.cross([0.0, 0.0, 1.0], axis)
    s, c = float(np.linalg.norm(k)), z
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]]) / s
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _rot4(R: np.ndarray | None, transpose: bool = False) -> np.ndarray | None:
    if R is None:
        return None
    T = np.eye(4)
    T[:3, :3] = R.T if transpose else R
    return T


def _compose(*Ts: np.ndarray | None) -> np.ndarray | None:
    """Product of the transforms that are not None (None if all are): identities are skipped, not multiplied."""
    out = None
    for T in Ts:
        if T is not None:
            out = T if out is None else out @ T
    return out


def joint_motion(joint: ET.Element, value: float) -> np.ndarray:
    """The joint's origin times its motion at `value` (rad or m): the child link in the parent link's frame."""
    T = _origin(joint.find("origin"))
    kind = joint.get("type")
    if kind == "fixed" or value == 0.0:
        return T
    axis = _axis(joint)
    M = np.eye(4)
    if kind in ARM_JOINT_TYPES:
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        M[:3, :3] = np.eye(3) + np.sin(value) * K + (1 - np.cos(value)) * (K @ K)
    elif kind == "prismatic":
        M[:3, 3] = value * axis
    else:
        raise SimError(
            f"joint {joint.get('name')}: type {kind!r} cannot be held at a value; valid: "
            f"fixed, {', '.join(MOVABLE_JOINT_TYPES)}"
        )
    return T @ M


def _path_up(joints_by_child: dict[str, ET.Element], from_link: str, to_link: str) -> list[ET.Element] | None:
    """The joints from `to_link` down to `from_link` (in that order), or None if from_link is not below it."""
    path, link = [], from_link
    while link != to_link:
        j = joints_by_child.get(link)
        if j is None:
            return None
        path.append(j)
        link = j.find("parent").get("link")
    return path[::-1]


def robot_from_urdf(
    urdf_text: str,
    *,
    arm_joints: tuple[str, ...],
    arm_base_link: str,
    flange_link: str,
    base_link: str,
    T_flange_tool: np.ndarray | None = None,
    name: str | None = None,
    limits: dict[str, dict[str, float]] | None = None,
    fixed_joints: dict[str, float] | None = None,
    base: BaseSpec | None = None,
    home_rad: tuple[float, ...] | None = None,
    urdf_file: str = "",
    robot_file: str = "",
    where: str = "URDF",
) -> Robot:
    """Parse the chain base_link -> arm_base_link -> arm_joints -> flange_link of a URDF into a `Robot`.

    Joints between the links that are not arm joints must be fixed or held by `fixed_joints` (name -> rad or
    m). `limits` (joint -> {lower_rad, upper_rad, velocity_radps, effort_nm}) overrides or supplies the
    URDF's <limit>. `where` names the source in error messages (a robot file names its fields)."""
    root = ET.fromstring(urdf_text)
    links = [link.get("name") for link in root.findall("link")]
    joints = {j.get("name"): j for j in root.findall("joint")}
    by_child = {j.find("child").get("link"): j for j in joints.values()}
    fixed_joints = fixed_joints or {}
    limits = limits or {}
    missing = [n for n in arm_joints if n not in joints]
    if missing:
        raise SimError(f"{where} lacks arm joints {missing} (arm.joints); expected {', '.join(arm_joints)}")
    for what, link in (
        ("base.link (the base link)", base_link),
        ("arm.base_link (the arm base link)", arm_base_link),
        ("arm.flange_link (the EE frame)", flange_link),
    ):
        if link not in links:
            raise SimError(f"{where}: {what} {link!r} is not a link of the URDF; links: {', '.join(links)}")
    chain = _path_up(by_child, flange_link, arm_base_link)
    if chain is None:
        raise SimError(
            f"{where}: arm.flange_link (the EE frame) {flange_link!r} is not below arm.base_link {arm_base_link!r}"
        )
    mount = _path_up(by_child, arm_base_link, base_link)
    if mount is None:
        raise SimError(f"{where}: arm.base_link {arm_base_link!r} is not below base.link {base_link!r}")

    def held(j: ET.Element, what: str) -> np.ndarray:
        if j.get("type") == "fixed":
            return _origin(j.find("origin"))
        if j.get("name") in fixed_joints:
            return joint_motion(j, float(fixed_joints[j.get("name")]))
        raise SimError(
            f"{where}: joint {j.get('name')!r} ({j.get('type')}) on the {what} is not an arm joint; list it in "
            f"arm.joints or hold it at a value in fixed_joints"
        )

    on_chain = [j.get("name") for j in chain if j.get("name") in arm_joints]
    if tuple(on_chain) != tuple(arm_joints):
        raise SimError(
            f"{where}: arm.joints {list(arm_joints)} must be the movable joints from {arm_base_link!r} to "
            f"{flange_link!r} in that order; that chain has {[j.get('name') for j in chain]}"
        )
    T_base_armbase = _compose(*(held(j, "mount") for j in mount))
    specs, arm_links = [], []
    pending = None  # what sits between the last arm joint's frame and the next joint's origin
    for j in chain:
        jname = j.get("name")
        if jname not in arm_joints:
            pending = _compose(pending, held(j, "arm chain"))
            continue
        if j.get("type") not in ARM_JOINT_TYPES:
            raise SimError(
                f"{where}: arm joint {jname!r} (arm.joints) is {j.get('type')}; valid: {', '.join(ARM_JOINT_TYPES)}"
            )
        lim_elem = j.find("limit")
        override = limits.get(jname, {})
        values = {}
        for attr, key in _LIMIT_ATTRS:
            from_urdf = None if lim_elem is None else lim_elem.get(attr)
            if j.get("type") == "continuous" and attr in ("lower", "upper"):
                from_urdf = None  # a continuous joint's <limit> bounds no angle
            if key in override:
                values[key] = float(override[key])
            elif from_urdf is not None:
                values[key] = float(from_urdf)
            else:
                raise SimError(
                    f"{where}: arm joint {jname!r} has no {attr} limit in the URDF; give arm.limits.{jname}.{key}"
                )
        if not values["lower_rad"] < values["upper_rad"]:
            raise SimError(
                f"{where}: arm joint {jname!r}: lower_rad {values['lower_rad']} must be below upper_rad "
                f"{values['upper_rad']}"
            )
        R_axis = _z_to_axis(_axis(j))
        T_parent_joint = _compose(pending, _origin(j.find("origin")), _rot4(R_axis))
        specs.append(
            JointSpec(
                name=jname,
                T_parent_joint=T_parent_joint,
                axis=np.array([float(v) for v in j.find("axis").get("xyz").split()])
                if R_axis is None
                else np.array([0.0, 0.0, 1.0]),
                **values,
            )
        )
        arm_links.append(j.find("child").get("link"))
        pending = _rot4(R_axis, transpose=True)
    T_link7_flange = pending if pending is not None else np.eye(4)
    tool = np.eye(4) if T_flange_tool is None else np.asarray(T_flange_tool, dtype=float)
    if tool.shape != (4, 4):
        raise SimError(f"T_flange_tool must be 4x4, got {tool.shape}")
    if home_rad is not None:
        home = np.asarray(home_rad, dtype=np.float64)
        if home.shape != (len(specs),):
            raise SimError(
                f"{where}: arm.home_rad must have {len(specs)} joint angles (rad), got {home.size}"
            )
        bad = [
            f"{s.name}={h} not in [{s.lower_rad}, {s.upper_rad}]"
            for s, h in zip(specs, home, strict=True)
            if not s.lower_rad <= h <= s.upper_rad
        ]
        if bad:
            raise SimError(f"{where}: arm.home_rad outside the joint limits: {'; '.join(bad)}")
    return Robot(
        name=name or root.get("name", "robot"),
        urdf_text=urdf_text,
        joints=tuple(specs),
        T_base_armbase=T_base_armbase if T_base_armbase is not None else np.eye(4),
        T_link7_flange=T_link7_flange,
        T_flange_tool=tool,
        base=base or BaseSpec(),
        base_link=base_link,
        arm_base_link=arm_base_link,
        flange_link=flange_link,
        arm_links=tuple(arm_links),
        home_rad=None if home_rad is None else tuple(float(v) for v in home_rad),
        urdf_file=urdf_file,
        robot_file=robot_file,
    )


def parse_urdf(urdf_text: str, T_flange_tool: np.ndarray | None = None) -> Robot:
    """Parse a Panda-on-Scout URDF (the chain base_link -> panda_link0 -> joints 1..7 -> panda_flange)."""
    return robot_from_urdf(
        urdf_text,
        arm_joints=ARM_JOINTS,
        arm_base_link=ARM_BASE_LINK,
        flange_link=FLANGE_LINK,
        base_link=BASE_LINK,
        T_flange_tool=T_flange_tool,
    )
