"""A QP as a value, its solution as a value that checks itself, and the solvers between them; for every
planner that solves QPs (the base MPC, the whole-body MPC). Cost building stays with each planner.

`QpProblem` is   min ½ zᵀHz + gᵀz + c   s.t.   Az = b,   l ≤ Cz ≤ u,   lb ≤ z ≤ ub   (box optional).
`QpSolution` carries z and the multipliers in ProxSuite's convention (Hz + g + Aᵀy + Cᵀz_in + z_box = 0;
a multiplier is > 0 on an active upper bound, < 0 on an active lower one) and reports its KKT residuals
and duality gap (after qpsolvers' Problem / Solution).

`ProxQpSolver` is ProxSuite kept between ticks so it can warm start; `solve_qpsolvers` is the cross-check
(qpsolvers, e.g. with quadprog). A solve that does not find the optimum raises `QpSolveError` with the
problem and the solver's answer attached.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import Enum

import numpy as np
import scipy.sparse as sp

from services.planning.errors import PlanningError
from services.planning.proxsuite_build import load_proxqp

proxqp = (
    load_proxqp()
)  # the plain build: its solves repeat bit for bit (services/planning/proxsuite_build.py)

Matrix = np.ndarray | sp.csc_matrix


class QpError(PlanningError):
    """A QP that is malformed (shapes disagree, values not finite, bounds crossed) or that a solver cannot
    take (a box with ProxSuite's sparse API)."""


class QpSolveError(QpError):
    """A QP that did not solve; `problem` and `solution` (the solver's answer, when it gave one) attached."""

    def __init__(self, message: str, problem: QpProblem, solution: QpSolution | None = None) -> None:
        super().__init__(message)
        self.problem = problem
        self.solution = solution


# ------------------------------------------------------------------------------------------------ values


@dataclass(frozen=True)
class QpProblem:
    """min ½ zᵀHz + gᵀz + c  s.t.  Az = b, l ≤ Cz ≤ u, lb ≤ z ≤ ub. H, A, C dense arrays or scipy sparse;
    shapes are checked at construction, values by `check()`."""

    H: Matrix  # (n, n) symmetric positive semi-definite
    g: np.ndarray  # (n,)
    A: Matrix  # (n_eq, n)
    b: np.ndarray  # (n_eq,)
    C: Matrix  # (n_in, n)
    l: np.ndarray  # (n_in,)
    u: np.ndarray  # (n_in,)
    lb: np.ndarray | None = None  # (n,) box, None when there is none
    ub: np.ndarray | None = None
    c: float = 0.0  # constant term of the objective
    kind: str = "dense"  # "dense" | "sparse" (H, A, C scipy CSC)

    def __post_init__(self) -> None:
        n, n_eq, n_in = len(self.g), len(self.b), len(self.l)
        shapes = {
            "H": (self.H.shape, (n, n)),
            "g": (self.g.shape, (n,)),
            "A": (self.A.shape, (n_eq, n)),
            "C": (self.C.shape, (n_in, n)),
            "u": (self.u.shape, (n_in,)),
        }
        if (self.lb is None) != (self.ub is None):
            raise QpError("QpProblem box: give both lb and ub or neither")
        if self.lb is not None:
            shapes["lb"] = (self.lb.shape, (n,))
            shapes["ub"] = (self.ub.shape, (n,))
        bad = {k: f"{got} (expected {want})" for k, (got, want) in shapes.items() if got != want}
        if bad:
            raise QpError(f"QpProblem shapes do not agree: {bad}")
        if self.kind not in ("dense", "sparse"):
            raise QpError(f"QpProblem kind is {self.kind!r}; valid: 'dense', 'sparse'")

    @property
    def n(self) -> int:
        """Number of variables."""
        return len(self.g)

    @property
    def n_eq(self) -> int:
        return len(self.b)

    @property
    def n_in(self) -> int:
        """Number of two-sided inequality rows (the box not counted)."""
        return len(self.l)

    @property
    def has_box(self) -> bool:
        return self.lb is not None

    def objective(self, z: np.ndarray) -> float:
        """½ zᵀHz + gᵀz + c."""
        return float(0.5 * z @ (self.H @ z) + self.g @ z + self.c)

    def dense(self) -> QpProblem:
        """The same problem with dense matrices (what a dense solver or qpsolvers takes)."""

        def arr(M: Matrix) -> np.ndarray:
            return M.toarray() if sp.issparse(M) else np.asarray(M)

        return QpProblem(
            arr(self.H), self.g, arr(self.A), self.b, arr(self.C), self.l, self.u, self.lb, self.ub, self.c
        )

    def check(self) -> None:
        """Raise QpError when values are not finite or bounds are crossed (bounds may be ±inf)."""
        H = self.H.data if sp.issparse(self.H) else self.H
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(self.g)) and np.all(np.isfinite(self.b))):
            raise QpError("QP H, g or b is not finite")
        if np.any(np.isnan(self.l)) or np.any(np.isnan(self.u)) or np.any(self.l > self.u):
            raise QpError("QP bounds are NaN or crossed (l > u)")
        if self.has_box and (
            np.any(np.isnan(self.lb)) or np.any(np.isnan(self.ub)) or np.any(self.lb > self.ub)
        ):
            raise QpError("QP box is NaN or crossed (lb > ub)")


