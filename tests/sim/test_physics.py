"""The physics core: watchdogs, bad-input handling, base limits, determinism, agreement with the kinematics."""

import dataclasses
import logging
import math

import numpy as np
import pytest

from sim.errors import SimError
from sim.fidelity import BaseDynamics, FidelityProfile, Localization
from sim.kinematics import ArmDynamics, ArmKinematics
from sim.physics import SimConfig, SimCore, base_command
from sim.robot import load_robot


@pytest.fixture(scope="module")
def robot():
    return load_robot()


def _gravity(core):
    """The bias torques at the current state (what holds the arm still)."""
    st = core.state
    _, bias = ArmDynamics(core.model).compute(st.q, st.qd, st.base_pose, st.base_qvel)
    return bias


def test_bad_timing_settings_fail_at_construction():
    with pytest.raises(SimError, match="whole number"):
        SimConfig(arm_timeout_s=0.0055)
    with pytest.raises(SimError, match="whole number"):
        SimConfig(base_timeout_s=0.0)


def test_sim_time_is_ticks_times_dt_and_gravity_compensation_holds_still():
    core = SimCore()
    q0 = core.state.q.copy()
    for k in range(200):
        st = core.step(_gravity(core), None)
        assert st.tick == k + 1 and st.sim_time_ns == (k + 1) * 1_000_000
    assert np.abs(st.q - q0).max() < 1e-6
    assert not st.arm_holding


def test_ee_pose_in_the_state_is_the_kinematics_of_the_measured_configuration():
    core = SimCore(base_start=np.array([0.5, -0.2, 0.7]))
    st = core.step(np.zeros(7), (0.3, 0.2))
    for _ in range(50):
        st = core.step(None, (0.3, 0.2))
    T = ArmKinematics().T_world_ee(st.q, tuple(st.base_pose))
    np.testing.assert_allclose(st.ee_pos_m, T[:3, 3], atol=1e-9)
    R = np.empty(9)
    import mujoco

    mujoco.mju_quat2Mat(R, st.ee_quat_wxyz)
    np.testing.assert_allclose(R.reshape(3, 3), T[:3, :3], atol=1e-9)


def test_arm_holds_five_ms_after_the_last_fresh_torque():
    core = SimCore()
    tau = _gravity(core)
    st = core.step(tau, None)  # fresh at tick 0, applied during step 0 -> 1
    assert not st.arm_holding
    flags = [core.step(None, None).arm_holding for _ in range(8)]  # steps 1..8
    # steps 1..4 reuse the torque (it is < 5 ms old), step 5 (5 ms after it) holds
    assert flags == [False, False, False, False, True, True, True, True]
    assert core.counters.arm_hold_events == 1
    # the hold damps: joint velocities decay
    core.data.qvel[3:10] = 0.5
    import mujoco

    mujoco.mj_step1(core.model, core.data)
    for _ in range(300):
        st = core.step(None, None)
    assert np.abs(st.qd).max() < 0.05 and st.arm_holding
    st = core.step(_gravity(core), None)
    assert not st.arm_holding


def test_base_stops_100_ms_after_the_last_command_within_its_limits(robot):
    core = SimCore()
    st = core.state
    vs = []
    for k in range(2500):
        st = core.step(None, (1.0, 0.0) if k == 0 or k < 1200 else None)
        vs.append(core._base.v_mps)
        if k < 1200:
            assert not st.base_holding
    dv = np.diff(np.array([0.0, *vs]))
    assert np.abs(dv).max() <= robot.base.a_max_mps2 * 1e-3 + 1e-12
    assert vs[1199] == pytest.approx(1.0)  # reached the command at 1 m/s² in 1 s
    assert st.base_holding and vs[-1] == 0.0 and core.counters.base_hold_events == 1
    # the first hold tick: 100 ticks after the last command at tick 1199
    core2 = SimCore()
    core2.step(None, (0.5, 0.0))
    flags = [core2.step(None, None).base_holding for _ in range(101)]
    assert flags.index(True) == 99  # step 100 is the first without a fresh command within 100 ms


