"""Training data for the learned IRM, drawn from a voxel map (irm_model/grid.py GridMap).

A voxel is an (r, z, R_rel) cell × an azimuth bin (irm_model/voxel.py); its centre is an EE pose in the
arm-base frame (`voxel_centre_poses`). Every example is an EE pose labelled by the map itself
(`GridMap.score_armbase`: the grid backend's own lookup, sub-cell extent included), so the net learns the
function the grid backend computes. Kinds of examples (`KIND_NAMES`):

* `voxel`: centres of reachable voxels (score > 0 in the map), drawn uniformly;
* `near`: poses jittered about those centres by up to half a cell in position and half an orientation
  bin in rotation (what a query between voxel centres sees);
* `boundary`: centres of unreachable voxels next to reachable ones: an occupied cell's azimuths outside
  joint 1's reach, and the empty neighbours of occupied cells (±1 bin in r, in z and along each of the
  three orientation axes of the cube map);
* `boundary_near`: poses jittered by up to a cell / an orientation bin about the reachable voxels of
  boundary cells (occupied cells with an empty neighbour), where the map's sub-cell extent decides;
* `far`: centres of empty cells drawn uniformly over the lattice;
* `outside`: poses beyond the lattice (up to `outside_margin` of its radius), any orientation.

Split: train / validation / test by a seeded permutation of *groups*: a voxel's centre and the poses
jittered from it form one group, so a held-out voxel was never seen, nor anything drawn around it. The
"held-out voxels" of the acceptance figures are the test split's voxel centres (kinds voxel, boundary,
far); the jittered kinds are reported apart.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from irm_model.errors import IrmError
from irm_model.voxel import VoxelSpec, matrix_from_quat, voxel_centre_poses

VOXEL, NEAR, BOUNDARY, BOUNDARY_NEAR, FAR, OUTSIDE = range(6)
KIND_NAMES = ("voxel", "near", "boundary", "boundary_near", "far", "outside")
CENTRE_KINDS = (VOXEL, BOUNDARY, FAR)


class VoxelMap(Protocol):
    """What the dataset needs of a map (irm_model.grid.GridMap)."""

    spec: VoxelSpec
    cells: np.ndarray  # (N,) int64 occupied cells, ascending
    score: np.ndarray  # (N, azimuth_bins) in [0, 1]; 0 = unreachable at that azimuth

    def score_armbase(self, T_armbase_ee: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class DatasetConfig:
    """How many examples of each kind (capped by what the map has), and the split."""

    n_voxel: int = 400_000
    n_near: int = 250_000
    n_boundary: int = 250_000
    n_boundary_near: int = 300_000
    n_far: int = 100_000
    n_outside: int = 40_000
    outside_margin: float = 1.0  # how far beyond the lattice, as a fraction of its radius
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        counts = (
            self.n_voxel,
            self.n_near,
            self.n_boundary,
            self.n_boundary_near,
            self.n_far,
            self.n_outside,
        )
        if min(counts) < 0:
            raise IrmError(f"example counts must be >= 0, got {self}")
        if not (
            0 < self.val_fraction and 0 < self.test_fraction and self.val_fraction + self.test_fraction < 1
        ):
            raise IrmError(
                f"val_fraction and test_fraction must be > 0 with sum < 1, got {self.val_fraction}, "
                f"{self.test_fraction}"
            )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class VoxelSamples:
    """EE poses in the arm-base frame with the map's labels; `group` = source voxel (cell · nphi + k)."""

    R_armbase_ee: np.ndarray  # (M, 3, 3) float32
    p_armbase_ee_m: np.ndarray  # (M, 3) float32
    reachable: np.ndarray  # (M,) bool: the map's score > 0
    score: np.ndarray  # (M,) float32, the map's score
    kind: np.ndarray  # (M,) int8, index into KIND_NAMES
    group: np.ndarray  # (M,) int64; < 0 for poses outside the lattice (each its own group)

    def __len__(self) -> int:
        return len(self.score)

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return (self.R_armbase_ee, self.p_armbase_ee_m, self.reachable, self.score, self.kind, self.group)

    def subset(self, idx: np.ndarray) -> VoxelSamples:
        return VoxelSamples(*(a[idx] for a in self._arrays()))

    def centres(self) -> VoxelSamples:
        """The examples at voxel centres (the "held-out voxels")."""
        return self.subset(np.isin(self.kind, CENTRE_KINDS))

    @staticmethod
    def concat(parts: list[VoxelSamples]) -> VoxelSamples:
        return VoxelSamples(
            *(np.concatenate(cols) for cols in zip(*(p._arrays() for p in parts), strict=True))
        )

    def counts(self) -> dict[str, dict[str, int]]:
        """Per kind: examples and how many the map calls reachable."""
        out = {}
        for i, name in enumerate(KIND_NAMES):
            m = self.kind == i
            if m.any():
                out[name] = {"n": int(m.sum()), "reachable": int(self.reachable[m].sum())}
        return out


