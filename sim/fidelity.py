"""Fidelity profiles: how the plant and the sensing differ from what the controllers believe, as data.

A profile is a TOML file (`sim/fidelity/<name>.toml`, or any path) with one table per component; every
component has `enabled` and its own parameters. `ideal` switches every component off: the sim is then
today's, bit for bit (no component code runs, no random number is drawn). `realistic` switches all on,
its odometry calibrated on the floor before the task (`odometry_calibrated`, with the calibration drive's
measured uncertainty); `realistic_uncalibrated` is the same robot as it comes, its slip learned during the
task from the priors alone.

Components (the values are the `realistic` ones; sources in sim/fidelity/realistic.toml too):

* `friction` (plant only): the robot's identified joint friction, from its robot file's `[friction]`
  (sim/robots/__init__.py; the Panda's: Gaz et al., "Dynamic Identification of the Franka Emika Panda
  Robot With Retrieval of Feasible Parameters Using Penalty-Based Optimization", RA-L 2019, which the FR3's
  file takes as an approximation): τ_f,i(q̇) = φ1,i / (1 + exp(−φ2,i (q̇i + φ3,i))) − φ1,i /
  (1 + exp(−φ2,i φ3,i)) [N·m], applied as −τ_f(q̇) through `qfrc_applied` each step. A robot whose file
  identifies none (the Tiago, the UR5) has no plant friction under any profile (`for_robot`: one log line
  says so), never another arm's values. The arm controller's model is the rigid-body model alone,
  without friction; with `arm_compensation` (below) its disturbance observer takes the friction too.
* `model_error` (plant only): the arm links' (the bodies the robot's arm joints move) masses (1σ `mass_rel_std` relative), centres of mass
  (1σ `com_std_m` per axis) and principal inertias (1σ `inertia_rel_std` relative) perturbed per seed,
  kept physically valid (positive, triangle inequality); with `unmodelled_tool` the scenario's tool
  (its `[tool]` table) is added to the plant's flange. The controller keeps the nominal model.
* `encoders` (sensing): joint positions quantized to `resolution_rad` after white noise of
  `noise_std_rad`; velocities from their differences through libfranka's first-order low-pass
  (`franka::lowpassFilter`, default cutoff `kDefaultCutoffFrequency` = 100 Hz).
* `base` (plant): the Scout's velocity loop as a first-order lag (`velocity_time_constant_s`) and
  skid-steer slip by the instantaneous-centres-of-rotation model of Mandow et al., "Experimental
  kinematics for wheeled skid-steer mobile robots", IROS 2007: yaw rate = wheel yaw rate / χ
  (`yaw_expansion` χ >= 1), forward speed reduced by `longitudinal_slip`, lateral speed −x_ICR ω
  (`icr_x_m`).
* `localization` (sensing): the base pose estimate is wheel odometry (the wheels' speeds through the
  nominal unicycle kinematics: it drifts with the slip) fused with a localization fix every
  `fix_period_s` (noise `fix_noise_xy_m`, `fix_noise_yaw_rad`): `estimator = "kalman"`, an extended
  Kalman filter (sim/estimator.py; process noise per metre and per radian, optionally the skid-steer's
  slip as states), or `"complementary"`, the estimate pulled toward each fix with gain `fix_gain`. The
  base's speeds the controllers see are the wheels' times the estimated slip (no lateral speed:
  odometry does not see it). A unicycle's odometry: off on an omni base (`for_robot`, one log line).
* `timing` (links): a torque (arm link) or a base command (planner link) is late by 1..max_extra whole
  ticks with probability `late_probability`, drawn per command; a late command is superseded by a newer
  one that is due first (a real link drops it).

The arm controller's side, `[arm_compensation]` (not a component: nothing of the plant or the sensing
changes, and `without` leaves it as it is): what the arm controller does about the plant it does not know,
from what a real one reads (its measurements and the torques it commanded; never the truth). With
`enabled`, a generalized-momentum disturbance observer (De Luca & Mattone, ICRA 2003 and 2005; the
residual of Haddadin, De Luca & Albu-Schäffer's survey of collision handling, T-RO 2017) with gain `observer_gain_per_s` estimates the joint
torque the controller's model does not explain (friction, the perturbed links, an unmodelled tool) and
the controller subtracts it, within ±`observer_max_nm`. Off (`ideal`): today's controller, bit for bit.

`for_robot(profile, robot)` is the profile as it applies to one robot, with a line per component it had
to switch off: `friction` for a robot file without `[friction]`, `localization` on an omni base. The
Panda-Scout and the FR3-Scout keep every component.

Randomness: every component draws from its own Generator, `component_rng(seed, name)`, so switching one
off does not change the others' draws. `FidelityProfile.without("friction", ...)` is the profile less
some components (the ablation). Bad files raise SimError naming the field and what is valid.
"""