def test_unicycle_base_moves_along_its_heading():
    core = SimCore(base_start=np.array([0.0, 0.0, math.pi / 3]))
    for _ in range(800):
        st = core.step(_gravity(core), (0.4, 0.0))
    yaw = st.base_pose[2]
    lateral = -st.base_qvel[0] * math.sin(yaw) + st.base_qvel[1] * math.cos(yaw)
    assert abs(lateral) < 1e-3 and st.base_v_mps > 0.3
    assert st.base_pose[1] / st.base_pose[0] == pytest.approx(math.tan(math.pi / 3), rel=1e-2)
    for _ in range(500):
        st = core.step(_gravity(core), (0.0, 0.5))
    assert st.base_omega_radps == pytest.approx(0.5, abs=0.02)


def test_reported_base_accelerations_and_sideways_speed_are_the_realized_ones(robot):
    """The state's base accelerations are the velocity change over the step (MuJoCo's qacc, taken before
    the implicit damping of the velocity servos, read ~1.3x high); the sideways speed is the base-frame y
    velocity the servos leave while the heading turns."""
    core = SimCore(base_start=np.array([0.0, 0.0, 0.3]))
    prev = core.state
    accs, lats = [], []
    for k in range(1500):
        st = core.step(_gravity(core), (0.8, 0.6) if k < 400 else (0.8, 0.0))
        yaw = st.base_pose[2]
        lat = -st.base_qvel[0] * math.sin(yaw) + st.base_qvel[1] * math.cos(yaw)
        assert st.base_v_lateral_mps == pytest.approx(lat, abs=1e-15)
        assert st.base_acc_v_mps2 == pytest.approx(
            (st.base_v_mps - prev.base_v_mps) / 1e-3, rel=1e-9, abs=1e-9
        )
        assert st.base_acc_omega_radps2 == pytest.approx(
            (st.base_omega_radps - prev.base_omega_radps) / 1e-3, rel=1e-9, abs=1e-9
        )
        assert st.base_acc_lateral_mps2 == pytest.approx((lat - prev.base_v_lateral_mps) / 1e-3, abs=1e-9)
        accs.append(st.base_acc_v_mps2)
        lats.append(lat)
        prev = st
    # ramping to 0.8 m/s at the 1 m/s² limit: the realized acceleration is the limit, never above it
    assert max(accs[100:700]) == pytest.approx(robot.base.a_max_mps2, rel=1e-3)
    assert max(accs) <= robot.base.a_max_mps2 * (1 + 1e-3)
    # turning at 0.6 rad/s at speed: a small sideways slip (the servo lag), never a skid
    assert 1e-5 < abs(lats[390]) and max(abs(x) for x in lats) < 1e-2


def test_steady_base_commands_are_reached_over_their_interval(robot):
    """Commands 50 ticks apart (the MPC's 20 Hz) are interpolated over the 50 ticks, not taken at the
    acceleration limit; commands every tick still go at the limits."""
    core = SimCore()
    v = []
    for k in range(200):
        cmd = (0.05 if k < 100 else 0.10, 0.0) if k % 50 == 0 else None
        core.step(None, cmd)
        v.append(core._base.v_mps)
    ramp = np.diff(np.array(v[99:150]))  # v[k]: after step k; the command of step 100 ramps 100..149
    assert np.allclose(ramp, ramp[0]) and ramp[0] == pytest.approx(0.05 / 50)  # linear over the interval
    assert v[149] == pytest.approx(0.10)
    every_tick = SimCore()
    for _ in range(10):
        every_tick.step(None, (0.5, 0.0))
    assert every_tick._base.v_mps == pytest.approx(10 * robot.base.a_max_mps2 * 1e-3)


@pytest.mark.parametrize(
    "bad",
    [
        np.full(7, np.nan),
        np.array([0, 0, np.inf, 0, 0, 0, 0]),
        np.array([1e6, np.nan, 0, 0, 0, 0, 0]),  # NaN beside a torque beyond the limit: rejected, not clamped
        np.zeros(6),
        "seven",
        None,
    ],
)
def test_non_finite_or_malformed_torques_are_rejected_and_counted(bad):
    core = SimCore()
    good = _gravity(core)
    core.step(good, None)
    if bad is None:
        return
    st = core.step(bad, None)
    assert core.counters.torque_rejected == 1
    np.testing.assert_array_equal(st.tau, good)  # the last good torque, not the bad one
    assert st.rejected_commands == 1


