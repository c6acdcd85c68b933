"""The franka service's pure parts: a Franka's state as the bus's RobotState, and the torque of each 1 kHz
cycle from the newest ArmTorque (no Zenoh, no clock, no libfranka: services/franka/service.py is the shell).

What differs from the sim, and what this core does about it:

* Gravity. The arm controller's torque is `M qdd_ref + c(q, qd)` with MuJoCo's bias `c`, which holds
  gravity; a Franka adds its own gravity compensation to every torque it is sent (libfranka's torque
  command is "without gravity and friction"). So the core sends `tau_arm - g(q)`, g from the same robot
  file's model the controller added it with, at the cycle's measured q: what is left is the controller's
  `M qdd + C qd`, and the robot puts its own (identified) gravity back. We do not ask libfranka's model
  for g: it is the robot's, not the one the controller added (franky-sim's model library even answers
  zeros), and subtracting what was added is exact whatever the robot's model is.
* Torque rate. libfranka's limit is 1000 N·m/s per joint (`kMaxTorqueRate`, include/franka/rate_limiting.h;
  "Robot and interface specifications", frankaemika.github.io/docs/control_parameters.html): a larger
  step trips the `controller_torque_discontinuity` reflex. Each cycle the sent torque moves toward the
  target by at most TORQUE_RATE_MAX_NMPS × the cycle's dt per joint.
* Torque limits. A command beyond the joint torque limits (87 N·m joints 1-4, 12 N·m joints 5-7, same
  page) is refused with the joint and the limit named: it is not clipped into something the controller
  did not ask for, and the previous command ages toward the watchdog.
* Stale commands (the arm watchdog). A command older than `arm_timeout_ticks` robot cycles is stale: the
  arm holds, damping its joints through its inertia, `tau = -M(q) qd / T_hold` (gravity is the robot's),
  the sim's hold law less the bias the Franka compensates itself. It never sends zero torque on a moving
  arm. The franky motion's own signal timeout (50 ms) is the backstop for this service's loop itself
  stalling.
* Errors and reflexes: the robot's `current_errors` go into the status; a motion that ended (a reflex, a
  signal timeout, the connection lost) puts the link in `fault` or `disconnected`, and `Recovery` says
  when to try the automatic error recovery and a new torque motion, or to reconnect.

The robot's time (`RobotState.time`, ms since the robot started) is the bus's: tick = ms since the run's
first state (the first robot state once the services the run waits for are there), sim_time_ns = tick × 1
ms, so the arm controller's ticks are the robot's cycles. The base is a standing one, or a base-only sim's
(`BaseTrack`), which steps on the same ticks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from schemas import irmpc_pb2 as pb
from services.errors import ServicesError
from sim.trajectory import shepperd_wxyz

ARM_JOINTS = 7  # every Franka arm (Panda, FR3) has seven: libfranka's state arrays are std::array<double, 7>
CYCLE_S = 0.001
"""The Franka's control cycle [s] (1 kHz)."""
TAU_MAX_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
"""Joint torque limits of Panda and FR3 [N·m] (Franka's "Robot and interface specifications")."""
TORQUE_RATE_MAX_NMPS = 1000.0
"""libfranka's torque rate limit per joint [N·m/s] (rate_limiting.h, kMaxTorqueRate)."""
HOLD_TIME_CONSTANT_S = 0.02
"""The hold damps joint velocities with this time constant, as the sim's hold does (sim/physics.py)."""

LINK_STATES: tuple[str, ...] = ("connecting", "running", "fault", "disconnected")


class FrankaError(ServicesError):
    """A Franka state or command the core cannot take; the message names the field and what is valid."""


