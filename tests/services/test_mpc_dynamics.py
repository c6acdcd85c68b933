"""The base models (unicycle, omni): Jacobians and the condensed sensitivity against finite differences."""

import numpy as np
import pytest

from services.planning import dynamics as dyn
from services.planning.errors import PlanningError

DT = 0.1


def _fd(f, x, eps=1e-6):
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("seed", range(8))
def test_step_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform([-3, -3, -4], [3, 3, 4])
    u = rng.uniform([-1.5, -1.0], [1.5, 1.0])
    if seed == 0:
        u[1] = 0.0  # straight line: no special case
    A, B = dyn.jacobians(x, u, DT)
    np.testing.assert_allclose(A, _fd(lambda xx: dyn.step(xx, u, DT), x), atol=1e-8)
    np.testing.assert_allclose(B, _fd(lambda uu: dyn.step(x, uu, DT), u), atol=1e-8)


def test_batched_step_and_jacobians_equal_the_single_ones():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(5, 3))
    u = rng.normal(size=(5, 2))
    A, B = dyn.jacobians(x, u, DT)
    for k in range(5):
        a, b = dyn.jacobians(x[k], u[k], DT)
        np.testing.assert_allclose(A[k], a)
        np.testing.assert_allclose(B[k], b)
        np.testing.assert_allclose(dyn.step(x, u, DT)[k], dyn.step(x[k], u[k], DT))


def test_rollout_is_repeated_step_and_exact_on_lines_and_headings():
    rng = np.random.default_rng(2)
    u = rng.uniform([-1, -1], [1, 1], size=(20, 2))
    x0 = np.array([0.3, -0.2, 0.7])
    xs = dyn.rollout(x0, u, DT)
    x = x0
    for k in range(20):
        x = dyn.step(x, u[k], DT)
        np.testing.assert_allclose(xs[k + 1], x, atol=1e-12)
    np.testing.assert_allclose(xs[-1, 2], x0[2] + DT * u[:, 1].sum())  # heading is exact
    line = dyn.rollout(np.zeros(3), np.tile([0.5, 0.0], (10, 1)), DT)
    np.testing.assert_allclose(line[-1], [0.5, 0.0, 0.0], atol=1e-12)


def test_midpoint_rule_is_close_to_the_exact_arc():
    v, w, T = 1.0, 0.8, 2.0
    xs = dyn.rollout(np.zeros(3), np.tile([v, w], (int(T / DT), 1)), DT)
    exact = np.array([v / w * np.sin(w * T), v / w * (1 - np.cos(w * T)), w * T])
    assert np.max(np.abs(xs[-1] - exact)) < 1e-3


@pytest.mark.parametrize("seed", range(4))
def test_condensed_sensitivity_matches_finite_differences_of_the_rollout(seed):
    rng = np.random.default_rng(seed)
    N = 12
    x0 = rng.normal(size=3)
    u = rng.uniform([-1.5, -1], [1.5, 1], size=(N, 2))
    xs = dyn.rollout(x0, u, DT)
    A, B = dyn.jacobians(xs[:-1], u, DT)
    G = dyn.condensed_sensitivity(A, B).reshape(3 * N, 2 * N)
    fd = _fd(lambda uu: dyn.rollout(x0, uu.reshape(N, 2), DT)[1:].ravel(), u.ravel())
    np.testing.assert_allclose(G, fd, atol=1e-7)
    # causality: x_{k+1} does not depend on u_j for j > k
    Gk = G.reshape(N, 3, N, 2)
    for k in range(N):
        assert np.all(Gk[k, :, k + 1 :] == 0)


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 401)
    w = dyn.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


# ---------------------------------------------------------------------------------- the omni base


@pytest.mark.parametrize("seed", range(8))
def test_omni_step_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(50 + seed)
    x = rng.uniform([-3, -3, -4], [3, 3, 4])
    u = rng.uniform([-1.1, -1.1, -1.0], [1.1, 1.1, 1.0])
    if seed == 0:
        u[2] = 0.0  # no turn: no special case
    if seed == 1:
        u[:2] = 0.0  # turning on the spot
    A, B = dyn.omni_jacobians(x, u, DT)
    np.testing.assert_allclose(A, _fd(lambda xx: dyn.omni_step(xx, u, DT), x), atol=1e-8)
    np.testing.assert_allclose(B, _fd(lambda uu: dyn.omni_step(x, uu, DT), u), atol=1e-8)