@dataclass
class VoxelDataset:
    train: VoxelSamples
    val: VoxelSamples
    test: VoxelSamples
    spec: VoxelSpec
    config: DatasetConfig

    def summary(self) -> dict:
        return {
            "train": self.train.counts(),
            "val": self.val.counts(),
            "test": self.test.counts(),
            "config": self.config.to_dict(),
        }


def _is_occupied(cells_sorted: np.ndarray, query: np.ndarray) -> np.ndarray:
    if len(cells_sorted) == 0:
        return np.zeros(len(query), dtype=bool)
    pos = np.clip(np.searchsorted(cells_sorted, query), 0, len(cells_sorted) - 1)
    return cells_sorted[pos] == query


def neighbour_cells(spec: VoxelSpec, cells: np.ndarray) -> np.ndarray:
    """(M, 10) neighbours of cells: ±1 in r, z and each orientation axis (within a cube face); -1 = none."""
    n, no = spec.orientation_bins_per_axis, spec.n_orientations
    io = cells % no
    iz = (cells // no) % spec.nz
    ir = cells // (no * spec.nz)
    face, b = io // n**3, np.stack((io // n**2 % n, io // n % n, io % n), axis=1)
    out = []
    for d in (-1, 1):
        jr, jz = ir + d, iz + d
        out.append(np.where((jr >= 0) & (jr < spec.nr), (jr * spec.nz + iz) * no + io, -1))
        out.append(np.where((jz >= 0) & (jz < spec.nz), (ir * spec.nz + jz) * no + io, -1))
        for axis in range(3):
            bb = b.copy()
            bb[:, axis] += d
            ok = (bb[:, axis] >= 0) & (bb[:, axis] < n)
            jo = ((face * n + bb[:, 0]) * n + bb[:, 1]) * n + bb[:, 2]
            out.append(np.where(ok, (ir * spec.nz + iz) * no + jo, -1))
    return np.stack(out, axis=1)


def _axis_angle_matrices(rng: np.random.Generator, m: int, max_angle_rad: float) -> np.ndarray:
    """Rotations (m, 3, 3) about uniform random axes by angles uniform in [0, max_angle_rad]."""
    axis = rng.normal(size=(m, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    half = 0.5 * rng.uniform(0.0, max_angle_rad, m)
    return matrix_from_quat(np.concatenate((np.cos(half)[:, None], np.sin(half)[:, None] * axis), axis=1))


def _random_rotations(rng: np.random.Generator, m: int) -> np.ndarray:
    q = rng.normal(size=(m, 4))
    return matrix_from_quat(q / np.linalg.norm(q, axis=1, keepdims=True))


def _jitter(
    spec: VoxelSpec, rng: np.random.Generator, R: np.ndarray, p: np.ndarray, cells: float, bins: float
) -> tuple[np.ndarray, np.ndarray]:
    """Move the reference point by up to `cells` cells per axis and turn R by up to `bins` orientation
    bins (half-widths: 0.5 stays about within the voxel); returns the new (R, p)."""
    v = np.asarray(spec.ref_point_ee_m)
    c = p + R @ v
    c = c + rng.uniform(-cells, cells, size=c.shape) * spec.position_res_m
    R2 = R @ _axis_angle_matrices(rng, len(R), bins * spec.angle_res_rad)
    return R2, c - R2 @ v


def _pick(rng: np.random.Generator, n_have: int, n_want: int) -> np.ndarray:
    return rng.choice(n_have, size=min(n_have, n_want), replace=False) if n_have else np.zeros(0, np.int64)


def _labelled(grid: VoxelMap, R: np.ndarray, p: np.ndarray, kind: int, group: np.ndarray) -> VoxelSamples:
    T = np.zeros((len(p), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
    score = grid.score_armbase(T) if len(p) else np.zeros(0)
    return VoxelSamples(
        R.astype(np.float32),
        p.astype(np.float32),
        score > 0,
        score.astype(np.float32),
        np.full(len(p), kind, dtype=np.int8),
        np.asarray(group, dtype=np.int64),
    )


def draw_examples(grid: VoxelMap, config: DatasetConfig) -> VoxelSamples:
    """All examples of every kind (unsplit), seeded by `config.seed`."""
    spec = grid.spec
    cells = np.asarray(grid.cells, dtype=np.int64)
    score = np.asarray(grid.score, dtype=np.float32)
    nphi = spec.azimuth_bins
    if score.shape != (len(cells), nphi):
        raise IrmError(f"map score has shape {score.shape}, want ({len(cells)}, {nphi}) for its spec")
    if len(cells) == 0:
        raise IrmError("the map has no reachable voxel: build it with more samples")
    rng = np.random.default_rng(config.seed)
    parts = []

    def centres(cell: np.ndarray, k: np.ndarray, kind: int) -> VoxelSamples:
        R, p = voxel_centre_poses(spec, cell, k)
        return _labelled(grid, R, p, kind, cell * nphi + k)

    # reachable voxels: their centres, and poses jittered about them (same group as their voxel)
    flat_pos = np.flatnonzero(score.ravel() > 0)
    n_src = max(config.n_voxel, config.n_near)
    src = flat_pos[_pick(rng, len(flat_pos), n_src)]
    src_cell, src_k = cells[src // nphi], src % nphi
    R0, p0 = voxel_centre_poses(spec, src_cell, src_k)
    group0 = src_cell * nphi + src_k
    n = min(config.n_voxel, len(src))
    parts.append(_labelled(grid, R0[:n], p0[:n], VOXEL, group0[:n]))
    sel = _pick(rng, len(src), config.n_near)
    R, p = _jitter(spec, rng, R0[sel], p0[sel], 0.5, 0.5)
    parts.append(_labelled(grid, R, p, NEAR, group0[sel]))

    # the boundary: occupied cells with an empty neighbour (their reachable voxels, jittered by up to a
    # cell / an orientation bin: where the map's sub-cell extent decides), and the empty neighbours
    nb_all = neighbour_cells(spec, cells)  # (N, 10)
    empty = (nb_all >= 0) & ~_is_occupied(cells, nb_all.ravel()).reshape(nb_all.shape)
    edge_rows = np.flatnonzero(empty.any(axis=1))
    edge_flat = (edge_rows[:, None] * nphi + np.arange(nphi)).ravel()
    edge_flat = edge_flat[score.ravel()[edge_flat] > 0]
    sel = edge_flat[_pick(rng, len(edge_flat), config.n_boundary_near)]
    R, p = voxel_centre_poses(spec, cells[sel // nphi], sel % nphi)
    R, p = _jitter(spec, rng, R, p, 1.0, 1.0)
    parts.append(_labelled(grid, R, p, BOUNDARY_NEAR, cells[sel // nphi] * nphi + sel % nphi))
    flat_az = np.flatnonzero(score.ravel() == 0)
    nb = np.unique(nb_all[empty])
    n_az = min(len(flat_az), config.n_boundary // 4 if len(nb) else config.n_boundary)
    sel = flat_az[_pick(rng, len(flat_az), n_az)]
    parts.append(centres(cells[sel // nphi], sel % nphi, BOUNDARY))
    sel = nb[_pick(rng, len(nb), config.n_boundary - n_az)]
    parts.append(centres(sel, rng.integers(0, nphi, len(sel)), BOUNDARY))

    # far: empty cells of the lattice, and poses outside it
    cand = np.unique(rng.integers(0, spec.n_cells, size=2 * config.n_far + 16))
    cand = cand[~_is_occupied(cells, cand)]
    sel = cand[_pick(rng, len(cand), config.n_far)]
    parts.append(centres(sel, rng.integers(0, nphi, len(sel)), FAR))
    if config.n_outside > 0:
        parts.append(_outside(grid, rng, config.n_outside, config.outside_margin))
    return VoxelSamples.concat(parts)


def _outside(grid: VoxelMap, rng: np.random.Generator, m: int, margin: float) -> VoxelSamples:
    """Poses whose reference point lies beyond the lattice (radius or height), any orientation."""
    spec = grid.spec
    pad = margin * spec.r_max_m
    beyond_z = rng.random(m) < 0.5
    z_end = np.where(
        rng.random(m) < 0.5, spec.z_min_m - rng.uniform(0, pad, m), spec.z_max_m + rng.uniform(0, pad, m)
    )
    r = np.where(beyond_z, spec.r_max_m * np.sqrt(rng.random(m)), spec.r_max_m + rng.uniform(0, pad, m))
    z = np.where(beyond_z, z_end, rng.uniform(spec.z_min_m - pad, spec.z_max_m + pad, m))
    phi = rng.uniform(-math.pi, math.pi, m)
    c = np.stack((r * np.cos(phi), r * np.sin(phi), z), axis=1)
    if spec.has_axis_offset:  # the lattice is about joint 1's axis (the Tiago's is off the arm base's z)
        c = c + spec.axis_point()
    R = _random_rotations(rng, m)
    p = c - R @ np.asarray(spec.ref_point_ee_m)
    return _labelled(grid, R, p, OUTSIDE, -1 - np.arange(m))


def make_dataset(grid: VoxelMap, config: DatasetConfig | None = None) -> VoxelDataset:
    """Draw the examples and split them train / validation / test by a seeded permutation of groups."""
    config = config or DatasetConfig()
    allx = draw_examples(grid, config)
    # one centre per voxel (a boundary cell may also have been drawn as a far one): keep the first
    is_centre = np.isin(allx.kind, CENTRE_KINDS)
    idx_c = np.flatnonzero(is_centre)
    _, first = np.unique(allx.group[idx_c], return_index=True)
    allx = allx.subset(np.sort(np.concatenate((idx_c[first], np.flatnonzero(~is_centre)))))
    groups, inverse = np.unique(allx.group, return_inverse=True)
    rng = np.random.default_rng(config.seed + 1)
    rank = np.empty(len(groups), dtype=np.int64)
    rank[rng.permutation(len(groups))] = np.arange(len(groups))
    u = rank[inverse] / max(len(groups), 1)  # each group's place in [0, 1)
    test = u < config.test_fraction
    val = (u >= config.test_fraction) & (u < config.test_fraction + config.val_fraction)
    train = ~(test | val)
    if min(test.sum(), val.sum(), train.sum()) < 1:
        raise IrmError(f"too few examples ({len(allx)}) to split into train / val / test")
    return VoxelDataset(
        allx.subset(np.flatnonzero(train)),
        allx.subset(np.flatnonzero(val)),
        allx.subset(np.flatnonzero(test)),
        grid.spec,
        config,
    )
