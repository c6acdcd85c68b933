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

import numba
import numpy as np
import torch

from irm_model.backend import BaseGrid, IrmBackend, check_pairs, register
from irm_model.errors import IrmError
from irm_model.grid_kernel import (
    ee_reference_kernel,
    on_boundary_kernel,
    orientation_thresholds,
    score_grouped_kernel,
    score_offsets_kernel,
)
from irm_model.grid_map import GridMap, robot_label
from irm_model.ik import IkConfig, IkSolver
from irm_model.storage import load_grid
from irm_model.voxel import orientation_bin, quat_from_matrix_unnormalized
from sim.robot import Robot, load_robot
from sim.robot.files import DEFAULT_ROBOT

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MAP_DIR = REPO_ROOT / "artifacts" / "irm"
DEFAULT_MAP_PATH = DEFAULT_MAP_DIR / "grid.npz"  # what `irmpc irm build` writes and the grid backend loads


def default_map_path(robot: Robot | None = None) -> Path:
    """Where `irmpc irm build --robot R` writes R's map: DEFAULT_MAP_PATH for the Panda-Scout (the default
    robot), artifacts/irm/grid-<name>.npz for the others, so no robot's build overwrites another's."""
    if robot is None or robot.name == DEFAULT_ROBOT:
        return DEFAULT_MAP_PATH
    return DEFAULT_MAP_DIR / f"grid-{robot.name}.npz"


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
    s = np.asarray(s)
    h = np.asarray(step, dtype=np.float64)
    if s.ndim == 2 and s.shape[1] == 1 + 6 * len(_GRAD_CORNERS) and s.dtype == np.float64 and h.shape == (3,):
        return _gradient_kernel(s, h)  # the MPC's (K, 49) each tick: compiled
    d = s[..., 1:].reshape(*np.shape(s)[:-1], len(_GRAD_CORNERS), 6)
    return ((d[..., :3] - d[..., 3:]) / (2 * h)).mean(axis=-2)


@numba.njit(cache=True)
def _gradient_kernel(s, h):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`gradient_from_stencil` of scores (K, 49), operation for operation: each corner's central
    difference over 2h, then numpy's mean over the 8 corners (summed in order from the first, over 8)."""
    K = s.shape[0]
    out = np.empty((K, 3))
    for k in range(K):
        for a in range(3):
            two_h = 2 * h[a]
            acc = (s[k, 1 + a] - s[k, 4 + a]) / two_h
            for c in range(1, 8):
                acc += (s[k, 1 + 6 * c + a] - s[k, 4 + 6 * c + a]) / two_h
            out[k, a] = acc / 8
    return out


class UnreachableWarning(UserWarning):
    """An EE pose that no base pose of the queried lattice reaches (the slice is all zeros)."""


