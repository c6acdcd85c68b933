"""The base models, discretized at the MPC step, and their Jacobians: the unicycle and the holonomic base.

State x = (x m, y m, yaw rad) in the world; input u = (v m/s, ω rad/s). The skid-steer Scout moves as a
unicycle. Discretization: the exact-heading midpoint rule over one step of `dt_s` seconds,

    x⁺ = x + v·dt·cos(yaw + ω·dt/2)
    y⁺ = y + v·dt·sin(yaw + ω·dt/2)
    yaw⁺ = yaw + ω·dt

second-order accurate (exact for straight lines and for the heading; its chord error on an arc of turn
angle θ = ω·dt is ~θ²/24 of the step length), smooth in (v, ω) with no special case at ω = 0, which
the exact arc formula needs. Yaw is not wrapped: a rollout stays continuous.

The omnidirectional (holonomic) base: input u = (vx m/s, vy m/s, ω rad/s), vx and vy in the base frame
(x forward, y to the left). The same midpoint rule, the body-frame velocity turned by the midpoint heading:

    x⁺ = x + dt·(vx·cos(yaw + ω·dt/2) − vy·sin(yaw + ω·dt/2))
    y⁺ = y + dt·(vx·sin(yaw + ω·dt/2) + vy·cos(yaw + ω·dt/2))
    yaw⁺ = yaw + ω·dt

(`omni_step`, `omni_jacobians`, `omni_rollout`). With vy = 0 it is the unicycle's step.

`BaseModel` is the pair a planner takes: NU, the input names, step / jacobians / rollout; `base_model(kind)`
picks it by the robot's base kind (sim.robot BASE_KINDS): "skid_steer" and "diff_drive" move as the
unicycle (`UNICYCLE`), "omni" as the holonomic base (`OMNI`). The yaw rate ω is the last input of both.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np

from services.planning.errors import PlanningError

NX = 3  # (x, y, yaw)
NU = 2  # (v, ω): the unicycle's; a BaseModel carries its own


def step(x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """One step of the discrete unicycle; x (..., 3), u (..., 2) broadcast; returns (..., 3)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    heading = x[..., 2] + 0.5 * dt_s * u[..., 1]
    one = x.shape == (NX,) and u.shape == (NU,)  # one pose (the MPC's prediction): no broadcast to work out
    out = np.empty(NX if one else np.broadcast_shapes(x.shape, u.shape[:-1] + (3,)))
    out[..., 0] = x[..., 0] + dt_s * u[..., 0] * np.cos(heading)
    out[..., 1] = x[..., 1] + dt_s * u[..., 0] * np.sin(heading)
    out[..., 2] = x[..., 2] + dt_s * u[..., 1]
    return out


