"""Network namespaces for multi-host tests on one machine: made by the test, always torn down.

    require()                                    # pytest.skip, with the reason recorded and printed
    with Network(("robot", "planner"), impairable=("planner",)) as net:
        with net.start("ops", ["services.cli", "service", "router", ...], ready="irmpc router: ready"):
            net.impair("planner", delay_ms=5, loss=0.2)    # both directions of planner's link
            net.cut("planner"); net.restore("planner")     # silent blackhole, then back to impaired
            net.clear("planner")

Layout: a hub namespace `ops` holds a bridge with ROUTER_ADDRESS (10.77.0.1/24); every other host is a
namespace with one link to the bridge and 10.77.0.2, .3, ... in host order. Names are unique per
process and call (`ir<pid>x<n>-<host>`), so parallel runs do not collide; the addresses live only inside
these namespaces. Set IRMPC_NETNS=off to skip these tests on purpose (the reason is printed like any other).
Links are veth pairs; where the kernel has no `sch_netem` (`tc qdisc ... netem` fails),
an impairable host's link is a TAP pair joined by tests/deploy/linkrelay.py, which does the delay and
loss in user space. Both give the same API; `net.backend` says which one is in use.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pytest

from tests.procs import ROOT, Proc

HUB = "ops"
SUBNET_PREFIX = "10.77.0"
ROUTER_ADDRESS = f"{SUBNET_PREFIX}.1"
SKIPPED: list[str] = []
"""Reasons the netns tests were skipped in this session (conftest prints them in the summary)."""

_counter = itertools.count()
_probe: dict[str, str | bool | None] = {}


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(list(argv), capture_output=True, text=True, timeout=30)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return proc


def unavailable() -> str | None:
    """Why network namespaces cannot be used here, or None when they can (probed once)."""
    if "netns" in _probe:
        return _probe["netns"]  # type: ignore[return-value]
    reason: str | None = None
    if os.environ.get("IRMPC_NETNS") == "off":
        reason = "disabled by IRMPC_NETNS=off"
    elif not sys.platform.startswith("linux"):
        reason = f"network namespaces need Linux, this is {sys.platform}"
    elif shutil.which("ip") is None:
        reason = "the `ip` command (iproute2) is not installed"
    elif os.geteuid() != 0:
        reason = f"creating network namespaces needs root (CAP_NET_ADMIN); running as uid {os.geteuid()}"
    else:
        name = f"irprobe{os.getpid()}"
        add = _run("ip", "netns", "add", name, check=False)
        if add.returncode != 0:
            reason = f"`ip netns add` is refused here: {add.stderr.strip()}"
        else:
            veth = _run(
                "ip", "-n", name, "link", "add", "pa", "type", "veth", "peer", "name", "pb", check=False
            )
            if veth.returncode != 0:
                reason = f"veth pairs are refused here: {veth.stderr.strip()}"
            _run("ip", "netns", "del", name, check=False)
    _probe["netns"] = reason
    return reason


def netem_available() -> bool:
    """True when `tc qdisc ... netem` works (the kernel has sch_netem); probed once."""
    if "netem" in _probe:
        return bool(_probe["netem"])
    ok = False
    if unavailable() is None and shutil.which("tc") is not None:
        name = f"irprobe{os.getpid()}q"
        _run("ip", "netns", "add", name, check=False)
        try:
            _run("ip", "-n", name, "link", "add", "pa", "type", "veth", "peer", "name", "pb", check=False)
            r = _run(
                "ip",
                "netns",
                "exec",
                name,
                "tc",
                "qdisc",
                "add",
                "dev",
                "pa",
                "root",
                "netem",
                "delay",
                "1ms",
                check=False,
            )
            ok = r.returncode == 0
        finally:
            _run("ip", "netns", "del", name, check=False)
    _probe["netem"] = ok
    return ok


def require() -> None:
    """Skip the calling test, recording and printing why, when namespaces are unavailable."""
    reason = unavailable()
    if reason is not None:
        SKIPPED.append(reason)
        print(f"netns test skipped: {reason}", file=sys.stderr)
        pytest.skip(f"network namespaces unavailable: {reason}")


@dataclass
class Link:
    """A host's link to the hub: `host_if` inside the host's namespace, `hub_if` on the hub's bridge."""

    host: str
    ns: str
    address: str
    host_if: str
    hub_if: str
    relay: subprocess.Popen[str] | None = None
    impairment: tuple[float, float] = (0.0, 0.0)  # (delay_ms, loss) to restore after a cut


