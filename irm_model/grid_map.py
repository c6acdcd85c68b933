"""The built voxel map: occupied (r, z, R_rel) cells, each with a row of scores over the arm-base azimuth,
and its lookups (what the grid backend inverts and a learned backend trains on)."""

from __future__ import annotations

import time

import numpy as np
import torch

from irm_model.errors import IrmError
from irm_model.sampling import BuildResult
from irm_model.voxel import (
    EXTENT_MARGIN,
    VoxelSpec,
    azimuth_bin,
    cell_index_of_bins,
    orientation_bin,
    quat_from_matrix_unnormalized,
    relative_pose,
    voxel_centre_poses,
)


def robot_label(robot: object) -> str:
    """'HASH (NAME)' of a sim.robot.Robot, for messages that name robots ("robot model HASH (NAME)")."""
    return f"{getattr(robot, 'model_hash', '?')} ({getattr(robot, 'name', '?')})"


def map_robot_label(meta: dict, robot_hash: str | None = None) -> str:
    """'HASH (NAME)' of the robot a map file names; maps from before robot files carry only the hash."""
    return f"{robot_hash or meta.get('robot_hash')} ({meta.get('robot') or 'robot of unrecorded name'})"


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
        # the row of each cell; unoccupied cells and the last entry ("outside": voxel.cell_index's -1
        # indexes it) read the extra all-zero row N, so a lookup needs no masking
        row_of_cell = np.full(spec.n_cells + 1, len(cells), dtype=np.int64)
        row_of_cell[cells] = np.arange(len(cells))
        self._row_of_cell = torch.from_numpy(row_of_cell)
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
        # the same table with a False border: indices clamped onto it need no inside test
        padded = np.zeros((spec.nr + 2, spec.nz + 2), dtype=bool)
        padded[1:-1, 1:-1] = rz_occupied.reshape(spec.nr, spec.nz)
        self._rz_padded = torch.from_numpy(padded.reshape(-1))

    def rz_occupied(self, r_m: torch.Tensor, z_m: torch.Tensor) -> torch.Tensor:
        """Whether any cell of the (r, z) column is occupied: False means a score of 0 at every R_rel, φ."""
        spec = self.spec
        ir = torch.floor(r_m / spec.position_res_m).long()  # as voxel.cell_index, to the bit
        iz = torch.floor((z_m - spec.z_min_m) / spec.position_res_m).long()
        # outside the lattice lands on the border (False): 5 tensor ops instead of 11
        ir.clamp_(-1, spec.nr).add_(1).mul_(spec.nz + 2)
        ir += iz.clamp_(-1, spec.nz).add_(1)
        return self._rz_padded[ir]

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
        if result.robot_name:
            m["robot"] = result.robot_name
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

    def robot_label(self) -> str:
        """'HASH (NAME)': the robot model the map was built for."""
        return map_robot_label(self.meta, self.robot_hash)

    @property
    def n_occupied_voxels(self) -> int:
        return int(np.count_nonzero(self.score))

    # -- lookups -----------------------------------------------------------------------------------
    def lookup(self, r_m: torch.Tensor, z_m: torch.Tensor, phi_rad: torch.Tensor, quat_rel: torch.Tensor):  # noqa: ANN201
        """Scores (float32 tensor) at (r, z, azimuth φ, R_rel given as a quaternion up to sign/scale)."""
        spec = self.spec
        io = orientation_bin(quat_rel, spec.orientation_bins_per_axis)
        fr = r_m / spec.position_res_m
        fz = (z_m - spec.z_min_m) / spec.position_res_m
        ir, iz = torch.floor(fr), torch.floor(fz)
        cell = cell_index_of_bins(spec, ir.long(), iz.long(), io)  # voxel.cell_index, its floors shared
        row = self._row_of_cell[cell]  # cell -1 (outside) reads the last entry: the all-zero row
        fr, fz = (fr - ir).float(), (fz - iz).float()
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
