"""Each fidelity component's effect on SimCore in isolation; ideal is the exact sim bit for bit; seeds."""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from sim.errors import SimError
from sim.fidelity import (
    BaseDynamics,
    Encoders,
    FidelityProfile,
    Friction,
    Localization,
    ModelError,
    Timing,
    load_profile,
)
from sim.links import LateLink
from sim.physics import SimConfig, SimCore
from sim.robot import FLANGE_LINK, load_robot
from sim.scenario import load_scenario
from sim.sensing import Sensing, TrueBase, lowpass_gain

SCENARIO = load_scenario("linear")


def core(profile: FidelityProfile | None = None, seed: int = 0, scenario=SCENARIO) -> SimCore:
    return SimCore(
        scenario.build_model(), scenario.base_start, scenario.q_start, SimConfig(seed=seed), profile=profile,
        tool=scenario.tool,
    )  # fmt: skip


def only(**components) -> FidelityProfile:
    return FidelityProfile(name="test", **components)


def drive(sim: SimCore, n: int, seed: int = 1, base=(0.1, 0.05)) -> dict[str, np.ndarray]:
    """n ticks of random torques about gravity and a base command every 50 ticks; the arrays of the run."""
    rng = np.random.default_rng(seed)
    rows, meas = [], []
    st = sim.state
    for k in range(n):
        tau = sim.data.qfrc_bias[sim._vadr_arm] + rng.normal(0.0, 2.0, 7)
        st = sim.step(tau, base if k % 50 == 0 else None)
        rows.append(
            np.concatenate([st.q, st.qd, st.base_pose, st.base_qvel, st.ee_pos_m, st.ee_quat_wxyz, st.tau])
        )
        if st.meas is not None:
            meas.append(np.concatenate([st.meas.q, st.meas.qd, st.meas.base_pose, st.meas.ee_pos_m]))
    return {"truth": np.array(rows), "meas": np.array(meas)}


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def test_ideal_equals_no_profile_bit_for_bit():
    a = drive(core(None), 500)
    b = drive(core(load_profile("ideal")), 500)
    assert np.array_equal(bits(a["truth"]), bits(b["truth"]))
    assert a["meas"].size == 0 and b["meas"].size == 0  # nothing sensed: the controllers read the truth


def test_realistic_is_deterministic_per_seed():
    p = load_profile("realistic")
    a, b, c = drive(core(p, seed=5), 400), drive(core(p, seed=5), 400), drive(core(p, seed=6), 400)
    for key in ("truth", "meas"):
        assert np.array_equal(bits(a[key]), bits(b[key]))
        assert not np.array_equal(a[key], c[key])
    sim = core(p, seed=5)
    drive(sim, 100)
    sim.reset()  # a reset repeats the run: the Generators start again from the seed
    assert np.array_equal(bits(drive(sim, 400)["meas"]), bits(a["meas"]))


def test_snapshot_restore_continues_bit_for_bit_under_realistic():
    p = load_profile("realistic")
    sim = core(p, seed=2)
    drive(sim, 300)
    snap = sim.snapshot()
    ref = drive(sim, 200, seed=9)
    other = core(p, seed=2)
    other.restore(snap)
    again = drive(other, 200, seed=9)
    for key in ("truth", "meas"):
        assert np.array_equal(bits(ref[key]), bits(again[key]))
    with pytest.raises(SimError, match="this core is ideal"):
        core(None).restore(snap)
    with pytest.raises(SimError, match="this core runs 'realistic-no-timing'"):
        core(p.without("timing"), seed=2).restore(snap)


def test_friction_opposes_motion_with_the_gaz_torque():
    fr = load_robot().friction  # the Panda's (its robot file's [friction]: Gaz et al. 2019)
    with_f, without = core(only(friction=Friction(enabled=True))), core(None)
    qd0 = np.array([0.3, -0.2, 0.1, 0.4, -0.5, 0.2, 1.0])
    for sim in (with_f, without):
        sim.data.qvel[sim._vadr_arm] = qd0
        sim.step(sim.data.qfrc_bias[sim._vadr_arm].copy())
    applied = with_f.data.qfrc_applied[with_f._vadr_arm]
    np.testing.assert_allclose(applied, -fr.torque(qd0), rtol=1e-12)  # from the velocity the step started at
    assert np.all(np.sign(applied) == -np.sign(qd0))
    # the same torque: friction took momentum out along the motion, q̇0ᵀ M Δq̇ = q̇0ᵀ f dt < 0
    dv = np.zeros(without.model.nv)
    dv[without._vadr_arm] = with_f.state.qd - without.state.qd
    m_dv = np.zeros(without.model.nv)
    mujoco.mj_mulM(without.model, without.data, m_dv, dv)
    assert qd0 @ m_dv[without._vadr_arm] < 0
    assert np.all(without.data.qfrc_applied == 0)


