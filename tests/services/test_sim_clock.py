"""The sim's scheduling (services/sim/clock.py), event by event, with no bus and no clock: the decisions
and the counters of the lockstep rules (which answer a tick waits for, skipped / stale / timed out, dead
services, base commands on MPC ticks, torque delay 0 and 1) and of the realtime rules (pacing, deadline
misses and resyncs, fresh inputs)."""

import pytest

from services.errors import ServicesError
from services.sim.clock import CLOCK_COUNTERS, HOLD, LockstepClock, LockstepStall, RealtimeClock, Step, Wait

TICK_S, START_S = 0.05, 30.0


def lockstep(**kw) -> LockstepClock:
    kw = {"tick_timeout_s": TICK_S, "start_timeout_s": START_S, **kw}
    return LockstepClock(**kw)


def counts(**nonzero) -> dict[str, int]:
    """The clock's counters, with those not named 0."""
    return {**dict.fromkeys(CLOCK_COUNTERS, 0), **nonzero}


def running(clock: LockstepClock, *services: str) -> LockstepClock:
    """The services alive, each past its first (slow) answer: the clock waits tick_timeout_s for them."""
    for s in services or ("arm",):
        clock.on_peer(s, True, 0.0)
        clock._joined.discard(s)  # as after its first answer
    return clock


def play_with_early_command(clock: LockstepClock, n_ticks: int, command_at: int) -> None:
    """Ticks 0..n_ticks-1 each answered by its torque; the base command of MPC tick 0 arrives while tick
    `command_at` waits."""
    for k in range(n_ticks):
        clock.on_published(k, 0.0)
        if k == command_at:
            clock.on_base_cmd(0, (0.1, 0.0), 0.0)
        clock.on_torque(k, f"tau{k}", 0.0)
        clock.on_stepped(k)


def step(clock, tick: int, now: float):
    """The core stepped tick; the state of tick + 1 published: the decision for it."""
    assert clock.on_stepped(tick) == HOLD
    return clock.on_published(tick + 1, now)


# ------------------------------------------------------------ lockstep: the torque of the tick


def test_nothing_to_decide_before_the_first_state_nor_while_the_core_steps():
    c = running(lockstep())
    assert c.decide() == HOLD and c.on_time(1.0) == HOLD
    assert c.on_torque(0, "early", 0.0) == HOLD  # kept for its tick
    assert c.on_published(0, 1.0) == Step(0, "early", None, ())
    assert c.on_stepped(0) == HOLD and c.on_time(9.0) == HOLD
    assert c.counters == counts()


def test_the_torque_of_the_tick_steps_it_and_the_decision_stands_until_the_step():
    c = running(lockstep())
    assert c.on_published(0, 1.0) == Wait(1.0 + TICK_S)
    assert c.awaited("torque") == 0 and c.awaited("base_cmd") is None
    assert c.on_torque(0, "tau0", 1.01) == Step(0, "tau0", None, ())
    assert c.on_time(2.0) == Step(0, "tau0", None, ()) and c.awaited("torque") is None  # no timeout now
    assert step(c, 0, 1.02) == Wait(1.02 + TICK_S)
    assert c.on_torque(1, "tau1", 1.03) == Step(1, "tau1", None, ())
    assert c.counters == counts()


def test_an_answer_to_a_later_tick_skips_the_awaited_one_and_is_kept_for_its_own():
    c = running(lockstep())
    c.on_published(5, 0.0)
    assert c.on_torque(6, "tau6", 0.001) == Step(5, None, None, ("torque_skipped",))
    assert c.counters == counts(torque_skipped=1)
    assert step(c, 5, 0.002) == Step(6, "tau6", None, ())  # no wait: it is there
    assert c.counters == counts(torque_skipped=1)


def test_a_later_answer_that_came_before_the_tick_was_published_skips_it_at_once():
    c = running(lockstep())
    c.on_published(5, 0.0)
    c.on_torque(5, "tau5", 0.001)
    assert c.on_torque(7, "tau7", 0.0015) == Step(5, "tau5", None, ())  # decided already; 7 kept
    assert step(c, 5, 0.002) == Step(6, None, None, ("torque_skipped",))
    assert step(c, 6, 0.003) == Step(7, "tau7", None, ())
    assert c.counters == counts(torque_skipped=1)


