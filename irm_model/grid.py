"""The exact voxel map and the `grid` backend: inversion and slicing by lookup.

Inversion. For an EE pose T_world_ee and a base pose (x, y, θ) on the ground, the arm base sits at
p_wa = (x, y, 0) + Rz(θ) t_ba with orientation Rz(θ + β) (T_base_armbase = [Rz(β), t_ba]: the arm is
mounted upright). With d = p_world_ee - p_wa, the EE seen from the arm base has

    r = |d_xy|,   z = d_z,   φ = ψ - θ - β (ψ = atan2(d_y, d_x), the world azimuth),
    R_rel = Rz(-φ) Rz(-θ-β) R_world_ee = Rz(-ψ) R_world_ee,

so every (EE pose, base pose) pair is a handful of elementwise operations and two table lookups (the
occupied-cell table, then the cell's row of azimuth scores): the slice of one EE pose over
3 m × 3 m × 16 yaws at 5 cm (57 600 base poses) is one vectorized call.

Gradient (`score_and_grad`): the map is piecewise constant, so d score / d(x, y, yaw) is a central
difference over one voxel (steps h of `position_res_m` in x and y and of half an orientation cell in
yaw), averaged over the 8 corners (±h/2 per axis) of a box around the pose. One central difference is
the gradient of the map smoothed at its own resolution: it jumps whenever the pose crosses a voxel face,
and an MPC linearizing it sees a new slope every tick as the base moves (the base speed chattered ±20 %
at 20 Hz). Averaged over the box it is the gradient of the map smoothed twice, which changes in eighths.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from irm_model.backend import BaseGrid, IrmBackend, check_pairs, register
from irm_model.errors import IrmError
from irm_model.sampling import BuildResult
from irm_model.voxel import (
    EXTENT_MARGIN,
    VoxelSpec,
    azimuth_bin,
    cell_index,
    orientation_bin,
    quat_from_matrix_unnormalized,
    relative_pose,
    voxel_centre_poses,
)
from sim.robot import Robot, load_robot

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAP_DIR = REPO_ROOT / "artifacts" / "irm"
DEFAULT_MAP_PATH = DEFAULT_MAP_DIR / "grid.npz"  # what `irmpc irm build` writes and the grid backend loads

# the gradient stencil's box: its 8 corners, in units of the step h (see the module docstring)
_GRAD_CORNERS = np.array([[sx, sy, sw] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sw in (-0.5, 0.5)])


def gradient_stencil(step: np.ndarray) -> np.ndarray:
    """Base-pose offsets (1 + 48, 3) whose scores give the score and the box-averaged gradient: the pose
    itself, then at each of the box's 8 corners its ±h_i e_i neighbours (see `gradient_from_stencil`)."""
    h = np.asarray(step, dtype=np.float64)
    pairs = np.concatenate((np.diag(h), -np.diag(h)))  # (6, 3): +h_i e_i, then -h_i e_i
    corners = _GRAD_CORNERS * h  # (8, 3)
    return np.concatenate((np.zeros((1, 3)), (corners[:, None, :] + pairs[None]).reshape(-1, 3)))


