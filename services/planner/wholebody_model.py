"""The whole-body kinematic model of the wholebody planner, and every linearization it uses.

State s = (x m, y m, yaw rad, q_1..q_n rad) (3 + n,) for an arm of n joints (the robot's; 7 on the Panda, 6 on
the UR5); input u = (v m/s, ω rad/s, q̇_1..q̇_n rad/s) (2 + n,), as in OCS2's wheel-based mobile manipulator (`WheelBasedMobileManipulatorDynamics`: ẋ = v cos yaw, ẏ = v sin yaw,
yaẇ = ω, q̇ = input). Discretized at the MPC step dt:

* base: the exact-heading midpoint rule, x⁺ = x + v dt cos(yaw + ω dt/2), y⁺ = y + v dt sin(yaw + ω dt/2),
  yaw⁺ = yaw + ω dt (the rule `services/planning/dynamics.py` uses, so both planners predict the base alike);
* joints: q⁺ = q + q̇ dt (exact for a zero-order hold on q̇).

On an omni base (robot base kind "omni") the base input is (vx, vy, ω), base frame, and the base steps by the
holonomic midpoint rule of services.planning.dynamics (`omni_step`): u = (vx, vy, ω, q̇_1..q̇_n) (3 + n,). The
functions below take `n_base` (base inputs: 2, the unicycle, by default; 3, the omni base; `base_inputs`) and
read n from their arrays (q0's length, the inputs' width less n_base).

EE in the world: T_world_ee = T_world_base(x, y, yaw) · T_base_armbase · fk(q). Its error against a
reference pose is OCS2's `EndEffectorConstraint`: position p_ee − p_ref (3,) and the quaternion distance
vec(q_ref ⊗ q_ee⁻¹) (3,) (`ocs2_robotic_tools` `quaternionDistance`; ≈ half the rotation vector from the
EE to the reference, world frame). Unlike OCS2, the hemisphere of that quaternion is fixed (w ≥ 0), so
q and −q give one error.
"""

from __future__ import annotations

import numpy as np

from services.planning.dynamics import OMNI, base_model
from sim.kinematics import ArmKinematics, T_world_base
from sim.robot import Robot
from sim.trajectory import matrix_to_quat


def base_inputs(kind: str) -> int:
    """How many base inputs a robot base kind has: 2 (v, ω) for skid-steer and diff-drive, 3 (vx, vy, ω)
    for omni; PlanningError naming the valid kinds otherwise."""
    return base_model(kind).nu


def base_step(base_xy_yaw: np.ndarray, u_base: np.ndarray, dt_s: float) -> np.ndarray:
    """One base step (3,) under the base input (2,) (unicycle) or (3,) (omni)."""
    if len(u_base) == 3:
        return OMNI.step(base_xy_yaw, u_base, dt_s)
    return unicycle_step(base_xy_yaw, u_base, dt_s)


