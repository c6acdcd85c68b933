"""The sim with the arm elsewhere (`--arm external --clock robot`): its pure stepping (BaseFollower, the
BaseState of a core state) and, as a process on a real bus with the test playing the robot, the base
stepped on the robot's ticks, the start state before them, a new robot run resetting the base, and
malformed robot states counted and dropped without a crash."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh

from schemas import irmpc_pb2 as pb
from schemas.examples import robot_state
from services.bus import Publisher, open_session
from services.errors import ServicesError
from services.sim.core import BaseFollower, SimServiceConfig, base_state_msg
from sim.physics import SimCore
from sim.scenario import load_scenario
from tests.procs import start
from tests.services.loop_procs import peer_bus


@pytest.fixture(scope="module")
def linear():
    return load_scenario("linear")


def _core(sc) -> SimCore:
    return SimCore(sc.build_model(), sc.base_start, sc.q_start)


def test_the_base_follows_the_robots_ticks_as_the_full_sim_drives_it(linear):
    """Stepped to robot ticks in uneven jumps, the base is where the full sim's base is at those ticks (the
    same core, the same profile commands): the robot's clock decides how far, nothing else."""
    profile = linear.base_profile
    follower = BaseFollower(_core(linear), lambda s: profile.command(s.sim_time_ns * 1e-9))
    full = _core(linear)
    for _ in range(5000):
        full.step(None, profile.command(full.state.sim_time_ns * 1e-9))
    tick = 0
    for jump in [1, 1, 3, 1, 7, 2] * 400:
        if tick + jump > 5000:
            break
        tick += jump
        assert follower.on_robot_state(11, tick).tick == tick
    assert follower.on_robot_state(11, tick) is None  # the same tick again: nothing to step
    follower.on_robot_state(11, 5000)
    assert follower.core.tick == 5000
    np.testing.assert_array_equal(follower.core.state.base_pose, full.state.base_pose)
    assert follower.core.state.base_v_mps == pytest.approx(0.1, abs=1e-3)  # linear's cruise from 4 s
    assert follower.counters["robot_runs"] == 1 and follower.counters["base_steps"] == 5000


def test_a_new_robot_run_resets_the_base_and_a_late_join_catches_up_in_bounded_steps(linear):
    follower = BaseFollower(_core(linear), lambda s: (0.2, 0.0), max_steps=100)
    follower.on_robot_state(1, 250)  # joined late: 100 steps a state
    assert follower.core.tick == 100 and follower.counters["catching_up"] == 1
    follower.on_robot_state(1, 251)
    follower.on_robot_state(1, 252)
    assert follower.core.tick == 252
    assert follower.on_robot_state(1, 10) is None and follower.counters["robot_states_behind"] == 1
    follower.on_robot_state(2, 1)  # the robot reconnected: its clock from 0, the world from the start
    assert follower.core.tick == 1 and follower.counters["robot_runs"] == 2
    np.testing.assert_allclose(follower.core.state.base_pose[0], linear.base_start[0], atol=1e-6)


def test_mpc_commands_apply_once_newest_first(linear):
    follower = BaseFollower(_core(linear), lambda s: None, commanded=True)
    assert follower.on_base_cmd(0, (0.3, 0.0))
    assert not follower.on_base_cmd(0, (0.5, 0.0)) and follower.counters["base_cmd_stale"] == 1
    follower.on_robot_state(1, 50)
    assert 0.0 < follower.core.state.base_v_mps <= 0.3 + 1e-12
    msg = base_state_msg(follower.core.state, pb.BaseState(), clock_run_id=1, source="mpc")
    assert msg.tick == 50 and msg.header.sim_time_ns == 50_000_000 and msg.clock_run_id == 1
    assert msg.x == msg.x_true and msg.v == msg.v_true > 0 and msg.source == "mpc" and not msg.holding


def test_settings_pair_the_external_arm_with_the_robot_clock():
    with pytest.raises(ServicesError, match="--arm external .* --clock robot"):
        SimServiceConfig(arm="external")
    with pytest.raises(ServicesError, match="give both or neither"):
        SimServiceConfig(clock="robot")
    cfg = SimServiceConfig(arm="external", clock="robot")
    assert cfg.start_services() == []  # the arm's service waits for this sim, not the other way
    assert SimServiceConfig(arm="external", clock="robot", base_source="mpc").start_services() == ["mpc"]


def test_the_process_steps_on_the_robots_states_and_drops_malformed_ones():
    bus = peer_bus()
    cmd = ["services.registry", "sim", *bus.listen_args()]
    cmd += ["--arm", "external", "--clock", "robot", "--scenario", "linear", "--duration-s", "0"]
    got: list[pb.BaseState] = []
    status: list[pb.ServiceStatus] = []
    cond = threading.Condition()

    def on_base(sample: zenoh.Sample) -> None:
        m = pb.BaseState()
        m.ParseFromString(sample.payload.to_bytes())
        with cond:
            got.append(m)
            cond.notify_all()

    def on_status(sample: zenoh.Sample) -> None:
        m = pb.ServiceStatus()
        m.ParseFromString(sample.payload.to_bytes())
        with cond:
            status.append(m)
            cond.notify_all()

    def wait(what, why: str) -> None:
        with cond:
            assert cond.wait_for(what, 30.0), why

    with start(cmd, ready="irmpc sim: ready", timeout_s=60.0, name="base sim") as proc:
        with open_session(bus.config()) as session:
            subs = [
                session.declare_subscriber(bus.key("sim/base_state"), on_base),
                session.declare_subscriber(bus.key("sim/status"), on_status),
            ]
            pub = Publisher(session, bus.key("sim/state"), pb.RobotState, source="franka")
            try:
                wait(lambda: any(b.clock_run_id == 0 for b in got), "the start state before any robot state")
                assert got[0].tick == 0 and got[0].x == pytest.approx(-0.17)
                state = robot_state()
                state.header.run_id = 42
                for tick in (1, 2, 5, 6):
                    state.tick, state.header.sim_time_ns = tick, tick * 1_000_000
                    pub.put(state)
                wait(lambda: any(b.clock_run_id == 42 and b.tick == 6 for b in got), "stepped to tick 6")
                bad = pb.RobotState()
                bad.CopyFrom(state)
                bad.tick = 7
                del bad.q[:]  # no joints: not a RobotState a consumer takes
                pub.put(bad)
                pub.put_bytes(b"\xff\xff")
                state.tick = 8
                pub.put(state)
                wait(lambda: any(b.tick == 8 for b in got), "stepped on after the malformed ones")
                wait(
                    lambda: bool(status) and any("bad_input/length" in k for k in status[-1].counters),
                    "the malformed state counted",
                )
                counters = dict(status[-1].counters)
                assert any(k.startswith("bad_input/decode") for k in counters), counters
                assert proc.running()
                ours = [b for b in got if b.clock_run_id == 42]
                assert [b.tick for b in ours] == [1, 2, 5, 6, 8]
            finally:
                for s in subs:
                    s.undeclare()
        proc.stop()
    summary = proc.json_out()
    assert summary["arm"] == "external" and summary["ticks"] == 8 and summary["counters"]["robot_runs"] == 1
