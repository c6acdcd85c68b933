"""irm_model.grid_kernel against the torch code it replaces (GridBackend._score_t, GridMap.lookup,
voxel.orientation_bin, quat_from_matrix_unnormalized): the same scores, pair for pair."""

import math

import numpy as np
import pytest
import torch

from irm_model.errors import IrmError
from irm_model.grid import GridBackend, gradient_stencil
from irm_model.grid_kernel import ee_reference_kernel, orientation_thresholds
from irm_model.voxel import orientation_bin, quat_from_matrix_unnormalized


def _torch_grouped(backend: GridBackend, T: np.ndarray, bases: np.ndarray) -> np.ndarray:
    """score_grouped as it was: the torch lookup of every (EE pose, base pose) pair."""
    p, q = backend._ee_tensors(T)
    b = torch.from_numpy(np.ascontiguousarray(bases))
    s = backend._score_t(p[:, None, :], q[:, None, :], b[..., 0], b[..., 1], b[..., 2])
    return s.double().numpy().reshape(bases.shape[:2])


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        1,
    )


def _ee_poses(rng: np.random.Generator, K: int) -> np.ndarray:
    """K EE poses around the arm's reach: half of them pointing straight down (exact zeros in the
    quaternion: cube-map ratios of exactly 0, on a bin boundary), half of them in random orientations."""
    T = np.tile(np.eye(4), (K, 1, 1))
    T[:, :3, 3] = np.column_stack(
        (rng.uniform(0.2, 1.0, K), rng.uniform(-0.4, 0.4, K), rng.uniform(0.2, 1.1, K))
    )
    T[: K // 2, :3, :3] = np.diag([1.0, -1.0, -1.0])
    T[K // 2 :, :3, :3] = _random_rotations(rng, K - K // 2)
    return T


@pytest.mark.parametrize("n", [1, 2, 3, 4, 8])
def test_orientation_thresholds_give_the_bins_of_the_atan_formula(n):
    thr = np.asarray(orientation_thresholds(n))
    rng = np.random.default_rng(n)
    u = np.concatenate(
        (
            rng.uniform(-1, 1, 20_000),
            [-1.0, -0.0, 0.0, 1.0, 1e-300, -1e-300],
            thr[np.isfinite(thr)],
            np.nextafter(thr[np.isfinite(thr)], -2.0),
            np.nextafter(thr[np.isfinite(thr)], 2.0),
        )
    )
    # voxel.orientation_bin's formula for the first ratio, with libm's atan (math.atan)
    want = [min(max(math.floor((math.atan(x) + math.pi / 4) * (2 * n / math.pi)), 0), n - 1) for x in u]
    got = (u[:, None] >= thr[None, :]).sum(axis=1)
    np.testing.assert_array_equal(got, want)


def test_ee_reference_is_the_reference_point_and_quaternion_of_torch(small_backend):
    T = _ee_poses(np.random.default_rng(1), 50)
    p, q = small_backend._ee_reference(T)
    p_t, q_t = small_backend._ee_tensors(T)
    np.testing.assert_allclose(p, p_t.numpy(), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(q, q_t.numpy())  # the same elementwise operations: the same bits
    with pytest.raises(Exception):  # noqa: B017, PT011 - numba's type error: 3-D input only
        ee_reference_kernel(T[0], np.zeros(3))


def test_kernel_orientation_bins_are_torchs(small_backend):
    """The kernel's bin of q_rel, through its scores: a map whose every orientation bin of one (r, z)
    cell is a distinct score would be the direct test; here the bins of the ratios themselves."""
    n = small_backend.map.spec.orientation_bins_per_axis
    thr = np.asarray(orientation_thresholds(n))
    q = torch.from_numpy(np.random.default_rng(2).normal(size=(5000, 4)))
    q[:500, 0] = 0.0  # exact zeros, as an EE pointing straight down gives
    q[:250, 3] = 0.0
    io = orientation_bin(q, n).numpy()
    qa = q.numpy()
    face = np.argmax(np.abs(qa), axis=1)
    others = np.array([(1, 2, 3), (2, 3, 0), (3, 0, 1), (0, 1, 2)])[face]
    u = np.take_along_axis(qa, others, 1) / qa[np.arange(len(qa)), face][:, None]
    b = (u[..., None] >= thr).sum(-1)
    np.testing.assert_array_equal(((face * n + b[:, 0]) * n + b[:, 1]) * n + b[:, 2], io)
    R = torch.from_numpy(_random_rotations(np.random.default_rng(3), 100))
    _, q_k = ee_reference_kernel(np.pad(R.numpy(), ((0, 0), (0, 1), (0, 1))), np.zeros(3))
    np.testing.assert_array_equal(q_k, quat_from_matrix_unnormalized(R).numpy())


def test_grouped_kernel_scores_are_the_torch_lookups(small_backend):
    rng = np.random.default_rng(4)
    K, L = 24, 600
    T = _ee_poses(rng, K)
    bases = np.concatenate(
        (
            # bases around each EE, yaws anywhere (many wraps of the azimuth)
            T[:, None, :2, 3] + rng.uniform(-1.0, 1.0, (K, L // 2, 2)),
            # on the axes through the EE: dy or dx of exactly 0 at yaw 0 (the arm base sits ahead on x)
            np.stack((T[:, 0, 3] - 0.6 + rng.uniform(-0.5, 0.5, K), T[:, 1, 3]), -1)[:, None].repeat(
                L // 2, 1
            ),
        ),
        axis=1,
    )
    yaw = np.where(np.arange(L) < L // 2, 0.0, 1.0)[None] * rng.uniform(-7, 7, (K, L))
    bases = np.concatenate((bases, yaw[..., None]), axis=-1)
    want = _torch_grouped(small_backend, T, bases)
    got = small_backend.score_grouped(T, bases)
    assert got.dtype == np.float64 and got.shape == (K, L)
    np.testing.assert_array_equal(got, want)
    assert np.mean(want > 0) > 0.05  # the comparison is not between zeros


def test_ee_on_joint_1_axis_scores_as_torch(small_backend):
    """dx = dy = 0 (the EE's reference point over the arm base): ψ = atan2(±0, ±0), taken as torch does."""
    t = small_backend._t_ba
    c, s = math.cos(0.3), math.sin(0.3)
    T = np.eye(4)
    T[:3, :3] = [[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]  # pointing down: R v is exactly vertical
    T[:3, 3] = (t[0], t[1], 0.9)
    p, _ = small_backend._ee_reference(T[None])
    assert p[0, 0] - (0.0 + (1.0 * t[0] - 0.0 * t[1])) == 0.0 and p[0, 1] - (0.0 + (0.0 * t[0] + t[1])) == 0.0
    for z in (0.2, 0.5, 0.9):  # some heights in reach, some not
        T[2, 3] = z
        bases = np.zeros((1, 1, 3))
        np.testing.assert_array_equal(
            small_backend.score_grouped(T[None], bases), _torch_grouped(small_backend, T[None], bases)
        )


def test_score_offsets_is_score_grouped_of_the_offset_poses(small_backend):
    rng = np.random.default_rng(5)
    K = 12
    T = _ee_poses(rng, K)
    b = np.column_stack((T[:, 0, 3] - 0.6, T[:, 1, 3] + rng.uniform(-0.2, 0.2, K), rng.uniform(-3, 3, K)))
    t = np.linspace(-0.6, 0.6, 7)
    dx, dy, dw = np.meshgrid(t, t, np.linspace(-1.2, 1.2, 7), indexing="ij")
    lattice = np.concatenate(
        (gradient_stencil(small_backend.grad_step), np.stack((dx.ravel(), dy.ravel(), dw.ravel()), 1))
    )
    got = small_backend.score_offsets(T, b, lattice)
    np.testing.assert_array_equal(got, small_backend.score_grouped(T, b[:, None, :] + lattice[None]))
    np.testing.assert_array_equal(got, _torch_grouped(small_backend, T, b[:, None, :] + lattice[None]))
    assert got.max() > 0
    # another lattice after the first (the yaw table is cached per lattice)
    np.testing.assert_array_equal(
        small_backend.score_offsets(T, b, lattice[::3]),
        small_backend.score_grouped(T, b[:, None] + lattice[::3]),
    )
    with pytest.raises(IrmError, match=r"offsets \(L, 3\)"):
        small_backend.score_offsets(T, b, lattice[:, :2])
    with pytest.raises(IrmError, match="finite"):
        small_backend.score_offsets(T, b, np.full((2, 3), np.nan))


def test_compiled_slice_is_the_torch_lattice_lookup(small_backend):
    """A lattice off the EE's own grid: on it (|dx| = |dy| exactly, an EE exactly tool down) a ratio lies
    on a cube-map boundary up to rounding, where the kernel's ulp and torch's may bin to either side."""
    from irm_model.backend import BaseGrid

    rng = np.random.default_rng(6)
    for T in _ee_poses(rng, 6):
        x0, y0 = float(T[0, 3]) - 0.5 + rng.uniform(-0.05, 0.05), float(T[1, 3]) + rng.uniform(-0.05, 0.05)
        grid = BaseGrid.around(x0, y0, 2.0, 0.1, 16)
        p, q = small_backend._ee_tensors(T[None])
        x = torch.from_numpy(grid.x)[:, None, None]
        y = torch.from_numpy(grid.y)[None, :, None]
        th = torch.from_numpy(grid.yaw)[None, None, :]
        want = small_backend._score_t(p, q, x, y, th).double().numpy().reshape(grid.nx, grid.ny, grid.nyaw)
        np.testing.assert_array_equal(small_backend.slice_compiled(T, grid), want)
        np.testing.assert_array_equal(small_backend.slice(T, grid), want)


def test_ee_turned_90_degrees_about_a_horizontal_axis_takes_the_torch_lookup(small_backend):
    """|w| = |x|, |y| = |z| (the inspection scenario's EE): a cube-map face tie of q_rel at every azimuth,
    decided by rounding: those queries are torch's, bit for bit; tool-down and general poses are not."""
    c, s = math.cos(0.0012), math.sin(0.0012)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]
    )  # 90° about x, then a little yaw
    T[:3, 3] = (1.6, 0.7, 0.7)
    _, q = small_backend._ee_reference(T[None])
    assert small_backend._on_boundary(q)
    assert not small_backend._on_boundary(
        small_backend._ee_reference(_ee_poses(np.random.default_rng(7), 20))[1]
    )
    rng = np.random.default_rng(8)
    b = np.column_stack((rng.uniform(0.5, 1.2, 5), rng.uniform(0.2, 0.9, 5), rng.uniform(-3, 3, 5)))
    lattice = np.column_stack(
        (rng.uniform(-0.5, 0.5, 300), rng.uniform(-0.5, 0.5, 300), rng.uniform(-1, 1, 300))
    )
    Ts = np.repeat(T[None], 5, axis=0)
    np.testing.assert_array_equal(
        small_backend.score_offsets(Ts, b, lattice),
        _torch_grouped(small_backend, Ts, b[:, None] + lattice[None]),
    )
