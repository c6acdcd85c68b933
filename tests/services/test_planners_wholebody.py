"""The wholebody planner: every linearization against finite differences (the Panda's 7 joints and the
UR5's 6), the QP as a value and its solution's KKT conditions, a second solver on the same QP, and a closed
loop on the kinematic model."""

import dataclasses
import functools

import numpy as np
import pytest
import qpsolvers
from scipy.spatial.transform import Rotation

from services.planner.errors import PlannerError
from services.planner.wholebody import (
    DEFAULT_CONFIG_PATH,
    OCS2_WEIGHTS,
    WEIGHT_CHANGES,
    WholeBodyConfig,
    WholeBodyMpc,
    arm_weights,
    build_qp,
    evaluate_cost,
    linearize,
    shift_index,
)
from services.planner.wholebody_model import (
    WholeBodyKinematics,
    orientation_error,
    rollout,
    state_sensitivity,
    unicycle_jacobians,
    unicycle_step,
)
from services.planning import dynamics as dyn
from services.planning.qp import ProxQpSolver, QpError, QpProblem, WarmStartMode
from sim.robot import load_robot
from sim.trajectory import matrix_to_quat

SEED = 20260514
H_FD = 1e-6
NU = 9  # (v, ω, q̇_1..q̇_7): the Panda on its unicycle base, the `robot` fixture
ROBOTS = ("panda_scout", "ur5_omni")  # 7 joints and 6: every linearization is checked on both


@functools.cache
def robot_and_kin(name):
    robot = load_robot(name)
    return robot, WholeBodyKinematics(robot)


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def kin(robot):
    return WholeBodyKinematics(robot)


@pytest.fixture(params=ROBOTS)
def any_robot(request):
    """(robot, its WholeBodyKinematics) for each of ROBOTS."""
    return robot_and_kin(request.param)


def random_state(rng, robot):
    base = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
    q = rng.uniform(robot.q_lower + 0.1, robot.q_upper - 0.1)
    return base, q


def perturbed_reference(rng, kin, base, q, max_angle_rad=2.0):
    """A reference pose near the EE: up to 0.3 m away and max_angle_rad rotated (well short of π)."""
    T = kin.ee_pose(base, q)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T_ref = np.eye(4)
    T_ref[:3, :3] = Rotation.from_rotvec(axis * rng.uniform(0, max_angle_rad)).as_matrix() @ T[:3, :3]
    T_ref[:3, 3] = T[:3, 3] + rng.uniform(-0.3, 0.3, 3)
    return T_ref


def central_diff(f, x, h=H_FD):
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = h
        cols.append((f(x + d) - f(x - d)) / (2 * h))
    return np.stack(cols, axis=-1)


def line_reference(T0, speed_mps=0.15, length_m=3.0, hold_s=2.0, height_m=0.8):
    """EE along world x: held for hold_s at (x0, y0, height), then length_m at speed, orientation of T0."""
    p0 = np.array([T0[0, 3], T0[1, 3], height_m])
    duration_s = length_m / speed_mps

    def ref(t):
        T = np.eye(4)
        T[:3, :3] = T0[:3, :3]
        T[:3, 3] = p0 + [speed_mps * np.clip(t - hold_s, 0.0, duration_s), 0.0, 0.0]
        return T

    return ref, hold_s, duration_s


# ---------------------------------------------------------------- linearizations vs finite differences


def test_unicycle_jacobians_match_finite_differences():
    rng = np.random.default_rng(SEED)
    for trial in range(50):
        x = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi)])
        u = np.array([rng.uniform(-1.5, 1.5), 0.0 if trial < 5 else rng.uniform(-1, 1)])  # ω = 0 included
        dt = rng.uniform(0.02, 0.2)
        A, B = unicycle_jacobians(x, u, dt)
        np.testing.assert_allclose(
            A, central_diff(lambda xx, u=u, dt=dt: unicycle_step(xx, u, dt), x), atol=1e-8
        )
        np.testing.assert_allclose(
            B, central_diff(lambda uu, x=x, dt=dt: unicycle_step(x, uu, dt), u), atol=1e-8
        )


