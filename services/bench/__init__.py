"""Benchmarks behind `irmpc bench NAME --json`; one module each, see services/commands/bench.py.

The benches that touch a robot take `--robot NAME|FILE` (`add_robot_argument`) as every other command does;
left out, they time the Panda on the Scout exactly as before, and each reports the robot's name (`robot`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.errors import ServicesError
from services.experiments.artifacts import choose_robot_artifacts, ensure_irm_artifacts
from services.settings import ROBOT_HELP, load_robot_setting
from sim.errors import SimError
from sim.robot import Robot


def add_robot_argument(parser: argparse.ArgumentParser) -> None:
    """`--robot NAME|FILE` (default: the Panda on the Scout), as on `irmpc run`, `kin`, `info`."""
    parser.add_argument("--robot", default=None, metavar="NAME|FILE", help=ROBOT_HELP)


def bench_robot(args: argparse.Namespace) -> Robot:
    """The robot `--robot` names (None or absent: the default); a bad one is a ServicesError naming the flag,
    the robot file's field and the shipped robots."""
    return load_robot_setting(getattr(args, "robot", None))


def bench_scenario(name: str, robot: Robot) -> object:
    """The scenario `name` loaded for `robot`; a scenario without a start for it (or one it cannot reach) is a
    ServicesError naming both flags, not a traceback (the scenario's own error names the start table)."""
    from sim.scenario import load_scenario

    try:
        return load_scenario(name, robot)
    except SimError as exc:
        raise ServicesError(f"--scenario {name} with --robot {robot.name}: {exc}") from None


def bench_irm_files(args: argparse.Namespace, robot: Robot) -> tuple[Path | None, Path | None]:
    """(map, weights) the runs of a bench with `--planner`, `--map`, `--weights` use: the given files; else,
    for the default robot (no --robot), the demo's (built when missing, as before --robot); for another, the
    ones `irmpc irm build --robot R` / `irmpc irm train --robot R` wrote, or a ServicesError naming the robot
    and that command (there are no demo files of other robots, and a run's map is too big to build here)."""
    irm_map, weights = args.map, args.weights
    need_map = args.planner.startswith("irm-")
    need_weights = args.planner == "irm-learned"
    if getattr(args, "robot", None) is not None:
        files = choose_robot_artifacts(robot, irm_map, weights, need_map=need_map, need_weights=need_weights)
        return files.map_path if need_map else irm_map, files.weights_path if need_weights else weights
    if need_map and (irm_map is None or (need_weights and weights is None)):
        built_map, built_weights = ensure_irm_artifacts(need_weights=need_weights)
        irm_map, weights = irm_map or built_map, weights or built_weights
    return irm_map, weights
