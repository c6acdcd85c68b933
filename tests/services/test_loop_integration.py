"""sim, arm and recorder as separate processes on a real Zenoh bus (peer, loopback), lockstep at 1 kHz:
the paper's linear path, bit-for-bit repeatability, and a SIGKILLed arm."""

import signal
import threading
import time

import numpy as np
import pytest
import zenoh

from schemas import irmpc_pb2 as pb
from services.arm.closed_loop import run_closed_loop, tracking_error
from services.bus import open_session
from sim.physics import SimState
from sim.scenario import load_scenario
from tests.procs import start
from tests.services.loop_procs import arm_cmd, loop, peer_bus, recorder_cmd, sim_cmd, states


def _as_sim_state(m: pb.RobotState) -> SimState:
    T = m.T_world_ee
    return SimState(
        m.tick, m.header.sim_time_ns, np.array([m.base_x, m.base_y, m.base_yaw]), np.zeros(3), m.base_v,
        m.base_omega, np.array(m.q), np.array(m.qd), np.array(m.tau), np.array([T.x, T.y, T.z]),
        np.array([T.qw, T.qx, T.qy, T.qz]), m.arm_holding, m.base_holding, m.rejected_commands,
    )  # fmt: skip


def _errors(scenario, msgs):
    errs = np.array([tracking_error(scenario, _as_sim_state(m)) for m in msgs])
    return errs[:, 0], errs[:, 1]


@pytest.mark.slow
def test_linear_path_over_zenoh_tracks_within_a_millimetre(tmp_path):
    """The whole linear path (35 s of sim time): RMS < 1 mm, max < 3 mm, orientation RMS < 0.01 rad,
    and the first 2 s equal the pure-core loop bit for bit."""
    sc = load_scenario("linear")
    bus, out = peer_bus(), tmp_path / "linear.mcap"
    # a generous per-tick wait: a loaded CI machine may stall the arm > 50 ms, which is not a lockstep fault
    with loop(bus, out, ("--tick-timeout-ms", "5000")) as (sim, arm, rec):
        assert sim.wait(240) == 0
        summary = sim.json_out()
        rec.stop()
    msgs = states(out, bus)
    assert [m.tick for m in msgs] == list(range(35001))
    pos, rot = _errors(sc, msgs)
    rms, mx, rot_rms = float(np.sqrt(np.mean(pos**2))), float(pos.max()), float(np.sqrt(np.mean(rot**2)))
    print(
        f"linear over Zenoh: EE error RMS {rms * 1e3:.4f} mm, max {mx * 1e3:.4f} mm, orientation RMS "
        f"{rot_rms:.2e} rad; {summary['ticks_per_s']:.0f} lockstep ticks/s"
    )
    assert rms < 1e-3 and mx < 3e-3 and rot_rms < 0.01
    assert not any(m.arm_holding for m in msgs[1:]) and summary["counters"]["lockstep_timeouts"] == 0
    travelled = msgs[-1].base_x - msgs[0].base_x
    assert travelled == pytest.approx(3.0, abs=0.01)  # the path is longer than the arm's reach
    pure = run_closed_loop(sc, duration_s=2.0)
    np.testing.assert_array_equal(pos[:2000], pure.pos_err_m)


def _stream(path, bus):
    out = []
    for m in states(path, bus):
        m.header.wall_time_ns = 0  # the only fields that are the wall clock's
        m.header.run_id = 0  # the sim's start time
        out.append(m.SerializeToString())
    return out


@pytest.mark.slow
def test_two_lockstep_runs_with_one_seed_give_identical_state_streams(tmp_path):
    runs = []
    for i in range(2):
        bus, out = peer_bus(), tmp_path / f"run{i}.mcap"
        with loop(
            bus,
            out,
            ("--duration-s", "1.5", "--seed", "7", "--q-noise-rad", "0.01", "--tick-timeout-ms", "5000"),
        ) as (
            sim,
            arm,
            rec,
        ):
            assert sim.wait(120) == 0
            rec.stop()
        runs.append(_stream(out, bus))
    assert len(runs[0]) == 1501
    assert runs[0] == runs[1]