class Refused(FrankaError):
    """An ArmTorque the core refuses to send to the robot; `reason` is a short key for the counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


# ---------------------------------------------------------------- the robot's state as the bus's


@dataclass(frozen=True)
class FrankaState:
    """One robot state, in the units of the bus.

    Attributes:
        time_ms: the robot's clock [ms] (RobotState.time).
        q: joint angles (7,) [rad]; qd: joint velocities (7,) [rad/s].
        tau_measured_nm: measured joint torques (7,) [N·m] (tau_J: with the gravity the robot holds).
        T_armbase_flange: the flange in the robot's base frame O (4, 4): O_T_EE · F_T_EE⁻¹.
        robot_mode: the robot's mode ("Idle", "Move", "Reflex", ...).
        errors: the names of the errors that are set (empty: none).
    """

    time_ms: int
    q: np.ndarray
    qd: np.ndarray
    tau_measured_nm: np.ndarray
    T_armbase_flange: np.ndarray
    robot_mode: str
    errors: tuple[str, ...] = ()


# one finiteness test per array, a sum (NaN and ±inf propagate): numpy's isfinite + all cost ~3 µs each,
# and this runs 5 times in every 1 kHz cycle
def _vector(name: str, values: object) -> np.ndarray:
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.shape != (ARM_JOINTS,) or not math.isfinite(a.sum()):
        raise FrankaError(f"robot state {name}: expected {ARM_JOINTS} finite values, got {a.tolist()}")
    return a


def _matrix(name: str, affine: object) -> np.ndarray:
    T = np.asarray(getattr(affine, "matrix", affine), dtype=np.float64)
    if T.shape != (4, 4) or not math.isfinite(T.sum()):
        raise FrankaError(f"robot state {name}: expected a finite 4x4 transform, got shape {T.shape}")
    return T


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3].T
    out[:3, :3] = R
    out[:3, 3] = -R @ T[:3, 3]
    return out


def error_names(errors: object) -> tuple[str, ...]:
    """The names of the set errors of a libfranka `Errors` (its repr lists them: `[joint_..., ...]`)."""
    text = str(errors).strip()
    if text == "[]":
        return ()
    if text.startswith("[") and text.endswith("]"):
        text = text[1:-1]
    return tuple(sorted(n.strip().strip("\"'") for n in text.split(",") if n.strip()))


def franka_state(state: object) -> FrankaState:
    """A FrankaState from a franky `RobotState` (anything with its attributes: q, dq, tau_J, O_T_EE, F_T_EE,
    time, robot_mode, current_errors); FrankaError naming the field when one is malformed."""
    time = state.time
    time_ms = int(time.to_msec() if hasattr(time, "to_msec") else time)
    T_o_ee = _matrix("O_T_EE", state.O_T_EE)
    T_f_ee = _matrix("F_T_EE", state.F_T_EE)
    mode = str(state.robot_mode)
    return FrankaState(
        time_ms=time_ms,
        q=_vector("q", state.q),
        qd=_vector("dq", state.dq),
        tau_measured_nm=_vector("tau_J", state.tau_J),
        T_armbase_flange=T_o_ee @ _rigid_inverse(T_f_ee),
        robot_mode=mode.rsplit(".", 1)[-1],
        errors=error_names(state.current_errors),
    )


@dataclass(frozen=True)
class Mount:
    """Where the arm is: the base's pose in the world and the arm base in the base (the robot file's)."""

    T_base_armbase: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_flange_ee: np.ndarray = field(default_factory=lambda: np.eye(4))  # the robot file's tool

    def T_world_ee(self, base_pose: Sequence[float], T_armbase_flange: np.ndarray) -> np.ndarray:
        x, y, yaw = (float(v) for v in base_pose)
        c, s = np.cos(yaw), np.sin(yaw)
        T_world_base = np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)
        return T_world_base @ self.T_base_armbase @ T_armbase_flange @ self.T_flange_ee


def _set_pose(p: pb.Pose, T: np.ndarray) -> None:
    p.x, p.y, p.z = float(T[0, 3]), float(T[1, 3]), float(T[2, 3])
    p.qw, p.qx, p.qy, p.qz = shepperd_wxyz(T[:3, :3])


def fill_state_msg(
    msg: pb.RobotState,
    fs: FrankaState,
    *,
    tick: int,
    base: BaseAt,
    mount: Mount,
    arm_holding: bool,
    rejected_commands: int,
    task_time_ns: int,
) -> pb.RobotState:
    """Fill a (reused) RobotState on the sim's contract: q, qd, the EE from the robot's own O_T_EE composed
    onto the base (`base`: a standing one, or a base-only sim's at this tick), the torque at the joints.
    The arm's `*_true` fields are the measurements too (on a robot nothing knows better); the base's are
    the base sim's truth, and T_world_ee_true the arm through the true base. `tau` is the torque the joints
    carry as the sim reports it (sent + the robot's gravity = the measured tau_J). header.seq and wall time
    are the publisher's."""
    msg.header.sim_time_ns = tick * 1_000_000
    msg.header.wall_time_ns = 0
    msg.tick = tick
    msg.fidelity = base.fidelity
    msg.base_x, msg.base_y, msg.base_yaw = base.pose
    msg.base_x_true, msg.base_y_true, msg.base_yaw_true = base.pose_true
    msg.base_v, msg.base_omega, msg.base_v_lateral = base.v_mps, base.omega_radps, base.v_lateral_mps
    msg.base_v_true, msg.base_omega_true = base.v_true_mps, base.omega_true_radps
    msg.base_v_lateral_true = base.v_lateral_true_mps
    msg.base_acc_v, msg.base_acc_omega = base.acc_v_mps2, base.acc_omega_radps2
    msg.base_acc_lateral = base.acc_lateral_mps2
    msg.base_pose_cov[:] = base.pose_cov
    msg.base_holding = base.holding
    msg.contacts = base.contacts
    q, qd = fs.q.tolist(), fs.qd.tolist()
    msg.q[:] = q
    msg.qd[:] = qd
    msg.q_true[:] = q
    msg.qd_true[:] = qd
    _set_pose(msg.T_world_ee, mount.T_world_ee(base.pose, fs.T_armbase_flange))
    if base.pose_true == base.pose:
        msg.T_world_ee_true.CopyFrom(msg.T_world_ee)
    else:
        _set_pose(msg.T_world_ee_true, mount.T_world_ee(base.pose_true, fs.T_armbase_flange))
    msg.tau[:] = fs.tau_measured_nm.tolist()
    msg.arm_holding = arm_holding
    msg.rejected_commands = rejected_commands
    msg.task_time_ns = task_time_ns
    return msg


# ---------------------------------------------------------------- the base: standing, or a base-only sim's


@dataclass(frozen=True)
class BaseAt:
    """The base at one robot tick, as the state carries it (world frame; RobotState's base fields).

    Attributes:
        pose, pose_true: (x [m], y [m], yaw [rad]): what the controllers read, and the truth.
        v_mps, omega_radps, v_lateral_mps: forward, yaw and sideways speed (base frame); `*_true` the truth.
        acc_*: their change over the base's last step [m/s², rad/s²].
        pose_cov: the pose estimate's 3x3 covariance, row-major, or () (none).
        holding: the base is stopped (its command stale, or its state is: `BaseTrack`).
        contacts: the base sim's robot contacts; fidelity: RobotState.fidelity ("franka": the arm is real).
    """

    pose: tuple[float, float, float]
    pose_true: tuple[float, float, float]
    v_mps: float = 0.0
    omega_radps: float = 0.0
    v_lateral_mps: float = 0.0
    v_true_mps: float = 0.0
    omega_true_radps: float = 0.0
    v_lateral_true_mps: float = 0.0
    acc_v_mps2: float = 0.0
    acc_omega_radps2: float = 0.0
    acc_lateral_mps2: float = 0.0
    pose_cov: tuple[float, ...] = ()
    holding: bool = False
    contacts: int = 0
    fidelity: str = "franka"

    @staticmethod
    def standing(pose: Sequence[float]) -> BaseAt:
        """A base at rest at `pose` (x, y, yaw), measured exactly (an arm on a table, or a base that stands)."""
        p = tuple(float(v) for v in pose)
        if len(p) != 3:
            raise FrankaError(f"a base pose is x, y, yaw; got {list(pose)}")
        return BaseAt(p, p)  # type: ignore[arg-type]


def _advance(pose: tuple[float, float, float], v: float, v_lat: float, w: float, dt_s: float) -> tuple:
    """The pose moved on by dt_s at the base-frame speeds (v, v_lat, ω), to first order (dt is a few ms)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return (x + (v * c - v_lat * s) * dt_s, y + (v * s + v_lat * c) * dt_s, yaw + w * dt_s)


class BaseTrack:
    """The newest state of a base-only sim (sim/base_state) and the base it gives at each robot tick.

    The base sim steps its base to the robot states it sees, so its newest state is a tick or two behind
    the robot's cycle: `at(tick)` moves it on to `tick` at its speeds (first order: at 0.1 m/s² the error
    over 2 ms is 0.2 µm). A state of another robot run (in flight across a reconnect, or the base sim's
    start state, which it sends before any robot state with clock_run_id 0) gives the base standing where it
    says. A state older than `timeout_ticks` robot cycles is stale: the base standing at its last pose,
    `holding` (the base sim is gone or stalled; counted in `stale_ticks`)."""

    def __init__(self, timeout_ticks: int = 100) -> None:
        if timeout_ticks < 1:
            raise FrankaError(f"timeout_ticks must be >= 1, got {timeout_ticks}")
        self.timeout_ticks = timeout_ticks
        self._msg: pb.BaseState | None = None
        self.counters = {"base_states": 0, "base_states_older": 0, "base_stale_ticks": 0}

    @property
    def has_state(self) -> bool:
        return self._msg is not None

    @property
    def source(self) -> str:
        """The base's commands ("profile", "mpc", "none"; "" before the first state)."""
        return "" if self._msg is None else self._msg.source

    def take(self, msg: pb.BaseState, run_id: int, robot_tick: int) -> bool:
        """Take a (validated) base state, given the robot's run and newest tick; False (counted) when it is
        older than the one held. FrankaError when it is of this run but ahead of the robot's tick."""
        if int(msg.clock_run_id) == run_id and int(msg.tick) > robot_tick:
            raise FrankaError(
                f"BaseState tick {msg.tick} is ahead of the robot's tick {robot_tick} (run {run_id}): "
                "a base sim steps to the robot states it has seen"
            )
        old = self._msg
        if old is not None and old.clock_run_id == msg.clock_run_id and msg.tick < old.tick:
            self.counters["base_states_older"] += 1
            return False
        self._msg = msg
        self.counters["base_states"] += 1
        return True

    def at(self, tick: int, run_id: int) -> BaseAt | None:
        """The base at the robot's `tick` of run `run_id`; None before the first base state."""
        m = self._msg
        if m is None:
            return None
        pose = (m.x, m.y, m.yaw)
        pose_true = (m.x_true, m.y_true, m.yaw_true)
        common = {"pose_cov": tuple(m.pose_cov), "contacts": int(m.contacts)}
        ahead = tick - int(m.tick)
        if int(m.clock_run_id) != run_id or ahead > self.timeout_ticks or ahead < 0:
            stale = int(m.clock_run_id) == run_id and ahead > self.timeout_ticks
            self.counters["base_stale_ticks"] += stale
            return BaseAt(pose, pose_true, holding=stale or m.holding, **common)
        dt_s = ahead * CYCLE_S
        return BaseAt(
            _advance(pose, m.v, m.v_lateral, m.omega, dt_s),
            _advance(pose_true, m.v_true, m.v_lateral_true, m.omega_true, dt_s),
            v_mps=m.v,
            omega_radps=m.omega,
            v_lateral_mps=m.v_lateral,
            v_true_mps=m.v_true,
            omega_true_radps=m.omega_true,
            v_lateral_true_mps=m.v_lateral_true,
            acc_v_mps2=m.acc_v,
            acc_omega_radps2=m.acc_omega,
            acc_lateral_mps2=m.acc_lateral,
            holding=m.holding,
            **common,
        )


# ---------------------------------------------------------------- the torque of each cycle


@dataclass(frozen=True)
class FrankaLimits:
    """The robot's torque limits and the service's watchdog.

    Attributes:
        tau_max_nm: joint torque limits (7,) [N·m]; a command beyond them is refused.
        torque_rate_max_nmps: the per-joint torque rate limit [N·m/s].
        arm_timeout_ticks: a command older than this many robot cycles is stale: the arm holds.
        hold_time_constant_s: the hold's velocity decay time constant [s].
    """

    tau_max_nm: np.ndarray = field(default_factory=lambda: TAU_MAX_NM.copy())
    torque_rate_max_nmps: float = TORQUE_RATE_MAX_NMPS
    arm_timeout_ticks: int = 10
    hold_time_constant_s: float = HOLD_TIME_CONSTANT_S

    def __post_init__(self) -> None:
        tau = np.asarray(self.tau_max_nm, dtype=np.float64)
        if tau.shape != (ARM_JOINTS,) or not np.all(tau > 0):
            raise FrankaError(f"tau_max_nm must be {ARM_JOINTS} positive limits, got {tau.tolist()}")
        if not self.torque_rate_max_nmps > 0:
            raise FrankaError(f"torque_rate_max_nmps must be > 0, got {self.torque_rate_max_nmps}")
        if self.arm_timeout_ticks < 1:
            raise FrankaError(f"arm_timeout_ticks must be >= 1, got {self.arm_timeout_ticks}")
        if not self.hold_time_constant_s > 0:
            raise FrankaError(f"hold_time_constant_s must be > 0, got {self.hold_time_constant_s}")


@dataclass(frozen=True)
class Cycle:
    """What one cycle sends and why.

    Attributes:
        tau_sent_nm: the torque sent to the robot (7,) [N·m], without gravity, rate-limited.
        target_nm: what it was ramping toward (7,) [N·m].
        holding: the command was stale (or none yet): the arm holds.
        ramped: the rate limit cut this cycle's step on some joint.
        torque_age_ticks: cycles since the state the applied command answered (None: holding).
    """

    tau_sent_nm: np.ndarray
    target_nm: np.ndarray
    holding: bool
    ramped: bool
    torque_age_ticks: int | None


class TorquePath:
    """From ArmTorque to the torque of each robot cycle: gravity off, limits checked, rate-limited, held
    when stale. `command()` takes a new ArmTorque (or refuses it); `cycle()` gives the cycle's torque.

    `gravity(q) -> (7,)` and `mass(q) -> (7, 7)` are the controller's model (the robot file's), injected."""

    def __init__(
        self,
        gravity: Callable[[np.ndarray], np.ndarray],
        mass: Callable[[np.ndarray], np.ndarray],
        limits: FrankaLimits | None = None,
    ) -> None:
        self.gravity, self.mass = gravity, mass
        self.limits = limits or FrankaLimits()
        self._tau_arm: np.ndarray | None = None  # the newest command taken (with gravity, as the arm sent it)
        self._for_tick = -1
        self._last_tick: int | None = None
        self._sent = np.zeros(ARM_JOINTS)
        self.counters = {"commands": 0, "refused": 0, "hold_cycles": 0, "ramped_cycles": 0, "holds": 0}
        self._was_holding = True

    def command(self, tau_nm: Sequence[float], for_tick: int) -> None:
        """Take an ArmTorque's torque (7 values [N·m], gravity included) answering the state of `for_tick`.
        Refused (counted) when a joint is beyond its limit or the command is older than the one taken."""
        tau = np.asarray(tau_nm, dtype=np.float64).reshape(-1)
        if tau.shape != (ARM_JOINTS,) or not np.all(np.isfinite(tau)):
            self.counters["refused"] += 1
            raise Refused("shape", f"ArmTorque tau: expected {ARM_JOINTS} finite values, got {tau.tolist()}")
        over = np.flatnonzero(np.abs(tau) > self.limits.tau_max_nm)
        if over.size:
            self.counters["refused"] += 1
            j = int(over[0])
            raise Refused(
                "beyond_limit",
                f"ArmTorque tau: joint {j + 1} at {tau[j]:.1f} N·m is beyond its limit "
                f"±{self.limits.tau_max_nm[j]:.0f} N·m (limits {self.limits.tau_max_nm.tolist()}); refused",
            )
        if for_tick < self._for_tick:
            self.counters["refused"] += 1
            raise Refused(
                "older", f"ArmTorque for tick {for_tick} is older than the one taken ({self._for_tick})"
            )
        self._tau_arm, self._for_tick = tau, int(for_tick)
        self.counters["commands"] += 1

    def restart(self) -> None:
        """A new torque motion starts from zero torque (libfranka's rate limiter starts there too)."""
        self._sent = np.zeros(ARM_JOINTS)
        self._last_tick = None

    def new_clock(self) -> None:
        """The bus's ticks start again (the run begins after a wait): the next cycle is one cycle after
        the last, whatever the tick numbers say; the torque sent stays where it is."""
        self._last_tick = None

    def new_run(self) -> None:
        """The robot's clock started again (a new robot or simulator): the command taken answered a tick of
        the old run; it is dropped (the arm holds until a command of the new run comes)."""
        self._tau_arm, self._for_tick = None, -1
        self.restart()

    def cycle(self, tick: int, q: np.ndarray, qd: np.ndarray) -> Cycle:
        """The torque to send for the robot state of `tick` (robot cycles)."""
        lim = self.limits
        dt_s = CYCLE_S if self._last_tick is None else max(tick - self._last_tick, 1) * CYCLE_S
        self._last_tick = tick
        age = tick - self._for_tick if self._tau_arm is not None else None
        holding = age is None or age > lim.arm_timeout_ticks or age < 0
        if holding:
            target = -(self.mass(q) @ qd) / lim.hold_time_constant_s
            self.counters["hold_cycles"] += 1
            if not self._was_holding:
                self.counters["holds"] += 1
        else:
            target = self._tau_arm - self.gravity(q)
        self._was_holding = holding
        step_max = lim.torque_rate_max_nmps * dt_s
        step = np.clip(target - self._sent, -step_max, step_max)
        ramped = bool(np.any(np.abs(target - self._sent) > step_max))
        self._sent = self._sent + step
        if ramped:
            self.counters["ramped_cycles"] += 1
        return Cycle(self._sent.copy(), target, holding, ramped, None if holding else age)


# ---------------------------------------------------------------- the link's state and its recovery


def classify_end(exc_type: str, message: str) -> str:
    """The link state after a torque motion ended with an exception of this type (name) and message:
    `disconnected` when the connection is gone, `fault` otherwise (a reflex, a signal timeout)."""
    text = f"{exc_type} {message}".lower()
    if "network" in text or "connection" in text or "udp" in text or "tcp" in text:
        return "disconnected"
    return "fault"


@dataclass
class Recovery:
    """When to try again after a fault or a lost connection, with the time given (monotonic [s]).

    A fault: the automatic error recovery and a new torque motion, `retry_s` after it; a lost connection:
    a new connection every `reconnect_s`. `attempts` count since the last good cycle."""

    retry_s: float = 0.2
    reconnect_s: float = 1.0
    state: str = "connecting"
    reason: str = ""
    since_s: float = 0.0
    attempts: int = 0
    faults: int = 0
    disconnects: int = 0

    def running(self, now_s: float) -> None:
        if self.state != "running":
            self.state, self.reason, self.since_s, self.attempts = "running", "", now_s, 0

    def ended(self, now_s: float, exc_type: str, message: str) -> None:
        """The torque motion ended (or the connection failed) with this exception."""
        state = classify_end(exc_type, message)
        if state == "disconnected":
            self.disconnects += self.state != "disconnected"
        else:
            self.faults += 1
        self.state, self.reason, self.since_s = state, f"{exc_type}: {message}", now_s

    def action(self, now_s: float) -> str:
        """ "recover" (error recovery, then a new motion), "reconnect", "wait" or "none" (running)."""
        if self.state == "running":
            return "none"
        wait_s = self.retry_s if self.state == "fault" else self.reconnect_s
        if self.attempts and now_s - self.since_s < wait_s:
            return "wait"
        if self.state in ("disconnected", "connecting"):
            return "reconnect"
        return "recover"

    def tried(self, now_s: float) -> None:
        self.attempts += 1
        self.since_s = now_s