from __future__ import annotations

import math
import tomllib
import zlib
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from sim.errors import SimError
from sim.robot import Robot

FIDELITY_DIR = Path(__file__).with_name("fidelity")
PROFILES: tuple[str, ...] = ("ideal", "realistic", "realistic_uncalibrated")


class FidelityError(SimError):
    """A fidelity profile that is missing, malformed or out of range."""


@dataclass(frozen=True)
class Friction:
    """Joint friction of the plant: the robot's own identified model (its robot file's `[friction]`,
    sim.robot.JointFriction: Gaz et al. 2019's sigmoid per arm joint); off for a robot without one."""

    enabled: bool = False


@dataclass(frozen=True)
class ModelError:
    """Per-seed perturbation of the plant's arm links, and the scenario's tool unmodelled in the controller."""

    enabled: bool = False
    mass_rel_std: float = 0.05  # 1σ relative mass error of each link
    com_std_m: float = 0.005  # 1σ per axis of each link's centre of mass [m]
    inertia_rel_std: float = 0.10  # 1σ relative error of each principal moment
    unmodelled_tool: bool = True  # add the scenario's [tool] to the plant only


@dataclass(frozen=True)
class Encoders:
    """Joint position sensing and the velocity estimate from it."""

    enabled: bool = False
    resolution_rad: float = 2.0 * math.pi / 2**20  # quantization step (a 20-bit absolute encoder)
    noise_std_rad: float = 1.0e-5  # white noise before quantization, 1σ [rad]
    velocity_cutoff_hz: float = 100.0  # libfranka's kDefaultCutoffFrequency


@dataclass(frozen=True)
class BaseDynamics:
    """The Scout's velocity loop (first-order lag) and skid-steer slip (ICR model)."""

    enabled: bool = False
    velocity_time_constant_s: float = 0.1
    yaw_expansion: float = 1.1  # χ: achieved yaw rate = wheel yaw rate / χ (Mandow et al. 2007)
    longitudinal_slip: float = 0.02  # achieved forward speed = wheel speed (1 − s)
    icr_x_m: float = 0.02  # ICRs' x in the base frame: lateral speed −x_ICR ω [m]


ESTIMATORS: tuple[str, ...] = ("kalman", "complementary")


@dataclass(frozen=True)
class Localization:
    """The base pose estimate: wheel odometry corrected by a periodic, noisy localization fix, fused by an
    extended Kalman filter (sim/estimator.py) or, `estimator = "complementary"`, pulled toward each fix by
    `fix_gain`. The filter's process noise is per metre travelled and per radian turned (1σ² of the slip
    the odometry does not model); the values' derivation is in sim/fidelity/realistic.toml."""

    enabled: bool = False
    fix_period_s: float = 0.1  # 10 Hz, a lidar localizer's rate
    fix_noise_xy_m: float = 0.02  # 1σ per axis
    fix_noise_yaw_rad: float = math.radians(1.0)  # 1σ
    estimator: str = "kalman"  # one of ESTIMATORS
    fix_gain: float = 0.1  # complementary: estimate += gain (fix − estimate) at each fix, in (0, 1]
    # kalman: process noise
    long_var_m2_per_m: float = 1.0e-5  # forward, per metre travelled [m²/m]
    lat_var_m2_per_m: float = 1.0e-5  # sideways, per metre travelled [m²/m]
    yaw_var_rad2_per_rad: float = 1.0e-4  # yaw, per radian turned [rad²/rad]
    yaw_var_rad2_per_m: float = 1.0e-5  # yaw, per metre travelled [rad²/m]
    # kalman: the skid-steer's slip as states (k_v, k_w, x_icr; 1, 1, 0: the nominal kinematics)
    estimate_slip: bool = True
    speed_scale_std: float = 0.05  # prior 1σ of k_v
    yaw_rate_scale_std: float = 0.15  # prior 1σ of k_w
    icr_x_std_m: float = 0.05  # prior 1σ of x_icr [m]
    speed_scale_var_per_m: float = 1.0e-6  # k_v's random walk [1/m]
    yaw_rate_scale_var_per_rad: float = 1.0e-5  # k_w's random walk [1/rad]
    icr_x_var_m2_per_rad: float = 1.0e-6  # x_icr's random walk [m²/rad]
    # kalman, with estimate_slip: the odometry was calibrated on this floor before the run (a robot's
    # stored odometry calibration): the slip states start at the plant's slip (the `base` component's;
    # the nominal one with it off) plus a calibration error drawn per seed with the 1σ of the three
    # *_std keys above, which are then the calibration's uncertainty; false: they start at the nominal
    # (1, 1, 0), an uncalibrated robot
    odometry_calibrated: bool = False
    # kalman: the start (a localized start: the estimate is the true pose, this uncertain)
    start_std_m: float = 0.002
    start_std_rad: float = 0.0017453292519943296  # 0.1°


