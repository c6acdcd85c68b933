"""`irmpc launch MANIFEST --host H`: start that host's services, supervise them, stop them cleanly.

    plan = make_plan(load_manifest(path), "robot")     # what would run: configs and command lines
    plan.write_configs()                              # the Zenoh configs into run_dir/<host>/zenoh/
    Supervisor(plan).run(Shutdown.install())          # until SIGINT / SIGTERM

Each service is a child process `python -m services.cli service NAME --config FILE --mode M --namespace R
[args]` in its own session (a terminal's Ctrl-C reaches only the launcher, which then stops the children
in order), killed by the kernel if the launcher dies (PR_SET_PDEATHSIG). Supervision:
- exit -> restart per the policy, after an exponential backoff (`Backoff`);
- health from liveliness: the launcher's own Zenoh session watches `irmpc/<robot>/*/alive`; a running
  child whose token stays missing for `alive_timeout_s` while the router's token is visible is hung (or
  lost its session) and is restarted. While the router's token is not visible the launcher cannot tell,
  and judges by exits only.
- stop: SIGTERM to every service, wait `stop_timeout_s`, SIGKILL what is left; the router goes last.

Everything that happens is an `Event`, printed (`irmpc launch: <service> <what> ...`) and appended as one
JSON line to `run_dir/<host>/events.jsonl` (wall and monotonic times), for the run's report.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib.util import find_spec
from pathlib import Path
from typing import IO, Any

from services.bus.config import BusConfig
from services.bus.liveliness import alive_key, service_of, watch_alive
from services.bus.runtime import StatusReporter
from services.bus.session import open_session
from services.bus.shutdown import Shutdown
from services.deploy.manifest import ROBOT_SERVICES, ROUTER, Manifest, SuperviseConfig
from services.deploy.zenoh_config import client_config, router_config, write_config
from services.errors import DeployError
from services.registry import SERVICES

LAUNCH = "launch"
"""The launcher's own participant name (certificate CN, status and alive keys)."""
READY_LINE = "irmpc launch: ready"
REPO_ROOT = Path(__file__).resolve().parents[1]
PR_SET_PDEATHSIG = 1


# ---- the plan: what runs where ----------------------------------------------------------------------


@dataclass(frozen=True)
class ChildSpec:
    """One service to run: its command line and its rendered Zenoh config."""

    name: str
    argv: tuple[str, ...]
    config_path: Path
    config: dict[str, Any]


@dataclass(frozen=True)
class Plan:
    manifest: Manifest
    host: str
    children: tuple[ChildSpec, ...]
    launch_config_path: Path
    launch_config: dict[str, Any]

    @property
    def host_dir(self) -> Path:
        return self.manifest.run_dir / self.host

    @property
    def events_path(self) -> Path:
        return self.host_dir / "events.jsonl"

    def write_configs(self) -> None:
        header = f"Rendered by irmpc launch {self.manifest.path} --host {self.host}; do not edit."
        for c in self.children:
            write_config(c.config, c.config_path, header)
        write_config(self.launch_config, self.launch_config_path, header)

    def describe(self) -> str:
        m = self.manifest
        lines = [
            f"manifest {m.path} host {self.host} robot {m.namespace} security {m.security} lease {m.lease_ms} ms"
            + (f" certs {m.certs.path}" if m.certs else " (plain TCP, no access control)"),
            f"router on {m.router_host}: listen {', '.join(m.router_listen)}; "
            f"clients connect {', '.join(m.router_connect)}",
            f"run dir {m.run_dir} (children's working directory); events {self.events_path}",
        ]
        if not self.children:
            lines.append("no services on this host")
        for c in self.children:
            lines.append(f"{c.name}: {' '.join(c.argv)}")
        return "\n".join(lines)


RECORDER = "recorder"


