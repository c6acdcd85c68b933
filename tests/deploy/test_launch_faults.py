"""SIGKILL of the services of a lockstep `linear` run under `irmpc launch` (issue #16): the launcher restarts
each one, and the run still succeeds with the EE error of a healthy run's order (< 5 mm), every state the
sim published is in the recording (sequence numbers checked across the recorder's segments, read as one),
and the sim resumed from its checkpoint.

One launch of one host (router, sim, arm, irm, mpc, recorder; plain TCP on loopback), killed one service
after another, each once the sim has reached a tick seen on the bus (never by a wall-clock sleep), the
next once the restarted one's liveliness token is back. The arm and the router last: while either is
down the lockstep sim does not step without its arm (the router's death takes the arm's token with
every other), and when the arm's token is back the sim sends it the states it owes answers to."""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from contextlib import contextmanager

import pytest
import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import BusConfig, open_session
from services.experiments.metrics import compute_figures
from services.experiments.runner import read_recordings
from services.recorder.core import segments_of
from sim.robot import load_robot
from sim.scenario import load_scenario
from tests.procs import free_port, start, unique_namespace

pytestmark = pytest.mark.slow

ROBOT = load_robot()
DURATION_S = 30.0
# (service, the sim tick at which it is killed). The arm: the lockstep sim does not step without it
# (services/sim/clock.py, `--arm-outage wait`) and sends the restarted arm the states it owes answers to.
KILLS = (("recorder", 2000), ("irm", 5000), ("mpc", 8000), ("sim", 11000), ("arm", 14000), ("router", 17000))

MANIFEST = """
[deployment]
namespace = "{robot}"
security = "none"
run_dir = "{run_dir}"

[router]
listen = ["tcp/127.0.0.1:{port}"]
connect = ["tcp/127.0.0.1:{port}"]

[hosts.local]
services = ["router", "sim", "arm", "irm", "mpc", "recorder"]

[services.recorder]
args = ["--out", "run.mcap"]

[services.sim]
args = [
  "--scenario", "linear", "--clock", "lockstep", "--seed", "0", "--duration-s", "{duration}",
  "--base-source", "mpc", "--base-service", "mpc", "--mpc-period-ticks", "50",
  "--torque-delay-ticks", "1", "--wait-for", "arm,recorder,mpc",
  "--start-timeout-s", "300", "--tick-timeout-ms", "120000",
  "--checkpoint", "sim.ckpt.npz", "--resume",
]

[services.arm]
args = ["--scenario", "linear", "--mpc-period-ticks", "50"]

[services.irm]
args = ["--backend", "grid", "--map", "{map}", "--latency-budget-ms", "0"]

[services.mpc]
args = [
  "--scenario", "linear", "--mpc-period-ticks", "50", "--irm-timeout-ms", "800",
  "--horizon-wait-ms", "500", "--wait-for-peers", "arm,irm", "--lockstep-stall-s", "120",
  "--fallback-map", "{map}",
]

[supervise]
restart = "on-failure"
backoff_initial_s = 0.2
backoff_max_s = 2.0
start_timeout_s = 120.0
alive_timeout_s = 10.0
stop_timeout_s = 20.0
"""


