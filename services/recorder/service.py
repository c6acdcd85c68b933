"""The recorder service: `irmpc service recorder --out FILE.mcap` (and `irmpc record`).

Subscribes to `irmpc/**` and writes every sample's bytes to MCAP (see services/recorder/core.py). Flushes
a chunk every `--flush-ms` (default 50); SIGINT / SIGTERM (or `--duration`) finish the file.

With `--history` a restarted recorder loses nothing its publishers still cache: it subscribes with
history (services.bus.HistorySubscriber; the default, `--no-history`, takes live samples only; see
below why), so every Publisher's last
`--history-s` seconds (default 10) come to it first, logged at their publication time; what was in the
killed recorder's last unflushed chunk comes back too, and what both files hold is dropped when they
are read together (services.experiments.runner.read_recordings). Zenoh's history can miss a publisher
the session had not discovered yet (a peer found by gossip a moment later), so the recorder sweeps the
other sessions' caches again SWEEPS_AFTER_S after subscribing and writes what it lacks (`swept`; what
came twice: `history_duplicates`). Samples that Zenoh found missing and could not fetch again are
counted by sequence number: `missed` is, per key and publisher, the `header.seq` numbers between the
first and the last recorded that this file never got (services.recorder.core.SeqCoverage; Zenoh's own
count is `zenoh_missed`). A recorder whose `--out` exists writes the next segment (`run.mcap`, then
`run.1.mcap`, `run.2.mcap`, ...: services.recorder.core.segments_of), never over it; `irmpc replay` and
the runner read a run's segments as one. Holds `irmpc/<robot>/recorder/alive` and publishes `recorder/status` with its
counters.

A stop is bounded: the sweep is cancelled, the last status goes out, what is already queued is written
(at most DRAIN_TIMEOUT_S), and the file is finished before Zenoh's teardown. Should the stop still hang
(STOP_TIMEOUT_S before the file is finished, TEARDOWN_TIMEOUT_S after), every thread's stack goes to
stderr, the file is finished and the process exits (2 when the file had to be finished that way, else
0). `kill -USR1 <pid>` prints the stacks at any time.

History is not the default yet. A full `make test` once saw a recorder with it that did not end within
20 s of its SIGINT and printed nothing: its signal handler had called `Event.set()` while the main thread,
in `Event.wait`, held the event's lock, and waited for it for ever (services/bus/shutdown.py; fixed, the
handler takes no lock now; the same hang held an arm in another run). And in about 1 run in 4 of tests/services/test_recorder_stop.py, a late recorder with history
lacked the first ~1.1 s of the probe's sim/tf (200 Hz, cached as a 50 Hz topic) while it had every
sim/state. The fault bench turns history on (its recorder row measures what a restart loses).
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from schemas.registry import ALL_KEYS
from services.bus import (
    BusConfig,
    HistorySubscriber,
    Shutdown,
    StatusReporter,
    announce_ready,
    declare_alive,
    fetch_history,
    open_session,
)
from services.bus.validate import ContentCheck
from services.recorder.core import COMPRESSIONS, McapRecorder, next_segment
from services.settings import (
    add_settings_arguments,
    load_robot_setting,
    robot_setting,
    setting,
    settings_from_args,
)

SERVICE = "recorder"
SWEEPS_AFTER_S: tuple[float, ...] = (1.0,)
"""When (after subscribing) the recorder asks every cache once more for what it may have missed."""
SWEEP_TIMEOUT_S = 2.0  # the caches answer in well under a second; a longer wait only delays a stop
DRAIN_TIMEOUT_S = 2.0  # at stop, writing what was already queued (a history burst's tail) [s]
STOP_TIMEOUT_S = 15.0  # from the stop to the finished file; the steps above take at most ~8 s
TEARDOWN_TIMEOUT_S = 5.0  # undeclare + session close, after the file is finished
HUNG_LOOP_S = 30.0  # the recording loop flushes every --flush-ms: this long without is a hang
log = logging.getLogger("irmpc.recorder")


@dataclass(frozen=True)
class RecorderSettings:
    """How the recorder records (where to: `--out`, not a setting)."""

    keys: str = setting(ALL_KEYS, "key expression to record")
    # the robot whose messages it checks (its joint count) as their consumers do
    robot: str | None = robot_setting()
    flush_ms: float = setting(50.0, "close a chunk at least this often [ms]")
    chunk_kb: int = setting(1024, "largest chunk [KiB]")
    compression: str = setting("zstd", "chunk compression", choices=sorted(COMPRESSIONS))
    duration_s: float | None = setting(None, "stop after this many seconds", flag="--duration")
    history: bool = setting(
        False,
        "also fetch what publishers cached before this recorder joined, so a restarted recorder loses "
        "nothing (off: live samples only; see the module docstring)",
    )


def add_arguments(parser: argparse.ArgumentParser, *, out_required: bool = True) -> argparse.ArgumentParser:
    """--out and the RecorderSettings flags; `irmpc record` checks --out itself (`record recover` has
    its own)."""
    parser.add_argument(
        "--out", type=Path, required=out_required, metavar="FILE.mcap", help="recording to write"
    )
    add_settings_arguments(parser, RecorderSettings)
    return parser


def _sweep(session: zenoh.Session, keys: str, recorder: McapRecorder, stop: Shutdown) -> None:
    """Fill in cached samples the history subscription missed (see services.bus.fetch_history)."""
    t0 = time.monotonic()
    for at_s in SWEEPS_AFTER_S:
        if stop.wait(max(0.0, t0 + at_s - time.monotonic())):
            return
        try:
            n = fetch_history(
                session,
                keys,
                lambda s: recorder.write_cached(
                    str(s.key_expr), s.payload.to_bytes(), s.encoding, time.time_ns()
                ),
                timeout_s=SWEEP_TIMEOUT_S,
                cancel=stop.is_set,
            )
        except Exception as exc:  # a closing session: the recording goes on without the sweep
            log.warning("history sweep failed: %s", exc)
            return
        log.info("history sweep %.1f s: %d replies, %d filled in so far", at_s, n, recorder.counts.swept)


def record(cfg: BusConfig, settings: RecorderSettings, out: Path, stop: Shutdown) -> int:
    """Record to `out` until `stop` (or the settings' duration); returns the exit code."""
    if settings.flush_ms <= 0:
        raise ValueError(f"--flush-ms must be > 0, got {settings.flush_ms}")
    robot = load_robot_setting(settings.robot)
    meta = {
        "robot": cfg.namespace,
        "robot_model": robot.name,
        "robot_hash": robot.model_hash,  # a replay refuses a robot file changed since (sim.robot)
        "keys": settings.keys,
        "started_wall_ns": str(time.time_ns()),
        "mode": cfg.mode,
    }
    out = next_segment(out)  # never over what a recorder before this one wrote (see segments_of)
    recorder = McapRecorder(
        out,
        chunk_size_bytes=settings.chunk_kb * 1024,
        compression=settings.compression,
        metadata=meta,
        content_check=ContentCheck(
            robot.n_joints
        ),  # what a consumer would reject is kept raw, out of the figures
    )

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            recorder.write(str(sample.key_expr), sample.payload.to_bytes(), sample.encoding, time.time_ns())

    sub: HistorySubscriber | None = None
    sweeper: threading.Thread | None = None
    guard = _StopGuard(recorder, lambda: sub, out)

    def counters() -> dict[str, int]:
        c = recorder.counts
        out = {"recorded": c.total, "rejected": sum(c.rejected.values()), "from_history": c.from_history}
        out["swept"], out["history_duplicates"] = c.swept, c.history_duplicates
        # missed: header.seq numbers never recorded between the first and the last of each key and
        # publisher (SeqCoverage); zenoh_missed: what Zenoh's history found missing and did not fetch
        out["missed"] = recorder.seqs.missed()
        out["seq_repeats"] = recorder.seqs.repeats
        out["zenoh_missed"] = sub.misses.total() if sub is not None else 0
        out.update(recorder.bad_input.counters())
        return out

    try:
        with open_session(cfg) as session:
            if not settings.history:
                subscription = session.declare_subscriber(settings.keys, on_sample)
            else:
                # anything published before now that still arrives came from a publisher's cache
                recorder.history_from_ns = time.time_ns()
                sub = subscription = HistorySubscriber(session, settings.keys, on_sample, logger=log)
                sweeper = threading.Thread(
                    target=_sweep,
                    args=(session, settings.keys, recorder, stop),
                    name="history-sweep",
                    daemon=True,
                )
                sweeper.start()
            token = declare_alive(session, cfg.namespace, SERVICE)
            status = StatusReporter(session, cfg, SERVICE, counters=counters).start()
            announce_ready(SERVICE)
            period_s = settings.flush_ms / 1000.0
            deadline = None if settings.duration_s is None else time.monotonic() + settings.duration_s
            while not stop.wait(period_s):
                # a main loop stuck this long (a lock, or a native call that holds the GIL): every
                # thread's stack to stderr, from faulthandler's own thread, which needs no GIL
                faulthandler.dump_traceback_later(HUNG_LOOP_S, exit=False)
                recorder.flush()
                if deadline is not None and time.monotonic() >= deadline:
                    break
            # the stop: the sweep and the status thread end and what is queued is written, then the
            # file is finished, then Zenoh is torn down; each step bounded, the guard bounds them all;
            # the last resort needs no GIL (the guard's timer does): stacks, then exit 1 (an unfinished
            # file is mended by its readers, services.replay)
            faulthandler.dump_traceback_later(STOP_TIMEOUT_S + TEARDOWN_TIMEOUT_S - 2.0, exit=True)
            guard.arm(STOP_TIMEOUT_S, file_done=False)
            stop.request()  # (--duration) cancels the sweep too
            if sweeper is not None:
                sweeper.join(timeout=SWEEP_TIMEOUT_S + 1.0)
            status.stop()
            if sub is not None:
                sub.drain(timeout_s=DRAIN_TIMEOUT_S)  # what came before the stop, and the last status
            else:
                time.sleep(0.05)  # let the last status come back through the subscriber
            recorder.close()
            _summary(recorder, out)
            guard.arm(TEARDOWN_TIMEOUT_S, file_done=True)
            subscription.undeclare()
            token.undeclare()
            # the session's close undeclares the rest (the status publisher), without holding the GIL
    finally:
        recorder.close()  # idempotent: a failure above still leaves a finished file
    guard.cancel()
    faulthandler.cancel_dump_traceback_later()
    return 0


def _summary(recorder: McapRecorder, out: Path) -> None:
    counts, missed = recorder.counts, recorder.seqs.missed_by_key()
    print(
        f"irmpc recorder: wrote {counts.total} messages ({sum(counts.rejected.values())} rejected, "
        f"{counts.from_history} from publishers' history, {sum(missed.values())} missed by seq"
        f"{' ' + str(missed) if missed else ''}) "
        f"on {len(counts.good) + len(counts.rejected)} keys to {out}",
        file=sys.stderr,
        flush=True,
    )


class _StopGuard:
    """Ends a stop that hangs: prints every thread's stack, finishes the file if it is not yet, exits."""

    def __init__(
        self, recorder: McapRecorder, sub: Callable[[], HistorySubscriber | None], out: Path
    ) -> None:
        self._recorder, self._sub, self._out = recorder, sub, out
        self._timer: threading.Timer | None = None

    def arm(self, timeout_s: float, *, file_done: bool) -> None:
        self.cancel()
        self._timer = threading.Timer(timeout_s, self._fire, args=(timeout_s, file_done))
        self._timer.daemon = True
        self._timer.start()

    def cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()

    def _fire(self, timeout_s: float, file_done: bool) -> None:
        what = "Zenoh teardown" if file_done else "the stop"
        log.warning("%s still running after %.0f s; stacks follow", what, timeout_s)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        if not file_done:
            self._recorder.close()
            _summary(self._recorder, self._out)
        log.warning("the recording is complete: exiting")
        logging.shutdown()
        os._exit(0 if file_done else 2)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 <pid>`: every thread's stack to stderr (a hung stop)
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = Shutdown.install()
    return record(BusConfig.from_args(args), settings_from_args(RecorderSettings, args), args.out, stop)
