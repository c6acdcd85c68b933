"""Real processes on loopback: a router, a talker and an answerer exchange every message type;
liveliness shows a SIGKILLed publisher gone within 1 s; bad input is counted, logged once, dropped."""

import json
import queue
import re
import time

import pytest
import zenoh

from schemas import codec, registry
from schemas import irmpc_pb2 as pb
from schemas.examples import example, example_topics
from services.bus import (
    BadInput,
    BusConfig,
    BusError,
    Publisher,
    alive_key,
    alive_now,
    open_session,
    query,
    subscribe,
    watch_alive,
)
from tests.procs import free_port, loopback, router, start, unique_namespace


def _wait_matching(session, key: str, timeout_s: float = 10.0) -> zenoh.Publisher:
    # blocking: a loaded machine's full queue waits rather than drops what the test counts
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    end = time.monotonic() + timeout_s
    while not pub.matching_status.matching:
        assert time.monotonic() < end, f"no subscriber on {key}"
        time.sleep(0.01)
    return pub


def test_router_and_two_processes_exchange_every_message_type(tmp_path):
    summary_path = tmp_path / "answerer.json"
    with router() as bus:
        with open_session(bus.config()) as session:
            copies: queue.Queue = queue.Queue()
            subscribe(session, f"irmpc/{bus.namespace}/irm/answer", lambda key, msg: copies.put(msg))
            with start(
                [
                    "services.bus.probe",
                    "answer",
                    "--name",
                    "answerer",
                    "--out",
                    str(summary_path),
                    *bus.client_args(),
                ],
                ready="irmpc answerer: ready",
            ) as answerer:
                # the talker is a peer that reaches the answerer through the router
                with start(["services.bus.probe", "talk", "--name", "talker", *bus.peer_args()]) as talker:
                    assert talker.wait(60) == 0, talker.output()
                    talk = talker.json_out()
                copy = copies.get(timeout=10)
                while copy.header.source != "answerer":  # the talker's own irm/answer comes too
                    copy = copies.get(timeout=10)
                assert answerer.stop() == 0, answerer.output()
    summary = json.loads(summary_path.read_text())

    assert talk["unmatched"] == [] and talk["query_error"] == ""
    published = [n for n in example_topics() if not registry.topic(n).is_query]
    assert set(talk["published"]) == {registry.key(bus.namespace, n) for n in published}
    for name in published:
        key = registry.key(bus.namespace, name)
        got = summary["received"][key]
        assert got["type"] == registry.topic(name).msg_type.DESCRIPTOR.full_name, name
        assert got["count"] == 1 and got["matches_example"], (name, got)
    assert summary["bad_input"] == {}
    # the query went talker -> router -> answerer and back; its answer was also published
    assert talk["answer"]["querySeq"] == "1" and talk["answer"]["backend"] == "grid"
    assert copy.query_seq == 1


def test_sigkilled_publisher_liveliness_token_vanishes_within_1s():
    with router() as bus, open_session(bus.config()) as session:
        events: queue.Queue = queue.Queue()
        watch_alive(
            session, alive_key(bus.namespace, "*"), lambda k, alive: events.put((k, alive, time.monotonic()))
        )
        victim_key = alive_key(bus.namespace, "victim")
        with start(
            ["services.bus.probe", "session", "--name", "victim", "--duration", "120", "--wait-s", "0",
             *bus.client_args()],
            ready="irmpc victim: ready",
        ) as victim:  # fmt: skip
            end = time.monotonic() + 10
            while True:
                key, alive, _ = events.get(timeout=max(0.1, end - time.monotonic()))
                if key == victim_key and alive:
                    break
            assert victim_key in alive_now(session, alive_key(bus.namespace, "*"))
            t_kill = time.monotonic()
            victim.kill()
            while True:
                key, alive, t_event = events.get(timeout=5)
                if key == victim_key and not alive:
                    break
        assert t_event - t_kill < 1.0, f"token went after {t_event - t_kill:.3f} s"
        assert victim_key not in alive_now(session, alive_key(bus.namespace, "*"))


