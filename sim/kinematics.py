"""Kinematics of the arm: one model, two faces.

* `ArmKinematics`: one configuration, numpy float64, for control at 1 kHz. EE pose, the 6xn geometric
  Jacobian (linear rows first, arm-base frame, at the EE point), the kinematic Hessian built from Jacobian
  columns (Haviland & Corke, "Manipulator Differential Kinematics", part II), J̇·q̇, Yoshikawa
  manipulability H = sqrt(det(J Jᵀ)) and its analytic gradient dH/dq_i = H · tr(J⁺ ∂J/∂q_i): one
  Cholesky factorization of J Jᵀ (LAPACK dposv) gives both det(J Jᵀ) and J⁺; J counts as singular (H = 0,
  no J⁺) when σ_min / σ_max < RANK_RTOL (`is_singular`). `compute_from_jacobian`
  does the same from a pose and Jacobian found elsewhere (the controller takes them from MuJoCo).
* `BatchKinematics` (sim/batch_kinematics.py): B configurations in torch for the IRM.

Both walk the same chain parsed from the URDF: T_armbase_ee = Π_i (T_parent_joint_i · Rz(q_i)) · T_link7_ee.
`ArmKinematics` and `BatchKinematics` take their joint count n from the robot (7 on the Panda, 6 on the UR5);
shape comments say 7 where they were written for the Panda.
`ArmDynamics` gives M(q), the bias forces C(q, q̇), the inverse dynamics and the EE site's pose and Jacobian from
MuJoCo on a model copy of its own.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import mujoco
import numpy as np
from scipy.linalg.lapack import dgesdd as _dgesdd
from scipy.linalg.lapack import dposv as _dposv

from sim import kinematics_jit as _jit
from sim.kinematics_jit import _CHEAP_SLACK_SQ, _RTOL_SQ_INV, RANK_RTOL
from sim.model import EE_SITE, build_model, dof_index, index_slice, qpos_index
from sim.robot import Robot, load_robot

# RANK_RTOL: J is singular (H = 0, ∇H = 0, no J⁺) when σ_min(J) / σ_max(J) < RANK_RTOL (1e-5): J⁺ would then
# amplify a task by more than 1e5 / σ_max. Decided on the singular values, not on whether a Cholesky of J Jᵀ
# happens to fail (on a rank-5 J one CPU's LAPACK fails, another's returns H = 5e-8 and a J⁺ of 1e8).
# _CHEAP_SLACK_SQ: κ ≤ ‖J‖_F ‖J⁺‖_F ≤ 6 κ for a 6-row J: outside that band no SVD is needed. Defined with
# the compiled kernels (sim/kinematics_jit.py), which decide the same way.


def is_singular(J: np.ndarray, J_pinv_T: np.ndarray) -> bool:
    """σ_min(J) / σ_max(J) < RANK_RTOL, for J (6, n) and a computed (J Jᵀ)⁻¹ J (its J⁺ᵀ).

    The Frobenius norms bound the condition number κ = σ_max / σ_min: κ ≤ ‖J‖_F ‖J⁺‖_F ≤ 6 κ (6 singular
    values each), so only a J whose bound falls in [1/rtol, 6/rtol] pays for its singular values (dgesdd);
    a J⁺ that is garbage (a numerically rank-deficient J) is enormous and decided by the bound."""
    j, x = J.ravel("K"), J_pinv_T.ravel("K")  # views, whatever the memory order
    bound_sq = float(j @ j) * float(x @ x)  # (‖J‖_F ‖J⁺‖_F)²
    if bound_sq <= _RTOL_SQ_INV:  # κ ≤ bound ≤ 1/rtol (False for NaN)
        return False
    if not math.isfinite(bound_sq) or bound_sq > _CHEAP_SLACK_SQ * _RTOL_SQ_INV:  # κ ≥ bound / 6 > 1/rtol
        return True
    sv = _dgesdd(J, compute_uv=0)[1]
    return not (sv[0] > 0 and sv[-1] >= RANK_RTOL * sv[0])


class KinState(NamedTuple):
    """Kinematics of one configuration; frames: arm base (panda_link0) unless named."""

    T_armbase_ee: np.ndarray  # (4, 4)
    jacobian: np.ndarray  # (6, n) linear rows first
    hessian: np.ndarray  # (n, 6, n): hessian[j, :, i] = ∂J[:, i]/∂q_j
    jdot_qd: np.ndarray  # (6,) J̇ q̇, linear first (zeros when qd is None)
    manipulability: float  # sqrt(det(J Jᵀ))
    manipulability_grad: np.ndarray  # (n,) dH/dq
    J_pinv: np.ndarray | None = None  # (n, 6) Jᵀ (J Jᵀ)⁻¹ (undamped); None at a numerical singularity


_EYE4 = np.eye(4)


def T_world_base(x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
    """The mobile base's pose on the ground (upright) as a 4x4 transform."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T = _EYE4.copy()  # np.eye's values, without its Python overhead (twice a tick)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = x_m, y_m
    return T


