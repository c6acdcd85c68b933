"""The MPC's QP: the builders encode the stated cost, both forms agree, the solutions satisfy KKT, and a
second solver (through qpsolvers) finds the same optimum."""

import numpy as np
import pytest
import qpsolvers

from services.mpc.costs import (
    BaseLinearization,
    Bounds,
    Weights,
    build_dense,
    build_sparse,
    cost_terms,
    input_correction,
    psd_curvature,
)
from services.planning import dynamics as dyn
from services.planning.qp import ProxQpSolver, solve_proxqp, solve_qpsolvers

DT = 0.1
CROSS = [s for s in qpsolvers.available_solvers if s != "proxqp"]
WEIGHTS = Weights(
    np.array([4, 4, 0.5]), np.array([16, 16, 2]), np.array([0.2, 0.1]), np.array([2, 1]), 10.0, 1e-3
)
BOUNDS = Bounds(np.array([-1.5, -1.0]), np.array([1.5, 1.0]), np.array([0.1, 0.2]))


def random_lin(seed, N=20, m=3, obstacles=True):
    rng = np.random.default_rng(seed)
    x0 = rng.normal(scale=[1, 1, 1])
    # a nominal within the rate limits and at nonnegative obstacle slack: δu = 0 is feasible
    steps = rng.uniform(-1, 1, (N, 2)) * 0.9 * BOUNDS.du_max
    u_bar = np.clip(np.array([0.5, 0.0]) + np.cumsum(steps, axis=0), BOUNDS.u_min, BOUNDS.u_max)
    x_bar = dyn.rollout(x0, u_bar, DT)
    A, B = dyn.jacobians(x_bar[:-1], u_bar, DT)
    kw = {}
    if obstacles:
        kw = dict(
            obs_slack=rng.uniform(0.0, 1.5, (N, m)),
            obs_jac=rng.normal(size=(N, m, 3)),
            obs_active=rng.uniform(size=(N, m)) < 0.5,
        )
    return BaseLinearization(
        x0=x0,
        u_prev=u_bar[0] - steps[0],
        u_bar=u_bar,
        x_bar=x_bar,
        A=A,
        B=B,
        x_ref=x_bar + rng.normal(scale=[0.3, 0.3, 0.5], size=x_bar.shape),
        phi=rng.uniform(0, 1, N + 1),
        phi_grad=rng.normal(size=(N + 1, 3)),
        phi_curv=psd_curvature(rng.normal(size=(N + 1, 3, 3)), np.array([30.0, 30.0, 5.0]), N + 1),
        **kw,
    )


def test_psd_curvature_is_positive_semidefinite():
    rng = np.random.default_rng(0)
    W = psd_curvature(rng.normal(size=(50, 3, 3)), np.zeros(3), 50)
    assert np.min(np.linalg.eigvalsh(W)) > -1e-12
    np.testing.assert_allclose(W, np.swapaxes(W, 1, 2))
    np.testing.assert_allclose(
        psd_curvature(None, np.array([1.0, 2, 3]), 2), np.tile(np.diag([1.0, 2, 3]), (2, 1, 1))
    )


@pytest.mark.parametrize("seed", range(4))
def test_dense_objective_is_the_sum_of_the_cost_terms(seed):
    lin = random_lin(seed)
    p = build_dense(lin, WEIGHTS, BOUNDS)
    p.check()
    rng = np.random.default_rng(100 + seed)
    for _ in range(5):
        du = rng.normal(scale=0.2, size=(lin.n_steps, 2))
        assert p.objective(du.ravel()) == pytest.approx(sum(cost_terms(lin, WEIGHTS, du).values()), rel=1e-10)
    assert np.min(np.linalg.eigvalsh(p.H)) > 0  # strictly convex


@pytest.mark.parametrize("seed", range(3))
def test_sparse_objective_matches_on_the_dynamics_manifold(seed):
    lin = random_lin(seed)
    p = build_sparse(lin, WEIGHTS, BOUNDS)
    p.check()
    N = lin.n_steps
    du = np.random.default_rng(seed).normal(scale=0.2, size=(N, 2))
    G = dyn.condensed_sensitivity(lin.A, lin.B).reshape(3 * N, 2 * N)
    z = np.concatenate((G @ du.ravel(), du.ravel()))
    np.testing.assert_allclose(p.A @ z, 0, atol=1e-12)
    assert p.objective(z) == pytest.approx(build_dense(lin, WEIGHTS, BOUNDS).objective(du.ravel()), rel=1e-10)


