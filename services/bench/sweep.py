"""The sweep's throughput: the in-process runner's real-time factor on one core, and runs per hour.

* `inproc_real_time_factor`: one in-process run (services/experiments/inproc.py) of `--duration-s` of the
  scenario with `--planner` under `--fidelity` (default realistic, what the sweeps run), in this process on one core (torch on one thread), after a short warm-up run
  that reads the IRM files (a sweep's worker reads them once): sim seconds / wall seconds of the whole run,
  figures included (target >= 10); `inproc_real_time_factor_cpu` the same on the process's CPU time (a
  shared machine's other work stretches the wall time, not the CPU time). The process is pinned to one
  core for the warm-up and the run (`inproc_core`; where the OS has no affinity, None): on a 2-vCPU VM an
  unpinned run that the scheduler moved between cores took ~40 % more CPU time in about half the
  processes (irm-grid: 8.3-9.5 against 10.7-12.8 unpinned; 9.3-12.7, 13 of 14 >= 10, pinned).
* `runs_per_hour`: `--jobs` runs (default: one per core) of the same length at once on local worker
  processes, as `irmpc sweep` spreads them; runs / wall time, scaled to an hour, for runs of that length,
  and `runs_per_hour_full_scenario` scaled to the scenario's own duration (wall time grows with sim time).
  With it, `sweep_20x3_estimate_s`: the wall time of 20 seeds x 3 planners of the full scenario.

The machine's load is reported beside the figures: other work on the cores lowers every one of them.
`--robot NAME|FILE` runs that robot (default the Panda on the Scout), reported as `robot`; an irm-* planner
then needs that robot's map (`irmpc irm build --robot R`, or --map).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from services.bench import add_robot_argument, bench_irm_files, bench_robot, bench_scenario
from services.experiments import sweep as sw
from services.experiments.inproc import run_inproc
from services.experiments.runner import PLANNERS, RunSettings, robot_arg
from sim.robot import Robot


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="linear", help="scenario (default linear)")
    add_robot_argument(parser)
    parser.add_argument("--planner", default="irm-grid", choices=PLANNERS, help="planner (default irm-grid)")
    parser.add_argument("--duration-s", type=float, default=5.0, help="sim time per run [s] (default 5)")
    parser.add_argument(
        "--fidelity",
        default="realistic",
        help="the sim's fidelity profile: ideal | realistic | FILE.toml (default realistic, as the sweeps)",
    )
    parser.add_argument("--jobs", type=int, default=0, help="parallel runs for runs_per_hour (0: every core)")
    parser.add_argument("--map", type=Path, default=None, help="voxel IRM file (default: the demo's)")
    parser.add_argument(
        "--weights", type=Path, default=None, help="learned IRM weights (default: the demo's)"
    )


def _settings(args: argparse.Namespace, robot: Robot) -> RunSettings:
    irm_map, weights = bench_irm_files(args, robot)
    return RunSettings(
        duration_s=args.duration_s,
        irm_map=irm_map,
        irm_weights=weights,
        fidelity=args.fidelity,
        robot=robot_arg(getattr(args, "robot", None)),
    )


def run(args: argparse.Namespace) -> dict:
    if not args.duration_s > 0:
        raise ValueError(f"--duration-s must be > 0, got {args.duration_s}")
    robot = bench_robot(args)
    # the scenario's own length; a scenario without this robot's start fails here, before any run
    full_s = bench_scenario(args.scenario, robot).duration_s
    settings = _settings(args, robot)
    torch.set_num_threads(1)
    load0 = os.getloadavg()[0]
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    core = min(cores) if cores else None
    if core is not None:
        os.sched_setaffinity(0, {core})  # one core, as the figure says (the pool below gets them all back)
    try:
        # warm-up: the IRM files read, first calls compiled (on the path the run takes)
        run_inproc(args.scenario, args.planner, replace(settings, duration_s=0.1), keep_messages=False)
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_inproc(args.scenario, args.planner, settings, keep_messages=False)
        wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    finally:
        if core is not None:
            os.sched_setaffinity(0, cores)
    rtf = res.sim_time_s / wall_s

    workers = args.jobs or sw.default_jobs()
    jobs = [sw.Job(args.scenario, args.planner, seed, settings) for seed in range(workers)]
    t1 = time.perf_counter()
    sw.run_local(jobs, workers)  # includes each worker's start-up and file reads, as a sweep pays them
    par_wall_s = time.perf_counter() - t1
    runs_per_hour = len(jobs) / par_wall_s * 3600.0
    per_run_full_s = par_wall_s / len(jobs) * (full_s / args.duration_s)
    return {
        "scenario": args.scenario,
        "planner": args.planner,
        "robot": robot.name,
        "duration_s": args.duration_s,
        "fidelity": settings.fidelity,
        "inproc_real_time_factor": rtf,
        "inproc_wall_s": wall_s,
        # on this process's CPU time: what the run costs, whatever else loads the cores
        "inproc_cpu_s": cpu_s,
        "inproc_real_time_factor_cpu": res.sim_time_s / cpu_s,
        "inproc_real_time_factor_target": 10.0,
        "inproc_core": core,
        "jobs": workers,
        "runs_per_hour": runs_per_hour,
        "runs_per_hour_full_scenario": 3600.0 / per_run_full_s,
        "sweep_20x3_estimate_s": 60 * per_run_full_s,
        "load_avg_1min_before": load0,
        "load_avg_1min_after": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
    }
