"""The in-process runner equals the distributed lockstep run (real processes on a real Zenoh bus, the
recording read back) figure for figure, and a changed delay shows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.experiments.inproc import run_inproc
from services.experiments.runner import RunSettings, run_experiment
from sim.robot import load_robot
from tests.figures import figure_differences

ROBOT = load_robot()
DURATION_S = 2.0
SEED = 3  # under realistic the seed draws the model error, the noise and the late commands
FIDELITIES = ("ideal", "realistic")
# wall-clock figures: the solver's time differs between any two runs
WALL_CLOCK = {"solve_ms_median", "solve_ms_p99"}


def _settings(map_path: Path, **kw) -> RunSettings:
    return RunSettings(seed=SEED, duration_s=DURATION_S, irm_map=map_path, **kw)


@pytest.fixture(scope="module")
def distributed(tmp_path_factory, small_map_path) -> dict[tuple[str, str], dict]:
    """metrics.json of the distributed lockstep run of each planner, under each fidelity profile."""
    out = {}
    for fidelity in FIDELITIES:
        for planner in ("irm-grid", "wholebody"):
            folder = tmp_path_factory.mktemp(f"{planner}-{fidelity}")
            run_experiment("linear", planner, folder, _settings(small_map_path, fidelity=fidelity))
            out[planner, fidelity] = json.loads((folder / "metrics.json").read_text())
    return out


def _differences(a: dict, b: dict, rel: float = 1e-9) -> list[str]:
    """The figures of two metrics.json dicts that differ by more than `rel` (wall-clock figures left out)."""
    return figure_differences(a, b, rel, skip=WALL_CLOCK)


@pytest.mark.slow
@pytest.mark.parametrize("fidelity", FIDELITIES)
@pytest.mark.parametrize("planner", ["irm-grid", "wholebody"])
def test_inproc_equals_the_distributed_lockstep_run(planner, fidelity, distributed, small_map_path):
    res = run_inproc("linear", planner, _settings(small_map_path, fidelity=fidelity))
    mine = json.loads(json.dumps(res.figures.as_dict()))  # as metrics.json holds them
    assert mine["ticks"] == int(DURATION_S * 1000) + 1 and mine["completed"]
    assert mine["fidelity"] == fidelity
    assert _differences(mine, distributed[planner, fidelity]) == []
    assert res.clock_counters["lockstep_timeouts"] == 0


@pytest.mark.slow
def test_realistic_is_not_ideal(distributed):
    """The profile reaches the plant: the same seed's figures differ between the two."""
    for planner in ("irm-grid", "wholebody"):
        a, b = distributed[planner, "ideal"], distributed[planner, "realistic"]
        assert a["ee_pos_rms_m"] != b["ee_pos_rms_m"]


@pytest.mark.slow
@pytest.mark.parametrize(
    "delay", [{"torque_delay_ticks": 0}, {"base_cmd_delay_periods": 0}], ids=["torque", "base_cmd"]
)
@pytest.mark.parametrize("planner", ["irm-grid", "wholebody"])
def test_a_changed_delay_no_longer_equals_the_distributed_run(planner, delay, distributed, small_map_path):
    res = run_inproc("linear", planner, _settings(small_map_path, **delay))
    mine = json.loads(json.dumps(res.figures.as_dict()))
    assert any(k.startswith("ee_pos_rms_m") for k in _differences(mine, distributed[planner, "ideal"]))
