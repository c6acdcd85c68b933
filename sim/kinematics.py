"""Kinematics of the arm: one model, two faces.

* `ArmKinematics`: one configuration, numpy float64, for control at 1 kHz. EE pose, the 6x7 geometric
  Jacobian (linear rows first, arm-base frame, at the EE point), the kinematic Hessian built from Jacobian
  columns (Haviland & Corke, "Manipulator Differential Kinematics", part II), J̇·q̇, Yoshikawa
  manipulability H = sqrt(det(J Jᵀ)) and its analytic gradient dH/dq_i = H · tr(J⁺ ∂J/∂q_i).
* `BatchKinematics` (sim/batch_kinematics.py): B configurations in torch for the IRM.

Both walk the same chain parsed from the URDF: T_armbase_ee = Π_i (T_parent_joint_i · Rz(q_i)) · T_link7_ee.
`ArmDynamics` gives M(q) and the bias forces C(q, q̇) from MuJoCo on a model copy of its own.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from sim.robot import Robot, load_robot


class KinState(NamedTuple):
    """Kinematics of one configuration; frames: arm base (panda_link0) unless named."""

    T_armbase_ee: np.ndarray  # (4, 4)
    jacobian: np.ndarray  # (6, 7) linear rows first
    hessian: np.ndarray  # (7, 6, 7): hessian[j, :, i] = ∂J[:, i]/∂q_j
    jdot_qd: np.ndarray  # (6,) J̇ q̇, linear first (zeros when qd is None)
    manipulability: float  # sqrt(det(J Jᵀ))
    manipulability_grad: np.ndarray  # (7,) dH/dq


def T_world_base(x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
    """The mobile base's pose on the ground (upright) as a 4x4 transform."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 3], T[1, 3] = x_m, y_m
    return T


def _cross_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of broadcast (..., 3) arrays (faster than np.cross for small inputs)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


