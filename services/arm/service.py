"""The arm service: `irmpc service arm --scenario linear`.

A thin shell around `services.arm.core.ArmController`: for every `sim/state` (RobotState) it
computes the torque and publishes `arm/torque` (ArmTorque, `for_tick` = the state's tick) from Zenoh's
callback thread, at once (no queue: the lockstep round trip is the loop's critical path). Every
`--mpc-period-ticks` ticks it also publishes `arm/ee_horizon` (EeHorizon): the desired EE poses and
twists over the MPC's horizon. Time comes only from the state's `header.sim_time_ns`, and the task's
time from it: the reference is the trajectory at the task time (services.arm.core.TaskClock), which
stops while a service of `--task-needs` (default: the base planner, `mpc` or `planner`) that was alive
has lost its liveliness token: the arm holds the pose the task had reached, the EE horizon holds it too,
and the task resumes from there when the service is back. The arm decides, from the liveliness events,
and applies them at tick boundaries (the next state it steps), not the sim: the reference lives here,
and a restarted arm picks up the task time from `RobotState.task_time_ns` (the newest torque's the sim
took). A run without a fault never pauses, so its task time is its sim time bit for bit.

Posture (whole-body planners): `planner/joint_plan` (JointPlan) messages are kept, and the newest plan
whose first row is at least one MPC period before the state (P = `--mpc-period-ticks`; with the sim's
one-period command delay the plan of MPC tick k starts at k + P and steers from k + 2P) gives the
controller its null-space posture target: the plan's joint angles
interpolated at the state's sim time, while that time is inside the plan. The period of delay makes
lockstep runs reproducible: the plan has P lockstep round trips to arrive, where "from tick k + 1" would
race the sim's next state. `--nullspace posture` makes the target replace the
manipulability gradient (α = 0 while a plan is fresh); `manip` (default) adds the two. A malformed plan is
counted and dropped.

A state is taken as services/bus/validate.py says (its encoding, 7 finite joints, finite values, a tick
that continues the sim's run: `StateSequence`); one that is not is counted (`bad_input/<reason>@<key>`),
logged once and dropped: no torque goes out for it. A new `header.run_id` means the sim restarted: the
controller resets. A joint plan is checked likewise (lengths, finite, stamped at most 4 MPC periods
after the newest state). Holds `irmpc/<robot>/arm/alive` and publishes
`arm/status` with its counters and step-time figures.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh
from google.protobuf.message import DecodeError

from schemas import irmpc_pb2 as pb
from services.arm.core import (
    NULLSPACE_MODES,
    ArmController,
    ArmControllerError,
    ArmGains,
    ArmMeasurement,
    HorizonSampler,
    PostureBook,
    TaskClock,
    joint_plan_from_msg,
    measurement_from_msg,
)
from services.bus import (
    BadInput,
    BusConfig,
    Publisher,
    Shutdown,
    StatusReporter,
    announce_ready,
    declare_alive,
    decode_checked,
    decode_put,
    open_session,
    service_of,
    watch_alive,
)
from services.bus.liveliness import alive_key
from services.bus.validate import (
    Rejected,
    StateSequence,
    check_encoding,
    check_joint_plan,
    check_robot_state,
    check_stamp,
)
from services.settings import (
    add_settings_arguments,
    load_robot_setting,
    robot_setting,
    setting,
    settings_from_args,
)
from services.stats import SERIES_KEEP, append_bounded, percentiles_us
from sim.errors import SimError
from sim.fidelity import ArmCompensation, load_profile
from sim.scenario import load_scenario

SERVICE = "arm"
log = logging.getLogger("irmpc.arm")


class ArmService:
    """Decode a state, step the controller, encode and publish; counters for the status."""

    def __init__(
        self,
        session: zenoh.Session,
        bus: BusConfig,
        controller: ArmController,
        *,
        mpc_period_ticks: int = 50,
        horizon_steps: int = 20,
        horizon_dt_s: float = 0.05,
        task_needs: tuple[str, ...] = (),
    ) -> None:
        self.controller = controller
        self._n_joints = controller.n_joints
        # a service's plans within 3 MPC periods say it works, whatever its token says (TaskClock)
        self.clock = TaskClock(task_needs, plan_window_ticks=3 * mpc_period_ticks)
        self.mpc_period_ticks = mpc_period_ticks
        self.horizon_steps, self.horizon_dt_s = horizon_steps, horizon_dt_s
        self.horizons = HorizonSampler(controller.trajectory, horizon_steps, horizon_dt_s)
        self.bad = BadInput(log)
        self.counters = {
            "states": 0,
            "torques": 0,
            "horizons": 0,
            "duplicates": 0,
            "resets": 0,
            "clamped": 0,
            "joint_plans": 0,
            "posture_ticks": 0,
            "task_paused_ticks": 0,
            "task_pauses": 0,
            "plans": 0,
            "liveliness_excused": 0,
            "states_resent": 0,
            "answered_again": 0,
        }
        self._plans = PostureBook(mpc_period_ticks)  # the joint plans received; the newest started is active
        self._plans_lock = threading.Lock()
        self._sequence = StateSequence()  # states continue the sim's run; a new run_id is a restart
        self._last_tick = -1
        self._last_sim_time_ns = 0
        self._lock = threading.Lock()
        self._step_us: list[float] = []
        self._torque = pb.ArmTorque()
        self._state = pb.RobotState()
        self._last_horizon: pb.EeHorizon | None = None
        self._pub = Publisher(session, bus.key("arm/torque"), pb.ArmTorque, source=SERVICE)
        self._hpub = Publisher(session, bus.key("arm/ee_horizon"), pb.EeHorizon, source=SERVICE)
        self._sub = session.declare_subscriber(bus.key("sim/state"), self._on_state)
        self._resend_sub = session.declare_subscriber(bus.key("sim/state_resend"), self._on_resent)
        self._plan_sub = session.declare_subscriber(bus.key("planner/joint_plan"), self._on_joint_plan)
        # the base planner's plans: the evidence, beside its token, that the service the task needs works
        self._mpc_plan_sub = (
            session.declare_subscriber(bus.key("mpc/plan"), self._on_mpc_plan) if task_needs else None
        )
        self._watch = (
            watch_alive(session, alive_key(bus.namespace, "*"), self._on_alive) if task_needs else None
        )

    def _on_alive(self, key: str, alive: bool) -> None:
        service = service_of(key)
        with self._lock:  # taken by the task clock at the next state's tick (TaskClock)
            self.clock.set_alive(service, alive)
        if service in self.clock.needs:
            log.info(
                "%s %s: the task %s",
                service,
                "back" if alive else "gone",
                "goes on" if alive else "pauses (unless its plans keep coming)",
            )

    def _on_mpc_plan(self, sample: zenoh.Sample) -> None:
        now_ns = self._last_sim_time_ns if self._last_tick >= 0 else None
        msg = decode_put(
            sample,
            pb.MpcPlan,
            self.bad,
            lambda m: check_stamp("header.sim_time_ns", m.header.sim_time_ns, now_ns),
        )
        if msg is None:
            return
        with self._lock:  # read by the task clock at the next state's tick
            self.clock.on_plan(msg.header.source, msg.header.sim_time_ns)
            self.counters["plans"] += 1

    def _on_joint_plan(self, sample: zenoh.Sample) -> None:
        now_ns = self._last_sim_time_ns if self._last_tick >= 0 else None
        plan = decode_checked(
            sample,
            pb.JointPlan,
            self.bad,
            lambda msg: joint_plan_from_msg(msg, self._n_joints),
            ArmControllerError,
            check=lambda msg: check_joint_plan(msg, self._n_joints, now_ns),
        )
        if plan is None:
            return
        with self._plans_lock:
            self._plans.add(plan)
            self.counters["joint_plans"] += 1

    def posture_target(self, sim_time_ns: int, tick: int) -> np.ndarray | None:
        """The posture target at a state's sim time: the newest plan made at least one MPC period before
        it (tick), if the plan still covers that time."""
        with self._plans_lock:
            return self._plans.target(sim_time_ns, tick)

    def _on_state(self, sample: zenoh.Sample) -> None:
        self._take_state(sample, resent=False)

    def _on_resent(self, sample: zenoh.Sample) -> None:
        """A state the lockstep sim sent again (`sim/state_resend`): this arm came back (restarted, or
        its bus did) and owes it an answer. One it answered already is answered again with the same
        torque (the first answer may have been lost with the bus); one before it is dropped."""
        self._take_state(sample, resent=True)

    def _take_state(self, sample: zenoh.Sample, *, resent: bool) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        with self._lock:  # one state at a time, in order
            msg = self._state
            key = str(sample.key_expr)
            try:
                check_encoding(sample.encoding, pb.RobotState)
                try:
                    msg.ParseFromString(sample.payload.to_bytes())
                except DecodeError as exc:
                    raise Rejected("decode", f"not a RobotState: {exc}") from None
                check_robot_state(msg, self._n_joints)
                meas = measurement_from_msg(msg, self._n_joints)
                if resent and self._sequence.run_id == msg.header.run_id and meas.tick <= self._last_tick:
                    self.counters["states_resent"] += 1
                    if meas.tick == self._last_tick:
                        self._answer_again(meas.tick)
                    return
                seen = self._sequence.check(int(msg.header.run_id), meas.tick)
            except Rejected as exc:
                self.bad.reject(key, exc)
                return
            except ArmControllerError as exc:
                self.bad.reject(key, Rejected("bad_value", f"bad RobotState: {exc}"))
                return
            counters = self.counters
            counters["states"] += 1
            counters["states_resent"] += resent
            if seen == "duplicate":
                counters["duplicates"] += 1
                return
            if seen == "restart":  # the sim announced a new run
                self.controller.reset()
                with self._plans_lock:
                    self._plans.clear()  # plans of the previous run
                counters["resets"] += 1
            self._last_tick = meas.tick
            self._last_sim_time_ns = meas.sim_time_ns
            if msg.task_time_ns > 0:  # a restarted arm: the task goes on from the killed one's time
                self.clock.start_at(meas.tick, meas.sim_time_ns, int(msg.task_time_ns))
            task_ns, paused = self.clock.at_tick(meas.tick, meas.sim_time_ns)
            counters["task_paused_ticks"], counters["task_pauses"] = (
                self.clock.paused_ticks,
                self.clock.pauses,
            )
            counters["liveliness_excused"] = self.clock.excused
            t0 = time.perf_counter()
            # no plan, no lock to take (one arriving now counts from the next state, as under the lock)
            q_posture = self.posture_target(meas.sim_time_ns, meas.tick) if self._plans else None
            if q_posture is not None:
                counters["posture_ticks"] += 1
            try:
                cmd = self.controller.step(meas, task_ns * 1e-9, q_posture, hold=paused)
            except ArmControllerError as exc:
                self.bad.record(str(sample.key_expr), str(exc))
                return
            append_bounded(self._step_us, (time.perf_counter() - t0) * 1e6)
            out = self._torque
            out.header.sim_time_ns = meas.sim_time_ns
            out.header.wall_time_ns = 0
            out.for_tick = meas.tick
            out.tau[:] = cmd.tau.tolist()
            ref = out.T_world_ee_ref
            ref.x, ref.y, ref.z = cmd.ref_pos_m.tolist()
            ref.qw, ref.qx, ref.qy, ref.qz = cmd.ref_quat_wxyz.tolist()
            out.manipulability = cmd.manipulability
            out.ee_pos_err_m = cmd.pos_err_m
            out.ee_rot_err_rad = cmd.rot_err_rad
            out.task_time_ns, out.task_paused = task_ns, paused
            self._pub.put(out)
            counters["torques"] += 1
            if cmd.clamped:
                counters["clamped"] += 1
            if meas.tick % self.mpc_period_ticks == 0:
                self._publish_horizon(meas.sim_time_ns, task_ns, paused)
            elif seen in ("first", "restart") and meas.tick > 0:
                # joined mid-run (restarted): the MPC tick before may still wait for its horizon, which
                # the killed arm may not have sent; the one this arm tracks from, stamped at that tick
                back_ns = (meas.tick % self.mpc_period_ticks) * (meas.sim_time_ns // meas.tick)
                self._publish_horizon(meas.sim_time_ns - back_ns, task_ns, paused)

    def _answer_again(self, tick: int) -> None:
        """The last torque (and, on an MPC tick, horizon) again, as they went out (under self._lock)."""
        self._pub.put(self._torque)
        self.counters["answered_again"] += 1
        if tick % self.mpc_period_ticks == 0 and self._last_horizon is not None:
            self._hpub.put(self._last_horizon)

    def _publish_horizon(self, sim_time_ns: int, task_ns: int | None = None, paused: bool = False) -> None:
        """The EE reference over the horizon, stamped in sim time, from the task time on (a paused task:
        the pose it holds, at rest, over the whole horizon; services.arm.core.HorizonSampler)."""
        self._last_horizon = self.horizons.message(sim_time_ns, task_ns, paused)
        self._hpub.put(self._last_horizon)
        self.counters["horizons"] += 1

    def all_counters(self) -> dict[str, int]:
        with self._lock:
            out = dict(self.counters)
            out.update(percentiles_us(self._step_us, "step", us_per_value=1.0, newest=SERIES_KEEP))
        out.update(self.bad.counters())
        return out

    def sim_time_ns(self) -> int:
        return self._last_sim_time_ns

    def close(self) -> None:
        if self._watch is not None:
            self._watch.undeclare()
        self._sub.undeclare()
        self._resend_sub.undeclare()
        self._plan_sub.undeclare()
        if self._mpc_plan_sub is not None:
            self._mpc_plan_sub.undeclare()


def warm_up(controller: ArmController, scenario: object) -> None:
    """One step on the scenario's start state (first calls are slow), then a reset: the first answer
    the sim waits for comes at the usual speed."""
    n = controller.n_joints
    meas = ArmMeasurement(0, 0, np.asarray(scenario.base_start), 0.0, 0.0, scenario.q_start, np.zeros(n))
    for _ in range(3):
        controller.step(meas)
    controller.reset()


@dataclass(frozen=True)
class ArmSettings:
    """The arm service's settings: the controller's gains it exposes, the scenario, the EE horizon."""

    robot: str | None = robot_setting()
    scenario: str = setting("linear", "linear | spray | inspection | FILE.toml")
    alpha: float = setting(ArmGains.alpha, "null-space manipulability gain")
    beta: float = setting(ArmGains.beta, "null-space damping [1/s]")
    nullspace: str = setting(
        "manip",
        "null-space objective: manip (manipulability gradient, plus a joint plan's posture when one comes) "
        "or posture (a whole-body planner's joint plan alone while it is fresh)",
        choices=NULLSPACE_MODES,
    )
    k_posture: float = setting(ArmGains.k_posture, "null-space pull toward the joint plan's posture [1/s²]")
    kp: float = setting(ArmGains.kp_pos, "task-space stiffness [1/s²] (pos and rot)")
    kd: float = setting(ArmGains.kd_pos, "task-space damping [1/s] (pos and rot)")
    mpc_period_ticks: int = setting(50, "EE horizon every N ticks")
    horizon_steps: int = setting(20, "EE horizon steps")
    horizon_dt_s: float = setting(0.05, "EE horizon step [s]")
    # not the sim: while it is down no state comes and sim time stands still (a resumed sim goes on from
    # its checkpoint), and its token leaves with the run's last state, which must not count as a pause
    task_needs: str = setting(
        "mpc,planner",
        "services the task needs, comma-separated: while one of them that was alive is gone, the task "
        "pauses (the reference holds still) and it resumes when the service is back; empty: never pauses",
    )
    # the sim's profile: the controller takes only its `arm_compensation` (what it does about a real plant)
    fidelity: str = setting(
        "ideal", "the sim's fidelity profile (ideal | realistic | FILE.toml): its [arm_compensation] table"
    )

    def __post_init__(self) -> None:
        try:
            self.compensation()  # a bad profile fails here, before anything runs
        except SimError as exc:
            raise ArmControllerError(str(exc)) from None

    def compensation(self) -> ArmCompensation:
        """The profile's `arm_compensation` (sim.fidelity.FidelityError when the profile is bad)."""
        return load_profile(self.fidelity).arm_compensation

    def gains(self) -> ArmGains:
        return ArmGains(
            kp_pos=self.kp,
            kd_pos=self.kd,
            kp_rot=self.kp,
            kd_rot=self.kd,
            alpha=self.alpha,
            beta=self.beta,
            k_posture=self.k_posture,
        )


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_settings_arguments(parser, ArmSettings)
    return parser


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    bus = BusConfig.from_args(args)
    settings = settings_from_args(ArmSettings, args)
    robot = load_robot_setting(settings.robot)
    scenario = load_scenario(settings.scenario, robot)
    gains = settings.gains()
    controller = ArmController(
        scenario.trajectory,
        gains,
        robot=robot,
        nullspace=settings.nullspace,
        compensation=settings.compensation(),
    )
    warm_up(controller, scenario)
    stop = Shutdown.install()
    with open_session(bus) as session:
        svc = ArmService(
            session,
            bus,
            controller,
            mpc_period_ticks=settings.mpc_period_ticks,
            horizon_steps=settings.horizon_steps,
            horizon_dt_s=settings.horizon_dt_s,
            task_needs=tuple(n.strip() for n in settings.task_needs.split(",") if n.strip()),
        )
        token = declare_alive(session, bus.namespace, SERVICE)
        status = StatusReporter(session, bus, SERVICE, counters=svc.all_counters, sim_time_ns=svc.sim_time_ns)
        status.detail = (
            f"scenario {scenario.name}, alpha {gains.alpha}, beta {gains.beta}, nullspace {settings.nullspace}, "
            f"k_posture {gains.k_posture}, compensation {controller.compensation}"
        )
        status.start()
        announce_ready(SERVICE)
        stop.wait()
        status.stop()
        token.undeclare()
        svc.close()
    return 0