def test_state_sensitivity_matches_finite_differences_of_the_rollout(any_robot):
    robot, _ = any_robot
    rng = np.random.default_rng(SEED + 1)
    n, dt = 8, 0.1
    nx, nu = 3 + robot.n_joints, 2 + robot.n_joints
    base0, q0 = random_state(rng, robot)
    U = rng.uniform(-1, 1, (n, nu))
    base, q = rollout(base0, q0, U, dt)
    assert q.shape == (n + 1, robot.n_joints)
    S = state_sensitivity(base, U, dt).reshape(n, nx, n * nu)

    def states(flat):
        b, q = rollout(base0, q0, flat.reshape(n, nu), dt)
        return np.concatenate((b[1:], q[1:]), axis=1)  # (N, 3 + n)

    np.testing.assert_allclose(S, central_diff(states, U.reshape(-1)), atol=1e-7)
    assert np.all(S.reshape(n, nx, n, nu)[np.triu_indices(n, k=1)[0], :, np.triu_indices(n, k=1)[1]] == 0)


def test_world_ee_jacobian_matches_finite_differences(any_robot):
    robot, kin = any_robot
    rng = np.random.default_rng(SEED + 2)
    for _ in range(20):
        base, q = random_state(rng, robot)
        s = np.concatenate((base, q))
        T, J = kin.ee_jacobian(base, q)
        assert J.shape == (6, 3 + robot.n_joints)
        np.testing.assert_allclose(T, kin.ee_pose(base, q), atol=1e-12)
        J_pos = central_diff(lambda ss: kin.ee_pose(ss[:3], ss[3:])[:3, 3], s)
        np.testing.assert_allclose(J[:3], J_pos, atol=1e-7)

        def rot_log(ss, T=T):
            return Rotation.from_matrix(kin.ee_pose(ss[:3], ss[3:])[:3, :3] @ T[:3, :3].T).as_rotvec()

        np.testing.assert_allclose(J[3:], central_diff(rot_log, s), atol=1e-7)


def test_ee_error_jacobian_matches_finite_differences(any_robot):
    robot, kin = any_robot
    rng = np.random.default_rng(SEED + 3)
    for _ in range(20):
        base, q = random_state(rng, robot)
        T_ref = perturbed_reference(rng, kin, base, q)
        s = np.concatenate((base, q))
        e, E = kin.ee_error_jacobian(base, q, T_ref)
        np.testing.assert_allclose(e, kin.ee_error(base, q, T_ref), atol=1e-12)
        E_fd = central_diff(lambda ss, T_ref=T_ref: kin.ee_error(ss[:3], ss[3:], T_ref), s)
        np.testing.assert_allclose(E, E_fd, atol=1e-7)


def test_orientation_error_is_ocs2_quaternion_distance():
    """vec(q_ref ⊗ q_ee⁻¹) = sin(θ/2)·axis of R_ref R_eeᵀ; zero when aligned; sign-free in q."""
    rng = np.random.default_rng(SEED + 4)
    for _ in range(20):
        R_ee = Rotation.random(random_state=rng).as_matrix()
        rotvec = rng.normal(size=3)
        rotvec *= rng.uniform(0, 3.0) / np.linalg.norm(rotvec)
        R_ref = Rotation.from_rotvec(rotvec).as_matrix() @ R_ee
        e, _ = orientation_error(R_ee, R_ref)
        theta = np.linalg.norm(rotvec)
        np.testing.assert_allclose(e, np.sin(theta / 2) * rotvec / theta, atol=1e-10)
        np.testing.assert_allclose(orientation_error(R_ee, R_ee)[0], 0.0, atol=1e-12)


def test_quaternion_from_matrix_matches_scipy_in_every_branch():
    rng = np.random.default_rng(SEED + 5)
    mats = [Rotation.random(random_state=rng).as_matrix() for _ in range(200)]
    mats += [Rotation.from_rotvec(np.pi * np.eye(3)[i]).as_matrix() for i in range(3)]  # trace = -1 cases
    for R in mats:
        q = matrix_to_quat(R)  # the planner's (orientation_error)
        ref = Rotation.from_matrix(R).as_quat()  # xyzw
        ref = np.roll(ref, 1)
        ref = ref if ref[0] >= 0 else -ref
        assert abs(abs(q @ ref) - 1.0) < 1e-12
        assert q[0] >= 0