class TickWatch:
    """The newest sim tick on the bus, for kills at ticks rather than at wall-clock times."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.tick = -1
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(f"irmpc/{robot}/sim/state", self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = pb.RobotState()
        try:
            msg.ParseFromString(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 (only the sim publishes here)
            return
        with self._cond:
            self.tick = max(self.tick, int(msg.tick))
            self._cond.notify_all()

    def wait_for(self, tick: int, timeout_s: float) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: self.tick >= tick, timeout=timeout_s):
                raise TimeoutError(f"the sim did not reach tick {tick} within {timeout_s} s (at {self.tick})")


def _pid(line: str) -> int:
    return int(re.search(r"pid (\d+)", line).group(1))


@contextmanager
def _output_on_failure(proc):
    try:
        yield
    except BaseException as exc:
        raise AssertionError(
            f"{exc}\n--- launch output (last 150 lines)\n" + "\n".join(proc.stdout[-150:])
        ) from exc


def _line_after(proc, after: int, pattern: str, timeout_s: float) -> tuple[int, str]:
    """(index, line) of the first stdout line matching `pattern` at index `after` or later."""
    rx, end = re.compile(pattern), time.monotonic() + timeout_s
    while time.monotonic() < end:
        out = list(proc.stdout)
        for i in range(after, len(out)):
            if rx.search(out[i]):
                return i, out[i]
        time.sleep(0.05)
    raise TimeoutError(f"no line matching {pattern!r} within {timeout_s} s\n{proc.output()}")


def test_every_service_sigkilled_under_launch_the_run_succeeds_and_nothing_recorded_is_lost(
    tmp_path, small_map_path
):
    robot, port, run_dir = unique_namespace("lf"), free_port(), tmp_path / "run"
    manifest = tmp_path / "m.toml"
    manifest.write_text(
        MANIFEST.format(robot=robot, run_dir=run_dir, port=port, map=small_map_path, duration=DURATION_S)
    )
    bus = BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], namespace=robot)
    with start(
        ["services.cli", "launch", str(manifest), "--host", "local"],
        ready=r"irmpc launch: ready",
        timeout_s=180,
        name="launch",
    ) as launch:
        pids = {name: _pid(launch.wait_line(rf"{name} started pid \d+", 60)) for name, _ in KILLS}
        with open_session(bus) as session, _output_on_failure(launch):
            watch = TickWatch(session, robot)
            for name, tick in KILLS:
                watch.wait_for(tick, timeout_s=300)
                os.kill(pids[name], signal.SIGKILL)
                at, _ = _line_after(launch, 0, rf"{name} exited pid {pids[name]} rc -9", 30)
                at, line = _line_after(launch, at, rf"{name} restarted pid \d+", 60)
                pids[name] = _pid(line)
                _line_after(launch, at, rf"{name} alive liveliness token", 120)
            _line_after(launch, 0, r"sim exited pid \d+ rc 0", 600)  # the scenario's end: not restarted
        rc = launch.stop(signal.SIGTERM, timeout_s=120)
        (tmp_path / "launch.log").write_text(launch.output())  # every child's output, prefixed
        assert rc == 0, launch.output()

    recordings = segments_of(next(run_dir.rglob("run.mcap")))
    assert len(recordings) >= 2, recordings  # the killed recorder's segment and its successor's
    rec, read = read_recordings(recordings, robot)
    states = rec.get("sim/state")
    n_ticks = int(round(DURATION_S * 1000))
    seqs = {int(s.header.seq) for s in states}
    ticks = {int(s.tick) for s in states}
    # nothing lost: every state of the run (a resumed sim publishes the ticks since its checkpoint again,
    # with the same seq numbers) is in one segment or another
    assert ticks == set(range(n_ticks + 1)), sorted(set(range(n_ticks + 1)) - ticks)[:20]
    assert seqs == set(range(len(seqs))), "seq numbers with gaps"
    figures, _ = compute_figures(
        load_scenario("linear"),
        ROBOT,
        states,
        rec.get("mpc/plan"),
        planner="irm-grid",
        seed=0,
        expected_ticks=n_ticks,
        skipped=rec.skipped_by_reason,
        torques=rec.get("arm/torque"),
    )
    print(
        f"launch faults: EE RMS {figures.ee_pos_rms_m * 1e3:.3f} mm, max {figures.ee_pos_max_m * 1e3:.3f} mm, "
        f"success {figures.success}, segments {[p.name for p in read]}, states {len(states)}"
    )
    assert figures.completed and figures.success, figures.no_data_reason
    assert figures.ee_pos_rms_m < 5e-3