def make_plan(manifest: Manifest, host: str, *, python: str = sys.executable) -> Plan:
    """The children of `host` and their configs; checks certificates and that each service exists."""
    h = manifest.host(host)
    certs = manifest.certs
    if certs is not None:
        certs.check(*h.services, LAUNCH)
    missing = [s for s in h.services if find_spec(SERVICES[s]) is None]
    if missing:
        have = [s for s in SERVICES if find_spec(SERVICES[s]) is not None]
        raise DeployError(
            f"service(s) {', '.join(missing)} of host {host!r} not available in this install "
            f"(modules {', '.join(SERVICES[s] for s in missing)} missing); available: {', '.join(have)}"
        )
    zdir = manifest.run_dir / host / "zenoh"
    # The router first: the others connect to it.
    order = sorted(h.services, key=lambda s: s != ROUTER)
    children = []
    for name in order:
        if name == ROUTER:
            conf = router_config(
                list(manifest.router_listen), certs, namespace=manifest.namespace, lease_ms=manifest.lease_ms
            )
            mode = "router"
        else:
            conf = client_config(name, list(manifest.router_connect), certs, lease_ms=manifest.lease_ms)
            mode = "client"
        path = zdir / f"{name}.json5"
        argv = (
            python,
            "-m",
            "services.cli",
            "service",
            name,
            "--config",
            str(path),
            "--mode",
            mode,
            "--namespace",
            manifest.namespace,
            *(("--robot", manifest.robot) if manifest.robot is not None and name in ROBOT_SERVICES else ()),
            *manifest.service_args.get(name, ()),
        )
        if name == RECORDER and not {"--history", "--no-history"} & set(argv):
            # a restarted recorder (a new segment, never the old file) fetches what its publishers
            # still cache, so a restart loses nothing they hold
            argv = (*argv, "--history")
        children.append(ChildSpec(name, argv, path, conf))
    launch_conf = client_config(LAUNCH, list(manifest.router_connect), certs, lease_ms=manifest.lease_ms)
    return Plan(manifest, host, tuple(children), zdir / f"{LAUNCH}.json5", launch_conf)


# ---- restart policy ------------------------------------------------------------------------------------


@dataclass
class Backoff:
    """Exponential restart delay: initial, initial·f, initial·f², ... up to max; reset after a stable run."""

    initial_s: float
    factor: float
    max_s: float
    stable_after_s: float
    failures: int = 0

    @classmethod
    def from_config(cls, sup: SuperviseConfig) -> Backoff:
        return cls(sup.backoff_initial_s, sup.backoff_factor, sup.backoff_max_s, sup.stable_after_s)

    def next_delay(self, ran_s: float) -> float:
        """The wait before restarting a child that ran `ran_s` seconds."""
        if ran_s >= self.stable_after_s:
            self.failures = 0
        delay = min(self.max_s, self.initial_s * self.factor**self.failures)
        self.failures += 1
        return delay


def should_restart(policy: str, returncode: int) -> bool:
    if policy == "always":
        return True
    if policy == "on-failure":
        return returncode != 0
    return False


# ---- events ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Event:
    """One thing that happened: `what` is started, exited, restart, alive, lost, hung, stopping,
    stopped, killed, health, ready."""

    wall_ns: int
    mono_s: float
    host: str
    service: str
    what: str
    pid: int = 0
    returncode: int | None = None
    detail: str = ""

    def line(self) -> str:
        parts = [f"irmpc launch: {self.service} {self.what}"]
        if self.pid:
            parts.append(f"pid {self.pid}")
        if self.returncode is not None:
            parts.append(f"rc {self.returncode}")
        if self.detail:
            parts.append(self.detail)
        return " ".join(parts)


class EventLog:
    """Prints each event and appends it to a JSON-lines file (thread-safe)."""

    def __init__(self, host: str, path: Path | None, out: IO[str] = sys.stdout) -> None:
        self.host = host
        self.events: list[Event] = []
        self._lock = threading.Lock()
        self._out = out
        self._file = None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._file = path.open("a", buffering=1)

    def emit(self, service: str, what: str, **kw: Any) -> Event:
        ev = Event(time.time_ns(), time.monotonic(), self.host, service, what, **kw)
        with self._lock:
            self.events.append(ev)
            print(ev.line(), file=self._out, flush=True)
            if self._file is not None:
                self._file.write(json.dumps(asdict(ev)) + "\n")
        return ev

    def print(self, line: str) -> None:
        with self._lock:
            print(line, file=self._out, flush=True)

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


# ---- health from liveliness ----------------------------------------------------------------------------


