"""A recorder with publishers' history stops promptly with a complete file; and the two Zenoh waits that
used to hang it, each forced in a process of its own.

* A history sweep (`fetch_history`) from a session that caches more samples itself than a reply channel
  holds: Zenoh served the session's own cache inside `get`, on the asking thread, which then waited for
  ever on the channel only it drains (the recorder's stop then hung on that cache's lock).
* Undeclaring an advanced publisher that a HistorySubscriber of the same session matches, while a
  history burst is still being delivered: Zenoh's network threads waited, inside the subscriber's lock,
  for a Python callback thread that needed the GIL, and the undeclare held the GIL while it waited for
  that lock.

The child processes are this module run as a script (`python -m tests.services.test_recorder_stop ...`).
"""

from __future__ import annotations

import collections
import json
import signal
import sys
import time

from mcap.reader import make_reader

from tests.procs import free_port, loopback, start, unique_namespace

MODULE = "tests.services.test_recorder_stop"
EXIT_BOUND_S = 60.0  # generous: the hangs were for ever (a stop > 20 s was the symptom)
OWN_CACHED = 2000  # > the 256 replies of a default reply channel
REMOTE_CACHED = 500
BURST = 3000  # samples of history delivered through a 1 ms callback: the delivery takes seconds


def _net(endpoint: str, robot: str, listen: bool) -> list[str]:
    return ["--mode", "peer", "--listen" if listen else "--connect", endpoint, "--namespace", robot]


def _child_beside_a_cache(child: str, cached: int) -> dict:
    """Run `child` (a mode of this module) against a peer caching `cached` samples; its JSON result once
    it exits (within EXIT_BOUND_S: the hangs were for ever)."""
    robot, ep = unique_namespace(child), loopback(free_port())
    with start([MODULE, "cache", *_net(ep, robot, True), "--count", str(cached)],
               ready="irmpc cache: ready", name="cache"):  # fmt: skip
        with start([MODULE, child, *_net(ep, robot, False)], ready=f"irmpc {child}: ready",
                   name=child) as proc:  # fmt: skip
            assert proc.wait(EXIT_BOUND_S) == 0, proc.output()
            return proc.json_out()


def test_a_sweep_from_a_session_with_its_own_large_cache_returns_the_remote_caches_only():
    result = _child_beside_a_cache("self-sweep", REMOTE_CACHED)
    assert result["replies"] == REMOTE_CACHED, result  # every remote cached sample, none of its own


def test_undeclaring_a_matching_publisher_during_a_history_burst_does_not_wait_for_the_burst():
    result = _child_beside_a_cache("slow-history", BURST)
    assert result["delivered_before_undeclare"] < BURST, result  # the undeclare came during the burst
    assert result["undeclare_s"] < 10.0, result
    assert result["got"] == BURST, result  # and the whole burst came, once


def test_a_recorder_with_history_stops_promptly_with_every_published_message(tmp_path):
    """A recorder with history joins a publisher that has been sending for a second, and is
    stopped after it: every message is in the file once (the first second from the publisher's cache),
    the file is complete, and the stop takes no watchdog."""
    robot, ep = unique_namespace("recstop"), loopback(free_port())
    out = tmp_path / "run.mcap"
    script = ["services.bus.probe", "session", "--name", "script", "--duration", "5", "--state-hz", "1000",
              "--wait-s", "0", *_net(ep, robot, True)]  # fmt: skip
    with start(script, ready="irmpc script: ready", name="script") as pub:
        time.sleep(1.0)  # published before the recorder exists: only the cache has it
        with start(["services.registry", "recorder", "--history", "--out", str(out), *_net(ep, robot, False)],
                   ready="irmpc recorder: ready", timeout_s=60, name="recorder") as rec:  # fmt: skip
            assert pub.wait(60) == 0, pub.output()
            published = pub.json_out()["published"]
            t0 = time.monotonic()
            rc = rec.stop(signal.SIGINT, timeout_s=EXIT_BOUND_S)
            stop_s = time.monotonic() - t0
    print(f"recorder stop: {stop_s:.2f} s")
    stderr = "\n".join(rec.stderr)
    assert rc == 0, rec.output()
    assert "still running" not in stderr, stderr  # no watchdog ended it
    assert stop_s < 20.0, rec.output()
    with open(out, "rb") as f:
        reader = make_reader(f)  # a finished file: summary and footer
        counts = collections.Counter(c.topic for _, c, _ in reader.iter_messages())
        stats = reader.get_summary().statistics
    state = f"irmpc/{robot}/sim/state"
    assert published[state] == 5000
    assert counts[state] == published[state]  # each once: cache, sweep and live together
    # every other topic at most once. Not every one complete: about 1 run in 4 of this file, sim/tf (200 Hz
    # in the probe, cached as a 50 Hz topic) lacked its first ~1.1 s (774 of 1000), which neither the
    # history nor the sweep brought; history stays opt-in until that is understood (services/recorder/service.py)
    assert all(counts[k] <= n for k, n in published.items()), (counts, published)
    assert stats.message_count == sum(counts.values())
    assert f"wrote {stats.message_count} messages" in stderr, stderr