@dataclass(frozen=True)
class Timing:
    """Late commands on the arm's (torque) and the planner's (base command) links, in whole ticks."""

    enabled: bool = False
    arm_late_probability: float = 0.02
    arm_max_extra_ticks: int = 1
    base_late_probability: float = 0.1
    base_max_extra_ticks: int = 5


@dataclass(frozen=True)
class ArmCompensation:
    """What the arm controller compensates of the plant it does not model (services/arm/core.py,
    MomentumObserver): the generalized-momentum residual r, a first-order estimate (bandwidth
    `observer_gain_per_s` K_O [1/s]) of the unmodelled joint torque, subtracted from the computed torque
    after clipping to ±`observer_max_nm` [N·m] per joint (the observer itself runs unclipped: no windup)."""

    enabled: bool = False
    observer_gain_per_s: float = 50.0  # K_O: r follows the unmodelled torque with time constant 1/K_O
    observer_max_nm: float = 10.0  # the most it adds to a joint's torque


COMPONENTS: dict[str, type] = {
    "friction": Friction,
    "model_error": ModelError,
    "encoders": Encoders,
    "base": BaseDynamics,
    "localization": Localization,
    "timing": Timing,
}


@dataclass(frozen=True)
class FidelityProfile:
    """One component per field of COMPONENTS; `name` and `source` say where it came from."""

    name: str = "ideal"
    source: str = "<default>"
    friction: Friction = Friction()
    model_error: ModelError = ModelError()
    encoders: Encoders = Encoders()
    base: BaseDynamics = BaseDynamics()
    localization: Localization = Localization()
    timing: Timing = Timing()
    arm_compensation: ArmCompensation = ArmCompensation()  # the arm controller's side, not a component

    @property
    def enabled_components(self) -> tuple[str, ...]:
        return tuple(c for c in COMPONENTS if getattr(self, c).enabled)

    @property
    def is_ideal(self) -> bool:
        """No component on: the sim is the exact one."""
        return not self.enabled_components

    def without(self, *components: str) -> FidelityProfile:
        """This profile with `components` switched off (named `<name>-no-<c>...`)."""
        for c in components:
            if c not in COMPONENTS:
                raise FidelityError(f"unknown fidelity component {c!r}; valid: {', '.join(COMPONENTS)}")
        if not components:
            return self
        off = {c: replace(getattr(self, c), enabled=False) for c in components}
        name = self.name + "".join(f"-no-{c}" for c in components)
        return replace(self, name=name, **off)


