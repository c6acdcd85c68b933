"""The arm controller's compiled step (services/arm/law_jit.py) against the numpy code it replaced: the same
torques, manipulability, errors and clamp flags to the bit, tick by tick, on a closed loop with the realistic
profile (its momentum observer on), with a posture target, paused, and near the damped (singular) branch."""

from __future__ import annotations

import hashlib
import math

import mujoco
import numpy as np
import pytest

from services.arm import law_jit
from services.arm.core import (
    ArmController,
    ArmGains,
    MomentumObserver,
    measurement_from_sim,
)
from sim.fidelity import load_profile
from sim.physics import SimConfig, SimCore
from sim.scenario import load_scenario
from sim.trajectory import Trajectory, Waypoint, quat_from_rpy, shepperd_wxyz


def _rotation_vector(R: list) -> tuple[float, float, float]:
    """The controller's rotation vector as it was in plain floats (rad, of a rotation matrix as nested
    lists): 2 log(q), q its unit quaternion with w >= 0; the kernel's reference."""
    w, x, y, z = shepperd_wxyz(R)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    w, x, y, z = w / n, x / n, y / n, z / n
    sv = math.sqrt(x * x + y * y + z * z)
    if sv < 1e-12:
        return 2.0 * x, 2.0 * y, 2.0 * z
    f = 2.0 * math.atan2(sv, w) / sv
    return f * x, f * y, f * z


class _NumpyObserver:
    """MomentumObserver.update as it was in numpy."""

    def __init__(self, gain_per_s: float, max_nm: float, n: int) -> None:
        self.gain_per_s, self.max_nm, self.n = gain_per_s, max_nm, n
        self._t_s = self._M = self._nu = self._c = None
        self._s, self.residual = np.zeros(n), np.zeros(n)

    def update(self, t_s, M_arm, nu, c_arm, tau_applied):
        p = M_arm @ nu
        dt = None if self._t_s is None else t_s - self._t_s
        if tau_applied is None or dt is None or not 0 < dt <= MomentumObserver.MAX_GAP_S:
            self._s = p.copy()
            self.residual = np.zeros(self.n)
        else:
            self._s += (tau_applied - 0.5 * (c_arm + self._c) + self.residual) * dt
            self._s += (M_arm - self._M) @ (0.5 * (nu + self._nu))
            self.residual = self.gain_per_s * (p - self._s)
        self._t_s = t_s
        self._M, self._nu, self._c = M_arm.copy(), nu.copy(), c_arm.copy()
        return np.minimum(np.maximum(self.residual, -self.max_nm), self.max_nm)


