"""The learned IRM against the grid: held-out voxels, IK on random base poses, size and speed.

The learned backend's verdict is P(reachable) > τ, τ = its `reach_threshold` (`learned_threshold` in the
output): calibrated at training time on IK pairs of their own seed (irm_model.calibrate), or 0.5 for
weights trained before calibration (then `notes` says so). The grid's verdict is score > 0.

* Held-out voxels: the voxel centres of the test split of the dataset the weights were trained on, drawn
  again from the map with the data config stored in the weights (same map + same seed = same split).
  Reachability F1 (the net says reachable where P > τ; `f1_at_half`: the same at 0.5), score MAE on the
  reachable voxels (see irm_model.metrics.evaluate_samples; it does not depend on τ);
  `held_out.all_kinds`: the same with the jittered poses included.
* IK agreement (`ik_agreement`): the grid issue's protocol (`ik_pairs`: two fixed EE poses, 1000 base
  poses each, uniform in a 1.5 m disc around the EE, IK as truth). A backend agrees on a pair when it calls
  it reachable exactly when IK does (grid: score > 0; learned: P > τ; `learned_at_half`: the net at 0.5,
  for reference). `ik_agreement_near_boundary`: a harder set (`ik_pairs_near_boundary`): EE poses of
  random joint angles asked from perturbed base poses.
* Size: file bytes of both; speed: batch query throughput, slice time, score + gradient of a horizon.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from irm_model.backend import BaseGrid, IrmBackend, T_armbase_ee
from irm_model.dataset import DatasetConfig, make_dataset
from irm_model.errors import IrmError
from irm_model.ik import IkConfig, IkSolver
from irm_model.learned import DEFAULT_REACH_THRESHOLD, LearnedBackend
from irm_model.metrics import classification_metrics, evaluate_samples
from sim.batch_kinematics import BatchKinematics
from sim.robot import Robot, load_robot, make_transform

SLICE_GRID = dict(size_m=3.0, resolution_m=0.05, nyaw=16)  # the grid backend's slice figure: 57 600 poses
HORIZON_STEPS = 30


@dataclass(frozen=True)
class IkPairs:
    T_world_ee: np.ndarray  # (n, 4, 4)
    base_xy_yaw: np.ndarray  # (n, 3)
    ik_reachable: np.ndarray  # (n,) bool
    case: np.ndarray  # (n,) str: which EE pose / protocol the pair comes from


# The grid issue's acceptance protocol (tests/irm_model/test_ik_agreement.py): fixed EE poses in the world
# (x, y, z [m], roll, pitch, yaw [rad]), base poses uniform in a disc of 1.5 m around the EE's (x, y),
# yaw uniform; IK with 16 seeds, 150 iterations, 1 cm and 0.05 rad.
IK_EE_POSES: dict[str, tuple[float, ...]] = {
    "down": (1.0, 0.5, 0.8, math.pi, 0.0, 0.3),  # a table-height pick, gripper down
    "forward": (0.5, -0.2, 1.0, 0.0, math.pi / 2, 0.0),  # reaching forward at shoulder height
}
IK_DISC_RADIUS_M = 1.5
IK_RNG_SEED = 20260101
IK_SOLVER_SEED = 5


def _ik_solver(robot: Robot, device: str) -> IkSolver:
    return IkSolver(
        robot, IkConfig(n_seeds=16, max_iters=150, tol_pos_m=0.01, tol_rot_rad=0.05), device=device
    )


def ik_pairs(
    n: int = 1000,
    robot: Robot | None = None,
    device: str = "cpu",
    rng_seed: int = IK_RNG_SEED,
    solver_seed: int = IK_SOLVER_SEED,
) -> IkPairs:
    """`n` base poses per EE pose of IK_EE_POSES (the grid issue's protocol) and whether IK reaches them.

    The eval uses the default seeds; irm_model.calibrate draws its own set with other ones."""
    robot = robot or load_robot()
    Ts, bs, oks, cases = [], [], [], []
    for name, ee in IK_EE_POSES.items():
        T = make_transform(np.array(ee[:3]), np.array(ee[3:]))
        rng = np.random.default_rng(rng_seed)
        rad = IK_DISC_RADIUS_M * np.sqrt(rng.uniform(0, 1, n))
        ang = rng.uniform(-np.pi, np.pi, n)
        b = np.column_stack(
            (ee[0] + rad * np.cos(ang), ee[1] + rad * np.sin(ang), rng.uniform(-np.pi, np.pi, n))
        )
        Tn = np.broadcast_to(T, (n, 4, 4)).copy()
        targets = T_armbase_ee(robot.T_base_armbase, Tn, b)
        oks.append(_ik_solver(robot, device).solve(targets, seed=solver_seed).success)
        Ts.append(Tn)
        bs.append(b)
        cases.append(np.full(n, name))
    return IkPairs(np.concatenate(Ts), np.concatenate(bs), np.concatenate(oks), np.concatenate(cases))


def ik_pairs_near_boundary(
    n: int = 1000,
    seed: int = 0,
    robot: Robot | None = None,
    perturb_xy_m: float = 0.3,
    perturb_yaw_rad: float = 0.6,
    device: str = "cpu",
) -> IkPairs:
    """A harder protocol: EE poses the arm reaches at uniform random joint angles from a random base pose
    b0, asked of a base pose perturbed from b0 (σ = perturb_xy_m, perturb_yaw_rad): about half the pairs
    are reachable, most near the boundary, with every kind of EE orientation."""
    robot = robot or load_robot()
    rng = np.random.default_rng(seed)
    kin = BatchKinematics(robot, dtype=torch.float64)
    q = rng.uniform(robot.q_lower, robot.q_upper, size=(n, robot.n_joints))
    R, p = kin.fk(torch.as_tensor(q))
    T_ae = np.tile(np.eye(4), (n, 1, 1))
    T_ae[:, :3, :3], T_ae[:, :3, 3] = R.numpy(), p.numpy()
    b0 = np.stack((rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(-math.pi, math.pi, n)), axis=1)
    c, s = np.cos(b0[:, 2]), np.sin(b0[:, 2])
    T_wb = np.tile(np.eye(4), (n, 1, 1))
    T_wb[:, 0, 0], T_wb[:, 0, 1], T_wb[:, 1, 0], T_wb[:, 1, 1] = c, -s, s, c
    T_wb[:, 0, 3], T_wb[:, 1, 3] = b0[:, 0], b0[:, 1]
    T_we = T_wb @ robot.T_base_armbase @ T_ae
    b = b0 + rng.normal(size=(n, 3)) * np.array([perturb_xy_m, perturb_xy_m, perturb_yaw_rad])
    targets = T_armbase_ee(robot.T_base_armbase, T_we, b)
    ok = _ik_solver(robot, device).solve(targets, seed=seed).success
    return IkPairs(T_we, b, ok, np.full(n, "near_boundary"))


def says_reachable(backend: IrmBackend, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
    """A backend's reachability verdict (IrmBackend.says_reachable): P > τ (its reach_threshold) for the
    network, score > 0 for the grid."""
    return backend.says_reachable(T_world_ee, base_xy_yaw)


def ik_agreement(backends: dict[str, IrmBackend], pairs: IkPairs) -> dict:
    """Per backend: `<name>` the agreement with IK (the fraction of pairs where the backend's verdict is
    IK's), `<name>_ik_in_reachable` (of the pairs it calls reachable, the fraction IK reaches: the grid
    issue asks >= 0.95), `<name>_ik_in_unreachable` (of the others: <= 0.05) and `<name>_f1`; per case too."""
    out: dict = {"n": int(len(pairs.ik_reachable)), "ik_reachable_fraction": float(pairs.ik_reachable.mean())}
    verdicts = {
        name: says_reachable(be, pairs.T_world_ee, pairs.base_xy_yaw) for name, be in backends.items()
    }

    def figures(mask: np.ndarray) -> dict:
        ik = pairs.ik_reachable[mask]
        d: dict = {"n": int(mask.sum()), "ik_reachable_fraction": float(ik.mean()) if mask.any() else 0.0}
        for name, v in verdicts.items():
            v = v[mask]
            d[name] = float(np.mean(v == ik)) if mask.any() else 0.0
            d[f"{name}_ik_in_reachable"] = float(ik[v].mean()) if v.any() else 1.0
            d[f"{name}_ik_in_unreachable"] = float(ik[~v].mean()) if (~v).any() else 0.0
            d[f"{name}_f1"] = classification_metrics(v, ik)["f1"]
        return d

    out.update(figures(np.ones(len(pairs.ik_reachable), bool)))
    cases = list(dict.fromkeys(pairs.case.tolist()))
    if len(cases) > 1:
        out["by_case"] = {c: figures(pairs.case == c) for c in cases}
    return out


def grid_ik_agreement(
    grid_backend: IrmBackend, robot: Robot, n: int = 1000, seed: int = 0, device: str = "cpu"
) -> dict:
    """The map alone against IK, for any robot: `fixed_ee` (the grid issue's protocol, `ik_pairs`) and
    `near_boundary` (`ik_pairs_near_boundary`, EE poses of the robot's own random joint angles), each with
    `grid_ik_in_reachable` (the issue asks >= 0.95) and `grid_ik_in_unreachable` (<= 0.05)."""
    backends = {"grid": grid_backend}
    return {
        "fixed_ee": ik_agreement(backends, ik_pairs(n, robot=robot, device=device)),
        "near_boundary": ik_agreement(
            backends, ik_pairs_near_boundary(n, seed=seed, robot=robot, device=device)
        ),
    }


def _best_of(fn, reps: int) -> float:  # noqa: ANN001
    fn()
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _median_of(fn, reps: int) -> float:  # noqa: ANN001
    fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def speed_figures(backend: IrmBackend, *, seed: int = 0, batch: int = 10_000, reps: int = 5) -> dict:
    """slice_ms (3 m × 3 m × 16 yaws at 5 cm, one EE pose), queries_per_s (score of `batch` pairs) and
    horizon_grad_ms (score + gradient of a 30-step horizon, median) for one backend."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # pointing down
    T[:3, 3] = (1.0, 0.0, 0.6)
    grid = BaseGrid.around(0.0, 0.0, **SLICE_GRID)
    slice_s = _best_of(lambda: backend.slice(T, grid), reps)
    Tb = np.broadcast_to(T, (batch, 4, 4)).copy()
    Tb[:, :3, 3] += rng.normal(scale=0.1, size=(batch, 3))
    bb = np.stack((rng.uniform(0, 1.0, batch), rng.uniform(-0.5, 0.5, batch), rng.uniform(-1, 1, batch)), 1)
    q_s = _best_of(lambda: backend.score(Tb, bb), reps)
    Th, bh = Tb[:HORIZON_STEPS].copy(), bb[:HORIZON_STEPS].copy()
    h_s = _median_of(lambda: backend.score_and_grad(Th, bh), 50 * reps)
    return {
        "slice_ms": 1e3 * slice_s,
        "slice_poses": grid.nx * grid.ny * grid.nyaw,
        "queries_per_s": batch / q_s,
        "horizon_grad_ms": 1e3 * h_s,
        "horizon_steps": HORIZON_STEPS,
        "torch_threads": torch.get_num_threads(),
    }


def held_out(grid_map: object, learned: LearnedBackend) -> dict:
    """The network against the map on the test split of the dataset the weights were trained on."""
    data = (learned.info.train_config or {}).get("data")
    if not data:
        raise IrmError(
            f"{learned.info.path or 'the net'} has no data config in its metadata: cannot redraw its test split"
        )
    trained_on = (learned.info.train_config or {}).get("map", {})
    map_meta = getattr(grid_map, "meta", {}) or {}
    for key in ("samples", "seed", "n_cells_occupied"):
        if key in trained_on and key in map_meta and trained_on[key] != map_meta[key]:
            raise IrmError(
                f"the weights were trained on another map ({key} {trained_on[key]} vs {map_meta[key]}): "
                "retrain, or evaluate against the map they were trained on"
            )
    dataset = make_dataset(grid_map, DatasetConfig(**data))
    tau = learned.reach_threshold
    out = evaluate_samples(learned.net, dataset.test.centres(), learned.device, threshold=tau)
    out["all_kinds"] = evaluate_samples(learned.net, dataset.test, learned.device, threshold=tau)
    return out


def threshold_notes(learned: LearnedBackend, seed: int) -> list[str]:
    """What the eval should say about the learned backend's threshold: uncalibrated weights, or an eval
    seed that is the calibration's (then the near-boundary pairs are the calibration's own)."""
    info = learned.info
    notes = []
    if learned.threshold_given:
        notes.append(
            f"the learned verdict uses the threshold given, P > {learned.reach_threshold:g} (the weights' own: "
            f"{info.reach_threshold:g}, {'calibrated' if info.threshold_calibrated else 'default'})"
        )
    elif not info.threshold_calibrated:
        notes.append(
            f"{info.path or 'the net'} has no calibrated reach_threshold (trained before calibration): "
            f"the learned verdict uses P > {learned.reach_threshold:g}; retrain with `irmpc irm train`"
        )
    cal_seed = (info.calibration or {}).get("seed")
    if cal_seed is not None and int(cal_seed) in (int(seed), IK_RNG_SEED):
        notes.append(
            f"warning: the eval seed {seed} meets the calibration seed {cal_seed}: the threshold was chosen "
            "on these pairs; evaluate with another --seed"
        )
    return notes


def evaluate(
    grid_backend: IrmBackend,
    learned: LearnedBackend,
    *,
    ik_n: int = 1000,
    seed: int = 0,
    device: str = "cpu",
    speed: bool = True,
) -> dict:
    """Every figure of `irmpc irm eval` (the JSON keys: f1, score_mae, ik_agreement.{learned,grid}, ...)."""
    grid_map = grid_backend.map
    t0 = time.perf_counter()
    ho = held_out(grid_map, learned)
    t_ho = time.perf_counter() - t0
    pairs = ik_pairs(ik_n, robot=learned.robot, device=device)
    hard = ik_pairs_near_boundary(ik_n, seed=seed, robot=learned.robot, device=device)
    t_ik = time.perf_counter() - t0 - t_ho
    grid_bytes = int(getattr(grid_map, "meta", {}).get("file_bytes", 0))
    backends: dict[str, IrmBackend] = {"learned": learned, "grid": grid_backend}
    if learned.reach_threshold != DEFAULT_REACH_THRESHOLD:  # the net at 0.5 too, for reference
        backends["learned_at_half"] = LearnedBackend(
            learned.net, robot=learned.robot, device=learned.device, reach_threshold=DEFAULT_REACH_THRESHOLD
        )
    out = {
        "f1": ho["f1"],
        "f1_at_half": ho.get("at_half", ho)["f1"],
        "score_mae": ho["score_mae"],
        "learned_threshold": learned.reach_threshold,
        "learned_threshold_calibrated": learned.info.threshold_calibrated and not learned.threshold_given,
        "calibration": learned.info.calibration,
        "notes": threshold_notes(learned, seed),
        "held_out": ho,
        "ik_agreement": ik_agreement(backends, pairs),
        "ik_agreement_near_boundary": ik_agreement(backends, hard),
        "size": {
            "learned_file_bytes": learned.file_bytes(),
            "grid_file_bytes": grid_bytes,
            "ratio": grid_bytes / learned.file_bytes() if learned.file_bytes() else None,
        },
        "time_s": {"held_out": t_ho, "ik": t_ik},
    }
    if speed:
        out["speed"] = {
            "learned": speed_figures(learned, seed=seed),
            "grid": speed_figures(grid_backend, seed=seed),
        }
    return out
