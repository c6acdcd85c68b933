"""Bus configuration: one dataclass, the shared command-line flags, the Zenoh config it makes.

Shared flags (every service and tool): `--mode peer|client|router`, `--connect ENDPOINT` (repeat),
`--listen ENDPOINT` (repeat), `--config FILE.json5` (a Zenoh config file, flags override it),
`--cfg KEY:VALUE` (any Zenoh setting, VALUE in JSON5), `--namespace NAME` (the `<robot>` key chunk: a
bus namespace, not the robot file that `--robot` names on the commands that take one),
`--multicast-scouting` (off unless asked), `--history-s SECONDS` (what each publisher keeps for late
subscribers, see services/bus/pubsub.py; default $IRMPC_HISTORY_S or 10, 0: none).

With neither --connect nor --listen, a peer or client connects to DEFAULT_ROUTER_ENDPOINT and a router
listens there, so `irmpc service router` and `irmpc service X` find each other on one machine.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from schemas.errors import SchemaError
from schemas.registry import check_name, key
from services.bus.errors import BusError

MODES: tuple[str, ...] = ("peer", "client", "router")
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_NAMESPACE = "robot0"


@dataclass
class BusConfig:
    """How a process joins the bus.

    Attributes:
        mode: Zenoh mode, one of MODES.
        connect: endpoints to connect to, e.g. ["tcp/127.0.0.1:7447"].
        listen: endpoints to listen on.
        config_file: a Zenoh JSON5 config loaded first; the fields here override it.
        namespace: the `<robot>` chunk of every key, `irmpc/<robot>/<module>/<topic>` (`--namespace`).
        multicast_scouting: enable Zenoh's multicast discovery (off: endpoints are explicit).
        overrides: extra (key, JSON5 value) Zenoh settings, applied last.
        history_s: seconds of samples each Publisher of the process caches for late subscribers
            (None: $IRMPC_HISTORY_S or pubsub.DEFAULT_HISTORY_S; 0: plain publishers).
    """

    mode: str = "peer"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: Path | None = None
    namespace: str = DEFAULT_NAMESPACE
    multicast_scouting: bool = False
    overrides: list[tuple[str, str]] = field(default_factory=list)
    history_s: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise BusError(f"unknown Zenoh mode {self.mode!r}; valid: {', '.join(MODES)}")
        if self.history_s is not None and not 0 <= self.history_s < float("inf"):
            raise BusError(f"--history-s must be >= 0, got {self.history_s}")
        try:
            check_name(self.namespace, "namespace")
        except SchemaError as exc:
            raise BusError(str(exc)) from None
        self.connect = list(self.connect)
        self.listen = list(self.listen)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> BusConfig:
        """From the flags `add_bus_arguments` declared."""
        mode = args.mode
        connect = list(args.connect or [])
        listen = list(args.listen or [])
        if not connect and not listen and args.config is None:
            if mode == "router":
                listen = [DEFAULT_ROUTER_ENDPOINT]
            else:
                connect = [DEFAULT_ROUTER_ENDPOINT]
        overrides = []
        for item in args.cfg or []:
            name, sep, value = item.partition(":")
            if not sep or not name:
                raise BusError(f"--cfg wants KEY:VALUE (VALUE in JSON5), got {item!r}")
            overrides.append((name, value))
        return cls(
            mode=mode,
            connect=connect,
            listen=listen,
            config_file=args.config,
            namespace=args.namespace,
            multicast_scouting=args.multicast_scouting,
            overrides=overrides,
            history_s=getattr(args, "history_s", None),
        )

    def key(self, topic_name: str) -> str:
        """`irmpc/<robot>/<topic_name>` for a topic of the registry, e.g. key("sim/state")."""
        return key(self.namespace, topic_name)

    def to_args(self) -> list[str]:
        """The shared flags that reproduce this config in a child process."""
        out = ["--mode", self.mode, "--namespace", self.namespace]
        for ep in self.connect:
            out += ["--connect", ep]
        for ep in self.listen:
            out += ["--listen", ep]
        if self.config_file is not None:
            out += ["--config", str(self.config_file)]
        if self.multicast_scouting:
            out.append("--multicast-scouting")
        for name, value in self.overrides:
            out += ["--cfg", f"{name}:{value}"]
        if self.history_s is not None:
            out += ["--history-s", str(self.history_s)]
        return out

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh.Config: the file (if any), then mode, endpoints, scouting, overrides."""
        if self.config_file is not None:
            path = Path(self.config_file)
            if not path.is_file():
                raise BusError(f"Zenoh config file {path} not found")
            conf = zenoh.Config.from_file(str(path))
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(self.listen))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        for name, value in self.overrides:
            try:
                conf.insert_json5(name, value)
            except Exception as exc:  # zenoh raises ZError, a plain Exception subclass
                raise BusError(f"--cfg {name}:{value}: {exc}") from None
        return conf


def add_bus_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the shared bus flags to a parser (see the module docstring); returns the parser."""
    g = parser.add_argument_group("bus (Zenoh)")
    g.add_argument("--mode", choices=MODES, default="peer", help="Zenoh mode (default: peer)")
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default: {DEFAULT_ROUTER_ENDPOINT} unless --listen)",
    )
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument(
        "--config", type=Path, metavar="FILE", help="Zenoh JSON5 config file; the flags override it"
    )
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE", help="any Zenoh setting, VALUE in JSON5")
    g.add_argument(
        "--namespace",
        default=DEFAULT_NAMESPACE,
        help=f"the robot's name in the keys, irmpc/<namespace>/... (default: {DEFAULT_NAMESPACE})",
    )
    g.add_argument(
        "--multicast-scouting", action="store_true", help="enable multicast discovery (off by default)"
    )
    g.add_argument(
        "--history-s",
        type=float,
        default=None,
        metavar="SECONDS",
        help="seconds of samples each publisher keeps for late subscribers, e.g. a restarted recorder "
        "(default: $IRMPC_HISTORY_S or 10; 0: none)",
    )
    return parser
