"""Compiled (numba) kernels of the arm controller's 1 kHz step (issue #17): steps 2-3 of the task-space law
(services/arm/core.py's module docstring) in world coordinates, the momentum observer's update, and the
torque's last sum and clamp; one call each instead of a few dozen numpy calls. Beside them, the arm's
other per-tick arithmetic: an LSPB's sample (`lspb_sample`) and EE horizon (`lspb_horizon`), a joint
plan's interpolation (`plan_at`).

Bit for bit the numpy code they replace: the same scalar and elementwise operations in the same order, the
same matrix products through the same BLAS (numba's np.dot calls scipy's, whose OpenBLAS gives numpy's
sums), the kinematics of sim/kinematics_jit.py (tests/services/test_arm_law_jit.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import carray, farray, njit

from sim import mj_native as mjn
from sim.kinematics_jit import _UPLO_U, DECIDE, FULL_RANK, RANK_UNDECIDED, SINGULAR, differential_into
from sim.rotation_jit import shepperd_wxyz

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
    "lspb_horizon",
    "momentum_update",
    "plan_at",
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
    w, x, y, z = shepperd_wxyz(r00, r01, r02, r10, r11, r12, r20, r21, r22)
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
def plan_at(t_s: np.ndarray, q: np.ndarray, x: float, out: np.ndarray) -> None:
    """services.arm.core.JointPlanTrack.at's interpolation: out[j] = np.interp(x, t_s, q[:, j]) for the
    plan's rows q (M, n) at strictly increasing times t_s (M,), M >= 2, the operations of numpy's C code
    (arr_interp of one point: no precomputed slopes; an exact hit and the last time give the row itself,
    a NaN from the left end is taken again from the right one)."""
    m = t_s.shape[0]
    n = q.shape[1]
    if x != x:
        out[:] = x
        return
    if x < t_s[0]:
        out[:] = q[0]
        return
    if x > t_s[m - 1]:
        out[:] = q[m - 1]
        return
    lo, hi = 0, m - 1  # t_s[lo] <= x <= t_s[hi]: the j with t_s[j] <= x < t_s[j + 1], or m - 1
    if x == t_s[m - 1]:
        lo = m - 1
    else:
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if t_s[mid] <= x:
                lo = mid
            else:
                hi = mid
    j = lo
    if j == m - 1 or t_s[j] == x:
        out[:] = q[j]
        return
    dt = t_s[j + 1] - t_s[j]
    for c in range(n):
        y0, y1 = q[j, c], q[j + 1, c]
        slope = (y1 - y0) / dt
        v = slope * (x - t_s[j]) + y0
        if v != v:  # NaN one way: the other
            v = slope * (x - t_s[j + 1]) + y1
            if v != v and y0 == y1:
                v = y0
        out[c] = v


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


# ---------------------------------------------------------------- the whole step, MuJoCo inside

# the slots of the step's layout (int64, ArmController builds it once): addresses (MjModel, MjData and the
# float64 buffers the step reads and writes in place), sizes, then the index runs from L_INDEX: the arm's
# qpos addresses (n), the base's (3), the arm's dofs (n), the base's (3)
(
    L_MODEL,
    L_DATA,
    L_QPOS,
    L_QVEL,
    L_BIAS,
    L_SITE_XPOS,
    L_SITE_XMAT,
    L_JAC,
    L_PARAMS,
    L_WORK,
    L_PINV_T,
    L_ACC,
    L_MACC,
    L_TAU_MAX,
    L_M_FULL,
    L_OBS_M,
    L_OBS_NU,
    L_OBS_C,
    L_OBS_S,
    L_OBS_R,
    L_OBS_T,
    L_N,
    L_NV,
    L_NQ,
    L_SITE,
    L_PARAM_COLS,
    L_REDUNDANT,
    L_ACC_STATE,
    L_INDEX,
) = range(29)
# the entries of the params row P_MISC: the damping's threshold, the observer's gain and clip, the mount's
# offset (3), the base-acceleration filter's time constant, the observer's longest step (MAX_GAP_S)
P_MISC = 4
M_SINGULAR_MANIP, M_OBS_GAIN, M_OBS_MAX, M_MOUNT, M_BASE_ACC_TAU, M_OBS_MAX_GAP = 0, 1, 2, 3, 6, 7
PARAM_COLS_MIN = 8
# the base-acceleration filter's state (ArmController.base_acceleration): whether a speed was seen, its
# time [s], v [m/s] and ω [rad/s], the estimate (v̇ [m/s²], ω̇ [rad/s²])
A_SEEN, A_T, A_V, A_W, A_VD, A_WD = range(6)
# `arm_step`'s status: the torque is in `tau`; or q̈ needs the damped solve (FULL_RANK with H below
# singular_manip, or SINGULAR), left to the caller with work[W_TASK] and work[W_NULL] (then `arm_finish`);
# or the rank is undecided (RANK_UNDECIDED: decide with the singular values and call again); or the state
# has a NaN or inf, or arrays of the wrong length (nothing done: the caller raises)
STEP_DONE, STEP_DAMPED, STEP_UNDECIDED, STEP_BAD_STATE = range(4)


@njit(cache=True)
def _base_state(layout: np.ndarray, base_pose: np.ndarray, rates: tuple, update: bool) -> tuple:
    """The base's (x, y, yaw, v, w, vd, wd, u, ud) as `task_space_qdd` takes them, from its pose (3,) and
    `rates` (t [s] sim time, v, w, the measured (vd, wd) or NaN, the sideways u and its rate ud); `update`:
    the filtered (vd, wd) takes this speed in first (ArmController.base_acceleration, the same operations).
    A measured acceleration that is finite replaces the filter's; a sideways pair that is not is zero."""
    t, v, w, a0, a1, u, ud = rates
    st = carray(mjn.f64_ptr(layout[L_ACC_STATE]), 6)
    if update:
        if st[A_SEEN] != 0.0:
            dt = t - st[A_T]
            if 0 < dt <= 0.05:
                params = carray(mjn.f64_ptr(layout[L_PARAMS]), (5, layout[L_PARAM_COLS]))
                k = dt / (params[P_MISC, M_BASE_ACC_TAU] + dt)
                st[A_VD] += k * ((v - st[A_V]) / dt - st[A_VD])
                st[A_WD] += k * ((w - st[A_W]) / dt - st[A_WD])
            elif dt > 0.05 or dt < 0:
                st[A_VD] = st[A_WD] = 0.0
        st[A_SEEN], st[A_T], st[A_V], st[A_W] = 1.0, t, v, w
    vd, wd = st[A_VD], st[A_WD]
    if math.isfinite(a0 + a1):
        vd, wd = a0, a1
    if not math.isfinite(u + ud):
        u = ud = 0.0
    return base_pose[0], base_pose[1], base_pose[2], v, w, vd, wd, u, ud


