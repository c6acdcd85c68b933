"""Both kinematics faces against MuJoCo, finite differences and each other."""

import mujoco
import numpy as np
import pytest
import torch

from sim.batch_kinematics import BatchKinematics
from sim.kinematics import RANK_RTOL, ArmDynamics, ArmKinematics, T_world_base
from sim.model import EE_SITE, build_model, dof_index, qpos_index
from sim.robot import load_robot

N_CONFIGS = 1000


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def configs(robot):
    rng = np.random.default_rng(20261212)
    q = rng.uniform(robot.q_lower, robot.q_upper, size=(N_CONFIGS, 7))
    base = np.column_stack(
        (rng.uniform(-3, 3, N_CONFIGS), rng.uniform(-3, 3, N_CONFIGS), rng.uniform(-np.pi, np.pi, N_CONFIGS))
    )
    return q, base


@pytest.fixture(scope="module")
def mujoco_reference(configs):
    """World EE pose and site Jacobian (arm columns) from MuJoCo for every config."""
    q, base = configs
    model = build_model()
    data = mujoco.MjData(model)
    qadr_base, qadr_arm = qpos_index(model)
    _, vadr_arm = dof_index(model)
    site = model.site(EE_SITE).id
    T = np.zeros((N_CONFIGS, 4, 4))
    J = np.zeros((N_CONFIGS, 6, 7))
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for n in range(N_CONFIGS):
        data.qpos[qadr_base], data.qpos[qadr_arm] = base[n], q[n]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        T[n, :3, :3] = data.site_xmat[site].reshape(3, 3)
        T[n, :3, 3] = data.site_xpos[site]
        T[n, 3, 3] = 1
        J[n, :3], J[n, 3:] = jacp[:, vadr_arm], jacr[:, vadr_arm]
    return T, J


def _to_world_jacobian(robot, J_armbase, yaw):
    """Rotate an arm-base-frame Jacobian into the world for a base at yaw (the mount has no rotation)."""
    R = T_world_base(0, 0, yaw)[:3, :3] @ robot.T_base_armbase[:3, :3]
    return np.vstack((R @ J_armbase[:3], R @ J_armbase[3:]))


def test_single_face_matches_mujoco_to_1e9(robot, configs, mujoco_reference):
    q, base = configs
    T_mj, J_mj = mujoco_reference
    kin = ArmKinematics(robot)
    for n in range(N_CONFIGS):
        state = kin.compute(q[n])
        T_world = T_world_base(*base[n]) @ robot.T_base_armbase @ state.T_armbase_ee
        np.testing.assert_allclose(T_world, T_mj[n], atol=1e-9)
        np.testing.assert_allclose(_to_world_jacobian(robot, state.jacobian, base[n, 2]), J_mj[n], atol=1e-9)


def test_batched_face_float64_matches_mujoco_to_1e9(robot, configs, mujoco_reference):
    q, base = configs
    T_mj, J_mj = mujoco_reference
    batch = BatchKinematics(robot, dtype=torch.float64, chunk=256)  # chunking is exercised too
    state = batch.compute(torch.from_numpy(q))
    for n in range(N_CONFIGS):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = state.R_armbase_ee[n].numpy(), state.p_armbase_ee[n].numpy()
        np.testing.assert_allclose(T_world_base(*base[n]) @ robot.T_base_armbase @ T, T_mj[n], atol=1e-9)
        J = _to_world_jacobian(robot, state.jacobian[n].numpy(), base[n, 2])
        np.testing.assert_allclose(J, J_mj[n], atol=1e-9)


def test_faces_agree_on_manipulability(robot, configs):
    q, _ = configs
    kin = ArmKinematics(robot)
    H_batch = BatchKinematics(robot, dtype=torch.float64).compute(torch.from_numpy(q)).manipulability.numpy()
    H_single = np.array([kin.compute(qn).manipulability for qn in q])
    np.testing.assert_allclose(H_batch, H_single, rtol=1e-9, atol=1e-12)
    H_f32 = BatchKinematics(robot, dtype=torch.float32).compute(torch.from_numpy(q)).manipulability.numpy()
    np.testing.assert_allclose(H_f32, H_single, rtol=2e-3, atol=2e-5)


