"""The Scout's odometry calibration drive under a fidelity profile: what `odometry_calibrated` assumes.

A robot is calibrated on its floor once, before its tasks: it drives a pattern (straight runs both ways and
turns on the spot) while the EKF of sim/estimator.py estimates the slip states (k_v, k_w, x_icr) from the
wheel odometry and the localization fixes, as in a task. This script runs that drive in the sim, with the
arm held at its home posture (a PD on the measured joints plus the nominal model's bias), and reports, per
seed, the filter's final slip estimate, its error against the plant's slip, and the filter's own 1σ.
Those σ are what a profile's `speed_scale_std`, `yaw_rate_scale_std`, `icr_x_std_m` mean with
`odometry_calibrated = true` (sim/fidelity/realistic.toml), and the errors say whether the filter is
consistent about them.

    PYTHONPATH=$PWD python docs/odometry_calibration.py --seeds 1000-1019 [--fidelity realistic] [--json F]

The seeds are the calibration drives' own (every stream of sim.fidelity.component_rng follows the seed):
a task's seeds (0-19 in the README) never share their draws.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from sim.fidelity import FidelityProfile, load_profile
from sim.kinematics import ArmDynamics
from sim.physics import SimConfig, SimCore
from sim.robot import load_robot

# (duration s, v m/s, omega rad/s): a straight run each way at the Scout's working speed and a turn on the
# spot each way, stops between (the velocity loop settles); the drive is a standstill and two rounds, 56 s,
# 7.2 m and 8 rad in all
ROUND = [
    (6.0, 0.3, 0.0),
    (2.0, 0.0, 0.0),
    (6.0, -0.3, 0.0),
    (2.0, 0.0, 0.0),
    (4.0, 0.0, 0.5),
    (2.0, 0.0, 0.0),
    (4.0, 0.0, -0.5),
]
PATTERN = [(2.0, 0.0, 0.0), *ROUND, (2.0, 0.0, 0.0), *ROUND]
KP, KD = 400.0, 40.0  # the arm's hold [1/s², 1/s]: it only has to keep the arm still while the base drives


def drive(profile: FidelityProfile, seed: int) -> dict:
    robot = load_robot()
    sim = SimCore(config=SimConfig(seed=seed), robot=robot, profile=profile)
    dyn = ArmDynamics(sim.nominal_model, robot)
    q0 = robot.q_home.copy()
    state = sim.state
    for dur_s, v, w in PATTERN:
        for _ in range(int(round(dur_s / sim.config.timestep_s))):
            m = state.meas if state.meas is not None else state
            q, qd = np.asarray(m.q), np.asarray(m.qd)
            qdd = KP * (q0 - q) - KD * qd
            tau = dyn.torque(q, qd, np.asarray(m.base_pose), None, qdd)
            state = sim.step(tau, (v, w))
    kf = sim._sensing._kf  # the run's filter, as the task's sensing runs it
    bd = sim.profile.base
    plant = np.array([1.0 - bd.longitudinal_slip, 1.0 / bd.yaw_expansion, bd.icr_x_m])
    est, sd = kf.x[3:6].copy(), np.sqrt(np.diag(kf.P)[3:6])
    return {
        "seed": seed,
        "estimate": est.tolist(),
        "error": (est - plant).tolist(),
        "sigma": sd.tolist(),
        "plant": plant.tolist(),
        "contacts": int(state.contacts),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1000-1019", help="A-B or a comma list (default 1000-1019)")
    ap.add_argument("--fidelity", default="realistic")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if "-" in args.seeds:
        a, b = (int(x) for x in args.seeds.split("-"))
        seeds = list(range(a, b + 1))
    else:
        seeds = [int(x) for x in args.seeds.split(",")]
    profile = load_profile(args.fidelity)
    # the drive itself starts uncalibrated: the priors of an uncalibrated robot
    profile = replace(profile, localization=replace(profile.localization, odometry_calibrated=False))
    rows = [drive(profile, s) for s in tqdm(seeds, desc="calibration drives", unit="drive")]
    err, sig = np.array([r["error"] for r in rows]), np.array([r["sigma"] for r in rows])
    names = ("k_v", "k_w", "x_icr_m")
    summary = {
        n: {
            "error_rms": float(np.sqrt(np.mean(err[:, i] ** 2))),
            "sigma_mean": float(sig[:, i].mean()),
            "normalized_error_rms": float(np.sqrt(np.mean((err[:, i] / sig[:, i]) ** 2))),
        }
        for i, n in enumerate(names)
    }
    for n, s in summary.items():
        print(
            f"{n:8s} error RMS {s['error_rms']:.5f}  filter sigma {s['sigma_mean']:.5f}  "
            f"RMS of error/sigma {s['normalized_error_rms']:.2f}  (over {len(rows)} drives)"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"fidelity": args.fidelity, "pattern": PATTERN, "drives": rows, "summary": summary},
                f,
                indent=1,
            )
    if any(r["contacts"] for r in rows):
        print("warning: some drives ended with contacts")


if __name__ == "__main__":
    main()