def test_out_of_range_torques_are_clamped_and_counted(robot):
    core = SimCore()
    st = core.step(np.full(7, 1e6), None)
    np.testing.assert_array_equal(st.tau, robot.tau_max)
    st = core.step(-np.full(7, 1e6), None)
    np.testing.assert_array_equal(st.tau, -robot.tau_max)
    assert core.counters.torque_clamped == 2 and np.all(np.isfinite(st.q))


def test_bad_base_commands_are_rejected_or_clamped(robot):
    core = SimCore()
    core.step(None, (float("nan"), 0.0))
    core.step(None, (0.0, float("-inf")))
    core.step(None, "fast")
    assert core.counters.base_rejected == 3 and core._base.cmd == (0.0, 0.0)
    core.step(None, (50.0, -9.0))
    assert core.counters.base_clamped == 1
    assert core._base.cmd == (robot.base.v_max_mps, -robot.base.omega_max_radps)


def test_same_seed_same_run_other_seed_other_run():
    def run(seed):
        core = SimCore(config=SimConfig(seed=seed, q_noise_rad=0.01))
        out = []
        rng = np.random.default_rng(0)
        for _ in range(300):
            st = core.step(rng.normal(0, 2.0, 7) + _gravity(core), (0.2, 0.1))
            out.append(np.concatenate((st.q, st.qd, st.base_pose, st.ee_pos_m)))
        return np.array(out)

    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_a_restored_snapshot_continues_bit_for_bit():
    """snapshot() mid-run, restore() on a fresh core of the same model: the same inputs give the same
    states, field by field (what a restarted sim service resumes from); another model is refused."""
    from sim.scenario import load_scenario

    sc = load_scenario("linear")
    rng = np.random.default_rng(0)
    taus = rng.normal(0.0, 2.0, (400, 7))
    cmds = [(0.1 * math.sin(k / 50), 0.2 * math.cos(k / 70)) if k % 50 == 0 else None for k in range(400)]
    a = SimCore(sc.build_model(), sc.base_start, sc.q_start)
    states = []
    for k in range(400):
        if k == 200:
            snap = a.snapshot()
        states.append(a.step(taus[k] if k % 3 else None, cmds[k]))
    b = SimCore(sc.build_model(), sc.base_start, sc.q_start)
    assert b.restore(snap).tick == 200
    for k in range(200, 400):
        st = b.step(taus[k] if k % 3 else None, cmds[k])
        for name in st._fields:
            assert np.array_equal(np.asarray(getattr(st, name)), np.asarray(getattr(states[k], name))), (
                k,
                name,
            )
    with pytest.raises(SimError, match="snapshot"):
        SimCore().restore({**snap, "nq_nv": np.array([1, 1])})


# ---------------------------------------------------------------------------------- the omni base


def _omni(robot):
    """The robot with its base driven as an omni base (the Panda's arm: the base path is what is tested)."""
    return dataclasses.replace(robot, base=dataclasses.replace(robot.base, kind="omni"))


def test_omni_base_follows_a_sideways_command_in_its_own_frame(robot):
    yaw0 = 0.5
    core = SimCore(robot=_omni(robot), base_start=np.array([0.0, 0.0, yaw0]))
    for k in range(2000):
        st = core.step(None, base_command(0.0, 0.0, 0.3) if k % 50 == 0 else None)
    assert st.base_v_lateral_mps == pytest.approx(0.3, abs=1e-9) and abs(st.base_v_mps) < 1e-9
    # 2 s at 0.3 m/s less the ramp at a_max = 1 m/s² (0.3 s: 0.045 m) along the base's y in the world
    moved = st.base_pose[:2]
    assert np.linalg.norm(moved) == pytest.approx(0.555, abs=3e-3)
    np.testing.assert_allclose(moved / np.linalg.norm(moved), [-np.sin(yaw0), np.cos(yaw0)], atol=2e-3)
    assert abs(st.base_pose[2] - yaw0) < 2e-3 and core.counters.base_rejected == 0


