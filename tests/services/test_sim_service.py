"""The sim service: its settings and flags, the state encoding, and bad input over a real bus (the test plays arm
and MPC through their liveliness tokens and sends NaN, infinite, out-of-range and undecodable commands)."""

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from schemas import irmpc_pb2 as pb
from services import registry
from services.arm.closed_loop import run_closed_loop
from services.arm.core import ArmController, measurement_from_sim
from services.bus import BusConfig, declare_alive, open_session, zenoh_encoding
from services.bus.liveliness import alive_key
from services.errors import ServicesError
from services.sim.service import SimService, SimServiceConfig, state_to_msg
from sim.checkpoint import write_checkpoint
from sim.physics import SimCore, SimState
from sim.robot import load_robot
from sim.scenario import load_scenario
from tests.procs import free_port, loopback, start, unique_namespace
from tests.services.loop_procs import peer_bus, sim_cmd


def test_settings_are_checked_with_the_valid_choices():
    with pytest.raises(ServicesError, match="valid: lockstep, realtime"):
        SimServiceConfig(clock="fast")
    with pytest.raises(ServicesError, match="valid: profile, mpc, none"):
        SimServiceConfig(base_source="joystick")
    with pytest.raises(ServicesError, match="mpc_period_ticks"):
        SimServiceConfig(mpc_period_ticks=0)


def _flags(*argv: str) -> SimServiceConfig:
    module = registry.load("sim")
    return module.config_from_args(registry.service_parser("sim", module).parse_args(list(argv)))


def test_flags_keep_their_names_units_and_defaults():
    """The flags the runner, the benches, the manifests and the tests give (services/experiments/runner.py,
    services/bench/loop.py, deploy/manifests/three_hosts_linear.toml)."""
    d = _flags()
    assert d == SimServiceConfig() and d.duration_s is None and d.tick_timeout_s == 60.0
    assert d.start_services() == ["arm"] and d.checkpoint is None and d.resume is False
    cfg = _flags(
        *("--scenario", "spray", "--clock", "realtime", "--seed", "3", "--q-noise-rad", "0.01"),
        *("--base-source", "mpc", "--base-service", "planner", "--mpc-period-ticks", "25"),
        *("--base-cmd-delay-periods", "0", "--torque-delay-ticks", "1", "--wait-for", "arm,recorder,planner"),
        *("--start-timeout-s", "300", "--tick-timeout-ms", "5000", "--duration-s", "3"),
        *("--checkpoint", "run/sim.ckpt.npz", "--checkpoint-every-ticks", "200", "--resume"),
        *("--mode", "peer", "--namespace", "r1"),  # the bus's flags beside them
    )
    assert cfg == SimServiceConfig(
        scenario="spray",
        clock="realtime",
        duration_s=3.0,
        seed=3,
        q_noise_rad=0.01,
        base_source="mpc",
        mpc_period_ticks=25,
        base_cmd_delay_periods=0,
        base_service="planner",
        torque_delay_ticks=1,
        wait_for=["arm", "recorder", "planner"],
        tick_timeout_s=5.0,
        start_timeout_s=300.0,
        checkpoint=Path("run/sim.ckpt.npz"),
        checkpoint_every_ticks=200,
        resume=True,
    )
    assert _flags("--duration-s", "0").duration_s == 0.0  # until stopped
    assert _flags("--base-source", "mpc").start_services() == ["arm", "mpc"]
    assert _flags("--base-source", "mpc", "--base-service", "planner").start_services() == ["arm", "planner"]
    assert _flags("--base-source", "mpc", "--wait-for", "").start_services() == []
    with pytest.raises(ServicesError, match="resume needs a checkpoint"):
        _flags("--resume")


def test_bad_flags_are_refused_with_the_valid_values(capsys):
    for argv in (("--clock", "fast"), ("--torque-delay-ticks", "2"), ("--base-source", "joystick")):
        with pytest.raises(SystemExit):
            _flags(*argv)
    assert "profile" in capsys.readouterr().err


