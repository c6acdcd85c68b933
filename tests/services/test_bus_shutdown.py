"""services.bus.shutdown: SIGINT/SIGTERM stop a service, whatever its main thread holds when they come."""

from __future__ import annotations

import subprocess
import sys
import threading

from services.bus.shutdown import Shutdown
from services.procs import ROOT

# the handler runs in the main thread between two bytecodes; Event.wait holds the event's lock for a few
# of them after each timeout: a handler that called Event.set() there waited for its own lock, for ever
_HELD_LOCK = """
import signal
from services.bus.shutdown import Shutdown
stop = Shutdown.install()
with stop._event._cond:  # what Event.wait holds right after a timeout
    signal.raise_signal(signal.SIGINT)  # the handler runs here, in this thread
print("handled", stop.is_set(), stop.wait(1.0), stop.signal == signal.SIGINT)
"""


def test_a_signal_while_the_main_thread_holds_the_events_lock_stops_it_without_a_deadlock():
    res = subprocess.run(
        [sys.executable, "-c", _HELD_LOCK], cwd=ROOT, capture_output=True, text=True, timeout=30
    )
    assert res.returncode == 0 and res.stdout.split() == ["handled", "True", "True", "True"], res.stderr


def test_a_request_from_another_thread_wakes_every_wait_and_a_timeout_says_false():
    stop = Shutdown()
    assert stop.wait(0.05) is False and not stop.is_set()
    woke: list[bool] = []
    waiters = [threading.Thread(target=lambda: woke.append(stop.wait())) for _ in range(3)]
    for t in waiters:
        t.start()
    stop.request()
    for t in waiters:
        t.join(timeout=5)
    assert woke == [True, True, True] and stop.is_set()
