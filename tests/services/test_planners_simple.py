"""The trivial planners (`offset`, `fixed`) and the planner registry."""

import subprocess
import sys

import mujoco
import numpy as np
import pytest

from services.planner import PLANNER_NAMES, PlannerError, get_planner, load_planner
from services.planner.core import PlannerCore
from services.planner.simple import (
    BaseCommand,
    OffsetConfig,
    default_offset_m,
    fixed_command,
    home_reach_m,
    offset_command,
    offset_target,
    rate_and_magnitude_limit,
)
from services.planner.wholebody_model import unicycle_step
from sim.model import EE_SITE, build_model, qpos_index
from sim.robot import BaseSpec, load_robot


def ee_at(x, y, z=0.8):
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def test_target_is_the_ee_on_the_ground_minus_the_offset_along_the_heading():
    base = np.array([1.0, 2.0, np.pi / 2])
    np.testing.assert_allclose(offset_target(base, ee_at(1.5, 4.0), 0.5), [1.5, 3.5], atol=1e-12)


def test_offset_command_is_zero_at_the_target_facing_the_ee():
    yaw = 0.7
    base = np.array([0.3, -0.4, yaw])
    T = ee_at(0.3 + 0.5 * np.cos(yaw), -0.4 + 0.5 * np.sin(yaw))
    cmd = offset_command(base, T, OffsetConfig(offset_m=0.5), v_omega_prev=(0.0, 0.0))
    assert cmd.v == pytest.approx(0.0, abs=1e-12) and cmd.omega == pytest.approx(0.0, abs=1e-12)


def test_offset_command_drives_forward_and_turns_toward_the_ee():
    cfg = OffsetConfig(offset_m=0.5, k_v_per_s=1.0, k_omega_per_s=2.0)
    base = np.zeros(3)
    ahead = offset_command(base, ee_at(0.6, 0.0), cfg, v_omega_prev=(0.0, 0.0), dt_s=1.0)
    assert ahead.v == pytest.approx(0.1) and ahead.omega == pytest.approx(0.0)
    behind = offset_command(base, ee_at(0.3, 0.0), cfg, v_omega_prev=(0.0, 0.0), dt_s=1.0)
    assert behind.v == pytest.approx(-0.2)
    slightly_left = offset_command(base, ee_at(0.5, 0.05), cfg, v_omega_prev=(0.0, 0.0), dt_s=1.0)
    assert slightly_left.omega == pytest.approx(2.0 * np.arctan2(0.05, 0.5))
    left = offset_command(base, ee_at(0.5, 0.5), cfg, v_omega_prev=(0.0, 0.0), dt_s=1.0)
    assert left.omega == pytest.approx(cfg.omega_max_radps)  # 2 · π/4 rad/s wanted, limited


def test_offset_command_respects_rate_and_magnitude_limits():
    spec = BaseSpec()
    cfg = OffsetConfig()
    dt = 0.1
    far = offset_command(np.zeros(3), ee_at(10.0, 5.0), cfg, v_omega_prev=(0.0, 0.0), dt_s=dt)
    assert far.v == pytest.approx(spec.a_max_mps2 * dt) and far.omega == pytest.approx(
        spec.alpha_max_radps2 * dt
    )
    cruising = offset_command(np.zeros(3), ee_at(10.0, 10.0), cfg, v_omega_prev=(1.45, 0.95), dt_s=dt)
    assert cruising.v == pytest.approx(spec.v_max_mps) and cruising.omega == pytest.approx(
        spec.omega_max_radps
    )
    np.testing.assert_allclose(
        rate_and_magnitude_limit(
            np.array([5.0, -5.0]), np.array([0.0, 0.0]), np.array([1.0, 1.0]), np.array([3.0, 0.5])
        ),
        [1.0, -0.5],
    )


