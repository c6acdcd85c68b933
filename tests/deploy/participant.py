"""A scripted bus participant for the deployment tests, run as a process (in a namespace or not).

    python -m tests.deploy.participant pub --name sim --hz 200 --every 100 [bus flags]
    python -m tests.deploy.participant sub --name mpc --every 100 [bus flags]

Both hold `irmpc/<robot>/<name>/alive`, watch every `irmpc/<robot>/*/alive` and print one line per change
(`alive NAME` / `lost NAME`), print the readiness line, and run until SIGTERM / SIGINT, then print a JSON
summary. `pub` puts RobotState on sim/state at --hz and prints `published N` every --every messages;
`sub` subscribes to sim/state and prints `received N seq S` every --every messages.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from schemas import irmpc_pb2 as pb
from services.bus import (
    BusConfig,
    Publisher,
    Shutdown,
    add_bus_arguments,
    alive_key,
    announce_ready,
    declare_alive,
    open_session,
    subscribe,
    watch_alive,
)


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")  # one write: print's line and newline go apart, and threads interleave
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.deploy.participant")
    parser.add_argument("role", choices=("pub", "sub"))
    add_bus_arguments(parser)
    parser.add_argument("--name", required=True)
    parser.add_argument("--hz", type=float, default=200.0)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--drop", action="store_true", help="pub: congestion control DROP (default BLOCK)")
    args = parser.parse_args(argv)
    cfg = BusConfig.from_args(args)
    stop = Shutdown.install()
    lock = threading.Lock()
    counts = {"published": 0, "received": 0, "last_seq": -1, "seq_gaps": 0}

    def on_alive(key: str, alive: bool) -> None:
        _say(f"{'alive' if alive else 'lost'} {key.split('/')[-2]}")

    def on_state(key: str, msg: pb.RobotState) -> None:
        with lock:
            counts["received"] += 1
            if counts["last_seq"] >= 0 and msg.header.seq != counts["last_seq"] + 1:
                counts["seq_gaps"] += 1
            counts["last_seq"] = msg.header.seq
            n, seq = counts["received"], msg.header.seq
        if n % args.every == 0:
            _say(f"received {n} seq {seq}")

    with open_session(cfg) as session:
        token = declare_alive(session, cfg.namespace, args.name)
        watcher = watch_alive(session, alive_key(cfg.namespace, "*"), on_alive)
        if args.role == "sub":
            sub = subscribe(session, cfg.key("sim/state"), on_state)
            announce_ready(args.name)
            stop.wait()
            sub.undeclare()
        else:
            pub = Publisher(
                session, cfg.key("sim/state"), pb.RobotState, source=args.name, block=not args.drop
            )
            announce_ready(args.name)
            period = 1.0 / args.hz
            t_next = time.monotonic()
            tick = 0
            while not stop.is_set():
                msg = pb.RobotState(tick=tick)
                msg.header.sim_time_ns = tick * 1_000_000
                pub.put(msg)
                tick += 1
                counts["published"] = tick
                if tick % args.every == 0:
                    _say(f"published {tick}")
                t_next += period
                stop.wait(max(0.0, t_next - time.monotonic()))
        watcher.undeclare()
        token.undeclare()
    with lock:
        _say(json.dumps(counts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
