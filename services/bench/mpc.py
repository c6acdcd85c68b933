"""MPC tick figures: IRM query, linearization and QP solve per tick (median, p99), closed loop on `linear`.

The core (`services.mpc.MpcCore`) runs synchronously against an ideal unicycle plant (20 substeps a tick)
on the linear scenario; the IRM is queried in-process through `BackendIrm` (score and gradient at the
predicted poses, the Gaussian-weighted centroid on a local lattice), so `irm_ms` is that backend's cost,
not a bus round trip. `--irm auto` uses the voxel grid (the map at irm_model.grid.DEFAULT_MAP_PATH, or a
small one built on the spot) and falls back to the analytic field, saying which in `irm_source`.
Every solved QP's KKT residuals are checked, and a sample of them is re-solved by a second solver
(qpsolvers, e.g. quadprog) for the largest difference. The first ticks of each run (solver set-up,
cold caches) are reported apart and left out of the percentiles.

As the service does, the IRM is asked about the core's nominal poses (`MpcCore.nominal`) before each step.
Lossy links: `--drop-irm 0.2` (seeded by `--drop-seed`) or `--drop-every k` leaves answers out (the core
falls back: last map, then `--fallback-grid`, then hold); `--drop-stall-ms` makes each missing answer cost
that long with the base running its last command (a query waiting out its timeout); `--cmd-delay 1` plans
from the state predicted one period ahead, as the service. `base_path_m`, `yaw_travel_rad` and the score
ratio show how gently it degrades.

`--robot NAME|FILE` runs that robot (default the Panda on the Scout), reported as `robot`: its base's
model (an omni base's plant is the holonomic one), its start in the scenario, and its own map: the one
`irmpc irm build --robot R` wrote (irm_model.grid.default_map_path) when there is one, else a small one
built here, as for the Panda without its map.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from services.bench import add_robot_argument, bench_robot, bench_scenario
from services.mpc.config import MpcConfig
from services.mpc.core import BaseState, MpcCore
from services.mpc.obstacles import ObstacleMap
from services.planning import dynamics as dyn
from services.planning.horizon import EeHorizon
from services.planning.irm_guide import AnalyticIrm, BackendIrm
from services.planning.qp import solve_qpsolvers

TARGETS_MS = {"qp_p99": 0.5, "tick_p99": 5.0}
WARMUP_TICKS = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--irm", choices=("auto", "grid", "analytic", "learned"), default="auto", help="IRM backend"
    )
    parser.add_argument("--ticks", type=int, default=0, help="ticks per run (default: the whole scenario)")
    parser.add_argument("--runs", type=int, default=2, help="closed-loop runs (the core reset between)")
    parser.add_argument("--n-steps", type=int, default=20, help="horizon N")
    parser.add_argument("--formulation", choices=("dense", "sparse", "auto"), default=None)
    parser.add_argument("--config", default=None, help="MPC config file (default deploy/mpc.toml)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="TABLE.KEY=VALUE", help="config override"
    )
    parser.add_argument(
        "--grid-samples", type=int, default=300_000, help="samples of a grid built on the spot"
    )
    parser.add_argument("--scenario", default="linear")
    add_robot_argument(parser)
    parser.add_argument(
        "--drop-irm",
        type=float,
        default=0.0,
        metavar="FRACTION",
        help="drop this fraction of IRM answers (seeded): the core gets none, as the service on a timeout",
    )
    parser.add_argument("--drop-every", type=int, default=0, help="drop every k-th IRM answer instead")
    parser.add_argument(
        "--cmd-delay",
        type=int,
        choices=(0, 1),
        default=0,
        help="periods a command takes to apply (1: the core plans from the state predicted under the last one, as the service)",
    )
    parser.add_argument(
        "--drop-stall-ms",
        type=float,
        default=0.0,
        help="wall time a missing answer costs (its query timeout): the base runs the last command meanwhile",
    )
    parser.add_argument("--drop-seed", type=int, default=0, help="seed of the dropped answers")
    parser.add_argument(
        "--fallback-grid",
        action="store_true",
        help="give the core an in-process grid fallback IRM (the service's --fallback-map)",
    )


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan"), "mean": float("nan")}
    return {
        "median": round(float(np.median(a)), 4),
        "p99": round(float(np.percentile(a, 99)), 4),
        "max": round(float(a.max()), 4),
        "mean": round(float(a.mean()), 4),
    }


def _drops(ticks: int, fraction: float, every: int, seed: int) -> np.ndarray:
    """(ticks,) bool: the ticks whose IRM answer is missing (every k-th, else a seeded random fraction)."""
    if every > 0:
        return (np.arange(ticks) % every) == every - 1
    if fraction <= 0:
        return np.zeros(ticks, dtype=bool)
    return np.random.default_rng(seed).random(ticks) < fraction


def _backend(kind: str, robot: object, samples: int) -> tuple[object, str]:
    """(backend, description) for `kind`; auto tries the grid first."""
    if kind == "learned":
        from irm_model.learned import LearnedBackend

        return LearnedBackend(None, robot), "learned: default weights"
    if kind in ("auto", "grid"):
        try:
            from irm_model.grid import GridBackend, GridMap, default_map_path

            map_path = default_map_path(robot)  # the Panda's: DEFAULT_MAP_PATH; another's: its own build
            if map_path.is_file():
                return GridBackend.from_file(map_path, robot), f"grid: {map_path.name}"
            from irm_model.sampling import BuildConfig, build_grid

            t0 = time.perf_counter()
            cfg = BuildConfig(
                samples=samples,
                angle_res_rad=math.pi / 4,
                azimuth_bins=32,
                device="cpu",
                compile=False,
                progress=False,
            )
            result = build_grid(cfg, robot)
            backend = GridBackend(GridMap.from_build(result, robot.model_hash), robot)
            return backend, (
                f"grid: built here, {samples} samples, 5 cm, π/4, 32 azimuth bins, {time.perf_counter() - t0:.1f} s"
            )
        except Exception as exc:  # noqa: BLE001 - any failure to get a grid means the analytic field
            if kind == "grid":
                raise
            reason = f"{type(exc).__name__}: {exc}"
    else:
        reason = "asked for"
    return AnalyticIrm(robot.T_base_armbase, robot.model_hash), f"analytic (smooth stand-in; grid: {reason})"


def _base_state(t_ns: int, x: np.ndarray, u: np.ndarray, plant: dyn.BaseModel) -> BaseState:
    """The measured base: pose x (3,) and the input u it runs, (v, ω) on a unicycle, (vx, vy, ω) on omni."""
    if not plant.holonomic:
        return BaseState(t_ns, *x, *u)
    v_mps, vy_mps, omega_radps = plant.twist_from_input(u)
    return BaseState(t_ns, *x, v_mps=v_mps, omega_radps=omega_radps, vy_mps=vy_mps)


def run(args: argparse.Namespace) -> dict:
    robot = bench_robot(args)
    scenario = bench_scenario(args.scenario, robot)
    overrides = [f"horizon.n_steps={args.n_steps}", *args.set]
    if args.formulation:
        overrides.append(f'solver.formulation="{args.formulation}"')
    cfg = MpcConfig.load(args.config, overrides)
    backend, source = _backend(args.irm, robot, args.grid_samples)
    irm = BackendIrm.from_config(backend, cfg.irm)
    fallback_irm = None
    if args.fallback_grid:  # the service's --fallback-map: the grid, whatever answers the queries
        grid = backend if backend.name == "grid" else _backend("grid", robot, args.grid_samples)[0]
        fallback_irm = BackendIrm.from_config(grid, cfg.irm)
    obstacles = ObstacleMap.from_scenario(scenario.obstacles).merged(
        ObstacleMap.from_records(cfg.obstacles.map)
    )
    dt_s, dt_ns = cfg.horizon.dt_s, int(round(cfg.horizon.dt_s * 1e9))
    ticks = args.ticks or int(round(scenario.duration_s / dt_s))
    n_ee = cfg.horizon.n_steps + 10
    ee_cache: dict[int, np.ndarray] = {}

    def ee_at(t_ns: int) -> EeHorizon:
        times = t_ns + dt_ns * np.arange(n_ee, dtype=np.int64)
        T = [ee_cache.setdefault(int(t), scenario.trajectory.sample_world_T(t * 1e-9)) for t in times]
        return EeHorizon(times, np.stack(T))

    timing: dict[str, list[float]] = {"tick": [], "irm": [], "linearize": [], "qp": []}
    first: list[float] = []
    iters: list[int] = []
    statuses: dict[str, int] = {}
    fallbacks: dict[str, int] = {}
    kkt = {"primal": 0.0, "dual": 0.0, "complementarity": 0.0}
    ratios: list[float] = []
    clearance = math.inf
    sampled = []
    from irm_model.backend import BaseGrid

    path_m: list[float] = []
    yaw_travel_rad: list[float] = []
    for _ in range(args.runs):
        core = MpcCore(cfg, robot.base, robot.model_hash, obstacles=obstacles, fallback_irm=fallback_irm)
        drops = _drops(ticks, args.drop_irm, args.drop_every, args.drop_seed)
        plant = core.model  # the base's model: the unicycle's step, or the omni base's
        x, u = scenario.base_start.copy(), np.zeros(plant.nu)
        path_m.append(0.0)
        yaw_travel_rad.append(0.0)
        t_ns, i = 0, 0
        while t_ns < ticks * dt_ns:
            ee = ee_at(t_ns)
            state = _base_state(t_ns, x, u, plant)
            if args.cmd_delay:  # as MpcCore.predicted: the base when this command takes effect
                state = _base_state(t_ns + dt_ns, plant.step(x, u, dt_s), u, plant)
            answer = None
            if not drops[i]:  # as the service: the IRM is asked about the core's nominal poses before step()
                times, _, x_nom = core.nominal(state)
                answer = irm(ee.at(times), x_nom, state.stamp_ns, dt_ns)
            plan = core.step(state, ee, answer)
            if i < WARMUP_TICKS:
                first.append(plan.timing_ms["tick"])
            else:
                for k in timing:
                    timing[k].append(plan.timing_ms[k])
            iters.append(plan.iterations)
            statuses[plan.status] = statuses.get(plan.status, 0) + 1
            if plan.fallback:
                fallbacks[plan.fallback_name] = fallbacks.get(plan.fallback_name, 0) + 1
            if plan.ok and plan.solution is not None:
                for k, v in plan.solution.kkt_residuals().items():
                    kkt[k] = max(kkt[k], v)
                if i % 25 == 0:
                    sampled.append(plan.solution)
            if i % 10 == 0:
                best = backend.slice(ee.T_world_ee[0], BaseGrid.around(x[0], x[1], 2.0, 0.05, 16)).max()
                if best > 0:
                    ratios.append(float(backend.score(ee.T_world_ee[:1], x[None])[0] / best))
            if not obstacles.empty:
                clearance = min(clearance, float(core.clearance_m(x[None])[0]))
            u_next = plan.cmd
            # a missing answer that waited out its timeout: the base runs the last command meanwhile
            stall_s = args.drop_stall_ms * 1e-3 if drops[i] else 0.0
            for u_run, run_s in (
                (u if stall_s else u_next, stall_s),
                (u if args.cmd_delay else u_next, dt_s),
            ):
                x_before = x
                for _ in range(20):
                    x = plant.step(x, u_run, run_s / 20)
                # the speed: |v| on a unicycle, |(vx, vy)| on an omni base
                speed = float(np.hypot(u_run[0], u_run[1])) if plant.holonomic else abs(float(u_run[0]))
                path_m[-1] += speed * run_s
                yaw_travel_rad[-1] += abs(float(dyn.wrap_angle(x[2] - x_before[2])))
            u = u_next
            t_ns += dt_ns + int(round(stall_s * 1e9))
            i += 1

    cross: dict[str, object] = {"solver": None, "max_abs_diff": None, "qps": 0}
    try:
        import qpsolvers  # optional (the test extra)

        others = [s for s in qpsolvers.available_solvers if s != "proxqp"]
        if others:
            diffs = [float(np.max(np.abs(solve_qpsolvers(s.problem, others[0]).x - s.x))) for s in sampled]
            cross = {"solver": others[0], "max_abs_diff": max(diffs) if diffs else None, "qps": len(diffs)}
    except ImportError:
        pass

    tick, qp = _stats(timing["tick"]), _stats(timing["qp"])
    return {
        "irm_source": source,
        "scenario": args.scenario,
        "robot": robot.name,
        "plant": f"ideal {dyn.base_model(robot.base.kind).name}, 20 substeps a tick",
        "n_steps": cfg.horizon.n_steps,
        "dt_s": dt_s,
        "formulation": "sparse" if cfg.use_sparse else "dense",
        "solver": "proxqp sparse" if cfg.use_sparse else "proxqp dense PrimalDualLDLT, warm start",
        "eps_abs": cfg.solver.eps_abs,
        "ticks": len(timing["tick"]),
        "runs": args.runs,
        "cpu_count": os.cpu_count(),
        "tick_ms": tick,
        "qp_ms": qp,
        "irm_ms": _stats(timing["irm"]),
        "linearize_ms": _stats(timing["linearize"]),
        "mpc_only_ms": _stats([t - r for t, r in zip(timing["tick"], timing["irm"], strict=True)]),
        "first_ticks_ms": _stats(first),
        "iterations": {"median": float(np.median(iters)), "max": int(max(iters))},
        "rate_hz_at_tick_p99": round(1e3 / tick["p99"], 1) if tick["p99"] > 0 else None,
        "statuses": statuses,
        "fallbacks": fallbacks,
        "kkt_max": kkt,
        "crosscheck": cross,
        "score_ratio_mean": round(float(np.mean(ratios)), 4) if ratios else None,
        "score_ratio_min": round(float(np.min(ratios)), 4) if ratios else None,
        "drop_irm": {
            "fraction": args.drop_irm,
            "every": args.drop_every,
            "seed": args.drop_seed,
            "stall_ms": args.drop_stall_ms,
        },
        "base_path_m": [round(v, 3) for v in path_m],
        "yaw_travel_rad": [round(v, 3) for v in yaw_travel_rad],
        "min_clearance_m": None if math.isinf(clearance) else round(clearance, 4),
        "targets_ms": TARGETS_MS,
        "meets_targets": {
            "qp_p99": qp["p99"] < TARGETS_MS["qp_p99"],
            "tick_p99": tick["p99"] < TARGETS_MS["tick_p99"],
        },
    }
