"""Batched arm kinematics in torch: FK, Jacobian and manipulability of B configurations (for the IRM).

A fused structure-of-arrays path for the serial chain (rotations and positions as (B, 3, 3) / (B, 3)
tensors, Rz(q_i) applied column-wise, the 6x6 Cholesky of J Jᵀ unrolled into elementwise ops), float32 or
float64, CPU or CUDA, optionally under `torch.compile`. pytorch-kinematics's generic chain is the
reference it is tested against (tests/sim/test_batch_kinematics.py); it measured 0.1-0.4 M samples/s here,
this path ~1.5 M/s eager and ~3 M/s compiled on 2 cores.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from sim.errors import SimError
from sim.robot import Robot, load_robot

# Large batches are cut into chunks that stay in cache; measured best around 1e4 on CPU.
DEFAULT_CHUNK = 10000


class BatchKinState(NamedTuple):
    """Batched kinematics in the arm-base frame: R (B,3,3), p (B,3), J (B,6,n) linear rows first, H (B,)."""

    R_armbase_ee: torch.Tensor
    p_armbase_ee: torch.Tensor
    jacobian: torch.Tensor
    manipulability: torch.Tensor


def _det_spd(A: torch.Tensor) -> torch.Tensor:
    """det of a batch of symmetric positive semidefinite n x n matrices by an unrolled Cholesky.

    Pivots are clamped at zero, so a (near-)singular J Jᵀ gives det 0, not NaN.
    """
    n = A.shape[-1]
    L: list[list[torch.Tensor | None]] = [[None] * n for _ in range(n)]
    det = None
    for j in range(n):
        s = A[:, j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        s = torch.clamp(s, min=0.0)
        det = s if det is None else det * s
        ljj = torch.sqrt(s)
        inv = 1.0 / torch.clamp(ljj, min=1e-30)
        L[j][j] = ljj
        for i in range(j + 1, n):
            t = A[:, i, j]
            for k in range(j):
                t = t - L[i][k] * L[j][k]
            L[i][j] = t * inv
    return det


class BatchKinematics:
    """FK, Jacobian and manipulability for batches of joint configurations q (B, n) in rad, n the robot's
    joint count (7 on the Panda, 6 on the UR5)."""

    def __init__(
        self,
        robot: Robot | None = None,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        compile: bool = False,
        chunk: int = DEFAULT_CHUNK,
    ) -> None:
        self.robot = robot or load_robot()
        self.n_joints = self.robot.n_joints
        self.dtype, self.device, self.chunk = dtype, torch.device(device), int(chunk)
        as_t = lambda a: torch.as_tensor(a, dtype=dtype, device=self.device)  # noqa: E731
        self._R_fixed = [as_t(j.T_parent_joint[:3, :3].copy()) for j in self.robot.joints]
        self._p_fixed = [as_t(j.T_parent_joint[:3, 3].copy()) for j in self.robot.joints]
        T_ee = self.robot.T_link7_ee
        self._R_ee, self._p_ee = as_t(T_ee[:3, :3].copy()), as_t(T_ee[:3, 3].copy())
        self.q_lower = as_t(self.robot.q_lower)
        self.q_upper = as_t(self.robot.q_upper)
        self._fn: Callable[[torch.Tensor], BatchKinState] = self._compute
        self._compiled = bool(compile)
        if compile:
            self._fn = torch.compile(self._compute, dynamic=False)

    def _chain(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        B = q.shape[0]
        c, s = torch.cos(q), torch.sin(q)
        axes, origins = [], []
        R = p = None
        for i in range(self.n_joints):
            if R is None:
                R, p = self._R_fixed[0].expand(B, 3, 3), self._p_fixed[0].expand(B, 3)
            else:
                p = p + R @ self._p_fixed[i]
                R = R @ self._R_fixed[i]
            ci, si = c[:, i, None], s[:, i, None]
            x, y = R[:, :, 0], R[:, :, 1]
            R = torch.stack((x * ci + y * si, y * ci - x * si, R[:, :, 2]), dim=-1)  # R · Rz(q_i)
            axes.append(R[:, :, 2])
            origins.append(p)
        p_ee = p + R @ self._p_ee
        return R @ self._R_ee, p_ee, torch.stack(axes, 1), torch.stack(origins, 1)

    def _compute(self, q: torch.Tensor) -> BatchKinState:
        R_ee, p_ee, Z, P = self._chain(q)
        Jv = torch.linalg.cross(Z, p_ee[:, None, :] - P, dim=-1)  # (B, n, 3)
        J = torch.cat((Jv, Z), dim=-1).transpose(1, 2)  # (B, 6, n)
        H = torch.sqrt(_det_spd(J @ J.transpose(1, 2)))
        return BatchKinState(R_ee, p_ee, J, H)

    def _check(self, q: torch.Tensor) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=self.dtype, device=self.device)
        n = self.n_joints
        if q.ndim != 2 or q.shape[1] != n:
            raise SimError(
                f"q must be (B, {n}) joint angles in rad ({self.robot.name} has {n} arm joints), "
                f"got shape {tuple(q.shape)}"
            )
        return q

    def compute(self, q: torch.Tensor) -> BatchKinState:
        """FK (R, p), Jacobian and manipulability for q (B, n); chunked for large B."""
        q = self._check(q)
        if q.shape[0] <= self.chunk and not self._compiled:
            return self._fn(q)
        parts = []
        for part in torch.split(q, self.chunk):
            n = part.shape[0]
            if self._compiled and n < self.chunk:
                # one static shape: pad the tail instead of compiling again for its size
                part = torch.cat((part, part.new_zeros(self.chunk - n, self.n_joints)))
            parts.append(tuple(t[:n] for t in self._fn(part)))
        if len(parts) == 1:
            return BatchKinState(*parts[0])
        return BatchKinState(*(torch.cat(t) for t in zip(*parts, strict=True)))

    def fk(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(R_armbase_ee (B,3,3), p_armbase_ee (B,3)) for q (B, n)."""
        R, p, _, _ = self._chain(self._check(q))
        return R, p

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """n joint configurations uniform within the joint limits (seeded by `generator`)."""
        u = torch.rand((n, self.n_joints), generator=generator, dtype=self.dtype, device=self.device)
        return self.q_lower + u * (self.q_upper - self.q_lower)
