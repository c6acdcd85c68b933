"""Typed publish and subscribe; bad input is counted per key, logged once per key, and dropped.

pub = Publisher(session, cfg.key("sim/state"), RobotState, source="sim")
pub.put(state)                        # header.seq / wall_time_ns / source filled in

def on_state(key: str, msg: RobotState) -> None: ...
sub = subscribe(session, cfg.key("sim/state"), on_state)   # type from the registry

History: a Publisher is a Zenoh advanced publisher (zenoh.ext) that keeps its last `history_s` seconds
of samples (sized per topic from its rate, TOPIC_RATE_HZ) and announces itself, so an advanced
subscriber that joins late (a restarted recorder: `HistorySubscriber`) fetches what it missed; each
sample carries a per-publisher sequence number, so the subscriber drops history that overlaps live
samples, reports gaps and asks for them again. `history_s` comes from `open_session(cfg)`
(`--history-s`, default $IRMPC_HISTORY_S or DEFAULT_HISTORY_S); 0 makes plain publishers.
Plain subscribers (`subscribe`) see no difference.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import zenoh
from google.protobuf.message import Message
from zenoh import ext as zext

from schemas import codec
from schemas.errors import SchemaError
from services.bus.errors import BusError
from services.bus.validate import Rejected, check_encoding, parse

T = TypeVar("T")

log = logging.getLogger("irmpc.bus")


DEFAULT_HISTORY_S = 10.0
"""Seconds of samples a publisher keeps for late subscribers: a recorder restart takes 1-3 s, and a
lockstep sim runs at up to ~3x real time while its 1 kHz cache is sized for real time."""
HISTORY_ENV = "IRMPC_HISTORY_S"
"""Environment variable overriding DEFAULT_HISTORY_S (the default of every service's --history-s)."""
TOPIC_RATE_HZ: dict[str, float] = {"sim/state": 1000.0, "arm/torque": 1000.0}
"""Publication rate [Hz] per topic (`<module>/<topic>`), to size the caches; others DEFAULT_RATE_HZ."""
DEFAULT_RATE_HZ = 50.0  # the 20 Hz MPC / horizon topics with margin; status is 1 Hz
MIN_CACHE_SAMPLES = 8
HEARTBEAT_S = 1.0
"""A publisher sends its last sequence number this often, only when it changed (sporadic
heartbeat): a subscriber then notices a lost last sample too and asks for it."""

HISTORY_DEPTH_FACTOR = 2.0
"""A HistorySubscriber holds back up to this many caches' worth of live samples per publisher."""

_history_s: float | None = None  # set by open_session (the process's --history-s); None: the default


def default_history_s() -> float:
    """$IRMPC_HISTORY_S if set (seconds, >= 0), else DEFAULT_HISTORY_S."""
    raw = os.environ.get(HISTORY_ENV, "")
    if not raw:
        return DEFAULT_HISTORY_S
    try:
        value = float(raw)
    except ValueError:
        raise BusError(f"${HISTORY_ENV} must be a number of seconds, got {raw!r}") from None
    if value < 0 or not math.isfinite(value):
        raise BusError(f"${HISTORY_ENV} must be >= 0, got {raw!r}")
    return value


def set_history_s(history_s: float | None) -> None:
    """The history of the Publishers this process declares from now on (None: the default)."""
    global _history_s
    if history_s is not None and (history_s < 0 or not math.isfinite(history_s)):
        raise BusError(f"history must be >= 0 s, got {history_s}")
    _history_s = history_s


def process_history_s() -> float:
    """The history [s] a Publisher declared now gets."""
    return default_history_s() if _history_s is None else _history_s


def cache_samples(key_expr: str, seconds: float) -> int:
    """Samples to cache for `seconds` of `key_expr` (`irmpc/<robot>/<module>/<topic>`) at its rate."""
    topic_name = "/".join(str(key_expr).split("/")[2:])
    rate_hz = TOPIC_RATE_HZ.get(topic_name, DEFAULT_RATE_HZ)
    return max(MIN_CACHE_SAMPLES, math.ceil(rate_hz * seconds))


class BadInput:
    """Counts rejected samples per key; logs the first of each key with its reason. Thread-safe.

    Services put `counts()` into their ServiceStatus counters (as `bad_input/<key>`).
    """

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._reasons: dict[str, str] = {}
        self._log = logger or log

    def record(self, key: str, reason: str) -> None:
        with self._lock:
            first = key not in self._counts
            self._counts[key] = self._counts.get(key, 0) + 1
            if first:
                self._reasons[key] = reason
        if first:
            self._log.warning("dropping bad input on %s: %s (logged once per key)", key, reason)

    def reject(self, key: str, rejected: Rejected) -> None:
        """Count a sample a validator refused, as `<reason>@<key>` (services.bus.validate.REASONS)."""
        self.record(f"{rejected.reason}@{key}", rejected.detail)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def reasons(self) -> dict[str, str]:
        """The first reason seen per key."""
        with self._lock:
            return dict(self._reasons)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counters(self, prefix: str = "bad_input/") -> dict[str, int]:
        """For ServiceStatus.counters: {"bad_input/<key>": n, ...}."""
        return {f"{prefix}{k}": v for k, v in self.counts().items()}


BAD_INPUT = BadInput()
"""The process-wide default tracker used when none is passed."""


def decode_put(
    sample: zenoh.Sample,
    msg_type: type[Message],
    bad: BadInput,
    check: Callable[[Message], None] | None = None,
) -> Message | None:
    """The message of a PUT sample, taken as a consumer takes it (services.bus.validate): its encoding must
    name `msg_type`, its bytes must parse, and `check(msg)` (one of validate's checks, or the consumer's
    own with its clock) must not raise Rejected. None for a DELETE and for a rejected sample, counted in
    `bad` as `<reason>@<key>` and logged once per reason and key."""
    if sample.kind != zenoh.SampleKind.PUT:
        return None
    try:
        check_encoding(sample.encoding, msg_type)
        msg = parse(sample.payload.to_bytes(), msg_type)
        if check is not None:
            check(msg)
    except Rejected as exc:
        bad.reject(str(sample.key_expr), exc)
        return None
    return msg


def decode_checked(
    sample: zenoh.Sample,
    msg_type: type[Message],
    bad: BadInput,
    convert: Callable[[Message], T],
    errors: type[Exception] | tuple[type[Exception], ...] = ValueError,
    check: Callable[[Message], None] | None = None,
) -> T | None:
    """`convert` of the message of a PUT sample (taken as `decode_put` takes it, with `check`); None for a
    DELETE, a rejected sample and a message `convert` refuses with one of `errors` (counted in `bad` as
    `bad_value@<key>`)."""
    msg = decode_put(sample, msg_type, bad, check)
    if msg is None:
        return None
    try:
        return convert(msg)
    except errors as exc:
        bad.reject(str(sample.key_expr), Rejected("bad_value", f"bad {msg_type.DESCRIPTOR.name}: {exc}"))
        return None


def zenoh_encoding(msg_type: Message | type[Message]) -> zenoh.Encoding:
    """`application/protobuf;<full type name>` as a zenoh.Encoding."""
    return zenoh.Encoding(codec.encoding_for(msg_type))


class Publisher:
    """A declared Zenoh publisher for one key and one message type.

    `put` fills the header (when the type has one): `seq` counts from 0 per publisher,
    `wall_time_ns` is stamped now unless set, `source` defaults to the publisher's. The sim time is
    the caller's: set `msg.header.sim_time_ns` before `put`.

    Args:
        session: an open Zenoh session.
        key_expr: a concrete key, e.g. `cfg.key("sim/state")`.
        msg_type: the protobuf class; `put` refuses other types.
        source: the publishing service's name, for `header.source`.
        block: congestion control BLOCK (default; nothing is dropped, a full queue waits) or DROP.
        express: send at once, without batching (lower latency, more packets).
        history_s: seconds of samples kept for late subscribers (None: the process's, `process_history_s()`;
            0: a plain Zenoh publisher, no cache, no sequence numbers); see the module docstring.
        first_seq: the header.seq of the first message (a resumed stream goes on with its numbers).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        msg_type: type[Message],
        *,
        source: str = "",
        block: bool = True,
        express: bool = False,
        history_s: float | None = None,
        first_seq: int = 0,
    ) -> None:
        self.key_expr = str(key_expr)
        self.msg_type = msg_type
        self.source = source
        self._has_header = "header" in msg_type.DESCRIPTOR.fields_by_name
        self._seq = int(first_seq)  # a restarted publisher continues its stream (the sim's --resume)
        self._lock = threading.Lock()
        self._session = session
        self._matcher: zenoh.Publisher | None = None
        seconds = process_history_s() if history_s is None else float(history_s)
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.cache_samples = cache_samples(self.key_expr, seconds) if seconds > 0 else 0
        if self.cache_samples:
            self._pub = zext.declare_advanced_publisher(
                session,
                self.key_expr,
                encoding=zenoh_encoding(msg_type),
                congestion_control=congestion,
                express=express,
                # replies keep Zenoh's default congestion control (drop on a full queue): a late
                # subscriber's history is one burst of thousands, and blocking on it stalls this
                # publisher's own puts (measured: a lockstep sim closed its link after 5 s); what a
                # burst drops, the recorder's sweep asks for again
                cache=zext.CacheConfig(max_samples=self.cache_samples),
                sample_miss_detection=zext.MissDetectionConfig(sporadic_heartbeat=HEARTBEAT_S),
                publisher_detection=True,
            )
        else:
            self._pub = session.declare_publisher(
                self.key_expr,
                encoding=zenoh_encoding(msg_type),
                congestion_control=congestion,
                express=express,
            )
            self._matcher = self._pub

    @property
    def seq(self) -> int:
        """The seq the next message will get (= messages put so far)."""
        return self._seq

    def put(self, msg: Message) -> bytes:
        """Publish msg (its header stamped); returns the payload sent."""
        if not isinstance(msg, self.msg_type):
            raise BusError(
                f"publisher on {self.key_expr} takes {codec.type_name(self.msg_type)}, "
                f"not {codec.type_name(msg)}"
            )
        with self._lock:
            if self._has_header:
                h = msg.header
                h.seq = self._seq
                if not h.wall_time_ns:
                    h.wall_time_ns = time.time_ns()
                if not h.source:
                    h.source = self.source
            self._seq += 1
            payload = msg.SerializeToString()
            self._pub.put(payload)
        return payload

    def put_bytes(self, payload: bytes) -> None:
        """Publish an already serialized message of this publisher's type (no header stamping)."""
        with self._lock:
            self._seq += 1
            self._pub.put(payload)

    def matching(self) -> bool:
        """True when at least one subscriber matches this key."""
        if self._matcher is None:  # an advanced publisher has no matching status: ask a plain one
            self._matcher = self._session.declare_publisher(self.key_expr)
        return bool(self._matcher.matching_status.matching)

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches (or the timeout); True when one does."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.matching():
                return True
            time.sleep(0.01)
        return self.matching()

    def undeclare(self) -> None:
        if self._matcher is not None and self._matcher is not self._pub:
            self._matcher.undeclare()
        self._pub.undeclare()


def subscribe(
    session: zenoh.Session,
    key_expr: str,
    callback: Callable[[str, Message], None],
    *,
    msg_type: type[Message] | None = None,
    bad_input: BadInput | None = None,
) -> zenoh.Subscriber:
    """Subscribe and decode; `callback(key, msg)` runs on Zenoh's threads for each good sample.

    The type is the registry's for each sample's key (so wildcards work), or `msg_type` when given (the
    encoding must then name that type). A sample that does not decode, names another type, or comes
    on a key the registry does not know is counted in `bad_input` (default BAD_INPUT), logged once
    per key with the reason, and dropped. An exception in `callback` is counted and logged the same
    way; it never reaches Zenoh.
    """
    bad = bad_input or BAD_INPUT

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        try:
            payload = sample.payload.to_bytes()
            if msg_type is None:
                msg = codec.decode(key, payload, sample.encoding)
            else:
                named = codec.parse_encoding(sample.encoding)
                want = codec.type_name(msg_type)
                if named is not None and named != want:
                    raise SchemaError(f"wrong type {named!r} on this key", key=key, expected=want)
                msg = codec.decode_as(msg_type, payload, key=key)
        except SchemaError as exc:
            bad.record(key, exc.reason)
            return
        try:
            callback(key, msg)
        except Exception as exc:  # a subscriber's bug must not kill Zenoh's thread
            bad.record(key, f"callback raised {type(exc).__name__}: {exc}")
            log.debug("callback error on %s", key, exc_info=True)

    return session.declare_subscriber(key_expr, on_sample)


class MissCounter:
    """Samples an advanced subscriber found missing (gaps in a publisher's sequence numbers that it
    could not fetch again), per publisher (`<zid>/<eid>` of its entity id). Thread-safe."""

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._log = logger or log

    def __call__(self, miss: zext.Miss) -> None:
        src = f"{miss.source.zid}/{miss.source.eid}"
        with self._lock:
            first = src not in self._counts
            self._counts[src] = self._counts.get(src, 0) + int(miss.nb)
        if first:
            self._log.warning("missed %d samples of publisher %s (logged once per publisher)", miss.nb, src)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())


