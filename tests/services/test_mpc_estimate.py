"""The MPC's cost of motion to an uncertain base estimate (config.EstimateConfig): off under an exact
estimate (the QP bit for bit as without it), the input weights of its formula when on, less motion in a
closed loop, and the overrides a fidelity profile's localization gives."""

import numpy as np
import pytest

from services.mpc.config import EstimateConfig, MpcConfig, estimate_overrides
from services.mpc.core import BaseState, MpcCore
from services.mpc.costs import estimate_pose_terms, reach_gate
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
    r = core._estimate_r(x_bar, T, core._creep(u_bar, state.pose, T))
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
    # a gate the analytic IRM's scores here (0.48-0.68) cross: some steps in full, some faded, some off
    on = [*POSE_ON, "estimate.pose_score_floor=0.5", "estimate.pose_score_full=0.6"]
    for name, over, cov in (
        ("without", [], None), ("weighted_no_cov", on, None), ("on", on, P_DRIVE), ("zero_weight", ["estimate.pose_error_weight=0.0"], P_DRIVE),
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
    core, cfg = make_core(on)
    _, u_bar, _ = core.nominal(state)
    T = ee.at(core._times(0))
    x_bar = dyn.rollout(state.pose, core._creep(u_bar, state.pose, T), cfg.horizon.dt_s)
    e = cfg.estimate
    gate = reach_gate(plans["on"].irm_score[1:], e.pose_score_floor, e.pose_score_full)
    assert gate.max() == 1.0 and gate.min() == 0.0 and np.any((gate > 0.0) & (gate < 1.0)), gate
    hess, _, value = estimate_pose_terms(P_DRIVE, T[1:, :2, 3], x_bar[1:, :2], e.pose_error_weight * gate)
    A, B = dyn.jacobians(x_bar[:-1], core._creep(u_bar, state.pose, T), cfg.horizon.dt_s)
    N = core.n_steps
    G = dyn.condensed_sensitivity(A, B).reshape(N, 3, 2 * N)
    dH = np.einsum("kai,kab,kbj->ij", G, hess, G)
    p_on = plans["on"].solution.problem
    np.testing.assert_allclose(p_on.H - base.H, dH, rtol=1e-7, atol=1e-9 * np.abs(dH).max())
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


# the `realistic` filter's process noise (sim/fidelity/realistic.toml [localization]), in [estimate]
NOISE = [
    "estimate.long_var_m2_per_m=1e-5",
    "estimate.lat_var_m2_per_m=1e-5",
    "estimate.yaw_var_rad2_per_rad=1e-4",
    "estimate.yaw_var_rad2_per_m=1e-5",
]


def test_process_noise_cost_is_the_ee_error_the_filter_adds_and_touches_it_at_the_nominal_speed():
    from sim.estimator import BaseKalman, KalmanParams

    core, cfg = make_core(NOISE)
    e, dt = cfg.estimate, cfg.horizon.dt_s
    assert e.active and e.noise_active and not MpcConfig.load(None, ON).estimate.noise_active
    N = core.n_steps
    x_bar = np.zeros((N + 1, 3))
    x_bar[:, 2] = np.linspace(0.0, 0.8, N + 1)
    u_bar = np.stack((np.linspace(-0.3, 0.4, N), np.linspace(0.2, -0.01, N)), axis=1)  # standing steps too
    T = np.tile(np.eye(4), (N + 1, 1, 1))
    T[:, 0, 3], T[:, 1, 3] = 0.7, np.linspace(-0.4, 0.5, N + 1)
    r = core._estimate_r(x_bar, T, u_bar)
    d = T[:-1, :2, 3] - x_bar[:-1, :2]
    L2 = np.sum(d * d, axis=1)
    c_move = e.long_var_m2_per_m + e.lat_var_m2_per_m + L2 * e.yaw_var_rad2_per_m
    c_turn = L2 * e.yaw_var_rad2_per_rad
    a_v = np.maximum(np.abs(u_bar[:, 0]), e.noise_speed_floor_mps)
    a_w = np.maximum(np.abs(u_bar[:, 1]), e.noise_yaw_rate_floor_radps)
    np.testing.assert_allclose(r[:, 0], 0.5 * e.ee_error_weight * dt * c_move / a_v, rtol=1e-12)
    np.testing.assert_allclose(r[:, 1], 0.5 * e.ee_error_weight * dt * c_turn / a_w, rtol=1e-12)
    # the quadratic lies above w·dt·c·|u| everywhere (with its dropped constant) and touches it at ū
    u = np.linspace(-1.0, 1.0, 401)[:, None]
    lin = e.ee_error_weight * dt * c_move[None] * np.abs(u)
    quad = r[None, :, 0] * u**2 + 0.5 * e.ee_error_weight * dt * c_move[None] * a_v[None]
    assert np.all(quad >= lin - 1e-12 * np.abs(lin).max())
    np.testing.assert_allclose(r[:, 0] * a_v**2 * 2.0, e.ee_error_weight * dt * c_move * a_v, rtol=1e-12)
    # the filter's own process noise over one MPC step (its predict at 1 kHz, from P = 0), at the EE after
    # it: tr(J ΔP Jᵀ) = dt·(c_move·|v| + c_turn·|ω|) with the lever of each tick (a yaw error rotates the
    # rest of the step's motion too, so each tick's yaw noise reaches the EE by the lever it had then; the
    # QP takes the step's first lever, first order in the step's own motion); and sampled, the EE moved
    # exactly (a rotation)
    kf = BaseKalman(KalmanParams(1e-5, 1e-5, 1e-4, 1e-5, False, 0, 0, 0, 0, 0, 0, 0.0, 0.0))
    rng = np.random.default_rng(5)
    for k in (0, 7, 15):
        v, w_rate = 0.35, -0.25
        ee_xy = T[k, :2, 3]
        kf.reset(x_bar[k])
        lever2 = []
        for _ in range(int(round(dt / 1e-3))):
            lever2.append(np.sum((ee_xy - kf.x[:2]) ** 2))
            kf.predict(v * 1e-3, w_rate * 1e-3)
        d_end = ee_xy - kf.x[:2]
        J = np.array([[1.0, 0.0, -d_end[1]], [0.0, 1.0, d_end[0]]])
        L2_step = np.mean(lever2)
        exact = dt * abs(v) * (e.long_var_m2_per_m + e.lat_var_m2_per_m + L2_step * e.yaw_var_rad2_per_m)
        exact += dt * abs(w_rate) * L2_step * e.yaw_var_rad2_per_rad
        at_ee = np.trace(J @ kf.P @ J.T)
        np.testing.assert_allclose(at_ee, exact, rtol=1e-3)
        first_order = dt * (c_move[k] * abs(v) + c_turn[k] * abs(w_rate))
        np.testing.assert_allclose(at_ee, first_order, rtol=0.1)
        eps = rng.multivariate_normal(np.zeros(3), kf.P, size=200_000)
        c, s = np.cos(eps[:, 2]), np.sin(eps[:, 2])
        moved = np.stack(
            (
                eps[:, 0] + c * d_end[0] - s * d_end[1] - d_end[0],
                eps[:, 1] + s * d_end[0] + c * d_end[1] - d_end[1],
            ),
            1,
        )
        mc = np.mean(np.sum(moved**2, axis=1))
        assert abs(mc - at_ee) < 0.02 * at_ee, (k, mc, at_ee)


def test_process_noise_cost_holds_a_calibrated_base_back():
    """With the slip's σ calibrated to ~0 the σ cost vanishes; the process noise's does not."""
    calibrated = [
        "estimate.speed_scale_std=0.0023",
        "estimate.yaw_rate_scale_std=0.0061",
        "estimate.icr_x_std_m=0.0025",
    ]
    path = {}
    for name, over in (("calibrated", calibrated), ("with_noise", [*calibrated, *NOISE])):
        core, cfg = make_core(over)
        src = BackendIrm.from_config(IRM, cfg.irm)
        cmds = np.array([plan.cmd for _, _, plan, _ in closed_loop(core, cfg, 6.0, src)])
        path[name] = np.abs(cmds).sum(axis=0) * cfg.horizon.dt_s
    assert path["with_noise"][0] < path["calibrated"][0] and path["with_noise"][1] < path["calibrated"][1]


def test_reach_gate_fades_the_pose_term_with_the_irm_score():
    s = np.array([0.0, 0.5, 0.55, 0.6, 0.7, 0.9, 1.0])
    np.testing.assert_allclose(reach_gate(s, 0.5, 0.7), [0.0, 0.0, 0.25, 0.5, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(reach_gate(s, 0.6, 0.6), (s >= 0.6).astype(float))
    with pytest.raises(MpcError, match="pose_score_floor"):
        MpcConfig.load(None, ["estimate.pose_score_floor=0.8", "estimate.pose_score_full=0.6"])
    with pytest.raises(MpcError, match="pose_score"):
        MpcConfig.load(None, ["estimate.pose_score_full=1.5"])
    # every step below the floor: the QP is the one without a covariance, bit for bit
    state = BaseState(0, *SCENARIO.base_start)
    plans = {}
    for name, over, cov in (
        ("without", [], None),
        ("gated_off", [*POSE_ON, "estimate.pose_score_floor=1.0", "estimate.pose_score_full=1.0"], P_DRIVE),
    ):
        core, cfg = make_core(over)
        plans[name] = core.step(
            BaseState(0, *SCENARIO.base_start, pose_cov=cov), horizon(0), BackendIrm.from_config(IRM, cfg.irm)
        )
    assert np.all(plans["gated_off"].irm_score[1:] < 1.0)
    np.testing.assert_array_equal(plans["gated_off"].solution.problem.H, plans["without"].solution.problem.H)
    np.testing.assert_array_equal(plans["gated_off"].solution.problem.g, plans["without"].solution.problem.g)
    assert state.pose_cov is None


@pytest.mark.parametrize("weight", ["1.0e6", "4.0e6"])
def test_the_reach_gate_keeps_a_strong_pose_term_from_pulling_the_base_out_of_reach(weight):
    """Without an input cost of motion, a pose term this strong pulls the base to the lever the covariance
    prefers, where the IRM scores the arm's reach ~0; gated by the score it stays better placed. (Gated at
    the step's nominal pose, one tick's pull can still overshoot: not a hard bound.)"""
    score = {}
    for name, over in (
        ("ungated", ["estimate.pose_score_floor=0.0", "estimate.pose_score_full=0.0"]),
        ("gated", []),
    ):
        core, cfg = make_core([f"estimate.pose_error_weight={weight}", *over])
        src = BackendIrm.from_config(IRM, cfg.irm)
        steps = list(closed_loop(core, cfg, 6.0, src, pose_cov=P_DRIVE))
        assert all(plan.ok for _, _, plan, _ in steps)
        score[name] = np.mean([plan.irm_score[0] for _, _, plan, _ in steps[20:]])
    assert score["gated"] > score["ungated"] + 0.25, score
