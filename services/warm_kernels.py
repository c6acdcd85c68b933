"""Compile the numba kernels of the per-tick path into their on-disk cache: `python -m services.warm_kernels`.

The kernels (sim/tick_kernels.py, sim/kinematics_jit.py, services/arm/law_jit.py, irm_model/grid_kernel.py,
services/planning/...) are compiled on first use and cached beside their sources (`@njit(cache=True)`).
Compiling all of them costs about 30 s of CPU. A process that meets them cold pays that before its first
tick: in a distributed run, every service at once, on a machine where the others wait 30 s for them
(`make test` and `make demo` on a new machine failed so). `make test` and `make demo` run this first; a
robot computer can run it once after an install (the cache is reused until a kernel's source changes).

It runs the paths that reach every kernel: in-process runs of a fraction of a second, ideal and
realistic, with the irm-grid MPC (on a small map built here: the kernels' types do not depend on its
size) and the whole-body planner. A kernel that only a rare branch reaches (the arm's damped,
near-singular step) still compiles when it is first met.
"""

from __future__ import annotations

import math
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    import torch

    from irm_model.grid import GridMap
    from irm_model.sampling import BuildConfig, build_grid
    from irm_model.storage import save_grid
    from services.experiments.inproc import run_inproc
    from services.experiments.runner import RunSettings
    from sim.robot import load_robot

    t0 = time.process_time()
    torch.set_num_threads(1)
    robot = load_robot()
    with tempfile.TemporaryDirectory(prefix="irmpc-warm-") as tmp:
        cfg = BuildConfig(
            samples=100_000, seed=0, angle_res_rad=math.pi / 4, azimuth_bins=16, compile=False, progress=False
        )
        path = Path(tmp) / "grid.npz"
        save_grid(GridMap.from_build(build_grid(cfg, robot), robot.model_hash), path)
        for scenario, planner, fidelity in (
            ("linear", "irm-grid", "realistic"),
            ("linear", "irm-grid", "ideal"),
            ("spray", "irm-grid", "realistic"),
            ("linear", "wholebody", "realistic"),
        ):
            run_inproc(
                scenario,
                planner,
                RunSettings(duration_s=0.11, fidelity=fidelity, irm_map=path),
                keep_messages=False,
            )
    print(f"irmpc: numba kernels compiled and cached ({time.process_time() - t0:.1f} s CPU)", file=sys.stderr)


if __name__ == "__main__":
    main()
