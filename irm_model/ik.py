"""Batched damped-least-squares IK for the arm, multi-seed, within the joint limits (torch, float64).

Used to check voxel centres at build time (optional) and to validate the map against the arm in tests.
Step: dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e, e = [p_target - p ; axis·angle of R_target Rᵀ] in the arm-base frame,
the error clamped per step (`max_step_pos_m`, `max_step_rot_rad`), q clamped to the limits after each step.
Every target gets `n_seeds` seeds uniform within the limits (plus `q_init` rows when given); it succeeds
when any seed ends within `tol_pos_m` and `tol_rot_rad`. Converged seeds stop; so does the whole batch.
Targets whose last-joint origin (link 7's on the Panda) lies beyond the arm's reach bound (the sum of the
link offsets from joint 2's origin, which circles joint 1's axis when it is off it: the UR5's, the Tiago's)
fail at once, with `pos_err_m` a lower bound of their distance to the reach.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from irm_model.errors import IrmError
from irm_model.voxel import quat_from_matrix_unnormalized
from sim.batch_kinematics import BatchKinematics
from sim.robot import Robot, load_robot


@dataclass(frozen=True)
class IkConfig:
    """Settings of the solver (m, rad)."""

    n_seeds: int = 16
    max_iters: int = 150
    damping: float = 0.05  # λ, in the units of J (m per rad, and rad per rad)
    tol_pos_m: float = 0.01
    tol_rot_rad: float = 0.05
    max_step_pos_m: float = 0.1
    max_step_rot_rad: float = 0.5
    chunk: int = 32768  # (target, seed) pairs per batch


class IkResult(NamedTuple):
    """Per target: the best seed's joint angles (K, n) rad, success (K,), its errors (K,) m and rad."""

    q: np.ndarray
    success: np.ndarray
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray


def _quat(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z) of rotation matrices (B, 3, 3), w >= 0."""
    q = quat_from_matrix_unnormalized(R)
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    return q / torch.linalg.norm(q, dim=1, keepdim=True)


def rotation_error(R_target: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Axis·angle (B, 3) of R_target Rᵀ (the rotation that takes R to R_target), angle in [0, π]."""
    q = _quat(R_target @ R.transpose(1, 2))
    v = q[:, 1:]
    sin_half = torch.linalg.norm(v, dim=1)
    angle = 2 * torch.atan2(sin_half, q[:, 0])
    scale = torch.where(sin_half > 1e-12, angle / sin_half.clamp(min=1e-12), torch.full_like(angle, 2.0))
    return v * scale[:, None]


