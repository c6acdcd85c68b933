"""Sim core and arm core in one process, no bus: the reference the Zenoh loop must reproduce.

`run_closed_loop(scenario, ...)` steps `SimCore` and `ArmController` in lockstep exactly as the services
do over Zenoh (the state of tick k -> the torque for tick k -> step), with the scenario's scripted base
profile, and returns the tracking figures. Tests use it for the controller's acceptance figures
(EE error, manipulability with and without the null-space term); the loop benchmark for the core's
step time.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from services.arm.core import ArmController, ArmGains, measurement_from_sim
from services.stats import median_p99
from sim.fidelity import FidelityProfile
from sim.physics import SimConfig, SimCore, SimState
from sim.robot import Robot
from sim.scenario import Scenario
from sim.trajectory import rotation_error


@dataclass
class LoopResult:
    """Figures of a closed-loop run (errors against the trajectory, measured by the sim)."""

    ticks: int
    pos_err_m: np.ndarray  # (ticks,) |p_ref(t) - p(t)|, world
    rot_err_rad: np.ndarray  # (ticks,)
    manipulability: np.ndarray  # (ticks,)
    step_us: np.ndarray  # (ticks,) arm core step time [µs], wall clock (includes preemption)
    step_cpu_us: np.ndarray = field(default_factory=lambda: np.zeros(0))  # the same in thread CPU time
    final_state: SimState | None = None
    torque_clamped_ticks: int = 0
    q_min: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (n,) per joint over the run
    q_max: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def summary(self) -> dict[str, float]:
        return {
            "ticks": self.ticks,
            "ee_pos_err_rms_m": float(np.sqrt(np.mean(self.pos_err_m**2))),
            "ee_pos_err_max_m": float(np.max(self.pos_err_m)),
            "ee_rot_err_rms_rad": float(np.sqrt(np.mean(self.rot_err_rad**2))),
            "ee_rot_err_max_rad": float(np.max(self.rot_err_rad)),
            "manipulability_mean": float(np.mean(self.manipulability)),
            "manipulability_min": float(np.min(self.manipulability)),
            **{f"arm_step_us_{name}": v for name, v in median_p99(self.step_us).items()},
            "torque_clamped_ticks": self.torque_clamped_ticks,
        }


def tracking_error(scenario: Scenario, state: SimState) -> tuple[float, float]:
    """(|p_ref - p| [m], rotation angle [rad]) of the sim's EE against the trajectory at the state's time."""
    smp = scenario.trajectory.sample(state.sim_time_ns * 1e-9)
    return (
        float(np.linalg.norm(smp.pos_m - state.ee_pos_m)),
        float(np.linalg.norm(rotation_error(smp.quat_wxyz, state.ee_quat_wxyz))),
    )


def run_closed_loop(
    scenario: Scenario,
    *,
    gains: ArmGains | None = None,
    duration_s: float | None = None,
    sim_config: SimConfig | None = None,
    profile: FidelityProfile | None = None,
    robot: Robot | None = None,
) -> LoopResult:
    """Run sim + arm cores in lockstep for `duration_s` of sim time (default: the scenario's), the sim under
    the fidelity `profile` (default ideal; its timing links are not modelled here: no delays). The arm
    reads what the sim's sensing measured, with the profile's `arm_compensation`; the errors are the truth's.
    `robot`: the one `scenario` was loaded for (sim.scenario.load_scenario; default the Panda on the Scout)."""
    cfg = sim_config or SimConfig()
    sim = SimCore(
        scenario.build_model(robot, timestep_s=cfg.timestep_s),
        scenario.base_start,
        scenario.q_start,
        cfg,
        profile=profile,
        tool=scenario.tool,
        robot=robot,
    )
    comp = profile.arm_compensation if profile is not None else None
    # the nominal model, not the plant's; the profile's compensation (off in ideal)
    arm = ArmController(scenario.trajectory, gains, robot, model=sim.nominal_model, compensation=comp)
    n = int(round((duration_s if duration_s is not None else scenario.duration_s) / cfg.timestep_s))
    pos_err, rot_err, manip, step_us, cpu_us = (np.empty(n) for _ in range(5))
    clamped = 0
    state = sim.state
    q_min, q_max = state.q.copy(), state.q.copy()
    for k in range(n):
        meas = measurement_from_sim(state)
        c0, t0 = time.thread_time_ns(), time.perf_counter()
        cmd = arm.step(meas)
        step_us[k] = (time.perf_counter() - t0) * 1e6
        cpu_us[k] = (time.thread_time_ns() - c0) * 1e-3
        clamped += cmd.clamped
        manip[k] = cmd.manipulability
        pos_err[k], rot_err[k] = tracking_error(scenario, state)
        base = scenario.base_profile.command(state.sim_time_ns * 1e-9)
        state = sim.step(cmd.tau, base)
        np.minimum(q_min, state.q, out=q_min)
        np.maximum(q_max, state.q, out=q_max)
    return LoopResult(n, pos_err, rot_err, manip, step_us, cpu_us, state, clamped, q_min, q_max)
