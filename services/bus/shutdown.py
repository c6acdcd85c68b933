"""Clean shutdown on SIGINT and SIGTERM: the handlers set a flag the main loop polls.

The handler takes no lock. Python runs a signal handler in the main thread between two bytecodes, and
the main thread sits in `Shutdown.wait`, that is in `threading.Event.wait`, which holds the event's
(non-reentrant) lock for a few bytecodes after each timeout: a handler that called `Event.set()` there
waited for a lock its own thread held, forever (a service that never stopped on SIGINT or SIGTERM; seen
in make test as an arm, and a recorder, still running 30 s after their SIGINT). So the handler only
sets a flag, and `wait` and `is_set` read it (`wait` every POLL_S at most, and it then sets the event,
outside the handler, for the other threads that wait on it).
"""

from __future__ import annotations

import signal
import threading
import time
from types import FrameType

SHUTDOWN_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM)
POLL_S = 0.1
"""How long `wait` sleeps at most before it looks at the signal flag again [s]."""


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
        self._signalled = False  # set by the signal handler (a plain store: no lock)
        self.signal: int | None = None

    @classmethod
    def install(cls, signals: tuple[signal.Signals, ...] = SHUTDOWN_SIGNALS) -> Shutdown:
        stop = cls()

        def handler(signum: int, frame: FrameType | None) -> None:
            stop.signal = signum
            stop._signalled = True  # never Event.set() here: see the module docstring

        for sig in signals:
            signal.signal(sig, handler)
        return stop

    def request(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._signalled or self._event.is_set()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for shutdown, up to `timeout_s` (None: for ever); True once requested."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if self._signalled:
                self._event.set()  # here, not in the handler: wakes the other threads' waits
                return True
            left = POLL_S if end is None else min(POLL_S, end - time.monotonic())
            if left <= 0:
                return self.is_set()
            if self._event.wait(left):
                return True