def test_answers_to_earlier_ticks_and_second_answers_are_dropped_as_stale():
    c = running(lockstep())
    c.on_published(3, 0.0)
    assert c.on_torque(1, "old", 0.001) == Wait(TICK_S)  # still waiting for 3
    assert c.counters == counts(torque_stale=1)
    assert c.on_torque(3, "tau3", 0.002) == Step(3, "tau3", None, ())
    assert c.on_torque(3, "again", 0.003) == Step(3, "tau3", None, ())  # kept until tick 4 drops it
    assert c.on_torque(3, "thrice", 0.003) == Step(3, "tau3", None, ())  # a second copy: dropped now
    assert c.counters == counts(torque_stale=2)
    assert step(c, 3, 0.004) == Wait(0.004 + TICK_S)
    assert c.counters == counts(torque_stale=3)
    assert c.on_torque(3, "late", 0.005) == Wait(0.004 + TICK_S)
    assert c.counters == counts(torque_stale=4)


def test_a_live_silent_service_is_waited_for_until_the_deadline_then_the_run_fails_never_steps_on():
    c = running(lockstep())
    assert c.on_published(0, 10.0) == Wait(10.0 + TICK_S)
    assert c.on_time(10.0 + TICK_S / 2) == Wait(10.0 + TICK_S)
    with pytest.raises(LockstepStall, match=r"arm is alive but sent no torque for tick 0 within 0.05 s"):
        c.on_time(10.0 + TICK_S)
    assert c.counters == counts()  # nothing stepped without it


def test_a_service_s_first_answer_after_its_token_appears_is_waited_for_start_timeout_s():
    c = lockstep()
    c.on_peer("arm", True, 0.0)
    assert c.on_published(0, 1.0) == Wait(1.0 + START_S)
    c.on_torque(0, "tau0", 2.0)
    assert step(c, 0, 2.0) == Wait(2.0 + TICK_S)  # then tick_timeout_s
    c.on_peer("arm", True, 2.01)  # a duplicate PUT: the same arm
    assert c.on_torque(1, "tau1", 2.02) == Step(1, "tau1", None, ())
    assert step(c, 1, 2.03) == Wait(2.03 + TICK_S)


def test_a_dead_service_is_not_waited_for_and_its_newest_answer_is_used_if_it_is_the_tick_s():
    c = lockstep()  # no token: the arm is not up (or died)
    assert c.on_published(0, 0.0) == Step(0, None, None, ())
    c.on_torque(0, "tau0", 0.001)
    c.on_torque(1, "tau1", 0.001)
    assert step(c, 0, 0.002) == Step(1, "tau1", None, ())  # the newest, of this tick
    c.on_torque(2, "tau2", 0.003)
    c.on_torque(3, "tau3", 0.003)
    assert step(c, 1, 0.004) == Step(2, None, None, ())  # the newest is of another tick: none
    assert step(c, 2, 0.005) == Step(3, None, None, ())  # the rest were dropped with it
    assert c.counters == counts()  # a dead service's leftovers are not counted


def test_a_service_that_dies_while_awaited_is_given_up_on_and_waited_for_again_when_back():
    c = running(lockstep())
    assert c.on_published(0, 0.0) == Wait(TICK_S)
    assert c.on_peer("arm", False, 0.01) == Step(0, None, None, ("lockstep_timeouts",))
    assert c.counters == counts(lockstep_timeouts=1)
    assert step(c, 0, 0.02) == Step(1, None, None, ())  # not waited for
    assert c.on_peer("arm", True, 0.03) == Step(1, None, None, ())  # decided already
    assert step(c, 1, 0.04) == Wait(0.04 + START_S)  # back: its first answer may be slow
    assert c.on_peer("mpc", False, 0.05) == Wait(0.04 + START_S)  # another service: no matter
    assert c.on_torque(2, "tau2", 0.5) == Step(2, "tau2", None, ())
    assert c.counters == counts(lockstep_timeouts=1)


def test_torque_delay_1_applies_the_torque_of_tick_k_at_k_plus_1():
    c = running(lockstep(torque_delay_ticks=1))
    assert c.on_published(0, 0.0) == Step(0, None, None, ())  # nothing computed before tick 0
    assert c.awaited("torque") is None
    assert step(c, 0, 0.001) == Wait(0.001 + TICK_S)
    assert c.awaited("torque") == 0
    assert c.on_torque(1, "tau1", 0.0015) == Step(1, None, None, ("torque_skipped",))  # the arm moved on
    assert step(c, 1, 0.002) == Step(2, "tau1", None, ())
    assert step(c, 2, 0.003) == Wait(0.003 + TICK_S)
    c.on_torque(2, "tau2", 0.0031)
    assert c.decide() == Step(3, "tau2", None, ())
    assert c.counters == counts(torque_skipped=1)


