"""Zenoh configs for a deployment: the router's (TLS, mTLS, ACL) and each client's, from one place.

Tests, `irmpc launch` and the reference files in `deploy/zenoh/` all come from these functions:

    certs = CertDir("/etc/irmpc/certs")                       # made by deploy/certs.sh
    router = router_config(["tls/0.0.0.0:7447"], certs, namespace="robot0")
    arm = client_config("arm", ["tls/192.168.1.10:7447"], certs)
    write_config(router, run_dir / "router.json5")            # then: irmpc service router --config ...

Security model (see deploy/README.md):
- Every link is TLS with mutual authentication: the router and each client present a certificate of the
  bus CA and check the other's (`enable_mtls`). A certificate from another CA does not connect.
- The router enforces the access-control list (default deny) rendered from `topology.ROLES`, by the
  certificate's common name: only `arm` may put torques, only `mpc` may put cmd_vel, `recorder` reads
  `irmpc/**`. Services are Zenoh *clients*: every message crosses the router, so nothing bypasses the ACL
  (peers would talk to each other directly).
- Without a certificate directory (`certs=None`) the configs are plain TCP with no ACL: for one machine.

Lease: Zenoh closes a session when nothing arrives from the other side for `lease_ms`; keep-alives go
every lease / keep_alive. The default here is 2 s (Zenoh's is 10 s), so a cut link drops the session and
its liveliness tokens within ~2 s; `irmpc launch` and the fault report see it that soon. The robot's
*safety* does not wait for the lease: the sim holds on a stale command after its own watchdog (tens of
ms). Shorter leases risk closing healthy sessions on lossy links: TCP retransmission stalls (RTO 200 ms,
doubling) reach ~1.4 s after three losses of one segment, which 20 % loss does produce; 2 s survives the
20 % loss / 5 ms delay case of tests/deploy/test_netns.py, but not always the traffic of a whole run
(tests/deploy/test_netns_linear.py): a manifest sets its own (`[deployment] lease_ms`).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from schemas.errors import SchemaError
from schemas.registry import KEY_ROOT, check_name
from services.errors import DeployError
from services.topology import ALL, ROLES, STATUS_ALL, Role, check_roles

DEFAULT_LEASE_MS = 2000
"""Session lease [ms]; see the module docstring."""
DEFAULT_KEEP_ALIVE = 4
"""Keep-alives per lease."""
DEFAULT_PORT = 7447
CONNECT_TIMEOUT_MS = 5000
"""How long a client waits for the router at start before failing (the supervisor then restarts it)."""
NAMESPACE_ANY = "*"


def _name(name: str, what: str) -> str:
    try:
        return check_name(name, what)
    except SchemaError as exc:
        raise DeployError(str(exc)) from None


ACL_MESSAGES: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
"""The message kinds of Zenoh 1.x access control (for reference and checks)."""


@dataclass(frozen=True)
class CertDir:
    """A directory made by deploy/certs.sh: `ca.crt`, and `NAME.crt` + `NAME.key` per participant."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def ca(self) -> Path:
        return self.path / "ca.crt"

    def cert(self, name: str) -> Path:
        return self.path / f"{name}.crt"

    def key(self, name: str) -> Path:
        return self.path / f"{name}.key"

    def names(self) -> list[str]:
        """Participants with both a certificate and a key here."""
        if not self.path.is_dir():
            return []
        return sorted(p.stem for p in self.path.glob("*.crt") if self.key(p.stem).is_file())

    def check(self, *names: str) -> CertDir:
        """Raise DeployError naming what is missing (and what is there); returns self."""
        if not self.path.is_dir():
            raise DeployError(
                f"certificate directory {self.path} not found; make one with: deploy/certs.sh {self.path}"
            )
        if not self.ca.is_file():
            raise DeployError(f"{self.ca} not found; deploy/certs.sh {self.path} makes the CA")
        missing = [n for n in names if not (self.cert(n).is_file() and self.key(n).is_file())]
        if missing:
            have = ", ".join(self.names()) or "none"
            raise DeployError(
                f"no certificate/key in {self.path} for: {', '.join(missing)}; there: {have} "
                f"(deploy/certs.sh {self.path} --names '{' '.join(missing)}' adds them)"
            )
        return self


