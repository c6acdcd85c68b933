"""The sim service: its settings, the state encoding, and bad input over a real bus (the test plays arm
and MPC through their liveliness tokens and sends NaN, infinite, out-of-range and undecodable commands)."""

import threading

import numpy as np
import pytest
import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import declare_alive, open_session
from services.errors import ServicesError
from services.sim_service import SimServiceConfig, state_to_msg
from sim.physics import SimCore
from sim.robot import load_robot
from tests.procs import start
from tests.services.loop_procs import peer_bus, sim_cmd


def test_settings_are_checked_with_the_valid_choices():
    with pytest.raises(ServicesError, match="valid: lockstep, realtime"):
        SimServiceConfig(clock="fast")
    with pytest.raises(ServicesError, match="valid: profile, mpc, none"):
        SimServiceConfig(base_source="joystick")
    with pytest.raises(ServicesError, match="mpc_period_ticks"):
        SimServiceConfig(mpc_period_ticks=0)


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
    bad_cmds = [(float("nan"), 0.0), (50.0, 0.0), (0.0, float("-inf")), (0.1, 30.0)]
    seen: list[pb.RobotState] = []
    lock = threading.Lock()
    with open_session(bus.config()) as session:
        tq = session.declare_publisher(bus.key("arm/torque"))
        cq = session.declare_publisher(bus.key("mpc/cmd_vel"))

        def on_state(sample: zenoh.Sample) -> None:
            m = pb.RobotState()
            m.ParseFromString(sample.payload.to_bytes())
            with lock:
                seen.append(m)
            k = m.tick
            if k % 50 == 0:
                cmd = bad_cmds[(k // 50) % len(bad_cmds)]
                cq.put(pb.BaseCmd(v=cmd[0], omega=cmd[1], for_tick=k).SerializeToString())
            if k % 97 == 5:
                tq.put(b"\xff\x00 not protobuf")  # undecodable: counted, dropped; the tick times out
            tau = bad_taus[k % len(bad_taus)] if k % 3 else [0.5] * 7
            tq.put(pb.ArmTorque(tau=tau, for_tick=k).SerializeToString())

        sub = session.declare_subscriber(bus.key("sim/state"), on_state)
        tokens = [declare_alive(session, bus.robot, "arm"), declare_alive(session, bus.robot, "mpc")]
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
    assert c["torque_rejected"] > 0 and c["torque_clamped"] > 0
    assert c["base_rejected"] > 0 and c["base_clamped"] > 0
    assert any(k.startswith("bad_input/") for k in c)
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