@njit(cache=True)
def _layout_arrays(layout: np.ndarray) -> tuple:
    """The step's buffers as arrays (views of the addresses in `layout`)."""
    n, nv = layout[L_N], layout[L_NV]
    cols = layout[L_PARAM_COLS]
    jac = carray(mjn.f64_ptr(layout[L_JAC]), (2, 3, nv))
    params = carray(mjn.f64_ptr(layout[L_PARAMS]), (5, cols))
    work = carray(mjn.f64_ptr(layout[L_WORK]), (3, cols))
    pinv_T = farray(mjn.f64_ptr(layout[L_PINV_T]), (6, n))
    return jac, params, work, pinv_T


@njit(cache=True)
def _finish(
    layout: np.ndarray,
    qdd: np.ndarray,
    ba0: float,
    ba1: float,
    ba2: float,
    observe: bool,
    reported: bool,
    t_s: float,
    tau_applied: np.ndarray,
    tau: np.ndarray,
) -> bool:
    """M ν̇ (MuJoCo's mj_mulM, ν̇ = (q̈, the base's world acceleration)), the observer's update (mj_fullM,
    `momentum_update`) where `observe`, and `finish_torque` into `tau`; returns whether it was clamped."""
    n, nv = layout[L_N], layout[L_NV]
    m, d = mjn.ptr(layout[L_MODEL]), mjn.ptr(layout[L_DATA])
    ix = L_INDEX + 2 * n + 3
    arm_dofs, base_dofs = layout[L_INDEX + n + 3 : ix], layout[ix : ix + 3]
    acc = carray(mjn.f64_ptr(layout[L_ACC]), nv)
    for i in range(n):
        acc[arm_dofs[i]] = qdd[i]
    acc[base_dofs[0]], acc[base_dofs[1]], acc[base_dofs[2]] = ba0, ba1, ba2
    mjn.mj_mulM(m, d, mjn.ptr(layout[L_MACC]), mjn.ptr(layout[L_ACC]))
    Macc = carray(mjn.f64_ptr(layout[L_MACC]), nv)
    bias = carray(mjn.f64_ptr(layout[L_BIAS]), nv)
    tau_max = carray(mjn.f64_ptr(layout[L_TAU_MAX]), n)
    if observe:
        # MomentumObserver._timing: a restart when no torque is reported, at the first update (NaN), after
        # a gap or a backward step
        params = carray(mjn.f64_ptr(layout[L_PARAMS]), (5, layout[L_PARAM_COLS]))
        t_prev = carray(mjn.f64_ptr(layout[L_OBS_T]), 1)
        dt = t_s - t_prev[0]
        t_prev[0] = t_s
        restart = not reported or not 0 < dt <= params[P_MISC, M_OBS_MAX_GAP]
        mjn.mj_fullM(m, d, mjn.ptr(layout[L_M_FULL]))
        M_full = carray(mjn.f64_ptr(layout[L_M_FULL]), (nv, nv))
        M_arm = np.empty((n, nv))  # the arm's rows, C order (the observer's product as on numpy's view)
        c_arm = np.empty(n)
        for i in range(n):
            M_arm[i] = M_full[arm_dofs[i]]
            c_arm[i] = bias[arm_dofs[i]]
        r_prev = carray(mjn.f64_ptr(layout[L_OBS_R]), n)
        residual, disturbance = momentum_update(
            M_arm,
            carray(mjn.f64_ptr(layout[L_QVEL]), nv),
            c_arm,
            tau_applied,
            0.0 if restart else dt,
            restart,
            True,
            params[P_MISC, M_OBS_GAIN],
            params[P_MISC, M_OBS_MAX],
            carray(mjn.f64_ptr(layout[L_OBS_M]), (n, nv)),
            carray(mjn.f64_ptr(layout[L_OBS_NU]), nv),
            carray(mjn.f64_ptr(layout[L_OBS_C]), n),
            carray(mjn.f64_ptr(layout[L_OBS_S]), n),
            r_prev,
        )
        r_prev[:] = residual
    else:
        disturbance = tau_applied  # (unused)
    return finish_torque(Macc, bias, arm_dofs, disturbance, observe, tau_max, tau)


