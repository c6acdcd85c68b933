"""The robot description: one URDF (panda_scout.urdf) and its parsed, typed view.

`load_robot()` parses the URDF into a `Robot`: the Panda's 7 joints (origins, axes, limits), the EE frame
(the flange, optionally with a tool frame on top), the arm's mount on the base (`T_base_armbase`) and the
Scout 2.0 base's footprint and motion limits. `Robot.model_hash` identifies the model in IRM files and on
the bus, so a map or a network built for another robot is refused.
"""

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
class BaseSpec:
    """The AgileX Scout 2.0 base: footprint (m), mass (kg) and motion limits.

    Footprint, height, mass and top speed are from the Scout 2.0 data sheet. The yaw-rate and both
    acceleration limits are not published; these are this project's conservative choices for a 62 kg
    skid-steer base carrying an arm.
    """

    length_m: float = 0.930
    width_m: float = 0.699
    height_m: float = 0.349
    mass_kg: float = 62.0
    v_max_mps: float = 1.5
    omega_max_radps: float = 1.0
    a_max_mps2: float = 1.0
    alpha_max_radps2: float = 2.0


@dataclass(frozen=True)
class Robot:
    """The parsed robot: arm chain, EE frame, mount and base. Arrays are float64, joints in order 1..7."""

    name: str
    urdf_text: str
    joints: tuple[JointSpec, ...]
    T_base_armbase: np.ndarray
    T_link7_flange: np.ndarray
    T_flange_tool: np.ndarray
    base: BaseSpec = field(default_factory=BaseSpec)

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
        """A comfortable, well-conditioned configuration (Franka's 'ready' pose)."""
        return np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

    @property
    def model_hash(self) -> str:
        """sha256 (first 16 hex) of the URDF text and the tool frame: what an IRM or a network is built for."""
        h = hashlib.sha256(self.urdf_text.encode())
        h.update(np.ascontiguousarray(self.T_flange_tool, dtype=np.float64).tobytes())
        return h.hexdigest()[:16]

    def check_q(self, q: np.ndarray) -> np.ndarray:
        """Return q as a float64 (7,) array or raise SimError saying what is wrong."""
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
            "urdf": str(urdf_path()),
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
                "link": FLANGE_LINK,
                "T_link7_flange": self.T_link7_flange.tolist(),
                "T_flange_tool": self.T_flange_tool.tolist(),
            },
            "T_base_armbase": self.T_base_armbase.tolist(),
            "base": {
                "model": "AgileX Scout 2.0 (skid-steer, unicycle model)",
                "length_m": self.base.length_m,
                "width_m": self.base.width_m,
                "height_m": self.base.height_m,
                "mass_kg": self.base.mass_kg,
                "v_max_mps": self.base.v_max_mps,
                "omega_max_radps": self.base.omega_max_radps,
                "a_max_mps2": self.base.a_max_mps2,
                "alpha_max_radps2": self.base.alpha_max_radps2,
            },
        }


def _origin(elem: ET.Element | None) -> np.ndarray:
    if elem is None:
        return np.eye(4)
    xyz = np.array([float(v) for v in elem.get("xyz", "0 0 0").split()])
    rpy = np.array([float(v) for v in elem.get("rpy", "0 0 0").split()])
    return make_transform(xyz, rpy)


def parse_urdf(urdf_text: str, T_flange_tool: np.ndarray | None = None) -> Robot:
    """Parse the robot's URDF: the chain base_link -> panda_link0 -> joints 1..7 -> panda_flange."""
    root = ET.fromstring(urdf_text)
    joints = {j.get("name"): j for j in root.findall("joint")}
    missing = [n for n in (*ARM_JOINTS, "base_to_arm", "panda_joint8") if n not in joints]
    if missing:
        raise SimError(
            f"URDF lacks joints {missing}; expected base_to_arm, {', '.join(ARM_JOINTS)}, panda_joint8"
        )
    specs = []
    for name in ARM_JOINTS:
        j = joints[name]
        limit = j.find("limit")
        if j.get("type") != "revolute" or limit is None:
            raise SimError(f"joint {name} must be revolute with a <limit>")
        specs.append(
            JointSpec(
                name=name,
                T_parent_joint=_origin(j.find("origin")),
                axis=np.array([float(v) for v in j.find("axis").get("xyz").split()]),
                lower_rad=float(limit.get("lower")),
                upper_rad=float(limit.get("upper")),
                velocity_radps=float(limit.get("velocity")),
                effort_nm=float(limit.get("effort")),
            )
        )
    for s in specs:
        if not np.allclose(s.axis, [0, 0, 1]):
            raise SimError(f"joint {s.name}: the kinematics expect axis 0 0 1 (DH-style), got {s.axis}")
    tool = np.eye(4) if T_flange_tool is None else np.asarray(T_flange_tool, dtype=float)
    if tool.shape != (4, 4):
        raise SimError(f"T_flange_tool must be 4x4, got {tool.shape}")
    return Robot(
        name=root.get("name", "robot"),
        urdf_text=urdf_text,
        joints=tuple(specs),
        T_base_armbase=_origin(joints["base_to_arm"].find("origin")),
        T_link7_flange=_origin(joints["panda_joint8"].find("origin")),
        T_flange_tool=tool,
    )


def load_robot(path: str | Path | None = None, T_flange_tool: np.ndarray | None = None) -> Robot:
    """Load the robot from `path` (default: the packaged panda_scout.urdf), with an optional tool frame."""
    p = Path(path) if path is not None else urdf_path()
    if not p.is_file():
        raise SimError(f"robot description {p} not found")
    return parse_urdf(p.read_text(), T_flange_tool)
