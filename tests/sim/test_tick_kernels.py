"""sim.tick_kernels against the numpy code each kernel replaced (kept here as the reference)."""

import math

import numpy as np
import pytest

from sim.estimator import BaseKalman
from sim.fidelity import Localization
from sim.sensing import kalman_params, lowpass_gain, quantize
from sim.tick_kernels import (
    EKF_NOISE_FIELDS,
    TORQUE_CLAMP,
    TORQUE_NONFINITE,
    TORQUE_OK,
    ekf_predict,
    encoders_measure,
    friction_exponent,
    matmul,
    matmul_bt,
    torque_status,
)


def predict_numpy(x: np.ndarray, P: np.ndarray, p: object, ds_m: float, dtheta_rad: float) -> tuple:
    """BaseKalman.predict as it was in numpy: the new (x, P)."""
    n = len(x)
    x = x.tolist()
    kv, kw, xi = (x[3], x[4], x[5]) if n == 6 else (1.0, 1.0, 0.0)
    c, s = math.cos(x[2]), math.sin(x[2])
    fwd, dl = kv * ds_m, -xi * kw * dtheta_rad
    F = np.eye(n)
    F[0, 2], F[1, 2] = -fwd * s - dl * c, fwd * c - dl * s
    x[0] += fwd * c - dl * s
    x[1] += fwd * s + dl * c
    x[2] += kw * dtheta_rad
    ads, adt = abs(ds_m), abs(dtheta_rad)
    R = np.eye(3)
    R[0, 0], R[0, 1], R[1, 0], R[1, 1] = c, -s, s, c
    q_base = np.zeros((3, 3))
    q_base[0, 0], q_base[1, 1] = p.long_var_m2_per_m * ads, p.lat_var_m2_per_m * ads
    q_base[2, 2] = p.yaw_var_rad2_per_rad * adt + p.yaw_var_rad2_per_m * ads
    Q = np.zeros((n, n))
    Q[:3, :3] = R @ q_base @ R.T
    if n == 6:
        F[0, 3], F[1, 3] = ds_m * c, ds_m * s
        F[0, 4], F[1, 4], F[2, 4] = xi * dtheta_rad * s, -xi * dtheta_rad * c, dtheta_rad
        F[0, 5], F[1, 5] = kw * dtheta_rad * s, -kw * dtheta_rad * c
        Q[3, 3] = p.speed_scale_var_per_m * ads
        Q[4, 4] = p.yaw_rate_scale_var_per_rad * adt
        Q[5, 5] = p.icr_x_var_m2_per_rad * adt
    return np.array(x), F @ P @ F.T + Q


