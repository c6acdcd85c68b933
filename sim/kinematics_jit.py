"""Compiled (numba) kernels of the arm's kinematics for the 1 kHz loop (issue #17).

The same quantities as `sim.kinematics.ArmKinematics`' numpy code, one call each instead of a few dozen
numpy calls:

* `differential_into`: from a Jacobian J (6, n) and q̇, the kinematic Hessian, J̇q̇, the Yoshikawa
  manipulability H and its analytic gradient, and J⁺ᵀ = (J Jᵀ)⁻¹ J from one LAPACK dposv (its Cholesky
  factor gives H too), as `ArmKinematics.differential` does.
* `world_ee_pose`: the EE pose in the world for a base pose on the ground (`ArmKinematics.T_world_ee`).

Bit for bit the numpy code's values: the same products through the same BLAS (numba's np.dot calls
scipy's, whose OpenBLAS kernels give numpy's sums; tests/sim/test_kinematics_jit.py checks it), the same
LAPACK dposv (scipy's, called in place), the same scalar operations in the same order. The rank decision
is the numpy code's (`sim.kinematics.is_singular`): the Frobenius bound decides all but a J whose bound
falls in the band where only its singular values can; for that one the kernel answers `RANK_UNDECIDED`
and the caller decides with LAPACK's dgesdd, as `is_singular` does, and calls again.
"""

from __future__ import annotations

import math

import numpy as np
from llvmlite import binding as _llvm
from numba import njit, types
from numba.core.extending import get_cython_function_address

# LAPACK's dposv, scipy's (what scipy.linalg.lapack.dposv calls), by a symbol name the cached kernels link to
_llvm.add_symbol("irmpc_scipy_dposv", get_cython_function_address("scipy.linalg.cython_lapack", "dposv"))
_i32p, _f64p = types.CPointer(types.int32), types.CPointer(types.float64)
_dposv = types.ExternalFunction(
    "irmpc_scipy_dposv",
    types.void(types.CPointer(types.int8), _i32p, _i32p, _f64p, _i32p, _f64p, _i32p, _i32p),
)
_UPLO_U = np.array([ord("U")], dtype=np.int8)  # scipy's dposv wrapper's default (lower=0)

RANK_RTOL = 1e-5
_RTOL_SQ_INV = 1.0 / RANK_RTOL**2
_CHEAP_SLACK_SQ = 36.0

# `differential_into`'s answers, and its `rank` argument
FULL_RANK = 0
SINGULAR = 1
RANK_UNDECIDED = 2  # as an answer: decide with the singular values and call again with FULL_RANK/SINGULAR
DECIDE = -1  # as the argument: decide from the Frobenius bound where it can


