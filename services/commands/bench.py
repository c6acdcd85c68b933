"""`irmpc bench NAME [--json]`: the performance figures.

Each benchmark is a module `services/bench/<name>.py` with `add_arguments(parser)` and
`run(args) -> dict`; the dict is printed as JSON with --json, else as an indented summary.
"""

from __future__ import annotations

import argparse
import importlib
import json

BENCHES: tuple[str, ...] = (
    "kinematics",
    "bus",
    "loop",
    "irm",
    "mpc",
    "pipeline",
    "faults",
    "sweep",
    "franka",
)


def _available() -> dict[str, object]:
    found = {}
    for name in BENCHES:
        try:
            found[name] = importlib.import_module(f"services.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"services.bench.{name}":
                raise
    return found


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser("bench", help="performance figures as JSON")
    sub_b = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    for name, module in _available().items():
        p = sub_b.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0])
        p.add_argument("--json", action="store_true", help="print the figures as JSON")
        module.add_arguments(p)
        p.set_defaults(func=lambda args, m=module: _run(m, args))
    return parser


def _run(module: object, args: argparse.Namespace) -> int:
    result = module.run(args)
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        for key, value in _flatten(result):
            print(f"{key:48s} {value}")
    return 0


def _flatten(tree: object, prefix: str = "") -> list[tuple[str, object]]:
    if isinstance(tree, dict):
        rows = []
        for key in sorted(tree):
            rows += _flatten(tree[key], f"{prefix}.{key}" if prefix else str(key))
        return rows
    return [(prefix, tree)]