def gradient_from_stencil(s: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The gradient (..., 3) from the scores (..., 49) at `gradient_stencil(step)`'s offsets."""
    d = np.asarray(s)[..., 1:].reshape(*np.shape(s)[:-1], len(_GRAD_CORNERS), 6)
    return ((d[..., :3] - d[..., 3:]) / (2 * np.asarray(step, dtype=np.float64))).mean(axis=-2)


class UnreachableWarning(UserWarning):
    """An EE pose that no base pose of the queried lattice reaches (the slice is all zeros)."""


class GridMap:
    """The built map: occupied (r, z, R_rel) cells, each with a row of scores over the arm-base azimuth.

    Arrays (the voxel data, also what a learned backend trains on):
    * `cells` (N,) int64: flat cell ids, ascending; `spec.cell_centres(cells)` gives (r_m, z_m, R_rel).
    * `score` (N, azimuth_bins) float16 in [0, 1]: 0 = unreachable at that azimuth, else the best
      manipulability of the voxel / `manip_max` (at least irm_model.sampling.SCORE_FLOOR).
    * `count` (N,) int64: FK samples that fell in the cell (all azimuths).
    * `extent` (N, 4) uint8: the samples' (r_lo, r_hi, z_lo, z_hi) within the cell in 1/255 of a cell; a
      query counts only within it ± voxel.EXTENT_MARGIN.
    Cells not in `cells` are unreachable everywhere.
    """

    def __init__(
        self,
        spec: VoxelSpec,
        robot_hash: str,
        cells: np.ndarray,
        score: np.ndarray,
        count: np.ndarray,
        manip_max: float,
        extent: np.ndarray,
        meta: dict | None = None,
    ) -> None:
        cells = np.asarray(cells, dtype=np.int64)
        score = np.asarray(score, dtype=np.float16)
        extent = np.asarray(extent, dtype=np.uint8)
        n = len(cells)
        if score.shape != (n, spec.azimuth_bins) or np.shape(count) != (n,) or extent.shape != (n, 4):
            raise IrmError(
                f"inconsistent map arrays: cells {cells.shape}, score {score.shape}, count "
                f"{np.shape(count)}, extent {extent.shape} (expected score (N, {spec.azimuth_bins}), extent (N, 4))"
            )
        if len(cells) and (cells.min() < 0 or cells.max() >= spec.n_cells or np.any(np.diff(cells) <= 0)):
            raise IrmError("map cells must be unique, ascending and inside the lattice")
        self.spec = spec
        self.robot_hash = robot_hash
        self.cells = cells
        self.score = score
        self.count = np.asarray(count, dtype=np.int64)
        self.extent = extent
        self.manip_max = float(manip_max)
        self.meta = dict(meta or {})
        row_of_cell = np.full(spec.n_cells + 1, -1, dtype=np.int64)  # the last entry: "outside"
        row_of_cell[cells] = np.arange(len(cells))
        self._row_of_cell = torch.from_numpy(row_of_cell)
        # one extra all-zero row for "unreachable", so a lookup needs no masking
        flat = np.zeros((len(cells) + 1) * spec.azimuth_bins, dtype=np.float32)
        flat[: score.size] = score.reshape(-1)
        self._score_flat = torch.from_numpy(flat)
        # (N + 1, 4) extent bounds as fractions of a cell, margin included; the last row rejects everything
        bounds = extent.astype(np.float32) / 255.0 + np.array([-1, 1, -1, 1], np.float32) * EXTENT_MARGIN
        self._bounds = torch.from_numpy(np.concatenate((bounds, [[2.0, -2.0, 2.0, -2.0]])).astype(np.float32))
        # (r, z) columns with any occupied cell: most of a slice falls outside them and skips the lookup
        rz_occupied = np.zeros(spec.nr * spec.nz, dtype=bool)
        rz_occupied[cells // spec.n_orientations] = True
        self._rz_occupied = torch.from_numpy(rz_occupied)

    def rz_occupied(self, r_m: torch.Tensor, z_m: torch.Tensor) -> torch.Tensor:
        """Whether any cell of the (r, z) column is occupied: False means a score of 0 at every R_rel, φ."""
        spec = self.spec
        ir = torch.floor(r_m / spec.position_res_m).long()  # as voxel.cell_index, to the bit
        iz = torch.floor((z_m - spec.z_min_m) / spec.position_res_m).long()
        inside = (ir >= 0) & (ir < spec.nr) & (iz >= 0) & (iz < spec.nz)
        col = torch.where(inside, ir * spec.nz + iz, torch.zeros_like(ir))
        return inside & self._rz_occupied[col]

    @staticmethod
    def from_build(result: BuildResult, robot_hash: str, meta: dict | None = None) -> GridMap:
        m = {
            "samples": result.samples,
            "seed": result.seed,
            "device": result.device,
            "compiled": result.compiled,
            "build_time_s": result.build_time_s,
            "samples_per_s": result.samples_per_s,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        m.update(meta or {})
        return GridMap(
            result.spec,
            robot_hash,
            result.cells,
            result.score,
            result.count,
            result.manip_max,
            result.extent,
            m,
        )

    @property
    def n_occupied_voxels(self) -> int:
        return int(np.count_nonzero(self.score))

    # -- lookups -----------------------------------------------------------------------------------
    def lookup(self, r_m: torch.Tensor, z_m: torch.Tensor, phi_rad: torch.Tensor, quat_rel: torch.Tensor):  # noqa: ANN201
        """Scores (float32 tensor) at (r, z, azimuth φ, R_rel given as a quaternion up to sign/scale)."""
        spec = self.spec
        io = orientation_bin(quat_rel, spec.orientation_bins_per_axis)
        cell = cell_index(spec, r_m, z_m, io)
        cell = torch.where(cell < 0, torch.full_like(cell, spec.n_cells), cell)
        row = self._row_of_cell[cell]
        row = torch.where(row < 0, torch.full_like(row, len(self.cells)), row)
        fr = r_m / spec.position_res_m
        fz = (z_m - spec.z_min_m) / spec.position_res_m
        fr, fz = (fr - torch.floor(fr)).float(), (fz - torch.floor(fz)).float()
        b = self._bounds[row]  # (K, 4)
        inside = (fr >= b[:, 0]) & (fr <= b[:, 1]) & (fz >= b[:, 2]) & (fz <= b[:, 3])
        s = self._score_flat[row * spec.azimuth_bins + azimuth_bin(spec, phi_rad)]
        return torch.where(inside, s, torch.zeros_like(s))

    def score_armbase(self, T_armbase_ee: np.ndarray) -> np.ndarray:
        """(K,) scores of EE poses (K, 4, 4) given in the arm-base frame (e.g. to label training poses)."""
        T = torch.as_tensor(np.asarray(T_armbase_ee, dtype=np.float64).reshape(-1, 4, 4))
        r, z, phi, R_rel = relative_pose(self.spec, T[:, :3, :3], T[:, :3, 3])
        q = quat_from_matrix_unnormalized(R_rel)
        return self.lookup(r, z, phi, q).double().numpy()

    def voxel_poses(self, rows: np.ndarray, azimuth_bins: np.ndarray) -> np.ndarray:
        """Centre poses T_armbase_ee (M, 4, 4) of voxels (cell row, azimuth bin)."""
        R, p = voxel_centre_poses(self.spec, self.cells[np.asarray(rows)], azimuth_bins)
        T = np.zeros((len(p), 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
        return T


@register("grid")
class GridBackend(IrmBackend):
    """The exact voxel map behind the IrmBackend interface (see the module docstring for the maths)."""

    name = "grid"

    def __init__(self, grid_map: GridMap, robot: Robot | None = None) -> None:
        robot = robot or load_robot()
        if grid_map.robot_hash != robot.model_hash:
            raise IrmError(
                f"map built for robot model {grid_map.robot_hash}, this robot is {robot.model_hash}: "
                "rebuild it with `irmpc irm build`"
            )
        T_ba = robot.T_base_armbase
        beta = math.atan2(T_ba[1, 0], T_ba[0, 0])
        c, s = math.cos(beta), math.sin(beta)
        if not np.allclose(T_ba[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-9):
            raise IrmError("the grid backend needs the arm mounted upright (T_base_armbase a z rotation)")
        self.map = grid_map
        self.robot = robot
        self.robot_hash = robot.model_hash
        self._t_ba = T_ba[:3, 3].copy()
        self._beta = beta
        self.grad_step = np.array(
            [grid_map.spec.position_res_m, grid_map.spec.position_res_m, 0.5 * grid_map.spec.angle_res_rad]
        )

    @classmethod
    def from_file(
        cls, path: str | Path | None = None, robot: Robot | None = None, **expect: object
    ) -> GridBackend:
        """Load a map file (default DEFAULT_MAP_PATH); `expect` as for irm_model.storage.load_grid."""
        from irm_model.storage import load_grid

        robot = robot or load_robot()
        return cls(load_grid(path or DEFAULT_MAP_PATH, robot_hash=robot.model_hash, **expect), robot)

    # -- the core: (EE position, EE quaternion) × base poses -> scores ---------------------------------
    def _score_t(
        self, p_we: torch.Tensor, q_we: torch.Tensor, x: torch.Tensor, y: torch.Tensor, th: torch.Tensor
    ) -> torch.Tensor:
        """Scores (flattened, float32) of EE reference points p_we (..., 3) and quaternions q_we (..., 4)
        (up to sign/scale) for base poses x, y, th (m, m, rad); p_we[..., i], q_we[..., i] and the base
        poses broadcast together (one EE pose (1, 3) over a lattice, K pairs (K, 3), or K groups (K, 1, 3)
        of L bases (K, L))."""
        c, s = torch.cos(th), torch.sin(th)
        tx, ty, tz = (float(v) for v in self._t_ba)
        dx = p_we[..., 0] - (x + (c * tx - s * ty))
        dy = p_we[..., 1] - (y + (s * tx + c * ty))
        dx, dy = torch.broadcast_tensors(dx, dy)
        shape = dx.shape
        dx, dy = dx.reshape(-1), dy.reshape(-1)
        r = torch.hypot(dx, dy)
        dz = torch.broadcast_to(p_we[..., 2] - tz, shape).reshape(-1)
        th = torch.broadcast_to(th, shape).reshape(-1)
        w, qx, qy, qz = (torch.broadcast_to(q_we[..., i], shape).reshape(-1) for i in range(4))
        # only pairs whose (r, z) column holds a cell can score > 0 (a slice: about a fifth of its poses);
        # where most do, the gathers would cost more than the lookups they save
        keep = self.map.rz_occupied(r, dz)
        n_keep = int(keep.sum())
        if n_keep == 0:
            return torch.zeros(r.shape, dtype=torch.float32)
        idx = keep.nonzero().squeeze(1) if n_keep < 0.7 * len(r) else None
        if idx is not None:
            dx, dy, r, dz, th = dx[idx], dy[idx], r[idx], dz[idx], th[idx]
            w, qx, qy, qz = w[idx], qx[idx], qy[idx], qz[idx]
        psi = torch.atan2(dy, dx)
        ch, sh = torch.cos(0.5 * psi), torch.sin(0.5 * psi)
        # q_rel = (cos ψ/2, 0, 0, -sin ψ/2) ⊗ q_we
        q_rel = torch.stack((ch * w + sh * qz, ch * qx + sh * qy, ch * qy - sh * qx, ch * qz - sh * w), -1)
        phi = psi - (th + self._beta)
        s = self.map.lookup(r, dz, phi, q_rel)  # 0 wherever keep is False
        if idx is None:
            return s
        out = torch.zeros(keep.shape, dtype=torch.float32)
        out[idx] = s
        return out

    def _ee_tensors(self, T: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(reference point c (K, 3) in the world, quaternion (K, 4) up to sign/scale) of EE poses."""
        Tt = torch.from_numpy(np.array(T, dtype=np.float64))
        R = Tt[:, :3, :3]
        return self.map.spec.ref_point(R, Tt[:, :3, 3]), quat_from_matrix_unnormalized(R)

    def score(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        if len(T) > 1 and T.strides[0] == 0:  # one EE pose broadcast over many bases
            T = T[:1]
        p, q = self._ee_tensors(T)
        bt = torch.from_numpy(np.ascontiguousarray(b))
        return self._score_t(p, q, bt[:, 0], bt[:, 1], bt[:, 2]).double().numpy()

    def score_grouped(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        """Scores (K, L) of K EE poses (K, 4, 4), each against its own L base poses (K, L, 3): the MPC's
        per-step centroid lattices in one lookup (about 5x faster than K calls of `score`)."""
        T = np.asarray(T_world_ee, dtype=np.float64)
        b = np.asarray(base_xy_yaw, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or b.ndim != 3 or b.shape[0] != len(T) or b.shape[2] != 3:
            raise IrmError(
                f"expected T_world_ee (K, 4, 4) and base_xy_yaw (K, L, 3), got {T.shape} and {b.shape}"
            )
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(b))):
            raise IrmError("EE and base poses must be finite (got NaN or inf)")
        p, q = self._ee_tensors(T)
        bt = torch.from_numpy(np.ascontiguousarray(b))
        s = self._score_t(p[:, None, :], q[:, None, :], bt[..., 0], bt[..., 1], bt[..., 2])
        return s.double().numpy().reshape(b.shape[:2])

    def score_and_grad(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        if len(T) > 1 and T.strides[0] == 0:
            T = T[:1]
        p, q = self._ee_tensors(T)
        K = len(b)
        # the pairs and their stencil (module docstring), in one lookup
        offsets = gradient_stencil(self.grad_step)
        M = len(offsets)
        bases = (b[None, :, :] + offsets[:, None, :]).reshape(-1, 3)  # (M K, 3)
        if len(p) > 1:
            p, q = p.repeat(M, 1), q.repeat(M, 1)
        bt = torch.from_numpy(bases)
        s = self._score_t(p, q, bt[:, 0], bt[:, 1], bt[:, 2]).double().numpy().reshape(M, K).T  # (K, M)
        return s[:, 0].copy(), gradient_from_stencil(s, self.grad_step)

    def slice(self, T_world_ee: np.ndarray, grid: BaseGrid) -> np.ndarray:
        """Scores (nx, ny, nyaw) over the base lattice for one EE pose (4, 4); warns when all zero."""
        T, _ = check_pairs(np.asarray(T_world_ee, dtype=np.float64).reshape(4, 4), np.zeros(3))
        p, q = self._ee_tensors(T)
        x = torch.from_numpy(grid.x)[:, None, None]  # the lattice by broadcasting: (nx, ny, nyaw)
        y = torch.from_numpy(grid.y)[None, :, None]
        th = torch.from_numpy(grid.yaw)[None, None, :]
        out = self._score_t(p, q, x, y, th).double().numpy().reshape(grid.nx, grid.ny, grid.nyaw)
        if not out.any():
            warnings.warn(
                f"EE position {np.round(T[0, :3, 3], 3).tolist()} m is out of reach from every base pose "
                f"of the lattice (x {grid.x[0]:.2f}..{grid.x[-1]:.2f}, y {grid.y[0]:.2f}..{grid.y[-1]:.2f} m):"
                " the map is all zeros",
                UnreachableWarning,
                stacklevel=2,
            )
        return out


def ik_check_cells(
    grid_map: GridMap,
    robot: Robot | None = None,
    n_seeds: int = 8,
    seed: int = 0,
    progress: bool = True,
    tol_pos_m: float = 0.01,
    tol_rot_rad: float = 0.05,
) -> tuple[GridMap, dict]:
    """The optional IK pass: keep the occupied cells whose centre pose IK reaches, drop the others.

    Each cell's centre is tried at its best-scoring azimuth (joint 1 makes the others equivalent, up to its
    limits) with damped-least-squares IK from `n_seeds` seeds (irm_model.ik). Returns the new map and
    {"checked", "kept", "removed", "seconds"}; the map's meta records the pass.
    """
    from irm_model.ik import IkConfig, IkSolver

    robot = robot or load_robot()
    t = time.perf_counter()
    k = np.argmax(grid_map.score, axis=1)  # (N,) best azimuth bin per cell
    T = grid_map.voxel_poses(np.arange(len(grid_map.cells)), k)
    solver = IkSolver(robot, IkConfig(n_seeds=n_seeds, tol_pos_m=tol_pos_m, tol_rot_rad=tol_rot_rad))
    ok = solver.solve(T, seed=seed, progress=progress).success
    stats = {
        "checked": int(len(ok)),
        "kept": int(ok.sum()),
        "removed": int((~ok).sum()),
        "seconds": time.perf_counter() - t,
        "n_seeds": n_seeds,
        "tol_pos_m": tol_pos_m,
        "tol_rot_rad": tol_rot_rad,
    }
    meta = dict(grid_map.meta, ik_check=stats)
    checked = GridMap(
        grid_map.spec,
        grid_map.robot_hash,
        grid_map.cells[ok],
        grid_map.score[ok],
        grid_map.count[ok],
        grid_map.manip_max,
        grid_map.extent[ok],
        meta,
    )
    return checked, stats
