"""Typed queries: serve a queryable, ask it, and publish a copy of every answer.

A `**` subscriber (the recorder) never sees queries or replies, so `serve(..., publish_to=pub)`
publishes each reply on a plain key too (irm/query -> irm/answer), and `publish_requests_to` each request
(irm/query -> irm/query_copy).

    def answer(q: IrmQuery) -> IrmAnswer: ...
    qbl = serve(session, cfg.key("irm/query"), answer,
                publish_to=Publisher(session, cfg.key("irm/answer"), IrmAnswer, source="irm"))
    ans = query(session, cfg.key("irm/query"), IrmQuery(...), timeout_s=0.05)
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import zenoh
from google.protobuf.message import Message

from schemas import codec
from schemas.errors import SchemaError
from schemas.registry import topic_for_key
from services.bus.errors import BusError
from services.bus.pubsub import BAD_INPUT, BadInput, Publisher, zenoh_encoding
from services.bus.validate import Rejected, check_encoding, parse

log = logging.getLogger("irmpc.bus")


def serve(
    session: zenoh.Session,
    key_expr: str,
    handler: Callable[[Message], Message],
    *,
    publish_to: Publisher | None = None,
    publish_requests_to: Publisher | None = None,
    bad_input: BadInput | None = None,
) -> zenoh.Queryable:
    """Declare a queryable on a registry key (request and reply types come from the registry).

    `handler(request) -> reply` runs on Zenoh's thread, one query at a time. A request whose encoding
    does not name the request type or that does not decode (services.bus.validate) is counted in
    `bad_input` as `<reason>@<key>`, logged once per key, and answered with an error reply; so is a
    handler that raises. Each good reply is also `publish_to.put(reply)` when given, and each request
    that decodes is published to `publish_requests_to` as it came (so a recording holds what was asked).
    """
    topic = topic_for_key(key_expr)
    if topic.reply_type is None:
        raise BusError(f"{key_expr} is not a queryable topic; queryables: irm/query")
    bad = bad_input or BAD_INPUT
    reply_encoding = zenoh_encoding(topic.reply_type)

    def on_query(q: zenoh.Query) -> None:
        key = str(q.key_expr)
        try:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            if q.payload is not None:
                check_encoding(q.encoding, topic.msg_type)
            request = parse(payload, topic.msg_type)
        except Rejected as exc:
            bad.reject(key, exc)
            q.reply_err(f"bad request on {key}: {exc}")
            return
        if publish_requests_to is not None:
            publish_requests_to.put_bytes(payload)  # as it came: its header.seq is the asker's
        try:
            reply = handler(request)
            if not isinstance(reply, topic.reply_type):
                raise BusError(f"handler returned {codec.type_name(reply)}, not {topic.reply_type.__name__}")
        except Exception as exc:
            bad.record(key, f"handler raised {type(exc).__name__}: {exc}")
            q.reply_err(f"{type(exc).__name__}: {exc}")
            return
        if publish_to is not None:
            publish_to.put(reply)  # stamps the header; the reply carries the same stamp
        q.reply(q.key_expr, reply.SerializeToString(), encoding=reply_encoding)

    return session.declare_queryable(key_expr, on_query)


def query(
    session: zenoh.Session,
    key_expr: str,
    request: Message,
    *,
    timeout_s: float = 1.0,
) -> Message:
    """Send `request` to the queryable on `key_expr`; the first good reply, decoded.

    Raises BusError when no queryable answers within `timeout_s`, or every reply is an error or
    does not decode.
    """
    topic = topic_for_key(key_expr)
    if topic.reply_type is None or not isinstance(request, topic.msg_type):
        raise BusError(f"{key_expr} takes queries of {topic.msg_type.__name__} with a reply type")
    errors: list[str] = []
    replies = session.get(
        key_expr,
        payload=request.SerializeToString(),
        encoding=zenoh_encoding(request),
        timeout=timeout_s,
    )
    for reply in replies:
        if reply.ok is None:
            errors.append(reply.err.payload.to_string() if reply.err is not None else "error")
            continue
        sample = reply.ok
        try:
            return codec.decode(str(key_expr), sample.payload.to_bytes(), sample.encoding, reply=True)
        except SchemaError as exc:
            errors.append(str(exc))
    detail = "; ".join(errors) if errors else f"no reply within {timeout_s:g} s"
    raise BusError(f"query on {key_expr} failed: {detail}")
