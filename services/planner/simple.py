"""The two trivial base planners, as pure functions: `offset` (follow the EE) and `fixed` (stay still).

Both give only the base command; the arm is the shared task-space controller's, as for every planner.

`offset`: the base target is the EE position projected to the ground minus a fixed offset along the base
heading, p_target = p_ee,xy − d·(cos yaw, sin yaw). A P-controller on the unicycle drives toward it:
v = k_v · (p_target − p_base)·heading (the forward error) and ω = k_ω · wrap(bearing of the EE − yaw)
(face the EE). At rest both errors vanish together: the EE is d ahead of the base along its heading. The
command is then limited, first in rate (|Δv| ≤ a_max·dt, |Δω| ≤ α_max·dt from the previous command),
then in magnitude (|v| ≤ v_max, |ω| ≤ ω_max), with the Scout's limits (`BaseSpec`) by default.

The offset d follows the robot (`default_offset_m`): the robot file's `planner.offset_m` when it gives one,
else the arm's horizontal reach at its home posture, the EE's distance from the base origin on the ground
(0.600 m on the Tiago, 0.745 m on the UR5), so the arm tracks from about its home. The Panda-Scout's file
gives 0.5, the number its runs were made with (its computed home reach is 0.507 m).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from services.planner.errors import PlannerError
from sim.kinematics import ArmKinematics
from sim.robot import BaseSpec, Robot, load_robot


@dataclass(frozen=True)
class BaseCommand:
    """A base velocity command: forward v [m/s] and yaw rate ω [rad/s]."""

    v: float
    omega: float


def home_reach_m(robot: Robot) -> float:
    """The horizontal distance [m] from the base origin to the EE at the robot's home posture (`q_home`)."""
    T_armbase_ee = ArmKinematics(robot).compute(robot.q_home).T_armbase_ee
    p_base_ee = (robot.T_base_armbase @ T_armbase_ee)[:3, 3]  # the EE in the base frame
    return float(np.hypot(p_base_ee[0], p_base_ee[1]))


@functools.cache
def _default_robot_offset_m() -> float:
    # the default robot's, read once: offset_command without a robot must not parse a URDF every call
    return default_offset_m(load_robot())


def default_offset_m(robot: Robot | None = None) -> float:
    """The `offset` planner's offset for `robot` [m] (None: the Panda on the Scout): the robot file's
    planner.offset_m, else its home reach (`home_reach_m`)."""
    if robot is None:
        return _default_robot_offset_m()
    return robot.planner_offset_m if robot.planner_offset_m is not None else home_reach_m(robot)


