"""`irmpc irm switch grid|learned`: switch the backend of a running irm service.

With none of `--connect`, `--listen`, `--config` (and no `--session`), it connects to the newest running
session that `irmpc run`/`compare`/`demo` registered (services/bus/sessions.py), else to the default
router endpoint. It imports no torch (the backends' names are `SWITCH_BACKENDS`, which a test keeps equal
to services.irm.core.BACKENDS), so it returns within a second of the service's confirmation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

SWITCH_BACKENDS: tuple[str, ...] = ("learned", "grid")  # == services.irm.core.BACKENDS (tested)


def add_switch_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from services.bus.config import add_bus_arguments

    p = sub.add_parser(
        "switch",
        help="switch the backend of a running irm service",
        description="Publish a BackendSwitch on irm/backend and wait for the irm service's status to confirm it. "
        "Without --connect/--listen/--config it finds the running `irmpc run` by itself. "
        "Exit code 0: the backend asked for answers; 1: the service fell back (the reason is printed); "
        "2: no irm service confirmed within --timeout.",
    )
    p.add_argument("backend", choices=SWITCH_BACKENDS, help="the backend to answer with")
    p.add_argument("--timeout", type=float, default=5.0, help="how long to wait for the confirmation [s]")
    p.add_argument(
        "--session", type=Path, metavar="FILE", help="a run's session.json (default: the newest running run)"
    )
    p.add_argument("--json", action="store_true", help="print the service's status as JSON")
    add_bus_arguments(p)
    p.set_defaults(func=run_switch)
    return p


def bus_config(args: argparse.Namespace) -> tuple[object, str]:
    """The BusConfig to use and where it came from (for the user): the flags, a session, or the default."""
    from services.bus import BusConfig
    from services.bus.config import DEFAULT_NAMESPACE
    from services.bus.sessions import SessionInfo, live_sessions

    explicit = args.connect or args.listen or args.config is not None
    info = None
    if args.session is not None:
        info = SessionInfo.read(args.session)
    elif not explicit:
        found = live_sessions()
        info = found[0] if found else None
    if info is None:
        cfg = BusConfig.from_args(args)
        return cfg, f"bus {', '.join(cfg.connect or cfg.listen) or args.config}"
    ns = argparse.Namespace(**{**vars(args), "connect": [info.endpoint], "listen": None, "mode": "peer"})
    if args.namespace == DEFAULT_NAMESPACE:  # the default: take the session's namespace
        ns.namespace = info.namespace
    where = f"the run in {info.out_dir} (pid {info.pid}, bus {info.endpoint}, namespace {ns.namespace})"
    return BusConfig.from_args(ns), where


def run_switch(args: argparse.Namespace) -> int:
    import threading

    from schemas import irmpc_pb2 as pb
    from services.bus import Publisher, open_session, subscribe

    cfg, where = bus_config(args)
    print(f"irmpc irm switch: {where}", file=sys.stderr)
    seen: list[pb.ServiceStatus] = []
    cond = threading.Condition()

    def on_status(key: str, msg: pb.ServiceStatus) -> None:
        with cond:
            seen.append(msg)
            cond.notify_all()

    want = f"requested={args.backend}"
    with open_session(cfg) as session:
        sub = subscribe(session, cfg.key("irm/status"), on_status)
        pub = Publisher(session, cfg.key("irm/backend"), pb.BackendSwitch, source="irmpc")
        end = time.monotonic() + args.timeout
        pub.wait_matching(args.timeout)  # at once when the service is up; a run just started: when it is
        pub.put(pb.BackendSwitch(backend=args.backend))
        status = None
        with cond:
            while status is None and time.monotonic() < end:
                status = next((s for s in reversed(seen) if want in s.detail), None)
                if status is None:
                    cond.wait(0.05)
        sub.undeclare()
    if status is None:
        print(
            f"irmpc irm switch: no irm service on {cfg.key('irm/status')} confirmed within {args.timeout:g} s",
            file=sys.stderr,
        )
        return 2
    ok = f"backend={args.backend} " in status.detail + " "
    if args.json:
        print(json.dumps({"switched": ok, "state": status.state, "detail": status.detail}, indent=2))
    else:
        print(f"irm: {status.state}: {status.detail}")
    return 0 if ok else 1
