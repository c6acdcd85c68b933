"""The fault matrix: kill a service mid-run, let it restart, measure how the robot held and recovered.

    def start_run(fault: Fault) -> ContextManager[RunHandle]: ...   # the experiment runner provides it
    reports = run_matrix(start_run, default_faults())
    print(json.dumps([r.as_json() for r in reports]))                 # what `irmpc bench faults --json` prints

Each fault is measured on the recorded RobotState stream (`sim/state`), from the moment of the kill:
- `hold_ms`: until the first state with `arm_holding` or `base_holding` set (the sim's watchdog acted);
  None when the robot never needed to hold (e.g. the recorder was killed);
- `resume_ms`: until the first state after that with both flags clear (tracking resumed); when the sim
  itself was killed, until its first state after the restart;
- with `settle_ms` > 0 (realtime runs on a loaded machine, where a late torque holds the arm for a
  tick or two now and then), tracking has resumed at the first clear state after the hold that stays
  clear for `settle_ms` (the fault's hold is not over at a one-tick gap in it);
- `messages_lost`: states missing from the recording (gaps in `header.seq` of one publisher; a restarted
  sim starts a new sequence, which is not a loss).
The run's own report (launch events, the kill time) travels in `detail`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, Protocol

FAULT_SERVICES: tuple[str, ...] = ("sim", "arm", "irm", "mpc", "recorder", "router")
"""The services killed in turn by the default matrix."""


@dataclass(frozen=True)
class Fault:
    """SIGKILL `service` `at_s` seconds of sim time into the run."""

    service: str
    at_s: float = 5.0

    @property
    def name(self) -> str:
        return f"sigkill:{self.service}"


@dataclass(frozen=True)
class StateSample:
    """What the fault analysis needs of one recorded RobotState."""

    wall_ns: int  # when it was recorded (the recording's log time) [ns]
    seq: int  # header.seq of its publisher
    arm_holding: bool
    base_holding: bool

    @property
    def holding(self) -> bool:
        return self.arm_holding or self.base_holding


@dataclass(frozen=True)
class FaultReport:
    fault: str
    hold_ms: float | None
    resume_ms: float | None
    messages_lost: int
    detail: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        """`{fault, hold_ms, resume_ms, messages_lost}` (the bench's JSON)."""
        return {
            "fault": self.fault,
            "hold_ms": self.hold_ms,
            "resume_ms": self.resume_ms,
            "messages_lost": self.messages_lost,
        }


class RunHandle(Protocol):
    """A run in progress, as the experiment runner gives it to the matrix."""

    def wait_sim_time(self, t_s: float, timeout_s: float) -> None:
        """Block until the run's sim time reaches `t_s` (TimeoutError otherwise)."""

    def kill(self, service: str) -> int:
        """SIGKILL the service's process; the wall time of the kill [ns]."""

    def wait_done(self, timeout_s: float) -> None:
        """Block until the run has finished (its supervisor restarts what was killed)."""

    def states(self) -> list[StateSample]:
        """The recorded RobotState stream, in recording order."""

    def events(self) -> list[dict[str, Any]]:
        """What the supervisor reported (launch events), for the report."""


def lost_in(samples: Sequence[StateSample]) -> int:
    """Messages missing from a recorded stream: gaps in seq; a seq going back is a new publisher."""
    lost = 0
    for prev, cur in zip(samples, samples[1:], strict=False):
        if cur.seq > prev.seq + 1:
            lost += cur.seq - prev.seq - 1
    return lost


def hold_stretches(samples: Sequence[StateSample]) -> list[tuple[StateSample, StateSample | None]]:
    """Each run of holding states: (its first state, the first clear state after it, None if none)."""
    out: list[tuple[StateSample, StateSample | None]] = []
    start: StateSample | None = None
    for s in samples:
        if s.holding and start is None:
            start = s
        elif not s.holding and start is not None:
            out.append((start, s))
            start = None
    if start is not None:
        out.append((start, None))
    return out


def _settled(after: Sequence[StateSample], i: int, settle_ns: int) -> bool:
    """`after[i]` (clear) starts a clear stretch of at least settle_ns (or one that lasts to the end)."""
    t0 = after[i].wall_ns
    for s in after[i:]:
        if s.holding:
            return s.wall_ns - t0 >= settle_ns
    return True


def measure(
    fault: Fault,
    samples: Sequence[StateSample],
    fault_wall_ns: int,
    detail: dict[str, Any] | None = None,
    *,
    settle_ms: float = 0.0,
) -> FaultReport:
    """hold, resume and loss of one fault from the recorded states (see the module docstring)."""
    after = [s for s in samples if s.wall_ns >= fault_wall_ns]
    settle_ns = int(settle_ms * 1e6)

    def ms(s: StateSample) -> float:
        return round((s.wall_ns - fault_wall_ns) / 1e6, 3)

    hold = next((s for s in after if s.holding), None)
    resume: StateSample | None = None
    if hold is not None:
        resume = next(
            (
                s
                for i, s in enumerate(after)
                if s.wall_ns > hold.wall_ns and not s.holding and _settled(after, i, settle_ns)
            ),
            None,
        )
    elif fault.service == "sim" and after:
        resume = after[0]  # the restarted sim's first state
    return FaultReport(
        fault=fault.name,
        hold_ms=ms(hold) if hold is not None else None,
        resume_ms=ms(resume) if resume is not None else None,
        messages_lost=lost_in(list(samples)),
        detail=dict(detail or {}),
    )


def default_faults(at_s: float = 5.0) -> list[Fault]:
    return [Fault(s, at_s) for s in FAULT_SERVICES]


def run_matrix(
    start_run: Callable[[Fault], AbstractContextManager[RunHandle]],
    faults: Iterable[Fault],
    *,
    timeout_s: float = 120.0,
) -> list[FaultReport]:
    """One run per fault: start it, kill the service at the fault's sim time, let the run finish, measure."""
    reports = []
    for fault in faults:
        with start_run(fault) as run:
            run.wait_sim_time(fault.at_s, timeout_s)
            t_kill = run.kill(fault.service)
            run.wait_done(timeout_s)
            reports.append(
                measure(fault, run.states(), t_kill, {"killed_wall_ns": t_kill, "events": run.events()})
            )
    return reports
