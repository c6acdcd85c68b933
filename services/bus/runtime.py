"""What every service process does around its core: say it is ready, report its status."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable

import zenoh

from schemas import irmpc_pb2 as pb
from services.bus.config import BusConfig
from services.bus.pubsub import Publisher

READY_FMT = "irmpc {service}: ready"
"""The line a service prints on stdout once it has declared everything (tests wait for it)."""


def announce_ready(service: str) -> None:
    """Print the readiness line (see READY_FMT) and flush: one write, line and newline together, so a
    line another thread prints meanwhile never lands inside it (print writes the two apart)."""
    sys.stdout.write(READY_FMT.format(service=service) + "\n")
    sys.stdout.flush()


class StatusReporter:
    """Publishes `<service>/status` (ServiceStatus) every `period_s` from a background thread.

    Args:
        counters: called each period; returns the counters to report (e.g. received, bad_input/<key>).
        sim_time_ns: called each period; the latest sim time the service has seen (0 if none).
    """

    def __init__(
        self,
        session: zenoh.Session,
        config: BusConfig,
        service: str,
        *,
        counters: Callable[[], dict[str, int]] = dict,
        sim_time_ns: Callable[[], int] = lambda: 0,
        period_s: float = 1.0,
    ) -> None:
        self.service = service
        self.state = "starting"
        self.detail = ""
        self._counters = counters
        self._sim_time_ns = sim_time_ns
        self._period_s = period_s
        self._pub = Publisher(session, config.key(f"{service}/status"), pb.ServiceStatus, source=service)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{service}-status", daemon=True)

    def start(self, state: str = "running") -> StatusReporter:
        self.state = state
        self.publish()
        self._thread.start()
        return self

    def publish(self) -> None:
        msg = pb.ServiceStatus(service=self.service, state=self.state, detail=self.detail)
        msg.header.sim_time_ns = int(self._sim_time_ns())
        for name, value in self._counters().items():
            msg.counters[name] = int(value)
        self._pub.put(msg)

    def _run(self) -> None:
        next_t = time.monotonic() + self._period_s
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += self._period_s
            self.publish()

    def stop(self, state: str = "stopping") -> None:
        """Stop the thread and publish a last status with `state`."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.state = state
        self.publish()
