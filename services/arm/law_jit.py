"""Compiled (numba) kernels of the arm controller's 1 kHz step (issue #17): steps 2-3 of the task-space law
(services/arm/core.py's module docstring) in world coordinates, the momentum observer's update, and the
torque's last sum and clamp; one call each instead of a few dozen numpy calls.

Bit for bit the numpy code they replace: the same scalar and elementwise operations in the same order, the
same matrix products through the same BLAS (numba's np.dot calls scipy's, whose OpenBLAS gives numpy's
sums), the kinematics of sim/kinematics_jit.py (tests/services/test_arm_law_jit.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.kinematics_jit import _UPLO_U, DECIDE, FULL_RANK, RANK_UNDECIDED, SINGULAR, differential_into

# the rows of `task_space_qdd`'s params array (4, max(n, 6)), which ArmController fills: the joint-limit
# margins' inner edges and the push's gain per joint, then the gains
P_LO, P_HI, P_GAIN, P_GAINS = range(4)
G_KP_POS, G_KP_ROT, G_KD_POS, G_KD_ROT, G_BETA, G_K_POSTURE = range(6)  # in row P_GAINS
# the rows of its work array (3, max(n, 6)): q̈ (n), the null-space pull (n), the task (6)
W_QDD, W_NULL, W_TASK = range(3)

__all__ = [
    "DECIDE",
    "FULL_RANK",
    "RANK_UNDECIDED",
    "SINGULAR",
    "W_NULL",
    "W_QDD",
    "W_TASK",
    "finish_torque",
    "momentum_update",
    "relative_reference",
    "rotation_vector",
    "state_checksum",
    "task_space_qdd",
]


@njit(cache=True)
def rotation_vector(
    r00: float, r01: float, r02: float, r10: float, r11: float, r12: float, r20: float, r21: float, r22: float
) -> tuple[float, float, float]:
    """The rotation vector of the rotation matrix (r00 ... r22): 2 log(q), q its unit
    quaternion by Shepperd's method (sim.trajectory.shepperd_wxyz) with w >= 0; the same operations."""
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    w, x, y, z = w / n, x / n, y / n, z / n
    sv = math.sqrt(x * x + y * y + z * z)
    if sv < 1e-12:
        return 2.0 * x, 2.0 * y, 2.0 * z
    f = 2.0 * math.atan2(sv, w) / sv
    return f * x, f * y, f * z


@njit(cache=True)
def state_checksum(q: np.ndarray, qd: np.ndarray) -> float:
    """float((q + qd).sum()): numpy's sum of so few entries runs left to right, so does this one."""
    s = 0.0
    for i in range(q.shape[0]):
        s += q[i] + qd[i]
    return s


@njit(cache=True)
def relative_reference(
    smp: tuple, base: tuple, t_base_A: tuple
) -> tuple[
    float, float, float, float, float, float, float, float, float, float, float, float, float, float, float
]:
    """services.arm.core.ArmController._relative_reference's 15 floats, the same operations: the sample's
    (pos, vel, omega, acc, alpha) as 15 floats `smp`, the base's (x, y, yaw, v, w, vd, wd, u, ud) `base`,
    the mount's offset (tx, ty, tz) in the base frame."""
    px, py, pz, vx, vy, vz, ox, oy, oz, ax, ay, az, alx, aly, alz = smp
    x, y, yaw, v, w, vd, wd, u, ud = base
    tx, ty, tz = t_base_A
    c, s = math.cos(yaw), math.sin(yaw)
    rx, ry = c * tx - s * ty, s * tx + c * ty
    vAx, vAy = v * c - u * s - w * ry, v * s + u * c + w * rx
    aAx = (vd - w * u) * c - (ud + w * v) * s - wd * ry - w * w * rx
    aAy = (vd - w * u) * s + (ud + w * v) * c + wd * rx - w * w * ry
    r0, r1, r2 = px - (x + rx), py - (y + ry), pz - tz
    d0, d1, d2 = vx - vAx, vy - vAy, vz
    dd0, dd1, dd2 = ax - aAx, ay - aAy, az
    return (
        r0,
        r1,
        r2,
        d0 + w * r1,
        d1 - w * r0,
        d2,
        ox,
        oy,
        oz - w,
        dd0 + wd * r1 + 2.0 * w * d1 - w * w * r0,
        dd1 - wd * r0 - 2.0 * w * d0 - w * w * r1,
        dd2,
        alx + w * oy,
        aly - w * ox,
        alz - wd,
    )


