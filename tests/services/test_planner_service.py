"""The planner service (wholebody, offset, fixed) over real Zenoh with the sim and the arm as processes, and
the arm's null-space posture term that takes the wholebody joint plan.

Each planner drives the base through `mpc/cmd_vel` in lockstep on a shortened linear path: the EE tracks
within a millimetre, every MPC tick has a plan, and for wholebody (arm in `--nullspace posture`) every joint
plan reaches the arm and steers its null space (counted in the arm's own status).
"""

from __future__ import annotations

import argparse
from collections import Counter
from contextlib import ExitStack

import numpy as np
import pytest

from schemas import irmpc_pb2 as pb
from services.arm.core import (
    ArmController,
    ArmControllerError,
    ArmMeasurement,
    HorizonSampler,
    JointPlanTrack,
    PostureBook,
    joint_plan_from_msg,
)
from services.errors import ServicesError
from services.planner.core import plan_message
from services.planner.service import PlannerCore, PlannerServiceConfig, add_arguments, joint_plan_message
from services.planning import dynamics
from services.planning.horizon import EeHorizon, Horizon
from services.settings import settings_from_args, settings_to_argv
from sim.scenario import load_scenario
from tests.procs import start
from tests.services.loop_procs import peer_bus, recorded, states
from tests.services.test_mpc_service import PERIOD, SVC, _arm, _ee_errors, _last_status, _sim

SC = load_scenario("linear")


def _horizon(t_ns: int, n: int = 21, dt_ns: int = 100_000_000) -> EeHorizon:
    times = t_ns + dt_ns * np.arange(n, dtype=np.int64)
    return EeHorizon(times, np.stack([SC.trajectory.sample_world_T(t * 1e-9) for t in times]))


# ------------------------------------------------------------------------------------------ pure parts


def test_posture_term_acts_only_in_the_null_space_and_replaces_the_manipulability_gradient():
    # at the start pose, the EE on its reference (waiting at the first waypoint): torques stay unclamped
    meas = ArmMeasurement(500, 500_000_000, SC.base_start, 0.0, 0.0, SC.q_start, np.full(7, 0.01))
    target = SC.q_start + np.array([0.3, -0.2, 0.25, 0.1, -0.3, 0.2, 0.4])
    out = {}
    for mode in ("manip", "posture"):
        ctrl = ArmController(SC.trajectory, nullspace=mode)
        plain = ctrl.step(meas)
        ctrl.reset()
        steered = ctrl.step(meas, q_posture=target)
        assert not (plain.clamped or steered.clamped)
        base, with_target = plain.tau, steered.tau
        M, _ = ctrl.dyn.compute(meas.q, meas.qd, meas.base_pose, np.zeros(3))
        J = ctrl.kin.compute(meas.q, meas.qd).jacobian
        dqdd = np.linalg.solve(M, with_target - base)  # the change of the commanded joint acceleration
        assert np.linalg.norm(dqdd) > 1e-2  # the target changes something ...
        np.testing.assert_allclose(
            J @ dqdd, 0.0, atol=1e-9 * max(1.0, np.linalg.norm(dqdd))
        )  # ... not the EE
        out[mode] = dqdd
    # "posture" drops α ∇H while a target is given: the two modes differ by exactly the projected α ∇H
    assert np.linalg.norm(out["manip"] - out["posture"]) > 1e-6
    with pytest.raises(ArmControllerError, match="7 finite"):
        ArmController(SC.trajectory).step(meas, q_posture=np.full(7, np.nan))
    with pytest.raises(ArmControllerError, match="valid: manip, posture"):
        ArmController(SC.trajectory, nullspace="both")


