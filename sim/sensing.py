"""What the controllers read: the sim's truth through the fidelity profile's sensing components.

`Sensing.measure(...)` maps the true state after a tick to a `SensedState`:

* `encoders` on: q = quantize(q_true + n), n ~ N(0, noise_std_rad²) per joint, quantized to
  `resolution_rad`; q̇ from the differences of the measured q through libfranka's first-order low-pass
  (`franka::lowpassFilter`: y += g (x − y), g = dt / (dt + 1 / (2π f_c))). Off: q, q̇ are the truth.
* `localization` on: the base pose is wheel odometry, x += v_w cos(yaw) dt, y += v_w sin(yaw) dt,
  yaw += ω_w dt from the wheels' speeds (v_w, ω_w) through the nominal unicycle kinematics (so slip makes
  it drift), corrected by a localization fix every `fix_period_s`, fix = truth + N(0, σ²) per axis:
  `estimator = "kalman"`, the extended Kalman filter of sim/estimator.py (which may also estimate the
  skid-steer's slip k_v, k_w, x_icr; its fixes' yaw wrapped to (−π, π], as a localizer reports it), or
  `"complementary"`, estimate += gain (fix − estimate). The speeds are the wheels' times the estimated
  k_v, k_w (no lateral speed: odometry does not see it), the accelerations their differences. Off: the
  base is the truth.
* The EE pose is the forward kinematics of the measured q at the estimated base (what the controllers
  would compute); with both off it is the sim's own (never used: the sim publishes its truth then).

Each component draws from its own Generator (`component_rng(seed, "encoders")`, `"localization"`).
Pure: no MuJoCo data, no clock; the state it keeps is in `state()` for checkpoints.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim.errors import SimError
from sim.estimator import NOMINAL_SLIP, BaseKalman, KalmanParams
from sim.fidelity import FidelityProfile, Localization, component_rng
from sim.kinematics import ArmKinematics
from sim.robot import Robot
from sim.tick_kernels import SENSED_COV, SENSED_EE_POS, SENSED_EE_QUAT, SENSED_POSE, SENSED_SIZE, sensed_tick

_NO_P = np.zeros((3, 3))  # sensed_tick's covariance argument without a Kalman filter (not read)
ENC_BLOCK_ROWS = 256  # ticks of encoder draws made at once (one Generator call: the same draws, in order)


class SensedState(NamedTuple):
    """The measured and estimated state the controllers read (world frame for the base)."""

    q: np.ndarray  # (n,) rad, measured (n: the robot's arm joints)
    qd: np.ndarray  # (n,) rad/s, estimated
    base_pose: np.ndarray  # (3,) x m, y m, yaw rad, estimated
    base_v_mps: float
    base_omega_radps: float
    base_acc_v_mps2: float
    base_acc_omega_radps2: float
    base_v_lateral_mps: float
    base_acc_lateral_mps2: float
    ee_pos_m: np.ndarray  # (3,) FK of q at base_pose
    ee_quat_wxyz: np.ndarray  # (4,)
    base_pose_cov: np.ndarray | None = None  # (3, 3) the estimator's covariance of base_pose; None: none


class TrueBase(NamedTuple):
    """The sim's base after a tick (the truth the sensing starts from)."""

    pose: np.ndarray  # (3,) x m, y m, yaw rad
    v_mps: float
    omega_radps: float
    acc_v_mps2: float
    acc_omega_radps2: float
    v_lateral_mps: float
    acc_lateral_mps2: float


def quantize(x: np.ndarray, step: float) -> np.ndarray:
    """x rounded to the nearest multiple of step (half to even)."""
    return np.rint(x / step) * step  # np.round's values (it calls rint for 0 decimals), without its wrapper


def lowpass_gain(dt_s: float, cutoff_hz: float) -> float:
    """libfranka's first-order low-pass gain: dt / (dt + 1 / (2π f_c))."""
    return dt_s / (dt_s + 1.0 / (2.0 * math.pi * cutoff_hz))


