"""franky-sim as a process: a libfranka protocol server (MuJoCo inside) on a loopback address, for the
tests and the bench. `python -m franky_sim.run_server -s mujoco --hostname HOST`: the simulator is named
(franky-sim 1.0.4's `auto` tries Genesis first and fails without it); its TCP port is libfranka's fixed
1337, so concurrent servers need distinct addresses (`loopback_host()`)."""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from contextlib import contextmanager

from services.procs import Proc, start

READY = "Connect to the server using"
_hosts = itertools.count(1)


def loopback_host() -> str:
    """A 127.x.y.z address of this process alone (libfranka's port is fixed)."""
    pid = os.getpid()
    return f"127.{100 + pid % 100}.{(pid // 100) % 250}.{next(_hosts) % 250 + 1}"


@contextmanager
def franky_sim(host: str, timeout_s: float = 60.0) -> Iterator[Proc]:
    """franky-sim serving on `host` until the context ends (SIGTERM, then SIGKILL)."""
    with start(
        ["franky_sim.run_server", "-s", "mujoco", "--hostname", host],
        ready=READY,
        timeout_s=timeout_s,
        name="franky-sim",
    ) as proc:
        yield proc
