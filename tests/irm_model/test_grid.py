"""The grid backend: inversion, slicing, its symmetries, the gradient, bad input."""

import itertools
import math
import warnings

import numpy as np
import pytest

from irm_model.backend import BaseGrid, T_armbase_ee
from irm_model.errors import IrmError
from irm_model.grid import GridBackend, UnreachableWarning
from sim.kinematics import T_world_base
from sim.robot import make_transform

EE = make_transform(np.array([0.9, -0.3, 0.7]), np.array([math.pi, 0.2, 0.4]))


def _rz(theta):
    return T_world_base(0.0, 0.0, theta)


def test_score_is_the_map_at_the_ee_pose_in_the_arm_base_frame(small_backend, robot):
    """Inversion: score(T_world_ee, base) = map(T_armbase_ee) for the arm base of that base pose."""
    rng = np.random.default_rng(0)
    b = np.column_stack(
        (rng.uniform(-0.5, 2.0, 3000), rng.uniform(-1.5, 1.0, 3000), rng.uniform(-4, 4, 3000))
    )
    s = small_backend.score(EE, b)
    ref = small_backend.map.score_armbase(
        T_armbase_ee(robot.T_base_armbase, np.broadcast_to(EE, (3000, 4, 4)), b)
    )
    assert np.mean(s > 0) > 0.01
    assert np.mean(np.isclose(s, ref, atol=1e-3)) > 0.999


def test_slice_is_score_over_the_lattice(small_backend):
    grid = BaseGrid.around(0.9, -0.3, 2.0, 0.1, 8)
    sl = small_backend.slice(EE, grid)
    assert sl.shape == (grid.nx, grid.ny, grid.nyaw)
    direct = small_backend.score(np.broadcast_to(EE, (len(grid.poses()), 4, 4)), grid.poses())
    np.testing.assert_array_equal(sl.ravel(), direct)
    assert 0.0 <= sl.min() and sl.max() <= 1.0 and sl.max() > 0


