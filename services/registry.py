"""The services by name: `SERVICES` maps each to the module that runs it (`services/<name>/service.py`).

The ground floor of `services/`: the CLI (`irmpc service NAME`), the launcher and the manifests import it,
never the other way. A service module has `main(args) -> int`, a `SERVICE` name, and may have
`add_arguments(parser)` for its own flags; the shared bus flags (services/bus/config.py) are always added.
`python -m services.registry NAME [flags]` runs one service without importing the rest of the CLI (tests
and launchers start services this way).
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import signal
import sys
from types import ModuleType

from services.bus.config import add_bus_arguments
from services.errors import ServicesError

SERVICES: dict[str, str] = {
    "router": "services.router.service",
    "recorder": "services.recorder.service",
    "sim": "services.sim.service",
    "arm": "services.arm.service",
    "irm": "services.irm.service",
    "mpc": "services.mpc.service",
    "planner": "services.planner.service",
    "franka": "services.franka.service",
}

ENTRY_MODULE = "services.registry"
"""The module that `python -m` runs to start one service (`python -m services.registry NAME ...`)."""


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


def entry(argv: list[str]) -> int:
    """`python -m services.registry NAME [flags]`: exits with a one-line reason on bad input."""
    if not argv:
        sys.exit(f"usage: python -m {ENTRY_MODULE} NAME [flags]; NAME one of: {', '.join(SERVICES)}")
    try:
        return run_service(argv[0], argv[1:])
    except (ServicesError, ValueError, FileNotFoundError) as exc:
        sys.exit(f"irmpc service: {type(exc).__name__}: {exc}")


if __name__ == "__main__":
    sys.exit(entry(sys.argv[1:]))
