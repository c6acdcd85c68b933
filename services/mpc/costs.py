"""The MPC's QP, one per tick (real-time iteration): its inputs and the two forms it is built in.

The QP is built from a `BaseLinearization` around the nominal trajectory (x̄, ū): ū the previous plan
shifted to now, x̄ its rollout from the measured state. Variables are the input corrections δu = u − ū (so
δu = 0 is the shifted plan, and ProxSuite's warm start with the previous result starts near it). Two forms
of the same QP (a `services.planning.qp.QpProblem`):

The inputs are the base model's (services.planning.dynamics.BaseModel): nu = 2, (v, ω), for the unicycle,
nu = 3, (vx, vy, ω), for the omni base; every input block below is per input.

* condensed (`build_dense`, for ProxSuite dense): z = δu (nu·N). States are eliminated through the
  linearized rollout δx_{k+1} = G_k δu; the cost couples all steps anyway (tracking, φ_IRM), so H is dense
  and small (40 × 40 at N = 20), which PrimalDualLDLT factorizes in microseconds.
* sparse (`build_sparse`, for ProxSuite sparse, long horizons): z = (δx_1..δx_N, δu_0..δu_{N−1}) with the
  dynamics as equalities; everything is banded, so the cost grows ~linearly in N. ProxSuite's sparse API
  has no box: the input box is stacked into C.

Cost (DESIGN §3, paper eq. 5), per step k = 1..N (Q_N = terminal_factor·Q at k = N), k = 0..N−1 for u:
    ||x_k − x̂_k||²_Q + ||u_k||²_R + ||Δu_k||²_S + w·φ_k(x_k) + ρ||δu_k||²
with φ_k(x̄_k + δx) ≈ φ̄_k + ∇φ̄_kᵀδx + ½ δxᵀW_kδx, ∇φ = −∇score. W_k is positive semidefinite by
construction: the IRM's Hessian of −score projected onto the PSD cone (when the IRM gives one) plus a
constant diagonal (`irm_curvature_*`), which keeps the SQP step inside the region where the linear model
of the score holds. Δu_0 = u_0 − u_prev (the last command). ρ is a small prox (trust) weight. R may
carry a per-step part, the cost of motion to an uncertain base estimate (`Weights.r_estimate`), and the
state cost one more term, the EE error² the estimate's covariance gives at x_k (`estimate_pose_terms`).

Constraints: |u| within the base's limits (v_min ≤ v ≤ v_max, |ω| ≤ ω_max; the omni base's planar speed
limit as the square inscribed in its disc, |vx|, |vy| ≤ v_max/√2, MpcCore) as the box; |Δu_k| ≤ (a_max,
α_max)·dt (omni: a_max/√2 per axis); per step and footprint circle, the linearized signed distance to the nearest obstacle
d̄ + ∇dᵀ δp ≥ radius + margin (rows whose circle is farther than `activation_m` are switched off with
l = −∞ so the QP keeps its size and its warm start).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp

from services.planning.dynamics import NX, condensed_sensitivity, wrap_angle
from services.planning.qp import QpProblem


@dataclass(frozen=True)
class Weights:
    """Cost weights of one QP (diagonals); see the module docstring."""

    q: np.ndarray  # (3,) on x_k − x̂_k, k < N [1/m², 1/m², 1/rad²]
    q_terminal: np.ndarray  # (3,) at k = N
    r: np.ndarray  # (nu,) on u_k: (v, ω) for the unicycle, (vx, vy, ω) for the omni base
    s: np.ndarray  # (nu,) on Δu_k
    w_irm: float
    trust: float  # ρ
    # (N, nu) more on u_k, per step: the estimate's cost of motion (config.EstimateConfig); None: none
    r_estimate: np.ndarray | None = None

    def r_steps(self, n_steps: int) -> np.ndarray:
        """The input weights (nu·N,) of every step, u_0..u_{N−1}."""
        r = np.tile(self.r, n_steps)
        return r if self.r_estimate is None else r + self.r_estimate.ravel()


@dataclass(frozen=True)
class Bounds:
    """Per-step input limits and rate limits (the robot base's), one entry per input of the base model."""

    u_min: np.ndarray  # (nu,) [m/s, rad/s]
    u_max: np.ndarray  # (nu,)
    du_max: np.ndarray  # (nu,) per step: (a_max, α_max)·dt [m/s, rad/s]
    du0_max: np.ndarray | None = None  # (nu,) the first step's, from the last command (None: du_max)


@dataclass(frozen=True)
class BaseLinearization:
    """Everything one tick's QP is built from; arrays are indexed by step (states 0..N, inputs 0..N−1)."""

    x0: np.ndarray  # (3,) measured state
    u_prev: np.ndarray  # (nu,) last command (Δu_0 is taken against it); nu inputs of the base model
    u_bar: np.ndarray  # (N, nu) nominal inputs: the shifted previous plan
    x_bar: np.ndarray  # (N+1, 3) their rollout from x0
    A: np.ndarray  # (N, 3, 3) ∂x_{k+1}/∂x_k along (x̄, ū)
    B: np.ndarray  # (N, 3, nu) ∂x_{k+1}/∂u_k
    x_ref: np.ndarray  # (N+1, 3) x̂_k, the IRM centroids
    phi: np.ndarray  # (N+1,) φ_IRM = 1 − score at x̄_k
    phi_grad: np.ndarray  # (N+1, 3) ∇φ at x̄_k
    phi_curv: np.ndarray  # (N+1, 3, 3) PSD curvature W_k
    obs_slack: np.ndarray = field(
        default_factory=lambda: np.zeros((0, 0))
    )  # (N, m) d̄ − radius − margin at x̄_{k+1}
    obs_jac: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))  # (N, m, 3) ∂slack/∂x_{k+1}
    obs_active: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))  # (N, m)
    # the expected EE error² from the pose estimate's covariance (`estimate_pose_terms`), per step 1..N, as a
    # quadratic in δx: Hessian (N, 3, 3), gradient (N, 3), value at δx = 0 (N,); empty: no such term
    est_hess: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    est_grad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    est_value: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_steps(self) -> int:
        return len(self.u_bar)

    @property
    def n_inputs(self) -> int:
        """nu: inputs per step of the base model (2 for the unicycle, 3 for the omni base)."""
        return self.u_bar.shape[1]

    @property
    def n_obs_rows(self) -> int:
        return int(self.obs_slack.size)

    @cached_property
    def sensitivity(self) -> np.ndarray:
        """G (N, 3, nu·N) with δx_{k+1} = G[k] δu (dynamics.condensed_sensitivity): once per QP, for its
        build and its cost terms."""
        N = self.n_steps
        return condensed_sensitivity(self.A, self.B).reshape(N, NX, self.n_inputs * N)

    def tracking_error(self) -> np.ndarray:
        """e_k = x̄_k − x̂_k (N+1, 3), yaw wrapped to [−π, π)."""
        e = self.x_bar - self.x_ref
        e[:, 2] = wrap_angle(e[:, 2])
        return e


