"""Errors of the bus layer."""

from __future__ import annotations

from services.errors import ServicesError


class BusError(ServicesError):
    """A bus operation failed: bad configuration, no reply to a query, a wrong message type."""
