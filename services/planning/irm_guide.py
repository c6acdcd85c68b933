"""The IRM's input to the MPC: one small value per tick (`IrmGuide`), filled from the irm service's answer
or in-process from any `IrmBackend` (`BackendIrm`), and an analytic stand-in backend (`AnalyticIrm`).

Per horizon step k = 0..N the guide holds, at the base pose p_k it was evaluated at: the score s_k ∈ [0, 1],
its gradient ∇s_k = d s / d(x, y, yaw), the Gaussian-weighted centroid x̂_k of good base poses (x m, y m,
yaw rad) and optionally the score's Hessian (3, 3). The MPC minimizes φ_IRM = 1 − s, so ∇φ = −∇s.

The centroid (DESIGN §3): on a local lattice of base poses around p_k, the weight of a pose is its score
normalized by the lattice's best, times exp(−d²/2σ²) (d its planar distance to p_k) times
exp(−Δyaw²/2σ_yaw²); poses below `good_fraction` of the best weigh nothing. x̂ is the weighted mean of
(x, y) and the weighted circular mean of yaw. The yaw lattice spans ±`half_yaw` around p_k's yaw, so the
mean stays on the local mode when the score has several in yaw (left or right of the EE path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numba
import numpy as np

from irm_model.backend import IrmBackend, check_pairs
from irm_model.grid import gradient_from_stencil, gradient_stencil
from services.planning.dynamics import wrap_angle
from services.planning.errors import PlanningError


@dataclass(frozen=True)
class IrmGuide:
    """The IRM at the predicted base poses of one tick; all arrays have K = N+1 rows (steps 0..N)."""

    base_xy_yaw: np.ndarray  # (K, 3) poses the values were evaluated at [m, m, rad]
    score: np.ndarray  # (K,) in [0, 1]
    grad: np.ndarray  # (K, 3) d score / d(x, y, yaw) [1/m, 1/m, 1/rad]
    centroid: np.ndarray  # (K, 3) x̂_k [m, m, rad]
    stamp_ns: int  # sim time of step 0 [ns]
    dt_ns: int  # time between steps [ns]
    backend: str = ""  # which backend answered: "grid" | "learned" | "analytic"
    robot_hash: str = ""  # robot the map was built for
    hess: np.ndarray | None = None  # (K, 3, 3) optional d² score / d pose²

    @property
    def n_steps(self) -> int:
        return len(self.score)

    def problem(self, n_rows: int) -> str | None:
        """Why this guide cannot be used for a horizon of `n_rows` steps, or None when it can."""
        if (
            self.hess is None
            and self.dt_ns > 0
            and all(
                type(a) is np.ndarray and a.dtype == np.float64
                for a in (self.base_xy_yaw, self.score, self.grad, self.centroid)
            )
            and self.score.shape == (n_rows,)
            and self.base_xy_yaw.shape == self.grad.shape == self.centroid.shape == (n_rows, 3)
            and _values_ok(self.base_xy_yaw, self.score, self.grad, self.centroid)
        ):  # every tick's answer: the checks below in one pass
            return None
        arrays = {"base_xy_yaw": (3,), "score": (), "grad": (3,), "centroid": (3,)}
        for name, tail in arrays.items():
            a = np.asarray(getattr(self, name))
            if a.shape != (n_rows, *tail):
                return f"shape: {name} is {a.shape}, expected {(n_rows, *tail)}"
            if not np.all(np.isfinite(a)):
                return f"nan: {name} is not finite"
        if self.hess is not None:
            h = np.asarray(self.hess)
            if h.shape != (n_rows, 3, 3) or not np.all(np.isfinite(h)):
                return f"shape: hess is {h.shape} or not finite, expected finite {(n_rows, 3, 3)}"
        if np.any(self.score < -1e-9) or np.any(self.score > 1 + 1e-9):
            return "range: score outside [0, 1]"
        if self.dt_ns <= 0:
            return f"dt_ns must be > 0, got {self.dt_ns}"
        return None

    def at_time(self, stamp_ns: int, n_rows: int) -> IrmGuide:
        """This guide resampled to steps stamp_ns + k·dt_ns (k < n_rows), holding the nearest step (a
        shifted previous answer); values are as evaluated, at the poses they were evaluated at. At its
        own stamp and length it is the guide itself (its arrays shared, as no caller writes them)."""
        if stamp_ns == self.stamp_ns and n_rows == self.n_steps:
            return self
        k = np.rint((stamp_ns - self.stamp_ns) / self.dt_ns + np.arange(n_rows)).astype(int)
        k = np.clip(k, 0, self.n_steps - 1)
        return replace(
            self,
            base_xy_yaw=self.base_xy_yaw[k],
            score=self.score[k],
            grad=self.grad[k],
            centroid=self.centroid[k],
            hess=None if self.hess is None else self.hess[k],
            stamp_ns=int(stamp_ns),
        )

    def recentred(self, base_xy_yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Score (K,), gradient (K, 3) and Hessian (K, 3, 3) moved to new poses (K, 3) to first order
        (the gradient and Hessian are kept; the score moves along the gradient and is clipped to [0, 1])."""
        d = np.asarray(base_xy_yaw, dtype=np.float64) - self.base_xy_yaw
        d[:, 2] = wrap_angle(d[:, 2])
        s = np.clip(self.score + np.einsum("ki,ki->k", self.grad, d), 0.0, 1.0)
        h = np.zeros((len(s), 3, 3)) if self.hess is None else self.hess
        return s, self.grad + np.einsum("kij,kj->ki", h, d), h


