"""The learned backend's figures for `irmpc bench irm` (the `learned` section of services/bench/irm.py).

    from services.bench.irm_learned import learned_figures
    result["learned"] = learned_figures(grid_backend, args=args)

Keys: `slice_ms`, `queries_per_s`, `grad_queries_per_s`, `file_bytes`, `load_s` measured exactly as the
grid section measures them (services.bench.backend_figures, when `args` is given; else
irm_model.evaluate.speed_figures), and on top `horizon_grad_ms`: the median time of score + exact gradient
of a 30-step horizon (what the MPC asks each iteration), with `horizon_grad_ms_grid` the grid's on the
same horizon, side by side. Timed with one torch thread (`torch_threads`), as the irm service runs.
When the weights cannot be loaded the dict holds only `error` (the reason), and the bench still runs.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from irm_model.backend import IrmBackend
from irm_model.errors import IrmError
from services.bench.backend_figures import backend_figures
from sim.robot import Robot

HORIZON_STEPS = 30
HORIZON_REPEATS = 300


def horizon_grad_ms(backend: IrmBackend, steps: int = HORIZON_STEPS, repeats: int = HORIZON_REPEATS) -> float:
    """Median time [ms] of `score_and_grad` on a horizon of `steps` EE poses along a line (pointing down)
    with base poses following it 0.7 m behind."""
    T = np.tile(np.eye(4), (steps, 1, 1))
    T[:, :3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:, 0, 3] = np.linspace(0.7, 1.7, steps)
    T[:, 2, 3] = 0.6
    b = np.zeros((steps, 3))
    b[:, 0] = T[:, 0, 3] - 0.7
    backend.score_and_grad(T, b)  # warm-up
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        backend.score_and_grad(T, b)
        times[i] = time.perf_counter() - t0
    return 1e3 * float(np.median(times))


def learned_figures(
    grid_backend: IrmBackend | None = None,
    *,
    weights_path: str | Path | None = None,
    device: str = "cpu",
    seed: int = 0,
    args: argparse.Namespace | None = None,
    threads: int = 1,
    robot: Robot | None = None,
) -> dict:
    """Speed and size of the learned backend (see the module docstring); `robot`: the one the weights are
    for (default: the grid backend's, else the Panda on the Scout), whose network is the default file."""
    import torch

    from irm_model.evaluate import speed_figures
    from irm_model.learned import LearnedBackend, default_weights_path

    robot = robot or getattr(grid_backend, "robot", None)
    path = Path(weights_path or default_weights_path(robot))
    try:
        learned = LearnedBackend(path, robot=robot, device=device)
    except IrmError as exc:
        return {"error": str(exc)}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if args is not None:
            out = backend_figures(lambda: LearnedBackend(path, robot=robot, device=device), path, args)
        else:
            out = speed_figures(learned, seed=seed)
            out["file_bytes"] = learned.file_bytes()
            out["file"] = str(path)
        out["horizon_grad_ms"] = horizon_grad_ms(learned)
        out["horizon_steps"] = HORIZON_STEPS
        if grid_backend is not None:
            out["horizon_grad_ms_grid"] = horizon_grad_ms(grid_backend)
            grid_bytes = int(
                getattr(getattr(grid_backend, "map", None), "meta", {}).get("file_bytes", 0) or 0
            )
            if grid_bytes:
                out["grid_file_bytes_ratio"] = grid_bytes / out["file_bytes"]
        out["torch_threads"] = torch.get_num_threads()
    finally:
        torch.set_num_threads(threads_before)
    out["device"] = str(learned.device)
    out["n_parameters"] = learned.net.n_parameters()
    metrics = learned.info.metrics.get("test", {})
    if metrics:
        out["trained_f1"] = metrics.get("f1")
        out["trained_score_mae"] = metrics.get("score_mae")
    return out


def bench_section(args: argparse.Namespace, ctx: dict) -> dict:
    """services.bench.irm.BACKEND_SECTIONS["learned"]: the figures above for the robot's default weights
    (or `args.weights`), next to the grid of the map the grid section timed (ctx["map"], else `args.map`)
    when it exists; ctx["robot_arg"]: the robot (None: the default)."""
    from irm_model.grid import GridBackend

    grid = None
    robot = ctx.get("robot_arg")
    map_path = ctx.get("map", getattr(args, "map", None))
    if map_path is not None and Path(map_path).is_file():
        try:
            grid = GridBackend.from_file(map_path, robot)
        except IrmError:
            grid = None
    return learned_figures(grid, weights_path=getattr(args, "weights", None), args=args, robot=robot)
