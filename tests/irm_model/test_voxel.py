"""The voxelization: orientation bins over SO(3), cell centres, the azimuth window."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from irm_model.voxel import (
    VoxelSpec,
    circular_window_max,
    matrix_from_quat,
    orientation_bin,
    orientation_centres,
    pose_cells,
    quat_from_matrix_unnormalized,
    voxel_centre_poses,
)


@pytest.fixture(scope="module")
def spec(robot):
    return VoxelSpec.for_robot(robot)


def test_defaults_match_the_issue(spec):
    assert spec.position_res_m == 0.05
    assert spec.n_orientations == 2048 and math.isclose(spec.angle_res_rad, math.pi / 8)
    # the reference point is link 7's origin: 0.107 m behind the flange along its z axis
    np.testing.assert_allclose(spec.ref_point_ee_m, [0.0, 0.0, -0.107], atol=1e-12)


def test_quaternion_from_matrix_matches_scipy_up_to_sign_and_scale():
    R = Rotation.random(2000, random_state=3)
    q = quat_from_matrix_unnormalized(torch.from_numpy(R.as_matrix())).numpy()
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ref = R.as_quat(scalar_first=True)
    np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-12)


def test_rotations_by_pi_keep_their_quaternion():
    # w = 0: the case where a copysign formula loses the relative signs of x, y, z
    axes = np.random.default_rng(0).normal(size=(500, 3))
    R = Rotation.from_rotvec(math.pi * axes / np.linalg.norm(axes, axis=1, keepdims=True))
    q = quat_from_matrix_unnormalized(torch.from_numpy(R.as_matrix())).numpy()
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(q * R.as_quat(scalar_first=True), axis=1)), 1.0, atol=1e-9)


@pytest.mark.parametrize("n", [1, 4, 8])
def test_every_orientation_centre_lies_in_its_own_bin(n):
    io = np.arange(4 * n**3)
    R = orientation_centres(io, n)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    back = orientation_bin(quat_from_matrix_unnormalized(torch.from_numpy(R)), n).numpy()
    np.testing.assert_array_equal(back, io)


def test_orientation_bins_are_sign_invariant_and_nearly_uniform():
    n = 8
    q = np.random.default_rng(1).normal(size=(400_000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)  # uniform on SO(3)
    a = orientation_bin(torch.from_numpy(q), n).numpy()
    b = orientation_bin(torch.from_numpy(-3.0 * q), n).numpy()
    np.testing.assert_array_equal(a, b)
    hits = np.bincount(a, minlength=4 * n**3)
    assert hits.min() > 0
    # equal-angle cube map: cell volumes within a factor ~2 (counts ~195 per cell here)
    assert hits.max() / hits.min() < 3.0


def test_a_bin_spans_about_its_nominal_angle():
    n = 8
    R = Rotation.random(20000, random_state=5)
    io = orientation_bin(torch.from_numpy(R.as_quat(scalar_first=True)), n).numpy()
    centres = Rotation.from_matrix(orientation_centres(io, n))
    angle = (centres.inv() * R).magnitude()
    assert angle.max() < math.pi / n  # within a cell: less than the cell's nominal width from its centre


def test_voxel_centres_fall_in_their_voxels(spec):
    rng = np.random.default_rng(2)
    cells = rng.integers(0, spec.n_cells, 5000)
    k = rng.integers(0, spec.azimuth_bins, 5000)
    R, p = voxel_centre_poses(spec, cells, k)
    cell, phi = pose_cells(spec, torch.from_numpy(R), torch.from_numpy(p))
    np.testing.assert_array_equal(cell.numpy(), cells)
    k_back = np.floor((phi.numpy() + math.pi) / spec.azimuth_res_rad).astype(int) % spec.azimuth_bins
    np.testing.assert_array_equal(k_back, k)


def test_matrix_from_quat_is_scipys():
    q = Rotation.random(100, random_state=9).as_quat(scalar_first=True)
    np.testing.assert_allclose(
        matrix_from_quat(q), Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12
    )


def test_panda_joint1_arc(spec):
    d_lo, d_hi = spec.azimuth_offsets()
    w = spec.azimuth_res_rad
    assert (d_lo, d_hi) == (-29, 29)  # ±2.8973 rad in 2π/64 bins, centre to centre
    assert d_hi * w <= spec.q1_upper_rad < (d_hi + 1) * w


@pytest.mark.parametrize("d_lo,d_hi", [(0, 0), (-3, 2), (-29, 29), (1, 7), (-5, -2), (0, 15)])
def test_circular_window_max_against_brute_force(d_lo, d_hi):
    v = np.random.default_rng(4).normal(size=(50, 16))
    out = circular_window_max(v, d_lo, d_hi)
    n = v.shape[1]
    ref = np.empty_like(v)
    for k in range(n):
        ref[:, k] = v[:, [(k - d) % n for d in range(d_lo, d_hi + 1)]].max(axis=1)
    np.testing.assert_array_equal(out, ref)