class Sensing:
    """The encoders and the base estimate of one run (see the module docstring)."""

    def __init__(self, profile: FidelityProfile, seed: int, dt_s: float, robot: Robot) -> None:
        self.profile, self.dt_s = profile, dt_s
        self._n = robot.n_joints
        self.encoders = profile.encoders if profile.encoders.enabled else None
        self.localization = profile.localization if profile.localization.enabled else None
        self._enc_rng = component_rng(seed, "encoders")
        self._loc_rng = component_rng(seed, "localization")
        self._cal_rng = component_rng(seed, "odometry_calibration")
        self._kin = ArmKinematics(robot)
        self._enc_params = np.zeros(4)  # sensed_tick's (noise std, resolution, low-pass gain, dt)
        if self.encoders is not None:
            self._gain = lowpass_gain(dt_s, self.encoders.velocity_cutoff_hz)
            enc = self.encoders
            self._enc_params[:] = (enc.noise_std_rad, enc.resolution_rad, self._gain, dt_s)
        # the encoders' draws, ENC_BLOCK_ROWS ticks at a time (one row a tick): filling the block draws what
        # as many calls of n would, in the same order; `_enc_block_state` is the Generator's state before it
        self._enc_block = np.zeros((ENC_BLOCK_ROWS, self._n))
        self._enc_next = ENC_BLOCK_ROWS  # the next row to take (the block's end: draw a new one)
        self._enc_block_state: dict | None = None
        self._kf: BaseKalman | None = None
        if self.localization is not None:
            self._fix_ticks = max(1, int(round(self.localization.fix_period_s / dt_s)))
            if self.localization.estimator == "kalman":
                self._kf = BaseKalman(kalman_params(self.localization))
        self._kf_noise = self._kf.noise_densities if self._kf is not None else np.zeros(7)
        self.fixes = 0
        # the encoders' last q (valid with _has_prev) and filtered q̇; the base speeds of the last measurement:
        # buffers of their own for the life of the sensing (sim.tick_kernels.sim_tick writes them by address)
        self._q_prev = np.zeros(self._n)
        self._has_prev = False
        self._qd = np.zeros(self._n)
        self._pose = np.zeros(3)
        self._speeds = np.zeros(2)

    @property
    def active(self) -> bool:
        return self.encoders is not None or self.localization is not None

    def reset(self, q_true: np.ndarray, base_pose_true: np.ndarray) -> None:
        """At tick 0: the velocity filter at rest, the base estimate at the true start (a localized start)."""
        self._has_prev = False
        self._qd[:] = 0.0
        self._pose = np.array(base_pose_true, dtype=float)
        self._speeds[:] = 0.0
        self.fixes = 0
        if self._kf is not None:
            self._kf.reset(self._pose, self._start_slip())

    def _start_slip(self) -> tuple[float, float, float]:
        """The slip states' start (k_v, k_w, x_icr m): the nominal, or with `odometry_calibrated` the
        plant's slip plus a calibration error drawn on its own stream (the other streams keep their draws)."""
        loc = self.localization
        if loc is None or not loc.odometry_calibrated:
            return NOMINAL_SLIP
        bd = self.profile.base
        k_v, k_w, x_icr = (
            (1.0 - bd.longitudinal_slip, 1.0 / bd.yaw_expansion, bd.icr_x_m) if bd.enabled else NOMINAL_SLIP
        )
        e = self._cal_rng.standard_normal(3) * (loc.speed_scale_std, loc.yaw_rate_scale_std, loc.icr_x_std_m)
        return (k_v + float(e[0]), k_w + float(e[1]), x_icr + float(e[2]))

    def next_noise_row(self) -> int:
        """The row of `_enc_block` that holds this tick's encoder draws (a new block drawn when one is used
        up); encoders on only."""
        row = self._enc_next
        if row == ENC_BLOCK_ROWS:
            self._enc_block_state = self._enc_rng.bit_generator.state
            self._enc_rng.standard_normal(out=self._enc_block)  # row by row: standard_normal(n) per tick's
            row = 0
        self._enc_next = row + 1
        return row

    def _enc_rng_state(self) -> dict:
        """The encoders' Generator state as if each tick had drawn its own n (the block's rows taken)."""
        if self._enc_block_state is None:
            return self._enc_rng.bit_generator.state
        rng = np.random.Generator(type(self._enc_rng.bit_generator)())
        rng.bit_generator.state = self._enc_block_state
        rng.standard_normal(self._enc_next * self._n)
        return rng.bit_generator.state

    def tick_arrays(self) -> dict[str, np.ndarray]:
        """The buffers sim.tick_kernels.sim_tick reads and writes by address (SimCore._bind): valid until a
        `reset` or `set_state` (the filter's until its next fix)."""
        kin = self._kin
        arrays = {
            "enc_block": self._enc_block,
            "enc_params": self._enc_params,
            "q_prev": self._q_prev,
            "qd": self._qd,
            "kf_noise": self._kf_noise,
            "T_fixed": kin._T_fixed,
            "T_link7_ee": kin._T_link7_ee,
            "T_base_armbase": kin._T_base_armbase,
            "speeds": self._speeds,
        }
        if self._kf is not None:
            arrays["kf_x"], arrays["kf_P"] = self._kf.x, self._kf.P
        return arrays

    def measure(
        self,
        tick: int,
        q_true: np.ndarray,
        qd_true: np.ndarray,
        truth: TrueBase,
        wheel_v: float,
        wheel_w: float,
        noise_row: int | None = None,
    ) -> SensedState:
        """The sensed state after `tick` from the truth and the wheels' speeds (v_w m/s, ω_w rad/s);
        `noise_row`: the encoders' draws of this tick taken already (`next_noise_row`), else taken here.

        One compiled call (sim.tick_kernels.sensed_tick) takes the encoders, the filter's predict and the
        forward kinematics; the draws stay on the components' Generators here, and a fix's update (10 Hz)
        stays numpy's (its predict then goes alone, first). SimCore's step measures in its own kernel
        (sim.tick_kernels.sim_tick) but on a fix's ticks and with the complementary filter."""
        n, kf, dt = self._n, self._kf, self.dt_s
        out = np.empty(2 * n + SENSED_SIZE)  # fresh: the state's arrays are views of it
        encoders = self.encoders is not None
        has_prev = self._has_prev
        noise = self._enc_block[0]  # not read without encoders
        if encoders:
            noise = self._enc_block[self.next_noise_row() if noise_row is None else noise_row]
            self._has_prev = True
        predict = False
        if kf is not None:
            if tick > 0:
                if tick % self._fix_ticks == 0:
                    kf.predict(wheel_v * dt, wheel_w * dt)
                    self._fix_kalman(truth)
                else:
                    predict = True
            pose_src, P = kf.x, kf.P
        elif self.localization is not None:
            pose_src, P = self._estimate_complementary(tick, truth, wheel_v, wheel_w), _NO_P
        else:
            pose_src, P = truth.pose, _NO_P
        kin = self._kin
        sensed_tick(
            q_true,
            qd_true,
            encoders,
            noise,
            self._enc_params,
            self._q_prev,
            self._qd,
            has_prev,
            kf is not None,
            predict,
            pose_src,
            P,
            self._kf_noise,
            wheel_v * dt,
            wheel_w * dt,
            kin._T_fixed,
            kin._T_link7_ee,
            kin._T_base_armbase,
            out,
        )
        at = 2 * n
        pose = out[at + SENSED_POSE : at + SENSED_POSE + 3]
        if self.localization is None:
            base = (pose, truth.v_mps, truth.omega_radps, truth.acc_v_mps2, truth.acc_omega_radps2,
                    truth.v_lateral_mps, truth.acc_lateral_mps2)  # fmt: skip
        elif kf is not None:
            base = self._kalman_speeds(tick, pose, wheel_v, wheel_w)
        else:
            base = (pose, *self._complementary_speeds(tick, wheel_v, wheel_w))
        cov = None if kf is None else out[at + SENSED_COV :].reshape(3, 3)
        return SensedState(
            out[:n],
            out[n:at],
            *base,
            out[at + SENSED_EE_POS : at + SENSED_EE_POS + 3],
            out[at + SENSED_EE_QUAT : at + SENSED_EE_QUAT + 4],
            cov,
        )

    def _fix_kalman(self, truth: TrueBase) -> None:
        """A localization fix fused into the filter (its predict done)."""
        loc = self.localization
        n = self._loc_rng.standard_normal(3)  # the same draws as the complementary filter's
        sigma = np.array([loc.fix_noise_xy_m, loc.fix_noise_xy_m, loc.fix_noise_yaw_rad])
        fix = np.asarray(truth.pose, dtype=float) + sigma * n
        fix[2] = math.remainder(fix[2], 2.0 * math.pi)
        self._kf.update(fix, loc.fix_noise_xy_m, loc.fix_noise_yaw_rad)
        self.fixes += 1

    def _kalman_speeds(self, tick: int, pose: np.ndarray, wheel_v: float, wheel_w: float) -> tuple:
        """The filter's base: its pose (a copy of x[:3]), the wheels' speeds times its k_v, k_w, their
        differences."""
        kf, dt = self._kf, self.dt_s
        kv, kw = (float(kf.x[3]), float(kf.x[4])) if kf.n == 6 else (1.0, 1.0)  # x_icr moves the pose only:
        v, w = kv * wheel_v, kw * wheel_w  # the sideways speed stays odometry's 0
        v_prev, w_prev = self._speeds.tolist()
        self._speeds[0], self._speeds[1] = v, w
        self._pose = pose  # never changed in place: the state shares it
        acc_v, acc_w = ((v - v_prev) / dt, (w - w_prev) / dt) if tick > 0 else (0.0, 0.0)
        return pose, v, w, acc_v, acc_w, 0.0, 0.0

    def _estimate_complementary(
        self, tick: int, truth: TrueBase, wheel_v: float, wheel_w: float
    ) -> np.ndarray:
        """The complementary filter's pose after `tick` (its state `_pose` too)."""
        loc, dt = self.localization, self.dt_s
        x, y, yaw = (float(v) for v in self._pose)
        if tick > 0:
            x += wheel_v * math.cos(yaw) * dt
            y += wheel_v * math.sin(yaw) * dt
            yaw += wheel_w * dt
            if tick % self._fix_ticks == 0:
                n = self._loc_rng.standard_normal(3)
                tx, ty, tyaw = (float(v) for v in truth.pose)
                fx, fy = tx + loc.fix_noise_xy_m * n[0], ty + loc.fix_noise_xy_m * n[1]
                fyaw = tyaw + loc.fix_noise_yaw_rad * n[2]
                g = loc.fix_gain
                x += g * (fx - x)
                y += g * (fy - y)
                yaw += g * math.remainder(fyaw - yaw, 2.0 * math.pi)
                self.fixes += 1
        self._pose = np.array([x, y, yaw])
        return self._pose

    def _complementary_speeds(self, tick: int, wheel_v: float, wheel_w: float) -> tuple:
        dt = self.dt_s
        v_prev, w_prev = self._speeds.tolist()
        self._speeds[0], self._speeds[1] = wheel_v, wheel_w
        acc_v, acc_w = ((wheel_v - v_prev) / dt, (wheel_w - w_prev) / dt) if tick > 0 else (0.0, 0.0)
        return wheel_v, wheel_w, acc_v, acc_w, 0.0, 0.0

    def state(self) -> dict:
        """What decides the measurements to come (for checkpoints)."""
        return {
            "q_prev": self._q_prev.tolist() if self._has_prev else None,
            "qd": self._qd.tolist(),
            "pose": self._pose.tolist(),
            "speeds": self._speeds.tolist(),
            "fixes": self.fixes,
            "enc_rng": self._enc_rng_state(),
            "loc_rng": self._loc_rng.bit_generator.state,
            "kalman": None if self._kf is None else self._kf.state(),
        }

    def set_state(self, s: dict) -> None:
        # into the float64 buffers the kernels update in place
        self._has_prev = s["q_prev"] is not None
        if self._has_prev:
            self._q_prev[:] = s["q_prev"]
        self._qd[:], self._pose = s["qd"], np.array(s["pose"])
        self._speeds[:] = s["speeds"]
        self.fixes = int(s["fixes"])
        self._enc_rng.bit_generator.state = s["enc_rng"]
        self._enc_next, self._enc_block_state = ENC_BLOCK_ROWS, None  # the next tick draws a new block
        self._loc_rng.bit_generator.state = s["loc_rng"]
        if self._kf is not None:
            if s.get("kalman") is None:
                raise SimError(
                    "this sensing's base estimate is a Kalman filter; the state has none "
                    "(a checkpoint of another estimator or of an older version)"
                )
            self._kf.set_state(s["kalman"])


def kalman_params(loc: Localization) -> KalmanParams:
    """The filter's parameters from the profile's [localization] table."""
    return KalmanParams(*(getattr(loc, f) for f in KalmanParams._fields))
