"""`irmpc launch MANIFEST --host H [--dry-run]`: the services a manifest gives host H, supervised."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _launch(args: argparse.Namespace) -> int:
    from services.bus.shutdown import Shutdown
    from services.deploy.manifest import load_manifest
    from services.launch import Supervisor, make_plan

    manifest = load_manifest(args.manifest, certs=args.certs, run_dir=args.run_dir)
    plan = make_plan(manifest, args.host)
    if args.dry_run:
        if args.json:
            out = {
                "manifest": str(manifest.path),
                "host": plan.host,
                "namespace": manifest.namespace,
                "security": manifest.security,
                "run_dir": str(manifest.run_dir),
                "children": [
                    {"name": c.name, "argv": list(c.argv), "config": str(c.config_path)}
                    for c in plan.children
                ],
            }
            print(json.dumps(out, indent=2))
        else:
            print(plan.describe())
        return 0
    stop = Shutdown.install()
    return Supervisor(plan, health=False if args.no_health else None).run(stop)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser(
        "launch",
        help="start the services a manifest gives one host, supervise them, stop them cleanly",
        description=(
            "Start host H's services (deploy/manifests/*.toml) as child processes with rendered Zenoh configs "
            "(TLS + access control when the manifest says so), restart them with exponential backoff when they "
            "exit or their liveliness token goes missing, stop them all on SIGINT/SIGTERM. Events are printed "
            "and written to RUN_DIR/H/events.jsonl."
        ),
    )
    parser.add_argument("manifest", type=Path, metavar="MANIFEST", help="launch manifest (TOML)")
    parser.add_argument("--host", required=True, metavar="H", help="which of the manifest's hosts this is")
    parser.add_argument("--dry-run", action="store_true", help="check the manifest and print what would run")
    parser.add_argument("--json", action="store_true", help="with --dry-run: the plan as JSON")
    parser.add_argument(
        "--certs", type=Path, metavar="DIR", help="certificate directory (overrides the manifest)"
    )
    parser.add_argument("--run-dir", type=Path, metavar="DIR", help="run directory (overrides the manifest)")
    parser.add_argument("--no-health", action="store_true", help="supervise by exits only (no Zenoh session)")
    parser.set_defaults(func=_launch)
    return parser
