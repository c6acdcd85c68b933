"""EE trajectories through world-frame waypoints: LSPB, cubic B-spline and Catmull-Rom.

Every generator gives, at any time t [s], the pose (position [m], unit quaternion wxyz), the twist
(linear velocity [m/s], angular velocity [rad/s], both in the world frame) and the acceleration
(linear [m/s²], angular [rad/s²], world frame). Before the first waypoint's time the trajectory holds
the first pose, after the last it holds the last one, at rest.

Position, per generator:

* `lspb`: linear segments with parabolic blends (Craig, "Introduction to Robotics", ch. 7). The
  straight lines pass through the interior waypoints at their times; a blend of `blend_s` around each
  interior waypoint cuts the corner; the first and last blends sit inside the trajectory, so it starts
  and ends at rest exactly at the first and last waypoints. With two waypoints it is the classical
  trapezoidal-velocity profile.
* `bspline`: a clamped uniform cubic B-spline whose control points are the waypoints, the first and
  last repeated so the motion starts and ends at rest (C2; it approximates the interior waypoints,
  and only the first and last times are used).
* `catmull_rom`: a cubic Hermite spline through every waypoint at its time, tangents
  (p[i+1] - p[i-1]) / (t[i+1] - t[i-1]) and zero at the ends (C1, interpolating).

Orientation is a quaternion interpolation: squad (spherical cubic, C1) through the waypoint quaternions,
driven by a scalar progress s(t) in [0, n-1] that each generator makes by applying its own scheme to the
waypoint indices. So the rotation follows the same timing as the position, starts and ends at rest and
has a continuous angular velocity. Angular velocity and acceleration are the analytic chain rule on s
(dq/ds, d²q/ds² by central differences in s, a smooth function between waypoints).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sim.errors import SimError

GENERATORS: tuple[str, ...] = ("lspb", "bspline", "catmull_rom")


class TrajectoryError(SimError):
    """A trajectory that cannot be built (too few waypoints, bad times, unknown generator...)."""


class TrajectorySample(NamedTuple):
    """The reference at one time; world frame."""

    pos_m: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,) unit, w >= 0 not guaranteed (continuous along the path)
    vel_mps: np.ndarray  # (3,)
    omega_radps: np.ndarray  # (3,) world frame
    acc_mps2: np.ndarray  # (3,)
    alpha_radps2: np.ndarray  # (3,) world frame


# ---------------------------------------------------------------- quaternions (wxyz, plain floats)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (wxyz)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = math.sqrt(float(q @ q))
    if not n > 0.0 or not math.isfinite(n):
        raise TrajectoryError(f"quaternion {q.tolist()} has no direction (norm {n})")
    return q / n


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector / 2 of a unit quaternion: log(q) = (θ/2) n (pure part)."""
    v = q[1:]
    s = math.sqrt(float(v @ v))
    if s < 1e-12:
        return v.copy()
    return math.atan2(s, float(q[0])) / s * v


def quat_exp(v: np.ndarray) -> np.ndarray:
    """exp of a pure quaternion (0, v): (cos|v|, sin|v| v/|v|)."""
    a = math.sqrt(float(v @ v))
    if a < 1e-12:
        return np.array([1.0, v[0], v[1], v[2]])
    s = math.sin(a) / a
    return np.array([math.cos(a), s * v[0], s * v[1], s * v[2]])