@njit(cache=True)
def task_space_qdd(
    jac: np.ndarray,
    arm_dofs: np.ndarray,
    p_ee: np.ndarray,
    R_ee: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    smp: tuple,
    base: tuple,
    t_base_A: tuple,
    R_d: np.ndarray,
    params: np.ndarray,
    alpha: float,
    q_posture: np.ndarray,
    use_posture: bool,
    redundant: bool,
    rank: int,
    work: np.ndarray,
    pinv_T: np.ndarray,
) -> tuple[int, float, float, float, float, float, float, float]:
    """q̈ of steps 2-3 (world coordinates) into work[W_QDD, :n], from MuJoCo's EE-site Jacobian buffer
    jac (2, 3, nv) (the arm's columns at arm_dofs (n,)), the site's position p_ee (3,) and orientation
    R_ee (9,), the measured q, q̇, the reference sample and the base's state as `relative_reference` takes
    them (smp, base, t_base_A), the reference orientation R_d (3, 3); `params` the limits and gains
    (rows P_*), `alpha` the manipulability gain, `q_posture` the posture target where `use_posture`.

    Returns (answer, H, e (6 floats)), answer that of sim.kinematics_jit.differential_into: FULL_RANK,
    q̈ = null + J⁺ task in work[W_QDD]; SINGULAR, q̈ not formed (the caller solves the damped system for
    the task and null-space pull, filled in work[W_TASK, :6] and work[W_NULL, :n]); RANK_UNDECIDED (only with rank=DECIDE), nothing else done: pinv_T (6, n), Fortran
    order, holds (J Jᵀ)⁻¹ J for sim.kinematics.is_singular: call again with its decision. H is the
    manipulability (0 when singular)."""
    n = q.shape[0]
    J = np.empty((6, n))
    for a in range(3):
        for i in range(n):
            J[a, i] = jac[0, a, arm_dofs[i]]
            J[3 + a, i] = jac[1, a, arm_dofs[i]]
    hessian = np.empty((n, 6, n))
    jdot_qd = np.empty(6)
    grad = np.empty(n)
    answer, H = differential_into(J, qd, rank, _UPLO_U, hessian, jdot_qd, grad, pinv_T)
    if answer == RANK_UNDECIDED:
        return answer, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    rel = relative_reference(smp, base, t_base_A)
    # e = (p_d - p, rotation vector of R_d Rᵀ)
    dx, dy, dz = smp[0] - p_ee[0], smp[1] - p_ee[1], smp[2] - p_ee[2]
    Rerr = np.dot(R_d, R_ee.reshape(3, 3).T)
    rx, ry, rz = rotation_vector(
        Rerr[0, 0],
        Rerr[0, 1],
        Rerr[0, 2],
        Rerr[1, 0],
        Rerr[1, 1],
        Rerr[1, 2],
        Rerr[2, 0],
        Rerr[2, 1],
        Rerr[2, 2],
    )
    e = np.array([dx, dy, dz, rx, ry, rz])
    Jqd = np.dot(J, qd)
    # the null-space pull: joint limits, damping, manipulability, posture
    gains = params[P_GAINS]
    null = np.zeros(n)
    if redundant:
        for i in range(n):
            qi = q[i]
            d = min(max(qi, params[P_LO, i]), params[P_HI, i]) - qi
            v = d * abs(d) * params[P_GAIN, i] - gains[G_BETA] * qd[i]
            if alpha != 0.0:
                v += alpha * grad[i]
            if use_posture:
                v += gains[G_K_POSTURE] * (q_posture[i] - qi)
            null[i] = v
    work[W_NULL, :n] = null
    # task = ẍ_ref - J̇q̇ - J null, ẍ_ref = ẍ_d + Kd (ẋ_d - J q̇) + Kp e
    Jnull = np.dot(J, null)
    task = np.empty(6)
    for a in range(6):
        kp = gains[G_KP_POS] if a < 3 else gains[G_KP_ROT]
        kd = gains[G_KD_POS] if a < 3 else gains[G_KD_ROT]
        xdd_ref = rel[9 + a] + kd * (rel[3 + a] - Jqd[a]) + kp * e[a]
        task[a] = xdd_ref - jdot_qd[a] - Jnull[a]
    work[W_TASK, :6] = task
    if answer == FULL_RANK:
        work[W_QDD, :n] = null + np.dot(pinv_T.T, task)
    return answer, H, dx, dy, dz, rx, ry, rz


@njit(cache=True)
def momentum_update(
    M_arm: np.ndarray,
    nu: np.ndarray,
    c_arm: np.ndarray,
    tau: np.ndarray,
    dt: float,
    restart: bool,
    finite_tau_only: bool,
    gain_per_s: float,
    max_nm: float,
    M_prev: np.ndarray,
    nu_prev: np.ndarray,
    c_prev: np.ndarray,
    s: np.ndarray,
    r_prev: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One step of services.arm.core.MomentumObserver (its `update`): s and the last state (M_prev,
    nu_prev, c_prev) in place; returns the new residual (from the last one, r_prev) and it clipped to
    ±max_nm. `restart`: s = p, r = 0 here; so too with `finite_tau_only` where tau has a NaN or inf."""
    if finite_tau_only and not restart:
        for t in tau:
            if not math.isfinite(t):
                restart = True
    p = np.dot(M_arm, nu)
    if restart:
        s[:] = p
        residual = np.zeros(p.shape[0])
    else:
        # Δs = (τ - c̄ + r) dt + ΔM ν̄
        s[:] = s + (tau - 0.5 * (c_arm + c_prev) + r_prev) * dt
        s[:] = s + np.dot(M_arm - M_prev, 0.5 * (nu + nu_prev))
        residual = gain_per_s * (p - s)
    out = np.minimum(np.maximum(residual, -max_nm), max_nm)
    M_prev[:, :] = M_arm
    nu_prev[:] = nu
    c_prev[:] = c_arm
    return residual, out


@njit(cache=True)
def finish_torque(
    Macc: np.ndarray,
    bias: np.ndarray,
    arm_dofs: np.ndarray,
    disturbance: np.ndarray,
    subtract: bool,
    tau_max: np.ndarray,
    tau: np.ndarray,
) -> bool:
    """τ = (M ν̇)_arm + c_arm (the arm's rows at arm_dofs of the full Macc (nv,) and bias (nv,)) (- the observer's estimate), clamped to ±tau_max where any entry exceeds it,
    into `tau` (n,); returns whether it was clamped."""
    n = tau.shape[0]
    clamped = False
    for i in range(n):
        t = Macc[arm_dofs[i]] + bias[arm_dofs[i]]
        if subtract:
            t = t - disturbance[i]
        tau[i] = t
        if abs(t) > tau_max[i]:
            clamped = True
    if clamped:
        for i in range(n):
            if tau[i] > tau_max[i]:
                tau[i] = tau_max[i]
            elif tau[i] < -tau_max[i]:
                tau[i] = -tau_max[i]
    return clamped
