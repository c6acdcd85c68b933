"""What several subcommands parse from their flags."""

from __future__ import annotations

import numpy as np

from services.errors import ServicesError
from sim.errors import SimError
from sim.robot import Robot, load_robot


def parse_floats(text: str, n: int, what: str) -> np.ndarray:
    """Parse 'a,b,c' into n finite floats or raise a ServicesError naming what was expected."""
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ServicesError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise ServicesError(f"{what} must be {n} finite comma-separated numbers, got {text!r}")
    return values


def robot_from_flag(spec: str | None) -> Robot:
    """The robot that `--robot NAME|FILE` names (None: the default Panda-Scout); a bad one is a ServicesError
    that names what was wrong (the robot file's field) and the shipped robots."""
    try:
        return load_robot(spec)
    except SimError as exc:
        raise ServicesError(f"--robot {spec}: {exc}") from None
