"""`irmpc demo`: the main job. Runs what the project has built so far and says plainly what is not built yet."""

from __future__ import annotations

import argparse
import importlib.util

from sim.kinematics import ArmKinematics
from sim.robot import load_robot

# The pieces the full demo (the paper's linear-path comparison over Zenoh) needs, by module.
PIECES = {
    "bus and recorder": "services.bus",
    "sim service": "services.sim_service",
    "arm service": "services.arm.service",
    "voxel IRM": "irm_model.grid",
    "learned IRM": "irm_model.learned",
    "MPC service": "services.mpc.service",
    "experiments": "services.experiments",
}


def _exists(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a parent package is missing
        return False


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="the main job: the paper's linear-path experiment (what exists of it)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    robot = load_robot()
    state = ArmKinematics(robot).compute(robot.q_home)
    print(
        f"robot {robot.name} (hash {robot.model_hash}); home EE in arm base: {state.T_armbase_ee[:3, 3].round(4)}"
    )
    print(f"  manipulability at home {state.manipulability:.4f}")
    missing = [name for name, mod in PIECES.items() if not _exists(mod)]
    if missing:
        print(
            "not built yet: "
            + ", ".join(missing)
            + " — the full experiment needs them; nothing is faked here."
        )
    return 0
