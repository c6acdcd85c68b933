import numpy as np
import pytest

from sim.errors import SimError
from sim.robot import load_robot, parse_urdf, urdf_path

# Franka Emika, "Robot and interface specifications" (joint space limits)
PUBLISHED_Q_MAX = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
PUBLISHED_Q_MIN = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
PUBLISHED_QD_MAX = [2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]
PUBLISHED_TAU_MAX = [87, 87, 87, 87, 12, 12, 12]


def test_joint_limits_match_the_published_ones():
    robot = load_robot()
    np.testing.assert_array_equal(robot.q_upper, PUBLISHED_Q_MAX)
    np.testing.assert_array_equal(robot.q_lower, PUBLISHED_Q_MIN)
    np.testing.assert_array_equal(robot.qd_max, PUBLISHED_QD_MAX)
    np.testing.assert_array_equal(robot.tau_max, PUBLISHED_TAU_MAX)


def test_flange_is_0107_along_joint7_and_mount_on_top_plate():
    robot = load_robot()
    expected = np.eye(4)
    expected[2, 3] = 0.107
    np.testing.assert_allclose(robot.T_link7_flange, expected)
    assert robot.T_base_armbase[2, 3] == pytest.approx(robot.base.height_m)
    assert robot.base.v_max_mps == 1.5 and robot.base.mass_kg == 62.0


def test_model_hash_changes_with_the_tool_frame_and_the_urdf():
    robot = load_robot()
    tool = np.eye(4)
    tool[2, 3] = 0.1
    assert load_robot(T_flange_tool=tool).model_hash != robot.model_hash
    other = parse_urdf(urdf_path().read_text().replace('effort="87"', 'effort="80"', 1))
    assert other.model_hash != robot.model_hash
    assert load_robot().model_hash == robot.model_hash


def test_bad_descriptions_are_refused_with_a_reason():
    text = urdf_path().read_text()
    with pytest.raises(SimError, match="panda_joint3"):
        parse_urdf(text.replace('name="panda_joint3"', 'name="elbow"'))
    with pytest.raises(SimError, match="not found"):
        load_robot("/nonexistent/robot.urdf")
    with pytest.raises(SimError, match="7 joint angles"):
        load_robot().check_q([0.0, 1.0])