def for_robot(profile: FidelityProfile, robot: Robot) -> tuple[FidelityProfile, tuple[str, ...]]:
    """`profile` as it applies to `robot`, and one line for each component it switched off for it (the
    profile's name stays: the run is under that profile, on a robot that cannot have all of it):

    * `friction` without the robot file's `[friction]` (no identified friction: the plant gets none, never
      another arm's values);
    * `localization` on an omni base (the estimate is a unicycle's wheel odometry).
    """
    off: dict[str, object] = {}
    notes: list[str] = []
    if profile.friction.enabled and robot.friction is None:
        off["friction"] = replace(profile.friction, enabled=False)
        notes.append(
            f"fidelity {profile.name!r}: friction is off for {robot.name}: its robot file "
            f"({robot.robot_file or 'none'}) identifies no joint friction ([friction])"
        )
    if profile.localization.enabled and robot.base.kind == "omni":
        off["localization"] = replace(profile.localization, enabled=False)
        notes.append(
            f"fidelity {profile.name!r}: localization is off for {robot.name}: its base is omni and the "
            "estimate is a unicycle's wheel odometry; the controllers see the true base pose"
        )
    return (replace(profile, **off) if off else profile), tuple(notes)


def component_rng(seed: int, component: str) -> np.random.Generator:
    """The Generator of one random component of a run: from the run's seed and the component's name only."""
    return np.random.default_rng([zlib.crc32(component.encode()), int(seed) % 2**64])


# ------------------------------------------------------------------ validation


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_CHOICES: dict[str, tuple[str, ...]] = {"estimator": ESTIMATORS}  # the string fields' valid values


