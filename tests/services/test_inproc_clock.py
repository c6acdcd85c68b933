"""The in-process runner's clock decides each step in one call (`LockstepClock.step_in_order`): over whole
runs (both base kinds of planner, torque delay 0 and 1, base-command delay 0 and 1, the timing component's
late links on) the sim steps on the same inputs, and the run ends with the same counters and figures, as
when the clock is fed event by event as the sim service feeds it (`lockstep_events`)."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from services.experiments import inproc
from services.experiments.runner import RunSettings
from sim.physics import SimCore

pytestmark = pytest.mark.usefixtures("one_torch_thread")
DURATION_S = 0.3  # 300 ticks: six MPC ticks


def _run(monkeypatch, planner: str, settings: RunSettings, events: bool) -> tuple[list, inproc.InprocResult]:
    """The run, and what the sim stepped on at each tick (the torque's bytes, the base command)."""
    inputs = []
    step = SimCore.step

    def recording(self, arm_torque=None, base_cmd=None):
        tau = None if arm_torque is None else np.asarray(arm_torque, dtype=np.float64).tobytes()
        inputs.append((self.tick, tau, None if base_cmd is None else tuple(base_cmd)))
        return step(self, arm_torque, base_cmd)

    monkeypatch.setattr(SimCore, "step", recording)
    res = inproc.run_inproc("linear", planner, settings, keep_messages=False, lockstep_events=events)
    monkeypatch.setattr(SimCore, "step", step)
    return inputs, res


@pytest.mark.parametrize("planner", ["wholebody", "irm-grid"])
@pytest.mark.parametrize("torque_delay_ticks", [0, 1])
@pytest.mark.parametrize("base_cmd_delay_periods", [0, 1])
def test_steps_decided_in_one_call_are_those_of_the_events(
    monkeypatch, planner, torque_delay_ticks, base_cmd_delay_periods, small_map_path
):
    settings = RunSettings(
        seed=2,
        duration_s=DURATION_S,
        fidelity="realistic",  # its timing component: the commands go through the late links
        irm_map=str(small_map_path),
        torque_delay_ticks=torque_delay_ticks,
        base_cmd_delay_periods=base_cmd_delay_periods,
    )
    by_events, events_run = _run(monkeypatch, planner, settings, events=True)
    in_one_call, run = _run(monkeypatch, planner, settings, events=False)
    assert len(in_one_call) == int(DURATION_S * 1000)
    assert in_one_call == by_events
    # none computed yet before the delay, and late ones (the links give none new while one is late)
    assert sum(tau is None for _, tau, _ in in_one_call) > torque_delay_ticks
    assert sum(cmd is not None for _, _, cmd in in_one_call) >= 4
    assert run.clock_counters == events_run.clock_counters
    assert not any(run.clock_counters.values())
    for name in ("solve_ms_median", "solve_ms_p99"):  # the QP's solve time is not the run's
        setattr(run.figures, name, 0.0)
        setattr(events_run.figures, name, 0.0)
    assert asdict(run.figures) == asdict(events_run.figures)
    assert asdict(run.series) == asdict(events_run.series)


def test_the_first_run_freezes_what_is_alive_and_no_run_asks_again(monkeypatch):
    calls = []
    monkeypatch.setattr(inproc, "_frozen", False)
    monkeypatch.setattr(inproc.gc, "get_freeze_count", lambda: calls.append("count") or 0)
    monkeypatch.setattr(inproc.gc, "freeze", lambda: calls.append("freeze"))
    for _ in range(3):
        inproc._freeze_once()
    # asked once: the count walks every frozen object (tens of ms with torch, numba and MuJoCo loaded)
    assert calls == ["count", "freeze"]