class HealthWatch:
    """The launcher's own Zenoh session, opened in the background (retried until the router is up),
    watching `irmpc/<robot>/*/alive`. `alive(name)` is True/False, or None while it cannot tell (no
    session yet, or the router's token is not visible)."""

    def __init__(self, config_path: Path, namespace: str, log: EventLog, *, retry_s: float = 1.0) -> None:
        self.namespace = namespace
        self._cfg = BusConfig(mode="client", config_file=config_path, namespace=namespace)
        self._log = log
        self._retry_s = retry_s
        self._lock = threading.Lock()
        self._alive: dict[str, bool] = {}
        self._session: Any = None
        self._status: Any = None
        self._counters: Callable[[], dict[str, int]] = dict
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._open_loop, name="launch-health", daemon=True)

    def start(self, counters: Callable[[], dict[str, int]] = dict) -> HealthWatch:
        self._counters = counters
        self._thread.start()
        return self

    def _open_loop(self) -> None:
        while not self._stop.is_set():
            try:
                session = open_session(self._cfg)
            except Exception as exc:  # BusError: router not up yet
                detail = str(exc).splitlines()[0][:160]
                if self._stop.wait(self._retry_s):
                    return
                self._log.emit(LAUNCH, "health", detail=f"no session to the router yet ({detail})")
                continue
            with self._lock:
                if self._stop.is_set():
                    session.close()
                    return
                self._session = session
            watch_alive(session, alive_key(self.namespace, "*"), self._on_change, history=True)
            status = StatusReporter(session, self._cfg, LAUNCH, counters=self._counters)
            status.detail = f"host {self._log.host}"
            self._status = status.start()
            self._log.emit(LAUNCH, "health", detail="watching liveliness")
            return

    def _on_change(self, key: str, alive: bool) -> None:
        name = service_of(key)
        with self._lock:
            before = self._alive.get(name)
            self._alive[name] = alive
        if before != alive:  # duplicate PUTs happen: report changes only
            self._log.emit(name, "alive" if alive else "lost", detail="liveliness token")

    def known(self) -> bool:
        """True when the session is up and the router's token is visible."""
        with self._lock:
            return self._session is not None and self._alive.get(ROUTER, False)

    def alive(self, name: str) -> bool | None:
        with self._lock:
            if self._session is None or not self._alive.get(ROUTER, False):
                return None
            return self._alive.get(name, False)

    def seen(self, name: str) -> bool:
        with self._lock:
            return self._alive.get(name, False)

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            session, self._session = self._session, None
            status, self._status = self._status, None
        if status is not None:
            try:
                status.stop()
            except Exception:  # the session may be gone with the router already
                pass
        if session is not None:
            try:
                session.close()
            except Exception as exc:  # zenoh.ZError "close operation timed out" over a lossy link: the
                # watch is over either way, and the launch's exit code is its children's, not this close's
                self._log.emit(LAUNCH, "health", detail=f"session close: {exc}")
        self._thread.join(timeout=5.0)


# ---- children -------------------------------------------------------------------------------------------


