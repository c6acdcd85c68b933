"""The grid backend's lookup of (EE pose, base pose) pairs as one compiled loop (numba), for the MPC's
per-tick queries: a few thousand pairs, where torch's per-op overhead (~60 small ops) cost more than the
arithmetic.

Each pair goes through the same float64 operations as `GridBackend._score_t` and `GridMap.lookup` (torch),
in the same order, with two exceptions that only move values by an ulp (libm here, SLEEF in torch): the
transcendental functions, and the orientation bin, which compares the cube-map ratios u with the
thresholds of `orientation_thresholds` instead of evaluating floor((atan(u) + π/4) · 2n/π) (the same
bins as that formula with libm's atan, without the three atans per pair); and (cos ψ/2, sin ψ/2) is taken
up to scale from (dx, dy) (the bin needs q_rel up to scale). The scores are the map's values, so the two
agree exactly except where a pose lies within an ulp of a bin or extent boundary: never in the recorded
runs (1.6 million MPC pairs), but on purpose-built lattices, e.g. an EE exactly tool down and base poses
exactly diagonal to it (|dx| = |dy|), whose q_rel ratio is tan(π/8), a bin boundary, up to rounding.
"""

# ruff: noqa: ANN001, ANN201 - numba kernels: their types are those of the arguments of each call

from __future__ import annotations

import math

import numba
import numpy as np

_QUARTER_PI = math.pi / 4  # as irm_model.voxel


def orientation_thresholds(n: int) -> tuple[float, ...]:
    """The smallest u in [-1, 1] of each cube-map bin b = 1..n-1 under voxel.orientation_bin's
    floor((atan(u) + π/4) · 2n/π) (math.atan: libm's), so that the bin of u is the number of thresholds
    ≤ u (that formula is non-decreasing in u; found by bisection over doubles). A tuple: the kernel's
    loop over it is unrolled (over an array it cost as much as the rest of the lookup); (inf,) for n = 1."""
    scale = 2 * n / math.pi

    def bin_of(u: float) -> int:
        return min(max(math.floor((math.atan(u) + _QUARTER_PI) * scale), 0), n - 1)

    out = []
    for b in range(1, n):
        lo, hi = -1.0, 1.0  # bin_of(lo) < b <= bin_of(hi)
        while True:
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):  # adjacent doubles
                break
            if bin_of(mid) >= b:
                hi = mid
            else:
                lo = mid
        out.append(hi)
    return tuple(out) if out else (math.inf,)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _bin_of(u, u_thr):
    """The cube-map bin of a ratio u: the number of thresholds ≤ u (orientation_thresholds)."""
    b = 0
    for t in u_thr:
        b += u >= t
    return b


@numba.njit(cache=True, inline="always", error_model="numpy")
def _pair_cell(px, py, dz, qw, qx, qy, qz, x, y, c, s, t_ba, grid, u_thr, rz_padded):  # fmt: skip
    """(cell, wr, wz, dx, dy) of one pair: its (r, z, R_rel) cell (-1: an unoccupied (r, z) column, which
    scores 0 everywhere), its position within the cell's (r, z) (float32, as GridMap.lookup compares
    it) and the EE's offset from the arm base. EE reference point (px, py; dz its height above the arm
    base), EE quaternion (qw, qx, qy, qz) up to sign and scale, base position (x, y) with c, s = cos θ,
    sin θ of its yaw θ."""
    res, z_min, nr, nz, n_orient, n, az_bins, inv_2pi, two_pi, inv_az_res = grid
    tx, ty = t_ba[0], t_ba[1]
    dx = px - (x + (c * tx - s * ty))
    dy = py - (y + (s * tx + c * ty))
    r = math.sqrt(dx * dx + dy * dy)
    # the (r, z) column: an unoccupied one scores 0 at every orientation and azimuth (GridMap.rz_occupied)
    fr = r / res
    fz = (dz - z_min) / res
    ir = math.floor(fr)
    iz = math.floor(fz)
    jr = min(max(ir, -1.0), float(nr)) + 1.0
    jz = min(max(iz, -1.0), float(nz)) + 1.0
    if not rz_padded[int(jr) * (nz + 2) + int(jz)]:
        return -1, np.float32(0.0), np.float32(0.0), dx, dy
    # (cos ψ/2, sin ψ/2), ψ = atan2(dy, dx), up to a factor (the bin needs q_rel up to sign and scale):
    # 2r cos ψ/2 times it is (r + dx, dy), 2r sin ψ/2 times it (dy, r - dx), each far from 0 on its side
    if r == 0.0:  # the EE on joint 1's axis: ψ = atan2(±0, ±0), as torch takes it
        psi = math.atan2(dy, dx)
        ch, sh = math.cos(0.5 * psi), math.sin(0.5 * psi)
    elif dx >= 0.0:
        ch, sh = r + dx, dy
    else:
        ch, sh = dy, r - dx
    # q_rel = (cos ψ/2, 0, 0, -sin ψ/2) ⊗ q_we
    q0 = ch * qw + sh * qz
    q1 = ch * qx + sh * qy
    q2 = ch * qy - sh * qx
    q3 = ch * qz - sh * qw
    # voxel.orientation_bin: the face of the first largest |component|, the other three over it
    a0, a1, a2, a3 = abs(q0), abs(q1), abs(q2), abs(q3)
    face = 0
    if a1 > a0:
        face = 1
        a0 = a1
    if a2 > a0:
        face = 2
        a0 = a2
    if a3 > a0:
        face = 3
    if face == 0:
        u0, u1, u2 = q1 / q0, q2 / q0, q3 / q0
    elif face == 1:
        u0, u1, u2 = q2 / q1, q3 / q1, q0 / q1
    elif face == 2:
        u0, u1, u2 = q3 / q2, q0 / q2, q1 / q2
    else:
        u0, u1, u2 = q0 / q3, q1 / q3, q2 / q3
    io = ((face * n + _bin_of(u0, u_thr)) * n + _bin_of(u1, u_thr)) * n + _bin_of(u2, u_thr)
    # the cell (inside the lattice: its column is occupied) and the position within it
    cell = (int(ir) * nz + int(iz)) * n_orient + io
    return cell, np.float32(fr - ir), np.float32(fz - iz), dx, dy


