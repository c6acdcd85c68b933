"""The franka service: `irmpc service franka --robot-ip IP` drives a real Panda or FR3 (or franky-sim).

A thin shell around services/franka/core.py, through franky (franky-control, whose wheel bundles libfranka:
no libfranka build, Python bindings of the whole torque interface, `SimpleTorqueMotion` with its signal
watchdog and torque-rate guard). It connects, runs one `SimpleTorqueMotion` and, in the motion's callback
at every robot cycle (1 kHz, the robot's clock): maps the robot state to a RobotState and publishes it on
`sim/state` (the contract the sim's arm half keeps: q, q̇, measured τ, the EE from the robot's own O_T_EE,
ticks and stamps from the robot's time), then sets the cycle's torque from the newest fresh `arm/torque`
(core.TorquePath: the gravity the Franka adds taken off, rate-limited, refused beyond the joint limits,
held by damping when stale). Holds `irmpc/<robot>/franka/alive`, publishes `franka/status` (the link's
state: connecting, running, fault, disconnected, with the reason; the robot's mode and errors; counters:
cycles, late_cycles, refused, holds, cycle and torque-age percentiles) at 1 Hz.

The base: this service moves none. With `--base standing` (default) its states carry the base at
`--base-pose` at rest (an arm on a table, or a base that stands); with `--base sim` a base-only sim (`irmpc
service sim --arm external --clock robot`) steps a base on this service's ticks and publishes
`sim/base_state`, and each state carries its newest one moved on to the cycle's tick (core.BaseTrack: base
fields, the EE in the world through that base; stale after `--base-timeout-ms`: held where it was). One
clock: the robot's. Ticks and sim time are the robot's cycles, the base sim steps to them, and the task time
in the states is that time (a scripted or standing base; with the MPC's base, the newest torque's task time,
as the sim echoes it), so the base's script, the arm's reference and its physics stay in step even when
franky-sim's robot time runs slower than the wall's. Tick 0 of a run waits for `--wait-for` (the arm
controller, the base sim: their tokens) and, with `--base sim`, the base's first state: until then the
robot is held and no state goes out. A torque motion that ends (a reflex, the franky signal timeout when this loop
itself stalled) is a fault: after `--retry-ms` the automatic error recovery and a new motion; the
connection lost (the server gone: libfranka's UDP timeout, ~1 s) is `disconnected`: the service says so,
publishes nothing on sim/state (the arm controller's watchdog sees no state), and reconnects every
`--reconnect-ms`; it never exits on it.

Against franky-sim (a libfranka protocol server, MuJoCo inside, on loopback):
`franky-sim -s mujoco --hostname 127.0.0.1` then `irmpc service franka --robot-ip 127.0.0.1
--realtime-config ignore`. On a robot: the FCI's address, a PREEMPT_RT kernel, `--realtime-config
enforce` (the default).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from dataclasses import dataclass

import mujoco
import numpy as np
import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import (
    BadInput,
    BusConfig,
    Publisher,
    Shutdown,
    StatusReporter,
    announce_ready,
    declare_alive,
    decode_put,
    open_session,
    service_of,
    watch_alive,
)
from services.bus.liveliness import alive_key
from services.bus.validate import Rejected, check_arm_torque, check_base_state
from services.errors import ServicesError
from services.franka.core import (
    ARM_JOINTS,
    CYCLE_S,
    TORQUE_RATE_MAX_NMPS,
    BaseAt,
    BaseTrack,
    FrankaError,
    FrankaLimits,
    FrankaState,
    Mount,
    Recovery,
    Refused,
    TorquePath,
    fill_state_msg,
    franka_state,
)
from services.settings import (
    add_settings_arguments,
    comma_list,
    load_robot_setting,
    robot_setting,
    setting,
    settings_from_args,
)
from services.stats import SERIES_KEEP, append_bounded, median_p99
from sim.errors import SimError
from sim.model import build_model, dof_index, qpos_index
from sim.robot import Robot

try:  # optional: the service needs it, the rest of the project does not
    import franky
except ModuleNotFoundError:  # pragma: no cover - depends on the environment
    franky = None

SERVICE = "franka"
log = logging.getLogger("irmpc.franka")
REALTIME_CONFIGS: tuple[str, ...] = ("enforce", "ignore")
BASES: tuple[str, ...] = ("standing", "sim")
HOME_TOLERANCE_RAD = 0.05  # the home move's end, per joint: further off, it stopped short (homed again)
_IDLE_PUBLISH_S = 0.01  # in a fault the robot's state goes out at 100 Hz (the arm controller sees it hold)


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v.strip()]


@dataclass(frozen=True)
class FrankaSettings:
    """The franka service's settings; its fields make the flags (services/settings.py)."""

    robot_ip: str = setting("", "the robot's FCI address (franky-sim: the address it prints, 127.0.0.1)")
    # the gravity taken off must be the one the arm controller added: its robot file, not the robot's
    robot: str | None = robot_setting()
    realtime_config: str = setting(
        "enforce",
        "libfranka's realtime check: enforce (a robot, PREEMPT_RT) | ignore (franky-sim)",
        choices=REALTIME_CONFIGS,
    )
    # the sim's arm watchdog is 5 ms of sim time; a real bus and a Python controller on a shared host
    # need a little more before the arm holds
    arm_timeout_s: float = setting(
        0.010, "a torque command older than this holds the arm [ms]", flag="--arm-timeout-ms", scale=1e-3
    )
    signal_timeout_s: float = setting(
        0.05,
        "franky's torque-signal watchdog: this loop stalled this long ends the motion [ms]",
        flag="--signal-timeout-ms",
        scale=1e-3,
    )
    retry_s: float = setting(
        0.2, "after a fault, wait this long before recovering [ms]", flag="--retry-ms", scale=1e-3
    )
    reconnect_s: float = setting(
        1.0, "while disconnected, try again this often [ms]", flag="--reconnect-ms", scale=1e-3
    )
    # on a robot, moving by itself at start is the operator's call: off unless asked for
    home: bool = setting(
        False, "move to the robot file's home pose (franky JointMotion) before the first torque motion"
    )
    home_dynamics_factor: float = setting(
        0.1, "the home move's share of the robot's velocity/acceleration/jerk limits"
    )
    base_pose: list[float] = setting(
        None,
        "--base standing: the base's pose in the world, x,y,yaw [m, m, rad]",
        parse=_floats,
        default_factory=lambda: [0.0, 0.0, 0.0],
    )
    # sim: a base-only sim (`irmpc service sim --arm external --clock robot`) steps a base on this
    # service's ticks and publishes sim/base_state; the states carry it, the EE in the world through it
    base: str = setting(
        "standing",
        "the base in the states: standing (at --base-pose) | sim (a base-only sim's sim/base_state)",
        choices=BASES,
    )
    base_timeout_s: float = setting(
        0.1,
        "--base sim: a base state this far behind the robot's tick is stale, the base held where it was [ms]",
        flag="--base-timeout-ms",
        scale=1e-3,
    )
    # tick 0 of a run waits for these (as the sim's --wait-for): the arm controller's reference starts at
    # the run's start, and the base sim's script with it; with --base sim also for the base's first state
    wait_for: list[str] = setting(
        None,
        "comma-separated services whose tokens tick 0 waits for (the robot held, no state out); with "
        "--base sim also the base's first state",
        parse=comma_list,
        default_factory=list,
    )
    home_q: list[float] | None = setting(
        None,
        "--home: the joint angles to move to, 7 values [rad] (default the robot file's home; a scenario's "
        "start, e.g. --home-q=0,-0.4,...: the = form for a leading minus)",
        parse=_floats,
    )

    def __post_init__(self) -> None:
        if not self.robot_ip:
            raise ServicesError("franka: --robot-ip is required (the robot's FCI address, or franky-sim's)")
        if self.base not in BASES:
            raise ServicesError(f"franka: --base {self.base!r}; valid: {', '.join(BASES)}")
        if not self.base_timeout_s >= CYCLE_S:
            raise ServicesError(
                f"franka: --base-timeout-ms must be >= 1 (a robot cycle), got {self.base_timeout_s * 1e3}"
            )
        if self.home_q is not None and len(self.home_q) != ARM_JOINTS:
            raise ServicesError(f"franka: --home-q takes {ARM_JOINTS} joint angles, got {self.home_q}")
        if len(self.base_pose) != 3:
            raise ServicesError(f"franka: --base-pose takes x,y,yaw, got {self.base_pose}")
        if not 0.0 < self.home_dynamics_factor <= 1.0:
            raise ServicesError(
                f"franka: --home-dynamics-factor must be in (0, 1], got {self.home_dynamics_factor}"
            )
        if not self.arm_timeout_s >= CYCLE_S:
            raise ServicesError(
                f"franka: --arm-timeout-ms must be >= 1 (a robot cycle), got {self.arm_timeout_s * 1e3}"
            )

    def limits(self) -> FrankaLimits:
        return FrankaLimits(arm_timeout_ticks=int(round(self.arm_timeout_s / CYCLE_S)))