def _numpy_step(
    ctrl: ArmController, obs: _NumpyObserver | None, meas, t_s: float, q_posture=None, hold=False
):
    """ArmController.step as it was in numpy (its validation left out): (tau, H, pos_err, rot_err, clamped)."""
    n, g = ctrl.n_joints, ctrl.gains
    q, qd = np.asarray(meas.q, dtype=np.float64), np.asarray(meas.qd, dtype=np.float64)
    base_pose = np.asarray(meas.base_pose, dtype=np.float64)
    x_b, y_b, yaw_b = base_pose.tolist()
    v_b, w_b = float(meas.base_v_mps), float(meas.base_omega_radps)
    acc = ctrl.base_acceleration(meas.sim_time_ns * 1e-9, v_b, w_b)
    if meas.base_acc is not None and math.isfinite(meas.base_acc[0] + meas.base_acc[1]):
        acc = (float(meas.base_acc[0]), float(meas.base_acc[1]))
    u_b, ud_b = meas.base_lateral
    if not math.isfinite(u_b + ud_b):
        u_b = ud_b = 0.0
    rel, smp = ctrl._relative_reference(t_s, x_b, y_b, yaw_b, v_b, w_b, acc[0], acc[1], u_b, ud_b, hold=hold)
    c, s = math.cos(yaw_b), math.sin(yaw_b)
    bq = np.array([v_b * c - u_b * s, v_b * s + u_b * c, w_b])
    dyn = ctrl.dyn
    dyn.forward(q, qd, base_pose, bq)
    p_world_ee, R_world_ee, J_world = dyn.ee_kinematics()
    J = J_world.reshape(6, n)
    _, jdot_qd, H, grad_H, J_pinv = ctrl.kin.differential(J, qd)
    (px, py, pz), quat_d = smp[0], smp[1]
    ex, ey, ez = p_world_ee.tolist()
    dx, dy, dz = px - ex, py - ey, pz - ez
    rx, ry, rz = _rotation_vector((ctrl._R_world_d(quat_d) @ R_world_ee.T).tolist())
    e = np.array([dx, dy, dz, rx, ry, rz])
    xd_d, xdd_d = np.array(rel[3:9]), np.array(rel[9:15])
    xdd_ref = xdd_d + ctrl._kd * (xd_d - J @ qd) + ctrl._kp * e
    if ctrl.redundant:
        alpha = 0.0 if (q_posture is not None and ctrl.nullspace == "posture") else g.alpha
        null = ctrl.joint_limit_push(q) - g.beta * qd
        if alpha != 0.0:
            null += alpha * grad_H
        if q_posture is not None:
            null += g.k_posture * (q_posture - q)
    else:
        null = np.zeros(n)
    task = xdd_ref - jdot_qd - J @ null
    if J_pinv is not None and not H < g.singular_manip:
        qdd = null + J_pinv @ task
    else:
        A = J @ J.T
        if H < g.singular_manip:
            A += (g.damping_max**2) * (1.0 - (H / g.singular_manip) ** 2) * np.eye(6)
        qdd = null + J.T @ np.linalg.solve(A, task)
    a_fwd, a_side = acc[0] - w_b * u_b, ud_b + w_b * v_b
    ba = np.array([a_fwd * c - a_side * s, a_fwd * s + a_side * c, acc[1]])
    tau = dyn.torque_now(qdd, ba)
    if obs is not None:
        M = np.zeros((dyn.model.nv, dyn.model.nv))
        mujoco.mj_fullM(dyn.model, dyn.data, M)
        tau_applied = meas.tau_applied
        if tau_applied is not None:
            tau_applied = np.asarray(tau_applied, dtype=np.float64)
            if tau_applied.shape != (n,) or not np.isfinite(tau_applied).all():
                tau_applied = None
        vs = ctrl._vs_arm
        tau = tau - obs.update(
            meas.sim_time_ns * 1e-9, M[vs], dyn.data.qvel, dyn.data.qfrc_bias[vs], tau_applied
        )
    clamped = bool((np.abs(tau) > ctrl._tau_max).any())
    if clamped:
        tau = np.clip(tau, -ctrl._tau_max, ctrl._tau_max)
    return tau, H, math.sqrt(dx * dx + dy * dy + dz * dz), math.sqrt(rx * rx + ry * ry + rz * rz), clamped


def _compare(
    scenario: str, profile: str, ticks: int, gains: ArmGains | None = None, posture=None, hold_every=0
):
    """Drive the sim with the compiled controller; the numpy step on a twin sees every measurement too, and
    a third twin reads each state itself (`ArmController.step_state`)."""
    sc = load_scenario(scenario)
    prof = load_profile(profile)
    sim = SimCore(sc.build_model(), sc.base_start, sc.q_start, SimConfig(seed=0), profile=prof, tool=sc.tool)
    comp = prof.arm_compensation
    new = ArmController(
        sc.trajectory, gains, nullspace="posture" if posture is not None else "manip", compensation=comp
    )
    ref = ArmController(sc.trajectory, gains, nullspace=new.nullspace, compensation=comp)
    # the in-process runner's path, from the state's fields: the same torque
    via_state = ArmController(sc.trajectory, gains, nullspace=new.nullspace, compensation=comp)
    obs = None if new.observer is None else _NumpyObserver(comp.observer_gain_per_s, comp.observer_max_nm, 7)
    st = sim.state
    damped = clamped = 0
    for k in range(ticks):
        meas = measurement_from_sim(st)
        t_s = meas.sim_time_ns * 1e-9
        q_post = None if posture is None or k % 3 == 0 else posture + 0.01 * math.sin(k * 1e-2)
        hold = hold_every > 0 and k % hold_every == 0
        cmd = new.step(meas, t_s, q_post, hold=hold)
        tau, H, pos_err, rot_err, was_clamped = _numpy_step(ref, obs, meas, t_s, q_post, hold)
        assert cmd.tau.tobytes() == tau.tobytes(), f"tick {k}: {cmd.tau - tau}"
        assert via_state.step_state(st, t_s, q_post, hold=hold).tobytes() == tau.tobytes(), f"tick {k}"
        assert (cmd.manipulability, cmd.pos_err_m, cmd.rot_err_rad, cmd.clamped) == (
            H,
            pos_err,
            rot_err,
            was_clamped,
        )
        damped += H < new.gains.singular_manip
        clamped += was_clamped
        st = sim.step(cmd.tau, (0.2, 0.3) if k % 50 == 0 else None)
    return damped, clamped


