"""Per-seed runs of a scenario under a fidelity profile with extra MPC settings (docs/spray_error_budget.md,
"A planner change"): run_inproc per seed, as `irmpc sweep` runs them, the MPC given `--set` items on top of
what the profile hands it (services.experiments.runner.mpc_overrides); one JSON line per run: the figures
and the lever from the true base to the true EE in the base frame (every 100th tick).

PYTHONPATH=$PWD python docs/spray_planner_study.py --scenario spray --planners irm-grid --seeds 0,2 \
    [--fidelity F] [--set estimate.x=1 ...] --out FILE.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

import services.experiments.inproc as inproc
from services.experiments.runner import RunSettings

ART = Path("artifacts/irm")  # the demo map and network, as the README's runs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="spray")
    ap.add_argument("--planners", default="irm-grid")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--fidelity", default="realistic")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--duration-s", type=float, default=None)
    ap.add_argument("--out", required=True)
    ap.add_argument("--tag", default="")
    ap.add_argument("--fast", action="store_true", help="keep_messages=False: no lever figures")
    a = ap.parse_args()
    orig = inproc.mpc_overrides
    inproc.mpc_overrides = lambda s: [*orig(s), *a.set]
    seeds = [int(s) for s in a.seeds.split(",")]
    with open(a.out, "a") as f:
        for planner in a.planners.split(","):
            for seed in seeds:
                t0 = time.process_time()
                st = RunSettings(
                    seed=seed,
                    irm_map=ART / "demo-grid.npz",
                    irm_weights=ART / "demo-learned.safetensors",
                    fidelity=a.fidelity,
                    duration_s=a.duration_s,
                )
                res = inproc.run_inproc(a.scenario, planner, st, keep_messages=not a.fast)
                fig = res.figures
                lev = [(math.nan, math.nan)]
                for s in res.states[::100]:
                    T = s.T_world_ee_true
                    bx, by, byaw = s.base_x_true, s.base_y_true, s.base_yaw_true
                    dx, dy = T.x - bx, T.y - by
                    c, sn = math.cos(byaw), math.sin(byaw)
                    lev.append((c * dx + sn * dy, -sn * dx + c * dy))
                lev = np.array(lev[1:] if len(lev) > 1 else lev)
                row = {
                    "tag": a.tag,
                    "scenario": a.scenario,
                    "planner": planner,
                    "seed": seed,
                    "fidelity": a.fidelity,
                    "set": a.set,
                    "ee_rms_mm": 1e3 * fig.ee_pos_rms_m,
                    "ee_max_mm": 1e3 * fig.ee_pos_max_m,
                    "manip_mean": fig.manip_mean,
                    "manip_min": fig.manip_min,
                    "base_path_m": fig.base_path_m,
                    "collisions": fig.collisions,
                    "success": fig.success,
                    "completed": fig.completed,
                    "irm_ratio_mean": fig.irm_ratio_mean,
                    "irm_ratio_min": fig.irm_ratio_min,
                    "lever_x_mean": float(lev[:, 0].mean()),
                    "lever_x_min": float(lev[:, 0].min()),
                    "lever_x_max": float(lev[:, 0].max()),
                    "lever_y_mean": float(lev[:, 1].mean()),
                    "fallbacks": fig.plan_fallbacks,
                    "cpu_s": time.process_time() - t0,
                    "figures": fig.as_dict(),
                }
                f.write(json.dumps(row) + "\n")
                f.flush()
                print(
                    f"{a.tag} {planner} seed {seed}: {row['ee_rms_mm']:.3f} mm, max {row['ee_max_mm']:.1f}, "
                    f"manip {fig.manip_mean:.4f}/{fig.manip_min:.4f}, path {fig.base_path_m:.2f} m, "
                    f"lever x {row['lever_x_mean']:.2f} [{row['lever_x_min']:.2f},{row['lever_x_max']:.2f}] "
                    f"coll {fig.collisions} ok {fig.success} cpu {row['cpu_s']:.1f}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
