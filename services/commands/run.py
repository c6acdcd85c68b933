"""`irmpc run --scenario S --planner P`: one experiment, every service a process; metrics, recording, figure."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from services.experiments.artifacts import IrmArtifacts, choose_irm_artifacts, choose_robot_artifacts
from services.experiments.runner import (
    PLANNERS,
    REPLAY_FILE,
    SCENARIOS,
    RunResult,
    RunSettings,
    load_run_robot,
    run_experiment,
)

DEFAULT_OUT = Path("runs")


def add_run_settings(p: argparse.ArgumentParser) -> None:
    """Flags shared by `run`, `compare` and `demo`."""
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME|FILE",
        help="the robot: a shipped robot's NAME (`irmpc info --robots`) or a robot FILE.toml "
        "(default: the Panda on the Scout); the bus namespace is --namespace",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the run (lockstep runs repeat bit for bit)")
    p.add_argument("--duration-s", type=float, default=None, help="sim time [s] (default: the scenario's)")
    p.add_argument("--mpc-period-ticks", type=int, default=50, help="MPC period in 1 kHz ticks (50: 20 Hz)")
    p.add_argument("--map", type=Path, default=None, help="voxel IRM file (default: build/cached one)")
    p.add_argument("--weights", type=Path, default=None, help="learned IRM weights (default: train/cached)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: runs/)")
    p.add_argument("--no-rrd", action="store_true", help="write no run.rrd (the replay of run.mcap)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument(
        "--fidelity",
        default="ideal",
        help="the sim's fidelity profile: ideal (exact, default) | realistic | FILE.toml (sim/fidelity.py)",
    )
    p.add_argument(
        "--fidelity-off",
        default="",
        help="comma-separated components of the profile to switch off (friction, model_error, encoders, "
        "base, localization, timing): the ablation",
    )


def settings_from_args(
    args: argparse.Namespace, needs: set[str], prefer_built: bool = True
) -> tuple[RunSettings, IrmArtifacts]:
    """RunSettings, with the IRM files the planners in `needs` use (see choose_irm_artifacts), and those."""
    irm = needs & {"irm-grid", "irm-learned"}
    robot_spec = getattr(args, "robot", None)
    if robot_spec is None:
        files = choose_irm_artifacts(
            args.map,
            args.weights,
            # the MPC's in-process fallback and the IRM ratio of every run use the map when there is one
            need_map=bool(irm),
            need_weights="irm-learned" in needs,
            prefer_built=prefer_built,
        )
    else:
        files = choose_robot_artifacts(
            load_run_robot(robot_spec),
            args.map,
            args.weights,
            need_map=bool(irm),
            need_weights="irm-learned" in needs,
        )
    settings = RunSettings(
        seed=args.seed,
        duration_s=args.duration_s,
        mpc_period_ticks=args.mpc_period_ticks,
        irm_map=files.map_path if irm else args.map,
        irm_weights=files.weights_path,
        fidelity=args.fidelity,
        fidelity_off=tuple(c.strip() for c in args.fidelity_off.split(",") if c.strip()),
        robot=robot_spec,
    )
    return settings, files


def write_replay(args: argparse.Namespace, result: RunResult) -> Path | None:
    """`<out>/run.rrd`, the replay of the run's own run.mcap (unless --no-rrd: then none, the runner
    removed an older one), with the run's robot (--robot) drawn from its own URDF."""
    if args.no_rrd:
        return None
    from services.replay import replay

    rrd = result.out_dir / REPLAY_FILE
    replay(result.recording, rrd=rrd, robot=getattr(args, "robot", None))
    return rrd


def say_to(args: argparse.Namespace) -> Callable[[str], None]:
    """Where lines for people go: stdout, or stderr when stdout is JSON."""
    stream = sys.stderr if args.json else sys.stdout
    return lambda line: print(f"  {line}", file=stream, flush=True)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="one experiment: a scenario with a planner, all services as processes")
    p.add_argument("--scenario", default="linear", help=f"one of {', '.join(SCENARIOS)} or a .toml file")
    p.add_argument("--planner", default="irm-grid", choices=PLANNERS)
    add_run_settings(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    settings, files = settings_from_args(args, {args.planner})
    out = args.out / Path(args.scenario).stem / args.planner
    say = say_to(args)
    if args.planner.startswith("irm-"):
        say(files.describe())
    result = run_experiment(args.scenario, args.planner, out, settings, say=say)
    rrd = write_replay(args, result)
    f = result.figures
    if args.json:
        print(json.dumps(f.as_dict(), indent=2))
    else:
        print(
            f"{f.scenario} / {f.planner} ({f.fidelity}): EE RMS {f.ee_pos_rms_m * 1e6:.3f} µm (max {f.ee_pos_max_m * 1e6:.2f}),"
            f" manipulability mean {f.manip_mean:.4f} min {f.manip_min:.4f}, collisions {f.collisions},"
            f" success {f.success}; {f.ticks} ticks in {result.wall_s:.1f} s wall"
        )
        replay = f", {rrd}" if rrd else ""
        print(f"  files: {out}/metrics.json, {result.recording}{replay}, logs in {out}/logs/")
    return 0