def test_torque_delay_1_takes_an_answer_that_came_while_the_core_stepped_without_waiting():
    c = running(lockstep(torque_delay_ticks=1))
    c.on_published(0, 0.0)
    c.on_stepped(0)
    c.on_torque(0, "tau0", 0.0005)  # computed from state 0 while tick 0 stepped
    assert c.on_published(1, 0.001) == Step(1, "tau0", None, ())
    assert c.counters == counts()


# ------------------------------------------------------------ lockstep: base commands


def test_base_commands_are_awaited_on_mpc_ticks_only_one_period_late():
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1), "arm", "mpc")
    for k in range(5):  # tick 0: no command computed a period before
        assert c.on_published(k, k * 1e-3) == Wait(k * 1e-3 + TICK_S)
        assert c.awaited("base_cmd") is None
        if k == 2:
            c.on_base_cmd(0, (0.1, 0.0), 0.002)  # computed from the state of MPC tick 0, kept for tick 5
        assert c.on_torque(k, f"tau{k}", k * 1e-3) == Step(k, f"tau{k}", None, ())
        c.on_stepped(k)
    assert c.on_published(5, 0.005) == Wait(0.005 + TICK_S)
    assert c.awaited("base_cmd") is None and c.awaited("torque") == 5
    assert c.on_torque(5, "tau5", 0.006) == Step(5, "tau5", (0.1, 0.0), ())
    c.on_stepped(5)
    for k in range(6, 9):
        c.on_published(k, 0.0)
        assert c.on_torque(k, f"tau{k}", 0.0) == Step(k, f"tau{k}", None, ())
        c.on_stepped(k)
    # the state of MPC tick 10 goes out only once the command of tick 5 is in (what the planner sent
    # before it, a whole-body joint plan, then reaches the arm before that state), yet it steers from 10
    assert c.on_published(9, 0.9) == Wait(0.9 + TICK_S)
    assert c.awaited("base_cmd") == 5 and c.awaited("torque") == 9
    assert c.on_torque(9, "tau9", 0.901) == Wait(0.9 + TICK_S)  # the command of tick 5 is missing
    assert c.on_base_cmd(5, (0.2, 0.1), 0.902) == Step(9, "tau9", None, ())
    c.on_stepped(9)
    assert c.on_published(10, 1.0) == Wait(1.0 + TICK_S)
    assert c.awaited("base_cmd") is None and c.awaited("torque") == 10
    assert c.on_torque(10, "tau10", 1.001) == Step(10, "tau10", (0.2, 0.1), ())
    assert c.counters == counts()


def test_a_base_command_awaited_early_is_not_counted_twice_when_its_planner_dies_or_skips():
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1), "arm", "mpc")
    play_with_early_command(c, 9, command_at=3)
    c.on_published(9, 0.0)
    assert c.awaited("base_cmd") == 5
    c.on_base_cmd(6, (0.3, 0.0), 0.0)  # a later tick's answer: the one of tick 5 is not coming
    assert c.on_torque(9, "tau9", 0.0) == Step(9, "tau9", None, ())
    c.on_stepped(9)
    assert c.counters == counts()  # counted where it is used, at tick 10
    assert c.on_published(10, 0.0) == Wait(TICK_S)
    assert c.on_torque(10, "tau10", 0.0) == Step(10, "tau10", None, ("base_cmd_skipped",))
    c.on_stepped(10)
    assert c.counters == counts(base_cmd_skipped=1)
    for k in range(11, 14):
        c.on_published(k, 0.0)
        c.on_torque(k, f"tau{k}", 0.0)
        c.on_stepped(k)
    c.on_published(14, 0.0)
    assert c.awaited("base_cmd") == 10
    c.on_peer("mpc", False, 0.0)  # its planner dies while awaited early: no timeout for this step
    assert c.on_torque(14, "tau14", 0.0) == Step(14, "tau14", None, ())
    c.on_stepped(14)
    assert c.on_published(15, 0.0) == Wait(TICK_S)
    assert c.on_torque(15, "tau15", 0.0) == Step(15, "tau15", None, ())
    assert c.counters == counts(base_cmd_skipped=1)