def test_offset_closed_loop_settles_behind_a_moving_ee():
    """The unicycle under the offset command follows an EE moving along x at 0.15 m/s: the base ends up on
    the line, heading along it, with the P-controller's steady lag v/k_v behind the target."""
    cfg = OffsetConfig(offset_m=0.5, k_v_per_s=1.0)
    dt, speed = 0.05, 0.15
    base, prev = np.array([0.0, 0.2, 0.3]), (0.0, 0.0)
    for k in range(600):
        T = ee_at(0.5 + speed * k * dt, 0.0)
        cmd = offset_command(base, T, cfg, v_omega_prev=prev, dt_s=dt)
        assert abs(cmd.v) <= cfg.v_max_mps and abs(cmd.omega) <= cfg.omega_max_radps
        assert abs(cmd.v - prev[0]) <= cfg.a_max_mps2 * dt + 1e-12
        base = unicycle_step(base, np.array([cmd.v, cmd.omega]), dt)
        prev = (cmd.v, cmd.omega)
    target = offset_target(base, T, cfg.offset_m)
    assert abs(base[1]) < 0.01 and abs(base[2]) < 0.02
    assert target[0] - base[0] == pytest.approx(speed / cfg.k_v_per_s, abs=0.01)


def test_fixed_command_is_still_and_checks_its_inputs():
    assert fixed_command(np.array([1.0, 2.0, 0.3]), ee_at(3.0, 0.0)) == BaseCommand(0.0, 0.0)
    with pytest.raises(PlannerError, match="base_xy_yaw"):
        fixed_command(np.zeros(2), ee_at(0.0, 0.0))
    with pytest.raises(PlannerError, match="T_world_ee"):
        offset_command(np.zeros(3), np.eye(3))


def test_offset_config_refuses_bad_values():
    with pytest.raises(PlannerError, match="k_v_per_s"):
        OffsetConfig(k_v_per_s=0.0)


def test_registry_names_and_entry_points():
    assert PLANNER_NAMES == ("irm-grid", "irm-learned", "wholebody", "offset", "fixed")
    assert load_planner("offset") is offset_command
    assert load_planner("fixed") is fixed_command
    from services.planner.wholebody import WholeBodyMpc

    assert load_planner("wholebody") is WholeBodyMpc
    assert get_planner("irm-grid").target == "services.mpc"
    assert get_planner("irm-learned").options == {"backend": "learned"}
    with pytest.raises(PlannerError, match="valid: irm-grid, irm-learned, wholebody, offset, fixed"):
        get_planner("ocs2")


def test_importing_the_registry_imports_no_planner():
    code = (
        "import sys, services.planner as p; "
        "print(sorted(m for m in sys.modules if m.startswith(('services.mpc', 'proxsuite', 'mujoco', "
        "'services.planner.wholebody'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]"


def _mujoco_home_reach_m(robot) -> float:
    """The EE's distance from the base origin on the ground at the home posture, from MuJoCo's model (the base
    at the world origin): independent of sim.kinematics."""
    model = build_model(robot)
    data = mujoco.MjData(model)
    _, qadr_arm = qpos_index(model, robot)
    data.qpos[qadr_arm] = robot.q_home
    mujoco.mj_forward(model, data)
    return float(np.hypot(*data.site(EE_SITE).xpos[:2]))


@pytest.mark.parametrize("name", ["ur5_omni", "tiago"])
def test_the_offset_follows_the_robots_home_reach(name):
    robot = load_robot(name)
    assert robot.planner_offset_m is None  # its file leaves the offset to its kinematics
    reach_m = _mujoco_home_reach_m(robot)
    assert home_reach_m(robot) == pytest.approx(reach_m, abs=1e-9)
    config = PlannerCore("offset", 0.05, robot=robot).offset_config
    assert config.offset_m == default_offset_m(robot) == home_reach_m(robot)
    assert config.v_max_mps == robot.base.v_max_mps and config.a_max_mps2 == robot.base.a_max_mps2


def test_the_pandas_offset_stays_half_a_metre_from_its_robot_file():
    robot = load_robot()
    # its home reach is 0.507 m; its file keeps the 0.5 every Panda-Scout run was made with
    assert _mujoco_home_reach_m(robot) == pytest.approx(0.5069, abs=1e-4)
    assert robot.planner_offset_m == 0.5 and default_offset_m() == default_offset_m(robot) == 0.5
    # what PlannerCore built before the offset followed the robot: 0.5 and the Scout's limits
    assert PlannerCore("offset", 0.05).offset_config == OffsetConfig(offset_m=0.5)
    # a config without an offset takes the default robot's: the same command as with 0.5
    base, T = np.array([0.2, -0.1, 0.3]), ee_at(1.0, 0.4)
    assert offset_command(base, T, OffsetConfig()) == offset_command(base, T, OffsetConfig(offset_m=0.5))
