"""The robot description: a robot file (TOML, sim/robots/*.toml) naming a URDF, and its parsed, typed view.

`load_robot(spec)` reads a robot file (None: the Panda on the Scout, sim/robots/panda_scout.toml; a NAME of
a shipped file; or a path) and parses its URDF into a `Robot`: the arm's joints (origins, axes, limits), the
EE frame (the flange, optionally with a tool frame on top), the arm's mount on the base (`T_base_armbase`),
the base's kind, footprint and motion limits and the home posture. sim/robot/files.py reads and checks the
file; the format is in sim/robots/__init__.py. `Robot.model_hash` identifies the model in IRM files and on
the bus, so a map or a network built for another robot is refused.

Joint frames: `JointSpec.T_parent_joint` and the chain T_armbase_ee = Π_i (T_parent_joint_i · Rz(q_i)) ·
T_link7_ee put every joint's axis on its frame's z. Where the URDF's axis is +z (every Panda joint) these
are the URDF's link frames; elsewhere (the UR5's y axes) they are the link frames turned so that z is the
axis, with the turn undone in the next joint's T_parent_joint (and in T_link7_flange after the last).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.errors import SimError
from sim.robot.files import load_robot_file, resolve_robot_file
from sim.robot.files import shipped_robots as _shipped_robots
from sim.robot.urdf import (
    ARM_BASE_LINK,
    ARM_JOINT_TYPES,
    ARM_JOINTS,
    BASE_KINDS,
    BASE_LINK,
    FLANGE_LINK,
    MOVABLE_JOINT_TYPES,
    SCOUT_MODEL,
    URDF_NAME,
    BaseSpec,
    IrmBuildDefaults,
    JointFriction,
    JointSpec,
    Robot,
    joint_motion,
    make_transform,
    parse_urdf,
    robot_from_urdf,
    rpy_to_matrix,
    urdf_path,
)

__all__ = [
    "ARM_BASE_LINK",
    "ARM_JOINTS",
    "ARM_JOINT_TYPES",
    "BASE_KINDS",
    "BASE_LINK",
    "BaseSpec",
    "IrmBuildDefaults",
    "FLANGE_LINK",
    "JointFriction",
    "JointSpec",
    "MOVABLE_JOINT_TYPES",
    "Robot",
    "SCOUT_MODEL",
    "URDF_NAME",
    "joint_motion",
    "make_transform",
    "parse_urdf",
    "robot_from_urdf",
    "rpy_to_matrix",
    "urdf_path",
    "load_robot",
    "shipped_robots",
]


def load_robot(spec: str | Path | None = None, T_flange_tool: np.ndarray | None = None) -> Robot:
    """Load a robot: None (the Panda on the Scout, sim/robots/panda_scout.toml), the NAME of a shipped robot
    file (`shipped_robots()`), or a path to a robot file (.toml) or to a Panda-on-Scout URDF (.urdf).
    `T_flange_tool` (4x4) replaces the robot file's tool frame."""
    if spec is not None and Path(spec).suffix == ".urdf":
        p = Path(spec)
        if not p.is_file():
            raise SimError(f"robot description {p} not found")
        return parse_urdf(p.read_text(), T_flange_tool)
    return load_robot_file(resolve_robot_file(spec), T_flange_tool)


def shipped_robots() -> dict[str, Path]:
    """The robot files that ship with irmpc (sim/robots/*.toml), by name."""
    return _shipped_robots()