@dataclass(frozen=True)
class OffsetConfig:
    """Settings of the `offset` planner; limits default to the Scout 2.0's (`BaseSpec`), the offset to the
    robot's (`for_robot`)."""

    # EE ahead of the base origin along its heading [m]; None: the robot's (default_offset_m: its file's
    # planner.offset_m, else its home reach; the Panda-Scout's 0.5)
    offset_m: float | None = None
    k_v_per_s: float = 1.0  # forward gain [1/s]
    k_omega_per_s: float = 2.0  # heading gain [1/s]
    v_max_mps: float = BaseSpec.v_max_mps
    omega_max_radps: float = BaseSpec.omega_max_radps
    a_max_mps2: float = BaseSpec.a_max_mps2
    alpha_max_radps2: float = BaseSpec.alpha_max_radps2

    def __post_init__(self) -> None:
        for name in (
            "k_v_per_s",
            "k_omega_per_s",
            "v_max_mps",
            "omega_max_radps",
            "a_max_mps2",
            "alpha_max_radps2",
        ):
            if not getattr(self, name) > 0:
                raise PlannerError(f"OffsetConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.offset_m is not None and not self.offset_m >= 0:
            raise PlannerError(
                f"OffsetConfig.offset_m must be >= 0 m or None (the robot's), got {self.offset_m!r}"
            )

    @classmethod
    def for_robot(cls, robot: Robot, **overrides: float) -> OffsetConfig:
        """The settings for `robot`: its base's limits and its offset (default_offset_m), then `overrides`."""
        b = robot.base
        values = {
            "offset_m": default_offset_m(robot),
            "v_max_mps": b.v_max_mps,
            "omega_max_radps": b.omega_max_radps,
            "a_max_mps2": b.a_max_mps2,
            "alpha_max_radps2": b.alpha_max_radps2,
        }
        return cls(**{**values, **overrides})


def _check_inputs(base_xy_yaw: np.ndarray, T_world_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    base = np.asarray(base_xy_yaw, dtype=np.float64)
    T = np.asarray(T_world_ee, dtype=np.float64)
    if base.shape != (3,) or not np.all(np.isfinite(base)):
        raise PlannerError(f"base_xy_yaw must be 3 finite numbers (x m, y m, yaw rad), got {base!r}")
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PlannerError(f"T_world_ee must be a finite (4, 4) transform, got shape {T.shape}")
    return base, T


def offset_target(base_xy_yaw: np.ndarray, T_world_ee: np.ndarray, offset_m: float) -> np.ndarray:
    """The base target (x, y) [m]: the EE on the ground minus `offset_m` along the base heading."""
    base, T = _check_inputs(base_xy_yaw, T_world_ee)
    heading = np.array([math.cos(base[2]), math.sin(base[2])])
    return T[:2, 3] - offset_m * heading


def rate_and_magnitude_limit(
    desired: np.ndarray, previous: np.ndarray, rate_max: np.ndarray, magnitude_max: np.ndarray
) -> np.ndarray:
    """Clip `desired` to previous ± rate_max, then to ± magnitude_max (elementwise)."""
    out = np.clip(desired, previous - rate_max, previous + rate_max)
    return np.clip(out, -magnitude_max, magnitude_max)


def offset_command(
    base_xy_yaw: np.ndarray,
    T_world_ee: np.ndarray,
    config: OffsetConfig | None = None,
    v_omega_prev: tuple[float, float] = (0.0, 0.0),
    dt_s: float = 0.1,
) -> BaseCommand:
    """The `offset` planner's command for the base at (x m, y m, yaw rad) and the EE pose T_world_ee.

    `v_omega_prev` is the previous command (v m/s, ω rad/s) and `dt_s` the control period [s]: together
    they bound the change of the command by the acceleration limits. A config without an offset
    (`offset_m` None) takes the default robot's (PlannerCore passes `OffsetConfig.for_robot(robot)`).
    """
    cfg = config or OffsetConfig()
    if not dt_s > 0:
        raise PlannerError(f"dt_s must be > 0 s, got {dt_s!r}")
    base, T = _check_inputs(base_xy_yaw, T_world_ee)
    offset_m = cfg.offset_m if cfg.offset_m is not None else default_offset_m()
    heading = np.array([math.cos(base[2]), math.sin(base[2])])
    forward_error_m = float((T[:2, 3] - offset_m * heading - base[:2]) @ heading)
    to_ee = T[:2, 3] - base[:2]
    if float(np.hypot(*to_ee)) > 1e-9:
        bearing_error = (math.atan2(to_ee[1], to_ee[0]) - base[2] + math.pi) % (2.0 * math.pi) - math.pi
    else:
        bearing_error = 0.0
    desired = np.array([cfg.k_v_per_s * forward_error_m, cfg.k_omega_per_s * bearing_error])
    cmd = rate_and_magnitude_limit(
        desired,
        np.asarray(v_omega_prev, dtype=np.float64),
        np.array([cfg.a_max_mps2, cfg.alpha_max_radps2]) * dt_s,
        np.array([cfg.v_max_mps, cfg.omega_max_radps]),
    )
    return BaseCommand(v=float(cmd[0]), omega=float(cmd[1]))


def fixed_command(base_xy_yaw: np.ndarray, T_world_ee: np.ndarray) -> BaseCommand:
    """The `fixed` planner: the base stays where it is (v = ω = 0); the arm alone tracks the EE."""
    _check_inputs(base_xy_yaw, T_world_ee)
    return BaseCommand(v=0.0, omega=0.0)
