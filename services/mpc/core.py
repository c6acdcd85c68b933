"""The MPC core: one real-time-iteration tick at a time, with its prediction, fallbacks and refusals.
No I/O, no clock, no bus: a test drives it tick by tick.

A tick on the bus is two calls around the IRM query, which is the shell's:

    start = core.begin(measured, horizon, now_ns)    # -> IrmRequest, or a refusal (a BasePlan)
    plan = core.finish(answer | None, missing)       # -> BasePlan (the fallbacks applied here)

`tick(measured, horizon, now_ns, ask)` is the two with the query in between (`ask(request)` -> (answer or
None, why it is missing)), as the service and the in-process runner both run it.

In-process callers (tests, the bench) use `step(state, ee, irm)`, the same tick with the IRM given as a
guide or a callable, from a state that is already the one to plan from.

1. Prediction (`begin`): the base when this tick's command takes effect, the measured state rolled
   forward by `cmd_delay_ns` under the last command (the one the base runs until then); the EE horizon
   extended over the plan's horizon at its last velocity.
2. Refuse bad input (the base is held: the command brakes to zero within the rate limits):
   a non-finite state ("bad_state"), a state older than `safety.state_timeout_s` of sim time or older
   than the last one ("stale_state"), no EE horizon or one with NaNs, bad shapes or unordered times
   ("bad_ee_horizon").
3. Linearization point: the previous plan shifted to the state's time (held at its last input past its
   end), rolled out from the measured pose. The first tick holds the measured (v, ω). The IRM is asked
   about this nominal (`IrmRequest.base_xy_yaw`).
4. The IRM guide, in order: the answer given (an `IrmGuide`, or a callable that computes one for the
   predicted poses); else the last accepted answer, shifted, while younger than `irm.max_age_s`
   ("last_map"); else the in-process fallback source ("grid", or its name; e.g.
   services.mpc.fallback.FallbackGrid); else "hold": the reference is the current pose and w_IRM = 0, so
   the plan brakes and holds position. An answer that is malformed, for another robot, or stale is refused
   and named ("irm_refused:<why>") before falling back; why the answer is missing comes first
   (`finish(None, "irm_timeout")`).
5. One QP (condensed + ProxSuite dense, or sparse for long horizons), warm-started from the last result.
   With an uncertain base estimate (`[estimate]`, config.EstimateConfig) its input cost carries what the
   motion costs the EE through that estimate, per step from the EE reference's lever (`_estimate_r`);
   with the estimate's covariance in the state (`BaseState.pose_cov`) its state cost carries the EE
   error² that covariance gives at each step's base pose (`_estimate_pose`, `estimate.pose_error_weight`).
   Solved: u = ū + δu is the plan. Infeasible, unconverged or failed: the shifted previous plan is
   followed ("shifted_plan") for up to `safety.max_fallback_steps` ticks (default N) while it lasts, then
   "stop" (brake to zero).

Every fallback in use is listed in `BasePlan.fallback` (the service joins it with "+").

The base model follows the robot's base kind (`MpcCore(..., base_kind=...)`, default `base.kind`;
services.planning.dynamics.base_model): a skid-steer or differential base plans (v, ω) on the unicycle, an
omni base (vx, vy, ω) on the holonomic model. Inputs, bounds and weights are per input of that model; ω is
always the last input. The omni base's planar speed and acceleration limits (in any direction, BaseSpec)
are kept as the square inscribed in their disc: |vx|, |vy| ≤ v_max/√2, and a_max/√2 per axis.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np

from services.mpc.config import MpcConfig
from services.mpc.costs import (
    BaseLinearization,
    Bounds,
    Weights,
    build_dense,
    build_sparse,
    cost_terms,
    estimate_pose_terms,
    input_correction,
    psd_curvature,
    reach_gate,
)
from services.mpc.errors import MpcError
from services.mpc.obstacles import Footprint, ObstacleMap
from services.planning import dynamics as dyn
from services.planning.horizon import EeHorizon, Horizon
from services.planning.irm_guide import IrmGuide
from services.planning.qp import ProxQpSolver, QpSolution, QpSolveError

# (T_world_ee (K, 4, 4), base_xy_yaw (K, 3), stamp_ns, dt_ns) -> IrmGuide; e.g. services.planning.irm_guide.BackendIrm
IrmSource = Callable[[np.ndarray, np.ndarray, int, int], IrmGuide]


@dataclass(frozen=True)
class BaseState:
    """The measured base at sim time `stamp_ns`: pose (m, m, rad) in the world and twist (m/s, rad/s):
    forward speed v, yaw rate ω and sideways speed vy (base frame y; what an omni base commands)."""

    stamp_ns: int
    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float = 0.0
    omega_radps: float = 0.0
    vy_mps: float = 0.0
    # (3, 3) the estimate's covariance over (x, y, yaw) [m², m·rad, rad²]; None: none (an exact estimate)
    pose_cov: np.ndarray | None = field(default=None, compare=False)

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.yaw_rad], dtype=np.float64)

    @property
    def twist(self) -> np.ndarray:
        return np.array([self.v_mps, self.omega_radps], dtype=np.float64)

    def finite(self) -> bool:
        return all(
            math.isfinite(v)
            for v in (self.x_m, self.y_m, self.yaw_rad, self.v_mps, self.omega_radps, self.vy_mps)
        )


@dataclass(frozen=True)
class BasePlan:
    """One tick's output: the command, the predicted trajectory and how it was obtained."""

    stamp_ns: int  # sim time of states[0] [ns]
    cmd: np.ndarray  # (nu,) to send now: (v m/s, ω rad/s), or (vx, vy m/s, ω rad/s) on an omni base
    states: np.ndarray  # (N+1, 3) predicted (x, y, yaw)
    inputs: np.ndarray  # (N, nu) planned inputs, as cmd
    refs: np.ndarray  # (N+1, 3) the IRM centroids used as x̂_k (the held pose under "hold")
    times_ns: np.ndarray  # (N+1,) sim time of each state [ns]
    status: str  # "solved" | "max_iter" | "primal_infeasible" | "dual_infeasible" | "failed" | "refused"
    reason: str = ""  # what was refused or why the QP failed; "" when solved
    fallback: tuple[str, ...] = ()  # "irm_refused:…", "last_map", "grid", "hold", "shifted_plan", "stop"
    cost_terms: dict[str, float] = field(default_factory=dict)
    iterations: int = 0
    timing_ms: dict[str, float] = field(default_factory=dict)  # "irm", "linearize", "qp", "tick"
    irm_backend: str = ""
    irm_score: np.ndarray | None = None  # (N+1,) modelled score along the nominal trajectory
    solution: QpSolution | None = None  # the QP and its solution (kept for recording a failed solve)

    @property
    def fallback_name(self) -> str:
        return "+".join(self.fallback)

    @property
    def cmd_twist(self) -> tuple[float, float, float]:
        """The command as (v m/s, vy m/s, ω rad/s), base frame; vy = 0 from the unicycle."""
        v, vy, w = _twists(self.cmd[None])[0]
        return float(v), float(vy), float(w)

    @property
    def input_twists(self) -> np.ndarray:
        """The planned inputs as (N, 3) (v, vy, ω) columns; vy = 0 from the unicycle."""
        return _twists(self.inputs)

    @property
    def ok(self) -> bool:
        return self.status == "solved"


