"""The compiled kinematics (sim/kinematics_jit.py) against the numpy code of sim/kinematics.py they stand in
for in the 1 kHz loop: the same values to the bit (the same BLAS and LAPACK calls, the same scalar steps)."""

import numpy as np
import pytest

from sim import kinematics, kinematics_jit
from sim.kinematics import ArmKinematics, T_world_base, is_singular
from sim.robot import load_robot


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def configs(robot):
    rng = np.random.default_rng(20261218)
    q = rng.uniform(robot.q_lower, robot.q_upper, size=(500, robot.n_joints))
    qd = rng.normal(size=q.shape)
    base = np.column_stack(
        (rng.uniform(-3, 3, len(q)), rng.uniform(-3, 3, len(q)), rng.uniform(-np.pi, np.pi, len(q)))
    )
    return q, qd, base


def _differential_jit(J, qd):
    """differential_into as ArmController's law calls it: (answer, H, hessian, J̇q̇, ∇H, J⁺ᵀ)."""
    n = J.shape[1]
    out = np.empty((n, 6, n)), np.empty(6), np.empty(n), np.zeros((6, n), order="F")
    J = np.ascontiguousarray(J, dtype=np.float64)
    answer, H = kinematics_jit.differential_into(J, qd, kinematics_jit.DECIDE, kinematics_jit._UPLO_U, *out)
    if answer == kinematics_jit.RANK_UNDECIDED:
        rank = kinematics_jit.SINGULAR if is_singular(J, out[3]) else kinematics_jit.FULL_RANK
        answer, H = kinematics_jit.differential_into(J, qd, rank, kinematics_jit._UPLO_U, *out)
    return answer, H, *out


def test_the_rank_limits_are_the_numpy_codes():
    assert kinematics.RANK_RTOL == kinematics_jit.RANK_RTOL == 1e-5
    assert kinematics._RTOL_SQ_INV == 1.0 / kinematics.RANK_RTOL**2
    assert kinematics._CHEAP_SLACK_SQ == 36.0


def test_differential_equals_the_numpy_code_to_the_bit(robot, configs):
    q, qd, _ = configs
    kin = ArmKinematics(robot)
    for qn, qdn in zip(q, qd, strict=True):
        J = kin.jacobian(qn)
        hess, jdot, H, grad, J_pinv = kin.differential(J, qdn)
        answer, H_jit, hess_jit, jdot_jit, grad_jit, pinv_T = _differential_jit(J, qdn)
        assert answer == kinematics_jit.FULL_RANK
        assert H_jit == H
        assert np.array_equal(hess_jit, hess)
        assert np.array_equal(jdot_jit, jdot)
        assert np.array_equal(grad_jit, grad)
        assert np.array_equal(pinv_T.T, J_pinv)


def test_differential_of_a_jacobian_with_strided_rows_equals_the_numpy_code(robot, configs):
    """The controller's J is a view of MuJoCo's (2, 3, nv) buffer: the numpy code copies it; so does the law."""
    q, qd, _ = configs
    kin = ArmKinematics(robot)
    buf = np.zeros((6, 10))
    buf[:, 3:] = kin.jacobian(q[0])
    view = buf[:, 3:]
    hess, jdot, H, grad, J_pinv = kin.differential(view, qd[0])
    _, H_jit, hess_jit, jdot_jit, grad_jit, pinv_T = _differential_jit(view, qd[0])
    assert (H_jit, hess_jit.tobytes(), jdot_jit.tobytes(), grad_jit.tobytes()) == (
        H,
        hess.tobytes(),
        jdot.tobytes(),
        grad.tobytes(),
    )
    assert np.array_equal(pinv_T.T, J_pinv)


@pytest.mark.parametrize("case", ["rank5", "scaled_rank5", "band"])
def test_singular_jacobians_decide_as_the_numpy_code(robot, configs, case):
    """A rank-deficient J (H = 0, ∇H = 0, no J⁺), and one in the band only the singular values decide."""
    q, qd, _ = configs
    kin = ArmKinematics(robot)
    J = kin.jacobian(q[1])
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    if case == "rank5":
        s[-1] = 0.0
    elif case == "scaled_rank5":
        s[-1] = s[0] * 1e-9
    else:  # σ_min / σ_max = 8e-6 < RANK_RTOL, yet ‖J‖_F ‖J⁺‖_F within [1/rtol, 6/rtol]
        s[:] = [1.0, 1.0, 1.0, 1.0, 1.0, 8e-6]
    J = (U * s) @ Vt
    hess, jdot, H, grad, J_pinv = kin.differential(J, qd[1])
    answer, H_jit, hess_jit, jdot_jit, grad_jit, _ = _differential_jit(J, qd[1])
    assert J_pinv is None and H == 0.0
    assert answer == kinematics_jit.SINGULAR and H_jit == 0.0
    assert np.array_equal(grad_jit, grad) and not grad_jit.any()
    assert np.array_equal(hess_jit, hess) and np.array_equal(jdot_jit, jdot)


@pytest.mark.parametrize("sigma_min", [8e-6, 1.5e-5])
def test_the_band_is_left_to_the_caller(robot, configs, sigma_min):
    """Where ‖J‖_F ‖J⁺‖_F is within [1/rtol, 6/rtol] the kernel asks; told, it gives the numpy code's values."""
    q, qd, _ = configs
    kin = ArmKinematics(robot)
    J = kin.jacobian(q[2])
    U, _, Vt = np.linalg.svd(J, full_matrices=False)
    J = (U * np.array([1.0, 1.0, 1.0, 1.0, 1.0, sigma_min])) @ Vt
    out = np.empty((7, 6, 7)), np.empty(6), np.empty(7), np.zeros((6, 7), order="F")
    answer, _ = kinematics_jit.differential_into(
        J, qd[2], kinematics_jit.DECIDE, kinematics_jit._UPLO_U, *out
    )
    assert answer == kinematics_jit.RANK_UNDECIDED
    assert is_singular(J, out[3]) == (sigma_min < kinematics.RANK_RTOL)
    answer, H_jit, _, jdot_jit, grad_jit, pinv_T = _differential_jit(J, qd[2])
    _, jdot, H, grad, J_pinv = kin.differential(J, qd[2])
    assert answer == (kinematics_jit.SINGULAR if J_pinv is None else kinematics_jit.FULL_RANK)
    assert H_jit == H and np.array_equal(jdot_jit, jdot) and np.array_equal(grad_jit, grad)
    if J_pinv is not None:
        assert np.array_equal(pinv_T.T, J_pinv)


def test_world_ee_pose_equals_the_numpy_chain_to_the_bit(robot, configs):
    q, _, base = configs
    kin = ArmKinematics(robot)
    for qn, b in zip(q, base, strict=True):
        T = kin.T_world_ee(qn, tuple(b))
        assert np.array_equal(T, T_world_base(*b) @ robot.T_base_armbase @ kin.fk(qn))
    assert np.array_equal(
        kin.T_world_ee(q[0].tolist()), robot.T_base_armbase @ kin.fk(q[0])
    )  # a list, no base


def test_world_ee_pose_names_a_wrong_joint_count(robot):
    with pytest.raises(ValueError, match="needs 7 joint angles"):
        ArmKinematics(robot).T_world_ee(np.zeros(6))