def test_base_command_delay_0_awaits_the_command_of_the_mpc_tick_itself():
    c = running(
        lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=0, base_service="planner"),
        "arm",
        "planner",
    )
    c.on_published(0, 0.0)
    assert c.awaited("base_cmd") == 0
    c.on_base_cmd(0, (0.3, 0.0), 0.001)
    assert c.on_torque(0, "tau0", 0.002) == Step(0, "tau0", (0.3, 0.0), ())
    assert step(c, 0, 0.003) == Wait(0.003 + TICK_S)
    assert c.awaited("base_cmd") is None


def test_base_commands_skipped_stale_timed_out_and_from_a_dead_planner_are_counted_as_such():
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1), "arm", "mpc")
    c.on_published(10, 0.0)  # awaits the command of tick 5
    c.on_torque(10, "tau10", 0.001)
    c.on_base_cmd(2, (9.0, 9.0), 0.002)  # an earlier tick's
    assert c.counters == counts(base_cmd_stale=1)
    assert c.on_base_cmd(10, (0.5, 0.0), 0.003) == Step(10, "tau10", None, ("base_cmd_skipped",))
    c.on_stepped(10)
    for k in range(11, 15):
        c.on_published(k, 0.0)
        c.on_torque(k, "tau", 0.0)
        c.on_stepped(k)
    c.on_base_cmd(12, (8.0, 8.0), 0.004)  # kept until tick 20 awaits 15: then dropped
    c.on_published(15, 1.0)
    assert c.on_torque(15, "tau15", 1.001) == Step(15, "tau15", (0.5, 0.0), ())
    assert c.counters == counts(base_cmd_stale=1, base_cmd_skipped=1)
    c.on_stepped(15)
    for k in range(16, 20):
        c.on_published(k, 0.0)
        c.on_torque(k, "tau", 0.0)
        c.on_stepped(k)
    assert c.on_published(20, 2.0) == Wait(2.0 + TICK_S)
    assert c.counters == counts(base_cmd_stale=2, base_cmd_skipped=1)
    assert c.on_torque(20, "tau20", 2.001) == Wait(2.0 + TICK_S)
    assert c.on_peer("mpc", False, 2.0 + TICK_S / 2) == Step(20, "tau20", None, ("lockstep_timeouts",))
    assert c.counters == counts(base_cmd_stale=2, base_cmd_skipped=1, lockstep_timeouts=1)
    c.on_stepped(20)
    for k in range(21, 25):
        c.on_published(k, 0.0)
        c.on_torque(k, "tau", 0.0)
        c.on_stepped(k)
    c.on_base_cmd(20, (0.7, 0.0), 2.2)  # the dead planner's last command, of the right tick
    c.on_published(25, 2.3)
    assert c.on_torque(25, "tau25", 2.301) == Step(25, "tau25", (0.7, 0.0), ())
    assert c.counters == counts(base_cmd_stale=2, base_cmd_skipped=1, lockstep_timeouts=1)


def test_torque_and_base_command_are_awaited_together_until_the_earlier_deadline():
    c = lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1)
    running(c, "arm")
    c.on_peer("mpc", True, 0.0)  # joined: its first command may take start_timeout_s
    assert c.on_published(5, 1.0) == Wait(1.0 + TICK_S)
    assert c.on_torque(5, "tau5", 1.01) == Wait(1.0 + START_S)
    with pytest.raises(LockstepStall, match=r"mpc is alive but sent no base_cmd for tick 0 within 30 s"):
        c.on_time(1.0 + START_S)


def test_without_base_commands_the_base_is_never_awaited():
    c = running(lockstep(base_cmds=False, mpc_period_ticks=5), "arm", "mpc")
    c.on_base_cmd(0, (0.1, 0.0), 0.0)
    c.on_published(5, 0.0)
    assert c.awaited("base_cmd") is None
    assert c.on_torque(5, "tau5", 0.001) == Step(5, "tau5", None, ())


# ------------------------------------------------------------ realtime


DT = 0.001


def realtime(**kw) -> RealtimeClock:
    return RealtimeClock(**{"timestep_s": DT, "stale_ticks": 5, **kw})


def test_realtime_ticks_at_the_end_of_each_slot_and_decides_once_per_tick():
    c = realtime()
    assert c.on_time(0.0) == HOLD
    assert c.on_published(0, 10.0) == Wait(10.0 + DT)
    assert c.on_time(10.0005) == Wait(10.0 + DT)
    assert c.on_time(10.0 + DT) == Step(0, None, None, ())
    assert c.on_time(10.5) == Step(0, None, None, ())  # decided: no second slot used, no miss
    assert c.on_stepped(0) == HOLD
    assert c.on_published(1, 10.0012) == Wait(10.0 + 2 * DT)
    assert c.counters == counts()


