"""`irmpc sweep --scenario S --planners P,... --fidelity NAME --seeds N`: N paired seeds per planner, each
run in-process (services/experiments/inproc.py) on every core (or `--ray ADDRESS`); means with bootstrap
intervals, paired differences against `wholebody` with Wilcoxon p-values (services/experiments/sweep.py);
`sweep.json`, `sweep.md`, Fig. 2 (`fig2.png`) and Fig. 3 (`fig3.png`) under `--out`."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from tqdm import tqdm

from services.errors import ServicesError
from services.experiments import sweep as sw
from services.experiments.artifacts import choose_robot_artifacts, ensure_irm_artifacts
from services.experiments.render import fig3
from services.experiments.runner import (
    SCENARIOS,
    RunSettings,
    check_base_kind,
    load_run_robot,
    robot_arg,
)
from sim.errors import SimError
from sim.fidelity import PROFILES, load_profile, parse_off
from sim.scenario import load_scenario

DEFAULT_OUT = Path("runs") / "sweeps"


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="many paired seeds per planner, in-process: means, intervals, tests")
    p.add_argument("--scenario", default="linear", help=f"one of {', '.join(SCENARIOS)} or a .toml file")
    p.add_argument("--planners", default="irm-grid,irm-learned,wholebody", help="comma-separated planners")
    p.add_argument(
        "--fidelity", default="ideal", help=f"the sim's fidelity profile: {' | '.join(PROFILES)} | FILE.toml"
    )
    p.add_argument(
        "--fidelity-off",
        default="",
        help="comma-separated components of the profile to switch off (ablation)",
    )
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME|FILE",
        help="the robot: a shipped robot's NAME or a robot FILE.toml (default: the Panda on the Scout; "
        "Fig. 3 draws the Panda only, so another robot's sweep has none)",
    )
    p.add_argument("--seeds", default="20", help="a count N (seeds 0..N-1) or a list 0,3,7")
    p.add_argument(
        "--duration-s", type=float, default=None, help="sim time per run [s] (default: the scenario's)"
    )
    p.add_argument("--mpc-period-ticks", type=int, default=50, help="MPC period in 1 kHz ticks (50: 20 Hz)")
    p.add_argument("--map", type=Path, default=None, help="voxel IRM file (default: build/cached one)")
    p.add_argument("--weights", type=Path, default=None, help="learned IRM weights (default: train/cached)")
    p.add_argument("--jobs", type=int, default=0, help="local worker processes (0: every core)")
    p.add_argument(
        "--ray", default=None, metavar="ADDRESS", help="run on a Ray cluster: auto, local or host:port"
    )
    p.add_argument("--no-fig3", action="store_true", help="skip the rendered configurations (Fig. 3)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: runs/sweeps/)")
    p.add_argument("--json", action="store_true", help="print only the statistics as JSON on stdout")
    p.set_defaults(func=run)
    return p


def check_fidelity(name: str, off: tuple[str, ...] = ()) -> str:
    """The profile's name, or ServicesError naming the field and what is valid (sim/fidelity.py)."""
    try:
        load_profile(name, off)
    except SimError as exc:
        raise ServicesError(f"--fidelity: {exc}") from None
    return name


def plan_sweep(args: argparse.Namespace) -> tuple[list[str], list[int], RunSettings, float]:
    """Everything checked before anything runs: (planners, seeds, settings, duration)."""
    planners = sw.parse_planners(args.planners)
    seeds = sw.parse_seeds(args.seeds)
    try:
        off = parse_off(args.fidelity_off)
    except SimError as exc:
        raise ServicesError(f"--fidelity-off: {exc}") from None
    check_fidelity(args.fidelity, off)
    if args.jobs < 0:
        raise ServicesError(f"--jobs must be >= 0 (0: every core), got {args.jobs}")
    if args.duration_s is not None and not args.duration_s > 0:
        raise ServicesError(f"--duration-s must be > 0, got {args.duration_s}")
    irm_map, weights = args.map, args.weights
    needs = set(planners)
    if args.robot is None:
        scenario = load_scenario(args.scenario)  # a clear error for an unknown one
        if needs & {"irm-grid", "irm-learned"} and (
            irm_map is None or ("irm-learned" in needs and weights is None)
        ):
            built_map, built_weights = ensure_irm_artifacts(need_weights="irm-learned" in needs)
            irm_map, weights = irm_map or built_map, weights or built_weights
    else:
        robot = load_run_robot(args.robot)
        for planner in planners:
            check_base_kind(robot, planner)
        scenario = load_scenario(args.scenario, robot)
        files = choose_robot_artifacts(
            robot,
            irm_map,
            weights,
            need_map=bool(needs & {"irm-grid", "irm-learned"}),
            need_weights="irm-learned" in needs,
        )
        irm_map, weights = files.map_path, files.weights_path
    settings = RunSettings(
        duration_s=args.duration_s,
        mpc_period_ticks=args.mpc_period_ticks,
        irm_map=irm_map,
        irm_weights=weights,
        fidelity=args.fidelity,
        fidelity_off=off,
        robot=robot_arg(args.robot),
    )
    duration_s = args.duration_s if args.duration_s is not None else scenario.duration_s
    return planners, seeds, settings, duration_s


def run(args: argparse.Namespace) -> int:
    planners, seeds, settings, duration_s = plan_sweep(args)
    jobs = sw.make_jobs(args.scenario, planners, seeds, settings, duration_s)
    workers = args.jobs or sw.default_jobs()
    t0 = time.perf_counter()
    with tqdm(total=len(jobs), desc="sweep", unit="run", file=sys.stderr) as bar:
        if args.ray:
            results = sw.run_ray(jobs, args.ray, progress=bar.update)
        else:
            results = sw.run_local(jobs, min(workers, len(jobs)), progress=bar.update)
    wall_s = time.perf_counter() - t0
    # Fig. 3 renders the Panda's model: another robot's sweep has none
    out = write_outputs(
        args, planners, seeds, results, wall_s, fig3_too=not args.no_fig3 and args.robot is None
    )
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print((args.out / Path(args.scenario).stem / "sweep.md").read_text())
        print(f"{len(jobs)} runs in {wall_s:.0f} s; files in {args.out / Path(args.scenario).stem}/")
    return 0


def write_outputs(
    args: argparse.Namespace,
    planners: list[str],
    seeds: list[int],
    results: list[sw.JobResult],
    wall_s: float,
    fig3_too: bool = True,
) -> dict:
    """sweep.json, sweep.md, fig2.png and (fig3_too) fig3.png; returns the JSON."""
    folder = args.out / Path(args.scenario).stem
    folder.mkdir(parents=True, exist_ok=True)
    summary = sw.summarize(results, planners, seeds)
    claim = sw.claims(summary)
    out = {
        "scenario": args.scenario,
        "fidelity": args.fidelity,
        "fidelity_off": list(parse_off(args.fidelity_off)),
        "seeds": seeds,
        "planners": summary["planners"],
        "paired": summary["paired"],
        "claims": claim,
        "baseline": sw.BASELINE,
        "runs": len(results),
        "wall_s": wall_s,
    }
    (folder / "sweep.json").write_text(json.dumps(out, indent=2) + "\n")
    (folder / "sweep.md").write_text(sw.markdown(summary, claim, out))
    (folder / "runs.json").write_text(json.dumps([r.figures for r in results], indent=1) + "\n")
    sw.fig2(results, planners, folder / "fig2.png")
    if fig3_too:
        configs = {r.planner: {int(k): v for k, v in r.qpos.items()} for r in results if r.qpos}
        if configs:
            fig3(args.scenario, configs, folder / "fig3.png")
    return out
