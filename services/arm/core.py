"""The arm controller's pure core: task-space computed torque on a moving base (DESIGN.md, module 1).

Per tick, from the measured state (arm q, q̇; base pose and unicycle speeds) and the sim time t:

1. The desired EE pose, twist and acceleration come from the world-frame trajectory at t and are moved
   into the arm-base frame A with the measured base motion (the base's twist is fed forward):
   with R = R_world_A, r = p_d - p_A, ω_b the base's yaw rate (world z), α_b its derivative,
       p_d^A = Rᵀ r,            v_d^A = Rᵀ (ṙ - ω_b × r),
       a_d^A = Rᵀ (r̈ - α_b × r - 2 ω_b × ṙ + ω_b × (ω_b × r)),
       R_d^A = Rᵀ R_d,          ω_d^A = Rᵀ (ω_d - ω_b),     α_d^A = Rᵀ (α_d - α_b - ω_b × ω_d),
   where ṙ = v_d - v_A and r̈ = a_d - a_A use the arm base's own world velocity and acceleration.
2. `xdd_ref = xdd_d + Kd (xd_d - J q̇) + Kp e`, e = (p_d - p, rotation vector of R_d Rᵀ) (6-D, in A).
3. `qdd_ref = J⁺ (xdd_ref - J̇ q̇) + N (α ∇H + k_post (q_post - q) + k_lim ∇L - β q̇)`, `N = I - J⁺ J`,
   J⁺ the damped pseudo-inverse `Jᵀ (J Jᵀ + λ² I)⁻¹` (λ² grows only as H falls below `singular_manip`),
   H the Yoshikawa manipulability and ∇H its analytic gradient, ∇L a push away from the joint limits
   inside a margin. The posture term acts only while a posture target q_post is given (a whole-body
   planner's joint plan); with the null-space mode "posture" it replaces the manipulability term (α = 0
   while a target is given), with "manip" (the default) the two add up.
4. `tau = M qdd_ref + c(q, q̇, base velocity) + M_arm,base a_base` (MuJoCo on the controller's own model:
   the bias includes the base's velocity, the last term its measured acceleration), clamped to ±tau_max.

`step` evaluates steps 1-3 in world coordinates: every vector above times R_world_A. That is the same law
(the gains act per 3-D block, isotropically; J⁺, N, H and ∇H do not change under the rotation), so the
torque is the same, without rotating anything into A. One MuJoCo pass per tick gives the dynamics and the
EE pose and Jacobian; the Hessian, J̇q̇, H and ∇H come from the Jacobian's columns (sim.kinematics), and
the one Cholesky factor of J Jᵀ that gives H also gives J⁺ (undamped) for step 3. The loop runs at 1 kHz:
steps 1-3, the observer and the clamp are compiled (services/arm/law_jit.py, numba), bit for bit the numpy
code they replaced (the same BLAS and LAPACK calls, the same scalar steps); MuJoCo's calls stay in Python.

The controller's model is the nominal one (the URDF's rigid-body dynamics): under a fidelity profile
(sim/fidelity.py) it does not know the plant's joint friction, its perturbed inertials or an unmodelled
tool, and it reads the measurements (encoders, the base estimate), never the sim's truth. With the
profile's `arm_compensation` on, step 4 becomes `tau = M qdd_ref + c + M_arm,base a_base - clip(r)`, r the
generalized-momentum residual (MomentumObserver) of the torque the model does not explain, computed from
the measured state and the torque the state says was applied (what the controller commanded, as it
reached the joints: a real arm reports it, libfranka's `tau_J_d`). Off: the exact code path of before.

The base's acceleration is not in the state: the core differentiates the measured unicycle speeds
(first-order filter, `base_acc_tau_s`). Everything depends only on the sequence of states given, so a
lockstep run is reproducible bit for bit. The core never reads a clock.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from schemas import irmpc_pb2 as pb
from services.arm import law_jit as law
from services.errors import ServicesError
from services.planning.horizon import EeHorizon, Horizon, rotation_from_wxyz
from sim.fidelity import ArmCompensation
from sim.kinematics import ArmDynamics, ArmKinematics, is_singular
from sim.model import dof_index, index_slice
from sim.robot import Robot, load_robot
from sim.trajectory import Trajectory, TrajectorySample, quat_to_matrix

log = logging.getLogger(__name__)

_NDARRAY, _F64 = np.ndarray, np.dtype(np.float64)
_SHAPE_3 = (3,)  # a base pose's
_NO_ACC = (math.nan, math.nan)  # no measured base acceleration: the controller's filter gives it
_ARM_STEP_LSPB, _DECIDE, _STEP_DONE = law.arm_step_lspb, law.DECIDE, law.STEP_DONE


class ArmControllerError(ServicesError):
    """Bad controller settings or input."""


NULLSPACE_MODES: tuple[str, ...] = ("manip", "posture")
"""What the null space is pulled toward: the manipulability gradient (plus a posture target when one is
given), or the posture target alone while one is given (the manipulability gradient otherwise)."""


@dataclass(frozen=True)
class ArmGains:
    """Controller gains and settings.

    Attributes:
        kp_pos, kd_pos: position PD [1/s², 1/s].
        kp_rot, kd_rot: orientation PD [1/s², 1/s].
        alpha: manipulability-gradient gain in the null space [rad/s² per unit of ∇H].
        beta: null-space joint damping [1/s].
        k_limit: joint-limit push [rad/s²] at the limit; zero outside `limit_margin` of the range.
        limit_margin: fraction of each joint's range, at each end, where the push acts.
        singular_manip: manipulability below which the pseudo-inverse is damped.
        damping_max: the damping λ at H = 0.
        base_acc_tau_s: time constant of the base-acceleration estimate [s].
        k_posture: null-space pull toward a posture target [1/s²] (when one is given).
    """

    kp_pos: float = 900.0
    kd_pos: float = 60.0
    kp_rot: float = 900.0
    kd_rot: float = 60.0
    alpha: float = 30.0
    beta: float = 4.0
    k_limit: float = 20.0
    limit_margin: float = 0.1
    singular_manip: float = 0.01
    damping_max: float = 0.05
    base_acc_tau_s: float = 0.01
    k_posture: float = 25.0

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not math.isfinite(value) or value < 0:
                raise ArmControllerError(f"gain {name} must be finite and >= 0, got {value}")
        if not 0 < self.limit_margin < 0.5:
            raise ArmControllerError(f"limit_margin must be in (0, 0.5), got {self.limit_margin}")


class ArmMeasurement(NamedTuple):
    """What the controller reads from a state message (world frame for the base)."""

    tick: int
    sim_time_ns: int
    base_pose: np.ndarray  # (3,) x m, y m, yaw rad
    base_v_mps: float
    base_omega_radps: float
    q: np.ndarray  # (n,) rad
    qd: np.ndarray  # (n,) rad/s
    # measured (v̇ m/s², ω̇ rad/s²) of the base when the state carries it; None: the controller estimates it
    base_acc: tuple[float, float] | None = None
    # the base's sideways speed (base frame y) [m/s] and its rate [m/s²]: the slip of a turning base
    base_lateral: tuple[float, float] = (0.0, 0.0)
    # (n,) N·m the arm's motors applied over the step that led to this state (the controller's own
    # command as it reached the joints, clamped or held); None: not reported
    tau_applied: np.ndarray | None = None


class ArmCommand(NamedTuple):
    """The controller's output for one tick."""

    tau: np.ndarray  # (n,) N·m, within ±tau_max
    ref_pos_m: np.ndarray  # (3,) EE reference in the world
    ref_quat_wxyz: np.ndarray  # (4,)
    manipulability: float
    pos_err_m: float  # |p_d - p|
    rot_err_rad: float  # angle of R_d Rᵀ
    clamped: bool  # the torque hit ±tau_max


