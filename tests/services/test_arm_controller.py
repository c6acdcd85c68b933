"""The arm controller's pure core: the moving-base reference, the null space, and the acceptance figures
of the paper's linear path (sim core + arm core in lockstep, no bus)."""

import dataclasses
import math
import re

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from services.arm.closed_loop import run_closed_loop
from services.arm.core import (
    ArmController,
    ArmControllerError,
    ArmGains,
    ArmMeasurement,
    HorizonSampler,
    measurement_from_sim,
)
from services.planning.horizon import horizon_from_msg
from sim.kinematics import ArmDynamics, ArmKinematics
from sim.physics import SimConfig, SimCore
from sim.robot import load_robot
from sim.scenario import load_scenario, scenario_path, solve_ik
from sim.trajectory import matrix_to_quat, quat_log, quat_to_matrix


@pytest.fixture(scope="module")
def linear():
    return load_scenario("linear")


@pytest.fixture(scope="module")
def linear_origin(tmp_path_factory):
    """`linear` with the base at the world origin, the first EE pose 0.65 m ahead (the scenario's start before
    it moved back to the arm's well-conditioned 0.82 m): the null-space and slip tests need the EE close
    enough that a poor elbow, or a base turning off the path, still leaves it in reach."""
    text = scenario_path("linear").read_text()
    # the first `base =` is [start]'s (the Panda's); [robots.<name>.start] tables follow it
    text, n = re.subn(r"(?m)^base = \[[^\]]*\]", "base = [0.0, 0.0, 0.0]", text, count=1)
    assert n == 1 and text.index("[start]") < text.index("base = [0.0, 0.0, 0.0]"), (
        "linear.toml's [start] base"
    )
    path = tmp_path_factory.mktemp("scenario") / "linear_origin.toml"
    path.write_text(text)
    return load_scenario(path)


def _base_motion():
    """A unicycle with changing speed and yaw rate, integrated tightly: pose, v, ω, v̇, ω̇ at any t."""

    def v(t):
        return 0.3 + 0.2 * math.sin(1.3 * t)

    def w(t):
        return 0.4 * math.cos(0.9 * t)

    def rhs(t, s):
        return [v(t) * math.cos(s[2]), v(t) * math.sin(s[2]), w(t)]

    sol = solve_ivp(rhs, (0, 10), [0.5, -0.3, 0.2], rtol=1e-12, atol=1e-12, dense_output=True)

    def at(t):
        return sol.sol(t), v(t), w(t), 0.26 * math.cos(1.3 * t), -0.36 * math.sin(0.9 * t)

    return at


def test_reference_in_the_arm_frame_is_consistent_with_its_derivatives(linear):
    """v_d^A and a_d^A (and ω, α) are the time derivatives of the reference seen from the moving base."""
    arm = ArmController(linear.trajectory)
    base = _base_motion()

    def ref(t):
        pose, v, w, vd, wd = base(t)
        return arm.reference_in_arm_frame(t, pose, v, w, (vd, wd))

    h = 1e-4
    for t in (2.0, 2.7, 5.3, 8.1):  # in the blend and the cruise of the LSPB
        p, R, v, om, a, al, _ = ref(t)
        pp, Rp, vp, omp, *_ = ref(t + h)
        pm, Rm, vm, omm, *_ = ref(t - h)
        np.testing.assert_allclose((pp - pm) / (2 * h), v, atol=1e-6)
        np.testing.assert_allclose((vp - vm) / (2 * h), a, atol=1e-5)
        # ω in A: R(t+h) R(t-h)ᵀ = Exp(2h ω)
        w_fd = 2 * quat_log(matrix_to_quat(Rp @ Rm.T)) / (2 * h)
        np.testing.assert_allclose(w_fd, om, atol=1e-6)
        np.testing.assert_allclose((omp - omm) / (2 * h), al, atol=1e-5)


def test_a_base_standing_still_sees_the_world_reference(linear):
    arm = ArmController(linear.trajectory)
    p, R, v, om, a, al, smp = arm.reference_in_arm_frame(10.0, np.zeros(3), 0.0, 0.0)
    T_A = arm.robot.T_base_armbase
    np.testing.assert_allclose(p, smp.pos_m - T_A[:3, 3], atol=1e-12)
    np.testing.assert_allclose(v, smp.vel_mps, atol=1e-12)
    np.testing.assert_allclose(R, quat_to_matrix(smp.quat_wxyz), atol=1e-12)


