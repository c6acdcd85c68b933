"""Compile the numba kernels of the per-tick path into their on-disk cache: `python -m services.warm_kernels`.

The kernels (sim/tick_kernels.py, sim/kinematics_jit.py, services/arm/law_jit.py, irm_model/grid_kernel.py,
services/planning/...) are compiled on first use and cached beside their sources (`@njit(cache=True)`).
Compiling all of them costs about 30 s of CPU. A process that meets them cold pays that before its first
tick: in a distributed run, every service at once, on a machine where the others wait 30 s for them
(`make test` and `make demo` on a new machine failed so). `make test` and `make demo` run this first; a
robot computer can run it once after an install (the cache is reused until a kernel's source changes).

It runs the paths that reach every kernel: in-process runs of a fraction of a second, ideal and
realistic, with the irm-grid MPC (on a small map built here: the kernels' types do not depend on its
size) and the whole-body planner, and the arm's rare damped branch (`law_jit.arm_finish`, ~1.5 s of CPU
to compile) on a step at a singular configuration, with and without the realistic profile's observer:
met cold in the middle of a run, it stalled the arm's answer for that long.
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
    _warm_damped_step()
    print(f"irmpc: numba kernels compiled and cached ({time.process_time() - t0:.1f} s CPU)", file=sys.stderr)


def _warm_damped_step() -> None:
    """One arm step at the Panda's stretched singularity (every wrist axis in line: H ~ 4e-4), which takes
    the damped least-squares branch, with the ideal and the realistic profile's controller."""
    import numpy as np

    from services.arm.core import ArmController, ArmMeasurement
    from services.arm.service import ArmSettings
    from services.settings import load_robot_setting
    from sim.scenario import load_scenario

    for fidelity in ("ideal", "realistic"):
        s = ArmSettings(scenario="linear", fidelity=fidelity)
        robot = load_robot_setting(s.robot)
        controller = ArmController(
            load_scenario(s.scenario, robot).trajectory, s.gains(), robot=robot, compensation=s.compensation()
        )
        q = np.array([0.0, 0.0, 0.0, -0.0698, 0.0, 0.0, 0.0])  # q4 at its stretched limit
        tau_applied = np.zeros(7)
        controller.step(ArmMeasurement(0, 0, np.zeros(3), 0.0, 0.0, q, np.zeros(7), tau_applied=tau_applied))


if __name__ == "__main__":
    main()
