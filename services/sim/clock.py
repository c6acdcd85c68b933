"""The sim's scheduling, pure: what each physics tick waits for, and when it goes on without it.

Events in, decisions out. The shell (services/sim/service.py) passes every event it sees with the time it
read (`now`, seconds of a monotonic clock): the state of tick k published (`on_published`), a torque or a
base command for tick k arrived (`on_torque`, `on_base_cmd`), a service's liveliness token came or went
(`on_peer`), time passed (`on_time`), the core stepped (`on_stepped`). Each returns the decision:

* `Step(tick, tau, base_cmd, without)`: step the core from the state of `tick` with these inputs (None: none
  came; the core keeps the last one and its watchdog ages it). `without` names the counters that say why
  an awaited input is missing. The decision stands until `on_stepped`.
* `Wait(until)`: an input is still awaited; act on the next event, or call `on_time` at `until`.
* `HOLD`: no state waits for its step (before the first is published, after a step until the next one).

No session, no locks, no threads, no clock: a test drives a clock event by event. Where every service
stays alive and answers every state in order (the in-process run), `LockstepClock.step_in_order` decides a
whole step in one call: the decision and the counters of those events.

`LockstepClock` (reproducible runs): tick k waits for the torque computed from the state of tick
k - torque_delay_ticks (none before that), and, with base commands, on MPC ticks (k % mpc_period_ticks == 0,
k >= delay, delay = base_cmd_delay_periods * mpc_period_ticks) for the base command computed from the state
of tick k - delay. That command is also awaited before the step that publishes the state of tick k (one
tick early, kept until its tick): a planner sends what the arm needs for that state (a whole-body joint
plan) before its command, so the state never reaches the arm before the plan does. The run's last state
is not stepped, but the run ends only once it is answered (`on_last`): no service stops, and none sees
another leave, while one still works on the run. Only live services are waited for:

* the answer for the awaited tick: used;
* an answer to a later tick: the awaited one goes on without (`torque_skipped` / `base_cmd_skipped`: the
  answerer joined late or moved on, and it answers in order); the later one is kept for its tick;
* an answer to an earlier tick, or a second one to a tick: dropped (`torque_stale` / `base_cmd_stale`);
* its token vanishes while awaited: the tick goes on without (`lockstep_timeouts`);
* none by the deadline (`tick_timeout_s`; `start_timeout_s` for a service's first answer after its token
  appeared) while its token stands: `LockstepStall` is raised and the run fails, loudly. A lockstep run
  never steps on without a live service's answer, so its figures never depend on how loaded the machine
  is; the deadline is a long bound for a hung service, not a pace;
* a service without a token is not waited for: the newest answer it left is used if it is of the awaited
  tick (the rest are dropped);
* except a service of `wait_while_down` (the sim's arm) that was up once: a lockstep world does not step
  without its arm (the PX4 SITL lockstep way: the simulator waits for its autopilot), whatever the restart
  takes, so a killed arm changes what the run does by the restart only, never by how long it took. It is
  waited for up to `start_timeout_s` from when it went (then `LockstepStall`), and when its token is back
  the states it owes an answer to are to be sent again (`take_resend`): the restarted process never saw
  them;
* a service that answered once, went and came back (not of `wait_while_down`: the MPC over a cut link) is
  not waited for until its next answer, whatever tick that is for: its token may come back before its
  subscriptions' routes do (a client's reconnect through a router), so the states since are lost to it
  and an answer to them would never come. Its answers are used when they fall on their ticks, as a dead
  service's; once one came, it is waited for as before.

`RealtimeClock` (paced, never waits for an input): tick slot k ends at start + k * timestep_s, start being
when the first state was published. At the end of its slot a tick takes the newest torque and base command
that arrived since the last tick if they are fresh: newer than the last applied (and, for a torque, at most
stale_ticks older than the tick); a stale one is dropped (`torque_stale` / `base_cmd_stale`). A tick that
starts more than one timestep after its slot ended counts as a deadline miss (`deadline_misses`); more than
20 behind, the schedule re-anchors on now (`resyncs`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

from services.errors import ServicesError

CLOCK_COUNTERS: tuple[str, ...] = (
    "torque_stale",
    "base_cmd_stale",
    "lockstep_timeouts",
    "torque_skipped",
    "base_cmd_skipped",
    "deadline_misses",
    "resyncs",
)
"""The counters a clock keeps (either clock keeps all, some stay 0), in the order the summary shows them."""

RESYNC_TICKS = 20  # realtime: a lag of this many timesteps re-anchors the schedule


class LockstepStall(ServicesError):
    """A live service's answer did not come within the lockstep deadline: the run fails (never steps on)."""