@register("grid")
class GridBackend(IrmBackend):
    """The exact voxel map behind the IrmBackend interface (see the module docstring for the maths)."""

    name = "grid"

    def __init__(self, grid_map: GridMap, robot: Robot | None = None) -> None:
        robot = robot or load_robot()
        if grid_map.robot_hash != robot.model_hash:
            raise IrmError(
                f"map built for robot model {grid_map.robot_label()}, this robot is {robot_label(robot)}: "
                f"rebuild it with `irmpc irm build --robot {robot.name}`"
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
        if grid_map.spec.has_axis_offset:  # (r, z, φ) are about joint 1's axis (the Tiago's), not t_ba
            self._t_ba = self._t_ba + T_ba[:3, :3] @ grid_map.spec.axis_point()
        self._beta = beta
        self.grad_step = np.array(
            [grid_map.spec.position_res_m, grid_map.spec.position_res_m, 0.5 * grid_map.spec.angle_res_rad]
        )
        self._kernel_args = self._kernel_tables()
        thr = np.abs(np.asarray(orientation_thresholds(grid_map.spec.orientation_bins_per_axis)))
        self._boundary_ratios = np.concatenate(([1.0], thr[np.isfinite(thr) & (thr > 1e-12)]))
        self._yaw_cache: tuple[bytes, np.ndarray, np.ndarray] | None = None  # score_offsets' last offsets

    def _kernel_tables(self) -> tuple:
        """The map and the lattice as irm_model.grid_kernel takes them (its constants as voxel computes them)."""
        spec, m = self.map.spec, self.map
        grid = (
            float(spec.position_res_m),
            float(spec.z_min_m),
            spec.nr,
            spec.nz,
            spec.n_orientations,
            spec.orientation_bins_per_axis,
            spec.azimuth_bins,
            1.0 / (2 * math.pi),
            2 * math.pi,
            1.0 / spec.azimuth_res_rad,
        )
        tables = (
            grid,
            orientation_thresholds(spec.orientation_bins_per_axis),
            m._rz_padded.numpy(),
            m._row_of_cell.numpy().astype(np.int32),  # half the cache lines of int64
            m._bounds.numpy(),
            m._score_flat.numpy(),
        )
        return self._t_ba.astype(np.float64), float(self._beta), tables

    def _ee_reference(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`_ee_tensors` in numpy (for the kernels): reference points (K, 3), quaternions (K, 4)."""
        return ee_reference_kernel(
            np.ascontiguousarray(T), np.asarray(self.map.spec.ref_point_ee_m, np.float64)
        )

    def _on_boundary(self, q_we: np.ndarray) -> bool:
        """Whether an EE quaternion (K, 4) puts a cube-map ratio of q_rel on a bin boundary at every
        azimuth ψ: where its (x, y) pair is the (w, z) pair turned by a multiple of 90° and scaled by 1 or
        by a threshold (`orientation_thresholds`), the ratio of a (w, z) and an (x, y) component of q_rel is
        that constant (an EE turned 90° about a horizontal axis: |w| = |x|, |y| = |z|). Its bin is then
        decided by rounding, so such poses take the torch lookup, whose rounding the runs were made with."""
        return bool(on_boundary_kernel(np.ascontiguousarray(q_we, dtype=np.float64), self._boundary_ratios))

    @classmethod
    def from_file(
        cls, path: str | Path | None = None, robot: Robot | None = None, **expect: object
    ) -> GridBackend:
        """Load a map file (default `default_map_path(robot)`); `expect` as for irm_model.storage.load_grid."""
        robot = robot or load_robot()
        return cls(load_grid(path or default_map_path(robot), robot=robot, **expect), robot)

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
        # the per-pair values of the base (th) and of the EE (dz, quaternion), one (n, 6) table: one copy
        # and one gather instead of six
        per_ee = torch.cat((p_we[..., 2:] - tz, q_we), -1)  # (..., 5)
        pair = torch.cat(
            (torch.broadcast_to(th, shape)[..., None], torch.broadcast_to(per_ee, (*shape, 5))), -1
        ).reshape(-1, 6)
        # only pairs whose (r, z) column holds a cell can score > 0 (a slice: about a fifth of its poses);
        # where most do, the gathers would cost more than the lookups they save
        keep = self.map.rz_occupied(r, pair[:, 1])
        n_keep = int(keep.sum())
        if n_keep == 0:
            return torch.zeros(r.shape, dtype=torch.float32)
        idx = keep.nonzero().squeeze(1) if n_keep < 0.7 * len(r) else None
        if idx is not None:
            dx, dy, r, pair = dx[idx], dy[idx], r[idx], pair[idx]
        th, dz, w, qx, qy, qz = pair.unbind(1)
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
        p, q = self._ee_reference(T)
        if self._on_boundary(q):
            return self._score_grouped_torch(T, b)
        return score_grouped_kernel(p, q, np.ascontiguousarray(b), *self._kernel_args)

    def _score_grouped_torch(self, T: np.ndarray, b: np.ndarray) -> np.ndarray:
        """`score_grouped` by the torch lookup (EE poses whose bins rounding decides: `_on_boundary`)."""
        p, q = self._ee_tensors(T)
        bt = torch.from_numpy(np.ascontiguousarray(b))
        s = self._score_t(p[:, None, :], q[:, None, :], bt[..., 0], bt[..., 1], bt[..., 2])
        return s.double().numpy().reshape(b.shape[:2])

    def score_offsets(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray, offsets: np.ndarray
    ) -> np.ndarray:
        """Scores (K, L) of K EE poses (K, 4, 4), each against the L base poses base_xy_yaw[k] + offsets
        (base_xy_yaw (K, 3), offsets (L, 3)): `score_grouped` of those poses, with cos and sin of the
        yaws taken once per step and distinct yaw offset (a lattice has few)."""
        T = np.asarray(T_world_ee, dtype=np.float64)
        b = np.asarray(base_xy_yaw, dtype=np.float64)
        off = np.ascontiguousarray(offsets, dtype=np.float64)
        if (
            T.ndim != 3
            or T.shape[1:] != (4, 4)
            or b.shape != (len(T), 3)
            or off.ndim != 2
            or off.shape[1] != 3
        ):
            raise IrmError(
                f"expected T_world_ee (K, 4, 4), base_xy_yaw (K, 3) and offsets (L, 3), got {T.shape}, "
                f"{b.shape} and {off.shape}"
            )
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(b)) and np.all(np.isfinite(off))):
            raise IrmError("EE poses, base poses and offsets must be finite (got NaN or inf)")
        key = off.tobytes()
        cache = self._yaw_cache  # one read: the irm service's threads may replace it meanwhile
        if cache is None or cache[0] != key:
            yaws, inverse = np.unique(off[:, 2], return_inverse=True)
            cache = self._yaw_cache = (key, yaws, inverse.astype(np.int64).reshape(-1))
        _, yaws, inverse = cache
        p, q = self._ee_reference(T)
        if self._on_boundary(q):
            return self._score_grouped_torch(T, b[:, None, :] + off[None])
        return score_offsets_kernel(p, q, np.ascontiguousarray(b), off, inverse, yaws, *self._kernel_args)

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
        """Scores (nx, ny, nyaw) over the base lattice for one EE pose (4, 4); warns when all zero. The
        torch lookup: a lattice centred on the EE (the figures' IRM ratio) puts poses exactly diagonal to
        it, where a tool-down EE's bins are decided by rounding; `slice_compiled` is the fast one."""
        T, _ = check_pairs(np.asarray(T_world_ee, dtype=np.float64).reshape(4, 4), np.zeros(3))
        p, q = self._ee_tensors(T)
        x = torch.from_numpy(grid.x)[:, None, None]  # the lattice by broadcasting: (nx, ny, nyaw)
        y = torch.from_numpy(grid.y)[None, :, None]
        th = torch.from_numpy(grid.yaw)[None, None, :]
        out = self._score_t(p, q, x, y, th).double().numpy().reshape(grid.nx, grid.ny, grid.nyaw)
        self._warn_if_unreachable(out, T, grid)
        return out

    def slice_compiled(self, T_world_ee: np.ndarray, grid: BaseGrid) -> np.ndarray:
        """`slice` by the kernel (~7x faster), for maps that are shown, not measured (the IRM answer's):
        the same scores but where a pose lies within an ulp of a bin boundary (see irm_model.grid_kernel)."""
        T, _ = check_pairs(np.asarray(T_world_ee, dtype=np.float64).reshape(4, 4), np.zeros(3))
        p, q = self._ee_reference(T)
        if self._on_boundary(q):  # its bins decided by rounding everywhere: torch's
            return self.slice(T[0], grid)
        # the lattice as offsets from the origin (0 + x is x), its yaws shared
        yaw_of_pose = np.tile(np.arange(grid.nyaw, dtype=np.int64), grid.nx * grid.ny)
        out = score_offsets_kernel(
            p, q, np.zeros((1, 3)), grid.poses(), yaw_of_pose, grid.yaw, *self._kernel_args
        ).reshape(grid.nx, grid.ny, grid.nyaw)
        self._warn_if_unreachable(out, T, grid)
        return out

    @staticmethod
    def _warn_if_unreachable(out: np.ndarray, T: np.ndarray, grid: BaseGrid) -> None:
        if not out.any():
            warnings.warn(
                f"EE position {np.round(T[0, :3, 3], 3).tolist()} m is out of reach from every base pose "
                f"of the lattice (x {grid.x[0]:.2f}..{grid.x[-1]:.2f}, y {grid.y[0]:.2f}..{grid.y[-1]:.2f} m):"
                " the map is all zeros",
                UnreachableWarning,
                stacklevel=3,
            )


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


def _axis_turn(axis: int, angle_rad: float) -> np.ndarray:
    """The rotation (3, 3) by `angle_rad` about body axis `axis` (0 x, 1 y, 2 z)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    i, j = ((1, 2), (2, 0), (0, 1))[axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def erode_orientation(
    grid_map: GridMap, min_neighbours: int = 6, step_bins: float = 1.0
) -> tuple[GridMap, dict]:
    """Keep a voxel (cell, azimuth bin) reachable only where `min_neighbours` of its 6 orientation
    neighbours are reachable too; returns the new map and {"voxels", "kept", "removed", ...}.

    Why: a voxel is reachable when one sample fell in it, so where the reachable set's orientation boundary
    cuts a voxel (≈ π/n wide) a query in its unreached part is called reachable. An arm with a narrow
    wrist (the Tiago's) has a thin reachable set in orientation, most of whose voxels such a boundary cuts:
    IK reached 81-88 % of its default map's reachable poses, against the 95 % asked. The (r, z) extent
    resolves the same problem in position. A neighbour is the voxel's centre orientation turned by
    ±`step_bins` orientation bins about each of its body axes, binned again, at the same (r, z) and
    azimuth; a voxel whose neighbours are all reachable (6 of 6) lies inside the set, and one bin of its
    boundary goes. Scores of kept voxels are unchanged; cells left with no reachable azimuth are dropped.
    """
    if not 1 <= min_neighbours <= 6:
        raise IrmError(
            f"erode_orientation: min_neighbours must be 1-6 (6: all neighbours), got {min_neighbours}"
        )
    if not step_bins > 0:
        raise IrmError(f"erode_orientation: step_bins must be > 0 orientation bins, got {step_bins}")
    t = time.perf_counter()
    spec = grid_map.spec
    n_bins, n_orient = spec.orientation_bins_per_axis, spec.n_orientations
    cells = grid_map.cells
    reachable = grid_map.score > 0  # (N, K)
    # the neighbours' rows; a neighbour cell that is not in the map reads the extra all-False row N
    reachable_padded = np.concatenate((reachable, np.zeros((1, reachable.shape[1]), bool)))
    _, _, R_centre = spec.cell_centres(cells)
    rz_part = (cells // n_orient) * n_orient
    neighbours = np.zeros(reachable.shape, np.int8)
    step_rad = step_bins * math.pi / n_bins
    for axis in range(3):
        for sign in (1.0, -1.0):
            R = R_centre @ _axis_turn(axis, sign * step_rad)
            io = orientation_bin(quat_from_matrix_unnormalized(torch.from_numpy(R)), n_bins).numpy()
            neighbour = rz_part + io
            pos = np.minimum(np.searchsorted(cells, neighbour), len(cells) - 1)
            row = np.where(cells[pos] == neighbour, pos, len(cells))
            neighbours += reachable_padded[row]
    keep = reachable & (neighbours >= min_neighbours)
    alive = keep.any(axis=1)
    score = np.where(keep, grid_map.score, np.float16(0))[alive]
    stats = {
        "min_neighbours": int(min_neighbours),
        "step_bins": float(step_bins),
        "voxels": int(reachable.sum()),
        "kept": int(keep.sum()),
        "removed": int(reachable.sum() - keep.sum()),
        "cells_removed": int((~alive).sum()),
        "seconds": time.perf_counter() - t,
    }
    meta = dict(grid_map.meta, erode_orientation=stats)
    eroded = GridMap(
        spec,
        grid_map.robot_hash,
        cells[alive],
        score,
        grid_map.count[alive],
        grid_map.manip_max,
        grid_map.extent[alive],
        meta,
    )
    return eroded, stats