class ArmModel:
    """The controller's model of the arm (the robot file's, in MuJoCo): g(q) and M(q) on the arm's joints,
    with the base at rest. Only what a cycle needs is computed: gravity (kinematics, com positions, RNE
    without velocity or acceleration) for a fresh command, the mass matrix (composite rigid bodies) for a
    hold. Called from the control callback only (one thread)."""

    def __init__(self, robot: Robot) -> None:
        self.model = build_model(robot)
        self.data = mujoco.MjData(self.model)
        self._qpos = qpos_index(self.model, robot)[1]
        self._dofs = dof_index(self.model, robot)[1]
        self._ix = np.ix_(self._dofs, self._dofs)
        self._M = np.zeros((self.model.nv, self.model.nv))
        self._g = np.zeros(self.model.nv)
        self._q_at: np.ndarray | None = None  # where the kinematics are
        self._crb_at: np.ndarray | None = None  # where the composite inertias are

    def _at(self, q: np.ndarray) -> None:
        if self._q_at is not None and np.array_equal(self._q_at, q):
            return
        m, d = self.model, self.data
        d.qpos[self._qpos] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        self._q_at = np.array(q)
        self._crb_at = None

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) (7,) [N·m]: the bias forces at rest."""
        self._at(q)
        mujoco.mj_rne(self.model, self.data, 0, self._g)
        return self._g[self._dofs]

    def mass(self, q: np.ndarray) -> np.ndarray:
        """M(q) (7, 7) [kg m²] of the arm's joints."""
        self._at(q)
        if self._crb_at is None:
            mujoco.mj_crb(self.model, self.data)
            mujoco.mj_fullM(self.model, self.data, self._M)
            self._crb_at = self._q_at
        return self._M[self._ix]


