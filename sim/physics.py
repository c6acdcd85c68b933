"""The physics core: MuJoCo at 1 kHz on the robot-and-scenario model, no bus, no clock.

`SimCore.step(arm_torque, base_cmd)` advances one physics tick and returns the new `SimState`. Its
inputs are this tick's fresh commands, or None when none came:

* arm torque (n,) [N·m] (n: the robot's arm joints, 7 on the Panda): non-finite or wrongly shaped -> rejected (counted, treated as none);
  beyond ±tau_max -> clamped (counted). A fresh torque is held (zero-order) until the next one.
* base command (v [m/s], ω [rad/s]): non-finite -> rejected; beyond the Scout's v / ω limits -> clamped.
  The base's unicycle speeds follow the command through its acceleration limits and drive the world-frame
  velocity actuators (vx = v cos yaw, vy = v sin yaw, yaw rate = ω): no lateral slip by construction.
  Commands that come at a steady rate (the MPC's 20 Hz) are interpolated, as a base driver's velocity
  smoother does: a new command is reached linearly over the interval since the previous one (at most
  `base_cmd_interp_max_s`), so the speeds ramp between commands instead of jumping to each at the
  acceleration limit; commands every tick, and the watchdog's stop, go at the acceleration limits.
  A command may carry a third value, the sideways speed vy [m/s] (base frame y): (v, ω, vy). A skid-steer
  or diff-drive base refuses a non-zero (or non-finite) vy: the command is rejected (counted in
  `base_rejected`), as a base that cannot move sideways must not drive as if it had.
* omni base (`robot.base.kind == "omni"`): the base-frame speeds (v, vy) and ω follow (v, ω, vy) through
  the same smoother; the planar speed is clamped to v_max and its change to a_max in any direction
  (BaseSpec), and the world-frame actuators get (v cos yaw − vy sin yaw, v sin yaw + vy cos yaw, ω). Under
  the fidelity `base` component the three speeds go through the velocity loop's lag, with no skid-steer
  slip (an omni base has no ICR); `localization` (a unicycle's wheel odometry) is off for it
  (`sim.fidelity.for_robot`, logged).

Watchdogs, in sim time: with no fresh torque for `arm_timeout_s` (5 ms) the arm holds (bias compensation
plus joint damping, `tau = c(q, q̇) - M q̇ / T_hold`, T_hold = 20 ms: the velocities decay, whatever
the link's inertia, as the Panda's own firmware holds); with no fresh base command
for `base_timeout_s` (100 ms) the base stops (decelerating within its limits). Both show in the state.

Step order (MuJoCo's split step): the state returned after tick k has its kinematics and bias forces
computed (mj_step1); the next `step` sets the controls and integrates (mj_step2), then runs mj_step1 for
tick k + 1. `sim_time_ns = tick * dt_ns` exactly (integer), so runs compare bit for bit. From the input
checks on, a step is one compiled call (sim.tick_kernels.sim_tick, its arrays by address: the torque's
check (a (n,) float64 array's; another type or shape goes through numpy's conversion first), the watchdogs,
physics_step's hold, base speeds, controls, friction, MuJoCo's mj_step2 and mj_step1 through
sim/mj_native.py and state read, then the measurement: sensed_tick and the filter's speeds, but on a
localization fix's ticks and with the complementary filter, which stay `Sensing.measure`'s), the numpy
code's operations in its order, so the same floats (tests/sim/test_physics_kernel.py). The friction's
exp() and the random draws stay numpy's, before the call.

Fidelity (`profile`, sim/fidelity.py; default `ideal`: none of this runs, the sim is the exact one):
the plant side lives here, for the robot's own arm: the profile is first `sim.fidelity.for_robot`'s (a
component the robot cannot have is off, logged once: `fidelity_notes`). `friction`: −τ_f(q̇) of the
robot's identified friction (its robot file's [friction]; the Panda's is Gaz et al. 2019's) on the arm's
joints through `qfrc_applied`, from the velocities at the start of the step. `model_error`: the core's
model is a copy of the given one with the inertials of the bodies the arm's joints move
(`robot.arm_links`) perturbed per seed and the scenario's `tool` on the robot's flange (`flange_link`);
the given (nominal) model stays as `nominal_model`, for the controllers. `base`: the unicycle speeds above
go through a first-order lag (the Scout's velocity loop: the wheels' speeds), then skid-steer slip (ICR
model: yaw rate / χ, forward speed × (1 − s), lateral speed −x_ICR ω) before they drive the actuators.
The measurement side is `sim.sensing.Sensing`: with `encoders` or `localization` on, each state carries
`meas`, what the controllers read. `timing`: `arm_link` and `base_link` (sim.links.LateLink) for the
service to pass the commands through.

Randomness: `seed` drives the optional start perturbation (`q_noise_rad`) and each fidelity component
through its own Generator (`component_rng(seed, name)`); equal seeds give identical runs.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from dataclasses import astuple, dataclass, field
from typing import NamedTuple

import mujoco
import numpy as np

from sim import tick_kernels as tk
from sim.errors import SimError
from sim.fidelity import FidelityProfile, component_rng, for_robot
from sim.links import LateLink
from sim.model import (
    EE_SITE,
    attach_payload,
    build_model,
    dof_index,
    index_slice,
    perturb_arm_inertials,
    qpos_index,
)
from sim.robot import Robot, load_robot
from sim.sensing import SensedState, Sensing, TrueBase
from sim.tick_kernels import (
    B_FRESH,
    B_HAS_PREV,
    B_TAU,
    BASE_ACC_LAT,
    BASE_ACC_V,
    BASE_CMD_V,
    BASE_CMD_VY,
    BASE_CMD_W,
    BASE_DV_STEP,
    BASE_DW_STEP,
    BASE_PREV_LAT,
    BASE_PREV_V,
    BASE_SIZE,
    BASE_V,
    BASE_VY,
    BASE_W,
    BASE_WHEEL_V,
    BASE_WHEEL_VY,
    BASE_WHEEL_W,
    C_DT,
    C_DV_MAX,
    C_DW_MAX,
    C_HOLD_T,
    C_ICR_X,
    C_LAG_GAIN,
    C_LONG_SLIP,
    C_SIZE,
    C_YAW_EXPANSION,
    CODE_ARM_HOLD,
    CODE_BASE_HOLD,
    CODE_CLAMPED,
    CODE_COUNTED,
    CODE_FRICTION_STALE,
    CODE_REJECTED,
    CODE_UNSENSED,
    F_BASE_DYN,
    F_ENCODERS,
    F_FRICTION,
    F_KALMAN,
    F_OMNI,
    F_SENSE,
    I_ACT_ARM,
    I_ACT_W,
    I_ACT_X,
    I_ACT_Y,
    I_DOF_ARM,
    I_DOF_BASE,
    I_QPOS_ARM,
    I_QPOS_BASE,
    I_SIZE,
    I_YAW,
    OUT_BASE,
    OUT_BVEL,
    OUT_Q,
    SENSED_COV,
    SENSED_EE_POS,
    SENSED_EE_QUAT,
    SENSED_POSE,
    SENSED_SIZE,
    TB_ARM_TIMEOUT,
    TB_BASE_TIMEOUT,
    TB_ENC_ROWS,
    TB_FIX_TICKS,
    TB_FLAGS,
    TB_IDX,
    TB_KF_N,
    TB_KF_P,
    TB_KF_X,
    TB_N,
    TB_NQ,
    TB_NU,
    TB_NV,
    TB_SIZE,
    TORQUE_NONFINITE,
    TORQUE_OK,
    friction_exponent,
    read_state,
    sim_tick,
    tick_out_size,
    tick_state_size,
    torque_status,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SimConfig:
    """Physics and safety settings (times in s of sim time)."""

    timestep_s: float = 0.001
    arm_timeout_s: float = 0.005
    base_timeout_s: float = 0.100
    hold_time_constant_s: float = 0.02  # the hold damps joint velocities with this time constant
    seed: int = 0
    q_noise_rad: float = 0.0  # std of a seeded perturbation of the start q
    base_cmd_interp_max_s: float = 0.1  # ramp a base command over its interval up to this long; 0 = off

    def __post_init__(self) -> None:
        if not self.timestep_s > 0:
            raise SimError(f"timestep_s must be > 0, got {self.timestep_s}")
        for name in ("arm_timeout_s", "base_timeout_s"):
            ticks = getattr(self, name) / self.timestep_s
            if ticks < 1 or abs(ticks - round(ticks)) > 1e-9:
                raise SimError(
                    f"{name} = {getattr(self, name)} s must be a whole number (>= 1) of physics steps "
                    f"of {self.timestep_s} s"
                )
        if not self.hold_time_constant_s > 0 or self.q_noise_rad < 0:
            raise SimError("hold_time_constant_s must be > 0 and q_noise_rad >= 0")
        if not (math.isfinite(self.base_cmd_interp_max_s) and self.base_cmd_interp_max_s >= 0):
            raise SimError(f"base_cmd_interp_max_s must be >= 0 s, got {self.base_cmd_interp_max_s}")

    @property
    def dt_ns(self) -> int:
        return int(round(self.timestep_s * 1e9))

    @property
    def arm_timeout_ticks(self) -> int:
        return int(round(self.arm_timeout_s / self.timestep_s))

    @property
    def base_timeout_ticks(self) -> int:
        return int(round(self.base_timeout_s / self.timestep_s))


@dataclass
class SimCounters:
    """Bad and stale input, counted since the start."""

    torque_rejected: int = 0  # non-finite or wrong shape: not applied
    torque_clamped: int = 0  # beyond ±tau_max: clamped
    base_rejected: int = 0
    base_clamped: int = 0
    arm_hold_ticks: int = 0  # ticks spent holding the arm
    base_hold_ticks: int = 0
    arm_hold_events: int = 0  # transitions into hold
    base_hold_events: int = 0

    @property
    def rejected_total(self) -> int:
        """What RobotState.rejected_commands reports: rejected plus clamped commands."""
        return self.torque_rejected + self.torque_clamped + self.base_rejected + self.base_clamped

    def as_dict(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.__dict__.items()}


SNAPSHOT_VERSION = 1  # of SimCore.snapshot's layout
_F64 = np.dtype(np.float64)
_new_tuple = tuple.__new__  # a NamedTuple from its fields' tuple, without its Python __new__ (per tick)


def _meas_field(v: object) -> object:
    """A SensedState field from its JSON form: an array, a float or None (no covariance)."""
    return np.array(v) if isinstance(v, list) else None if v is None else float(v)


def base_command(v_mps: float, omega_radps: float, vy_mps: float = 0.0) -> tuple[float, ...]:
    """The `SimCore.step` base command of a base twist: (v, ω) when vy = 0 (what every base takes), else
    (v, ω, vy) (an omni base's; a skid-steer or diff-drive sim rejects it)."""
    if vy_mps == 0.0:
        return (float(v_mps), float(omega_radps))
    return (float(v_mps), float(omega_radps), float(vy_mps))


class SimState(NamedTuple):
    """The measured state after a tick. World frame unless named; arrays are fresh (views of one buffer of
    this state's own, its `meas`'s arrays too: nothing else writes them)."""

    tick: int
    sim_time_ns: int
    base_pose: np.ndarray  # (3,) x m, y m, yaw rad
    base_qvel: np.ndarray  # (3,) world vx m/s, vy m/s, yaw rate rad/s
    base_v_mps: float  # forward speed
    base_omega_radps: float
    q: np.ndarray  # (n,) rad (n: the robot's arm joints)
    qd: np.ndarray  # (n,) rad/s
    tau: np.ndarray  # (n,) N·m applied during the tick that led here
    ee_pos_m: np.ndarray  # (3,)
    ee_quat_wxyz: np.ndarray  # (4,)
    arm_holding: bool
    base_holding: bool
    rejected_commands: int
    contacts: int = 0  # active robot contacts (arm-base, arm-obstacle, base-obstacle) after the tick
    base_acc_v_mps2: float = 0.0  # forward acceleration of the base over the step that led here
    base_acc_omega_radps2: float = 0.0  # yaw acceleration over that step
    # sideways speed (base frame y) and its change over the step: the velocity servos lag a turning
    # heading, so the base slips a little, as a skid-steer does; a controller that takes v and ω alone
    # for the base's twist misses it (µm of EE error at 0.3 rad/s)
    base_v_lateral_mps: float = 0.0
    base_acc_lateral_mps2: float = 0.0
    # what the controllers read when the fidelity profile senses (encoders, localization); None: the truth
    meas: SensedState | None = None


def _slot(i: int, doc: str) -> property:
    """A float of `_Base.f` as an attribute."""

    def get(self: _Base) -> float:
        return float(self.f[i])

    def put(self: _Base, value: float) -> None:
        self.f[i] = value

    return property(get, put, doc=doc)


class _Base:
    """The base's command state, in one float64 array (`f`, sim.tick_kernels' BASE_* slots) that the
    step's kernel reads and writes; the attributes read and write it."""

    __slots__ = ("f", "last_cmd_tick")

    def __init__(
        self,
        v_mps: float = 0.0,
        omega_radps: float = 0.0,
        cmd: tuple[float, float] = (0.0, 0.0),
        last_cmd_tick: int = -(10**12),
        dv_step: float = 0.0,
        dw_step: float = 0.0,
    ) -> None:
        self.f = np.zeros(BASE_SIZE)
        self.v_mps, self.omega_radps, self.cmd = v_mps, omega_radps, cmd
        self.dv_step, self.dw_step = dv_step, dw_step
        self.last_cmd_tick = last_cmd_tick

    v_mps = _slot(BASE_V, "the unicycle's forward speed [m/s]")
    omega_radps = _slot(BASE_W, "its yaw rate [rad/s]")
    # per-tick speed steps toward `cmd` (m/s, rad/s): the acceleration limits, or less while interpolating;
    # on an omni base dv_step bounds the planar speed's change (v, vy) in any direction
    dv_step = _slot(BASE_DV_STEP, "the forward speed's step per tick toward the command [m/s]")
    dw_step = _slot(BASE_DW_STEP, "the yaw rate's step per tick [rad/s]")
    # the wheels' speeds behind the velocity loop's lag (fidelity `base` on), before the slip
    wheel_v = _slot(BASE_WHEEL_V, "the wheels' forward speed [m/s]")
    wheel_w = _slot(BASE_WHEEL_W, "the wheels' yaw rate [rad/s]")
    # an omni base's sideways speed (base frame y) [m/s], its command and its lagged speed
    vy_mps = _slot(BASE_VY, "an omni base's sideways speed [m/s]")
    cmd_vy = _slot(BASE_CMD_VY, "its command [m/s]")
    wheel_vy = _slot(BASE_WHEEL_VY, "its lagged speed [m/s]")

    @property
    def cmd(self) -> tuple[float, float]:
        """The command (v m/s, ω rad/s) the speeds follow."""
        return (float(self.f[BASE_CMD_V]), float(self.f[BASE_CMD_W]))

    @cmd.setter
    def cmd(self, value: tuple[float, float]) -> None:
        self.f[BASE_CMD_V], self.f[BASE_CMD_W] = value


@dataclass
class _Arm:
    tau: np.ndarray = field(default_factory=lambda: np.zeros(7))
    last_tau_tick: int = -(10**12)


class SimCore:
    """MuJoCo physics for the robot (and a scenario's obstacles), stepped one tick at a time.

    Args:
        model: the compiled model (e.g. `Scenario.build_model()`); default: robot on a floor.
        base_start: (x m, y m, yaw rad) at tick 0.
        q_start: (n,) arm joints [rad] at tick 0 (default: the robot's home).
        config: physics and safety settings (its seed seeds the fidelity components too).
        robot: limits (tau_max, base limits).
        profile: the fidelity profile (default: ideal, the exact sim), as it applies to `robot`
            (`sim.fidelity.for_robot`: what it switched off is in `fidelity_notes`, each logged once).
        tool: what the flange carries (the scenario's); in the plant only under `model_error` with
            `unmodelled_tool`.
    """

    def __init__(
        self,
        model: mujoco.MjModel | None = None,
        base_start: np.ndarray | None = None,
        q_start: np.ndarray | None = None,
        config: SimConfig | None = None,
        robot: Robot | None = None,
        profile: FidelityProfile | None = None,
        tool: object | None = None,
    ) -> None:
        self.robot = robot or load_robot()
        self.config = config or SimConfig()
        self.profile, self.fidelity_notes = for_robot(profile or FidelityProfile(), self.robot)
        for note in self.fidelity_notes:
            log.warning(note)
        self.tool = tool
        self.model = model if model is not None else build_model(self.robot, self.config.timestep_s)
        self.nominal_model = self.model  # what the controllers' models are
        me = self.profile.model_error
        if me.enabled:
            self.model = copy.deepcopy(self.model)
            rng = component_rng(self.config.seed, "model_error")
            perturb_arm_inertials(
                self.model, rng, me.mass_rel_std, me.com_std_m, me.inertia_rel_std, self.robot.arm_links
            )
            if me.unmodelled_tool and tool is not None:
                attach_payload(
                    self.model, self.robot.flange_link, tool.mass_kg, tool.com_m, tool.inertia_kgm2
                )
        if abs(self.model.opt.timestep - self.config.timestep_s) > 1e-12:
            raise SimError(
                f"model timestep {self.model.opt.timestep} s differs from SimConfig.timestep_s "
                f"{self.config.timestep_s} s"
            )
        self.data = mujoco.MjData(self.model)
        # slices where the addresses are contiguous (they are in the robot's model): cheaper per tick
        self._qadr_base, self._qadr_arm = (index_slice(a) for a in qpos_index(self.model, self.robot))
        self._vadr_base, self._vadr_arm = (index_slice(a) for a in dof_index(self.model, self.robot))
        self._yaw_adr = int(qpos_index(self.model, self.robot)[0][2])
        self._site = self.model.site(EE_SITE).id
        # MuJoCo's arrays, looked up once (each `data.x` makes a new numpy view): the same memory for the
        # data's life (mj_resetData and mj_setState write into it)
        d = self.data
        self._qpos, self._qvel, self._ctrl, self._qfrc_applied = d.qpos, d.qvel, d.ctrl, d.qfrc_applied
        self._ee_xpos, self._ee_xmat = d.site_xpos[self._site], d.site_xmat[self._site]
        names = [self.model.actuator(i).name for i in range(self.model.nu)]
        self._act_arm = index_slice(np.array([names.index(f"tau_{j.name}") for j in self.robot.joints]))
        self._act_base = [names.index(f"vel_{n}") for n in ("base_x", "base_y", "base_yaw")]
        self._tau_max = np.asarray(self.robot.tau_max, dtype=np.float64)
        self._n_joints = self.robot.n_joints
        # the watchdogs' limits [ticks], read every tick (the config is frozen)
        self._arm_timeout_ticks = self.config.arm_timeout_ticks
        self._base_timeout_ticks = self.config.base_timeout_ticks
        self._hold_vec = np.zeros(self.model.nv)
        self._hold_out = np.zeros(self.model.nv)
        b = self.robot.base
        self._omni = b.kind == "omni"
        self._v_max, self._w_max = b.v_max_mps, b.omega_max_radps
        self._dv_max = b.a_max_mps2 * self.config.timestep_s
        self._dw_max = b.alpha_max_radps2 * self.config.timestep_s
        self._interp_max_ticks = int(round(self.config.base_cmd_interp_max_s / self.config.timestep_s))
        self._dt_ns = self.config.dt_ns
        self._dt_s = self.config.timestep_s
        self._base_start = np.zeros(3) if base_start is None else np.asarray(base_start, dtype=float)
        self._q_start = self.robot.q_home if q_start is None else self.robot.check_q(q_start)
        fr = self.robot.friction  # the robot's identified friction (for_robot: the component is off without)
        self._friction: tuple[np.ndarray, ...] | None = None
        if self.profile.friction.enabled:
            p1, p2, p3 = (np.array(v, dtype=float) for v in (fr.phi1, fr.phi2, fr.phi3))
            self._friction = (p1, -p2, p3, p1 / (1.0 + np.exp(-p2 * p3)))  # -φ2 once: step's (-φ2) · (q̇ + φ3)
            self._friction_buf = np.empty(len(p1))
            self._dof_arm = np.asarray(dof_index(self.model, self.robot)[1], dtype=np.int64)
        bd = self.profile.base
        self._base_dyn = bd if bd.enabled else None
        if bd.enabled:
            self._lag_gain = 1.0 - math.exp(-self._dt_s / bd.velocity_time_constant_s)
        self._setup_step_kernel()
        self.reset()

    def _setup_step_kernel(self) -> None:
        """What sim.tick_kernels.physics_step takes besides the state: the MuJoCo addresses (contiguous
        runs: the robot's model has them so), the constants, the buffers."""
        runs = {
            "the base's qpos": self._qadr_base,
            "the arm's qpos": self._qadr_arm,
            "the base's dofs": self._vadr_base,
            "the arm's dofs": self._vadr_arm,
            "the arm's actuators": self._act_arm,
        }
        for what, run in runs.items():
            if not isinstance(run, slice):
                raise SimError(
                    f"{what} are not contiguous in the model ({run}): the step kernel needs them so"
                )
        idx = np.zeros(I_SIZE, dtype=np.int64)
        idx[I_QPOS_BASE], idx[I_QPOS_ARM] = self._qadr_base.start, self._qadr_arm.start
        idx[I_DOF_BASE], idx[I_DOF_ARM] = self._vadr_base.start, self._vadr_arm.start
        idx[I_YAW], idx[I_ACT_ARM] = self._yaw_adr, self._act_arm.start
        idx[I_ACT_X], idx[I_ACT_Y], idx[I_ACT_W] = self._act_base
        self._step_idx = idx
        consts = np.zeros(C_SIZE)
        consts[C_DV_MAX], consts[C_DW_MAX], consts[C_DT] = self._dv_max, self._dw_max, self._dt_s
        consts[C_HOLD_T] = self.config.hold_time_constant_s
        if self._base_dyn is not None:
            bd = self._base_dyn
            consts[C_LAG_GAIN] = self._lag_gain
            consts[C_LONG_SLIP], consts[C_YAW_EXPANSION], consts[C_ICR_X] = (
                bd.longitudinal_slip,
                bd.yaw_expansion,
                bd.icr_x_m,
            )
        self._step_consts = consts
        if self._friction is None:
            self._friction_buf = np.zeros(self._n_joints)  # not read
        # the next step's friction exponent (sim_tick leaves it) and the arm's q̇ it is of
        self._fr_exponent, self._fr_qvel = np.zeros(self._n_joints), np.zeros(self._n_joints)
        self._qfrc_bias = self.data.qfrc_bias
        # the addresses stay valid while the model and data live (they are this core's)
        self._model_address, self._data_address = self.model._address, self.data._address
        self._out_size = tick_state_size(self._n_joints)
        self._tick_out_size = tick_out_size(self._n_joints)
        self._tau_shape = (self._n_joints,)
        self._no_tau = np.zeros(self._n_joints)  # sim_tick's torque argument when none came (not read)
        n, s0 = self._n_joints, tick_state_size(self._n_joints)
        sensed, meas = s0 + 2 * n, s0 + 2 * n + SENSED_SIZE
        # the SimState's and SensedState's arrays in sim_tick's out, as slices (built once)
        self._sl_state = tuple(
            slice(a, b)
            for a, b in (
                (OUT_BASE, OUT_BASE + 3),
                (OUT_BVEL, OUT_BVEL + 3),
                (OUT_Q, OUT_Q + n),
                (OUT_Q + n, OUT_Q + 2 * n),
                (OUT_Q + 2 * n, OUT_Q + 3 * n),
                (OUT_Q + 3 * n, OUT_Q + 3 * n + 3),
                (OUT_Q + 3 * n + 3, OUT_Q + 3 * n + 7),
                (OUT_Q + 3 * n + 7, s0),
            )
        )
        self._sl_meas = tuple(
            slice(a, b)
            for a, b in (
                (s0, s0 + n),
                (s0 + n, sensed),
                (sensed + SENSED_POSE, sensed + SENSED_POSE + 3),
                (sensed + SENSED_EE_POS, sensed + SENSED_EE_POS + 3),
                (sensed + SENSED_EE_QUAT, sensed + SENSED_EE_QUAT + 4),
                (sensed + SENSED_COV, sensed + SENSED_COV + 9),
                (meas, meas + 4),
            )
        )

    def _bind(self) -> None:
        """sim_tick's table of the arrays a step reads and writes (their addresses), after every change of
        which arrays those are (a reset, a restore; the filter's after a fix). The core keeps the arrays
        (`_bound`), so an address stays valid while the table holds it."""
        n = self._n_joints
        arrays = {
            tk.TB_BASE: self._base.f,
            tk.TB_CONSTS: self._step_consts,
            tk.TB_APPLIED: self._applied,
            tk.TB_HELD: self._arm.tau,
            tk.TB_TAU_MAX: self._tau_max,
            tk.TB_QPOS: self._qpos,
            tk.TB_QVEL: self._qvel,
            tk.TB_CTRL: self._ctrl,
            tk.TB_QFRC_APPLIED: self._qfrc_applied,
            tk.TB_QFRC_BIAS: self._qfrc_bias,
            tk.TB_HOLD_VEC: self._hold_vec,
            tk.TB_HOLD_OUT: self._hold_out,
            tk.TB_EE_XPOS: self._ee_xpos,
            tk.TB_EE_XMAT: self._ee_xmat,
        }
        if self._friction is not None:
            p1, neg_p2, p3, offset = self._friction
            arrays[tk.TB_FR_OFFSET], arrays[tk.TB_FR_P1] = offset, p1
            arrays[tk.TB_FR_P3], arrays[tk.TB_FR_NEG_P2] = p3, neg_p2
            self._fr_qvel.fill(np.nan)  # the exponent is of no q̇ yet: the first step computes it
        arrays[tk.TB_FR_EXP] = self._friction_buf
        arrays[tk.TB_FR_EXPONENT], arrays[tk.TB_FR_QVEL] = self._fr_exponent, self._fr_qvel
        for slot in (tk.TB_FR_OFFSET, tk.TB_FR_P1, tk.TB_FR_P3, tk.TB_FR_NEG_P2):
            arrays.setdefault(slot, self._friction_buf)  # not read without friction
        sensing = self._sensing
        flags = (F_OMNI if self._omni else 0) | (F_BASE_DYN if self._base_dyn is not None else 0)
        flags |= F_FRICTION if self._friction is not None else 0
        tab = np.zeros(TB_SIZE, dtype=np.int64)
        if sensing is not None:
            loc = sensing.localization
            if loc is None or loc.estimator == "kalman":  # the complementary filter stays Python's
                flags |= F_SENSE
            flags |= F_ENCODERS if sensing.encoders is not None else 0
            sa = sensing.tick_arrays()
            if sensing._kf is not None:
                flags |= F_KALMAN
                tab[TB_KF_N], tab[TB_FIX_TICKS] = sensing._kf.n, sensing._fix_ticks
            tab[TB_ENC_ROWS] = sa["enc_block"].shape[0]
            for name, slot in (("enc_block", tk.TB_ENC_BLOCK), ("enc_params", tk.TB_ENC_PARAMS),
                               ("q_prev", tk.TB_Q_PREV), ("qd", tk.TB_QD), ("kf_noise", tk.TB_KF_NOISE),
                               ("T_fixed", tk.TB_T_FIXED), ("T_link7_ee", tk.TB_T_LINK7_EE),
                               ("T_base_armbase", tk.TB_T_BASE_ARMBASE), ("speeds", tk.TB_SPEEDS),
                               ("kf_x", TB_KF_X), ("kf_P", TB_KF_P)):  # fmt: skip
                if name in sa:
                    arrays[slot] = sa[name]
        for slot, a in arrays.items():
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise SimError(f"sim_tick's array {slot} is not C-contiguous float64 ({a.dtype}, {a.flags})")
            tab[slot] = a.ctypes.data
        tab[tk.TB_MODEL], tab[tk.TB_DATA] = self._model_address, self._data_address
        tab[TB_N], tab[TB_NQ], tab[TB_NV], tab[TB_NU] = n, self.model.nq, self.model.nv, self.model.nu
        tab[TB_FLAGS] = flags
        tab[TB_ARM_TIMEOUT], tab[TB_BASE_TIMEOUT] = self._arm_timeout_ticks, self._base_timeout_ticks
        tab[TB_IDX : TB_IDX + I_SIZE] = self._step_idx
        self._tab, self._bound = tab, arrays
        self._rejected = self.counters.rejected_total  # the state's rejected_commands, kept per change
        # what the step reads of the flags, as Python bools
        self._kalman, self._sense_in_kernel = (flags & F_KALMAN) != 0, (flags & F_SENSE) != 0
        self._encoders = (flags & F_ENCODERS) != 0

    # ------------------------------------------------------------ lifecycle

    def reset(self) -> SimState:
        """Back to tick 0 at the start pose (perturbed by the seeded noise, if any)."""
        d = self.data
        mujoco.mj_resetData(self.model, d)
        q0 = self._q_start.copy()
        if self.config.q_noise_rad > 0:
            rng = np.random.default_rng(self.config.seed)
            q0 = np.clip(
                q0 + rng.normal(0.0, self.config.q_noise_rad, self.robot.n_joints),
                self.robot.q_lower,
                self.robot.q_upper,
            )
        d.qpos[self._qadr_base] = self._base_start
        d.qpos[self._qadr_arm] = q0
        self.tick = 0
        self.counters = SimCounters()
        self._base = _Base()
        self._arm = _Arm(tau=np.zeros(self.robot.n_joints))
        self._arm_holding = True
        self._base_holding = True
        self._applied = np.zeros(self.robot.n_joints)
        self._new_fidelity_state(q0)
        mujoco.mj_step1(self.model, d)  # (the new _Base: the last state read at rest)
        self._state = self._read_state()
        self._bind()
        return self._state

    def _new_fidelity_state(self, q0: np.ndarray) -> None:
        """Sensing and links at tick 0, their Generators fresh from the seed (a reset repeats the run)."""
        p, seed = self.profile, self.config.seed
        self._sensing: Sensing | None = None
        if p.encoders.enabled or p.localization.enabled:
            self._sensing = Sensing(p, seed, self._dt_s, self.robot)
            self._sensing.reset(q0, self._base_start)
        t = p.timing
        self.arm_link: LateLink | None = None
        self.base_link: LateLink | None = None
        if t.enabled:
            self.arm_link = LateLink(
                t.arm_late_probability, t.arm_max_extra_ticks, component_rng(seed, "timing.arm")
            )
            self.base_link = LateLink(
                t.base_late_probability, t.base_max_extra_ticks, component_rng(seed, "timing.base")
            )

    @property
    def state(self) -> SimState:
        """The state at the current tick."""
        return self._state

    # ------------------------------------------------------------ checkpoints

    def snapshot(self) -> dict[str, np.ndarray]:
        """Everything that decides the steps to come, as arrays (`np.savez` writes them): MuJoCo's full
        integration state, the tick, the base's and the arm's command state, the watchdog flags and the
        counters. `restore` on a core of the same model continues from here bit for bit."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mj_state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, mj_state, spec)
        b, a = self._base, self._arm
        return {
            "snapshot_version": np.array(SNAPSHOT_VERSION),
            "nq_nv": np.array([self.model.nq, self.model.nv]),
            "mj_state": mj_state,
            "tick": np.array(self.tick, dtype=np.int64),
            "base": np.array([b.v_mps, b.omega_radps, b.cmd[0], b.cmd[1], b.dv_step, b.dw_step]),
            "base_last_cmd_tick": np.array(b.last_cmd_tick, dtype=np.int64),
            "arm_tau": a.tau.copy(),
            "arm_last_tau_tick": np.array(a.last_tau_tick, dtype=np.int64),
            "holding": np.array([self._arm_holding, self._base_holding]),
            "applied": np.array(self._applied, dtype=np.float64),
            "speeds_for_acc": b.f[BASE_ACC_V : BASE_ACC_LAT + 1].copy(),
            "counters": np.array(astuple(self.counters), dtype=np.int64),
            **({"base_omni": np.array([b.vy_mps, b.cmd_vy, b.wheel_vy])} if self._omni else {}),
            **(
                {}
                if self.profile.is_ideal
                else {"fidelity_state": np.array(json.dumps(self._fidelity_state()))}
            ),
        }

    def _fidelity_state(self) -> dict:
        """The fidelity components' state (JSON-able): wheels, sensing, the last measurement, the links."""
        meas = self._state.meas
        return {
            "profile": self.profile.name,
            "wheels": [self._base.wheel_v, self._base.wheel_w],
            "sensing": None if self._sensing is None else self._sensing.state(),
            "meas": None if meas is None else [np.asarray(v).tolist() for v in meas],
            "arm_link": None if self.arm_link is None else self.arm_link.state(),
            "base_link": None if self.base_link is None else self.base_link.state(),
        }

    def restore(self, snap: dict[str, np.ndarray]) -> SimState:
        """Continue from a `snapshot` (of a core of this model); SimError when it is of another kind."""
        try:
            version = int(snap["snapshot_version"])
            nq_nv = [int(v) for v in snap["nq_nv"]]
            mj_state = np.asarray(snap["mj_state"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise SimError(f"not a sim snapshot: {exc}") from None
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        if version != SNAPSHOT_VERSION or nq_nv != [self.model.nq, self.model.nv]:
            raise SimError(
                f"snapshot version {version} of a model with (nq, nv) = {nq_nv}; this core reads version "
                f"{SNAPSHOT_VERSION} of ({self.model.nq}, {self.model.nv})"
            )
        if mj_state.shape != (mujoco.mj_stateSize(self.model, spec),):
            raise SimError(f"snapshot state has {mj_state.size} values, this model needs a different size")
        mujoco.mj_setState(self.model, self.data, mj_state, spec)
        self.tick = int(snap["tick"])
        v, w, cv, cw, dv, dw = (float(x) for x in snap["base"])
        self._base = _Base(v, w, (cv, cw), int(snap["base_last_cmd_tick"]), dv, dw)
        if self._omni != ("base_omni" in snap):
            raise SimError("snapshot of another base kind (omni or not) than this core's")
        if self._omni:
            self._base.vy_mps, self._base.cmd_vy, self._base.wheel_vy = (float(x) for x in snap["base_omni"])
        self._arm = _Arm(np.array(snap["arm_tau"], dtype=np.float64), int(snap["arm_last_tau_tick"]))
        self._arm_holding, self._base_holding = (bool(x) for x in snap["holding"])
        self._applied = np.array(snap["applied"], dtype=np.float64)
        self.counters = SimCounters(*(int(x) for x in snap["counters"]))
        meas = None
        if self.profile.is_ideal and "fidelity_state" in snap:
            raise SimError("snapshot of a sim under a fidelity profile; this core is ideal")
        if not self.profile.is_ideal:
            if "fidelity_state" not in snap:
                raise SimError(f"snapshot of an ideal sim; this core runs fidelity {self.profile.name!r}")
            fs = json.loads(str(snap["fidelity_state"]))
            if fs["profile"] != self.profile.name:
                raise SimError(
                    f"snapshot under fidelity {fs['profile']!r}; this core runs {self.profile.name!r}"
                )
            self._base.wheel_v, self._base.wheel_w = (float(v) for v in fs["wheels"])
            if self._sensing is not None and fs["sensing"] is not None:
                self._sensing.set_state(fs["sensing"])
            for link, st in ((self.arm_link, fs["arm_link"]), (self.base_link, fs["base_link"])):
                if link is not None and st is not None:
                    link.set_state(st)
            if fs["meas"] is not None:
                meas = SensedState(*(_meas_field(v) for v in fs["meas"]))
        mujoco.mj_step1(self.model, self.data)  # the derived quantities, as after the step that led here
        self._base.f[BASE_PREV_V : BASE_PREV_LAT + 1] = [float(x) for x in snap["speeds_for_acc"]]
        self._state = self._read_state(sense=False)
        if meas is not None:  # the measurement of this tick was taken before the snapshot: not again
            self._state = self._state._replace(meas=meas)
        self._bind()
        return self._state

    @property
    def sim_time_ns(self) -> int:
        return self.tick * self.config.dt_ns

    # ------------------------------------------------------------ input checks

    def _accept_torque(self, tau: object) -> bool:
        try:
            t = np.array(tau, dtype=np.float64).reshape(-1)  # a copy: the held torque is the core's own
        except (TypeError, ValueError):
            self.counters.torque_rejected += 1
            return False
        if t.shape != (self._n_joints,):
            self.counters.torque_rejected += 1
            return False
        status = torque_status(t, self._tau_max)  # one pass for the usual torque: finite and within limits
        if status != TORQUE_OK:
            if status == TORQUE_NONFINITE:  # NaN or inf
                self.counters.torque_rejected += 1
                return False
            self.counters.torque_clamped += 1
            t = np.clip(t, -self._tau_max, self._tau_max)
        self._arm.tau[:] = t  # the held torque's own buffer (sim_tick reads it by address)
        self._arm.last_tau_tick = self.tick
        return True

    def _accept_base(self, cmd: object) -> bool:
        try:
            values = [float(x) for x in cmd]  # type: ignore[union-attr]
        except (TypeError, ValueError):
            self.counters.base_rejected += 1
            return False
        if len(values) not in (2, 3) or (len(values) == 3 and not self._omni and values[2] != 0.0):
            self.counters.base_rejected += 1  # not (v, ω[, vy]), or sideways for a base that cannot
            return False
        if self._omni:
            return self._accept_omni(values[0], values[1], values[2] if len(values) == 3 else 0.0)
        v, w = values[0], values[1]
        if not (math.isfinite(v) and math.isfinite(w)):
            self.counters.base_rejected += 1
            return False
        if abs(v) > self._v_max or abs(w) > self._w_max:
            self.counters.base_clamped += 1
            v = min(max(v, -self._v_max), self._v_max)
            w = min(max(w, -self._w_max), self._w_max)
        b = self._base
        interval_ticks = self.tick - b.last_cmd_tick
        if 2 <= interval_ticks <= self._interp_max_ticks:  # a command stream: reach it when the next is due
            b.dv_step = min(abs(v - b.v_mps) / interval_ticks, self._dv_max)
            b.dw_step = min(abs(w - b.omega_radps) / interval_ticks, self._dw_max)
        else:
            b.dv_step, b.dw_step = self._dv_max, self._dw_max
        b.cmd = (v, w)
        b.last_cmd_tick = self.tick
        return True

    def _accept_omni(self, v: float, w: float, vy: float) -> bool:
        """`_accept_base` of an omni base: the planar speed (v, vy) clamped to v_max in any direction."""
        if not (math.isfinite(v) and math.isfinite(w) and math.isfinite(vy)):
            self.counters.base_rejected += 1
            return False
        speed = math.hypot(v, vy)
        if speed > self._v_max or abs(w) > self._w_max:
            self.counters.base_clamped += 1
            if speed > self._v_max:
                v, vy = v * self._v_max / speed, vy * self._v_max / speed
            w = min(max(w, -self._w_max), self._w_max)
        b = self._base
        interval_ticks = self.tick - b.last_cmd_tick
        if 2 <= interval_ticks <= self._interp_max_ticks:
            b.dv_step = min(math.hypot(v - b.v_mps, vy - b.vy_mps) / interval_ticks, self._dv_max)
            b.dw_step = min(abs(w - b.omega_radps) / interval_ticks, self._dw_max)
        else:
            b.dv_step, b.dw_step = self._dv_max, self._dw_max
        b.cmd, b.cmd_vy = (v, w), vy
        b.last_cmd_tick = self.tick
        return True

    # ------------------------------------------------------------ the step

    def step(
        self,
        arm_torque: np.ndarray | None = None,
        base_cmd: tuple[float, float] | tuple[float, float, float] | None = None,
    ) -> SimState:
        """Apply this tick's fresh commands (None: none came), integrate one physics step, return the state.

        Args:
            arm_torque: (n,) joint torques [N·m] for this tick, or None.
            base_cmd: (v [m/s], ω [rad/s]) or (v, ω, vy [m/s]) for this tick, or None.
        """
        tick, arm = self.tick, self._arm
        if arm_torque is None:
            tau, has_tau = self._no_tau, False
        elif (
            type(arm_torque) is np.ndarray
            and arm_torque.dtype == _F64
            and arm_torque.shape == self._tau_shape
        ):
            tau, has_tau = arm_torque, True  # the kernel checks it (torque_status) and copies it in
        else:  # another type or shape: numpy's conversion and the checks here
            self._accept_torque(arm_torque)
            tau, has_tau = self._no_tau, False
            self._rejected = self.counters.rejected_total
        if base_cmd is not None:
            self._accept_base(base_cmd)
            self._rejected = self.counters.rejected_total
        friction = self._friction is not None
        if friction:  # the plant's joint friction, opposing the motion (the robot's), from this q̇:
            # offset - p1 / (1 + exp(-φ2 (q̇ + φ3))), the exponent compiled (by the last step, of the q̇ it
            # left), numpy's exp, the rest in the step
            np.exp(self._fr_exponent, out=self._friction_buf)
        sensing = self._sensing
        row, bits = 0, B_TAU if has_tau else 0
        if self._encoders:
            row = sensing.next_noise_row()
            if sensing._has_prev:
                bits |= B_HAS_PREV
        out = np.empty(self._tick_out_size)  # fresh: the state's arrays are views of it
        last_tau_tick, last_cmd_tick = arm.last_tau_tick, self._base.last_cmd_tick
        code = sim_tick(self._tab, tick, last_tau_tick, last_cmd_tick, tau, bits, row, out)
        if code == CODE_FRICTION_STALE:  # q̇ set since the last step (a reset, a restore, a caller): anew
            _, neg_p2, p3, _ = self._friction
            f = self._friction_buf
            friction_exponent(self._qvel, self._dof_arm, p3, neg_p2, f)
            np.exp(f, out=f)
            code = sim_tick(self._tab, tick, last_tau_tick, last_cmd_tick, tau, bits | B_FRESH, row, out)
        if has_tau and not code & CODE_REJECTED:
            arm.last_tau_tick = tick
        if code & CODE_COUNTED:
            self._count(code)
        elif self._arm_holding or self._base_holding:
            self._arm_holding = self._base_holding = False
        self.tick = tick = tick + 1
        sl = self._sl_state
        v_fwd, wz, acc_v, aw, v_lat, acc_lat = out[sl[7]].tolist()
        base = out[sl[0]]
        meas = None
        if sensing is not None:
            if code & CODE_UNSENSED or not self._sense_in_kernel:
                b = self._base  # the wheels' speeds: behind the velocity loop's lag, or the commanded ones
                wheel_v, wheel_w = (
                    (b.v_mps, b.omega_radps) if self._base_dyn is None else (b.wheel_v, b.wheel_w)
                )
                truth = TrueBase(base, v_fwd, wz, acc_v, aw, v_lat, acc_lat)
                meas = sensing.measure(tick, out[sl[2]], out[sl[3]], truth, wheel_v, wheel_w, row)
                if self._kalman:  # the fix's update made the filter's arrays anew
                    kf = sensing._kf
                    self._tab[TB_KF_X], self._tab[TB_KF_P] = kf.x.ctypes.data, kf.P.ctypes.data
                    self._bound[TB_KF_X], self._bound[TB_KF_P] = kf.x, kf.P
            else:
                ml = self._sl_meas
                pose = out[ml[2]]
                if self._kalman:
                    v, w, av, aw_m = out[ml[6]].tolist()
                    sensing._pose = pose  # never changed in place: the state shares it
                    meas = _new_tuple(SensedState, (out[ml[0]], out[ml[1]], pose, v, w, av, aw_m, 0.0, 0.0,
                                                    out[ml[3]], out[ml[4]], out[ml[5]].reshape(3, 3)))  # fmt: skip
                else:  # the localization off: the truth's base
                    meas = _new_tuple(SensedState, (out[ml[0]], out[ml[1]], pose, v_fwd, wz, acc_v, aw, v_lat,
                                                    acc_lat, out[ml[3]], out[ml[4]], None))  # fmt: skip
                if self._encoders and not bits & B_HAS_PREV:
                    sensing._has_prev = True
        self._state = state = _new_tuple(
            SimState,
            (
                tick,
                tick * self._dt_ns,
                base,
                out[sl[1]],
                v_fwd,
                wz,
                out[sl[2]],
                out[sl[3]],
                out[sl[4]],  # the torque applied (the held one or the hold's)
                out[sl[5]],
                out[sl[6]],
                self._arm_holding,
                self._base_holding,
                self._rejected,
                self.data.ncon,  # the floor collides with nothing, so every contact involves the robot
                acc_v,
                aw,
                v_lat,
                acc_lat,
                meas,
            ),
        )
        return state

    def _count(self, code: int) -> None:
        """The counters and the watchdogs' flags of a step's CODE_* bits (sim_tick's)."""
        c = self.counters
        if code & CODE_CLAMPED:
            c.torque_clamped += 1
        if code & CODE_REJECTED:
            c.torque_rejected += 1
        arm_holding, base_holding = bool(code & CODE_ARM_HOLD), bool(code & CODE_BASE_HOLD)
        if arm_holding:
            c.arm_hold_ticks += 1
            if not self._arm_holding:
                c.arm_hold_events += 1
        if base_holding:
            c.base_hold_ticks += 1
            if not self._base_holding:
                c.base_hold_events += 1
        self._arm_holding, self._base_holding = arm_holding, base_holding
        self._rejected = c.rejected_total

    def _read_state(self, sense: bool = True) -> SimState:
        """The state of MuJoCo's data now (its mj_step1 done)."""
        out = np.empty(self._out_size)
        read_state(
            self._base.f,
            self._step_consts,
            self._step_idx,
            self._applied,
            self._qpos,
            self._qvel,
            self._ee_xpos,
            self._ee_xmat,
            out,
        )
        return self._state_from(out, sense)

    def _state_from(self, out: np.ndarray, sense: bool = True) -> SimState:
        """The SimState of a step's `out` (sim.tick_kernels.read_state's layout), sensed when `sense`."""
        n = self._n_joints
        base, bvel = out[OUT_BASE : OUT_BASE + 3], out[OUT_BVEL : OUT_BVEL + 3]
        q, qd = out[OUT_Q : OUT_Q + n], out[OUT_Q + n : OUT_Q + 2 * n]
        at = OUT_Q + 3 * n
        # the step's accelerations are the velocity changes over it: qacc is the acceleration before the
        # implicit integration of the velocity servos' damping, ~1.3x the realized one on this base
        v_fwd, wz, acc_v, aw, v_lat, acc_lat = out[at + 7 : at + 13].tolist()
        meas = None
        tick = self.tick
        sensing = self._sensing
        if sensing is not None and sense:
            b = self._base  # the wheels' speeds: behind the velocity loop's lag, or the commanded ones
            wheel_v, wheel_w = (b.v_mps, b.omega_radps) if self._base_dyn is None else (b.wheel_v, b.wheel_w)
            truth = TrueBase(base, v_fwd, wz, acc_v, aw, v_lat, acc_lat)
            meas = sensing.measure(tick, q, qd, truth, wheel_v, wheel_w)
        return SimState(
            tick,
            tick * self._dt_ns,
            base,
            bvel,
            v_fwd,
            wz,
            q,
            qd,
            out[OUT_Q + 2 * n : at],  # the torque applied (the held one or the hold's)
            out[at : at + 3],
            out[at + 3 : at + 7],
            self._arm_holding,
            self._base_holding,
            self.counters.rejected_total,
            self.data.ncon,  # the floor collides with nothing, so every contact involves the robot
            acc_v,
            aw,
            v_lat,
            acc_lat,
            meas,
        )
