"""The MPC core, driven synchronously: closed loops on the linear scenario, obstacles, every fallback
and every refusal of bad input."""

import dataclasses

import numpy as np
import pytest

from irm_model.backend import BaseGrid
from schemas import irmpc_pb2 as pb
from services.mpc.config import MpcConfig
from services.mpc.core import BaseState, MpcCore
from services.mpc.messages import plan_to_msg, state_from_msg
from services.mpc.obstacles import ObstacleMap
from services.planning import dynamics as dyn
from services.planning.errors import PlanningError
from services.planning.horizon import EeHorizon, Horizon
from services.planning.irm_guide import AnalyticIrm, BackendIrm, IrmGuide
from services.planning.qp import ProxQpSolver
from sim.physics import SimCore, base_command
from sim.robot import load_robot
from sim.scenario import load_scenario

ROBOT = load_robot()
SCENARIO = load_scenario("linear")
IRM = AnalyticIrm(ROBOT.T_base_armbase, ROBOT.model_hash)
DT_NS = 100_000_000


def horizon(t_ns, n=30, traj=SCENARIO.trajectory):
    times = t_ns + DT_NS * np.arange(n, dtype=np.int64)
    return EeHorizon(times, np.stack([traj.sample_world_T(t * 1e-9) for t in times]))


def make_core(overrides=(), obstacles=None, fallback_irm=None):
    cfg = MpcConfig.load(None, list(overrides))
    return MpcCore(cfg, ROBOT.base, ROBOT.model_hash, obstacles=obstacles, fallback_irm=fallback_irm), cfg


def closed_loop(core, cfg, seconds, irm, x0=None, traj=SCENARIO.trajectory, every=None, pose_cov=None):
    """Perfect unicycle under the commands (20 substeps a tick); yields (tick, x, plan, EE horizon).
    `pose_cov`: the estimate's covariance the states carry (None: an exact estimate)."""
    x = SCENARIO.base_start.copy() if x0 is None else np.asarray(x0, float)
    u = np.zeros(2)
    for i in range(int(round(seconds / cfg.horizon.dt_s))):
        t_ns = i * DT_NS
        ee = horizon(t_ns, traj=traj)
        plan = core.step(BaseState(t_ns, *x, *u, pose_cov=pose_cov), ee, irm)
        yield i, x.copy(), plan, ee
        u = plan.cmd
        for _ in range(20):
            x = dyn.step(x, u, cfg.horizon.dt_s / 20)


def test_closed_loop_linear_scenario_keeps_the_irm_score_high_within_limits():
    core, cfg = make_core()
    src = BackendIrm.from_config(IRM, cfg.irm)
    ratios, cmds = [], []
    for i, x, plan, ee in closed_loop(core, cfg, SCENARIO.duration_s, src):
        assert plan.status == "solved" and plan.fallback == (), (i, plan.status, plan.fallback)
        cmds.append(plan.cmd)
        if i % 25 == 0:
            best = IRM.slice(ee.T_world_ee[0], BaseGrid.around(x[0], x[1], 2.0, 0.05, 32)).max()
            ratios.append(IRM.score(ee.T_world_ee[:1], x[None])[0] / best)
    assert np.mean(ratios) >= 0.8
    cmds = np.array(cmds)
    b = core.bounds
    assert np.all(cmds >= b.u_min - 1e-9) and np.all(cmds <= b.u_max + 1e-9)
    assert np.all(np.abs(np.diff(cmds, axis=0)) <= b.du_max + 1e-6)
    assert x[0] > 2.5  # it followed the EE along the line (3 m)


def test_plan_is_consistent_and_reproducible():
    runs = []
    for _ in range(2):
        core, cfg = make_core()
        src = BackendIrm.from_config(IRM, cfg.irm)
        runs.append([p for _, _, p, _ in closed_loop(core, cfg, 3.0, src)])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.inputs, b.inputs)
    p = runs[0][-1]
    N = core.n_steps
    assert p.states.shape == (N + 1, 3) and p.inputs.shape == (N, 2) and p.refs.shape == (N + 1, 3)
    np.testing.assert_allclose(p.states, dyn.rollout(p.states[0], p.inputs, cfg.horizon.dt_s))
    assert set(p.cost_terms) == {"tracking", "terminal", "input", "rate", "irm", "trust"}
    assert set(p.timing_ms) == {"irm", "linearize", "qp", "tick"}
    assert p.solution.kkt_ok(1e-6)
    assert p.irm_backend == "analytic" and np.all(p.times_ns == p.stamp_ns + DT_NS * np.arange(N + 1))