@numba.njit(cache=True, inline="always", error_model="numpy")
def _pair_index(row, wr, wz, dx, dy, th_beta, grid, bounds):
    """The pair's index into the map's flat scores (row · azimuth_bins + azimuth bin), -1 outside its
    cell's (r, z) extent; th_beta = θ + β, the arm base's yaw."""
    res, z_min, nr, nz, n_orient, n, az_bins, inv_2pi, two_pi, inv_az_res = grid
    if not (wr >= bounds[row, 0] and wr <= bounds[row, 1] and wz >= bounds[row, 2] and wz <= bounds[row, 3]):
        return -1
    # voxel.azimuth_bin of φ = ψ - (θ + β)
    phi = math.atan2(dy, dx) - th_beta
    turns = math.floor((phi + math.pi) * inv_2pi)
    wrapped = phi - two_pi * turns
    k = min(max(int(math.floor((wrapped + math.pi) * inv_az_res)), 0), az_bins - 1)
    return row * az_bins + k


@numba.njit(cache=True, error_model="numpy")
def _lookup(cells, wr, wz, dx, dy, th_beta, grid, row_of_cell, bounds, score_flat, out):
    """Scores of the pairs of `_pair_cell` (flat arrays) into out. In passes, each of whose memory reads
    (the map's cell rows, extents, scores: ~200 MB, read at random) does not wait on a branch: the loads
    of many pairs are in flight at once (about 30 % less time than one pass per pair)."""
    n = len(cells)
    rows = np.empty(n, np.int64)
    for m in range(n):
        rows[m] = row_of_cell[cells[m]] if cells[m] >= 0 else -1
    for m in range(n):
        if rows[m] >= 0:
            rows[m] = _pair_index(rows[m], wr[m], wz[m], dx[m], dy[m], th_beta[m], grid, bounds)
    for m in range(n):
        out[m] = score_flat[rows[m]] if rows[m] >= 0 else 0.0


@numba.njit(cache=True, error_model="numpy")
def score_grouped_kernel(p_we, q_we, bases, t_ba, beta, tables):
    """Scores (K, L) float64 of K EE poses (reference points p_we (K, 3), quaternions q_we (K, 4)), each
    against its own L base poses bases (K, L, 3); `tables` as GridBackend._kernel_tables."""
    grid, u_thr, rz_padded, row_of_cell, bounds, score_flat = tables
    K, L = bases.shape[0], bases.shape[1]
    n = K * L
    cells, dxs, dys, thb = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n)
    wr, wz = np.empty(n, np.float32), np.empty(n, np.float32)
    tz = t_ba[2]
    for i in range(K):
        px, py, dz = p_we[i, 0], p_we[i, 1], p_we[i, 2] - tz
        qw, qx, qy, qz = q_we[i, 0], q_we[i, 1], q_we[i, 2], q_we[i, 3]
        for j in range(L):
            m = i * L + j
            th = bases[i, j, 2]
            thb[m] = th + beta
            cells[m], wr[m], wz[m], dxs[m], dys[m] = _pair_cell(
                px, py, dz, qw, qx, qy, qz, bases[i, j, 0], bases[i, j, 1], math.cos(th), math.sin(th), t_ba,
                grid, u_thr, rz_padded,
            )  # fmt: skip
    out = np.zeros(n)
    _lookup(cells, wr, wz, dxs, dys, thb, grid, row_of_cell, bounds, score_flat, out)
    return out.reshape(K, L)