def test_omni_batched_step_and_jacobians_equal_the_single_ones():
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    A, B = dyn.omni_jacobians(x, u, DT)
    for k in range(5):
        a, b = dyn.omni_jacobians(x[k], u[k], DT)
        np.testing.assert_allclose(A[k], a)
        np.testing.assert_allclose(B[k], b)
        np.testing.assert_allclose(dyn.omni_step(x, u, DT)[k], dyn.omni_step(x[k], u[k], DT))


def test_omni_rollout_is_repeated_step_and_moves_sideways_in_the_base_frame():
    rng = np.random.default_rng(4)
    u = rng.uniform(-1, 1, size=(20, 3))
    x0 = np.array([0.3, -0.2, 0.7])
    xs = dyn.omni_rollout(x0, u, DT)
    x = x0
    for k in range(20):
        x = dyn.omni_step(x, u[k], DT)
        np.testing.assert_allclose(xs[k + 1], x, atol=1e-12)
    # vy > 0 at yaw = π/2 (base y = world −x) moves to world −x, heading kept
    side = dyn.omni_rollout(np.array([0.0, 0.0, np.pi / 2]), np.tile([0.0, 0.5, 0.0], (10, 1)), DT)
    np.testing.assert_allclose(side[-1], [-0.5, 0.0, np.pi / 2], atol=1e-12)
    # with vy = 0 it is the unicycle's step
    uni = rng.uniform(-1, 1, size=(10, 2))
    omni = np.column_stack((uni[:, 0], np.zeros(10), uni[:, 1]))
    np.testing.assert_allclose(dyn.omni_rollout(x0, omni, DT), dyn.rollout(x0, uni, DT), atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_omni_condensed_sensitivity_matches_finite_differences_of_the_rollout(seed):
    rng = np.random.default_rng(60 + seed)
    N = 12
    x0 = rng.normal(size=3)
    u = rng.uniform([-1.1, -1.1, -1], [1.1, 1.1, 1], size=(N, 3))
    xs = dyn.omni_rollout(x0, u, DT)
    A, B = dyn.omni_jacobians(xs[:-1], u, DT)
    G = dyn.condensed_sensitivity(A, B).reshape(3 * N, 3 * N)
    fd = _fd(lambda uu: dyn.omni_rollout(x0, uu.reshape(N, 3), DT)[1:].ravel(), u.ravel())
    np.testing.assert_allclose(G, fd, atol=1e-7)


def test_base_model_by_kind_and_a_clear_error_for_an_unknown_kind():
    assert dyn.base_model("skid_steer") is dyn.base_model("diff_drive") is dyn.UNICYCLE
    assert dyn.base_model("omni") is dyn.OMNI
    assert (dyn.UNICYCLE.nu, dyn.OMNI.nu) == (2, 3)
    assert dyn.UNICYCLE.step is dyn.step and dyn.UNICYCLE.rollout is dyn.rollout  # the unicycle as it was
    np.testing.assert_array_equal(dyn.OMNI.input_from_twist(0.1, 0.2, 0.3), [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(dyn.UNICYCLE.input_from_twist(0.1, 0.2, 0.3), [0.1, 0.3])
    assert dyn.UNICYCLE.twist_from_input([0.1, 0.3]) == (0.1, 0.0, 0.3)
    with pytest.raises(PlanningError, match="base kind 'mecanum'.*valid: skid_steer, diff_drive, omni"):
        dyn.base_model("mecanum")


def _condensed_sensitivity_numpy(A, B):
    """The numpy recursion `condensed_sensitivity` compiles (G[k] = A[k] · G[k-1], G[k, :, k] = B[k])."""
    n = len(A)
    G = np.zeros((n, 3, n, B.shape[-1]))
    G[0, :, 0] = B[0]
    for k in range(1, n):
        G[k, :, :k] = np.einsum("ab,bjc->ajc", A[k], G[k - 1, :, :k])
        G[k, :, k] = B[k]
    return G


@pytest.mark.parametrize("seed", range(6))
def test_condensed_sensitivity_kernel_is_the_numpy_recursion_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for N in (1, 2, 7, 20, 31):
        x = rng.normal(size=(N, 3))
        if seed % 2:  # the omni base's (vx, vy, ω)
            A, B = dyn.omni_jacobians(x, rng.normal(size=(N, 3)), DT)
        else:
            A, B = dyn.jacobians(x, rng.normal(size=(N, 2)), DT)
        if seed >= 4:  # any matrices, not only the models' sparse ones
            A, B = rng.normal(size=A.shape), rng.normal(size=B.shape)
        got, want = dyn.condensed_sensitivity(A, B), _condensed_sensitivity_numpy(A, B)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(np.signbit(got), np.signbit(want))  # zeros of the same sign too
    with pytest.raises(PlanningError, match="A \\(N, 3, 3\\)"):
        dyn.condensed_sensitivity(np.zeros((3, 3)), np.zeros((3, 3, 2)))


def _rollout_python(x0, u, dt_s):
    """The unicycle rollout's scalar Python loop (what `rollout`'s kernel replaced)."""
    import math

    xs = np.empty((len(u) + 1, 3))
    x, y, yaw = (float(v) for v in x0)
    xs[0] = x, y, yaw
    for k, (v, w) in enumerate(np.asarray(u, dtype=np.float64).tolist()):
        heading = yaw + 0.5 * dt_s * w
        x += dt_s * v * math.cos(heading)
        y += dt_s * v * math.sin(heading)
        yaw += dt_s * w
        xs[k + 1] = x, y, yaw
    return xs


def _jacobians_numpy(x, u, dt_s):
    """The unicycle Jacobians in numpy (what `jacobians`' kernel replaced for trajectories)."""
    heading = x[..., 2] + 0.5 * dt_s * u[..., 1]
    c, s = np.cos(heading), np.sin(heading)
    v = u[..., 0]
    A = np.zeros(x.shape[:-1] + (3, 3))
    A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0
    A[..., 0, 2] = -dt_s * v * s
    A[..., 1, 2] = dt_s * v * c
    B = np.zeros(x.shape[:-1] + (3, 2))
    B[..., 0, 0] = dt_s * c
    B[..., 1, 0] = dt_s * s
    B[..., 0, 1] = -0.5 * dt_s * dt_s * v * s
    B[..., 1, 1] = 0.5 * dt_s * dt_s * v * c
    B[..., 2, 1] = dt_s
    return A, B


@pytest.mark.parametrize("seed", range(6))
def test_rollout_and_jacobian_kernels_are_the_python_code_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    n = (0, 1, 20, 20, 57, 200)[seed]
    x0 = rng.uniform([-30, -30, -40], [30, 30, 40])
    u = rng.uniform([-1.5, -1.0], [1.5, 1.0], (n, 2))
    u[::5, 1] = 0.0
    u[::7, 0] = -0.0
    dt = (0.1, 0.05, 0.1, 0.037, 0.1, 0.2)[seed]
    np.testing.assert_array_equal(dyn.rollout(x0, u, dt), _rollout_python(x0, u, dt))
    xs = dyn.rollout(x0, u, dt)[:-1]
    for got, want in zip(dyn.jacobians(xs, u, dt), _jacobians_numpy(xs, u, dt), strict=True):
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)
        assert not np.any(np.signbit(got) != np.signbit(want))
    # a list and a single step still take the numpy code, with the same values
    np.testing.assert_array_equal(dyn.rollout(list(x0), u.tolist(), dt), _rollout_python(x0, u, dt))
    if n:
        for got, want in zip(dyn.jacobians(xs[0], u[0], dt), _jacobians_numpy(xs[0], u[0], dt), strict=True):
            np.testing.assert_array_equal(got, want)


def test_one_step_is_the_batched_step_bit_for_bit():
    rng = np.random.default_rng(9)
    for _ in range(200):
        x = rng.uniform([-30, -30, -40], [30, 30, 40])
        u = rng.uniform([-1.5, -1.0], [1.5, 1.0])
        dt = rng.uniform(0.001, 0.2)
        np.testing.assert_array_equal(dyn.step(x, u, dt), dyn.step(x[None], u[None], dt)[0])
    assert dyn.step(np.zeros((4, 3)), np.ones(2), DT).shape == (4, 3)  # broadcast as before