@dataclass(frozen=True)
class QpSolution:
    """A solver's answer to `problem`; multipliers in ProxSuite's sign convention (module docstring)."""

    problem: QpProblem
    x: np.ndarray  # (n,)
    y: np.ndarray  # (n_eq,)
    z: np.ndarray  # (n_in,)
    z_box: np.ndarray  # (n,), zeros without a box
    status: str  # "solved" | "max_iter" | "primal_infeasible" | "dual_infeasible" | "failed"
    solver: str
    iterations: int = 0
    solve_ms: float = 0.0  # wall time of the solver call (setup or update, then solve) [ms]

    @property
    def found(self) -> bool:
        """Whether the solver reports an optimum with finite values."""
        return self.status == "solved" and bool(np.all(np.isfinite(self.x)))

    def primal_residual(self) -> float:
        """Largest violation of Az = b, l ≤ Cz ≤ u and the box (∞-norm, in the constraints' units)."""
        p, x = self.problem, self.x
        r = [0.0]
        if p.n_eq:
            r.append(float(np.max(np.abs(p.A @ x - p.b))))
        if p.n_in:
            Cx = p.C @ x
            r.append(float(np.max(np.maximum(p.l - Cx, 0.0) + np.maximum(Cx - p.u, 0.0))))
        if p.has_box:
            r.append(float(np.max(np.maximum(p.lb - x, 0.0) + np.maximum(x - p.ub, 0.0))))
        return max(r)

    def dual_residual(self) -> float:
        """||Hz + g + Aᵀy + Cᵀz + z_box||∞ (stationarity of the Lagrangian)."""
        p = self.problem
        r = p.H @ self.x + p.g + self.z_box
        if p.n_eq:
            r = r + p.A.T @ self.y
        if p.n_in:
            r = r + p.C.T @ self.z
        return float(np.max(np.abs(r)))

    def complementarity(self) -> float:
        """Largest |multiplier × slack| of the inequalities and the box (∞ slack counts as the multiplier)."""
        p = self.problem

        def comp(val: np.ndarray, lo: np.ndarray, hi: np.ndarray, mult: np.ndarray) -> float:
            if len(val) == 0:
                return 0.0
            up, low = np.maximum(mult, 0.0), np.maximum(-mult, 0.0)
            s_up = np.where(np.isfinite(hi), hi - val, 1.0)
            s_lo = np.where(np.isfinite(lo), val - lo, 1.0)
            return float(np.max(np.abs(up * s_up) + np.abs(low * s_lo)))

        c = comp(p.C @ self.x, p.l, p.u, self.z) if p.n_in else 0.0
        if p.has_box:
            c = max(c, comp(self.x, p.lb, p.ub, self.z_box))
        return c

    def duality_gap(self) -> float:
        """|zᵀHz + gᵀz + bᵀy + Σ support terms of the bounds|: zero at a primal-dual optimum (finite bounds)."""
        p = self.problem

        def support(mult: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
            up = np.where(mult > 0, mult * np.where(np.isfinite(hi), hi, 0.0), 0.0)
            low = np.where(mult < 0, mult * np.where(np.isfinite(lo), lo, 0.0), 0.0)
            return float(np.sum(up) + np.sum(low))

        gap = self.x @ (p.H @ self.x) + p.g @ self.x
        if p.n_eq:
            gap += p.b @ self.y
        if p.n_in:
            gap += support(self.z, p.l, p.u)
        if p.has_box:
            gap += support(self.z_box, p.lb, p.ub)
        return float(abs(gap))

    def kkt_residuals(self) -> dict[str, float]:
        return {
            "primal": self.primal_residual(),
            "dual": self.dual_residual(),
            "complementarity": self.complementarity(),
        }

    def kkt_ok(self, tol: float = 1e-6) -> bool:
        return max(self.kkt_residuals().values()) <= tol

    def is_optimal(self, tol: float = 1e-6) -> bool:
        """KKT residuals and the duality gap all within `tol`."""
        return self.kkt_ok(tol) and self.duality_gap() <= tol


@dataclass(frozen=True)
class WarmStart:
    """An initial guess for `WarmStartMode.EXPLICIT`: primal x (n,), multipliers z (n_in,), z_box (n,)."""

    x: np.ndarray
    z: np.ndarray
    z_box: np.ndarray


# ------------------------------------------------------------------------------------------------ solvers


class WarmStartMode(Enum):
    """How `ProxQpSolver` starts a solve of a shape it has seen.

    PREVIOUS_RESULT: from the last result (x, y, z), with the proximal parameters (ρ, μ_eq, μ_in) reset to
    their defaults: carried over from the last solve they gave false PRIMAL_INFEASIBLE on ~1 tick in 10 in
    a closed loop with ProxSuite 0.8 (measured here). A failed solve drops the solver, so a bad iterate
    never seeds the next tick. The box goes to ProxSuite's box argument.
    EXPLICIT: from the caller's `WarmStart` (the shifted previous solution, what a real-time iteration
    wants), or cold without one. ProxSuite 0.8's explicit `solve(x, y, z)` is broken in box mode, so the
    box is stacked under C's rows (n_in + n rows).
    """

    PREVIOUS_RESULT = "previous_result"
    EXPLICIT = "explicit"


_STATUS = {
    proxqp.PROXQP_SOLVED: "solved",
    proxqp.PROXQP_MAX_ITER_REACHED: "max_iter",
    proxqp.PROXQP_PRIMAL_INFEASIBLE: "primal_infeasible",
    proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: "primal_infeasible",
    proxqp.PROXQP_DUAL_INFEASIBLE: "dual_infeasible",
    proxqp.PROXQP_NOT_RUN: "failed",
}


class ProxQpSolver:
    """ProxSuite, kept across solves: dense (PrimalDualLDLT) or sparse (`QpProblem.kind`; the box already
    in C: ProxSuite's sparse API has none). Warm start per `WarmStartMode`.

    The first solve of a shape initializes the solver, later ones `update()` every matrix (the
    preconditioner is the first one's). `eps_duality_gap` (None: off) also makes it stop on the duality
    gap, which ProxSuite does not check by default: its residuals alone can stop with a bound ~1e-3 from
    active and the objective ~1e-2 short (measured), or complementarity ~1e-4 with steep IRM gradients.
    """

    def __init__(
        self,
        eps_abs: float = 1e-8,
        eps_rel: float = 0.0,
        max_iter: int = 200,
        eps_duality_gap: float | None = None,
        warm_start: WarmStartMode = WarmStartMode.PREVIOUS_RESULT,
    ) -> None:
        """Tolerances: eps_abs / eps_rel on the primal and dual residuals (the constraints' units)."""
        self.eps_abs, self.eps_rel, self.max_iter = eps_abs, eps_rel, max_iter
        self.eps_duality_gap = eps_duality_gap
        self.warm_start = WarmStartMode(warm_start)
        self.reset()

    def reset(self) -> None:
        """Forget the solver: the next solve initializes (and starts cold)."""
        self._qp = None
        self._key: tuple | None = None
        self._C_key: Matrix | None = None  # the C the stacked matrix was built from (often the same object)
        self._C_all: np.ndarray | None = None

    def _new(self, p: QpProblem, n_in: int, box: bool):  # noqa: ANN202 - a proxsuite QP object
        if p.kind == "sparse":
            qp = proxqp.sparse.QP(p.n, p.n_eq, n_in)
        else:
            qp = proxqp.dense.QP(
                p.n, p.n_eq, n_in, box, dense_backend=proxqp.dense.DenseBackend.PrimalDualLDLT
            )
        qp.settings.eps_abs = self.eps_abs
        qp.settings.eps_rel = self.eps_rel
        qp.settings.max_iter = self.max_iter
        qp.settings.verbose = False
        if self.eps_duality_gap is not None:
            qp.settings.check_duality_gap = True
            qp.settings.eps_duality_gap_abs = self.eps_duality_gap
            qp.settings.eps_duality_gap_rel = 0.0
        if self.warm_start is WarmStartMode.PREVIOUS_RESULT:
            qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        return qp

    def solve(self, p: QpProblem, warm: WarmStart | None = None) -> QpSolution:
        """Solve `p` (from `warm` in EXPLICIT mode); raise QpSolveError with the answer when not solved."""
        if p.kind == "sparse" and p.has_box:
            raise QpError("ProxSuite's sparse API has no box: stack it into C (build_sparse does)")
        if self.warm_start is WarmStartMode.EXPLICIT:
            if p.kind != "dense":
                raise QpError("the explicit warm start stacks the box under C: dense problems only")
            sol = self._solve_stacked(p, warm)
        elif warm is not None:
            raise QpError("a WarmStart needs WarmStartMode.EXPLICIT; this solver starts from its last result")
        else:
            sol = self._solve_boxed(p)
        if not sol.found:
            raise QpSolveError(f"QP {sol.status} after {sol.iterations} iterations ({sol.solver})", p, sol)
        return sol

    def _solution(self, p: QpProblem, qp, z_box_in_z: bool, t0: float) -> QpSolution:  # noqa: ANN001
        solve_ms = 1e3 * (time.perf_counter() - t0)
        r = qp.results
        z_all = np.array(r.z)
        status = _STATUS.get(r.info.status, "failed")
        x = np.array(r.x)
        if not np.all(np.isfinite(x)):
            status = "failed"
        return QpSolution(
            problem=p,
            x=x,
            y=np.array(r.y),
            z=z_all[: p.n_in].copy(),
            z_box=z_all[p.n_in :].copy() if z_box_in_z else np.zeros(p.n),
            status=status,
            solver=f"proxqp.{p.kind}",
            iterations=int(r.info.iter),
            solve_ms=solve_ms,
        )

    def _solve_boxed(self, p: QpProblem) -> QpSolution:
        key = (p.kind, p.n, p.n_eq, p.n_in, p.has_box)
        if p.kind == "sparse":  # the sparse update() keeps the symbolic factorization: same pattern only
            key += tuple(hash(M.indices.tobytes() + M.indptr.tobytes()) for M in (p.H, p.A, p.C))
        A = p.A if p.n_eq else None
        b = p.b if p.n_eq else None
        C = p.C if p.n_in else None
        l = p.l if p.n_in else None
        u = p.u if p.n_in else None
        t0 = time.perf_counter()
        if self._qp is None or key != self._key:
            self._qp, self._key = self._new(p, p.n_in, p.has_box), key
            if p.has_box:
                self._qp.init(p.H, p.g, A, b, C, l, u, l_box=p.lb, u_box=p.ub)
            else:
                self._qp.init(p.H, p.g, A, b, C, l, u)
        else:
            st = self._qp.settings
            mu = {"rho": st.default_rho, "mu_eq": st.default_mu_eq, "mu_in": st.default_mu_in}
            if p.has_box:
                self._qp.update(p.H, p.g, A, b, C, l, u, l_box=p.lb, u_box=p.ub, **mu)
            else:
                self._qp.update(p.H, p.g, A, b, C, l, u, **mu)
        self._qp.solve()
        sol = self._solution(p, self._qp, p.has_box, t0)
        if sol.status != "solved":
            self.reset()
        return sol

    def _solve_stacked(self, p: QpProblem, warm: WarmStart | None) -> QpSolution:
        if not p.has_box or p.n_eq:
            raise QpError("the explicit warm start takes problems with a box and no equalities")
        n, m = p.n, p.n_in
        if self._C_key is not p.C or self._C_all is None or self._C_all.shape != (m + n, n):
            self._C_key, self._C_all = p.C, np.vstack((p.C, np.eye(n)))
        stacked = QpProblem(
            p.H, p.g, p.A, p.b, self._C_all, np.concatenate((p.l, p.lb)), np.concatenate((p.u, p.ub))
        )
        t0 = time.perf_counter()
        try:
            if self._qp is None or self._key != (n, m):
                self._qp, self._key = self._new(stacked, m + n, False), (n, m)
                self._qp.init(H=p.H, g=p.g, C=stacked.C, l=stacked.l, u=stacked.u)
            else:
                self._qp.update(H=p.H, g=p.g, C=stacked.C, l=stacked.l, u=stacked.u)
            qp = self._qp
            if warm is None:
                qp.settings.initial_guess = proxqp.InitialGuess.NO_INITIAL_GUESS
                qp.solve()
            else:
                qp.settings.initial_guess = proxqp.InitialGuess.WARM_START
                qp.solve(warm.x, np.zeros(0), np.concatenate((warm.z, warm.z_box)))
        except (RuntimeError, ValueError) as exc:
            self.reset()
            failed = QpSolution(
                p, np.full(n, np.nan), np.zeros(0), np.zeros(m), np.zeros(n), "failed", "proxqp.dense", 0,
                1e3 * (time.perf_counter() - t0),
            )  # fmt: skip
            raise QpSolveError(f"ProxSuite failed: {exc}", p, failed) from exc
        return self._solution(p, qp, True, t0)


def solve_proxqp(p: QpProblem, eps_abs: float = 1e-9) -> QpSolution:
    """One cold ProxSuite solve (no state kept)."""
    return ProxQpSolver(eps_abs=eps_abs, max_iter=1000).solve(p)


def solve_qpsolvers(p: QpProblem, solver: str) -> QpSolution:
    """Solve with qpsolvers' `solver` (a cross-check, e.g. "quadprog"): two-sided rows become Gz ≤ h pairs,
    infinite bounds are dropped; the multipliers are mapped back to this module's convention."""
    import qpsolvers  # an optional dependency (the test extra), ~0.3 s to import: only for cross-checks

    q = p.dense()
    rows_up = np.flatnonzero(np.isfinite(q.u))
    rows_lo = np.flatnonzero(np.isfinite(q.l))
    G = np.vstack((q.C[rows_up], -q.C[rows_lo])) if q.n_in else None
    h = np.concatenate((q.u[rows_up], -q.l[rows_lo])) if q.n_in else None
    if G is not None and len(G) == 0:
        G = h = None
    problem = qpsolvers.Problem(q.H, q.g, G, h, q.A if q.n_eq else None, q.b if q.n_eq else None, q.lb, q.ub)
    t0 = time.perf_counter()
    res = qpsolvers.solve_problem(problem, solver=solver)
    solve_ms = 1e3 * (time.perf_counter() - t0)
    if not res.found or res.x is None:
        raise QpSolveError(f"{solver} did not solve the QP", p)
    z = np.zeros(q.n_in)
    if G is not None and res.z is not None:
        z[rows_up] += res.z[: len(rows_up)]
        z[rows_lo] -= res.z[len(rows_up) :]
    z_box = np.zeros(q.n) if res.z_box is None else np.asarray(res.z_box)
    y = np.zeros(q.n_eq) if res.y is None else np.asarray(res.y)
    return QpSolution(p, np.asarray(res.x), y, z, z_box, "solved", solver, 0, solve_ms)
