"""services/franka/core.py: the robot's state as RobotState, the torque path (gravity off, limits, rate,
hold) and the recovery policy, with fake models (the core is pure)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from schemas import irmpc_pb2 as pb
from services.franka.core import (
    TAU_MAX_NM,
    BaseAt,
    BaseTrack,
    FrankaError,
    FrankaLimits,
    Mount,
    Recovery,
    Refused,
    TorquePath,
    classify_end,
    error_names,
    fill_state_msg,
    franka_state,
)

G = np.array([0.0, -30.0, 0.5, 22.0, 0.8, 2.2, 0.0])  # a fake gravity vector [N·m]
M = np.diag([2.0, 2.0, 1.5, 1.5, 0.5, 0.5, 0.2])  # a fake mass matrix [kg m²]


def path(**limits: object) -> TorquePath:
    return TorquePath(lambda q: G, lambda q: M, FrankaLimits(**limits))


def fake_state(**kw: object) -> SimpleNamespace:
    T = np.eye(4)
    T[:3, 3] = (0.5, 0.0, 0.6)
    F_T_EE = np.eye(4)
    F_T_EE[2, 3] = 0.1034
    base = dict(
        time=SimpleNamespace(to_msec=lambda: 1234),
        q=np.zeros(7),
        dq=np.full(7, 0.1),
        tau_J=G.copy(),
        O_T_EE=SimpleNamespace(matrix=T @ F_T_EE),
        F_T_EE=SimpleNamespace(matrix=F_T_EE),
        robot_mode="RobotMode.Move",
        current_errors="[joint_position_limits_violation, cartesian_reflex]",
    )
    base.update(kw)
    return SimpleNamespace(**base)


def test_state_maps_to_the_bus_contract():
    fs = franka_state(fake_state())
    assert fs.time_ms == 1234 and fs.robot_mode == "Move"
    assert fs.errors == ("cartesian_reflex", "joint_position_limits_violation")
    np.testing.assert_allclose(fs.T_armbase_flange[:3, 3], (0.5, 0.0, 0.6))  # the flange: O_T_EE F_T_EE⁻¹
    mount = Mount(T_base_armbase=np.array([[1, 0, 0, 0.2], [0, 1, 0, 0], [0, 0, 1, 0.3], [0, 0, 0, 1.0]]))
    msg = fill_state_msg(
        pb.RobotState(),
        fs,
        tick=7,
        base=BaseAt.standing((1.0, 2.0, np.pi / 2)),
        mount=mount,
        arm_holding=True,
        rejected_commands=3,
        task_time_ns=5,
    )
    assert msg.tick == 7 and msg.header.sim_time_ns == 7_000_000
    assert list(msg.q) == list(msg.q_true) == [0.0] * 7 and list(msg.qd) == [0.1] * 7
    assert list(msg.tau) == G.tolist()  # what the joints carry, gravity included
    # world <- base at (1, 2, 90°) <- arm base 0.2 m ahead, 0.3 m up <- flange at (0.5, 0, 0.6)
    p = msg.T_world_ee
    np.testing.assert_allclose((p.x, p.y, p.z), (1.0, 2.0 + 0.7, 0.9), atol=1e-12)
    np.testing.assert_allclose((p.qw, p.qz), (np.cos(np.pi / 4), np.sin(np.pi / 4)), atol=1e-12)
    assert msg.T_world_ee_true == msg.T_world_ee
    assert (msg.base_x, msg.base_y, msg.base_yaw) == (1.0, 2.0, np.pi / 2)
    assert msg.arm_holding and msg.rejected_commands == 3 and msg.task_time_ns == 5


def test_a_malformed_state_names_the_field():
    with pytest.raises(FrankaError, match="dq"):
        franka_state(fake_state(dq=[0.0] * 6))
    with pytest.raises(FrankaError, match="O_T_EE"):
        franka_state(fake_state(O_T_EE=SimpleNamespace(matrix=np.full((4, 4), np.nan))))


def test_error_names_of_an_empty_set():
    assert error_names("[]") == ()


def test_gravity_the_robot_adds_is_taken_off():
    tp = path()
    tau_arm = G + np.array([0.3, -0.2, 0.1, 0.0, 0.05, 0.0, 0.0])
    tp.command(tau_arm, for_tick=0)
    c = tp.cycle(1, np.zeros(7), np.zeros(7))
    assert not c.holding and not c.ramped and c.torque_age_ticks == 1
    np.testing.assert_allclose(c.tau_sent_nm, tau_arm - G)


def test_a_step_beyond_the_rate_limit_is_ramped():
    tp = path()
    tp.command(G + np.array([5.0, 0, 0, 0, 0, 0, 0]), for_tick=0)
    sent = [tp.cycle(t, np.zeros(7), np.zeros(7)) for t in range(1, 8)]
    joint1 = [c.tau_sent_nm[0] for c in sent[:5]]
    np.testing.assert_allclose(joint1, [1.0, 2.0, 3.0, 4.0, 5.0])  # 1000 N·m/s × 1 ms a cycle
    assert [c.ramped for c in sent[:5]] == [True, True, True, True, False]
    assert np.all(np.abs(np.diff([c.tau_sent_nm for c in sent], axis=0)) <= 1.0 + 1e-12)
    # a missed robot cycle (tick 8 -> 10) allows twice the step
    tp.command(G + np.array([-5.0, 0, 0, 0, 0, 0, 0]), for_tick=7)
    assert tp.cycle(8, np.zeros(7), np.zeros(7)).tau_sent_nm[0] == pytest.approx(4.0)
    assert tp.cycle(10, np.zeros(7), np.zeros(7)).tau_sent_nm[0] == pytest.approx(2.0)


def test_a_torque_beyond_the_limits_is_refused_with_a_reason():
    tp = path()
    tp.command(G, for_tick=0)
    bad = G.copy()
    bad[4] = 12.5
    with pytest.raises(Refused, match=r"joint 5 at 12.5 N·m is beyond its limit ±12 N·m") as exc:
        tp.command(bad, for_tick=1)
    assert exc.value.reason == "beyond_limit" and tp.counters["refused"] == 1
    c = tp.cycle(1, np.zeros(7), np.zeros(7))  # the previous command stands
    np.testing.assert_allclose(c.tau_sent_nm, np.zeros(7))
    with pytest.raises(Refused, match="expected 7"):
        tp.command([1.0, float("nan")] + [0.0] * 5, for_tick=2)
    assert TAU_MAX_NM.tolist() == [87.0] * 4 + [12.0] * 3


def test_a_stale_command_holds_by_damping_and_a_fresh_one_resumes():
    tp = path(arm_timeout_ticks=3)
    qd = np.array([0.01, -0.02, 0.0, 0.0, 0.0, 0.0, 0.0])  # slow: the damping target is within one step
    assert tp.cycle(0, np.zeros(7), qd).holding  # no command yet
    tp.command(G, for_tick=0)
    assert [tp.cycle(t, np.zeros(7), qd).holding for t in (1, 2, 3)] == [False] * 3
    c = tp.cycle(4, np.zeros(7), qd)
    assert c.holding and c.torque_age_ticks is None
    np.testing.assert_allclose(c.target_nm, -(M @ qd) / 0.02)  # the sim's hold, less gravity
    tp.command(G, for_tick=10)
    assert not tp.cycle(11, np.zeros(7), qd).holding
    assert tp.counters["holds"] == 1 and tp.counters["hold_cycles"] == 2


def test_an_older_command_is_refused_and_a_restart_ramps_from_zero():
    tp = path()
    tp.command(G, for_tick=5)
    with pytest.raises(Refused) as exc:
        tp.command(G, for_tick=4)
    assert exc.value.reason == "older"
    tp.command(G + 3.0, for_tick=6)
    for t in range(7, 12):
        tp.cycle(t, np.zeros(7), np.zeros(7))
    tp.restart()
    tp.command(G + 3.0, for_tick=12)
    np.testing.assert_allclose(tp.cycle(13, np.zeros(7), np.zeros(7)).tau_sent_nm, np.ones(7))


def test_a_new_run_drops_the_old_runs_command():
    tp = path()
    tp.command(G, for_tick=5000)
    assert not tp.cycle(5001, np.zeros(7), np.zeros(7)).holding
    tp.new_run()  # the robot's clock started again: tick 3 of the new run
    assert tp.cycle(3, np.zeros(7), np.zeros(7)).holding
    tp.command(G, for_tick=3)  # not "older" than the old run's 5000
    assert not tp.cycle(4, np.zeros(7), np.zeros(7)).holding


def test_limits_are_checked():
    with pytest.raises(FrankaError, match="arm_timeout_ticks"):
        FrankaLimits(arm_timeout_ticks=0)
    with pytest.raises(FrankaError, match="tau_max_nm"):
        FrankaLimits(tau_max_nm=np.ones(6))


def test_recovery_policy():
    assert classify_end("NetworkException", "libfranka: Connection closed") == "disconnected"
    assert classify_end("ControlException", "libfranka: Move command aborted: motion aborted by reflex!") == (
        "fault"
    )
    r = Recovery(retry_s=0.2, reconnect_s=1.0)
    assert r.action(0.0) == "reconnect"
    r.tried(0.0)
    assert r.action(0.5) == "wait" and r.action(1.0) == "reconnect"
    r.running(1.1)
    assert r.action(1.2) == "none"
    r.ended(2.0, "TorqueSignalTimeoutException", "no torque for 0.05 s")
    assert r.state == "fault" and "TorqueSignalTimeout" in r.reason and r.action(2.0) == "recover"
    r.tried(2.0)
    assert r.action(2.1) == "wait" and r.action(2.25) == "recover"
    r.ended(3.0, "NetworkException", "connection lost")
    r.ended(3.1, "NetworkException", "connection lost")
    assert r.state == "disconnected" and r.disconnects == 1 and r.faults == 1


def test_the_service_model_is_the_robot_files_dynamics():
    """ArmModel (services/franka/service.py): g(q) is MuJoCo's bias at rest, M(q) its mass matrix, on the arm's
    joints, at seeded random configurations (and after moving away and back: no stale cache)."""
    import mujoco

    from services.franka.service import ArmModel
    from sim.model import dof_index, qpos_index
    from sim.robot import load_robot

    robot = load_robot()
    model = ArmModel(robot)
    d = mujoco.MjData(model.model)
    qadr, vadr = qpos_index(model.model, robot)[1], dof_index(model.model, robot)[1]
    M = np.zeros((model.model.nv, model.model.nv))
    rng = np.random.default_rng(0)
    for q in [*rng.uniform(robot.q_lower, robot.q_upper, (3, 7)), np.zeros(7)]:
        d.qpos[qadr] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(model.model, d)
        mujoco.mj_fullM(model.model, d, M)
        np.testing.assert_allclose(model.gravity(q), d.qfrc_bias[vadr], atol=1e-9)
        np.testing.assert_allclose(model.mass(q), M[np.ix_(vadr, vadr)], atol=1e-9)
        np.testing.assert_allclose(model.gravity(q), d.qfrc_bias[vadr], atol=1e-9)
    assert np.abs(model.gravity(np.zeros(7))).max() > 1.0  # gravity loads the shoulder at the zero pose


def _base_state(tick: int, run_id: int = 7, **kw) -> pb.BaseState:
    fields = dict(
        tick=tick,
        clock_run_id=run_id,
        x=1.0,
        y=2.0,
        yaw=np.pi / 2,
        v=0.1,
        omega=0.2,
        v_lateral=0.01,
        x_true=1.001,
        y_true=2.0,
        yaw_true=np.pi / 2,
        v_true=0.1,
        omega_true=0.2,
        v_lateral_true=0.01,
        source="profile",
    )
    fields.update(kw)
    return pb.BaseState(**fields)


def test_a_base_sims_state_is_moved_on_to_the_robots_tick_and_held_when_stale():
    track = BaseTrack(timeout_ticks=100)
    assert track.at(5, 7) is None and not track.has_state
    assert track.take(_base_state(10), run_id=7, robot_tick=11)
    b = track.at(12, 7)  # 2 ms on at v = 0.1 m/s forward (world +y at yaw 90°), 0.01 m/s sideways (-x)
    np.testing.assert_allclose(b.pose, (1.0 - 0.01 * 0.002, 2.0 + 0.1 * 0.002, np.pi / 2 + 0.2 * 0.002))
    np.testing.assert_allclose(b.pose_true[0], 1.001 - 0.01 * 0.002)
    assert (b.v_mps, b.omega_radps, b.v_lateral_mps) == (0.1, 0.2, 0.01) and not b.holding
    # older than the one held: not taken
    assert not track.take(_base_state(9), run_id=7, robot_tick=12)
    assert track.counters["base_states_older"] == 1
    # ahead of the robot (of its run): refused with both ticks named
    with pytest.raises(FrankaError, match="tick 20 is ahead of the robot's tick 12"):
        track.take(_base_state(20), run_id=7, robot_tick=12)
    # stale: standing where it was, holding
    s = track.at(10 + 101, 7)
    assert s.pose == (1.0, 2.0, np.pi / 2) and s.v_mps == 0.0 and s.holding
    assert track.counters["base_stale_ticks"] == 1
    # another robot run's state (a reconnect): the base standing there, not moved on, not stale
    o = track.at(3, 8)
    assert o.pose == (1.0, 2.0, np.pi / 2) and o.v_mps == 0.0 and not o.holding


def test_the_state_carries_the_base_sims_base_and_the_ee_through_it():
    fs = franka_state(fake_state())
    track = BaseTrack()
    track.take(_base_state(7), run_id=7, robot_tick=7)
    msg = fill_state_msg(
        pb.RobotState(),
        fs,
        tick=7,
        base=track.at(7, 7),
        mount=Mount(),
        arm_holding=False,
        rejected_commands=0,
        task_time_ns=7_000_000,
    )
    assert (msg.base_x, msg.base_y, msg.base_v, msg.base_omega) == (1.0, 2.0, 0.1, 0.2)
    assert msg.base_x_true == 1.001 and msg.base_v_lateral == 0.01
    # the flange at (0.5, 0, 0.6) in the arm base; the base turned 90°: the EE 0.5 m along world +y
    np.testing.assert_allclose((msg.T_world_ee.x, msg.T_world_ee.y), (1.0, 2.5), atol=1e-12)
    np.testing.assert_allclose(msg.T_world_ee_true.x, 1.001, atol=1e-12)
    assert BaseAt.standing((0.0, 0.0, 0.0)).fidelity == msg.fidelity == "franka"
