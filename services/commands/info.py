"""`irmpc info [--json]`: the robot summary."""

from __future__ import annotations

import argparse
import json

import numpy as np

from sim.robot import load_robot


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="the robot: joints, limits, EE frame, base and mount")
    p.add_argument("--json", action="store_true", help="print as JSON")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    summary = load_robot().summary()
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
    print(f"  EE frame     {summary['ee_frame']['link']} (0.107 m along joint 7) x tool")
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