def test_sparse_formulation_gives_the_dense_plan():
    plans = {}
    for form in ("dense", "sparse"):
        core, cfg = make_core([f'solver.formulation="{form}"', "solver.eps_abs=1e-10"])
        src = BackendIrm.from_config(IRM, cfg.irm)
        plans[form] = [p for _, _, p, _ in closed_loop(core, cfg, 1.0, src)]
        assert all(p.solution.problem.kind == form for p in plans[form])
    for a, b in zip(plans["dense"], plans["sparse"], strict=True):
        np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-6)


@pytest.mark.parametrize(
    "obstacles",
    [
        ObstacleMap(circles=np.array([[1.5, -0.55, 0.25]])),  # a post that juts into the base's lane
        ObstacleMap(boxes=np.array([[2.0, 0.56, 0.05, 0.6, 0.1]])),  # a low wall beside it, askew
    ],
    ids=["post", "wall"],
)
def test_obstacles_beside_the_path_are_passed_without_contact(obstacles):
    core, cfg = make_core(obstacles=obstacles)
    src = BackendIrm.from_config(IRM, cfg.irm)
    on_line = core.clearance_m(np.column_stack((np.linspace(0, 3.5, 200), np.zeros((200, 2)))))
    assert on_line.min() < cfg.obstacles.margin_m  # staying on the EE's line would violate the margin
    clear = []
    for _, x, plan, _ in closed_loop(core, cfg, SCENARIO.duration_s, src):
        clear.append(core.clearance_m(x[None])[0])
        assert plan.ok, (plan.status, plan.fallback)
    assert min(clear) > 0.0  # no contact of the footprint
    assert min(clear) > cfg.obstacles.margin_m - 0.01  # the margin holds (to the linearization's error)
    assert x[0] > 2.5  # and the base got past


def _run_ticks(core, ticks, irm, x=(0.0, 0.0, 0.0), start=0):
    out = []
    for i in range(start, start + ticks):
        out.append(core.step(BaseState(i * DT_NS, *x), horizon(i * DT_NS), irm))
    return out


def test_irm_fallback_chain_last_map_then_grid_then_hold():
    core, cfg = make_core(["irm.max_age_s=0.3"], fallback_irm=None)
    src = BackendIrm.from_config(IRM, cfg.irm)
    assert _run_ticks(core, 1, None)[0].fallback == ("hold",)  # nothing at all yet: hold
    p = _run_ticks(core, 1, src, start=1)[0]
    assert p.fallback == () and p.irm_backend == "analytic"
    later = _run_ticks(core, 5, None, start=2)
    assert [q.fallback for q in later[:3]] == [("last_map",)] * 3  # up to 0.3 s old
    assert later[3].fallback == ("hold",)
    hold = later[-1]
    assert np.allclose(hold.refs, hold.states[0]) and hold.cost_terms["irm"] == 0.0
    # with an in-process backend as the last resort
    core2, _ = make_core(["irm.max_age_s=0.3"], fallback_irm=BackendIrm.from_config(IRM, cfg.irm))
    _run_ticks(core2, 1, src)
    seq = _run_ticks(core2, 5, None, start=1)
    assert [q.fallback for q in seq] == [("last_map",)] * 3 + [("analytic",)] * 2
    assert all(q.ok for q in seq)


