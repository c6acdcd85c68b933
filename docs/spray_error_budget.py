"""The error budget of one spray run under `realistic` (docs/spray_error_budget.md): the base estimate's
error against the EKF's own σ, its effect at the EE, and the arm's tracking in its own (estimated) frame.

PYTHONPATH=$PWD python docs/spray_error_budget.py --seeds 0,2 [--off localization] [--fidelity F] [--out DIR]

Per state (every 10th tick): e = p_ee_true − p_ref (the metric), d = p_ee_true − FK(q_true, base_est) (what
the estimate's error moves the EE by: the lever of its yaw plus its position), c = FK(q_true, base_est) −
p_ref (the arm's error in the frame it believes in), e = d + c. σ_ee = sqrt(J P Jᵀ) with J = ∂p_ee/∂(x, y, yaw)
at the estimate: what the EKF believes the EE error from the base to be.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from services.experiments.inproc import run_inproc
from services.experiments.runner import RunSettings
from services.sim.core import true_base_pose, true_q
from sim import sensing
from sim.kinematics import ArmKinematics
from sim.robot import load_robot
from sim.scenario import load_scenario

ART = Path("artifacts/irm")  # demo-grid.npz and demo-learned.safetensors (--artifacts)
EVERY = 10  # ticks between the states the budget uses


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def budget(
    seed: int,
    planner: str,
    off: tuple[str, ...],
    fidelity: str = "realistic",
    art: Path = ART,
    scenario: str = "spray",
) -> tuple:
    P_of_tick: list[np.ndarray] = []  # the EKF's covariance after each tick
    odo: list[list[float]] = []  # per tick: wheel v, ω, the true pose, the estimate, its slip states
    orig = sensing.Sensing._estimate_base_kalman

    def spy(
        self: sensing.Sensing, tick: int, truth: sensing.TrueBase, wheel_v: float, wheel_w: float
    ) -> tuple:
        out = orig(self, tick, truth, wheel_v, wheel_w)
        P_of_tick.append(self._kf.P[:3, :3].copy())
        odo.append([tick, wheel_v, wheel_w, *truth.pose, *self._kf.x])
        return out

    sensing.Sensing._estimate_base_kalman = spy
    try:
        settings = RunSettings(
            seed=seed, irm_map=art / "demo-grid.npz", irm_weights=art / "demo-learned.safetensors",
            fidelity=fidelity, fidelity_off=off,
        )  # fmt: skip
        res = run_inproc(scenario, planner, settings)
    finally:
        sensing.Sensing._estimate_base_kalman = orig
    states = res.states
    # no pauses in a lockstep run: the task time is the sim time
    t_task = [st.header.sim_time_ns * 1e-9 for st in states]
    kin = ArmKinematics(load_robot())
    sc = load_scenario(scenario)
    rows = []
    for i in range(0, len(states), EVERY):
        s = states[i]
        ref = np.array(sc.trajectory.sample_lists(t_task[i])[0])
        T = s.T_world_ee_true
        p_true = np.array([T.x, T.y, T.z])
        est = np.array([s.base_x, s.base_y, s.base_yaw])
        tru = np.array(true_base_pose(s))
        p_at_est = kin.T_world_ee(true_q(s), tuple(est))[:3, 3]
        d = p_true - p_at_est
        c = p_at_est - ref
        lever = p_at_est[:2] - est[:2]  # base centre to EE, world xy [m]
        J = np.array([[1.0, 0.0, -lever[1]], [0.0, 1.0, lever[0]]])  # ∂p_ee_xy/∂(x, y, yaw)
        P = P_of_tick[s.tick] if P_of_tick and s.tick < len(P_of_tick) else np.zeros((3, 3))
        yaw_err = float(np.remainder(est[2] - tru[2] + np.pi, 2 * np.pi) - np.pi)
        rows.append([
            s.tick, *(p_true - ref), *d, *c, *(est[:2] - tru[:2]), yaw_err, float(np.linalg.norm(lever)),
            float(np.trace(J @ P @ J.T)), P[0, 0] + P[1, 1], P[2, 2], *lever,
        ])  # fmt: skip
    a = np.array(rows)
    e, d, c = a[:, 1:4], a[:, 4:7], a[:, 7:10]
    pos_err, yaw_err, lever = a[:, 10:12], a[:, 12], a[:, 13]
    out = {
        "seed": seed, "planner": planner, "off": list(off),
        "ee_rms_mm": res.figures.ee_pos_rms_m * 1e3,
        "ee_rms_sampled_mm": _rms(np.linalg.norm(e, axis=1)) * 1e3,
        "est_at_ee_rms_mm": _rms(np.linalg.norm(d, axis=1)) * 1e3,
        "arm_own_rms_mm": _rms(np.linalg.norm(c, axis=1)) * 1e3,
        "d_dot_c_mean_mm2": float(np.mean(np.sum(d * c, axis=1))) * 1e6,
        "base_pos_err_rms_mm": _rms(np.linalg.norm(pos_err, axis=1)) * 1e3,
        "base_yaw_err_rms_mrad": _rms(yaw_err) * 1e3,
        "yaw_times_lever_rms_mm": _rms(yaw_err * lever) * 1e3,
        "lever_mean_m": float(lever.mean()),
        "ekf_sigma_ee_mm": float(np.sqrt(np.mean(a[:, 14]))) * 1e3,
        "ekf_sigma_pos_mm": float(np.sqrt(np.mean(a[:, 15]))) * 1e3,
        "ekf_sigma_yaw_mrad": float(np.sqrt(np.mean(a[:, 16]))) * 1e3,
        "success": res.figures.success,
        "collisions": res.figures.collisions,
        "wall_s": res.wall_s,
    }  # fmt: skip
    return out, a, np.array(odo)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--planner", default="irm-grid")
    ap.add_argument("--off", default="")
    ap.add_argument("--out", default="/tmp/spray_budget")
    ap.add_argument("--tag", default="main")
    ap.add_argument("--fidelity", default="realistic")
    ap.add_argument("--artifacts", type=Path, default=ART)
    ap.add_argument("--scenario", default="spray")
    args = ap.parse_args()
    off = tuple(x for x in args.off.split(",") if x)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    for seed in (int(x) for x in args.seeds.split(",")):
        row, a, odo = budget(seed, args.planner, off, args.fidelity, args.artifacts, args.scenario)
        row["tag"] = args.tag
        name = f"{args.tag}_{args.planner}_s{seed}" + (f"_off-{'-'.join(off)}" if off else "")
        np.save(out_dir / f"{name}.npy", a)
        np.save(out_dir / f"{name}_odo.npy", odo)
        with open(out_dir / "rows.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