def _check_value(where: str, key: str, value: object, default: object) -> object:
    """The TOML value as the field's type, or FidelityError naming the field and what is valid."""
    if isinstance(default, str):
        choices = _CHOICES[key]
        if value not in choices:
            raise FidelityError(f"{where}.{key} = {value!r}; valid: {', '.join(repr(c) for c in choices)}")
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise FidelityError(f"{where}.{key} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise FidelityError(f"{where}.{key} must be a whole number of ticks >= 0, got {value!r}")
        return value
    if isinstance(default, float):
        if not _is_number(value) or not math.isfinite(value) or value < 0:
            raise FidelityError(f"{where}.{key} must be a finite number >= 0, got {value!r}")
        return float(value)
    raise AssertionError(f"no check for {type(default)}")  # a field type this loader does not know


def _check_ranges(where: str, c: object) -> None:
    """Limits beyond >= 0 (FidelityError naming the field)."""

    def need(ok: bool, key: str, valid: str) -> None:
        if not ok:
            raise FidelityError(f"{where}.{key} = {getattr(c, key)!r}; valid: {valid}")

    if isinstance(c, Encoders):
        need(c.resolution_rad > 0, "resolution_rad", "> 0 rad")
        need(c.velocity_cutoff_hz > 0, "velocity_cutoff_hz", "> 0 Hz")
    elif isinstance(c, BaseDynamics):
        need(c.velocity_time_constant_s > 0, "velocity_time_constant_s", "> 0 s")
        need(c.yaw_expansion >= 1, "yaw_expansion", ">= 1 (1: no yaw slip)")
        need(c.longitudinal_slip < 1, "longitudinal_slip", "in [0, 1)")
    elif isinstance(c, Localization):
        need(c.fix_period_s > 0, "fix_period_s", "> 0 s")
        need(0 < c.fix_gain <= 1, "fix_gain", "in (0, 1]")
        if c.estimator == "kalman":
            # zero noise would make the filter certain of a wrong model: its gain falls to nothing
            need(c.fix_noise_xy_m > 0, "fix_noise_xy_m", "> 0 m with estimator = 'kalman' (its R)")
            need(c.fix_noise_yaw_rad > 0, "fix_noise_yaw_rad", "> 0 rad with estimator = 'kalman' (its R)")
            need(c.start_std_m > 0, "start_std_m", "> 0 m")
            need(c.start_std_rad > 0, "start_std_rad", "> 0 rad")
            if c.estimate_slip:
                need(0 < c.speed_scale_std < 1, "speed_scale_std", "in (0, 1)")
                need(0 < c.yaw_rate_scale_std < 1, "yaw_rate_scale_std", "in (0, 1)")
                need(c.icr_x_std_m > 0, "icr_x_std_m", "> 0 m")
        if c.odometry_calibrated:
            need(
                c.estimator == "kalman" and c.estimate_slip,
                "odometry_calibrated",
                "false, or true with estimator = 'kalman' and estimate_slip = true (the slip states it starts)",
            )
    elif isinstance(c, ArmCompensation):
        # the discrete observer r_k = (1 - K_O dt) r_k-1 + K_O dt τ_d is smooth only while K_O dt < 1
        need(
            0 < c.observer_gain_per_s < 1000, "observer_gain_per_s", "in (0, 1000) 1/s (K_O dt < 1 at 1 kHz)"
        )
        need(c.observer_max_nm > 0, "observer_max_nm", "> 0 N·m")
    elif isinstance(c, Timing):
        need(c.arm_late_probability <= 1, "arm_late_probability", "in [0, 1]")
        need(c.base_late_probability <= 1, "base_late_probability", "in [0, 1]")
        need(c.arm_max_extra_ticks >= 1, "arm_max_extra_ticks", "a whole number >= 1")
        need(c.base_max_extra_ticks >= 1, "base_max_extra_ticks", "a whole number >= 1")


def parse_profile(data: dict, source: str = "<data>") -> FidelityProfile:
    """A FidelityProfile from parsed TOML (tables named as COMPONENTS, and `arm_compensation`; a missing
    table is off)."""
    tables = {**COMPONENTS, "arm_compensation": ArmCompensation}
    top = {"name", *tables}
    for key in data:
        if key not in top:
            raise FidelityError(f"{source}: unknown key {key!r}; valid: {', '.join(sorted(top))}")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise FidelityError(f"{source}: name must be a non-empty string, got {name!r}")
    parts = {}
    for comp, cls in tables.items():
        table = data.get(comp, {})
        where = f"{source} [{comp}]"
        if not isinstance(table, dict):
            raise FidelityError(f"{where} must be a table")
        defaults = cls()
        valid = [f.name for f in fields(cls)]
        kwargs = {}
        for key, value in table.items():
            if comp == "friction" and key in ("phi1", "phi2", "phi3"):
                raise FidelityError(
                    f"{where}: {key} is the robot's, not the profile's: give the arm's identified friction in "
                    f"its robot file's [friction] (sim/robots/__init__.py); valid here: {', '.join(valid)}"
                )
            if key not in valid:
                raise FidelityError(f"{where}: unknown key {key!r}; valid: {', '.join(valid)}")
            kwargs[key] = _check_value(where, key, value, getattr(defaults, key))
        parts[comp] = cls(**kwargs)
        _check_ranges(where, parts[comp])
    return FidelityProfile(name=name, source=source, **parts)


def profile_path(name_or_path: str | Path) -> Path:
    """The file of a named profile (PROFILES) or a path to a .toml file."""
    text = str(name_or_path)
    if text in PROFILES:
        return FIDELITY_DIR / f"{text}.toml"
    path = Path(text)
    if path.suffix == ".toml" and path.is_file():
        return path
    raise FidelityError(
        f"unknown fidelity profile {text!r}; valid: {', '.join(PROFILES)} or a path to a .toml file"
    )


def load_profile(
    name_or_path: str | Path = "ideal", off: tuple[str, ...] | list[str] = ()
) -> FidelityProfile:
    """Load a profile (FidelityError says what is wrong), less the components in `off`. A file parsed before
    in this process with the same text is not parsed again (the profile is immutable: shared)."""
    path = profile_path(name_or_path)
    text = path.read_text()
    key = (str(path), text)
    profile = _PARSED.get(key)
    if profile is None:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise FidelityError(f"{path}: not valid TOML: {exc}") from None
        profile = _PARSED[key] = parse_profile(data, str(path))
    return profile.without(*off)


# Every service of an in-process run loads the profile (5 times a run): a process parses a file once, and
# again when its text changes. The profile is frozen all through (scalars only): sharing it is safe.
# key: the path as named, the file's text; value: the profile it parses into
_PARSED: dict[tuple[str, str], FidelityProfile] = {}


def parse_off(text: str | None) -> tuple[str, ...]:
    """`--fidelity-off friction,encoders` as component names (FidelityError for an unknown one)."""
    names = tuple(s.strip() for s in (text or "").split(",") if s.strip())
    for c in names:
        if c not in COMPONENTS:
            raise FidelityError(f"unknown fidelity component {c!r}; valid: {', '.join(COMPONENTS)}")
    return names
