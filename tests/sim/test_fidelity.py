"""Fidelity profiles as data: loading, the ablation's derived profiles, and every validation error."""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.arm.service import ArmSettings
from services.errors import ServicesError
from services.experiments.runner import RunSettings
from services.sim.core import SimServiceConfig
from sim.errors import SimError
from sim.fidelity import (
    COMPONENTS,
    FIDELITY_DIR,
    ArmCompensation,
    FidelityError,
    FidelityProfile,
    component_rng,
    load_profile,
    parse_off,
    parse_profile,
)
from sim.robot import load_robot

# Gaz et al., RA-L 2019, the Panda's friction parameters of the sigmoid model, joints 1..7
GAZ_PHI1 = (0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489)
GAZ_PHI2 = (5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336)
GAZ_PHI3 = (0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526)


def realistic_data() -> dict:
    return tomllib.loads((FIDELITY_DIR / "realistic.toml").read_text())


def test_ideal_has_every_component_off():
    p = load_profile("ideal")
    assert p.name == "ideal" and p.is_ideal and p.enabled_components == ()
    assert set(tomllib.loads((FIDELITY_DIR / "ideal.toml").read_text())) == {
        "name",
        *COMPONENTS,
        "arm_compensation",
    }
    assert not p.arm_compensation.enabled  # the arm controller as it always was


def test_realistic_switches_the_arm_s_compensation_on_and_ablations_keep_it():
    p = load_profile("realistic")
    assert p.arm_compensation == ArmCompensation(enabled=True, observer_gain_per_s=50.0, observer_max_nm=10.0)
    assert "arm_compensation" not in p.enabled_components  # the controller's side, not the plant's
    # an ablation changes the plant, not the controller
    assert load_profile("realistic", ["model_error", "friction"]).arm_compensation == p.arm_compensation
    assert FidelityProfile().arm_compensation == ArmCompensation(enabled=False)


def test_realistic_has_every_component_on_and_the_panda_gaz_friction():
    p = load_profile("realistic")
    assert p.enabled_components == tuple(COMPONENTS)
    f = load_robot().friction  # the values are the robot's (its robot file's [friction]), not the profile's
    assert (f.phi1, f.phi2, f.phi3) == (GAZ_PHI1, GAZ_PHI2, GAZ_PHI3) and "Gaz" in f.source
    assert p.timing.arm_max_extra_ticks == 1 and isinstance(p.timing.base_max_extra_ticks, int)


def test_profile_from_a_file_path(tmp_path: Path):
    f = tmp_path / "mine.toml"
    f.write_text("[friction]\nenabled = true\n")
    p = load_profile(str(f))
    assert p.name == "mine" and p.enabled_components == ("friction",)


def test_without_switches_off_only_the_named_components():
    p = load_profile("realistic")
    q = p.without("friction", "encoders")
    assert q.name == "realistic-no-friction-no-encoders"
    assert set(q.enabled_components) == set(COMPONENTS) - {"friction", "encoders"}
    assert q.friction == replace(p.friction, enabled=False)  # the values stay, only switched off
    assert load_profile("realistic", ["timing"]).enabled_components == tuple(
        c for c in COMPONENTS if c != "timing"
    )
    assert p.without() is p
    with pytest.raises(FidelityError, match="unknown fidelity component 'frction'; valid: friction"):
        p.without("frction")
    with pytest.raises(FidelityError, match="valid: friction, model_error"):
        parse_off("friction,slip")
    assert parse_off(" friction , base ") == ("friction", "base")


