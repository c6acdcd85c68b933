"""The IRM's input to the MPC: the analytic field's gradient, the Gaussian-weighted centroid, the guide."""

import dataclasses

import numpy as np
import pytest

from irm_model.backend import IrmBackend
from services.planning.irm_guide import AnalyticIrm, BackendIrm, IrmGuide
from sim.robot import load_robot

ROBOT = load_robot()


def _ee(x, y, z=0.8):
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool down
    T[:3, 3] = [x, y, z]
    return T


@pytest.mark.parametrize("seed", range(5))
def test_analytic_score_gradient_matches_finite_differences(seed):
    irm = AnalyticIrm(ROBOT.T_base_armbase, ROBOT.model_hash)
    rng = np.random.default_rng(seed)
    K = 50
    T = np.stack([_ee(*rng.uniform(-1, 1, 2), rng.uniform(0.3, 1.0)) for _ in range(K)])
    b = np.column_stack((rng.uniform(-1, 1, (K, 2)), rng.uniform(-np.pi, np.pi, K)))
    s, g = irm.score_and_grad(T, b)
    assert np.all((s >= 0) & (s <= 1))
    eps = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        fd = (irm.score(T, b + e) - irm.score(T, b - e)) / (2 * eps)
        np.testing.assert_allclose(g[:, i], fd, atol=1e-6)
    # φ_IRM = 1 − score: its gradient, as the MPC uses it, is −grad
    phi = lambda bb: 1.0 - irm.score(T, bb)  # noqa: E731
    fd_phi = (phi(b + [eps, 0, 0]) - phi(b - [eps, 0, 0])) / (2 * eps)
    np.testing.assert_allclose(-g[:, 0], fd_phi, atol=1e-6)


class _Bump(IrmBackend):
    """A yaw-independent bump of base positions centred at `peak` (a fake for the centroid's maths)."""

    name = "bump"
    robot_hash = "test"

    def __init__(self, peak, width=0.4):
        self.peak, self.width = np.asarray(peak, float), width

    def score(self, T_world_ee, base_xy_yaw):
        d = np.asarray(base_xy_yaw)[:, :2] - self.peak
        return np.exp(-np.sum(d * d, axis=1) / (2 * self.width**2))

    def score_and_grad(self, T_world_ee, base_xy_yaw):
        s = self.score(T_world_ee, base_xy_yaw)
        d = np.asarray(base_xy_yaw)[:, :2] - self.peak
        g = np.zeros((len(s), 3))
        g[:, :2] = -(s / self.width**2)[:, None] * d
        return s, g


def test_centroid_is_the_pose_on_a_symmetric_field_and_moves_toward_a_peak():
    T = np.repeat(_ee(0.5, 0.0)[None], 2, axis=0)
    b = np.array([[0.0, 0.0, 0.3], [0.3, -0.2, -0.5]])
    at = BackendIrm(_Bump([0.0, 0.0]), good_fraction=0.0)
    c = at.centroid(T[:1], b[:1])
    np.testing.assert_allclose(c, b[:1], atol=1e-12)
    off = BackendIrm(_Bump([1.0, 0.5]))
    c = off.centroid(T, b)
    np.testing.assert_allclose(
        BackendIrm(_Bump([1.0, 0.5]), per_step_calls=True).centroid(T, b), c, atol=1e-12
    )
    for k in range(2):
        before = np.linalg.norm(b[k, :2] - [1.0, 0.5])
        after = np.linalg.norm(c[k, :2] - [1.0, 0.5])
        assert after < before
        assert np.linalg.norm(c[k, :2] - b[k, :2]) <= 0.6 * np.sqrt(2)  # stays on the local lattice
        assert c[k, 2] == pytest.approx(b[k, 2], abs=1e-9)  # yaw-independent field: yaw kept


def test_centroid_of_an_unreachable_neighbourhood_is_the_pose():
    far = BackendIrm(_Bump([50.0, 0.0], width=0.1))
    b = np.array([[0.0, 0.0, 0.1]])
    np.testing.assert_allclose(far.centroid(_ee(0, 0)[None], b), b)


def test_backend_guide_fields_and_checks():
    irm = AnalyticIrm(ROBOT.T_base_armbase, ROBOT.model_hash)
    src = BackendIrm(irm)
    K = 21
    T = np.repeat(_ee(0.65, 0.0)[None], K, axis=0)
    b = np.column_stack((np.linspace(0, 0.5, K), np.zeros(K), np.zeros(K)))
    g = src(T, b, stamp_ns=10, dt_ns=100)
    assert g.problem(K) is None
    assert g.backend == "analytic" and g.robot_hash == ROBOT.model_hash
    assert g.problem(K + 1).startswith("shape")
    bad = dataclasses.replace(g, score=np.where(np.arange(K) == 3, np.nan, g.score))
    assert bad.problem(K).startswith("nan")
    assert dataclasses.replace(g, score=g.score + 2).problem(K).startswith("range")