class TaskClock:
    """The task's time: sim time that stops while a service the task needs is down.

    The reference the arm tracks (and the EE horizon the planners get) is the trajectory at the task
    time, not at sim time: while the base planner (or another needed service) is down, the task pauses
    (the reference holds still, so the arm holds its pose), and it resumes from there once it is back.

    The shell maps liveliness to `set_alive(service, alive)` as events come (any thread, any time); they
    take effect only at the next `at_tick`, the tick boundary: from one state to the next the task
    advances by the sim time in between, unless a needed service was down at that boundary or went down
    since the last state, when the task's lag behind sim time grows by it instead. So the pause is a
    function of the ticks alone once the events are in, and a run without faults has task time == sim
    time, bit for bit. Pure: no clock, no I/O.

    Liveliness is only half the evidence. A service counts as down only if its token went after it was
    seen, and, when the shell passes the service's plans (`on_plan`, their sim time), only once it has
    sent none for `plan_window_ticks` ticks: a token lost while the plans keep coming is the bus's glitch
    (a mesh link replaced, a foreign process of the same name), not a service down, and it must not stop
    a run's task (`excused` counts them).

    A tick already seen (a sim resumed from its checkpoint simulates a few again) gets the task time it
    had (the last HISTORY_TICKS are kept). A restarted arm starts from the state's `task_time_ns` (what
    the sim took from the killed arm's last torque: `start_at`), so its down time is a pause too.
    """

    HISTORY_TICKS = 2048

    def __init__(self, needs: tuple[str, ...] = (), plan_window_ticks: int = 150) -> None:
        self.needs = tuple(needs)
        self.plan_window_ticks = plan_window_ticks
        self._seen: set[str] = set()  # needed services whose token was up once
        self._down: set[str] = set()  # needed services whose token is gone (pending until a boundary)
        self._went_down: set[str] = set()  # needed services that went down since the last state
        self._plan_ns: dict[str, int] = {}  # service -> the sim time of its newest plan [ns]
        self._excused: set[str] = set()  # down by liveliness, working by their plans (counted once)
        self.excused = 0
        self._last: tuple[int, int] | None = None  # (tick, sim time [ns]) of the last state
        self._max_tick = -1  # the newest tick stepped (ticks up to it may come again)
        self._lag_ns = 0  # sim time - task time
        self.paused = False
        self.paused_ticks = 0
        self.pauses = 0
        self._history: dict[int, tuple[int, bool]] = {}  # tick -> (lag [ns], paused)

    def set_alive(self, service: str, alive: bool) -> None:
        """A liveliness event: `service` came (True) or went (False); effective at the next tick."""
        if service not in self.needs:
            return
        if alive:
            self._seen.add(service)
            self._down.discard(service)
            self._excused.discard(service)
        elif service in self._seen:  # never seen up: not this run's service going
            self._down.add(service)
            self._went_down.add(service)  # the time to the next state is a pause, even if it is back by then

    def on_plan(self, service: str, sim_time_ns: int) -> None:
        """`service` sent a plan computed from the state at `sim_time_ns` [ns]: it works."""
        if service in self.needs:
            self._plan_ns[service] = max(self._plan_ns.get(service, -1), int(sim_time_ns))

    def _really_down(self, services: set[str], tick: int, sim_time_ns: int) -> bool:
        """Whether one of `services` (down by liveliness) sent no plan within the window before now."""
        tick_ns = sim_time_ns // tick if tick > 0 else 0
        down = False
        for s in services:
            newest = self._plan_ns.get(s)
            if newest is not None and sim_time_ns - newest <= self.plan_window_ticks * tick_ns:
                if s not in self._excused:
                    self._excused.add(s)
                    self.excused += 1
            else:
                down = True
        return down

    @property
    def down(self) -> tuple[str, ...]:
        return tuple(sorted(self._down))

    def start_at(self, tick: int, sim_time_ns: int, task_time_ns: int) -> None:
        """Begin at the state of `tick` with task time `task_time_ns` (a restarted arm: the task stood
        still while it was down); only before the first tick."""
        if self._last is None:
            self._last = (int(tick), int(sim_time_ns))
            self._lag_ns = max(0, int(sim_time_ns) - int(task_time_ns))

    def at_tick(self, tick: int, sim_time_ns: int) -> tuple[int, bool]:
        """(task time [ns], paused) for the state of `tick` at `sim_time_ns`; applies the events given
        since the last state."""
        tick, sim_time_ns = int(tick), int(sim_time_ns)
        if tick > self._max_tick and not self._down and not self._went_down:
            # the common case, a new tick with every needed service up: what the general path gives then
            self._max_tick = tick
            lag_ns = self._lag_ns
            self.paused = False
            self._last = (tick, sim_time_ns)
            history = self._history
            history[tick] = (lag_ns, False)
            if len(history) > self.HISTORY_TICKS:
                del history[next(iter(history))]
            return sim_time_ns - lag_ns, False
        if tick in self._history and tick <= self._max_tick:
            self._went_down = set()  # (the sim itself went away and came back from its checkpoint)
            self._lag_ns, self.paused = self._history[tick]  # simulated again: as it was
            self._last = (tick, sim_time_ns)
            return sim_time_ns - self._lag_ns, self.paused
        self._max_tick = max(self._max_tick, tick)
        paused = self._really_down(self._down, tick, sim_time_ns)
        went_down = self._really_down(self._went_down, tick, sim_time_ns)
        if self._last is not None and tick > self._last[0] and (paused or went_down):
            # the task stood still since the last state: a needed service was down at this boundary,
            # or went down in between (a router's death takes the states and the tokens at once, and
            # the tokens may be back before the first state is)
            self._lag_ns += sim_time_ns - self._last[1]
            self.paused_ticks += tick - self._last[0]
        self._went_down = set()
        if paused and not self.paused:
            self.pauses += 1
        self.paused = paused
        self._last = (tick, sim_time_ns)
        self._history[tick] = (self._lag_ns, paused)
        if len(self._history) > self.HISTORY_TICKS:
            del self._history[next(iter(self._history))]
        return sim_time_ns - self._lag_ns, paused


