"""The MPC's cost of motion to an uncertain base estimate (config.EstimateConfig): off under an exact
estimate (the QP bit for bit as without it), the input weights of its formula when on, less motion in a
closed loop, and the overrides a fidelity profile's localization gives."""

import numpy as np
import pytest

from services.mpc.config import EstimateConfig, MpcConfig, estimate_overrides
from services.mpc.core import BaseState, MpcCore
from services.mpc.costs import estimate_pose_terms
from services.mpc.errors import MpcError
from services.planning import dynamics as dyn
from services.planning.irm_guide import AnalyticIrm, BackendIrm
from sim.fidelity import Localization, load_profile
from sim.robot import load_robot
from sim.scenario import load_scenario
from tests.services.test_mpc_core import closed_loop, horizon

ROBOT = load_robot()
SCENARIO = load_scenario("linear")
IRM = AnalyticIrm(ROBOT.T_base_armbase, ROBOT.model_hash)
ON = ["estimate.speed_scale_std=0.05", "estimate.yaw_rate_scale_std=0.15", "estimate.icr_x_std_m=0.05"]


def make_core(overrides=()):
    cfg = MpcConfig.load(None, list(overrides))
    return MpcCore(cfg, ROBOT.base, ROBOT.model_hash), cfg


def test_default_is_an_exact_estimate_and_adds_nothing():
    cfg = MpcConfig.load()
    assert cfg.estimate == EstimateConfig() and not cfg.estimate.active
    core, _ = make_core()
    plan = core.step(BaseState(0, *SCENARIO.base_start), horizon(0), BackendIrm.from_config(IRM, cfg.irm))
    assert plan.ok and "estimate" not in plan.cost_terms
    # a zero weight is off too, whatever the stds
    assert not MpcConfig.load(None, [*ON, "estimate.ee_error_weight=0.0"]).estimate.active


@pytest.mark.parametrize(
    "bad",
    ["estimate.speed_scale_std=-0.1", "estimate.ee_error_weight=nan", "estimate.pose_error_weight=-1.0"],
)
def test_bad_values_are_refused(bad):
    with pytest.raises(MpcError, match="estimate"):
        MpcConfig.load(None, [bad])


def test_input_weights_follow_the_formula_and_both_forms_agree():
    core, cfg = make_core(ON)
    state = BaseState(0, *SCENARIO.base_start)
    ee = horizon(0)
    T = ee.at(core._times(0))
    _, u_bar, _ = core.nominal(state)
    # the tick's linearization point: off standstill (MpcCore._creep), as step() makes it
    x_bar = dyn.rollout(state.pose, core._creep(u_bar, state.pose, T), cfg.horizon.dt_s)
    r = core._estimate_r(x_bar, T)
    e, dt = cfg.estimate, cfg.horizon.dt_s
    lever = np.hypot(T[:-1, 0, 3] - x_bar[:-1, 0], T[:-1, 1, 3] - x_bar[:-1, 1])
    assert r.shape == (core.n_steps, 2)
    np.testing.assert_allclose(r[:, 0], e.ee_error_weight * dt**2 * e.speed_scale_std**2)
    np.testing.assert_allclose(
        r[:, 1], e.ee_error_weight * dt**2 * (lever**2 * e.yaw_rate_scale_std**2 + e.icr_x_std_m**2)
    )
    # the QP's input Hessian grows by 2·r on its diagonal (dense: z = δu; sparse: the δu block after δx)
    n_x = 3 * core.n_steps
    for form, first in (("dense", 0), ("sparse", n_x)):
        src = BackendIrm.from_config(IRM, cfg.irm)
        on, _ = make_core([*ON, f'solver.formulation="{form}"'])
        off, _ = make_core([f'solver.formulation="{form}"'])
        p_on, p_off = on.step(state, ee, src), off.step(state, ee, src)
        assert p_on.ok and p_off.ok and p_on.solution.problem.kind == form
        H_on, H_off = (
            np.asarray(p.solution.problem.H.todense() if form == "sparse" else p.solution.problem.H)
            for p in (p_on, p_off)
        )
        dH = np.diag(H_on)[first:] - np.diag(H_off)[first:]
        np.testing.assert_allclose(dH, 2.0 * r.ravel(), rtol=1e-9, atol=1e-9)
        assert p_on.cost_terms["estimate"] >= 0.0 and "estimate" not in p_off.cost_terms


