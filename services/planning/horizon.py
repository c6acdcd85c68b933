"""EE horizons on the bus: poses to and from messages, a decoded horizon (`Horizon`) and the last few of
them by stamp (`HorizonBook`), for every planner service (services.planning.shell)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from schemas import irmpc_pb2 as pb
from sim.trajectory import quat_to_matrix, shepperd_wxyz


@dataclass(frozen=True)
class EeHorizon:
    """The EE's desired poses ahead: (M,) increasing sim times [ns] and (M, 4, 4) poses in the world."""

    sim_time_ns: np.ndarray
    T_world_ee: np.ndarray
    # set by Horizon.extended on the horizon it builds from a usable one: `problem()` is known to be None
    _usable: bool = field(default=False, init=False, repr=False, compare=False)

    def problem(self) -> str | None:
        """Why this horizon cannot be used, or None."""
        if self._usable:
            return None
        t = np.asarray(self.sim_time_ns)
        T = np.asarray(self.T_world_ee)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or t.shape != (len(T),) or len(T) == 0:
            return f"shape: times {t.shape}, poses {T.shape}; expected (M,) and (M, 4, 4), M ≥ 1"
        if T.dtype == np.float64 and t.dtype in (np.int64, np.float64):
            return _PROBLEMS[_problem_kernel(np.ascontiguousarray(t), np.ascontiguousarray(T))]
        if not np.all(np.isfinite(T)):
            return "nan: a pose is not finite"
        if np.any(np.diff(t) <= 0):
            return "times: not strictly increasing"
        if orthonormality_error(T) > 1e-3:
            return "rotation: not orthonormal"
        return None

    def at(self, times_ns: np.ndarray) -> np.ndarray:
        """Poses (K, 4, 4) at `times_ns`: positions interpolated linearly, rotations of the nearest sample,
        both held at the ends. Compiled for strictly increasing sample times and no NaN query (the MPC's
        case): the same operations as the numpy code it falls back to otherwise (np.searchsorted, np.interp)."""
        t = np.asarray(self.sim_time_ns, dtype=np.float64)
        T = np.asarray(self.T_world_ee, dtype=np.float64)
        q = np.asarray(times_ns, dtype=np.float64)
        out = np.empty((len(q), 4, 4))
        if (
            t.ndim == 1
            and q.ndim == 1
            and len(t)
            and T.shape == (len(t), 4, 4)
            and _poses_at_kernel(
                np.ascontiguousarray(t), np.ascontiguousarray(T), np.ascontiguousarray(q), out
            )
        ):
            return out
        nearest = np.clip(np.searchsorted(t, q), 0, len(t) - 1)
        prev = np.clip(nearest - 1, 0, len(t) - 1)
        pick = np.where(np.abs(t[prev] - q) <= np.abs(t[nearest] - q), prev, nearest)
        out[:] = T[pick]
        for i in range(3):
            out[:, i, 3] = np.interp(q, t, T[:, i, 3])
        return out


@numba.njit(cache=True)
def _poses_at_kernel(t, T, q, out):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`EeHorizon.at` into `out` (K, 4, 4); False (nothing meant) unless t is strictly increasing and no
    query is NaN. Per query: j with t[j] <= q < t[j + 1] (the one index np.searchsorted and np.interp's
    search agree on then), the rotation of the nearer of t[j], t[j + 1] (the earlier on a tie), and
    np.interp's arithmetic: slope (f[j+1] - f[j]) / (t[j+1] - t[j]), slope (q - t[j]) + f[j], from the
    right when that is NaN, f[j] when both are and f[j] == f[j+1]."""
    M = t.shape[0]
    for j in range(M - 1):
        if not t[j] < t[j + 1]:
            return False
    for k in range(q.shape[0]):
        if q[k] != q[k]:
            return False
    for k in range(q.shape[0]):
        x = q[k]
        # searchsorted (side left): the first index with t >= x
        lo, hi = 0, M
        while lo < hi:
            mid = (lo + hi) >> 1
            if t[mid] < x:
                lo = mid + 1
            else:
                hi = mid
        nearest = min(lo, M - 1)
        prev = max(nearest - 1, 0)
        pick = prev if abs(t[prev] - x) <= abs(t[nearest] - x) else nearest
        for a in range(4):
            for b in range(4):
                out[k, a, b] = T[pick, a, b]
        for i in range(3):
            if x < t[0]:
                v = T[0, i, 3]
            elif x >= t[M - 1]:  # np.interp: the last sample's value at and after it
                v = T[M - 1, i, 3]
            else:
                j = lo - 1 if t[lo] > x else lo  # t[j] <= x < t[j + 1]
                if t[j] == x:
                    v = T[j, i, 3]
                else:
                    slope = (T[j + 1, i, 3] - T[j, i, 3]) / (t[j + 1] - t[j])
                    v = slope * (x - t[j]) + T[j, i, 3]
                    if v != v:
                        v = slope * (x - t[j + 1]) + T[j + 1, i, 3]
                        if v != v and T[j, i, 3] == T[j + 1, i, 3]:
                            v = T[j, i, 3]
            out[k, i, 3] = v
    return True


_PROBLEMS: tuple[str | None, ...] = (
    None,
    "nan: a pose is not finite",
    "times: not strictly increasing",
    "rotation: not orthonormal",
)


@numba.njit(cache=True)
def _problem_kernel(t, T):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`EeHorizon.problem`'s checks in its order, as an index into _PROBLEMS (0: none): a pose not finite,
    times not strictly increasing (np.diff's differences, as its dtype computes them), not orthonormal."""
    for k in range(T.shape[0]):
        for a in range(4):
            for b in range(4):
                if not np.isfinite(T[k, a, b]):
                    return 1
    for j in range(t.shape[0] - 1):
        if t[j + 1] - t[j] <= 0:
            return 2
    if _orthonormality_kernel(T) > 1e-3:
        return 3
    return 0