class Step(NamedTuple):
    """Step the core from the state of `tick` with `tau` and `base_cmd` (None: no new one)."""

    tick: int
    tau: object | None
    base_cmd: tuple[float, ...] | None  # (v, ω) or (v, ω, vy): sim.physics.base_command
    without: tuple[str, ...] = ()  # the counters that say why an awaited input is missing


class Wait(NamedTuple):
    """An input is awaited: act on the next event, or call `on_time` at `until` (the caller's clock)."""

    until: float


class Hold(NamedTuple):
    """No state waits for its step."""


HOLD = Hold()
Decision = Step | Wait | Hold


class _Input:
    """One input stream of the lockstep clock: what the published tick awaits, and what came early."""

    __slots__ = (
        "deadline",
        "early",
        "name",
        "pending",
        "service",
        "skipped",
        "stale",
        "timeout_s",
        "value",
        "want",
    )

    def __init__(self, name: str, service: str) -> None:
        self.name = name
        self.timeout_s = 0.0  # the wait that set the deadline [s]
        self.service = service  # whose liveliness says an answer is coming
        self.stale, self.skipped = f"{name}_stale", f"{name}_skipped"  # its counters
        self.pending: dict[int, object] = {}  # answers that came before their tick was awaited
        self.want: int | None = None  # the for_tick awaited; None: not awaited (not needed, or decided)
        self.deadline = math.inf  # when the awaited one is given up on
        self.value: object | None = None  # the answer the step takes (None: none)
        self.early = False  # the awaited answer is for the next step: kept in pending, not taken now