def test_an_uncertain_estimate_makes_the_base_move_and_turn_less():
    path = {}
    for name, over in (("exact", []), ("uncertain", ON)):
        core, cfg = make_core(over)
        src = BackendIrm.from_config(IRM, cfg.irm)
        cmds = np.array([plan.cmd for _, _, plan, _ in closed_loop(core, cfg, 6.0, src)])
        path[name] = np.abs(cmds).sum(axis=0) * cfg.horizon.dt_s  # (m, rad) commanded
    assert path["uncertain"][0] < path["exact"][0] and path["uncertain"][1] < path["exact"][1]


def test_overrides_of_a_profile_are_its_estimators_priors_and_none_when_exact():
    assert estimate_overrides(load_profile("ideal").localization) == []
    assert estimate_overrides(load_profile("realistic", ("localization",)).localization) == []
    loc = load_profile("realistic").localization
    cfg = MpcConfig.load(None, estimate_overrides(loc))
    assert cfg.estimate.active
    assert (cfg.estimate.speed_scale_std, cfg.estimate.yaw_rate_scale_std, cfg.estimate.icr_x_std_m) == (
        loc.speed_scale_std,
        loc.yaw_rate_scale_std,
        loc.icr_x_std_m,
    )
    assert estimate_overrides(Localization(enabled=False)) == []


def test_the_runner_hands_the_mpc_its_estimates_uncertainty_only_under_a_profile_that_has_one():
    from pathlib import Path

    from services.experiments.runner import RunSettings, mpc_overrides, service_commands

    def mpc_argv(settings):
        return service_commands("linear", "irm-grid", settings, "tcp/127.0.0.1:1", Path("r.mcap"))["mpc"]

    ideal = RunSettings(irm_map=Path("m.npz"))
    assert "--set" not in mpc_argv(ideal) and mpc_overrides(ideal) == []  # the ideal run's argv as it was
    real = RunSettings(irm_map=Path("m.npz"), fidelity="realistic")
    argv = mpc_argv(real)
    items = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    assert items == mpc_overrides(real) == estimate_overrides(load_profile("realistic").localization)
    assert mpc_overrides(RunSettings(fidelity="realistic", fidelity_off=("localization",))) == []


# A covariance of the size the `realistic` EKF holds while the base drives (σ ≈ 4 mm, 2 mrad), its yaw
# correlated with the position as a filter makes it
P_DRIVE = np.array([[1.6e-5, 2.0e-6, 3.0e-6], [2.0e-6, 1.9e-5, 4.0e-6], [3.0e-6, 4.0e-6, 4.0e-6]])
POSE_ON = ["estimate.pose_error_weight=4.0e6"]


def test_pose_terms_are_the_expected_ee_error_of_the_estimate_and_its_exact_derivatives():
    rng = np.random.default_rng(3)
    ee, base = rng.normal(0.0, 0.8, (6, 2)), rng.normal(0.0, 0.8, (6, 2))
    w = 2.5
    hess, grad, value = estimate_pose_terms(P_DRIVE, ee, base, w)
    # the EE moved by a base estimate error (δx, δy, δθ), exactly (a rotation about the base), sampled
    eps = rng.multivariate_normal(np.zeros(3), P_DRIVE, size=200_000)
    c, s = np.cos(eps[:, 2]), np.sin(eps[:, 2])
    for k in range(len(ee)):
        d = ee[k] - base[k]
        J = np.array([[1.0, 0.0, -d[1]], [0.0, 1.0, d[0]]])
        np.testing.assert_allclose(value[k], w * np.trace(J @ P_DRIVE @ J.T), rtol=1e-12)
        moved = np.stack((eps[:, 0] + c * d[0] - s * d[1] - d[0], eps[:, 1] + s * d[0] + c * d[1] - d[1]), 1)
        mc = w * np.mean(np.sum(moved**2, axis=1))
        assert abs(mc - value[k]) < 0.02 * value[k], (k, mc, value[k])  # MC's own error ~0.5 %
    # gradient and Hessian in the base's δx (position; the yaw does not enter), by central differences
    h = 1e-4
    for a in (0, 1):
        e = np.zeros(2)
        e[a] = h
        fd = (
            estimate_pose_terms(P_DRIVE, ee, base + e, w)[2]
            - estimate_pose_terms(P_DRIVE, ee, base - e, w)[2]
        ) / (2 * h)
        np.testing.assert_allclose(grad[:, a], fd, rtol=1e-6, atol=1e-12 * w)
        fd_h = (
            estimate_pose_terms(P_DRIVE, ee, base + e, w)[1]
            - estimate_pose_terms(P_DRIVE, ee, base - e, w)[1]
        ) / (2 * h)
        np.testing.assert_allclose(hess[:, :, a], fd_h, rtol=1e-6, atol=1e-12 * w)
    assert np.all(grad[:, 2] == 0.0) and np.all(hess[:, 2, :] == 0.0) and np.all(hess[:, :, 2] == 0.0)


