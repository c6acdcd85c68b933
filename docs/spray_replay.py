"""Replay a run's base estimate offline (docs/spray_error_budget.md): the recorded wheel speeds and true
poses of docs/spray_error_budget.py's `*_odo.npy`, the same fix draws (component_rng(seed, "localization")),
through a filter; the estimate's error at the EE to first order, lever l = the reference EE − the true base:
δp_ee = δp_base + δyaw ẑ × l. The base path does not depend on the estimate here (open loop): a filter is
compared on the same odometry and fixes, which the closed loop changes only by its feedback."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np

from sim.estimator import BaseKalman, KalmanParams
from sim.fidelity import Localization, component_rng, load_profile
from sim.scenario import load_scenario
from sim.sensing import kalman_params

DT_S = 0.001


def replay(
    odo: np.ndarray,
    seed: int,
    make_filter: Callable[[Localization], BaseKalman] | None = None,
    fix_scale: float = 1.0,
    **loc_changes: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(per-tick estimate error (n, 3), at-EE error (n, 2), P (n, 3, 3), lever (n, 2)) of a filter on a
    run's odometry. make_filter(localization) -> a BaseKalman (default: the profile's). fix_scale: the fixes'
    noise times this, the filter's R unchanged (0: exact fixes, the odometry's own error). loc_changes: a
    what-if sensing (fix_period_s, fix_noise_xy_m, ...), the filter's R following it."""
    loc = dataclasses.replace(load_profile("realistic", ()).localization, **loc_changes)
    kf = make_filter(loc) if make_filter else BaseKalman(kalman_params(loc))
    rng = component_rng(seed, "localization")
    fix_ticks = int(round(loc.fix_period_s / DT_S))
    sigma = np.array([loc.fix_noise_xy_m, loc.fix_noise_xy_m, loc.fix_noise_yaw_rad])
    sc = load_scenario("spray")
    n = len(odo)
    err = np.empty((n, 3))
    Ps = np.empty((n, 3, 3))
    for i, (tick, wv, ww, tx, ty, tyaw, *_) in enumerate(odo):
        tick = int(tick)
        truth = np.array([tx, ty, tyaw])
        if tick == 0:
            kf.reset(truth)
        else:
            kf.predict(wv * DT_S, ww * DT_S)
            if tick % fix_ticks == 0:
                fix = truth + fix_scale * sigma * rng.standard_normal(3)
                fix[2] = math.remainder(fix[2], 2.0 * math.pi)
                kf.update(fix, loc.fix_noise_xy_m, loc.fix_noise_yaw_rad)
        err[i] = kf.pose - truth
        Ps[i] = kf.P[:3, :3]
    t = odo[:, 0] * DT_S
    ref = np.array([sc.trajectory.sample_lists(tt)[0][:2] for tt in t])
    lever = ref - odo[:, 3:5]
    at_ee = err[:, :2] + err[:, 2:3] * np.stack([-lever[:, 1], lever[:, 0]], axis=1)
    return err, at_ee, Ps, lever


def rms(x: np.ndarray) -> float:
    """RMS of the norms of the rows of x (n, k) [its unit]."""
    return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))


class _Calibrated(BaseKalman):
    """What-if (not a method): the slip states start at the plant's constants, as if calibrated before."""

    def __init__(self, params: KalmanParams, slip: tuple[float, float, float]) -> None:
        super().__init__(params)
        self._slip0 = slip

    def reset(self, pose: np.ndarray) -> None:
        super().reset(pose)
        self.x[3:] = self._slip0


def what_ifs() -> dict:
    """The filters and sensings of the report's what-if columns (none of them a legitimate change)."""
    zero_q = dict(
        long_var_m2_per_m=0.0, lat_var_m2_per_m=0.0, yaw_var_rad2_per_rad=0.0, yaw_var_rad2_per_m=0.0,
        speed_scale_var_per_m=0.0, yaw_rate_scale_var_per_rad=0.0, icr_x_var_m2_per_rad=0.0,
    )  # fmt: skip
    tight = dict(speed_scale_std=1e-3, yaw_rate_scale_std=1e-3, icr_x_std_m=1e-3)
    base = load_profile("realistic", ()).base
    slip = (1.0 - base.longitudinal_slip, 1.0 / base.yaw_expansion, base.icr_x_m)

    def kf(**kw: float) -> Callable[[Localization], BaseKalman]:
        return lambda loc: BaseKalman(kalman_params(loc)._replace(**kw))

    def calibrated(**kw: float) -> Callable[[Localization], BaseKalman]:
        return lambda loc: _Calibrated(kalman_params(loc)._replace(**tight, **kw), slip)

    return {
        "Q=0 (the sim's plant)": (kf(**zero_q), {}),
        "slip known at start": (calibrated(), {}),
        "Q=0 + slip known": (calibrated(**zero_q), {}),
        "fixes 20 Hz": (None, {"fix_period_s": 0.05}),
        "fixes 1 cm": (None, {"fix_noise_xy_m": 0.01}),
    }


def main() -> None:
    """Print the what-if table (markdown) for the seeds on the command line: at-EE RMS [mm] per column."""
    import sys

    src = sys.argv[1]
    seeds = [int(s) for s in sys.argv[2].split(",")]
    cols = what_ifs()
    print("| seed | main (replay) | lever x = 0 | " + " | ".join(cols) + " |")
    print("|---" * (3 + len(cols)) + "|")
    for seed in seeds:
        odo = np.load(f"{src}/main_irm-grid_s{seed}_odo.npy")
        err, at_ee, _, lever = replay(odo, seed)
        side = np.stack([-lever[:, 1], np.zeros(len(lever))], axis=1)  # ẑ × (0, l_y)
        vals = [rms(at_ee), rms(err[:, :2] + err[:, 2:3] * side)]
        for make, loc in cols.values():
            vals.append(rms(replay(odo, seed, make, **loc)[1]))
        print(f"| {seed} | " + " | ".join(f"{v * 1e3:.2f}" for v in vals) + " |", flush=True)


if __name__ == "__main__":
    main()
