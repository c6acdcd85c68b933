"""What the sim's two bus shells share: the full sim (services/sim/service.py, `SimService`) and the
base-only sim (services/sim/base_only.py, `BaseOnlySim`, with `--arm external --clock robot`).

`serve(make, cfg, bus)` is both `main()`s: the session, the shell `make` builds in it, the liveliness token
`irmpc/<robot>/sim/alive`, the `sim/status` reporter, the wait for the services before the run, the run,
and the one JSON summary line on stdout (the shell's `summary(wall_s)`). `wait_for_services` is the wait
before tick 0 (cfg.start_services(), up to cfg.start_timeout_s), each shell telling which are missing.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any, Protocol

import zenoh

from services.bus import BusConfig, Shutdown, StatusReporter, announce_ready, declare_alive, open_session
from services.bus.liveliness import alive_key
from services.errors import ServicesError
from services.sim.core import SimServiceConfig
from sim.physics import SimCore

SERVICE = "sim"
WAIT_POLL_S = 0.05  # the wait for the services: how often it looks again


class SimShell(Protocol):
    """A sim's bus shell as `serve` drives it."""

    core: SimCore

    def status_detail(self) -> str: ...
    def all_counters(self) -> dict[str, int]: ...
    def wait_for_services(self) -> None: ...
    def run(self) -> None: ...
    def close(self) -> None: ...
    def summary(self, wall_s: float) -> dict[str, Any]: ...


def wait_for_services(
    cfg: SimServiceConfig,
    namespace: str,
    stop: Shutdown,
    missing: Callable[[list[str]], list[str]],
    wait: Callable[[float], object],
) -> None:
    """Block until every service of cfg.start_services() holds its token: `missing(wanted)` says which do
    not yet, `wait(s)` sleeps between looks (at most s). ServicesError when stopped, or after
    cfg.start_timeout_s, naming the missing services and their tokens."""
    wanted = cfg.start_services()
    end = time.monotonic() + cfg.start_timeout_s
    while True:
        left = missing(wanted)
        if not left:
            return
        if stop.is_set():
            raise ServicesError("stopped while waiting for services")
        if time.monotonic() > end:
            raise ServicesError(
                f"sim: services {left} did not come up within {cfg.start_timeout_s} s "
                f"(their tokens {[alive_key(namespace, s) for s in left]})"
            )
        wait(WAIT_POLL_S)


def serve(
    make: Callable[[zenoh.Session, BusConfig, SimServiceConfig, Shutdown], SimShell],
    cfg: SimServiceConfig,
    bus: BusConfig,
) -> int:
    """Run a sim shell as a service (SIGINT / SIGTERM stop it) and print its summary as one JSON line."""
    stop = Shutdown.install()
    with open_session(bus) as session:
        svc = make(session, bus, cfg, stop)
        token = declare_alive(session, bus.namespace, SERVICE)
        status = StatusReporter(
            session, bus, SERVICE, counters=svc.all_counters, sim_time_ns=lambda: svc.core.sim_time_ns
        )
        status.detail = svc.status_detail()
        status.start("starting")
        announce_ready(SERVICE)
        svc.wait_for_services()
        status.state = "running"
        wall0 = time.perf_counter()
        svc.run()
        wall_s = time.perf_counter() - wall0
        status.stop("stopping")
        svc.close()
        token.undeclare()
    print(json.dumps(svc.summary(wall_s)), flush=True)
    return 0