def test_matmul_is_numpys_product() -> None:
    rng = np.random.default_rng(0)
    for n, k, m in ((3, 3, 3), (6, 6, 6), (3, 6, 6), (6, 3, 2)):
        A, B = rng.standard_normal((n, k)), rng.standard_normal((k, m))
        C, Ct = np.empty((n, m)), np.empty((n, m))
        matmul(A, B, C)
        matmul_bt(A, np.ascontiguousarray(B.T), Ct)
        np.testing.assert_allclose(C, A @ B, rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(C, Ct)


@pytest.mark.parametrize("estimate_slip", [True, False])
def test_ekf_predict_matches_numpy(estimate_slip: bool) -> None:
    p = kalman_params(Localization(enabled=True))._replace(estimate_slip=estimate_slip)
    kf = BaseKalman(p)
    kf.reset(np.array([0.3, -0.2, 0.0]))  # yaw 0 and a diagonal P: the zeros' signs too
    x, P = kf.x.copy(), kf.P.copy()
    noise = np.array([getattr(p, f) for f in EKF_NOISE_FIELDS])
    rng = np.random.default_rng(1)
    for k in range(3000):
        ds, dth = (0.0, 0.0) if k % 11 == 0 else (rng.normal(0.0, 1e-3), rng.normal(0.0, 2e-3))
        x_ref, P_ref = predict_numpy(x, P, p, ds, dth)
        ekf_predict(x, P, noise, ds, dth)
        # with OpenBLAS behind numpy these are the same floats; another BLAS may round its sums otherwise
        np.testing.assert_allclose(x, x_ref, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(P, P_ref, rtol=1e-12, atol=1e-20)
        x, P = x_ref, P_ref  # each step from the reference: no drift of rounding over the steps
        if estimate_slip and k == 1000:  # slip states away from their nominal (1, 1, 0)
            x[3:] = (0.97, 0.9, 0.03)


def test_kalman_predict_is_the_kernel() -> None:
    p = kalman_params(Localization(enabled=True))
    kf = BaseKalman(p)
    kf.reset(np.array([0.0, 0.0, 0.5]))
    x_ref, P_ref = predict_numpy(kf.x, kf.P, p, 0.002, -0.001)
    kf.predict(0.002, -0.001)
    np.testing.assert_allclose(kf.x, x_ref, rtol=1e-14)
    np.testing.assert_allclose(kf.P, P_ref, rtol=1e-12, atol=1e-20)


def test_encoders_measure_matches_numpy() -> None:
    n, dt, res, std = 7, 0.001, 2 * math.pi / 2**20, 1e-5
    gain = lowpass_gain(dt, 100.0)
    params = np.array([std, res, gain, dt])
    rng = np.random.default_rng(2)
    q_prev, qd = np.empty(n), np.zeros(n)
    q_prev_ref, qd_ref = None, np.zeros(n)
    for k in range(200):
        q_true, noise = rng.uniform(-2.0, 2.0, n), rng.standard_normal(n)
        q_ref = quantize(q_true + std * noise, res)
        if q_prev_ref is not None:
            qd_ref = qd_ref + gain * ((q_ref - q_prev_ref) / dt - qd_ref)
        q_prev_ref = q_ref
        q, qd_out = np.empty(n), np.empty(n)
        encoders_measure(q_true, noise, params, q_prev, qd, k > 0, q, qd_out)
        np.testing.assert_array_equal(q, q_ref)  # elementwise IEEE operations: the same floats
        np.testing.assert_array_equal(qd_out, qd_ref)
        np.testing.assert_array_equal(q_prev, q_ref)
    halves = np.array([0.5, 1.5, 2.5, -0.5]) * res  # rint: half to even, as np.rint
    out = np.empty(4)
    encoders_measure(halves, np.zeros(4), params, np.empty(4), np.zeros(4), False, out, np.empty(4))
    np.testing.assert_array_equal(out, quantize(halves, res))


def test_torque_status() -> None:
    tau_max = np.array([87.0, 87.0, 12.0])
    assert torque_status(np.array([87.0, -87.0, 0.0]), tau_max) == TORQUE_OK
    assert torque_status(np.array([87.5, 0.0, 0.0]), tau_max) == TORQUE_CLAMP
    assert torque_status(np.array([1e9, 0.0, np.nan]), tau_max) == TORQUE_NONFINITE
    assert torque_status(np.array([0.0, -np.inf, 0.0]), tau_max) == TORQUE_NONFINITE


def test_friction_kernels_match_numpy() -> None:
    """offset - φ1 / (1 + exp(-φ2 (q̇ + φ3))) on the arm's dofs, as SimCore computed it in numpy (its exp):
    the exponent's kernel, then the torque as physics_step takes it (tests/sim/test_physics_kernel.py holds
    the whole step to the Python one)."""
    rng = np.random.default_rng(3)
    p1, p2, p3 = rng.uniform(0.1, 1.5, 7), rng.uniform(5.0, 60.0, 7), rng.uniform(0.0, 0.2, 7)
    neg_p2, offset = -p2, p1 / (1.0 + np.exp(-p2 * p3))
    dof = np.arange(3, 10)
    for _ in range(50):
        qvel = rng.normal(0.0, 1.0, 12)
        ref = offset - p1 / (1.0 + np.exp(neg_p2 * (qvel[3:10] + p3)))
        e, qfrc = np.empty(7), np.full(12, 7.0)
        friction_exponent(qvel, dof, p3, neg_p2, e)
        np.exp(e, out=e)
        for i, j in enumerate(dof):  # physics_step's loop
            qfrc[j] = offset[i] - p1[i] / (1.0 + e[i])
        np.testing.assert_array_equal(qfrc[3:10], ref)  # elementwise IEEE operations: the same floats
        assert (qfrc[:3] == 7.0).all() and (qfrc[10:] == 7.0).all()  # only the arm's dofs written


def test_quat_of_rotation_is_matrix_to_quat() -> None:
    """Every branch of Shepperd's method (random rotations, and turns of about pi about each axis)."""
    from sim.tick_kernels import quat_of_rotation
    from sim.trajectory import matrix_to_quat, quat_to_matrix

    rng = np.random.default_rng(3)
    quats = [rng.standard_normal(4) for _ in range(2000)]
    quats += [np.eye(4)[i] + 1e-3 * rng.standard_normal(4) for i in range(4) for _ in range(50)]
    out = np.empty(4)
    for qt in quats:
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(qt / np.linalg.norm(qt))
        quat_of_rotation(T, out)
        assert out.tobytes() == matrix_to_quat(T[:3, :3]).tobytes()


def test_sensed_tick_is_the_sensing_numpy() -> None:
    """The fused measurement against its parts: the encoders' kernel, the filter's predict, T_world_ee and
    matrix_to_quat, to the bit."""
    from sim.kinematics import ArmKinematics
    from sim.robot import load_robot
    from sim.tick_kernels import SENSED_SIZE, sensed_tick
    from sim.trajectory import matrix_to_quat

    robot = load_robot()
    kin = ArmKinematics(robot)
    rng = np.random.default_rng(4)
    n = robot.n_joints
    kf = BaseKalman(kalman_params(Localization(enabled=True, estimate_slip=True)))
    kf.reset(np.array([0.3, -0.2, 0.4]), (1.01, 0.97, 0.02))
    params = np.array([1e-5, 6e-6, lowpass_gain(1e-3, 100.0), 1e-3])
    q_prev, qd = np.empty(n), np.zeros(n)
    q_prev_ref, qd_ref = np.empty(n), np.zeros(n)
    x_ref, P_ref = kf.x.copy(), kf.P.copy()
    for k in range(50):
        q_true = robot.q_home + 0.3 * rng.standard_normal(n)
        noise = rng.standard_normal(n)
        ds, dth = 1e-4 * rng.standard_normal(), 1e-4 * rng.standard_normal()
        out = np.empty(2 * n + SENSED_SIZE)
        sensed_tick(q_true, np.zeros(n), True, noise, params, q_prev, qd, k > 0, True, True, kf.x, kf.P,
                    kf.noise_densities, ds, dth, kin._T_fixed, kin._T_link7_ee, kin._T_base_armbase, out)  # fmt: skip
        q, qd_out = np.empty(n), np.empty(n)
        encoders_measure(q_true, noise, params, q_prev_ref, qd_ref, k > 0, q, qd_out)
        ekf_predict(x_ref, P_ref, kf.noise_densities, ds, dth)
        T = kin.T_world_ee(q, tuple(x_ref[:3].tolist()))
        want = np.concatenate(
            [q, qd_out, x_ref[:3], T[:3, 3], matrix_to_quat(T[:3, :3]), P_ref[:3, :3].ravel()]
        )
        assert out.tobytes() == want.tobytes()
        assert kf.x.tobytes() == x_ref.tobytes() and kf.P.tobytes() == P_ref.tobytes()


@pytest.mark.parametrize("robot_name", ["panda_scout", "fr3_scout", "tiago", "ur5_omni"])
def test_world_ee_pose_into_is_the_kinematics_kernel(robot_name: str) -> None:
    """The measurement's FK (dgemm's accumulation, no BLAS calls) against sim.kinematics_jit.world_ee_pose."""
    from sim.kinematics import ArmKinematics
    from sim.kinematics_jit import world_ee_pose
    from sim.robot import load_robot
    from sim.tick_kernels import world_ee_pose_into

    robot = load_robot(robot_name)
    kin = ArmKinematics(robot)
    rng = np.random.default_rng(6)
    T = np.empty((4, 4))
    for _ in range(500):
        q = robot.q_home + rng.standard_normal(robot.n_joints)
        x, y, yaw = (float(v) for v in 3.0 * rng.standard_normal(3))
        want = world_ee_pose(kin._T_fixed, kin._T_link7_ee, kin._T_base_armbase, q, x, y, yaw)
        world_ee_pose_into(kin._T_fixed, kin._T_link7_ee, kin._T_base_armbase, q, x, y, yaw, T)
        assert T.tobytes() == want.tobytes()