def test_linearized_ee_errors_match_finite_differences_through_the_rollout(any_robot):
    """ES_k = ∂e_{k+1}/∂U: the chain of the EE error Jacobian and the state sensitivity."""
    robot, kin = any_robot
    rng = np.random.default_rng(SEED + 6)
    n, dt, nu = 6, 0.1, 2 + robot.n_joints
    base0, q0 = random_state(rng, robot)
    refs = np.stack([perturbed_reference(rng, kin, base0, q0, 0.5) for _ in range(n + 1)])
    U = rng.uniform(-0.5, 0.5, (n, nu))
    lin = linearize(kin, base0, q0, refs, U, dt)
    assert lin.n_base == 2 and lin.ee_error_jac.shape == (n, 6, n * nu)

    def errors(flat):
        b, q = rollout(base0, q0, flat.reshape(n, nu), dt)
        return np.stack([kin.ee_error(b[k], q[k], refs[k]) for k in range(1, n + 1)])

    np.testing.assert_allclose(lin.ee_error[1:], errors(U.reshape(-1)), atol=1e-12)
    np.testing.assert_allclose(lin.ee_error_jac, central_diff(errors, U.reshape(-1)), atol=1e-7)


# ---------------------------------------------------------------- the QP as a value


@pytest.fixture(scope="module")
def mpc(robot):
    return WholeBodyMpc(WholeBodyConfig(), robot)


def far_tick_problem(mpc, robot):
    """A QP whose constraints bind: the EE reference 1.5 m ahead of a base already moving at 0.5 m/s.

    Returns (problem, linearization, previous base command, reference poses (N+1, 4, 4)).
    """
    cfg = mpc.config
    base0 = np.array([0.3, -0.2, 0.4])
    q0 = robot.q_home.copy()
    q0[3] = robot.q_upper[3] - 0.02  # elbow within the 0.05 rad margin of its limit
    T = mpc.kin.ee_pose(base0, q0)
    refs = np.repeat(T[None], cfg.horizon_steps + 1, axis=0)
    refs[:, 0, 3] += 1.5
    rng = np.random.default_rng(SEED + 7)
    U = rng.uniform(-0.3, 0.3, (cfg.horizon_steps, NU))
    lin = linearize(mpc.kin, base0, q0, refs, U, cfg.dt_s)
    v_prev = np.array([0.5, -0.2])
    problem = build_qp(lin, mpc.weights, mpc.r_diag, mpc.limits, mpc.C, v_prev, cfg.dt_s)
    return problem, lin, v_prev, refs


def test_qp_is_the_gauss_newton_model_of_the_nonlinear_cost(mpc, robot):
    """At the nominal Ū, H Ū + g is the exact gradient of OCS2's cost (Gauss-Newton keeps gradients)."""
    problem, lin, _, refs = far_tick_problem(mpc, robot)
    cfg = mpc.config
    n = cfg.horizon_steps
    assert np.allclose(problem.H, problem.H.T)
    assert np.linalg.eigvalsh(problem.H).min() > 0.0

    def cost(flat):
        U = flat.reshape(n, NU)
        b, q = rollout(lin.base[0], lin.q[0], U, cfg.dt_s)
        errs = np.stack([mpc.kin.ee_error(b[k], q[k], refs[k]) for k in range(n + 1)])
        return np.array([evaluate_cost(errs, U, mpc.weights, mpc.r_diag, cfg.dt_s)["total"]])

    grad_fd = central_diff(cost, lin.inputs.reshape(-1))[0]
    np.testing.assert_allclose(problem.H @ lin.inputs.reshape(-1) + problem.g, grad_fd, rtol=1e-6, atol=1e-6)


def test_constraint_rows_are_rate_and_joint_limits(mpc, robot):
    problem, lin, v_prev, _ = far_tick_problem(mpc, robot)
    cfg, lim = mpc.config, mpc.limits
    n = cfg.horizon_steps
    # Holding the previous base command and the joints still is feasible (the QP never starts infeasible).
    hold = np.zeros((n, NU))
    hold[:, :2] = v_prev
    Cx = problem.C @ hold.reshape(-1)
    assert np.all(Cx >= problem.l - 1e-12) and np.all(Cx <= problem.u + 1e-12)
    # Rows of step k: (Δv, Δω, q_{k+1} − q_0).
    rng = np.random.default_rng(SEED + 8)
    U = rng.uniform(-1, 1, (n, NU))
    rows = (problem.C @ U.reshape(-1)).reshape(n, NU)
    dvw = np.diff(np.vstack((np.zeros(2), U[:, :2])), axis=0)
    np.testing.assert_allclose(rows[:, :2], dvw, atol=1e-12)
    _, q = rollout(lin.base[0], lin.q[0], U, cfg.dt_s)
    np.testing.assert_allclose(rows[:, 2:], q[1:] - q[0], atol=1e-12)
    np.testing.assert_allclose(problem.l.reshape(n, NU)[0, :2], v_prev - lim.dvw_max)
    # The elbow starts inside the margin: its bound widens to contain q_0 and no further.
    q_hi = problem.u.reshape(n, NU)[:, 2:] + lin.q[0]
    np.testing.assert_allclose(q_hi[:, 3], lin.q[0][3])
    np.testing.assert_allclose(np.delete(q_hi, 3, axis=1), np.tile(np.delete(lim.q_upper, 3), (n, 1)))