def orthonormality_error(T: np.ndarray) -> float:
    """max |R Rᵀ - I| over the rotations of poses (K, 4, 4) (or (K, 3, 3)); 0 for K = 0. Compiled: the
    numpy expression's 5 passes over (K, 3, 3) temporaries cost ~10x the arithmetic at K = 20."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1] < 3 or T.shape[2] < 3:
        raise ValueError(f"orthonormality_error: want poses (K, 4, 4) or rotations (K, 3, 3), got {T.shape}")
    return float(_orthonormality_kernel(np.ascontiguousarray(T)))


@numba.njit(cache=True)
def _orthonormality_kernel(T):  # noqa: ANN001, ANN202 - numba: the types of the call
    worst = 0.0
    for k in range(T.shape[0]):
        for i in range(3):
            for j in range(3):
                d = T[k, i, 0] * T[k, j, 0] + T[k, i, 1] * T[k, j, 1] + T[k, i, 2] * T[k, j, 2]
                d = abs(d - (1.0 if i == j else 0.0))
                if d != d:  # NaN, as numpy's max gives it
                    return d
                worst = max(worst, d)
    return worst


def rotation_from_wxyz(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """(3, 3) of a quaternion (w, x, y, z), normalized first; a zero (or non-finite) one gives NaN."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not (n > 1e-9 and math.isfinite(n)):
        return np.full((3, 3), np.nan)
    return quat_to_matrix(q / n)


def pose_to_matrix(p: pb.Pose) -> np.ndarray:
    """(4, 4) of a Pose; the quaternion is normalized, a zero (or non-finite) one gives NaN rotation
    (`rotation_from_wxyz`)."""
    T = np.eye(4)
    T[:3, 3] = (p.x, p.y, p.z)
    T[:3, :3] = rotation_from_wxyz(p.qw, p.qx, p.qy, p.qz)
    return T


def matrix_to_pose(T: np.ndarray, out: pb.Pose) -> pb.Pose:
    """Fill a Pose from a (4, 4) rigid transform (quaternion with w >= 0)."""
    rows = np.asarray(T, dtype=np.float64)[:3].tolist()  # plain floats: the same maths, ~5x faster
    q = shepperd_wxyz([r[:3] for r in rows])
    sign = -1.0 if q[0] < 0 else 1.0
    out.x, out.y, out.z = rows[0][3], rows[1][3], rows[2][3]
    out.qw, out.qx, out.qy, out.qz = (sign * v for v in q)
    return out