class IkSolver:
    """Batched multi-seed DLS IK on BatchKinematics (float64; CUDA when `device` says so)."""

    def __init__(
        self, robot: Robot | None = None, config: IkConfig | None = None, device: str | torch.device = "cpu"
    ) -> None:
        self.robot = robot or load_robot()
        self.config = config or IkConfig()
        self.kin = BatchKinematics(self.robot, dtype=torch.float64, device=device)
        self.device = self.kin.device
        self.n_joints = self.robot.n_joints
        # reach bound: the last joint's origin is at most Σ|offsets of joints 3..n| from joint 2's origin
        joints = self.robot.joints
        T_j1 = joints[0].T_parent_joint  # joint 1's frame at q1 = 0 (its z: joint 1's axis)
        self._shoulder = T_j1[:3, 3] + T_j1[:3, :3] @ joints[1].T_parent_joint[:3, 3]
        # joint 2's origin circles joint 1's axis at this radius (0 on the Panda: a fixed point)
        self._shoulder_radius_m = float(np.hypot(*joints[1].T_parent_joint[:2, 3]))
        self._T_j1 = T_j1
        self._shoulder_j1 = joints[1].T_parent_joint[:3, 3].copy()  # joint 2's origin in joint 1's frame
        self._reach_m = sum(float(np.linalg.norm(j.T_parent_joint[:3, 3])) for j in joints[2:])
        T_l7_ee = self.robot.T_link7_ee
        self._ref_ee = -T_l7_ee[:3, :3].T @ T_l7_ee[:3, 3]  # the last joint's origin in the EE frame

    def solve(
        self,
        T_armbase_ee: np.ndarray,
        seed: int = 0,
        q_init: np.ndarray | None = None,
        progress: bool = False,
    ) -> IkResult:
        """IK for K targets T_armbase_ee (K, 4, 4) in the arm-base frame; `q_init` (K, n) adds a seed."""
        T = np.asarray(T_armbase_ee, dtype=np.float64).reshape(-1, 4, 4)
        if not np.all(np.isfinite(T)):
            raise IrmError("IK targets must be finite")
        K = len(T)
        cfg = self.config
        # targets out of the arm's reach bound (by more than the tolerance) fail without iterating
        c = T[:, :3, 3] + T[:, :3, :3] @ self._ref_ee
        dist_m = self._shoulder_distance(c)
        hopeless = dist_m > self._reach_m + 2 * cfg.tol_pos_m
        n_seeds = cfg.n_seeds + (0 if q_init is None else 1)
        if n_seeds < 1:
            raise IrmError("IK needs at least one seed (n_seeds >= 1 or q_init)")
        generator = torch.Generator(device=self.device).manual_seed(seed)
        per_batch = max(1, cfg.chunk // n_seeds)
        nj = self.n_joints
        out_q = np.zeros((K, nj))
        out_ok = np.zeros(K, dtype=bool)
        out_ep = np.full(K, np.inf)
        out_er = np.full(K, np.inf)
        todo = np.flatnonzero(~hopeless)
        out_ep[hopeless] = dist_m[hopeless] - self._reach_m  # a lower bound
        for start in tqdm(range(0, len(todo), per_batch), disable=not progress, desc="ik", unit="batch"):
            sl = todo[start : start + per_batch]
            Tt = torch.as_tensor(T[sl], device=self.device)
            n = len(Tt)
            q0 = self.kin.sample(n * cfg.n_seeds, generator).view(n, cfg.n_seeds, nj)
            if q_init is not None:
                qi = torch.as_tensor(np.asarray(q_init, dtype=np.float64)[sl], device=self.device)
                q0 = torch.cat((qi[:, None], q0), dim=1)
            q, ep, er = self._iterate(Tt.repeat_interleave(n_seeds, 0), q0.reshape(-1, nj))
            ep, er = ep.view(n, n_seeds), er.view(n, n_seeds)
            ok = (ep < cfg.tol_pos_m) & (er < cfg.tol_rot_rad)
            # best seed: a successful one if any, else the smallest normalized error
            badness = torch.where(ok, 0.0, 1.0) + ep / cfg.tol_pos_m + er / cfg.tol_rot_rad
            best = torch.argmin(badness, dim=1)
            ar = torch.arange(n, device=self.device)
            out_q[sl] = q.view(n, n_seeds, nj)[ar, best].cpu().numpy()
            out_ok[sl] = ok.any(dim=1).cpu().numpy()
            out_ep[sl] = ep[ar, best].cpu().numpy()
            out_er[sl] = er[ar, best].cpu().numpy()
        return IkResult(out_q, out_ok, out_ep, out_er)

    def _shoulder_distance(self, c: np.ndarray) -> np.ndarray:
        """(K,) distance [m] of points c (K, 3) in the arm-base frame to joint 2's origin, over every q1.

        Joint 2's origin lies on a circle about joint 1's axis; where it sits on the axis (the Panda) the
        circle is one point."""
        if self._shoulder_radius_m == 0.0:
            return np.linalg.norm(c - self._shoulder, axis=1)
        T = self._T_j1
        local = (c - T[:3, 3]) @ T[:3, :3]  # in joint 1's frame
        h = local[:, 2] - self._shoulder_j1[2]  # height above the circle's plane
        return np.hypot(np.hypot(local[:, 0], local[:, 1]) - self._shoulder_radius_m, h)

    def _iterate(self, T: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        cfg = self.config
        R_t, p_t = T[:, :3, :3], T[:, :3, 3]
        lam2 = torch.eye(6, dtype=q.dtype, device=q.device) * cfg.damping**2
        lo, hi = self.kin.q_lower, self.kin.q_upper
        active = torch.arange(len(q), device=q.device)
        ep = torch.full((len(q),), float("inf"), dtype=q.dtype, device=q.device)
        er = ep.clone()
        for it in range(cfg.max_iters + 1):
            qa = q[active]
            st = self.kin.compute(qa)
            e_p = p_t[active] - st.p_armbase_ee
            e_r = rotation_error(R_t[active], st.R_armbase_ee)
            np_, nr_ = torch.linalg.norm(e_p, dim=1), torch.linalg.norm(e_r, dim=1)
            ep[active], er[active] = np_, nr_
            done = (np_ < cfg.tol_pos_m) & (nr_ < cfg.tol_rot_rad)
            keep = ~done
            if it == cfg.max_iters:
                break  # errors recorded for the final q
            active, qa, st = active[keep], qa[keep], st._replace(jacobian=st.jacobian[keep])
            if len(active) == 0:
                break
            e_p = e_p[keep] * torch.clamp(cfg.max_step_pos_m / np_[keep].clamp(min=1e-12), max=1.0)[:, None]
            e_r = e_r[keep] * torch.clamp(cfg.max_step_rot_rad / nr_[keep].clamp(min=1e-12), max=1.0)[:, None]
            e = torch.cat((e_p, e_r), dim=1)
            J = st.jacobian
            dq = (J.transpose(1, 2) @ torch.linalg.solve(J @ J.transpose(1, 2) + lam2, e[:, :, None]))[..., 0]
            q[active] = torch.maximum(torch.minimum(qa + dq, hi), lo)
        return q, ep, er
