"""Typed publish and subscribe; bad input is counted per key, logged once per key, and dropped.

pub = Publisher(session, cfg.key("sim/state"), RobotState, source="sim")
pub.put(state)                        # header.seq / wall_time_ns / source filled in

def on_state(key: str, msg: RobotState) -> None: ...
sub = subscribe(session, cfg.key("sim/state"), on_state)   # type from the registry
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh
from google.protobuf.message import DecodeError, Message

from schemas import codec
from schemas.errors import SchemaError
from services.bus.errors import BusError

log = logging.getLogger("irmpc.bus")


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


def decode_put(sample: zenoh.Sample, msg_type: type[Message], bad: BadInput) -> Message | None:
    """The message of a PUT sample, parsed as `msg_type` on a service's hot path (no encoding check);
    None for a DELETE, and for bytes that do not parse (counted and logged once per key in `bad`)."""
    if sample.kind != zenoh.SampleKind.PUT:
        return None
    msg = msg_type()
    try:
        msg.ParseFromString(sample.payload.to_bytes())
    except DecodeError as exc:
        bad.record(str(sample.key_expr), f"not a {msg_type.DESCRIPTOR.name}: {exc}")
        return None
    return msg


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
    ) -> None:
        self.key_expr = str(key_expr)
        self.msg_type = msg_type
        self.source = source
        self._has_header = "header" in msg_type.DESCRIPTOR.fields_by_name
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(
            self.key_expr,
            encoding=zenoh_encoding(msg_type),
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            express=express,
        )

    @property
    def seq(self) -> int:
        """The seq the next message will get (= messages put so far)."""
        return self._seq

    def put(self, msg: Message) -> None:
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
            self._pub.put(msg.SerializeToString())

    def put_bytes(self, payload: bytes) -> None:
        """Publish an already serialized message of this publisher's type (no header stamping)."""
        with self._lock:
            self._seq += 1
            self._pub.put(payload)

    def matching(self) -> bool:
        """True when at least one subscriber matches this key."""
        return bool(self._pub.matching_status.matching)

    def wait_matching(self, timeout_s: float) -> bool:
        """Wait until a subscriber matches (or the timeout); True when one does."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.matching():
                return True
            time.sleep(0.01)
        return self.matching()

    def undeclare(self) -> None:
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