def test_realtime_counts_a_tick_that_starts_a_slot_late_and_re_anchors_after_20():
    c = realtime()
    c.on_published(0, 0.0)
    assert c.on_time(0.0015) == Step(0, None, None, ())  # within one timestep of its slot's end: on time
    c.on_stepped(0)
    assert c.on_published(1, 0.0031) == Step(1, None, None, ())  # slot 2 ended at 0.002: a miss
    assert c.counters == counts(deadline_misses=1)
    c.on_stepped(1)
    assert c.on_published(2, 0.05) == Step(2, None, None, ())  # 47 slots behind: re-anchored
    assert c.counters == counts(deadline_misses=2, resyncs=1)
    c.on_stepped(2)
    assert c.on_published(3, 0.05) == Wait(pytest.approx(0.05 + DT))


def test_realtime_a_tick_that_waited_for_its_slot_is_not_late_however_long_the_sleep():
    c = realtime()
    c.on_published(0, 0.0)
    assert c.on_time(0.0) == Wait(DT)
    assert c.on_time(0.01) == Step(0, None, None, ())  # overslept: not a miss
    assert c.counters == counts()


def _due(c: RealtimeClock, tick: int, t: float):
    c.on_published(tick, t)
    return c.on_time(t + 1.0)  # late, but the miss counts are not what these tests are about


def test_realtime_applies_the_newest_fresh_torque_and_drops_stale_ones():
    c = realtime(stale_ticks=5)
    c.on_published(0, 0.0)
    c.on_torque(0, "tau0", 0.0)
    assert c.on_time(DT) == Step(0, "tau0", None, ())
    c.on_stepped(0)
    c.on_torque(0, "tau0 again", 0.0)  # not newer than the last applied
    assert _due(c, 1, 0.0)[1:] == (None, None, ("torque_stale",))
    c.on_stepped(1)
    c.on_torque(1, "tau1", 0.0)
    c.on_torque(2, "tau2", 0.0)  # the newest wins, the other is just superseded
    assert _due(c, 2, 0.0)[1:] == ("tau2", None, ())
    c.on_stepped(2)
    assert _due(c, 3, 0.0)[1:] == (None, None, ())  # nothing new: nothing applied
    c.on_stepped(3)
    c.on_torque(4, "tau4", 0.0)
    assert _due(c, 10, 0.0)[1:] == (None, None, ("torque_stale",))  # 6 ticks old: more than stale_ticks
    c.on_stepped(10)
    c.on_torque(6, "tau6", 0.0)
    assert _due(c, 11, 0.0)[1:] == ("tau6", None, ())  # 5 old: still fresh
    assert c.counters["torque_stale"] == 2


def test_realtime_base_commands_are_fresh_when_newer_than_the_last_applied():
    c = realtime(base_cmds=True)
    c.on_base_cmd(0, (0.1, 0.0), 0.0)
    assert _due(c, 0, 0.0)[1:] == (None, (0.1, 0.0), ())
    c.on_stepped(0)
    c.on_base_cmd(0, (0.2, 0.0), 0.0)
    assert _due(c, 1, 0.0)[1:] == (None, None, ("base_cmd_stale",))
    c.on_stepped(1)
    c.on_base_cmd(50, (0.3, 0.0), 0.0)  # a base command does not age by ticks
    assert _due(c, 400, 0.0)[1:] == (None, (0.3, 0.0), ())
    assert c.counters["base_cmd_stale"] == 1
    off = realtime(base_cmds=False)
    off.on_base_cmd(0, (0.1, 0.0), 0.0)
    assert _due(off, 0, 0.0)[1:] == (None, None, ())


def test_the_last_state_is_answered_before_the_run_ends():
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1), "arm", "mpc")
    assert c.on_last(10, 0.0) == Wait(TICK_S)
    assert c.awaited("torque") == 10 and c.awaited("base_cmd") == 10  # an MPC tick: its command too
    assert c.on_torque(10, "tau10", 0.0) == Wait(TICK_S)
    assert c.on_base_cmd(10, (0.0, 0.0), 0.0) == Step(10, "tau10", (0.0, 0.0), ())
    c2 = running(lockstep(torque_delay_ticks=1), "arm")
    assert c2.on_last(7, 0.0) == Wait(TICK_S)
    assert c2.awaited("torque") == 7  # its own torque, whatever the delay
    c2.on_peer("arm", False, 0.0)  # a dead arm is not waited for
    assert type(c2.decide()) is Step


