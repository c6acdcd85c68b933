"""`irmpc service NAME [flags]`: run one service, for launching across machines.

SERVICES maps a name to the module that runs it. A service module has `main(args) -> int` and may
have `add_arguments(parser)` for its own flags; the shared bus flags (services/bus/config.py) are
always added. Names whose module is not there yet are listed but refused with a clear message.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import signal
from types import ModuleType

from services.bus.config import add_bus_arguments
from services.errors import ServicesError

SERVICES: dict[str, str] = {
    "router": "services.router_service",
    "recorder": "services.recorder_service",
    "sim": "services.sim_service",
    "arm": "services.arm_service",
    "irm": "services.irm_service",
    "mpc": "services.mpc_service",
    "planner": "services.planner_service",
}


def available() -> dict[str, ModuleType]:
    """The services whose module imports, by name."""
    found = {}
    for name, path in SERVICES.items():
        try:
            found[name] = importlib.import_module(path)
        except ModuleNotFoundError as exc:
            if exc.name != path:
                raise
    return found


def load(name: str) -> ModuleType:
    """The module of service `name`; ServicesError listing the valid (and available) names otherwise."""
    path = SERVICES.get(name)
    if path is None:
        raise ServicesError(f"unknown service {name!r}; valid: {', '.join(SERVICES)}")
    try:
        return importlib.import_module(path)
    except ModuleNotFoundError as exc:
        if exc.name != path:
            raise
        have = ", ".join(available()) or "none"
        raise ServicesError(
            f"service {name!r} is not available ({path} is missing); available: {have}"
        ) from None


def service_parser(name: str, module: ModuleType) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=f"irmpc service {name}", description=(module.__doc__ or "").strip().splitlines()[0]
    )
    add_bus_arguments(parser)
    if hasattr(module, "add_arguments"):
        module.add_arguments(parser)
    return parser


def run_service(name: str, argv: list[str]) -> int:
    module = load(name)
    args = service_parser(name, module).parse_args(argv)
    args.service = name
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 <pid>`: every thread's stack to stderr, GIL or not
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    return int(module.main(args) or 0)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "service",
        help="run one service (" + ", ".join(SERVICES) + ")",
        description="Run one service. `irmpc service NAME --help` lists its flags.",
    )
    parser.add_argument("name", metavar="NAME", help="one of: " + ", ".join(SERVICES))
    parser.add_argument("service_args", nargs=argparse.REMAINDER, help="the service's flags")
    parser.set_defaults(func=lambda args: run_service(args.name, args.service_args))
    return parser


if __name__ == "__main__":
    # `python -m services.commands.service NAME ...`: the same as `irmpc service NAME ...`, without
    # importing every other subcommand first (tests and launchers start services this way).
    import sys

    from services.errors import ServicesError as _Err

    if len(sys.argv) < 2:
        sys.exit(
            f"usage: python -m services.commands.service NAME [flags]; NAME one of: {', '.join(SERVICES)}"
        )
    try:
        sys.exit(run_service(sys.argv[1], sys.argv[2:]))
    except (_Err, ValueError, FileNotFoundError) as exc:
        sys.exit(f"irmpc service: {type(exc).__name__}: {exc}")
