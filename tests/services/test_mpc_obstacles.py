"""Obstacle map: signed distances and their gradients, the footprint's covering circles."""

import numpy as np
import pytest

from services.mpc.errors import MpcError
from services.mpc.obstacles import Footprint, ObstacleMap


def test_footprint_circles_cover_the_rectangle():
    fp = Footprint.cover(0.93, 0.699, 3)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.465, -0.3495], [0.465, 0.3495], size=(5000, 2))
    corners = np.array([[sx * 0.465, sy * 0.3495] for sx in (-1, 1) for sy in (-1, 1)])
    pts = np.vstack((pts, corners))
    d = np.linalg.norm(pts[:, None, :] - np.stack((fp.offsets_m, 0 * fp.offsets_m), 1)[None], axis=-1)
    assert np.all(d.min(axis=1) <= fp.radius_m + 1e-12)
    with pytest.raises(MpcError):
        Footprint.cover(0.9, 0.7, 0)


def test_footprint_centre_jacobian_matches_finite_differences():
    fp = Footprint.cover(0.93, 0.699, 3)
    b = np.array([0.4, -0.3, 0.9])
    _, J = fp.centres(b)
    eps = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        fd = (fp.centres(b + e)[0] - fp.centres(b - e)[0]) / (2 * eps)
        np.testing.assert_allclose(J[0, :, :, i], fd[0], atol=1e-8)


def _map():
    return ObstacleMap(
        circles=np.array([[1.0, 1.0, 0.3], [-1.0, 0.5, 0.2]]),
        boxes=np.array([[2.0, -1.0, 0.4, 0.5, 0.2], [-2.0, -2.0, 0.0, 0.3, 0.3]]),
    )


def _brute_distance(m, p):
    """Distance to the nearest obstacle by dense boundary sampling (positive outside)."""
    best = np.inf
    for x, y, r in m.circles:
        best = min(best, np.hypot(p[0] - x, p[1] - y) - r)
    t = np.linspace(-1, 1, 4001)
    for x, y, yaw, hx, hy in m.boxes:
        edge = np.concatenate(
            [np.stack((t * hx, np.full_like(t, s * hy)), 1) for s in (-1, 1)]
            + [np.stack((np.full_like(t, s * hx), t * hy), 1) for s in (-1, 1)]
        )
        c, s = np.cos(yaw), np.sin(yaw)
        w = edge @ np.array([[c, s], [-s, c]]) + [x, y]
        q = np.array([[c, s], [-s, c]]) @ (p - [x, y])
        inside = abs(q[0]) < hx and abs(q[1]) < hy
        d = np.min(np.linalg.norm(w - p, axis=1))
        best = min(best, -d if inside else d)
    return best


def test_signed_distance_matches_brute_force_and_its_gradient_finite_differences():
    m = _map()
    rng = np.random.default_rng(3)
    pts = rng.uniform(-3, 3, size=(200, 2))
    d, g = m.signed_distance(pts)
    for p, di in zip(pts, d, strict=True):
        assert abs(di - _brute_distance(m, p)) < 2e-3
    eps = 1e-6
    for p, gi in zip(pts, g, strict=True):
        fd = np.array(
            [
                (m.signed_distance(p + e)[0] - m.signed_distance(p - e)[0])[0] / (2 * eps)
                for e in np.eye(2) * eps
            ]
        )
        if np.linalg.norm(fd) > 0.999:  # skip the medial-axis kinks, where the distance is not smooth
            np.testing.assert_allclose(gi, fd, atol=1e-5)
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0)


def test_inside_a_box_the_distance_is_negative():
    m = ObstacleMap(boxes=np.array([[0.0, 0.0, 0.3, 1.0, 0.5]]))
    d, g = m.signed_distance(np.array([[0.0, 0.0], [0.05, 0.02]]))
    assert np.all(d < 0)
    np.testing.assert_allclose(d[0], -0.5)


def test_empty_map_is_infinitely_far():
    d, g = ObstacleMap().signed_distance(np.zeros((3, 2)))
    assert np.all(np.isinf(d)) and np.all(g == 0)
    assert ObstacleMap().empty


def test_records_and_scenario_obstacles():
    m = ObstacleMap.from_records([{"circle": [1, 2, 0.5]}, {"box": [0, 0, 0, 1, 1]}])
    assert m.circles.shape == (1, 3) and m.boxes.shape == (1, 5)
    with pytest.raises(MpcError, match="circle"):
        ObstacleMap.from_records([{"cone": [1, 2]}])
    with pytest.raises(MpcError):
        ObstacleMap.from_records([{"circle": [1, 2]}])
    with pytest.raises(MpcError):
        ObstacleMap(circles=np.array([[0, 0, -1.0]]))
    from sim.scenario import Obstacle

    obs = (
        Obstacle("wall", "box", np.array([2.0, 1.2, 1.0]), np.array([2.0, 0.05, 1.0]), 0.1),
        Obstacle("post", "cylinder", np.array([1.0, -1.0, 0.5]), np.array([0.2, 0.5])),
    )
    s = ObstacleMap.from_scenario(obs)
    np.testing.assert_allclose(s.boxes, [[2.0, 1.2, 0.1, 2.0, 0.05]])
    np.testing.assert_allclose(s.circles, [[1.0, -1.0, 0.2]])
