"""The base pose estimators (sim/estimator.py, Sensing's localization): the Kalman filter against the
complementary one on a drive with slip, a fix across ±π, the state's round trip."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from sim.errors import SimError
from sim.estimator import BaseKalman
from sim.fidelity import FidelityProfile, Localization, load_profile
from sim.robot import load_robot
from sim.sensing import Sensing, TrueBase, kalman_params

DT_S = 1e-3
ROBOT = load_robot()
Q0 = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.8])
# the realistic base's slip (sim/fidelity/realistic.toml [base]): what the odometry does not know
SLIP, CHI, ICR_X_M = 0.02, 1.1, 0.02


def sensing(seed: int, **loc) -> Sensing:
    profile = FidelityProfile(name="test", localization=Localization(enabled=True, **loc))
    return Sensing(profile, seed, DT_S, ROBOT)


def slip_drive(seed: int, duration_s: float = 12.0):
    """Wheel speeds (v_w m/s, ω_w rad/s) per tick and the true poses of a skid-steer that slips by the ICR
    model (Mandow et al. 2007): forward (1 − s) v_w, yaw rate ω_w / χ, sideways −x_ICR ω."""
    rng = np.random.default_rng(seed)
    n = int(duration_s / DT_S)
    t = np.arange(n) * DT_S
    ph = rng.uniform(0.0, 2.0 * math.pi, 2)
    v_w = 0.2 + 0.1 * np.sin(2.0 * math.pi * t / 7.0 + ph[0])
    w_w = 0.3 * np.sin(2.0 * math.pi * t / 5.0 + ph[1])
    poses = np.zeros((n, 3))  # (n, 3)
    pose = np.array([0.0, 0.0, 3.0])  # yaw near π: the run crosses ±π
    poses[0] = pose
    for k in range(1, n):
        v, w = (1.0 - SLIP) * v_w[k], w_w[k] / CHI
        lat = -ICR_X_M * w
        c, s = math.cos(pose[2]), math.sin(pose[2])
        pose = pose + DT_S * np.array([v * c - lat * s, v * s + lat * c, w])
        poses[k] = pose
    return v_w, w_w, poses


def pose_errors(sens: Sensing, v_w, w_w, poses) -> np.ndarray:
    """|estimate − truth| per tick: xy [m] and yaw [rad] as (n, 2)."""
    sens.reset(Q0, poses[0])
    out = []
    for k in range(len(poses)):
        truth = TrueBase(poses[k], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        est = sens.measure(k, Q0, np.zeros(7), truth, float(v_w[k]), float(w_w[k])).base_pose
        d = est - poses[k]
        out.append((math.hypot(d[0], d[1]), abs(math.remainder(d[2], 2.0 * math.pi))))
    return np.array(out)


def test_kalman_beats_the_complementary_filter_on_a_drive_with_slip():
    for seed in range(3):
        drive = slip_drive(seed)
        # the same seed: the same fixes for both (they draw the same numbers)
        e_kf = pose_errors(sensing(seed), *drive)
        e_cf = pose_errors(sensing(seed, estimator="complementary"), *drive)
        rms_kf, rms_cf = np.sqrt(np.mean(e_kf**2, axis=0)), np.sqrt(np.mean(e_cf**2, axis=0))
        # at the EE, 0.8 m from the base (linear's reach), the yaw error is what the base's is, times 0.8 m
        ee_kf, ee_cf = (math.hypot(r[0], 0.8 * r[1]) for r in (rms_kf, rms_cf))
        assert ee_kf < 0.7 * ee_cf, (seed, rms_kf, rms_cf)
        assert rms_kf[1] < 0.5 * rms_cf[1], (seed, rms_kf, rms_cf)  # yaw: the slip's bias learnt
        assert rms_kf[0] < rms_cf[0], (seed, rms_kf, rms_cf)  # xy: no worse (the fixes' noise dominates)
        assert e_kf[:, 1].max() < 0.05  # the crossing of ±π is no jump (a wrong wrap would be ~6 rad)


def test_kalman_learns_the_slip_and_reports_the_corrected_speeds():
    v_w, w_w, poses = slip_drive(4, duration_s=20.0)
    sens = sensing(4)
    pose_errors(sens, v_w, w_w, poses)
    kv, kw, x_icr = sens._kf.slip
    assert kv == pytest.approx(1.0 - SLIP, abs=0.005)
    assert kw == pytest.approx(1.0 / CHI, abs=0.01)
    assert x_icr == pytest.approx(ICR_X_M, abs=0.015)
    truth = TrueBase(poses[-1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    m = sens.measure(len(poses) + 1, Q0, np.zeros(7), truth, 0.2, 0.1)  # not a fix tick
    assert m.base_v_mps == pytest.approx(kv * 0.2) and m.base_omega_radps == pytest.approx(kw * 0.1)
    # without the slip states the scales are the nominal ones: the wheels' speeds as they are
    sens3 = sensing(4, estimate_slip=False)
    sens3.reset(Q0, poses[0])
    m3 = sens3.measure(1, Q0, np.zeros(7), TrueBase(poses[0], 0, 0, 0, 0, 0, 0), 0.2, 0.1)
    assert (m3.base_v_mps, m3.base_omega_radps) == (0.2, 0.1)


def test_a_fix_across_plus_minus_pi_is_a_small_turn():
    kf = BaseKalman(kalman_params(Localization(enabled=True)))
    kf.reset(np.array([1.0, 2.0, math.pi - 0.01]))
    kf.P[:3, :3] = np.diag([0.02**2, 0.02**2, 0.02**2])  # as uncertain as a fix: gain ~1/2
    kf.update(np.array([1.0, 2.0, -math.pi + 0.01]), 0.02, 0.02)  # 0.02 rad further on, reported wrapped
    assert kf.pose[2] == pytest.approx(math.pi, abs=2e-3)  # halfway, across π: not back toward −π
    assert np.allclose(kf.pose[:2], [1.0, 2.0])
    # the estimate's yaw is continuous, as the odometry's: no wrap of its own after many turns
    kf.reset(np.array([0.0, 0.0, 0.0]))
    for _ in range(5000):
        kf.predict(0.0, 0.002)
    assert kf.pose[2] == pytest.approx(10.0 * kf.slip[1])
    assert np.all(np.linalg.eigvalsh(kf.P) > 0) and np.allclose(kf.P, kf.P.T)


def test_the_state_round_trips_and_the_run_continues_bit_for_bit():
    v_w, w_w, poses = slip_drive(1, duration_s=3.0)
    a = sensing(1)
    a.reset(Q0, poses[0])
    half = len(poses) // 2

    def run(s: Sensing, ks) -> np.ndarray:
        rows = []
        for k in ks:
            m = s.measure(k, Q0, np.zeros(7), TrueBase(poses[k], 0, 0, 0, 0, 0, 0), v_w[k], w_w[k])
            rows.append(np.concatenate([m.base_pose, [m.base_v_mps, m.base_omega_radps], m.ee_pos_m]))
        return np.array(rows)

    run(a, range(half))
    saved = json.loads(json.dumps(a.state()))  # what a checkpoint keeps (JSON)
    ref = run(a, range(half, len(poses)))
    b = sensing(1)
    b.reset(Q0, poses[0])
    b.set_state(saved)
    again = run(b, range(half, len(poses)))
    assert np.array_equal(ref.view(np.uint64), again.view(np.uint64))
    assert b.fixes == a.fixes and json.dumps(b.state()) == json.dumps(a.state())
    # a state of the other estimator is refused, naming why
    c = sensing(1, estimator="complementary")
    c.reset(Q0, poses[0])
    with pytest.raises(SimError, match="Kalman filter; the state has none"):
        a.set_state(c.state())
    with pytest.raises(SimError, match="filter of 3 states"):
        sensing(1, estimate_slip=False).set_state(saved)


def test_realistic_uses_the_kalman_filter_and_ideal_no_estimator():
    loc = load_profile("realistic").localization
    assert loc.enabled and loc.estimator == "kalman" and loc.estimate_slip
    assert not load_profile("ideal").localization.enabled  # ideal: no Sensing at all (test_fidelity_sim)
    assert replace(loc, estimator="complementary").fix_gain == 0.1


def test_a_calibrated_odometry_starts_at_the_plants_slip_within_its_sigma():
    """`odometry_calibrated`: the slip states start at the `base` component's slip plus an error drawn per
    seed with the *_std keys' 1σ (a robot calibrated on its floor), on a stream of its own: the fixes and
    the encoders draw what they draw without it."""
    sd = (0.0025, 0.0065, 0.0025)
    base = load_profile("realistic").base
    plant = np.array([1.0 - base.longitudinal_slip, 1.0 / base.yaw_expansion, base.icr_x_m])

    def calibrated(seed: int, on: bool = True) -> Sensing:
        loc = Localization(
            enabled=True,
            odometry_calibrated=on,
            speed_scale_std=sd[0],
            yaw_rate_scale_std=sd[1],
            icr_x_std_m=sd[2],
        )
        profile = FidelityProfile(name="test", base=base, localization=loc)
        sens = Sensing(profile, seed, DT_S, ROBOT)
        sens.reset(Q0, np.zeros(3))
        return sens

    errors = np.array([np.array(calibrated(seed)._kf.slip) - plant for seed in range(200)])
    z = errors / np.array(sd)
    # 200 draws of a unit normal per state: mean within ±0.3, RMS within [0.8, 1.2] (both > 4σ margins)
    assert np.all(np.abs(z.mean(axis=0)) < 0.3) and np.all(np.abs(np.sqrt((z**2).mean(axis=0)) - 1.0) < 0.2)
    assert np.allclose(np.sqrt(np.diag(calibrated(0)._kf.P)[3:]), sd, rtol=1e-12)  # the filter knows its σ
    assert len({tuple(e) for e in errors.tolist()}) == 200  # a draw per seed
    # the nominal start without it; and the same fix draws either way (the calibration has its own stream)
    off = calibrated(3, on=False)
    assert off._kf.slip == (1.0, 1.0, 0.0)
    on = calibrated(3)
    assert np.array_equal(off._loc_rng.standard_normal(5), on._loc_rng.standard_normal(5))
    assert np.array_equal(off._enc_rng.standard_normal(5), on._enc_rng.standard_normal(5))
    # with the base component off the plant has no slip: the calibration centres on the nominal one
    loc = Localization(enabled=True, odometry_calibrated=True)
    sens = Sensing(FidelityProfile(name="test", localization=loc), 5, DT_S, ROBOT)
    sens.reset(Q0, np.zeros(3))
    assert np.all(np.abs(np.array(sens._kf.slip) - (1.0, 1.0, 0.0)) < 5 * np.array([0.05, 0.15, 0.05]))
