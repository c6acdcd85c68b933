"""The whole pipeline (sim, arm, irm, mpc, recorder as processes) in lockstep: real-time factor.

`--robot NAME|FILE` runs that robot (every process gets the flag; default the Panda on the Scout), reported
as `robot`; an irm-* planner then needs that robot's map (`irmpc irm build --robot R`, or --map).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from services.bench import add_robot_argument, bench_irm_files, bench_robot, bench_scenario
from services.experiments.runner import PLANNERS, RunSettings, robot_arg, run_experiment


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="linear")
    add_robot_argument(parser)
    parser.add_argument("--planner", default="irm-grid", choices=PLANNERS)
    parser.add_argument("--duration-s", type=float, default=10.0, help="sim time of the run [s]")
    parser.add_argument(
        "--map", type=Path, default=None, help="voxel IRM (default: the demo's, built if missing)"
    )
    parser.add_argument("--weights", type=Path, default=None, help="learned IRM weights (irm-learned)")
    parser.add_argument(
        "--out", type=Path, default=None, help="keep the run here (default: a temporary folder)"
    )


def run(args: argparse.Namespace) -> dict:
    robot = bench_robot(args)
    bench_scenario(args.scenario, robot)  # without this robot's start: a clear error, before any process
    irm_map, weights = bench_irm_files(args, robot)
    settings = RunSettings(
        duration_s=args.duration_s, irm_map=irm_map, irm_weights=weights, robot=robot_arg(args.robot)
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        result = run_experiment(args.scenario, args.planner, out, settings)
    sim = result.sim_summary
    return {
        "scenario": args.scenario,
        "planner": args.planner,
        "robot": robot.name,
        "sim_time_s": sim.get("sim_time_s"),
        "lockstep_wall_s": sim.get("wall_s"),
        "lockstep_ticks_per_s": sim.get("ticks_per_s"),
        "real_time_factor": (sim.get("sim_time_s", 0.0) / sim["wall_s"]) if sim.get("wall_s") else 0.0,
        "run_wall_s_with_startup": result.wall_s,
        "lockstep_timeouts": sim.get("counters", {}).get("lockstep_timeouts"),
        "ee_pos_rms_m": result.figures.ee_pos_rms_m,
        "mpc_solve_ms_median": result.figures.solve_ms_median,
        "processes": [
            "sim",
            "arm",
            "recorder",
            *(["irm", "mpc"] if args.planner.startswith("irm-") else ["planner"]),
        ],
    }
