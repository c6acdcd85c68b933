"""PlannerShell.horizon_for in lockstep, driven by hand (its Zenoh callbacks called as Zenoh's threads would,
on a real loopback session that is never started): the EE horizon is waited for while its source is alive,
not at all while it is down (the task is paused: the core holds the base), and not for a state the source
could not have seen because it came back after it (a restarted arm)."""

from __future__ import annotations

import logging
import time

import pytest

from services.bus import BusConfig, open_session
from services.bus.liveliness import alive_key
from services.bus.shutdown import Shutdown
from services.planning.shell import PlannerShell, PlannerStall
from tests.procs import free_port, loopback, unique_robot

STALL_S = 0.5


@pytest.fixture
def shell():
    bus = BusConfig(mode="peer", listen=[loopback(free_port())], robot=unique_robot("shell"))
    with open_session(bus) as session:
        sh = PlannerShell(
            session,
            bus,
            Shutdown(),
            service="mpc",
            period_ticks=50,
            horizon_wait_s=0.05,
            watch="arm",
            log=logging.getLogger("test"),
            lockstep_stall_s=STALL_S,
        )
        yield sh, bus


def _seen(sh: PlannerShell, stamp_ns: int) -> None:
    """As if the state of `stamp_ns` had come (what _on_state records)."""
    with sh._lock:
        sh._seen_state = True
        sh._now_ns = max(sh._now_ns, stamp_ns)


def test_a_live_arm_is_waited_for_and_a_silent_one_fails_the_run(shell):
    sh, bus = shell
    sh._on_alive(alive_key(bus.robot, "arm"), True)
    _seen(sh, 1_000_000_000)
    t0 = time.monotonic()
    with pytest.raises(PlannerStall, match="alive but sent no EE horizon"):
        sh.horizon_for(1_000_000_000)
    assert time.monotonic() - t0 >= STALL_S * 0.9  # waited, not given up at once


def test_a_dead_arm_holds_the_base_at_once(shell):
    sh, bus = shell
    key = alive_key(bus.robot, "arm")
    sh._on_alive(key, True)
    _seen(sh, 1_000_000_000)
    sh._on_alive(key, False)
    assert sh.horizon_for(1_000_000_000) is None
    assert sh.counters["horizon_source_down"] == 1


def test_an_arm_back_after_a_state_is_not_waited_for_that_state_but_for_the_next(shell):
    sh, bus = shell
    key = alive_key(bus.robot, "arm")
    sh._on_alive(key, True)
    _seen(sh, 1_000_000_000)
    sh._on_alive(key, False)
    _seen(sh, 2_000_000_000)  # the state of 2 s came while the arm was down ...
    sh._on_alive(key, True)  # ... and the restarted arm came after it: it never saw it
    t0 = time.monotonic()
    assert sh.horizon_for(2_000_000_000) is None  # held, at once (waiting would stall the run)
    assert time.monotonic() - t0 < STALL_S
    _seen(sh, 2_050_000_000)  # the next MPC tick's state: the restarted arm sees it, so it is waited for
    with pytest.raises(PlannerStall):
        sh.horizon_for(2_050_000_000)


def test_an_arm_there_from_the_start_is_waited_for_the_first_state(shell):
    sh, bus = shell
    sh._on_alive(alive_key(bus.robot, "arm"), True)  # before any state (a run's start)
    _seen(sh, 0)
    with pytest.raises(PlannerStall):
        sh.horizon_for(0)