def test_state_message_carries_the_core_state_exactly():
    core = SimCore()
    st = core.step(np.ones(7), (0.2, 0.1))
    m = pb.RobotState()
    m.ParseFromString(state_to_msg(st, pb.RobotState()).SerializeToString())
    assert m.tick == st.tick and m.header.sim_time_ns == st.sim_time_ns
    assert list(m.q) == st.q.tolist() and list(m.qd) == st.qd.tolist() and list(m.tau) == st.tau.tolist()
    assert (m.base_x, m.base_y, m.base_yaw) == tuple(st.base_pose.tolist())
    assert m.base_v == st.base_v_mps and m.T_world_ee.z == st.ee_pos_m[2]


def test_bad_commands_over_the_bus_are_never_applied(tmp_path):
    robot = load_robot()
    bus = peer_bus()
    bad_taus = [
        [float("nan")] * 7,
        [0.0, float("inf"), 0, 0, 0, 0, 0],
        [1e6] * 7,
        [0.0] * 5,
        [-1e9, 0, 0, 0, 0, 0, 0],
    ]
    # (v, ω, vy): the last is sideways, refused by the Scout (skid-steer) with its base kind named
    bad_cmds = [(float("nan"), 0.0, 0.0), (50.0, 0.0, 0.0), (0.0, float("-inf"), 0.0), (0.1, 30.0, 0.0)]
    bad_cmds.append((0.1, 0.0, 0.2))
    seen: list[pb.RobotState] = []
    lock = threading.Lock()
    with open_session(bus.config()) as session:
        tq = session.declare_publisher(bus.key("arm/torque"), encoding=zenoh_encoding(pb.ArmTorque))
        cq = session.declare_publisher(bus.key("mpc/cmd_vel"), encoding=zenoh_encoding(pb.BaseCmd))

        def on_state(sample: zenoh.Sample) -> None:
            m = pb.RobotState()
            m.ParseFromString(sample.payload.to_bytes())
            with lock:
                seen.append(m)
            k = m.tick
            # each bad command followed by a good one (a live service that sent only a bad one would
            # fail the lockstep run): the bad ones the validator rejects never reach the core, those it
            # takes (out of range) the core clamps, and the good one after them is then a stale duplicate
            if k % 50 == 0:
                cmd = bad_cmds[(k // 50) % len(bad_cmds)]
                cq.put(pb.BaseCmd(v=cmd[0], omega=cmd[1], vy=cmd[2], for_tick=k).SerializeToString())
                cq.put(pb.BaseCmd(v=0.1, omega=0.0, for_tick=k).SerializeToString())
            if k % 97 == 5:
                tq.put(b"\xff\x00 not protobuf")  # undecodable: counted, dropped
            tau = bad_taus[k % len(bad_taus)] if k % 3 else [0.5] * 7
            tq.put(pb.ArmTorque(tau=tau, for_tick=k).SerializeToString())
            tq.put(pb.ArmTorque(tau=[0.5] * 7, for_tick=k).SerializeToString())

        sub = session.declare_subscriber(bus.key("sim/state"), on_state)
        tokens = [declare_alive(session, bus.namespace, "arm"), declare_alive(session, bus.namespace, "mpc")]
        with start(
            sim_cmd(bus, "--duration-s", "0.6", "--base-source", "mpc", "--tick-timeout-ms", "200"),
            ready="irmpc sim: ready",
            name="sim",
        ) as sim:
            assert sim.wait(60) == 0
            summary = sim.json_out()
        for t in tokens:
            t.undeclare()
        sub.undeclare()
    c = summary["counters"]
    print("sim counters with bad input:", c)
    assert c["torque_clamped"] > 0 and c["base_clamped"] > 0  # out of range: taken, clamped
    torque_key, cmd_key = bus.key("arm/torque"), bus.key("mpc/cmd_vel")
    for why in ("not_finite", "length", "huge", "decode"):  # never reach the core
        assert c[f"bad_input/{why}@{torque_key}"] > 0, (why, c)
    assert c[f"bad_input/not_finite@{cmd_key}"] > 0
    assert c[f"bad_input/bad_value@{cmd_key}"] > 0  # vy for a skid-steer base
    with lock:
        msgs = list(seen)
    assert msgs[-1].tick == 600
    for m in msgs:
        tau = np.array(m.tau)
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= robot.tau_max)
        assert (
            abs(m.base_v) <= robot.base.v_max_mps + 1e-9
            and abs(m.base_omega) <= robot.base.omega_max_radps + 1e-3
        )
        assert np.all(np.isfinite(m.q))
    assert msgs[-1].rejected_commands > 0


class _TorqueSample:
    """What SimService._on_torque reads of a Zenoh sample."""

    kind = zenoh.SampleKind.PUT
    key_expr = "irmpc/test/arm/torque"
    encoding = zenoh_encoding(pb.ArmTorque)

    def __init__(self, for_tick: int, tau: np.ndarray) -> None:
        payload = pb.ArmTorque(tau=tau.tolist(), for_tick=for_tick).SerializeToString()
        self.payload = zenoh.ZBytes(payload)


def _play_arm(
    bus: BusConfig, sc, n: int, delay: int, skip_at: int | None = None, **settings
) -> tuple[dict, SimState]:
    """An in-process SimService in lockstep; the test plays the arm by calling its torque callback as Zenoh's
    thread would, once the sim waits for that torque. Returns the sim's counters and final state."""
    with open_session(bus) as session:
        # a generous per-tick wait: a loaded machine may stall this thread > 50 ms, which is not a fault here
        settings = {"tick_timeout_s": 5.0, **settings}
        cfg = SimServiceConfig(duration_s=n / 1000.0, torque_delay_ticks=delay, **settings)
        svc = SimService(session, bus, cfg, threading.Event())
        svc._on_alive(alive_key(bus.namespace, "arm"), True)
        arm = ArmController(sc.trajectory, model=svc.core.nominal_model)
        seen = {0: svc.core.state}  # the states by tick, as the arm would have them
        runner = threading.Thread(target=svc.run_lockstep)
        runner.start()
        k, deadline = 0, time.monotonic() + 60.0  # k: the tick whose torque the sim waits for
        while k <= n and time.monotonic() < deadline:  # the run ends once the last state, n, is answered
            with svc._lock:
                armed, state = svc.clock.awaited("torque"), svc._state
            if armed is None or armed < k:
                time.sleep(1e-4)
                continue
            seen[state.tick] = state
            # the last state waits for its own torque: the arm answers the states before it first
            assert armed == k or (armed == n and state.tick == n), (armed, k)
            while k <= armed:
                tau = arm.step(measurement_from_sim(seen[k])).tau
                if k == skip_at:  # an answer to a tick not published yet: rejected (tick_ahead), k awaited
                    svc._on_torque(_TorqueSample(k + 1, tau))
                svc._on_torque(_TorqueSample(k, tau))
                if k == 100:
                    svc._on_torque(_TorqueSample(k, tau))  # a duplicate: stale by now
                k += 1
        runner.join(60.0)
        assert not runner.is_alive()
        svc.close()
    return svc.all_counters(), svc.core.state


def test_lockstep_steps_in_the_torque_callback_as_the_pure_cores_do():
    """Torque delay 0: the torque callback steps the core itself. The run equals the pure-core loop bit for
    bit; a stale answer is dropped and counted, an answer to a tick not yet published is rejected and counted
    (it is nobody's answer: it must not make the awaited one go on)."""
    sc, n = load_scenario("linear"), 300
    bus = BusConfig(mode="peer", listen=[loopback(free_port())], namespace=unique_namespace("fast"))
    counters, final = _play_arm(bus, sc, n, delay=0)
    assert counters["ticks"] == n and counters["published"] == n + 1
    assert counters["torque_stale"] == 1 and counters["lockstep_timeouts"] == 0
    pure = run_closed_loop(sc, duration_s=n / 1000.0).final_state
    np.testing.assert_array_equal(final.q, pure.q)
    np.testing.assert_array_equal(final.qd, pure.qd)
    counters, skipped = _play_arm(bus, sc, n, delay=0, skip_at=200)
    assert counters["ticks"] == n and counters["torque_skipped"] == 0 and counters["lockstep_timeouts"] == 0
    assert counters["bad_input/tick_ahead@irmpc/test/arm/torque"] == 1
    np.testing.assert_array_equal(skipped.q, pure.q)  # the run as if it had never come


def test_lockstep_with_torque_delay_applies_each_torque_one_tick_late_bit_for_bit():
    sc, n = load_scenario("linear"), 300
    bus = BusConfig(mode="peer", listen=[loopback(free_port())], namespace=unique_namespace("fast1"))
    counters, final = _play_arm(bus, sc, n, delay=1)
    assert counters["ticks"] == n and counters["lockstep_timeouts"] == 0 and counters["torque_stale"] == 1
    core = SimCore(sc.build_model(), sc.base_start, sc.q_start)
    arm = ArmController(sc.trajectory, model=core.model)
    state, tau = core.state, None
    for _ in range(n):  # the torque from the state of tick k is applied at k + 1
        tau, applied = arm.step(measurement_from_sim(state)).tau, tau
        state = core.step(applied, sc.base_profile.command(state.sim_time_ns * 1e-9))
    np.testing.assert_array_equal(final.q, state.q)
    np.testing.assert_array_equal(final.qd, state.qd)


def test_a_resumed_sim_continues_from_its_last_checkpoint_and_refuses_another_scenario_s(tmp_path):
    """Checkpoints every 100 ticks; a sim started with resume continues from the last one (tick 200 of a
    250-tick run), its state stream's seq with it; a checkpoint of another scenario is refused."""
    sc, ckpt = load_scenario("linear"), tmp_path / "sim.ckpt.npz"
    bus = BusConfig(mode="peer", listen=[loopback(free_port())], namespace=unique_namespace("ckpt"))
    counters, final = _play_arm(bus, sc, 250, delay=0, checkpoint=ckpt, checkpoint_every_ticks=100)
    assert counters["checkpoints"] == 3 and counters["ticks"] == 250  # ticks 0, 100, 200
    with open_session(bus) as session:
        cfg = SimServiceConfig(duration_s=0.3, checkpoint=ckpt, resume=True)
        svc = SimService(session, bus, cfg, threading.Event())
        assert svc.resumed_from_tick == 200 and svc.core.state.tick == 200
        assert svc.all_counters()["published"] == 200  # the state of tick 200 gets seq 200 again
        svc.close()
        # the task time it echoes comes back too: an arm restarted before any torque takes it up
        core = SimCore(sc.build_model(), sc.base_start, sc.q_start)
        write_checkpoint(core, ckpt, {"scenario": "linear", "pub_seq": 7, "task_time_ns": 8_012_000_000})
        svc = SimService(session, bus, SimServiceConfig(checkpoint=ckpt, resume=True), threading.Event())
        assert svc._task_time_ns == 8_012_000_000 and svc.all_counters()["published"] == 7
        svc.close()
        with pytest.raises(ServicesError, match="of scenario 'linear'"):
            SimService(session, bus, SimServiceConfig(scenario="spray", checkpoint=ckpt, resume=True), None)


def test_lockstep_under_realistic_repeats_with_late_torques():
    """The timing component: some torques apply a tick late (seeded), in the callback's fast path too; two
    lockstep runs of one seed are equal bit for bit, and the states' truth is not what the arm read."""
    sc, n = load_scenario("linear"), 400
    bus = BusConfig(mode="peer", listen=[loopback(free_port())], namespace=unique_namespace("late"))
    (c1, f1), (c2, f2) = (_play_arm(bus, sc, n, delay=1, fidelity="realistic") for _ in range(2))
    assert c1["ticks"] == n and c1["lockstep_timeouts"] == 0
    assert c1["torque_late"] > 0 and c1["torque_late"] == c2["torque_late"]
    np.testing.assert_array_equal(f1.q, f2.q)
    np.testing.assert_array_equal(f1.meas.q, f2.meas.q)
    assert not np.array_equal(f1.meas.q, f1.q)
