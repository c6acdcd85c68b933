"""Scenario files: the packaged ones load, start on their trajectory, carry their obstacles; bad ones fail clearly."""

import numpy as np
import pytest

from sim.kinematics import ArmKinematics
from sim.scenario import SCENARIOS, ScenarioError, load_scenario
from sim.trajectory import rotation_error


@pytest.mark.parametrize("name", SCENARIOS)
def test_packaged_scenarios_start_on_their_first_waypoint(name):
    sc = load_scenario(name)
    kin = ArmKinematics()
    T = kin.T_world_ee(sc.q_start, tuple(sc.base_start))
    first = sc.trajectory.sample(sc.trajectory.t_start_s)
    assert np.linalg.norm(T[:3, 3] - first.pos_m) < 1e-6
    from sim.trajectory import matrix_to_quat

    assert np.linalg.norm(rotation_error(first.quat_wxyz, matrix_to_quat(T[:3, :3]))) < 1e-6
    assert sc.duration_s >= sc.trajectory.t_end_s
    assert np.all(sc.q_start >= kin.robot.q_lower) and np.all(sc.q_start <= kin.robot.q_upper)


@pytest.mark.parametrize("name", SCENARIOS)
def test_obstacles_are_in_the_compiled_model(name):
    sc = load_scenario(name)
    model = sc.build_model()
    names = {model.geom(i).name for i in range(model.ngeom)}
    for ob in sc.obstacles:
        assert f"obstacle_{ob.name}" in names


def test_linear_is_the_papers_long_straight_line_with_a_base_profile():
    sc = load_scenario("linear")
    start = sc.trajectory.sample(sc.trajectory.t_start_s).pos_m
    end = sc.trajectory.sample(sc.trajectory.t_end_s).pos_m
    assert end[0] - start[0] >= 3.0 and abs(end[1] - start[1]) < 1e-12 and abs(end[2] - 0.8) < 1e-12
    # the scripted base covers the same distance, so the EE stays in reach
    base_end = sc.base_profile.integrate(sc.base_start, sc.duration_s)
    assert abs((base_end[0] - sc.base_start[0]) - (end[0] - start[0])) < 1e-3
    v, w = sc.base_profile.command(17.0)
    assert v == pytest.approx(0.1) and w == 0.0


def test_bad_scenarios_name_the_problem(tmp_path):
    with pytest.raises(ScenarioError, match="valid: linear, spray, inspection"):
        load_scenario("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[start]\nbase = [0, 0, 0]\nq = [0, 0, 0, -1.5, 0, 1.5, 0]\n[trajectory]\ngenerator = "cubic"\n'
    )
    with pytest.raises(ScenarioError, match="generator 'cubic'; valid: lspb, bspline, catmull_rom"):
        load_scenario(bad)
    bad.write_text("[trajectory]\n")
    with pytest.raises(ScenarioError, match=r"missing table \[start\]"):
        load_scenario(bad)
    bad.write_text(
        "[start]\nbase = [0, 0, 0]\nq = [0, 0, 0, -1.5, 0, 1.5, 0]\nik = true\n[trajectory]\nwaypoints = [\n"
        "{ t_s = 0.0, pos_m = [3.0, 0, 0.8], rpy_rad = [3.14, 0, 0] },\n"
        "{ t_s = 5.0, pos_m = [4.0, 0, 0.8], rpy_rad = [3.14, 0, 0] }]\n"
    )
    with pytest.raises(ScenarioError, match="out of reach"):
        load_scenario(bad)
    bad.write_text(
        "[start]\nbase = [0, 0, 0]\nq = [0, 0, 0, -1.5, 0, 1.5, 0]\n[trajectory]\nwaypoints = [\n"
        "{ t_s = 0.0, pos_m = [0.5, 0, 0.8], rpy_rad = [3.14, 0, 0] },\n"
        "{ t_s = 5.0, pos_m = [0.6, 0, 0.8], rpy_rad = [3.14, 0, 0] }]\n"
        '[[obstacles]]\ntype = "sphere"\npos_m = [1, 1, 1]\nsize_m = [0.1, 0.1, 0.1]\n'
    )
    with pytest.raises(ScenarioError, match="valid: box, cylinder"):
        load_scenario(bad)


def test_a_robot_s_own_start_is_taken_and_the_ee_path_stays_the_world_one():
    from sim.robot import load_robot

    tiago, panda = load_robot("tiago"), load_scenario("linear")
    sc = load_scenario("linear", tiago)  # [robots.tiago.start]
    np.testing.assert_array_equal(sc.base_start, [-0.05, 0.0, 0.0])
    assert sc.trajectory.waypoints[0].pos_m.tolist() == panda.trajectory.waypoints[0].pos_m.tolist()
    T = ArmKinematics(tiago).T_world_ee(sc.q_start, tuple(sc.base_start))
    assert np.linalg.norm(T[:3, 3] - sc.trajectory.sample(sc.trajectory.waypoints[0].t_s).pos_m) < 1e-6


def test_a_robot_without_a_start_of_its_own_is_told_which_table_to_add(tmp_path):
    from sim.robot import load_robot

    text = (
        "[start]\nbase = [0, 0, 0]\nq = [0, 0, 0, -1.5, 0, 1.5, 0]\n"
        "[trajectory]\nwaypoints = [{ t_s = 0.0, pos_m = [0.5, 0, 0.5], rpy_rad = [3.14, 0, 0] },"
        " { t_s = 1.0, pos_m = [0.6, 0, 0.5], rpy_rad = [3.14, 0, 0] }]\n"
    )
    only_tiago = tmp_path / "only_tiago.toml"
    only_tiago.write_text(text + "[robots.tiago.start]\nbase = [0, 0, 0]\nq = [0, 0, 0, 1, 0, 1, 0]\n")
    with pytest.raises(ScenarioError, match=r"6.*starts for: tiago \(add \[robots\.ur5_omni\.start\]\)"):
        load_scenario(only_tiago, load_robot("ur5_omni"))
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "[robots.tiago]\nbase = [0, 0, 0]\n")
    with pytest.raises(ScenarioError, match=r"\[robots\.tiago\]: unknown key\(s\) base; valid: start"):
        load_scenario(bad, load_robot("tiago"))


def test_a_start_out_of_another_robots_reach_names_the_table_it_lacks(tmp_path):
    import re

    from sim.robot import load_robot
    from sim.scenario import scenario_path

    text = scenario_path("linear").read_text()
    without = re.sub(r"\[robots\.tiago\.start\].*?(?=\n\[robots\.ur5_omni)", "", text, flags=re.S)
    assert "[robots.tiago.start]" not in without and "[robots.ur5_omni.start]" in without
    path = tmp_path / "linear.toml"
    path.write_text(without)
    # the Panda's [start] puts the Tiago's EE out of reach: the error says which start and what to add
    with pytest.raises(
        ScenarioError, match=r"\[start\], robot tiago: IK did not reach.*no \[robots\.tiago\.start\]: add one"
    ):
        load_scenario(path, load_robot("tiago"))