@njit(cache=True)
def arm_step(
    layout: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    base_pose: np.ndarray,
    rates: tuple,
    smp: tuple,
    quat_d: tuple,
    alpha: float,
    q_posture: np.ndarray,
    use_posture: bool,
    rank: int,
    observe: bool,
    reported: bool,
    tau_applied: np.ndarray,
    tau: np.ndarray,
) -> tuple[int, float, float, float, bool]:
    """services.arm.core.ArmController.step from the measured arm state q, q̇ (n,) on: MuJoCo's pass on the
    controller's model (mj_kinematics, mj_comPos, mj_crb, mj_comVel, mj_rne, mj_jacSite: `ArmDynamics.forward`
    and `ee_jacobian_now`), `task_space_qdd`, and `_finish` (M ν̇, the observer, the clamp), into `tau` (n,).

    `base_pose` (3,) and `rates` the base's state as `_base_state` takes it (checked finite with q and q̇
    first; its acceleration filter takes the speeds in when `rank` is DECIDE, the first call of a tick);
    `smp`: the reference sample's (pos, vel, omega, acc, alpha) as 15 floats, `quat_d` its orientation
    (w, x, y, z); `alpha`, `q_posture`, `use_posture`,
    `rank` as `task_space_qdd` takes them; `observe`, `reported`, `tau_applied`: the observer's update
    (`MomentumObserver._update`: whether the state reported the applied torque (n,); its timing as
    `MomentumObserver._timing`'s, at the sim time in `rates`).

    Returns (status, H, |e_pos|, |e_rot|, clamped): STEP_DONE, the torque is in `tau`; STEP_DAMPED, q̈ needs
    the damped solve (the caller's, then `arm_finish`); STEP_UNDECIDED, the rank needs the singular values
    (call again with the decision); STEP_BAD_STATE, a NaN or inf in the state, or q, q̇ not of n entries or
    the base pose not of 3 (nothing done)."""
    return _step(
        layout,
        q,
        qd,
        base_pose,
        rates,
        smp,
        quat_d,
        alpha,
        q_posture,
        use_posture,
        rank,
        observe,
        reported,
        tau_applied,
        tau,
    )


