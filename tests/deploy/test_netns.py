"""Three hosts on one machine, in network namespaces this test makes (and always removes): the router in
`ops`, a publisher in `robot` (CN sim) and a subscriber in `planner` (CN mpc), all over TLS + ACL.

The planner's link gets 20 % loss and 5 ms delay each way: the states still flow (counted). Then the link
is cut (silently: every packet dropped): the planner's session expires after its lease and it says so;
when the link returns it reconnects, its token comes back and the states flow again. The figures (rates,
frames dropped, reconnection time) are printed; no assertion is on a duration.
"""

import time

import pytest

from services.deploy.zenoh_config import client_config, router_config, write_config
from tests.deploy import netns
from tests.procs import unique_namespace

PORT = 7447  # every namespace has its own stack: no collision with anything outside


def _count(proc, prefix: str) -> int:
    """The last `received N` / `published N` count printed."""
    for line in reversed(list(proc.stdout)):
        if line.startswith(prefix + " "):
            return int(line.split()[1])
    return 0


def _wait_count(proc, prefix: str, n: int, timeout_s: float) -> float:
    t0 = time.monotonic()
    while _count(proc, prefix) < n:
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(
                f"{proc.name}: {prefix} {_count(proc, prefix)} < {n} after {timeout_s} s\n{proc.output()}"
            )
        if not proc.running():
            raise RuntimeError(f"{proc.name} exited\n{proc.output()}")
        time.sleep(0.05)
    return time.monotonic() - t0


def _wait_nth(proc, line: str, n: int, timeout_s: float) -> None:
    t0 = time.monotonic()
    while sum(1 for x in list(proc.stdout) if x == line) < n:
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"{proc.name}: {line!r} not seen {n} times in {timeout_s} s\n{proc.output()}")
        time.sleep(0.05)


@pytest.fixture
def netns_ok():
    netns.require()  # skips, with the reason printed, before anything is made


@pytest.fixture
def three_hosts(netns_ok, certs, tmp_path):
    robot = unique_namespace("ns")
    endpoint = f"tls/{netns.ROUTER_ADDRESS}:{PORT}"
    router_cfg = write_config(
        router_config([f"tls/0.0.0.0:{PORT}"], certs, namespace=robot), tmp_path / "router.json5"
    )
    cfg = {
        n: write_config(client_config(n, [endpoint], certs), tmp_path / f"{n}.json5") for n in ("sim", "mpc")
    }

    def flags(name: str) -> list[str]:
        return ["--config", str(cfg[name]), "--mode", "client", "--namespace", robot]

    with netns.Network(("robot", "planner"), impairable=("planner",)) as net:
        with net.start(
            "ops",
            ["services.cli", "service", "router", "--config", str(router_cfg), "--namespace", robot],
            ready="irmpc router: ready",
        ):
            with net.start(
                "planner",
                ["tests.deploy.participant", "sub", "--name", "mpc", "--every", "50", *flags("mpc")],
                ready="irmpc mpc: ready",
            ) as sub:
                with net.start(
                    "robot",
                    [
                        "tests.deploy.participant",
                        "pub",
                        "--name",
                        "sim",
                        "--hz",
                        "200",
                        "--every",
                        "50",
                        *flags("sim"),
                    ],
                    ready="irmpc sim: ready",
                ) as pub:
                    yield net, pub, sub


def test_pubsub_through_the_router_survives_loss_delay_and_a_cut(three_hosts):
    net, pub, sub = three_hosts
    figures: dict[str, object] = {"backend": net.backend}
    figures["clean_s_per_400"] = round(_wait_count(sub, "received", 400, 60), 2)

    net.impair("planner", delay_ms=5, loss=0.2)
    before = _count(sub, "received")
    figures["impaired_s_per_400"] = round(_wait_count(sub, "received", before + 400, 120), 2)
    stats = net.relay_stats("planner")
    if stats is not None:
        figures["frames_forwarded_dropped"] = stats
        assert stats["a_to_b"][1] > 0 and stats["b_to_a"][1] > 0, "the loss was not applied"

    net.cut("planner")
    t_cut = time.monotonic()
    sub.wait_line(r"^lost router$", timeout_s=60)  # the planner's lease on the router expired
    figures["planner_noticed_cut_s"] = round(time.monotonic() - t_cut, 2)
    at_cut = _count(sub, "received")

    net.restore("planner")
    t_back = time.monotonic()
    _wait_nth(sub, "alive router", 2, 60)  # a new session
    figures["reconnected_s"] = round(time.monotonic() - t_back, 2)
    _wait_count(sub, "received", at_cut + 200, 120)
    figures["flowing_again_s"] = round(time.monotonic() - t_back, 2)
    _wait_nth(pub, "alive mpc", 2, 60)  # the robot sees the planner's token again
    assert pub.running() and sub.running()
    net.clear("planner")
    print(f"netns figures: {figures}")