class BackendIrm:
    """Fills an `IrmGuide` in-process from an `IrmBackend`: score and gradient at the predicted poses,
    the Gaussian-weighted centroid on a local lattice (see the module docstring)."""

    def __init__(
        self,
        backend: IrmBackend,
        sigma_m: float = 0.3,
        sigma_yaw_rad: float = 0.6,
        half_m: float = 0.6,
        n_xy: int = 7,
        half_yaw_rad: float = 1.2,
        n_yaw: int = 7,
        good_fraction: float = 0.5,
        per_step_calls: bool | None = None,
    ) -> None:
        """`per_step_calls`: score the lattice with one call per step (the EE pose broadcast) instead of one
        call over all pairs; None = for the grid backend, whose broadcast path is ~8x faster (measured)."""
        self.per_step_calls = backend.name == "grid" if per_step_calls is None else per_step_calls
        if sigma_m <= 0 or sigma_yaw_rad <= 0 or n_xy < 1 or n_yaw < 1:
            raise PlanningError("BackendIrm needs sigma_m, sigma_yaw_rad > 0 and n_xy, n_yaw ≥ 1")
        self.backend = backend
        self.sigma_m = sigma_m
        self.sigma_yaw_rad = sigma_yaw_rad
        self.good_fraction = good_fraction
        t = np.linspace(-half_m, half_m, n_xy) if n_xy > 1 else np.zeros(1)
        w = np.linspace(-half_yaw_rad, half_yaw_rad, n_yaw) if n_yaw > 1 else np.zeros(1)
        dx, dy, dw = np.meshgrid(t, t, w, indexing="ij")
        self._offsets = np.stack((dx.ravel(), dy.ravel(), dw.ravel()), axis=1)  # (L, 3)
        self._prior = np.exp(
            -(dx.ravel() ** 2 + dy.ravel() ** 2) / (2 * sigma_m**2) - dw.ravel() ** 2 / (2 * sigma_yaw_rad**2)
        )  # (L,)
        # the yaw offsets' sin and cos as the centroid's numpy code took them (a strided (1, L) view)
        self._sin_dyaw = np.sin(self._offsets[None, :, 2])[0].copy()
        self._cos_dyaw = np.cos(self._offsets[None, :, 2])[0].copy()
        self._off_x = self._offsets[:, 0].copy()
        self._off_y = self._offsets[:, 1].copy()
        self._stencil: tuple[bytes, np.ndarray, np.ndarray] | None = None  # (grad_step, its stencil, lattice)

    @staticmethod
    def from_config(backend: IrmBackend, cfg: object) -> BackendIrm:
        """From an `IrmConfig` (services.mpc.config)."""
        return BackendIrm(
            backend,
            sigma_m=cfg.sigma_m,
            sigma_yaw_rad=cfg.sigma_yaw_rad,
            half_m=cfg.centroid_half_m,
            n_xy=cfg.centroid_n_xy,
            half_yaw_rad=cfg.centroid_half_yaw_rad,
            n_yaw=cfg.centroid_n_yaw,
            good_fraction=cfg.good_fraction,
        )

    @property
    def name(self) -> str:
        return self.backend.name

    def centroid(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        """Centroids (K, 3) of good base poses around each of K predicted poses, for its EE pose."""
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        K, L = len(b), len(self._offsets)
        poses = (b[:, None, :] + self._offsets[None]).reshape(K * L, 3)
        if hasattr(self.backend, "score_grouped"):  # every step's lattice in one lookup (the grid)
            s = self.backend.score_grouped(T, poses.reshape(K, L, 3))
        elif self.per_step_calls:  # one EE pose broadcast (stride 0) over the step's lattice, per step
            s = np.stack(
                [
                    self.backend.score(np.broadcast_to(T[k], (L, 4, 4)), poses[k * L : (k + 1) * L])
                    for k in range(K)
                ]
            )
        else:  # one call over all K·L pairs
            s = self.backend.score(np.repeat(T, L, axis=0), poses).reshape(K, L)
        return self._centroid_from_scores(s, b)

    def _centroid_from_scores(self, s: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Centroids (K, 3) from the scores (K, L) of each step's lattice around its pose b (K, 3)."""
        s = np.ascontiguousarray(s, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != len(self._offsets) or b.shape != (len(s), 3):
            raise PlanningError(
                f"centroid: want scores (K, {len(self._offsets)}) and poses (K, 3), got {s.shape}, {b.shape}"
            )
        if s.shape[1] > _PAIRWISE_MAX:
            return self._centroid_from_scores_numpy(s, b)
        # (K, 5): Σw, Σw·x, Σw·y, Σw·sin Δyaw, Σw·cos Δyaw, compiled (the numpy code's 20 passes over
        # (K, L) temporaries cost ~10x the arithmetic), summed as its sum(axis=1) sums
        sums = _centroid_sums(
            s, b, self._off_x, self._off_y, self._prior, self._sin_dyaw, self._cos_dyaw, float(self.good_fraction),
        )  # fmt: skip
        wsum = sums[:, 0]
        if len(wsum) and wsum.min() > 0:  # every step has a good pose (the usual case): fewer passes
            out = np.empty((len(b), 3))
            out[:, 0] = sums[:, 1] / wsum
            out[:, 1] = sums[:, 2] / wsum
            out[:, 2] = b[:, 2] + np.arctan2(sums[:, 3], sums[:, 4])
            return out
        safe = np.where(wsum > 0, wsum, 1.0)
        out = b.copy()
        ok = wsum > 0
        out[ok, 0] = sums[ok, 1] / safe[ok]
        out[ok, 1] = sums[ok, 2] / safe[ok]
        out[ok, 2] = b[ok, 2] + np.arctan2(sums[:, 3], sums[:, 4])[ok]
        return out

    def _centroid_from_scores_numpy(self, s: np.ndarray, b: np.ndarray) -> np.ndarray:
        """`_centroid_from_scores` in numpy (lattices longer than _PAIRWISE_MAX; the kernel's reference)."""
        K, L = s.shape
        poses = b[:, None, :] + self._offsets[None]  # (K, L, 3)
        best = s.max(axis=1, keepdims=True)
        norm = np.where(best > 0, s / np.where(best > 0, best, 1.0), 0.0)
        w = np.where(norm >= self.good_fraction, norm, 0.0) * self._prior[None]  # (K, L)
        wsum = w.sum(axis=1)
        safe = np.where(wsum > 0, wsum, 1.0)
        out = b.copy()
        ok = wsum > 0
        out[ok, 0] = (w * poses[..., 0]).sum(1)[ok] / safe[ok]
        out[ok, 1] = (w * poses[..., 1]).sum(1)[ok] / safe[ok]
        dyaw = self._offsets[None, :, 2]
        out[ok, 2] = b[ok, 2] + np.arctan2((w * np.sin(dyaw)).sum(1), (w * np.cos(dyaw)).sum(1))[ok]
        return out

    def score_grad_centroid(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(score (K,), gradient (K, 3), centroid (K, 3)) at K predicted poses for their EE poses.

        A grid-like backend (`score_grouped` and a `grad_step` for irm_model.grid's gradient stencil) gets the gradient
        stencil and the centroid lattice of every step in one lookup: the values are those of
        `score_and_grad` and `centroid`, at about half the per-call overhead of two lookups.
        """
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        step = getattr(self.backend, "grad_step", None)
        if not hasattr(self.backend, "score_grouped") or step is None:
            s, g = self.backend.score_and_grad(T, b)
            return np.asarray(s, np.float64), np.asarray(g, np.float64), self.centroid(T, b)
        key = np.asarray(step, dtype=np.float64).tobytes()
        cached = self._stencil  # one read: the irm service's threads may replace it meanwhile
        if cached is None or cached[0] != key:
            stencil = gradient_stencil(step)  # (M, 3): the grid's own gradient stencil
            cached = self._stencil = (key, stencil, np.concatenate((stencil, self._offsets)))
        _, stencil, lattice = cached
        M = len(stencil)
        if hasattr(self.backend, "score_offsets"):  # the same poses, the lattice's yaws shared (the grid)
            s = self.backend.score_offsets(T, b, lattice)
        else:
            s = self.backend.score_grouped(T, b[:, None, :] + lattice[None])
        grad = gradient_from_stencil(s[:, :M], step)
        return s[:, 0].copy(), grad, self._centroid_from_scores(s[:, M:], b)

    def __call__(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray, stamp_ns: int = 0, dt_ns: int = 100_000_000
    ) -> IrmGuide:
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        s, g, centroid = self.score_grad_centroid(T, b)
        return IrmGuide(
            base_xy_yaw=b.copy(),
            score=s,
            grad=g,
            centroid=centroid,
            stamp_ns=int(stamp_ns),
            dt_ns=int(dt_ns),
            backend=self.backend.name,
            robot_hash=self.backend.robot_hash,
        )


@numba.njit(cache=True)
def _values_ok(base_xy_yaw, score, grad, centroid):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`IrmGuide.problem`'s value checks: every value finite and the scores within [0, 1] (±1e-9)."""
    for k in range(score.shape[0]):
        if not (score[k] >= -1e-9 and score[k] <= 1 + 1e-9):  # NaN fails too
            return False
        for i in range(3):
            finite = math.isfinite(base_xy_yaw[k, i]) and math.isfinite(grad[k, i])
            if not (finite and math.isfinite(centroid[k, i])):
                return False
    return True


@numba.njit(cache=True)
def _block_sum(a, lo, n):  # noqa: ANN001, ANN202 - numba: the types of the call
    """numpy's pairwise summation of a[lo : lo + n], n <= 128 (PW_BLOCKSIZE): one block."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


# numpy splits a longer row in two (the first part a multiple of 8) until the parts fit a block; one
# function per level, as numba caches no recursion: _split2 takes n <= 240, _split3 464, _split4 912
@numba.njit(cache=True)
def _split2(a, lo, n):  # noqa: ANN001, ANN202
    if n <= 128:
        return _block_sum(a, lo, n)
    n2 = n // 2 - (n // 2) % 8
    return _block_sum(a, lo, n2) + _block_sum(a, lo + n2, n - n2)


@numba.njit(cache=True)
def _split3(a, lo, n):  # noqa: ANN001, ANN202
    if n <= 128:
        return _block_sum(a, lo, n)
    n2 = n // 2 - (n // 2) % 8
    return _split2(a, lo, n2) + _split2(a, lo + n2, n - n2)


@numba.njit(cache=True)
def _split4(a, lo, n):  # noqa: ANN001, ANN202
    if n <= 128:
        return _block_sum(a, lo, n)
    n2 = n // 2 - (n // 2) % 8
    return _split3(a, lo, n2) + _split3(a, lo + n2, n - n2)


_PAIRWISE_MAX = 912  # the longest lattice _split4 sums as numpy does; longer ones take the numpy path


@numba.njit(cache=True)
def _centroid_sums(s, b, off_x, off_y, prior, sin_dyaw, cos_dyaw, good_fraction):  # noqa: ANN001, ANN202
    """(K, 5) per step: Σw, Σw·x, Σw·y, Σw·sin Δyaw, Σw·cos Δyaw over its lattice, w = (score / the
    step's best, 0 below `good_fraction`) · prior: BackendIrm's numpy centroid, operation for operation
    (its sums numpy's pairwise ones, from 0)."""
    K, L = s.shape
    out = np.zeros((K, 5))
    terms = np.empty((5, L))
    for k in range(K):
        best = s[k, 0]
        for j in range(1, L):
            if s[k, j] > best:
                best = s[k, j]
        for j in range(L):
            norm = s[k, j] / best if best > 0 else 0.0
            w = (norm if norm >= good_fraction else 0.0) * prior[j]
            terms[0, j] = w
            terms[1, j] = w * (b[k, 0] + off_x[j])
            terms[2, j] = w * (b[k, 1] + off_y[j])
            terms[3, j] = w * sin_dyaw[j]
            terms[4, j] = w * cos_dyaw[j]
        for c in range(5):
            out[k, c] = 0.0 + _split4(terms[c], 0, L)
    return out


class AnalyticIrm(IrmBackend):
    """A smooth analytic stand-in for an IRM (unit tests; the bench when no voxel map can be built).

    With a the arm base's planar position (base pose · T_base_armbase) and h its height, d the EE's planar
    offset from a, r = sqrt(|d|² + (z_ee − h)²) its reach and β = atan2(d) − yaw its bearing in the base
    frame:  score = exp(−(r − r0)² / 2σ_r²) · ((1 + cos(β − β0)) / 2)^κ.  The EE orientation is ignored.
    """

    name = "analytic"

    def __init__(
        self,
        T_base_armbase: np.ndarray,
        robot_hash: str,
        reach_m: float = 0.55,
        sigma_reach_m: float = 0.18,
        bearing_rad: float = 0.0,
        kappa: float = 2.0,
    ) -> None:
        T = np.asarray(T_base_armbase, dtype=np.float64)
        self.t_xy = T[:2, 3].copy()
        self.h_m = float(T[2, 3])
        self.robot_hash = robot_hash
        self.reach_m, self.sigma_reach_m = reach_m, sigma_reach_m
        self.bearing_rad, self.kappa = bearing_rad, kappa

    def score(self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray) -> np.ndarray:
        return self.score_and_grad(T_world_ee, base_xy_yaw)[0]

    def score_and_grad(
        self, T_world_ee: np.ndarray, base_xy_yaw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        T, b = check_pairs(T_world_ee, base_xy_yaw)
        c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
        tx, ty = self.t_xy
        ax, ay = b[:, 0] + c * tx - s * ty, b[:, 1] + s * tx + c * ty
        da_dyaw = np.stack((-s * tx - c * ty, c * tx - s * ty), axis=1)  # (K, 2)
        dx, dy = T[:, 0, 3] - ax, T[:, 1, 3] - ay
        dz = T[:, 2, 3] - self.h_m
        rho2 = np.maximum(dx * dx + dy * dy, 1e-12)
        r = np.sqrt(rho2 + dz * dz)
        G = np.exp(-((r - self.reach_m) ** 2) / (2 * self.sigma_reach_m**2))
        beta = np.arctan2(dy, dx) - b[:, 2] - self.bearing_rad
        half = 0.5 * (1.0 + np.cos(beta))
        B = half**self.kappa
        score = G * B
        # d r / d a = -(d)/r ; d β / d a = (dy, -dx)/ρ² ; d a / d(x, y) = I
        dG_da = (G * (r - self.reach_m) / self.sigma_reach_m**2 / r)[:, None] * np.stack((dx, dy), axis=1)
        dB_dbeta = self.kappa * half ** (self.kappa - 1) * (-0.5 * np.sin(beta))
        dbeta_da = np.stack((dy, -dx), axis=1) / rho2[:, None]
        dS_da = dG_da * B[:, None] + (G * dB_dbeta)[:, None] * dbeta_da  # (K, 2)
        grad = np.empty((len(b), 3))
        grad[:, :2] = dS_da
        grad[:, 2] = np.einsum("ki,ki->k", dS_da, da_dyaw) - G * dB_dbeta
        return score, grad
