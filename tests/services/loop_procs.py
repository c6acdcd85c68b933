"""Helpers for the sim + arm loop tests: start the services as processes on a peer bus, read recordings."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

from mcap.reader import make_reader

from schemas import irmpc_pb2 as pb
from tests.procs import Proc, free_port, loopback, start, unique_namespace


@dataclass
class PeerBus:
    """The sim listens on a free loopback port; every other process connects to it (multicast off)."""

    endpoint: str
    namespace: str

    def listen_args(self) -> list[str]:
        return ["--mode", "peer", "--listen", self.endpoint, "--namespace", self.namespace]

    def connect_args(self) -> list[str]:
        return ["--mode", "peer", "--connect", self.endpoint, "--namespace", self.namespace]

    def config(self) -> object:
        from services.bus import BusConfig

        return BusConfig(mode="peer", connect=[self.endpoint], namespace=self.namespace)

    def key(self, topic: str) -> str:
        return f"irmpc/{self.namespace}/{topic}"


def peer_bus() -> PeerBus:
    return PeerBus(loopback(free_port()), unique_namespace("loop"))


def sim_cmd(bus: PeerBus, *args: str) -> list[str]:
    return ["services.cli", "service", "sim", *bus.listen_args(), *args]


def arm_cmd(bus: PeerBus, *args: str) -> list[str]:
    return ["services.cli", "service", "arm", *bus.connect_args(), *args]


def recorder_cmd(bus: PeerBus, out: Path) -> list[str]:
    return ["services.cli", "service", "recorder", "--out", str(out), *bus.connect_args()]


@contextmanager
def loop(
    bus: PeerBus, out: Path, sim_args: tuple[str, ...] = (), arm_args: tuple[str, ...] = ()
) -> Iterator[tuple[Proc, Proc, Proc]]:
    """sim (waits for arm and recorder), then recorder and arm; yields (sim, arm, recorder)."""
    with ExitStack() as stack:
        sim = stack.enter_context(
            start(sim_cmd(bus, "--wait-for", "arm,recorder", *sim_args), ready="irmpc sim: ready", name="sim")
        )
        rec = stack.enter_context(
            start(recorder_cmd(bus, out), ready="irmpc recorder: ready", name="recorder")
        )
        arm = stack.enter_context(start(arm_cmd(bus, *arm_args), ready="irmpc arm: ready", name="arm"))
        yield sim, arm, rec


def recorded(path: Path, key: str, msg_type: type) -> list:
    """Every message on `key` in a finished recording, decoded, in log order."""
    out = []
    with open(path, "rb") as f:
        for _, _channel, message in make_reader(f).iter_messages(topics=[key]):
            m = msg_type()
            m.ParseFromString(message.data)
            out.append(m)
    return out


def states(path: Path, bus: PeerBus) -> list[pb.RobotState]:
    return recorded(path, bus.key("sim/state"), pb.RobotState)