def test_joint_plan_track_interpolates_inside_its_span_only():
    t = np.array([1_000_000_000, 1_100_000_000, 1_200_000_000])
    q = np.stack([np.zeros(7), np.ones(7), 3 * np.ones(7)])
    track = JointPlanTrack(t, q, "wholebody")
    np.testing.assert_allclose(track.at(1_050_000_000), 0.5)
    np.testing.assert_allclose(track.at(1_150_000_000), 2.0)
    np.testing.assert_allclose(track.at(1_200_000_000), 3.0)
    assert track.at(999_999_999) is None and track.at(1_200_000_001) is None
    with pytest.raises(ArmControllerError, match="strictly increasing"):
        JointPlanTrack(t[::-1], q)


def test_wholebody_core_gives_a_joint_plan_that_round_trips_through_the_message():
    core = PlannerCore("wholebody", period_s=0.05)
    out = core.step(0, SC.base_start, np.zeros(2), SC.q_start, _horizon(0))
    assert out.status == "solved" and out.joint_q.shape == (11, 7) and out.joint_qd.shape == (11, 7)
    np.testing.assert_array_equal(out.joint_q[0], SC.q_start)  # row 0: the measured configuration
    msg = joint_plan_message(out, 0, "wholebody")
    back = pb.JointPlan()
    back.ParseFromString(msg.SerializeToString())
    track = joint_plan_from_msg(back, 7)
    np.testing.assert_array_equal(track.q, out.joint_q)
    assert track.planner == "wholebody" and track.end_ns == 1_000_000_000


@pytest.mark.parametrize("name", ["wholebody", "offset", "fixed"])
def test_planner_core_refuses_bad_input_and_holds_the_base(name):
    core = PlannerCore(name, period_s=0.05)
    bad_ee = _horizon(0)
    T = bad_ee.T_world_ee.copy()
    T[3, 0, 3] = np.nan
    for args, why in (
        ((SC.base_start, np.zeros(2), np.full(7, np.nan), _horizon(0)), "bad_state"),
        ((SC.base_start, np.zeros(2), SC.q_start, EeHorizon(bad_ee.sim_time_ns, T)), "bad_ee_horizon:nan"),
        ((SC.base_start, np.zeros(2), SC.q_start, None), "no_ee_horizon"),
    ):
        out = core.step(0, *args)
        assert (out.status, out.v_mps, out.omega_radps, out.joint_q) == ("refused", 0.0, 0.0, None)
        assert out.reason.startswith(why)


def test_posture_book_gives_the_newest_plan_one_period_old_and_drops_the_older():
    book = PostureBook(mpc_period_ticks=50, keep=3)
    t = np.arange(11, dtype=np.int64) * 100_000_000
    plans = [JointPlanTrack(t + k * 50_000_000, np.full((11, 7), float(k))) for k in range(3)]
    for p in reversed(plans):  # arrival order does not matter: kept by start time
        book.add(p)
    assert len(book) == 3 and book.target(0, 0) is None  # tick 0: no period has passed
    # at 75 ms a plan must have started by 25 ms: plan 0 (plan 1 started at 50 ms, too fresh)
    np.testing.assert_array_equal(book.target(75_000_000, 75), plans[0].at(75_000_000))
    assert len(book) == 3
    np.testing.assert_array_equal(book.target(150_000_000, 150), plans[2].at(150_000_000))
    assert len(book) == 1  # plans 0 and 1 are superseded
    assert book.target(10_000_000_000, 10_000) is None  # past the plan's end: not fresh
    for k in range(5):
        book.add(JointPlanTrack(t + (k + 3) * 50_000_000, np.zeros((11, 7))))
    assert len(book) == 3  # keep
    book.clear()
    assert not book and book.target(150_000_000, 150) is None