def test_the_linearized_prediction_matches_the_rollout_to_second_order():
    lin = random_lin(7, obstacles=False)
    N = lin.n_steps
    G = dyn.condensed_sensitivity(lin.A, lin.B).reshape(N, 3, 2 * N)
    d = np.random.default_rng(1).normal(size=(N, 2))
    errs = []
    for h in (1e-2, 5e-3):
        lin_x = lin.x_bar[1:] + np.einsum("kaj,j->ka", G, h * d.ravel())
        errs.append(np.max(np.abs(dyn.rollout(lin.x0, lin.u_bar + h * d, DT)[1:] - lin_x)))
    assert errs[1] < errs[0] / 3  # O(h²)


@pytest.mark.parametrize("seed", range(6))
def test_proxqp_solutions_satisfy_kkt_and_both_forms_agree(seed):
    lin = random_lin(seed)
    pd = build_dense(lin, WEIGHTS, BOUNDS)
    ps = build_sparse(lin, WEIGHTS, BOUNDS)
    sd, ss = solve_proxqp(pd), solve_proxqp(ps)
    assert sd.status == ss.status == "solved"
    for s in (sd, ss):
        r = s.kkt_residuals()
        assert r["primal"] < 1e-7 and r["dual"] < 1e-7 and r["complementarity"] < 1e-6, r
    np.testing.assert_allclose(
        input_correction(pd, sd.x, lin.n_steps), input_correction(ps, ss.x, lin.n_steps), atol=1e-6
    )


@pytest.mark.skipif(not CROSS, reason="no second QP solver in qpsolvers (install quadprog)")
@pytest.mark.parametrize("solver", CROSS)
@pytest.mark.parametrize("seed", range(6))
def test_a_second_solver_finds_the_same_optimum(solver, seed):
    lin = random_lin(seed)
    p = build_dense(lin, WEIGHTS, BOUNDS)
    a, b = solve_proxqp(p), solve_qpsolvers(p, solver)
    assert b.kkt_ok(1e-6), b.kkt_residuals()
    np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    assert a.problem.objective(a.x) == pytest.approx(b.problem.objective(b.x), abs=1e-8)
    # the multipliers too (unique here: the active rows are independent)
    np.testing.assert_allclose(a.z, b.z, atol=1e-4)
    np.testing.assert_allclose(a.z_box, b.z_box, atol=1e-4)


def test_active_constraints_hold_at_the_solution():
    lin = random_lin(3)
    p = build_dense(lin, WEIGHTS, BOUNDS)
    s = solve_proxqp(p)
    u = lin.u_bar + input_correction(p, s.x, lin.n_steps)
    assert np.all(u >= BOUNDS.u_min - 1e-7) and np.all(u <= BOUNDS.u_max + 1e-7)
    du = np.diff(np.vstack((lin.u_prev, u)), axis=0)
    assert np.all(np.abs(du) <= BOUNDS.du_max + 1e-7)
    N = lin.n_steps
    G = dyn.condensed_sensitivity(lin.A, lin.B).reshape(N, 3, 2 * N)
    dx = np.einsum("kaj,j->ka", G, s.x)
    slack = lin.obs_slack + np.einsum("kia,ka->ki", lin.obs_jac, dx)
    assert np.all(slack[lin.obs_active] >= -1e-7)


def test_warm_started_sequence_equals_cold_solves():
    solver = ProxQpSolver(eps_abs=1e-9)
    for seed in range(8):
        p = build_dense(random_lin(seed), WEIGHTS, BOUNDS)
        warm, cold = solver.solve(p), solve_proxqp(p)
        assert warm.status == "solved"
        np.testing.assert_allclose(warm.x, cold.x, atol=1e-6)


def test_sparse_solver_sequence_keeps_its_pattern():
    solver = ProxQpSolver(eps_abs=1e-9)
    for seed in range(3):
        lin = random_lin(seed)
        ps = build_sparse(lin, WEIGHTS, BOUNDS)
        s = solver.solve(ps)
        assert s.status == "solved"
        np.testing.assert_allclose(
            input_correction(ps, s.x, lin.n_steps),
            solve_proxqp(build_dense(lin, WEIGHTS, BOUNDS)).x.reshape(-1, 2),
            atol=1e-6,
        )


# ------------------------------------------------------------------- the omni base's QP: (vx, vy, ω)

