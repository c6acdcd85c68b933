"""Root exception of the schemas package."""

from __future__ import annotations


class SchemaError(Exception):
    """A message, key or encoding that does not fit the bus contract.

    Attributes:
        key: the key expression the message came on ("" when not known).
        expected: the full protobuf type the key calls for ("" when the key is unknown).
        reason: what was wrong, naming the valid choices where there are any.
    """

    def __init__(self, reason: str, *, key: str = "", expected: str = "") -> None:
        self.key = key
        self.expected = expected
        self.reason = reason
        parts = []
        if key:
            parts.append(f"key {key!r}")
        if expected:
            parts.append(f"expected {expected}")
        prefix = f"{', '.join(parts)}: " if parts else ""
        super().__init__(f"{prefix}{reason}")