def test_a_planner_that_came_back_after_an_mpc_tick_is_not_awaited_early_for_it():
    """A restarted planner that joined after the state of MPC tick k went out never answers k: the state
    of k + P must still go out (it answers that one), and k counts as skipped where it is used."""
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1), "arm", "mpc")
    play_with_early_command(c, 5, command_at=4)
    c.on_published(5, 0.0)  # MPC tick 5: its command (of tick 0) is in
    c.on_peer("mpc", False, 0.0)  # the planner dies before it answers the state of tick 5 ...
    assert c.on_torque(5, "tau5", 0.0) == Step(5, "tau5", (0.1, 0.0), ())
    c.on_stepped(5)
    c.on_published(6, 0.0)
    c.on_peer("mpc", True, 0.0)  # ... and is back at tick 6: it never saw tick 5
    for k in range(6, 9):
        if k > 6:
            c.on_published(k, 0.0)
        c.on_torque(k, f"tau{k}", 0.0)
        c.on_stepped(k)
    c.on_published(9, 0.0)
    assert c.awaited("base_cmd") is None  # not awaited early: its answer to tick 5 is not coming
    assert c.on_torque(9, "tau9", 0.0) == Step(9, "tau9", None, ())
    c.on_stepped(9)
    c.on_published(10, 0.0)
    assert c.awaited("base_cmd") is None  # it answered before it went: not awaited until it answers again
    c.on_base_cmd(10, (0.2, 0.0), 0.0)  # it answers the state it saw: tick 5's is not coming
    assert c.on_torque(10, "tau10", 0.0) == Step(10, "tau10", None, ())
    assert c.counters == counts()
    for k in range(11, 15):  # answering again: the state of tick 15 waits for the command of tick 10 ...
        c.on_stepped(k - 1)
        c.on_published(k, 0.0)
        c.on_torque(k, f"tau{k}", 0.0)
    c.on_stepped(14)
    c.on_published(15, 0.0)
    assert c.on_torque(15, "tau15", 0.0) == Step(15, "tau15", (0.2, 0.0), ())  # ... which came already
    c.on_stepped(15)
    c.on_published(19, 0.0)
    assert c.awaited("base_cmd") == 15  # and the next one is awaited early, as before it went


def test_a_planner_whose_token_comes_back_before_its_routes_is_not_waited_for_until_it_answers():
    """A planner's link cut and given back (a client reconnecting through a router): its token may reach
    the sim before its subscriptions' routes do, so it never sees the states published in between, the
    state of an MPC tick among them. Were its answer awaited, the run would stall on a live planner
    (LockstepStall, seen on a three-host run); it is not awaited until its next answer, of any tick."""
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=1), "arm", "mpc")
    play_with_early_command(c, 5, command_at=4)  # it answered the state of tick 0
    c.on_published(5, 0.0)
    c.on_peer("mpc", False, 0.0)  # cut: gone before it answers tick 5
    assert c.on_torque(5, "tau5", 0.0) == Step(5, "tau5", (0.1, 0.0), ())
    c.on_stepped(5)
    c.on_published(6, 0.0)
    c.on_torque(6, "tau6", 0.0)
    c.on_stepped(6)
    c.on_published(7, 0.0)
    c.on_peer("mpc", True, 1.0)  # its token is back at tick 7: the states of 8 to 10 never reach it
    for k in range(7, 14):
        if k > 7:
            c.on_published(k, 0.0)
        assert c.awaited("base_cmd") is None, k  # tick 10's command, awaited early at 14, is not coming
        assert c.on_torque(k, f"tau{k}", 0.0) == Step(k, f"tau{k}", None, ()), k
        c.on_stepped(k)
    c.on_published(14, 0.0)
    assert c.awaited("base_cmd") is None  # not early either: it has not answered since it came back
    c.on_base_cmd(10, (0.3, 0.0), 0.0)  # the answer comes (the routes are up): in time for tick 15
    assert c.on_torque(14, "tau14", 0.0) == Step(14, "tau14", None, ())
    c.on_stepped(14)
    assert c.on_published(15, 0.0) == Wait(TICK_S)  # the torque only: the command is in
    assert c.on_torque(15, "tau15", 0.0) == Step(15, "tau15", (0.3, 0.0), ())
    c.on_stepped(15)
    c.on_published(19, 0.0)
    assert c.awaited("base_cmd") == 15  # waited for again, early, with the tick's deadline
    assert c.on_torque(19, "tau19", 0.0) == Wait(TICK_S)
    with pytest.raises(LockstepStall, match="mpc is alive but sent no base_cmd for tick 15"):
        c.on_time(TICK_S)
    assert c.counters == counts()


