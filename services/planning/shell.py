"""What every base planner's service shares (the MPC's and `irmpc service planner`'s): the bus plumbing
around a planning core, so both obey one contract and the sim, the recorder and the ACL treat them alike.

* `sim/state` in (Zenoh's thread): taken as services/bus/validate.py says (encoding, lengths, finite
  values, a tick that continues the sim's run; rejections counted as `bad_input/<reason>@<key>`), the
  sim's restarts (a new `header.run_id`, which the sim announces) noticed, and the states of MPC ticks
  (`tick % period_ticks == 0`) handed to one worker thread through a small mailbox (a full one drops its
  oldest, counted as `mailbox_dropped`);
* `arm/ee_horizon` in: checked (lengths, finite, stamped at most HORIZON_WINDOW_NS after the newest
  state: a far-future one would settle every wait), kept by stamp (`HorizonBook`); `horizon_for(stamp)`
  waits for the horizon of a tick, whatever liveliness says (right after start-up the arm's token may
  not have reached us yet, and planning without it would make lockstep runs differ); the first tick, with no horizon yet, waits up
  to FIRST_HORIZON_WAIT_S (there is nothing older to fall back on, and a loaded machine delays the arm's
  first one past the per-tick wait: the first plan was then refused with "no_ee_horizon"); in lockstep
  (`lockstep_stall_s` > 0) as long as the horizon's source is not known dead, up to that bound, after
  which the service fails the run (PlannerStall: `fatal`, non-zero exit), never plans without it;
* `mpc/cmd_vel` and `mpc/plan` out (the subclass fills them); the liveliness of `irmpc/<robot>/<watch>`;
* the worker calls `reset_core()` after a sim restart and `handle(msg)` per MPC-tick state; an exception
  there is counted and logged once, never the end of the loop;
* `close()`: stop the worker, undeclare everything.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable

import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import (
    BadInput,
    BusConfig,
    Publisher,
    Shutdown,
    StatusReporter,
    alive_key,
    announce_ready,
    declare_alive,
    decode_checked,
    decode_put,
    service_of,
    watch_alive,
)
from services.bus.validate import Rejected, StateSequence, check_ee_horizon, check_robot_state
from services.errors import ServicesError
from services.planning.horizon import Horizon, HorizonBook, horizon_from_msg


class PlannerStall(ServicesError):
    """Lockstep: a live peer's input (the EE horizon, the IRM's answer) did not come within the stall
    bound; the service fails the run (non-zero exit) rather than planning without it."""


FIRST_HORIZON_WAIT_S = 2.0
"""How long a tick waits for the EE horizon while none has come yet (afterwards: horizon_wait_s)."""


class _Mailbox:
    """MPC-tick states from Zenoh's thread to the worker, in arrival order; at most `size` wait (a full box
    drops its oldest, counted), so a worker that falls behind the wall clock (realtime) catches up."""

    def __init__(self, size: int) -> None:
        self._cond = threading.Condition()
        self._items: deque[object] = deque()
        self._size = size
        self.dropped = 0

    def put(self, item: object) -> None:
        with self._cond:
            if len(self._items) >= self._size:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def take(self, timeout_s: float) -> object | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None


class PlannerShell:
    """The shared shell; subclasses give `handle(msg)` and `reset_core()` (see the module docstring).

    `self._lock` guards the counters, statuses and whatever the subclass keeps beside them.
    """

    def __init__(
        self,
        session: zenoh.Session,
        bus: BusConfig,
        stop: Shutdown,
        *,
        service: str,
        period_ticks: int,
        horizon_wait_s: float,
        watch: str,
        log: logging.Logger,
        mailbox_size: int = 3,
        lockstep_stall_s: float = 0.0,
        horizon_source: str = "arm",
        n_joints: int,
    ) -> None:
        self.session, self.bus, self.stop = session, bus, stop
        self.n_joints = n_joints  # the robot's arm joints: what a state must carry
        self.service = service
        self.period_ticks = period_ticks
        self.horizon_wait_s = horizon_wait_s
        # lockstep (> 0): wait for a live peer's input as long as it is alive, up to this bound, then fail
        self.lockstep_stall_s = lockstep_stall_s
        self.horizon_source = horizon_source
        self._peers: set[str] = set()
        self._peers_seen: set[str] = set()
        self.fatal: str | None = None  # why the service failed the run (PlannerStall), None while fine
        self._waited_first = False
        self.log = log
        self.bad = BadInput(log)
        self.counters: Counter[str] = Counter()
        self.statuses: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._now_ns = 0
        self._sequence = StateSequence()  # states continue the sim's run; a new run_id is a restart
        self._seen_state = False
        self._reset_pending = False
        self._horizons = HorizonBook()
        self._horizon_cond = threading.Condition()
        self._mailbox = _Mailbox(mailbox_size)
        self._cmd_pub = Publisher(session, bus.key("mpc/cmd_vel"), pb.BaseCmd, source=service)
        self._plan_pub = Publisher(session, bus.key("mpc/plan"), pb.MpcPlan, source=service)
        self._watch_key = alive_key(bus.namespace, watch)
        self._subs: list = []
        self._watch = None
        self._worker = threading.Thread(target=self._run, name=f"{service}-worker", daemon=True)

    # ------------------------------------------------------------ for the subclass

    def handle(self, msg: pb.RobotState) -> object:
        """Plan one MPC tick's state and publish; runs on the worker thread."""
        raise NotImplementedError

    def reset_core(self) -> None:
        """Forget the previous run (the sim restarted at tick 0)."""
        raise NotImplementedError

    def on_alive(self, key: str, alive: bool) -> None:
        """A liveliness change under the watched key (Zenoh's thread); default: nothing."""

    # ------------------------------------------------------------ Zenoh callbacks

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = decode_put(sample, pb.RobotState, self.bad, lambda m: check_robot_state(m, self.n_joints))
        if msg is None:
            return
        tick, stamp = int(msg.tick), int(msg.header.sim_time_ns)
        with self._lock:
            try:
                seen = self._sequence.check(int(msg.header.run_id), tick)
            except Rejected as exc:
                self.bad.reject(str(sample.key_expr), exc)
                return
            self.counters["states"] += 1
            if seen == "duplicate":
                return
            if seen == "restart":  # the sim announced a new run
                self.counters["restarts"] += 1
                self._now_ns = stamp
                self._reset_pending = True
            self._seen_state = True
            self._now_ns = max(self._now_ns, stamp)
        if tick % self.period_ticks == 0:
            self._mailbox.put(msg)

    def _on_horizon(self, sample: zenoh.Sample) -> None:
        with self._lock:
            now_ns = self._now_ns if self._seen_state else None
        horizon = decode_checked(
            sample, pb.EeHorizon, self.bad, horizon_from_msg, check=lambda msg: check_ee_horizon(msg, now_ns)
        )
        if horizon is None:
            return
        with self._horizon_cond:
            self._horizons.add(horizon)
            self._horizon_cond.notify_all()
        with self._lock:
            self.counters["horizons"] += 1

    # ------------------------------------------------------------ the worker

    def start(self) -> None:
        """Subscribe and start the worker. Not in __init__: callbacks (liveliness history comes at once)
        must not run before the subclass has set up what they touch."""
        self._subs = [
            self.session.declare_subscriber(self.bus.key("sim/state"), self._on_state),
            self.session.declare_subscriber(self.bus.key("arm/ee_horizon"), self._on_horizon),
        ]
        self._watch = watch_alive(self.session, self._watch_key, self._on_alive)
        self._worker.start()

    def _on_alive(self, key: str, alive: bool) -> None:
        service = service_of(key)
        with self._horizon_cond:
            if alive:
                self._peers.add(service)
                self._peers_seen.add(service)
            else:
                self._peers.discard(service)
            self._horizon_cond.notify_all()  # a horizon wait on a peer that went stops
        self.on_alive(key, alive)

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self._mailbox.take(0.1)
            if msg is None:
                continue
            with self._lock:
                reset, self._reset_pending = self._reset_pending, False
            if reset:
                self.reset_core()
            try:
                self.handle(msg)
            except PlannerStall as exc:  # lockstep: fail the run loudly, never plan without the input
                self.fatal = str(exc)
                self.log.error("%s", exc)
                self.stop.request()
                return
            except Exception as exc:  # a bug must not stop the loop: counted, logged once
                self.bad.record(self.bus.key("sim/state"), f"tick raised {type(exc).__name__}: {exc}")
                self.log.debug("tick error", exc_info=True)

    def horizon_for(self, stamp_ns: int) -> Horizon | None:
        """The EE horizon of this tick: waited for up to horizon_wait_s (see the module docstring), else
        the newest one before it (counted as `horizon_late`), or None when none came yet (the first call
        waits up to FIRST_HORIZON_WAIT_S for it). Lockstep (`lockstep_stall_s` > 0): waited for as long as
        the horizon's source is not known dead, up to lockstep_stall_s, then PlannerStall. None while the
        source is known dead (`horizon_source_down`): the task stands still until it is back."""
        with self._horizon_cond:
            first = self._horizons.newest is None and not self._waited_first
            self._waited_first = True  # the long wait once: a run without an arm must not pay it each tick
            lockstep = self.lockstep_stall_s > 0
            wait_s = max(self.horizon_wait_s, FIRST_HORIZON_WAIT_S if first else 0.0)
            end = time.monotonic() + (self.lockstep_stall_s if lockstep else wait_s)
            while True:
                gone = self.horizon_source in self._peers_seen and self.horizon_source not in self._peers
                if gone:
                    # the task's owner is down, its task paused where it stood: a horizon it sent before
                    # leads the base on without the arm (tens of mm at the EE). None: the core holds
                    with self._lock:
                        self.counters["horizon_source_down"] += 1
                    return None
                if self._horizons.settled(stamp_ns):
                    break
                left = end - time.monotonic()
                if left <= 0 and lockstep and not gone and not self.stop.is_set():
                    raise PlannerStall(
                        f"lockstep: {self.horizon_source} is alive but sent no EE horizon for "
                        f"{stamp_ns} ns within {self.lockstep_stall_s:g} s (--lockstep-stall-s); the run fails "
                        "rather than planning without it"
                    )
                if left <= 0 or self.stop.is_set():
                    if self._horizons.newest is not None:
                        with self._lock:
                            self.counters["horizon_late"] += 1
                    break
                self._horizon_cond.wait(min(left, 0.05))  # wakes to notice a stop request
            return self._horizons.for_stamp(stamp_ns)

    # ------------------------------------------------------------ status and stop

    def base_counters(self) -> dict[str, int]:
        """Under self._lock: the counters, the mailbox's drops and the statuses (status/<name>)."""
        out = dict(self.counters)
        out["mailbox_dropped"] = self._mailbox.dropped
        for name, n in self.statuses.items():
            out[f"status/{name}"] = n
        return out

    def sim_time_ns(self) -> int:
        with self._lock:
            return self._now_ns

    def serve(
        self, detail: str, state: str = "running", before_ready: Callable[[], None] | None = None
    ) -> None:
        """The rest of a planner service's life once it is built: subscribe, hold its token, publish its
        status (`detail`, `state`), say ready (after `before_ready`, e.g. waiting for peers), run until
        stopped, then undeclare everything. The caller prints the summary after the session closes."""
        self.start()  # subscribed before the token: a lockstep sim waiting for it then sends tick 0
        token = declare_alive(self.session, self.bus.namespace, self.service)
        status = StatusReporter(
            self.session, self.bus, self.service, counters=self.all_counters, sim_time_ns=self.sim_time_ns
        )
        status.detail = detail
        status.start(state)
        if before_ready is not None:
            before_ready()
        announce_ready(self.service)
        self.stop.wait()
        status.stop()
        self.close()
        token.undeclare()

    def close(self) -> None:
        self.stop.request()
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
        for s in self._subs:
            s.undeclare()
        if self._watch is not None:
            self._watch.undeclare()
