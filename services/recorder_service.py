"""The recorder service: `irmpc service recorder --out FILE.mcap` (and `irmpc record`).

Subscribes to `irmpc/**` and writes every sample's bytes to MCAP (see services/recorder.py). Flushes
a chunk every `--flush-ms` (default 50), so a SIGKILL loses at most that much; SIGINT / SIGTERM (or
`--duration`) finish the file. Holds `irmpc/<robot>/recorder/alive` and publishes
`recorder/status` with its counters.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import zenoh

from schemas.registry import ALL_KEYS
from services.bus import BusConfig, Shutdown, StatusReporter, announce_ready, declare_alive, open_session
from services.recorder import COMPRESSIONS, McapRecorder

SERVICE = "recorder"
log = logging.getLogger("irmpc.recorder")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--out", type=Path, required=True, metavar="FILE.mcap", help="recording to write")
    parser.add_argument("--keys", default=ALL_KEYS, help=f"key expression to record (default: {ALL_KEYS})")
    parser.add_argument(
        "--flush-ms", type=float, default=50.0, help="close a chunk at least this often [ms] (default: 50)"
    )
    parser.add_argument("--chunk-kb", type=int, default=1024, help="largest chunk [KiB] (default: 1024)")
    parser.add_argument("--compression", choices=sorted(COMPRESSIONS), default="zstd")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    return parser


def record(cfg: BusConfig, args: argparse.Namespace, stop: Shutdown) -> int:
    """Record until `stop` (or --duration); returns the exit code."""
    if args.flush_ms <= 0:
        raise ValueError(f"--flush-ms must be > 0, got {args.flush_ms}")
    meta = {"robot": cfg.robot, "keys": args.keys, "started_wall_ns": str(time.time_ns()), "mode": cfg.mode}
    recorder = McapRecorder(
        args.out, chunk_size_bytes=args.chunk_kb * 1024, compression=args.compression, metadata=meta
    )

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            recorder.write(str(sample.key_expr), sample.payload.to_bytes(), sample.encoding, time.time_ns())

    def counters() -> dict[str, int]:
        c = recorder.counts
        out = {"recorded": c.total, "rejected": sum(c.rejected.values())}
        out.update(recorder.bad_input.counters())
        return out

    try:
        with open_session(cfg) as session:
            sub = session.declare_subscriber(args.keys, on_sample)
            token = declare_alive(session, cfg.robot, SERVICE)
            status = StatusReporter(session, cfg, SERVICE, counters=counters).start()
            announce_ready(SERVICE)
            period_s = args.flush_ms / 1000.0
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while not stop.wait(period_s):
                recorder.flush()
                if deadline is not None and time.monotonic() >= deadline:
                    break
            status.stop()
            time.sleep(0.05)  # let the last status come back through the subscriber
            sub.undeclare()
            token.undeclare()
    finally:
        counts = recorder.close()
    print(
        f"irmpc recorder: wrote {counts.total} messages ({sum(counts.rejected.values())} rejected) "
        f"on {len(counts.good) + len(counts.rejected)} keys to {args.out}",
        file=sys.stderr,
        flush=True,
    )
    return 0


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    stop = Shutdown.install()
    return record(BusConfig.from_args(args), args, stop)
