"""What a process keeps of the files it read (sim/fidelity.py's profiles, sim/scenario.py's scenarios,
sim/robot/files.py's robots): nothing a caller does to what it got reaches the next caller, a changed file
is read again, and a run gives the same figures whether it is the first of its process or not."""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import asdict

import numpy as np
import pytest

from services.experiments import inproc
from services.experiments.runner import RunSettings
from sim import fidelity, scenario
from sim.fidelity import load_profile, profile_path
from sim.robot import files as robot_files
from sim.robot import load_robot
from sim.scenario import load_scenario, scenario_path


def _arrays(obj: object) -> list[np.ndarray]:
    """Every array in a dataclass, tuple or object's attributes, recursively."""
    if isinstance(obj, np.ndarray):
        return [obj]
    if isinstance(obj, tuple | list):
        return [a for v in obj for a in _arrays(v)]
    if dataclasses.is_dataclass(obj):
        return [a for f in dataclasses.fields(obj) for a in _arrays(getattr(obj, f.name))]
    if hasattr(obj, "__dict__"):
        return [a for v in vars(obj).values() for a in _arrays(v)]
    return []


def test_a_profile_is_parsed_once_per_text(tmp_path, monkeypatch):
    parsed = []
    parse = fidelity.parse_profile
    monkeypatch.setattr(fidelity, "parse_profile", lambda *a: parsed.append(a[1]) or parse(*a))
    path = tmp_path / "mine.toml"
    shutil.copy(profile_path("realistic"), path)
    first, again = load_profile(path), load_profile(path)
    assert again == first and len(parsed) == 1
    assert load_profile(path, off=("timing",)).timing.enabled is False  # `off` is applied to what is kept
    assert load_profile(path).timing == first.timing
    path.write_text(path.read_text().replace("[timing]\nenabled = true", "[timing]\nenabled = false"))
    assert load_profile(path).timing.enabled is False and len(parsed) == 2
    assert first.timing.enabled is True


def test_a_scenario_is_a_copy_parsed_once_per_text_and_robot(tmp_path, monkeypatch):
    parsed = []
    parse = scenario.parse_scenario
    monkeypatch.setattr(scenario, "parse_scenario", lambda *a: parsed.append(a[1]) or parse(*a))
    path = tmp_path / "mine.toml"
    shutil.copy(scenario_path("linear"), path)
    first = load_scenario(path)
    q_start = first.q_start.copy()
    for a in _arrays(first):  # what a caller does to its copy
        if a.flags.writeable and a.size:
            a.flat[0] += 1.0
    again = load_scenario(path)
    assert len(parsed) == 1
    assert again.q_start.tobytes() == q_start.tobytes()
    assert not {id(a) for a in _arrays(again)} & {id(a) for a in _arrays(first)}
    T_flange_tool = load_robot().T_flange_tool.copy()
    T_flange_tool[2, 3] += 0.05
    load_scenario(path, load_robot(T_flange_tool=T_flange_tool))
    assert len(parsed) == 2  # another robot (its tool frame): its own IK
    path.write_text(path.read_text().replace("duration_s = ", "duration_s = 1", 1))
    assert load_scenario(path).duration_s != first.duration_s


def test_a_robot_comes_back_with_its_own_arrays():
    first = load_robot()
    for a in _arrays(first):
        a.flat[0] += 1.0
    again = load_robot()
    assert not {id(a) for a in _arrays(again)} & {id(a) for a in _arrays(first)}
    path = robot_files.resolve_robot_file(None)
    parsed, _, _ = robot_files._parse_robot_file(path, path.read_text(), f"robot file {path}", None)
    assert dataclasses.replace(again, joints=(), T_base_armbase=0, T_link7_flange=0, T_flange_tool=0) == (
        dataclasses.replace(parsed, joints=(), T_base_armbase=0, T_link7_flange=0, T_flange_tool=0)
    )
    assert [a.tobytes() for a in _arrays(again)] == [a.tobytes() for a in _arrays(parsed)]


@pytest.mark.usefixtures("one_torch_thread")
def test_a_run_gives_the_same_figures_first_or_after_others(small_map_path):
    def run(scenario_name: str, fidelity_name: str) -> dict:
        settings = RunSettings(seed=1, duration_s=0.2, fidelity=fidelity_name, irm_map=str(small_map_path))
        figures = inproc.run_inproc(scenario_name, "irm-grid", settings, keep_messages=False).figures
        for name in ("solve_ms_median", "solve_ms_p99"):  # the QP's solve time is not the run's
            setattr(figures, name, 0.0)
        return asdict(figures)

    fidelity._PARSED.clear()
    scenario._PARSED.clear()
    robot_files._PARSED.clear()
    first = run("linear", "realistic")
    assert run("linear", "realistic") == first
    run("spray", "ideal")
    assert run("linear", "realistic") == first