def _check_endpoints(endpoints: list[str], what: str, tls: bool) -> list[str]:
    if not endpoints:
        raise DeployError(f"no {what} endpoints given (e.g. tls/192.168.1.10:{DEFAULT_PORT})")
    want = "tls" if tls else "tcp"
    for ep in endpoints:
        proto, sep, addr = str(ep).partition("/")
        if not sep or not addr:
            raise DeployError(f"{what} endpoint {ep!r} is not PROTO/ADDRESS:PORT, e.g. {want}/10.0.0.1:7447")
        if tls and proto != "tls":
            raise DeployError(
                f"{what} endpoint {ep!r}: with certificates every link is tls/..., not {proto}/"
            )
    return [str(ep) for ep in endpoints]


def _transport(lease_ms: int, keep_alive: int, tls: dict[str, Any] | None) -> dict[str, Any]:
    if lease_ms < 100:
        raise DeployError(f"lease_ms must be >= 100, got {lease_ms}")
    link: dict[str, Any] = {"tx": {"lease": int(lease_ms), "keep_alive": int(keep_alive)}}
    if tls is not None:
        link["protocols"] = ["tls"]
        link["tls"] = tls
    return {"link": link}


def _scouting_off() -> dict[str, Any]:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(
    listen: list[str],
    certs: CertDir | None = None,
    *,
    namespace: str = NAMESPACE_ANY,
    lease_ms: int = DEFAULT_LEASE_MS,
    keep_alive: int = DEFAULT_KEEP_ALIVE,
    roles: dict[str, Role] | None = None,
) -> dict[str, Any]:
    """The router's config as a dict (Zenoh JSON5 structure).

    Args:
        listen: endpoints to listen on, e.g. ["tls/0.0.0.0:7447"].
        certs: the certificate directory; None for plain TCP without access control.
        namespace: the `<robot>` key chunk (the bus namespace) the ACL grants (NAMESPACE_ANY: any).
        lease_ms: session lease [ms]; keep_alive: keep-alives per lease.
        roles: the grants (default topology.ROLES).
    """
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": _check_endpoints(listen, "listen", certs is not None)},
        "scouting": _scouting_off(),
    }
    tls = None
    if certs is not None:
        certs.check("router")
        tls = {
            "root_ca_certificate": str(certs.ca),
            "listen_private_key": str(certs.key("router")),
            "listen_certificate": str(certs.cert("router")),
            "enable_mtls": True,
            "close_link_on_expiration": True,
        }
    conf["transport"] = _transport(lease_ms, keep_alive, tls)
    if certs is not None:
        conf["access_control"] = acl_config(namespace, roles)
    return conf


def client_config(
    name: str,
    connect: list[str],
    certs: CertDir | None = None,
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    keep_alive: int = DEFAULT_KEEP_ALIVE,
    connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
) -> dict[str, Any]:
    """A client's config (mode client: every message goes through the router and its ACL).

    Args:
        name: the participant, whose certificate (CN = name) it presents.
        connect: the router's endpoints, e.g. ["tls/192.168.1.10:7447"].
        certs: the certificate directory; None for plain TCP.
        connect_timeout_ms: how long `zenoh.open` waits for the router (-1: forever).
    """
    _name(name, "participant")
    conf: dict[str, Any] = {
        "mode": "client",
        "connect": {
            "endpoints": _check_endpoints(connect, "connect", certs is not None),
            "timeout_ms": int(connect_timeout_ms),
            "exit_on_failure": False,
            "retry": {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2},
        },
        "scouting": _scouting_off(),
    }
    tls = None
    if certs is not None:
        certs.check(name)
        tls = {
            "root_ca_certificate": str(certs.ca),
            "connect_private_key": str(certs.key(name)),
            "connect_certificate": str(certs.cert(name)),
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "close_link_on_expiration": True,
        }
    conf["transport"] = _transport(lease_ms, keep_alive, tls)
    return conf


# ---- access control --------------------------------------------------------------------------------


def _topic_key(namespace: str, topic_name: str) -> str:
    if topic_name == ALL:
        return f"{KEY_ROOT}/**"  # a `**` subscription needs a rule that covers `**` itself
    return f"{KEY_ROOT}/{namespace}/{topic_name}"


def _rule(rule_id: str, messages: list[str], flows: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": sorted(set(keys)),
    }


SHARED_RULES = "all"
"""Prefix of the rules every role gets."""


def shared_rules() -> list[dict[str, Any]]:
    """Rules every granted participant gets: learn declarations, watch liveliness.

    Declarations carry no data; a participant must see who subscribes (a `**` subscriber too), or its
    publishers never match and never send. Health is not a secret among authenticated participants.
    """
    everything = f"{KEY_ROOT}/**"
    alive_all = f"{KEY_ROOT}/*/*/alive"
    return [
        _rule(f"{SHARED_RULES}.learn", ["declare_subscriber", "declare_queryable"], ["egress"], [everything]),
        _rule(
            f"{SHARED_RULES}.health",
            ["declare_liveliness_subscriber", "liveliness_query"],
            ["ingress"],
            [alive_all],
        ),
        _rule(f"{SHARED_RULES}.health-in", ["liveliness_token", "reply"], ["egress"], [alive_all]),
    ]


