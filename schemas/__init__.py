"""The bus contract: protobuf messages, the topic registry and the codec.

`schemas` imports nothing from the project's other packages, so any process (or language, through
`irmpc.proto`) can speak the bus. See `registry` for key expressions, `codec` for encode/decode.
"""

from schemas.codec import (
    decode,
    decode_as,
    encode,
    encoding_for,
    file_descriptor_set,
    message_type,
    parse_encoding,
    sim_time_ns,
    type_name,
)
from schemas.errors import SchemaError
from schemas.registry import ALL_KEYS, KEY_ROOT, TOPICS, Topic, key, parse_key, topic, topic_for_key

__all__ = [
    "ALL_KEYS",
    "KEY_ROOT",
    "TOPICS",
    "SchemaError",
    "Topic",
    "decode",
    "decode_as",
    "encode",
    "encoding_for",
    "file_descriptor_set",
    "key",
    "message_type",
    "parse_encoding",
    "parse_key",
    "sim_time_ns",
    "topic",
    "topic_for_key",
    "type_name",
]