class LockstepClock:
    """Lockstep scheduling (see the module docstring)."""

    def __init__(
        self,
        *,
        tick_timeout_s: float,
        start_timeout_s: float,
        torque_delay_ticks: int = 0,
        base_cmds: bool = False,
        mpc_period_ticks: int = 50,
        base_cmd_delay_periods: int = 1,
        arm_service: str = "arm",
        base_service: str = "mpc",
        wait_while_down: tuple[str, ...] = (),
    ) -> None:
        """base_cmds: whether MPC ticks wait for a base command (the sim's `--base-source mpc`);
        wait_while_down: services waited for while their token is gone, once they were up (see above)."""
        self.tick_timeout_s, self.start_timeout_s = tick_timeout_s, start_timeout_s
        self.torque_delay_ticks = torque_delay_ticks
        self.base_cmds = base_cmds
        self.mpc_period_ticks = mpc_period_ticks
        self.base_cmd_delay_ticks = base_cmd_delay_periods * mpc_period_ticks
        self.counters: dict[str, int] = dict.fromkeys(CLOCK_COUNTERS, 0)
        self._torque = _Input("torque", arm_service)
        self._base = _Input("base_cmd", base_service)
        self._inputs = (self._torque, self._base)
        self._streams = {"torque": self._torque, "base_cmd": self._base}  # `awaited`'s, twice a tick
        self._alive: set[str] = set()
        self._joined: set[str] = set()  # came up and not awaited since: its first answer may be slow
        self._tick: int | None = None  # the published tick whose step is to be decided; None: HOLD
        self._without: list[str] = []
        self._last = False  # the last state is out (on_last)
        self._published = -1  # the newest tick published
        self._joined_after: dict[str, int] = {}  # service -> the newest tick published when its token came
        self.wait_while_down = frozenset(wait_while_down)
        self._seen: set[str] = set()  # services whose token was up once
        self._resend: tuple[int, int] | None = None  # (first, last) ticks whose states are to go out again
        self._answered: set[str] = set()  # services that sent an answer once
        self._rejoined: set[str] = set()  # answered once, went, came back, and not answered since

    # ------------------------------------------------------------ what the clock knows

    @property
    def tick(self) -> int | None:
        """The published tick whose step is being decided (None: none)."""
        return self._tick

    def awaited(self, stream: str) -> int | None:
        """The tick whose answer is awaited on `stream` ("torque" or "base_cmd"); None: nothing awaited."""
        return self._streams[stream].want

    def alive(self, service: str) -> bool:
        return service in self._alive

    def take_resend(self) -> tuple[int, int] | None:
        """The ticks (first, last) whose states a service that came back owes answers to, once: the
        shell sends them again, in order (None: none)."""
        out, self._resend = self._resend, None
        return out

    def _waits_down(self, service: str) -> bool:
        return service in self.wait_while_down and service in self._seen and service not in self._alive

    # ------------------------------------------------------------ events

    def on_peer(self, service: str, alive: bool, now: float) -> Decision:
        """A service's liveliness token appeared (alive) or vanished."""
        if alive:
            if service not in self._alive:
                self._joined.add(service)
                self._alive.add(service)
                self._seen.add(service)
                self._joined_after[service] = self._published  # it may have missed the states up to it
                if service in self._answered and service not in self.wait_while_down:
                    self._rejoined.add(service)  # its routes may lag its token: not awaited until it answers
                for inp in self._inputs:
                    if inp.want is not None and inp.service == service and service in self.wait_while_down:
                        # waited for while down: back, it answers from the awaited state on, sent again
                        self._set_deadline(inp, now)
                        self._resend = (inp.want, self._published)
        else:
            self._alive.discard(service)
            for inp in self._inputs:
                if inp.want is not None and inp.service == service:
                    if inp.early:  # not this step's: the next step finds the service down (no count)
                        inp.want, inp.early = None, False
                    elif service in self.wait_while_down and service in self._seen:
                        self._joined.add(service)  # the answer comes from its restart: start_timeout_s
                        self._set_deadline(inp, now)
                    else:
                        self._go_without(inp, "lockstep_timeouts")  # no answer is coming
        return self.decide()

    def on_published(self, tick: int, now: float) -> Decision:
        """The state of `tick` is out: what its step waits for."""
        self._tick = self._published = tick
        self._without = []
        want = tick - self.torque_delay_ticks
        self._await(self._torque, want if want >= 0 else None, now)
        delay = self.base_cmd_delay_ticks
        if self.base_cmds and tick % self.mpc_period_ticks == 0 and tick >= delay:
            self._await(self._base, tick - delay, now)
        else:
            self._await(self._base, None, now)
            nxt = tick + 1
            if self.base_cmds and delay > 0 and nxt % self.mpc_period_ticks == 0 and nxt >= delay:
                # the state of MPC tick k + delay goes out only once the command of tick k is in: a
                # planner publishes what the arm needs for that state (a whole-body joint plan) before
                # the command, so the arm never races it; the command still steers from k + delay on
                self._await_early(self._base, nxt - delay, now)
        return self.decide()

    def on_last(self, tick: int, now: float) -> Decision:
        """The run's last state, of `tick`, is out: it is not stepped, but the run ends only once its
        answers are in (its torque; on an MPC tick, its base command), as for every other state. So every
        service has answered every state before any of them is stopped, and none sees another leave while
        it still works on the run (the arm would pause the task for the last state). `Step` when they are
        in (the shell ends the run, it does not step)."""
        self._tick = tick
        self._without = []
        self._last = True
        for inp in self._inputs:  # answers to states before it that no step needs any more: not stale
            inp.pending = {t: v for t, v in inp.pending.items() if t >= tick}
        self._await(self._torque, tick, now)
        if self.base_cmds and tick % self.mpc_period_ticks == 0:
            self._await(self._base, tick, now)
        else:
            self._await(self._base, None, now)
        return self.decide()

    def on_torque(self, for_tick: int, tau: object, now: float) -> Decision:
        """The torque computed from the state of `for_tick` arrived."""
        self._arrived(self._torque, for_tick, tau)
        return self.decide()

    def on_base_cmd(self, for_tick: int, cmd: tuple[float, ...], now: float) -> Decision:
        """The base command computed from the state of `for_tick` arrived (ignored without base_cmds)."""
        if self.base_cmds:
            self._arrived(self._base, for_tick, cmd)
        return self.decide()

    def on_time(self, now: float) -> Decision:
        """Time passed: an input still awaited past its deadline (its service alive) raises LockstepStall."""
        for inp in self._inputs:
            if inp.want is not None and now >= inp.deadline:
                what = "is alive but sent" if inp.service in self._alive else "went down and, not back, sent"
                raise LockstepStall(
                    f"lockstep: {inp.service} {what} no {inp.name} for tick {inp.want} within "
                    f"{inp.timeout_s:g} s (the sim's --tick-timeout-ms, --start-timeout-s for a first answer); "
                    "the run fails rather than stepping on without it"
                )
        return self.decide()

    def on_stepped(self, tick: int) -> Decision:
        """The core stepped from the state of `tick`: nothing to decide until the next state is out."""
        self._tick = None
        return HOLD

    def step_in_order(
        self, tick: int, torques: Sequence[object], base_cmds: Mapping[int, tuple[float, ...]]
    ) -> Step:
        """The step from the state of `tick` in a run where every service stays alive and answers every
        state, in order, before the next one is published, and no deadline ever passes (the in-process
        run, services/experiments/inproc.py): `on_published(tick)`, the answers it awaits, and
        `on_stepped(tick)` in one call, with the decision and the counters the events give (the tests drive
        both over whole runs). `torques[k]` is the torque computed from the state of tick k, for every k up
        to `tick`; `base_cmds[k]` the base command computed from the state of MPC tick k, for every MPC
        tick up to `tick`. The clock is left as after `on_stepped`: the caller steps on the decision.
        Raises ServicesError where the run is not in order (a service not alive or back after it went,
        an event's answer not yet taken, a step not done)."""
        t, b = self._torque, self._base
        alive = self._alive
        if (
            self._tick is not None
            or t.want is not None
            or b.want is not None
            or t.pending
            or b.pending
            or self._rejoined
            or t.service not in alive
            or (self.base_cmds and b.service not in alive)
        ):
            raise ServicesError(
                f"lockstep: tick {tick} can not be decided in order (every service alive and answered, no "
                "event pending, the last step done): drive the clock event by event"
            )
        self._published = tick
        # every service answered every state so far: none is taken for one that comes back (on_peer)
        self._answered.add(t.service)
        want = tick - self.torque_delay_ticks
        tau = torques[want] if want >= 0 else None
        if not self.base_cmds:
            return Step(tick, tau, None)
        self._answered.add(b.service)
        want = tick - self.base_cmd_delay_ticks
        if tick % self.mpc_period_ticks == 0 and want >= 0:
            return Step(tick, tau, base_cmds[want])
        return Step(tick, tau, None)

    def decide(self) -> Decision:
        """The decision now (no event)."""
        if self._tick is None:
            return HOLD
        t, b = self._torque, self._base
        if t.want is not None or b.want is not None:
            return Wait(
                min(
                    t.deadline if t.want is not None else math.inf,
                    b.deadline if b.want is not None else math.inf,
                )
            )
        return Step(self._tick, t.value, b.value, tuple(self._without))

    # ------------------------------------------------------------ the rules

    def _await(self, inp: _Input, want: int | None, now: float) -> None:
        inp.value, inp.want, inp.early = None, None, False
        if want is None:
            return
        pending = inp.pending
        down_waited = self._waits_down(inp.service)  # as if alive: what it sent before it went counts
        if not down_waited and (
            inp.service not in self._alive or inp.service in self._rejoined
        ):  # not waited for: its newest answer, if it is this tick's
            if pending:
                newest = max(pending)
                if newest == want:
                    inp.value = pending[newest]
                pending.clear()
            return
        if pending:
            for t in [t for t in pending if t < want]:
                del pending[t]
                self.counters[inp.stale] += 1
            if want in pending:
                inp.value = pending.pop(want)
                return
            if pending:  # it answered a later tick already: this one's is not coming
                self.counters[inp.skipped] += 1
                self._without.append(inp.skipped)
                return
        inp.want = want
        if down_waited:
            self._joined.add(inp.service)  # the answer comes from its restart: start_timeout_s
        self._set_deadline(inp, now)

    def _await_early(self, inp: _Input, want: int, now: float) -> None:
        """Wait for `want`'s answer before this step, for the next one: once in, it waits in pending."""
        if (
            inp.service not in self._alive
            or inp.service in self._rejoined
            or any(t >= want for t in inp.pending)
        ):
            return  # not waited for, or here (or passed over) already: the next step's _await decides
        if self._joined_after.get(inp.service, -1) >= want:
            # (re)joined after the state of `want` was out: it may never have seen it, and it sees the
            # next state only once that is published; the next step's _await decides (skipped, if so)
            return
        inp.want, inp.early = want, True
        self._set_deadline(inp, now)

    def _set_deadline(self, inp: _Input, now: float) -> None:
        """A service's first answer since it came up gets the start timeout, later ones the tick's."""
        if inp.service in self._joined:
            self._joined.discard(inp.service)
            inp.timeout_s = self.start_timeout_s
        else:
            inp.timeout_s = self.tick_timeout_s
        inp.deadline = now + inp.timeout_s

    def _arrived(self, inp: _Input, for_tick: int, value: object) -> None:
        self._answered.add(inp.service)
        self._rejoined.discard(inp.service)  # it hears the states again: waited for from the next one on
        self._joined.discard(inp.service)  # and past its first (slow) answer: the tick's deadline
        want = inp.want
        if want is not None and inp.early and for_tick >= want:
            inp.want, inp.early = None, False  # the next step takes (or passes over) it
            inp.pending[for_tick] = value
            return
        if want is None:
            if for_tick in inp.pending:
                self.counters[inp.stale] += 1  # a second answer to one tick: the first one counts
            else:
                inp.pending[for_tick] = value
        elif for_tick == want:
            inp.value, inp.want = value, None
        elif for_tick < want:
            if not self._last:  # (the last state's wait: the earlier states' last answers still come)
                self.counters[inp.stale] += (
                    1  # an answer to an earlier tick (after a timeout, or a duplicate)
                )
        else:
            inp.pending[for_tick] = value
            self._go_without(inp, inp.skipped)

    def _go_without(self, inp: _Input, why: str) -> None:
        inp.want, inp.early = None, False
        self.counters[why] += 1
        self._without.append(why)