def _twists(inputs: np.ndarray) -> np.ndarray:
    """(K, 3) (v, vy, ω) of base inputs (K, nu): nu = 2 is the unicycle's (v, ω), 3 the omni's (vx, vy, ω)."""
    inputs = np.asarray(inputs, dtype=np.float64)
    if inputs.shape[1] == 3:
        return inputs.copy()
    out = np.zeros((len(inputs), 3))
    out[:, 0], out[:, 2] = inputs[:, 0], inputs[:, 1]
    return out


@dataclass(frozen=True)
class IrmRequest:
    """What a tick needs from the IRM (`MpcCore.begin`): the EE poses and the nominal base poses at K
    times. `without_answer` is what the tick falls back to if none comes: "last_map", "fallback" (the
    in-process source) or "hold"."""

    state: BaseState  # the base the tick plans from (predicted to when its command takes effect)
    times_ns: np.ndarray  # (K,) sim times [ns], K = N + 1
    T_world_ee: np.ndarray  # (K, 4, 4) the EE reference at those times
    base_xy_yaw: np.ndarray  # (K, 3) the nominal base poses (x m, y m, yaw rad)
    without_answer: str


@dataclass(frozen=True)
class _Tick:
    """A tick between `begin` and `finish`: its linearization point."""

    request: IrmRequest
    u_prev: np.ndarray  # (nu,)
    u_bar: np.ndarray  # (N, nu) the nominal, clipped and moved off standstill
    x_bar: np.ndarray  # (N+1, 3)
    plan_index: int
    notes: tuple[str, ...]
    t0: float  # perf_counter at begin (the core's own time only is counted)
    begin_s: float