OMNI_WEIGHTS = Weights(
    np.array([4, 4, 0.5]),
    np.array([16, 16, 2]),
    np.array([0.2, 0.2, 0.1]),
    np.array([2, 2, 1]),
    10.0,
    1e-3,
)
OMNI_BOUNDS = Bounds(np.array([-0.78, -0.78, -1.0]), np.array([0.78, 0.78, 1.0]), np.array([0.07, 0.07, 0.2]))


def random_omni_lin(seed, N=20, m=3):
    rng = np.random.default_rng(200 + seed)
    x0 = rng.normal(size=3)
    steps = rng.uniform(-1, 1, (N, 3)) * 0.9 * OMNI_BOUNDS.du_max
    u_bar = np.clip(
        np.array([0.3, -0.2, 0.0]) + np.cumsum(steps, axis=0), OMNI_BOUNDS.u_min, OMNI_BOUNDS.u_max
    )
    x_bar = dyn.omni_rollout(x0, u_bar, DT)
    A, B = dyn.omni_jacobians(x_bar[:-1], u_bar, DT)
    return BaseLinearization(
        x0=x0,
        u_prev=u_bar[0] - steps[0],
        u_bar=u_bar,
        x_bar=x_bar,
        A=A,
        B=B,
        x_ref=x_bar + rng.normal(scale=[0.3, 0.3, 0.5], size=x_bar.shape),
        phi=rng.uniform(0, 1, N + 1),
        phi_grad=rng.normal(size=(N + 1, 3)),
        phi_curv=psd_curvature(rng.normal(size=(N + 1, 3, 3)), np.array([30.0, 30.0, 5.0]), N + 1),
        obs_slack=rng.uniform(0.0, 1.5, (N, m)),
        obs_jac=rng.normal(size=(N, m, 3)),
        obs_active=rng.uniform(size=(N, m)) < 0.5,
    )


@pytest.mark.parametrize("seed", range(3))
def test_omni_qp_is_its_cost_terms_and_both_forms_agree(seed):
    lin = random_omni_lin(seed)
    N = lin.n_steps
    pd, ps = build_dense(lin, OMNI_WEIGHTS, OMNI_BOUNDS), build_sparse(lin, OMNI_WEIGHTS, OMNI_BOUNDS)
    pd.check()
    ps.check()
    assert pd.H.shape == (3 * N, 3 * N) and ps.H.shape == (6 * N, 6 * N)
    du = np.random.default_rng(seed).normal(scale=0.2, size=(N, 3))
    assert pd.objective(du.ravel()) == pytest.approx(
        sum(cost_terms(lin, OMNI_WEIGHTS, du).values()), rel=1e-10
    )
    G = dyn.condensed_sensitivity(lin.A, lin.B).reshape(3 * N, 3 * N)
    z = np.concatenate((G @ du.ravel(), du.ravel()))
    np.testing.assert_allclose(ps.A @ z, 0, atol=1e-12)
    assert ps.objective(z) == pytest.approx(pd.objective(du.ravel()), rel=1e-10)
    sd, ss = solve_proxqp(pd), solve_proxqp(ps)
    assert sd.status == ss.status == "solved"
    np.testing.assert_allclose(input_correction(pd, sd.x, N), input_correction(ps, ss.x, N), atol=1e-6)
    u = lin.u_bar + input_correction(pd, sd.x, N)
    assert np.all(u >= OMNI_BOUNDS.u_min - 1e-7) and np.all(u <= OMNI_BOUNDS.u_max + 1e-7)
    assert np.all(np.abs(np.diff(np.vstack((lin.u_prev, u)), axis=0)) <= OMNI_BOUNDS.du_max + 1e-7)


@pytest.mark.skipif(not CROSS, reason="no second QP solver in qpsolvers (install quadprog)")
@pytest.mark.parametrize("solver", CROSS)
@pytest.mark.parametrize("seed", range(4))
def test_a_second_solver_finds_the_same_omni_optimum(solver, seed):
    p = build_dense(random_omni_lin(seed), OMNI_WEIGHTS, OMNI_BOUNDS)
    a, b = solve_proxqp(p), solve_qpsolvers(p, solver)
    assert a.kkt_ok(1e-6) and b.kkt_ok(1e-6), (a.kkt_residuals(), b.kkt_residuals())
    np.testing.assert_allclose(a.x, b.x, atol=1e-6)
    assert a.problem.objective(a.x) == pytest.approx(b.problem.objective(b.x), abs=1e-8)
    np.testing.assert_allclose(a.z, b.z, atol=1e-4)
    np.testing.assert_allclose(a.z_box, b.z_box, atol=1e-4)