def test_pose_term_is_off_without_a_covariance_and_adds_its_hessian_with_one():
    state = BaseState(0, *SCENARIO.base_start)
    ee = horizon(0)
    plans = {}
    for name, over, cov in (
        ("without", [], None), ("weighted_no_cov", POSE_ON, None), ("on", POSE_ON, P_DRIVE), ("zero_weight", ["estimate.pose_error_weight=0.0"], P_DRIVE),
    ):  # fmt: skip
        core, cfg = make_core(over)
        plans[name] = core.step(
            BaseState(0, *SCENARIO.base_start, pose_cov=cov), ee, BackendIrm.from_config(IRM, cfg.irm)
        )
        assert plans[name].ok
    base = plans["without"].solution.problem
    for name in ("weighted_no_cov", "zero_weight"):  # the exact estimate's QP, bit for bit
        p = plans[name].solution.problem
        np.testing.assert_array_equal(p.H, base.H)
        np.testing.assert_array_equal(p.g, base.g)
        assert "estimate_pose" not in plans[name].cost_terms
    # on: H grows by Gᵀ blockdiag(hess) G (dense form, z = δu), the term is reported and non-negative
    core, cfg = make_core(POSE_ON)
    _, u_bar, _ = core.nominal(state)
    T = ee.at(core._times(0))
    x_bar = dyn.rollout(state.pose, core._creep(u_bar, state.pose, T), cfg.horizon.dt_s)
    hess, _, value = estimate_pose_terms(P_DRIVE, T[1:, :2, 3], x_bar[1:, :2], cfg.estimate.pose_error_weight)
    A, B = dyn.jacobians(x_bar[:-1], core._creep(u_bar, state.pose, T), cfg.horizon.dt_s)
    N = core.n_steps
    G = dyn.condensed_sensitivity(A, B).reshape(N, 3, 2 * N)
    dH = np.einsum("kai,kab,kbj->ij", G, hess, G)
    on = plans["on"].solution.problem
    np.testing.assert_allclose(on.H - base.H, dH, rtol=1e-7, atol=1e-9 * np.abs(dH).max())
    assert plans["on"].cost_terms["estimate_pose"] >= 0.0
    assert plans["on"].cost_terms["estimate_pose"] <= float(np.sum(value)) * 1.5


def test_a_drifting_estimate_pulls_the_base_toward_the_lever_the_covariance_prefers():
    """With the yaw's variance large, the base keeps the EE closer (the lever costs EE error); the same
    loop without a covariance is today's."""
    P = P_DRIVE.copy()
    P[2, 2] = 1e-4  # 10 mrad: the lever dominates
    lever = {}
    for name, cov in (("exact", None), ("drifting", P)):
        core, cfg = make_core(POSE_ON)
        src = BackendIrm.from_config(IRM, cfg.irm)
        steps = list(closed_loop(core, cfg, 6.0, src, pose_cov=cov))
        assert all(plan.ok for _, _, plan, _ in steps)
        lever[name] = np.mean([np.hypot(*(ee.T_world_ee[0, :2, 3] - x[:2])) for _, x, _, ee in steps[20:]])
    assert lever["drifting"] < 0.9 * lever["exact"], lever
