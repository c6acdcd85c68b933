"""The MPC's cost of motion to an uncertain base estimate (config.EstimateConfig): off under an exact
estimate (the QP bit for bit as without it), the input weights of its formula when on, less motion in a
closed loop, and the overrides a fidelity profile's localization gives."""

import numpy as np
import pytest

from services.mpc.config import EstimateConfig, MpcConfig, estimate_overrides
from services.mpc.core import BaseState, MpcCore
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


@pytest.mark.parametrize("bad", ["estimate.speed_scale_std=-0.1", "estimate.ee_error_weight=nan"])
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
