"""Publishers' history (Zenoh advanced pub/sub): a late subscriber gets what it missed, once and in order;
the recorder logs cached samples at their publication time; merged recordings drop what both hold."""

from __future__ import annotations

import threading
import time

import pytest

from schemas import irmpc_pb2 as pb
from services.bus import BadInput, BusConfig, HistorySubscriber, Publisher, open_session, subscribe
from services.bus.errors import BusError
from services.bus.pubsub import DEFAULT_RATE_HZ, MIN_CACHE_SAMPLES, cache_samples, decode_put
from services.experiments.runner import read_recordings
from services.recorder.core import McapRecorder
from tests.procs import free_port, unique_namespace


def test_caches_are_sized_from_the_topic_rate():
    assert cache_samples("irmpc/robot0/sim/state", 5.0) == 5000  # 1 kHz
    assert cache_samples("irmpc/robot0/arm/torque", 2.0) == 2000
    assert cache_samples("irmpc/robot0/mpc/plan", 5.0) == int(DEFAULT_RATE_HZ * 5)
    assert cache_samples("irmpc/robot0/mpc/plan", 0.01) == MIN_CACHE_SAMPLES
    with pytest.raises(BusError):
        BusConfig(history_s=-1.0)


def test_history_s_flag_travels_to_child_processes():
    cfg = BusConfig(mode="peer", connect=["tcp/127.0.0.1:7447"], history_s=2.5)
    assert cfg.to_args()[-2:] == ["--history-s", "2.5"]


class _Inbox:
    def __init__(self) -> None:
        self.seqs: list[int] = []
        self._cond = threading.Condition()

    def add(self, seq: int) -> None:
        with self._cond:
            self.seqs.append(seq)
            self._cond.notify_all()

    def wait(self, n: int, timeout_s: float = 20.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.seqs) >= n, timeout_s), f"{len(self.seqs)} of {n}"


def test_a_late_subscriber_gets_the_cached_samples_once_and_in_order():
    robot = unique_namespace("hist")
    ep = f"tcp/127.0.0.1:{free_port()}"
    pub_cfg = BusConfig(mode="peer", listen=[ep], namespace=robot, history_s=5.0)
    sub_cfg = BusConfig(mode="peer", connect=[ep], namespace=robot, history_s=5.0)
    with open_session(pub_cfg) as pub_session:
        pub = Publisher(pub_session, pub_cfg.key("sim/state"), pb.RobotState, source="sim")
        assert pub.cache_samples == 5000
        for _ in range(300):  # nobody listens yet: only the cache has them
            pub.put(pb.RobotState())
        with open_session(sub_cfg) as sub_session:
            late, live, bad = _Inbox(), _Inbox(), BadInput()

            def on_sample(sample) -> None:
                msg = decode_put(sample, pb.RobotState, bad)
                if msg is not None:
                    late.add(msg.header.seq)

            hist = HistorySubscriber(sub_session, sub_cfg.key("sim/state"), on_sample)
            plain = subscribe(sub_session, sub_cfg.key("sim/state"), lambda k, m: live.add(m.header.seq))
            late.wait(300)
            assert pub.wait_matching(10)
            time.sleep(0.3)  # the plain subscriber's declaration reaches the publisher
            for _ in range(200):
                pub.put(pb.RobotState())
            late.wait(500)
            live.wait(1)
            time.sleep(0.2)
            assert late.seqs == list(range(500))  # history, then live: each once, in order
            assert live.seqs and min(live.seqs) >= 300  # a plain subscriber gets live samples only
            assert hist.misses.total() == 0
            hist.undeclare()
            plain.undeclare()
        pub.undeclare()


def test_plain_publisher_without_history():
    robot = unique_namespace("nohist")
    cfg = BusConfig(mode="peer", listen=[f"tcp/127.0.0.1:{free_port()}"], namespace=robot)
    with open_session(cfg) as session:
        pub = Publisher(session, cfg.key("sim/state"), pb.RobotState, source="sim", history_s=0)
        assert pub.cache_samples == 0 and not pub.matching()
        pub.put(pb.RobotState())
        pub.undeclare()


def _state(source: str, wall_ns: int) -> pb.RobotState:
    msg = pb.RobotState()
    msg.header.source = source
    msg.header.wall_time_ns = wall_ns
    return msg