def test_irm_answer_for_another_robot_is_refused_and_the_base_holds():
    core, cfg = make_core()
    src = BackendIrm.from_config(IRM, cfg.irm)
    other = AnalyticIrm(ROBOT.T_base_armbase, "0000000000000000")
    plan = _run_ticks(core, 1, BackendIrm.from_config(other, cfg.irm))[0]
    assert plan.fallback == ("irm_refused:wrong_robot:0000000000000000", "hold")
    assert np.allclose(plan.cmd, 0.0, atol=1e-5)  # 5e-6 m/s: the QP's tolerance on the weak hold pull
    # a malformed answer is refused the same way, then the last good one is used
    _run_ticks(core, 1, src, start=1)
    guide = src(horizon(2 * DT_NS).at(2 * DT_NS + DT_NS * np.arange(21)), np.zeros((21, 3)), 2 * DT_NS, DT_NS)
    bad = dataclasses.replace(guide, grad=np.full((21, 3), np.nan))
    p = core.step(BaseState(2 * DT_NS, 0.0, 0.0, 0.0), horizon(2 * DT_NS), bad)
    assert p.fallback == ("irm_refused:nan", "last_map") and p.ok


def test_failing_irm_backend_is_a_missing_answer_not_a_crash():
    core, _ = make_core()

    def broken(*_):
        raise RuntimeError("map file gone")

    p = _run_ticks(core, 1, broken)[0]
    assert p.fallback == ("irm_refused:error:RuntimeError", "hold")


def test_bad_input_is_refused_and_the_base_held():
    core, cfg = make_core()
    src = BackendIrm.from_config(IRM, cfg.irm)
    for _, _, p, _ in closed_loop(core, cfg, 4.0, src):  # noqa: B007 - the last plan is used
        pass
    moving = p.cmd.copy()
    assert abs(moving[0]) > 0.02
    t = 41 * DT_NS
    # NaN in the EE horizon
    ee = horizon(t)
    T = ee.T_world_ee.copy()
    T[3, 0, 3] = np.nan
    p = core.step(BaseState(t, 1.0, 0.0, 0.0, *moving), EeHorizon(ee.sim_time_ns, T), src)
    assert p.status == "refused" and p.reason.startswith("bad_ee_horizon:nan") and p.fallback == ("hold",)
    assert abs(p.cmd[0]) < abs(moving[0])  # braking within the rate limit
    assert abs(p.cmd[0] - moving[0]) <= core.bounds.du_max[0] + 1e-12
    # a stale state (older than the timeout relative to the newest sim time seen)
    p = core.step(BaseState(t, 1.0, 0.0, 0.0), horizon(t), src, now_ns=t + int(0.5e9))
    assert p.status == "refused" and p.reason == "stale_state"
    # a state going back in time
    p = core.step(BaseState(t - 10 * DT_NS, 1.0, 0.0, 0.0), horizon(t), src)
    assert p.status == "refused" and p.reason == "stale_state"
    # a NaN state
    p = core.step(BaseState(t, np.nan, 0.0, 0.0), horizon(t), src)
    assert p.status == "refused" and p.reason == "bad_state" and np.all(np.isfinite(p.states))
    # unordered EE times
    p = core.step(BaseState(t, 1.0, 0.0, 0.0), EeHorizon(ee.sim_time_ns[::-1], ee.T_world_ee), src)
    assert p.reason.startswith("bad_ee_horizon:times")
    # and it recovers on good input
    p = core.step(BaseState(t, 1.0, 0.0, 0.0, *p.cmd), horizon(t), src)
    assert p.ok and p.fallback == ()


def test_failed_qp_follows_the_shifted_plan_for_n_ticks_then_stops():
    core, cfg = make_core(["horizon.n_steps=10"])
    src = BackendIrm.from_config(IRM, cfg.irm)
    for _, _, p, _ in closed_loop(core, cfg, 3.0, src):  # noqa: B007 - the last plan is used
        pass
    good = core.last_plan
    core.solver = ProxQpSolver(eps_abs=1e-300, max_iter=1)  # can never converge
    x = p.states[1]
    out = []
    for k in range(1, 14):
        t = good.stamp_ns + k * DT_NS
        out.append(core.step(BaseState(t, *x), horizon(t), src))
    assert all(q.status == "max_iter" for q in out)
    assert [q.fallback for q in out[:9]] == [("shifted_plan",)] * 9
    for k, q in enumerate(out[:9], start=1):
        np.testing.assert_array_equal(q.cmd, good.inputs[k])  # the old plan, shifted
        assert q.solution is not None and q.solution.problem is not None  # the failed QP is kept
    assert all(q.fallback == ("stop",) for q in out[9:])
    assert np.allclose(out[-1].cmd, 0.0)


