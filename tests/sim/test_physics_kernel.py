"""sim.tick_kernels.physics_step (SimCore.step's compiled part) against the Python step it replaced, kept
here as the reference: the truth of every tick to the bit, on the skid-steer (ideal and realistic: friction,
the velocity loop's lag and slip) and the omni base, through the arm's and the base's holds and (realistic) a q̇
set between steps (the friction's exponent sim_tick left for the step is then of another q̇)."""

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from sim.fidelity import load_profile
from sim.physics import SimCore
from sim.robot import load_robot
from sim.tick_kernels import F_SENSE, TB_FLAGS


class _Reference:
    """The Python step's base and arm numerics (the code physics_step replaced) on a core of its own."""

    def __init__(self, core: SimCore) -> None:
        self.core, self.prev = core, (0.0, 0.0, 0.0)  # the base's speeds kept in core._base, as the step did

    def step(self, tau_in: np.ndarray | None, cmd: tuple | None) -> tuple:
        c, d, m = self.core, self.core.data, self.core.model
        if tau_in is not None:
            c._accept_torque(tau_in)
        if cmd is not None:
            c._accept_base(cmd)
        b, arm = c._base, c._arm
        va = c._vadr_arm
        if c.tick - arm.last_tau_tick >= c._arm_timeout_ticks:
            vec, res = np.zeros(m.nv), np.zeros(m.nv)
            vec[va] = d.qvel[va]
            mujoco.mj_mulM(m, d, res, vec)
            tau = np.clip(d.qfrc_bias[va] - res[va] / c.config.hold_time_constant_s, -c._tau_max, c._tau_max)
        else:
            tau = arm.tau
        holding = c.tick - b.last_cmd_tick >= c._base_timeout_ticks
        (tv, tw), tvy = ((0.0, 0.0), 0.0) if holding else (b.cmd, b.cmd_vy)
        dv, dw = (c._dv_max, c._dw_max) if holding else (b.dv_step, b.dw_step)
        if c._omni:
            ev, evy = tv - b.v_mps, tvy - b.vy_mps
            gap = math.hypot(ev, evy)
            if gap <= dv:
                b.v_mps, b.vy_mps = tv, tvy
            else:
                b.v_mps += ev * dv / gap
                b.vy_mps += evy * dv / gap
        else:
            b.v_mps += min(max(tv - b.v_mps, -dv), dv)
        b.omega_radps += min(max(tw - b.omega_radps, -dw), dw)
        yaw = float(d.qpos[c._yaw_adr])
        d.ctrl[c._act_arm] = tau
        ax, ay, aw = c._act_base
        cy, sy = math.cos(yaw), math.sin(yaw)
        if c._omni:
            v, vy, w = b.v_mps, b.vy_mps, b.omega_radps
            if c._base_dyn is not None:
                g = c._lag_gain
                b.wheel_v += g * (v - b.wheel_v)
                b.wheel_vy += g * (vy - b.wheel_vy)
                b.wheel_w += g * (w - b.wheel_w)
                v, vy, w = b.wheel_v, b.wheel_vy, b.wheel_w
            d.ctrl[ax], d.ctrl[ay], d.ctrl[aw] = v * cy - vy * sy, v * sy + vy * cy, w
        elif c._base_dyn is None:
            d.ctrl[ax], d.ctrl[ay], d.ctrl[aw] = b.v_mps * cy, b.v_mps * sy, b.omega_radps
        else:
            bd, g = c._base_dyn, c._lag_gain
            b.wheel_v += g * (b.v_mps - b.wheel_v)
            b.wheel_w += g * (b.omega_radps - b.wheel_w)
            v = b.wheel_v * (1.0 - bd.longitudinal_slip)
            w = b.wheel_w / bd.yaw_expansion
            v_lat = -bd.icr_x_m * w
            d.ctrl[ax], d.ctrl[ay], d.ctrl[aw] = v * cy - v_lat * sy, v * sy + v_lat * cy, w
        if c._friction is not None:
            p1, neg_p2, p3, offset = c._friction
            d.qfrc_applied[va] = offset - p1 / (1.0 + np.exp(neg_p2 * (d.qvel[va] + p3)))
        mujoco.mj_step2(m, d)
        c.tick += 1
        mujoco.mj_step1(m, d)
        # the state read
        base, bvel = d.qpos[c._qadr_base].copy(), d.qvel[c._vadr_base].copy()
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[c._site])
        vx, vy, wz = bvel.tolist()
        cy, sy = math.cos(base[2]), math.sin(base[2])
        v_fwd, v_lat = vx * cy + vy * sy, vy * cy - vx * sy
        dt = c._dt_s
        accs = ((v_fwd - self.prev[0]) / dt, (wz - self.prev[1]) / dt, (v_lat - self.prev[2]) / dt)
        self.prev = (v_fwd, wz, v_lat)
        q, qd = d.qpos[c._qadr_arm].copy(), d.qvel[c._vadr_arm].copy()
        return (
            base,
            bvel,
            q,
            qd,
            np.array(tau, dtype=float),
            d.site_xpos[c._site].copy(),
            quat,
            v_fwd,
            wz,
            v_lat,
            accs,
        )


