"""The sim's per-tick numerics, compiled (numba): the step from its input checks on (`physics_step`, MuJoCo's
calls inside through sim/mj_native.py), the measurement (`sensed_tick`: the encoders' model, the base EKF's
predict, the forward kinematics), the torque check and the friction's exponent; `sim_tick`, SimCore's whole
step in one call (the checks, the watchdogs, physics_step, sensed_tick), takes its arrays by address (one
int64 table: a call's cost grows with its array arguments).

Each kernel computes what the numpy code it replaces computed, operation for operation, so the results are
the same floats: the elementwise steps are the same IEEE operations in the same order (no fastmath, so no
contraction into fused multiply-adds), and the small matrix products accumulate as OpenBLAS's dgemm does for
numpy's `@`: one fused multiply-add per term, in k order, from zero. The random draws stay in numpy (the
callers pass them in), on the components' own Generators. tests/sim/test_tick_kernels.py holds each kernel
to the numpy code.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import ir
from numba import carray, njit, types
from numba.extending import intrinsic

from sim import mj_native as mjn
from sim.rotation_jit import shepperd_wxyz


@intrinsic
def _fma(typingctx, a, b, c):  # noqa: ANN001, ANN202 - numba's intrinsic protocol
    """a * b + c rounded once (LLVM's llvm.fma: the hardware instruction where there is one)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202
        f64 = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [f64], ir.FunctionType(f64, [f64, f64, f64]))
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True)
def matmul(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    """C = A @ B (2-D), accumulated as dgemm does (see the module docstring)."""
    for i in range(A.shape[0]):
        for j in range(B.shape[1]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc = _fma(A[i, k], B[k, j], acc)
            C[i, j] = acc


@njit(cache=True)
def matmul_bt(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> None:
    """C = A @ B.T (2-D), accumulated as dgemm does."""
    for i in range(A.shape[0]):
        for j in range(B.shape[0]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc = _fma(A[i, k], B[j, k], acc)
            C[i, j] = acc


# the process noise densities `ekf_predict` takes, in this order (sim.estimator.KalmanParams' names)
EKF_NOISE_FIELDS: tuple[str, ...] = (
    "long_var_m2_per_m",
    "lat_var_m2_per_m",
    "yaw_var_rad2_per_rad",
    "yaw_var_rad2_per_m",
    "speed_scale_var_per_m",
    "yaw_rate_scale_var_per_rad",
    "icr_x_var_m2_per_rad",
)


@njit(cache=True)
def ekf_predict(x: np.ndarray, P: np.ndarray, noise: np.ndarray, ds_m: float, dtheta_rad: float) -> None:
    """sim.estimator.BaseKalman.predict in place on x (n,) and P (n, n), n = 3 or 6 (with the slip states);
    noise: the densities of EKF_NOISE_FIELDS."""
    n = x.shape[0]
    kv, kw, xi = (x[3], x[4], x[5]) if n == 6 else (1.0, 1.0, 0.0)
    c, s = math.cos(x[2]), math.sin(x[2])
    fwd, dl = kv * ds_m, -xi * kw * dtheta_rad  # base frame: forward and sideways [m]
    F = np.eye(n)
    F[0, 2], F[1, 2] = -fwd * s - dl * c, fwd * c - dl * s
    x[0] += fwd * c - dl * s
    x[1] += fwd * s + dl * c
    x[2] += kw * dtheta_rad
    ads, adt = abs(ds_m), abs(dtheta_rad)
    R = np.eye(3)
    R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
    q_base = np.zeros((3, 3))
    q_base[0, 0], q_base[1, 1] = noise[0] * ads, noise[1] * ads
    q_base[2, 2] = noise[2] * adt + noise[3] * ads
    Rq, Q3 = np.empty((3, 3)), np.empty((3, 3))
    matmul(R, q_base, Rq)
    matmul_bt(Rq, R, Q3)  # R q Rᵀ
    Q = np.zeros((n, n))
    Q[:3, :3] = Q3
    if n == 6:
        F[0, 3], F[1, 3] = ds_m * c, ds_m * s  # ∂/∂k_v
        F[0, 4], F[1, 4], F[2, 4] = xi * dtheta_rad * s, -xi * dtheta_rad * c, dtheta_rad  # ∂/∂k_w
        F[0, 5], F[1, 5] = kw * dtheta_rad * s, -kw * dtheta_rad * c  # ∂/∂x_icr
        Q[3, 3] = noise[4] * ads
        Q[4, 4] = noise[5] * adt
        Q[5, 5] = noise[6] * adt
    FP, FPF = np.empty((n, n)), np.empty((n, n))
    matmul(F, P, FP)
    matmul_bt(FP, F, FPF)  # F P Fᵀ
    for i in range(n):
        for j in range(n):
            P[i, j] = FPF[i, j] + Q[i, j]


@njit(cache=True)
def encoders_measure(
    q_true: np.ndarray,
    noise: np.ndarray,
    params: np.ndarray,
    q_prev: np.ndarray,
    qd: np.ndarray,
    has_prev: bool,
    q_out: np.ndarray,
    qd_out: np.ndarray,
) -> None:
    """sim.sensing.Sensing's encoders for one tick: q_out = quantize(q_true + std · noise), the low-passed
    differences into qd (in place; without a previous q it stays), q_prev = q_out, qd_out = qd.
    params: (noise std [rad], resolution [rad], the low-pass gain, dt [s]); noise: N(0, 1) draws (n,)."""
    std, res, gain, dt = params[0], params[1], params[2], params[3]
    for i in range(q_true.shape[0]):
        q = np.rint((q_true[i] + std * noise[i]) / res) * res
        if has_prev:
            qd[i] = qd[i] + gain * ((q - q_prev[i]) / dt - qd[i])
        q_prev[i] = q
        q_out[i] = q
        qd_out[i] = qd[i]


TORQUE_OK, TORQUE_CLAMP, TORQUE_NONFINITE = 0, 1, 2


@njit(cache=True)
def torque_status(tau: np.ndarray, tau_max: np.ndarray) -> int:
    """TORQUE_OK when every |τ_i| <= τ_max_i, else TORQUE_NONFINITE when one is NaN or infinite, else
    TORQUE_CLAMP (beyond the limits)."""
    status = TORQUE_OK
    for i in range(tau.shape[0]):
        a = abs(tau[i])
        if not a <= tau_max[i]:  # NaN fails every comparison
            if not a < math.inf:
                return TORQUE_NONFINITE
            status = TORQUE_CLAMP
    return status


@njit(cache=True)
def friction_exponent(
    qvel: np.ndarray, dof: np.ndarray, p3: np.ndarray, neg_p2: np.ndarray, out: np.ndarray
) -> None:
    """out = -φ2 (q̇ + φ3) of the arm's dofs `dof` (indices into qvel): the friction model's exponent, for
    numpy's exp (its SIMD exp rounds otherwise than libm's, so it stays numpy's)."""
    for i in range(out.shape[0]):
        out[i] = neg_p2[i] * (qvel[dof[i]] + p3[i])


@njit(cache=True)
def world_ee_pose_into(
    T_fixed: np.ndarray,
    T_link7_ee: np.ndarray,
    T_base_armbase: np.ndarray,
    q: np.ndarray,
    x_m: float,
    y_m: float,
    yaw_rad: float,
    T_world_ee: np.ndarray,
) -> None:
    """sim.kinematics_jit.world_ee_pose into T_world_ee (4, 4): the same products in the same order, each
    accumulated as dgemm does (`matmul`), without its BLAS calls (so the same floats, ~1 µs less)."""
    Rz = np.zeros((4, 4))
    Rz[2, 2] = Rz[3, 3] = 1.0
    frame, frame_next, local = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4))
    for i in range(q.shape[0]):
        c, s = math.cos(q[i]), math.sin(q[i])
        Rz[0, 0], Rz[1, 1], Rz[1, 0], Rz[0, 1] = c, c, s, -s
        if i == 0:
            matmul(T_fixed[0], Rz, frame)
        else:
            matmul(T_fixed[i], Rz, local)
            matmul(frame, local, frame_next)
            frame, frame_next = frame_next, frame
    matmul(frame, T_link7_ee, local)  # T_armbase_ee
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    T_wb = np.eye(4)
    T_wb[0, 0], T_wb[0, 1], T_wb[1, 0], T_wb[1, 1] = cy, -sy, sy, cy
    T_wb[0, 3], T_wb[1, 3] = x_m, y_m
    matmul(T_wb, T_base_armbase, frame_next)
    matmul(frame_next, local, T_world_ee)


@njit(cache=True)
def quat_of_rotation(T: np.ndarray, out: np.ndarray) -> None:
    """sim.trajectory.matrix_to_quat of T[:3, :3] into out (4,): Shepperd's quaternion (wxyz), normalized
    (its squared norm summed as numpy's ddot does: fused multiply-adds in order), w >= 0."""
    r00, r01, r02 = T[0, 0], T[0, 1], T[0, 2]
    r10, r11, r12 = T[1, 0], T[1, 1], T[1, 2]
    r20, r21, r22 = T[2, 0], T[2, 1], T[2, 2]
    w, x, y, z = shepperd_wxyz(r00, r01, r02, r10, r11, r12, r20, r21, r22)
    norm = math.sqrt(_fma(z, z, _fma(y, y, _fma(x, x, w * w))))
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    if not w >= 0:
        w, x, y, z = -w, -x, -y, -z
    out[0], out[1], out[2], out[3] = w, x, y, z


# where sensed_tick writes its measurement in `out`, n the robot's arm joints: q, qd, then at 2n the base
# pose (3), the EE position (3), its quaternion (4) and the pose covariance (9, row-major)
SENSED_POSE, SENSED_EE_POS, SENSED_EE_QUAT, SENSED_COV, SENSED_SIZE = 0, 3, 6, 10, 19


@njit(cache=True)
def sensed_tick(
    q_true: np.ndarray,
    qd_true: np.ndarray,
    encoders: bool,
    noise: np.ndarray,
    enc_params: np.ndarray,
    q_prev: np.ndarray,
    qd: np.ndarray,
    has_prev: bool,
    kalman: bool,
    predict: bool,
    pose: np.ndarray,
    P: np.ndarray,
    kf_noise: np.ndarray,
    ds_m: float,
    dtheta_rad: float,
    T_fixed: np.ndarray,
    T_link7_ee: np.ndarray,
    T_base_armbase: np.ndarray,
    out: np.ndarray,
) -> None:
    """sim.sensing.Sensing.measure's numerics in one call, into out (2n + SENSED_SIZE,): the encoders
    (`encoders_measure`; off: the truth), with `kalman` the filter's predict (when `predict`: `ekf_predict`
    on pose = its x and P) and P[:3, :3] as the covariance, the base pose (pose[:3]), and the forward
    kinematics of the measured q at it (`world_ee_pose_into`, `quat_of_rotation`)."""
    n = q_true.shape[0]
    q_out, qd_out = out[:n], out[n : 2 * n]
    if encoders:
        encoders_measure(q_true, noise, enc_params, q_prev, qd, has_prev, q_out, qd_out)
    else:
        q_out[:] = q_true
        qd_out[:] = qd_true
    if predict:
        ekf_predict(pose, P, kf_noise, ds_m, dtheta_rad)
    at = 2 * n
    for i in range(3):
        out[at + SENSED_POSE + i] = pose[i]
    T = np.empty((4, 4))
    world_ee_pose_into(T_fixed, T_link7_ee, T_base_armbase, q_out, pose[0], pose[1], pose[2], T)
    for i in range(3):
        out[at + SENSED_EE_POS + i] = T[i, 3]
    quat_of_rotation(T, out[at + SENSED_EE_QUAT : at + SENSED_EE_QUAT + 4])
    if kalman:
        for i in range(3):
            for j in range(3):
                out[at + SENSED_COV + 3 * i + j] = P[i, j]


# the base's command state the step kernel reads and writes (sim.physics._Base's array), by index
BASE_V, BASE_W, BASE_CMD_V, BASE_CMD_W, BASE_DV_STEP, BASE_DW_STEP = 0, 1, 2, 3, 4, 5
BASE_WHEEL_V, BASE_WHEEL_W, BASE_VY, BASE_CMD_VY, BASE_WHEEL_VY = 6, 7, 8, 9, 10
BASE_PREV_V, BASE_PREV_W, BASE_PREV_LAT = 11, 12, 13  # (v, ω, lateral) of the last state read
BASE_ACC_V, BASE_ACC_W, BASE_ACC_LAT = 14, 15, 16  # the speeds that state's accelerations are from
BASE_SIZE = 17
# the step's constants (sim.physics.SimCore._step_consts), by index
C_DV_MAX, C_DW_MAX, C_LAG_GAIN, C_LONG_SLIP, C_YAW_EXPANSION, C_ICR_X, C_HOLD_T, C_DT = range(8)
C_SIZE = 8
# the MuJoCo addresses the step kernel indexes (starts of contiguous runs), by index
I_QPOS_BASE, I_QPOS_ARM, I_DOF_BASE, I_DOF_ARM, I_YAW, I_ACT_ARM, I_ACT_X, I_ACT_Y, I_ACT_W = range(9)
I_SIZE = 9
# the state a step reads (`out`), n the arm's joints: the base pose (3), its world velocity (3), q, qd, the
# applied torque (n each), the EE position (3) and quaternion (4), then the base's forward speed, yaw rate,
# their accelerations, the sideways speed and its acceleration
OUT_BASE, OUT_BVEL, OUT_Q = 0, 3, 6


@njit(cache=True)
def _clamp(x: float, lo: float, hi: float) -> float:
    """min(max(x, lo), hi) as the Python floats' (NaN passes through)."""
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


@njit(cache=True)
def physics_step(
    model: int,
    data: int,
    base: np.ndarray,
    consts: np.ndarray,
    idx: np.ndarray,
    omni: bool,
    base_dyn: bool,
    friction: bool,
    arm_holding: bool,
    base_holding: bool,
    applied: np.ndarray,
    tau_max: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    ctrl: np.ndarray,
    qfrc_applied: np.ndarray,
    qfrc_bias: np.ndarray,
    hold_vec: np.ndarray,
    hold_out: np.ndarray,
    fr_offset: np.ndarray,
    fr_p1: np.ndarray,
    fr_exp: np.ndarray,
    ee_xpos: np.ndarray,
    ee_xmat: np.ndarray,
    out: np.ndarray,
) -> None:
    """sim.physics.SimCore.step from its checks on: the arm's hold torque into `applied` (when holding; else
    `applied` is the held torque), the base's speeds toward its command (`base`, BASE_*), the controls, the
    joint friction (fr_exp = exp(friction_exponent), numpy's), mj_step2 and mj_step1, and the state read
    into `out` (OUT_*); the step's operations in the numpy code's order, so the same floats."""
    n = applied.shape[0]
    va = idx[I_DOF_ARM]
    if arm_holding:  # joint damping through the arm's inertia, D = M / T, plus the bias
        for i in range(n):
            hold_vec[va + i] = qvel[va + i]
        mjn.mj_mulM(mjn.ptr(model), mjn.ptr(data), hold_out.ctypes, hold_vec.ctypes)
        t_hold = consts[C_HOLD_T]
        for i in range(n):
            applied[i] = _clamp(qfrc_bias[va + i] - hold_out[va + i] / t_hold, -tau_max[i], tau_max[i])
    b = base
    if omni:
        if base_holding:
            tv, tw, tvy, dv, dw = 0.0, 0.0, 0.0, consts[C_DV_MAX], consts[C_DW_MAX]
        else:
            tv, tw, tvy, dv, dw = (
                b[BASE_CMD_V],
                b[BASE_CMD_W],
                b[BASE_CMD_VY],
                b[BASE_DV_STEP],
                b[BASE_DW_STEP],
            )
        ev, evy = tv - b[BASE_V], tvy - b[BASE_VY]
        gap = math.hypot(ev, evy)
        if gap <= dv:
            b[BASE_V], b[BASE_VY] = tv, tvy
        else:
            b[BASE_V] += ev * dv / gap
            b[BASE_VY] += evy * dv / gap
        b[BASE_W] += _clamp(tw - b[BASE_W], -dw, dw)
    else:
        if base_holding:
            tv, tw, dv, dw = 0.0, 0.0, consts[C_DV_MAX], consts[C_DW_MAX]
        else:
            tv, tw, dv, dw = b[BASE_CMD_V], b[BASE_CMD_W], b[BASE_DV_STEP], b[BASE_DW_STEP]
        b[BASE_V] += _clamp(tv - b[BASE_V], -dv, dv)
        b[BASE_W] += _clamp(tw - b[BASE_W], -dw, dw)
    yaw = qpos[idx[I_YAW]]
    aa = idx[I_ACT_ARM]
    for i in range(n):
        ctrl[aa + i] = applied[i]
    ax, ay, aw = idx[I_ACT_X], idx[I_ACT_Y], idx[I_ACT_W]
    if omni:
        v, vy, w = b[BASE_V], b[BASE_VY], b[BASE_W]
        if base_dyn:  # the velocity loop's lag; no ICR slip on an omni base
            g = consts[C_LAG_GAIN]
            b[BASE_WHEEL_V] += g * (v - b[BASE_WHEEL_V])
            b[BASE_WHEEL_VY] += g * (vy - b[BASE_WHEEL_VY])
            b[BASE_WHEEL_W] += g * (w - b[BASE_WHEEL_W])
            v, vy, w = b[BASE_WHEEL_V], b[BASE_WHEEL_VY], b[BASE_WHEEL_W]
        cy, sy = math.cos(yaw), math.sin(yaw)
        ctrl[ax] = v * cy - vy * sy
        ctrl[ay] = v * sy + vy * cy
        ctrl[aw] = w
    elif not base_dyn:
        ctrl[ax] = b[BASE_V] * math.cos(yaw)
        ctrl[ay] = b[BASE_V] * math.sin(yaw)
        ctrl[aw] = b[BASE_W]
    else:  # the velocity loop's lag (exact for a first-order system over one step), then the ICR slip
        g = consts[C_LAG_GAIN]
        b[BASE_WHEEL_V] += g * (b[BASE_V] - b[BASE_WHEEL_V])
        b[BASE_WHEEL_W] += g * (b[BASE_W] - b[BASE_WHEEL_W])
        v = b[BASE_WHEEL_V] * (1.0 - consts[C_LONG_SLIP])
        w = b[BASE_WHEEL_W] / consts[C_YAW_EXPANSION]
        v_lat = -consts[C_ICR_X] * w
        cy, sy = math.cos(yaw), math.sin(yaw)
        ctrl[ax] = v * cy - v_lat * sy
        ctrl[ay] = v * sy + v_lat * cy
        ctrl[aw] = w
    if friction:
        for i in range(n):
            qfrc_applied[va + i] = fr_offset[i] - fr_p1[i] / (1.0 + fr_exp[i])
    mjn.mj_step2(mjn.ptr(model), mjn.ptr(data))
    mjn.mj_step1(mjn.ptr(model), mjn.ptr(data))
    read_state(base, consts, idx, applied, qpos, qvel, ee_xpos, ee_xmat, out)


@njit(cache=True)
def read_state(
    base: np.ndarray,
    consts: np.ndarray,
    idx: np.ndarray,
    applied: np.ndarray,
    qpos: np.ndarray,
    qvel: np.ndarray,
    ee_xpos: np.ndarray,
    ee_xmat: np.ndarray,
    out: np.ndarray,
) -> None:
    """sim.physics.SimCore._read_state's numerics into `out` (OUT_*): the step's accelerations as the
    velocity changes over it (BASE_PREV_* then hold this state's speeds)."""
    n = applied.shape[0]
    qb, qa, vb, va = idx[I_QPOS_BASE], idx[I_QPOS_ARM], idx[I_DOF_BASE], idx[I_DOF_ARM]
    for i in range(3):
        out[OUT_BASE + i] = qpos[qb + i]
        out[OUT_BVEL + i] = qvel[vb + i]
    for i in range(n):
        out[OUT_Q + i] = qpos[qa + i]
        out[OUT_Q + n + i] = qvel[va + i]
        out[OUT_Q + 2 * n + i] = applied[i]
    at = OUT_Q + 3 * n
    for i in range(3):
        out[at + i] = ee_xpos[i]
    mjn.mju_mat2Quat(out[at + 3 : at + 7].ctypes, ee_xmat.ctypes)
    yaw = out[OUT_BASE + 2]
    vx, vy, wz = out[OUT_BVEL], out[OUT_BVEL + 1], out[OUT_BVEL + 2]
    c, s = math.cos(yaw), math.sin(yaw)
    v_fwd, v_lat = vx * c + vy * s, vy * c - vx * s
    dt = consts[C_DT]
    at += 7
    out[at] = v_fwd
    out[at + 1] = wz
    out[at + 2] = (v_fwd - base[BASE_PREV_V]) / dt
    out[at + 3] = (wz - base[BASE_PREV_W]) / dt
    out[at + 4] = v_lat
    out[at + 5] = (v_lat - base[BASE_PREV_LAT]) / dt
    base[BASE_ACC_V], base[BASE_ACC_W], base[BASE_ACC_LAT] = (
        base[BASE_PREV_V],
        base[BASE_PREV_W],
        base[BASE_PREV_LAT],
    )
    base[BASE_PREV_V], base[BASE_PREV_W], base[BASE_PREV_LAT] = v_fwd, wz, v_lat


# `sim_tick`'s table (SimCore._bind): the addresses of the float64 arrays a tick reads and writes (each
# C-contiguous, held alive by the core), then its sizes, flags and limits, then the step's MuJoCo indices
(TB_MODEL, TB_DATA, TB_BASE, TB_CONSTS, TB_APPLIED, TB_HELD, TB_TAU_MAX, TB_QPOS, TB_QVEL, TB_CTRL,
 TB_QFRC_APPLIED, TB_QFRC_BIAS, TB_HOLD_VEC, TB_HOLD_OUT, TB_FR_OFFSET, TB_FR_P1, TB_FR_EXP, TB_EE_XPOS,
 TB_EE_XMAT, TB_ENC_BLOCK, TB_ENC_PARAMS, TB_Q_PREV, TB_QD, TB_KF_X, TB_KF_P, TB_KF_NOISE, TB_T_FIXED,
 TB_T_LINK7_EE, TB_T_BASE_ARMBASE, TB_SPEEDS, TB_FR_EXPONENT, TB_FR_QVEL, TB_FR_P3, TB_FR_NEG_P2, TB_N, TB_NQ,
 TB_NV, TB_NU, TB_KF_N, TB_ENC_ROWS, TB_FLAGS, TB_ARM_TIMEOUT, TB_BASE_TIMEOUT, TB_FIX_TICKS,
 TB_IDX) = range(45)  # fmt: skip
TB_SIZE = TB_IDX + I_SIZE
# TB_FLAGS' bits: the base and fidelity components the tick runs, and whether it senses (the encoders and
# the base's Kalman filter or truth; the complementary filter stays Python's)
F_OMNI, F_BASE_DYN, F_FRICTION, F_SENSE, F_ENCODERS, F_KALMAN = 1, 2, 4, 8, 16, 32
# what `sim_tick` returns, bits: the arm and the base held, the torque clamped or refused (non-finite), the
# measurement left to Python (a localization fix's tick: the filter's update is numpy's)
CODE_ARM_HOLD, CODE_BASE_HOLD, CODE_CLAMPED, CODE_REJECTED, CODE_UNSENSED = 1, 2, 4, 8, 16
CODE_COUNTED = CODE_ARM_HOLD | CODE_BASE_HOLD | CODE_CLAMPED | CODE_REJECTED
# the friction's exponent is of another q̇ than the joints' now (they were set since the last step, or it is
# the first): nothing done; the caller computes it (friction_exponent, numpy's exp) and calls again, B_FRESH
CODE_FRICTION_STALE = 32
# `sim_tick`'s `bits`: a fresh torque in tau_in, the encoders' previous q valid, the friction's exp fresh
B_TAU, B_HAS_PREV, B_FRESH = 1, 2, 4
# `sim_tick`'s out, n the arm's joints: the step's state (OUT_*, TICK_STATE_SIZE(n) values), the sensed
# state (sensed_tick's, at TICK_SENSED(n)), the filter's speeds (v, ω, their accelerations, at TICK_MEAS(n))


def tick_state_size(n: int) -> int:
    """The size of physics_step's `out` for n arm joints."""
    return OUT_Q + 3 * n + 13


def tick_out_size(n: int) -> int:
    """The size of sim_tick's `out` for n arm joints."""
    return tick_state_size(n) + 2 * n + SENSED_SIZE + 4


@njit(cache=True)
def _arr(tab: np.ndarray, slot: int, n: int) -> np.ndarray:
    """The (n,) float64 array at the address in tab[slot]."""
    return carray(mjn.f64_ptr(tab[slot]), (n,))


@njit(cache=True)
def sim_tick(
    tab: np.ndarray,
    tick: int,
    last_tau_tick: int,
    last_cmd_tick: int,
    tau_in: np.ndarray,
    bits: int,
    enc_row: int,
    out: np.ndarray,
) -> int:
    """sim.physics.SimCore.step's numerics in one call, the arrays by address (`tab`, TB_*): a fresh torque
    checked (`torque_status`; clamped as np.clip does) into the held torque, the watchdogs, `physics_step`
    (the friction's exp(exponent) in its buffer, numpy's, of the exponent the last call left: the joints'
    q̇ it was of must be theirs still, else CODE_FRICTION_STALE and nothing done), then with F_SENSE the
    measurement of the state after it (`sensed_tick` on the encoders' draws of row `enc_row` of their block,
    the Kalman filter's predict and speeds as sim.sensing.Sensing's) unless that tick takes a localization
    fix (CODE_UNSENSED: the caller measures), and the friction's exponent of the new q̇ (`friction_exponent`'s
    operations) for the next call. Returns the CODE_* bits; `out` as tick_out_size's layout."""
    n, flags = tab[TB_N], tab[TB_FLAGS]
    nq, nv = tab[TB_NQ], tab[TB_NV]
    qpos, qvel = _arr(tab, TB_QPOS, nq), _arr(tab, TB_QVEL, nv)
    va = tab[TB_IDX + I_DOF_ARM]
    friction = (flags & F_FRICTION) != 0
    if friction and (bits & B_FRESH) == 0:
        fr_qvel = _arr(tab, TB_FR_QVEL, n)
        for i in range(n):
            if not qvel[va + i] == fr_qvel[i]:  # (NaN: stale too)
                return CODE_FRICTION_STALE
    code = 0
    held, tau_max, applied = _arr(tab, TB_HELD, n), _arr(tab, TB_TAU_MAX, n), _arr(tab, TB_APPLIED, n)
    if bits & B_TAU:
        status = torque_status(tau_in, tau_max)
        if status == TORQUE_OK:
            for i in range(n):
                held[i] = tau_in[i]
            last_tau_tick = tick
        elif status == TORQUE_CLAMP:
            for i in range(n):
                held[i] = _clamp(tau_in[i], -tau_max[i], tau_max[i])
            last_tau_tick = tick
            code |= CODE_CLAMPED
        else:
            code |= CODE_REJECTED
    arm_holding = tick - last_tau_tick >= tab[TB_ARM_TIMEOUT]
    base_holding = tick - last_cmd_tick >= tab[TB_BASE_TIMEOUT]
    if arm_holding:
        code |= CODE_ARM_HOLD
    else:
        for i in range(n):
            applied[i] = held[i]
    if base_holding:
        code |= CODE_BASE_HOLD
    base, consts = _arr(tab, TB_BASE, BASE_SIZE), _arr(tab, TB_CONSTS, C_SIZE)
    base_dyn = (flags & F_BASE_DYN) != 0
    state_size = OUT_Q + 3 * n + 13
    physics_step(
        tab[TB_MODEL],
        tab[TB_DATA],
        base,
        consts,
        tab[TB_IDX : TB_IDX + I_SIZE],
        (flags & F_OMNI) != 0,
        base_dyn,
        friction,
        arm_holding,
        base_holding,
        applied,
        tau_max,
        qpos,
        qvel,
        _arr(tab, TB_CTRL, tab[TB_NU]),
        _arr(tab, TB_QFRC_APPLIED, nv),
        _arr(tab, TB_QFRC_BIAS, nv),
        _arr(tab, TB_HOLD_VEC, nv),
        _arr(tab, TB_HOLD_OUT, nv),
        _arr(tab, TB_FR_OFFSET, n),
        _arr(tab, TB_FR_P1, n),
        _arr(tab, TB_FR_EXP, n),
        _arr(tab, TB_EE_XPOS, 3),
        _arr(tab, TB_EE_XMAT, 9),
        out[:state_size],
    )
    if (
        friction
    ):  # the next step's exponent (friction_exponent's operations), of the q̇ now (mj_step1 keeps it)
        p3, neg_p2 = _arr(tab, TB_FR_P3, n), _arr(tab, TB_FR_NEG_P2, n)
        exponent, fr_qvel = _arr(tab, TB_FR_EXPONENT, n), _arr(tab, TB_FR_QVEL, n)
        for i in range(n):
            exponent[i] = neg_p2[i] * (qvel[va + i] + p3[i])
            fr_qvel[i] = qvel[va + i]
    if (flags & F_SENSE) == 0:
        return code
    kalman = (flags & F_KALMAN) != 0
    tick += 1  # the state's
    if kalman and tick > 0 and tick % tab[TB_FIX_TICKS] == 0:
        return code | CODE_UNSENSED
    if base_dyn:  # the wheels' speeds: behind the velocity loop's lag, or the commanded ones
        wheel_v, wheel_w = base[BASE_WHEEL_V], base[BASE_WHEEL_W]
    else:
        wheel_v, wheel_w = base[BASE_V], base[BASE_W]
    encoders = (flags & F_ENCODERS) != 0
    dt = consts[C_DT]
    kf_n = tab[TB_KF_N]
    noise = carray(mjn.f64_ptr(tab[TB_ENC_BLOCK]), (tab[TB_ENC_ROWS], n))[enc_row]
    q_prev = _arr(tab, TB_Q_PREV, n)
    if kalman:
        pose = _arr(tab, TB_KF_X, kf_n)
        P = carray(mjn.f64_ptr(tab[TB_KF_P]), (kf_n, kf_n))
    else:  # the truth's pose (the localization off)
        pose = out[OUT_BASE : OUT_BASE + 3]
        P = np.zeros((3, 3))  # not read
    sensed = state_size + 2 * n + SENSED_SIZE
    sensed_tick(
        out[OUT_Q : OUT_Q + n],
        out[OUT_Q + n : OUT_Q + 2 * n],
        encoders,
        noise,
        _arr(tab, TB_ENC_PARAMS, 4),
        q_prev,
        _arr(tab, TB_QD, n),
        (bits & B_HAS_PREV) != 0,
        kalman,
        kalman and tick > 0,
        pose,
        P,
        _arr(tab, TB_KF_NOISE, 7),
        wheel_v * dt,
        wheel_w * dt,
        carray(mjn.f64_ptr(tab[TB_T_FIXED]), (n, 4, 4)),
        carray(mjn.f64_ptr(tab[TB_T_LINK7_EE]), (4, 4)),
        carray(mjn.f64_ptr(tab[TB_T_BASE_ARMBASE]), (4, 4)),
        out[state_size:sensed],
    )
    if kalman:  # sim.sensing.Sensing._kalman_speeds: the wheels' speeds times k_v, k_w, their differences
        if kf_n == 6:
            kv, kw = pose[3], pose[4]
        else:
            kv, kw = 1.0, 1.0
        v, w = kv * wheel_v, kw * wheel_w
        speeds = _arr(tab, TB_SPEEDS, 2)
        if tick > 0:
            acc_v, acc_w = (v - speeds[0]) / dt, (w - speeds[1]) / dt
        else:
            acc_v, acc_w = 0.0, 0.0
        speeds[0], speeds[1] = v, w
        out[sensed], out[sensed + 1], out[sensed + 2], out[sensed + 3] = v, w, acc_v, acc_w
    return code