def test_state_between_plan_steps_shifts_by_time():
    core, cfg = make_core()
    src = BackendIrm.from_config(IRM, cfg.irm)
    _run_ticks(core, 3, src)
    plan = core.last_plan
    half = plan.stamp_ns + DT_NS // 2  # a faster tick rate than the MPC step
    _, u_bar, x_bar = core.nominal(BaseState(half, *plan.states[0]))
    np.testing.assert_array_equal(u_bar, plan.inputs)
    _, u_bar, _ = core.nominal(BaseState(plan.stamp_ns + DT_NS, *plan.states[1]))
    np.testing.assert_array_equal(u_bar[:-1], plan.inputs[1:])
    np.testing.assert_array_equal(u_bar[-1], plan.inputs[-1])


def test_ee_horizon_resampling():
    ee = horizon(0, n=5)
    T = ee.at(np.array([-DT_NS, 0, DT_NS // 2, 10 * DT_NS]))
    np.testing.assert_allclose(T[0], ee.T_world_ee[0])  # held before the start
    np.testing.assert_allclose(T[1], ee.T_world_ee[0])
    np.testing.assert_allclose(T[2, :3, 3], 0.5 * (ee.T_world_ee[0, :3, 3] + ee.T_world_ee[1, :3, 3]))
    np.testing.assert_allclose(T[3], ee.T_world_ee[-1])  # held past the end
    assert EeHorizon(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))).problem().startswith("shape")


def test_config_file_overrides_and_errors():
    from services.mpc.errors import MpcError

    cfg = MpcConfig.load()
    assert cfg.horizon.n_steps == 20 and cfg.horizon.dt_s == 0.1
    cfg = MpcConfig.load(None, ["horizon.n_steps=30", 'irm.yaw_reference="free"'])
    assert cfg.horizon.n_steps == 30 and cfg.irm.yaw_reference == "free"
    with pytest.raises(MpcError, match="valid: command_period_s, dt_s, n_steps"):
        MpcConfig.load(None, ["horizon.steps=30"])
    with pytest.raises(MpcError, match="valid: horizon"):
        MpcConfig.from_dict({"nope": {}})
    with pytest.raises(MpcError, match="yaw_reference"):
        MpcConfig.load(None, ['irm.yaw_reference="north"'])
    with pytest.raises(MpcError, match="table.key=value"):
        MpcConfig.load(None, ["n_steps=3"])
    core, _ = make_core(["limits.v_max_mps=0.5"])
    np.testing.assert_allclose(core.bounds.u_max, [0.5, ROBOT.base.omega_max_radps])
    np.testing.assert_allclose(
        core.bounds.du_max, [ROBOT.base.a_max_mps2 * 0.1, ROBOT.base.alpha_max_radps2 * 0.1]
    )
    assert MpcConfig.load(None, ["horizon.n_steps=80"]).use_sparse


def test_first_step_rate_limit_is_the_bases_over_one_command_period():
    """At 20 Hz commands with a 0.1 s MPC step, the first change from the last command must be what the
    base can do in 0.05 s: limited per MPC step, the stream asked for twice its acceleration."""
    from services.mpc.errors import MpcError

    ee = horizon(0, traj=SCENARIO.trajectory)
    far = EeHorizon(ee.sim_time_ns, ee.T_world_ee.copy())
    far.T_world_ee[:, 0, 3] += 3.0  # the EE far ahead: the MPC wants to accelerate at once
    a_max = ROBOT.base.a_max_mps2
    firsts = {}
    for period in (None, 0.05):
        # a strong pull toward the centroid, so the plan wants more than the rate limit allows
        strong = ["weights.q_xy=4.0"]
        core, cfg = make_core(strong if period is None else [*strong, f"horizon.command_period_s={period}"])
        plan = core.step(BaseState(0, 0.0, 0.0, 0.0, 0.0, 0.0), far, BackendIrm.from_config(IRM, cfg.irm))
        assert plan.status == "solved"
        firsts[period] = abs(plan.cmd[0])
        np.testing.assert_allclose(core.bounds.du0_max[0], a_max * (period or 0.1))
    assert firsts[0.05] <= a_max * 0.05 + 1e-8  # to the QP's eps_abs
    assert firsts[None] > a_max * 0.05 + 1e-3  # without it the first step takes the whole MPC step's
    with pytest.raises(MpcError, match="command_period_s"):
        MpcConfig.load(None, ["horizon.command_period_s=0.2"])


def test_irm_model_is_centred_on_the_guides_poses_not_on_the_crept_linearization():
    """A standing base on a flat IRM (zero gradient, the centroid where it stands) stays put: the guide is
    asked at the nominal poses (`nominal`), the QP linearizes at crept ones, and φ's curvature must not pull
    the plan toward the creep."""
    core, cfg = make_core()
    t_ns, x0 = 0, np.array([0.0, 0.0, 0.0])
    state = BaseState(t_ns, *x0, 0.0, 0.0)
    times, _, x_nom = core.nominal(state)
    K = len(times)
    assert np.allclose(x_nom, x0)  # standing: the nominal does not move (the creep is step()'s own)
    guide = IrmGuide(
        base_xy_yaw=x_nom, score=np.full(K, 0.9), grad=np.zeros((K, 3)), centroid=x_nom.copy(),
        stamp_ns=t_ns, dt_ns=DT_NS, backend="analytic", robot_hash=ROBOT.model_hash,
    )  # fmt: skip
    ee = horizon(t_ns, traj=SCENARIO.trajectory)  # the EE ahead of the base: the creep goes forward
    plan = core.step(state, ee, guide)
    assert plan.status == "solved" and plan.fallback == ()
    assert np.allclose(plan.cmd, 0.0, atol=1e-6), plan.cmd
    assert np.allclose(plan.states[-1], x0, atol=1e-5)


# ---------------------------------------------------------------------------------- the omni base


def _held_reference(goal):
    """An IRM source whose centroid is `goal` (3,) at every step, flat score (no gradient)."""

    def source(T_ee, x_bar, stamp_ns, dt_ns):
        K = len(x_bar)
        return IrmGuide(
            x_bar.copy(), np.full(K, 0.9), np.zeros((K, 3)), np.tile(goal, (K, 1)), stamp_ns, dt_ns,
            "analytic", ROBOT.model_hash,
        )  # fmt: skip

    return source


def test_omni_core_drives_the_holonomic_base_sideways_to_its_reference():
    cfg = MpcConfig.load(None, [])
    core = MpcCore(cfg, ROBOT.base, ROBOT.model_hash, base_kind="omni")
    assert core.model is dyn.OMNI and core.bounds.u_max.shape == (3,)
    x = np.array([1.0, -0.5, 0.3])
    goal = x + [-0.6 * np.sin(0.3), 0.6 * np.cos(0.3), 0.0]  # 0.6 m to the base's left
    src, u, cmds = _held_reference(goal), np.zeros(3), []
    for i in range(130):  # 13 s: the unicycle's weights settle it with one overshoot of ~5 cm
        t_ns = i * DT_NS
        plan = core.step(BaseState(t_ns, *x, u[0], u[2], u[1]), horizon(t_ns), src)
        assert plan.status == "solved" and plan.inputs.shape == (core.n_steps, 3), (i, plan.status)
        np.testing.assert_allclose(plan.states, dyn.omni_rollout(plan.states[0], plan.inputs, 0.1))
        assert plan.cmd_twist == tuple(float(c) for c in plan.cmd[[0, 1, 2]])
        u = plan.cmd
        cmds.append(u)
        for _ in range(20):
            x = dyn.omni_step(x, u, cfg.horizon.dt_s / 20)
    cmds = np.array(cmds)
    b = core.bounds
    assert np.all(cmds >= b.u_min - 1e-9) and np.all(cmds <= b.u_max + 1e-9)
    assert np.all(np.abs(np.diff(cmds, axis=0)) <= b.du_max + 1e-6)
    assert np.max(cmds[:, 1]) > 0.1  # it went sideways ...
    assert np.max(np.abs(cmds[:, [0, 2]])) < 0.01  # ... neither forward nor turning (a unicycle must)
    np.testing.assert_allclose(x, goal, atol=0.01)


def test_the_unicycle_core_follows_the_robot_base_kind_and_refuses_an_unknown_one():
    core, _ = make_core()
    assert core.base_kind == "skid_steer" and core.model is dyn.UNICYCLE and core.bounds.u_max.shape == (2,)
    omni_base = dataclasses.replace(ROBOT.base, kind="omni")
    assert MpcCore(MpcConfig(), omni_base, ROBOT.model_hash).model is dyn.OMNI
    with pytest.raises(PlanningError, match="base kind 'legs'"):
        MpcCore(MpcConfig(), ROBOT.base, ROBOT.model_hash, base_kind="legs")


def test_omni_plan_message_carries_vy_and_the_unicycle_one_none():
    omni = MpcCore(MpcConfig(), ROBOT.base, ROBOT.model_hash, base_kind="omni")
    goal = SCENARIO.base_start + [0.0, 0.4, 0.0]
    plan = omni.step(BaseState(0, *SCENARIO.base_start), horizon(0), _held_reference(goal))
    msg = plan_to_msg(plan)
    np.testing.assert_array_equal(msg.v, plan.inputs[:, 0])
    np.testing.assert_array_equal(msg.vy, plan.inputs[:, 1])
    np.testing.assert_array_equal(msg.omega, plan.inputs[:, 2])
    assert plan.cmd_twist == (plan.cmd[0], plan.cmd[1], plan.cmd[2]) and plan.cmd[1] > 0
    core, _ = make_core()
    plan = core.step(BaseState(0, *SCENARIO.base_start), horizon(0), IRM)
    msg = plan_to_msg(plan)
    assert len(msg.vy) == 0 and plan.cmd_twist == (plan.cmd[0], 0.0, plan.cmd[1])
    np.testing.assert_array_equal(msg.omega, plan.inputs[:, 1])
    # the measured sideways speed is the state's base_v_lateral, the omni base's vy
    state = pb.RobotState(base_v=0.1, base_omega=0.2, base_v_lateral=0.3)
    assert state_from_msg(state).vy_mps == 0.3


def test_omni_core_drives_the_sims_omni_base_sideways():
    """The omni MPC in a loop with the MuJoCo base (SimCore, base kind omni; the arm holds), at 10 Hz."""
    omni_robot = dataclasses.replace(ROBOT, base=dataclasses.replace(ROBOT.base, kind="omni"))
    core = MpcCore(MpcConfig(), omni_robot.base, ROBOT.model_hash)
    start = np.array([0.0, 0.0, 0.2])
    sim = SimCore(robot=omni_robot, base_start=start)
    goal = start + [-0.5 * np.sin(0.2), 0.5 * np.cos(0.2), 0.0]  # 0.5 m to the base's left
    src, st = _held_reference(goal), sim.state
    for k in range(12_000):
        cmd = None
        if k % 100 == 0:
            measured = BaseState(
                st.sim_time_ns, *st.base_pose, st.base_v_mps, st.base_omega_radps, st.base_v_lateral_mps
            )
            plan = core.step(measured, horizon(st.sim_time_ns), src)
            assert plan.status == "solved", (k, plan.status)
            v, vy, omega = plan.cmd_twist
            cmd = base_command(v, omega, vy)
        st = sim.step(None, cmd)
    assert sim.counters.base_rejected == 0 and sim.counters.base_clamped == 0
    np.testing.assert_allclose(st.base_pose, goal, atol=0.02)


def test_omni_refusals_brake_all_three_inputs_and_the_delay_is_predicted_under_vy():
    core = MpcCore(MpcConfig(), ROBOT.base, ROBOT.model_hash, base_kind="omni", cmd_delay_ns=50_000_000)
    goal = SCENARIO.base_start + [0.0, 0.6, 0.0]
    x0 = SCENARIO.base_start
    start = core.begin(BaseState(0, *x0), Horizon(0, horizon(0), np.zeros(3)), 0)
    plan = core.finish(_held_reference(goal))
    assert plan.ok and plan.cmd[1] > 0
    # the next tick plans from the state rolled forward 50 ms under that (vx, vy, ω)
    start = core.begin(BaseState(100_000_000, *x0), Horizon(0, horizon(0), np.zeros(3)), 100_000_000)
    np.testing.assert_allclose(start.state.pose, dyn.omni_step(x0, plan.cmd, 0.05))
    assert (start.state.v_mps, start.state.vy_mps, start.state.omega_radps) == plan.cmd_twist
    core.finish(_held_reference(goal))
    held = core.step(BaseState(200_000_000, np.nan, 0.0, 0.0), horizon(0))
    assert held.status == "refused" and held.reason == "bad_state" and held.inputs.shape == (core.n_steps, 3)
    assert np.all(np.abs(held.inputs[-1]) == 0) and np.all(
        np.abs(np.diff(held.inputs, axis=0)) <= core.bounds.du_max + 1e-12
    )


def test_orthonormality_error_is_the_numpy_maximum():
    from services.planning.horizon import orthonormality_error

    rng = np.random.default_rng(0)
    for K in (1, 5, 40):
        T = rng.normal(size=(K, 4, 4)) * rng.uniform(0, 2)
        R = T[:, :3, :3]
        want = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max()
        np.testing.assert_allclose(orthonormality_error(T), want, rtol=1e-14)
        np.testing.assert_allclose(orthonormality_error(R), want, rtol=1e-14)
    assert orthonormality_error(np.zeros((0, 4, 4))) == 0.0
    assert orthonormality_error(np.tile(np.eye(4), (3, 1, 1))) == 0.0
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, 0, 0] = np.nan
    assert np.isnan(orthonormality_error(T))