@dataclass(frozen=True)
class Horizon:
    """A decoded EE horizon: the core's `EeHorizon` plus the stamp of its message and its last velocity."""

    stamp_ns: int  # header.sim_time_ns of the message (the arm's tick)
    ee: EeHorizon
    last_vel_mps: np.ndarray  # (3,) linear velocity at the last step (zeros when the message has none)

    def extended(self, until_ns: int, dt_ns: int) -> EeHorizon:
        """The horizon extended to `until_ns` at its last linear velocity (orientation held), in steps of
        dt_ns; unchanged when it already reaches that far or is unusable (the core refuses it then). Compiled
        for float64 poses and velocity and a whole dt_ns (`_extend_kernel`), else numpy's same operations."""
        t = np.asarray(self.ee.sim_time_ns, dtype=np.int64)
        if self.ee.problem() is not None or t[-1] >= until_ns or dt_ns <= 0:
            return self.ee
        n_extra = int(math.ceil((until_ns - t[-1]) / dt_ns))
        T_ee = np.asarray(self.ee.T_world_ee)
        vel = np.asarray(self.last_vel_mps)
        if (
            T_ee.dtype == np.float64
            and vel.dtype == np.float64
            and vel.shape == (3,)
            and isinstance(dt_ns, int | np.integer)
        ):
            times = np.empty(len(t) + n_extra, dtype=np.int64)
            poses = np.empty((len(t) + n_extra, 4, 4))
            finite = _extend_kernel(
                np.ascontiguousarray(t), np.ascontiguousarray(T_ee), vel, np.int64(dt_ns), times, poses
            )
            out = EeHorizon(times, poses)
            if finite:
                object.__setattr__(out, "_usable", True)
            return out
        extra = t[-1] + dt_ns * np.arange(1, n_extra + 1, dtype=np.int64)
        T_last = np.asarray(self.ee.T_world_ee[-1])
        T_extra = np.repeat(T_last[None], len(extra), axis=0)
        T_extra[:, :3, 3] += ((extra - t[-1]) * 1e-9)[:, None] * self.last_vel_mps[None]
        out = EeHorizon(np.concatenate((t, extra)), np.concatenate((np.asarray(self.ee.T_world_ee), T_extra)))
        # the usable horizon's rows, then later copies of its last pose: usable where those are finite (its
        # own arrays, so nothing else can change them)
        if np.all(np.isfinite(T_extra)):
            object.__setattr__(out, "_usable", True)
        return out


@numba.njit(cache=True)
def _extend_kernel(t, T, vel, dt_ns, times, poses):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`Horizon.extended`'s arrays into `times` (M + n,) and `poses` (M + n, 4, 4): the horizon's rows, then
    n copies of its last pose, the k-th moved by ((k dt_ns) 1e-9) vel (int64 ns to float, as numpy's);
    whether those added poses are all finite."""
    M = t.shape[0]
    finite = True
    for k in range(M):
        times[k] = t[k]
        for a in range(4):
            for b in range(4):
                poses[k, a, b] = T[k, a, b]
    for k in range(M, times.shape[0]):
        times[k] = t[M - 1] + dt_ns * (k - M + 1)
        ds = (times[k] - t[M - 1]) * 1e-9
        for a in range(4):
            for b in range(4):
                v = T[M - 1, a, b]
                if b == 3 and a < 3:
                    v = v + ds * vel[a]
                poses[k, a, b] = v
                if not np.isfinite(v):
                    finite = False
    return finite


class HorizonBook:
    """The last few EE horizons by their stamp (the arm's tick): a planner behind the sim by a period takes
    the horizon of its own tick, not a newer one that arrived meanwhile (runs stay the same under load)."""

    def __init__(self, keep: int = 16) -> None:
        self._by_stamp: dict[int, Horizon] = {}
        self._keep = keep
        self.newest: Horizon | None = None

    def add(self, horizon: Horizon) -> None:
        self._by_stamp[horizon.stamp_ns] = horizon
        if self.newest is None or horizon.stamp_ns >= self.newest.stamp_ns:
            self.newest = horizon
        while len(self._by_stamp) > self._keep:
            del self._by_stamp[min(self._by_stamp)]

    def settled(self, stamp_ns: int) -> bool:
        """Whether waiting for `stamp_ns`'s horizon is over: it is here, or a later one is (then it never comes)."""
        return stamp_ns in self._by_stamp or (self.newest is not None and self.newest.stamp_ns > stamp_ns)

    def for_stamp(self, stamp_ns: int) -> Horizon | None:
        """The horizon of that tick, else the newest one not after it, else the newest."""
        if stamp_ns in self._by_stamp:
            return self._by_stamp[stamp_ns]
        older = [s for s in self._by_stamp if s <= stamp_ns]
        return self._by_stamp[max(older)] if older else self.newest


def horizon_from_msg(msg: pb.EeHorizon) -> Horizon:
    """Decode an EeHorizon message (values are the core's to check: NaN and shapes are refused there)."""
    K = len(msg.T_world_ee)
    T = np.stack([pose_to_matrix(p) for p in msg.T_world_ee]) if K else np.zeros((0, 4, 4))
    times = np.fromiter(msg.sim_time_ns, dtype=np.int64, count=len(msg.sim_time_ns))
    vel = np.zeros(3)
    if K and len(msg.twist) == 6 * K:
        vel = np.array(msg.twist[6 * (K - 1) : 6 * (K - 1) + 3], dtype=np.float64)
        if not np.all(np.isfinite(vel)):
            vel = np.zeros(3)
    return Horizon(int(msg.header.sim_time_ns), EeHorizon(times, T), vel)