def psd_curvature(hess_score: np.ndarray | None, diag: np.ndarray, n_rows: int) -> np.ndarray:
    """W_k (K, 3, 3): −Hessian of the score projected onto the PSD cone, plus diag(diag) (≥ 0)."""
    W = np.zeros((n_rows, 3, 3))
    if hess_score is not None:
        Hphi = -0.5 * (hess_score + np.swapaxes(hess_score, 1, 2))
        vals, vecs = np.linalg.eigh(Hphi)
        W = np.einsum("kij,kj,klj->kil", vecs, np.maximum(vals, 0.0), vecs)
    W[:, [0, 1, 2], [0, 1, 2]] += np.asarray(diag, dtype=np.float64)
    return W


def reach_gate(score: np.ndarray, floor: float, full: float) -> np.ndarray:
    """The pose-estimate term's share (K,) at IRM scores `score` (K,): 0 at or below `floor`, 1 at or above
    `full`, linear between. The term's pull toward a shorter lever knows nothing of reach; gated, it moves
    the base only while the IRM still scores the pose well, and fades out before the arm's reach ends."""
    s = np.asarray(score, dtype=np.float64)
    if full <= floor:
        return (s >= full).astype(np.float64)
    return np.clip((s - floor) / (full - floor), 0.0, 1.0)


