"""The MPC's settings: one frozen dataclass per TOML table of `deploy/mpc.toml`, all in SI units.

`MpcConfig.load(path, overrides)` reads the file, applies "table.key=value" overrides (the command line's),
refuses unknown tables or keys, naming the valid ones, and checks each value's type (each table is read by
services.settings). Limits left out (None) come from the robot's `BaseSpec` (the Scout 2.0's) when the core
is built.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.mpc.errors import MpcError
from services.settings import SettingsError, settings_from_mapping

DEFAULT_PATH = Path(__file__).resolve().parents[2] / "deploy" / "mpc.toml"


@dataclass(frozen=True)
class HorizonConfig:
    dt_s: float = 0.1  # MPC step [s]
    n_steps: int = 20  # horizon N
    # time between two commands [s] (the service's MPC period; None: dt_s). The first step's change from
    # the last command is limited to (a_max, α_max) times this: the base has only this long to reach it
    # before the next one. Limited by dt_s instead, a 20 Hz stream asked for twice the base's acceleration.
    command_period_s: float | None = None


@dataclass(frozen=True)
class WeightsConfig:
    """Cost of eq. 5: ||x_k − x̂_k||²_Q + ||u_k||²_R + ||Δu_k||²_S + w_irm·φ_IRM(x_k), plus the terminal Q_N."""

    q_xy: float = 0.5  # [1/m²]
    q_yaw: float = 0.5  # [1/rad²]; only with irm.yaw_reference = "centroid"
    terminal_factor: float = 4.0  # Q_N = terminal_factor · Q
    r_v: float = 0.2  # [s²/m²]
    r_omega: float = 0.1  # [s²/rad²]
    s_v: float = 2.0  # on Δv per step [s²/m²]
    s_omega: float = 1.0  # on Δω per step [s²/rad²]
    r_vy: float = 0.2  # on the sideways speed of an omni base [s²/m²] (as r_v); unused by the unicycle
    s_vy: float = 2.0  # on its Δvy per step [s²/m²] (as s_v)
    w_irm: float = 3.0  # weight of φ_IRM = 1 − score
    irm_curvature_xy: float = 60.0  # PSD curvature of φ_IRM's model [1/m²] (qp.py): damps the RTI
    irm_curvature_yaw: float = 5.0  # [1/rad²]
    trust: float = 1e-3  # prox weight on the SQP step ||u − ū||² [s²/m², s²/rad²]


@dataclass(frozen=True)
class IrmConfig:
    sigma_m: float = 0.3  # Gaussian width of the centroid's weights around the predicted base [m]
    sigma_yaw_rad: float = 0.6  # its width in yaw [rad]
    yaw_reference: str = "centroid"  # "centroid": track the centroid's yaw (q_yaw); "free": φ_IRM alone
    centroid_half_m: float = 0.6  # half-size of the local lattice the in-process centroid is taken on [m]
    centroid_n_xy: int = 7  # lattice points per axis
    centroid_half_yaw_rad: float = 1.2  # yaw half-range of the lattice around the predicted yaw [rad]
    centroid_n_yaw: int = 7
    good_fraction: float = 0.5  # cells below this fraction of the local best score carry no weight
    max_age_s: float = 1.0  # the last answer is reused up to this age [s], then the in-process backend


@dataclass(frozen=True)
class EstimateConfig:
    """What the MPC knows of its base estimate: the odometry's scale errors its estimator has not (yet)
    calibrated, 1σ. A base pose estimate is odometry between localization fixes, so a step's motion turns
    a scale error into an estimate error: σ_v·v·dt along the heading, σ_ω·ω·dt in yaw (L·σ_ω·ω·dt at an
    EE L metres from the base) and σ_icr·ω·dt sideways. The arm tracks the EE in the world through that
    estimate, so the error shows at the EE. The cost ee_error_weight·E[|EE error|²] per step is an input
    cost r_k = w·dt²·(σ_v², L_k²·σ_ω² + σ_icr²) (L_k: the EE reference's horizontal distance from x̄_k):
    moving, and turning most, costs tracking while the estimate is uncertain. All 0 (the default): an
    exact estimate (the `ideal` profile), no term. `estimate_overrides` gives a localization's values.

    The filter's process noise is the part of the odometry's error no calibration removes: a variance per
    metre driven and per radian turned (q_long, q_lat, q_yaw,m; q_yaw), so a step adds
    dt·(|v|·(q_long + q_lat + L_k²·q_yaw,m) + |ω|·L_k²·q_yaw) to the expected EE error². Linear in |u|, it
    enters the QP as the quadratic that touches it at the step's nominal speed a = max(|ū_k|, floor)
    (|u| ≤ u²/(2a) + a/2, the constant dropped): w·dt·c_k/(2a), the same slope at ū_k. Per input the
    larger of the two costs is taken, not their sum: the slip's was chosen alone, and summed with it an
    uncalibrated base stalled behind the EE (spray, `realistic`, seeds 0/1: 525/421 mm EE RMS); so the
    process noise is a floor under the cost of motion that a calibrated odometry's small σ leaves."""

    speed_scale_std: float = 0.0  # 1σ of the forward speed scale k_v [-]
    yaw_rate_scale_std: float = 0.0  # 1σ of the yaw rate scale k_w [-]
    icr_x_std_m: float = 0.0  # 1σ of the ICRs' x (sideways speed −x_icr·ω) [m]
    # the estimator's process noise (a localization's long_var_m2_per_m, ...): variance per metre / radian
    long_var_m2_per_m: float = 0.0  # along the heading [m²/m]
    lat_var_m2_per_m: float = 0.0  # sideways [m²/m]
    yaw_var_rad2_per_rad: float = 0.0  # yaw per radian turned [rad²/rad]
    yaw_var_rad2_per_m: float = 0.0  # yaw per metre driven [rad²/m]
    # the nominal speeds below which the process noise's quadratic is taken at the floor (its weight
    # w·dt·c/(2a) would grow without bound at a standing base) [m/s, rad/s]
    noise_speed_floor_mps: float = 0.05
    noise_yaw_rate_floor_radps: float = 0.05
    # w on the expected EE error² [1/m²]: (0.5 mm)² costs 1, a third of w_irm·φ at the worst IRM score.
    # Chosen on `inspection` under `realistic` (seeds 0-2): 1e6 left seed 0 at 4.7 mm EE RMS, 4e6 4.1 mm
    ee_error_weight: float = 4.0e6
    # w on the expected EE error² the pose estimate's covariance gives at each step's base pose [1/m²]
    # (costs.estimate_pose_terms): P from the state (RobotState.base_pose_cov), held over the horizon; no
    # covariance (the `ideal` profile), no term. Chosen on `spray` under `realistic` (its six seeds over
    # 5 mm, irm-grid): 3e5 / 1e6 left their EE RMS at 5.40 / 5.28 mm mean (5.45 without), manipulability
    # as without; 2e6 and 4e6 pull the base under the EE and halve the manipulability (0.055, 0.050)
    pose_error_weight: float = 1.0e6
    # the reach measure of that term (costs.reach_gate): its weight at a step fades from full at IRM score
    # `pose_score_full` to 0 at `pose_score_floor` (the score at the step's nominal base pose), so it does
    # not pull the base to where the arm is stretched or singular (score ~0 there). Chosen on `spray` under
    # a calibrated odometry (seeds 15, 18, 13, irm-grid): 0.5/0.7, 0.6/0.8, 0.7/0.9 left manipulability
    # mean 0.083, 0.092, 0.098 (0.103 without the term) and EE RMS at most 4.42, 4.47, 4.61 mm (4.76)
    pose_score_floor: float = 0.7
    pose_score_full: float = 0.9

    @property
    def noise_active(self) -> bool:
        """Whether the process noise's motion cost is on."""
        q = (
            self.long_var_m2_per_m,
            self.lat_var_m2_per_m,
            self.yaw_var_rad2_per_rad,
            self.yaw_var_rad2_per_m,
        )
        return self.ee_error_weight > 0 and max(q) > 0

    @property
    def active(self) -> bool:
        stds = (self.speed_scale_std, self.yaw_rate_scale_std, self.icr_x_std_m)
        return (self.ee_error_weight > 0 and max(stds) > 0) or self.noise_active


def estimate_overrides(localization: Any) -> list[str]:
    """The `[estimate]` overrides ("table.key=value") for a base estimate made by `localization` (a
    sim.fidelity.Localization): its estimator's priors on the slip (what its odometry has not calibrated)
    and its process noise (what no calibration removes); none when it is off (the estimate is exact). Not
    the slip itself: the MPC never sees the truth."""
    if not getattr(localization, "enabled", False):
        return []
    keys = ("speed_scale_std", "yaw_rate_scale_std", "icr_x_std_m", *PROCESS_NOISE_KEYS)
    return [f"estimate.{k}={float(getattr(localization, k))!r}" for k in keys]


# the localization's process noise, under the same names in [estimate]
PROCESS_NOISE_KEYS = ("long_var_m2_per_m", "lat_var_m2_per_m", "yaw_var_rad2_per_rad", "yaw_var_rad2_per_m")


@dataclass(frozen=True)
class LimitsConfig:
    """Input limits; None = the robot's BaseSpec value. The reverse speed limit defaults to −v_max."""

    v_max_mps: float | None = None
    v_min_mps: float | None = None
    omega_max_radps: float | None = None
    a_max_mps2: float | None = None
    alpha_max_radps2: float | None = None


@dataclass(frozen=True)
class ObstaclesConfig:
    margin_m: float = 0.10  # clearance kept between the footprint circles and any obstacle [m]
    footprint_circles: int = 3  # circles covering the base rectangle
    activation_m: float = 1.5  # constraints on circles farther than this from any obstacle are off [m]
    map: tuple[dict[str, Any], ...] = ()  # {"circle" = [x, y, r]} or {"box" = [x, y, yaw, hx, hy]}


@dataclass(frozen=True)
class SolverConfig:
    formulation: str = "auto"  # "dense" (condensed, u only) | "sparse" (x and u) | "auto"
    sparse_above_steps: int = 60  # "auto" uses the sparse API for N above this
    eps_abs: float = 1e-8
    eps_rel: float = 0.0
    max_iter: int = 200
    eps_duality_gap: float | None = 1e-7  # also require |duality gap| ≤ this (ProxSuite check_duality_gap)
    creep_mps: float = 0.05  # linearize standing steps at this speed (see MpcCore._creep) [m/s]


@dataclass(frozen=True)
class SafetyConfig:
    state_timeout_s: float = 0.25  # a state older than this (sim time) is refused [s]
    max_fallback_steps: int | None = None  # shifted-plan fallback ticks in a row; None = N


@dataclass(frozen=True)
class MpcConfig:
    horizon: HorizonConfig = field(default_factory=HorizonConfig)
    weights: WeightsConfig = field(default_factory=WeightsConfig)
    irm: IrmConfig = field(default_factory=IrmConfig)
    estimate: EstimateConfig = field(default_factory=EstimateConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    obstacles: ObstaclesConfig = field(default_factory=ObstaclesConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        h, w, irm, s = self.horizon, self.weights, self.irm, self.solver
        if not (h.dt_s > 0 and math.isfinite(h.dt_s)) or h.n_steps < 1:
            raise MpcError(f"horizon needs dt_s > 0 and n_steps ≥ 1, got {h.dt_s}, {h.n_steps}")
        if h.command_period_s is not None and not (0 < h.command_period_s <= h.dt_s):
            raise MpcError(
                f"horizon.command_period_s must be in (0, dt_s = {h.dt_s}], got {h.command_period_s}"
            )
        for f in dataclasses.fields(w):
            v = getattr(w, f.name)
            if not (math.isfinite(v) and v >= 0):
                raise MpcError(f"weights.{f.name} must be finite and ≥ 0, got {v}")
        if min(w.r_v, w.r_omega) + w.trust <= 0:
            raise MpcError("weights: r_v, r_omega or trust must be > 0 so the QP is strictly convex")
        e = self.estimate
        for f in dataclasses.fields(e):
            v = getattr(e, f.name)
            if not (math.isfinite(v) and v >= 0):
                raise MpcError(f"estimate.{f.name} must be finite and ≥ 0, got {v}")
        if not (e.pose_score_floor <= e.pose_score_full <= 1.0):
            raise MpcError(
                "estimate: need 0 ≤ pose_score_floor ≤ pose_score_full ≤ 1 (IRM scores), got "
                f"{e.pose_score_floor}, {e.pose_score_full}"
            )
        if irm.yaw_reference not in ("centroid", "free"):
            raise MpcError(f"irm.yaw_reference {irm.yaw_reference!r}; valid: 'centroid', 'free'")
        if irm.sigma_m <= 0 or irm.sigma_yaw_rad <= 0 or irm.centroid_n_xy < 1 or irm.centroid_n_yaw < 1:
            raise MpcError("irm: sigma_m, sigma_yaw_rad > 0 and centroid_n_xy, centroid_n_yaw ≥ 1 required")
        if s.formulation not in ("dense", "sparse", "auto"):
            raise MpcError(f"solver.formulation {s.formulation!r}; valid: 'dense', 'sparse', 'auto'")

    @property
    def use_sparse(self) -> bool:
        s = self.solver
        return s.formulation == "sparse" or (
            s.formulation == "auto" and self.horizon.n_steps > s.sparse_above_steps
        )

    @staticmethod
    def from_dict(data: dict[str, Any]) -> MpcConfig:
        tables = {f.name: f.type for f in dataclasses.fields(MpcConfig)}
        kwargs = {}
        for name, values in data.items():
            if name not in tables:
                raise MpcError(f"unknown MPC config table [{name}]; valid: {', '.join(tables)}")
            cls = _TABLE_TYPES[name]
            if not isinstance(values, dict):
                raise MpcError(f"[{name}] must be a table")
            valid = {f.name for f in dataclasses.fields(cls)}
            unknown = set(values) - valid
            if unknown:
                raise MpcError(
                    f"unknown key(s) {sorted(unknown)} in [{name}]; valid: {', '.join(sorted(valid))}"
                )
            if name == "obstacles" and "map" in values:
                values = {**values, "map": tuple(dict(r) for r in values["map"])}
            try:  # types checked (an int for a float is taken) by the one settings reader
                kwargs[name] = settings_from_mapping(cls, values, where=f"MPC config [{name}]")
            except SettingsError as exc:
                raise MpcError(str(exc)) from None
        return MpcConfig(**kwargs)

    @staticmethod
    def load(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> MpcConfig:
        """Read `path` (default deploy/mpc.toml), then apply overrides "table.key=value" (TOML values)."""
        p = Path(path) if path is not None else DEFAULT_PATH
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError as exc:
            raise MpcError(f"MPC config {p} not found") from exc
        except tomllib.TOMLDecodeError as exc:
            raise MpcError(f"MPC config {p}: {exc}") from exc
        for item in overrides:
            key, sep, value = item.partition("=")
            table, dot, name = key.strip().partition(".")
            if not (sep and dot and name):
                raise MpcError(f"override {item!r}: expected table.key=value, e.g. horizon.n_steps=30")
            try:
                parsed = tomllib.loads(f"v = {value.strip()}")["v"]
            except tomllib.TOMLDecodeError:
                parsed = value.strip()  # a bare string
            data.setdefault(table, {})[name] = parsed
        return MpcConfig.from_dict(data)


_TABLE_TYPES = {
    "horizon": HorizonConfig,
    "weights": WeightsConfig,
    "irm": IrmConfig,
    "estimate": EstimateConfig,
    "limits": LimitsConfig,
    "obstacles": ObstaclesConfig,
    "solver": SolverConfig,
    "safety": SafetyConfig,
}
