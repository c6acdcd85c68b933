"""`irmpc kin [--robot NAME|FILE] --q q1,...,qn [--base x,y,yaw] [--json]`: kinematics of one configuration.

`--robot` names the robot description here (a shipped robot's NAME or a robot file, see `irmpc info
--robots`), as on every command that touches a robot; the bus namespace (the `<robot>` key chunk) is
`--namespace`.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from services.commands.parsing import parse_floats, robot_from_flag
from sim.kinematics import ArmKinematics, T_world_base


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("kin", help="EE pose, Jacobian and manipulability of one configuration")
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME|FILE",
        help="robot: a shipped name or a robot file (default: panda_scout)",
    )
    p.add_argument(
        "--q", required=True, help="the arm's joint angles in rad, comma-separated (7 on the Panda)"
    )
    p.add_argument("--base", default="0,0,0", help="base pose on the ground: x [m], y [m], yaw [rad]")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    kin = ArmKinematics(robot_from_flag(args.robot))
    robot = kin.robot
    n = robot.n_joints
    q = parse_floats(args.q, n, "--q")
    base = parse_floats(args.base, 3, "--base")
    outside = [
        f"q{i + 1}={q[i]:.4f} not in [{robot.q_lower[i]}, {robot.q_upper[i]}]"
        for i in range(n)
        if not robot.q_lower[i] <= q[i] <= robot.q_upper[i]
    ]
    state = kin.compute(q)
    T_world_ee = T_world_base(*base) @ robot.T_base_armbase @ state.T_armbase_ee
    out = {
        "q_rad": q.tolist(),
        "base_xy_yaw": base.tolist(),
        "T_armbase_ee": state.T_armbase_ee.tolist(),
        "T_world_ee": T_world_ee.tolist(),
        "jacobian": state.jacobian.tolist(),
        "jacobian_frame": f"arm base ({robot.arm_base_link}), linear rows first, at the EE point",
        "manipulability": state.manipulability,
        "manipulability_grad": state.manipulability_grad.tolist(),
        "outside_joint_limits": outside,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    with np.printoptions(precision=5, suppress=True, linewidth=120):
        print(f"T_armbase_ee\n{state.T_armbase_ee}\nT_world_ee\n{T_world_ee}")
        print(f"jacobian (arm base frame, linear rows first)\n{state.jacobian}")
        print(f"manipulability {state.manipulability:.6g}\nmanipulability_grad {state.manipulability_grad}")
    for line in outside:
        print(f"warning: {line}")
    return 0
