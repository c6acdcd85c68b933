"""Encode and decode bus messages; the Zenoh encoding string; schemas for MCAP.

Every payload is a serialized protobuf message with the Zenoh encoding
`application/protobuf;<full type name>` (e.g. `application/protobuf;irmpc.v1.RobotState`). Decoding
checks the key against the registry, the encoding's type against the key's, and the bytes against the
type; anything wrong raises `SchemaError` naming the key, the expected type and the reason.
"""

from __future__ import annotations

from functools import cache

from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.message import DecodeError, Message

from schemas.errors import SchemaError
from schemas.registry import message_types, topic_for_key

PROTOBUF_ENCODING = "application/protobuf"


def type_name(msg: Message | type[Message]) -> str:
    """Full protobuf name, e.g. "irmpc.v1.RobotState"."""
    return msg.DESCRIPTOR.full_name


def encoding_for(msg: Message | type[Message]) -> str:
    """The Zenoh encoding string for a message or type: `application/protobuf;<full name>`."""
    return f"{PROTOBUF_ENCODING};{type_name(msg)}"


def encode(msg: Message) -> tuple[bytes, str]:
    """Serialize a message: (payload bytes, Zenoh encoding string)."""
    return msg.SerializeToString(), encoding_for(msg)


def parse_encoding(encoding: object) -> str | None:
    """The type named by an encoding string, or None when it names none (`application/protobuf`).

    Accepts a `zenoh.Encoding` too (its `str()` is `application/protobuf;<type>`). Raises SchemaError
    for a non-protobuf encoding.
    """
    text = str(encoding) if encoding is not None else ""
    mime, _, schema = text.partition(";")
    if mime.strip() != PROTOBUF_ENCODING:
        raise SchemaError(f"encoding {text!r} is not {PROTOBUF_ENCODING}[;<type>]")
    return schema.strip() or None


def message_type(full_name: str) -> type[Message]:
    """The class for a full protobuf name; SchemaError listing the known types otherwise."""
    types = message_types()
    try:
        return types[full_name]
    except KeyError:
        raise SchemaError(f"unknown message type {full_name!r}; known: {', '.join(sorted(types))}") from None


def decode_as(msg_type: type[Message], payload: bytes | bytearray | memoryview, *, key: str = "") -> Message:
    """Parse bytes as `msg_type`; SchemaError when they do not parse."""
    msg = msg_type()
    try:
        msg.ParseFromString(bytes(payload))
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise SchemaError(f"payload does not decode: {exc}", key=key, expected=type_name(msg_type)) from None
    return msg


def decode(
    key: str, payload: bytes | bytearray | memoryview, encoding: object, *, reply: bool = False
) -> Message:
    """Decode a sample that arrived on `key` with `encoding`.

    Args:
        key: the concrete key expression, `irmpc/<robot>/<module>/<topic>`.
        payload: the sample's bytes.
        encoding: the sample's encoding (string or zenoh.Encoding).
        reply: decode as the reply type of a queryable key (irm/query -> IrmAnswer).

    Raises:
        SchemaError: unknown key, non-protobuf encoding, a type other than the key's, or bytes that
            do not parse. The message names the key, the expected type and the reason.
    """
    topic = topic_for_key(key)
    expected = topic.reply_type if reply else topic.msg_type
    if expected is None:
        raise SchemaError("topic has no reply type", key=key, expected=type_name(topic.msg_type))
    want = type_name(expected)
    try:
        named = parse_encoding(encoding)
    except SchemaError as exc:
        raise SchemaError(exc.reason, key=key, expected=want) from None
    if named is not None and named != want:
        raise SchemaError(f"wrong type {named!r} on this key", key=key, expected=want)
    return decode_as(expected, payload, key=key)


def sim_time_ns(msg: Message) -> int | None:
    """The sim time a message refers to: header.sim_time_ns, or a Foxglove message's timestamp."""
    fields = msg.DESCRIPTOR.fields_by_name
    if "header" in fields:
        return int(msg.header.sim_time_ns)
    if "timestamp" in fields:
        ts = msg.timestamp
        return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
    if "entities" in fields and len(msg.entities):  # foxglove.SceneUpdate
        ts = msg.entities[0].timestamp
        return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)
    return None


def _add_file(fd: FileDescriptor, out: descriptor_pb2.FileDescriptorSet, seen: set[str]) -> None:
    if fd.name in seen:
        return
    seen.add(fd.name)
    for dep in fd.dependencies:
        _add_file(dep, out, seen)
    proto = descriptor_pb2.FileDescriptorProto()
    fd.CopyToProto(proto)
    out.file.append(proto)


@cache
def _fds_bytes(full_name: str) -> bytes:
    msg_type = message_type(full_name)
    out = descriptor_pb2.FileDescriptorSet()
    _add_file(msg_type.DESCRIPTOR.file, out, set())
    return out.SerializeToString()


def file_descriptor_set(msg_type: Message | type[Message]) -> bytes:
    """Serialized FileDescriptorSet of the type's file and its imports (dependencies first), as MCAP's
    protobuf profile wants for a schema's data."""
    return _fds_bytes(type_name(msg_type))