def _pdeathsig() -> Callable[[], None] | None:
    """A preexec_fn that asks the kernel to SIGTERM the child when the launcher dies (Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None

    def preexec() -> None:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)

    return preexec


class Child:
    """One supervised service: its process (when running) and its restart state."""

    def __init__(self, spec: ChildSpec, sup: SuperviseConfig, cwd: Path, log: EventLog) -> None:
        self.spec = spec
        self.name = spec.name
        self._sup = sup
        self._cwd = cwd
        self._log = log
        self.backoff = Backoff.from_config(sup)
        self.popen: subprocess.Popen[str] | None = None
        self.started_mono = 0.0
        self.start_at: float | None = 0.0  # when to (re)start; None: not to be started again
        self.starts = 0
        self.missing_since: float | None = None
        self.force_restart = False  # set when the supervisor stopped it as hung
        self.seen_since_start = False  # its liveliness token has been seen since this start
        self._pumps: list[threading.Thread] = []

    @property
    def pid(self) -> int:
        return self.popen.pid if self.popen is not None else 0

    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def start(self, now: float) -> None:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env["PYTHONPATH"] = str(REPO_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._cwd.mkdir(parents=True, exist_ok=True)
        self.popen = subprocess.Popen(
            list(self.spec.argv),
            cwd=self._cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # Ctrl-C reaches only the launcher
            preexec_fn=_pdeathsig(),
        )
        self.started_mono = now
        self.start_at = None
        self.missing_since = None
        self.force_restart = False
        self.seen_since_start = False
        self.starts += 1
        self._pumps = [
            threading.Thread(target=self._pump, args=(self.popen.stdout,), daemon=True),
            threading.Thread(target=self._pump, args=(self.popen.stderr,), daemon=True),
        ]
        for t in self._pumps:
            t.start()
        what = "started" if self.starts == 1 else "restarted"
        self._log.emit(self.name, what, pid=self.popen.pid, detail=f"start #{self.starts}")

    def _pump(self, stream: IO[str]) -> None:
        for line in stream:
            self._log.print(f"[{self.name}] {line.rstrip()}")

    def signal(self, sig: int) -> None:
        if self.running():
            try:
                self.popen.send_signal(sig)
            except ProcessLookupError:
                pass

    def reap(self, timeout_s: float = 2.0) -> None:
        if self.popen is not None:
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                pass
            for t in self._pumps:
                t.join(timeout=timeout_s)


# ---- the supervisor ---------------------------------------------------------------------------------------


class Supervisor:
    """Runs a Plan's children until stopped; `step(now)` is one pass of the loop (exits, restarts, health)."""

    def __init__(
        self,
        plan: Plan,
        *,
        log: EventLog | None = None,
        health: bool | None = None,
        poll_s: float = 0.05,
    ) -> None:
        self.plan = plan
        self.sup = plan.manifest.supervise
        self.log = log or EventLog(plan.host, plan.events_path)
        self.poll_s = poll_s
        self.children = [Child(spec, self.sup, plan.manifest.run_dir, self.log) for spec in plan.children]
        use_health = self.sup.health if health is None else health
        self.health = (
            HealthWatch(plan.launch_config_path, plan.manifest.namespace, self.log) if use_health else None
        )
        self._ready = False

    def counters(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for c in self.children:
            out[f"starts/{c.name}"] = c.starts
            out[f"running/{c.name}"] = int(c.running())
        return out

    def step(self, now: float) -> None:
        for c in self.children:
            if c.popen is not None and not c.running() and c.start_at is None:
                rc = c.popen.returncode
                c.reap(0.5)
                ran = now - c.started_mono
                if c.force_restart or should_restart(self.sup.restart, rc):
                    delay = c.backoff.next_delay(ran)
                    c.start_at = now + delay
                    self.log.emit(
                        c.name, "exited", pid=c.pid, returncode=rc, detail=f"restart in {delay:.2f} s"
                    )
                else:
                    self.log.emit(c.name, "exited", pid=c.pid, returncode=rc, detail="not restarted")
                    c.popen = None
                    c.start_at = None
                continue
            if not c.running() and c.start_at is not None and now >= c.start_at:
                c.start(now)
                continue
            if c.running() and self.health is not None:
                if self.health.seen(c.name):
                    c.seen_since_start = True
                if c.name != ROUTER:
                    self._check_alive(c, now)
        if not self._ready and self.children and all(c.running() for c in self.children):
            if self.health is None or all(self.health.seen(c.name) for c in self.children):
                self._ready = True
                self.log.print(f"{READY_LINE} ({self.plan.host}: {', '.join(c.name for c in self.children)})")
        elif not self._ready and not self.children:
            self._ready = True
            self.log.print(f"{READY_LINE} ({self.plan.host}: no services)")

    def _check_alive(self, c: Child, now: float) -> None:
        alive = self.health.alive(c.name)
        if alive is None or alive:
            c.missing_since = None
            return
        if not c.seen_since_start:
            missing_for, limit, why = now - c.started_mono, self.sup.start_timeout_s, "since its start"
        else:
            if c.missing_since is None:
                c.missing_since = now
            missing_for, limit, why = now - c.missing_since, self.sup.alive_timeout_s, "since it went"
        if missing_for >= limit:
            self.log.emit(
                c.name,
                "hung",
                pid=c.pid,
                detail=f"no liveliness token {why} ({missing_for:.1f} s); restarting",
            )
            c.force_restart = True
            self._terminate([c])
            c.missing_since = None

    def done(self) -> bool:
        """Nothing left to supervise: every child exited and none is to be restarted."""
        return all(not c.running() and c.start_at is None for c in self.children)

    def _terminate(self, children: list[Child]) -> None:
        """SIGTERM, wait up to stop_timeout_s, SIGKILL (and SIGCONT, for a stopped process)."""
        live = [c for c in children if c.running()]
        for c in live:
            self.log.emit(c.name, "stopping", pid=c.pid, detail="SIGTERM")
            c.signal(signal.SIGTERM)
            c.signal(signal.SIGCONT)
        end = time.monotonic() + self.sup.stop_timeout_s
        while any(c.running() for c in live) and time.monotonic() < end:
            time.sleep(0.02)
        for c in live:
            if c.running():
                self.log.emit(
                    c.name, "killed", pid=c.pid, detail=f"SIGKILL after {self.sup.stop_timeout_s:g} s"
                )
                c.signal(signal.SIGKILL)
            c.reap(5.0)

    def stop_all(self) -> None:
        for c in self.children:
            c.start_at = None
            c.force_restart = False
        services = [c for c in self.children if c.name != ROUTER]
        self._terminate(services)
        if self.health is not None:
            self.health.close()
        self._terminate([c for c in self.children if c.name == ROUTER])
        for c in self.children:
            if c.popen is not None:
                self.log.emit(c.name, "stopped", pid=c.pid, returncode=c.popen.returncode)
                c.popen = None

    def run(self, stop: Shutdown) -> int:
        """Supervise until `stop` (or nothing is left to run); always stops every child."""
        self.plan.write_configs()
        self.log.print(self.plan.describe())
        if self.health is not None:
            self.health.start(self.counters)
        try:
            while not stop.is_set():
                self.step(time.monotonic())
                if self.done():
                    self.log.print("irmpc launch: nothing left to run")
                    break
                stop.wait(self.poll_s)
        finally:
            self.stop_all()
            self.log.emit(LAUNCH, "stopped", detail=f"signal {stop.signal}" if stop.signal else "")
            self.log.close()
        return 0