def test_the_compiled_step_equals_the_numpy_step_under_the_realistic_profile():
    _compare("linear", "realistic", 400)


def test_the_compiled_step_equals_the_numpy_step_with_a_posture_target_and_pauses():
    sc = load_scenario("spray")
    _compare("spray", "ideal", 300, posture=sc.q_start.copy(), hold_every=7)


def test_the_compiled_step_equals_the_numpy_step_on_the_damped_branch():
    """singular_manip far above the arm's manipulability: every tick takes the damped least squares."""
    damped, clamped = _compare("inspection", "ideal", 200, gains=ArmGains(singular_manip=10.0))
    assert damped == 200


def test_the_compiled_step_equals_the_numpy_step_when_the_torque_clamps():
    """Stiff gains: the torque hits ±tau_max."""
    _, clamped = _compare(
        "linear", "ideal", 150, gains=ArmGains(kp_pos=4e5, kp_rot=4e5, kd_pos=2e3, kd_rot=2e3)
    )
    assert clamped > 0


def test_the_rotation_vector_kernel_equals_the_python_one():
    rng = np.random.default_rng(3)
    for _ in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
        assert law_jit.rotation_vector(*(v for row in R for v in row)) == _rotation_vector(R)
    assert shepperd_wxyz(np.eye(3).tolist())[0] == 1.0
    assert law_jit.rotation_vector(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0) == (0.0, 0.0, 0.0)


def test_the_relative_reference_kernel_equals_the_python_one():
    ctrl = ArmController(load_scenario("spray").trajectory)
    rng = np.random.default_rng(4)
    for t in np.linspace(0.0, 12.0, 300):
        base = tuple(float(v) for v in rng.normal(size=9))
        rel, smp = ctrl._relative_reference(t, *base)
        flat = tuple(v for i in (0, 2, 3, 4, 5) for v in smp[i])
        assert law_jit.relative_reference(flat, base, tuple(ctrl._t_base_A)) == rel


def test_the_observer_kernel_equals_the_numpy_observer():
    rng = np.random.default_rng(5)
    new, ref = MomentumObserver(50.0, 3.0, 7), _NumpyObserver(50.0, 3.0, 7)
    for k in range(300):
        M, nu, c = rng.normal(size=(7, 10)), rng.normal(size=10), rng.normal(size=7)
        tau = None if k % 37 == 0 else rng.normal(size=7)
        t = k * 1e-3 if k != 150 else 0.2  # a gap: it starts again
        out = new.update(t, M, nu, c, tau)
        assert out.tobytes() == ref.update(t, M, nu, c, tau).tobytes()
        assert new.residual.tobytes() == ref.residual.tobytes()


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_applied_torque_restarts_the_controller_s_observer(bad):
    sc = load_scenario("linear")
    prof = load_profile("realistic")
    ctrl = ArmController(sc.trajectory, compensation=prof.arm_compensation)
    sim = SimCore(sc.build_model(), sc.base_start, sc.q_start, SimConfig(seed=0), profile=prof, tool=sc.tool)
    st = sim.state
    for _ in range(5):
        st = sim.step(ctrl.step(measurement_from_sim(st)).tau)
    meas = measurement_from_sim(st)
    tau = np.array(meas.tau_applied, dtype=np.float64)
    tau[2] = bad
    ctrl.step(meas._replace(tau_applied=tau))
    assert not ctrl.observer.residual.any()  # r = 0: started again


def test_the_compiled_step_equals_the_numpy_step_paused_and_damped_on_a_compiled_lspb():
    """The linear scenario's LSPB (sampled inside the compiled step), paused every few ticks, every tick
    on the damped branch (law_jit.arm_finish after the solve), the realistic observer on."""
    damped, _ = _compare("linear", "realistic", 150, gains=ArmGains(singular_manip=10.0), hold_every=4)
    assert damped == 150