def estimate_pose_terms(
    pose_cov: np.ndarray, ee_xy_m: np.ndarray, base_xy_m: np.ndarray, weight: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """w·E[|EE error|²] of K base poses from the pose estimate's covariance P (3, 3) over (x, y, yaw), as a
    quadratic in the base's δx: Hessian (K, 3, 3), gradient (K, 3) and value (K,) at δx = 0; `weight` a
    number or one per pose (K,).

    The arm holds the EE at its reference through the estimated base, so an estimate error (δp, δθ) moves
    the true EE by δp + δθ·(−d_y, d_x), d = EE − base (horizontal, the lever). Its expected square is
    tr P_pp + 2(d_x P_yθ − d_y P_xθ) + |d|² P_θθ: the yaw's uncertainty costs with the lever's length,
    and the yaw-position correlation a filter builds while the base drives moves the best lever off zero.
    Convex in the base position (P_θθ ≥ 0); the yaw does not enter (d is fixed by the EE reference)."""
    P = np.asarray(pose_cov, dtype=np.float64)
    d = np.asarray(ee_xy_m, dtype=np.float64) - np.asarray(base_xy_m, dtype=np.float64)  # (K, 2)
    p_tt, p_xt, p_yt = P[2, 2], P[0, 2], P[1, 2]
    K = len(d)
    weight = np.broadcast_to(np.asarray(weight, dtype=np.float64), (K,))
    hess = np.zeros((K, 3, 3))
    hess[:, 0, 0] = hess[:, 1, 1] = 2.0 * weight * p_tt
    grad = np.zeros((K, 3))  # ∂/∂δp with d = d̄ − δp
    grad[:, 0] = -2.0 * weight * (p_tt * d[:, 0] + p_yt)
    grad[:, 1] = -2.0 * weight * (p_tt * d[:, 1] - p_xt)
    value = weight * (
        P[0, 0] + P[1, 1] + 2.0 * (d[:, 0] * p_yt - d[:, 1] * p_xt) + p_tt * np.sum(d * d, axis=1)
    )
    return hess, grad, value


def _step_terms(lin: BaseLinearization, w: Weights) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step state Hessian blocks Hb (N, 3, 3), gradients gx (N, 3) and the state terms' constant."""
    N = lin.n_steps
    Q = np.tile(w.q, (N, 1))
    Q[-1] = w.q_terminal
    e = lin.tracking_error()[1:]  # (N, 3)
    Hb = w.w_irm * lin.phi_curv[1:].copy()
    Hb[:, [0, 1, 2], [0, 1, 2]] += 2.0 * Q
    gx = 2.0 * Q * e + w.w_irm * lin.phi_grad[1:]
    const = float(np.sum(Q * e * e) + w.w_irm * np.sum(lin.phi[1:]))
    if len(lin.est_value):  # only with a covariance: the exact estimate keeps its QP bit for bit
        Hb += lin.est_hess
        gx += lin.est_grad
        const += float(np.sum(lin.est_value))
    return Hb, gx, const


def _input_terms(lin: BaseLinearization, w: Weights) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """D (nu·N, nu·N) with Δu = D u − d0; the input block Hu, gu (nu·N,) and its constant."""
    N, nu = lin.n_steps, lin.n_inputs
    du_bar = lin.u_bar - np.vstack((lin.u_prev[None], lin.u_bar[:-1]))  # (N, nu)
    Rb, Sb = w.r_steps(N), np.tile(w.s, N)
    D, Hu = _input_hessian(nu, Rb, Sb, float(w.trust))
    ub = lin.u_bar.ravel()
    gu = 2.0 * Rb * ub + 2.0 * D.T @ (Sb * du_bar.ravel())
    const = float(np.sum(Rb * ub * ub) + np.sum(Sb * du_bar.ravel() ** 2))
    return D, Hu, gu, const


_RATE_HESSIANS: dict[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _input_hessian(nu: int, Rb: np.ndarray, Sb: np.ndarray, trust: float) -> tuple[np.ndarray, np.ndarray]:
    """(D, Hu) of `_input_terms`, Hu = 2 diag(Rb) + 2 DᵀSD + 2ρI summed in that order; D and the two
    later terms depend on the rate weights only, so they are built once per weights (read-only: the QP
    only reads them). Rb changes every tick under an uncertain estimate (its per-step input cost)."""
    key = (nu, Sb.tobytes(), trust)
    hit = _RATE_HESSIANS.get(key)
    if hit is None:
        n = len(Sb)
        D = np.eye(n) - np.eye(n, k=-nu)
        rate, prox = 2.0 * (D.T * Sb) @ D, 2.0 * trust * np.eye(n)
        for M in (D, rate, prox):
            M.flags.writeable = False
        if len(_RATE_HESSIANS) > 16:
            _RATE_HESSIANS.clear()
        hit = _RATE_HESSIANS[key] = (D, rate, prox)
    D, rate, prox = hit
    return D, 2.0 * np.diag(Rb) + rate + prox


def _rate_bounds(lin: BaseLinearization, bnd: Bounds) -> tuple[np.ndarray, np.ndarray]:
    du_bar = (lin.u_bar - np.vstack((lin.u_prev[None], lin.u_bar[:-1]))).ravel()
    dmax = np.tile(bnd.du_max, lin.n_steps)
    if bnd.du0_max is not None:
        dmax[: lin.n_inputs] = bnd.du0_max
    return -dmax - du_bar, dmax - du_bar


def _obstacle_bounds(lin: BaseLinearization) -> tuple[np.ndarray, np.ndarray]:
    l = np.where(lin.obs_active, -lin.obs_slack, -np.inf).ravel()
    return l, np.full(l.shape, np.inf)


def build_dense(lin: BaseLinearization, w: Weights, bnd: Bounds) -> QpProblem:
    """The condensed QP in z = δu (nu·N); see the module docstring."""
    N, nu = lin.n_steps, lin.n_inputs
    G = lin.sensitivity  # (N, 3, nu·N): δx_{k+1} = G[k] δu
    Gm = G.reshape(NX * N, nu * N)
    Hb, gx, c_x = _step_terms(lin, w)
    HG = np.einsum("kab,kbj->kaj", Hb, G).reshape(NX * N, nu * N)
    D, Hu, gu, c_u = _input_terms(lin, w)
    H = Gm.T @ HG + Hu
    H = 0.5 * (H + H.T)
    g = Gm.T @ gx.ravel() + gu
    l_rate, u_rate = _rate_bounds(lin, bnd)
    C, l, u = [D], [l_rate], [u_rate]
    if lin.n_obs_rows:
        C.append(np.einsum("kia,kaj->kij", lin.obs_jac, G).reshape(-1, nu * N))
        lo, hi = _obstacle_bounds(lin)
        l.append(lo)
        u.append(hi)
    ubar = lin.u_bar.ravel()
    return QpProblem(
        H=H,
        g=g,
        A=np.zeros((0, nu * N)),
        b=np.zeros(0),
        C=np.vstack(C),
        l=np.concatenate(l),
        u=np.concatenate(u),
        lb=np.tile(bnd.u_min, N) - ubar,
        ub=np.tile(bnd.u_max, N) - ubar,
        c=c_x + c_u,
        kind="dense",
    )


def build_sparse(lin: BaseLinearization, w: Weights, bnd: Bounds) -> QpProblem:
    """The sparse QP in z = (δx_1..δx_N, δu_0..δu_{N−1}) ((3 + nu)·N), dynamics as equalities, box in C."""
    N, NU = lin.n_steps, lin.n_inputs
    nx, nu = NX * N, NU * N
    n = nx + nu
    Hb, gx, c_x = _step_terms(lin, w)
    D, Hu, gu, c_u = _input_terms(lin, w)
    H = sp.block_diag([_bdiag(Hb), sp.csc_matrix(Hu)], format="csc")
    # dynamics rows: δx_{k+1} − A_k δx_k − B_k δu_k = 0
    rows, cols, vals = [], [], []
    ii, jj = np.meshgrid(np.arange(NX), np.arange(NX), indexing="ij")
    iu, ju = np.meshgrid(np.arange(NX), np.arange(NU), indexing="ij")
    for k in range(N):
        r0 = NX * k
        rows += [r0 + np.arange(NX)]
        cols += [NX * k + np.arange(NX)]
        vals += [np.ones(NX)]
        if k > 0:
            rows += [(r0 + ii).ravel()]
            cols += [(NX * (k - 1) + jj).ravel()]
            vals += [-lin.A[k].ravel()]
        rows += [(r0 + iu).ravel()]
        cols += [(nx + NU * k + ju).ravel()]
        vals += [-lin.B[k].ravel()]
    A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nx, n))
    l_rate, u_rate = _rate_bounds(lin, bnd)
    ubar = lin.u_bar.ravel()
    blocks = [
        sp.hstack([sp.csc_matrix((nu, nx)), sp.csc_matrix(D)]),
        sp.hstack([sp.csc_matrix((nu, nx)), sp.identity(nu, format="csc")]),
    ]
    l = [l_rate, np.tile(bnd.u_min, N) - ubar]
    u = [u_rate, np.tile(bnd.u_max, N) - ubar]
    if lin.n_obs_rows:
        m = lin.obs_slack.shape[1]
        J = _bdiag(lin.obs_jac)  # (N·m, 3N)
        blocks.append(sp.hstack([J, sp.csc_matrix((N * m, nu))]))
        lo, hi = _obstacle_bounds(lin)
        l.append(lo)
        u.append(hi)
    return QpProblem(
        H=H,
        g=np.concatenate((gx.ravel(), gu)),
        A=A,
        b=np.zeros(nx),
        C=sp.vstack(blocks, format="csc"),
        l=np.concatenate(l),
        u=np.concatenate(u),
        c=c_x + c_u,
        kind="sparse",
    )


