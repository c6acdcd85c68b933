"""A lockstep run's figures never depend on a wall-clock wait (issue #16): the same short run, once alone and
once beside four busy-loop processes, gives the same figures: every count, flag and fallback equal, every
float to 1e-9 relative (tests/figures.py FLOAT_LEVEL: a float-level difference was seen once, cause open)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from services.experiments.runner import RunSettings, run_experiment
from sim.robot import load_robot
from tests.figures import figure_differences, float_level

pytestmark = pytest.mark.slow

ROBOT = load_robot()
BUSY_LOOPS = 4
TIMING = ("solve_ms_median", "solve_ms_p99")  # wall-clock figures: the only ones allowed to differ


def _figures(planner: str, out: Path, map_path: Path) -> dict:
    res = run_experiment("linear", planner, out, RunSettings(duration_s=3.0, irm_map=map_path))
    return {k: v for k, v in res.figures.as_dict().items() if k not in TIMING}


# wholebody: its joint plan for MPC tick k steers the arm from k + P, so the state of k + P must not reach the
# arm before that plan (the sim publishes it only once the planner's command of tick k, sent after the plan,
# is in); the last state of a run is answered before any service stops (the arm would pause its task)
@pytest.mark.parametrize("planner", ["irm-grid", "wholebody"])
def test_a_lockstep_run_beside_busy_loops_gives_the_same_figures(planner, tmp_path, small_map_path):
    alone = _figures(planner, tmp_path / "alone", small_map_path)
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(BUSY_LOOPS)]
    try:
        loaded = _figures(planner, tmp_path / "loaded", small_map_path)
    finally:
        for p in loops:
            p.kill()
            p.wait()
    assert alone["completed"] and alone["success"]
    print("float-level differences:", float_level(alone, loaded))
    assert not figure_differences(alone, loaded), figure_differences(alone, loaded)