ADV_ALL = f"{KEY_ROOT}/**/@adv/**"  # advanced pub/sub's keys: <key>/@adv/pub|sub/<zid>/<eid>/...


def role_rules(r: Role, namespace: str = NAMESPACE_ANY) -> list[dict[str, Any]]:
    """The ACL rules (all `allow`) granting one role, besides the shared ones; ids are `<role>.<what>`.

    Flows are as the router sees them: `ingress` = from this participant, `egress` = to it.
    """
    if namespace != NAMESPACE_ANY:
        _name(namespace, "namespace")
    n = r.name
    rules = [
        _rule(
            f"{n}.publish",
            ["put", "delete"],
            ["ingress"],
            [_topic_key(namespace, t) for t in r.all_publishes()],
        ),
        _rule(f"{n}.alive", ["liveliness_token"], ["ingress"], [f"{KEY_ROOT}/{namespace}/{n}/alive"]),
    ]
    # Publishers' history (zenoh.ext advanced pub/sub, services.bus.Publisher): each role's caches on its
    # own topics only (queryable, detection token, heartbeats under <key>/@adv/**; a cache replies with
    # the data key itself), and history queries, which come on a wildcard, reach every cache
    pubs = [_topic_key(namespace, t) for t in r.all_publishes()]
    rules += [
        _rule(
            f"{n}.history",
            ["declare_queryable", "liveliness_token", "put"],
            ["ingress"],
            [f"{k}/@adv/**" for k in pubs],
        ),
        _rule(f"{n}.history-answers", ["reply"], ["ingress"], pubs),
        _rule(f"{n}.history-asked", ["query"], ["egress"], [ADV_ALL]),
    ]
    if ALL in r.subscribes:  # the recorder: asks every cache, learns of every publisher
        rules += [
            _rule(
                f"{n}.history-ask",
                [
                    "query",
                    "declare_subscriber",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                    "liveliness_token",
                ],
                ["ingress"],
                [ADV_ALL],
            ),
            _rule(f"{n}.history-learn", ["liveliness_token", "put"], ["egress"], [ADV_ALL]),
            _rule(f"{n}.history-in", ["reply"], ["egress"], [f"{KEY_ROOT}/**"]),
        ]
    if r.subscribes:
        keys = [
            _topic_key(namespace, t) if t != STATUS_ALL else f"{KEY_ROOT}/{namespace}/{STATUS_ALL}"
            for t in r.subscribes
        ]
        rules.append(_rule(f"{n}.subscribe", ["declare_subscriber"], ["ingress"], keys))
        rules.append(_rule(f"{n}.receive", ["put", "delete"], ["egress"], keys))
    if r.queries:
        keys = [_topic_key(namespace, t) for t in r.queries]
        rules.append(_rule(f"{n}.query", ["query"], ["ingress"], keys))
        rules.append(_rule(f"{n}.answers", ["reply"], ["egress"], keys))
    if r.serves:
        keys = [_topic_key(namespace, t) for t in r.serves]
        rules.append(_rule(f"{n}.serve", ["declare_queryable", "reply"], ["ingress"], keys))
        rules.append(_rule(f"{n}.asked", ["query"], ["egress"], keys))
    return rules


def acl_config(namespace: str = NAMESPACE_ANY, roles: dict[str, Role] | None = None) -> dict[str, Any]:
    """The router's `access_control` section: default deny, one subject and policy per role (by CN)."""
    roles = ROLES if roles is None else roles
    check_roles(roles)
    shared = shared_rules()
    rules: list[dict[str, Any]] = list(shared)
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for r in roles.values():
        mine = role_rules(r, namespace)
        rules += mine
        subjects.append({"id": r.name, "cert_common_names": [r.name]})
        ids = [x["id"] for x in shared + mine]
        policies.append({"id": r.name, "subjects": [r.name], "rules": ids})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ---- files --------------------------------------------------------------------------------------------


def to_zenoh(conf: dict[str, Any]) -> zenoh.Config:
    """The dict as a zenoh.Config (Zenoh validates it: a wrong key raises DeployError here)."""
    try:
        return zenoh.Config.from_json5(json.dumps(conf))
    except Exception as exc:  # zenoh.ZError
        raise DeployError(f"Zenoh refuses the config: {exc}") from None


