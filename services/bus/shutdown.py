"""Clean shutdown on SIGINT and SIGTERM: the handlers set an event the main loop waits on."""

from __future__ import annotations

import signal
import threading
from types import FrameType

SHUTDOWN_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)


class Shutdown:
    """Set by SIGINT/SIGTERM (or `request()`); services loop `while not stop.wait(period_s)`.

    Install from the main thread (Python delivers signals there):

        stop = Shutdown.install()
        with open_session(cfg) as session:
            ...
            stop.wait()
    """

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal: int | None = None

    @classmethod
    def install(cls, signals: tuple[signal.Signals, ...] = SHUTDOWN_SIGNALS) -> Shutdown:
        stop = cls()

        def handler(signum: int, frame: FrameType | None) -> None:
            stop.signal = signum
            stop._event.set()

        for sig in signals:
            signal.signal(sig, handler)
        return stop

    def request(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for shutdown; True once requested. Wakes at least every 0.1 s to let handlers run."""
        if timeout_s is None:
            while not self._event.wait(0.1):
                pass
            return True
        return self._event.wait(timeout_s)
