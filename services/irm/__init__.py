"""The IRM service: a pure core (core.py), its protobuf side (messages.py) and the Zenoh shell (service.py)."""

from services.irm.core import (
    BACKENDS,
    CentroidSpec,
    CoreConfig,
    CoreState,
    IrmResult,
    IrmServiceCore,
    MapSlice,
    MapSpec,
    load_core,
)

__all__ = [
    "BACKENDS",
    "CentroidSpec",
    "CoreConfig",
    "CoreState",
    "IrmResult",
    "IrmServiceCore",
    "MapSlice",
    "MapSpec",
    "load_core",
]