def test_horizon_sampler_samples_the_trajectory_from_the_task_time_and_holds_a_paused_task():
    sampler = HorizonSampler(SC.trajectory, steps=20, dt_s=0.05)
    msg = sampler.message(2_000_000_000, task_ns=1_500_000_000)
    assert msg.header.sim_time_ns == 2_000_000_000 and len(msg.T_world_ee) == 20 and len(msg.twist) == 120
    assert list(msg.sim_time_ns) == [2_000_000_000 + k * 50_000_000 for k in range(20)]
    for k in (0, 7, 19):
        smp = SC.trajectory.sample(1.5 + k * 0.05)
        p = msg.T_world_ee[k]
        np.testing.assert_array_equal(
            [p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz], np.r_[smp.pos_m, smp.quat_wxyz]
        )
        np.testing.assert_array_equal(msg.twist[6 * k : 6 * k + 6], np.r_[smp.vel_mps, smp.omega_radps])
    assert sampler.message(1_500_000_000).T_world_ee == msg.T_world_ee  # no task time: the sim time
    held = sampler.message(2_000_000_000, task_ns=1_500_000_000, paused=True)
    assert all(p == held.T_world_ee[0] for p in held.T_world_ee) and held.T_world_ee[0] == msg.T_world_ee[0]
    assert not any(held.twist)


def _state_msg(tick: int, base, v_omega, q, qd) -> pb.RobotState:
    msg = pb.RobotState(tick=tick, base_x=base[0], base_y=base[1], base_yaw=base[2])
    msg.base_v, msg.base_omega = v_omega
    msg.header.sim_time_ns = tick * 1_000_000
    msg.q.extend(q)
    msg.qd.extend(qd)
    return msg


@pytest.mark.parametrize("name", ["wholebody", "offset"])
def test_planner_core_tick_plans_from_the_state_predicted_under_the_last_command(name):
    """`tick` (what the service and the in-process runner run): the state rolled forward by the command
    delay under the previous tick's command, the joints at their rates, the horizon extended; then `step`."""
    delay_ns = 50_000_000
    core, ref = PlannerCore(name, period_s=0.05), PlannerCore(name, period_s=0.05)
    qd = np.full(7, 0.01)
    first = core.tick(
        _state_msg(0, SC.base_start, (0.0, 0.0), SC.q_start, qd),
        Horizon(0, _horizon(0), np.zeros(3)),
        delay_ns,
    )
    assert first.status == "solved"
    base = np.asarray(SC.base_start) + [0.01, 0.0, 0.0]
    msg = _state_msg(50, base, (0.3, 0.1), SC.q_start, qd)
    out = core.tick(msg, Horizon(50_000_000, _horizon(50_000_000), np.zeros(3)), delay_ns)
    # the same tick by hand, on a core that made the same first tick
    ref.step(
        delay_ns,
        SC.base_start,
        np.zeros(2),
        SC.q_start + qd * 0.05,
        Horizon(0, _horizon(0), np.zeros(3)).extended(delay_ns + core.reach_ns, 100_000_000),
    )
    last = np.array([first.v_mps, first.omega_radps])
    stamp = 50_000_000 + delay_ns
    ee = Horizon(50_000_000, _horizon(50_000_000), np.zeros(3)).extended(stamp + core.reach_ns, 100_000_000)
    by_hand = ref.step(stamp, dynamics.step(base, last, 0.05), last, SC.q_start + qd * 0.05, ee)
    assert (out.v_mps, out.omega_radps) == (by_hand.v_mps, by_hand.omega_radps)
    np.testing.assert_array_equal(out.base_plan, by_hand.base_plan)
    assert core.reach_ns == (1_000_000_000 if name == "wholebody" else 0)
    # no horizon: refused, and the base held
    held = core.tick(msg, None, delay_ns)
    assert (held.status, held.reason, held.v_mps) == ("refused", "no_ee_horizon", 0.0)