def test_recentred_moves_the_score_to_first_order_and_shift_aligns_steps():
    K = 5
    base = np.zeros((K, 3))
    g = IrmGuide(
        base_xy_yaw=base,
        score=np.full(K, 0.5),
        grad=np.tile([1.0, -2.0, 0.5], (K, 1)),
        centroid=np.zeros((K, 3)),
        stamp_ns=0,
        dt_ns=100,
    )
    s, grad, hess = g.recentred(base + [0.1, 0.1, 2 * np.pi + 0.2])  # yaw difference is wrapped
    np.testing.assert_allclose(s, 0.5 + 0.1 - 0.2 + 0.1)
    np.testing.assert_allclose(grad, g.grad)
    assert np.all(hess == 0)
    g2 = dataclasses.replace(g, score=np.linspace(0, 0.4, K))
    shifted = g2.at_time(200, K)  # two steps later: step k is the old k+2, held at the end
    np.testing.assert_allclose(shifted.score, [0.2, 0.3, 0.4, 0.4, 0.4])
    assert shifted.stamp_ns == 200


@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 127, 128, 129, 240, 241, 343, 464, 465, 700, 912])
def test_pairwise_sum_kernel_is_numpys_row_sum(n):
    from services.planning.irm_guide import _split4

    rng = np.random.default_rng(n)
    for _ in range(20):
        a = rng.normal(size=n) * rng.uniform(0, 1e3)
        assert 0.0 + _split4(a, 0, n) == a.sum()  # the same bits: numpy's pairwise order


@pytest.mark.parametrize(("n_xy", "n_yaw"), [(7, 7), (3, 1), (1, 1), (5, 9), (11, 7)])
def test_centroid_kernel_is_the_numpy_centroid_bit_for_bit(n_xy, n_yaw):
    """The compiled centroid against the numpy code it replaced: scores with exact zeros, ties, rows
    all zero and rows whose best is below good_fraction of nothing."""
    guide = BackendIrm(AnalyticIrm(ROBOT.T_base_armbase, ROBOT.model_hash), n_xy=n_xy, n_yaw=n_yaw)
    rng = np.random.default_rng(n_xy * 100 + n_yaw)
    K, L = 21, n_xy * n_xy * n_yaw
    for _ in range(10):
        s = rng.uniform(0, 1, (K, L)).astype(np.float32).astype(np.float64)  # map scores are float32
        s[rng.uniform(size=(K, L)) < 0.4] = 0.0
        s[3] = 0.0  # nothing reachable: the pose itself
        s[4] = s[4, 0]  # all tied
        b = np.column_stack((rng.uniform(-3, 3, K), rng.uniform(-3, 3, K), rng.uniform(-7, 7, K)))
        got = guide._centroid_from_scores(s, b)
        want = guide._centroid_from_scores_numpy(s, b)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got[3], b[3])


class _Arr(np.ndarray):
    """An ndarray by another type: IrmGuide.problem takes its checks one by one for it."""


def _problem_general(guide, n_rows):
    """IrmGuide.problem's checks one by one (its fast path must agree with them)."""
    fields = ("base_xy_yaw", "score", "grad", "centroid")
    return dataclasses.replace(
        guide, **{f: np.asarray(getattr(guide, f)).view(_Arr) for f in fields}
    ).problem(n_rows)


@pytest.mark.parametrize(
    "change",
    [
        {},
        {"score": np.full(4, 1.0 + 1e-10)},
        {"score": np.array([0.5, -1e-8, 0.5, 0.5])},
        {"score": np.array([0.5, np.nan, 0.5, 0.5])},
        {"score": np.array([0.5, 1.5, 0.5, 0.5])},
        {"grad": np.array([[0.0, np.inf, 0.0]] * 4)},
        {"centroid": np.array([[0.0, 0.0, np.nan]] * 4)},
        {"base_xy_yaw": np.array([[-np.inf, 0.0, 0.0]] * 4)},
        {"grad": np.zeros((4, 2))},
        {"score": np.zeros(3)},
        {"score": np.zeros(4, dtype=np.float32)},
        {"dt_ns": 0},
        {"hess": np.zeros((4, 3, 3))},
        {"hess": np.full((4, 3, 3), np.nan)},
    ],
)
def test_guide_problem_fast_path_agrees_with_the_checks(change):
    rng = np.random.default_rng(0)
    g = IrmGuide(
        rng.normal(size=(4, 3)), rng.uniform(0, 1, 4), rng.normal(size=(4, 3)), rng.normal(size=(4, 3)), 7, 10
    )
    g = dataclasses.replace(g, **change)
    for n in (4, 3):
        assert g.problem(n) == _problem_general(g, n), (change, n)
    if not change:
        assert g.problem(4) is None


def test_guide_at_its_own_stamp_is_itself_and_shifted_is_resampled():
    rng = np.random.default_rng(1)
    g = IrmGuide(
        rng.normal(size=(4, 3)),
        rng.uniform(0, 1, 4),
        rng.normal(size=(4, 3)),
        rng.normal(size=(4, 3)),
        70,
        10,
    )
    assert g.at_time(70, 4) is g
    s = g.at_time(80, 4)  # one step on: the last held
    np.testing.assert_array_equal(s.score, g.score[[1, 2, 3, 3]])
    assert s.stamp_ns == 80
    np.testing.assert_array_equal(g.at_time(70, 5).score, g.score[[0, 1, 2, 3, 3]])
