"""The franka service's 1 kHz loop against franky-sim: cycle times, late cycles and torque-signal ages.

`irmpc bench franka --json` starts franky-sim on a loopback address and the franka service (peer bus, a free
port), and answers every state it publishes from this process with a holding torque (the controller's
gravity plus a joint PD about the first state: what an arm controller's reply costs on the bus, not its
maths) for `--duration-s` of robot time; then stops the service and reports what it measured:

* `cycle_us`: the service's work in the motion's callback per robot cycle (map the state, the core's torque,
  set it, publish the state) [µs]; `late_cycles`: cycles whose work took longer than the 1 ms cycle;
* `torque_age_ms`: robot cycles between the state a command answered and the cycle that applied it [ms];
* `missed_cycles`: robot ticks no callback saw; `robot_time_per_wall`: franky-sim's pace (its Python loop
  runs slower than real time on a loaded host, and every figure is in its time).
"""

from __future__ import annotations

import argparse
import signal
import threading
import time

import numpy as np
import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import BusConfig, Publisher, open_session
from services.errors import ServicesError
from services.franka.service import ArmModel
from services.franka.simulator import franky_sim, loopback_host
from services.procs import free_port, loopback, start
from sim.robot import load_robot

KP_NM_PER_RAD, KD_NMS_PER_RAD = 40.0, 4.0  # the hold's joint PD


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration-s", type=float, default=5.0, help="robot time to run [s] (default 5)")
    parser.add_argument("--timeout-s", type=float, default=120.0, help="wall-clock bound on the run [s]")


class _HoldingArm:
    """Answers each state with gravity + a joint PD about the first state; counts the round trips."""

    def __init__(self, session: zenoh.Session, bus: BusConfig, model: ArmModel) -> None:
        self.model = model
        self.q0: np.ndarray | None = None
        self.first_tick: int | None = None
        self.tick = -1
        self.got = threading.Event()
        self._pub = Publisher(session, bus.key("arm/torque"), pb.ArmTorque, source="arm")
        self._sub = session.declare_subscriber(bus.key("sim/state"), self._on_state)
        self._cmd = pb.ArmTorque()

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = pb.RobotState()
        msg.ParseFromString(sample.payload.to_bytes())
        q, qd = np.array(msg.q), np.array(msg.qd)
        if self.q0 is None:
            self.q0, self.first_tick = q, msg.tick
        tau = self.model.gravity(q) + KP_NM_PER_RAD * (self.q0 - q) - KD_NMS_PER_RAD * qd
        self._cmd.for_tick = msg.tick
        self._cmd.tau[:] = tau.tolist()
        self._pub.put(self._cmd)
        self.tick = msg.tick
        self.got.set()

    def close(self) -> None:
        self._sub.undeclare()


def run(args: argparse.Namespace) -> dict:
    host = loopback_host()
    endpoint = loopback(free_port())
    bus = BusConfig(mode="peer", connect=[endpoint], namespace=f"bench{time.time_ns() % 10**9}")
    model = ArmModel(load_robot())
    svc_cmd = [
        "services.registry",
        "franka",
        *("--mode", "peer", "--listen", endpoint, "--namespace", bus.namespace),
        *("--robot-ip", host, "--realtime-config", "ignore"),
    ]
    with franky_sim(host), start(svc_cmd, ready="irmpc franka: ready", timeout_s=60.0, name="franka") as svc:
        with open_session(bus) as session:
            arm = _HoldingArm(session, bus, model)
            try:
                if not arm.got.wait(args.timeout_s):
                    raise ServicesError(f"bench franka: no state from the service\n{svc.output()}")
                wall0, tick0 = time.perf_counter(), arm.tick
                end = wall0 + args.timeout_s
                n_ticks = int(round(args.duration_s * 1000))
                while arm.tick - tick0 < n_ticks and time.perf_counter() < end:
                    time.sleep(0.05)
                wall_s, ticks = time.perf_counter() - wall0, arm.tick - tick0
            finally:
                arm.close()
        svc.stop(signal.SIGINT, timeout_s=20.0)
        out = svc.json_out()
    return {
        "robot_time_s": ticks / 1000.0,
        "wall_s": round(wall_s, 3),
        "robot_time_per_wall": round(ticks / 1000.0 / wall_s, 3) if wall_s > 0 else 0.0,
        "cycles": out["cycles"],
        "late_cycles": out["late_cycles"],
        "missed_cycles": out["missed_cycles"],
        "cycle_us": out["cycle_us"],
        "torque_age_ms": out["torque_age_ms"],
        "holds": out["counters"].get("holds", 0),
        "hold_cycles": out["counters"].get("hold_cycles", 0),
        "ramped_cycles": out["counters"].get("ramped_cycles", 0),
    }
