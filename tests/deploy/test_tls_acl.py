"""TLS with mutual authentication and the access-control list, end to end on loopback.

A real router process (`irmpc service router --config router.json5`, rendered by zenoh_config) and client
sessions in this process, each presenting one certificate. A "0 received" is only claimed after a granted
message sent later on the same path has arrived (so the zero is not a matter of waiting too little).
"""

import threading
from collections import Counter

import pytest

from schemas import irmpc_pb2 as pb
from services.bus import BusConfig, BusError, Publisher, open_session, subscribe
from services.deploy.zenoh_config import client_config, router_config, write_config
from tests.procs import free_port, start, unique_namespace


class Inbox:
    """Counts what a session receives on `irmpc/**`, per key, and wakes waiters."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self.sources: Counter[tuple[str, str]] = Counter()
        self._cond = threading.Condition()

    def __call__(self, key: str, msg) -> None:
        with self._cond:
            self.counts[key] += 1
            self.sources[(key, msg.header.source)] += 1
            self._cond.notify_all()

    def wait(self, key: str, n: int, timeout_s: float = 15.0) -> None:
        with self._cond:
            ok = self._cond.wait_for(lambda: self.counts[key] >= n, timeout_s)
        assert ok, f"only {self.counts[key]} of {n} on {key} within {timeout_s} s; got {dict(self.counts)}"


@pytest.fixture(scope="module")
def bus(certs, tmp_path_factory):
    """A TLS + ACL router on a free loopback port; yields a function: participant -> BusConfig."""
    d = tmp_path_factory.mktemp("tls")
    robot = unique_namespace("acl")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_path = write_config(router_config([endpoint], certs, namespace=robot), d / "router.json5")

    def config(name: str) -> BusConfig:
        path = d / f"{name}.json5"
        if not path.exists():
            write_config(client_config(name, [endpoint], certs, connect_timeout_ms=3000), path)
        return BusConfig(mode="client", config_file=path, namespace=robot)

    with start(
        ["services.cli", "service", "router", "--config", str(router_path), "--namespace", robot],
        ready="irmpc router: ready",
        name="router",
    ):
        yield config


def _key(cfg: BusConfig, topic: str) -> str:
    return cfg.key(topic)


def test_granted_publishers_reach_the_recorder_and_the_sim(bus):
    rec_cfg = bus("recorder")
    with open_session(rec_cfg) as rec, open_session(bus("sim")) as sim, open_session(bus("arm")) as arm:
        with open_session(bus("mpc")) as mpc:
            rec_in, sim_in = Inbox(), Inbox()
            subscribe(rec, "irmpc/**", rec_in)
            subscribe(sim, _key(rec_cfg, "arm/torque"), sim_in)
            subscribe(sim, _key(rec_cfg, "mpc/cmd_vel"), sim_in)
            torque = Publisher(arm, _key(rec_cfg, "arm/torque"), pb.ArmTorque, source="arm")
            cmd = Publisher(mpc, _key(rec_cfg, "mpc/cmd_vel"), pb.BaseCmd, source="mpc")
            assert torque.wait_matching(10) and cmd.wait_matching(10)
            for _ in range(50):
                torque.put(pb.ArmTorque())
                cmd.put(pb.BaseCmd())
            for inbox in (rec_in, sim_in):
                inbox.wait(_key(rec_cfg, "arm/torque"), 50)
                inbox.wait(_key(rec_cfg, "mpc/cmd_vel"), 50)


def test_a_certificate_of_another_ca_cannot_connect(bus):
    with pytest.raises(BusError, match="cannot open a Zenoh client session"):
        open_session(bus("intruder"))


def test_a_valid_certificate_without_the_grant_gets_zero_commands_accepted(bus):
    cfg = bus("recorder")
    with open_session(cfg) as rec, open_session(bus("sim")) as sim, open_session(bus("irm")) as irm:
        with open_session(bus("arm")) as arm:
            rec_in, sim_in = Inbox(), Inbox()
            subscribe(rec, "irmpc/**", rec_in)
            subscribe(sim, _key(cfg, "arm/torque"), sim_in)
            subscribe(sim, _key(cfg, "mpc/cmd_vel"), sim_in)
            # irm holds a valid certificate but no grant on commands: it sends (it sees the subscribers,
            # so its publishers match), the router drops every one.
            fake_torque = Publisher(irm, _key(cfg, "arm/torque"), pb.ArmTorque, source="irm")
            fake_cmd = Publisher(arm, _key(cfg, "mpc/cmd_vel"), pb.BaseCmd, source="arm")
            assert fake_torque.wait_matching(10) and fake_cmd.wait_matching(10)
            for _ in range(50):
                fake_torque.put(pb.ArmTorque())
                fake_cmd.put(pb.BaseCmd())
            # Then a granted message from each, on the same sessions: once it is in, the others had their chance.
            Publisher(irm, _key(cfg, "irm/status"), pb.ServiceStatus, source="irm").put(pb.ServiceStatus())
            Publisher(arm, _key(cfg, "arm/torque"), pb.ArmTorque, source="arm").put(pb.ArmTorque())
            rec_in.wait(_key(cfg, "irm/status"), 1)
            for inbox in (rec_in, sim_in):
                inbox.wait(_key(cfg, "arm/torque"), 1)
                assert inbox.sources[(_key(cfg, "arm/torque"), "irm")] == 0
                assert inbox.counts[_key(cfg, "mpc/cmd_vel")] == 0


def test_a_certificate_without_grants_can_neither_read_nor_command(bus):
    cfg = bus("recorder")
    with open_session(cfg) as rec, open_session(bus("arm")) as arm:
        with open_session(bus("guest")) as guest_reader, open_session(bus("guest")) as guest_writer:
            rec_in, guest_in = Inbox(), Inbox()
            subscribe(rec, "irmpc/**", rec_in)
            subscribe(guest_reader, "irmpc/**", guest_in)
            subscribe(guest_reader, _key(cfg, "arm/torque"), guest_in)
            torque = Publisher(arm, _key(cfg, "arm/torque"), pb.ArmTorque, source="arm")
            assert torque.wait_matching(10)
            for _ in range(50):
                guest_writer.put(
                    _key(cfg, "mpc/cmd_vel"), pb.BaseCmd(header=pb.Header(source="guest")).SerializeToString()
                )
            for _ in range(50):
                torque.put(pb.ArmTorque())
            rec_in.wait(_key(cfg, "arm/torque"), 50)
            # A second round: had the router queued any of the first to the guest, it would be in by now.
            for _ in range(50):
                torque.put(pb.ArmTorque())
            rec_in.wait(_key(cfg, "arm/torque"), 100)
            assert rec_in.counts[_key(cfg, "mpc/cmd_vel")] == 0
            assert sum(guest_in.counts.values()) == 0


def test_a_late_recorder_gets_the_publishers_history_through_the_acl(bus):
    """The ACL grants each role its own caches and the recorder their history: a recorder that joins after
    300 states were published still gets all 300 from the sim's cache, then the live ones, each once."""
    import time

    from services.bus import BadInput, HistorySubscriber, decode_put

    sim_cfg = bus("sim")
    sim_cfg = BusConfig(
        mode="client", config_file=sim_cfg.config_file, namespace=sim_cfg.namespace, history_s=5.0
    )
    with open_session(sim_cfg) as sim:
        pub = Publisher(sim, sim_cfg.key("sim/state"), pb.RobotState, source="sim")
        for _ in range(300):
            pub.put(pb.RobotState())
        with open_session(bus("recorder")) as rec:
            seqs: list[int] = []
            lock = threading.Lock()
            bad = BadInput()

            def on_sample(sample) -> None:
                msg = decode_put(sample, pb.RobotState, bad)
                if msg is not None and str(sample.key_expr) == sim_cfg.key("sim/state"):
                    with lock:
                        seqs.append(msg.header.seq)

            sub = HistorySubscriber(rec, "irmpc/**", on_sample)
            end = time.monotonic() + 15.0
            while time.monotonic() < end and len(seqs) < 300:
                time.sleep(0.05)
            from_history = len(seqs)
            assert pub.wait_matching(5)
            for _ in range(100):
                pub.put(pb.RobotState())
            end = time.monotonic() + 15.0
            while time.monotonic() < end and len(seqs) < 400:
                time.sleep(0.05)
            sub.undeclare()
    print(f"late recorder through TLS + ACL: {from_history} of 300 from history, {len(seqs)} of 400 in all")
    assert from_history == 300
    assert sorted(seqs) == list(range(400))