def test_friction_formula_at_a_few_velocities():
    f = load_robot().friction
    qd = np.array([0.0, 0.05, -0.05, 0.5, -1.0, 2.0, 0.01])
    p1, p2, p3 = (np.array(v) for v in (GAZ_PHI1, GAZ_PHI2, GAZ_PHI3))
    expected = p1 / (1 + np.exp(-p2 * (qd + p3))) - p1 / (1 + np.exp(-p2 * p3))
    np.testing.assert_allclose(f.torque(qd), expected, rtol=1e-12)
    assert f.torque(np.zeros(7)).tolist() == [0.0] * 7  # no friction at rest
    assert np.all(np.sign(f.torque(qd)[1:]) == np.sign(qd[1:]))  # τ_f has the velocity's sign
    # joint 4 saturates near φ1 (1.2794 N·m) minus its offset at high speed
    assert 0.5 < f.torque(np.full(7, 3.0))[3] < 1.2794


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d.update(speed=1), r"unknown key 'speed'; valid: .*friction"),
        (
            lambda d: d["encoders"].update(noise_std=1e-5),
            r"\[encoders\]: unknown key 'noise_std'; valid: enabled, resolution_rad",
        ),
        (
            lambda d: d["encoders"].update(noise_std_rad=-1e-5),
            r"encoders\]\.noise_std_rad must be a finite number >= 0",
        ),
        (
            lambda d: d["localization"].update(fix_noise_xy_m=-0.02),
            r"fix_noise_xy_m must be a finite number >= 0",
        ),
        (
            lambda d: d["base"].update(velocity_time_constant_s=-0.1),
            r"velocity_time_constant_s must be a finite number >= 0",
        ),
        (
            lambda d: d["base"].update(velocity_time_constant_s=0.0),
            r"velocity_time_constant_s = 0.0; valid: > 0 s",
        ),
        (
            lambda d: d["friction"].update(phi1=[0.5] * 7),
            r"friction\]: phi1 is the robot's, not the profile's: .*robot file's \[friction\]",
        ),
        (
            lambda d: d["timing"].update(arm_max_extra_ticks=1.5),
            r"arm_max_extra_ticks must be a whole number of ticks",
        ),
        (
            lambda d: d["timing"].update(base_max_extra_ticks=-2),
            r"base_max_extra_ticks must be a whole number of ticks >= 0",
        ),
        (
            lambda d: d["timing"].update(base_max_extra_ticks=0),
            r"base_max_extra_ticks = 0; valid: a whole number >= 1",
        ),
        (
            lambda d: d["timing"].update(arm_late_probability=1.5),
            r"arm_late_probability = 1.5; valid: in \[0, 1\]",
        ),
        (lambda d: d["friction"].update(enabled=1), r"friction\]\.enabled must be true or false"),
        (lambda d: d["encoders"].update(resolution_rad=True), r"resolution_rad must be a finite number"),
        (lambda d: d["localization"].update(fix_gain=0.0), r"fix_gain = 0.0; valid: in \(0, 1\]"),
        (lambda d: d["base"].update(yaw_expansion=0.9), r"yaw_expansion = 0.9; valid: >= 1"),
        (
            lambda d: d["localization"].update(estimator="ukf"),
            r"localization\]\.estimator = 'ukf'; valid: 'kalman', 'complementary'",
        ),
        (lambda d: d["localization"].update(estimator=1), r"estimator = 1; valid: 'kalman'"),
        (
            lambda d: d["localization"].update(process_noise=1e-5),
            r"\[localization\]: unknown key 'process_noise'; valid: .*estimator, fix_gain, long_var_m2_per_m",
        ),
        (
            lambda d: d["localization"].update(long_var_m2_per_m=-1e-5),
            r"long_var_m2_per_m must be a finite number >= 0",
        ),
        (
            lambda d: d["localization"].update(yaw_var_rad2_per_rad=float("nan")),
            r"yaw_var_rad2_per_rad must be a finite number >= 0",
        ),
        (lambda d: d["localization"].update(estimate_slip="yes"), r"estimate_slip must be true or false"),
        (
            lambda d: d["localization"].update(odometry_calibrated=True, estimate_slip=False),
            r"odometry_calibrated = True; valid: false, or true with estimator = 'kalman' and estimate_slip",
        ),
        (
            lambda d: d["localization"].update(odometry_calibrated=1),
            r"odometry_calibrated must be true or false",
        ),
        (
            lambda d: d["localization"].update(speed_scale_std=1.5),
            r"speed_scale_std = 1.5; valid: in \(0, 1\)",
        ),
        (lambda d: d["localization"].update(icr_x_std_m=0.0), r"icr_x_std_m = 0.0; valid: > 0 m"),
        (lambda d: d["localization"].update(start_std_rad=0.0), r"start_std_rad = 0.0; valid: > 0 rad"),
        (
            lambda d: d["localization"].update(fix_noise_xy_m=0.0),
            r"fix_noise_xy_m = 0.0; valid: > 0 m with estimator = 'kalman'",
        ),
        (lambda d: d.update(timing=3), r"\[timing\] must be a table"),
        (
            lambda d: d["arm_compensation"].update(observer_gain_per_s=0.0),
            r"\[arm_compensation\]\.observer_gain_per_s = 0.0; valid: in \(0, 1000\) 1/s",
        ),
        (
            lambda d: d["arm_compensation"].update(observer_gain_per_s=2000.0),
            r"observer_gain_per_s = 2000.0; valid: in \(0, 1000\) 1/s \(K_O dt < 1 at 1 kHz\)",
        ),
        (
            lambda d: d["arm_compensation"].update(observer_max_nm=-1.0),
            r"\[arm_compensation\]\.observer_max_nm must be a finite number >= 0",
        ),
        (
            lambda d: d["arm_compensation"].update(observer_max_nm=0.0),
            r"observer_max_nm = 0.0; valid: > 0 N·m",
        ),
        (
            lambda d: d["arm_compensation"].update(enabled="on"),
            r"arm_compensation\]\.enabled must be true or false",
        ),
        (
            lambda d: d["arm_compensation"].update(friction_model="gaz"),
            r"\[arm_compensation\]: unknown key 'friction_model'; valid: enabled, observer_gain_per_s",
        ),
        (lambda d: d.update(arm_compensation=1), r"\[arm_compensation\] must be a table"),
        (lambda d: d.update(name=""), r"name must be a non-empty string"),
    ],
)
def test_bad_profiles_name_the_field_and_what_is_valid(edit, match):
    data = realistic_data()
    edit(data)
    with pytest.raises(FidelityError, match=match):
        parse_profile(data, "bad.toml")