def test_cached_samples_are_logged_at_their_publication_time(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "r.mcap"
    t0 = time.time_ns()
    with McapRecorder(path) as rec:
        rec.history_from_ns = t0
        old = _state("sim", t0 - 2_000_000_000)
        old.header.seq = 7
        new = _state("sim", t0 + 1000)
        new.header.seq = 8
        late = _state("sim", t0 + 10_000)
        late.header.seq = 9
        rec.write("irmpc/robot0/sim/state", new.SerializeToString(), "application/protobuf", t0 + 5000)
        rec.write("irmpc/robot0/sim/state", old.SerializeToString(), "application/protobuf", t0 + 6000)
        # fetched again after a gap, 2 s after it was sent (published after the recorder subscribed)
        rec.write("irmpc/robot0/sim/state", late.SerializeToString(), "application/protobuf", t0 + 2 * 10**9)
        # live ones came first (seq 11 at t0+100 us), the gap's seq 10 came 1 ms later, fetched again
        gap, after = _state("sim", t0 + 50_000), _state("sim", t0 + 60_000)
        gap.header.seq, after.header.seq = 10, 11
        rec.write("irmpc/robot0/sim/state", after.SerializeToString(), "application/protobuf", t0 + 100_000)
        rec.write("irmpc/robot0/sim/state", gap.SerializeToString(), "application/protobuf", t0 + 1_100_000)
        assert rec.counts.from_history == 3
    with open(path, "rb") as f:
        rows = [(m.sequence, m.log_time) for _, _, m in make_reader(f).iter_messages(log_time_order=True)]
    # sorted by log time: each cached one where it was published
    assert rows == [
        (7, t0 - 2_000_000_000),
        (8, t0 + 5000),
        (9, t0 + 10_000),
        (10, t0 + 50_000),
        (11, t0 + 100_000),
    ]


def test_merged_recordings_keep_each_publication_once(tmp_path):
    t0 = 1_700_000_000_000_000_000
    key = "irmpc/robot0/sim/state"

    def write(path, items):
        with McapRecorder(path) as rec:
            for i, (seq, wall) in enumerate(items):
                m = _state("sim", wall)
                m.header.seq = seq
                rec.write(key, m.SerializeToString(), "application/protobuf", t0 + i)

    first = [(s, t0 + s) for s in range(10)]
    # the restarted recorder got seq 5..9 again from the cache, then 10..14 live; then the sim restarted
    # (seq from 0 again, later wall times): those are new publications, not duplicates
    second = [(s, t0 + s) for s in range(5, 15)] + [(s, t0 + 10_000 + s) for s in range(3)]
    write(tmp_path / "a.mcap", first)
    write(tmp_path / "b.mcap", second)
    counts: dict[str, int] = {}
    rec, _ = read_recordings([tmp_path / "a.mcap", tmp_path / "b.mcap"], "robot0", counts)
    seqs = [m.header.seq for m in rec.get("sim/state")]
    assert seqs == [*range(15), 0, 1, 2]
    assert counts == {"duplicates": 5}


def test_history_s_flag_and_miss_counter():
    import argparse
    from types import SimpleNamespace

    from services.bus import MissCounter, add_bus_arguments

    args = add_bus_arguments(argparse.ArgumentParser()).parse_args(["--history-s", "0"])
    assert BusConfig.from_args(args).history_s == 0.0
    args = add_bus_arguments(argparse.ArgumentParser()).parse_args([])
    assert BusConfig.from_args(args).history_s is None  # the process default ($IRMPC_HISTORY_S or 10 s)
    misses = MissCounter()
    src = SimpleNamespace(zid="z1", eid=3)
    misses(SimpleNamespace(source=src, nb=4))
    misses(SimpleNamespace(source=src, nb=2))
    assert misses.counts() == {"z1/3": 6} and misses.total() == 6


def test_a_history_sweep_fills_in_only_what_the_file_lacks(tmp_path):
    t0 = time.time_ns()
    key = "irmpc/robot0/sim/state"
    with McapRecorder(tmp_path / "s.mcap") as rec:
        rec.history_from_ns = t0
        msgs = []
        for seq, wall in (
            (1, t0 - 3000),
            (2, t0 - 2000),
            (3, t0 + 1000),
            (4, t0 + 10 * 10**9),
            (5, t0 + 2000),
        ):
            m = _state("sim", wall)
            m.header.seq = seq
            msgs.append(m.SerializeToString())
        rec.write(key, msgs[0], "application/protobuf", t0 + 1)  # the subscription's history had seq 1
        assert not rec.write_cached(key, msgs[1], "application/protobuf", t0 + 2)  # none newer came yet
        rec.write(key, msgs[4], "application/protobuf", t0 + 2100)  # seq 5, live
        assert not rec.write_cached(key, msgs[0], "application/protobuf", t0 + 2)  # already there
        assert rec.write_cached(key, msgs[1], "application/protobuf", t0 + 3)  # missed: filled in
        assert rec.write_cached(key, msgs[2], "application/protobuf", t0 + 4)  # lost at the seam: too
        assert not rec.write_cached(key, msgs[3], "application/protobuf", t0 + 5)  # live-era: not a sweep's
        assert rec.counts.swept == 2 and rec.counts.history_duplicates == 1
        assert rec.counts.good == {key: 4}
