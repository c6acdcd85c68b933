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