def jacobians(x: np.ndarray, u: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂step/∂x (..., 3, 3) and B = ∂step/∂u (..., 3, 2) at (x, u)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    heading = x[..., 2] + 0.5 * dt_s * u[..., 1]
    c, s = np.cos(heading), np.sin(heading)
    if x.ndim == 2 and x.shape == (len(u), NX) and u.shape[1:] == (NU,):  # a trajectory (N, 3): compiled
        return _jacobians_kernel(u, c, s, float(dt_s))
    v = u[..., 0]
    batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    A = np.zeros(batch + (3, 3))
    A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0
    A[..., 0, 2] = -dt_s * v * s
    A[..., 1, 2] = dt_s * v * c
    B = np.zeros(batch + (3, 2))
    B[..., 0, 0] = dt_s * c
    B[..., 1, 0] = dt_s * s
    B[..., 0, 1] = -0.5 * dt_s * dt_s * v * s
    B[..., 1, 1] = 0.5 * dt_s * dt_s * v * c
    B[..., 2, 1] = dt_s
    return A, B


@numba.njit(cache=True)
def _jacobians_kernel(u, c, s, dt_s):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`jacobians` of N steps from cos and sin of their headings (numpy's: its cos may round otherwise
    than libm's), the products as its numpy expressions take them, left to right."""
    n = u.shape[0]
    A = np.zeros((n, 3, 3))
    B = np.zeros((n, 3, 2))
    for k in range(n):
        v = u[k, 0]
        A[k, 0, 0] = A[k, 1, 1] = A[k, 2, 2] = 1.0
        A[k, 0, 2] = -dt_s * v * s[k]
        A[k, 1, 2] = dt_s * v * c[k]
        B[k, 0, 0] = dt_s * c[k]
        B[k, 1, 0] = dt_s * s[k]
        B[k, 0, 1] = -0.5 * dt_s * dt_s * v * s[k]
        B[k, 1, 1] = 0.5 * dt_s * dt_s * v * c[k]
        B[k, 2, 1] = dt_s
    return A, B


def rollout(x0: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """States (N+1, 3) from x0 (3,) under inputs u (N, 2); row 0 is x0."""
    u = np.asarray(u, dtype=np.float64)
    x0 = np.asarray(x0, dtype=np.float64)
    if u.ndim == 2 and u.shape[1] == NU and x0.shape == (NX,):  # compiled: the same scalar maths
        return _rollout_kernel(x0, u, float(dt_s))
    xs = np.empty((len(u) + 1, NX))
    x, y, yaw = (float(v) for v in np.asarray(x0, dtype=np.float64))
    xs[0] = x, y, yaw
    for k, (v, w) in enumerate(u.tolist()):  # scalar maths: ~10x faster than numpy for 3-vectors
        heading = yaw + 0.5 * dt_s * w
        x += dt_s * v * math.cos(heading)
        y += dt_s * v * math.sin(heading)
        yaw += dt_s * w
        xs[k + 1] = x, y, yaw
    return xs


@numba.njit(cache=True)
def _rollout_kernel(x0, u, dt_s):  # noqa: ANN001, ANN202 - numba: the types of the call
    """`rollout`'s loop, operation for operation (libm's cos and sin, as math's)."""
    xs = np.empty((u.shape[0] + 1, NX))
    x, y, yaw = x0[0], x0[1], x0[2]
    xs[0, 0], xs[0, 1], xs[0, 2] = x, y, yaw
    for k in range(u.shape[0]):
        v, w = u[k, 0], u[k, 1]
        heading = yaw + 0.5 * dt_s * w
        x += dt_s * v * math.cos(heading)
        y += dt_s * v * math.sin(heading)
        yaw += dt_s * w
        xs[k + 1, 0], xs[k + 1, 1], xs[k + 1, 2] = x, y, yaw
    return xs


def condensed_sensitivity(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """G (N, 3, N, nu): ∂x_{k+1}/∂u_j of the linearized rollout, x_0 fixed; G[k, :, j] = 0 for j > k.

    A (N, 3, 3), B (N, 3, nu) (nu inputs of the base model) are the step Jacobians along the nominal trajectory (A[k] = ∂x_{k+1}/∂x_k).
    Recursion: G[k] = A[k] · G[k-1] with the new block G[k, :, k] = B[k]. Compiled (`_sensitivity_kernel`):
    the numpy recursion's 20 einsums cost ~15x its arithmetic; the products are summed in einsum's order.
    """
    A = np.ascontiguousarray(A, dtype=np.float64)
    B = np.ascontiguousarray(B, dtype=np.float64)
    if A.ndim != 3 or A.shape[1:] != (NX, NX) or B.ndim != 3 or B.shape[:2] != (len(A), NX):
        raise PlanningError(
            f"condensed_sensitivity: want A (N, 3, 3) and B (N, 3, nu), got {A.shape}, {B.shape}"
        )
    return _sensitivity_kernel(A, B)


@numba.njit(cache=True)
def _sensitivity_kernel(A, B):  # noqa: ANN001, ANN202 - numba: the types of the call
    n, nu = A.shape[0], B.shape[2]
    G = np.zeros((n, NX, n, nu))
    if n == 0:
        return G
    G[0, :, 0, :] = B[0]
    for k in range(1, n):
        for a in range(NX):
            for j in range(k):
                for c in range(nu):
                    acc = 0.0  # einsum's sum over b: from 0, in order
                    for b in range(NX):
                        acc += A[k, a, b] * G[k - 1, b, j, c]
                    G[k, a, j, c] = acc
        G[k, :, k, :] = B[k]
    return G


def omni_step(x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """One step of the discrete holonomic base; x (..., 3), u (..., 3) = (vx, vy, ω) broadcast; (..., 3)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    heading = x[..., 2] + 0.5 * dt_s * u[..., 2]
    c, s = np.cos(heading), np.sin(heading)
    out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (3,)))
    out[..., 0] = x[..., 0] + dt_s * (u[..., 0] * c - u[..., 1] * s)
    out[..., 1] = x[..., 1] + dt_s * (u[..., 0] * s + u[..., 1] * c)
    out[..., 2] = x[..., 2] + dt_s * u[..., 2]
    return out


def omni_jacobians(x: np.ndarray, u: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂omni_step/∂x (..., 3, 3) and B = ∂omni_step/∂u (..., 3, 3) at (x, u), u = (vx, vy, ω)."""
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    heading = x[..., 2] + 0.5 * dt_s * u[..., 2]
    c, s = np.cos(heading), np.sin(heading)
    vx, vy = u[..., 0], u[..., 1]
    dx_dh = -vx * s - vy * c  # ∂(world vx)/∂heading
    dy_dh = vx * c - vy * s
    batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    A = np.zeros(batch + (3, 3))
    A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0
    A[..., 0, 2] = dt_s * dx_dh
    A[..., 1, 2] = dt_s * dy_dh
    B = np.zeros(batch + (3, 3))
    B[..., 0, 0] = dt_s * c
    B[..., 1, 0] = dt_s * s
    B[..., 0, 1] = -dt_s * s
    B[..., 1, 1] = dt_s * c
    B[..., 0, 2] = 0.5 * dt_s * dt_s * dx_dh
    B[..., 1, 2] = 0.5 * dt_s * dt_s * dy_dh
    B[..., 2, 2] = dt_s
    return A, B


def omni_rollout(x0: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """States (N+1, 3) from x0 (3,) under holonomic inputs u (N, 3) = (vx, vy, ω); row 0 is x0."""
    u = np.asarray(u, dtype=np.float64)
    xs = np.empty((len(u) + 1, NX))
    x, y, yaw = (float(v) for v in np.asarray(x0, dtype=np.float64))
    xs[0] = x, y, yaw
    for k, (vx, vy, w) in enumerate(u.tolist()):  # scalar maths, as `rollout`
        heading = yaw + 0.5 * dt_s * w
        c, s = math.cos(heading), math.sin(heading)
        x += dt_s * (vx * c - vy * s)
        y += dt_s * (vx * s + vy * c)
        yaw += dt_s * w
        xs[k + 1] = x, y, yaw
    return xs


@dataclass(frozen=True)
class BaseModel:
    """A discrete base model: state (x m, y m, yaw rad), NU inputs named `inputs`, the last one ω [rad/s].

    `step(x, u, dt_s)`, `jacobians(x, u, dt_s)` -> (A, B) and `rollout(x0, u, dt_s)` -> (N+1, 3) as the
    unicycle's module functions. `linear` is how many inputs are planar speeds [m/s] (those before ω).
    """

    name: str  # "unicycle" | "omni"
    inputs: tuple[str, ...]  # e.g. ("v", "omega")
    step: Callable[[np.ndarray, np.ndarray, float], np.ndarray]
    jacobians: Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]]
    rollout: Callable[[np.ndarray, np.ndarray, float], np.ndarray]

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def linear(self) -> int:
        return self.nu - 1

    @property
    def holonomic(self) -> bool:
        return self.name == "omni"

    def per_input(self, forward: float, sideways: float, yaw: float) -> np.ndarray:
        """One value per input (nu,): (forward, yaw) for the unicycle, (forward, sideways, yaw) for omni."""
        return np.array([forward, sideways, yaw] if self.holonomic else [forward, yaw], dtype=np.float64)

    def input_from_twist(self, v_mps: float, vy_mps: float, omega_radps: float) -> np.ndarray:
        """The input (nu,) of a base twist: forward v and sideways vy (base frame) and ω; the unicycle
        takes (v, ω), vy is what it cannot command."""
        return self.per_input(v_mps, vy_mps, omega_radps)

    def twist_from_input(self, u: np.ndarray) -> tuple[float, float, float]:
        """(v m/s, vy m/s, ω rad/s) of an input (nu,); vy = 0 for the unicycle."""
        u = np.asarray(u, dtype=np.float64)
        if self.holonomic:
            return float(u[0]), float(u[1]), float(u[2])
        return float(u[0]), 0.0, float(u[1])


UNICYCLE = BaseModel("unicycle", ("v", "omega"), step, jacobians, rollout)
OMNI = BaseModel("omni", ("vx", "vy", "omega"), omni_step, omni_jacobians, omni_rollout)
MODEL_OF_KIND: dict[str, BaseModel] = {"skid_steer": UNICYCLE, "diff_drive": UNICYCLE, "omni": OMNI}
"""The base model of each robot base kind (sim.robot BASE_KINDS)."""


def base_model(kind: str) -> BaseModel:
    """The base model of a robot base kind ("skid_steer", "diff_drive": the unicycle; "omni": holonomic)."""
    try:
        return MODEL_OF_KIND[kind]
    except (KeyError, TypeError):
        raise PlanningError(
            f"base kind {kind!r} has no base model; valid: {', '.join(MODEL_OF_KIND)}"
        ) from None


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-π, π)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi
