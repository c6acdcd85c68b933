"""Union, obstacle masking with the footprint, the centroid, the best poses."""

import math

import numpy as np
import pytest

from irm_model.backend import BaseGrid
from irm_model.errors import IrmError
from irm_model.slicing import (
    OccupancyMap,
    best_poses,
    centroid_from_slice,
    combine,
    footprint_collisions,
    mask_obstacles,
)
from sim.robot import BaseSpec, make_transform


def test_combine_min_and_product():
    a = np.array([[[0.5, 0.0]]])
    b = np.array([[[0.4, 0.9]]])
    np.testing.assert_allclose(combine(np.stack((a, b)), "min"), [[[0.4, 0.0]]])
    np.testing.assert_allclose(combine(np.stack((a, b)), "product"), [[[0.2, 0.0]]])
    with pytest.raises(IrmError, match="valid: min, product"):
        combine(np.stack((a, b)), "max")


def test_union_over_a_trajectory_is_reachable_from_fewer_bases(small_backend):
    grid = BaseGrid.around(1.0, 0.0, 3.0, 0.05, 16)
    path = np.stack(
        [make_transform(np.array([0.8 + 0.1 * i, 0.0, 0.7]), np.array([math.pi, 0, 0])) for i in range(4)]
    )
    union = small_backend.union(path, grid, "min")
    slices = np.stack([small_backend.slice(T, grid) for T in path])
    np.testing.assert_array_equal(union, slices.min(axis=0))
    assert 0 < np.count_nonzero(union) < np.count_nonzero(slices[0])
    np.testing.assert_allclose(small_backend.union(path, grid, "product"), slices.prod(axis=0))


def test_footprint_collides_along_its_length_not_its_width():
    footprint = BaseSpec()  # 0.93 m long (x), 0.699 m wide (y)
    # a thin wall at x in [0.40, 0.45]: the base at the origin facing +x reaches 0.465 m, sideways 0.35 m
    occ = OccupancyMap.from_boxes([(0.40, -2.0, 0.45, 2.0)], -2.0, -2.0, 4.0, 4.0, 0.01)
    grid = BaseGrid(0.0, 0.0, 0.05, 1, 1, 4)  # yaws -π, -π/2, 0, π/2
    hit = footprint_collisions(occ, grid, footprint)[0, 0]
    np.testing.assert_array_equal(hit, [True, False, True, False])


def test_mask_zeroes_colliding_bases_only():
    grid = BaseGrid.around(0.0, 0.0, 3.0, 0.05, 8)
    scores = np.ones((grid.nx, grid.ny, grid.nyaw))
    occ = OccupancyMap.from_boxes([(1.0, 1.0, 1.4, 1.4)], -2.0, -2.0, 4.0, 4.0, 0.05)
    masked = mask_obstacles(scores, grid, occ)
    X, Y = np.meshgrid(grid.x, grid.y, indexing="ij")
    d = np.hypot(np.maximum(np.abs(X - 1.2) - 0.2, 0), np.maximum(np.abs(Y - 1.2) - 0.2, 0))
    half_diag = 0.5 * math.hypot(0.93, 0.699)
    assert np.all(masked[d > half_diag + 0.06] == 1.0)  # far from the box: untouched
    assert np.all(masked[d < 0.34] == 0.0)  # closer than half the width: always a collision
    outside = mask_obstacles(
        scores, grid, OccupancyMap(5.0, 5.0, 0.05, np.zeros((4, 4), bool)), outside_occupied=True
    )
    assert not outside.any()


def test_centroid_is_the_weighted_mean():
    grid = BaseGrid(0.0, 0.0, 1.0, 3, 1, 4)  # x = 0, 1, 2
    s = np.zeros((3, 1, 4))
    s[0, 0, 2] = 1.0  # x = 0 at yaw 0
    s[2, 0, 3] = 0.5  # x = 2 at yaw π/2
    c = centroid_from_slice(s, grid, np.array([0.0, 0.0]), sigma_m=1e6)  # σ → ∞: score weights only
    assert c.valid
    np.testing.assert_allclose(c.xy_m, [(0 * 1.0 + 2 * 0.5) / 1.5, 0.0])
    assert c.yaw_rad == pytest.approx(math.atan2(0.5, 1.0))
    near = centroid_from_slice(s, grid, np.array([0.0, 0.0]), sigma_m=0.5)
    w2 = 0.5 * math.exp(-4 / (2 * 0.25))
    np.testing.assert_allclose(near.xy_m, [2 * w2 / (1 + w2), 0.0])
    empty = centroid_from_slice(np.zeros_like(s), grid, np.array([0.3, -0.2]), 1.0)
    assert not empty.valid and empty.weight == 0.0
    np.testing.assert_allclose(empty.xy_m, [0.3, -0.2])


def test_backend_centroid_lies_among_good_bases(small_backend):
    T = make_transform(np.array([1.0, 0.5, 0.7]), np.array([math.pi, 0, 0]))
    c = small_backend.centroid(T, np.array([0.3, 0.5]), sigma_m=0.3)
    assert c.valid
    assert 0.2 < math.hypot(c.xy_m[0] - 1.0, c.xy_m[1] - 0.5) < 1.2  # within the arm's reach of the EE
    assert small_backend.score(T, np.array([*c.xy_m, c.yaw_rad]))[0] >= 0.0


def test_best_poses_are_sorted_and_spread():
    grid = BaseGrid(0.0, 0.0, 0.1, 10, 10, 4)
    s = np.random.default_rng(0).uniform(size=(10, 10, 4))
    top = best_poses(s, grid, k=5, min_separation_m=0.3)
    assert top.shape == (5, 4)
    assert np.all(np.diff(top[:, 3]) <= 0) and top[0, 3] == s.max()
    d = np.hypot(top[:, None, 0] - top[None, :, 0], top[:, None, 1] - top[None, :, 1])
    assert np.all(d[~np.eye(5, dtype=bool)] >= 0.3 - 1e-12)
    assert best_poses(np.zeros((10, 10, 4)), grid).shape == (0, 4)