class MomentumObserver:
    """The generalized-momentum residual (De Luca & Mattone, ICRA 2003): an estimate of the joint torque
    τ_d that the controller's model does not explain, from the measured state and the applied torque only.

    The plant obeys, in the model's terms, M ν̇ + c(q, ν) = τ + τ_d over the arm's rows (ν the full
    velocity, base and arm; c MuJoCo's bias). The arm rows' momentum p = (M ν)_arm then changes as
    ṗ = τ + τ_d - c + (Ṁ ν)_arm, so with s(t) = p(0) + ∫ (τ - c + Ṁ ν + r) dt the residual
    r = K_O (p - s) obeys ṙ = K_O (τ_d - r): a first-order filter of τ_d, without q̈ (the encoders'
    velocities are differenced once, never twice). Discretized per step (trapezoid on c, Ṁ ν dt as the
    change of M times the mean velocity); the integrator takes r unclipped, so the clipped output
    (±max_nm, what the controller subtracts) never winds it up. A gap in time (a restart, a sim resumed
    from its checkpoint, or no applied torque reported) starts it again from r = 0.

    Args:
        gain_per_s: K_O [1/s].
        max_nm: the output's clip per joint [N·m].
    """

    MAX_GAP_S = 0.05  # a longer step (or a backward one) restarts the observer

    def __init__(self, gain_per_s: float, max_nm: float, n_joints: int = 7) -> None:
        """`n_joints`: the arm's (7 on the Panda)."""
        if not (0 < gain_per_s < 1000 and max_nm > 0):
            raise ArmControllerError(
                f"momentum observer needs gain_per_s in (0, 1000) 1/s and max_nm > 0, got {gain_per_s}, {max_nm}"
            )
        self.gain_per_s, self.max_nm = float(gain_per_s), float(max_nm)
        self.n_joints = int(n_joints)
        self.reset()

    def reset(self) -> None:
        if not hasattr(self, "_s"):  # buffers kept in place from here on (a compiled step holds them)
            self._M: np.ndarray | None = None  # (n, nv) the arm rows of M at the last update
            self._nu: np.ndarray | None = None  # (nv,)
            self._c: np.ndarray | None = None  # (n,)
            self._s = np.zeros(self.n_joints)  # p(0) + ∫ (τ - c + Ṁ ν + r) dt
            self.residual = np.zeros(self.n_joints)  # r, unclipped [N·m]
            self._t = np.zeros(1)  # the last update's time [s]; NaN: none yet
        self._t[0] = math.nan
        self._s[:] = 0.0
        self.residual[:] = 0.0

    def _buffers(self, nv: int) -> tuple[np.ndarray, ...]:
        """(M (n, nv), ν (nv,), c (n,), s (n,), r (n,), t (1,)): the state a compiled update reads and writes
        in place (services/arm/law_jit.py's arm_step, the timing of `_timing` too), for a model of nv dofs."""
        if self._M is None:
            n = self.n_joints
            self._M, self._nu, self._c = np.empty((n, nv)), np.empty(nv), np.empty(n)
        if self._M.shape[1] != nv:
            raise ArmControllerError(f"momentum observer has {self._M.shape[1]} dofs, not {nv}")
        return self._M, self._nu, self._c, self._s, self.residual, self._t

    def _timing(self, t_s: float, reported: bool) -> tuple[bool, float]:
        """(restart, dt [s]) of an update at t_s, and t_s kept as the last update's time: a restart when
        no applied torque is reported, at the first update, or after a gap (MAX_GAP_S) or a backward step."""
        dt = t_s - float(self._t[0])  # NaN at the first update
        self._t[0] = t_s
        restart = not reported or not 0 < dt <= self.MAX_GAP_S
        return restart, 0.0 if restart else dt

    def update(
        self, t_s: float, M_arm: np.ndarray, nu: np.ndarray, c_arm: np.ndarray, tau_applied: np.ndarray | None
    ) -> np.ndarray:
        """r (n,) [N·m], clipped to ±max_nm, at the state of time t_s [s]: M_arm (n, nv) the arm's rows of
        M, nu (nv,) the full velocity, c_arm (n,) the arm's bias, tau_applied (n,) the torque applied over
        the step that led here (None: not known, the observer starts again)."""
        return self._update(
            t_s,
            np.asarray(M_arm, dtype=np.float64),
            np.asarray(nu, dtype=np.float64),
            np.asarray(c_arm, dtype=np.float64),
            None if tau_applied is None else np.asarray(tau_applied, dtype=np.float64),
        )

    def _update(
        self,
        t_s: float,
        M_arm: np.ndarray,
        nu: np.ndarray,
        c_arm: np.ndarray,
        tau_applied: np.ndarray | None,
        finite_tau_only: bool = False,
    ) -> np.ndarray:
        """`update` of float64 arrays; `finite_tau_only`: a tau_applied with a NaN or inf counts as not
        reported (the observer starts again), as the controller's measurements need."""
        restart, dt = self._timing(t_s, tau_applied is not None)
        self._buffers(nu.shape[0])  # the last state's M, ν, c: kept in place
        # p = (M ν)_arm; Δs = (τ - c̄ + r) dt + ΔM ν̄ (the change of M over the step carries Ṁ ν dt), r =
        # K_O (p - s), or a start again (s = p, r = 0); the clipped r: compiled (law_jit.py)
        residual, out = law.momentum_update(
            M_arm,
            nu,
            c_arm,
            self._s if restart else tau_applied,  # (unused on a restart)
            dt,
            restart,
            finite_tau_only,
            self.gain_per_s,
            self.max_nm,
            self._M,
            self._nu,
            self._c,
            self._s,
            self.residual,
        )
        self.residual[:] = residual
        return out


