"""The arm controller's disturbance observer (services.arm.core.MomentumObserver) and its switch: it
follows the torque the controller's model does not explain, from the measured state and the applied
torque alone; off (the ideal profile), the controller's torques are exactly those without it."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.arm.closed_loop import run_closed_loop
from services.arm.core import (
    ArmController,
    ArmControllerError,
    MomentumObserver,
    measurement_from_sim,
)
from sim.fidelity import ArmCompensation, FidelityProfile, ModelError, load_profile
from sim.kinematics import ArmDynamics
from sim.model import dof_index
from sim.physics import SimConfig, SimCore
from sim.scenario import load_scenario

SPRAY = load_scenario("spray")  # its tool: a 0.6 kg spray gun on the flange
TOOL_ONLY = FidelityProfile(
    name="tool-only",
    model_error=ModelError(enabled=True, mass_rel_std=0.0, com_std_m=0.0, inertia_rel_std=0.0),
)
K_O = 50.0


def _sim(profile: FidelityProfile | None) -> SimCore:
    sc = SPRAY
    return SimCore(
        sc.build_model(), sc.base_start, sc.q_start, SimConfig(seed=0), profile=profile, tool=sc.tool
    )


def _observe(profile: FidelityProfile | None, n: int, base=(0.0, 0.0), wiggle_nm: float = 0.0):
    """Drive the plant of `profile` for n ticks: the nominal model's bias plus a joint-space PD (through
    the nominal M) to the start (and a sine of `wiggle_nm` on every joint), the base at `base` (v, ω); the observer on
    the nominal model at every state. Returns (residuals (n, 7), the true unmodelled torques (n, 7), the
    sim at the end)."""
    sim = _sim(profile)
    nominal = ArmDynamics(sim.nominal_model)
    vs_base, vs_arm = dof_index(sim.nominal_model)
    obs = MomentumObserver(K_O, max_nm=100.0)
    M = np.zeros((sim.nominal_model.nv, sim.nominal_model.nv))
    q0 = SPRAY.q_start.copy()
    st = sim.state
    rs, tds = [], []
    nu_prev = c_prev = None  # the last state's
    for k in range(n):
        nominal.forward(st.q, st.qd, st.base_pose, st.base_qvel)
        mujoco.mj_fullM(nominal.model, nominal.data, M)
        c = nominal.data.qfrc_bias[vs_arm].copy()
        r = obs.update(st.sim_time_ns * 1e-9, M[vs_arm], nominal.data.qvel.copy(), c, st.tau)
        rs.append(r.copy())
        # the truth, for the test: τ_d = M_nom ν̇ + c_nom - τ over the arm's rows, ν̇ the plant's last step
        if nu_prev is not None:
            nu_dot = (np.concatenate([st.base_qvel, st.qd]) - nu_prev) / 1e-3
            tds.append(M[vs_arm][:, np.r_[vs_base, vs_arm]] @ nu_dot + 0.5 * (c + c_prev) - st.tau)
        else:
            tds.append(np.zeros(7))
        nu_prev, c_prev = np.concatenate([st.base_qvel, st.qd]), c
        t = st.sim_time_ns * 1e-9
        pd = M[vs_arm][:, vs_arm] @ (400.0 * (q0 - st.q) - 40.0 * st.qd)  # a computed-torque joint PD
        tau = c + pd + wiggle_nm * np.sin(2 * np.pi * 1.5 * t + np.arange(7))
        st = sim.step(tau, base if k % 50 == 0 else None)
    return np.array(rs), np.array(tds), sim


def _filtered(td: np.ndarray) -> np.ndarray:
    """The first-order filter ṙ = K_O (τ_d - r), discretized per tick: what the observer should give."""
    out, r = np.zeros_like(td), np.zeros(7)
    for k in range(1, len(td)):
        r = r + K_O * 1e-3 * (td[k] - r)
        out[k] = r
    return out


def test_the_observer_converges_to_the_tool_s_gravity_at_rest():
    """A 0.6 kg tool the model lacks: once the arm settles, r is the torque the model misses,
    c_nom(q) - c_plant(q) (the tool's weight through the arm's Jacobian)."""
    rs, _, sim = _observe(TOOL_ONLY, 1500)
    st = sim.state
    assert np.abs(st.qd).max() < 1e-4  # settled
    # the oracle (the test's only: the observer never reads the plant's model)
    nominal, plant = ArmDynamics(sim.nominal_model), ArmDynamics(sim.model)
    _, c_nom = nominal.compute(st.q, np.zeros(7), st.base_pose, np.zeros(3))
    _, c_plant = plant.compute(st.q, np.zeros(7), st.base_pose, np.zeros(3))
    expected = c_nom - c_plant  # the plant needs c_plant, the model gives c_nom: τ_d = c_nom - c_plant
    assert np.abs(expected).max() > 1.0  # the tool is felt (N·m)
    np.testing.assert_allclose(rs[-1], expected, atol=0.02 * np.abs(expected).max())


@pytest.mark.parametrize("profile", [None, TOOL_ONLY], ids=["nominal", "tool"])
def test_the_observer_follows_the_unmodelled_torque_while_arm_and_base_move(profile):
    """Arm wiggling, base driving and turning: r is the first-order filter of the true unmodelled torque
    (zero on the nominal plant: the momentum, Ṁν and bias terms explain all of the motion)."""
    rs, tds, _ = _observe(profile, 1500, base=(0.2, 0.3), wiggle_nm=3.0)
    ref = _filtered(tds)
    scale = max(1.0, np.abs(ref[200:]).max())
    err = np.abs(rs[200:] - ref[200:]).max()
    print(f"max |r - filtered τ_d| = {err:.4f} N·m (scale {scale:.2f})")
    assert err < 0.03 * scale


def test_the_clip_does_not_wind_the_observer_up():
    """The output is clipped; the estimate inside is not, so once the load is back within the clip the
    output follows the unclipped filter (a wound-up integrator would first have to unwind)."""
    obs = MomentumObserver(K_O, max_nm=1.0)
    M, nu, c = np.hstack([np.zeros((7, 3)), np.eye(7)]), np.zeros(10), np.zeros(7)
    for k in range(400):  # a 3 N·m load on joint 1 (the arm held at rest: τ = -τ_d), twice the clip
        out = obs.update(k * 1e-3, M, nu, c, np.array([-3.0, 0, 0, 0, 0, 0, 0]))
    assert out[0] == pytest.approx(1.0) and obs.residual[0] == pytest.approx(3.0, rel=1e-6)
    for k in range(400, 440):  # the load falls to 0.5 N·m: r = 0.5 + 2.5 (1 - K_O dt)^n, below the clip
        out = obs.update(k * 1e-3, M, nu, c, np.array([-0.5, 0, 0, 0, 0, 0, 0]))
    assert out[0] == pytest.approx(0.5 + 2.5 * (1 - K_O * 1e-3) ** 40, rel=1e-6) and out[0] < 1.0


def test_a_gap_or_a_missing_torque_starts_the_observer_again():
    obs = MomentumObserver(K_O, max_nm=10.0)
    M, nu, c = np.hstack([np.zeros((7, 3)), np.eye(7)]), np.zeros(10), np.zeros(7)
    for k in range(100):
        obs.update(k * 1e-3, M, nu, c, -np.ones(7))
    assert obs.residual[0] > 0.9
    assert np.all(obs.update(0.5, M, nu, c, -np.ones(7)) == 0.0)  # 0.4 s later: a restart
    obs.update(0.501, M, nu, c, -np.ones(7))
    assert np.all(obs.update(0.502, M, nu, c, None) == 0.0)  # no applied torque reported
    with pytest.raises(ArmControllerError, match="gain_per_s"):
        MomentumObserver(0.0, 1.0)


def test_compensation_off_gives_today_s_torques_bit_for_bit():
    """The ideal profile's arm_compensation is off: no observer, and the torques equal a controller built
    without any compensation argument, tick for tick (the closed loop under the tool profile, so the state
    differs from the nominal one)."""
    off = load_profile("ideal").arm_compensation
    assert not off.enabled
    a = ArmController(SPRAY.trajectory, model=_sim(None).nominal_model)
    b = ArmController(SPRAY.trajectory, model=_sim(None).nominal_model, compensation=off)
    assert a.observer is None and b.observer is None
    sim = _sim(TOOL_ONLY)
    st = sim.state
    for _ in range(300):
        m = measurement_from_sim(st)
        ta, tb = a.step(m).tau, b.step(m).tau
        assert ta.tobytes() == tb.tobytes()
        st = sim.step(ta, (0.1, 0.1))
    with pytest.raises(ArmControllerError, match="ArmCompensation"):
        ArmController(SPRAY.trajectory, compensation={"enabled": True})


def test_the_observer_halves_the_tool_s_tracking_error():
    """Spray's trajectory with its 0.6 kg tool unmodelled (no other component): the compensation on cuts
    the EE error (scripted base, pure cores)."""
    on = FidelityProfile(
        name="tool-on", model_error=TOOL_ONLY.model_error, arm_compensation=ArmCompensation(enabled=True)
    )
    off = run_closed_loop(SPRAY, duration_s=3.0, profile=TOOL_ONLY).summary()
    with_obs = run_closed_loop(SPRAY, duration_s=3.0, profile=on).summary()
    print("EE RMS off / on [mm]:", off["ee_pos_err_rms_m"] * 1e3, with_obs["ee_pos_err_rms_m"] * 1e3)
    assert with_obs["ee_pos_err_rms_m"] < 0.5 * off["ee_pos_err_rms_m"]