class FrankaService:
    """The shell: the bus side (sim/state out, arm/torque in) and the robot side (franky), one lock between."""

    def __init__(self, session: zenoh.Session, bus: BusConfig, cfg: FrankaSettings, stop: Shutdown) -> None:
        if franky is None:
            raise ServicesError("the franka service needs franky (pip install franky-control==2.0.0)")
        self.cfg, self.stop = cfg, stop
        robot = load_robot_setting(cfg.robot)
        self.n_joints = robot.n_joints
        try:
            self.q_home = robot.q_home if cfg.home_q is None else robot.check_q(cfg.home_q)
        except SimError as exc:
            raise ServicesError(f"franka: --home-q: {exc}") from None
        self._homed = False
        self.arm_model = ArmModel(robot)
        self.mount = Mount(robot.T_base_armbase, robot.T_flange_tool)
        self.path = TorquePath(self.arm_model.gravity, self.arm_model.mass, cfg.limits())
        self.recovery = Recovery(retry_s=cfg.retry_s, reconnect_s=cfg.reconnect_s)
        self.bad = BadInput(log)
        self.last_refusal = ""  # the newest refused command's reason, for the status
        self._lock = threading.Lock()  # over the path, the tick origin, the message
        self._robot: object | None = None
        self._motion: object | None = None
        self._msg = pb.RobotState()
        self.run_id = time.time_ns()
        self._msg.header.run_id = self.run_id
        self._origin_ms: int | None = None  # the robot time of tick 0
        self._last_tick = -1
        self._last_state: FrankaState | None = None
        self._cycle_us: list[float] = []
        self._torque_age_ms: list[float] = []
        self.counters = {"cycles": 0, "late_cycles": 0, "missed_cycles": 0, "published": 0, "motions": 0}
        self._pub = Publisher(session, bus.key("sim/state"), pb.RobotState, source=SERVICE)
        self._standing = BaseAt.standing(cfg.base_pose)
        self.base_track = BaseTrack(timeout_ticks=int(round(cfg.base_timeout_s / CYCLE_S)))
        self._task_time_ns = 0  # the newest ArmTorque's (echoed when the base takes the MPC's commands)
        self._alive: set[str] = set()
        self._subs = [session.declare_subscriber(bus.key("arm/torque"), self._on_torque)]
        if cfg.base == "sim":
            self._subs.append(session.declare_subscriber(bus.key("sim/base_state"), self._on_base_state))
        self._watch = watch_alive(session, alive_key(bus.namespace, "*"), self._on_alive)

    # ------------------------------------------------------------ the bus side

    def _on_torque(self, sample: zenoh.Sample) -> None:
        msg = decode_put(sample, pb.ArmTorque, self.bad, lambda m: check_arm_torque(m, self.n_joints))
        if msg is None:
            return
        with self._lock:
            try:
                self.path.command(msg.tau, int(msg.for_tick))
                self._task_time_ns = max(0, int(msg.task_time_ns))
            except Refused as exc:
                self.last_refusal = str(exc)
                self.bad.record(f"{exc.reason}@{sample.key_expr}", str(exc))

    def _on_base_state(self, sample: zenoh.Sample) -> None:
        msg = decode_put(sample, pb.BaseState, self.bad, check_base_state)
        if msg is None:
            return
        with self._lock:
            try:
                self.base_track.take(msg, self.run_id, self._last_tick)
            except FrankaError as exc:
                self.bad.reject(str(sample.key_expr), Rejected("tick_ahead", str(exc)))

    def _on_alive(self, key: str, alive: bool) -> None:
        with self._lock:
            (self._alive.add if alive else self._alive.discard)(service_of(key))

    def waiting_for(self) -> list[str]:
        """What tick 0 still waits for (with the lock held): services of --wait-for without a token, and
        with --base sim the base's first state."""
        missing = [s for s in self.cfg.wait_for if s not in self._alive]
        if self.cfg.base == "sim" and not self.base_track.has_state:
            missing.append("sim/base_state")
        return missing

    def _tick(self, time_ms: int) -> int | None:
        """The bus tick of a robot time: ms since the run's first state (or None: the run waits for
        `waiting_for()`). A new connection, or a robot clock that went back, starts a new run."""
        if self._origin_ms is not None and time_ms - self._origin_ms < self._last_tick:
            self._new_run()
        if self._origin_ms is None:
            if self.waiting_for():
                return None
            self._origin_ms, self._last_tick = time_ms, -1
            self.path.new_clock()
        return time_ms - self._origin_ms

    def _new_run(self) -> None:
        """A new connection (the robot or its simulator may have restarted; its clock with it) is a new run:
        a new run_id (consumers reset on it), ticks from 0 (once `waiting_for()` is clear again), the old
        run's command and its task time dropped (a base sim starts its base again on the new run_id)."""
        self.run_id = time.time_ns()
        self._msg.header.run_id = self.run_id
        self.path.new_run()
        self._task_time_ns = 0
        self._origin_ms, self._last_tick = None, -1

    def _publish(self, fs: FrankaState, tick: int, holding: bool) -> None:
        base = self._standing
        if self.cfg.base == "sim":
            base = self.base_track.at(tick, self.run_id) or base  # tick 0 waited for a base state
        # a standing or scripted base runs on the robot's time, and so does the task (as the sim's profile
        # base); a base on the MPC's commands waits for the task: a restarted arm resumes from the newest
        # torque's task time (as the sim echoes it)
        mpc = self.base_track.source == "mpc" and self.cfg.base == "sim"
        fill_state_msg(
            self._msg,
            fs,
            tick=tick,
            base=base,
            mount=self.mount,
            arm_holding=holding,
            rejected_commands=self.path.counters["refused"],
            task_time_ns=self._task_time_ns if mpc else tick * 1_000_000,
        )
        self._pub.put(self._msg)
        self.counters["published"] += 1

    # ------------------------------------------------------------ the robot side

    def _on_cycle(self, state: object, *_: object) -> None:
        """The motion's callback, once a robot cycle (libfranka's control thread): never raises into it."""
        t0 = time.perf_counter()
        try:
            fs = franka_state(state)
        except FrankaError as exc:
            self.bad.record("robot/state", str(exc))
            return
        try:
            with self._lock:
                tick = self._tick(fs.time_ms)
                if tick is None:  # the run waits: the arm held, nothing out
                    cyc = self.path.cycle(fs.time_ms, fs.q, fs.qd)
                    self._motion.set_torque(cyc.tau_sent_nm)
                    self._last_state = fs
                    return
                if tick == self._last_tick:
                    return
                if self._last_tick >= 0 and tick - self._last_tick > 1:
                    self.counters["missed_cycles"] += tick - self._last_tick - 1
                cyc = self.path.cycle(tick, fs.q, fs.qd)
                self._motion.set_torque(cyc.tau_sent_nm)
                self._last_tick, self._last_state = tick, fs
                self._publish(fs, tick, cyc.holding)
                self.counters["cycles"] += 1
                if cyc.torque_age_ticks is not None:
                    append_bounded(self._torque_age_ms, cyc.torque_age_ticks * CYCLE_S * 1e3)
                cycle_us = (time.perf_counter() - t0) * 1e6
                append_bounded(self._cycle_us, cycle_us)
                if cycle_us > CYCLE_S * 1e6:
                    self.counters["late_cycles"] += 1
        except Exception as exc:  # a failure here must not kill the robot's control loop: count, log, go on
            self.bad.record("franka/cycle", f"{type(exc).__name__}: {exc}")

    def _connect(self) -> None:
        rt = (
            franky.RealtimeConfig.Ignore
            if self.cfg.realtime_config == "ignore"
            else franky.RealtimeConfig.Enforce
        )
        self._robot = None
        self._robot = franky.Robot(self.cfg.robot_ip, realtime_config=rt)
        with self._lock:
            if self._origin_ms is not None:  # not the first connection
                self._new_run()
        log.info("connected to %s", self.cfg.robot_ip)

    def _go_home(self) -> None:
        """Once, before the first torque motion (with --home): the robot file's home pose, at a fraction of
        the robot's limits, by the robot's own joint motion generator."""
        if not self.cfg.home or self._homed:
            return
        log.info("moving home: %s rad", np.round(self.q_home, 4).tolist())
        motion = franky.JointMotion(
            self.q_home.tolist(), relative_dynamics_factor=self.cfg.home_dynamics_factor
        )
        self._robot.move(motion)
        q = np.asarray(self._robot.current_joint_positions, dtype=np.float64)
        off = float(np.max(np.abs(q - self.q_home)))
        if off > HOME_TOLERANCE_RAD:  # stopped short (a reflex, a fault): the recovery homes again
            raise ServicesError(
                f"franka: the home move ended {off:.3f} rad from home (at most {HOME_TOLERANCE_RAD})"
            )
        self._homed = True

    def _start_motion(self) -> None:
        # franky's own per-cycle guard at libfranka's rate limit: a second line behind the core's ramp
        motion = franky.SimpleTorqueMotion(
            signal_timeout=self.cfg.signal_timeout_s, max_delta_tau=TORQUE_RATE_MAX_NMPS * CYCLE_S
        )
        motion.register_callback(self._on_cycle)
        with self._lock:
            self.path.restart()
            self._motion = motion
        # cutoff 1000 Hz: libfranka's low-pass off; the core's ramp is the rate limit
        self._robot.move(motion, asynchronous=True, cutoff_frequency=1000.0)
        self.counters["motions"] += 1

    def _ended(self, now: float, exc: BaseException) -> None:
        self.recovery.ended(now, type(exc).__name__, str(exc))
        log.warning("franka %s: %s", self.recovery.state, self.recovery.reason)

    def step(self) -> None:
        """One turn of the supervising loop (the main thread): connect, recover, watch the motion."""
        now = time.monotonic()
        action = self.recovery.action(now)
        if action == "recover" and self._robot is None:  # it failed before a connection was made
            action = "reconnect"
        try:
            if action == "reconnect":
                self.recovery.tried(now)
                self._connect()
                self._go_home()
                self._start_motion()
                self.recovery.running(time.monotonic())
            elif action == "recover":
                self.recovery.tried(now)
                self._robot.recover_from_errors()
                self._go_home()  # a fault during the home move: home again before torque control
                self._start_motion()
                self.recovery.running(time.monotonic())
            elif action == "none":
                if self._robot.join_motion(timeout=0.05):  # a torque motion never finishes on its own
                    self.recovery.ended(now, "MotionFinished", "the torque motion finished")
                return
            if self.recovery.state == "fault":
                self._publish_idle()
        except Exception as exc:  # franky raises its own types (Network, Control, Command, ...)
            self._ended(now, exc)
        self.stop.wait(_IDLE_PUBLISH_S if self.recovery.state == "fault" else 0.05)

    def _publish_idle(self) -> None:
        """In a fault the robot holds itself; its state still goes out (arm_holding), from robot.state."""
        fs = franka_state(self._robot.state)
        with self._lock:
            tick = self._tick(fs.time_ms)
            if tick is not None and tick > self._last_tick:
                self._last_tick, self._last_state = tick, fs
                self._publish(fs, tick, True)

    def close(self) -> None:
        robot = self._robot
        if robot is not None and self.recovery.state == "running":
            try:
                robot.stop()
                robot.join_motion(timeout=1.0)
            except Exception as exc:  # stopping preempts the motion: libfranka says so with an exception
                log.info("stopped: %s", exc)
        for sub in self._subs:
            sub.undeclare()
        self._watch.undeclare()

    # ------------------------------------------------------------ status

    def status_detail(self) -> str:
        r, fs = self.recovery, self._last_state
        robot = f"; robot {fs.robot_mode}, errors {list(fs.errors) or 'none'}" if fs is not None else ""
        refused = f"; last refused: {self.last_refusal}" if self.last_refusal else ""
        with self._lock:
            waiting = self.waiting_for() if self._origin_ms is None else []
        wait = f"; tick 0 waits for {', '.join(waiting)}" if waiting else ""
        state = f"{r.state}{' (' + r.reason + ')' if r.reason else ''}"
        return f"{self.cfg.robot_ip}: {state}{robot}{refused}{wait}"

    def all_counters(self) -> dict[str, int]:
        with self._lock:
            out = dict(self.counters)
            out.update(self.path.counters)
            out.update(self.base_track.counters)
            cyc = median_p99(self._cycle_us[-SERIES_KEEP:])
            age = median_p99(self._torque_age_ms[-SERIES_KEEP:])
        out["faults"], out["disconnects"] = self.recovery.faults, self.recovery.disconnects
        for name, stats in (("cycle_us", cyc), ("torque_age_us", {k: v * 1e3 for k, v in age.items()})):
            for k, v in stats.items():
                out[f"{name}_{k}"] = int(v)
        out.update(self.bad.counters())
        return out

    def bench(self) -> dict:
        """The 1 kHz loop's figures (`irmpc bench franka --json`)."""
        with self._lock:
            return {
                "cycles": self.counters["cycles"],
                "late_cycles": self.counters["late_cycles"],
                "missed_cycles": self.counters["missed_cycles"],
                "cycle_us": median_p99(self._cycle_us, digits=1, extra=("max",)),
                "torque_age_ms": median_p99(self._torque_age_ms, digits=3, extra=("max",)),
            }

    def sim_time_ns(self) -> int:
        return max(self._last_tick, 0) * 1_000_000


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_settings_arguments(parser, FrankaSettings)
    return parser


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = settings_from_args(FrankaSettings, args)
    bus = BusConfig.from_args(args)
    stop = Shutdown.install()
    with open_session(bus) as session:
        svc = FrankaService(session, bus, cfg, stop)
        token = declare_alive(session, bus.namespace, SERVICE)
        status = StatusReporter(session, bus, SERVICE, counters=svc.all_counters, sim_time_ns=svc.sim_time_ns)
        status.detail = svc.status_detail()
        status.start("starting")
        announce_ready(SERVICE)
        while not stop.is_set():
            svc.step()
            status.state = svc.recovery.state
            status.detail = svc.status_detail()
        status.stop("stopping")
        svc.close()
        token.undeclare()
    print(json.dumps({"service": SERVICE, **svc.bench(), "counters": svc.all_counters()}), flush=True)
    return 0
