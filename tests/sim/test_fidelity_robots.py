"""The realistic profile on every shipped robot (#18): each robot's own arm links perturbed, its tool on its
own flange, its encoders per joint, its own identified friction or none (one log line), and a friction
table of the wrong length refused naming the field."""

from __future__ import annotations

import logging
import re

import numpy as np
import pytest

from sim.errors import SimError
from sim.fidelity import FidelityProfile, Friction, ModelError, for_robot, load_profile
from sim.physics import SimConfig, SimCore
from sim.robot import load_robot, shipped_robots
from sim.scenario import load_scenario

ROBOTS = ("panda_scout", "fr3_scout", "tiago", "ur5_omni")
IDENTIFIED = {"panda_scout", "fr3_scout"}  # robot files with a [friction] table


@pytest.fixture(scope="module")
def robots():
    return {name: load_robot(name) for name in ROBOTS}


def test_every_shipped_robot_is_covered():
    assert set(shipped_robots()) == set(ROBOTS)


def test_only_the_franka_arms_carry_identified_friction(robots):
    for name, robot in robots.items():
        assert (robot.friction is not None) == (name in IDENTIFIED), name
    panda, fr3 = robots["panda_scout"].friction, robots["fr3_scout"].friction
    assert (fr3.phi1, fr3.phi2, fr3.phi3) == (panda.phi1, panda.phi2, panda.phi3)
    assert "Gaz" in panda.source and "approximation" in fr3.source  # the FR3's are the Panda's, said so


@pytest.mark.parametrize("name", ROBOTS)
def test_realistic_builds_a_core_for_every_robot_and_says_what_it_switched_off(name, robots, caplog):
    robot = robots[name]
    sc = load_scenario("linear", robot)
    with caplog.at_level(logging.WARNING, logger="sim.physics"):
        core = SimCore(
            sc.build_model(robot), sc.base_start, sc.q_start, SimConfig(seed=1), robot=robot,
            profile=load_profile("realistic"), tool=sc.tool,
        )  # fmt: skip
    said = [r.getMessage() for r in caplog.records]
    assert said == list(core.fidelity_notes) and core.profile.name == "realistic"
    assert core.profile.friction.enabled == (name in IDENTIFIED)
    assert sum("friction is off" in s for s in said) == (name not in IDENTIFIED)  # one line, no more
    assert core.profile.localization.enabled == (robot.base.kind != "omni")
    st = core.state
    for _ in range(20):
        st = core.step(core.data.qfrc_bias[core._vadr_arm].copy(), None)
    n = robot.n_joints
    assert st.q.shape == st.meas.q.shape == st.meas.qd.shape == (n,)  # the encoders, per joint
    assert np.all(np.isfinite(st.meas.q)) and np.all(np.isfinite(st.q))
    assert not np.array_equal(st.meas.q, st.q)  # the encoders' noise and quantization


@pytest.mark.parametrize("name", ROBOTS)
def test_model_error_perturbs_the_robot_s_own_arm_links_and_tool_on_its_own_flange(name, robots):
    robot = robots[name]
    sc = load_scenario("linear", robot)
    nominal = sc.build_model(robot)
    tool = type(
        "Tool", (), {"mass_kg": 0.6, "com_m": np.array([0.0, 0.0, 0.05]), "inertia_kgm2": np.full(3, 1e-3)}
    )
    core = SimCore(
        nominal, sc.base_start, sc.q_start, SimConfig(seed=1), robot=robot,
        profile=FidelityProfile(model_error=ModelError(enabled=True)), tool=tool,
    )  # fmt: skip
    arm = [nominal.body(b).id for b in robot.arm_links]
    assert len(arm) == robot.n_joints
    moved = core.model.body_mass != nominal.body_mass
    flange = nominal.body(robot.flange_link).id
    assert set(np.flatnonzero(moved)) <= {*arm, flange}  # nothing but the arm's links and the flange
    assert moved[arm].sum() >= robot.n_joints - 1  # (a link of ~0 mass may stay ~0)
    assert core.model.body_mass[flange] == pytest.approx(nominal.body_mass[flange] + 0.6)
    assert core.nominal_model is nominal and np.array_equal(core.nominal_model.body_mass, nominal.body_mass)


def test_tiago_friction_component_is_off_with_one_line_never_the_panda_s_values(robots, caplog):
    tiago = robots["tiago"]
    profile = FidelityProfile(name="f", friction=Friction(enabled=True))
    adapted, notes = for_robot(profile, tiago)
    assert not adapted.friction.enabled and len(notes) == 1
    assert re.search(r"friction is off for tiago: its robot file .*tiago\.toml.* no joint friction", notes[0])
    with caplog.at_level(logging.WARNING, logger="sim.physics"):
        core = SimCore(robot=tiago, profile=profile)
    assert [r.getMessage() for r in caplog.records] == [notes[0]]
    core.data.qvel[core._vadr_arm] = 0.5
    core.step(np.zeros(7), None)
    assert not core.data.qfrc_applied.any()  # no friction torque in the plant
    # the Panda keeps its own: for_robot changes nothing
    panda_profile, panda_notes = for_robot(load_profile("realistic"), robots["panda_scout"])
    assert panda_profile == load_profile("realistic") and panda_notes == ()


def test_a_friction_table_of_the_wrong_length_is_refused_naming_the_field(tmp_path):
    # the UR5's file (6 joints) with the Panda's 7 values
    text = shipped_robots()["ur5_omni"].read_text()
    table = (
        '\n[friction]\nsource = "copied from the Panda"\n'
        "phi1 = [0.5, 0.8, 0.6, 1.2, 0.8, 0.3, 0.5]\nphi2 = [5.0, 9.0, 10.0, 5.0, 8.0, 17.0]\n"
        "phi3 = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n"
    )
    path = tmp_path / "ur5_friction.toml"
    path.write_text(text + table)
    with pytest.raises(
        SimError,
        match=r"friction\.phi1 must be a list of 6 numbers \[N·m\], one per arm joint .*got 7 values",
    ):
        load_robot(path)
    path.write_text(text + table.replace("0.3, 0.5]", "0.3]"))  # right length: loads, one value per joint
    f = load_robot(path).friction
    assert len(f.phi1) == 6 and f.source == "copied from the Panda"
    assert f.torque(np.zeros(6)).tolist() == [0.0] * 6
    path.write_text(text + table.replace("0.3, 0.5]", "-0.3]"))
    with pytest.raises(SimError, match=r"friction\.phi1 must be positive"):
        load_robot(path)
    path.write_text(text + table.replace('source = "copied from the Panda"\n', ""))
    with pytest.raises(SimError, match=r"\[friction\] lacks source"):
        load_robot(path)


def test_the_ur5_s_own_friction_table_reaches_its_plant(tmp_path):
    text = shipped_robots()["ur5_omni"].read_text()
    path = tmp_path / "ur5_friction.toml"
    path.write_text(
        text + '\n[friction]\nsource = "test"\nphi1 = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5]\n'
        "phi2 = [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]\nphi3 = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n"
    )
    robot = load_robot(path)
    core = SimCore(robot=robot, profile=FidelityProfile(friction=Friction(enabled=True)))
    assert core.fidelity_notes == ()
    qd = np.array([0.2, -0.2, 0.1, 0.3, -0.3, 0.5])
    core.data.qvel[core._vadr_arm] = qd
    core.step(np.zeros(6), None)
    np.testing.assert_allclose(core.data.qfrc_applied[core._vadr_arm], -robot.friction.torque(qd), rtol=1e-12)
