"""`irmpc info [--robot NAME|FILE] [--json]`: the robot summary; `irmpc info --robots [--json]`: the shipped robots.

`--robot` names the robot description here (a shipped robot's NAME, see `--robots`, or a robot file). On
the bus (`run`, `service`, `launch`, `replay`) the `<robot>` key chunk is `--namespace` (default robot0).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from services.commands.parsing import robot_from_flag
from services.errors import ServicesError
from sim.errors import SimError
from sim.robot import load_robot, shipped_robots


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="the robot: joints, limits, EE frame, base and mount")
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME|FILE",
        help="robot: a shipped name or a robot file (default: panda_scout)",
    )
    p.add_argument("--robots", action="store_true", help="list the shipped robots instead")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=run)
    return p


def list_robots() -> list[dict]:
    """The shipped robots: name, file, arm joint count, base kind and model hash (or why one does not load)."""
    rows = []
    for name, path in shipped_robots().items():
        row: dict = {"name": name, "file": str(path)}
        try:
            robot = load_robot(name)
        except SimError as exc:  # e.g. a wheel's URDF not extracted yet: listed, with the reason
            row["error"] = str(exc)
        else:
            row.update(n_joints=robot.n_joints, base_kind=robot.base.kind, model_hash=robot.model_hash)
        rows.append(row)
    return rows


def run(args: argparse.Namespace) -> int:
    if args.robots:
        if args.robot is not None:
            raise ServicesError("give --robots (the list) or --robot NAME|FILE (one robot), not both")
        rows = list_robots()
        if args.json:
            print(json.dumps(rows, indent=2))
            return 0
        for r in rows:
            if "error" in r:
                print(f"{r['name']:12s}  {r['file']}\n              cannot load: {r['error']}")
            else:
                print(
                    f"{r['name']:12s}  {r['n_joints']} joints  {r['base_kind']:10s}  {r['model_hash']}  {r['file']}"
                )
        return 0
    robot = robot_from_flag(args.robot)
    summary = robot.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"robot {summary['name']}  (model hash {summary['model_hash']})")
    print(f"  description  {summary['urdf']}")
    print("  arm joints   name            lower [rad]  upper [rad]  vel [rad/s]  torque [N m]")
    for j in summary["arm_joints"]:
        print(
            f"               {j['name']:14s}  {j['lower_rad']:+10.4f}  {j['upper_rad']:+10.4f}"
            f"  {j['velocity_radps']:10.4f}  {j['effort_nm']:11.1f}"
        )
    offset = robot.T_link7_flange[:3, 3]
    on_axis = (
        "along" if offset[0] == offset[1] == 0.0 else "from"
    )  # the Panda's flange: 0.107 m along joint 7
    print(
        f"  EE frame     {summary['ee_frame']['link']} ({float(np.linalg.norm(offset)):.3g} m {on_axis} joint "
        f"{robot.n_joints}) x tool"
    )
    b = summary["base"]
    print(
        f"  base         {b['model']}: {b['length_m']} x {b['width_m']} x {b['height_m']} m, {b['mass_kg']} kg,"
        f" |v| <= {b['v_max_mps']} m/s, |w| <= {b['omega_max_radps']} rad/s,"
        f" a <= {b['a_max_mps2']} m/s^2, alpha <= {b['alpha_max_radps2']} rad/s^2"
    )
    with np.printoptions(precision=4, suppress=True):
        print(
            "  T_base_armbase\n"
            + "\n".join("    " + line for line in str(np.array(summary["T_base_armbase"])).splitlines())
        )
    return 0