def _irm_terms_numpy(guide, x_bar, curv):
    """The numpy code `irm_terms`' kernel replaced: recentred score, x̂ and the φ model."""
    score, _, _ = guide.recentred(x_bar)
    x_ref = guide.centroid.copy()
    x_ref[:, 2] = x_bar[:, 2] + dyn.wrap_angle(x_ref[:, 2] - x_bar[:, 2])
    return (score, x_ref, *MpcCore._phi_model(guide, x_bar, curv))


@pytest.mark.parametrize("seed", range(6))
def test_irm_terms_kernel_is_the_numpy_code_bit_for_bit(seed):
    from services.mpc.core import irm_terms

    rng = np.random.default_rng(seed)
    K = (21, 1, 5, 21, 41, 300)[seed]
    x_bar = rng.uniform([-5, -5, -9], [5, 5, 9], (K, 3))
    base = x_bar + rng.normal(0, 0.05, (K, 3))
    base[::4] = x_bar[::4]  # d = 0 (and -0 products below)
    base[1::6, 2] += 2 * np.pi  # yaw wrapped
    grad = rng.normal(0, 3, (K, 3))
    grad[::3, 1] = -0.0
    score = rng.uniform(-0.2, 1.2, K).clip(0, 1)
    score[::5] = rng.choice([0.0, 1.0, 0.999], len(score[::5]))
    centroid = base + rng.normal(0, 0.3, (K, 3))
    centroid[::2, 2] += rng.choice([-4, 4], len(centroid[::2])) * np.pi
    W = rng.normal(size=(K, 3, 3))
    curv = np.einsum("kij,klj->kil", W, W)
    curv[::3] = 0.0
    guide = IrmGuide(base, score, grad, centroid, 0, 100_000_000)
    got, want = irm_terms(guide, x_bar, curv), _irm_terms_numpy(guide, x_bar, curv)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_array_equal(g, w)
        assert not np.any(np.signbit(g) != np.signbit(w))
    # other layouts take the numpy code
    got = irm_terms(guide, np.asfortranarray(x_bar), curv)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
