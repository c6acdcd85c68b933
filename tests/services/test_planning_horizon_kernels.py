"""The compiled EE-horizon kernels (services/planning/horizon.py) against the numpy code they replace:
the same bits for `EeHorizon.at`, `EeHorizon.problem` and `Horizon.extended`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.horizon import EeHorizon, Horizon, orthonormality_error
from sim.trajectory import quat_to_matrix


def _at_numpy(t_ns: np.ndarray, T: np.ndarray, times_ns: np.ndarray) -> np.ndarray:
    t = np.asarray(t_ns, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    q = np.asarray(times_ns, dtype=np.float64)
    out = np.empty((len(q), 4, 4))
    nearest = np.clip(np.searchsorted(t, q), 0, len(t) - 1)
    prev = np.clip(nearest - 1, 0, len(t) - 1)
    pick = np.where(np.abs(t[prev] - q) <= np.abs(t[nearest] - q), prev, nearest)
    out[:] = T[pick]
    for i in range(3):
        out[:, i, 3] = np.interp(q, t, T[:, i, 3])
    return out


def _problem_numpy(t_ns: np.ndarray, T: np.ndarray) -> str | None:
    t, T = np.asarray(t_ns), np.asarray(T)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or t.shape != (len(T),) or len(T) == 0:
        return f"shape: times {t.shape}, poses {T.shape}; expected (M,) and (M, 4, 4), M ≥ 1"
    if not np.all(np.isfinite(T)):
        return "nan: a pose is not finite"
    if np.any(np.diff(t) <= 0):
        return "times: not strictly increasing"
    if orthonormality_error(T) > 1e-3:
        return "rotation: not orthonormal"
    return None


def _extended_numpy(h: Horizon, until_ns: int, dt_ns: int) -> tuple[np.ndarray, np.ndarray, bool] | None:
    t = np.asarray(h.ee.sim_time_ns, dtype=np.int64)
    if _problem_numpy(h.ee.sim_time_ns, h.ee.T_world_ee) is not None or t[-1] >= until_ns or dt_ns <= 0:
        return None
    extra = t[-1] + dt_ns * np.arange(1, int(math.ceil((until_ns - t[-1]) / dt_ns)) + 1, dtype=np.int64)
    T_last = np.asarray(h.ee.T_world_ee[-1])
    T_extra = np.repeat(T_last[None], len(extra), axis=0)
    T_extra[:, :3, 3] += ((extra - t[-1]) * 1e-9)[:, None] * h.last_vel_mps[None]
    times = np.concatenate((t, extra))
    poses = np.concatenate((np.asarray(h.ee.T_world_ee), T_extra))
    return times, poses, bool(np.all(np.isfinite(T_extra)))


def _poses(rng: np.random.Generator, m: int) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], m, axis=0)
    for k in range(m):
        q = rng.normal(size=4)
        T[k, :3, :3] = quat_to_matrix(q / np.linalg.norm(q))
    T[:, :3, 3] = rng.normal(size=(m, 3))
    return T


@pytest.mark.parametrize("seed", range(40))
def test_at_matches_numpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 30))
    t = np.cumsum(rng.integers(1, 50_000_000, size=m)).astype(np.int64)
    T = _poses(rng, m)
    if seed % 5 == 0:
        T[rng.integers(m), rng.integers(3), 3] = rng.choice([np.inf, -np.inf, np.nan])
    # inside, on the samples, between, before and after, ties half way
    q = np.concatenate(
        (
            rng.uniform(t[0] - 1e8, t[-1] + 1e8, size=25),
            t.astype(np.float64),
            (t[:-1] + t[1:]) / 2.0,
            [t[0] - 1.0, t[-1] + 1.0],
        )
    )
    h = EeHorizon(t, T)
    assert h.at(q).tobytes() == _at_numpy(t, T, q).tobytes()


def test_at_falls_back_where_the_kernel_does_not_apply() -> None:
    rng = np.random.default_rng(7)
    T = _poses(rng, 5)
    for t, q in (
        (np.array([0, 10, 10, 30, 40]), np.array([5.0, 10.0, 20.0, 35.0])),  # repeated time
        (np.array([0, 10, 20, 30, 40]), np.array([5.0, np.nan, 41.0])),  # NaN query
    ):
        assert EeHorizon(t, T).at(q).tobytes() == _at_numpy(t, T, q).tobytes()


@pytest.mark.parametrize("case", ["ok", "nan", "inf", "times", "rotation", "float_times", "int_poses"])
def test_problem_matches_numpy(case: str) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.integers(1, 10**7, size=12)).astype(np.int64)
    T = _poses(rng, 12)
    if case == "nan":
        T[4, 1, 2] = np.nan
    elif case == "inf":
        T[11, 3, 3] = np.inf
    elif case == "times":
        t[7] = t[6]
    elif case == "rotation":
        T[2, :3, :3] *= 1.01
    elif case == "float_times":
        t = t.astype(np.float64)
        t[3] = np.nan
    elif case == "int_poses":
        T = np.repeat(np.eye(4, dtype=np.int64)[None], 12, axis=0)
    assert EeHorizon(t, T).problem() == _problem_numpy(t, T)


@pytest.mark.parametrize("seed", range(20))
def test_extended_matches_numpy(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    m = int(rng.integers(1, 25))
    t = np.cumsum(rng.integers(1, 10**8, size=m)).astype(np.int64)
    T = _poses(rng, m)
    vel = rng.normal(size=3)
    if seed % 7 == 3:
        vel[1] = np.inf  # the added poses are not finite: not known usable
    h = Horizon(int(t[-1]), EeHorizon(t, T), vel)
    dt_ns = int(rng.integers(1, 2 * 10**8))
    until_ns = int(t[-1] + rng.integers(-(10**8), 3 * 10**9))
    got = h.extended(until_ns, dt_ns)
    want = _extended_numpy(h, until_ns, dt_ns)
    if want is None:
        assert got is h.ee
        return
    times, poses, usable = want
    assert got.sim_time_ns.dtype == times.dtype and got.sim_time_ns.tobytes() == times.tobytes()
    assert got.T_world_ee.tobytes() == poses.tobytes()
    assert got._usable == usable
    assert got.problem() == _problem_numpy(times, poses)
