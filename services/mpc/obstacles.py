"""The obstacle map the MPC keeps its base footprint away from, as signed distances.

Obstacles live on the ground plane, in the world frame: circles (centre x, y m; radius m) and oriented
boxes (centre x, y m; yaw rad; half-sizes m). The base footprint (a length × width rectangle centred on the
base origin, x forward) is covered by `n` circles of equal radius along its long axis, so the base is clear
when every circle centre is at signed distance ≥ radius + margin from every obstacle.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from services.mpc.errors import MpcError


@dataclass(frozen=True)
class Footprint:
    """Covering circles of the base footprint: centres at `offsets_m` along body x, all of `radius_m`."""

    offsets_m: np.ndarray  # (n,)
    radius_m: float

    @staticmethod
    def cover(length_m: float, width_m: float, n_circles: int = 3) -> Footprint:
        """The n circles that cover a length × width rectangle: each covers a length/n × width cell."""
        if n_circles < 1 or length_m <= 0 or width_m <= 0:
            raise MpcError(
                f"footprint needs n_circles ≥ 1 and positive sizes, got {n_circles}, {length_m}, {width_m}"
            )
        cell = length_m / n_circles
        offsets = -0.5 * length_m + cell * (np.arange(n_circles) + 0.5)
        return Footprint(offsets, float(np.hypot(0.5 * cell, 0.5 * width_m)))

    def centres(self, base_xy_yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Circle centres (K, n, 2) in the world and their Jacobians (K, n, 2, 3) w.r.t. (x, y, yaw)."""
        b = np.asarray(base_xy_yaw, dtype=np.float64).reshape(-1, 3)
        c, s = np.cos(b[:, 2])[:, None], np.sin(b[:, 2])[:, None]
        o = self.offsets_m[None, :]
        P = np.stack((b[:, :1] + o * c, b[:, 1:2] + o * s), axis=-1)
        J = np.zeros(P.shape[:2] + (2, 3))
        J[..., 0, 0] = J[..., 1, 1] = 1.0
        J[..., 0, 2] = -o * s
        J[..., 1, 2] = o * c
        return P, J


@dataclass(frozen=True)
class ObstacleMap:
    """Circles (M, 3) rows [x m, y m, r m] and boxes (K, 5) rows [x m, y m, yaw rad, half_x m, half_y m]."""

    circles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))

    def __post_init__(self) -> None:
        c = np.asarray(self.circles, dtype=np.float64).reshape(-1, 3)
        b = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 5)
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(b))):
            raise MpcError("obstacle map must be finite")
        if np.any(c[:, 2] <= 0) or np.any(b[:, 3:] <= 0):
            raise MpcError("obstacle radii and half-sizes must be positive")
        object.__setattr__(self, "circles", c)
        object.__setattr__(self, "boxes", b)

    @property
    def empty(self) -> bool:
        return len(self.circles) + len(self.boxes) == 0

    @staticmethod
    def from_records(records: Iterable[Mapping[str, object]]) -> ObstacleMap:
        """From records such as {"circle": [x, y, r]} or {"box": [x, y, yaw, half_x, half_y]} (TOML/JSON)."""
        circles, boxes = [], []
        for rec in records:
            if "circle" in rec:
                circles.append(list(rec["circle"]))  # type: ignore[arg-type]
            elif "box" in rec:
                boxes.append(list(rec["box"]))  # type: ignore[arg-type]
            else:
                raise MpcError(f"obstacle record {dict(rec)!r}: expected a 'circle' or a 'box' key")
        try:
            return ObstacleMap(np.array(circles, dtype=float), np.array(boxes, dtype=float))
        except ValueError as exc:
            raise MpcError(
                f"bad obstacle records: {exc}; circle = [x, y, r], box = [x, y, yaw, hx, hy]"
            ) from exc

    @staticmethod
    def from_scenario(obstacles: Iterable[object]) -> ObstacleMap:
        """From a scenario's obstacles (sim.scenario.Obstacle: a box with half sizes, or a cylinder with
        radius and half height), projected on the ground plane."""
        circles, boxes = [], []
        for ob in obstacles:
            pos, size = np.asarray(ob.pos_m, dtype=float), np.asarray(ob.size_m, dtype=float)
            if ob.type == "box":
                boxes.append([pos[0], pos[1], float(ob.yaw_rad), size[0], size[1]])
            elif ob.type == "cylinder":
                circles.append([pos[0], pos[1], size[0]])
            else:
                raise MpcError(f"obstacle {ob.name!r}: type {ob.type!r}; valid: 'box', 'cylinder'")
        return ObstacleMap(np.array(circles, dtype=float), np.array(boxes, dtype=float))

    def merged(self, other: ObstacleMap) -> ObstacleMap:
        return ObstacleMap(np.vstack((self.circles, other.circles)), np.vstack((self.boxes, other.boxes)))

    def signed_distance(self, points_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (P,) in m from each point (P, 2) to the nearest obstacle (< 0 inside) and its gradient (P, 2).

        With no obstacles the distance is +inf and the gradient zero.
        """
        p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
        n = len(p)
        best_d = np.full(n, np.inf)
        best_g = np.zeros((n, 2))
        if len(self.circles):
            diff = p[:, None, :] - self.circles[None, :, :2]  # (P, M, 2)
            dist = np.linalg.norm(diff, axis=-1)  # (P, M)
            d = dist - self.circles[None, :, 2]
            i = np.argmin(d, axis=1)
            rows = np.arange(n)
            dmin = d[rows, i]
            dd = diff[rows, i]
            nrm = dist[rows, i]
            g = np.where(nrm[:, None] > 1e-12, dd / np.maximum(nrm, 1e-12)[:, None], np.array([1.0, 0.0]))
            better = dmin < best_d
            best_d = np.where(better, dmin, best_d)
            best_g = np.where(better[:, None], g, best_g)
        if len(self.boxes):
            d, g = _box_sdf(p, self.boxes)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            best_g = np.where(better[:, None], g, best_g)
        return best_d, best_g


def _box_sdf(p: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (P,) to the nearest of K oriented boxes and its gradient (P, 2)."""
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])  # (K,)
    diff = p[:, None, :] - boxes[None, :, :2]  # (P, K, 2)
    q = np.stack((c * diff[..., 0] + s * diff[..., 1], -s * diff[..., 0] + c * diff[..., 1]), axis=-1)
    a = np.abs(q) - boxes[None, :, 3:]  # (P, K, 2)
    outside = np.maximum(a, 0.0)
    d_out = np.linalg.norm(outside, axis=-1)
    d_in = np.minimum(np.max(a, axis=-1), 0.0)
    d = d_out + d_in  # (P, K)
    sign = np.where(q >= 0, 1.0, -1.0)
    g_out = sign * outside / np.maximum(d_out, 1e-12)[..., None]
    axis = np.argmax(a, axis=-1)  # (P, K)
    g_in = np.where(np.arange(2) == axis[..., None], sign, 0.0)
    g_box = np.where((d_out > 0)[..., None], g_out, g_in)
    g_world = np.stack(
        (c * g_box[..., 0] - s * g_box[..., 1], s * g_box[..., 0] + c * g_box[..., 1]), axis=-1
    )
    k = np.argmin(d, axis=1)
    rows = np.arange(len(p))
    return d[rows, k], g_world[rows, k]