@njit(cache=True)
def lspb_sample(table: np.ndarray, t_s: float) -> tuple:
    """sim.trajectory.Trajectory.sample_lists of an LSPB of a constant orientation from its
    `compiled_table`, the same operations (_Lspb.__call__, _smooth_ramp): ((pos, vel, omega, acc, alpha)
    as 15 floats, the orientation (w, x, y, z))."""
    tb, nb = table[0], int(table[1])
    p0, p1, p2 = table[2], table[3], table[4]
    v0 = v1 = v2 = a0 = a1 = a2 = 0.0
    h = 0.5 * tb
    for k in range(nb):
        i = 9 + 4 * k
        tau = t_s - table[i]
        if tau <= -h:
            r, dr, ddr = 0.0, 0.0, 0.0
        elif tau >= h:
            r, dr, ddr = tau, 1.0, 0.0
        else:
            u = tau + h
            r, dr, ddr = u * u / (2.0 * tb), u / tb, 1.0 / tb
        if r == 0.0 and dr == 0.0:
            break  # later blends have not started either
        x0, x1, x2 = table[i + 1], table[i + 2], table[i + 3]
        p0 += x0 * r
        v0 += x0 * dr
        a0 += x0 * ddr
        p1 += x1 * r
        v1 += x1 * dr
        a1 += x1 * ddr
        p2 += x2 * r
        v2 += x2 * dr
        a2 += x2 * ddr
    smp = (p0, p1, p2, v0, v1, v2, 0.0, 0.0, 0.0, a0, a1, a2, 0.0, 0.0, 0.0)
    return smp, (table[5], table[6], table[7], table[8])


@njit(cache=True)
def lspb_horizon(
    table: np.ndarray, t_s: float, dt_s: float, paused: bool, R_d: np.ndarray, T: np.ndarray, vel: np.ndarray
) -> None:
    """services.arm.core.HorizonSampler.horizon's poses of an LSPB of a constant orientation: T (K, 4, 4)
    the poses at t_s + k dt_s (all at t_s where `paused`), of the orientation R_d (3, 3) (as
    services.planning.horizon.pose_to_matrix makes it of the table's quaternion), and vel (3,) the last
    one's linear velocity (left as it is where `paused` or not finite, as horizon_from_msg reads it)."""
    n_steps = T.shape[0]
    smp = (0.0,) * 15
    for k in range(n_steps):
        smp, _ = lspb_sample(table, t_s if paused else t_s + k * dt_s)
        for i in range(3):
            T[k, i, 0], T[k, i, 1], T[k, i, 2] = R_d[i, 0], R_d[i, 1], R_d[i, 2]
            T[k, i, 3] = smp[i]
        T[k, 3, 0], T[k, 3, 1], T[k, 3, 2], T[k, 3, 3] = 0.0, 0.0, 0.0, 1.0
    if n_steps > 0 and not paused:
        if math.isfinite(smp[3]) and math.isfinite(smp[4]) and math.isfinite(smp[5]):
            vel[0], vel[1], vel[2] = smp[3], smp[4], smp[5]


