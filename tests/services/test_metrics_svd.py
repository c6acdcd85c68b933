"""compute_figures' Jacobian SVDs: one batched call with the values of matrix by matrix, and a state
without an SVD left out of every figure (counted), as if it had not been recorded."""

from __future__ import annotations

import dataclasses

import numpy as np

from schemas import irmpc_pb2 as pb
from services.experiments import metrics
from services.experiments.metrics import compute_figures
from sim.kinematics import ArmKinematics
from sim.robot import load_robot
from sim.scenario import load_scenario

ROBOT = load_robot()
SC = load_scenario("linear")


def _state(tick: int, q: np.ndarray, base_x_m: float) -> pb.RobotState:
    """A RobotState of a recording without the truth fields (the plain ones are the truth then)."""
    ref = SC.trajectory.sample(tick * 1e-3)
    m = pb.RobotState(tick=tick, base_x=base_x_m)
    m.header.sim_time_ns = tick * 1_000_000
    m.q.extend(q.tolist())
    m.T_world_ee.x, m.T_world_ee.y, m.T_world_ee.z = (ref.pos_m + [0.0, 0.0, 1e-3 * tick]).tolist()
    m.T_world_ee.qw, m.T_world_ee.qx, m.T_world_ee.qy, m.T_world_ee.qz = ref.quat_wxyz.tolist()
    return m


def _qs(n: int) -> np.ndarray:
    rng = np.random.default_rng(4)
    return rng.uniform(ROBOT.q_lower, ROBOT.q_upper, size=(n, ROBOT.n_joints))


def test_the_batched_svd_has_the_values_of_matrix_by_matrix_also_when_it_falls_back(monkeypatch):
    kin, Q = ArmKinematics(ROBOT), _qs(20)
    one_by_one = np.array([np.linalg.svd(J, compute_uv=False) for J in kin.jacobians(Q)])
    batched, has_svd = metrics._singular_values(kin, Q)
    # the same LAPACK routine per matrix: the same bits here; to rounding on any CPU (a batch's copies
    # may sit at other alignments, which a vectorized kernel may round differently)
    assert has_svd.all() and np.allclose(batched, one_by_one, rtol=1e-12, atol=1e-15)
    assert batched.flags.c_contiguous  # its rows' products are reduced as one row's

    svd = np.linalg.svd

    def batch_fails(a, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if np.ndim(a) == 3:
            raise np.linalg.LinAlgError("SVD did not converge")
        return svd(a, *args, **kwargs)

    monkeypatch.setattr(np.linalg, "svd", batch_fails)
    fallback, has_svd = metrics._singular_values(kin, Q)
    assert has_svd.all() and np.array_equal(fallback, one_by_one)

    def third_fails(a, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        if np.ndim(a) == 3 or np.array_equal(a, kin.jacobians(Q[2:3])[0]):
            raise np.linalg.LinAlgError("SVD did not converge")
        return svd(a, *args, **kwargs)

    monkeypatch.setattr(np.linalg, "svd", third_fails)
    fallback, has_svd = metrics._singular_values(kin, Q)
    assert has_svd.tolist() == [i != 2 for i in range(20)]
    assert np.array_equal(fallback[has_svd], one_by_one[has_svd]) and np.isnan(fallback[2]).all()
    none, has_svd = metrics._singular_values(kin, np.empty((0, ROBOT.n_joints)))
    assert none.shape == (0, 6) and has_svd.shape == (0,)


def test_a_state_without_an_svd_is_left_out_of_every_figure_and_counted(monkeypatch):
    Q = _qs(6)
    states = [_state(k, Q[k], 0.1 * k * k) for k in range(6)]
    svd_values = metrics._singular_values

    def none_for_the_third(kin, Q):  # noqa: ANN001, ANN202
        svs, has_svd = svd_values(kin, Q)
        svs[2], has_svd[2] = np.nan, False
        return svs, has_svd

    expected, expected_series = compute_figures(SC, ROBOT, states[:2] + states[3:], planner="t", seed=0)
    monkeypatch.setattr(metrics, "_singular_values", none_for_the_third)
    fig, series = compute_figures(SC, ROBOT, states, planner="t", seed=0)
    assert fig.skipped_samples == {"state_no_svd": 1}
    assert dataclasses.replace(fig, skipped_samples={}) == expected
    assert series == expected_series


def test_the_jacobians_batched_as_the_figures_batch_them_are_those_of_one_batch():
    kin, Q = ArmKinematics(ROBOT), _qs(2 * metrics.JACOBIAN_BATCH + 7)
    assert (
        kin.jacobians(Q, chunk=metrics.JACOBIAN_BATCH).tobytes() == kin.jacobians(Q, chunk=len(Q)).tobytes()
    )