def test_the_lspb_sample_kernel_equals_sample_lists():
    from sim.trajectory import Trajectory, Waypoint

    rng = np.random.default_rng(6)
    quat = np.array([0.2, 0.9, -0.3, 0.1])
    for n_wp in (2, 3, 5):
        times = np.cumsum(rng.uniform(2.5, 4.0, size=n_wp)) - 1.0
        wps = [Waypoint(float(t), rng.normal(size=3), quat) for t in times]
        traj = Trajectory(wps, "lspb", blend_s=float(rng.uniform(0.3, 1.0)))
        table = traj.compiled_table()
        for t in np.concatenate([np.linspace(times[0] - 1.0, times[-1] + 1.0, 400), times]):
            pos, q, vel, omega, acc, alpha = traj.sample_lists(float(t))
            smp, quat_d = law_jit.lspb_sample(table, float(t))
            assert smp == (*pos, *vel, *omega, *acc, *alpha) and quat_d == tuple(q)
    sc = load_scenario("linear")
    assert sc.trajectory.compiled_table() is not None
    # the generators and the turning orientations it does not compile: sampled in Python
    assert load_scenario("spray").trajectory.compiled_table() is None
    assert load_scenario("inspection").trajectory.compiled_table() is None
    turning = [Waypoint(0.0, np.zeros(3), [1.0, 0, 0, 0]), Waypoint(4.0, np.ones(3), [0.0, 1.0, 0, 0])]
    assert Trajectory(turning, "lspb").compiled_table() is None


def _turning_trajectory(generator: str) -> Trajectory:
    """Four waypoints of a turning orientation (no compiled table: the Python sample)."""
    waypoints = [
        Waypoint(
            0.5 + 2.0 * i,
            np.array([0.5 + 0.1 * i, -0.2 + 0.15 * i, 0.6 - 0.05 * i]),
            quat_from_rpy(3.1 - 0.2 * i, 0.1 * i, 0.3 * i),
        )
        for i in range(4)
    ]
    return Trajectory(waypoints, generator)


# sha256 of ArmController._relative_reference's 15 floats and sample over 200 times and base states, as the
# Python formula gave them before it called the kernel (law_jit.relative_reference, the one formula since)
_RELATIVE_REFERENCE_DIGESTS = {
    "bspline": "f5f67c33ddff5ad3e9b8bd47464ea60bcb5f6db97a8868b9cf8981aafd947cda",
    "catmull_rom": "b86d12231fdb37c9d53e6b131b2acb69ad3bf0066e3980a441855d2e2fa1d8a6",
}


@pytest.mark.parametrize("generator", sorted(_RELATIVE_REFERENCE_DIGESTS))
def test_the_relative_reference_of_a_spline_is_unchanged_to_the_bit(generator):
    ctrl = ArmController(_turning_trajectory(generator))
    assert ctrl.trajectory.compiled_table() is None
    rng = np.random.default_rng(17)
    digest = hashlib.sha256()
    for k, t in enumerate(np.linspace(0.0, 7.5, 200)):
        base = tuple(float(v) for v in rng.normal(size=9))
        rel, smp = ctrl._relative_reference(float(t), *base, hold=k % 7 == 0)
        digest.update(np.array(rel).tobytes())
        for part in smp:
            digest.update(np.array(part, dtype=np.float64).tobytes())
    assert digest.hexdigest() == _RELATIVE_REFERENCE_DIGESTS[generator]


def test_the_plan_kernel_equals_numpy_s_interp():
    """JointPlanTrack.at's kernel (law_jit.plan_at) against np.interp per joint, to the bit: inside, at every
    row's time, at both ends and outside, on plans of 2 to 40 rows (huge values too)."""
    rng = np.random.default_rng(8)
    for m in (2, 3, 5, 11, 40):
        t = np.cumsum(rng.uniform(1e-3, 0.2, size=m))
        t -= t[0]
        q = rng.normal(size=(m, 7)) * (1e300 if m == 3 else 1.0)
        xs = np.concatenate((t, rng.uniform(-0.1, t[-1] + 0.1, size=200), [-1e-12, t[-1] * (1 + 1e-15)]))
        out = np.empty(7)
        for x in xs:
            law_jit.plan_at(t, q, float(x), out)
            want = np.array([np.interp(x, t, q[:, j]) for j in range(7)])
            assert out.tobytes() == want.tobytes(), (m, x)