@njit(cache=True)
def arm_step_lspb(
    layout: np.ndarray,
    table: np.ndarray,
    t_s: float,
    hold: bool,
    q: np.ndarray,
    qd: np.ndarray,
    base_pose: np.ndarray,
    rates: tuple,
    alpha: float,
    q_posture: np.ndarray,
    use_posture: bool,
    rank: int,
    observe: bool,
    reported: bool,
    tau_applied: np.ndarray,
    out: np.ndarray,
) -> tuple[int, float, float, float, bool]:
    """`arm_step` with the reference sampled here (`lspb_sample` of the trajectory's table at t_s; `hold`:
    the pose at t_s, at rest): the torque into out[:n], the reference's position and orientation into
    out[n:n + 3] and out[n + 3:n + 7]."""
    smp, quat_d = lspb_sample(table, t_s)
    n = q.shape[0]
    out[n], out[n + 1], out[n + 2] = smp[0], smp[1], smp[2]
    out[n + 3], out[n + 4], out[n + 5], out[n + 6] = quat_d
    if hold:
        smp = (smp[0], smp[1], smp[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return _step(
        layout,
        q,
        qd,
        base_pose,
        rates,
        smp,
        quat_d,
        alpha,
        q_posture,
        use_posture,
        rank,
        observe,
        reported,
        tau_applied,
        out[:n],
    )


@njit(cache=True)
def _step(
    layout: np.ndarray,
    q: np.ndarray,
    qd: np.ndarray,
    base_pose: np.ndarray,
    rates: tuple,
    smp: tuple,
    quat_d: tuple,
    alpha: float,
    q_posture: np.ndarray,
    use_posture: bool,
    rank: int,
    observe: bool,
    reported: bool,
    tau_applied: np.ndarray,
    tau: np.ndarray,
) -> tuple[int, float, float, float, bool]:
    """`arm_step`'s body."""
    n, nv = layout[L_N], layout[L_NV]
    m, d = mjn.ptr(layout[L_MODEL]), mjn.ptr(layout[L_DATA])
    if q.shape[0] != n or qd.shape[0] != n or base_pose.shape[0] != 3:
        return STEP_BAD_STATE, 0.0, 0.0, 0.0, False
    checksum = state_checksum(q, qd) + base_pose[0] + base_pose[1] + base_pose[2] + rates[1] + rates[2]
    if not math.isfinite(checksum):  # nan/inf if any entry is
        return STEP_BAD_STATE, 0.0, 0.0, 0.0, False
    x_b, y_b, yaw_b, v_b, w_b, vd_b, wd_b, u_b, ud_b = _base_state(layout, base_pose, rates, rank == DECIDE)
    # the state into MjData (ArmDynamics.forward), the base's world velocity from its planar twist
    qpos, qvel = carray(mjn.f64_ptr(layout[L_QPOS]), layout[L_NQ]), carray(mjn.f64_ptr(layout[L_QVEL]), nv)
    ix = L_INDEX
    for i in range(n):
        qpos[layout[ix + i]] = q[i]
    qpos[layout[ix + n]], qpos[layout[ix + n + 1]], qpos[layout[ix + n + 2]] = x_b, y_b, yaw_b
    ix += n + 3
    for i in range(n):
        qvel[layout[ix + i]] = qd[i]
    c, s = math.cos(yaw_b), math.sin(yaw_b)
    ix += n
    qvel[layout[ix]], qvel[layout[ix + 1]], qvel[layout[ix + 2]] = v_b * c - u_b * s, v_b * s + u_b * c, w_b
    mjn.mj_kinematics(m, d)
    mjn.mj_comPos(m, d)
    mjn.mj_crb(m, d)
    mjn.mj_comVel(m, d)  # cvel, cdof_dot: the velocity terms of the bias
    mjn.mj_rne(m, d, 0, mjn.ptr(layout[L_BIAS]))
    jac, params, work, pinv_T = _layout_arrays(layout)
    mjn.mj_jacSite(m, d, mjn.ptr(layout[L_JAC]), mjn.ptr(layout[L_JAC] + 3 * nv * 8), layout[L_SITE])
    # R_d: sim.trajectory.quat_to_matrix's operations
    w, x, y, z = quat_d
    R_d = np.empty((3, 3))
    R_d[0, 0], R_d[0, 1], R_d[0, 2] = (
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
    )
    R_d[1, 0], R_d[1, 1], R_d[1, 2] = (
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
    )
    R_d[2, 0], R_d[2, 1], R_d[2, 2] = (
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
    answer, H, dx, dy, dz, rx, ry, rz = task_space_qdd(
        jac,
        layout[L_INDEX + n + 3 : L_INDEX + 2 * n + 3],
        carray(mjn.f64_ptr(layout[L_SITE_XPOS]), 3),
        carray(mjn.f64_ptr(layout[L_SITE_XMAT]), 9),
        q,
        qd,
        smp,
        (x_b, y_b, yaw_b, v_b, w_b, vd_b, wd_b, u_b, ud_b),
        (params[P_MISC, M_MOUNT], params[P_MISC, M_MOUNT + 1], params[P_MISC, M_MOUNT + 2]),
        R_d,
        params,
        alpha,
        q_posture,
        use_posture,
        layout[L_REDUNDANT] != 0,
        rank,
        work,
        pinv_T,
    )
    if answer == RANK_UNDECIDED:
        return STEP_UNDECIDED, 0.0, 0.0, 0.0, False
    pos_err = math.sqrt(dx * dx + dy * dy + dz * dz)
    rot_err = math.sqrt(rx * rx + ry * ry + rz * rz)
    if answer != FULL_RANK or H < params[P_MISC, M_SINGULAR_MANIP]:
        return STEP_DAMPED, H, pos_err, rot_err, False
    # the base's world acceleration (x, y, yaw), from its base-frame acceleration of the origin
    a_fwd, a_side = vd_b - w_b * u_b, ud_b + w_b * v_b
    clamped = _finish(
        layout,
        work[W_QDD, :n],
        a_fwd * c - a_side * s,
        a_fwd * s + a_side * c,
        wd_b,
        observe,
        reported,
        rates[0],
        tau_applied,
        tau,
    )
    return STEP_DONE, H, pos_err, rot_err, clamped


@njit(cache=True)
def arm_finish(
    layout: np.ndarray,
    qdd: np.ndarray,
    base_pose: np.ndarray,
    rates: tuple,
    observe: bool,
    reported: bool,
    tau_applied: np.ndarray,
    tau: np.ndarray,
) -> bool:
    """`arm_step`'s end after the caller's damped solve gave q̈ (n,): M ν̇, the observer, the clamp into
    `tau`; `base_pose`, `rates` as `arm_step` took them (its filter already took this tick's speeds in).
    Returns whether the torque was clamped."""
    x_b, y_b, yaw_b, v_b, w_b, vd_b, wd_b, u_b, ud_b = _base_state(layout, base_pose, rates, False)
    c, s = math.cos(yaw_b), math.sin(yaw_b)
    a_fwd, a_side = vd_b - w_b * u_b, ud_b + w_b * v_b
    return _finish(
        layout,
        qdd,
        a_fwd * c - a_side * s,
        a_fwd * s + a_side * c,
        wd_b,
        observe,
        reported,
        rates[0],
        tau_applied,
        tau,
    )
