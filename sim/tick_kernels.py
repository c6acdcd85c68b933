"""The sim's per-tick numerics, compiled (numba): the encoders' model, the base EKF's predict, the torque check.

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
from numba import njit, types
from numba.extending import intrinsic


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
def friction_torque(
    offset: np.ndarray, p1: np.ndarray, e: np.ndarray, qfrc: np.ndarray, dof: np.ndarray
) -> None:
    """qfrc[dof] = offset − φ1 / (1 + e), e = exp(friction_exponent): the joints' friction torque [N·m]."""
    for i in range(e.shape[0]):
        qfrc[dof[i]] = offset[i] - p1[i] / (1.0 + e[i])
