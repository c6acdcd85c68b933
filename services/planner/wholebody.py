"""`wholebody`: the paper's baseline, a whole-body kinematic MPC after OCS2's mobile-manipulator example.

The model (`wholebody_model.py`) is OCS2's wheel-based mobile manipulator: state (x, y, yaw, q_1..n),
input (v, ω, q̇_1..n), a unicycle base carrying the robot's arm of n joints (7 on the Panda, 6 on the UR5).
The cost is OCS2's, term for term (ocs2_robotic_examples/ocs2_mobile_manipulator,
`MobileManipulatorInterface.cpp` and `config/*/task.info`):

    J = Σ_{k=0}^{N-1} dt [½ μ_p ‖p_ee,k − p_ref,k‖² + ½ μ_o ‖e_rot,k‖² + ½ u_kᵀ R u_k]
        + ½ μ_p,f ‖p_ee,N − p_ref,N‖² + ½ μ_o,f ‖e_rot,N‖²

(`QuadraticPenalty(μ)` is ½ μ h²; `QuadraticInputCost` is ½ uᵀRu; the `finalEndEffector` term is not
scaled by dt). Weights (task.info, `endEffector`/`finalEndEffector` and `inputCost.R`): μ_p = 10,
μ_o = 5, R = 1e-2 · diag(5, 5 | 1 × n) for (v, ω | q̇) (`r_arm`: one weight per joint of the robot; left
out, 0.01 each). Constraints, hard in the QP: joint position limits (URDF, less a margin), joint velocity
limits (URDF; on the Panda OCS2's 2.175 / 2.61 rad/s are the same numbers), base |v| ≤ v_max and
|ω| ≤ ω_max (the Scout's, `BaseSpec`) and per-step changes of v and ω bounded by the base's acceleration
limits (the same as the base MPC's). Where this departs from OCS2 it says so in `WEIGHT_CHANGES`
(weights) and `FORMULATION_CHANGES` (everything else).

Solver: sequential quadratic programming as a real-time iteration (RTI). Each tick takes the previous
input plan shifted to the current time as the nominal, rolls the model out from the measured state,
linearizes the EE pose error through the base transform (EE in world = T_world_base(x, y, yaw) ·
T_base_armbase · fk(q)) and the unicycle along it (Gauss-Newton), and solves one QP in the stacked
inputs U = (u_0, …, u_{N-1}) (condensed: the states are functions of U) with ProxSuite, warm-started from
the shifted previous primal and dual solution. `build_qp` makes the QP as a value (`QpProblem`), `solve`
solves it; a failed solve returns a plan whose status says why, with the problem attached, and a safe
command (the base decelerates at its limits, the joints hold).

The base model follows the robot's base kind (`WholeBodyConfig.base_kind`, None: `robot.base.kind`): the
unicycle (v, ω) for skid-steer and diff-drive bases, OCS2's wheel-based model; the holonomic (vx, vy, ω)
for an omni base, with vy weighted by `r_base_vy` and its speed and acceleration limits (BaseSpec: in any
direction) kept as the inscribed square, |vx|, |vy| ≤ v_max/√2 and a_max/√2 per step, as the base MPC's.

Output and how the arm uses it: per tick, the base command (v, ω) for now and the planned joint
trajectory (q over the horizon and q̇). The base command goes to the base as every planner's does. The arm
is NOT driven by the joint plan directly: every planner shares the same task-space arm controller, which
tracks the EE reference trajectory itself; for this planner the controller takes `q_plan` as its
null-space posture target (the joint configuration the whole-body optimum wants the redundancy to sit
in). So the comparison between planners is a comparison of base motions (and, here, of the posture the
arm is steered to), with one arm controller for all.
"""

from __future__ import annotations

import math
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from services.planner.errors import PlannerError
from services.planner.wholebody_model import (
    WholeBodyKinematics,
    base_inputs,
    rollout,
    state_sensitivity,
)
from services.planning.errors import PlanningError
from services.planning.qp import ProxQpSolver, QpProblem, QpSolution, QpSolveError, WarmStart, WarmStartMode
from sim.robot import Robot, load_robot