def test_omni_base_clamps_the_planar_speed_in_any_direction_and_stops_when_stale(robot):
    core = SimCore(robot=_omni(robot))
    v_max = robot.base.v_max_mps
    for k in range(3000):
        st = core.step(None, (2.0, 0.0, 2.0) if k % 50 == 0 else None)
    assert math.hypot(st.base_v_mps, st.base_v_lateral_mps) == pytest.approx(v_max, rel=1e-6)
    assert st.base_v_mps == pytest.approx(st.base_v_lateral_mps, rel=1e-6)  # direction kept: 45°
    assert core.counters.base_clamped == 60
    for _ in range(2000):  # no command: the watchdog brakes it
        st = core.step(None, None)
    assert st.base_holding and abs(st.base_v_mps) < 1e-9 and abs(st.base_v_lateral_mps) < 1e-9


def test_skid_steer_refuses_a_sideways_speed_and_takes_a_zero_one(robot):
    core = SimCore(robot=robot)
    for k in range(300):
        st = core.step(None, (0.2, 0.0, 0.1) if k % 50 == 0 else None)
    assert core.counters.base_rejected == 6 and st.base_holding and abs(st.base_v_mps) < 1e-9
    core = SimCore(robot=robot)
    for k in range(300):
        st = core.step(None, (0.2, 0.0, 0.0) if k % 50 == 0 else None)
    assert core.counters.base_rejected == 0 and st.base_v_mps == pytest.approx(0.2, abs=1e-4)
    assert base_command(0.2, 0.1) == (0.2, 0.1) and base_command(0.2, 0.1, 0.3) == (0.2, 0.1, 0.3)


def test_omni_snapshot_continues_bit_for_bit_and_is_refused_by_another_base_kind(robot):
    a = SimCore(robot=_omni(robot))
    for k in range(400):
        a.step(None, (0.3, 0.2, -0.4) if k % 50 == 0 else None)
    snap = a.snapshot()
    b = SimCore(robot=_omni(robot))
    b.restore(snap)
    for k in range(300):
        cmd = (-0.2, 0.4, 0.3) if k % 50 == 0 else None
        sa, sb = a.step(None, cmd), b.step(None, cmd)
    np.testing.assert_array_equal(sa.base_pose, sb.base_pose)
    np.testing.assert_array_equal(sa.base_qvel, sb.base_qvel)
    with pytest.raises(SimError, match="another base kind"):
        SimCore(robot=robot).restore(snap)


def test_omni_base_under_the_velocity_lag_reaches_the_command_without_slip_and_has_no_localization(
    robot, caplog
):
    lagged = FidelityProfile(name="lag", base=BaseDynamics(enabled=True, velocity_time_constant_s=0.1))
    core = SimCore(robot=_omni(robot), profile=lagged)
    for k in range(300):  # 0.3 s: the ramp (0.3 m/s at 1 m/s²) and three time constants behind it
        st = core.step(None, (0.0, 0.0, 0.3) if k % 50 == 0 else None)
    assert 0.0 < st.base_v_lateral_mps < 0.3 - 0.01  # the lag: still behind the command
    for k in range(1500):
        st = core.step(None, (0.0, 0.0, 0.3) if k % 50 == 0 else None)
    assert st.base_v_lateral_mps == pytest.approx(0.3, abs=1e-6)  # no slip: the command is reached
    assert abs(st.base_v_mps) < 1e-9 and abs(st.base_omega_radps) < 1e-9
    # localization is a unicycle's wheel odometry: off on an omni base, one line says so
    located = FidelityProfile(name="loc", localization=Localization(enabled=True))
    with caplog.at_level(logging.WARNING, logger="sim.physics"):
        omni = SimCore(robot=_omni(robot), profile=located)
    assert not omni.profile.localization.enabled and omni.profile.name == "loc"
    assert [r.getMessage() for r in caplog.records] == list(omni.fidelity_notes)
    assert len(omni.fidelity_notes) == 1 and "localization is off" in omni.fidelity_notes[0]
    assert "omni" in omni.fidelity_notes[0] and omni.state.meas is None


def test_the_ideal_plant_has_no_urdf_friction():
    # the Tiago's URDF gives every arm joint 1 N·m·s/rad damping and 1 N·m dry friction: computed torque
    # does not model them, so they would be an unmodelled plant; friction is the fidelity profiles'
    from sim.model import build_model
    from sim.robot import load_robot

    m = build_model(load_robot("tiago"))
    assert not m.dof_damping.any() and not m.dof_frictionloss.any()