# vec(skew(w)) = _SKEW_T.T @ w (row-major 3x3), so skew matrices of many axes come from one matmul
_SKEW_T = np.zeros((3, 9))
_SKEW_T[2, 1], _SKEW_T[1, 2], _SKEW_T[2, 3], _SKEW_T[0, 5], _SKEW_T[1, 6], _SKEW_T[0, 7] = -1, 1, 1, -1, -1, 1


def _hessian_index(n: int = 7) -> np.ndarray:
    """Flat indices into [w_j × v_i (n, 3, n); w_j × w_i (n, 3, n); 0] that assemble the Hessian (n, 6, n):
    [j, :3, i] = w_j × v_i for j < i, w_i × v_j for j >= i; [j, 3:, i] = w_j × w_i for j < i, else 0."""
    idx = np.empty((n, 6, n), dtype=np.intp)
    zero = 2 * n * 3 * n
    for j in range(n):
        for i in range(n):
            for a in range(3):
                lin_j, lin_i = (j, i) if j < i else (i, j)
                idx[j, a, i] = (lin_j * 3 + a) * n + lin_i
                idx[j, 3 + a, i] = n * 3 * n + (j * 3 + a) * n + i if j < i else zero
    return idx


class ArmKinematics:
    """Single-configuration kinematics of the arm (numpy, float64).

    Built for the 1 kHz loop: few numpy calls per configuration, reused work buffers (so one instance is
    not for concurrent use from several threads); every array it returns is fresh.
    """

    def __init__(self, robot: Robot | None = None) -> None:
        self.robot = robot or load_robot()
        n = self.n_joints = self.robot.n_joints
        self._T_fixed = np.stack([j.T_parent_joint for j in self.robot.joints])  # (n, 4, 4)
        self._T_link7_ee = self.robot.T_link7_ee
        self._T_base_armbase = np.ascontiguousarray(self.robot.T_base_armbase, dtype=np.float64)
        self._Rz = np.zeros((n, 4, 4))
        self._Rz[:, 2, 2] = self._Rz[:, 3, 3] = 1.0
        self._local = np.empty((n, 4, 4))  # T_parent_joint_i · Rz(q_i)
        self._frames = np.empty((n, 4, 4))  # joint frames in the arm base
        self._local_i = list(self._local)  # per-joint views, made once: indexing costs in the hot loop
        self._frames_i = list(self._frames)
        self._cross = np.empty(2 * n * 3 * n + 1)  # [w_j × v_i; w_j × w_i; 0], flat
        self._cross[-1] = 0.0
        self._cross_out = self._cross[:-1].reshape(2, n, 3, n)
        self._hess_idx = _hessian_index(n)

    def _chain(self, q: np.ndarray) -> np.ndarray:
        """Fill the joint-frame buffer for q; returns the EE pose (fresh 4x4)."""
        c, s = np.cos(q), np.sin(q)
        Rz = self._Rz  # only the rotation entries change
        Rz[:, 0, 0] = c
        Rz[:, 1, 1] = c
        Rz[:, 1, 0] = s
        np.negative(s, out=Rz[:, 0, 1])
        np.matmul(self._T_fixed, Rz, out=self._local)
        loc, fr = self._local_i, self._frames_i
        fr[0][...] = loc[0]
        for i in range(1, self.n_joints):
            np.matmul(fr[i - 1], loc[i], out=fr[i])
        return fr[-1] @ self._T_link7_ee

    def joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint frames after rotation, (n, 4, 4), and the EE pose (4, 4), in the arm-base frame."""
        T_ee = self._chain(np.asarray(q, dtype=np.float64))
        return self._frames.copy(), T_ee

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_armbase_ee (4x4) for joint angles q (rad)."""
        return self._chain(np.asarray(q, dtype=np.float64))

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6xn) at the EE point, linear rows first, arm-base frame."""
        T_ee = self._chain(np.asarray(q, dtype=np.float64))
        return self._jacobian_and_skew(T_ee)[0]

    def jacobians(self, Q: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """`jacobian` of each row of Q (B, n): (B, 6, n), the same values to the bit. The same matrix
        products, stacked: numpy's matmul runs a stack matrix by matrix through the BLAS call the 2-D
        product makes, so only the Python per configuration goes (a run's figures take one per state)."""
        Q = np.asarray(Q, dtype=np.float64).reshape(-1, self.n_joints)
        n = self.n_joints
        out = np.empty((len(Q), 6, n))
        for a in range(0, len(Q), chunk):
            q = Q[a : a + chunk]
            B = len(q)
            c, s = np.cos(q), np.sin(q)
            Rz = np.zeros((B, n, 4, 4))
            Rz[..., 2, 2] = Rz[..., 3, 3] = 1.0
            Rz[..., 0, 0] = c
            Rz[..., 1, 1] = c
            Rz[..., 1, 0] = s
            np.negative(s, out=Rz[..., 0, 1])
            local = np.matmul(self._T_fixed, Rz)  # (B, n, 4, 4)
            frames = np.empty_like(local)
            frames[:, 0] = local[:, 0]
            for i in range(1, n):
                np.matmul(frames[:, i - 1], local[:, i], out=frames[:, i])
            T_ee = frames[:, -1] @ self._T_link7_ee  # (B, 4, 4)
            z = frames[:, :, :3, 2]  # (B, n, 3)
            S = (z.reshape(B * n, 3) @ _SKEW_T).reshape(B, n, 3, 3)
            r = T_ee[:, None, :3, 3] - frames[:, :, :3, 3]  # (B, n, 3)
            J = out[a : a + B]
            J[:, :3] = np.swapaxes((S @ r[..., None])[..., 0], 1, 2)  # z_i × r_i
            J[:, 3:] = np.swapaxes(z, 1, 2)
        return out

    def _jacobian_and_skew(self, T_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J (6, n) from the frame buffer, and skew(z_i) (n, 3, 3) of the joint axes (the Hessian's too)."""
        return self._jacobian_skew_from(self._frames, T_ee)

    @staticmethod
    def _jacobian_skew_from(frames: np.ndarray, T_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = frames.shape[0]
        z = frames[:, :3, 2]  # (n, 3) joint axes
        S = (z @ _SKEW_T).reshape(n, 3, 3)
        r = T_ee[:3, 3] - frames[:, :3, 3]  # (n, 3) joint origin -> EE point
        J = np.empty((6, n))
        J[:3] = (S @ r[:, :, None])[:, :, 0].T  # z_i × r_i
        J[3:] = z.T
        return J, S

    @staticmethod
    def _jacobian_from(frames: np.ndarray, T_ee: np.ndarray) -> np.ndarray:
        """J (6, n) from joint frames (n, 4, 4) and the EE pose of `joint_frames` (the planner's model uses it)."""
        return ArmKinematics._jacobian_skew_from(frames, T_ee)[0]

    def _hessian_from(self, J: np.ndarray, S: np.ndarray) -> np.ndarray:
        np.matmul(S, J.reshape(2, 1, 3, self.n_joints), out=self._cross_out)  # [w_j × v_i ; w_j × w_i]
        return self._cross.take(self._hess_idx)

    def hessian(self, J: np.ndarray) -> np.ndarray:
        """Kinematic Hessian (n, 6, n) from the Jacobian's columns; [j, :, i] = ∂J_i/∂q_j.

        For revolute joints: j < i -> [w_j × v_i ; w_j × w_i]; j >= i -> [w_i × v_j ; 0].
        """
        S = (np.ascontiguousarray(J[3:].T) @ _SKEW_T).reshape(self.n_joints, 3, 3)
        return self._hessian_from(np.ascontiguousarray(J, dtype=np.float64), S)

    @staticmethod
    def _manipulability(J: np.ndarray, hessian: np.ndarray) -> tuple[float, np.ndarray, np.ndarray | None]:
        """(H, dH/dq, J⁺ or None); one Cholesky of J Jᵀ gives det(J Jᵀ) and (J Jᵀ)⁻¹ J together."""
        chol, X, info = _dposv(J @ J.T, J)  # X = (J Jᵀ)⁻¹ J = J⁺ᵀ
        if info != 0 or is_singular(J, X):  # rank by σ_min / σ_max (RANK_RTOL), whatever LAPACK did
            return 0.0, np.zeros(J.shape[1]), None
        c0, c1, c2, c3, c4, c5 = chol.diagonal().tolist()  # plain floats: the same product, no numpy scalars
        H = c0 * c1 * c2 * c3 * c4 * c5
        if not H > 1e-150:  # det(J Jᵀ) = H² at the edge of float64
            return 0.0, np.zeros(J.shape[1]), None
        # dH/dq_j = H tr(J⁺ ∂J/∂q_j) = H Σ_{a,i} X[a, i] hessian[j, a, i]
        n = hessian.shape[0]
        grad = H * (hessian.reshape(n, 6 * n) @ X.ravel())
        return H, grad, X.T

    @staticmethod
    def manipulability_and_grad(J: np.ndarray, hessian: np.ndarray) -> tuple[float, np.ndarray]:
        """H = sqrt(det(J Jᵀ)) and dH/dq_j = H tr(J⁺ ∂J/∂q_j); zero at (numerical) singularities."""
        H, grad, _ = ArmKinematics._manipulability(np.asarray(J, dtype=np.float64), hessian)
        return H, grad

    def compute(self, q: np.ndarray, qd: np.ndarray | None = None) -> KinState:
        """Everything the controller needs for one configuration (q, q̇ in rad, rad/s)."""
        T_ee = self._chain(np.asarray(q, dtype=np.float64))
        J, S = self._jacobian_and_skew(T_ee)
        return self._state_from(T_ee, J, S, qd)

    def compute_from_jacobian(
        self, T_ee: np.ndarray, J: np.ndarray, qd: np.ndarray | None = None
    ) -> KinState:
        """`compute` for a pose T_ee (4, 4) and Jacobian J (6, n) found elsewhere (e.g. by MuJoCo, see
        ArmDynamics.ee_kinematics), in any one frame: the Hessian, J̇q̇, H and ∇H from them."""
        return KinState(T_ee, J, *self.differential(J, qd))

    def differential(
        self, J: np.ndarray, qd: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray | None]:
        """(hessian, J̇q̇, H, ∇H, J⁺ or None) of a Jacobian J (6, n) in any frame (those of KinState)."""
        J = np.ascontiguousarray(J, dtype=np.float64)
        S = (J[3:].T @ _SKEW_T).reshape(self.n_joints, 3, 3)
        return self._differential(J, S, qd)

    def _state_from(self, T_ee: np.ndarray, J: np.ndarray, S: np.ndarray, qd: np.ndarray | None) -> KinState:
        return KinState(T_ee, J, *self._differential(J, S, qd))

    def _differential(
        self, J: np.ndarray, S: np.ndarray, qd: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray | None]:
        Hs = self._hessian_from(J, S)
        if qd is None:
            jdot_qd = np.zeros(6)
        else:
            qd = np.asarray(qd, dtype=np.float64)
            n = self.n_joints
            jdot_qd = (qd @ Hs.reshape(n, 6 * n)).reshape(6, n) @ qd  # Σ_j Σ_i q̇_j q̇_i ∂J_i/∂q_j
        H, grad, J_pinv = self._manipulability(J, Hs)
        return Hs, jdot_qd, H, grad, J_pinv

    def T_world_ee(
        self, q: np.ndarray, base_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> np.ndarray:
        """EE pose in the world for the base at (x m, y m, yaw rad) on the ground (the sim's sensing calls it
        every tick: one compiled call, `fk`'s chain up to rounding)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n_joints,):
            raise ValueError(f"T_world_ee needs {self.n_joints} joint angles, got shape {q.shape}")
        x_m, y_m, yaw_rad = base_xy_yaw
        return _jit.world_ee_pose(
            self._T_fixed, self._T_link7_ee, self._T_base_armbase, q, float(x_m), float(y_m), float(yaw_rad)
        )


class ArmDynamics:
    """M(q) and bias forces C(q, q̇) (Coriolis, centrifugal, gravity) from MuJoCo, on a model copy of its own.

    The full model includes the base joints; `compute` returns the arm's n×n block of M and the arm's part of
    the bias, given the base's measured velocity, so base motion enters the arm's dynamics. `torque` gives the
    inverse dynamics the controller needs in one go (M q̈ + c + M_arm,base q̈_base, no dense M).
    """

    def __init__(self, model: mujoco.MjModel | None = None, robot: Robot | None = None) -> None:
        """`model`: the robot's compiled model (default: built from `robot`, default the Panda-Scout)."""
        self.model = model if model is not None else build_model(robot)
        self.data = mujoco.MjData(self.model)
        self._qadr_base, self._qadr_arm = qpos_index(self.model, robot)
        self._vadr_base, self._vadr_arm = dof_index(self.model, robot)
        # slices where the addresses are contiguous (they are in the robot's model): cheaper than fancy indexing
        self._qs_base, self._qs_arm = index_slice(self._qadr_base), index_slice(self._qadr_arm)
        self._vs_base, self._vs_arm = index_slice(self._vadr_base), index_slice(self._vadr_arm)
        # where forward writes the state: views of qpos / qvel made once where the addresses are contiguous
        # (MjData's attributes build a new array on each access), else the arrays and the indices
        self._qpos_arm, self._qs_arm_in = self._state_view(self.data.qpos, self._qs_arm)
        self._qvel_arm, self._vs_arm_in = self._state_view(self.data.qvel, self._vs_arm)
        self._qpos_base, self._qs_base_in = self._state_view(self.data.qpos, self._qs_base)
        self._qvel_base, self._vs_base_in = self._state_view(self.data.qvel, self._vs_base)
        self._M = np.zeros((self.model.nv, self.model.nv))
        self._arm_ix = np.ix_(self._vadr_arm, self._vadr_arm)
        self._site = self.model.site(EE_SITE).id
        self._jac = np.zeros((2, 3, self.model.nv))  # linear, angular rows of the EE site's Jacobian
        self._acc = np.zeros(self.model.nv)
        self._Macc = np.zeros(self.model.nv)

    @staticmethod
    def _state_view(buf: np.ndarray, index: slice | np.ndarray) -> tuple[np.ndarray, slice | np.ndarray]:
        """(array, index) with array[index] the entries of buf at `index`: buf[index] itself, all of it, for
        a slice (a view)."""
        return (buf[index], slice(None)) if isinstance(index, slice) else (buf, index)

    def forward(
        self, q: np.ndarray, qd: np.ndarray, base_qpos: np.ndarray | None, base_qvel: np.ndarray | None
    ) -> None:
        """Kinematics, composite inertia (qM) and bias forces (qfrc_bias) at the state; `ee_kinematics` and
        `torque_now` read them."""
        m, d = self.model, self.data
        self._qpos_arm[self._qs_arm_in] = q
        self._qvel_arm[self._vs_arm_in] = qd
        self._qpos_base[self._qs_base_in] = 0.0 if base_qpos is None else base_qpos
        self._qvel_base[self._vs_base_in] = 0.0 if base_qvel is None else base_qvel
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_crb(m, d)
        mujoco.mj_comVel(m, d)  # cvel, cdof_dot: the velocity terms of the bias
        mujoco.mj_rne(m, d, 0, d.qfrc_bias)

    def compute(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        base_qpos: np.ndarray | None = None,
        base_qvel: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(M_arm (n, n), bias_arm (n,)) at the arm state and the base's (x, y, yaw) pose and world velocity."""
        self.forward(q, qd, base_qpos, base_qvel)
        mujoco.mj_fullM(self.model, self.data, self._M)
        return self._M[self._arm_ix], self.data.qfrc_bias[self._vs_arm].copy()

    def torque(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        base_qpos: np.ndarray | None,
        base_qvel: np.ndarray | None,
        qdd: np.ndarray,
        base_qacc: np.ndarray | None = None,
    ) -> np.ndarray:
        """Arm torques (7,) [N·m] for arm accelerations qdd (7,) while the base has world acceleration
        base_qacc (x, y, yaw; None: 0): M_arm q̈ + c(q, q̇, base velocity) + M_arm,base q̈_base."""
        self.forward(q, qd, base_qpos, base_qvel)
        return self.torque_now(qdd, base_qacc)

    def torque_now(self, qdd: np.ndarray, base_qacc: np.ndarray | None = None) -> np.ndarray:
        """`torque` at the state of the last `forward`."""
        return self.inertial_force_now(qdd, base_qacc)[self._vs_arm] + self.data.qfrc_bias[self._vs_arm]

    def inertial_force_now(self, qdd: np.ndarray, base_qacc: np.ndarray | None = None) -> np.ndarray:
        """M ν̇ (nv,) at the state of the last `forward`, ν̇ the arm's qdd and the base's base_qacc (None: 0):
        a buffer of this instance, valid until the next call (`torque_now` adds the arm's bias to its rows)."""
        acc = self._acc
        acc[self._vs_arm] = qdd
        acc[self._vs_base] = 0.0 if base_qacc is None else base_qacc
        mujoco.mj_mulM(self.model, self.data, self._Macc, acc)
        return self._Macc

    def ee_kinematics(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At the state of the last `forward`, in the world: the EE site's position (3,), orientation (3, 3)
        and geometric Jacobian of the arm's joints (2, 3, 7): linear, angular rows (views, valid until the
        next call)."""
        m, d = self.model, self.data
        mujoco.mj_jacSite(m, d, self._jac[0], self._jac[1], self._site)
        return d.site_xpos[self._site], d.site_xmat[self._site].reshape(3, 3), self._jac[:, :, self._vs_arm]

    def ee_jacobian_now(self) -> None:
        """`ee_kinematics` without the views: the EE site's Jacobian into the buffer of `ee_buffers`."""
        mujoco.mj_jacSite(self.model, self.data, self._jac[0], self._jac[1], self._site)

    def native_layout(self) -> dict[str, int | np.ndarray]:
        """What a compiled kernel needs to run `forward`, `ee_jacobian_now` and `inertial_force_now` itself
        (services/arm/law_jit.py's arm_step, through sim/mj_native.py): the MjModel's and MjData's
        addresses, those of the float64 buffers (qpos, qvel, qfrc_bias, the EE site's xpos and xmat rows,
        this instance's Jacobian (2, 3, nv), acceleration and M ν̇ (nv,)), the sizes and the site's id, and
        the index arrays of the arm's and the base's qpos and dofs. Valid for this instance's life."""
        m, d = self.model, self.data
        return {
            "model": m._address,
            "data": d._address,
            "qpos": d.qpos.ctypes.data,
            "qvel": d.qvel.ctypes.data,
            "bias": d.qfrc_bias.ctypes.data,
            "site_xpos": d.site_xpos[self._site].ctypes.data,
            "site_xmat": d.site_xmat[self._site].ctypes.data,
            "jac": self._jac.ctypes.data,
            "acc": self._acc.ctypes.data,
            "Macc": self._Macc.ctypes.data,
            "nq": m.nq,
            "nv": m.nv,
            "site": self._site,
            "qpos_arm": np.asarray(self._qadr_arm, dtype=np.int64),
            "qpos_base": np.asarray(self._qadr_base, dtype=np.int64),
            "dof_arm": np.asarray(self._vadr_arm, dtype=np.int64),
            "dof_base": np.asarray(self._vadr_base, dtype=np.int64),
        }

    def ee_buffers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where `forward` and `ee_jacobian_now` leave the EE site's world pose and Jacobian, for compiled
        code to read in place: position (3,), orientation (9,) row-major, the full Jacobian (2, 3, nv) of
        linear and angular rows, and the arm's dof indices (n,) into its last axis. Views, valid for this
        instance's life."""
        d = self.data
        arm_dofs = np.asarray(self._vadr_arm, dtype=np.intp)
        return d.site_xpos[self._site], d.site_xmat[self._site], self._jac, arm_dofs