OCS2_SOURCE = (
    "leggedrobotics/ocs2, ocs2_robotic_examples/ocs2_mobile_manipulator/config/franka/task.info (the same "
    "values in config/mabi_mobile/task.info, a wheel-based example): endEffector and finalEndEffector "
    "{muPosition 10.0, muOrientation 5.0}; inputCost.R: base wheelBasedMobileManipulator scaling 1e-2 x "
    "(5.0, 5.0), arm scaling 1e-2 x 1.0 per joint; mpc.timeHorizon 1.0 s. Penalty forms from "
    "src/MobileManipulatorInterface.cpp (QuadraticPenalty per EE error component) and ocs2_core "
    "QuadraticPenalty.h (1/2 mu h^2)"
)

OCS2_WEIGHTS: dict[str, Any] = {
    "mu_position": 10.0,
    "mu_orientation": 5.0,
    "final_mu_position": 10.0,
    "final_mu_orientation": 5.0,
    "r_base": (0.05, 0.05),
    "r_arm": 0.01,  # per joint: OCS2's arm scaling 1e-2 x 1.0 for each joint, whatever the joint count
}

# Every weight that differs from OCS2's task.info, as (name, OCS2 value, ours, why). Empty: none changed.
WEIGHT_CHANGES: tuple[tuple[str, Any, Any, str], ...] = ()

# Departures from OCS2's formulation that are not weights, for the report.
FORMULATION_CHANGES: tuple[str, ...] = (
    "limits are hard QP constraints; OCS2 uses relaxed log-barrier soft constraints (mu 0.01, delta 1e-3)",
    "base velocity limits are the Scout's (BaseSpec: |v| <= 1.5 m/s, |omega| <= 1.0 rad/s); OCS2's "
    "wheel-based example uses 0.1 m/s and 0.3 rad/s",
    "base acceleration limits (BaseSpec: 1.0 m/s^2, 2.0 rad/s^2) bound per-step changes of v and omega, "
    "as in the base MPC; OCS2 has none",
    "joint position limits are active (URDF limits less a margin); OCS2's franka task has them off",
    "discrete horizon (N steps of dt, zero-order hold) solved by one SQP/QP per tick (RTI) with ProxSuite; "
    "OCS2 runs SLQ (DDP) on the continuous problem",
    "the orientation error's quaternion is taken with w >= 0, so q and -q give one error",
)

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parents[2] / "deploy" / "wholebody.toml"


