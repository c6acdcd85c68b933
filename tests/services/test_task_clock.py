"""The task clock (services/arm/core.TaskClock): the arm's reference time stops while a service the task
needs is down and goes on from there when it is back; pure, so every case is a sequence of ticks."""

from __future__ import annotations

import numpy as np

from services.arm.core import ArmController, ArmMeasurement, TaskClock
from sim.scenario import load_scenario

DT = 1_000_000  # 1 kHz [ns]


def _run(clock: TaskClock, ticks, events=None) -> list[tuple[int, bool]]:
    """at_tick for each tick; events[tick] = [(service, alive)] given just before that tick's state. The
    needed services' tokens are up before the first (the liveliness history replays them)."""
    for service in clock.needs:
        clock.set_alive(service, True)
    out = []
    for k in ticks:
        for service, alive in (events or {}).get(k, []):
            clock.set_alive(service, alive)
        out.append(clock.at_tick(k, k * DT))
    return out


def test_without_a_fault_task_time_is_sim_time():
    clock = TaskClock(("mpc",))
    assert _run(clock, range(100)) == [(k * DT, False) for k in range(100)]
    assert clock.pauses == 0 and clock.paused_ticks == 0


def test_a_needed_service_down_pauses_the_task_at_the_tick_boundary_and_it_resumes_from_there():
    clock = TaskClock(("mpc",))
    got = _run(clock, range(20), {5: [("mpc", False)], 12: [("mpc", True)]})
    # ticks 0..4 run; from the state of tick 5 the task stands at 4 ms; from tick 12 it goes on
    assert [t for t, _ in got[:5]] == [k * DT for k in range(5)]
    assert got[5:12] == [(4 * DT, True)] * 7
    assert got[12] == (5 * DT, False) and got[19] == (12 * DT, False)
    assert clock.pauses == 1 and clock.paused_ticks == 7


def test_services_the_task_does_not_need_never_pause_it():
    clock = TaskClock(("mpc",))
    got = _run(clock, range(10), {3: [("recorder", False), ("irm", False)]})
    assert got == [(k * DT, False) for k in range(10)]


def test_two_needed_services_down_pause_until_both_are_back():
    clock = TaskClock(("mpc", "irm"))
    got = _run(
        clock, range(10), {2: [("mpc", False), ("irm", False)], 4: [("mpc", True)], 6: [("irm", True)]}
    )
    assert [p for _, p in got] == [False, False, True, True, True, True, False, False, False, False]
    assert got[6][0] == 2 * DT


def test_ticks_simulated_again_get_the_task_time_they_had():
    clock = TaskClock(("mpc",))
    first = _run(clock, range(10), {3: [("mpc", False)], 6: [("mpc", True)]})
    again = _run(clock, range(4, 10))  # a sim resumed from its checkpoint at tick 4
    assert again == first[4:]


def test_a_restarted_arm_goes_on_from_the_task_time_the_sim_echoes():
    clock = TaskClock(("mpc",))
    clock.start_at(3000, 3000 * DT, 2500 * DT)  # the killed arm had reached 2.5 s; the sim is at 3 s
    assert clock.at_tick(3000, 3000 * DT) == (2500 * DT, False)
    assert clock.at_tick(3001, 3001 * DT) == (2501 * DT, False)
    clock.start_at(9000, 9000 * DT, 0)  # only before the first tick
    assert clock.at_tick(3002, 3002 * DT) == (2502 * DT, False)


def test_task_time_is_sim_time_to_the_nanosecond_whatever_the_tick_length():
    clock = TaskClock(("mpc",))
    times = [k * 2_000_003 for k in range(50)]  # not a whole number of ms: never recomputed from ticks
    assert [clock.at_tick(k, t) for k, t in enumerate(times)] == [(t, False) for t in times]


def test_a_held_reference_is_the_pose_at_rest():
    """hold: the same pose as tracking at that time, without the trajectory's feed-forward motion."""
    sc = load_scenario("linear")
    arm = ArmController(sc.trajectory)
    meas = ArmMeasurement(5000, 5_000_000_000, np.asarray(sc.base_start), 0.0, 0.0, sc.q_start, np.zeros(7))
    moving = arm.step(meas, 5.0)  # at 0.1 m/s
    arm.reset()
    held = arm.step(meas, 5.0, hold=True)
    assert np.array_equal(moving.ref_pos_m, held.ref_pos_m)
    assert not np.allclose(moving.tau, held.tau)  # no feed-forward acceleration while holding
    rel, _ = arm._relative_reference(5.0, *sc.base_start, 0.0, 0.0, 0.0, 0.0, hold=True)
    assert np.allclose(rel[3:], 0.0)  # the reference's relative velocity and acceleration: a base at rest


def test_a_service_down_and_back_between_two_states_pauses_that_stretch():
    """A router's death takes the states and the tokens at once; the tokens may be back before the
    first state is: the stretch without states is a pause all the same."""
    clock = TaskClock(("planner",))
    clock.set_alive("planner", True)
    assert clock.at_tick(100, 100 * DT) == (100 * DT, False)
    clock.set_alive("planner", False)
    clock.set_alive("planner", True)
    assert clock.at_tick(1900, 1900 * DT) == (100 * DT, False)  # 1.8 s without states: the task stood
    assert clock.at_tick(1901, 1901 * DT) == (101 * DT, False)
    assert clock.paused_ticks == 1800


def test_a_token_never_seen_going_does_not_pause_the_task():
    """A DELETE for a service whose token this arm never saw is not this run's service going."""
    clock = TaskClock(("planner",))
    clock.set_alive("planner", False)
    assert [clock.at_tick(k, k * DT) for k in range(5)] == [(k * DT, False) for k in range(5)]
    assert clock.pauses == 0


def test_a_token_lost_while_the_plans_keep_coming_does_not_pause_the_task():
    """The CI failure of session 9: the arm saw the planner's token go at the start while the planner
    worked, and the whole run held still. Its plans say it works; once they stop, the task pauses."""
    clock = TaskClock(("planner",), plan_window_ticks=150)
    clock.set_alive("planner", True)
    got = []
    for k in range(600):
        if k == 10:
            clock.set_alive("planner", False)  # the glitch: the planner goes on planning
        if k % 50 == 0 and k <= 300:
            clock.on_plan("planner", k * DT)  # plans up to tick 300, then the planner is really gone
        got.append(clock.at_tick(k, k * DT))
    assert got[:451] == [(k * DT, False) for k in range(451)]  # tick 450: the last plan 150 ticks old
    assert got[451] == (450 * DT, True) and got[599] == (450 * DT, True)
    assert clock.excused == 1 and clock.pauses == 1 and clock.paused_ticks == 149


def test_another_services_plans_do_not_excuse_a_needed_one():
    clock = TaskClock(("mpc",))
    clock.set_alive("mpc", True)
    clock.at_tick(0, 0)
    clock.on_plan("planner", 0)  # not needed: no evidence for the mpc
    clock.set_alive("mpc", False)
    assert clock.at_tick(1, DT) == (0, True)
