"""services.bus.validate: each bad input a consumer can be sent is rejected with its reason (pure)."""

import math

import numpy as np
import pytest

from schemas import codec
from schemas import irmpc_pb2 as pb
from services.bus import BadInput
from services.bus.validate import (
    COMMAND_BEHIND_PERIODS,
    HORIZON_WINDOW_NS,
    STATE_MAX_JUMP_TICKS,
    ContentCheck,
    Rejected,
    StateSequence,
    check_arm_torque,
    check_base_cmd,
    check_base_state,
    check_ee_horizon,
    check_encoding,
    check_joint_plan,
    check_robot_state,
    check_tick_window,
    parse,
)

U64_MAX = 2**64 - 1


def reason(fn, *args) -> str:
    with pytest.raises(Rejected) as info:
        fn(*args)
    return info.value.reason


def good_state(tick: int = 100, n_joints: int = 7) -> pb.RobotState:
    msg = pb.RobotState(tick=tick, q=[0.1] * n_joints, qd=[0.0] * n_joints, tau=[1.0] * n_joints, base_x=1.0)
    msg.header.sim_time_ns = tick * 1_000_000
    msg.header.run_id = 42
    msg.T_world_ee.qw = 1.0
    return msg


@pytest.mark.parametrize(
    "encoding, why",
    [
        ("zenoh/bytes", "missing"),  # a put without an encoding
        ("", "missing"),
        ("application/protobuf", "names no type"),
        (codec.encoding_for(pb.BaseCmd), "another type"),
        ("application/json", "not protobuf"),
    ],
)
def test_an_encoding_that_does_not_name_the_type_is_rejected(encoding, why):
    assert reason(check_encoding, encoding, pb.ArmTorque) == "encoding", why
    check_encoding(codec.encoding_for(pb.ArmTorque), pb.ArmTorque)


def test_random_bytes_either_do_not_parse_or_fail_the_message_checks():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        payload = rng.integers(0, 256, size=int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
        for msg_type, check in ((pb.ArmTorque, check_arm_torque), (pb.RobotState, check_robot_state)):
            with pytest.raises(Rejected):
                check(parse(payload, msg_type), 7)


def test_a_valid_message_of_another_type_fails_the_checks_when_it_parses():
    other = pb.IrmQuery(sigma_m=0.3, base_x=[1.0, 2.0]).SerializeToString()
    with pytest.raises(Rejected):
        check_arm_torque(parse(other, pb.ArmTorque), 7)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e308])
def test_non_finite_and_huge_values_are_rejected(bad):
    tau = [0.0] * 7
    tau[3] = bad
    want = "huge" if math.isfinite(bad) else "not_finite"
    assert reason(check_arm_torque, pb.ArmTorque(tau=tau), 7) == want
    assert reason(check_base_cmd, pb.BaseCmd(v=bad)) == want
    assert reason(check_base_cmd, pb.BaseCmd(vy=bad)) == want  # an omni base's sideways speed
    state = good_state()
    state.qd[2] = bad
    assert reason(check_robot_state, state, 7) == want
    state = good_state()
    state.T_world_ee.z = bad
    assert reason(check_robot_state, state, 7) == want


def test_wrong_lengths_are_rejected():
    assert reason(check_arm_torque, pb.ArmTorque(tau=[0.0] * 6), 7) == "length"
    assert reason(check_arm_torque, pb.ArmTorque(tau=[0.0] * 8), 7) == "length"
    state = good_state()
    del state.q[-1]
    assert reason(check_robot_state, state, 7) == "length"
    check_arm_torque(pb.ArmTorque(tau=[0.0] * 7), 7)
    check_robot_state(good_state(), 7)


def test_the_joint_count_is_the_consumer_s_robot_s():
    # a 6-joint arm (the UR5): its own messages pass, a 7-joint one's are the wrong length
    check_arm_torque(pb.ArmTorque(tau=[0.0] * 6), 6)
    check_robot_state(good_state(n_joints=6), 6)
    assert reason(check_arm_torque, pb.ArmTorque(tau=[0.0] * 7), 6) == "length"
    assert reason(check_robot_state, good_state(), 6) == "length"
    plan = pb.JointPlan(n_steps=2, q=[0.0] * 12, sim_time_ns=[0, 1])
    check_joint_plan(plan, 6, 0)
    assert reason(check_joint_plan, plan, 7, 0) == "length"