def test_bad_input_is_counted_logged_once_and_dropped_and_recorded_raw(tmp_path):
    summary_path = tmp_path / "answerer.json"
    mcap_path = tmp_path / "bad.mcap"
    garbage = b"\xff\xff\xff\xff\x01"
    with router() as bus:
        r = bus.namespace
        bad = {
            f"irmpc/{r}/sim/state": (garbage, codec.encoding_for(pb.RobotState)),  # does not decode
            f"irmpc/{r}/arm/torque": codec.encode(example("mpc/cmd_vel")),  # wrong type on the key
            f"irmpc/{r}/foo/bar": codec.encode(example("sim/state")),  # unknown key
            f"irmpc/{r}/mpc/plan": (b"{}", "application/json"),  # not protobuf
        }
        with (
            start(["services.bus.probe", "answer", "--name", "answerer", "--out", str(summary_path),
                   *bus.client_args()], ready="irmpc answerer: ready") as answerer,
            start(["services.registry", "recorder", "--out", str(mcap_path), *bus.client_args()],
                  ready="irmpc recorder: ready") as recorder,
            open_session(bus.config()) as session,
        ):  # fmt: skip
            pubs = []  # kept to the end: a publisher undeclared right after its puts may take them along
            for key, (payload, encoding) in bad.items():
                pubs.append(_wait_matching(session, key))
                for _ in range(3):
                    pubs[-1].put(payload, encoding=zenoh.Encoding(encoding))
            good = Publisher(session, registry.key(r, "sim/state"), pb.RobotState, source="test")
            assert good.wait_matching(10)
            good.put(example("sim/state"))
            # a bad query is answered with an error, and counted; a good one still works
            with pytest.raises(BusError, match="bad request"):
                replies = session.get(registry.key(r, "irm/query"), payload=garbage,
                                      encoding=zenoh.Encoding(codec.encoding_for(pb.IrmQuery)), timeout=5)  # fmt: skip
                errs = [rep.err.payload.to_string() for rep in replies if rep.err is not None]
                raise BusError(errs[0] if errs else "no error reply")
            assert (
                query(session, registry.key(r, "irm/query"), example("irm/query"), timeout_s=5).backend
                == "grid"
            )
            time.sleep(0.3)
            assert answerer.running() and recorder.running()
            assert answerer.stop() == 0
            assert recorder.stop() == 0
    summary = json.loads(summary_path.read_text())
    for key in bad:
        assert summary["bad_input"][key] == 3, (key, summary["bad_input"])
        logged = [
            line for line in answerer.stderr if re.search(f"dropping bad input on {re.escape(key)}:", line)
        ]
        assert len(logged) == 1, (key, answerer.stderr)
    assert summary["bad_input"]["decode@" + registry.key(r, "irm/query")] == 1  # services.bus.validate
    assert "does not decode" in summary["bad_reasons"][f"irmpc/{r}/sim/state"]
    assert "wrong type" in summary["bad_reasons"][f"irmpc/{r}/arm/torque"]
    assert "unknown topic" in summary["bad_reasons"][f"irmpc/{r}/foo/bar"]
    assert "not application/protobuf" in summary["bad_reasons"][f"irmpc/{r}/mpc/plan"]
    assert summary["received"][registry.key(r, "sim/state")]["count"] == 1

    from mcap.reader import make_reader

    raw: dict[str, list[bytes]] = {}
    with open(mcap_path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if "irmpc.rejected" in channel.metadata:
                assert schema is None and channel.message_encoding == "application/octet-stream"
                raw.setdefault(channel.topic, []).append(message.data)
    for key, (payload, _) in bad.items():
        assert raw[key] == [payload] * 3, key


def _lone_peer() -> tuple[BusConfig, str]:
    robot = unique_namespace()
    return BusConfig(mode="peer", listen=[loopback(free_port())], namespace=robot), robot


def test_query_without_queryable_fails_clearly():
    cfg, robot = _lone_peer()
    with open_session(cfg) as session:
        with pytest.raises(BusError, match="no reply within"):
            query(session, registry.key(robot, "irm/query"), example("irm/query"), timeout_s=0.3)
        with pytest.raises(BusError, match="not a queryable"):
            from services.bus import serve

            serve(session, registry.key(robot, "sim/state"), lambda q: q)


def test_subscriber_callback_errors_are_contained():
    cfg, robot = _lone_peer()
    with open_session(cfg) as session:
        bad = BadInput()
        got: queue.Queue = queue.Queue()

        def cb(key, msg):
            got.put(msg.tick)
            raise RuntimeError("boom")

        subscribe(session, registry.key(robot, "sim/state"), cb, bad_input=bad)
        pub = Publisher(session, registry.key(robot, "sim/state"), pb.RobotState)
        pub.put(example("sim/state"))
        pub.put(example("sim/state"))
        assert got.get(timeout=5) == 1 and got.get(timeout=5) == 1
        time.sleep(0.05)
        assert bad.counts() == {registry.key(robot, "sim/state"): 2}
        assert "RuntimeError: boom" in bad.reasons()[registry.key(robot, "sim/state")]
        with pytest.raises(BusError, match="takes irmpc.v1.RobotState"):
            pub.put(example("arm/torque"))