def dumps(value: Any, indent: int = 0) -> str:
    """JSON (valid JSON5) with objects one key a line and lists of scalars on one line."""
    pad = "  " * (indent + 1)
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{pad}{json.dumps(k)}: {dumps(v, indent + 1)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(value, list) and any(isinstance(v, dict | list) for v in value):
        items = [f"{pad}{dumps(v, indent + 1)}" for v in value]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(value)


def write_config(conf: dict[str, Any], path: Path, header: str = "") -> Path:
    """Write `conf` as a JSON5 file (JSON with a `//` comment header), after Zenoh has validated it."""
    to_zenoh(conf)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"// {line}".rstrip() for line in header.strip().splitlines()] if header else []
    path.write_text("\n".join([*lines, dumps(conf)]) + "\n")
    return path


# The reference files in deploy/zenoh/ (a test checks they are current; regenerate with `examples`).
EXAMPLE_CERTS = Path("/etc/irmpc/certs")
EXAMPLE_ROUTER_LISTEN = [f"tls/0.0.0.0:{DEFAULT_PORT}"]
EXAMPLE_ROUTER_CONNECT = [f"tls/192.168.1.10:{DEFAULT_PORT}"]
EXAMPLE_NAMESPACE = "robot0"
EXAMPLE_CLIENTS = ("sim", "arm", "irm", "mpc", "recorder", "launch")


def example_configs() -> dict[str, tuple[dict[str, Any], str]]:
    """{file name: (config, header)} of the reference files (no certificate check: they are examples)."""

    class _Unchecked(CertDir):
        def check(self, *names: str) -> CertDir:
            return self

    certs = _Unchecked(EXAMPLE_CERTS)
    out = {
        "router.json5": (
            router_config(EXAMPLE_ROUTER_LISTEN, certs, namespace=EXAMPLE_NAMESPACE),
            "The Zenoh router of a deployment: TLS + mTLS, access control by certificate CN (default deny).\n"
            "Generated by `python -m services.deploy.zenoh_config examples deploy/zenoh`; do not edit:\n"
            "the grants come from services/topology.py. `irmpc launch` renders the same for its\n"
            f"manifest. Certificates from deploy/certs.sh, installed in {EXAMPLE_CERTS}.",
        )
    }
    for name in EXAMPLE_CLIENTS:
        out[f"client-{name}.json5"] = (
            client_config(name, EXAMPLE_ROUTER_CONNECT, certs),
            f"Zenoh client config of `{name}` (certificate CN = {name}); the router at "
            f"{EXAMPLE_ROUTER_CONNECT[0]}.\nGenerated by `python -m services.deploy.zenoh_config examples "
            "deploy/zenoh`; do not edit.",
        )
    return out


def write_examples(out_dir: Path) -> list[Path]:
    return [
        write_config(conf, Path(out_dir) / fname, header)
        for fname, (conf, header) in example_configs().items()
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.deploy.zenoh_config", description="Render the deployment's Zenoh configs."
    )
    sub = parser.add_subparsers(dest="what", required=True)
    r = sub.add_parser("router", help="the router's config")
    r.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    c = sub.add_parser("client", help="a client's config")
    c.add_argument("name", help="participant (certificate CN): " + ", ".join(ROLES))
    c.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    for p in (r, c):
        p.add_argument("--certs", type=Path, help="directory from deploy/certs.sh (omit: plain TCP, no ACL)")
        p.add_argument(
            "--namespace",
            default=NAMESPACE_ANY,
            help="the bus namespace (<robot> key chunk) the ACL grants (default: any)",
        )
        p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS)
        p.add_argument("--out", type=Path, help="file to write (default: stdout)")
    e = sub.add_parser("examples", help="write the reference files (deploy/zenoh)")
    e.add_argument("out_dir", type=Path)
    args = parser.parse_args(argv)
    try:
        if args.what == "examples":
            for path in write_examples(args.out_dir):
                print(path)
            return 0
        certs = CertDir(args.certs) if args.certs else None
        if args.what == "router":
            conf = router_config(args.listen, certs, namespace=args.namespace, lease_ms=args.lease_ms)
        else:
            conf = client_config(args.name, args.connect, certs, lease_ms=args.lease_ms)
        if args.out:
            print(write_config(conf, args.out))
        else:
            to_zenoh(conf)
            print(dumps(conf))
    except DeployError as exc:
        print(f"zenoh_config: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