@pytest.mark.parametrize(
    "cov, want",
    [
        ([1e-5] * 8, "length"),  # not 3x3
        ([1e-5, 0, 0, 0, 1e-5, 0, 0, 0, math.nan], "not_finite"),
        ([1e-5, 0, 0, 0, -1e-5, 0, 0, 0, 1e-6], "bad_value"),  # a negative variance
        ([1e-5, 2e-6, 0, 0, 1e-5, 0, 0, 0, 1e-6], "bad_value"),  # not symmetric
    ],
)
def test_a_base_pose_covariance_must_be_a_3x3_covariance_or_none(cov, want):
    state = good_state()
    state.base_pose_cov[:] = cov
    assert reason(check_robot_state, state, 7) == want
    good = good_state()
    good.base_pose_cov[:] = [1.6e-5, 2e-6, 3e-6, 2e-6, 1.9e-5, 4e-6, 3e-6, 4e-6, 4e-6]
    check_robot_state(good, 7)
    check_robot_state(good_state(), 7)  # none: an exact estimate


def test_commands_far_ahead_or_behind_the_consumer_s_tick_are_rejected():
    behind = COMMAND_BEHIND_PERIODS * 50
    assert reason(check_tick_window, "for_tick", U64_MAX, 1000, behind) == "tick_ahead"
    assert reason(check_tick_window, "for_tick", 1001, 1000, behind) == "tick_ahead"
    assert reason(check_tick_window, "for_tick", 0, 1000, behind) == "tick_behind"
    check_tick_window("for_tick", 1000, 1000, behind=behind)
    check_tick_window("for_tick", 1000 - behind, 1000, behind=behind)


def test_states_must_continue_the_sim_s_run_and_a_new_run_id_is_the_restart():
    seq = StateSequence()
    assert seq.check(42, 500) == "first"
    assert seq.check(42, 501) == "next"
    assert seq.check(42, 501) == "duplicate"
    assert reason(seq.check, 42, 501 + 10**9) == "tick_ahead"
    assert reason(seq.check, 42, 501 + STATE_MAX_JUMP_TICKS + 1) == "tick_ahead"
    assert reason(seq.check, 42, 0) == "tick_behind"  # tick 0 of the same run is no restart
    assert seq.check(42, 502) == "next"  # the stream was not moved by what was rejected
    assert seq.check(43, 0) == "restart"  # the sim announced a new run
    assert seq.check(43, 1) == "next"


def test_horizons_and_plans_are_checked_for_lengths_values_and_stamps():
    h = pb.EeHorizon()
    h.header.sim_time_ns = 1_000_000_000
    for k in range(3):
        h.T_world_ee.add(qw=1.0, x=float(k))
        h.sim_time_ns.append(1_000_000_000 + k * 50_000_000)
    check_ee_horizon(h, 1_000_000_000)
    far = pb.EeHorizon()
    far.CopyFrom(h)
    far.header.sim_time_ns = 2**62
    assert reason(check_ee_horizon, far, 1_000_000_000) == "tick_ahead"
    check_ee_horizon(h, 1_000_000_000 - HORIZON_WINDOW_NS)
    nan = pb.EeHorizon()
    nan.CopyFrom(h)
    nan.T_world_ee[1].y = math.nan
    assert reason(check_ee_horizon, nan) == "not_finite"
    short = pb.EeHorizon()
    short.CopyFrom(h)
    del short.sim_time_ns[-1]
    assert reason(check_ee_horizon, short) == "length"
    assert reason(check_ee_horizon, pb.EeHorizon()) == "length"
    plan = pb.JointPlan(n_steps=2, q=[0.0] * 14, qd=[0.0] * 14, sim_time_ns=[0, 50_000_000])
    check_joint_plan(plan, 7, 0)
    plan.q[3] = math.inf
    assert reason(check_joint_plan, plan, 7, 0) == "not_finite"
    assert (
        reason(check_joint_plan, pb.JointPlan(n_steps=2, q=[0.0] * 13, sim_time_ns=[0, 1]), 7, 0) == "length"
    )


