"""The `irmpc` command line: one entry point, one module per subcommand.

Each subcommand lives in `services/commands/<name>.py` and exposes
`add_parser(subparsers) -> argparse.ArgumentParser`, setting `func` (args -> int exit code) as a default.
A module that is not there yet simply leaves its command out, so the list of commands is always what
exists.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import sys

from irm_model.errors import IrmError
from services.errors import ServicesError
from sim.errors import SimError

# Order is the order of `irmpc --help`.
COMMANDS: tuple[str, ...] = (
    "demo",
    "info",
    "kin",
    "irm",
    "run",
    "compare",
    "sweep",
    "service",
    "launch",
    "record",
    "replay",
    "bench",
)


def build_parser(only: str | None = None, sub_only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `only`, just that subcommand's module is imported (services start faster), and
    with `sub_only` just that sub-subcommand where the module's `add_parser` takes `only`."""
    parser = argparse.ArgumentParser(
        prog="irmpc",
        description="Reachability-aware mobile manipulation: Panda on a Scout 2.0, IRM-guided MPC over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS if only is None else (only,):
        try:
            module = importlib.import_module(f"services.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"services.commands.{name}":
                continue
            raise
        if sub_only is not None and "only" in inspect.signature(module.add_parser).parameters:
            module.add_parser(sub, only=sub_only)
        else:
            module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    words = [a for a in argv if not a.startswith("-")][:2]
    first = words[0] if words else None
    second = words[1] if len(words) > 1 and first in COMMANDS else None
    parser = build_parser(first if first in COMMANDS else None, second)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ServicesError, SimError, IrmError, ValueError, FileNotFoundError) as exc:
        # Errors of ours carry what was wrong and what would be valid: print them, no traceback.
        name = type(exc).__name__
        print(f"irmpc {args.command}: {name}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
