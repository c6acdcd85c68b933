"""Trajectory generators: derivatives against finite differences, end conditions, interpolation, errors."""

import numpy as np
import pytest

from sim.trajectory import (
    GENERATORS,
    Trajectory,
    TrajectoryError,
    Waypoint,
    matrix_to_quat,
    quat_conj,
    quat_from_rpy,
    quat_log,
    quat_mul,
    quat_to_matrix,
    rotation_error,
)


def _random_waypoints(seed: int, n: int = 5) -> list[Waypoint]:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(1.5, 3.0, n))
    pos = np.cumsum(rng.uniform(-0.5, 0.5, (n, 3)), axis=0)
    rpy = rng.uniform(-0.6, 0.6, (n, 3))
    return [Waypoint(float(t), p, quat_from_rpy(*r)) for t, p, r in zip(times, pos, rpy, strict=True)]


def _fd_errors(tr: Trajectory, times: np.ndarray, h: float = 1e-5) -> np.ndarray:
    worst = np.zeros(4)
    for t in times:
        a, b, c = tr.sample(t), tr.sample(t + h), tr.sample(t - h)
        w_fd = 2 * quat_log(quat_mul(b.quat_wxyz, quat_conj(c.quat_wxyz))) / (2 * h)
        errs = (
            np.abs((b.pos_m - c.pos_m) / (2 * h) - a.vel_mps).max(),
            np.abs((b.vel_mps - c.vel_mps) / (2 * h) - a.acc_mps2).max(),
            np.abs(w_fd - a.omega_radps).max(),
            np.abs((b.omega_radps - c.omega_radps) / (2 * h) - a.alpha_radps2).max(),
        )
        worst = np.maximum(worst, errs)
    return worst


@pytest.mark.parametrize("generator", GENERATORS)
@pytest.mark.parametrize("seed", [1, 2])
def test_velocity_and_acceleration_match_finite_differences(generator, seed):
    wps = _random_waypoints(seed)
    tr = Trajectory(wps, generator, blend_s=0.8)
    rng = np.random.default_rng(seed + 100)
    times = rng.uniform(tr.t_start_s - 0.5, tr.t_end_s + 0.5, 150)
    lin_v, lin_a, ang_v, ang_a = _fd_errors(tr, times)
    assert lin_v < 1e-6 and lin_a < 1e-5
    assert ang_v < 1e-6
    assert ang_a < 1e-4


@pytest.mark.parametrize("generator", GENERATORS)
def test_starts_and_ends_at_rest_on_the_end_waypoints(generator):
    wps = _random_waypoints(3)
    tr = Trajectory(wps, generator, blend_s=0.8)
    for t, wp in (
        (tr.t_start_s, wps[0]),
        (tr.t_end_s, wps[-1]),
        (tr.t_start_s - 1, wps[0]),
        (tr.t_end_s + 1, wps[-1]),
    ):
        s = tr.sample(t)
        np.testing.assert_allclose(s.pos_m, wp.pos_m, atol=1e-12)
        assert abs(abs(float(s.quat_wxyz @ wp.quat_wxyz)) - 1) < 1e-9
        np.testing.assert_allclose(s.vel_mps, 0, atol=1e-12)
        np.testing.assert_allclose(s.omega_radps, 0, atol=1e-9)
    for t in np.linspace(tr.t_start_s, tr.t_end_s, 50):
        assert abs(np.linalg.norm(tr.sample(t).quat_wxyz) - 1) < 1e-12


def test_catmull_rom_passes_every_waypoint_at_its_time():
    wps = _random_waypoints(4)
    tr = Trajectory(wps, "catmull_rom")
    for wp in wps:
        s = tr.sample(wp.t_s)
        np.testing.assert_allclose(s.pos_m, wp.pos_m, atol=1e-12)
        assert np.linalg.norm(rotation_error(wp.quat_wxyz, s.quat_wxyz)) < 1e-9


def test_lspb_two_waypoints_is_a_trapezoid_with_the_expected_cruise():
    q = quat_from_rpy(np.pi, 0, 0)
    tr = Trajectory([Waypoint(1.0, [0.6, 0, 0.8], q), Waypoint(33.0, [3.6, 0, 0.8], q)], "lspb", blend_s=2.0)
    cruise = 3.0 / (32.0 - 2.0)  # the line runs between the blend centres
    np.testing.assert_allclose(tr.sample(17.0).vel_mps, [cruise, 0, 0], atol=1e-12)
    np.testing.assert_allclose(tr.sample(17.0).acc_mps2, 0, atol=1e-12)
    np.testing.assert_allclose(tr.sample(2.0).acc_mps2, [cruise / 2.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(tr.sample(32.0).acc_mps2, [-cruise / 2.0, 0, 0], atol=1e-12)
    speeds = [np.linalg.norm(tr.sample(t).vel_mps) for t in np.linspace(0, 34, 341)]
    assert max(speeds) <= cruise + 1e-12


def test_lspb_lines_pass_interior_waypoints_and_blends_stay_close():
    wps = _random_waypoints(5)
    tr = Trajectory(wps, "lspb", blend_s=0.5)
    for wp in wps[1:-1]:
        # the blend cuts the corner by at most |Δv| tb / 8
        assert np.linalg.norm(tr.sample(wp.t_s).pos_m - wp.pos_m) < 0.5


def test_quaternion_helpers_round_trip():
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quat(quat_to_matrix(q)), q, atol=1e-12)
        R = quat_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    a, b = quat_from_rpy(0.1, 0.2, 0.3), quat_from_rpy(0.1, 0.2, 0.35)
    e = rotation_error(b, a)  # R_b = Exp(e) R_a: a yaw step of 0.05 about world z
    np.testing.assert_allclose(e, [0, 0, 0.05], atol=1e-12)


def test_bad_trajectories_say_what_is_wrong():
    q = [1.0, 0, 0, 0]
    with pytest.raises(TrajectoryError, match="valid: lspb, bspline, catmull_rom"):
        Trajectory([Waypoint(0, [0, 0, 0], q), Waypoint(1, [1, 0, 0], q)], "cubic")
    with pytest.raises(TrajectoryError, match="at least 2 waypoints"):
        Trajectory([Waypoint(0, [0, 0, 0], q)])
    with pytest.raises(TrajectoryError, match="strictly increasing"):
        Trajectory([Waypoint(1, [0, 0, 0], q), Waypoint(1, [1, 0, 0], q)])
    with pytest.raises(TrajectoryError, match="too long"):
        Trajectory([Waypoint(0, [0, 0, 0], q), Waypoint(1, [1, 0, 0], q)], "lspb", blend_s=0.8)
    with pytest.raises(TrajectoryError, match="no direction"):
        Trajectory([Waypoint(0, [0, 0, 0], [0, 0, 0, 0]), Waypoint(1, [1, 0, 0], q)])


@pytest.mark.parametrize("generator", GENERATORS)
def test_plain_float_samples_equal_the_array_samples(generator):
    tr = Trajectory(_random_waypoints(4), generator, blend_s=0.8)
    for t in np.linspace(tr.t_start_s - 0.5, tr.t_end_s + 0.5, 60):
        lists, smp = tr.sample_lists(float(t)), tr.sample(float(t))
        for a, b in zip(lists, smp, strict=True):
            assert isinstance(a, list) and np.array_equal(np.array(a), b)
