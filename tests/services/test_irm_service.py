"""The IRM service as a process on a real Zenoh bus (loopback router, multicast off): answers, the copy
published for the recorder, a live backend swap with no gap in answers, and bad input of every kind."""

import subprocess
import sys
import threading
import time

import pytest
import torch

from irm_model.grid import GridMap
from irm_model.learned import save_weights
from irm_model.network import IrmNet, NetConfig
from irm_model.sampling import build_grid
from irm_model.storage import save_grid
from schemas import irmpc_pb2 as pb
from services.bus import BusError, Publisher, open_session, query, subscribe
from sim.robot import load_robot
from tests.maps import tiny_build_config
from tests.procs import router, start

ROBOT = load_robot()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


READY = "irmpc irm: ready"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("irm_service")
    torch.manual_seed(0)
    cfg = tiny_build_config(200_000)
    grid_map = GridMap.from_build(build_grid(cfg), ROBOT.model_hash)
    save_grid(grid_map, d / "grid.npz")
    net = IrmNet(NetConfig(hidden=16, depth=1, n_freqs=2))
    with torch.no_grad():
        net.mlp[-1].bias.fill_(2.0)
    save_weights(net, d / "learned.safetensors", robot_hash=ROBOT.model_hash)
    save_weights(net, d / "other_robot.safetensors", robot_hash="abcdefabcdefabcd")
    (d / "corrupt.safetensors").write_bytes(b"definitely not safetensors")
    return d


def irm_service(bus, files, *extra):
    return start(
        [
            "services.registry",
            "irm",
            *bus.client_args(),
            "--map",
            str(files / "grid.npz"),
            "--status-period-s",
            "0.2",
            *extra,
        ],
        ready=READY,
        name="irm",
        timeout_s=60,
    )


def make_query(seq: int, K: int = 10, nan: bool = False, robot_hash: str = ROBOT.model_hash) -> pb.IrmQuery:
    q = pb.IrmQuery(robot_hash=robot_hash, sigma_m=0.3, want_map=seq % 5 == 0, map_radius_m=0.4)
    q.header.seq, q.header.sim_time_ns = seq, seq * 100_000_000
    for k in range(K):
        q.T_world_ee.add(x=0.8 + 0.02 * k + 0.01 * seq, y=0.1, z=0.6, qw=0.0, qx=1.0, qy=0.0, qz=0.0)
        q.base_x.append(0.02 * k + 0.01 * seq)
        q.base_y.append(0.0)
        q.base_yaw.append(0.0)
    if nan:
        q.base_y[3] = float("nan")
    return q


class Recorder:
    """Collects what the service publishes: answers and status messages."""

    def __init__(self, session, bus) -> None:
        self.answers: list[pb.IrmAnswer] = []
        self.status: list[pb.ServiceStatus] = []
        self.grids = 0
        self.cond = threading.Condition()
        cfg = bus.config()
        self.subs = [
            subscribe(session, cfg.key("irm/answer"), self._on(self.answers)),
            subscribe(session, cfg.key("irm/status"), self._on(self.status)),
            subscribe(session, cfg.key("irm/grid"), lambda k, m: self._count_grid()),
        ]

    def _count_grid(self) -> None:
        self.grids += 1

    def _on(self, sink):
        def cb(key, msg):
            with self.cond:
                sink.append(msg)
                self.cond.notify_all()

        return cb

    def wait_status(self, pred, timeout_s: float = 10.0) -> pb.ServiceStatus:
        end = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for st in reversed(self.status):
                    if pred(st):
                        return st
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no matching status; last: {[s.detail for s in self.status[-3:]]}")
                self.cond.wait(left)