_BATCH = 1000  # samples a HistorySubscriber delivers per turn of its lock
HISTORY_CHANNEL_FACTOR = 8
"""A HistorySubscriber's channel holds this many times `max_samples` samples (a history burst from every
publisher at once, and the live ones behind it) before Zenoh's network threads wait for it."""


class HistorySubscriber:
    """An advanced subscriber (zenoh.ext) on `key_expr` that also gets what matching Publishers cached:
    at declaration from those present, and from each one that appears later (a late joiner); gaps in
    a publisher's sequence are asked for again (heartbeats catch a lost last sample), and what stays
    missing is counted in `misses`. `callback(sample)` runs on one thread of this subscriber's own,
    per publisher in order and once (history that overlaps live samples is dropped by Zenoh);
    an exception in it is logged and dropped.

    Samples reach that thread through a channel of `capacity` samples, not through a Zenoh callback:
    Zenoh delivers to an advanced subscriber while holding the subscriber's lock, and a Python callback
    sits behind a small bounded channel, so a history burst (tens of thousands of samples, each taking
    the GIL) kept Zenoh's network threads waiting inside that lock for seconds; anything else that
    needed it waited too (a session close for as long as the backlog took, and a call that holds the
    GIL, such as undeclaring an advanced publisher whose key this subscriber matches, for ever).

    Args:
        history_s: ask for samples at most this old [s] (None: all a publisher cached).
        max_samples: per publisher, the most samples asked for, and the most live samples held back
            while its history is on the way (Zenoh delivers them once the history is in; without a
            bound it delivers live samples at once and then drops the older history as stale).
            Default: twice the largest cache of `process_history_s()` (HISTORY_DEPTH_FACTOR).
        capacity: samples queued for `callback` before Zenoh waits (default HISTORY_CHANNEL_FACTOR
            times `max_samples`; memory is taken only by what is queued).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        callback: Callable[[zenoh.Sample], None],
        *,
        history_s: float | None = None,
        max_samples: int | None = None,
        capacity: int | None = None,
        logger: logging.Logger | None = None,
    ) -> None:
        self._log = logger or log
        self.misses = MissCounter(logger)
        if max_samples is None:
            seconds = process_history_s() if history_s is None else history_s
            fastest_hz = max([DEFAULT_RATE_HZ, *TOPIC_RATE_HZ.values()])
            max_samples = max(MIN_CACHE_SAMPLES, math.ceil(HISTORY_DEPTH_FACTOR * fastest_hz * seconds))
        self.max_samples = max_samples
        self.capacity = capacity or max(1 << 16, HISTORY_CHANNEL_FACTOR * max_samples)
        self._callback = callback
        self._lock = threading.Lock()  # one delivery at a time: the thread's or drain()'s
        self._closed = False
        self._failed = False
        self.delivered = 0  # samples taken off the channel
        self._sub = zext.declare_advanced_subscriber(
            session,
            key_expr,
            zenoh.handlers.FifoChannel(self.capacity),
            history=zext.HistoryConfig(
                detect_late_publishers=True, max_samples=max_samples, max_age=history_s
            ),
            recovery=zext.RecoveryConfig(heartbeat=True),
            subscriber_detection=True,
        )
        # read through the handler: a call on the subscriber object itself borrows it, and undeclare()
        # from another thread then fails ("Already borrowed")
        self._samples = self._sub.handler
        self._miss_listener = self._sub.sample_miss_listener(zenoh.handlers.FifoChannel(self.capacity))
        self._thread = threading.Thread(target=self._run, name="history-subscriber", daemon=True)
        self._thread.start()

    def _deliver(self, sample: zenoh.Sample) -> None:  # holding self._lock
        self.delivered += 1
        if self._closed:
            return
        try:
            self._callback(sample)
        except Exception as exc:  # a subscriber's bug must not end the delivery
            if not self._failed:
                self._failed = True
                self._log.warning(
                    "history subscriber callback raised %s: %s (logged once)", type(exc).__name__, exc
                )

    def _take_queued(self, limit: int | None = None) -> int:  # holding self._lock
        n = 0
        while (limit is None or n < limit) and (sample := self._samples.try_recv()) is not None:
            self._deliver(sample)
            n += 1
        while (miss := self._miss_listener.try_recv()) is not None:
            self.misses(miss)
        return n

    def _run(self) -> None:
        while True:
            try:
                sample = self._samples.recv()  # without the GIL
            except zenoh.ZError:  # the channel is closed: undeclared, or the session closed
                return
            with self._lock:  # in batches: drain() gets its turn
                self._deliver(sample)
                self._take_queued(_BATCH)

    def drain(self, timeout_s: float = 1.0, quiet_s: float = 0.02) -> bool:
        """Deliver what is queued now, on the calling thread too: True once the channel was found empty
        twice, `quiet_s` apart (a sample the delivery thread had just taken is delivered by then too);
        False when `timeout_s` passed first. Live samples that keep coming do not keep it waiting."""
        end = time.monotonic() + timeout_s
        for attempt in range(2):
            while True:
                if not self._lock.acquire(timeout=max(0.0, end - time.monotonic())):
                    return False
                try:
                    n = self._take_queued(_BATCH)
                finally:
                    self._lock.release()
                if n < _BATCH:
                    break
                if time.monotonic() >= end:
                    return False
            if attempt == 0:
                time.sleep(quiet_s)
        return True

    def undeclare(self, timeout_s: float = 2.0) -> None:
        """No callback after this returns (unless one is still running after `timeout_s`)."""
        self._closed = True
        if self._lock.acquire(timeout=timeout_s):  # the miss listener is read under the lock only
            try:
                self._miss_listener.undeclare()
            finally:
                self._lock.release()
        self._sub.undeclare()
        self._thread.join(timeout=timeout_s)


FETCH_CAPACITY = 1 << 16
"""Replies a history sweep buffers before Zenoh's network thread waits for the caller to take them: more
than all caches of a run hold, so a sweep never stalls the link it comes on (and the live samples on it)."""


def fetch_history(
    session: zenoh.Session,
    key_expr: str,
    callback: Callable[[zenoh.Sample], None],
    *,
    timeout_s: float = 5.0,
    capacity: int = FETCH_CAPACITY,
    cancel: Callable[[], bool] | None = None,
) -> int:
    """Ask every matching Publisher's cache in other sessions for all it holds, once; `callback(sample)`
    for each reply (in no particular order, possibly samples the caller already has); blocks until the
    replies are in (or `timeout_s`, or `cancel()` says so after a reply); returns how many came.

    A HistorySubscriber's own history can miss a publisher that the session had not discovered yet when
    it asked (a peer found later by gossip): Zenoh then delivers that publisher's live samples first and
    drops its older cached ones as stale. A late sweep with this fills them in.

    Only remote caches are asked (`Locality.REMOTE`): Zenoh serves a query to a queryable of the asking
    session inside `get` itself, on the calling thread, holding that cache's lock while it pushes the
    replies into the reply channel, which only this caller drains, after `get` returns. Once the channel
    was full (remote replies come first), that thread waited on itself for ever, the network thread that
    delivered into the same channel with it, and the session's next put on that publisher (the
    recorder's status at stop) waited on the cache lock: a recorder hung at stop (seen > 20 s). A
    session's own publications are live in it anyway."""
    n = 0
    replies = session.get(
        f"{key_expr}/@adv/**",
        zenoh.handlers.FifoChannel(max(1, int(capacity))),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        accept_replies=zenoh.ReplyKeyExpr.ANY,  # a cache answers with the data key, not the @adv one
        allowed_destination=zenoh.Locality.REMOTE,
        timeout=timeout_s,
    )
    for reply in replies:
        if cancel is not None and cancel():
            break  # the rest are dropped with the channel
        if reply.ok is not None:
            n += 1
            callback(reply.ok)
    return n