def test_omni_wholebody_core_ticks_with_the_sideways_speed_and_sends_it():
    """base_kind="omni": the state's base_v_lateral is the measured vy, the delay is predicted under the
    last (vx, vy, ω), and the command and its plan message carry vy."""
    delay_ns = 50_000_000
    core = PlannerCore("wholebody", period_s=0.05, base_kind="omni")
    assert core.model is dynamics.OMNI and core.wholebody.n_base == 3
    ee = _horizon(0)
    T = ee.T_world_ee.copy()
    T[:, 1, 3] += 0.8  # the EE reference 0.8 m to the base's left (world y; the Scout starts at yaw 0)
    first = core.tick(
        _state_msg(0, SC.base_start, (0.0, 0.0), SC.q_start, np.zeros(7)),
        Horizon(0, EeHorizon(ee.sim_time_ns, T), np.zeros(3)),
        delay_ns,
    )
    assert first.status == "solved" and first.vy_mps > 0.01
    np.testing.assert_array_equal(core._last_cmd, [first.v_mps, first.vy_mps, first.omega_radps])
    msg = plan_message(first, 0)
    assert list(msg.vy) == [first.vy_mps] and list(msg.omega) == [first.omega_radps]
    refused = core.step(0, SC.base_start, np.zeros(2), SC.q_start, ee)  # a (v, ω) twist for an omni base
    assert refused.status == "refused" and refused.reason.startswith("bad_state: shapes")
    # the sideways speed measured (base_v_lateral) anchors the first step's rate limit
    core.reset()
    state = _state_msg(0, SC.base_start, (0.0, 0.0), SC.q_start, np.zeros(7))
    state.base_v_lateral = 0.3
    out = core.tick(state, Horizon(0, ee, np.zeros(3)))
    dv_max = core.wholebody.limits.dvw_max[1]
    assert out.status == "solved" and abs(out.vy_mps - 0.3) <= dv_max + 1e-6  # QP tolerance 1e-6
    unicycle = PlannerCore("wholebody", period_s=0.05)
    assert unicycle.model is dynamics.UNICYCLE and len(plan_message(unicycle.step(
        0, SC.base_start, np.zeros(2), SC.q_start, ee), 0).vy) == 0  # fmt: skip


# ------------------------------------------------------------------------------------------ closed loops