def test_null_space_terms_do_not_change_the_task_acceleration(linear_origin):
    """J q̈ is the same for α = 0 and α > 0 (and joint-limit pushes): they act in the null space only."""
    rng = np.random.default_rng(5)
    kin, dyn = ArmKinematics(), ArmDynamics()
    for _ in range(5):
        q = linear_origin.q_start + rng.normal(0, 0.01, 7)
        qd = rng.normal(0, 0.1, 7)
        meas = ArmMeasurement(1500, 1_500_000_000, np.array([0.0, 0.0, 0.02]), 0.05, 0.02, q, qd)
        taus = []
        for gains in (
            ArmGains(alpha=0.0, beta=0.0, k_limit=0.0),
            ArmGains(alpha=80.0, beta=9.0, k_limit=50.0),
        ):
            cmd = ArmController(linear_origin.trajectory, gains).step(meas)
            assert not cmd.clamped
            taus.append(cmd.tau)
        M, bias = dyn.compute(
            q, qd, meas.base_pose, np.array([0.05 * math.cos(0.02), 0.05 * math.sin(0.02), 0.02])
        )
        J = kin.jacobian(q)
        x0, x1 = (J @ np.linalg.solve(M, t - bias) for t in taus)
        np.testing.assert_allclose(x0, x1, atol=1e-6)
        assert np.abs(taus[0] - taus[1]).max() > 1e-3  # while the joint torques differ


def test_joint_limit_push_acts_only_near_the_limits(linear):
    arm = ArmController(linear.trajectory)
    lo, hi = arm.robot.q_lower, arm.robot.q_upper
    np.testing.assert_array_equal(arm.joint_limit_push((lo + hi) / 2), 0.0)
    assert np.all(arm.joint_limit_push(lo + 1e-3) > 0) and np.all(arm.joint_limit_push(hi - 1e-3) < 0)


def test_bad_state_and_gains_are_refused(linear):
    arm = ArmController(linear.trajectory)
    q = linear.q_start.copy()
    q[2] = np.nan
    with pytest.raises(ArmControllerError, match="finite"):
        arm.step(ArmMeasurement(0, 0, np.zeros(3), 0.0, 0.0, q, np.zeros(7)))
    with pytest.raises(ArmControllerError, match="7 q"):
        arm.step(ArmMeasurement(0, 0, np.zeros(3), 0.0, 0.0, np.zeros(6), np.zeros(7)))
    with pytest.raises(ArmControllerError, match="alpha"):
        ArmGains(alpha=-1.0)


def test_linear_path_tracking_pure_cores(linear):
    """The paper's linear path, sim + arm cores in lockstep (first 12 s: start, blend, cruise)."""
    res = run_closed_loop(linear, duration_s=12.0)
    s = res.summary()
    print("linear (pure cores, 12 s):", {k: round(v, 9) for k, v in s.items()})
    assert s["ee_pos_err_rms_m"] < 1e-3 and s["ee_pos_err_max_m"] < 3e-3
    assert s["ee_rot_err_rms_rad"] < 0.01
    assert res.torque_clamped_ticks == 0
    assert np.all(res.q_min > ArmKinematics().robot.q_lower) and np.all(
        res.q_max < ArmKinematics().robot.q_upper
    )


@pytest.mark.parametrize("robot_name", ["ur5_omni", "tiago"])
def test_any_robot_tracks_on_the_scripted_base_pure_cores(robot_name):
    """The same lockstep on another robot's sim and controller (its own model, joints and start): spray's
    first 6 s with the base on the scenario's profile, tracked to micrometres inside its joint limits."""
    robot = load_robot(robot_name)
    res = run_closed_loop(load_scenario("spray", robot), duration_s=6.0, robot=robot)
    s = res.summary()
    assert s["ee_pos_err_rms_m"] < 1e-4 and s["ee_rot_err_rms_rad"] < 1e-3, s
    assert res.q_min.shape == (robot.n_joints,) and res.torque_clamped_ticks == 0
    assert np.all(res.q_min > robot.q_lower) and np.all(res.q_max < robot.q_upper)


def test_null_space_term_raises_manipulability_at_equal_error(linear_origin):
    """From a poorly conditioned start (same EE pose, another elbow), α > 0 climbs the manipulability."""
    kin = ArmKinematics()
    T0 = linear_origin.trajectory.sample_world_T(0.0)
    q_poor = solve_ik(kin, T0, linear_origin.base_start, np.array([0.8, -0.4, -0.8, -2.2, 0.5, 1.8, 0.785]))
    sc = dataclasses.replace(linear_origin, q_start=q_poor)
    off = run_closed_loop(sc, gains=ArmGains(alpha=0.0), duration_s=8.0).summary()
    on = run_closed_loop(sc, gains=ArmGains(), duration_s=8.0).summary()
    print(
        f"manipulability mean: alpha=0 {off['manipulability_mean']:.4f}, alpha={ArmGains().alpha} "
        f"{on['manipulability_mean']:.4f}; EE error RMS {off['ee_pos_err_rms_m']:.2e} / {on['ee_pos_err_rms_m']:.2e} m"
    )
    assert on["manipulability_mean"] > off["manipulability_mean"] * 1.1
    for s in (off, on):  # equal (and tiny) EE error
        assert s["ee_pos_err_rms_m"] < 1e-4 and s["ee_rot_err_rms_rad"] < 1e-3