def test_model_error_perturbs_the_plant_per_seed_and_keeps_the_nominal():
    me = ModelError(enabled=True)
    nominal = SCENARIO.build_model()
    a, b, c = (core(only(model_error=me), seed=s) for s in (1, 1, 2))
    ids = [nominal.body(n).id for n in load_robot().arm_links]  # panda_link1..7
    assert np.array_equal(a.nominal_model.body_mass, nominal.body_mass)  # the controllers' model is untouched
    assert not np.array_equal(a.model.body_mass[ids], nominal.body_mass[ids])
    assert np.array_equal(a.model.body_mass, b.model.body_mass) and np.array_equal(
        a.model.body_ipos, b.model.body_ipos
    )
    assert not np.array_equal(a.model.body_mass[ids], c.model.body_mass[ids])
    for m in (a.model, c.model):
        rel = m.body_mass[ids] / nominal.body_mass[ids]
        assert np.all((rel >= 0.5) & (rel <= 1.5))
        for i in ids:
            i1, i2, i3 = sorted(m.body_inertia[i])
            assert i1 > 0 and i3 <= i1 + i2  # positive definite, triangle inequality
        assert 0 < np.abs(m.body_ipos[ids] - nominal.body_ipos[ids]).max() < 0.05
    # linear carries no tool: the flange is as nominal; spray's gun is on the plant's flange only
    f = nominal.body(FLANGE_LINK).id
    assert a.model.body_mass[f] == nominal.body_mass[f]
    spray = load_scenario("spray")
    s = core(only(model_error=me), scenario=spray)
    assert s.model.body_mass[f] == pytest.approx(nominal.body_mass[f] + spray.tool.mass_kg)
    assert s.nominal_model.body_mass[f] == nominal.body_mass[f]
    no_tool = core(only(model_error=replace(me, unmodelled_tool=False)), scenario=spray)
    assert no_tool.model.body_mass[f] == nominal.body_mass[f]


def test_encoders_quantize_and_add_noise_of_the_documented_size():
    enc = Encoders(enabled=True, resolution_rad=1e-4, noise_std_rad=3e-4)
    sim = core(only(encoders=enc))
    err = []
    for _ in range(2000):
        st = sim.step(sim.data.qfrc_bias[sim._vadr_arm].copy())
        steps = st.meas.q / enc.resolution_rad
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)  # on the quantization grid
        err.append(st.meas.q - st.q)
    err = np.array(err)
    expected = math.sqrt(enc.noise_std_rad**2 + enc.resolution_rad**2 / 12)
    assert abs(err.std() / expected - 1) < 0.05
    assert abs(err.mean()) < 4 * expected / math.sqrt(err.size)
    # noise-free, the error is the rounding's alone: within half a step
    q = core(only(encoders=replace(enc, noise_std_rad=0.0))).step(np.zeros(7))
    assert np.abs(q.meas.q - q.q).max() <= enc.resolution_rad / 2 + 1e-15


