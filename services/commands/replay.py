"""`irmpc replay FILE.mcap [--rrd OUT.rrd | --spawn | --connect URL] [--robot NAME|FILE]`: a recording
into Rerun."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from services.replay import DEFAULT_DISPLAY, OWN_URDF, replay

    spawn = args.spawn or (args.rrd is None and args.connect is None)  # default: open the viewer
    summary = replay(
        args.recording,
        rrd=args.rrd,
        spawn=spawn,
        connect=args.connect,
        urdf=None if args.no_robot else (args.urdf or OWN_URDF),
        robot=args.robot,
        namespace=args.namespace,
        robot_hz=args.robot_hz,
        display_dir=None if args.no_meshes else (args.display or DEFAULT_DISPLAY),
    )
    if args.json:
        print(json.dumps(summary.__dict__, indent=2, sort_keys=True))
    else:
        total = sum(summary.messages.values())
        print(
            f"irmpc replay: {total} messages of robot {summary.robot!r} -> {summary.output} "
            f"({summary.robot_model or 'robot'} drawn with {summary.robot_geometry})"
        )
    return 0


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    parser = sub.add_parser("replay", help="replay a recording in Rerun (viewer or .rrd)")
    parser.add_argument("recording", type=Path, metavar="FILE.mcap")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--rrd", type=Path, metavar="OUT.rrd", help="write a Rerun recording file")
    out.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer (the default)")
    out.add_argument(
        "--connect", metavar="URL", help="send to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy"
    )
    parser.add_argument(
        "--robot",
        default=None,
        metavar="NAME|FILE",
        help="the robot the recording is of: a shipped robot or a robot file (default: the one its recorder "
        "named, else panda_scout); one that does not fit the recording is refused",
    )
    parser.add_argument(
        "--urdf",
        type=Path,
        default=None,
        help="robot description for the geometry (default: the robot's own)",
    )
    parser.add_argument(
        "--display",
        type=Path,
        default=None,
        metavar="DIR",
        help="the built meshes: the Panda's, another robot's in DIR/<robot> (default: build/display_robot, "
        "or $IRMPC_DISPLAY_DIR; `make meshes`)",
    )
    parser.add_argument("--no-meshes", action="store_true", help="draw the robot with shapes")
    parser.add_argument("--no-robot", action="store_true", help="leave the robot's geometry out")
    parser.add_argument(
        "--namespace", default=None, help="which bus namespace of the recording (default: the only one)"
    )
    parser.add_argument("--robot-hz", type=float, default=100.0, help="robot poses per sim second (0: all)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=_run)
    return parser