def test_manipulability_gradient_matches_central_differences(robot, configs):
    q, _ = configs
    kin = ArmKinematics(robot)
    h = 1e-6
    for qn in q[:200]:
        state = kin.compute(qn)
        fd = np.array(
            [
                (kin.compute(qn + h * e).manipulability - kin.compute(qn - h * e).manipulability) / (2 * h)
                for e in np.eye(7)
            ]
        )
        np.testing.assert_allclose(state.manipulability_grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_hessian_and_jdot_qd_match_finite_differences_of_the_jacobian(robot, configs):
    q, _ = configs
    kin = ArmKinematics(robot)
    rng = np.random.default_rng(7)
    h = 1e-6
    for qn in q[:200]:
        qd = rng.normal(size=7)
        state = kin.compute(qn, qd)
        for j in range(7):
            e = np.eye(7)[j]
            dJ = (kin.jacobian(qn + h * e) - kin.jacobian(qn - h * e)) / (2 * h)
            np.testing.assert_allclose(state.hessian[j], dJ, atol=1e-7)
        Jdot = (kin.jacobian(qn + h * qd) - kin.jacobian(qn - h * qd)) / (2 * h)
        np.testing.assert_allclose(state.jdot_qd, Jdot @ qd, atol=1e-7)


@pytest.mark.parametrize("joint", [0, 6])
def test_manipulability_is_invariant_to_the_first_and_last_joint(robot, configs, joint):
    # q1 rotates the whole arm about the base's vertical; q7 spins the EE about an axis through the EE point
    q, _ = configs
    kin = ArmKinematics(robot)
    rng = np.random.default_rng(joint)
    for qn in q[:100]:
        moved = qn.copy()
        moved[joint] = rng.uniform(robot.q_lower[joint], robot.q_upper[joint])
        assert kin.compute(moved).manipulability == pytest.approx(kin.compute(qn).manipulability, rel=1e-9)


def test_batched_face_matches_pytorch_kinematics(robot, configs):
    pk = pytest.importorskip("pytorch_kinematics")
    chain = pk.build_serial_chain_from_urdf(robot.urdf_text.encode(), "panda_flange", "panda_link0")
    chain = chain.to(dtype=torch.float64)
    q = torch.from_numpy(configs[0][:200])
    ref = chain.forward_kinematics(q).get_matrix()
    J_ref = chain.jacobian(q)
    state = BatchKinematics(robot, dtype=torch.float64).compute(q)
    # pytorch-kinematics builds joint offsets in float32 (~2e-8 m off): compare at 1e-6
    np.testing.assert_allclose(state.p_armbase_ee.numpy(), ref[:, :3, 3].numpy(), atol=1e-6)
    np.testing.assert_allclose(state.R_armbase_ee.numpy(), ref[:, :3, :3].numpy(), atol=1e-6)
    np.testing.assert_allclose(state.jacobian.numpy(), J_ref.numpy(), atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_batched_face_cuda_matches_cpu(robot, configs):
    q = torch.from_numpy(configs[0])
    cpu = BatchKinematics(robot, dtype=torch.float64).compute(q)
    gpu = BatchKinematics(robot, dtype=torch.float64, device="cuda").compute(q)
    torch.testing.assert_close(gpu.jacobian.cpu(), cpu.jacobian, atol=1e-9, rtol=0)
    torch.testing.assert_close(gpu.manipulability.cpu(), cpu.manipulability, atol=1e-9, rtol=1e-9)


def test_dynamics_match_the_simulation_model(robot, configs):
    """M and bias of ArmDynamics equal those of a full mj_forward on the sim's own model, base moving."""
    q, base = configs
    dyn = ArmDynamics()
    model = build_model()
    data = mujoco.MjData(model)
    qadr_base, qadr_arm = qpos_index(model)
    vadr_base, vadr_arm = dof_index(model)
    rng = np.random.default_rng(3)
    M_full = np.zeros((model.nv, model.nv))
    for n in range(50):
        qd, base_vel = rng.normal(size=7), rng.normal(size=3) * 0.5
        M, bias = dyn.compute(q[n], qd, base[n], base_vel)
        data.qpos[qadr_base], data.qpos[qadr_arm] = base[n], q[n]
        data.qvel[vadr_base], data.qvel[vadr_arm] = base_vel, qd
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, M_full)
        np.testing.assert_allclose(M, M_full[np.ix_(vadr_arm, vadr_arm)], atol=1e-12)
        np.testing.assert_allclose(bias, data.qfrc_bias[vadr_arm], atol=1e-10)
        assert np.all(np.linalg.eigvalsh(M) > 0)


def test_stacked_jacobians_equal_the_single_ones_to_the_bit(robot, configs):
    q, _ = configs
    kin = ArmKinematics(robot)
    single = np.stack([kin.jacobian(qn) for qn in q])
    assert np.array_equal(kin.jacobians(q, chunk=300), single)  # chunks of unequal length too
    assert kin.jacobians(q[:0]).shape == (0, 6, 7)


def test_pseudo_inverse_from_the_cholesky_factor_is_the_moore_penrose_one(robot, configs):
    q, _ = configs
    kin = ArmKinematics(robot)
    for qn in q[:100]:
        state = kin.compute(qn)
        np.testing.assert_allclose(state.J_pinv, np.linalg.pinv(state.jacobian), atol=1e-9)
        assert state.manipulability == pytest.approx(
            np.sqrt(np.linalg.det(state.jacobian @ state.jacobian.T))
        )


def test_a_singular_jacobian_has_zero_manipulability_and_no_pseudo_inverse(robot):
    kin = ArmKinematics(robot)
    J = np.zeros((6, 7))
    J[:, :5] = np.random.default_rng(1).normal(size=(6, 5))  # rank 5
    H, grad = kin.manipulability_and_grad(J, kin.hessian(J))
    assert H == 0.0 and np.all(grad == 0.0)


def _with_singular_values(sv, seed=3):
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    return U @ np.diag(sv) @ V[:6]


@pytest.mark.parametrize(
    "ratio, singular",
    [
        (1e-9, True),  # the Cholesky of J Jᵀ succeeds here: the decision must not be its
        (RANK_RTOL / 3, True),  # inside the band the Frobenius bound cannot decide: the SVD does
        (RANK_RTOL * 3, False),
        (1e-3, False),
    ],
)
def test_singularity_is_decided_by_the_ratio_of_singular_values(robot, ratio, singular):
    kin = ArmKinematics(robot)
    sv = np.array([2.0, 1.5, 1.0, 0.8, 0.5, 2.0 * ratio])
    J = _with_singular_values(sv)
    _, _, H, grad, J_pinv = kin.differential(J)
    if singular:
        assert H == 0.0 and np.all(grad == 0.0) and J_pinv is None
    else:
        assert H == pytest.approx(np.prod(sv), rel=1e-6)
        np.testing.assert_allclose(J_pinv, np.linalg.pinv(J), rtol=1e-6, atol=1e-9 / ratio)


def test_mujoco_ee_kinematics_give_the_same_state_as_the_chain(robot, configs):
    """The controller's path: EE pose and Jacobian from ArmDynamics (world), rotated into the arm base."""
    q, base = configs
    kin, dyn = ArmKinematics(robot), ArmDynamics()
    rng = np.random.default_rng(11)
    for n in range(100):
        qd = rng.normal(size=7)
        dyn.forward(q[n], qd, base[n], np.zeros(3))
        p_w, R_w, J_w = dyn.ee_kinematics()
        T_world_A = T_world_base(*base[n]) @ robot.T_base_armbase
        R_A_w = T_world_A[:3, :3].T
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R_A_w @ R_w, R_A_w @ (p_w - T_world_A[:3, 3])
        via_mujoco = kin.compute_from_jacobian(T, (R_A_w @ J_w).reshape(6, 7), qd)
        chain = kin.compute(q[n], qd)
        for a, b in zip(via_mujoco[:4], chain[:4], strict=True):
            np.testing.assert_allclose(a, b, atol=1e-9)
        assert via_mujoco.manipulability == pytest.approx(chain.manipulability, rel=1e-9)
        np.testing.assert_allclose(via_mujoco.manipulability_grad, chain.manipulability_grad, atol=1e-9)


def test_inverse_dynamics_is_m_qdd_plus_bias_plus_the_base_coupling(configs):
    q, base = configs
    dyn = ArmDynamics()
    _, vadr_arm = dof_index(dyn.model)
    vadr_base = dof_index(dyn.model)[0]
    M_full = np.zeros((dyn.model.nv, dyn.model.nv))
    rng = np.random.default_rng(4)
    for n in range(50):
        qd, qdd, base_vel, base_acc = (
            rng.normal(size=7),
            rng.normal(size=7),
            rng.normal(size=3),
            rng.normal(size=3),
        )
        tau = dyn.torque(q[n], qd, base[n], base_vel, qdd, base_acc)
        M, bias = dyn.compute(q[n], qd, base[n], base_vel)
        mujoco.mj_fullM(dyn.model, dyn.data, M_full)
        expected = M @ qdd + bias + M_full[np.ix_(vadr_arm, vadr_base)] @ base_acc
        np.testing.assert_allclose(tau, expected, atol=1e-10)