def test_velocity_estimate_tracks_a_known_motion():
    from sim.robot import load_robot

    dt = 0.001
    s = Sensing(only(encoders=Encoders(enabled=True)), 0, dt, load_robot())
    q0 = SCENARIO.q_start
    s.reset(q0, np.zeros(3))
    base = TrueBase(np.zeros(3), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    amp, w = 0.3, 2 * math.pi * 1.0
    errs = []
    for k in range(1, 3000):
        t = k * dt
        q = q0 + amp * math.sin(w * t)
        qd = np.full(7, amp * w * math.cos(w * t))
        m = s.measure(k, q, qd, base, 0.0, 0.0)
        if k > 100:
            errs.append(m.qd - qd)
    rms = float(np.sqrt(np.mean(np.square(errs))))
    # the filter's lag (1/(2π·100 Hz) ≈ 1.6 ms) on a 1.9 rad/s swing plus the filtered noise
    assert rms < 0.03
    assert lowpass_gain(dt, 100.0) == pytest.approx(dt / (dt + 1 / (2 * math.pi * 100.0)))


def test_base_lag_step_response_has_the_time_constant():
    tau_s = 0.1
    bd = BaseDynamics(
        enabled=True, velocity_time_constant_s=tau_s, yaw_expansion=1.0, longitudinal_slip=0.0, icr_x_m=0.0
    )
    sim, ideal = core(only(base=bd)), core(None)
    v_cmd = sim.robot.base.a_max_mps2 * sim.config.timestep_s  # reached in one tick: a step
    v, v_ideal = [], []
    for _ in range(400):
        v.append(sim.step(None, (v_cmd, 0.0)).base_v_mps)
        v_ideal.append(ideal.step(None, (v_cmd, 0.0)).base_v_mps)
    v, v_ideal = np.array(v) / v_cmd, np.array(v_ideal) / v_cmd
    assert v_ideal[30] > 0.99  # the exact sim: only the actuators' ~5 ms servo
    t63 = (np.argmax(v >= 1 - math.exp(-1)) + 1) * 1e-3  # first tick past 63 %
    assert abs(t63 - tau_s) < 0.012  # the lag's time constant, plus the servo's few ms
    assert v[-1] == pytest.approx(1 - math.exp(-0.4 / tau_s), abs=0.03)


def test_slip_reduces_the_achieved_yaw_rate_and_adds_lateral_speed():
    bd = BaseDynamics(
        enabled=True, velocity_time_constant_s=0.005, yaw_expansion=1.25, longitudinal_slip=0.05, icr_x_m=0.05
    )
    sim, ideal = core(only(base=bd)), core(None)
    cmd = (0.2, 0.3)
    for _ in range(1500):
        st, si = sim.step(None, cmd), ideal.step(None, cmd)
    assert si.base_omega_radps == pytest.approx(0.3, rel=1e-3)
    assert st.base_omega_radps == pytest.approx(0.3 / 1.25, rel=1e-2)
    assert st.base_v_mps == pytest.approx(0.2 * 0.95, rel=1e-2)
    assert st.base_v_lateral_mps == pytest.approx(-0.05 * 0.3 / 1.25, rel=0.05)


def test_odometry_drifts_with_slip_and_the_localization_fix_bounds_it():
    bd = BaseDynamics(enabled=True)
    drift = only(base=bd, localization=Localization(enabled=True, fix_period_s=1e3))  # no fix in the run
    fixed = only(base=bd, localization=Localization(enabled=True))

    def pose_error(profile: FidelityProfile) -> np.ndarray:
        sim = core(profile, seed=3)
        out = []
        for k in range(8000):
            st = sim.step(None, (0.3, 0.2))
            if k % 500 == 499:
                out.append(np.hypot(*(st.meas.base_pose[:2] - st.base_pose[:2])))
        return np.array(out)

    e_drift, e_fixed = pose_error(drift), pose_error(fixed)
    assert e_drift[-1] > 0.05 and np.all(np.diff(e_drift[2:]) > 0)  # grows without a fix
    assert e_fixed.max() < 0.03 and e_fixed[-1] < e_drift[-1] / 3  # bounded by the fixes
    # the speeds the controllers see are the wheels' (no lateral speed: odometry does not see it)
    sim = core(fixed)
    for _ in range(300):
        st = sim.step(None, (0.3, 0.2))
    assert st.meas.base_v_lateral_mps == 0.0 and st.base_v_lateral_mps != 0.0
    assert st.meas.base_omega_radps > st.base_omega_radps  # the wheels turn faster than the base does


def test_late_link_delays_by_whole_ticks_and_drops_overtaken_commands():
    always = LateLink(1.0, 1, np.random.default_rng(0))
    assert always.push(0, 5, "a") == 6  # one tick late
    assert always.pop(5) is None and always.pop(6) == "a"
    never = LateLink(0.0, 3, np.random.default_rng(0))
    assert never.push(1, 7, "b") == 7 and never.pop(7) == "b"
    link = LateLink(0.3, 4, np.random.default_rng(1))
    released = [link.push(k, k, k) for k in range(2000)]
    extra = np.array(released) - np.arange(2000)
    assert set(extra.tolist()) <= {0, 1, 2, 3, 4} and abs((extra > 0).mean() - 0.3) < 0.04
    out = [link.pop(t) for t in range(2010)]
    got = [x for x in out if x is not None]
    assert got == sorted(got) and link.dropped == 2000 - len(got)  # in order; overtaken ones dropped
    assert link.late == int((extra > 0).sum())


@pytest.mark.parametrize("p_late", [0.02, 0.3, 1.0])
def test_late_link_draws_as_one_uniform_per_push(p_late: float) -> None:
    """The link's block of uniforms (sim.links.UNIFORM_BLOCK) gives the releases and the Generator state
    (`state()`, mid-block too) of a draw per push (the code it replaced), across blocks and late commands;
    a link restored from a mid-block state continues as the original."""
    link, rng = LateLink(p_late, 3, np.random.default_rng(4)), np.random.default_rng(4)
    for k in range(700):
        extra = 1 + int(rng.integers(3)) if rng.random() < p_late else 0
        assert link.push(k, k, (k,)) == k + extra, k
        link.pop(k)
        if k % 97 == 0:
            assert link.state()["rng"] == rng.bit_generator.state, k
    again = LateLink(p_late, 3, np.random.default_rng(99))
    again.set_state(link.state())
    assert [again.push(k, k, (k,)) for k in range(700, 900)] == [
        link.push(k, k, (k,)) for k in range(700, 900)
    ]


def test_timing_links_exist_only_with_the_component():
    assert core(None).arm_link is None and core(None).base_link is None
    sim = core(only(timing=Timing(enabled=True)))
    assert isinstance(sim.arm_link, LateLink) and isinstance(sim.base_link, LateLink)