def test_solved_qp_satisfies_kkt_with_active_constraints(mpc, robot):
    problem, _, _, _ = far_tick_problem(mpc, robot)
    sol = ProxQpSolver(
        eps_abs=1e-9, max_iter=1000, eps_duality_gap=1e-7, warm_start=WarmStartMode.EXPLICIT
    ).solve(problem)
    assert sol.found, sol.status
    assert sol.primal_residual() < 1e-8
    assert sol.dual_residual() < 1e-7
    assert sol.complementarity() < 1e-6
    assert sol.duality_gap() < 1e-6
    n_active = np.count_nonzero(np.abs(np.concatenate((sol.z, sol.z_box))) > 1e-6)
    assert n_active >= 3, "the test problem should make several constraints bind"


def active_set_solution(problem, sol, tol=1e-7):
    """Re-solve the QP independently (numpy/scipy linear algebra) as the equality QP of the active set that
    the solver's multipliers name, and return its x and multipliers."""
    n = problem.n
    rows, rhs = [], []
    for i in range(problem.n_in):
        if abs(sol.z[i]) > tol:
            rows.append(problem.C[i])
            rhs.append(problem.u[i] if sol.z[i] > 0 else problem.l[i])
    for i in range(n):
        if abs(sol.z_box[i]) > tol:
            e = np.zeros(n)
            e[i] = 1.0
            rows.append(e)
            rhs.append(problem.ub[i] if sol.z_box[i] > 0 else problem.lb[i])
    A = np.array(rows).reshape(-1, n)
    k = len(rows)
    K = np.block([[problem.H, A.T], [A, np.zeros((k, k))]])
    xl = np.linalg.solve(K, np.concatenate((-problem.g, rhs)))
    return xl[:n], xl[n:]


def test_active_set_kkt_solve_agrees_with_proxqp(mpc, robot):
    """A solver-independent cross-check: the KKT system of the identified active set, solved by LU."""
    problem, _, _, _ = far_tick_problem(mpc, robot)
    sol = ProxQpSolver(
        eps_abs=1e-10, max_iter=1000, eps_duality_gap=1e-9, warm_start=WarmStartMode.EXPLICIT
    ).solve(problem)
    x, lam = active_set_solution(problem, sol)
    np.testing.assert_allclose(x, sol.x, atol=1e-6)
    # The equality solution is feasible for every inequality and its multipliers have the right signs.
    Cx = problem.C @ x
    assert np.all(Cx <= problem.u + 1e-8) and np.all(Cx >= problem.l - 1e-8)
    assert np.all(x <= problem.ub + 1e-8) and np.all(x >= problem.lb - 1e-8)
    signs = np.sign(np.concatenate((sol.z[np.abs(sol.z) > 1e-7], sol.z_box[np.abs(sol.z_box) > 1e-7])))
    assert np.all(lam * signs > 0)


OTHER_SOLVERS = [s for s in qpsolvers.available_solvers if s != "proxqp"]


@pytest.mark.skipif(
    not OTHER_SOLVERS, reason="no qpsolvers backend besides proxqp (e.g. pip install quadprog)"
)
@pytest.mark.parametrize("solver", OTHER_SOLVERS)
def test_other_qp_solver_agrees_with_proxqp(mpc, robot, solver):
    problem, _, _, _ = far_tick_problem(mpc, robot)
    sol = ProxQpSolver(
        eps_abs=1e-10, max_iter=1000, eps_duality_gap=1e-9, warm_start=WarmStartMode.EXPLICIT
    ).solve(problem)
    other = qpsolvers.Problem(
        P=problem.H,
        q=problem.g,
        G=np.vstack((problem.C, -problem.C)),
        h=np.concatenate((problem.u, -problem.l)),
        lb=problem.lb,
        ub=problem.ub,
    )
    res = qpsolvers.solve_problem(other, solver=solver)
    assert res.found
    diff = np.max(np.abs(res.x - sol.x))
    print(f"\n{solver} vs proxqp: max |dx| = {diff:.2e}")
    assert diff < 1e-6
    assert abs(problem.objective(res.x) - problem.objective(sol.x)) < 1e-7


