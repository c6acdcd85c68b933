"""The sim with the arm elsewhere: `irmpc service sim --arm external --clock robot --scenario linear`.

While a real arm (the franka service, or anything else on the sim/state contract) publishes `sim/state`,
this sim runs the base alone: for each robot state it steps its base to that state's tick
(services/sim/core.BaseFollower: one physics tick per robot cycle, the Scout's velocity loop, the fidelity
profile's base lag, slip and localization as in the full sim) and publishes `sim/base_state` (BaseState),
which the arm's service folds into the states it publishes. So the base runs on the robot's clock (on a
robot the wall's; franky-sim's runs slower on a loaded host), and the arm controller, the IRM and the MPC
read sim/state as ever.

Base commands as the full sim's `--base-source`: `profile` (default) the scenario's scripted (v, ω) at the
robot time, `mpc` the newest `mpc/cmd_vel` (validated as the sim validates it: encoding, finite speeds, a
`for_tick` no later than the newest robot state and at most COMMAND_BEHIND_PERIODS + the base delay MPC
periods behind it, no vy for a base that cannot move sideways), `none` at rest. A robot state is taken as
every consumer takes it (encoding, the robot's joints, finite, finite values, a tick that continues the robot's run,
`StateSequence`); a new `header.run_id` (the robot reconnected: its clock started again) puts the base
back at the scenario's start. No torque is taken: the sim's own arm holds at the start pose. Never waits:
no robot state, no step (the base stands still with the robot's clock); before the first, its start state
goes out at 10 Hz (clock_run_id 0), for the arm's service to begin its run with. Holds `irmpc/<robot>/sim/alive`,
publishes `sim/status`, and prints one JSON summary line when it ends (the scenario's duration of robot
time, or `--duration-s`; <= 0: until stopped): services/sim/shell.serve runs it, as it runs the full sim.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import BadInput, BusConfig, Publisher, Shutdown, decode_put, service_of, watch_alive
from services.bus.liveliness import alive_key
from services.bus.validate import StateSequence, check_robot_state
from services.errors import ServicesError
from services.sim.core import BaseFollower, SimServiceConfig, base_state_msg, build_world, check_base_cmd_for
from services.sim.shell import SERVICE, wait_for_services
from sim.physics import base_command

log = logging.getLogger("irmpc.sim")
START_EVERY_S = 0.1  # the start state's period before the first robot state


class BaseOnlySim:
    """The shell: robot states in (each steps the base), base commands in, base states out; one lock."""

    def __init__(self, session: zenoh.Session, bus: BusConfig, cfg: SimServiceConfig, stop: Shutdown) -> None:
        if cfg.arm != "external":
            raise ServicesError(f"the base-only sim runs with --arm external, got --arm {cfg.arm}")
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.robot, self.scenario, self.profile, self.core = build_world(cfg)
        profile = self.scenario.base_profile
        if cfg.base_source == "profile":
            base_for = lambda s: profile.command(s.sim_time_ns * 1e-9)  # noqa: E731
        else:
            base_for = lambda s: None  # noqa: E731
        self.follower = BaseFollower(self.core, base_for, commanded=cfg.base_source == "mpc")
        self.bad = BadInput(log)
        self._lock = threading.Lock()
        self._sequence = StateSequence()
        self._robot_tick = -1  # the newest robot state's tick: the commands' clock
        self._behind_ticks = cfg.behind_ticks()
        self._cmds_received = 0
        self._n = cfg.run_ticks(self.scenario.duration_s, self.core.config.timestep_s)
        self.done = threading.Event()
        self._alive: set[str] = set()
        self._msg = pb.BaseState()
        self.run_id = time.time_ns()
        self._msg.header.run_id = self.run_id
        self._pub = Publisher(session, bus.key("sim/base_state"), pb.BaseState, source=SERVICE)
        self._subs = [
            session.declare_subscriber(bus.key("sim/state"), self._on_robot_state),
            session.declare_subscriber(bus.key("mpc/cmd_vel"), self._on_cmd),
        ]
        self._watch = watch_alive(session, alive_key(bus.namespace, "*"), self._on_alive)

    # ------------------------------------------------------------ Zenoh callbacks

    def _check_state(self, msg: pb.RobotState) -> None:
        check_robot_state(msg, self.robot.n_joints)
        self._sequence.check(int(msg.header.run_id), int(msg.tick))

    def _on_robot_state(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if self.done.is_set():
                return
            msg = decode_put(sample, pb.RobotState, self.bad, self._check_state)
            if msg is None:
                return
            run_id, tick = int(msg.header.run_id), int(msg.tick)
            if self._n is not None:
                tick = min(tick, self._n)
            state = self.follower.on_robot_state(run_id, tick)
            self._robot_tick = int(msg.tick)
            if state is None:
                return
            base_state_msg(
                state, self._msg, clock_run_id=run_id, source=self.cfg.base_source, fidelity=self.profile.name
            )
            self._pub.put(self._msg)
            if self._n is not None and state.tick >= self._n:
                self.done.set()

    def _check_cmd(self, msg: pb.BaseCmd) -> None:
        check_base_cmd_for(msg, self.core.robot.base.kind, self._robot_tick, self._behind_ticks)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        with self._lock:
            msg = decode_put(sample, pb.BaseCmd, self.bad, self._check_cmd)
            if msg is None:
                return
            self._cmds_received += 1
            self.follower.on_base_cmd(int(msg.for_tick), base_command(msg.v, msg.omega, msg.vy))

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(service_of(key))

    # ------------------------------------------------------------ the run

    def _missing(self, wanted: list[str]) -> list[str]:
        with self._lock:
            return [s for s in wanted if s not in self._alive]

    def wait_for_services(self) -> None:
        """Block until every service of cfg.start_services() holds its token (ServicesError after the
        timeout)."""
        wait_for_services(self.cfg, self.bus.namespace, self.stop, self._missing, self.stop.wait)

    def run(self) -> None:
        """Until the base has run the duration (robot time) or the service is stopped: the stepping is the
        callbacks'. Before the first robot state, the base's start state goes out every START_EVERY_S
        (clock_run_id 0: of no robot run yet): the arm's service waits for it before its tick 0, so the
        first state on the bus already has the base where it is."""
        while not self.stop.is_set() and not self.done.is_set():
            with self._lock:
                if self.follower.run_id is None:
                    base_state_msg(
                        self.core.state,
                        self._msg,
                        clock_run_id=0,
                        source=self.cfg.base_source,
                        fidelity=self.profile.name,
                    )
                    self._pub.put(self._msg)
            self.stop.wait(START_EVERY_S)
        self.done.set()

    def all_counters(self) -> dict[str, int]:
        with self._lock:
            out = {"published": self._pub.seq, "base_cmd_received": self._cmds_received}
            out.update(self.follower.counters)
            out.update(self.core.counters.as_dict())
            out.update(self.bad.counters())
        return out

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._watch.undeclare()

    def status_detail(self) -> str:
        return f"scenario {self.scenario.name}, base only (arm external), base {self.cfg.base_source}"

    def summary(self, wall_s: float) -> dict:
        """The JSON line the service prints when it ends (services/sim/shell.serve)."""
        sim_time_s = self.core.sim_time_ns * 1e-9
        return {
            "service": SERVICE,
            "arm": "external",
            "scenario": self.scenario.name,
            "clock": self.cfg.clock,
            "base_source": self.cfg.base_source,
            "fidelity": self.profile.name,
            "ticks": self.core.tick,
            "sim_time_s": sim_time_s,
            "wall_s": wall_s,
            "robot_time_per_wall_s": sim_time_s / wall_s if wall_s > 0 else 0.0,
            "final_base": [round(float(v), 6) for v in self.core.state.base_pose],
            "counters": self.all_counters(),
        }