def slerp(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    """Spherical linear interpolation a -> b, u in [0, 1] (no short-path flip: the caller keeps
    consecutive quaternions in one hemisphere)."""
    return quat_mul(a, quat_exp(u * quat_log(quat_mul(quat_conj(a), b))))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (wxyz)."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def shepperd_wxyz(R) -> tuple[float, float, float, float]:  # noqa: ANN001 - a (3, 3) array or nested lists
    """The quaternion (w, x, y, z) of a rotation matrix by Shepperd's method, neither normalized nor of a
    chosen sign (unit when R is a rotation): the largest of w, x, y, z is found first and the others divide
    by it, so no division is by a small number. Plain floats in, plain floats out: the arm runs it each tick."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (wxyz, w >= 0) of a rotation matrix (Shepperd's method)."""
    q = np.array(shepperd_wxyz(np.asarray(R, dtype=np.float64).tolist()))  # plain floats: ~5x faster
    q /= math.sqrt(float(q @ q))
    return q if q[0] >= 0 else -q


def quat_from_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """wxyz quaternion of R = Rz(yaw) Ry(pitch) Rx(roll) (URDF convention)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def rotation_error(q_ref_wxyz: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation vector e (rad) with R_ref = Exp(e) R, i.e. the error expressed in the common frame."""
    qe = quat_mul(q_ref_wxyz, quat_conj(q_wxyz))
    if qe[0] < 0:
        qe = -qe
    return 2.0 * quat_log(qe)


# plain-float quaternion steps (tuples) for the hot path: one call each, no numpy


def _mul_log(a: tuple, b: tuple) -> tuple:
    """log(a ⊗ b) (the pure part, = rotation vector / 2) of unit quaternions as tuples (wxyz)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (x, y, z)
    f = math.atan2(s, w) / s
    return (f * x, f * y, f * z)


def _conj_mul_log(a: tuple, b: tuple) -> tuple:
    """log(a* ⊗ b) of unit quaternions as tuples (wxyz)."""
    return _mul_log((a[0], -a[1], -a[2], -a[3]), b)


def _mul_conj_log(a: tuple, b: tuple) -> tuple:
    """log(a ⊗ b*) of unit quaternions as tuples (wxyz)."""
    return _mul_log(a, (b[0], -b[1], -b[2], -b[3]))


def _mul_exp(q: tuple, L: tuple, u: float) -> tuple:
    """q ⊗ exp(u L) for a quaternion q and a log L (3,), as tuples: slerp from q, fraction u."""
    v0, v1, v2 = u * L[0], u * L[1], u * L[2]
    a = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if a < 1e-12:
        bw, bx, by, bz = 1.0, v0, v1, v2
    else:
        f = math.sin(a) / a
        bw, bx, by, bz = math.cos(a), f * v0, f * v1, f * v2
    aw, ax, ay, az = q
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


# ---------------------------------------------------------------- scalar schemes (vectorized over dims)


def _smooth_ramp(tau: float, tb: float) -> tuple[float, float, float]:
    """R(τ), R'(τ), R''(τ) of the ramp smoothed by a parabola over |τ| <= tb/2."""
    h = 0.5 * tb
    if tau <= -h:
        return 0.0, 0.0, 0.0
    if tau >= h:
        return tau, 1.0, 0.0
    u = tau + h
    return u * u / (2 * tb), u / tb, 1.0 / tb


class _Lspb:
    """p(t) = p0 + Σ_i Δv_i R(t - c_i): lines through the waypoints, parabolic blends of width tb."""

    def __init__(self, times: np.ndarray, values: np.ndarray, blend_s: float) -> None:
        n = len(times)
        tb = float(blend_s)
        if not tb > 0:
            raise TrajectoryError(f"lspb blend_s must be > 0 s, got {tb}")
        c = times.astype(float).copy()
        c[0] += tb / 2
        c[-1] -= tb / 2
        gaps = np.diff(c)
        if np.any(gaps < tb):
            raise TrajectoryError(
                f"lspb blend_s = {tb} s is too long for segment durations {np.diff(times).tolist()} s: "
                "blends may not overlap (interior segments >= blend_s, the first and last >= 1.5 blend_s, "
                "a single segment >= 2 blend_s)"
            )
        v = np.zeros((n + 1, values.shape[1]))  # v[0] before the start, v[i+1] on segment i, v[n] = 0
        for i in range(n - 1):
            t_a = c[0] if i == 0 else times[i]
            t_b = c[-1] if i == n - 2 else times[i + 1]
            # the first line passes p0 at c0, the last p[n-1] at c[-1], the others p[i] at t[i]
            v[i + 1] = (values[i + 1] - values[i]) / (t_b - t_a)
        self.p0 = values[0].astype(float)
        self.centres = c
        self.dv = np.diff(v, axis=0)  # (n, d)
        self.tb = tb
        self.t0, self.t1 = float(times[0]), float(times[-1])
        self._blends = list(zip(c.tolist(), self.dv.tolist(), strict=True))  # plain floats: the hot path
        self._p0 = self.p0.tolist()

    def __call__(self, t: float) -> tuple[list, list, list]:
        p = list(self._p0)
        d = len(p)
        v = [0.0] * d
        a = [0.0] * d
        for ci, dvi in self._blends:
            r, dr, ddr = _smooth_ramp(t - ci, self.tb)
            if r == 0.0 and dr == 0.0:
                break  # later blends have not started either
            for j in range(d):
                x = dvi[j]
                p[j] += x * r
                v[j] += x * dr
                a[j] += x * ddr
        return p, v, a


class _BSpline:
    """Clamped uniform cubic B-spline over [t0, t1]; control points = waypoints with ends repeated."""

    _M = np.array([[-1, 3, -3, 1], [3, -6, 3, 0], [-3, 0, 3, 0], [1, 4, 1, 0]], dtype=float) / 6.0

    def __init__(self, times: np.ndarray, values: np.ndarray) -> None:
        # repeating each end point three times makes the uniform spline start/end there at rest
        self.ctrl = np.vstack([values[:1], values[:1], values, values[-1:], values[-1:]])
        self.n_spans = len(self.ctrl) - 3
        self.t0, self.t1 = float(times[0]), float(times[-1])
        self.h = (self.t1 - self.t0) / self.n_spans
        # per span and dimension, the coefficients of u^3, u^2, u, 1 as plain floats: made once
        self._coef = [(self._M @ self.ctrl[k : k + 4]).T.tolist() for k in range(self.n_spans)]

    def __call__(self, t: float) -> tuple[list, list, list]:
        x = (min(max(t, self.t0), self.t1) - self.t0) / self.h
        k = min(int(x), self.n_spans - 1)
        u = x - k
        h = self.h
        hh = h * h
        inside = self.t0 <= t <= self.t1
        p, v, a = [], [], []
        for c0, c1, c2, c3 in self._coef[k]:  # per dimension
            p.append(((c0 * u + c1) * u + c2) * u + c3)
            v.append(((3 * c0 * u + 2 * c1) * u + c2) / h if inside else 0.0)
            a.append((6 * c0 * u + 2 * c1) / hh if inside else 0.0)
        return p, v, a


class _CatmullRom:
    """Cubic Hermite through each waypoint at its time; Catmull-Rom tangents, zero at the ends."""

    def __init__(self, times: np.ndarray, values: np.ndarray) -> None:
        n = len(times)
        m = np.zeros_like(values, dtype=float)
        for i in range(1, n - 1):
            m[i] = (values[i + 1] - values[i - 1]) / (times[i + 1] - times[i - 1])
        self.times, self.values, self.tangents = times.astype(float), values.astype(float), m
        self.t0, self.t1 = float(times[0]), float(times[-1])
        self._ts, self._vs, self._ms = self.times.tolist(), self.values.tolist(), m.tolist()  # plain floats

    def __call__(self, t: float) -> tuple[list, list, list]:
        ts = self._ts
        if t <= self.t0 or t >= self.t1:
            p = self._vs[0] if t <= self.t0 else self._vs[-1]
            return list(p), [0.0] * len(p), [0.0] * len(p)
        k = min(bisect.bisect_right(ts, t) - 1, len(ts) - 2)
        dt = ts[k + 1] - ts[k]
        u = (t - ts[k]) / dt
        u2, u3 = u * u, u * u * u
        h00, h10, h01, h11 = 2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2
        d00, d10, d01, d11 = 6 * u2 - 6 * u, 3 * u2 - 4 * u + 1, -6 * u2 + 6 * u, 3 * u2 - 2 * u
        e00, e10, e01, e11 = 12 * u - 6, 6 * u - 4, -12 * u + 6, 6 * u - 2
        dt2 = dt * dt
        p, v, a = [], [], []
        for p0, p1, t0, t1 in zip(self._vs[k], self._vs[k + 1], self._ms[k], self._ms[k + 1], strict=True):
            m0, m1 = t0 * dt, t1 * dt
            p.append(h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1)
            v.append((d00 * p0 + d10 * m0 + d01 * p1 + d11 * m1) / dt)
            a.append((e00 * p0 + e10 * m0 + e01 * p1 + e11 * m1) / dt2)
        return p, v, a


# ---------------------------------------------------------------- the trajectory


@dataclass(frozen=True)
class Waypoint:
    """A world-frame EE pose at a time: t_s [s], pos_m (3,) [m], quat_wxyz (4,)."""

    t_s: float
    pos_m: np.ndarray
    quat_wxyz: np.ndarray


class Trajectory:
    """An EE trajectory through world-frame waypoints; `sample(t_s)` gives pose, twist and acceleration.

    Args:
        waypoints: at least two, strictly increasing times.
        generator: one of GENERATORS ("lspb", "bspline", "catmull_rom").
        blend_s: LSPB blend duration [s] (ignored by the splines).
    """

    def __init__(self, waypoints: list[Waypoint], generator: str = "lspb", blend_s: float = 1.0) -> None:
        if generator not in GENERATORS:
            raise TrajectoryError(
                f"unknown trajectory generator {generator!r}; valid: {', '.join(GENERATORS)}"
            )
        if len(waypoints) < 2:
            raise TrajectoryError(f"a trajectory needs at least 2 waypoints, got {len(waypoints)}")
        times = np.array([float(w.t_s) for w in waypoints])
        if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise TrajectoryError(
                f"waypoint times must be finite and strictly increasing, got {times.tolist()}"
            )
        pos = np.array([np.asarray(w.pos_m, dtype=float).reshape(3) for w in waypoints])  # (n, 3)
        if not np.all(np.isfinite(pos)):
            raise TrajectoryError("waypoint positions must be finite")
        quats = [quat_normalize(np.asarray(w.quat_wxyz, dtype=float).reshape(4)) for w in waypoints]
        for i in range(1, len(quats)):  # keep consecutive quaternions in one hemisphere (shortest path)
            if float(quats[i] @ quats[i - 1]) < 0:
                quats[i] = -quats[i]
        self.generator = generator
        self.waypoints = tuple(waypoints)
        self.t_start_s, self.t_end_s = float(times[0]), float(times[-1])
        self._quats = np.array(quats)  # (n, 4)
        n = len(waypoints)
        idx = np.arange(n, dtype=float)[:, None]  # (n, 1): the progress s at each waypoint
        values = np.hstack([pos, idx])  # (n, 4): position and progress share one scheme
        if generator == "lspb":
            self._scheme = _Lspb(times, values, blend_s)
        elif generator == "bspline":
            self._scheme = _BSpline(times, values)
        else:
            self._scheme = _CatmullRom(times, values)
        self._constant_rot = bool(np.all(np.abs(self._quats - self._quats[0]) < 1e-15))
        # squad inner control quaternions
        inner = []
        for i in range(n):
            qi = self._quats[i]
            if i == 0 or i == n - 1:
                inner.append(qi.copy())
                continue
            qi_inv = quat_conj(qi)
            lg = quat_log(quat_mul(qi_inv, self._quats[i + 1])) + quat_log(
                quat_mul(qi_inv, self._quats[i - 1])
            )
            inner.append(quat_mul(qi, quat_exp(-0.25 * lg)))
        self._inner = np.array(inner)
        self._qt = [tuple(float(c) for c in q) for q in self._quats]  # plain floats for the hot path
        self._it = [tuple(float(c) for c in q) for q in self._inner]
        self._q0 = self._qt[0]
        self._seg_log = [_conj_mul_log(a, b) for a, b in zip(self._qt[:-1], self._qt[1:], strict=True)]
        self._inner_log = [_conj_mul_log(a, b) for a, b in zip(self._it[:-1], self._it[1:], strict=True)]

    def compiled_table(self) -> np.ndarray | None:
        """The trajectory as a compiled kernel samples it (services/arm/law_jit.py's `lspb_sample`), where
        one does: an LSPB of a constant orientation (the other generators and a turning orientation: None).
        Float64: [blend_s, number of blends, p0 (3), the orientation (w, x, y, z), then per blend its
        centre and its velocity change (3)], the values `sample_lists` uses."""
        if self.generator != "lspb" or not self._constant_rot:
            return None
        scheme = self._scheme
        table = [scheme.tb, float(len(scheme._blends)), *scheme._p0[:3], *self._q0]
        for ci, dvi in scheme._blends:
            table += [ci, *dvi[:3]]
        return np.array(table, dtype=np.float64)

    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    def _squad(self, s: float) -> tuple:
        n = len(self._qt)
        s = min(max(s, 0.0), n - 1.0)
        k = min(int(s), n - 2)
        u = s - k
        # slerp(q0, q1, u) = q0 exp(u log(q0* q1)), the logs made once per segment
        qa = _mul_exp(self._qt[k], self._seg_log[k], u)
        qb = _mul_exp(self._it[k], self._inner_log[k], u)
        return _mul_exp(qa, _conj_mul_log(qa, qb), 2 * u * (1 - u))

    def quat_at_progress(self, s: float) -> np.ndarray:
        """The orientation at progress s in [0, n-1] (s = i at waypoint i)."""
        return quat_normalize(np.array(self._squad(s)))

    def sample_lists(self, t_s: float) -> tuple[list, list, list, list, list, list]:
        """`sample` as plain-float lists (pos, quat, vel, omega, acc, alpha): for the 1 kHz loop."""
        pv, vv, av = self._scheme(float(t_s))
        pos, vel, acc = pv[:3], vv[:3], av[:3]
        if self._constant_rot:
            return pos, list(self._q0), vel, [0.0, 0.0, 0.0], acc, [0.0, 0.0, 0.0]
        s, sd, sdd = float(pv[3]), float(vv[3]), float(av[3])
        q = self.quat_at_progress(s).tolist()
        # ω per unit progress (world): ω_s(x) = 2 log(q(x+h) q(x-h)*) / 2h, on x in [h, n-1-h];
        # its derivative in s by a difference over a window of 2 h2 kept inside that range
        n1 = len(self._quats) - 1.0
        h, h2 = 1e-5, 1e-3
        w_s = self._omega_per_progress(min(max(s, h), n1 - h), h)
        x1 = min(max(s - h2, h), n1 - h - 2 * h2)
        x2 = x1 + 2 * h2
        w1, w2 = self._omega_per_progress(x1, h), self._omega_per_progress(x2, h)
        omega = [w * sd for w in w_s]
        alpha = [(b - a) / (x2 - x1) * sd * sd + w * sdd for a, b, w in zip(w1, w2, w_s, strict=True)]
        return pos, q, vel, omega, acc, alpha

    def sample(self, t_s: float) -> TrajectorySample:
        """Pose, twist and acceleration at time t_s [s] (world frame)."""
        return TrajectorySample(*(np.array(x) for x in self.sample_lists(t_s)))

    def _omega_per_progress(self, x: float, h: float) -> tuple[float, float, float]:
        w = _mul_conj_log(self._squad(x + h), self._squad(x - h))
        return w[0] / h, w[1] / h, w[2] / h

    def sample_world_T(self, t_s: float) -> np.ndarray:
        """The 4x4 world pose at t_s."""
        smp = self.sample(t_s)
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(smp.quat_wxyz)
        T[:3, 3] = smp.pos_m
        return T