@dataclass(frozen=True)
class WholeBodyConfig:
    """Settings of the wholebody MPC. Limits left as None come from the robot description (`BaseSpec`)."""

    horizon_steps: int = 10  # N
    dt_s: float = 0.1  # step of the horizon [s]; N · dt = 1 s, OCS2's timeHorizon
    mu_position: float = OCS2_WEIGHTS["mu_position"]  # [1/m²] stage EE position weight
    mu_orientation: float = OCS2_WEIGHTS["mu_orientation"]  # stage EE orientation (quaternion distance)
    final_mu_position: float = OCS2_WEIGHTS["final_mu_position"]
    final_mu_orientation: float = OCS2_WEIGHTS["final_mu_orientation"]
    r_base: tuple[float, float] = OCS2_WEIGHTS["r_base"]  # input weights on (v [m/s], ω [rad/s])
    r_arm: tuple[float, ...] | None = None  # input weights on q̇ [rad/s], one per joint; None: 0.01 each
    r_base_vy: float = OCS2_WEIGHTS["r_base"][0]  # on an omni base's vy [m/s] (as on v; OCS2 has no vy)
    base_kind: str | None = None  # "skid_steer" | "diff_drive" (unicycle) | "omni"; None: the robot's
    v_max_mps: float | None = None
    omega_max_radps: float | None = None
    a_max_mps2: float | None = None
    alpha_max_radps2: float | None = None
    qd_limit_scale: float = 1.0  # fraction of the URDF joint velocity limits the plan may use
    joint_limit_margin_rad: float = 0.05  # kept away from each URDF joint position limit [rad]
    sqp_iterations: int = 1  # QPs per tick; 1 is the real-time iteration
    eps_abs: float = 1e-6  # ProxSuite absolute tolerance on the primal and dual residuals
    eps_duality_gap: float = 1e-5  # ProxSuite duality-gap tolerance (absolute, cost units)
    max_qp_iterations: int = 1000

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon_steps, int) and self.horizon_steps >= 1):
            raise PlannerError(f"horizon_steps must be an integer >= 1, got {self.horizon_steps!r}")
        if not self.dt_s > 0:
            raise PlannerError(f"dt_s must be > 0 s, got {self.dt_s!r}")
        for name in ("mu_position", "mu_orientation", "final_mu_position", "final_mu_orientation"):
            if not getattr(self, name) >= 0:
                raise PlannerError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        object.__setattr__(self, "r_base", tuple(float(r) for r in self.r_base))
        if len(self.r_base) != 2:
            raise PlannerError(f"r_base needs 2 weights (v, ω), got {self.r_base}")
        if self.r_arm is not None:  # its length is checked against the robot's joints (`arm_weights`)
            object.__setattr__(self, "r_arm", tuple(float(r) for r in self.r_arm))
            if not self.r_arm:
                raise PlannerError(
                    "r_arm needs one weight per arm joint, got none; leave it out for 0.01 each"
                )
        if not all(r > 0 for r in (*self.r_base, *(self.r_arm or ()), self.r_base_vy)):
            raise PlannerError(
                "every input weight in r_base, r_base_vy and r_arm must be > 0 (the QP needs H > 0)"
            )
        if self.base_kind is not None:
            try:
                base_inputs(self.base_kind)
            except PlanningError as exc:
                raise PlannerError(f"wholebody base_kind: {exc}") from None
        for name in ("v_max_mps", "omega_max_radps", "a_max_mps2", "alpha_max_radps2"):
            val = getattr(self, name)
            if val is not None and not val > 0:
                raise PlannerError(f"{name} must be > 0 or left out (robot's BaseSpec), got {val!r}")
        if not 0 < self.qd_limit_scale <= 1:
            raise PlannerError(f"qd_limit_scale must be in (0, 1], got {self.qd_limit_scale!r}")
        if not self.joint_limit_margin_rad >= 0:
            raise PlannerError(f"joint_limit_margin_rad must be >= 0, got {self.joint_limit_margin_rad!r}")
        if not (isinstance(self.sqp_iterations, int) and self.sqp_iterations >= 1):
            raise PlannerError(f"sqp_iterations must be an integer >= 1, got {self.sqp_iterations!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> WholeBodyConfig:
        """A config from a flat mapping of field names to values; unknown keys are refused."""
        valid = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise PlannerError(f"unknown wholebody settings {unknown}; valid: {', '.join(valid)}")
        cleaned = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return cls(**cleaned)

    @classmethod
    def from_toml(cls, path: str | Path = DEFAULT_CONFIG_PATH) -> WholeBodyConfig:
        """Load the `[wholebody]` table of a TOML file (default: deploy/wholebody.toml)."""
        p = Path(path)
        if not p.is_file():
            raise PlannerError(f"wholebody config {p} not found")
        data = tomllib.loads(p.read_text())
        if "wholebody" not in data:
            raise PlannerError(f"{p} has no [wholebody] table; tables found: {sorted(data)}")
        return cls.from_dict(data["wholebody"])


@dataclass(frozen=True)
class WholeBodyLimits:
    """Box and rate limits of the stacked QP, resolved from the config and the robot."""

    u_lower: np.ndarray  # (nu,) lower input bounds (v m/s, ω rad/s, q̇ rad/s); omni: (vx, vy, ω, q̇)
    u_upper: np.ndarray  # (nu,)
    q_lower: np.ndarray  # (n,) joint position bounds the plan keeps [rad], margins applied
    q_upper: np.ndarray  # (n,)
    dvw_max: np.ndarray  # (n_base,) largest change of the base inputs over one step: (a_max, α_max) · dt

    @classmethod
    def resolve(cls, config: WholeBodyConfig, robot: Robot, n_base: int = 2) -> WholeBodyLimits:
        """The limits of a base with `n_base` inputs (2: unicycle; 3: omni, planar limits as the square
        inscribed in their disc)."""
        b = robot.base
        v_max = config.v_max_mps if config.v_max_mps is not None else b.v_max_mps
        w_max = config.omega_max_radps if config.omega_max_radps is not None else b.omega_max_radps
        a_max = config.a_max_mps2 if config.a_max_mps2 is not None else b.a_max_mps2
        al_max = config.alpha_max_radps2 if config.alpha_max_radps2 is not None else b.alpha_max_radps2
        if n_base == 3:
            s = 1.0 / np.sqrt(2.0)
            base_upper, base_rate = [s * v_max, s * v_max, w_max], [s * a_max, s * a_max, al_max]
        else:
            base_upper, base_rate = [v_max, w_max], [a_max, al_max]
        u_upper = np.concatenate((base_upper, config.qd_limit_scale * robot.qd_max))
        margin = config.joint_limit_margin_rad
        q_lower, q_upper = robot.q_lower + margin, robot.q_upper - margin
        if np.any(q_lower >= q_upper):
            raise PlannerError(f"joint_limit_margin_rad {margin} closes a joint's range; it must be smaller")
        return cls(
            u_lower=-u_upper,
            u_upper=u_upper,
            q_lower=q_lower,
            q_upper=q_upper,
            dvw_max=np.array(base_rate) * config.dt_s,
        )


EeReference = Callable[[float], np.ndarray] | np.ndarray


@dataclass(frozen=True)
class WholeBodyLinearization:
    """The nominal trajectory a QP was built around, and the EE error model along it."""

    inputs: np.ndarray  # (N, nu) nominal inputs Ū (nu = n_base + n)
    base: np.ndarray  # (N+1, 3) nominal base rollout, row 0 measured
    q: np.ndarray  # (N+1, n) nominal joint rollout, row 0 measured
    ee_error: np.ndarray  # (N+1, 6) EE errors along the nominal (position m, quaternion distance)
    ee_error_jac: np.ndarray  # (N, 6, nu·N) ∂e_{k+1}/∂U through the condensed rollout

    @property
    def n_base(self) -> int:
        """Base inputs per step: 2 (v, ω) or 3 (vx, vy, ω)."""
        return self.inputs.shape[1] - self.q.shape[1]


@dataclass(frozen=True)
class WholeBodyPlan:
    """One tick's answer. Times: t_plan_s[k] = t_s + (k+1)·dt is when base_plan[k] and q_plan[k] hold."""

    v: float  # base forward velocity command for now [m/s]
    omega: float  # base yaw-rate command for now [rad/s]
    q_plan: np.ndarray  # (N, n) planned joint angles at t_plan_s [rad]: the arm's null-space posture target
    qd_plan: np.ndarray  # (N, n) planned joint velocities on [t_s + k dt, t_s + (k+1) dt) [rad/s]
    base_plan: np.ndarray  # (N, 3) planned base poses (x m, y m, yaw rad) at t_plan_s
    t_plan_s: np.ndarray  # (N,)
    status: str  # "solved", or why not (the QP solver's status; see `problem`)
    solve_ms: float  # QP solver wall time of this tick, all SQP iterations [ms]
    tick_ms: float  # whole step: shift, rollout, linearization, QP, evaluation [ms]
    cost_terms: dict[str, float]  # the plan's nonlinear cost by term (see `evaluate_cost`)
    ee_position_error_m: float  # ‖p_ee − p_ref‖ now, at the measured state [m]
    problem: QpProblem | None = None  # the last QP of the tick
    solution: QpSolution | None = None
    linearization: WholeBodyLinearization | None = field(default=None, repr=False)
    vy: float = 0.0  # base sideways speed command for now (base frame y) [m/s]: an omni base's; 0 otherwise

    @property
    def ok(self) -> bool:
        return self.status == "solved"


def stage_weights(config: WholeBodyConfig) -> np.ndarray:
    """Per-step weights (N+1, 6) on the EE error e_k: dt·μ for k < N, the final μ at k = N (OCS2's form)."""
    n = config.horizon_steps
    w = np.empty((n + 1, 6))
    w[:n, :3] = config.dt_s * config.mu_position
    w[:n, 3:] = config.dt_s * config.mu_orientation
    w[n, :3] = config.final_mu_position
    w[n, 3:] = config.final_mu_orientation
    return w


def arm_weights(config: WholeBodyConfig, robot: Robot) -> tuple[float, ...]:
    """The weights on q̇, one per joint of `robot`: the config's r_arm, or OCS2's 0.01 for each joint.

    PlannerError when r_arm has another length than the robot has joints."""
    n = robot.n_joints
    if config.r_arm is None:
        return (OCS2_WEIGHTS["r_arm"],) * n
    if len(config.r_arm) != n:
        raise PlannerError(
            f"wholebody r_arm has {len(config.r_arm)} weights {list(config.r_arm)}, but robot {robot.name!r} "
            f"has {n} arm joints ({', '.join(robot.arm_joint_names)}): give r_arm {n} weights, one per joint, "
            f"or leave it out for {OCS2_WEIGHTS['r_arm']} each"
        )
    return config.r_arm


def input_weights(config: WholeBodyConfig, robot: Robot, n_base: int = 2) -> np.ndarray:
    """Diagonal of R (nu,): (v, ω, q̇ × n), or (vx, vy, ω, q̇ × n) on an omni base (n_base = 3)."""
    r_arm = arm_weights(config, robot)
    if n_base == 3:
        return np.array([config.r_base[0], config.r_base_vy, config.r_base[1], *r_arm])
    return np.array([*config.r_base, *r_arm])


def reference_poses(ee_reference: EeReference, t_s: float, n_steps: int, dt_s: float) -> np.ndarray:
    """The EE reference T_world_ee (N+1, 4, 4) at t_s + k·dt, k = 0..N, from a callable or an array."""
    if callable(ee_reference):
        refs = np.stack(
            [np.asarray(ee_reference(t_s + k * dt_s), dtype=np.float64) for k in range(n_steps + 1)]
        )
    else:
        refs = np.asarray(ee_reference, dtype=np.float64)
    if refs.shape != (n_steps + 1, 4, 4):
        raise PlannerError(
            f"ee_reference must give (N+1, 4, 4) = ({n_steps + 1}, 4, 4) poses T_world_ee at t_s + k dt, "
            f"k = 0..N (a callable t -> (4, 4) or an array); got {refs.shape}"
        )
    if not np.all(np.isfinite(refs)):
        raise PlannerError("ee_reference poses must be finite")
    return refs


def linearize(
    kin: WholeBodyKinematics,
    base0: np.ndarray,
    q0: np.ndarray,
    refs: np.ndarray,
    inputs: np.ndarray,
    dt_s: float,
) -> WholeBodyLinearization:
    """Roll the nominal inputs (N, n_base + n) out from (base0, q0 (n,)) and linearize the EE errors along
    it."""
    n, nu = inputs.shape
    nb = nu - len(q0)
    base, q = rollout(base0, q0, inputs, dt_s, nb)
    S = state_sensitivity(base, inputs, dt_s, nb).reshape(n, kin.nx, n * nu)  # (N, 3 + n, nu·N)
    errors = np.empty((n + 1, 6))
    errors[0] = kin.ee_error(base[0], q[0], refs[0])
    E = np.empty((n, 6, kin.nx))
    for k in range(n):
        errors[k + 1], E[k] = kin.ee_error_jacobian(base[k + 1], q[k + 1], refs[k + 1])
    ES = np.einsum("kab,kbj->kaj", E, S)  # (N, 6, nu·N)
    return WholeBodyLinearization(inputs=inputs, base=base, q=q, ee_error=errors, ee_error_jac=ES)


def constraint_matrix(n_steps: int, dt_s: float, n_joints: int, n_base: int = 2) -> np.ndarray:
    """C (nu·N, nu·N): per step k, rows (each base input's change from step k−1, e.g. v_k − v_{k−1},
    ω_k − ω_{k−1}; then q_{k+1} − q_0 = dt Σ_{j≤k} q̇_j)."""
    n, nb = n_steps, n_base
    nu = nb + n_joints
    C = np.zeros((n, nu, n, nu))
    for k in range(n):
        for i in range(nb):
            C[k, i, k, i] = 1.0
            if k > 0:
                C[k, i, k - 1, i] = -1.0
        for j in range(k + 1):
            C[k, nb:, j, nb:] = dt_s * np.eye(n_joints)
    return C.reshape(n * nu, n * nu)


def build_qp(
    lin: WholeBodyLinearization,
    weights: np.ndarray,
    r_diag: np.ndarray,
    limits: WholeBodyLimits,
    C: np.ndarray,
    v_omega_prev: np.ndarray,
    dt_s: float,
) -> QpProblem:
    """The Gauss-Newton QP in the stacked inputs U (nu·N,) around `lin` (pure).

    EE errors e_{k+1}(U) ≈ ē_{k+1} + ES_k (U − Ū); cost ½ Σ_k e_kᵀ W_k e_k + ½ dt Σ_k u_kᵀ R u_k, so
    H = Σ_k ES_kᵀ W_k ES_k + dt·diag(R) and g = Σ_k ES_kᵀ W_k (ē_k − ES_k Ū). Rows of C (per step): the
    change of the base inputs (v, ω) (omni: (vx, vy, ω)) from the step before (from `v_omega_prev` at
    k = 0) within ±dvw_max, and q_{k+1}
    within the joint bounds (widened to contain q_0 when q_0 is outside, so holding still stays feasible).
    """
    n, nu = lin.inputs.shape
    nb = lin.n_base
    U_nom = lin.inputs.reshape(-1)
    ES = lin.ee_error_jac  # (N, 6, nu·N)
    W = weights[1:]  # (N, 6): the k = 0 term does not depend on U
    WES = W[:, :, None] * ES
    H = np.einsum("kaj,kai->ji", ES, WES) + dt_s * np.diag(np.tile(r_diag, n))
    H = 0.5 * (H + H.T)
    resid = lin.ee_error[1:] - np.einsum("kaj,j->ka", ES, U_nom)  # (N, 6)
    g = np.einsum("kaj,ka->j", WES, resid)

    q0 = lin.q[0]
    q_lo = np.minimum(limits.q_lower, q0) - q0
    q_hi = np.maximum(limits.q_upper, q0) - q0
    vw_prev = np.clip(v_omega_prev, limits.u_lower[:nb], limits.u_upper[:nb])
    lo = np.empty((n, nu))
    hi = np.empty((n, nu))
    lo[:, :nb], hi[:, :nb] = -limits.dvw_max, limits.dvw_max
    lo[0, :nb] += vw_prev
    hi[0, :nb] += vw_prev
    lo[:, nb:], hi[:, nb:] = q_lo, q_hi
    return QpProblem(
        H=H,
        g=g,
        A=np.zeros((0, n * nu)),
        b=np.zeros(0),
        C=C,
        l=lo.reshape(-1),
        u=hi.reshape(-1),
        lb=np.tile(limits.u_lower, n),
        ub=np.tile(limits.u_upper, n),
    )


def evaluate_cost(
    lin_errors: np.ndarray, inputs: np.ndarray, weights: np.ndarray, r_diag: np.ndarray, dt_s: float
) -> dict[str, float]:
    """OCS2's cost of a plan by term: EE errors (N+1, 6) along its rollout and its inputs (N, nu)."""
    pos = 0.5 * float(np.sum(weights[:, :3] * lin_errors[:, :3] ** 2))
    rot = 0.5 * float(np.sum(weights[:, 3:] * lin_errors[:, 3:] ** 2))
    inp = 0.5 * dt_s * float(np.sum(r_diag * inputs**2))
    return {"ee_position": pos, "ee_orientation": rot, "input": inp, "total": pos + rot + inp}


def shift_index(t_prev_s: float, t_s: float, n_steps: int, dt_s: float) -> np.ndarray | None:
    """Which step of the previous plan covers each new step k (t_s + k dt); None if nothing carries over."""
    elapsed = t_s - t_prev_s
    if not elapsed >= 0:
        return None
    first = int(math.floor(elapsed / dt_s + 1e-9))
    if first >= n_steps:
        return None
    return np.minimum(first + np.arange(n_steps), n_steps - 1)


class WholeBodyMpc:
    """The whole-body kinematic MPC, synchronous: call `step` once per tick with the measured state."""

    def __init__(self, config: WholeBodyConfig | None = None, robot: Robot | None = None) -> None:
        self.config = config or WholeBodyConfig()
        self.robot = robot or load_robot()
        self.kin = WholeBodyKinematics(self.robot)
        self.base_kind = self.config.base_kind or self.robot.base.kind
        self.n_base = base_inputs(self.base_kind)  # 2: (v, ω); 3: (vx, vy, ω)
        self.n_joints = self.robot.n_joints
        self.nu = self.n_base + self.n_joints
        self.limits = WholeBodyLimits.resolve(self.config, self.robot, self.n_base)
        self.weights = stage_weights(self.config)
        self.r_diag = input_weights(self.config, self.robot, self.n_base)
        self.C = constraint_matrix(self.config.horizon_steps, self.config.dt_s, self.n_joints, self.n_base)
        self.solver = ProxQpSolver(
            eps_abs=self.config.eps_abs,
            max_iter=self.config.max_qp_iterations,
            eps_duality_gap=self.config.eps_duality_gap,
            warm_start=WarmStartMode.EXPLICIT,
        )
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan: the next tick starts cold."""
        self._prev_inputs: np.ndarray | None = None
        self._prev_z: np.ndarray | None = None
        self._prev_z_box: np.ndarray | None = None
        self._prev_t_s: float | None = None
        self._last_command = np.zeros(self.n_base)

    def _nominal(self, t_s: float, v_omega_prev: np.ndarray) -> tuple[np.ndarray, WarmStart | None]:
        n, nu, nb = self.config.horizon_steps, self.nu, self.n_base
        idx = None
        if self._prev_inputs is not None and self._prev_t_s is not None:
            idx = shift_index(self._prev_t_s, t_s, n, self.config.dt_s)
        if idx is None:
            U = np.zeros((n, nu))
            U[:, :nb] = np.clip(v_omega_prev, self.limits.u_lower[:nb], self.limits.u_upper[:nb])
            return U, None
        U = np.clip(self._prev_inputs[idx], self.limits.u_lower, self.limits.u_upper)
        warm = WarmStart(
            x=U.reshape(-1),
            z=self._prev_z.reshape(n, nu)[idx].reshape(-1),
            z_box=self._prev_z_box.reshape(n, nu)[idx].reshape(-1),
        )
        return U, warm

    def step(
        self,
        base_xy_yaw: np.ndarray,
        q: np.ndarray,
        ee_reference: EeReference,
        t_s: float,
        base_velocity: np.ndarray | None = None,
    ) -> WholeBodyPlan:
        """One tick: plan from the measured base pose (x m, y m, yaw rad) and joint angles q (n,) rad.

        `ee_reference`: T_world_ee over time, a callable t [s] -> (4, 4) or an array (N+1, 4, 4) at
        t_s + k dt. `base_velocity` (v m/s, ω rad/s), or (vx, vy, ω) on an omni base, when measured, anchors the acceleration limit of the
        first step; otherwise the last command does.
        """
        t_start = time.perf_counter()
        cfg = self.config
        n, dt = cfg.horizon_steps, cfg.dt_s
        base0 = np.asarray(base_xy_yaw, dtype=np.float64)
        if base0.shape != (3,) or not np.all(np.isfinite(base0)):
            raise PlannerError(f"base_xy_yaw must be 3 finite numbers (x m, y m, yaw rad), got {base0!r}")
        q0 = self.robot.check_q(q)
        if base_velocity is None:
            v_omega_prev = self._last_command.copy()
        else:
            v_omega_prev = np.asarray(base_velocity, dtype=np.float64)
            if v_omega_prev.shape != (self.n_base,) or not np.all(np.isfinite(v_omega_prev)):
                want = "(vx m/s, vy m/s, ω rad/s)" if self.n_base == 3 else "(v m/s, ω rad/s)"
                raise PlannerError(
                    f"base_velocity must be {want} on a {self.base_kind} base, got {v_omega_prev!r}"
                )
        refs = reference_poses(ee_reference, float(t_s), n, dt)

        U, warm = self._nominal(float(t_s), v_omega_prev)
        solve_ms = 0.0
        problem: QpProblem | None = None
        solution: QpSolution | None = None
        lin: WholeBodyLinearization | None = None
        for _ in range(cfg.sqp_iterations):
            lin = linearize(self.kin, base0, q0, refs, U, dt)
            problem = build_qp(lin, self.weights, self.r_diag, self.limits, self.C, v_omega_prev, dt)
            try:
                solution = self.solver.solve(problem, warm)
            except QpSolveError as exc:
                solution = exc.solution
            solve_ms += solution.solve_ms
            if not solution.found:
                break
            U = solution.x.reshape(n, self.nu)
            warm = WarmStart(x=solution.x, z=solution.z, z_box=solution.z_box)

        if solution is None or not solution.found:
            return self._fallback(
                base0, q0, refs, v_omega_prev, float(t_s), t_start, solve_ms, problem, solution
            )

        base, qs = rollout(base0, q0, U, dt, self.n_base)
        errors = np.stack([self.kin.ee_error(base[k], qs[k], refs[k]) for k in range(n + 1)])
        self._prev_inputs = U.copy()
        self._prev_z = solution.z.copy()
        self._prev_z_box = solution.z_box.copy()
        self._prev_t_s = float(t_s)
        self._last_command = U[0, : self.n_base].copy()
        return WholeBodyPlan(
            v=float(U[0, 0]),
            omega=float(U[0, self.n_base - 1]),
            vy=float(U[0, 1]) if self.n_base == 3 else 0.0,
            q_plan=qs[1:],
            qd_plan=U[:, self.n_base :].copy(),
            base_plan=base[1:],
            t_plan_s=float(t_s) + dt * np.arange(1, n + 1),
            status="solved",
            solve_ms=solve_ms,
            tick_ms=1e3 * (time.perf_counter() - t_start),
            cost_terms=evaluate_cost(errors, U, self.weights, self.r_diag, dt),
            ee_position_error_m=float(np.linalg.norm(errors[0, :3])),
            problem=problem,
            solution=solution,
            linearization=lin,
        )

    def _fallback(
        self,
        base0: np.ndarray,
        q0: np.ndarray,
        refs: np.ndarray,
        v_omega_prev: np.ndarray,
        t_s: float,
        t_start: float,
        solve_ms: float,
        problem: QpProblem | None,
        solution: QpSolution | None,
    ) -> WholeBodyPlan:
        """A safe plan after a failed solve: the base brakes at its limits, the joints hold still."""
        n, dt = self.config.horizon_steps, self.config.dt_s
        nb = self.n_base
        U = np.zeros((n, self.nu))
        vw = np.clip(v_omega_prev, self.limits.u_lower[:nb], self.limits.u_upper[:nb])
        for k in range(n):
            vw = np.sign(vw) * np.maximum(np.abs(vw) - self.limits.dvw_max, 0.0)
            U[k, :nb] = vw
        base, qs = rollout(base0, q0, U, dt, self.n_base)
        errors = np.stack([self.kin.ee_error(base[k], qs[k], refs[k]) for k in range(n + 1)])
        self.reset()
        self._last_command = U[0, : self.n_base].copy()
        status = solution.status if solution is not None else "not_run"
        return WholeBodyPlan(
            v=float(U[0, 0]),
            omega=float(U[0, self.n_base - 1]),
            vy=float(U[0, 1]) if self.n_base == 3 else 0.0,
            q_plan=qs[1:],
            qd_plan=U[:, self.n_base :].copy(),
            base_plan=base[1:],
            t_plan_s=t_s + dt * np.arange(1, n + 1),
            status=status,
            solve_ms=solve_ms,
            tick_ms=1e3 * (time.perf_counter() - t_start),
            cost_terms=evaluate_cost(errors, U, self.weights, self.r_diag, dt),
            ee_position_error_m=float(np.linalg.norm(errors[0, :3])),
            problem=problem,
            solution=solution,
        )