@pytest.mark.slow
@pytest.mark.parametrize("name", ["wholebody", "offset", "fixed"])
def test_planner_closed_loop_over_zenoh(tmp_path, name):
    # a fixed base has the EE out of reach after ~3 s: it starts 0.82 m ahead and is 1.02 m ahead at 4 s
    duration_s = 3.0 if name == "fixed" else 4.0
    n_ticks = int(duration_s * 1000)
    bus, out = peer_bus(), tmp_path / f"{name}.mcap"
    arm_args = _arm(bus) + (["--nullspace", "posture"] if name == "wholebody" else [])
    planner_args = [SVC, "planner", *bus.connect_args(), "--planner", name, "--scenario", "linear"]
    planner_args += ["--mpc-period-ticks", str(PERIOD)]
    with ExitStack() as stack:
        sim = stack.enter_context(
            start(
                [*_sim(bus, duration_s, "arm,planner,recorder"), "--base-service", "planner"],
                ready="irmpc sim: ready",
            )
        )
        rec = stack.enter_context(
            start([SVC, "recorder", "--out", str(out), *bus.connect_args()], ready="irmpc recorder: ready")
        )
        arm = stack.enter_context(start(arm_args, ready="irmpc arm: ready", name="arm"))
        planner = stack.enter_context(start(planner_args, ready="irmpc planner: ready", timeout_s=60))
        assert sim.wait(240) == 0, sim.output()
        assert planner.stop() == 0, planner.output()
        assert arm.stop() == 0, arm.output()  # its last status goes out before the recorder stops
        assert rec.stop() == 0
        planner_summary = planner.json_out()
        sim_summary = sim.json_out()

    msgs = states(out, bus)
    assert [m.tick for m in msgs] == list(range(n_ticks + 1))
    assert sim_summary["counters"]["lockstep_timeouts"] == 0
    rms, mx = _ee_errors(SC, msgs)
    assert rms < 1e-3 and mx < 3e-3
    assert all(m.contacts == 0 for m in msgs)
    plans = recorded(out, bus.key("mpc/plan"), pb.MpcPlan)
    cmds = recorded(out, bus.key("mpc/cmd_vel"), pb.BaseCmd)
    mpc_ticks = list(range(0, n_ticks + 1, PERIOD))
    assert [p.header.sim_time_ns // 1_000_000 for p in plans] == mpc_ticks
    assert [c.for_tick for c in cmds] == mpc_ticks
    assert Counter(p.status for p in plans) == {"solved": len(plans)}
    assert all(p.header.source == "planner" for p in plans)
    arm_status = _last_status(out, bus, "arm")
    joint_plans = recorded(out, bus.key("planner/joint_plan"), pb.JointPlan)
    travel_m = msgs[-1].base_x - msgs[0].base_x
    extra = ""
    if name == "wholebody":
        assert len(joint_plans) == len(plans)
        assert all(j.n_steps == 11 and len(j.q) == 77 and j.planner == "wholebody" for j in joint_plans)
        assert arm_status.counters["joint_plans"] == len(joint_plans)  # every plan reached the arm
        # the plan of MPC tick k starts at k + P (the command delay) and steers the null space from k + 2P
        assert (
            arm_status.counters["posture_ticks"] == n_ticks + 1 - 2 * PERIOD
        )  # plans start one delay (P) late, used from start + P
        q_err = []
        for m in msgs[2 * PERIOD - 1 :: PERIOD]:  # the last tick of each plan's turn, its target the oldest
            target = joint_plan_from_msg(joint_plans[(m.tick - PERIOD) // PERIOD], 7).at(m.header.sim_time_ns)
            q_err.append(float(np.abs(np.array(m.q) - target).max()))
        extra = f", posture ticks {arm_status.counters['posture_ticks']}, max |q - q_plan| mean {np.mean(q_err):.2e} rad, max {np.max(q_err):.2e} rad"
        assert travel_m > 0.05
    else:
        assert not joint_plans and arm_status.counters["joint_plans"] == 0
        assert arm_status.counters["posture_ticks"] == 0
    if name == "fixed":
        assert all(c.v == 0 and c.omega == 0 for c in cmds)
        # zero commands: the base stands (the arm's reaction moves it by tens of µm in the physics)
        assert abs(travel_m) < 1e-3 and abs(msgs[-1].base_y - msgs[0].base_y) < 1e-3
    if name == "offset":
        assert travel_m > 0.05
    print(
        f"\nplanner {name}, {duration_s:.0f} s linear: EE RMS {rms * 1e3:.3f} mm, max {mx * 1e3:.3f} mm; base "
        f"x travel {travel_m:.3f} m; {len(plans)} plans, {len(joint_plans)} joint plans{extra}; tick [ms] "
        f"{planner_summary['tick_ms']}"
    )


def test_the_planner_flags_make_its_settings_once():
    def parse(argv):
        return add_arguments(argparse.ArgumentParser()).parse_args(argv)

    argv = ["--planner", "wholebody", "--mpc-period-ticks", "20", "--horizon-wait-ms", "5000"]
    cfg = settings_from_args(PlannerServiceConfig, parse([*argv, "--base-cmd-delay-periods", "0"]))
    assert (cfg.planner, cfg.mpc_period_ticks, cfg.cmd_delay_periods) == ("wholebody", 20, 0)
    assert cfg.horizon_wait_s == pytest.approx(5.0) and cfg.tick_s == 0.001 and cfg.scenario == "linear"
    assert settings_from_args(PlannerServiceConfig, parse(settings_to_argv(cfg))) == cfg
    with pytest.raises(ServicesError, match="--planner ''; valid: "):
        settings_from_args(PlannerServiceConfig, parse([]))  # required
    with pytest.raises(SystemExit):
        parse(["--planner", "nope"])