class Network:
    """Namespaces `ops` (the hub) + `hosts`, joined on one bridge; see the module docstring."""

    def __init__(
        self, hosts: tuple[str, ...] = ("robot", "planner"), *, impairable: tuple[str, ...] = ()
    ) -> None:
        if HUB in hosts:
            raise ValueError(f"{HUB!r} is the hub, always there; hosts are the others")
        unknown = [h for h in impairable if h not in hosts]
        if unknown:
            raise ValueError(f"impairable hosts {unknown} are not in hosts {list(hosts)}")
        self.hosts = hosts
        self.impairable = impairable
        self.tag = f"{os.getpid() % 100000}x{next(_counter)}"
        self.prefix = f"ir{self.tag}"
        self.ns: dict[str, str] = {h: f"{self.prefix}-{h}" for h in (HUB, *hosts)}
        self.links: dict[str, Link] = {}
        self.backend = "netem" if netem_available() else "linkrelay"
        self._procs: list[Proc] = []

    def address(self, host: str) -> str:
        if host == HUB:
            return ROUTER_ADDRESS
        return f"{SUBNET_PREFIX}.{2 + self.hosts.index(host)}"

    # -- set-up and teardown ---------------------------------------------------------------------

    def __enter__(self) -> Network:
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _build(self) -> None:
        for ns in self.ns.values():
            _run("ip", "netns", "add", ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        hub = self.ns[HUB]
        _run("ip", "-n", hub, "link", "add", "br0", "type", "bridge")
        _run("ip", "-n", hub, "addr", "add", f"{ROUTER_ADDRESS}/24", "dev", "br0")
        _run("ip", "-n", hub, "link", "set", "br0", "up")
        for i, host in enumerate(self.hosts):
            a, b = f"i{self.tag}{i}h", f"i{self.tag}{i}n"  # hub side, host side (<= 15 chars)
            link = Link(host, self.ns[host], self.address(host), host_if=b, hub_if=a)
            self.links[host] = link
            if host in self.impairable and self.backend == "linkrelay":
                link.relay = subprocess.Popen(
                    [sys.executable, "-m", "tests.deploy.linkrelay", a, b, "--seed", str(i)],
                    cwd=ROOT,
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env={**os.environ, "PYTHONPATH": str(ROOT)},
                )
                line = link.relay.stdout.readline()
                if "ready" not in line:
                    raise RuntimeError(f"linkrelay did not start: {line}{link.relay.stderr.read()}")
            else:
                _run("ip", "link", "add", a, "type", "veth", "peer", "name", b)
            _run("ip", "link", "set", a, "netns", hub)
            _run("ip", "link", "set", b, "netns", link.ns)
            _run("ip", "-n", hub, "link", "set", a, "master", "br0")
            _run("ip", "-n", hub, "link", "set", a, "up")
            _run("ip", "-n", link.ns, "addr", "add", f"{link.address}/24", "dev", b)
            _run("ip", "-n", link.ns, "link", "set", b, "up")

    def close(self) -> None:
        """Kill what was started here, stop the relays, delete the namespaces (and so their links)."""
        for proc in reversed(self._procs):
            proc.terminate()
        self._procs.clear()
        for link in self.links.values():
            if link.relay is not None and link.relay.poll() is None:
                link.relay.kill()
                link.relay.wait(timeout=5)
        for ns in self.ns.values():
            _run("ip", "netns", "del", ns, check=False)
        for link in self.links.values():  # a veth left in the root namespace by a half-done set-up
            for name in (link.hub_if, link.host_if):
                if _run("ip", "link", "show", name, check=False).returncode == 0:
                    _run("ip", "link", "del", name, check=False)

    # -- processes -------------------------------------------------------------------------------

    def argv(self, host: str, module_args: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], sys.executable, "-m", *module_args]

    @contextmanager
    def start(
        self,
        host: str,
        module_args: list[str],
        *,
        ready: str | None = None,
        timeout_s: float = 30.0,
        name: str = "",
        env: dict[str, str] | None = None,
    ) -> Iterator[Proc]:
        """`python -m MODULE ARGS` inside `host`'s namespace; terminated on exit (and by close())."""
        proc = Proc(self.argv(host, module_args), name or f"{host}:{module_args[0]}", env)
        self._procs.append(proc)
        try:
            if ready is not None:
                proc.wait_line(ready, timeout_s)
            yield proc
        finally:
            proc.terminate()

    # -- faults ----------------------------------------------------------------------------------

    def _relay(self, link: Link, command: str) -> str:
        assert link.relay is not None and link.relay.stdin is not None and link.relay.stdout is not None
        link.relay.stdin.write(command + "\n")
        link.relay.stdin.flush()
        reply = link.relay.stdout.readline().strip()
        if reply.startswith("error"):
            raise RuntimeError(f"linkrelay: {reply}")
        return reply

    def _netem(self, link: Link, *spec: str) -> None:
        for ns, dev in ((link.ns, link.host_if), (self.ns[HUB], link.hub_if)):
            if spec:
                _run("ip", "netns", "exec", ns, "tc", "qdisc", "replace", "dev", dev, "root", "netem", *spec)
            else:
                _run("ip", "netns", "exec", ns, "tc", "qdisc", "del", "dev", dev, "root", check=False)

    def _link(self, host: str) -> Link:
        link = self.links.get(host)
        if link is None:
            raise ValueError(f"no link for host {host!r}; hosts: {', '.join(self.links)}")
        if self.backend == "linkrelay" and link.relay is None:
            raise ValueError(f"host {host!r} was not made impairable (Network(..., impairable=...))")
        return link

    def impair(self, host: str, *, delay_ms: float, loss: float) -> None:
        """Delay `delay_ms` and drop `loss` (0..1) of the packets, each direction of `host`'s link."""
        if not 0.0 <= loss <= 1.0 or delay_ms < 0:
            raise ValueError(f"want delay_ms >= 0 and 0 <= loss <= 1, got {delay_ms}, {loss}")
        link = self._link(host)
        link.impairment = (delay_ms, loss)
        if link.relay is not None:
            self._relay(link, f"set {delay_ms} {loss}")
        else:
            self._netem(link, "delay", f"{delay_ms}ms", "loss", f"{loss * 100:g}%")

    def cut(self, host: str) -> None:
        """Drop every packet of `host`'s link, silently (no carrier loss, no error: only the lease notices)."""
        link = self._link(host)
        if link.relay is not None:
            self._relay(link, "cut")
        else:
            self._netem(link, "loss", "100%")

    def restore(self, host: str) -> None:
        """Undo cut(): back to the impairment set before it (or none)."""
        link = self._link(host)
        delay_ms, loss = link.impairment
        if delay_ms or loss:
            self.impair(host, delay_ms=delay_ms, loss=loss)
        else:
            self.clear(host)

    def clear(self, host: str) -> None:
        """No delay, no loss."""
        link = self._link(host)
        link.impairment = (0.0, 0.0)
        if link.relay is not None:
            self._relay(link, "clear")
        else:
            self._netem(link)

    def relay_stats(self, host: str) -> dict[str, list[int]] | None:
        """Frames forwarded / dropped per direction (linkrelay backend only)."""
        link = self._link(host)
        if link.relay is None:
            return None
        import json

        return json.loads(self._relay(link, "stats"))