def test_rejections_are_counted_per_reason_and_key():
    bad = BadInput()
    bad.reject("irmpc/r/arm/torque", Rejected("tick_ahead", "x"))
    bad.reject("irmpc/r/arm/torque", Rejected("tick_ahead", "y"))
    bad.reject("irmpc/r/arm/torque", Rejected("length", "z"))
    assert bad.counters() == {
        "bad_input/tick_ahead@irmpc/r/arm/torque": 2,
        "bad_input/length@irmpc/r/arm/torque": 1,
    }


def test_a_recorder_keeps_history_but_not_far_ahead_copies_or_bad_states():
    check = ContentCheck(7)
    key = "irmpc/r/sim/state"
    assert check(key, good_state(100)) is None
    assert check(key, good_state(101)) is None
    assert check(key, good_state(50)) is None  # behind: history a restarted recorder fetched
    assert check(key, good_state(50)).startswith("duplicate")  # a copy of a recorded state
    assert check(key, good_state(100 + 10**9)).startswith("tick_ahead")
    assert check(key, good_state(102)) is None
    nan = good_state(103)
    nan.q[0] = math.nan
    assert check(key, nan).startswith("not_finite")
    restarted = good_state(0)
    restarted.header.run_id = 43
    assert check(key, restarted) is None  # a new run: its own ticks
    assert check("irmpc/r/arm/torque", pb.ArmTorque(tau=[0.0] * 6)).startswith("length")
    assert check("irmpc/r/irm/answer", pb.IrmAnswer()) is None  # topics without checks


def test_a_consumer_cut_off_for_a_while_takes_the_stream_again_but_one_stray_state_does_not_move_it():
    seq = StateSequence()
    seq.check(42, 100)
    assert reason(seq.check, 42, 100 + 10**9) == "tick_ahead"
    assert seq.check(42, 101) == "next"  # the stream goes on; the stray is forgotten
    assert reason(seq.check, 42, 101 + 10**9) == "tick_ahead"
    assert reason(seq.check, 42, 7 + 10**9 * 3) == "tick_ahead"  # strays that do not continue each other
    assert reason(seq.check, 42, 8 + 10**9 * 5) == "tick_ahead"
    assert seq.check(42, 102) == "next"
    # the sim seen again after a gap of 3000 ticks (realtime, the link was down): three states in a row
    assert reason(seq.check, 42, 3102) == "tick_ahead"
    assert reason(seq.check, 42, 3103) == "tick_ahead"
    assert seq.check(42, 3104) == "resync"
    assert seq.check(42, 3105) == "next"
    assert reason(seq.check, 42, 102) == "tick_behind"


def test_base_state_from_a_base_only_sim():
    from schemas.examples import example

    check_base_state(example("sim/base_state"))
    cases = [
        ({"v": math.nan}, "not_finite", "base[3]"),
        ({"x_true": math.inf}, "not_finite", "base truth[0]"),
        ({"yaw": 1e300}, "huge", "base[2]"),
        ({"source": "wheels"}, "bad_value", "valid: profile, mpc, none"),
    ]
    for change, reason, named in cases:
        msg = example("sim/base_state")
        for k, v in change.items():
            setattr(msg, k, v)
        with pytest.raises(Rejected) as err:
            check_base_state(msg)
        assert err.value.reason == reason and named in err.value.detail, (change, err.value.detail)
    msg = example("sim/base_state")
    msg.pose_cov[:] = [1.0, 0.0]
    with pytest.raises(Rejected, match="base_pose_cov has 2 values"):
        check_base_state(msg)
    assert ContentCheck(7)("irmpc/r/sim/base_state", msg).startswith("length")