class _Watch:
    """This test's own view of the bus: every state and the last torque tick."""

    def __init__(self, session, bus):
        self.lock = threading.Lock()
        self.states: list[pb.RobotState] = []
        self.torque_ticks: list[int] = []
        self.subs = [
            session.declare_subscriber(bus.key("sim/state"), self._on_state),
            session.declare_subscriber(bus.key("arm/torque"), self._on_torque),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        m = pb.RobotState()
        m.ParseFromString(sample.payload.to_bytes())
        with self.lock:
            self.states.append(m)

    def _on_torque(self, sample: zenoh.Sample) -> None:
        m = pb.ArmTorque()
        m.ParseFromString(sample.payload.to_bytes())
        with self.lock:
            self.torque_ticks.append(m.for_tick)

    def tick(self) -> int:
        with self.lock:
            return self.states[-1].tick if self.states else -1

    def wait_tick(self, tick: int, timeout_s: float = 60.0) -> None:
        end = time.monotonic() + timeout_s
        while self.tick() < tick:
            if time.monotonic() > end:
                raise TimeoutError(f"sim did not reach tick {tick} (at {self.tick()})")
            time.sleep(0.01)


@pytest.mark.slow
def test_killed_arm_is_held_within_5_ms_and_a_restarted_arm_resumes_tracking(tmp_path):
    # the watchdog's hold, in lockstep: `--arm-outage hold` (the default, wait, stands the sim instead)
    sc = load_scenario("linear")
    bus, out = peer_bus(), tmp_path / "kill.mcap"
    with open_session(bus.config()) as session:
        watch = _Watch(session, bus)
        with start(
            sim_cmd(bus, "--duration-s", "0", "--wait-for", "arm,recorder", "--arm-outage", "hold"),
            ready="irmpc sim: ready",
            name="sim",
        ) as sim:
            with start(recorder_cmd(bus, out), ready="irmpc recorder: ready", name="recorder") as rec:
                with start(arm_cmd(bus), ready="irmpc arm: ready", name="arm") as arm:
                    watch.wait_tick(2500)
                    arm.popen.send_signal(signal.SIGKILL)
                    arm.popen.wait(10)
                # read the last torque once the sim is 500 ticks on: a torque still in flight to this
                # watcher when the arm died (the sim had it) arrives by then
                watch.wait_tick(watch.tick() + 500)
                with watch.lock:
                    last = max(watch.torque_ticks)
                watch.wait_tick(last + 500)
                assert sim.running() and rec.running()
                with watch.lock:
                    seen = list(watch.states)
                first_hold = next(m.tick for m in seen if m.tick > last and m.arm_holding)
                # the SIGKILL can cut the arm's link to this watcher after its link to the sim carried the
                # last torque: the sim's own states tell the newest torque it applied (tau changes with
                # every new command; the state of tick k + 1 carries the torque of tick k)
                changed = [
                    b.tick
                    for a, b in zip(seen[:-1], seen[1:], strict=True)
                    if b.tick < first_hold and a.tau != b.tau
                ]
                last = max(last, changed[-1] - 1)
                after = [m for m in seen if m.tick > last]
                # the torque of tick `last` is applied during last -> last+1; the hold from step last+5 (5 ms
                # later), reported by the state of tick last+6
                assert first_hold <= last + 6
                assert all(m.arm_holding for m in after if m.tick >= last + 6)
                with start(arm_cmd(bus), ready="irmpc arm: ready", name="arm-restarted"):
                    with watch.lock:
                        n_before = len(watch.torque_ticks)
                    while True:
                        with watch.lock:
                            if len(watch.torque_ticks) > n_before:
                                resumed = watch.torque_ticks[n_before]
                                break
                        time.sleep(0.01)
                    watch.wait_tick(resumed + 3000)
                sim.stop(signal.SIGINT)
                summary = sim.json_out()
                rec.stop()
        for s in watch.subs:
            s.undeclare()
    with watch.lock:
        tail = [m for m in watch.states if resumed + 2000 <= m.tick <= resumed + 3000]
    assert tail and not any(m.arm_holding for m in tail)
    # the base is scripted in sim time here (--base-source profile): the task runs on sim time too, so the
    # restarted arm picks up the reference where the base is, not where the killed arm left it
    assert all(m.task_time_ns == m.header.sim_time_ns for m in tail)
    pos, rot = _errors(sc, tail)
    print(
        f"arm killed after tick {last}, hold from tick {first_hold}; restarted arm answered from tick {resumed}; "
        f"error 2-3 s later: max {pos.max() * 1e3:.3f} mm"
    )
    assert pos.max() < 1e-3 and rot.max() < 0.01
    assert summary["counters"]["arm_hold_events"] >= 1
    recorded = states(out, bus)  # the recorder kept going through it all
    assert recorded[-1].tick >= resumed + 3000


@pytest.mark.slow
def test_realtime_clock_runs_paced_and_reports_its_deadline_misses(tmp_path):
    bus, out = peer_bus(), tmp_path / "rt.mcap"
    with loop(bus, out, ("--clock", "realtime", "--duration-s", "1.0")) as (sim, arm, rec):
        assert sim.wait(60) == 0
        summary = sim.json_out()
        rec.stop()
    c = summary["counters"]
    print(
        f"realtime 1 s: wall {summary['wall_s']:.3f} s, deadline misses {c['deadline_misses']}, "
        f"resyncs {c['resyncs']}, arm hold ticks {c['arm_hold_ticks']}"
    )
    assert summary["ticks"] == 1000 and c["torque_received"] > 0
    assert {"deadline_misses", "resyncs"} <= set(c) and "deadline_misses_per_10s" in summary
    assert [m.tick for m in states(out, bus)] == list(range(1001))


@pytest.mark.slow
def test_a_killed_sim_restarted_with_resume_continues_where_its_checkpoint_was(tmp_path):
    """SIGKILL the sim mid-run; started again with --resume it goes on from its last checkpoint (every
    100 ticks): the arm and the recorder stay up, the state stream's ticks and seqs go on without a gap
    (the ticks since the checkpoint come twice), and the run ends at its duration, tracking."""
    sc = load_scenario("linear")
    bus, out = peer_bus(), tmp_path / "simkill.mcap"
    ckpt = tmp_path / "sim.ckpt.npz"
    argv = sim_cmd(
        bus,
        *("--duration-s", "3", "--wait-for", "arm,recorder", "--tick-timeout-ms", "5000"),
        *("--checkpoint", str(ckpt), "--resume"),
    )
    with open_session(bus.config()) as session:
        watch = _Watch(session, bus)
        with start(argv, ready="irmpc sim: ready", name="sim") as sim:
            with start(recorder_cmd(bus, out), ready="irmpc recorder: ready", name="recorder") as rec:
                with start(arm_cmd(bus), ready="irmpc arm: ready", name="arm") as arm:
                    watch.wait_tick(1250)
                    sim.popen.send_signal(signal.SIGKILL)
                    sim.popen.wait(10)
                    killed_at = watch.tick()
                    assert arm.running() and rec.running()
                    with start(argv, ready="irmpc sim: ready", name="sim-restarted") as sim2:
                        assert sim2.wait(180) == 0, sim2.output()
                        summary = sim2.json_out()
                    assert arm.running() and rec.running()
                rec.stop()
        for s in watch.subs:
            s.undeclare()
    resumed = summary["resumed_from_tick"]
    print(f"sim killed at tick {killed_at}, resumed from its checkpoint at tick {resumed}")
    assert resumed is not None and resumed % 100 == 0 and killed_at - 100 <= resumed <= killed_at
    msgs = states(out, bus)
    ticks = sorted({m.tick for m in msgs})
    assert ticks == list(range(3001)), "every tick recorded at least once"
    seqs = {m.header.seq for m in msgs}
    assert seqs == set(range(max(seqs) + 1)), "the seq stream goes on over the restart"
    tail = [m for m in msgs if m.tick >= 2500]
    pos, _ = _errors(sc, tail)
    assert pos.max() < 1e-3
