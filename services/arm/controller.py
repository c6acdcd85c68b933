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

The base's acceleration is not in the state: the core differentiates the measured unicycle speeds
(first-order filter, `base_acc_tau_s`). Everything depends only on the sequence of states given, so a
lockstep run is reproducible bit for bit. The core never reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from services.errors import ServicesError
from sim.kinematics import ArmDynamics, ArmKinematics
from sim.model import dof_index
from sim.robot import Robot, load_robot
from sim.trajectory import Trajectory, TrajectorySample, matrix_to_quat, quat_log, quat_to_matrix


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
    q: np.ndarray  # (7,) rad
    qd: np.ndarray  # (7,) rad/s
    # measured (v̇ m/s², ω̇ rad/s²) of the base when the state carries it; None: the controller estimates it
    base_acc: tuple[float, float] | None = None


class ArmCommand(NamedTuple):
    """The controller's output for one tick."""

    tau: np.ndarray  # (7,) N·m, within ±tau_max
    ref_pos_m: np.ndarray  # (3,) EE reference in the world
    ref_quat_wxyz: np.ndarray  # (4,)
    manipulability: float
    pos_err_m: float  # |p_d - p|
    rot_err_rad: float  # angle of R_d Rᵀ
    clamped: bool  # the torque hit ±tau_max