@pytest.mark.parametrize("quarter_turns", [1, 2, 3])
def test_slice_rotates_with_the_ee_about_the_vertical(small_backend, quarter_turns):
    """EE turned by k·90° about the world z axis: the map turns with it (rot90 in (x, y), yaw + k·90°)."""
    nyaw = 16
    grid = BaseGrid.around(0.0, 0.0, 3.0, 0.05, nyaw)  # symmetric about the origin
    T = make_transform(np.array([0.6, 0.25, 0.75]), np.array([2.5, 0.3, -0.7]))
    a = small_backend.slice(T, grid)
    b = small_backend.slice(_rz(quarter_turns * math.pi / 2) @ T, grid)
    # a base at (x, y, yaw) for T corresponds to Rz(kπ/2)(x, y), yaw + kπ/2 for the turned EE
    expected = np.roll(np.rot90(a, k=quarter_turns, axes=(0, 1)), quarter_turns * nyaw // 4, axis=2)
    assert a.max() > 0
    assert np.mean(b == expected) > 0.999  # bin edges hit exactly may differ by float rounding


def test_score_is_invariant_under_any_rotation_about_the_vertical(small_backend):
    rng = np.random.default_rng(1)
    n = 5000
    b = np.column_stack((rng.uniform(-0.5, 1.5, n), rng.uniform(-1, 1, n), rng.uniform(-np.pi, np.pi, n)))
    T = np.broadcast_to(EE, (n, 4, 4))
    s = small_backend.score(T, b)
    for alpha in (0.3, -2.1, 5.0):
        c, si = math.cos(alpha), math.sin(alpha)
        b2 = np.column_stack((c * b[:, 0] - si * b[:, 1], si * b[:, 0] + c * b[:, 1], b[:, 2] + alpha))
        s2 = small_backend.score(_rz(alpha) @ T, b2)
        assert np.mean(s == s2) > 0.999


def test_slice_translates_with_the_ee_in_the_plane(small_backend):
    grid = BaseGrid.around(0.9, -0.3, 3.0, 0.05, 16)
    a = small_backend.slice(EE, grid)
    for dx, dy in ((0.35, 0.0), (-1.25, 2.5), (3.0, -0.05)):
        T = EE.copy()
        T[0, 3] += dx
        T[1, 3] += dy
        moved = BaseGrid(grid.x0_m + dx, grid.y0_m + dy, grid.resolution_m, grid.nx, grid.ny, grid.nyaw)
        assert np.mean(small_backend.slice(T, moved) == a) > 0.999


def test_raising_the_ee_changes_the_map_only_through_the_height(small_backend):
    """Translating along the vertical is no symmetry: out of reach above the arm's reach."""
    grid = BaseGrid.around(0.9, -0.3, 3.0, 0.05, 16)
    T = EE.copy()
    T[2, 3] += 5.0
    with pytest.warns(UnreachableWarning, match="out of reach"):
        s = small_backend.slice(T, grid)
    assert s.shape == (grid.nx, grid.ny, grid.nyaw) and not s.any()


def test_unreachable_ee_gives_zeros_and_a_warning_never_a_crash(small_backend):
    far = make_transform(np.array([50.0, -40.0, 0.5]), np.zeros(3))
    with pytest.warns(UnreachableWarning):
        s = small_backend.slice(far, BaseGrid.around(0.0, 0.0))
    assert not s.any()
    assert not small_backend.score(far, np.zeros((10, 3))).any()
    s, g = small_backend.score_and_grad(far, np.zeros((10, 3)))
    assert not s.any() and not g.any()


def test_reachable_slice_does_not_warn(small_backend):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert small_backend.slice(EE, BaseGrid.around(0.9, -0.3)).any()


def test_gradient_is_the_box_average_of_central_differences_over_one_voxel(small_backend):
    rng = np.random.default_rng(2)
    n = 400
    b = np.column_stack((rng.uniform(0.0, 1.8, n), rng.uniform(-1.2, 0.6, n), rng.uniform(-np.pi, np.pi, n)))
    s, g = small_backend.score_and_grad(EE, b)
    assert s.shape == (n,) and g.shape == (n, 3)
    np.testing.assert_array_equal(s, small_backend.score(EE, b))
    h = small_backend.grad_step
    ref = np.zeros((n, 3))
    for corner in itertools.product((-0.5, 0.5), repeat=3):
        c = np.array(corner) * h
        for i in range(3):
            e = np.zeros(3)
            e[i] = h[i]
            ref[:, i] += (small_backend.score(EE, b + c + e) - small_backend.score(EE, b + c - e)) / (
                2 * h[i]
            )
    np.testing.assert_allclose(g, ref / 8, atol=1e-9)
    assert np.abs(g).max() > 0


def test_gradient_changes_in_smaller_steps_than_one_central_difference(grid_backend):
    """Along a base path the box-averaged gradient jumps less than a single central difference (the MPC
    linearizes it every tick: its jumps made the base speed chatter)."""
    t = np.linspace(0.0, 0.4, 401)
    b = np.column_stack((0.2 + t, -0.1 + 0.5 * t, 0.3 * t))
    _, g = grid_backend.score_and_grad(EE, b)
    h = grid_backend.grad_step
    one = np.column_stack(
        [
            (grid_backend.score(EE, b + e) - grid_backend.score(EE, b - e)) / (2 * h[i])
            for i, e in enumerate(np.diag(h))
        ]
    )
    assert np.abs(one).max() > 0
    jumps_box = np.abs(np.diff(g, axis=0)).sum(axis=1)
    jumps_one = np.abs(np.diff(one, axis=0)).sum(axis=1)
    # on this test map: 0.68x the RMS jump and 0.68x the largest one
    assert np.sqrt(np.mean(jumps_box**2)) < 0.8 * np.sqrt(np.mean(jumps_one**2))
    assert jumps_box.max() < 0.8 * jumps_one.max()


def test_gradient_points_uphill_on_average(grid_backend):
    """A step along the gradient raises the (smoothed) score more often than it lowers it."""
    rng = np.random.default_rng(3)
    n = 3000
    b = np.column_stack((rng.uniform(0.0, 1.8, n), rng.uniform(-1.2, 0.6, n), rng.uniform(-np.pi, np.pi, n)))
    s, g = grid_backend.score_and_grad(EE, b)
    moving = np.linalg.norm(g, axis=1) > 0
    step = 0.5 * grid_backend.grad_step * g[moving] / np.linalg.norm(g[moving], axis=1, keepdims=True)
    s_up = grid_backend.score(EE, b[moving] + step)
    assert moving.sum() > 100
    assert np.mean(s_up > s[moving]) > np.mean(s_up < s[moving])


def test_bad_input_is_refused_with_a_message(small_backend):
    with pytest.raises(IrmError, match="finite"):
        small_backend.score(np.full((4, 4), np.nan), np.zeros(3))
    with pytest.raises(IrmError, match="batch sizes"):
        small_backend.score(np.broadcast_to(EE, (3, 4, 4)), np.zeros((2, 3)))
    with pytest.raises(IrmError, match=r"\(K, 4, 4\)"):
        small_backend.score(np.eye(3), np.zeros(3))


def test_map_of_another_robot_is_refused(small_map, robot):
    from irm_model.grid import GridMap

    other = GridMap(
        small_map.spec,
        "0123456789abcdef",
        small_map.cells,
        small_map.score,
        small_map.count,
        small_map.manip_max,
        small_map.extent,
    )
    with pytest.raises(IrmError, match="0123456789abcdef"):
        GridBackend(other, robot)


def test_grouped_scores_equal_pairwise_scores(small_backend):
    rng = np.random.default_rng(5)
    K, L = 6, 40
    T = np.stack(
        [
            make_transform(
                [rng.uniform(0.3, 0.8), rng.uniform(-0.3, 0.3), 0.8], [math.pi, 0, rng.uniform(-1, 1)]
            )
            for _ in range(K)
        ]
    )
    bases = np.stack(
        [
            np.column_stack((rng.uniform(-0.5, 0.5, L), rng.uniform(-0.5, 0.5, L), rng.uniform(-3, 3, L)))
            for _ in range(K)
        ]
    )
    grouped = small_backend.score_grouped(T, bases)
    pairwise = small_backend.score(np.repeat(T, L, axis=0), bases.reshape(K * L, 3)).reshape(K, L)
    np.testing.assert_array_equal(grouped, pairwise)
    assert grouped.max() > 0  # the test poses are in reach: the comparison is not between zeros
    with pytest.raises(IrmError, match=r"\(K, L, 3\)"):
        small_backend.score_grouped(T, bases[:, :, :2])


@pytest.mark.parametrize("K", [0, 1, 21, 500])
def test_gradient_kernel_is_the_numpy_stencil_difference_bit_for_bit(K):
    from irm_model.grid import gradient_from_stencil

    rng = np.random.default_rng(K)
    s = rng.random((K, 49))
    s[::3, 5:20] = 0.0  # equal neighbours: zero differences
    s[1::4] = np.round(s[1::4] * 4) / 4
    step = np.array([0.05, 0.05, 0.5 * math.pi / 8])
    d = s[:, 1:].reshape(K, 8, 6)
    want = ((d[..., :3] - d[..., 3:]) / (2 * step)).mean(axis=-2)
    got = gradient_from_stencil(s, step)
    np.testing.assert_array_equal(got, want)
    assert not np.any(np.signbit(got) != np.signbit(want))
    wide = np.concatenate((s, rng.random((K, 7))), axis=1)[:, :49]  # a strided view, as the MPC passes
    np.testing.assert_array_equal(gradient_from_stencil(wide, step), want)
    np.testing.assert_array_equal(gradient_from_stencil(s[None], step)[0], want)  # (..., 49): numpy's