class ArmController:
    """Task-space computed-torque tracking of a world-frame EE trajectory from a moving base.

    Args:
        trajectory: the EE reference (world frame, times in sim time [s]).
        gains: ArmGains.
        robot: the robot (limits, mount).
        model: a MuJoCo model for the dynamics (default: the robot on a floor); obstacles do not matter.
        nullspace: one of NULLSPACE_MODES.
        compensation: the fidelity profile's `arm_compensation` (sim.fidelity.ArmCompensation); None or
            not enabled: none (the exact torques of a controller without it).
    """

    def __init__(
        self,
        trajectory: Trajectory,
        gains: ArmGains | None = None,
        robot: Robot | None = None,
        model: mujoco.MjModel | None = None,
        nullspace: str = "manip",
        compensation: ArmCompensation | None = None,
    ) -> None:
        if compensation is not None and not isinstance(compensation, ArmCompensation):
            raise ArmControllerError(
                f"compensation must be a sim.fidelity.ArmCompensation, got {compensation!r}"
            )
        if nullspace not in NULLSPACE_MODES:
            raise ArmControllerError(
                f"unknown null-space mode {nullspace!r}; valid: {', '.join(NULLSPACE_MODES)}"
            )
        self.nullspace = nullspace
        self.robot = robot or load_robot()
        self.n_joints = self.robot.n_joints
        # 6 joints (or fewer) have no null space: N = I - J⁺J vanishes, its term is skipped
        self.redundant = self.n_joints > 6
        if not self.redundant:
            log.info(
                "%s: %d arm joints, no redundancy: no null-space term (manipulability, posture, damping, "
                "joint-limit push)",
                self.robot.name,
                self.n_joints,
            )
        self.trajectory = trajectory
        self.gains = gains or ArmGains()
        self.kin = ArmKinematics(self.robot)
        self.dyn = ArmDynamics(model, self.robot)
        self._T_base_A = self.robot.T_base_armbase
        self._tau_max = self.robot.tau_max
        lo, hi = self.robot.q_lower, self.robot.q_upper
        self._margin = self.gains.limit_margin * (hi - lo)
        self._lim_lo, self._lim_hi = lo + self._margin, hi - self._margin
        g = self.gains
        self._kp = np.array([g.kp_pos] * 3 + [g.kp_rot] * 3)
        self._kd = np.array([g.kd_pos] * 3 + [g.kd_rot] * 3)
        self._eye6 = np.eye(6)
        self._R_base_A = self._T_base_A[:3, :3].copy()
        # the mount is usually unrotated: R_A_world is then Rz(yaw)ᵀ, no matmul needed
        self._R_A_base = None if np.array_equal(self._R_base_A, np.eye(3)) else self._R_base_A.T.copy()
        self._t_base_A = [float(v) for v in self._T_base_A[:3, 3]]
        self._t_base_A_tuple = tuple(self._t_base_A)
        self._limit_gain = self.gains.k_limit / (self._margin * self._margin)
        self._quat_key: list | None = None  # the last reference quaternion and its matrix (cache)
        self._R_world_d_cache = np.eye(3)
        # the compiled law's inputs (services/arm/law_jit.py): gains, limits, MuJoCo's buffers, work arrays
        n = self.n_joints
        self._params_jit = np.zeros((5, max(n, law.PARAM_COLS_MIN)))
        self._params_jit[law.P_LO, :n], self._params_jit[law.P_HI, :n] = self._lim_lo, self._lim_hi
        self._params_jit[law.P_GAIN, :n] = self._limit_gain
        gains_row = self._params_jit[law.P_GAINS]
        gains_row[[law.G_KP_POS, law.G_KP_ROT, law.G_KD_POS, law.G_KD_ROT, law.G_BETA, law.G_K_POSTURE]] = (
            g.kp_pos,
            g.kp_rot,
            g.kd_pos,
            g.kd_rot,
            g.beta,
            g.k_posture,
        )
        misc = self._params_jit[law.P_MISC]
        misc[law.M_SINGULAR_MANIP] = g.singular_manip
        misc[law.M_MOUNT : law.M_MOUNT + 3] = self._t_base_A  # (tx, ty, tz), as relative_reference takes it
        misc[law.M_BASE_ACC_TAU] = g.base_acc_tau_s
        self._acc_state = np.zeros(6)  # the base-acceleration filter's (law.A_*), the compiled step's too
        self._p_ee, self._R_ee, self._jac, self._arm_dofs = self.dyn.ee_buffers()
        self._arm_cols = index_slice(self._arm_dofs)
        self._bias = self.dyn.data.qfrc_bias
        self._work = np.zeros((3, self._params_jit.shape[1]))  # q̈, the null-space pull, the task (law.W_*)
        self._qdd, self._null = self._work[law.W_QDD, :n], self._work[law.W_NULL, :n]
        self._task = self._work[law.W_TASK, :6]
        self._pinv_T = np.zeros((6, n), order="F")  # (J Jᵀ)⁻¹ J as LAPACK leaves it
        self._shape_n = (n,)  # the shape of q, q̇ and τ
        self._zeros_n = np.zeros(n)  # the kernels' stand-in for no posture target, no disturbance estimate
        self.compensation = compensation if compensation is not None else ArmCompensation()
        self.observer: MomentumObserver | None = None
        if self.compensation.enabled:
            c = self.compensation
            self.observer = MomentumObserver(c.observer_gain_per_s, c.observer_max_nm, self.n_joints)
            self._M_full = np.zeros((self.dyn.model.nv, self.dyn.model.nv))
            self._vs_arm = index_slice(dof_index(self.dyn.model, self.robot)[1])
            # the arm's rows of M (a view mj_fullM fills in place, where the arm's dofs are contiguous)
            self._M_arm = self._M_full[self._vs_arm] if isinstance(self._vs_arm, slice) else None
            self._qvel = self.dyn.data.qvel
            misc[law.M_OBS_GAIN], misc[law.M_OBS_MAX] = self.observer.gain_per_s, self.observer.max_nm
            misc[law.M_OBS_MAX_GAP] = self.observer.MAX_GAP_S
        self._layout = self._step_layout()
        # the manipulability gain without and with a posture target (the "posture" mode drops it then)
        self._alpha = g.alpha
        self._alpha_with_posture = 0.0 if nullspace == "posture" else g.alpha
        self._table_of: Trajectory | None = None  # the trajectory whose compiled table is _table
        self._table: np.ndarray | None = None
        self.reset()

    def _step_layout(self) -> np.ndarray:
        """law.arm_step's layout (law.L_*): the addresses of MuJoCo's state and of this controller's buffers,
        which live as long as it does (the observer's too: it keeps them in place)."""
        n, dyn = self.n_joints, self.dyn
        native = dyn.native_layout()
        layout = np.zeros(law.L_INDEX + 2 * n + 6, dtype=np.int64)
        layout[law.L_MODEL], layout[law.L_DATA] = native["model"], native["data"]
        for slot, key in (
            (law.L_QPOS, "qpos"),
            (law.L_QVEL, "qvel"),
            (law.L_BIAS, "bias"),
            (law.L_SITE_XPOS, "site_xpos"),
            (law.L_SITE_XMAT, "site_xmat"),
            (law.L_JAC, "jac"),
            (law.L_ACC, "acc"),
            (law.L_MACC, "Macc"),
            (law.L_NQ, "nq"),
            (law.L_NV, "nv"),
            (law.L_SITE, "site"),
        ):
            layout[slot] = native[key]
        self._tau_max = np.ascontiguousarray(self._tau_max, dtype=np.float64)
        for slot, arr in (
            (law.L_PARAMS, self._params_jit),
            (law.L_WORK, self._work),
            (law.L_PINV_T, self._pinv_T),
            (law.L_TAU_MAX, self._tau_max),
        ):
            layout[slot] = arr.ctypes.data
        if self.observer is not None:
            layout[law.L_M_FULL] = self._M_full.ctypes.data
            bufs = self.observer._buffers(dyn.model.nv)
            slots = (law.L_OBS_M, law.L_OBS_NU, law.L_OBS_C, law.L_OBS_S, law.L_OBS_R, law.L_OBS_T)
            for slot, arr in zip(slots, bufs, strict=True):
                layout[slot] = arr.ctypes.data
        layout[law.L_N], layout[law.L_PARAM_COLS] = n, self._params_jit.shape[1]
        layout[law.L_REDUNDANT] = int(self.redundant)
        layout[law.L_ACC_STATE] = self._acc_state.ctypes.data
        layout[law.L_INDEX :] = np.concatenate(
            [native["qpos_arm"], native["qpos_base"], native["dof_arm"], native["dof_base"]]
        )
        return layout

    def reset(self) -> None:
        """Forget the base-acceleration estimate (e.g. after a restart)."""
        self._acc_state[:] = 0.0  # in place: the compiled step holds its address
        if self.observer is not None:
            self.observer.reset()

    # ------------------------------------------------------------ pieces (public for tests)

    def base_acceleration(self, t_s: float, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """Filtered derivative of the measured unicycle speeds: (v̇ [m/s²], ω̇ [rad/s²]). `step` runs the
        same filter compiled (law_jit._base_state), on the same state."""
        seen, prev_t, prev_v, prev_w, acc_v, acc_w = self._acc_state.tolist()
        if seen:
            dt = t_s - prev_t
            if 0 < dt <= 0.05:
                k = dt / (self.gains.base_acc_tau_s + dt)
                acc_v += k * ((v_mps - prev_v) / dt - acc_v)
                acc_w += k * ((omega_radps - prev_w) / dt - acc_w)
            elif dt > 0.05 or dt < 0:
                acc_v = acc_w = 0.0
        self._acc_state[:] = (1.0, t_s, v_mps, omega_radps, acc_v, acc_w)
        return acc_v, acc_w

    def _relative_reference(
        self,
        t_s: float,
        x: float,
        y: float,
        yaw: float,
        v: float,
        w: float,
        vd: float,
        wd: float,
        u: float = 0.0,
        ud: float = 0.0,
        *,
        hold: bool = False,
    ) -> tuple[tuple[float, ...], tuple[list, ...]]:
        """The reference relative to the moving arm base A, in world coordinates (Rᵀ of these is the A-frame
        reference of the module docstring): r = p_d - p_A, ṙ - ω_b × r, ω_d - ω_b, the relative acceleration
        and α_d - α_b - ω_b × ω_d, 15 plain floats; and the world-frame sample (Trajectory.sample_lists).
        The base's planar twist is (v forward, u sideways, ω), its rates (vd, ud, wd)."""
        smp = self.trajectory.sample_lists(t_s)
        if hold:  # a paused task: the pose at t_s, at rest
            smp = (smp[0], smp[1], [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3)
        # one formula: the compiled step's (law.relative_reference); plain floats, so one specialization
        flat = tuple(float(c) for i in (0, 2, 3, 4, 5) for c in smp[i])
        base = (float(x), float(y), float(yaw), float(v), float(w), float(vd), float(wd), float(u), float(ud))
        rel = law.relative_reference(flat, base, self._t_base_A_tuple)
        return rel, smp

    def _R_world_d(self, quat_wxyz: list) -> np.ndarray:
        """The reference orientation as a matrix; a constant one (most paths) is converted once."""
        if quat_wxyz != self._quat_key:
            self._quat_key, self._R_world_d_cache = quat_wxyz, quat_to_matrix(quat_wxyz)
        return self._R_world_d_cache

    def reference_in_arm_frame(
        self,
        t_s: float,
        base_pose: np.ndarray,
        base_v_mps: float,
        base_omega_radps: float,
        base_acc: tuple[float, float] = (0.0, 0.0),
        base_lateral: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, TrajectorySample]:
        """The trajectory at t_s seen from the moving arm base A (the base moves in the plane, yaw only).

        Returns (p_d (3,), R_d (3, 3), v_d, omega_d, a_d, alpha_d) in A, and the world-frame sample.
        """
        x, y, yaw = (float(v) for v in base_pose)
        rel, smp = self._relative_reference(
            t_s,
            x,
            y,
            yaw,
            float(base_v_mps),
            float(base_omega_radps),
            float(base_acc[0]),
            float(base_acc[1]),
            float(base_lateral[0]),
            float(base_lateral[1]),
        )
        c, s = math.cos(yaw), math.sin(yaw)
        Rt = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # Rz(yaw)ᵀ
        if self._R_A_base is not None:
            Rt = self._R_A_base @ Rt
        p, v, om, a, al = (Rt @ np.array(rel[i : i + 3]) for i in range(0, 15, 3))
        R_d = Rt @ self._R_world_d(smp[1])
        return p, R_d, v, om, a, al, TrajectorySample(*map(np.array, smp))

    def joint_limit_push(self, q: np.ndarray) -> np.ndarray:
        """(n,) push away from the limits [rad/s²]: k_limit (depth / margin)², inside the margins only."""
        d = np.minimum(np.maximum(q, self._lim_lo), self._lim_hi) - q  # > 0 below the low margin, < 0 above
        return d * np.abs(d) * self._limit_gain

    # ------------------------------------------------------------ the step

    def step(
        self,
        meas: ArmMeasurement,
        t_s: float | None = None,
        q_posture: np.ndarray | None = None,
        *,
        hold: bool = False,
    ) -> ArmCommand:
        """One control tick: the torque for the measured state, tracking the trajectory at t_s [s] (the
        task time, TaskClock; default: meas.sim_time_ns). `hold`: the task is paused, the reference is
        the pose at t_s at rest (no feed-forward velocity or acceleration).

        `q_posture` (n,) [rad]: a posture target for the null space (a whole-body planner's joint plan at
        t_s), or None; ArmControllerError when it is not n finite values.
        """
        if t_s is None:
            t_s = meas.sim_time_ns * 1e-9
        # float64 arrays (the sim's, a message's) are taken as they are, anything else converted
        q, qd, base_pose, tau_in = meas.q, meas.qd, meas.base_pose, meas.tau_applied
        if type(q) is not _NDARRAY or q.dtype is not _F64:
            q = np.asarray(q, dtype=np.float64)
        if type(qd) is not _NDARRAY or qd.dtype is not _F64:
            qd = np.asarray(qd, dtype=np.float64)
        if type(base_pose) is not _NDARRAY or base_pose.dtype is not _F64:
            base_pose = np.asarray(base_pose, dtype=np.float64)
        if tau_in is not None and (type(tau_in) is not _NDARRAY or tau_in.dtype is not _F64):
            tau_in = np.asarray(tau_in, dtype=np.float64)
        v_b, w_b = float(meas.base_v_mps), float(meas.base_omega_radps)
        shape_n = self._shape_n
        if q.shape != shape_n or qd.shape != shape_n or base_pose.shape != _SHAPE_3:
            self._bad_state(q, qd, base_pose, v_b, w_b)
        # the base's rates (its acceleration filter runs in sim time, whatever the task's time does); a
        # measured acceleration replaces the filter's where it is finite, a sideways pair that is not is 0
        acc = meas.base_acc if meas.base_acc is not None else _NO_ACC
        u_b, ud_b = meas.base_lateral
        rates = (
            meas.sim_time_ns * 1e-9,
            v_b,
            w_b,
            float(acc[0]),
            float(acc[1]),
            float(u_b),
            float(ud_b),
        )
        tau, out, H, pos_err, rot_err, clamped = self._step(
            t_s, q_posture, hold, q, qd, base_pose, rates, tau_in
        )
        n = self.n_joints
        return ArmCommand(tau, out[n : n + 3], out[n + 3 :], H, pos_err, rot_err, clamped)

    def step_state(
        self, state: object, t_s: float, q_posture: np.ndarray | None = None, *, hold: bool = False
    ) -> np.ndarray:
        """`step(measurement_from_sim(state), t_s, q_posture, hold=hold).tau` of a sim.physics.SimState,
        read from the state's fields (the in-process runner's arm: no measurement or command tuple). The
        sim's arrays are float64 and its speeds floats: taken as they are (the kernel checks the arrays'
        lengths and values, ArmControllerError as `step` raises it)."""
        m = state.meas
        if m is None:  # the exact sim: the state itself
            m = state
        rates = (
            state.sim_time_ns * 1e-9,
            m.base_v_mps,
            m.base_omega_radps,
            m.base_acc_v_mps2,
            m.base_acc_omega_radps2,
            m.base_v_lateral_mps,
            m.base_acc_lateral_mps2,
        )
        return self._step(t_s, q_posture, hold, m.q, m.qd, m.base_pose, rates, state.tau)[0]

    def _step(
        self,
        t_s: float,
        q_posture: np.ndarray | None,
        hold: bool,
        q: np.ndarray,
        qd: np.ndarray,
        base_pose: np.ndarray,
        rates: tuple,
        tau_in: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, float, float, float, bool]:
        """`step` of float64 arrays q, q̇ (n,), the base pose (3,) and the applied torque (n,) or None (any
        other length: not reported), `rates` the base's as law.arm_step takes them (sim time [s], v, ω, the
        measured v̇ and ω̇ or NaN, the sideways u and u̇): (tau (n,), out (n + 7,): the torque (tau is a view
        of it), the reference's position and orientation; H, |e_pos|, |e_rot|, clamped)."""
        n = self.n_joints
        posture = q_posture is not None
        if posture:
            q_posture = np.asarray(q_posture, dtype=np.float64)
            if q_posture.shape != (n,) or not np.isfinite(q_posture).all():
                raise ArmControllerError(f"posture target needs {n} finite values, got {q_posture.tolist()}")
        # One compiled call (law.arm_step) from here to the torque: MuJoCo on the controller's model (M,
        # the bias, the EE pose and Jacobian in one pass), steps 2-3 in world coordinates (they are
        # R_world_A times the A-frame ones: the gains act per 3-D block, isotropically, so q̈ and the torque
        # are the same without rotating into A; the Hessian, J̇q̇, H and ∇H from J's columns, the one
        # Cholesky factor of J Jᵀ that gives H also gives J⁺), M ν̇ with the base's measured acceleration,
        # the observer and the clamp; an LSPB of a constant orientation is sampled there too. The two rare
        # branches come back here: J's rank where only its singular values decide, and the damped solve
        # near singularities.
        observe = self.observer is not None
        tau_applied, reported = self._zeros_n, False
        # a malformed applied torque is not reported (the observer starts again), a NaN or inf neither (the
        # kernel's finite_tau_only)
        if observe and tau_in is not None and tau_in.shape == self._shape_n:
            tau_applied, reported = tau_in, True
        if posture:
            alpha, target = self._alpha_with_posture, q_posture
        else:
            alpha, target = self._alpha, self._zeros_n
        if self.trajectory is not self._table_of:
            self._table_of, self._table = self.trajectory, self.trajectory.compiled_table()
        out = np.empty(n + 7)  # the torque, the reference's position and orientation
        tau = out[:n]
        table = self._table
        if table is not None:
            t_s = float(t_s)
            status, H, pos_err, rot_err, clamped = _ARM_STEP_LSPB(
                self._layout,
                table,
                t_s,
                hold,
                q,
                qd,
                base_pose,
                rates,
                alpha,
                target,
                posture,
                _DECIDE,
                observe,
                reported,
                tau_applied,
                out,
            )
            if status == _STEP_DONE:  # (nearly every tick)
                return tau, out, H, pos_err, rot_err, clamped
            step_args = (self._layout, table, t_s, hold, q, qd, base_pose, rates, alpha, target, posture)
            step, step_out = _ARM_STEP_LSPB, out
        else:
            pos_d, quat_d, vel_d, omega_d, acc_d, alpha_d = self.trajectory.sample_lists(t_s)
            if hold:  # a paused task: the pose at t_s, at rest
                vel_d = omega_d = acc_d = alpha_d = (0.0, 0.0, 0.0)
            out[n : n + 3], out[n + 3 :] = pos_d, quat_d
            smp = (*pos_d, *vel_d, *omega_d, *acc_d, *alpha_d)
            step_args = (self._layout, q, qd, base_pose, rates, smp, tuple(quat_d), alpha, target, posture)
            step, step_out = law.arm_step, tau
            status, H, pos_err, rot_err, clamped = step(
                *step_args, _DECIDE, observe, reported, tau_applied, tau
            )
        if status != _STEP_DONE:
            obs_args = (observe, reported, tau_applied)
            if status == law.STEP_BAD_STATE:
                self._bad_state(q, qd, base_pose, rates[1], rates[2])
            if status == law.STEP_UNDECIDED:  # J's conditioning: in the band only its singular values decide
                rank = (
                    law.SINGULAR
                    if is_singular(np.ascontiguousarray(self._J_arm()), self._pinv_T)
                    else law.FULL_RANK
                )
                status, H, pos_err, rot_err, clamped = step(*step_args, rank, *obs_args, step_out)
            if status == law.STEP_DAMPED:
                # q̈ = J⁺ (ẍ_ref - J̇q̇) + N null with N = I - J⁺J, as null + J⁺ task, task = ẍ_ref - J̇q̇ - J null
                g = self.gains
                J = self._J_arm()
                A = J @ J.T
                if H < g.singular_manip:  # damped least squares near singularities
                    A += (g.damping_max**2) * (1.0 - (H / g.singular_manip) ** 2) * self._eye6
                qdd = self._null + J.T @ np.linalg.solve(A, self._task)
                clamped = law.arm_finish(self._layout, qdd, base_pose, rates, *obs_args, tau)
        return tau, out, H, pos_err, rot_err, clamped

    def _bad_state(
        self, q: np.ndarray, qd: np.ndarray, base_pose: np.ndarray, v_b: float, w_b: float
    ) -> None:
        n = self.n_joints
        raise ArmControllerError(
            f"state needs {n} q, {n} qd, 3 base pose values, all finite; got q={q.tolist()}, "
            f"qd={qd.tolist()}, base={base_pose.tolist()}, v={v_b}, omega={w_b}"
        )

    def _J_arm(self) -> np.ndarray:
        """The arm's columns of the EE site's world Jacobian (6, n) at the last `dyn.forward`: a view of
        MuJoCo's buffer where the arm's dofs are contiguous (BLAS then sums as it did on it)."""
        return self._jac[:, :, self._arm_cols].reshape(6, self.n_joints)

    def horizon(self, t_s: float, n_steps: int, dt_s: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The EE reference over a horizon: [(t, pos_m (3,), quat_wxyz (4,)) for t = t_s + k dt_s, k < n]."""
        out = []
        for k in range(n_steps):
            t = t_s + k * dt_s
            smp = self.trajectory.sample(t)
            out.append((t, smp.pos_m, smp.quat_wxyz))
        return out


class JointPlanTrack:
    """A joint plan as a posture target over time: rows q (M, n) [rad] at increasing sim times (M,) [ns].

    `at(t_ns)` interpolates each joint linearly; outside [first time, last time] the plan is not fresh
    and gives None (the controller then has no posture target).
    """

    def __init__(self, sim_time_ns: np.ndarray, q: np.ndarray, planner: str = "") -> None:
        t = np.asarray(sim_time_ns, dtype=np.int64)
        qa = np.asarray(q, dtype=np.float64)
        if t.ndim != 1 or len(t) < 1 or qa.ndim != 2 or qa.shape[0] != len(t) or qa.shape[1] < 1:
            raise ArmControllerError(
                f"joint plan needs M >= 1 times and (M, n) joint angles, got {t.shape} and {qa.shape}"
            )
        if not np.all(np.isfinite(qa)) or np.any(np.diff(t) <= 0):
            raise ArmControllerError("joint plan needs finite joint angles at strictly increasing times")
        self.sim_time_ns, self.q, self.planner = t, qa, planner
        self._t_s = (t - t[0]) * 1e-9
        self._q = np.ascontiguousarray(qa)  # the kernel's rows (law.plan_at)

    @property
    def start_ns(self) -> int:
        return int(self.sim_time_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.sim_time_ns[-1])

    def at(self, t_ns: int) -> np.ndarray | None:
        """The plan's joint angles (n,) at sim time t_ns, or None outside the plan's time span."""
        if t_ns < self.start_ns or t_ns > self.end_ns:
            return None
        if len(self._t_s) == 1:
            return self.q[0].copy()
        x = (t_ns - self.start_ns) * 1e-9
        out = np.empty(self._q.shape[1])
        law.plan_at(self._t_s, self._q, x, out)  # np.interp's values per joint, in one call
        return out


class PostureBook:
    """The joint plans a whole-body planner sent, as the controller's null-space posture target.

    At most `keep` plans are kept, by start time. The target at a state (sim time t, tick k) is the newest
    plan that started at least one MPC period (`mpc_period_ticks` ticks) before t, interpolated at t,
    while it covers t (`JointPlanTrack.at`); the plans older than it are dropped (superseded). Pure: the
    arm service guards it with its lock, the in-process runner calls it as it is.
    """

    def __init__(self, mpc_period_ticks: int, keep: int = 8) -> None:
        if mpc_period_ticks < 1 or keep < 1:
            raise ArmControllerError(
                f"PostureBook needs mpc_period_ticks >= 1 and keep >= 1, got {mpc_period_ticks}, {keep}"
            )
        self.mpc_period_ticks, self.keep = mpc_period_ticks, keep
        self._plans: list[JointPlanTrack] = []  # oldest first

    def __len__(self) -> int:
        return len(self._plans)

    def add(self, plan: JointPlanTrack) -> None:
        self._plans.append(plan)
        self._plans.sort(key=lambda p: p.start_ns)
        del self._plans[: -self.keep]  # a few in flight at most

    def clear(self) -> None:
        self._plans.clear()

    def target(self, sim_time_ns: int, tick: int) -> np.ndarray | None:
        """The posture target (n,) [rad] at a state's sim time and tick, or None."""
        if tick <= 0 or not self._plans:
            return None
        delay_ns = (sim_time_ns // tick) * self.mpc_period_ticks  # one MPC period in sim time
        active = None
        for i, plan in enumerate(self._plans):
            if plan.start_ns + delay_ns <= sim_time_ns:
                active = i
        if active is None:
            return None
        del self._plans[:active]  # older plans are superseded
        return self._plans[0].at(sim_time_ns)


class HorizonSampler:
    """The EE reference over the MPC's horizon as the arm publishes it (`arm/ee_horizon`): `steps` poses and
    twists of the trajectory `dt_s` [s] apart from the task time on, stamped in sim time."""

    def __init__(self, trajectory: Trajectory, steps: int, dt_s: float) -> None:
        self.trajectory, self.steps, self.dt_s = trajectory, steps, dt_s
        self._offsets_ns = [int(round(k * dt_s * 1e9)) for k in range(steps)]
        self._offsets = np.array(self._offsets_ns, dtype=np.int64)
        self._table_of: Trajectory | None = None  # the trajectory whose compiled table is _table
        self._table: np.ndarray | None = None
        self._R_d: np.ndarray | None = None  # the table's orientation, as pose_to_matrix makes it
        self._quat_key: list | None = None  # the last orientation `horizon` turned into a matrix, and it
        self._quat_R: np.ndarray | None = None

    def message(self, sim_time_ns: int, task_ns: int | None = None, paused: bool = False) -> pb.EeHorizon:
        """The EeHorizon of the state at `sim_time_ns`, from task time `task_ns` [ns] (None: sim time); a
        paused task holds its pose, at rest, over the whole horizon."""
        msg = pb.EeHorizon()
        msg.header.sim_time_ns = sim_time_ns
        t_s = (sim_time_ns if task_ns is None else task_ns) * 1e-9
        sample = self.trajectory.sample_lists
        poses, twist = msg.T_world_ee, []
        for k in range(self.steps):
            pos, quat, vel, omega, _, _ = sample(t_s if paused else t_s + k * self.dt_s)
            if paused:
                vel, omega = [0.0] * 3, [0.0] * 3
            p = poses.add()
            p.x, p.y, p.z = pos
            p.qw, p.qx, p.qy, p.qz = quat
            twist += vel
            twist += omega
        msg.sim_time_ns.extend([sim_time_ns + dt_ns for dt_ns in self._offsets_ns])
        msg.twist.extend(twist)
        return msg

    def horizon(self, sim_time_ns: int, task_ns: int | None = None, paused: bool = False) -> Horizon:
        """`horizon_from_msg(self.message(...))` to the bit, without the message (the in-process runner's
        arm: no bus between it and the planner). An LSPB of a constant orientation is sampled compiled
        (law.lspb_horizon, the operations of `sample_lists`); its orientation is made into a matrix once."""
        if self.trajectory is not self._table_of:
            self._table_of, self._table = self.trajectory, self.trajectory.compiled_table()
            if self._table is not None:
                self._R_d = rotation_from_wxyz(*self._table[5:9].tolist())
        t_s = (sim_time_ns if task_ns is None else task_ns) * 1e-9
        T = np.empty((self.steps, 4, 4))
        vel = np.zeros(3)
        if self._table is not None:
            law.lspb_horizon(self._table, t_s, float(self.dt_s), bool(paused), self._R_d, T, vel)
        else:
            sample = self.trajectory.sample_lists
            last_vel = None
            for k in range(self.steps):
                pos, quat, last_vel, _, _, _ = sample(t_s if paused else t_s + k * self.dt_s)
                if quat != self._quat_key:  # a constant orientation: one matrix
                    self._quat_key, self._quat_R = quat, rotation_from_wxyz(*quat)
                T[k, :3, :3] = self._quat_R
                T[k, :3, 3] = pos
                T[k, 3] = (0.0, 0.0, 0.0, 1.0)
            if last_vel is not None and not paused:
                last = np.array(last_vel, dtype=np.float64)
                if np.all(np.isfinite(last)):
                    vel = last
        return Horizon(int(sim_time_ns), EeHorizon(self._offsets + int(sim_time_ns), T), vel)


def joint_plan_from_msg(msg: object, n_joints: int) -> JointPlanTrack:
    """JointPlanTrack from an irmpc.v1.JointPlan message of an arm of `n_joints`; ArmControllerError if it
    is malformed."""
    n, j = int(msg.n_steps), int(n_joints)
    if len(msg.q) != j * n or len(msg.sim_time_ns) != n:
        raise ArmControllerError(
            f"JointPlan with n_steps {n} needs {j * n} q values ({j} joints) and {n} times, "
            f"got {len(msg.q)} and {len(msg.sim_time_ns)}"
        )
    q = np.fromiter(msg.q, dtype=np.float64, count=j * n).reshape(n, j)
    return JointPlanTrack(np.fromiter(msg.sim_time_ns, dtype=np.int64, count=n), q, msg.planner)


def measurement_from_sim(state: object) -> ArmMeasurement:
    """ArmMeasurement from a sim.physics.SimState: what its sensing measured (`state.meas`) when the
    fidelity profile senses, else the state itself (the exact sim)."""
    m = state.meas
    if m is not None:
        return ArmMeasurement(
            state.tick,
            state.sim_time_ns,
            m.base_pose,
            m.base_v_mps,
            m.base_omega_radps,
            m.q,
            m.qd,
            (m.base_acc_v_mps2, m.base_acc_omega_radps2),
            (m.base_v_lateral_mps, m.base_acc_lateral_mps2),
            state.tau,
        )
    return ArmMeasurement(
        state.tick,
        state.sim_time_ns,
        state.base_pose,
        state.base_v_mps,
        state.base_omega_radps,
        state.q,
        state.qd,
        (state.base_acc_v_mps2, state.base_acc_omega_radps2),
        (state.base_v_lateral_mps, state.base_acc_lateral_mps2),
        state.tau,
    )


def measurement_from_msg(msg: object, n_joints: int) -> ArmMeasurement:
    """ArmMeasurement from an irmpc.v1.RobotState message of an arm of `n_joints`; ArmControllerError if it
    is malformed."""
    q, qd, tau = msg.q[:], msg.qd[:], msg.tau[:]  # a slice is a plain list: faster than iterating the field
    n = n_joints
    if len(q) != n or len(qd) != n:
        raise ArmControllerError(f"RobotState needs {n} q and {n} qd, got {len(q)} and {len(qd)}")
    # one array for q, q̇, the base pose (and τ): views of it (np.array's per-call cost, once)
    with_tau = len(tau) == n
    values = np.array(
        q + qd + [msg.base_x, msg.base_y, msg.base_yaw] + (tau if with_tau else []), dtype=np.float64
    )
    # (the message's integer and double fields read as Python ints and floats already)
    return ArmMeasurement(
        msg.tick,
        msg.header.sim_time_ns,
        values[2 * n : 2 * n + 3],
        msg.base_v,
        msg.base_omega,
        values[:n],
        values[n : 2 * n],
        (msg.base_acc_v, msg.base_acc_omega),
        (msg.base_v_lateral, msg.base_acc_lateral),
        values[2 * n + 3 :] if with_tau else None,
    )


def world_ee(controller: ArmController, meas: ArmMeasurement) -> np.ndarray:
    """The EE pose in the world (4x4) that the controller sees for a measurement (for logs and tests)."""
    return controller.kin.T_world_ee(meas.q, tuple(float(v) for v in meas.base_pose))
