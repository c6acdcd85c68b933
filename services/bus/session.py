"""Opening a Zenoh session from a BusConfig."""

from __future__ import annotations

import zenoh

from services.bus.config import BusConfig
from services.bus.errors import BusError
from services.bus.pubsub import set_history_s

_log_initialized = False


def open_session(config: BusConfig) -> zenoh.Session:
    """Open a Zenoh session; use it as a context manager so it is closed on every path:

        with open_session(cfg) as session:
            ...

    A process that keeps callback subscribers or queryables hangs at exit unless its session is
    closed. Zenoh's own log level comes from RUST_LOG (default: error). The config's `history_s`
    becomes the process's (services.bus.pubsub.set_history_s) when it is set.
    """
    global _log_initialized
    if not _log_initialized:
        zenoh.init_log_from_env_or("error")
        _log_initialized = True
    if config.history_s is not None:
        set_history_s(config.history_s)
    try:
        return zenoh.open(config.zenoh_config())
    except BusError:
        raise
    except Exception as exc:  # zenoh.ZError: e.g. client mode with no router up
        where = ", ".join(config.connect or config.listen) or "(no endpoints)"
        raise BusError(f"cannot open a Zenoh {config.mode} session on {where}: {exc}") from None