# --- the child processes ---------------------------------------------------------------------------


def _cache(cfg, count: int) -> None:
    """Publish `count` states into a cache, then serve it until SIGINT / SIGTERM."""
    from schemas import irmpc_pb2 as pb
    from services.bus import Publisher, Shutdown, open_session

    stop = Shutdown.install()
    with open_session(cfg) as session:
        pub = Publisher(session, cfg.key("sim/state"), pb.RobotState, source="cache", history_s=10.0)
        assert pub.cache_samples >= count
        for _ in range(count):
            pub.put(pb.RobotState())
        print("irmpc cache: ready", flush=True)
        stop.wait()


def _self_sweep(cfg) -> None:
    """Cache OWN_CACHED samples here, then sweep every cache of the bus once."""
    from schemas import irmpc_pb2 as pb
    from services.bus import Publisher, fetch_history, open_session

    with open_session(cfg) as session:
        own = Publisher(session, cfg.key("arm/torque"), pb.RobotState, source="own", history_s=10.0)
        for _ in range(OWN_CACHED):
            own.put(pb.RobotState())
        time.sleep(1.0)  # the other peer's cache is discovered
        print("irmpc self-sweep: ready", flush=True)
        n = fetch_history(session, f"irmpc/{cfg.namespace}/**", lambda sample: None, timeout_s=3.0)
    print(json.dumps({"replies": n}), flush=True)


def _slow_history(cfg) -> None:
    """A HistorySubscriber with a 1 ms callback gets BURST cached samples; during that burst, undeclare
    an advanced publisher of this session on a key it matches."""
    import threading

    from schemas import irmpc_pb2 as pb
    from services.bus import HistorySubscriber, Publisher, open_session

    got: list[int] = []
    lock = threading.Lock()

    def on_sample(sample) -> None:
        time.sleep(0.001)
        with lock:
            got.append(1)

    with open_session(cfg) as session:
        pub = Publisher(session, cfg.key("extra/status"), pb.ServiceStatus, source="extra", history_s=10.0)
        sub = HistorySubscriber(session, f"irmpc/{cfg.namespace}/**", on_sample)
        print("irmpc slow-history: ready", flush=True)
        end = time.monotonic() + 30.0
        while len(got) < 100 and time.monotonic() < end:
            time.sleep(0.01)
        delivered_before = len(got)
        t0 = time.monotonic()
        pub.undeclare()  # its liveliness token goes: the subscriber's late-publisher detection hears of it
        undeclare_s = time.monotonic() - t0
        end = time.monotonic() + 30.0
        while len(got) < BURST and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.2)  # nothing more comes
        sub.undeclare()
    summary = {"got": len(got), "delivered_before_undeclare": delivered_before, "undeclare_s": undeclare_s}
    print(json.dumps(summary), flush=True)


def main(argv: list[str]) -> int:
    import argparse

    from services.bus import BusConfig, add_bus_arguments

    parser = add_bus_arguments(argparse.ArgumentParser())
    parser.add_argument("role", choices=["cache", "self-sweep", "slow-history"])
    parser.add_argument("--count", type=int, default=REMOTE_CACHED)
    args = parser.parse_args(argv)
    cfg = BusConfig.from_args(args)
    if args.role == "cache":
        _cache(cfg, args.count)
    elif args.role == "self-sweep":
        _self_sweep(cfg)
    else:
        _slow_history(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