def test_live_backend_swap_answers_every_query(files):
    slack = ("--latency-budget-ms", "2000")  # no load reaches it: this test is about the swap
    with (
        router() as bus,
        irm_service(bus, files, "--weights", str(files / "learned.safetensors"), *slack) as proc,
    ):
        cfg = bus.config()
        with open_session(cfg) as session:
            rec = Recorder(session, bus)
            rec.wait_status(lambda s: "backend=learned" in s.detail and s.state == "running")
            switch_pub = Publisher(session, cfg.key("irm/backend"), pb.BackendSwitch, source="test")
            log: list[tuple[float, str, str]] = []  # (t, backend, status) per query, in order
            errors: list[str] = []
            stop = threading.Event()

            def mpc_loop() -> None:  # a 20 Hz client: twice the rate of a 10 Hz MPC
                seq = 0
                while not stop.is_set():
                    try:
                        ans = query(session, cfg.key("irm/query"), make_query(seq), timeout_s=2.0)
                        log.append((time.monotonic(), ans.backend, ans.status))
                        assert ans.query_seq == seq and len(ans.score) == 10
                    except (BusError, AssertionError) as exc:
                        errors.append(f"query {seq}: {exc}")
                    seq += 1
                    stop.wait(0.05)

            t = threading.Thread(target=mpc_loop)
            t.start()
            try:
                while len(log) < 5:
                    time.sleep(0.02)
                switched = {}
                for name in ("grid", "learned"):
                    t_switch = time.monotonic()
                    if name == "grid":  # as a user would: `irmpc irm switch grid` (waits for the status)
                        out = subprocess.run(
                            [
                                sys.executable,
                                "-m",
                                "services.cli",
                                "irm",
                                "switch",
                                "grid",
                                *bus.client_args(),
                            ],
                            capture_output=True,
                            text=True,
                            timeout=60,
                        )
                        assert out.returncode == 0, out.stderr
                        assert "backend=grid requested=grid" in out.stdout
                        t_switch = None  # the switch went out inside the command: not timed
                    else:
                        switch_pub.put(pb.BackendSwitch(backend=name))
                    rec.wait_status(lambda s, n=name: f"backend={n} requested={n}" in s.detail)
                    n_at_status = len(log)
                    while len(log) < n_at_status + 5:
                        time.sleep(0.02)
                    switched[name] = (t_switch, n_at_status)
            finally:
                stop.set()
                t.join(timeout=10)
            assert errors == []
            backends = [b for _, b, _ in log]
            # learned, then grid, then learned again: one change per switch, none back and forth
            changes = [i for i in range(1, len(backends)) if backends[i] != backends[i - 1]]
            assert [backends[0], *[backends[i] for i in changes]] == ["learned", "grid", "learned"]
            for name, (t_switch, n_at_status) in switched.items():
                # once the service says it switched, every answer comes from the new backend
                assert set(backends[n_at_status : n_at_status + 5]) == {name}
                if t_switch is not None:
                    first = next(tb for tb, b, _ in log if tb > t_switch and b == name)
                    print(
                        f"switch to {name}: first answer from it {1e3 * (first - t_switch):.1f} ms after it"
                    )
            assert all(s == "ok" for _, _, s in log)
            # every reply was also published for the recorder, with its backend
            time.sleep(0.3)
            assert len(rec.answers) >= len(log)
            assert [a.backend for a in rec.answers[: len(log)]] == backends
            assert rec.grids > 0  # the map slices went out as Foxglove grids
            st = rec.status[-1]
            assert st.counters["answers/grid"] >= 5 and st.counters["answers/learned"] >= 10
        assert proc.stop() == 0


@pytest.mark.parametrize(
    ("weights", "why"),
    [
        ("corrupt.safetensors", "corrupt"),
        ("other_robot.safetensors", "robot model 'abcdefabcdefabcd'"),
        ("missing.safetensors", "not found"),
    ],
)
def test_bad_weights_start_on_the_grid_and_say_why(files, weights, why):
    with router() as bus, irm_service(bus, files, "--weights", str(files / weights)) as proc:
        cfg = bus.config()
        with open_session(cfg) as session:
            rec = Recorder(session, bus)
            st = rec.wait_status(lambda s: "backend=grid requested=learned" in s.detail)
            assert st.state == "degraded" and why in st.detail
            ans = query(session, cfg.key("irm/query"), make_query(1), timeout_s=5.0)
            assert ans.backend == "grid" and ans.status == "degraded" and why in ans.fallback_reason
            # a switch to learned cannot load them either: the grid keeps answering
            Publisher(session, cfg.key("irm/backend"), pb.BackendSwitch).put(
                pb.BackendSwitch(backend="learned")
            )
            time.sleep(0.3)
            assert query(session, cfg.key("irm/query"), make_query(2), timeout_s=5.0).backend == "grid"
        assert proc.stop() == 0
    assert why in "\n".join(proc.stderr)  # logged with the reason


def test_bad_queries_and_messages_do_not_stop_the_service(files):
    with router() as bus, irm_service(bus, files, "--weights", str(files / "learned.safetensors")) as proc:
        cfg = bus.config()
        with open_session(cfg) as session:
            rec = Recorder(session, bus)
            rec.wait_status(lambda s: s.state == "running")
            key = cfg.key("irm/query")
            ans = query(session, key, make_query(1, nan=True), timeout_s=5.0)
            assert (
                ans.status == "error" and "non-finite" in ans.fallback_reason and "[3]" in ans.fallback_reason
            )
            assert len(ans.score) == 0
            ans = query(session, key, make_query(2, robot_hash="0000000000000000"), timeout_s=5.0)
            assert ans.status == "error" and "robot model 0000000000000000" in ans.fallback_reason
            # garbage bytes on the queryable: an error reply, counted as bad input
            replies = list(session.get(key, payload=b"\xff\xfe garbage", timeout=5.0))
            assert replies and replies[0].err is not None
            # garbage and an unknown backend on irm/backend: dropped / refused, learned keeps answering
            session.put(cfg.key("irm/backend"), b"\x0a\xff\xff")
            Publisher(session, cfg.key("irm/backend"), pb.BackendSwitch).put(
                pb.BackendSwitch(backend="magic")
            )
            st = rec.wait_status(lambda s: "refused" in s.detail)
            assert "valid: learned, grid" in st.detail
            ans = query(session, key, make_query(3), timeout_s=5.0)
            assert ans.backend == "learned" and ans.status == "ok" and len(ans.score) == 10
            st = rec.wait_status(lambda s: s.counters.get("errors", 0) >= 2)
            assert any(k.startswith("bad_input/") for k in st.counters)
        assert proc.stop() == 0


def test_no_backend_at_all_is_a_clear_error(tmp_path):
    with router() as bus:
        with start(
            [
                "services.registry",
                "irm",
                *bus.client_args(),
                "--map",
                str(tmp_path / "nomap.npz"),
                "--weights",
                str(tmp_path / "now.safetensors"),
            ],
            name="irm",
        ) as proc:
            rc = proc.wait(60)
    assert rc != 0
    err = "\n".join(proc.stderr)
    assert "no IRM backend can answer" in err and "irmpc irm build" in err and "irmpc irm train" in err
