"""The arm service as a process: answers each state with the core's torque for that tick, publishes the EE
horizon on MPC ticks, and drops malformed states (counted in arm/status) without answering them; a state
the lockstep sim sends again (`sim/state_resend`) is answered again if it is the last one answered, dropped
if older, and a restarted arm answers it as its first (with the horizon of the MPC tick before it)."""

import threading
import time

import numpy as np
import zenoh

from schemas import irmpc_pb2 as pb
from services.arm.core import ArmController, measurement_from_sim
from services.bus import open_session, zenoh_encoding
from services.sim.service import state_to_msg
from sim.physics import SimCore
from sim.scenario import load_scenario
from tests.procs import start
from tests.services.loop_procs import arm_cmd, peer_bus


def test_arm_process_answers_states_publishes_horizons_and_drops_bad_input():
    sc = load_scenario("linear")
    bus = peer_bus()
    got: dict[str, list] = {"torque": [], "horizon": [], "status": []}
    cond = threading.Condition()

    def collect(name, cls):
        def on(sample: zenoh.Sample) -> None:
            m = cls()
            m.ParseFromString(sample.payload.to_bytes())
            with cond:
                got[name].append(m)
                cond.notify_all()

        return on

    def wait_for(name, n, timeout_s=30.0):
        end = time.monotonic() + timeout_s
        with cond:
            while len(got[name]) < n:
                left = end - time.monotonic()
                assert left > 0, f"only {len(got[name])} {name} messages"
                cond.wait(left)

    def matched(pub, timeout_s=30.0):
        """Wait until the arm's subscription reaches this session: a put before it is lost (its "ready"
        line can come first on a loaded machine)."""
        end = time.monotonic() + timeout_s
        while not pub.matching_status.matching:
            assert time.monotonic() < end, "the arm never subscribed"
            time.sleep(0.01)

    conf = bus.config()
    conf.connect, conf.listen = [], [bus.endpoint]  # this test is the sim's side: it listens
    with open_session(conf) as session:
        subs = [
            session.declare_subscriber(bus.key("arm/torque"), collect("torque", pb.ArmTorque)),
            session.declare_subscriber(bus.key("arm/ee_horizon"), collect("horizon", pb.EeHorizon)),
            session.declare_subscriber(bus.key("arm/status"), collect("status", pb.ServiceStatus)),
        ]
        pub = session.declare_publisher(bus.key("sim/state"), encoding=zenoh_encoding(pb.RobotState))
        again = session.declare_publisher(bus.key("sim/state_resend"), encoding=zenoh_encoding(pb.RobotState))
        with start(arm_cmd(bus, "--horizon-steps", "10"), ready="irmpc arm: ready", name="arm") as arm:
            core = SimCore(sc.build_model(), sc.base_start, sc.q_start)
            reference = ArmController(sc.trajectory, model=core.model)
            st = core.state
            expected = []
            older_st = prev_st = st
            matched(pub)
            matched(again)
            for k in range(60):
                pub.put(state_to_msg(st, pb.RobotState()).SerializeToString())
                wait_for("torque", k + 1)
                expected.append(reference.step(measurement_from_sim(st)).tau)
                older_st, prev_st = prev_st, st
                st = core.step(
                    np.array(got["torque"][-1].tau), sc.base_profile.command(st.sim_time_ns * 1e-9)
                )
            last_sent = state_to_msg(prev_st, pb.RobotState()).SerializeToString()
            again.put(last_sent)  # answered already: the same torque again
            wait_for("torque", 61)
            again.put(state_to_msg(older_st, pb.RobotState()).SerializeToString())  # older: dropped
            # bad input: undecodable bytes, a state with 6 joints, a state with a NaN
            pub.put(b"\x00\xff garbage")
            short = state_to_msg(st, pb.RobotState())
            del short.q[6]
            pub.put(short.SerializeToString())
            nan = state_to_msg(st, pb.RobotState())
            nan.qd[2] = float("nan")
            pub.put(nan.SerializeToString())
            time.sleep(1.5)  # the status comes at 1 Hz
            with cond:
                n_torques = len(got["torque"])
                status = got["status"][-1]
            arm.stop()
        with cond:
            first_horizons, got["horizon"] = got["horizon"], []
        # a restarted arm, the state of tick 60 sent again: its first, answered; the horizon of tick 50
        with start(arm_cmd(bus, "--horizon-steps", "10"), ready="irmpc arm: ready", name="arm2") as arm2:
            first = state_to_msg(st, pb.RobotState())
            matched(again)
            again.put(first.SerializeToString())
            wait_for("torque", n_torques + 1)
            wait_for("horizon", 1)
            arm2.stop()
        for s in subs:
            s.undeclare()
    assert got["torque"][60].for_tick == 59 and got["torque"][60].tau == got["torque"][59].tau
    assert n_torques == 61  # the older state sent again was dropped, unanswered
    assert got["torque"][61].for_tick == 60  # the restarted arm's answer
    assert [h.header.sim_time_ns for h in got["horizon"]] == [50_000_000]
    torques = got["torque"][:60]
    assert [t.for_tick for t in torques] == list(range(60))
    np.testing.assert_array_equal(np.array([t.tau for t in torques]), np.array(expected))
    assert [h.header.sim_time_ns for h in first_horizons] == [0, 50_000_000]
    h = first_horizons[1]
    assert len(h.T_world_ee) == 10 and len(h.twist) == 60
    assert list(h.sim_time_ns) == [50_000_000 + k * 50_000_000 for k in range(10)]
    smp = sc.trajectory.sample(0.05 + 9 * 0.05)
    assert abs(h.T_world_ee[9].x - smp.pos_m[0]) < 1e-12
    bad = sum(v for k, v in status.counters.items() if k.startswith("bad_input/"))
    assert bad == 3 and status.counters["torques"] == 60
    assert status.counters["answered_again"] == 1 and status.counters["states_resent"] == 2