@pytest.mark.parametrize(("robot_name", "fidelity"), [("panda_scout", "ideal"), ("panda_scout", "realistic"),
                                                       ("ur5_omni", "realistic"), ("ur5_omni", "ideal")])  # fmt: skip
def test_physics_step_is_the_python_step(robot_name: str, fidelity: str) -> None:
    robot = load_robot(robot_name)
    profile = load_profile(fidelity, ["model_error"])  # the same model in both cores
    kernel = SimCore(robot=robot, profile=profile, base_start=np.array([0.2, -0.1, 0.5]))
    ref_core = SimCore(robot=robot, profile=profile, base_start=np.array([0.2, -0.1, 0.5]))
    ref = _Reference(ref_core)
    rng = np.random.default_rng(5)
    n = robot.n_joints
    omni = robot.base.kind == "omni"
    for k in range(400):
        # torques on most ticks, none for a while (the arm holds); base commands at 20 Hz, none for 150 ms
        tau = None if 120 <= k < 160 else 2.0 * rng.standard_normal(n)
        cmd = None
        if k % 50 == 0 and not 200 <= k < 350:
            cmd = (0.4 * rng.uniform(-1, 1), 0.6 * rng.uniform(-1, 1)) + (
                (0.2 * rng.uniform(-1, 1),) if omni else ()
            )
        if k == 250 and fidelity == "realistic":  # q̇ set between steps: the friction's exponent the kernel
            # left is stale, computed anew
            for c in (kernel, ref_core):
                c.data.qvel[c._vadr_arm] += 0.3
        st = kernel.step(tau, cmd)
        want = ref.step(tau, cmd)
        base, bvel, q, qd, applied, ee, quat, v_fwd, wz, v_lat, accs = want
        for got, exp in ((st.base_pose, base), (st.base_qvel, bvel), (st.q, q), (st.qd, qd), (st.tau, applied),
                         (st.ee_pos_m, ee), (st.ee_quat_wxyz, quat)):  # fmt: skip
            assert got.tobytes() == exp.tobytes(), k
        assert (st.base_v_mps, st.base_omega_radps, st.base_v_lateral_mps) == (v_fwd, wz, v_lat), k
        assert (st.base_acc_v_mps2, st.base_acc_omega_radps2, st.base_acc_lateral_mps2) == accs, k
    assert kernel.counters.arm_hold_events == 1 and kernel.counters.base_hold_events == 1  # both holds ran


def _python_sensing(core: SimCore) -> SimCore:
    """The core with its step's measurement left to sim.sensing.Sensing.measure (the code sim_tick's sensing
    replaced) on every tick."""
    core._tab[TB_FLAGS] &= ~F_SENSE
    core._sense_in_kernel = False
    return core


def _state_bits(st: object) -> list:
    """Every field of a SimState (and of its meas) as bytes or values, arrays with their shape."""
    out = []
    for v in (*st[:-1], *(st.meas or ())):
        out.append((v.shape, v.tobytes()) if isinstance(v, np.ndarray) else (type(v), v))
    return out


@pytest.mark.parametrize(
    ("off", "localization"),
    [([], {}), (["localization"], {}), (["encoders"], {}), (["timing", "base", "friction"], {}),
     ([], {"estimate_slip": False}), ([], {"estimator": "complementary"})],
)  # fmt: skip
def test_sim_tick_senses_as_the_sensing_does(off: list[str], localization: dict) -> None:
    """sim.tick_kernels.sim_tick's measurement (the encoders, the Kalman filter's predict and speeds, the
    forward kinematics) is Sensing.measure's to the bit, over a fix's ticks (the filter's update in numpy),
    an encoder block's end, the arm's and the base's holds, clamped, refused and listed torques."""
    profile = load_profile("realistic", off)
    profile = replace(profile, localization=replace(profile.localization, **localization))
    kernel, python = (SimCore(profile=profile, base_start=np.array([0.2, -0.1, 0.5])) for _ in range(2))
    _python_sensing(python)
    rng = np.random.default_rng(3)
    for k in range(420):
        tau = None if 120 <= k < 160 else 2.0 * rng.standard_normal(7)
        if tau is not None and k % 37 == 0:
            tau[k % 7] = (np.nan, 1e4, -1e4)[k % 3]  # refused (non-finite) or clamped
        if tau is not None and k % 41 == 0:
            tau = tau.tolist()  # not an array: numpy's conversion
        cmd = (0.4 * rng.uniform(-1, 1), 0.6 * rng.uniform(-1, 1)) if k % 50 == 0 and k < 300 else None
        st, want = kernel.step(tau, cmd), python.step(tau, cmd)
        assert _state_bits(st) == _state_bits(want), k
    assert kernel.counters == python.counters
    assert kernel.counters.torque_rejected > 0 and kernel.counters.torque_clamped > 0
    assert kernel.counters.arm_hold_events == 1 and kernel.counters.base_hold_events == 1
    if kernel._sensing is not None:
        assert kernel._sensing.state() == python._sensing.state()
