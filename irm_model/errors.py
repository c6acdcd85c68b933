"""Root exception of the irm_model package."""


class IrmError(Exception):
    """Any error raised while building, loading, querying or training an IRM."""
