"""Damped-least-squares IK: reaches FK targets, respects the limits, reports honest errors."""

import numpy as np
import pytest
import torch

from irm_model.errors import IrmError
from irm_model.ik import IkConfig, IkSolver, rotation_error
from sim.kinematics import ArmKinematics
from sim.robot import make_transform


@pytest.fixture(scope="module")
def kin(robot):
    return ArmKinematics(robot)


def test_reaches_poses_the_arm_can_reach(kin, robot):
    rng = np.random.default_rng(0)
    q = rng.uniform(robot.q_lower, robot.q_upper, (300, 7))
    T = np.stack([kin.fk(qi) for qi in q])
    res = IkSolver(robot, IkConfig(n_seeds=16)).solve(T, seed=1)
    assert res.success.mean() >= 0.99
    assert np.all(res.q >= robot.q_lower - 1e-12) and np.all(res.q <= robot.q_upper + 1e-12)
    # the reported errors are those of the returned q
    for i in np.flatnonzero(res.success)[:50]:
        Tq = kin.fk(res.q[i])
        assert np.linalg.norm(Tq[:3, 3] - T[i, :3, 3]) == pytest.approx(res.pos_err_m[i], abs=1e-9)
        assert res.pos_err_m[i] < 0.01 and res.rot_err_rad[i] < 0.05


def test_fails_on_poses_out_of_reach(robot):
    T = np.stack([make_transform(np.array([x, 0.0, 0.3]), np.zeros(3)) for x in (1.2, 1.5, 3.0)])
    res = IkSolver(robot, IkConfig(n_seeds=4, max_iters=60)).solve(T, seed=0)
    assert not res.success.any()
    assert np.all(res.pos_err_m > 0.2)


def test_a_good_initial_guess_is_used(kin, robot):
    q = np.array([[0.1, -0.4, 0.2, -2.0, 0.1, 1.7, 0.5]])
    res = IkSolver(robot, IkConfig(n_seeds=0, max_iters=5)).solve(kin.fk(q[0])[None], q_init=q)
    assert res.success[0]
    with pytest.raises(IrmError, match="seed"):
        IkSolver(robot, IkConfig(n_seeds=0)).solve(kin.fk(q[0])[None])


def test_same_seed_same_answer(kin, robot):
    T = np.stack([kin.fk(robot.q_home + 0.2 * i) for i in range(5)])
    solver = IkSolver(robot, IkConfig(n_seeds=4))
    np.testing.assert_array_equal(solver.solve(T, seed=3).q, solver.solve(T, seed=3).q)


def test_rotation_error_is_axis_times_angle():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for angle in (0.0, 0.3, 2.0, 3.1):
        R = make_transform(np.zeros(3), np.zeros(3))[:3, :3]
        from scipy.spatial.transform import Rotation

        Rt = Rotation.from_rotvec(angle * axis).as_matrix()
        e = rotation_error(torch.from_numpy(Rt[None]), torch.from_numpy(R[None]))[0].numpy()
        np.testing.assert_allclose(e, angle * axis, atol=1e-9)
