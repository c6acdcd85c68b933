"""Benchmarks behind `irmpc bench NAME --json`; one module each, see services/commands/bench.py.

The benches that touch a robot take `--robot NAME|FILE` (`add_robot_argument`) as every other command does;
left out, they time the Panda on the Scout exactly as before, and each reports the robot's name (`robot`).
"""

from __future__ import annotations

import argparse

from services.errors import ServicesError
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
    ServicesError naming both, not a traceback."""
    from sim.scenario import load_scenario

    try:
        return load_scenario(name, robot)
    except SimError as exc:
        raise ServicesError(
            f"--scenario {name} with --robot {robot.name}: {exc} (a scenario gives a robot its own start in "
            f"[robots.{robot.name}.start]; see sim/scenario.py)"
        ) from None