class ArmKinematics:
    """Single-configuration kinematics of the arm (numpy, float64)."""

    def __init__(self, robot: Robot | None = None) -> None:
        self.robot = robot or load_robot()
        self._T_fixed = np.stack([j.T_parent_joint for j in self.robot.joints])  # (7, 4, 4)
        self._T_link7_ee = self.robot.T_link7_ee
        self._Rz = np.zeros((7, 4, 4))
        self._Rz[:, 2, 2] = self._Rz[:, 3, 3] = 1.0
        self._j_lt_i = np.triu(np.ones((7, 7), dtype=bool), k=1)[:, None, :]  # (j, 1, i): j < i

    def joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Joint frames after rotation, (7, 4, 4), and the EE pose (4, 4), in the arm-base frame."""
        c, s = np.cos(q), np.sin(q)
        Rz = self._Rz  # reused buffer: only the rotation entries change
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c, -s, s, c
        local = self._T_fixed @ Rz  # (7, 4, 4): T_parent_joint_i · Rz(q_i)
        frames = np.empty((7, 4, 4))
        T = frames[0] = local[0]
        for i in range(1, 7):
            T = frames[i] = T @ local[i]
        return frames, T @ self._T_link7_ee

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_armbase_ee (4x4) for joint angles q (rad)."""
        return self.joint_frames(np.asarray(q, dtype=np.float64))[1]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Geometric Jacobian (6x7) at the EE point, linear rows first, arm-base frame."""
        frames, T_ee = self.joint_frames(np.asarray(q, dtype=np.float64))
        return self._jacobian_from(frames, T_ee)

    @staticmethod
    def _jacobian_from(frames: np.ndarray, T_ee: np.ndarray) -> np.ndarray:
        z = frames[:, :3, 2]  # (7, 3) joint axes
        p = frames[:, :3, 3]  # (7, 3) joint origins
        J = np.empty((6, 7))
        J[:3] = _cross_cols(z, T_ee[:3, 3] - p).T
        J[3:] = z.T
        return J

    def hessian(self, J: np.ndarray) -> np.ndarray:
        """Kinematic Hessian (7, 6, 7) from the Jacobian's columns; [j, :, i] = ∂J_i/∂q_j.

        For revolute joints: j < i -> [w_j × v_i ; w_j × w_i]; j >= i -> [w_i × v_j ; 0].
        """
        w = J[3:]
        S = np.zeros((7, 3, 3))  # skew(w_j)
        S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -w[2], w[1], -w[0]
        S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = w[2], -w[1], w[0]
        wv = S @ J[:3]  # (j, 3, i) = w_j × v_i
        ww = S @ w  # (j, 3, i) = w_j × w_i
        H = np.empty((7, 6, 7))
        H[:, :3, :] = np.where(self._j_lt_i, wv, wv.transpose(2, 1, 0))
        H[:, 3:, :] = np.where(self._j_lt_i, ww, 0.0)
        return H

    @staticmethod
    def manipulability_and_grad(J: np.ndarray, hessian: np.ndarray) -> tuple[float, np.ndarray]:
        """H = sqrt(det(J Jᵀ)) and dH/dq_j = H tr(J⁺ ∂J/∂q_j); zero at (numerical) singularities."""
        A = J @ J.T
        det = np.linalg.det(A)
        if not det > 1e-300:
            return 0.0, np.zeros(J.shape[1])
        H = float(np.sqrt(det))
        J_pinv = J.T @ np.linalg.inv(A)  # (7, 6)
        grad = H * np.einsum("jai,ia->j", hessian, J_pinv)
        return H, grad

    def compute(self, q: np.ndarray, qd: np.ndarray | None = None) -> KinState:
        """Everything the controller needs for one configuration (q, q̇ in rad, rad/s)."""
        q = np.asarray(q, dtype=np.float64)
        frames, T_ee = self.joint_frames(q)
        J = self._jacobian_from(frames, T_ee)
        Hs = self.hessian(J)
        jdot_qd = np.zeros(6) if qd is None else np.einsum("jai,j,i->a", Hs, qd, qd)
        H, grad = self.manipulability_and_grad(J, Hs)
        return KinState(T_ee, J, Hs, jdot_qd, H, grad)

    def T_world_ee(
        self, q: np.ndarray, base_xy_yaw: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ) -> np.ndarray:
        """EE pose in the world for the base at (x m, y m, yaw rad) on the ground."""
        return T_world_base(*base_xy_yaw) @ self.robot.T_base_armbase @ self.fk(q)


class ArmDynamics:
    """M(q) and bias forces C(q, q̇) (Coriolis, centrifugal, gravity) from MuJoCo, on a model copy of its own.

    The full model includes the base joints; `compute` returns the arm's 7x7 block of M and the arm's part of
    the bias, given the base's measured velocity, so base motion enters the arm's dynamics.
    """

    def __init__(self, model: mujoco.MjModel | None = None) -> None:
        from sim.model import build_model, dof_index, qpos_index

        self.model = model if model is not None else build_model()
        self.data = mujoco.MjData(self.model)
        self._qadr_base, self._qadr_arm = qpos_index(self.model)
        self._vadr_base, self._vadr_arm = dof_index(self.model)
        self._M = np.zeros((self.model.nv, self.model.nv))

    def compute(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        base_qpos: np.ndarray | None = None,
        base_qvel: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(M_arm (7x7), bias_arm (7,)) at the arm state and the base's (x, y, yaw) pose and world velocity."""
        d = self.data
        d.qpos[self._qadr_arm] = q
        d.qvel[self._vadr_arm] = qd
        d.qpos[self._qadr_base] = 0.0 if base_qpos is None else base_qpos
        d.qvel[self._vadr_base] = 0.0 if base_qvel is None else base_qvel
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_crb(self.model, d)
        mujoco.mj_comVel(self.model, d)  # cvel, cdof_dot: the velocity terms of the bias
        mujoco.mj_rne(self.model, d, 0, d.qfrc_bias)
        mujoco.mj_fullM(self.model, d, self._M)
        arm = self._vadr_arm
        return self._M[np.ix_(arm, arm)], d.qfrc_bias[arm].copy()