class RealtimeClock:
    """Realtime scheduling (see the module docstring)."""

    def __init__(self, *, timestep_s: float, stale_ticks: int, base_cmds: bool = False) -> None:
        """stale_ticks: how much older than the tick a torque may be (the core's arm timeout); base_cmds:
        whether base commands come from the bus (the sim's `--base-source mpc`)."""
        self.timestep_s, self.stale_ticks, self.base_cmds = timestep_s, stale_ticks, base_cmds
        self.counters: dict[str, int] = dict.fromkeys(CLOCK_COUNTERS, 0)
        self._start: float | None = None  # when the first state was published
        self._slot = 1  # the slot whose end the next tick waits for
        self._waited = False  # the current slot's tick waited for its end (so it is not late)
        self._tick: int | None = None
        self._step: Step | None = None
        self._torque: tuple[int, object] | None = None  # the newest since the last tick
        self._cmd: tuple[int, tuple[float, float]] | None = None
        self._last_tau_tick = self._last_cmd_tick = -1

    @property
    def tick(self) -> int | None:
        return self._tick

    def take_resend(self) -> tuple[int, int] | None:
        """Never: a realtime sim steps on, a service that comes back answers the states it sees."""
        return None

    def on_peer(self, service: str, alive: bool, now: float) -> Decision:
        """Liveliness does not matter here: the realtime clock waits for no one."""
        return self.decide(now)

    def on_published(self, tick: int, now: float) -> Decision:
        if self._start is None:
            self._start = now
        self._tick, self._step = tick, None
        return self.decide(now)

    def on_torque(self, for_tick: int, tau: object, now: float) -> Decision:
        self._torque = (for_tick, tau)
        return self.decide(now)

    def on_base_cmd(self, for_tick: int, cmd: tuple[float, ...], now: float) -> Decision:
        self._cmd = (for_tick, cmd)
        return self.decide(now)

    def on_time(self, now: float) -> Decision:
        return self.decide(now)

    def on_stepped(self, tick: int) -> Decision:
        self._tick, self._step = None, None
        return HOLD

    def decide(self, now: float) -> Decision:
        """Wait for the end of the tick's slot, then step with the fresh inputs (decided once per tick)."""
        if self._tick is None or self._start is None:
            return HOLD
        if self._step is not None:
            return self._step
        dt, c = self.timestep_s, self.counters
        target = self._start + self._slot * dt
        if now < target:
            self._waited = True
            return Wait(target)
        if not self._waited and now > target + dt:
            c["deadline_misses"] += 1
            if now > target + RESYNC_TICKS * dt:
                c["resyncs"] += 1
                self._start = now - self._slot * dt
        self._slot += 1
        self._waited = False
        tick, without = self._tick, []
        tau = cmd = None
        if self._torque is not None:
            for_tick, value = self._torque
            self._torque = None
            if for_tick > self._last_tau_tick and for_tick >= tick - self.stale_ticks:
                tau, self._last_tau_tick = value, for_tick
            else:
                c["torque_stale"] += 1
                without.append("torque_stale")
        if self.base_cmds and self._cmd is not None:
            for_tick, value = self._cmd
            self._cmd = None
            if for_tick > self._last_cmd_tick:
                cmd, self._last_cmd_tick = value, for_tick
            else:
                c["base_cmd_stale"] += 1
                without.append("base_cmd_stale")
        self._step = Step(tick, tau, cmd, tuple(without))
        return self._step
