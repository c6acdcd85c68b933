"""The franka service against franky-sim (a libfranka protocol server, MuJoCo inside) on loopback: the test
plays the arm controller over Zenoh. The service moves home first; torques move the arm, a torque step is
ramped, a stale command holds, a command beyond the limits is refused with its reason, and the server going
away is said and survived.

franky-sim runs its 1 kHz loop in Python: on a loaded host its robot time runs slower than the wall clock,
so every wait here is on the robot's ticks, with generous wall-clock bounds."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import zenoh

pytest.importorskip("franky", reason="the franka service needs franky-control")
pytest.importorskip("franky_sim", reason="these tests need franky-sim")

from schemas import irmpc_pb2 as pb  # noqa: E402
from services.bus import Publisher, open_session  # noqa: E402
from services.franka.service import ArmModel  # noqa: E402
from services.franka.simulator import franky_sim, loopback_host  # noqa: E402
from sim.robot import load_robot  # noqa: E402
from tests.procs import Proc, start  # noqa: E402
from tests.services.loop_procs import PeerBus, peer_bus  # noqa: E402


@contextmanager
def franka(bus: PeerBus, host: str, *args: str) -> Iterator[Proc]:
    cmd = [
        "services.registry",
        "franka",
        *bus.listen_args(),
        "--robot-ip",
        host,
        "--realtime-config",
        "ignore",
    ]
    with start([*cmd, *args], ready="irmpc franka: ready", timeout_s=60.0, name="franka") as proc:
        try:
            yield proc
        except BaseException:
            print(proc.output()[-4000:])  # the service's side of a failure, in pytest's captured output
            raise


class Arm:
    """The test's side of the bus: the newest states, the statuses, and a torque law answering each state."""

    def __init__(self, session: zenoh.Session, bus: PeerBus) -> None:
        self.states: list[pb.RobotState] = []
        self.status: pb.ServiceStatus | None = None
        self.law: Callable[[pb.RobotState], np.ndarray] | None = None
        self._lock = threading.Lock()
        self._new = threading.Condition(self._lock)
        self._pub = Publisher(session, bus.key("arm/torque"), pb.ArmTorque, source="arm")
        self._subs = [
            session.declare_subscriber(bus.key("sim/state"), self._on_state),
            session.declare_subscriber(bus.key("franka/status"), self._on_status),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = pb.RobotState()
        msg.ParseFromString(sample.payload.to_bytes())
        law = self.law
        if law is not None:
            cmd = pb.ArmTorque(for_tick=msg.tick)
            cmd.tau[:] = law(msg).tolist()
            self._pub.put(cmd)
        with self._new:
            self.states.append(msg)
            self._new.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = pb.ServiceStatus()
        msg.ParseFromString(sample.payload.to_bytes())
        with self._new:
            self.status = msg
            self._new.notify_all()

    def wait(self, what: Callable[[], bool], timeout_s: float, why: str) -> None:
        with self._new:
            if not self._new.wait_for(what, timeout_s):
                last = self.states[-1] if self.states else None
                raise AssertionError(
                    f"{why}: not within {timeout_s} s; last tick {getattr(last, 'tick', None)}, "
                    f"status {self.status.state if self.status else None}: {self.status.detail if self.status else ''}"
                )

    def ticks_after(self, tick: int, n: int, timeout_s: float = 60.0) -> list[pb.RobotState]:
        """The states of the n robot cycles after `tick` (waits for them)."""
        self.wait(lambda: bool(self.states) and self.states[-1].tick >= tick + n, timeout_s, f"{n} ticks")
        with self._lock:
            return [s for s in self.states if tick < s.tick <= tick + n]

    def newest(self) -> pb.RobotState:
        self.wait(lambda: bool(self.states), 60.0, "a state")
        with self._lock:
            return self.states[-1]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def assert_driven(states: list[pb.RobotState]) -> None:
    """Fresh commands drive the arm: most states are not held. A loaded host delays some answers past the
    watchdog (bursts of a few hundred held ticks were seen at load 6 on 2 cores), so no state-by-state test."""
    held = [int(s.arm_holding) for s in states]
    per_100 = [sum(held[i : i + 100]) for i in range(0, len(held), 100)]
    assert sum(held) < 0.5 * len(held), f"held per 100 ticks: {per_100}"


@pytest.fixture(scope="module")
def model() -> ArmModel:
    return ArmModel(load_robot())


def test_torques_move_the_arm_are_ramped_held_when_stale_resumed_and_refused_beyond_limits(model):
    bus, host = peer_bus(), loopback_host()
    home = ("--home", "--home-dynamics-factor", "0.3")
    with franky_sim(host), franka(bus, host, *home), open_session(bus.config()) as session:
        arm = Arm(session, bus)
        try:
            s0 = arm.newest()
            q0 = np.array(s0.q)
            # moved home first (the first state comes as the joint motion ends: the arm still settling)
            np.testing.assert_allclose(q0, load_robot().q_home, atol=0.05)
            assert len(s0.q) == 7 and s0.header.run_id != 0 and s0.fidelity == "franka"
            assert s0.T_world_ee.z > 0.3  # the robot's own EE pose, composed onto the robot file's mount

            def hold_at(q_hold: np.ndarray) -> Callable[[pb.RobotState], np.ndarray]:
                def law(s: pb.RobotState) -> np.ndarray:  # the controller adds gravity, as the arm's does
                    q, qd = np.array(s.q), np.array(s.qd)
                    return model.gravity(q) + 40.0 * (q_hold - q) - 4.0 * qd

                return law

            arm.law = hold_at(q0)
            start_tick = arm.newest().tick
            held = arm.ticks_after(start_tick, 600)
            assert_driven(held)
            assert np.abs(np.array(held[-1].q) - q0).max() < 0.05

            # a 10 N·m step on joint 1: the joints' torque rises by at most 1 N·m a robot cycle
            step = np.zeros(7)
            step[0] = 10.0
            t_step = arm.newest().tick
            arm.law = lambda s: model.gravity(np.array(s.q)) + step
            after = arm.ticks_after(t_step, 400)
            tau1 = np.array([s.tau[0] for s in after])
            dtau = np.diff(tau1) / np.maximum(np.diff([s.tick for s in after]), 1)
            assert dtau.max() <= 1.0 + 1e-6 and tau1.max() > 8.0, f"joint 1 torque {tau1[:20]}"
            assert after[-1].q[0] - after[0].q[0] > 0.05, "joint 1 pushed: it turned"

            # silence: the command goes stale, the arm holds (damped)
            arm.law = None
            t_stale = arm.newest().tick
            stale = arm.ticks_after(t_stale, 600)
            assert stale[-1].arm_holding
            assert np.abs(np.array(stale[-1].qd)).max() < 0.05, f"held: q̇ {list(stale[-1].qd)}"

            # the controller back: driven again from its next command (holding where the arm is now)
            arm.law = hold_at(np.array(arm.newest().q))
            back = arm.ticks_after(arm.newest().tick, 600)
            assert_driven(back)
            arm.law = None
            arm.ticks_after(arm.newest().tick, 50)

            # a command beyond the limits: refused, with the joint and the limit named
            bad = np.zeros(7)
            bad[4] = 20.0
            arm.law = lambda s: bad
            arm.ticks_after(arm.newest().tick, 50)
            arm.wait(
                lambda: (
                    arm.status is not None and "joint 5 at 20.0 N·m is beyond its limit" in arm.status.detail
                ),
                15.0,
                "the refusal in the status",
            )
            counters = dict(arm.status.counters)
            assert any(k.startswith("bad_input/beyond_limit@") for k in counters), counters
            assert arm.newest().arm_holding and arm.newest().rejected_commands > 0
            assert counters["cycles"] > 1000 and "cycle_us_p99" in counters
        finally:
            arm.law = None
            arm.close()


def test_the_server_going_away_is_said_and_the_service_reconnects(model):
    bus, host = peer_bus(), loopback_host()
    with franka(bus, host, "--reconnect-ms", "300") as svc, open_session(bus.config()) as session:
        arm = Arm(session, bus)
        try:
            with franky_sim(host):
                first = arm.newest()
            # the server killed (the context's exit): libfranka's UDP timeout, then `disconnected`
            arm.wait(
                lambda: arm.status is not None and arm.status.state == "disconnected",
                30.0,
                "disconnected in the status",
            )
            assert "Exception" in arm.status.detail and svc.running
            n = len(arm.states)
            time.sleep(1.0)
            assert len(arm.states) == n, "no states while the robot is gone"
            with franky_sim(host):
                arm.wait(lambda: arm.states[-1].header.run_id != first.header.run_id, 60.0, "states again")
                assert arm.status.state in ("running", "disconnected")
                arm.wait(lambda: arm.status.state == "running", 15.0, "running again")
                # the new run's torques are taken (the old run's ticks are forgotten)
                arm.law = lambda s: model.gravity(np.array(s.q)) - 4.0 * np.array(s.qd)
                driven = arm.ticks_after(arm.newest().tick, 600)
                assert_driven(driven)
                arm.law = None
            assert svc.running
        finally:
            arm.close()


def test_bench_reports_the_loops_figures():
    """`irmpc bench franka --json`: the figures the issue names, from one short run."""
    import json
    import subprocess
    import sys

    from tests.procs import ROOT

    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "franka", "--json", "--duration-s", "1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    figures = json.loads(out.stdout)
    assert figures["cycles"] >= 900 and figures["robot_time_s"] >= 1.0
    assert figures["late_cycles"] >= 0 and figures["missed_cycles"] >= 0
    assert 0 < figures["cycle_us"]["median"] <= figures["cycle_us"]["p99"]
    assert 1.0 <= figures["torque_age_ms"]["median"] <= figures["torque_age_ms"]["p99"]


STANDING_SCENARIO = """
name = "standing"
description = "a standing base: the EE 0.1 m along world x and back from the home pose"
duration_s = 12.0

[start]
base = [0.0, 0.0, 0.0]
q = {q}
ik = false

[trajectory]
generator = "lspb"
blend_s = 1.0
waypoints = [
  {{ t_s = 1.0, pos_m = {p0}, quat_wxyz = {quat} }},
  {{ t_s = 6.0, pos_m = {p1}, quat_wxyz = {quat} }},
  {{ t_s = 11.0, pos_m = {p0}, quat_wxyz = {quat} }},
]

[base_profile]
knots = [[0.0, 0.0, 0.0], [12.0, 0.0, 0.0]]
"""


def test_the_arm_controller_tracks_through_the_franka_service_and_its_loss_holds_the_arm(tmp_path):
    """The arm service, unchanged, over Zenoh: 10 s of a 0.1 m EE path (a standing base: the base-only sim
    is not there yet) on franky-sim through the franka service; the EE error from the robot's own state.
    Then the arm controller is SIGKILLed: the arm holds; restarted, it drives the arm again."""
    from sim.kinematics import ArmKinematics
    from sim.trajectory import shepperd_wxyz

    robot = load_robot()
    T = ArmKinematics(robot).T_world_ee(robot.q_home, (0.0, 0.0, 0.0))
    p0 = T[:3, 3]
    scenario = tmp_path / "standing.toml"
    scenario.write_text(
        STANDING_SCENARIO.format(
            q=robot.q_home.tolist(),
            p0=p0.tolist(),
            p1=(p0 + [0.1, 0.0, 0.0]).tolist(),
            quat=[float(v) for v in shepperd_wxyz(T[:3, :3])],
        )
    )
    bus, host = peer_bus(), loopback_host()
    home = ("--home", "--home-dynamics-factor", "0.3")
    refs: dict[int, tuple[float, float, float]] = {}
    lock = threading.Lock()

    def on_torque(sample: zenoh.Sample) -> None:
        msg = pb.ArmTorque()
        msg.ParseFromString(sample.payload.to_bytes())
        with lock:
            r = msg.T_world_ee_ref
            refs[msg.for_tick] = (r.x, r.y, r.z)

    with franky_sim(host), franka(bus, host, *home), open_session(bus.config()) as session:
        arm = Arm(session, bus)
        sub = session.declare_subscriber(bus.key("arm/torque"), on_torque)
        try:
            arm_cmd = [
                "services.registry",
                "arm",
                *bus.connect_args(),
                *("--scenario", str(scenario), "--task-needs", ""),
            ]
            with start(arm_cmd, ready="irmpc arm: ready", timeout_s=60.0, name="arm") as arm_proc:
                arm.wait(lambda: len(refs) > 0, 60.0, "the arm's first torque")
                with lock:
                    first = min(refs)
                arm.ticks_after(first, 10_500, timeout_s=180.0)
                with lock:
                    tracked = dict(refs)
                # the arm controller killed: no torque comes, the franka service holds the arm (damped)
                arm_proc.kill()
                killed = arm.ticks_after(arm.newest().tick, 500)
                assert killed[-1].arm_holding and np.abs(np.array(killed[-1].qd)).max() < 0.05
            # and back: it takes the task up from the states' task time, and drives the arm again
            with start(arm_cmd, ready="irmpc arm: ready", timeout_s=60.0, name="arm again"):
                back = arm.ticks_after(arm.newest().tick, 1500, timeout_s=120.0)
                assert_driven(back)
        finally:
            sub.undeclare()
            arm.close()
    with lock:
        by_tick = {s.tick: s for s in arm.states if s.header.run_id == arm.states[-1].header.run_id}
        ticks = [t for t in sorted(tracked) if t in by_tick]
        err_m = np.array([np.linalg.norm(np.subtract(refs[t], _xyz(by_tick[t].T_world_ee))) for t in ticks])
    assert ticks[-1] - ticks[0] >= 10_000
    x = np.array([by_tick[t].T_world_ee.x for t in ticks])
    assert x.max() - x.min() > 0.08, "the EE went along the path"
    rms_mm = float(np.sqrt(np.mean(err_m**2)) * 1e3)
    print(f"EE error from the robot's state: rms {rms_mm:.2f} mm, max {err_m.max() * 1e3:.2f} mm")
    assert rms_mm < 15.0


def _xyz(p: pb.Pose) -> tuple[float, float, float]:
    return (p.x, p.y, p.z)


def test_the_arm_controller_tracks_linear_with_the_base_simulated_recorded_and_replayed(tmp_path):
    """The acceptance run: franky-sim on loopback, the franka service (`--base sim`), the sim base-only
    (`--arm external --clock robot`, the linear scenario's scripted base), the arm controller (`--scenario
    linear`, unchanged) and the recorder, over Zenoh. 10 s of robot time along linear's EE path with the
    base driving; the EE error from the robot's own state (O_T_EE through the simulated base); the run
    recorded and replayed (`irmpc replay`'s function, to an .rrd)."""
    from services.replay import read_recording, replay
    from sim.scenario import load_scenario
    from tests.services.loop_procs import recorder_cmd

    sc = load_scenario("linear")
    q_start = ",".join(repr(float(v)) for v in sc.q_start)
    bus, host, out = peer_bus(), loopback_host(), tmp_path / "real_arm.mcap"
    franka_args = (
        *("--home", "--home-dynamics-factor", "0.3", f"--home-q={q_start}"),
        *("--base", "sim", "--wait-for", "arm,sim,recorder"),
        # franky-sim, four services and the test share two cores here: a torque a few robot ms late is the
        # host's, not the loop's (a robot keeps the 10 ms default); at 10 ms a loaded host held half the run
        *("--arm-timeout-ms", "25"),
    )
    base_cmd = [
        "services.registry",
        "sim",
        *bus.connect_args(),
        *("--arm", "external", "--clock", "robot", "--scenario", "linear", "--duration-s", "0"),
    ]
    arm_cmd = ["services.registry", "arm", *bus.connect_args(), "--scenario", "linear", "--task-needs", ""]
    with franky_sim(host), franka(bus, host, *franka_args), open_session(bus.config()) as session:
        arm = Arm(session, bus)
        try:
            with (
                start(base_cmd, ready="irmpc sim: ready", timeout_s=60.0, name="base sim") as base_proc,
                start(recorder_cmd(bus, out), ready="irmpc recorder: ready", timeout_s=60.0) as rec,
                start(arm_cmd, ready="irmpc arm: ready", timeout_s=60.0, name="arm"),
            ):
                first = arm.newest()
                assert first.tick < 50, (
                    f"tick 0 waited for the arm, the base sim and the recorder: {first.tick}"
                )
                # a malformed base state mid-run: refused by the franka service, named, counted; the run goes on
                bad = pb.BaseState(tick=first.tick, clock_run_id=first.header.run_id, v=float("nan"))
                Publisher(session, bus.key("sim/base_state"), pb.BaseState, source="test").put(bad)
                arm.ticks_after(first.tick, 10_200, timeout_s=120.0)
                arm.wait(
                    lambda: any(k.startswith("bad_input/not_finite@") for k in arm.status.counters),
                    15.0,
                    "the malformed base state counted",
                )
                franka_counters = dict(arm.status.counters)
                rec.stop()
                base_proc.stop()
                base_summary = base_proc.json_out()
        finally:
            arm.close()
    rec_ = read_recording(out)
    states = [s for s in rec_.get("sim/state") if s.header.run_id == first.header.run_id]
    torques = {t.for_tick: t for t in rec_.get("arm/torque")}
    bases = rec_.get("sim/base_state")
    # the base's start state (of no robot run yet, 0) until the run began, then one per robot state
    assert {b.clock_run_id for b in bases} == {0, first.header.run_id}
    bases = [b for b in bases if b.clock_run_id == first.header.run_id]
    by_tick = {s.tick: s for s in states}
    ticks = [t for t in sorted(torques) if t in by_tick and t <= 10_000]
    assert ticks[-1] - ticks[0] >= 9_900, (ticks[0], ticks[-1])
    ref = np.array(
        [
            [torques[t].T_world_ee_ref.x, torques[t].T_world_ee_ref.y, torques[t].T_world_ee_ref.z]
            for t in ticks
        ]
    )
    ee = np.array([_xyz(by_tick[t].T_world_ee) for t in ticks])
    err_m = np.linalg.norm(ref - ee, axis=1)
    # the base drove: linear's profile, 0.1 m/s from 4 s, 0.7 m by 10 s; its state on the robot's ticks
    s_end = by_tick[ticks[-1]]
    assert s_end.base_x - states[0].base_x > 0.5 and abs(s_end.base_v - 0.1) < 0.01
    assert all(s.task_time_ns == s.header.sim_time_ns for s in states)
    assert ee[:, 0].max() - ee[:, 0].min() > 0.5, "the EE went along the path"
    rms_mm = float(np.sqrt(np.mean(err_m**2)) * 1e3)
    driven = np.array([not by_tick[t].arm_holding for t in ticks])
    driven_rms_mm = float(np.sqrt(np.mean(err_m[driven] ** 2)) * 1e3)
    held = int((~driven).sum())
    a, z = states[0], states[-1]
    pace = (z.header.sim_time_ns - a.header.sim_time_ns) / max(
        z.header.wall_time_ns - a.header.wall_time_ns, 1
    )
    print(
        f"EE error from the robot's state, base moving ({s_end.base_x - states[0].base_x:.3f} m): rms "
        f"{rms_mm:.2f} mm, max {err_m.max() * 1e3:.2f} mm, p99 {np.percentile(err_m, 99) * 1e3:.2f} mm over "
        f"{len(ticks)} ticks ({held} held; rms {driven_rms_mm:.2f} mm over the driven ones); robot time {pace:.2f}x the wall's; "
        f"franka: base_states {franka_counters['base_states']}, base_stale_ticks {franka_counters['base_stale_ticks']}; "
        f"base sim: {base_summary['counters']}"
    )
    # the sim alone tracks linear within 1 mm (test_loop_integration); here the error is the arm watchdog's:
    # on a loaded host (load 6 on 2 cores) torques come late for 10-20 % of the ticks, and each hold lets
    # the EE fall behind the 0.1 m/s path by up to ~10 mm (a 100 ms burst). 15 mm RMS, as with a standing
    # base, bounds that and fails a base out of step with the arm's time (1 s off: 100 mm)
    assert rms_mm < 15.0
    summary = replay(out, rrd=tmp_path / "real_arm.rrd", urdf=None)
    assert summary.messages["sim/state"] >= 10_000 and summary.messages["sim/base_state"] >= len(bases)
    assert (tmp_path / "real_arm.rrd").stat().st_size > 0