class ArmController:
    """Task-space computed-torque tracking of a world-frame EE trajectory from a moving base.

    Args:
        trajectory: the EE reference (world frame, times in sim time [s]).
        gains: ArmGains.
        robot: the robot (limits, mount).
        model: a MuJoCo model for the dynamics (default: the robot on a floor); obstacles do not matter.
        nullspace: one of NULLSPACE_MODES.
    """

    def __init__(
        self,
        trajectory: Trajectory,
        gains: ArmGains | None = None,
        robot: Robot | None = None,
        model: mujoco.MjModel | None = None,
        nullspace: str = "manip",
    ) -> None:
        if nullspace not in NULLSPACE_MODES:
            raise ArmControllerError(
                f"unknown null-space mode {nullspace!r}; valid: {', '.join(NULLSPACE_MODES)}"
            )
        self.nullspace = nullspace
        self.robot = robot or load_robot()
        self.trajectory = trajectory
        self.gains = gains or ArmGains()
        self.kin = ArmKinematics(self.robot)
        self.dyn = ArmDynamics(model)
        self._vadr_base, self._vadr_arm = dof_index(self.dyn.model)
        self._acc_vec = np.zeros(self.dyn.model.nv)
        self._acc_out = np.zeros(self.dyn.model.nv)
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
        self._t_base_A = [float(v) for v in self._T_base_A[:3, 3]]
        self._e, self._xd_d, self._xdd_d = np.empty(6), np.empty(6), np.empty(6)
        self._base_qvel = np.zeros(3)
        self.reset()

    def reset(self) -> None:
        """Forget the base-acceleration estimate (e.g. after a restart)."""
        self._prev_t_s: float | None = None
        self._prev_v = 0.0
        self._prev_w = 0.0
        self._acc_v = 0.0
        self._acc_w = 0.0

    # ------------------------------------------------------------ pieces (public for tests)

    def base_acceleration(self, t_s: float, v_mps: float, omega_radps: float) -> tuple[float, float]:
        """Filtered derivative of the measured unicycle speeds: (v̇ [m/s²], ω̇ [rad/s²])."""
        if self._prev_t_s is not None:
            dt = t_s - self._prev_t_s
            if 0 < dt <= 0.05:
                k = dt / (self.gains.base_acc_tau_s + dt)
                self._acc_v += k * ((v_mps - self._prev_v) / dt - self._acc_v)
                self._acc_w += k * ((omega_radps - self._prev_w) / dt - self._acc_w)
            elif dt > 0.05 or dt < 0:
                self._acc_v = self._acc_w = 0.0
        self._prev_t_s, self._prev_v, self._prev_w = t_s, v_mps, omega_radps
        return self._acc_v, self._acc_w

    def reference_in_arm_frame(
        self,
        t_s: float,
        base_pose: np.ndarray,
        base_v_mps: float,
        base_omega_radps: float,
        base_acc: tuple[float, float] = (0.0, 0.0),
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, TrajectorySample]:
        """The trajectory at t_s seen from the moving arm base A (the base moves in the plane, yaw only).

        Returns (p_d (3,), R_d (3, 3), v_d, omega_d, a_d, alpha_d) in A, and the world-frame sample.
        """
        smp = self.trajectory.sample(t_s)
        x, y, yaw = float(base_pose[0]), float(base_pose[1]), float(base_pose[2])
        c, s = math.cos(yaw), math.sin(yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        Rt = (Rz @ self._R_base_A).T  # R_A_world
        w, wd, v, vd = base_omega_radps, base_acc[1], base_v_mps, base_acc[0]
        # base origin -> arm base in the world, and the arm base's world velocity and acceleration
        rx, ry, rz = (
            c * self._t_base_A[0] - s * self._t_base_A[1],
            s * self._t_base_A[0] + c * self._t_base_A[1],
            self._t_base_A[2],
        )
        vAx, vAy = v * c - w * ry, v * s + w * rx
        aAx = vd * c - v * w * s - wd * ry - w * w * rx
        aAy = vd * s + v * w * c + wd * rx - w * w * ry
        px, py, pz = smp.pos_m
        r0, r1, r2 = px - (x + rx), py - (y + ry), pz - rz
        vx, vy, vz = smp.vel_mps
        d0, d1, d2 = vx - vAx, vy - vAy, vz
        ax, ay, az = smp.acc_mps2
        dd0, dd1, dd2 = ax - aAx, ay - aAy, az
        # ω_b = (0, 0, w): ω × u = (-w u_y, w u_x, 0)
        p_d = Rt @ np.array([r0, r1, r2])
        v_d = Rt @ np.array([d0 + w * r1, d1 - w * r0, d2])
        a_d = Rt @ np.array(
            [
                dd0 + wd * r1 + 2.0 * w * d1 - w * w * r0,
                dd1 - wd * r0 - 2.0 * w * d0 - w * w * r1,
                dd2,
            ]
        )
        R_d = Rt @ quat_to_matrix(smp.quat_wxyz)
        ox, oy, oz = smp.omega_radps
        om_d = Rt @ np.array([ox, oy, oz - w])
        alx, aly, alz = smp.alpha_radps2
        al_d = Rt @ np.array([alx + w * oy, aly - w * ox, alz - wd])
        return p_d, R_d, v_d, om_d, a_d, al_d, smp

    def joint_limit_push(self, q: np.ndarray) -> np.ndarray:
        """(7,) push away from the limits [rad/s²]: k_limit (depth / margin)², inside the margins only."""
        lo = np.maximum(self._lim_lo - q, 0.0) / self._margin
        hi = np.maximum(q - self._lim_hi, 0.0) / self._margin
        return self.gains.k_limit * (lo * lo - hi * hi)

    # ------------------------------------------------------------ the step

    def step(
        self, meas: ArmMeasurement, t_s: float | None = None, q_posture: np.ndarray | None = None
    ) -> ArmCommand:
        """One control tick: the torque for the measured state at sim time t_s (default: meas.sim_time_ns).

        `q_posture` (7,) [rad]: a posture target for the null space (a whole-body planner's joint plan at
        t_s), or None; ArmControllerError when it is not 7 finite values.
        """
        if q_posture is not None:
            q_posture = np.asarray(q_posture, dtype=np.float64)
            if q_posture.shape != (7,) or not np.all(np.isfinite(q_posture)):
                raise ArmControllerError(f"posture target needs 7 finite values, got {q_posture.tolist()}")
        if t_s is None:
            t_s = meas.sim_time_ns * 1e-9
        q = np.asarray(meas.q, dtype=np.float64)
        qd = np.asarray(meas.qd, dtype=np.float64)
        base_pose = np.asarray(meas.base_pose, dtype=np.float64)
        v_b, w_b = float(meas.base_v_mps), float(meas.base_omega_radps)
        checksum = float(q.sum() + qd.sum() + base_pose.sum()) + v_b + w_b  # nan/inf if any entry is
        if q.shape != (7,) or qd.shape != (7,) or base_pose.shape != (3,) or not math.isfinite(checksum):
            raise ArmControllerError(
                f"state needs 7 q, 7 qd, 3 base pose values, all finite; got q={q.tolist()}, "
                f"qd={qd.tolist()}, base={base_pose.tolist()}, v={v_b}, omega={w_b}"
            )
        g = self.gains
        acc = self.base_acceleration(t_s, v_b, w_b)  # keeps the estimate current either way
        if meas.base_acc is not None and math.isfinite(meas.base_acc[0] + meas.base_acc[1]):
            acc = (float(meas.base_acc[0]), float(meas.base_acc[1]))
        p_d, R_d, v_d, om_d, a_d, al_d, smp = self.reference_in_arm_frame(t_s, base_pose, v_b, w_b, acc)

        ks = self.kin.compute(q, qd)
        T, J = ks.T_armbase_ee, ks.jacobian
        e, xd_d, xdd_d = self._e, self._xd_d, self._xdd_d
        e[:3] = p_d - T[:3, 3]
        e[3:] = 2.0 * quat_log(matrix_to_quat(R_d @ T[:3, :3].T))  # rotation vector of R_d Rᵀ (in A)
        xd_d[:3], xd_d[3:] = v_d, om_d
        xdd_d[:3], xdd_d[3:] = a_d, al_d
        xdd_ref = xdd_d + self._kd * (xd_d - J @ qd) + self._kp * e

        H = ks.manipulability
        A = J @ J.T
        if H < g.singular_manip:  # damped least squares near singularities
            A += (g.damping_max**2) * (1.0 - (H / g.singular_manip) ** 2) * self._eye6
        J_pinv = J.T @ np.linalg.inv(A)  # (7, 6)
        qdd = J_pinv @ (xdd_ref - ks.jdot_qd)
        alpha = 0.0 if (q_posture is not None and self.nullspace == "posture") else g.alpha
        null = alpha * ks.manipulability_grad + self.joint_limit_push(q) - g.beta * qd
        if q_posture is not None:
            null += g.k_posture * (q_posture - q)
        qdd += null - J_pinv @ (J @ null)  # N null, N = I - J⁺J

        c, s = math.cos(base_pose[2]), math.sin(base_pose[2])
        bq = self._base_qvel
        bq[0], bq[1], bq[2] = v_b * c, v_b * s, w_b
        M, bias = self.dyn.compute(q, qd, base_pose, bq)
        tau = M @ qdd + bias
        if acc[0] != 0.0 or acc[1] != 0.0:  # M_arm,base · base acceleration (world x, y, yaw)
            av = self._acc_vec
            av[self._vadr_base] = (acc[0] * c - v_b * w_b * s, acc[0] * s + v_b * w_b * c, acc[1])
            mujoco.mj_mulM(self.dyn.model, self.dyn.data, self._acc_out, av)
            tau += self._acc_out[self._vadr_arm]
        over = np.abs(tau) > self._tau_max
        clamped = bool(over.any())
        if clamped:
            tau = np.clip(tau, -self._tau_max, self._tau_max)
        pos_err = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        rot_err = math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
        return ArmCommand(tau, smp.pos_m, smp.quat_wxyz, H, pos_err, rot_err, clamped)

    def horizon(self, t_s: float, n_steps: int, dt_s: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """The EE reference over a horizon: [(t, pos_m (3,), quat_wxyz (4,)) for t = t_s + k dt_s, k < n]."""
        out = []
        for k in range(n_steps):
            t = t_s + k * dt_s
            smp = self.trajectory.sample(t)
            out.append((t, smp.pos_m, smp.quat_wxyz))
        return out


class JointPlanTrack:
    """A joint plan as a posture target over time: rows q (M, 7) [rad] at increasing sim times (M,) [ns].

    `at(t_ns)` interpolates each joint linearly; outside [first time, last time] the plan is not fresh
    and gives None (the controller then has no posture target).
    """

    def __init__(self, sim_time_ns: np.ndarray, q: np.ndarray, planner: str = "") -> None:
        t = np.asarray(sim_time_ns, dtype=np.int64)
        qa = np.asarray(q, dtype=np.float64)
        if t.ndim != 1 or len(t) < 1 or qa.shape != (len(t), 7):
            raise ArmControllerError(
                f"joint plan needs M >= 1 times and (M, 7) joint angles, got {t.shape} and {qa.shape}"
            )
        if not np.all(np.isfinite(qa)) or np.any(np.diff(t) <= 0):
            raise ArmControllerError("joint plan needs finite joint angles at strictly increasing times")
        self.sim_time_ns, self.q, self.planner = t, qa, planner
        self._t_s = (t - t[0]) * 1e-9

    @property
    def start_ns(self) -> int:
        return int(self.sim_time_ns[0])

    @property
    def end_ns(self) -> int:
        return int(self.sim_time_ns[-1])

    def at(self, t_ns: int) -> np.ndarray | None:
        """The plan's joint angles (7,) at sim time t_ns, or None outside the plan's time span."""
        if t_ns < self.start_ns or t_ns > self.end_ns:
            return None
        if len(self._t_s) == 1:
            return self.q[0].copy()
        x = (t_ns - self.start_ns) * 1e-9
        return np.array([np.interp(x, self._t_s, self.q[:, j]) for j in range(7)])


def joint_plan_from_msg(msg: object) -> JointPlanTrack:
    """JointPlanTrack from an irmpc.v1.JointPlan message; ArmControllerError if it is malformed."""
    n = int(msg.n_steps)
    if len(msg.q) != 7 * n or len(msg.sim_time_ns) != n:
        raise ArmControllerError(
            f"JointPlan with n_steps {n} needs {7 * n} q values and {n} times, "
            f"got {len(msg.q)} and {len(msg.sim_time_ns)}"
        )
    q = np.fromiter(msg.q, dtype=np.float64, count=7 * n).reshape(n, 7)
    return JointPlanTrack(np.fromiter(msg.sim_time_ns, dtype=np.int64, count=n), q, msg.planner)


def measurement_from_sim(state: object) -> ArmMeasurement:
    """ArmMeasurement from a sim.physics.SimState."""
    return ArmMeasurement(
        state.tick,
        state.sim_time_ns,
        state.base_pose,
        state.base_v_mps,
        state.base_omega_radps,
        state.q,
        state.qd,
        (state.base_acc_v_mps2, state.base_acc_omega_radps2),
    )


def measurement_from_msg(msg: object) -> ArmMeasurement:
    """ArmMeasurement from an irmpc.v1.RobotState message; ArmControllerError if it is malformed."""
    q = np.fromiter(msg.q, dtype=np.float64, count=len(msg.q))
    qd = np.fromiter(msg.qd, dtype=np.float64, count=len(msg.qd))
    if q.shape != (7,) or qd.shape != (7,):
        raise ArmControllerError(f"RobotState needs 7 q and 7 qd, got {q.size} and {qd.size}")
    return ArmMeasurement(
        int(msg.tick),
        int(msg.header.sim_time_ns),
        np.array([msg.base_x, msg.base_y, msg.base_yaw]),
        float(msg.base_v),
        float(msg.base_omega),
        q,
        qd,
        (float(msg.base_acc_v), float(msg.base_acc_omega)),
    )


def world_ee(controller: ArmController, meas: ArmMeasurement) -> np.ndarray:
    """The EE pose in the world (4x4) that the controller sees for a measurement (for logs and tests)."""
    return controller.kin.T_world_ee(meas.q, tuple(float(v) for v in meas.base_pose))