def test_a_planner_that_flaps_before_its_first_answer_is_still_waited_for_it():
    """Only a service that answered before is not waited for when back: a token that flaps at start-up
    (before the run's first answer) keeps the start's wait, so a lockstep run's start never depends on it."""
    c = running(lockstep(base_cmds=True, mpc_period_ticks=5, base_cmd_delay_periods=0), "arm")
    c.on_peer("mpc", True, 0.0)
    c.on_peer("mpc", False, 0.0)
    c.on_peer("mpc", True, 0.5)
    c.on_published(0, 1.0)
    assert c.awaited("base_cmd") == 0
    assert c.on_torque(0, "tau0", 1.0) == Wait(1.0 + START_S)  # its first answer: the start's bound
    assert c.on_base_cmd(0, (0.1, 0.0), 2.0) == Step(0, "tau0", (0.1, 0.0), ())


# ------------------------------------------------------------ lockstep: an arm that goes down is waited for


def test_an_arm_that_dies_while_awaited_is_waited_for_and_its_states_go_out_again_when_it_is_back():
    c = running(lockstep(wait_while_down=("arm",)))
    assert c.on_published(0, 0.0) == Wait(TICK_S)
    assert c.on_peer("arm", False, 0.01) == Wait(0.01 + START_S)  # no step without it: its restart's wait
    assert c.on_time(0.01 + START_S / 2) == Wait(0.01 + START_S)
    assert c.take_resend() is None
    assert c.on_peer("arm", True, 5.0) == Wait(5.0 + START_S)  # back: its first answer may be slow
    assert c.take_resend() == (0, 0) and c.take_resend() is None  # once
    assert c.on_torque(0, "tau0", 6.0) == Step(0, "tau0", None, ())
    assert step(c, 0, 6.1) == Wait(6.1 + TICK_S)  # then the tick's timeout again
    assert c.counters == counts()  # nothing went without


def test_an_arm_that_died_after_its_answer_is_waited_for_at_the_next_state_and_fails_the_run_if_not_back():
    c = running(lockstep(wait_while_down=("arm",)))
    c.on_published(0, 0.0)
    assert c.on_torque(0, "tau0", 0.001) == Step(0, "tau0", None, ())
    c.on_peer("arm", False, 0.002)
    assert step(c, 0, 0.003) == Wait(0.003 + START_S)
    with pytest.raises(
        LockstepStall, match=r"arm went down and, not back, sent no torque for tick 1 within 30 s"
    ):
        c.on_time(0.003 + START_S)


def test_with_torque_delay_1_a_dead_arm_s_last_answer_is_used_and_both_owed_states_go_out_again():
    c = running(lockstep(wait_while_down=("arm",), torque_delay_ticks=1))
    assert c.on_published(0, 0.0) == Step(0, None, None, ())  # nothing to wait for at tick 0
    c.on_torque(0, "tau0", 0.001)  # answered while the core stepped
    c.on_peer("arm", False, 0.002)  # then killed, before it saw the state of tick 1
    assert step(c, 0, 0.003) == Step(1, "tau0", None, ())  # its answer to tick 0 stands
    assert step(c, 1, 0.004) == Wait(0.004 + START_S)  # tick 2 needs the answer to 1
    c.on_peer("arm", True, 2.0)
    assert c.take_resend() == (1, 2)  # the state it owes, and the newest: it answers both in order
    assert c.on_torque(1, "tau1", 2.5) == Step(2, "tau1", None, ())
    c.on_torque(2, "tau2", 2.6)
    assert step(c, 2, 2.7) == Step(3, "tau2", None, ())
    assert c.counters == counts()


def test_an_arm_never_seen_is_not_waited_for_even_with_wait_while_down():
    c = lockstep(wait_while_down=("arm",))  # no token yet: not a dead arm, an absent one
    assert c.on_published(0, 0.0) == Step(0, None, None, ())
    assert c.take_resend() is None