def base_jacobians(base_xy_yaw: np.ndarray, u_base: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A (3, 3) and B (3, n_base) of `base_step`."""
    if len(u_base) == 3:
        return OMNI.jacobians(base_xy_yaw, u_base, dt_s)
    return unicycle_jacobians(base_xy_yaw, u_base, dt_s)


def unicycle_step(base_xy_yaw: np.ndarray, v_omega: np.ndarray, dt_s: float) -> np.ndarray:
    """One midpoint step of the unicycle: base (3,) (m, m, rad), input (v m/s, ω rad/s); returns (3,)."""
    x, y, yaw = base_xy_yaw
    v, w = v_omega
    heading = yaw + 0.5 * dt_s * w
    return np.array([x + dt_s * v * np.cos(heading), y + dt_s * v * np.sin(heading), yaw + dt_s * w])


def unicycle_jacobians(
    base_xy_yaw: np.ndarray, v_omega: np.ndarray, dt_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂step/∂base (3, 3) and B = ∂step/∂(v, ω) (3, 2) of `unicycle_step` at (base, input)."""
    v, w = v_omega
    heading = base_xy_yaw[2] + 0.5 * dt_s * w
    c, s = np.cos(heading), np.sin(heading)
    A = np.eye(3)
    A[0, 2] = -dt_s * v * s
    A[1, 2] = dt_s * v * c
    B = np.array(
        [
            [dt_s * c, -0.5 * dt_s * dt_s * v * s],
            [dt_s * s, 0.5 * dt_s * dt_s * v * c],
            [0.0, dt_s],
        ]
    )
    return A, B


def rollout(
    base0: np.ndarray, q0: np.ndarray, inputs: np.ndarray, dt_s: float, n_base: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Base poses (N+1, 3) and joint angles (N+1, n) from (base0, q0 (n,)) under inputs (N, n_base + n);
    row 0 is now."""
    inputs = np.asarray(inputs, dtype=np.float64)
    n = len(inputs)
    base = np.empty((n + 1, 3))
    base[0] = base0
    for k in range(n):
        base[k + 1] = base_step(base[k], inputs[k, :n_base], dt_s)
    q = np.empty((n + 1, len(q0)))
    q[0] = q0
    q[1:] = q0 + dt_s * np.cumsum(inputs[:, n_base:], axis=0)
    return base, q


def state_sensitivity(base: np.ndarray, inputs: np.ndarray, dt_s: float, n_base: int = 2) -> np.ndarray:
    """S (N, 3 + n, N, nu): S[k, :, j] = ∂s_{k+1}/∂u_j of the rollout linearized along (base, inputs).

    `base` (N+1, 3) is the nominal base rollout of `inputs` (N, nu), nu = n_base + n. S[k, :, j] = 0 for
    j > k (causality). Base rows: G[k] = A_k G[k-1] with the new block B_k; joint rows: dt·I for every
    j ≤ k (exact).
    """
    n, nb = len(inputs), n_base
    n_arm = inputs.shape[1] - nb
    S = np.zeros((n, 3 + n_arm, n, nb + n_arm))
    for k in range(n):
        A, B = base_jacobians(base[k], inputs[k, :nb], dt_s)
        if k > 0:
            S[k, :3, :k, :nb] = np.einsum("ab,bjc->ajc", A, S[k - 1, :3, :k, :nb])
        S[k, :3, k, :nb] = B
    eye = dt_s * np.eye(n_arm)
    for k in range(n):
        S[k, 3:, : k + 1, nb:] = eye[:, None, :]
    return S


def skew(w: np.ndarray) -> np.ndarray:
    """The 3x3 cross-product matrix [w]× of w (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def orientation_error(R_world_ee: np.ndarray, R_world_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OCS2's quaternion distance e = vec(q_ref ⊗ q_ee⁻¹) (3,) and ∂e/∂ω (3, 3).

    ω is a world-frame rotation of the EE, R_ee → exp([ω]×) R_ee. With p = q_ref ⊗ q_ee⁻¹ (the quaternion
    of R_ref R_eeᵀ, w ≥ 0): p ⊗ (1, −ω/2) gives ∂e/∂ω = −½ (p_w I + [p_vec]×).
    """
    p = matrix_to_quat(R_world_ref @ R_world_ee.T)  # Shepperd's method, unit, w >= 0
    return p[1:].copy(), -0.5 * (p[0] * np.eye(3) + skew(p[1:]))


class WholeBodyKinematics:
    """EE pose of the mobile manipulator in the world, its error against a reference, and the Jacobians."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self.arm = ArmKinematics(robot)
        self.n_joints = robot.n_joints
        self.nx = 3 + self.n_joints  # state (x, y, yaw, q_1..q_n)
        self._T_base_armbase = robot.T_base_armbase.copy()

    def ee_pose(self, base_xy_yaw: np.ndarray, q: np.ndarray) -> np.ndarray:
        """T_world_ee (4, 4) for the base at (x m, y m, yaw rad) and joint angles q (n,) rad."""
        return T_world_base(*base_xy_yaw) @ self._T_base_armbase @ self.arm.fk(q)

    def ee_jacobian(self, base_xy_yaw: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """T_world_ee (4, 4) and the world-frame geometric Jacobian (6, 3 + n) w.r.t. (x, y, yaw, q).

        Rows: EE point velocity (3) then angular velocity (3), world frame. Columns: x and y translate the
        EE; yaw turns it about the world z axis through the base origin; the arm columns are the arm-base
        Jacobian rotated into the world by R_world_armbase = Rz(yaw) R_base_armbase.
        """
        frames, T_armbase_ee = self.arm.joint_frames(np.asarray(q, dtype=np.float64))
        J_arm = self.arm._jacobian_from(frames, T_armbase_ee)  # (6, n), arm-base frame
        T_world_armbase = T_world_base(*base_xy_yaw) @ self._T_base_armbase
        T = T_world_armbase @ T_armbase_ee
        R = T_world_armbase[:3, :3]
        J = np.zeros((6, self.nx))
        J[0, 0] = J[1, 1] = 1.0
        r = T[:3, 3] - np.array([base_xy_yaw[0], base_xy_yaw[1], 0.0])  # base origin -> EE
        J[0, 2], J[1, 2] = -r[1], r[0]  # e_z × r
        J[5, 2] = 1.0
        J[:3, 3:] = R @ J_arm[:3]
        J[3:, 3:] = R @ J_arm[3:]
        return T, J

    def ee_error(self, base_xy_yaw: np.ndarray, q: np.ndarray, T_world_ref: np.ndarray) -> np.ndarray:
        """EE pose error (6,): position p_ee − p_ref (m), then OCS2's quaternion distance (dimensionless)."""
        T = self.ee_pose(base_xy_yaw, q)
        e_rot, _ = orientation_error(T[:3, :3], T_world_ref[:3, :3])
        return np.concatenate((T[:3, 3] - T_world_ref[:3, 3], e_rot))

    def ee_error_jacobian(
        self, base_xy_yaw: np.ndarray, q: np.ndarray, T_world_ref: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """EE pose error (6,) and its Jacobian (6, 3 + n) w.r.t. the state (x, y, yaw, q)."""
        T, J = self.ee_jacobian(base_xy_yaw, q)
        e_rot, de_domega = orientation_error(T[:3, :3], T_world_ref[:3, :3])
        E = np.empty((6, self.nx))
        E[:3] = J[:3]
        E[3:] = de_domega @ J[3:]
        return np.concatenate((T[:3, 3] - T_world_ref[:3, 3], e_rot)), E
