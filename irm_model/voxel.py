"""The voxelization of EE poses in the arm-base frame, shared by the build (torch) and the queries.

Representation (the choice, and why). The arm's first joint turns the whole arm about a vertical axis
(the arm base's z axis on the Panda and the UR5; parallel to it, at `axis_xy_m`, on the Tiago), so the
reachable set and the manipulability are invariant under rotations about that axis (up to joint 1's
limits). Positions and azimuths below are about that axis: c is taken relative to (axis_xy_m, 0). An EE pose (p, R) in the arm-base frame is written through its reference point
c = p + R v (v = `ref_point_ee_m`, fixed in the EE frame: the last joint's origin, on its axis: link 7's on the Panda), whose
reach does not depend on the EE orientation, so an orientation bin does not blur the position boundary:

* `r = hypot(c_x, c_y)`, `z = c_z`           (cylindrical position, binned at `position_res_m`),
* `φ = atan2(c_y, c_x)`                       (azimuth, binned at 2π / `azimuth_bins`),
* `R_rel = Rz(-φ) · R`                       (the orientation seen from the vertical half-plane through
                                               c, binned by the cubed quaternion sphere, below).

A configuration q reaches (r, z, R_rel) at every azimuth φ0 + q1' with q1' in joint 1's range, where φ0 =
φ - q1 is the azimuth it would have at q1 = 0: one FK sample fills a whole arc of azimuth bins, which
makes a 1e7-sample map as dense as a plain 6-D map of ~1e9 samples. The build keeps per (cell, φ0-bin)
the sample count and the best manipulability; `finalize` turns φ0 into the reachable azimuths with a
circular window max over joint 1's range (bin centre to bin centre). Away from the edges of joint 1's
range the map is exact in φ (no discretization at all); at those edges it is resolved to 2π/azimuth_bins.
Each cell also keeps the extent of its samples in (r, z) (min and max of the position within the cell);
a query inside a cell counts only within that extent (± EXTENT_MARGIN of a cell), which resolves a
reach boundary that cuts a cell to better than the cell size.
For a ground-plane slice, R_rel depends only on the world azimuth ψ of the EE seen from the arm base
(R_rel = Rz(-ψ) R_world_ee), so a slice is one vectorized lookup (irm_model/grid.py).

Orientation bins: the unit quaternion up to sign, projected onto the face of the 4-cube of its largest
component (4 faces once q ~ -q), the three other components divided by it and binned equal-angle
(atan), `n` bins per axis: 4 n³ cells, nearly uniform on SO(3) (cell volumes within a factor 2), cell
width ≈ π / n rad of rotation angle (n = 8: 2048 cells, ≈ π/8 as Simox's default).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from irm_model.errors import IrmError
from sim.robot import Robot

_QUARTER_PI = math.pi / 4
EXTENT_MARGIN = 0.25  # of a cell: how far beyond its samples' (r, z) extent a query still counts


@dataclass(frozen=True)
class VoxelSpec:
    """The voxel lattice over (r, z, R_rel) cells × azimuth bins, in the arm-base frame (m, rad)."""

    position_res_m: float
    orientation_bins_per_axis: int
    azimuth_bins: int
    r_max_m: float
    z_min_m: float
    z_max_m: float
    q1_lower_rad: float
    q1_upper_rad: float
    ref_point_ee_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis_xy_m: tuple[float, float] = (0.0, 0.0)
    """where joint 1's (vertical) axis crosses the arm base's xy plane, in the arm-base frame"""

    def __post_init__(self) -> None:
        if not self.position_res_m > 0:
            raise IrmError(f"position resolution must be > 0 m, got {self.position_res_m}")
        if self.orientation_bins_per_axis < 1:
            raise IrmError(f"orientation bins per axis must be >= 1, got {self.orientation_bins_per_axis}")
        if self.azimuth_bins < 1:
            raise IrmError(f"azimuth bins must be >= 1, got {self.azimuth_bins}")
        if not (self.r_max_m > 0 and self.z_max_m > self.z_min_m):
            raise IrmError(f"bad workspace bounds r_max={self.r_max_m}, z=[{self.z_min_m}, {self.z_max_m}]")

    @staticmethod
    def for_robot(
        robot: Robot,
        position_res_m: float = 0.05,
        angle_res_rad: float = math.pi / 8,
        azimuth_bins: int = 64,
    ) -> VoxelSpec:
        """The lattice covering the arm's reach: a conservative bound (sum of link offsets) around joint 1.

        Joint 1's axis must be vertical (parallel to the arm base's z); it may sit off the arm base's
        origin (`axis_xy_m`) and its zero may point anywhere (that only shifts φ0 by a constant)."""
        j1 = robot.joints[0].T_parent_joint
        if not np.allclose(j1[:3, 2], [0.0, 0.0, 1.0], atol=1e-9):
            raise IrmError(
                f"the IRM's azimuth symmetry needs joint 1 ({robot.joints[0].name}) of {robot.name} to turn "
                f"about the arm base's vertical (its axis {np.round(j1[:3, 2], 6).tolist()} in "
                f"{robot.arm_base_link}, valid: [0, 0, 1])"
            )
        # the reference point: the last joint's origin (link 7's on the Panda), in the EE frame; its reach is bounded by the link offsets
        T_l7_ee = robot.T_link7_ee
        ref = -T_l7_ee[:3, :3].T @ T_l7_ee[:3, 3]
        reach = sum(float(np.linalg.norm(j.T_parent_joint[:3, 3])) for j in robot.joints[1:])
        z_shoulder = float(j1[2, 3])
        # exactly zero on the Panda and the UR5 (their joint 1 sits on the arm base's z axis)
        axis_xy = (float(j1[0, 3]), float(j1[1, 3])) if np.any(j1[:2, 3] != 0.0) else (0.0, 0.0)
        n_orient = max(1, int(round(math.pi / angle_res_rad)))
        return VoxelSpec(
            position_res_m=float(position_res_m),
            orientation_bins_per_axis=n_orient,
            azimuth_bins=int(azimuth_bins),
            r_max_m=reach,
            z_min_m=z_shoulder - reach,
            z_max_m=z_shoulder + reach,
            q1_lower_rad=float(robot.q_lower[0]),
            q1_upper_rad=float(robot.q_upper[0]),
            ref_point_ee_m=tuple(float(v) for v in ref),
            axis_xy_m=axis_xy,
        )

    # -- sizes ------------------------------------------------------------------------------------
    @property
    def nr(self) -> int:
        return int(math.ceil(self.r_max_m / self.position_res_m - 1e-9))

    @property
    def nz(self) -> int:
        return int(math.ceil((self.z_max_m - self.z_min_m) / self.position_res_m - 1e-9))

    @property
    def n_orientations(self) -> int:
        return 4 * self.orientation_bins_per_axis**3

    @property
    def n_cells(self) -> int:
        """(r, z, R_rel) cells; a voxel is a cell × an azimuth bin."""
        return self.nr * self.nz * self.n_orientations

    @property
    def n_voxels(self) -> int:
        return self.n_cells * self.azimuth_bins

    @property
    def angle_res_rad(self) -> float:
        """Nominal orientation cell width (rotation angle) at a face centre."""
        return math.pi / self.orientation_bins_per_axis

    @property
    def azimuth_res_rad(self) -> float:
        return 2 * math.pi / self.azimuth_bins

    def to_dict(self) -> dict:
        """JSON-ready fields (the reference point as a list)."""
        d = asdict(self)
        d["ref_point_ee_m"] = list(self.ref_point_ee_m)
        if self.has_axis_offset:
            d["axis_xy_m"] = list(self.axis_xy_m)
        else:  # the files of arms with joint 1 on the arm base's z axis read as before
            del d["axis_xy_m"]
        return d

    @staticmethod
    def from_dict(d: dict) -> VoxelSpec:
        d = dict(d)
        d["ref_point_ee_m"] = tuple(d.get("ref_point_ee_m", (0.0, 0.0, 0.0)))
        d["axis_xy_m"] = tuple(d.get("axis_xy_m", (0.0, 0.0)))
        return VoxelSpec(**d)

    @property
    def has_axis_offset(self) -> bool:
        """Joint 1's axis is off the arm base's z axis (the Tiago's)."""
        return self.axis_xy_m != (0.0, 0.0)

    def axis_point(self) -> np.ndarray:
        """(3,) the point (axis_xy_m, 0) of joint 1's axis in the arm-base frame: the origin of (r, z, φ)."""
        return np.array([self.axis_xy_m[0], self.axis_xy_m[1], 0.0])

    def ref_point(self, R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """The reference point c = p + R v (B, 3) of EE poses R (B, 3, 3), p (B, 3)."""
        v = torch.as_tensor(self.ref_point_ee_m, dtype=p.dtype, device=p.device)
        return p + R @ v

    # -- joint 1's arc --------------------------------------------------------------------------------
    def azimuth_offsets(self) -> tuple[int, int]:
        """Inclusive range [d_lo, d_hi] of bin offsets k - k0 whose centre distance lies in joint 1's range.

        A sample in φ0-bin k0 reaches azimuth bin k iff (k - k0)·w ∈ [q1_lower, q1_upper] (centre to
        centre, w = 2π/azimuth_bins). The full circle when the range covers it.
        """
        w = self.azimuth_res_rad
        d_lo = int(math.ceil(self.q1_lower_rad / w - 1e-9))
        d_hi = int(math.floor(self.q1_upper_rad / w + 1e-9))
        if d_hi - d_lo + 1 >= self.azimuth_bins:
            return 0, self.azimuth_bins - 1
        return d_lo, d_hi

    # -- cell centres (for IK checks and training data) -----------------------------------------------
    def cell_centres(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r_m (N,), z_m (N,), R_rel (N, 3, 3)) at the centres of flat cell indices (r, z: of c)."""
        cells = np.asarray(cells, dtype=np.int64)
        no = self.n_orientations
        io = cells % no
        iz = (cells // no) % self.nz
        ir = cells // (no * self.nz)
        r = (ir + 0.5) * self.position_res_m
        z = self.z_min_m + (iz + 0.5) * self.position_res_m
        return r, z, orientation_centres(io, self.orientation_bins_per_axis)

    def azimuth_centres(self) -> np.ndarray:
        """(azimuth_bins,) bin centres in [-π, π)."""
        return -math.pi + (np.arange(self.azimuth_bins) + 0.5) * self.azimuth_res_rad


# --------------------------------------------------------------------------------------------------
# orientation bins (torch: one implementation for the build and the queries)


def quat_from_matrix_unnormalized(R: torch.Tensor) -> torch.Tensor:
    """(B, 4) quaternions (w, x, y, z) up to sign and scale of rotation matrices (B, 3, 3), robustly.

    K = 4 q qᵀ is built from R's entries; its row with the largest diagonal entry is ∝ q (Shepperd's
    method without branches or square roots; the cube map below needs q only up to scale).
    """
    m00, m01, m02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    m10, m11, m12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    m20, m21, m22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    t0 = 1 + m00 + m11 + m22
    t1 = 1 + m00 - m11 - m22
    t2 = 1 - m00 + m11 - m22
    t3 = 1 - m00 - m11 + m22
    a, b, c = m21 - m12, m02 - m20, m10 - m01  # 4 w x, 4 w y, 4 w z
    d, e, f = m01 + m10, m02 + m20, m12 + m21  # 4 x y, 4 x z, 4 y z
    rows = torch.stack(
        (
            torch.stack((t0, a, b, c), -1),
            torch.stack((a, t1, d, e), -1),
            torch.stack((b, d, t2, f), -1),
            torch.stack((c, e, f, t3), -1),
        ),
        1,
    )  # (B, 4, 4)
    k = torch.argmax(torch.stack((t0, t1, t2, t3), -1), dim=-1)  # (B,)
    return torch.take_along_dim(rows, k[:, None, None], dim=1)[:, 0]


_OTHERS = ((1, 2, 3), (2, 3, 0), (3, 0, 1), (0, 1, 2))
_OTHERS_CPU = torch.tensor(_OTHERS)  # made once: the queries call orientation_bin on every lookup


def orientation_bin(quat: torch.Tensor, n: int) -> torch.Tensor:
    """Cube-map bin in [0, 4n³) of quaternions (B, 4) given up to sign and scale (int64)."""
    # the first largest |component| (argmax's, at about half its cost on 4 columns)
    face = torch.max(quat.abs(), dim=-1).indices  # (B,)
    table = _OTHERS_CPU if quat.device.type == "cpu" else torch.as_tensor(_OTHERS, device=quat.device)
    others = table[face]  # (B, 3)
    qf = torch.take_along_dim(quat, face[:, None], dim=1)  # (B, 1), |qf| > 0
    u = torch.take_along_dim(quat, others, dim=1) / qf  # (B, 3) in [-1, 1]
    b = torch.floor((torch.atan(u) + _QUARTER_PI) * (2 * n / math.pi)).long().clamp_(0, n - 1)
    return ((face * n + b[:, 0]) * n + b[:, 1]) * n + b[:, 2]


def orientation_centres(io: np.ndarray, n: int) -> np.ndarray:
    """Rotation matrices (N, 3, 3) at the centres of orientation bins `io` (numpy)."""
    io = np.asarray(io, dtype=np.int64)
    b2, b1, b0 = io % n, (io // n) % n, (io // n**2) % n
    face = io // n**3
    alpha = lambda b: -_QUARTER_PI + (b + 0.5) * (math.pi / (2 * n))  # noqa: E731
    q = np.zeros((len(io), 4))
    q[np.arange(len(io)), face] = 1.0
    others = np.asarray(_OTHERS)[face]
    for col, bk in enumerate((b0, b1, b2)):
        q[np.arange(len(io)), others[:, col]] = np.tan(alpha(bk))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return matrix_from_quat(q)


def voxel_centre_poses(spec: VoxelSpec, cells: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre EE poses (R_armbase_ee (M, 3, 3), p_armbase_ee (M, 3)) of voxels (cell id, azimuth bin k).

    The centre fixes the reference point c and R = Rz(φ) R_rel; the EE position is p = c - R v.
    """
    r, z, R_rel = spec.cell_centres(cells)
    phi = spec.azimuth_centres()[np.asarray(k, dtype=np.int64)]
    c, s = np.cos(phi), np.sin(phi)
    Rz = np.zeros((len(phi), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    R = Rz @ R_rel
    c_pt = np.stack((r * c, r * s, z), axis=1)
    if spec.has_axis_offset:
        c_pt = c_pt + spec.axis_point()
    return R, c_pt - R @ np.asarray(spec.ref_point_ee_m)


def matrix_from_quat(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4) (w, x, y, z)."""
    w, x, y, z = q_wxyz.T
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        1,
    )


# --------------------------------------------------------------------------------------------------
# cell and azimuth indices


def cell_index(spec: VoxelSpec, r: torch.Tensor, z: torch.Tensor, io: torch.Tensor) -> torch.Tensor:
    """Flat (r, z, R_rel) cell index, -1 where (r, z) falls outside the lattice (int64)."""
    ir = torch.floor(r / spec.position_res_m).long()
    iz = torch.floor((z - spec.z_min_m) / spec.position_res_m).long()
    return cell_index_of_bins(spec, ir, iz, io)


def cell_index_of_bins(spec: VoxelSpec, ir: torch.Tensor, iz: torch.Tensor, io: torch.Tensor) -> torch.Tensor:
    """`cell_index` from the (r, z) bins ir = floor(r / res), iz = floor((z - z_min) / res) (int64), for a
    caller that needs the floors anyway (the grid's lookup: the position within the cell)."""
    inside = (ir >= 0) & (ir < spec.nr) & (iz >= 0) & (iz < spec.nz)
    idx = (ir * spec.nz + iz) * spec.n_orientations + io
    return torch.where(inside, idx, torch.full_like(idx, -1))


def azimuth_bin(spec: VoxelSpec, phi: torch.Tensor) -> torch.Tensor:
    """Azimuth bin in [0, azimuth_bins) of angles (rad, any range); wrapped in float (int remainder is slow)."""
    turns = torch.floor((phi + math.pi) * (1.0 / (2 * math.pi)))
    wrapped = phi - (2 * math.pi) * turns  # in [-π, π)
    k = torch.floor((wrapped + math.pi) * (1.0 / spec.azimuth_res_rad)).long()
    return k.clamp_(0, spec.azimuth_bins - 1)


def relative_pose(
    spec: VoxelSpec, R_armbase_ee: torch.Tensor, p_armbase_ee: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(r, z, φ of the reference point c about joint 1's axis, R_rel = Rz(-φ) R) of EE poses (arm-base
    frame) R (B,3,3), p (B,3)."""
    c_pt = spec.ref_point(R_armbase_ee, p_armbase_ee)
    if spec.has_axis_offset:  # about joint 1's axis
        c_pt = c_pt - torch.as_tensor(spec.axis_point(), dtype=c_pt.dtype, device=c_pt.device)
    px, py = c_pt[:, 0], c_pt[:, 1]
    r = torch.hypot(px, py)
    phi = torch.atan2(py, px)
    c, s = torch.cos(phi), torch.sin(phi)
    row0 = c[:, None] * R_armbase_ee[:, 0] + s[:, None] * R_armbase_ee[:, 1]
    row1 = c[:, None] * R_armbase_ee[:, 1] - s[:, None] * R_armbase_ee[:, 0]
    R_rel = torch.stack((row0, row1, R_armbase_ee[:, 2]), 1)
    return r, c_pt[:, 2], phi, R_rel


def pose_cells(
    spec: VoxelSpec, R_armbase_ee: torch.Tensor, p_armbase_ee: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(cell index (B,) or -1, azimuth φ (B,) rad) of EE poses in the arm-base frame."""
    r, z, phi, R_rel = relative_pose(spec, R_armbase_ee, p_armbase_ee)
    io = orientation_bin(quat_from_matrix_unnormalized(R_rel), spec.orientation_bins_per_axis)
    return cell_index(spec, r, z, io), phi


def build_voxel_index(
    spec: VoxelSpec, R_armbase_ee: torch.Tensor, p_armbase_ee: torch.Tensor, q1_rad: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(core voxel index cell · azimuth_bins + k0 (B,) int64, position within the (r, z) cell (B, 2) in [0, 1]).

    k0 is the bin of φ0 = φ - q1. The lattice bounds are conservative, so every sample lands inside;
    (r, z) are clamped anyway.
    """
    r, z, phi, R_rel = relative_pose(spec, R_armbase_ee, p_armbase_ee)
    io = orientation_bin(quat_from_matrix_unnormalized(R_rel), spec.orientation_bins_per_axis)
    fr = r / spec.position_res_m
    fz = (z - spec.z_min_m) / spec.position_res_m
    ir = torch.floor(fr).long().clamp_(0, spec.nr - 1)
    iz = torch.floor(fz).long().clamp_(0, spec.nz - 1)
    cell = (ir * spec.nz + iz) * spec.n_orientations + io
    within = torch.stack(((fr - ir).clamp(0.0, 1.0), (fz - iz).clamp(0.0, 1.0)), dim=1)
    return cell * spec.azimuth_bins + azimuth_bin(spec, phi - q1_rad), within


def circular_window_max(values: np.ndarray, d_lo: int, d_hi: int) -> np.ndarray:
    """out[..., k] = max over k0 with k - k0 in [d_lo, d_hi] (mod n) of values[..., k0]; last axis n.

    Sliding-window max by doubling (a sparse table): O(n log W) per row, W = d_hi - d_lo + 1.
    """
    n = values.shape[-1]
    width = d_hi - d_lo + 1
    if width >= n:
        return np.broadcast_to(values.max(axis=-1, keepdims=True), values.shape).copy()
    # window for k: k0 in [k - d_hi, k - d_hi + width - 1]; table[p][j] = max(values[j .. j + p - 1])
    table = values
    p = 1
    while 2 * p <= width:
        table = np.maximum(table, np.roll(table, -p, axis=-1))
        p *= 2
    start = np.roll(table, d_hi, axis=-1)  # start[k] = table[k - d_hi]
    end = np.roll(table, d_hi - (width - p), axis=-1)  # table[k - d_hi + width - p]
    return np.maximum(start, end)