def _bdiag(blocks: np.ndarray) -> sp.csc_matrix:
    """Block-diagonal CSC matrix of K (a, b) blocks that stores every block entry, zeros included, so the
    sparsity pattern is the same at every tick (ProxSuite's sparse update() keeps the symbolic factorization)."""
    K, a, b = blocks.shape
    r = (np.arange(K)[:, None, None] * a + np.arange(a)[None, :, None]) + np.zeros((1, 1, b), dtype=int)
    c = (np.arange(K)[:, None, None] * b + np.arange(b)[None, None, :]) + np.zeros((1, a, 1), dtype=int)
    return sp.csc_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=(K * a, K * b))


def input_correction(problem: QpProblem, z: np.ndarray, n_steps: int) -> np.ndarray:
    """δu (N, nu) out of a solution vector of either form."""
    du = z if problem.kind == "dense" else z[NX * n_steps :]
    return np.asarray(du).reshape(n_steps, -1)


def cost_terms(lin: BaseLinearization, w: Weights, du: np.ndarray) -> dict[str, float]:
    """The QP's objective split into its terms at the correction du (N, nu), on the linearized prediction."""
    N = lin.n_steps
    G = lin.sensitivity
    dx = np.einsum("kaj,j->ka", G, du.ravel())  # (N, 3)
    e = lin.tracking_error()[1:] + dx
    Q = np.tile(w.q, (N, 1))
    u = lin.u_bar + du
    dU = u - np.vstack((lin.u_prev[None], u[:-1]))
    phi = (
        lin.phi[1:]
        + np.einsum("ka,ka->k", lin.phi_grad[1:], dx)
        + 0.5 * np.einsum("ka,kab,kb->k", dx, lin.phi_curv[1:], dx)
    )
    terms = {
        "tracking": float(np.sum(Q[:-1] * e[:-1] ** 2)),
        "terminal": float(np.sum(w.q_terminal * e[-1] ** 2)),
        "input": float(np.sum(w.r * u * u)),
        "rate": float(np.sum(w.s * dU * dU)),
        "irm": float(w.w_irm * np.sum(phi)),
        "trust": float(w.trust * np.sum(du * du)),
    }
    if w.r_estimate is not None:
        terms["estimate"] = float(np.sum(w.r_estimate * u * u))
    if len(lin.est_value):
        terms["estimate_pose"] = float(
            np.sum(lin.est_value)
            + np.einsum("ka,ka->", lin.est_grad, dx)
            + 0.5 * np.einsum("ka,kab,kb->", dx, lin.est_hess, dx)
        )
    return terms
