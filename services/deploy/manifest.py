"""Launch manifests: which host runs which service, where the router listens, how to supervise.

A manifest is a TOML file (deploy/manifests/*.toml):

    [deployment]
    namespace = "robot0"             # the <robot> key chunk (a bus namespace, not a robot file)
    robot = "tiago"                  # optional: the robot (a shipped NAME or a robot FILE.toml, relative
                                     # to the manifest) every service that touches it loads; default Panda
    security = "tls"                 # "tls": mTLS + access control; "none": plain TCP (one machine)
    certs = "/etc/irmpc/certs"       # from deploy/certs.sh; relative to the manifest; --certs overrides
    run_dir = "/tmp/irmpc"           # rendered Zenoh configs, recordings; --run-dir overrides
    lease_ms = 2000                  # Zenoh session lease of every participant (zenoh_config.py)

    [router]
    listen = ["tls/0.0.0.0:7447"]    # on the router's host
    connect = ["tls/192.168.1.10:7447"]  # how every participant reaches it

    [hosts.ops]
    address = "192.168.1.10"         # informational
    services = ["router", "recorder"]

    [hosts.robot]
    services = ["sim", "arm"]

    [services.recorder]
    args = ["--out", "run.mcap"]     # extra flags of `irmpc service recorder`; children run in run_dir,
                                     # so relative paths (a recording, a map) are from there

    [supervise]                      # all optional; defaults in SuperviseConfig
    restart = "on-failure"

`load_manifest(path)` checks everything and raises DeployError naming what is wrong and what is valid:
unknown tables or keys, unknown services (valid: services/registry.py's SERVICES), a service on
two hosts, no router or two, endpoints that do not match the security mode.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from schemas.errors import SchemaError
from schemas.registry import check_name
from services.bus.config import DEFAULT_NAMESPACE
from services.deploy.zenoh_config import DEFAULT_LEASE_MS, CertDir
from services.errors import DeployError
from services.registry import SERVICES
from sim.errors import SimError
from sim.robot import load_robot

SECURITY_MODES: tuple[str, ...] = ("tls", "none")
RESTART_POLICIES: tuple[str, ...] = ("on-failure", "always", "never")
ROUTER = "router"
ROBOT_SERVICES: tuple[str, ...] = ("sim", "arm", "irm", "mpc", "planner", "recorder", "franka")
"""The services that load the robot (`--robot`); the router does not."""


@dataclass(frozen=True)
class SuperviseConfig:
    """How `irmpc launch` supervises its children.

    Attributes:
        restart: "on-failure" (restart unless it exited 0), "always", or "never".
        backoff_initial_s: wait before the first restart [s]; then times backoff_factor, up to backoff_max_s.
        stable_after_s: a child that ran this long [s] before exiting starts again at backoff_initial_s.
        start_timeout_s: a child whose liveliness token has not appeared this long [s] after its start
            (while the router's is visible) is restarted.
        alive_timeout_s: a running child whose liveliness token went missing this long [s] (while the
            router's is visible) is restarted: it is hung or has lost its session.
        stop_timeout_s: after SIGTERM, wait this long [s] before SIGKILL.
        health: watch liveliness tokens (needs a session to the router); False: exits only.
    """

    restart: str = "on-failure"
    backoff_initial_s: float = 0.5
    backoff_factor: float = 2.0
    backoff_max_s: float = 10.0
    stable_after_s: float = 30.0
    start_timeout_s: float = 30.0
    alive_timeout_s: float = 10.0
    stop_timeout_s: float = 10.0
    health: bool = True

    def __post_init__(self) -> None:
        if self.restart not in RESTART_POLICIES:
            raise DeployError(f"supervise.restart {self.restart!r}; valid: {', '.join(RESTART_POLICIES)}")
        for name in (
            "backoff_initial_s",
            "backoff_max_s",
            "stable_after_s",
            "start_timeout_s",
            "alive_timeout_s",
            "stop_timeout_s",
        ):
            if float(getattr(self, name)) <= 0:
                raise DeployError(f"supervise.{name} must be > 0, got {getattr(self, name)}")
        if self.backoff_factor < 1.0:
            raise DeployError(f"supervise.backoff_factor must be >= 1, got {self.backoff_factor}")


@dataclass(frozen=True)
class Host:
    name: str
    services: tuple[str, ...]
    address: str = ""


@dataclass(frozen=True)
class Manifest:
    """A checked manifest; paths are absolute."""

    path: Path
    namespace: str
    security: str
    certs: CertDir | None
    run_dir: Path
    router_listen: tuple[str, ...]
    router_connect: tuple[str, ...]
    hosts: dict[str, Host]
    service_args: dict[str, tuple[str, ...]] = field(default_factory=dict)
    supervise: SuperviseConfig = field(default_factory=SuperviseConfig)
    lease_ms: int = DEFAULT_LEASE_MS
    robot: str | None = None  # [deployment] robot: a shipped NAME or an absolute robot file; None: the Panda

    @property
    def tls(self) -> bool:
        return self.security == "tls"

    @property
    def router_host(self) -> str:
        return next(h.name for h in self.hosts.values() if ROUTER in h.services)

    def host(self, name: str) -> Host:
        found = self.hosts.get(name)
        if found is None:
            raise DeployError(f"host {name!r} is not in {self.path.name}; valid: {', '.join(self.hosts)}")
        return found

    def where(self, service: str) -> str:
        """The host that runs `service`."""
        for h in self.hosts.values():
            if service in h.services:
                return h.name
        raise DeployError(f"no host of {self.path.name} runs {service!r}")


_TOP_KEYS = {"deployment", "router", "hosts", "services", "supervise"}
_DEPLOYMENT_KEYS = {"namespace", "robot", "security", "certs", "run_dir", "lease_ms"}
_ROUTER_KEYS = {"listen", "connect"}
_HOST_KEYS = {"services", "address"}
_SERVICE_KEYS = {"args"}


def _keys(table: Any, valid: set[str], where: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise DeployError(f"{where} must be a table, got {type(table).__name__}")
    unknown = sorted(set(table) - valid)
    if unknown:
        raise DeployError(
            f"unknown key(s) {', '.join(unknown)} in {where}; valid: {', '.join(sorted(valid))}"
        )
    return table


def _str_list(value: Any, where: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise DeployError(f"{where} must be a list of strings, got {value!r}")
    return tuple(value)


def _endpoints(value: Any, where: str, tls: bool) -> tuple[str, ...]:
    eps = _str_list(value, where)
    if not eps:
        raise DeployError(f"{where} is empty; give at least one endpoint, e.g. tls/192.168.1.10:7447")
    want = "tls" if tls else "tcp"
    for ep in eps:
        proto, sep, addr = ep.partition("/")
        if not sep or not addr:
            raise DeployError(f"{where}: {ep!r} is not PROTO/ADDRESS:PORT, e.g. {want}/192.168.1.10:7447")
        if proto != want:
            mode = 'security = "tls"' if tls else 'security = "none"'
            raise DeployError(f"{where}: {ep!r} must be {want}/... with {mode}")
    return eps


def _resolve(base: Path, value: str | Path) -> Path:
    p = Path(value).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


def parse_manifest(
    data: dict[str, Any],
    path: Path,
    *,
    certs: Path | None = None,
    run_dir: Path | None = None,
) -> Manifest:
    """Check a parsed manifest; `certs` / `run_dir` override the file's."""
    path = Path(path).resolve()
    base = path.parent
    where = path.name
    _keys(data, _TOP_KEYS, where)
    dep = _keys(data.get("deployment", {}), _DEPLOYMENT_KEYS, f"{where} [deployment]")
    namespace = str(dep.get("namespace", DEFAULT_NAMESPACE))
    try:
        check_name(namespace, "namespace")
    except SchemaError as exc:
        raise DeployError(f"{where} [deployment] {exc}") from None
    robot = dep.get("robot")
    if robot is not None:
        if not isinstance(robot, str) or not robot:
            raise DeployError(
                f"{where} [deployment] robot must be a robot's NAME or FILE.toml, got {robot!r}"
            )
        if robot.endswith(".toml"):
            robot = str(_resolve(base, robot))
        try:
            load_robot(robot)  # a bad one fails here, on every host, before anything starts
        except SimError as exc:
            raise DeployError(
                f"{where} [deployment] robot: {exc} (the bus namespace, once `robot`, is `namespace`)"
            ) from None
    security = dep.get("security", "tls")
    if security not in SECURITY_MODES:
        raise DeployError(f"{where} [deployment] security {security!r}; valid: {', '.join(SECURITY_MODES)}")
    tls = security == "tls"
    cert_dir: CertDir | None = None
    if tls:
        source = certs if certs is not None else dep.get("certs")
        if source is None:
            raise DeployError(
                f'{where}: security = "tls" needs [deployment] certs = DIR (or --certs DIR); '
                "make one with deploy/certs.sh DIR"
            )
        cert_dir = CertDir(_resolve(base, source) if certs is None else Path(certs).resolve())
    elif certs is not None:
        raise DeployError(f'{where}: --certs given but security = "none"; set security = "tls"')
    lease_ms = dep.get("lease_ms", DEFAULT_LEASE_MS)
    if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
        raise DeployError(f"{where} [deployment] lease_ms must be an integer >= 100 [ms], got {lease_ms!r}")
    run = run_dir if run_dir is not None else dep.get("run_dir", "/tmp/irmpc")
    run_path = Path(run).resolve() if run_dir is not None else _resolve(base, run)

    if "router" not in data:
        raise DeployError(f"{where}: no [router] table (listen = [...], connect = [...])")
    router = _keys(data["router"], _ROUTER_KEYS, f"{where} [router]")
    for k in ("listen", "connect"):
        if k not in router:
            raise DeployError(f"{where} [router] needs {k} = [ENDPOINT, ...]")
    listen = _endpoints(router["listen"], f"{where} [router] listen", tls)
    connect = _endpoints(router["connect"], f"{where} [router] connect", tls)

    hosts_t = data.get("hosts")
    if not isinstance(hosts_t, dict) or not hosts_t:
        raise DeployError(f"{where}: no hosts; add [hosts.NAME] tables with services = [...]")
    hosts: dict[str, Host] = {}
    placed: dict[str, str] = {}
    for hname, table in hosts_t.items():
        try:
            check_name(hname, "host")
        except SchemaError as exc:
            raise DeployError(f"{where}: {exc}") from None
        t = _keys(table, _HOST_KEYS, f"{where} [hosts.{hname}]")
        svcs = _str_list(t.get("services", []), f"{where} [hosts.{hname}] services")
        for s in svcs:
            if s not in SERVICES:
                raise DeployError(
                    f"{where} [hosts.{hname}]: unknown service {s!r}; valid: {', '.join(SERVICES)}"
                )
            if s in placed:
                raise DeployError(
                    f"{where}: service {s!r} is on hosts {placed[s]!r} and {hname!r}; each runs on one host"
                )
            placed[s] = hname
        hosts[hname] = Host(hname, svcs, str(t.get("address", "")))
    if ROUTER not in placed:
        raise DeployError(f'{where}: no host runs the router; add "router" to one host\'s services')

    svc_t = _keys(data.get("services", {}), set(SERVICES), f"{where} [services]")
    args: dict[str, tuple[str, ...]] = {}
    for sname, table in svc_t.items():
        t = _keys(table, _SERVICE_KEYS, f"{where} [services.{sname}]")
        args[sname] = _str_list(t.get("args", []), f"{where} [services.{sname}] args")
        for a in args[sname]:
            if a in ("--mode", "--connect", "--listen", "--config", "--namespace", "--robot"):
                raise DeployError(
                    f"{where} [services.{sname}] args: {a} is set by launch from the manifest; remove it"
                )

    valid_sup = {f.name for f in fields(SuperviseConfig)}
    sup_t = _keys(data.get("supervise", {}), valid_sup, f"{where} [supervise]")
    try:
        supervise = SuperviseConfig(**sup_t)
    except TypeError as exc:
        raise DeployError(f"{where} [supervise]: {exc}") from None
    return Manifest(
        path=path,
        namespace=namespace,
        security=security,
        certs=cert_dir,
        run_dir=run_path,
        router_listen=listen,
        router_connect=connect,
        hosts=hosts,
        service_args=args,
        supervise=supervise,
        lease_ms=lease_ms,
        robot=robot,
    )


def load_manifest(path: Path, *, certs: Path | None = None, run_dir: Path | None = None) -> Manifest:
    """Read and check a manifest file (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        near = sorted(p.name for p in path.parent.glob("*.toml")) if path.parent.is_dir() else []
        hint = f"; manifests there: {', '.join(near)}" if near else ""
        raise DeployError(f"manifest {path} not found{hint}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise DeployError(f"{path.name} is not valid TOML: {exc}") from None
    return parse_manifest(data, path, certs=certs, run_dir=run_dir)
