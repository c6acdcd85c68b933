"""Bus figures: publish->receive latency of the state message (peer to peer, through the router), the
recorder's throughput and its CPU share at the pipeline's message rate.

Latency is one way: the publisher stamps `header.wall_time_ns` right before `put`, the receiver takes
`time.time_ns()` after decoding (one host, one clock). Processes talk over loopback TCP with multicast
scouting off. The recorder's CPU share is its CPU time over wall time (1.0 = one core) while a
scripted pipeline (state and torque at 1 kHz, the rest at 20-100 Hz) runs; its throughput is what it
wrote per second while a publisher floods it with states.

Publishers keep `--history-s` seconds of samples for late subscribers and the recorder subscribes
with history (services/bus/pubsub.py); `--history-s 0` measures plain publishers, to compare.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from schemas import irmpc_pb2 as pb
from services.bus import BusConfig, open_session, subscribe
from services.bus.pubsub import HISTORY_ENV, default_history_s
from services.errors import ServicesError
from services.stats import median_p99

ROOT = Path(__file__).resolve().parents[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--count", type=int, default=3000, help="states per latency run (default: 3000)")
    parser.add_argument("--hz", type=float, default=1000.0, help="state rate of the latency runs [Hz]")
    parser.add_argument("--pipeline-s", type=float, default=5.0, help="seconds of pipeline traffic")
    parser.add_argument("--flood-s", type=float, default=3.0, help="seconds of flooding the recorder")
    parser.add_argument("--quick", action="store_true", help="small runs (a smoke test, not figures)")
    parser.add_argument(
        "--history-s",
        type=float,
        default=None,
        help="publishers' history [s] in every process of the bench (default: $IRMPC_HISTORY_S or 10; "
        "0: plain publishers, to compare)",
    )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Child:
    """`python -m ...` from the repository root, stdout read on a thread, ready line awaited."""

    def __init__(self, args: list[str], ready: str | None = None, timeout_s: float = 30.0) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.popen = subprocess.Popen(
            [sys.executable, "-m", *args],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[str] = []
        self.err: list[str] = []
        self._seen = threading.Event()
        self._ready = re.compile(ready) if ready else None
        threading.Thread(target=self._pump, args=(self.popen.stdout, self.lines, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.popen.stderr, self.err, False), daemon=True).start()
        if ready and not self._seen.wait(timeout_s):
            self.stop()
            raise ServicesError(
                f"{' '.join(args[:3])} not ready in {timeout_s} s: {' | '.join(self.err[-5:])}"
            )

    def _pump(self, stream: object, sink: list[str], watch: bool) -> None:
        for line in stream:
            sink.append(line.rstrip("\n"))
            if watch and self._ready is not None and self._ready.search(line):
                self._seen.set()

    def wait(self, timeout_s: float = 120.0) -> int:
        return self.popen.wait(timeout=timeout_s)

    def stop(self, sig: int = signal.SIGINT) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
            try:
                self.popen.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()


def _latency(mode: str, count: int, hz: float) -> dict[str, float]:
    """One way latency [us] of `count` states at `hz`; mode "peer" (direct) or "router"."""
    namespace = f"bench{os.getpid()}{mode}"
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = None
    if mode == "router":
        router = _Child(["services.registry", "router", "--listen", ep, "--namespace", namespace], "ready")
        mine = BusConfig(mode="client", connect=[ep], namespace=namespace)
        theirs = ["--mode", "client", "--connect", ep]
    else:
        mine = BusConfig(mode="peer", listen=[ep], namespace=namespace)
        theirs = ["--mode", "peer", "--connect", ep]
    lat_ns: list[int] = []
    try:
        with open_session(mine) as session:

            def on_state(key: str, msg: pb.RobotState) -> None:
                lat_ns.append(time.time_ns() - msg.header.wall_time_ns)

            sub = subscribe(session, mine.key("sim/state"), on_state)
            pub = _Child(
                [
                    "services.bus.probe",
                    "pub-state",
                    "--count",
                    str(count),
                    "--hz",
                    str(hz),
                    "--namespace",
                    namespace,
                ]
                + theirs
            )
            pub.wait()
            time.sleep(0.2)
            sub.undeclare()
    finally:
        if router is not None:
            router.stop()
    warm = min(len(lat_ns) // 10, 100)
    a = np.asarray(lat_ns[warm:], dtype=np.float64) / 1e3
    if a.size == 0:
        raise ServicesError(f"latency ({mode}): no state arrived")
    return {
        **median_p99(a, digits=1, extra=("mean",)),
        "received": int(len(lat_ns)),
        "sent": count,
    }


def _wait_idle(proc: object, quiet_s: float = 0.3, timeout_s: float = 10.0) -> None:
    """Until the process `proc` (psutil) has used no CPU for `quiet_s`, at most `timeout_s` (at least 0.5 s)."""
    time.sleep(0.5)
    end = time.monotonic() + timeout_s
    last = sum(proc.cpu_times()[:2])
    while time.monotonic() < end:
        time.sleep(quiet_s)
        now = sum(proc.cpu_times()[:2])
        if now - last < 0.01 * quiet_s:  # under 1% of a core: nothing left to write
            return
        last = now


def _recorder(pipeline_s: float, flood_s: float) -> dict[str, float]:
    import psutil
    from mcap.reader import make_reader

    namespace = f"bench{os.getpid()}rec"
    flood_namespace = namespace + "flood"
    ep = f"tcp/127.0.0.1:{_free_port()}"
    client = ["--mode", "client", "--connect", ep]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        router = _Child(["services.registry", "router", "--listen", ep, "--namespace", namespace], "ready")
        try:
            rec = _Child(
                ["services.registry", "recorder", "--out", str(out), "--namespace", namespace, *client],
                "ready",
            )
            proc = psutil.Process(rec.popen.pid)
            script = _Child(
                [
                    "services.bus.probe",
                    "session",
                    "--name",
                    "script",
                    "--duration",
                    str(pipeline_s),
                    "--namespace",
                    namespace,
                ]
                + client,
                "ready",
            )
            cpu0, t0 = sum(proc.cpu_times()[:2]), time.monotonic()
            script.wait()
            cpu1, t1 = sum(proc.cpu_times()[:2]), time.monotonic()
            pipeline = json.loads(script.lines[-1])
            flood = _Child(
                [
                    "services.bus.probe",
                    "flood",
                    "--name",
                    "flood",
                    "--duration",
                    str(flood_s),
                    "--namespace",
                    flood_namespace,
                ]
                + client
            )
            flood.wait()
            flooded = json.loads(flood.lines[-1])
            _wait_idle(proc)  # the flood's tail is still in flight to the recorder: let it drain first
            rec.stop()
        finally:
            router.stop()
        times = collections.defaultdict(list)
        with open(out, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                times[channel.topic.split("/")[1]].append(message.log_time)
    flood_t = np.sort(np.asarray(times[flood_namespace], dtype=np.int64))
    span_s = (flood_t[-1] - flood_t[0]) / 1e9 if flood_t.size > 1 else float("nan")
    published = sum(pipeline["published"].values())
    return {
        "msgs_per_s": round(flood_t.size / span_s, 0) if span_s > 0 else 0.0,
        "flood_published_per_s": round(float(flooded["rate"]), 0),
        "flood_recorded": int(flood_t.size),
        "flood_published": int(sum(flooded["published"].values())),
        "cpu_share": round((cpu1 - cpu0) / (t1 - t0), 3),
        "pipeline_msgs_per_s": round(published / pipeline["wall_s"], 0),
        "pipeline_recorded": len(times[namespace]),
    }


def run(args: argparse.Namespace) -> dict:
    count, pipeline_s, flood_s = args.count, args.pipeline_s, args.flood_s
    if args.quick:
        count, pipeline_s, flood_s = min(count, 300), min(pipeline_s, 1.5), min(flood_s, 1.0)
    if getattr(args, "history_s", None) is not None:
        if args.history_s < 0:
            raise ServicesError(f"--history-s must be >= 0, got {args.history_s}")
        os.environ[HISTORY_ENV] = str(args.history_s)  # the children inherit it; so does this process
    return {
        "latency_us": {
            "peer": _latency("peer", count, args.hz),
            "router": _latency("router", count, args.hz),
        },
        "recorder": _recorder(pipeline_s, flood_s),
        "config": {
            "count": count,
            "hz": args.hz,
            "pipeline_s": pipeline_s,
            "flood_s": flood_s,
            "cpus": os.cpu_count(),
            "history_s": default_history_s(),
        },
    }