def irm_terms(
    guide: IrmGuide, x_bar: np.ndarray, curv: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The IRM's part of a tick's linearization at x̄ (K, 3): the guide's score moved to x̄ (K,)
    (`IrmGuide.recentred`), the reference x̂ (K, 3) (the centroids, their yaw unwrapped next to x̄'s), and
    φ (K,), ∇φ (K, 3) of `MpcCore._phi_model` with curvature W (K, 3, 3). Compiled (`_irm_terms_kernel`):
    their ~25 numpy calls on (K, 3) arrays cost ~20x the arithmetic."""
    args = (x_bar, guide.base_xy_yaw, guide.score, guide.grad, guide.centroid, curv)
    K = len(x_bar)
    if not all(isinstance(a, np.ndarray) and a.dtype == np.float64 and a.flags.c_contiguous for a in args) or (
        x_bar.shape, guide.base_xy_yaw.shape, guide.score.shape, guide.grad.shape, guide.centroid.shape, curv.shape
    ) != ((K, 3), (K, 3), (K,), (K, 3), (K, 3), (K, 3, 3)):  # fmt: skip
        score, _, _ = guide.recentred(x_bar)
        x_ref = guide.centroid.copy()
        x_ref[:, 2] = x_bar[:, 2] + dyn.wrap_angle(x_ref[:, 2] - x_bar[:, 2])
        return (score, x_ref, *MpcCore._phi_model(guide, x_bar, curv))
    return _irm_terms_kernel(*args)


@numba.njit(cache=True)
def _wrap(a):  # noqa: ANN001, ANN202 - numba: dynamics.wrap_angle of a float (Python's % is numpy's)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@numba.njit(cache=True)
def _irm_terms_kernel(x_bar, base, score, grad, centroid, curv):  # noqa: ANN001, ANN202 - numba
    """`irm_terms`'s numpy code, operation for operation: its einsums over 3 sum as numpy's do on
    contiguous (K, 3) rows, 0 + ((p0 + p2) + p1); np.clip keeps NaN and -0."""
    K = x_bar.shape[0]
    s_out, x_ref, phi, phi_grad = np.empty(K), np.empty((K, 3)), np.empty(K), np.empty((K, 3))
    for k in range(K):
        d0 = x_bar[k, 0] - base[k, 0]
        d1 = x_bar[k, 1] - base[k, 1]
        d2 = _wrap(x_bar[k, 2] - base[k, 2])
        g0, g1, g2 = grad[k, 0], grad[k, 1], grad[k, 2]
        e = 0.0 + ((g0 * d0 + g2 * d2) + g1 * d1)  # ∇s·d
        s = score[k] + e
        if s < 0.0:
            s = 0.0
        if s > 1.0:
            s = 1.0
        s_out[k] = s
        x_ref[k, 0], x_ref[k, 1] = centroid[k, 0], centroid[k, 1]
        x_ref[k, 2] = x_bar[k, 2] + _wrap(centroid[k, 2] - x_bar[k, 2])
        w0 = 0.0 + ((curv[k, 0, 0] * d0 + curv[k, 0, 2] * d2) + curv[k, 0, 1] * d1)  # W d
        w1 = 0.0 + ((curv[k, 1, 0] * d0 + curv[k, 1, 2] * d2) + curv[k, 1, 1] * d1)
        w2 = 0.0 + ((curv[k, 2, 0] * d0 + curv[k, 2, 2] * d2) + curv[k, 2, 1] * d1)
        q = 0.0 + ((d0 * w0 + d2 * w2) + d1 * w1)  # dᵀW d
        phi[k] = ((1.0 - score[k]) - e) + 0.5 * q
        phi_grad[k, 0], phi_grad[k, 1], phi_grad[k, 2] = w0 - g0, w1 - g1, w2 - g2
    return s_out, x_ref, phi, phi_grad


class MpcCore:
    """IRM-guided base MPC; see the module docstring. Pure and synchronous: drive it with `step()`."""

    def __init__(
        self,
        config: MpcConfig,
        base: object,
        robot_hash: str,
        obstacles: ObstacleMap | None = None,
        fallback_irm: IrmSource | None = None,
        cmd_delay_ns: int = 0,
        base_kind: str | None = None,
    ) -> None:
        """`base`: the robot's BaseSpec (sim.robot), giving limits the config leaves out and the footprint.
        `base_kind`: "skid_steer" | "diff_drive" (the unicycle) | "omni" (holonomic); None: `base.kind`.
        `fallback_irm`: the in-process IRM when the bus has no answer. `cmd_delay_ns`: sim time from a
        tick's state to its command taking effect (`begin` plans from the state predicted to then)."""
        if cmd_delay_ns < 0:
            raise MpcError(f"cmd_delay_ns must be >= 0, got {cmd_delay_ns}")
        self.config = config
        self.robot_hash = robot_hash
        self.fallback_irm = fallback_irm
        self.cmd_delay_ns = int(cmd_delay_ns)
        self.base_kind = base.kind if base_kind is None else base_kind
        self.model = dyn.base_model(self.base_kind)
        c, lim = config, config.limits
        N = c.horizon.n_steps
        self.dt_s = c.horizon.dt_s
        self.dt_ns = int(round(self.dt_s * 1e9))
        self.n_steps = N
        self._steps = np.arange(N)  # step indices k = 0..N-1
        self._step_ns = self.dt_ns * np.arange(N + 1, dtype=np.int64)  # k·dt [ns], k = 0..N
        self._step_ns.setflags(write=False)
        v_max = lim.v_max_mps if lim.v_max_mps is not None else base.v_max_mps
        v_min = lim.v_min_mps if lim.v_min_mps is not None else -v_max
        w_max = lim.omega_max_radps if lim.omega_max_radps is not None else base.omega_max_radps
        a_max = lim.a_max_mps2 if lim.a_max_mps2 is not None else base.a_max_mps2
        al_max = lim.alpha_max_radps2 if lim.alpha_max_radps2 is not None else base.alpha_max_radps2
        if not (v_min < v_max and w_max > 0 and a_max > 0 and al_max > 0):
            raise MpcError(
                f"limits need v_min < v_max and positive ω, a, α limits; got {v_min}, {v_max}, {w_max}, {a_max}, {al_max}"
            )
        if self.model.holonomic:  # the square inscribed in the disc of planar speeds (accelerations)
            s = 1.0 / math.sqrt(2.0)
            u_min, u_max = np.array([s * v_min, -s * v_max, -w_max]), np.array([s * v_max, s * v_max, w_max])
            rate = np.array([s * a_max, s * a_max, al_max])
        else:
            u_min, u_max = np.array([v_min, -w_max]), np.array([v_max, w_max])
            rate = np.array([a_max, al_max])
        self.bounds = Bounds(
            u_min=u_min,
            u_max=u_max,
            du_max=rate * self.dt_s,
            du0_max=rate * (c.horizon.command_period_s or self.dt_s),
        )
        w = c.weights
        q_yaw = w.q_yaw if c.irm.yaw_reference == "centroid" else 0.0
        q = np.array([w.q_xy, w.q_xy, q_yaw])
        self.weights = Weights(
            q,
            w.terminal_factor * q,
            self.model.per_input(w.r_v, w.r_vy, w.r_omega),
            self.model.per_input(w.s_v, w.s_vy, w.s_omega),
            w.w_irm,
            w.trust,
        )
        self._hold_weights = Weights(q, w.terminal_factor * q, self.weights.r, self.weights.s, 0.0, w.trust)
        self._curv = np.array([w.irm_curvature_xy, w.irm_curvature_xy, w.irm_curvature_yaw])
        # W_k of a guide without a Hessian (every answer over the bus): the same each tick, shared read-only
        self._curv_rows = psd_curvature(None, self._curv, N + 1)
        self._curv_rows.setflags(write=False)
        self.estimate = c.estimate
        if obstacles is None:
            obstacles = ObstacleMap.from_records(c.obstacles.map)
        self.obstacles = obstacles
        self.footprint = Footprint.cover(base.length_m, base.width_m, c.obstacles.footprint_circles)
        self.solver = ProxQpSolver(
            c.solver.eps_abs, c.solver.eps_rel, c.solver.max_iter, c.solver.eps_duality_gap
        )
        self.max_fallback_steps = (
            c.safety.max_fallback_steps if c.safety.max_fallback_steps is not None else N
        )
        self.reset()

    # ------------------------------------------------------------------------------------------ state

    def reset(self) -> None:
        """Forget the previous plan, the last IRM answer and the warm start."""
        self._plan: BasePlan | None = None  # last solved plan
        self._fallback_ticks = 0
        self._last_guide: IrmGuide | None = None
        self._last_stamp_ns: int | None = None
        self._last_pose: np.ndarray | None = None
        self._u_cmd: np.ndarray | None = None  # last command sent
        self._tick: _Tick | None = None  # begun, not finished
        self.solver.reset()

    @property
    def last_plan(self) -> BasePlan | None:
        return self._plan

    # ------------------------------------------------------------------------------------- helpers

    def _times(self, stamp_ns: int) -> np.ndarray:
        return stamp_ns + self._step_ns

    def _u_prev(self, state: BaseState) -> np.ndarray:
        u = (
            self._u_cmd
            if self._u_cmd is not None
            else self.model.input_from_twist(state.v_mps, state.vy_mps, state.omega_radps)
        )
        return np.clip(u, self.bounds.u_min, self.bounds.u_max)

    def _shifted_inputs(self, stamp_ns: int, u_prev: np.ndarray) -> tuple[np.ndarray, int]:
        """ū (N, nu): the last plan at times stamp + k·dt, and the index of now in it (N when none)."""
        if self._plan is None:
            return np.tile(u_prev, (self.n_steps, 1)), self.n_steps
        offset = int(math.floor((stamp_ns - self._plan.stamp_ns) / self.dt_ns + 1e-6))
        idx = np.clip(offset + self._steps, 0, self.n_steps - 1)
        return self._plan.inputs[idx], max(offset, 0)  # indexing by an array copies

    def nominal(self, state: BaseState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The linearization point for `state`: times (N+1,) [ns], ū (N, nu) and x̄ (N+1, 3). The service
        asks the IRM about x̄ (`begin` puts it in its `IrmRequest`; in-process callers of `step()` ask here)."""
        u_bar, _ = self._shifted_inputs(state.stamp_ns, self._u_prev(state))
        return self._times(state.stamp_ns), u_bar, self.model.rollout(state.pose, u_bar, self.dt_s)

    def _creep(self, u_bar: np.ndarray, x0: np.ndarray, T_ee: np.ndarray) -> np.ndarray:
        """Move the linearization point off standstill: steps with |v̄| < creep get v̄ = ±creep (toward the
        EE's end point along the heading). At v̄ = 0 the linearized unicycle has no yaw-to-position
        coupling (∂x⁺/∂yaw ∝ v̄), so the QP cannot see that turning lets it move: it stalls beside an
        obstacle or a reference off its heading. Any linearization point is valid for the QP. The omni
        base moves sideways without turning: its linearization at standstill sees every direction."""
        creep = self.config.solver.creep_mps
        slow = np.abs(u_bar[:, 0]) < creep
        if creep <= 0 or not slow.any() or self.model.holonomic:
            return u_bar
        ahead = float(np.dot(T_ee[-1, :2, 3] - x0[:2], [math.cos(x0[2]), math.sin(x0[2])]))
        out = u_bar.copy()
        out[slow, 0] = creep if ahead >= 0 else -creep
        return out

    @staticmethod
    def _phi_model(guide: IrmGuide, x_bar: np.ndarray, curv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """φ (K,) and ∇φ (K, 3) at x̄ of φ ≈ φ_g + ∇φ_gᵀd + ½ dᵀW d, d = x̄ − the guide's poses (yaw wrapped)."""
        d = x_bar - guide.base_xy_yaw
        d[:, 2] = dyn.wrap_angle(d[:, 2])
        Wd = np.einsum("kij,kj->ki", curv, d)
        phi = 1.0 - guide.score - np.einsum("ki,ki->k", guide.grad, d) + 0.5 * np.einsum("ki,ki->k", d, Wd)
        return phi, Wd - guide.grad

    def _estimate_r(self, x_bar: np.ndarray, T_ee: np.ndarray, u_bar: np.ndarray) -> np.ndarray | None:
        """The input cost (N, nu) of motion to the base estimate (config.EstimateConfig): w·dt²·(σ_v²,
        L_k²·σ_ω² + σ_icr²), L_k the EE reference's horizontal distance from x̄_k, or where larger the
        process noise's w·dt·c_k/(2·max(|ū_k|, floor)) (c_k: its EE error² per metre, per radian); None
        when inactive.
        On an omni base σ_v and the noise per metre are taken for the sideways speed as well."""
        e = self.estimate
        if not e.active:
            return None
        lever_m = np.hypot(T_ee[:-1, 0, 3] - x_bar[:-1, 0], T_ee[:-1, 1, 3] - x_bar[:-1, 1])  # (N,)
        scale = e.ee_error_weight * self.dt_s**2
        r = np.empty((self.n_steps, self.model.nu))
        r[:, :-1] = scale * e.speed_scale_std**2
        r[:, -1] = scale * (lever_m**2 * e.yaw_rate_scale_std**2 + e.icr_x_std_m**2)
        if e.noise_active:
            lever2 = lever_m**2
            c_move = e.long_var_m2_per_m + e.lat_var_m2_per_m + lever2 * e.yaw_var_rad2_per_m  # [m²/m]
            c_turn = lever2 * e.yaw_var_rad2_per_rad  # [m²/rad]
            speed = np.maximum(np.abs(u_bar[:, :-1]), e.noise_speed_floor_mps)
            rate = np.maximum(np.abs(u_bar[:, -1]), e.noise_yaw_rate_floor_radps)
            half = 0.5 * e.ee_error_weight * self.dt_s
            noise = np.empty_like(r)
            noise[:, :-1] = half * c_move[:, None] / speed
            noise[:, -1] = half * c_turn / rate
            r = np.maximum(r, noise)  # a floor under the slip's cost (config.EstimateConfig: why not the sum)
        return r

    def _estimate_pose(
        self, pose_cov: np.ndarray | None, T_ee: np.ndarray, x_bar: np.ndarray, score: np.ndarray
    ) -> dict:
        """The pose estimate's expected EE error² at steps 1..N (costs.estimate_pose_terms) as
        BaseLinearization fields, its weight at each step faded by the IRM's score there (`score` (N+1,)
        at x̄, costs.reach_gate), so it does not pull the base out of the well-reachable set; {} when the state
        has no covariance or the weight is 0."""
        e = self.estimate
        if pose_cov is None or e.pose_error_weight <= 0:
            return {}
        w = e.pose_error_weight * reach_gate(score[1:], e.pose_score_floor, e.pose_score_full)
        hess, grad, value = estimate_pose_terms(pose_cov, T_ee[1:, :2, 3], x_bar[1:, :2], w)
        return {"est_hess": hess, "est_grad": grad, "est_value": value}

    def _brake(self, u_prev: np.ndarray) -> np.ndarray:
        """Inputs (N, nu) that bring u_prev to zero within the rate limits."""
        out = np.empty((self.n_steps, self.model.nu))
        u = u_prev.copy()
        for k in range(self.n_steps):
            u = u - np.clip(u, -self.bounds.du_max, self.bounds.du_max)
            out[k] = u
        return out

    def _held(
        self, state: BaseState, status: str, reason: str, fallback: tuple[str, ...], t0: float
    ) -> BasePlan:
        u_prev = self._u_cmd if self._u_cmd is not None else np.zeros(self.model.nu)
        u_prev = np.where(np.isfinite(u_prev), u_prev, 0.0)
        inputs = self._brake(np.clip(u_prev, self.bounds.u_min, self.bounds.u_max))
        pose = (
            state.pose
            if state.finite()
            else (self._last_pose if self._last_pose is not None else np.zeros(3))
        )
        states = self.model.rollout(pose, inputs, self.dt_s)
        stamp = int(state.stamp_ns) if state.finite() else int(self._last_stamp_ns or 0)
        self._u_cmd = inputs[0].copy()
        return BasePlan(
            stamp_ns=stamp,
            cmd=inputs[0].copy(),
            states=states,
            inputs=inputs,
            refs=np.tile(pose, (self.n_steps + 1, 1)),
            times_ns=self._times(stamp),
            status=status,
            reason=reason,
            fallback=fallback,
            timing_ms={"irm": 0.0, "linearize": 0.0, "qp": 0.0, "tick": 1e3 * (time.perf_counter() - t0)},
        )

    def irm_fallback_at(self, stamp_ns: int) -> str:
        """What a tick at `stamp_ns` without an IRM answer would use: "last_map", "fallback" (the in-process
        backend) or "hold"."""
        last = self._last_guide
        if last is not None and (stamp_ns - last.stamp_ns) <= self.config.irm.max_age_s * 1e9:
            return "last_map"
        return "fallback" if self.fallback_irm is not None else "hold"

    def _check_guide(self, guide: object, stamp_ns: int) -> str | None:
        if not isinstance(guide, IrmGuide):
            return f"type:{type(guide).__name__}"
        if guide.robot_hash and guide.robot_hash != self.robot_hash:
            return f"wrong_robot:{guide.robot_hash}"
        why = guide.problem(guide.n_steps if guide.n_steps >= 1 else self.n_steps + 1)
        if why is not None:
            return why.split(":")[0]
        if guide.n_steps < 1:
            return "shape"
        if abs(stamp_ns - guide.stamp_ns) > self.config.irm.max_age_s * 1e9:
            return "stale"
        return None

    def _resolve_irm(
        self, irm: IrmGuide | IrmSource | None, T_ee: np.ndarray, x_bar: np.ndarray, stamp_ns: int
    ) -> tuple[IrmGuide | None, list[str]]:
        notes: list[str] = []
        guide = None
        if irm is not None and not isinstance(irm, IrmGuide) and callable(irm):
            try:
                guide = irm(T_ee, x_bar, stamp_ns, self.dt_ns)
            except Exception as exc:  # a backend's failure is a missing answer, named, never a crash
                notes.append(f"irm_refused:error:{type(exc).__name__}")
        else:
            guide = irm
        if guide is not None:
            why = self._check_guide(guide, stamp_ns)
            if why is None:
                self._last_guide = guide
                return guide.at_time(stamp_ns, self.n_steps + 1), notes
            notes.append(f"irm_refused:{why}")
        last = self._last_guide
        if last is not None and (stamp_ns - last.stamp_ns) <= self.config.irm.max_age_s * 1e9:
            return last.at_time(stamp_ns, self.n_steps + 1), [*notes, "last_map"]
        if self.fallback_irm is not None:
            try:
                g = self.fallback_irm(T_ee, x_bar, stamp_ns, self.dt_ns)
                why = self._check_guide(g, stamp_ns)
            except Exception as exc:
                g, why = None, f"error:{type(exc).__name__}"
            if why is None:
                return g.at_time(stamp_ns, self.n_steps + 1), [*notes, g.backend or "grid"]
            notes.append(f"fallback_irm_refused:{why}")
        return None, [*notes, "hold"]

    def _obstacle_terms(self, x_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.obstacles.empty:
            return np.zeros((0, 0)), np.zeros((0, 0, 3)), np.zeros((0, 0), dtype=bool)
        P, J = self.footprint.centres(x_bar[1:])  # (N, m, 2), (N, m, 2, 3)
        d, grad = self.obstacles.signed_distance(P.reshape(-1, 2))
        N, m = P.shape[:2]
        slack = d.reshape(N, m) - self.footprint.radius_m - self.config.obstacles.margin_m
        jac = np.einsum("kia,kiab->kib", grad.reshape(N, m, 2), J)
        return slack, jac, slack < self.config.obstacles.activation_m

    def clearance_m(self, poses: np.ndarray) -> np.ndarray:
        """Signed distance (K,) from the footprint (its covering circles) of each pose to the nearest obstacle."""
        P, _ = self.footprint.centres(poses)
        d, _ = self.obstacles.signed_distance(P.reshape(-1, 2))
        return d.reshape(P.shape[:2]).min(axis=1) - self.footprint.radius_m

    # ---------------------------------------------------------------------------------------- tick

    def predicted(self, measured: BaseState) -> BaseState:
        """The base when this tick's command takes effect: `measured` rolled forward by `cmd_delay_ns`
        under the last command (the one the base applies until then; zero before the first)."""
        if self.cmd_delay_ns == 0 or not measured.finite():
            return measured
        u = self._u_cmd if self._u_cmd is not None else np.zeros(self.model.nu)
        x = self.model.step(measured.pose, u, self.cmd_delay_ns * 1e-9)
        v, vy, omega = self.model.twist_from_input(u)
        return BaseState(
            measured.stamp_ns + self.cmd_delay_ns,
            float(x[0]),
            float(x[1]),
            float(x[2]),
            v,
            omega,
            vy,
            measured.pose_cov,
        )

    def begin(self, measured: BaseState, horizon: Horizon | None, now_ns: int) -> IrmRequest | BasePlan:
        """Start the tick of `measured` (with the EE horizon of its tick, None when there is none, and the
        latest sim time seen): what to ask the IRM, or the refusal plan (the tick is then over)."""
        t0 = time.perf_counter()
        state = self.predicted(measured)
        if horizon is None:
            notes: tuple[str, ...] = ("no_ee_horizon",)
            ee = EeHorizon(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)))
        else:
            notes = ()
            ee = horizon.extended(state.stamp_ns + self.dt_ns * self.n_steps, self.dt_ns)
        if measured.finite() and now_ns - measured.stamp_ns > self.config.safety.state_timeout_s * 1e9:
            return self._held(state, "refused", "stale_state", (*notes, "hold"), t0)
        return self._begin(state, ee, now_ns, notes, t0)

    def finish(self, answer: IrmGuide | IrmSource | None, missing: str = "") -> BasePlan:
        """Finish the begun tick with the IRM's answer (a guide, or a callable that computes one for the
        linearization poses), or None and `missing`, why there is none ("irm_timeout", ...)."""
        if self._tick is None:
            raise MpcError("finish() without a begun tick: call begin() first (a refusal ends the tick)")
        tick, self._tick = self._tick, None
        notes = (*tick.notes, missing) if missing else tick.notes
        return self._solve(tick, answer, notes)

    def tick(
        self,
        measured: BaseState,
        horizon: Horizon | None,
        now_ns: int,
        ask: Callable[[IrmRequest], tuple[IrmGuide | IrmSource | None, str]],
    ) -> BasePlan:
        """One whole tick of `measured` (see `begin`): `ask(request)` gives the IRM's answer to the request,
        or None and why there is none; a refused state or horizon never asks."""
        start = self.begin(measured, horizon, now_ns)
        if not isinstance(start, IrmRequest):
            return start  # refused
        answer, missing = ask(start)
        return self.finish(answer, missing)

    def step(
        self,
        state: BaseState,
        ee: EeHorizon,
        irm: IrmGuide | IrmSource | None = None,
        now_ns: int | None = None,
    ) -> BasePlan:
        """One tick from `state` as it is (no prediction) and an extended EE horizon; see the module
        docstring. `now_ns`: the latest sim time the caller has seen (a state older than it by more than
        the timeout is stale); default the state's own stamp."""
        t0 = time.perf_counter()
        start = self._begin(state, ee, state.stamp_ns if now_ns is None else now_ns, (), t0)
        if isinstance(start, BasePlan):
            return start
        return self.finish(irm)

    def _begin(
        self, state: BaseState, ee: EeHorizon, now_ns: int, notes: tuple[str, ...], t0: float
    ) -> IrmRequest | BasePlan:
        self._tick = None
        if not state.finite():
            return self._held(state, "refused", "bad_state", (*notes, "hold"), t0)
        timeout_ns = self.config.safety.state_timeout_s * 1e9
        if now_ns - state.stamp_ns > timeout_ns or (
            self._last_stamp_ns is not None and state.stamp_ns < self._last_stamp_ns
        ):
            return self._held(state, "refused", "stale_state", (*notes, "hold"), t0)
        why = ee.problem()
        if why is not None:
            return self._held(state, "refused", f"bad_ee_horizon:{why}", (*notes, "hold"), t0)
        self._last_stamp_ns, self._last_pose = int(state.stamp_ns), state.pose

        # the nominal the IRM is asked about: the shifted plan as it is, rolled out
        stamp = int(state.stamp_ns)
        times = self._times(stamp)
        u_prev = self._u_prev(state)
        u_shift, plan_index = self._shifted_inputs(stamp, u_prev)
        T_ee = ee.at(times)
        request = IrmRequest(
            state,
            times,
            T_ee,
            self.model.rollout(state.pose, u_shift, self.dt_s),
            self.irm_fallback_at(stamp),
        )
        # the linearization point: within the limits and off standstill
        u_bar = np.clip(u_shift, self.bounds.u_min, self.bounds.u_max)
        u_bar = self._creep(u_bar, state.pose, T_ee)
        x_bar = self.model.rollout(state.pose, u_bar, self.dt_s)
        self._tick = _Tick(request, u_prev, u_bar, x_bar, plan_index, notes, t0, time.perf_counter() - t0)
        return request

    def _solve(self, tick: _Tick, irm: IrmGuide | IrmSource | None, notes: tuple[str, ...]) -> BasePlan:
        t_lin0 = time.perf_counter()
        req, u_prev, u_bar, x_bar, plan_index = (
            tick.request,
            tick.u_prev,
            tick.u_bar,
            tick.x_bar,
            tick.plan_index,
        )
        stamp, times, T_ee, x0 = int(req.state.stamp_ns), req.times_ns, req.T_world_ee, req.state.pose

        # the IRM
        guide, irm_notes = self._resolve_irm(irm, T_ee, x_bar, stamp)
        fallback = [*notes, *irm_notes]
        t_irm = time.perf_counter()

        K = self.n_steps + 1
        if guide is not None:
            curv = self._curv_rows if guide.hess is None else psd_curvature(guide.hess, self._curv, K)
            # φ's quadratic model is centred where the IRM was asked (the guide's poses), whatever x̄ is:
            # centred at a crept x̄ (_creep) its curvature pulled a standing base along the creep
            score, x_ref, phi, phi_grad = irm_terms(guide, x_bar, curv)
            weights, backend = self.weights, guide.backend
        else:
            score = None
            x_ref = np.tile(x0, (K, 1))
            phi, phi_grad, curv = np.zeros(K), np.zeros((K, 3)), np.zeros((K, 3, 3))
            weights, backend = self._hold_weights, ""
        r_est = self._estimate_r(x_bar, T_ee, u_bar)
        if r_est is not None:  # only with an uncertain estimate: the exact one keeps its QP bit for bit
            weights = dataclasses.replace(weights, r_estimate=r_est)
        A, B = self.model.jacobians(x_bar[:-1], u_bar, self.dt_s)
        slack, jac, active = self._obstacle_terms(x_bar)
        est = self._estimate_pose(req.state.pose_cov, T_ee, x_bar, score) if guide is not None else {}
        lin = BaseLinearization(
            x0=x0, u_prev=u_prev, u_bar=u_bar, x_bar=x_bar, A=A, B=B, x_ref=x_ref,
            phi=phi, phi_grad=phi_grad, phi_curv=curv, obs_slack=slack, obs_jac=jac, obs_active=active, **est,
        )  # fmt: skip
        build = build_sparse if self.config.use_sparse else build_dense
        problem = build(lin, weights, self.bounds)
        t_qp0 = time.perf_counter()
        try:
            sol = self.solver.solve(problem)
        except QpSolveError as exc:  # followed by the fallbacks below, the solution kept for the recording
            sol = exc.solution
        t_qp1 = time.perf_counter()
        timing = {
            "irm": 1e3 * (t_irm - t_lin0),
            "linearize": 1e3 * (tick.begin_s + (t_qp0 - t_irm)),
            "qp": 1e3 * (t_qp1 - t_qp0),
        }
        if sol.found:
            du = input_correction(problem, sol.x, self.n_steps)
            inputs = np.clip(u_bar + du, self.bounds.u_min, self.bounds.u_max)
            plan = BasePlan(
                stamp_ns=stamp,
                cmd=inputs[0].copy(),
                states=self.model.rollout(x0, inputs, self.dt_s),
                inputs=inputs,
                refs=x_ref,
                times_ns=times,
                status="solved",
                fallback=tuple(fallback),
                cost_terms=cost_terms(lin, weights, du),
                iterations=sol.iterations,
                timing_ms=timing,
                irm_backend=backend,
                irm_score=score,
                solution=sol,
            )
            self._plan, self._fallback_ticks = plan, 0
        else:
            self._fallback_ticks += 1
            if (
                self._plan is not None
                and plan_index < self.n_steps
                and self._fallback_ticks <= self.max_fallback_steps
            ):
                inputs, extra = u_bar, "shifted_plan"
            else:
                inputs, extra = self._brake(u_prev), "stop"
            plan = BasePlan(
                stamp_ns=stamp,
                cmd=inputs[0].copy(),
                states=self.model.rollout(x0, inputs, self.dt_s),
                inputs=inputs,
                refs=x_ref,
                times_ns=times,
                status=sol.status,
                reason=f"qp {sol.status} after {sol.iterations} iterations",
                fallback=(*fallback, extra),
                iterations=sol.iterations,
                timing_ms=timing,
                irm_backend=backend,
                irm_score=score,
                solution=sol,
            )
        self._u_cmd = plan.cmd.copy()
        plan.timing_ms["tick"] = 1e3 * (tick.begin_s + time.perf_counter() - t_lin0)
        return plan