@njit(cache=True)
def posv_upper(A: np.ndarray, B: np.ndarray, uplo: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """scipy.linalg.lapack.dposv(A, B) (A (m, m) symmetric, B (m, k)): (the factor, in the upper triangle
    of a Fortran-order copy of A; X = A⁻¹ B, Fortran order; LAPACK's info); `uplo` is _UPLO_U."""
    m, k = B.shape
    chol = np.asfortranarray(A.copy())
    X = np.asfortranarray(B.copy())
    ints = np.array([m, k, m, m, 0], dtype=np.int32)  # n, nrhs, lda, ldb, info
    _dposv(
        uplo.ctypes,
        ints[0:].ctypes,
        ints[1:].ctypes,
        chol.ctypes,
        ints[2:].ctypes,
        X.ctypes,
        ints[3:].ctypes,
        ints[4:].ctypes,
    )
    return chol, X, int(ints[4])


@njit(cache=True)
def differential_into(
    J: np.ndarray,
    qd: np.ndarray,
    rank: int,
    uplo: np.ndarray,
    hessian: np.ndarray,
    jdot_qd: np.ndarray,
    grad: np.ndarray,
    pinv_T: np.ndarray,
) -> tuple[int, float]:
    """`ArmKinematics.differential` of J (6, n) C-contiguous and q̇ (n,) into the given arrays: the Hessian
    (n, 6, n), J̇q̇ (6,), ∇H (n,) and J⁺ᵀ (6, n) (Fortran order, as dposv leaves it); returns (answer, H).

    Answers: FULL_RANK (H > 0, ∇H and J⁺ᵀ filled), SINGULAR (H = 0, ∇H = 0, J⁺ᵀ meaningless),
    RANK_UNDECIDED (only with rank=DECIDE: J's bound is in the band where only its singular values tell;
    pinv_T holds (J Jᵀ)⁻¹ J for `is_singular`, call again with its decision as `rank`). The Hessian and J̇q̇
    are filled in every case but the last. `uplo`: _UPLO_U."""
    n = J.shape[1]
    # skew(w_j) of the joint axes (J's angular rows) stacked (3n, 3), then w_j × v_i and w_j × w_i (3n, n)
    # each in one product: numpy's stack of n (3, 3) @ (3, n) products, row block j (the same sums over
    # 3 terms: tests/sim/test_kinematics_jit.py)
    V = J.reshape(2, 3, n)
    S = np.zeros((3 * n, 3))
    for j in range(n):
        w0, w1, w2 = J[3, j], J[4, j], J[5, j]
        r = 3 * j
        S[r, 1], S[r, 2], S[r + 1, 0], S[r + 1, 2], S[r + 2, 0], S[r + 2, 1] = -w2, w1, w2, -w0, -w1, w0
    lin = np.dot(S, V[0])
    ang = np.dot(S, V[1])
    # [j, :, i] = ∂J_i/∂q_j: j < i -> [w_j × v_i ; w_j × w_i]; j >= i -> [w_i × v_j ; 0]
    for j in range(n):
        for i in range(n):
            for a in range(3):
                if j < i:
                    hessian[j, a, i] = lin[3 * j + a, i]
                    hessian[j, 3 + a, i] = ang[3 * j + a, i]
                else:
                    hessian[j, a, i] = lin[3 * i + a, j]
                    hessian[j, 3 + a, i] = 0.0
    Hs = hessian.reshape(n, 6 * n)
    jdot_qd[:] = np.dot(np.dot(qd, Hs).reshape(6, n), qd)  # Σ_j Σ_i q̇_j q̇_i ∂J_i/∂q_j
    chol, X, info = posv_upper(np.dot(J, J.T), J, uplo)  # X = (J Jᵀ)⁻¹ J = J⁺ᵀ
    pinv_T[:, :] = X
    singular = info != 0
    if not singular:  # sim.kinematics.is_singular: ‖J‖_F ‖J⁺‖_F bounds κ (κ ≤ it ≤ 6 κ)
        j_flat = J.ravel()
        x_flat = X.T.ravel()  # memory order, as ravel("K") of the Fortran-order X
        bound_sq = np.dot(j_flat, j_flat) * np.dot(x_flat, x_flat)
        if bound_sq <= _RTOL_SQ_INV:
            singular = False
        elif not math.isfinite(bound_sq) or bound_sq > _CHEAP_SLACK_SQ * _RTOL_SQ_INV:
            singular = True
        elif rank == DECIDE:
            return RANK_UNDECIDED, 0.0
        else:
            singular = rank == SINGULAR
    H = 0.0
    if not singular:
        H = chol[0, 0] * chol[1, 1] * chol[2, 2] * chol[3, 3] * chol[4, 4] * chol[5, 5]
        singular = not H > 1e-150  # det(J Jᵀ) = H² at the edge of float64
    if singular:
        grad[:] = 0.0
        return SINGULAR, 0.0
    # dH/dq_j = H tr(J⁺ ∂J/∂q_j) = H Σ_{a,i} X[a, i] hessian[j, a, i]
    g = np.dot(Hs, np.ascontiguousarray(X).ravel())
    for j in range(n):
        grad[j] = H * g[j]
    return FULL_RANK, H


@njit(cache=True)
def world_ee_pose(
    T_fixed: np.ndarray,
    T_link7_ee: np.ndarray,
    T_base_armbase: np.ndarray,
    q: np.ndarray,
    x_m: float,
    y_m: float,
    yaw_rad: float,
) -> np.ndarray:
    """T_world_ee (4, 4) = T_world_base(x, y, yaw) T_base_armbase Π_i (T_parent_joint_i Rz(q_i)) T_link7_ee,
    for T_fixed (n, 4, 4) the joints' T_parent_joint: `ArmKinematics.T_world_ee`'s products, in its order."""
    n = q.shape[0]
    c, s = np.cos(q), np.sin(q)
    Rz = np.zeros((4, 4))
    Rz[2, 2] = Rz[3, 3] = 1.0
    frame, frame_next, local = np.empty((4, 4)), np.empty((4, 4)), np.empty((4, 4))
    for i in range(n):
        Rz[0, 0], Rz[1, 1], Rz[1, 0], Rz[0, 1] = c[i], c[i], s[i], -s[i]
        if i == 0:
            np.dot(T_fixed[0], Rz, frame)
        else:
            np.dot(T_fixed[i], Rz, local)
            np.dot(frame, local, frame_next)
            frame, frame_next = frame_next, frame
    T_armbase_ee = np.dot(frame, T_link7_ee)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    T_wb = np.eye(4)
    T_wb[0, 0], T_wb[0, 1], T_wb[1, 0], T_wb[1, 1] = cy, -sy, sy, cy
    T_wb[0, 3], T_wb[1, 3] = x_m, y_m
    return np.dot(np.dot(T_wb, T_base_armbase), T_armbase_ee)
