"""Start real processes for integration tests: readiness wait, kill on exit, free ports, unique keys.

    from tests.procs import router, start, unique_namespace

    with router() as bus:                                   # `irmpc service router` on a free port
        with start(["services.registry", "recorder", "--out", str(p), *bus.client_args()],
                   ready="irmpc recorder: ready") as rec:
            ...
            rec.stop()                                      # SIGINT, wait; returns the exit code

- `start(module_and_args, ready=REGEX)` runs `python -m ...` from the repository root, reads its
  stdout and stderr on threads (nothing blocks on a full pipe), waits for a stdout line matching
  `ready` (TimeoutError with the process's output otherwise), and on exit sends SIGTERM, then SIGKILL.
- `python -m services.registry NAME` is `irmpc service NAME` without importing every other
  subcommand (seconds saved per process); use `services.cli` where the test is about the CLI itself.
- `router()` starts a router on `tcp/127.0.0.1:<free port>` with a unique robot name; its `client_args()`
  / `peer_args()` give the flags for processes that join it, `config()` a BusConfig for this process.
- Multicast scouting is off everywhere (the bus default), so parallel tests do not see each other.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from services.bus import BusConfig
from services.procs import ROOT, Proc, free_port, loopback, start

__all__ = ["ROOT", "BusEndpoints", "Proc", "free_port", "loopback", "router", "start", "unique_namespace"]

_counter = itertools.count()


def unique_namespace(prefix: str = "t") -> str:
    """A robot name (key chunk) unique to this test process and call."""
    return f"{prefix}{os.getpid()}x{next(_counter)}"


@dataclass
class BusEndpoints:
    """Where a test bus lives: a router endpoint and a robot name unique to the test."""

    endpoint: str
    namespace: str

    def client_args(self) -> list[str]:
        return ["--mode", "client", "--connect", self.endpoint, "--namespace", self.namespace]

    def peer_args(self) -> list[str]:
        return ["--mode", "peer", "--connect", self.endpoint, "--namespace", self.namespace]

    def config(self, mode: str = "client") -> BusConfig:
        return BusConfig(mode=mode, connect=[self.endpoint], namespace=self.namespace)


@contextmanager
def router(robot: str | None = None, port: int | None = None) -> Iterator[BusEndpoints]:
    """A router service (`irmpc service router`) on a free loopback port; yields its endpoints."""
    port = port or free_port()
    bus = BusEndpoints(loopback(port), robot or unique_namespace())
    with start(
        ["services.registry", "router", "--listen", bus.endpoint, "--namespace", bus.namespace],
        ready="irmpc router: ready",
        name="router",
    ) as proc:
        bus.proc = proc  # type: ignore[attr-defined]
        yield bus