def test_a_planner_that_dies_is_not_waited_for_when_only_the_arm_is():
    c = running(
        lockstep(wait_while_down=("arm",), base_cmds=True, mpc_period_ticks=10, base_cmd_delay_periods=0),
        "arm",
        "mpc",
    )
    assert c.on_published(0, 0.0) == Wait(TICK_S)
    c.on_torque(0, "tau0", 0.001)
    assert c.on_peer("mpc", False, 0.002) == Step(0, "tau0", None, ("lockstep_timeouts",))
    assert c.take_resend() is None


# ------------------------------------------------------------ lockstep: every answer in order, in one call


def _in_order_run(**kw) -> tuple[list[str], dict[int, tuple[float, float]]]:
    """A run's answers: the torque of each tick's state, the base command of each MPC tick's."""
    n_ticks, period = 40, kw.get("mpc_period_ticks", 50)
    return [f"tau{k}" for k in range(n_ticks)], {k: (0.1 * k, -0.01 * k) for k in range(0, n_ticks, period)}


def _by_events(clock: LockstepClock, torques: list, cmds: dict, as_they_come: bool) -> list:
    """The steps of the run by events: each answer delivered when the clock awaits it (the in-process
    runner's `lockstep_events`), or as soon as it is computed, before the clock asks (a bus)."""
    steps = []
    for k in range(len(torques)):
        d = clock.on_published(k, 0.001 * k)
        if as_they_come:
            d = clock.on_torque(k, torques[k], 0.001 * k)
            if k in cmds:
                d = clock.on_base_cmd(k, cmds[k], 0.001 * k)
        else:
            for stream, answers, deliver in (
                ("torque", torques, clock.on_torque),
                ("base_cmd", cmds, clock.on_base_cmd),
            ):
                want = clock.awaited(stream)
                if want is not None:
                    d = deliver(want, answers[want], 0.001 * k)
        steps.append(d)
        assert clock.on_stepped(k) == HOLD
    return steps


@pytest.mark.parametrize("torque_delay_ticks", [0, 1, 2])
@pytest.mark.parametrize("base_cmd_delay_periods", [0, 1, 2])
@pytest.mark.parametrize("base_cmds", [True, False])
@pytest.mark.parametrize("as_they_come", [True, False])
def test_a_step_decided_in_one_call_is_the_one_its_events_give(
    torque_delay_ticks, base_cmd_delay_periods, base_cmds, as_they_come
):
    kw = {
        "torque_delay_ticks": torque_delay_ticks,
        "base_cmds": base_cmds,
        "mpc_period_ticks": 5,
        "base_cmd_delay_periods": base_cmd_delay_periods,
    }
    by_events, in_one_call = running(lockstep(**kw), "arm", "mpc"), running(lockstep(**kw), "arm", "mpc")
    torques, cmds = _in_order_run(**kw)
    want = _by_events(by_events, torques, cmds, as_they_come)
    got = [in_one_call.step_in_order(k, torques, cmds) for k in range(len(torques))]
    assert got == want
    assert all(type(d) is Step for d in got)
    assert in_one_call.counters == by_events.counters == counts()
    assert in_one_call.tick is None and in_one_call.decide() == HOLD  # as after on_stepped


def test_a_step_is_decided_in_one_call_only_in_an_in_order_run():
    torques, cmds = ["tau0", "tau1"], {0: (0.1, 0.0)}
    kw = {"base_cmds": True, "mpc_period_ticks": 5, "base_cmd_delay_periods": 0}
    with pytest.raises(ServicesError, match="in order"):  # the planner is not up
        running(lockstep(**kw), "arm").step_in_order(0, torques, cmds)
    c = running(lockstep(**kw), "arm", "mpc")
    c.on_published(0, 0.0)
    with pytest.raises(ServicesError, match="in order"):  # the step of tick 0 is being decided
        c.step_in_order(0, torques, cmds)
    c = running(lockstep(**kw), "arm", "mpc")
    c.on_torque(1, "tau1", 0.0)  # an answer the events keep for its tick
    with pytest.raises(ServicesError, match="in order"):
        c.step_in_order(0, torques, cmds)
    c = running(lockstep(**kw), "arm", "mpc")
    assert c.step_in_order(0, torques, cmds) == Step(0, "tau0", (0.1, 0.0), ())
    c.on_peer("mpc", False, 0.0)
    c.on_peer("mpc", True, 0.0)  # back, not yet answering
    with pytest.raises(ServicesError, match="in order"):
        c.step_in_order(1, torques, cmds)