def test_the_complementary_estimator_needs_no_kalman_values():
    data = realistic_data()
    # (a calibrated odometry is the Kalman filter's slip states: off with them)
    data["localization"].update(
        estimator="complementary", fix_noise_xy_m=0.0, start_std_m=0.0, odometry_calibrated=False
    )
    loc = parse_profile(data, "ok.toml").localization  # exact fixes and no filter: nothing to refuse
    assert loc.estimator == "complementary" and loc.fix_gain == 0.1
    data = realistic_data()
    data["localization"].update(estimate_slip=False, icr_x_std_m=0.0, odometry_calibrated=False)
    assert not parse_profile(data, "ok.toml").localization.estimate_slip  # the slip priors are unused


def test_unknown_profile_and_bad_toml(tmp_path: Path):
    with pytest.raises(SimError, match="unknown fidelity profile 'exact'; valid: ideal, realistic"):
        load_profile("exact")
    f = tmp_path / "broken.toml"
    f.write_text("[friction\n")
    with pytest.raises(FidelityError, match="not valid TOML"):
        load_profile(f)


def test_services_refuse_a_bad_profile_before_running(tmp_path: Path):
    with pytest.raises(ServicesError, match="unknown fidelity profile"):
        SimServiceConfig(fidelity="nope")
    with pytest.raises(ServicesError, match="unknown fidelity component 'slip'"):
        SimServiceConfig(fidelity="realistic", fidelity_off=["slip"])
    bad = tmp_path / "neg.toml"
    bad.write_text("[encoders]\nenabled = true\nnoise_std_rad = -1.0\n")
    with pytest.raises(ServicesError, match="noise_std_rad must be a finite number >= 0"):
        RunSettings(fidelity=str(bad))
    assert (
        SimServiceConfig(fidelity="realistic", fidelity_off=["timing"]).profile().name
        == "realistic-no-timing"
    )
    # the arm takes the profile's arm_compensation, and refuses a bad one as the sim does
    gain = tmp_path / "gain.toml"
    gain.write_text("[arm_compensation]\nenabled = true\nobserver_gain_per_s = 5000.0\n")
    with pytest.raises(ServicesError, match=r"arm_compensation\]\.observer_gain_per_s = 5000.0; valid"):
        ArmSettings(fidelity=str(gain))
    with pytest.raises(ServicesError, match="unknown fidelity profile 'nope'"):
        ArmSettings(fidelity="nope")
    assert ArmSettings(fidelity="realistic").compensation().enabled
    assert not ArmSettings().compensation().enabled


def test_component_generators_depend_on_seed_and_name_only():
    a = component_rng(3, "encoders").standard_normal(4)
    assert np.array_equal(a, component_rng(3, "encoders").standard_normal(4))
    assert not np.array_equal(a, component_rng(4, "encoders").standard_normal(4))
    assert not np.array_equal(a, component_rng(3, "localization").standard_normal(4))