def test_a_turning_base_s_sideways_slip_is_fed_forward(linear_origin):
    """On a base that turns at 0.3 rad/s at 0.1 m/s, the velocity servos lag the heading: the base slips
    sideways by ~1e-4 m/s. Fed forward (RobotState.base_v_lateral), the EE error while turning drops
    several-fold against a controller that takes (v, ω) alone as the base's twist."""
    from sim.scenario import BaseProfile

    knots = [[0, 0, 0], [2, 0, 0], [4, 0.1, 0.3], [6, 0.1, 0.3], [6.1, 0.1, -0.2], [7, 0.1, -0.2]]
    sc = dataclasses.replace(linear_origin, base_profile=BaseProfile(np.array(knots, float)))
    with_slip = run_closed_loop(sc, duration_s=7.0).pos_err_m[4000:]
    import services.arm.closed_loop as cl

    real = cl.measurement_from_sim
    try:
        cl.measurement_from_sim = lambda st: real(st)._replace(base_lateral=(0.0, 0.0))
        without = run_closed_loop(sc, duration_s=7.0).pos_err_m[4000:]
    finally:
        cl.measurement_from_sim = real
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    print(
        f"EE error RMS while turning: {rms(with_slip) * 1e6:.2f} µm fed forward, {rms(without) * 1e6:.2f} without"
    )
    assert rms(with_slip) < 0.5 * rms(without)
    assert rms(with_slip) < 1e-5


def _same_horizon(a, b) -> bool:
    """Two decoded horizons equal to the bit (stamp, times and their dtype, poses, last velocity)."""
    return (
        a.stamp_ns == b.stamp_ns
        and a.ee.sim_time_ns.dtype == b.ee.sim_time_ns.dtype
        and a.ee.sim_time_ns.tobytes() == b.ee.sim_time_ns.tobytes()
        and a.ee.T_world_ee.shape == b.ee.T_world_ee.shape
        and a.ee.T_world_ee.tobytes() == b.ee.T_world_ee.tobytes()
        and a.last_vel_mps.tobytes() == b.last_vel_mps.tobytes()
    )


@pytest.mark.parametrize("scenario", ["linear", "spray", "inspection"])
def test_the_sampled_horizon_equals_its_message_decoded_to_the_bit(scenario):
    trajectory = load_scenario(scenario).trajectory
    assert (trajectory.compiled_table() is not None) == (scenario == "linear")  # compiled and Python
    for steps, dt_s in ((20, 0.05), (7, 0.013), (1, 0.05), (0, 0.05)):
        sampler = HorizonSampler(trajectory, steps, dt_s)
        for sim_ns, task_ns in (
            (0, 0),
            (2_000_000_000, 1_500_000_000),
            (5_050_000_000, None),
            (10**12, 10**12),
        ):
            for paused in (False, True):
                want = horizon_from_msg(sampler.message(sim_ns, task_ns, paused))
                assert _same_horizon(sampler.horizon(sim_ns, task_ns, paused), want), (steps, sim_ns, paused)
        for t_ns in range(0, 15_000_000_000, 37_000_000):  # along the whole path
            assert _same_horizon(
                sampler.horizon(t_ns + 1000, t_ns), horizon_from_msg(sampler.message(t_ns + 1000, t_ns))
            )


def test_a_bad_sim_state_is_refused_by_step_state(linear):
    """The in-process runner's path takes the sim's arrays as they are: the kernel checks their lengths and
    values, and the error is `step`'s."""
    ctrl = ArmController(linear.trajectory)
    st = SimCore(linear.build_model(), linear.base_start, linear.q_start, SimConfig(seed=0)).state
    assert st.meas is None  # the exact sim: the state itself
    assert (
        ctrl.step_state(st, 0.0).tobytes()
        == ArmController(linear.trajectory).step(measurement_from_sim(st), 0.0).tau.tobytes()
    )
    for bad in (
        st._replace(q=np.zeros(5)),
        st._replace(qd=np.zeros(8)),
        st._replace(base_pose=np.zeros(2)),
        st._replace(qd=np.full(7, np.nan)),
        st._replace(base_v_mps=math.inf),
    ):
        with pytest.raises(ArmControllerError, match="state needs 7 q, 7 qd, 3 base pose values, all finite"):
            ctrl.step_state(bad, 0.0)
