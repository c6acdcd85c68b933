"""`irmpc demo`: the main job — the paper's linear-path experiment, every service a process, recorded.

It compares `irm-learned` and `irm-grid` (this project) with the `wholebody` baseline on the `linear`
scenario (the paper's simulation 1): sim, arm, irm, mpc (or the planner) and the recorder are separate
processes over a loopback Zenoh bus, in lockstep. On a fresh machine it first builds a small voxel IRM and
trains a small network on it (cached under artifacts/irm/ for later runs). It prints the table and where
the files are: per run `metrics.json`, `run.mcap` (every message, schemas embedded) and `run.rrd` (Rerun),
and for the comparison `table.md`, `table.csv`, `compare.json` and `compare.png` (the paper's Fig. 2).
Then the same planners on the realistic robot (`--fidelity realistic`: friction, model error, encoders,
the base's velocity loop and slip, localization, late commands), the same seed, run in-process (the same
cores in the same lockstep order, tests/services/test_inproc.py): `realistic.md`, in millimetres.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from services.commands.compare import compare
from services.commands.run import add_run_settings

DEMO_PLANNERS = ("irm-learned", "irm-grid", "wholebody")
IDEAL, REALISTIC = "ideal", "realistic"  # the demo's two robots (sim/fidelity/)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "demo", help="the main job: the paper's linear-path comparison, all services as processes"
    )
    p.add_argument(
        "--scenario", default="linear", help="scenario (default: linear, the paper's simulation 1)"
    )
    p.add_argument("--planners", default=",".join(DEMO_PLANNERS), help="comma-separated planners to compare")
    add_run_settings(p)
    p.set_defaults(func=run, demo_artifacts=True)
    return p


def realistic(args: argparse.Namespace, planners: list[str], folder: Path) -> list:
    """The same comparison on the realistic robot (sim/fidelity/realistic.toml: friction, model error,
    encoders, the base's loop and slip, localization, late commands), the demo's seed, each run in this
    process (services/experiments/inproc.py: the same cores in the same lockstep order as the processes,
    equal to them to 1e-9, tests/services/test_inproc.py). Writes `realistic.md`; returns the figures."""
    from services.commands.run import settings_from_args
    from services.experiments.inproc import run_inproc
    from services.experiments.report import markdown_table

    settings, _ = settings_from_args(args, set(planners), prefer_built=not args.demo_artifacts)
    settings = replace(settings, fidelity=REALISTIC, fidelity_off=())
    figures = []
    for i, planner in enumerate(planners, 1):
        print(
            f"[{i}/{len(planners)}] {args.scenario} / {planner}, realistic, in-process ...", file=sys.stderr
        )
        res = run_inproc(args.scenario, planner, settings, keep_messages=False)
        f = res.figures
        print(
            f"      EE RMS {f.ee_pos_rms_m * 1e3:.3f} mm, manipulability mean {f.manip_mean:.4f}"
            f" min {f.manip_min:.4f}, success {f.success} ({res.wall_s:.0f} s wall)",
            file=sys.stderr,
            flush=True,
        )
        figures.append(f)
    (folder / "realistic.md").write_text(markdown_table(figures, millimetres=True))
    return figures


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    planners = [p for p in args.planners.split(",") if p]
    out, folder = compare(args, planners)
    if args.fidelity == IDEAL and not args.fidelity_off and not args.json:
        realistic(args, planners, folder)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print()
    print(f"ideal robot (the controller's own model; seed {args.seed}, every service a process):")
    print((folder / "table.md").read_text())
    if (folder / "realistic.md").exists() and args.fidelity == IDEAL:
        print(f"realistic robot (sim/fidelity/realistic.toml; seed {args.seed}, in-process lockstep):")
        print((folder / "realistic.md").read_text())
        print("  over many seeds, with intervals: irmpc sweep --fidelity realistic --seeds 20 (README)")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s. Files:")
    print(f"  comparison  {folder}/table.md, table.csv, compare.json, compare.png, realistic.md")
    for p in planners:
        print(f"  {p:12s} {folder / p}/metrics.json, run.mcap, run.rrd (rerun {folder / p}/run.rrd)")
    print(f"  replay a recording in Rerun: irmpc replay {folder / planners[0]}/run.mcap")
    return 0