@numba.njit(cache=True, error_model="numpy")
def score_offsets_kernel(p_we, q_we, base, offsets, yaw_of_offset, yaw_offsets, t_ba, beta, tables):
    """Scores (K, L) float64 of K EE poses against the base poses base[i] + offsets[j] (base (K, 3),
    offsets (L, 3)); offsets[j, 2] == yaw_offsets[yaw_of_offset[j]], so the trigonometry is done once per
    step and distinct yaw offset."""
    grid, u_thr, rz_padded, row_of_cell, bounds, score_flat = tables
    K, L, U = base.shape[0], offsets.shape[0], yaw_offsets.shape[0]
    n = K * L
    cells, dxs, dys, thb = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n)
    wr, wz = np.empty(n, np.float32), np.empty(n, np.float32)
    tz = t_ba[2]
    trig = np.empty((U, 3))  # per distinct yaw: cos θ, sin θ, θ + β
    for i in range(K):
        px, py, dz = p_we[i, 0], p_we[i, 1], p_we[i, 2] - tz
        qw, qx, qy, qz = q_we[i, 0], q_we[i, 1], q_we[i, 2], q_we[i, 3]
        for u in range(U):
            th = base[i, 2] + yaw_offsets[u]
            trig[u, 0], trig[u, 1], trig[u, 2] = math.cos(th), math.sin(th), th + beta
        for j in range(L):
            m = i * L + j
            u = yaw_of_offset[j]
            thb[m] = trig[u, 2]
            cells[m], wr[m], wz[m], dxs[m], dys[m] = _pair_cell(
                px, py, dz, qw, qx, qy, qz, base[i, 0] + offsets[j, 0], base[i, 1] + offsets[j, 1], trig[u, 0],
                trig[u, 1], t_ba, grid, u_thr, rz_padded,
            )  # fmt: skip
    out = np.zeros(n)
    _lookup(cells, wr, wz, dxs, dys, thb, grid, row_of_cell, bounds, score_flat, out)
    return out.reshape(K, L)


@numba.njit(cache=True, error_model="numpy")
def ee_reference_kernel(T_world_ee, ref_point_ee):
    """(reference points c = p + R v (K, 3), quaternions (K, 4) up to sign and scale) of EE poses
    (K, 4, 4): voxel.VoxelSpec.ref_point and voxel.quat_from_matrix_unnormalized (Shepperd's rows)."""
    K = T_world_ee.shape[0]
    p = np.empty((K, 3))
    q = np.empty((K, 4))
    v0, v1, v2 = ref_point_ee[0], ref_point_ee[1], ref_point_ee[2]
    for i in range(K):
        R = T_world_ee[i]
        for a in range(3):
            p[i, a] = R[a, 3] + (R[a, 0] * v0 + R[a, 1] * v1 + R[a, 2] * v2)
        m00, m01, m02 = R[0, 0], R[0, 1], R[0, 2]
        m10, m11, m12 = R[1, 0], R[1, 1], R[1, 2]
        m20, m21, m22 = R[2, 0], R[2, 1], R[2, 2]
        t0 = 1 + m00 + m11 + m22
        t1 = 1 + m00 - m11 - m22
        t2 = 1 - m00 + m11 - m22
        t3 = 1 - m00 - m11 + m22
        a, b, c = m21 - m12, m02 - m20, m10 - m01
        d, e, f = m01 + m10, m02 + m20, m12 + m21
        k, big = 0, t0
        if t1 > big:
            k, big = 1, t1
        if t2 > big:
            k, big = 2, t2
        if t3 > big:
            k = 3
        if k == 0:
            q[i, 0], q[i, 1], q[i, 2], q[i, 3] = t0, a, b, c
        elif k == 1:
            q[i, 0], q[i, 1], q[i, 2], q[i, 3] = a, t1, d, e
        elif k == 2:
            q[i, 0], q[i, 1], q[i, 2], q[i, 3] = b, d, t2, f
        else:
            q[i, 0], q[i, 1], q[i, 2], q[i, 3] = c, e, f, t3
    return p, q


@numba.njit(cache=True, error_model="numpy")
def on_boundary_kernel(q_we, ratios):
    """GridBackend._on_boundary: any EE quaternion (K, 4) whose (x, y) pair is its (w, z) pair turned by
    a multiple of 90° (parallel or perpendicular, to 1e-9) and scaled by one of `ratios` or its inverse
    (to 1e-9): then a ratio of q_rel's components is that constant at every azimuth."""
    for k in range(q_we.shape[0]):
        w, x, y, z = q_we[k, 0], q_we[k, 1], q_we[k, 2], q_we[k, 3]
        a, b = math.hypot(w, z), math.hypot(x, y)
        if not (a > 0 and b > 0):
            continue
        tol = 1e-9 * a * b
        if not (abs(x * z - y * w) <= tol or abs(x * w + y * z) <= tol):
            continue
        ratio = b / a
        for t in ratios:
            if abs(ratio - t) <= 1e-9 * t or abs(ratio * t - 1.0) <= 1e-9:
                return True
    return False