def test_problem_checks_its_shapes():
    with pytest.raises(QpError, match="shapes"):
        QpProblem(
            H=np.eye(3),
            g=np.zeros(3),
            A=np.zeros((0, 3)),
            b=np.zeros(0),
            C=np.zeros((2, 2)),
            l=np.zeros(2),
            u=np.zeros(2),
            lb=-np.ones(3),
            ub=np.ones(3),
        )


# ---------------------------------------------------------------- the MPC step


def test_step_gives_a_plan_over_the_horizon(robot):
    mpc = WholeBodyMpc(WholeBodyConfig(), robot)
    n, dt = mpc.config.horizon_steps, mpc.config.dt_s
    base0, q0 = np.zeros(3), robot.q_home
    T0 = mpc.kin.ee_pose(base0, q0)
    ref, _, _ = line_reference(T0, hold_s=0.0)
    plan = mpc.step(base0, q0, ref, 0.0)
    assert plan.ok, plan.status
    assert plan.q_plan.shape == (n, 7) and plan.qd_plan.shape == (n, 7) and plan.base_plan.shape == (n, 3)
    np.testing.assert_allclose(plan.t_plan_s, dt * np.arange(1, n + 1))
    b, q = rollout(base0, q0, plan.solution.x.reshape(n, NU), dt)
    np.testing.assert_allclose(plan.q_plan, q[1:])
    np.testing.assert_allclose(plan.base_plan, b[1:])
    assert set(plan.cost_terms) == {"ee_position", "ee_orientation", "input", "total"}
    assert plan.cost_terms["total"] == pytest.approx(
        sum(v for k, v in plan.cost_terms.items() if k != "total")
    )
    # The same reference as an array gives the same plan (from a fresh planner).
    refs = np.stack([ref(k * dt) for k in range(n + 1)])
    plan2 = WholeBodyMpc(WholeBodyConfig(), robot).step(base0, q0, refs, 0.0)
    np.testing.assert_allclose(plan2.qd_plan, plan.qd_plan, atol=1e-12)
    with pytest.raises(PlannerError, match=r"\(N\+1, 4, 4\)"):
        mpc.step(base0, q0, refs[:-1], 0.0)


def test_full_sqp_converges_to_a_stationary_plan(robot):
    """With several SQP iterations a tick converges: the last QP step is (nearly) zero."""
    mpc = WholeBodyMpc(WholeBodyConfig(sqp_iterations=12, eps_abs=1e-9), robot)
    base0, q0 = np.zeros(3), robot.q_home
    T = mpc.kin.ee_pose(base0, q0)
    T[:3, 3] += [0.2, 0.1, -0.1]
    plan = mpc.step(base0, q0, lambda t: T, 0.0)
    assert plan.ok
    np.testing.assert_allclose(plan.solution.x, plan.linearization.inputs.reshape(-1), atol=1e-6)


