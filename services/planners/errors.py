"""Root exception of the planners package."""

from __future__ import annotations

from services.errors import ServicesError


class PlannerError(ServicesError):
    """Any error of a planner core: an unknown planner name, a bad configuration, bad input values."""
