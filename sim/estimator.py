"""The base pose estimator of the `localization` component: an extended Kalman filter on wheel odometry and
localization fixes (what a real robot's stack runs, e.g. robot_localization's EKF): numpy, its 1 kHz
predict compiled (sim.tick_kernels.ekf_predict, the same floats as the numpy code).

State (world frame): x [m], y [m], yaw [rad], and with `estimate_slip` the skid-steer's slip as three
more: k_v (forward speed / the wheels' forward speed), k_w (yaw rate / the wheels' yaw rate) and x_icr [m]
(the ICRs' x in the base frame: lateral speed −x_icr ω), the instantaneous-centres-of-rotation model of
Mandow et al., "Experimental kinematics for wheeled skid-steer mobile robots", IROS 2007 (k_v = 1 − s,
k_w = 1 / χ). Random constants per run (a random walk: the floor changes) that the fixes make observable
while the base moves: odometry self-calibration (Martinelli et al., "Simultaneous localization and
odometry self calibration for mobile robot", Auton. Robots 2007; online ICR estimation: Pentzer et al.,
J. Field Robotics 2014).

Predict, per tick, with the odometry increments ds = v_w dt, dθ = ω_w dt (the nominal unicycle):

    dl = −x_icr k_w dθ (sideways),  x += k_v ds cos(yaw) − dl sin(yaw),
    y += k_v ds sin(yaw) + dl cos(yaw),  yaw += k_w dθ;  P = F P Fᵀ + Q,
    Q = R(yaw) diag(q_long |ds|, q_lat |ds|, q_yaw |dθ| + q_yaw_m |ds|) R(yaw)ᵀ
        (+ the slip states' random walks q_kv |ds|, q_kw |dθ|, q_icr |dθ|)

(the slip the odometry does not model as a variance per metre travelled and per radian turned, so it does
not depend on the tick). Update with each fix z = (x, y, yaw) + N(0, diag(σ_xy², σ_xy², σ_yaw²)):
H = [I₃ 0], the yaw innovation wrapped to (−π, π] (the estimate's yaw stays continuous), the Joseph form
for P (it stays symmetric and positive).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim.errors import SimError
from sim.tick_kernels import EKF_NOISE_FIELDS, ekf_predict

NOMINAL_SLIP = (1.0, 1.0, 0.0)  # (k_v, k_w, x_icr m): the nominal unicycle's odometry


class KalmanParams(NamedTuple):
    """Process noise [per metre / per radian], the start's uncertainty and the slip states' priors."""

    long_var_m2_per_m: float
    lat_var_m2_per_m: float
    yaw_var_rad2_per_rad: float
    yaw_var_rad2_per_m: float
    estimate_slip: bool
    speed_scale_std: float  # prior 1σ of k_v (about 1, or about the calibration's value)
    yaw_rate_scale_std: float  # prior 1σ of k_w (about 1, or the calibration's)
    icr_x_std_m: float  # prior 1σ of x_icr (about 0, or the calibration's) [m]
    speed_scale_var_per_m: float  # k_v's random walk [1/m]
    yaw_rate_scale_var_per_rad: float  # k_w's random walk [1/rad]
    icr_x_var_m2_per_rad: float  # x_icr's random walk [m²/rad]
    start_std_m: float  # 1σ of the start pose per axis [m]
    start_std_rad: float  # 1σ of the start yaw [rad]


class BaseKalman:
    """The EKF of the module docstring; `x` = (x, y, yaw[, k_v, k_w, x_icr]), `P` its covariance."""

    def __init__(self, params: KalmanParams) -> None:
        self.params = params
        self.n = 6 if params.estimate_slip else 3
        self.x = np.zeros(self.n)
        self.P = np.zeros((self.n, self.n))
        self._noise = np.array([getattr(params, f) for f in EKF_NOISE_FIELDS], dtype=np.float64)

    def reset(self, pose: np.ndarray, slip: tuple[float, float, float] = NOMINAL_SLIP) -> None:
        """The estimate at `pose` (x m, y m, yaw rad) with the start's uncertainty, the slip states at `slip`
        (k_v, k_w, x_icr m; default the nominal kinematics) with their priors' uncertainty."""
        p = self.params
        var = [p.start_std_m**2, p.start_std_m**2, p.start_std_rad**2]
        self.x = np.array(pose, dtype=float)
        if self.n == 6:
            self.x = np.concatenate([self.x, slip])
            var += [p.speed_scale_std**2, p.yaw_rate_scale_std**2, p.icr_x_std_m**2]
        self.P = np.diag(var)

    @property
    def noise_densities(self) -> np.ndarray:
        """The process noise densities (sim.tick_kernels.EKF_NOISE_FIELDS' order) the compiled predict takes."""
        return self._noise

    @property
    def pose(self) -> np.ndarray:
        return self.x[:3].copy()

    @property
    def slip(self) -> tuple[float, float, float]:
        """(k_v, k_w, x_icr m): the nominal (1, 1, 0) without the slip states."""
        return (float(self.x[3]), float(self.x[4]), float(self.x[5])) if self.n == 6 else (1.0, 1.0, 0.0)

    def predict(self, ds_m: float, dtheta_rad: float) -> None:
        """One tick of odometry: the wheels' forward distance ds [m] and yaw increment dθ [rad]."""
        ekf_predict(self.x, self.P, self._noise, ds_m, dtheta_rad)  # in place, compiled: numpy's floats

    def update(self, fix: np.ndarray, std_xy_m: float, std_yaw_rad: float) -> None:
        """Fuse one fix (x m, y m, yaw rad) of 1σ noise std_xy_m per axis and std_yaw_rad."""
        H = np.zeros((3, self.n))  # (3, n)
        H[:, :3] = np.eye(3)
        Rm = np.diag([std_xy_m**2, std_xy_m**2, std_yaw_rad**2])
        y = np.asarray(fix, dtype=float) - self.x[:3]
        y[2] = math.remainder(y[2], 2.0 * math.pi)  # a fix across ±π is a small turn, not 2π
        S = H @ self.P @ H.T + Rm
        K = np.linalg.solve(S, H @ self.P).T  # P Hᵀ S⁻¹ (S and P symmetric), (n, 3)
        self.x = self.x + K @ y  # yaw stays continuous, as the odometry's (the controllers unwrap nothing)
        A = np.eye(self.n) - K @ H
        self.P = A @ self.P @ A.T + K @ Rm @ K.T  # Joseph form

    def state(self) -> dict:
        return {"x": self.x.tolist(), "P": self.P.tolist()}

    def set_state(self, s: dict) -> None:
        x, P = np.array(s["x"], dtype=float), np.array(s["P"], dtype=float)
        if x.shape != (self.n,) or P.shape != (self.n, self.n):
            raise SimError(f"a Kalman state of shape {x.shape} for a filter of {self.n} states")
        self.x, self.P = x, P