def test_shift_index_maps_the_previous_plan_onto_the_new_horizon():
    np.testing.assert_array_equal(shift_index(0.0, 0.1, 5, 0.1), [1, 2, 3, 4, 4])
    np.testing.assert_array_equal(shift_index(0.0, 0.05, 5, 0.1), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(shift_index(0.0, 0.0, 5, 0.1), [0, 1, 2, 3, 4])
    assert shift_index(0.0, 0.6, 5, 0.1) is None
    assert shift_index(1.0, 0.5, 5, 0.1) is None  # time went backwards: start cold


def test_failed_solve_returns_its_status_the_problem_and_a_braking_command(robot):
    mpc = WholeBodyMpc(WholeBodyConfig(max_qp_iterations=1, eps_abs=1e-12), robot)
    base0, q0 = np.zeros(3), robot.q_home
    T = mpc.kin.ee_pose(base0, q0)
    T[:3, 3] += [1.0, 0.5, 0.0]
    plan = mpc.step(base0, q0, lambda t: T, 0.0, base_velocity=np.array([0.8, -0.5]))
    assert not plan.ok
    assert plan.status == "max_iter"
    assert isinstance(plan.problem, QpProblem) and plan.solution is not None
    lim = mpc.limits
    assert plan.v == pytest.approx(0.8 - lim.dvw_max[0])
    assert plan.omega == pytest.approx(-0.5 + lim.dvw_max[1])
    assert np.all(plan.qd_plan == 0.0)
    np.testing.assert_allclose(plan.q_plan, np.tile(q0, (mpc.config.horizon_steps, 1)))


def run_closed_loop(robot, config, tick_s, speed_mps=0.15):
    """Integrate the kinematic model under the planner's commands; returns a dict of traces."""
    mpc = WholeBodyMpc(config, robot)
    base, q = np.zeros(3), robot.q_home.copy()
    ref, hold_s, duration_s = line_reference(mpc.kin.ee_pose(base, q), speed_mps=speed_mps)
    t, out = 0.0, {"t": [], "err": [], "u": [], "q": [], "status": [], "tick_ms": []}
    while t < hold_s + duration_s + 1.0 - 1e-9:
        plan = mpc.step(base, q, ref, t)
        u = np.concatenate(([plan.v, plan.omega], plan.qd_plan[0]))
        b, qq = rollout(base, q, u[None], tick_s)
        base, q, t = b[1], qq[1], t + tick_s
        out["t"].append(t)
        out["err"].append(np.linalg.norm(mpc.kin.ee_pose(base, q)[:3, 3] - ref(t)[:3, 3]))
        out["u"].append(u)
        out["q"].append(q)
        out["status"].append(plan.status)
        out["tick_ms"].append(plan.tick_ms)
    out = {k: np.array(v) for k, v in out.items()}
    out["hold_s"], out["base"], out["limits"] = hold_s, base, mpc.limits
    return out


def test_closed_loop_tracks_a_3m_line_within_limits(robot, record_property):
    """EE along world x, 3 m at 0.15 m/s at 0.8 m height; the base must drive (the arm reaches < 1 m)."""
    cfg = WholeBodyConfig()
    tick_s = cfg.dt_s
    run = run_closed_loop(robot, cfg, tick_s)
    assert set(run["status"]) == {"solved"}
    moving = run["t"] > run["hold_s"]
    rms = float(np.sqrt(np.mean(run["err"][moving] ** 2)))
    record_property("ee_rms_m", rms)
    print(f"\nclosed loop: EE RMS {rms * 1e3:.2f} mm, max {run['err'][moving].max() * 1e3:.2f} mm")
    assert rms < 5e-3
    assert run["err"][moving].max() < 2e-2
    assert run["base"][0] > 2.0  # the base carried the arm most of the way
    lim = run["limits"]
    u = run["u"]
    assert np.all(u <= lim.u_upper + 1e-6) and np.all(u >= lim.u_lower - 1e-6)
    dvw = np.abs(np.diff(np.vstack((np.zeros(2), u[:, :2])), axis=0))
    assert np.all(dvw <= lim.dvw_max + 1e-6)
    assert np.all(run["q"] <= robot.q_upper) and np.all(run["q"] >= robot.q_lower)


def test_closed_loop_with_ticks_faster_than_the_horizon_step_is_reproducible(robot):
    """Ticks at 20 Hz with a 0.1 s horizon step (the shift carries half steps); twice, bit for bit."""
    cfg = WholeBodyConfig()
    runs = [run_closed_loop(robot, cfg, 0.05, speed_mps=0.2) for _ in range(2)]
    for run in runs:
        assert set(run["status"]) == {"solved"}
        moving = run["t"] > run["hold_s"]
        assert np.sqrt(np.mean(run["err"][moving] ** 2)) < 5e-3
    np.testing.assert_array_equal(runs[0]["u"], runs[1]["u"])


# ---------------------------------------------------------------- configuration


def test_deploy_toml_holds_the_defaults():
    assert WholeBodyConfig.from_toml(DEFAULT_CONFIG_PATH) == WholeBodyConfig()


def test_weights_are_ocs2s_unless_named_in_weight_changes():
    cfg = WholeBodyConfig()
    changed = {name for name, *_ in WEIGHT_CHANGES}
    for name, ocs2_value in OCS2_WEIGHTS.items():
        if name not in changed and name != "r_arm":
            assert getattr(cfg, name) == ocs2_value, name
    assert "r_arm" not in changed and OCS2_WEIGHTS["r_arm"] == 0.01  # OCS2's, per joint
    for name in ROBOTS:  # left out, OCS2's weight for each joint of whatever robot
        robot, _ = robot_and_kin(name)
        assert arm_weights(cfg, robot) == (0.01,) * robot.n_joints


def test_r_arm_gives_one_weight_per_joint_of_the_robot_and_another_count_is_refused():
    panda, _ = robot_and_kin("panda_scout")
    ur5, _ = robot_and_kin("ur5_omni")
    six = WholeBodyConfig(r_arm=(0.02, 0.01, 0.01, 0.01, 0.01, 0.03))
    assert arm_weights(six, ur5) == (0.02, 0.01, 0.01, 0.01, 0.01, 0.03)
    np.testing.assert_array_equal(WholeBodyMpc(six, ur5).r_diag[3:], six.r_arm)  # after (vx, vy, ω)
    with pytest.raises(PlannerError, match=r"r_arm has 6 weights.*'panda_scout' has 7 arm joints.*7 weights"):
        WholeBodyMpc(six, panda)
    seven = WholeBodyConfig(r_arm=(0.01,) * 7)
    assert arm_weights(seven, panda) == arm_weights(WholeBodyConfig(), panda)
    with pytest.raises(PlannerError, match=r"r_arm has 7 weights.*'ur5_omni' has 6 arm joints.*6 weights"):
        WholeBodyMpc(seven, ur5)
    with pytest.raises(PlannerError, match="r_arm needs one weight per arm joint"):
        WholeBodyConfig(r_arm=())
    with pytest.raises(PlannerError, match="r_arm must be > 0"):
        WholeBodyConfig(r_arm=(0.01, 0.0, 0.01, 0.01, 0.01, 0.01))


def test_config_refuses_unknown_keys_and_bad_values(tmp_path):
    with pytest.raises(PlannerError, match="valid: horizon_steps"):
        WholeBodyConfig.from_dict({"horizon": 10})
    with pytest.raises(PlannerError, match="dt_s"):
        WholeBodyConfig(dt_s=0.0)
    p = tmp_path / "wb.toml"
    p.write_text("[other]\nx = 1\n")
    with pytest.raises(PlannerError, match=r"\[wholebody\]"):
        WholeBodyConfig.from_toml(p)
    p.write_text("[wholebody]\nhorizon_steps = 20\ndt_s = 0.05\nr_base = [0.1, 0.1]\n")
    cfg = WholeBodyConfig.from_toml(p)
    assert dataclasses.replace(WholeBodyConfig(), horizon_steps=20, dt_s=0.05, r_base=(0.1, 0.1)) == cfg


# ---------------------------------------------------------------- the omni base: (vx, vy, ω, q̇)


def test_omni_state_sensitivity_matches_finite_differences_of_the_rollout(any_robot):
    robot, _ = any_robot
    rng = np.random.default_rng(SEED + 40)
    n, dt, nu = 8, 0.1, 3 + robot.n_joints
    base0, q0 = random_state(rng, robot)
    U = rng.uniform(-1, 1, (n, nu))
    base, _ = rollout(base0, q0, U, dt, 3)
    S = state_sensitivity(base, U, dt, 3).reshape(n, 3 + robot.n_joints, n * nu)

    def states(flat):
        b, q = rollout(base0, q0, flat.reshape(n, nu), dt, 3)
        return np.concatenate((b[1:], q[1:]), axis=1)

    np.testing.assert_allclose(S, central_diff(states, U.reshape(-1)), atol=1e-7)
    for k in range(n):  # the base steps sideways in its own frame: the omni step of the MPC's model
        np.testing.assert_allclose(base[k + 1], dyn.omni_step(base[k], U[k, :3], dt), atol=1e-15)


def test_omni_linearized_ee_errors_match_finite_differences(any_robot):
    robot, kin = any_robot
    rng = np.random.default_rng(SEED + 41)
    n, dt, nu = 5, 0.1, 3 + robot.n_joints
    base0, q0 = random_state(rng, robot)
    refs = np.stack([perturbed_reference(rng, kin, base0, q0) for _ in range(n + 1)])
    U = rng.uniform(-0.5, 0.5, (n, nu))
    lin = linearize(kin, base0, q0, refs, U, dt)
    assert lin.n_base == 3 and lin.ee_error_jac.shape == (n, 6, n * nu)

    def errors(flat):
        return linearize(kin, base0, q0, refs, flat.reshape(n, nu), dt).ee_error[1:]

    np.testing.assert_allclose(lin.ee_error_jac, central_diff(errors, U.reshape(-1)), atol=1e-6)


def omni_mpc(robot):
    return WholeBodyMpc(WholeBodyConfig(base_kind="omni"), robot)


@pytest.mark.skipif(
    not OTHER_SOLVERS, reason="no qpsolvers backend besides proxqp (e.g. pip install quadprog)"
)
@pytest.mark.parametrize("solver", OTHER_SOLVERS)
def test_omni_qp_second_solver_agrees_and_the_step_plans_sideways(robot, solver):
    mpc = omni_mpc(robot)
    assert mpc.n_base == 3 and mpc.limits.u_upper.shape == (10,) and mpc.r_diag[1] == 0.05
    base0, q0 = np.array([0.3, -0.2, 0.4]), robot.q_home.copy()
    T = mpc.kin.ee_pose(base0, q0)
    refs = np.repeat(T[None], mpc.config.horizon_steps + 1, axis=0)
    refs[:, :2, 3] += 1.2 * np.array([-np.sin(0.4), np.cos(0.4)])  # 1.2 m to the base's left
    plan = mpc.step(base0, q0, refs, 0.0, base_velocity=np.zeros(3))
    assert plan.ok and plan.vy > 0.05 and abs(plan.vy) > 3 * abs(plan.v) and plan.qd_plan.shape[1] == 7
    problem, sol = plan.problem, plan.solution
    other = qpsolvers.Problem(
        P=problem.H,
        q=problem.g,
        G=np.vstack((problem.C, -problem.C)),
        h=np.concatenate((problem.u, -problem.l)),
        lb=problem.lb,
        ub=problem.ub,
    )
    res = qpsolvers.solve_problem(other, solver=solver)
    assert res.found
    assert np.max(np.abs(res.x - sol.x)) < 1e-5
    assert abs(problem.objective(res.x) - problem.objective(sol.x)) < 1e-7
    with pytest.raises(PlannerError, match="base_velocity must be \\(vx m/s, vy m/s"):
        mpc.step(base0, q0, refs, 0.1, base_velocity=np.zeros(2))


def test_omni_base_kind_follows_the_robot_and_an_unknown_kind_is_refused(robot):
    omni_robot = dataclasses.replace(robot, base=dataclasses.replace(robot.base, kind="omni"))
    assert WholeBodyMpc(WholeBodyConfig(), omni_robot).n_base == 3
    assert WholeBodyMpc(WholeBodyConfig(), robot).n_base == 2
    with pytest.raises(PlannerError, match="base_kind.*'wheels'.*valid: skid_steer, diff_drive, omni"):
        WholeBodyConfig(base_kind="wheels")


# ---------------------------------------------------------------- a 6-joint arm: the UR5 on its omni base


def test_a_six_joint_arm_plans_its_six_joints_within_its_limits():
    ur5, kin = robot_and_kin("ur5_omni")
    mpc = WholeBodyMpc(WholeBodyConfig(), ur5)
    n, dt = mpc.config.horizon_steps, mpc.config.dt_s
    assert (mpc.n_base, mpc.n_joints, mpc.nu) == (3, 6, 9) and mpc.C.shape == (9 * n, 9 * n)
    base0, q0 = np.array([0.3, -0.2, 0.4]), ur5.q_home.copy()
    refs = np.repeat(kin.ee_pose(base0, q0)[None], n + 1, axis=0)
    refs[:, :3, 3] += [0.6, 0.4, -0.1]  # beyond a step of the arm alone: base and joints move
    plan = mpc.step(base0, q0, refs, 0.0, base_velocity=np.zeros(3))
    assert plan.ok, plan.status
    assert plan.q_plan.shape == (n, 6) and plan.qd_plan.shape == (n, 6) and plan.base_plan.shape == (n, 3)
    U = plan.solution.x.reshape(n, 9)
    b, q = rollout(base0, q0, U, dt, 3)
    np.testing.assert_allclose(plan.q_plan, q[1:])
    np.testing.assert_allclose(plan.base_plan, b[1:])
    rows = (mpc.C @ U.reshape(-1)).reshape(n, 9)  # per step: (Δvx, Δvy, Δω, q_{k+1} − q_0)
    np.testing.assert_allclose(rows[:, 3:], q[1:] - q0, atol=1e-12)
    lim = mpc.limits
    assert np.all(U <= lim.u_upper + 1e-6) and np.all(U >= lim.u_lower - 1e-6)
    assert np.all(q <= lim.q_upper + 1e-6) and np.all(q >= lim.q_lower - 1e-6)
    # the plan beats holding still on OCS2's cost
    hold = np.zeros((n, 9))
    bh, qh = rollout(base0, q0, hold, dt, 3)
    errs = np.stack([kin.ee_error(bh[k], qh[k], refs[k]) for k in range(n + 1)])
    held = evaluate_cost(errs, hold, mpc.weights, mpc.r_diag, dt)["total"]
    assert plan.cost_terms["total"] < 0.5 * held
    assert np.abs(plan.qd_plan).max() > 1e-3 and np.hypot(plan.v, plan.vy) > 1e-3
