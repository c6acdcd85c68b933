"""The sim service's pure parts: its settings, the world both sim shells build from them (`build_world`),
the rule a base command passes (`check_base_cmd_for`) and the RobotState message of a core state. The
physics itself is `sim.physics.SimCore` (the `sim` package); services/sim/service.py is the bus shell
(services/sim/base_only.py the base-only one, services/sim/shell.py what the two share).

RobotState carries what the controllers read (q, qd, base_*, T_world_ee: the measurements and estimates
of the fidelity profile, sim/sensing.py) and the truth (`*_true`), for metrics and recordings only. Under
`ideal` the two are the same floats. `true_*` read the truth of a message, also of a recording made
before the truth fields existed (then the plain fields were the truth)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from schemas import irmpc_pb2 as pb
from services.bus.validate import (
    BASE_SOURCES,
    COMMAND_BEHIND_PERIODS,
    Rejected,
    check_base_cmd,
    check_tick_window,
)
from services.errors import ServicesError
from services.settings import comma_list, load_robot_setting, robot_setting, setting
from sim.errors import SimError
from sim.fidelity import FidelityProfile, load_profile, parse_off
from sim.physics import SimConfig, SimCore, SimState
from sim.robot import Robot
from sim.scenario import Scenario, load_scenario

CLOCKS: tuple[str, ...] = ("lockstep", "realtime", "robot")
ARMS: tuple[str, ...] = ("sim", "external")
ARM_OUTAGES: tuple[str, ...] = ("wait", "hold")


@dataclass
class SimServiceConfig:
    """The sim service's settings; its fields make the flags (services/settings.py)."""

    robot: str | None = robot_setting()
    scenario: str = setting("linear", "linear | spray | inspection | FILE.toml")
    clock: str = setting(
        "lockstep",
        "lockstep: wait for the commands of each tick; realtime: 1 kHz wall clock; robot (with --arm external): "
        "one base step per robot cycle seen on sim/state",
        choices=CLOCKS,
    )
    # external: a real arm (the franka service) publishes sim/state; this sim steps its base alone on the
    # robot's cycles and publishes sim/base_state (services/sim/base_only.py)
    arm: str = setting(
        "sim",
        "sim: the sim's own arm | external: another service has the arm (publishes sim/state); the sim runs "
        "the base alone (needs --clock robot)",
        choices=ARMS,
    )
    duration_s: float | None = setting(
        None, "sim time to run [s] (unset: the scenario's; <= 0: until stopped)"
    )
    seed: int = setting(0, "the run's seed")
    q_noise_rad: float = setting(0.0, "seeded start perturbation [rad]")
    base_source: str = setting(
        "profile",
        "the base's commands: the scenario's profile, mpc/cmd_vel (mpc), or none",
        choices=BASE_SOURCES,
    )
    mpc_period_ticks: int = setting(50, "the MPC period [ticks]: base commands on ticks k %% N == 0")
    # 1: the base command computed from the state of MPC tick k is applied from tick k + period, so the
    # planner (MPC + IRM query) runs while sim and arm go on, as on a robot; 0: applied at tick k itself.
    base_cmd_delay_periods: int = setting(
        1, "lockstep: apply the base command of MPC tick k at k + this many MPC periods", choices=(0, 1)
    )
    base_service: str = setting("mpc", "the service that sends base commands (mpc | planner)")
    # 1: the torque computed from the state of tick k is applied at tick k + 1 (a one-cycle control delay,
    # as a 1 kHz controller on a real robot has), so the arm computes while the sim steps: about twice
    # the lockstep rate; 0: applied at tick k itself (the sim waits for it)
    torque_delay_ticks: int = setting(
        0, "lockstep: apply the torque computed from tick k at k + this many ticks", choices=(0, 1)
    )
    # None: the arm, and the base service with base_source mpc (`start_services()`)
    wait_for: list[str] | None = setting(
        None,
        "comma-separated services to wait for before tick 0 ('' for none; unset: arm, and the base service "
        "with --base-source mpc)",
        parse=comma_list,
    )
    # lockstep never steps on without a live service's answer (its figures would depend on the load): this
    # is the bound for a hung one, after which the run fails (LockstepStall)
    tick_timeout_s: float = setting(
        60.0,
        "lockstep: a live service silent this long fails the run [ms]",
        flag="--tick-timeout-ms",
        scale=1e-3,
    )
    start_timeout_s: float = setting(30.0, "the wait for --wait-for and for each service's first answer [s]")
    # lockstep: a world without its arm controller does not step (wait), so a killed arm's restart time
    # changes nothing; hold: it steps on with the arm held by the watchdog, as realtime always does
    arm_outage: str = setting(
        "wait",
        "lockstep, the arm's token gone: wait for it (up to --start-timeout-s) or hold the arm and step on",
        choices=ARM_OUTAGES,
    )
    # every checkpoint_every_ticks the core's snapshot goes to `checkpoint` (atomically); with `resume` a
    # (re)started sim continues from that file when it is there: a SIGKILLed sim comes back where it was
    checkpoint: Path | None = setting(None, "write the sim's state here every --checkpoint-every-ticks")
    checkpoint_every_ticks: int = setting(100, "the checkpoint period [ticks]")
    resume: bool = setting(False, "start from --checkpoint when it exists (a restarted sim)")
    # the fidelity profile (sim/fidelity.py): a name (ideal, realistic) or a .toml file; and the components
    # of it switched off (the ablation), e.g. ["friction", "encoders"]
    fidelity: str = setting(
        "ideal", "fidelity profile: ideal (the exact sim, default) | realistic | FILE.toml (sim/fidelity.py)"
    )
    fidelity_off: list[str] = setting(
        None,
        "comma-separated components of the profile to switch off (friction, model_error, encoders, base, "
        "localization, timing)",
        parse=comma_list,
        default_factory=list,
    )

    def start_services(self) -> list[str]:
        """The services to wait for before tick 0: wait_for, or by default the arm (and the base service
        when it sends the base commands)."""
        if self.wait_for is not None:
            return list(self.wait_for)
        base = [self.base_service] if self.base_source == "mpc" else []
        # an external arm's service defines tick 0 (it waits for this sim): nothing more to wait for here
        return base if self.arm == "external" else ["arm", *base]

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ServicesError(f"unknown clock {self.clock!r}; valid: {', '.join(CLOCKS)}")
        if self.arm not in ARMS:
            raise ServicesError(f"unknown arm {self.arm!r}; valid: {', '.join(ARMS)}")
        if (self.arm == "external") != (self.clock == "robot"):
            raise ServicesError(
                "--arm external steps the base on the robot's cycles and --clock robot needs an external arm: "
                f"give both or neither (got --arm {self.arm} --clock {self.clock})"
            )
        if self.base_source not in BASE_SOURCES:
            raise ServicesError(f"unknown base source {self.base_source!r}; valid: {', '.join(BASE_SOURCES)}")
        if self.arm_outage not in ARM_OUTAGES:
            raise ServicesError(f"unknown arm outage {self.arm_outage!r}; valid: {', '.join(ARM_OUTAGES)}")
        if self.torque_delay_ticks not in (0, 1):
            raise ServicesError(f"torque_delay_ticks must be 0 or 1, got {self.torque_delay_ticks}")
        if self.base_cmd_delay_periods not in (0, 1):
            raise ServicesError(f"base_cmd_delay_periods must be 0 or 1, got {self.base_cmd_delay_periods}")
        if self.mpc_period_ticks < 1:
            raise ServicesError(f"mpc_period_ticks must be >= 1, got {self.mpc_period_ticks}")
        if not self.tick_timeout_s > 0:
            raise ServicesError(f"tick_timeout_s must be > 0, got {self.tick_timeout_s}")
        if self.checkpoint_every_ticks < 1:
            raise ServicesError(f"checkpoint_every_ticks must be >= 1, got {self.checkpoint_every_ticks}")
        if self.resume and self.checkpoint is None:
            raise ServicesError("resume needs a checkpoint file (--checkpoint PATH)")
        try:
            self.profile()  # a bad profile fails here, before anything runs
        except SimError as exc:
            raise ServicesError(str(exc)) from None

    def profile(self) -> FidelityProfile:
        """The fidelity profile these settings name (SimError when the file or a component is bad)."""
        return load_profile(self.fidelity, parse_off(",".join(self.fidelity_off)))

    def behind_ticks(self) -> int:
        """How far behind the newest state a base command's `for_tick` may be [ticks]:
        COMMAND_BEHIND_PERIODS plus the base delay, in MPC periods."""
        return (COMMAND_BEHIND_PERIODS + self.base_cmd_delay_periods) * self.mpc_period_ticks

    def run_ticks(self, scenario_duration_s: float, timestep_s: float) -> int | None:
        """The ticks a run lasts: duration_s (unset: the scenario's) in ticks of timestep_s [s]; None (until
        stopped) for a duration <= 0 or not finite."""
        d = self.duration_s if self.duration_s is not None else scenario_duration_s
        if not (d > 0 and math.isfinite(d)):
            return None
        return int(round(d / timestep_s))


class SimWorld(NamedTuple):
    """What a sim shell runs: the robot, the scenario, the fidelity profile (as it applies to the robot:
    sim.fidelity.for_robot) and the core built from them."""

    robot: Robot
    scenario: Scenario
    profile: FidelityProfile
    core: SimCore


def build_world(cfg: SimServiceConfig) -> SimWorld:
    """The robot, scenario, profile and SimCore these settings name, as every sim builds them (the full
    sim, the base-only sim, the in-process runner)."""
    robot = load_robot_setting(cfg.robot)
    scenario = load_scenario(cfg.scenario, robot)
    sim_cfg = SimConfig(seed=cfg.seed, q_noise_rad=cfg.q_noise_rad)
    profile = cfg.profile()
    core = SimCore(
        scenario.build_model(robot, timestep_s=sim_cfg.timestep_s),
        scenario.base_start,
        scenario.q_start,
        sim_cfg,
        profile=profile,
        tool=scenario.tool,
        robot=robot,
    )
    return SimWorld(
        robot, scenario, core.profile, core
    )  # as it applies to the robot (sim.fidelity.for_robot)


def check_base_cmd_for(msg: pb.BaseCmd, base_kind: str, newest_tick: int, behind_ticks: int) -> None:
    """A base command as a sim takes it (Rejected otherwise): services/bus/validate.check_base_cmd (finite
    speeds), no vy for a base that cannot move sideways (`base_kind` other than omni), and a `for_tick` no
    later than `newest_tick` (the newest state: the commands' clock) and at most `behind_ticks` behind it."""
    check_base_cmd(msg)
    if msg.vy != 0.0 and base_kind != "omni":
        raise Rejected(
            "bad_value",
            f"vy = {msg.vy} m/s for a {base_kind} base, which cannot move sideways (only an omni base "
            "takes a non-zero vy)",
        )
    check_tick_window("for_tick", msg.for_tick, newest_tick, behind=behind_ticks)


def _set_pose(T: pb.Pose, p: np.ndarray, qt: np.ndarray) -> None:
    T.x, T.y, T.z = p.tolist()
    T.qw, T.qx, T.qy, T.qz = qt.tolist()


def _set_repeated(field: object, values: list[float]) -> None:
    """A repeated field's values replaced: a fresh message's field extended, a reused one's cleared first
    (cheaper than slice assignment)."""
    if len(field):
        del field[:]
    field.extend(values)


def state_to_msg(state: SimState, msg: pb.RobotState, fidelity: str = "ideal") -> pb.RobotState:
    """Fill a (reused) RobotState from a SimState: the truth into `*_true`, and into the plain fields what
    the controllers read (`state.meas`, or the truth when the profile senses nothing); header.seq / wall
    time are the publisher's. Each field is looked up once (per tick: every lookup costs)."""
    h = msg.header
    h.sim_time_ns = state.sim_time_ns
    h.wall_time_ns = 0  # the publisher stamps it
    msg.tick = state.tick
    msg.fidelity = fidelity
    x, y, yaw = state.base_pose.tolist()
    v, w, v_lat = state.base_v_mps, state.base_omega_radps, state.base_v_lateral_mps
    msg.base_x_true, msg.base_y_true, msg.base_yaw_true = x, y, yaw
    msg.base_v_true = v
    msg.base_omega_true = w
    msg.base_v_lateral_true = v_lat
    q, qd = state.q.tolist(), state.qd.tolist()
    _set_repeated(msg.q_true, q)
    _set_repeated(msg.qd_true, qd)
    T_true = msg.T_world_ee_true
    _set_pose(T_true, state.ee_pos_m, state.ee_quat_wxyz)
    _set_repeated(msg.tau, state.tau.tolist())
    m = state.meas
    cov = msg.base_pose_cov
    if len(cov):
        del cov[:]
    if m is None:
        msg.base_x, msg.base_y, msg.base_yaw = x, y, yaw
        msg.base_v = v
        msg.base_omega = w
        _set_repeated(msg.q, q)
        _set_repeated(msg.qd, qd)
        msg.T_world_ee.CopyFrom(T_true)
        msg.base_acc_v = state.base_acc_v_mps2
        msg.base_acc_omega = state.base_acc_omega_radps2
        msg.base_v_lateral = v_lat
        msg.base_acc_lateral = state.base_acc_lateral_mps2
    else:
        msg.base_x, msg.base_y, msg.base_yaw = m.base_pose.tolist()
        msg.base_v = m.base_v_mps
        msg.base_omega = m.base_omega_radps
        _set_repeated(msg.q, m.q.tolist())
        _set_repeated(msg.qd, m.qd.tolist())
        _set_pose(msg.T_world_ee, m.ee_pos_m, m.ee_quat_wxyz)
        msg.base_acc_v = m.base_acc_v_mps2
        msg.base_acc_omega = m.base_acc_omega_radps2
        msg.base_v_lateral = m.base_v_lateral_mps
        msg.base_acc_lateral = m.base_acc_lateral_mps2
        if m.base_pose_cov is not None:
            cov.extend(m.base_pose_cov.ravel().tolist())
    msg.arm_holding = state.arm_holding
    msg.base_holding = state.base_holding
    msg.rejected_commands = state.rejected_commands
    msg.contacts = state.contacts
    return msg


def has_truth(msg: pb.RobotState) -> bool:
    """Whether the message carries the truth fields (a recording of a sim before them does not)."""
    return len(msg.q_true) == len(msg.q) > 0


def true_q(msg: pb.RobotState) -> np.ndarray:
    """The true arm joints (n,) [rad]."""
    return np.array((msg.q_true if has_truth(msg) else msg.q)[:], dtype=np.float64)  # a slice: a plain list


def true_base_pose(msg: pb.RobotState) -> tuple[float, float, float]:
    """The true base pose (x m, y m, yaw rad) in the world."""
    if has_truth(msg):
        return (msg.base_x_true, msg.base_y_true, msg.base_yaw_true)
    return (msg.base_x, msg.base_y, msg.base_yaw)


def true_ee_pose(msg: pb.RobotState) -> pb.Pose:
    """The true EE pose in the world."""
    return msg.T_world_ee_true if has_truth(msg) else msg.T_world_ee


def true_fields(msg: pb.RobotState) -> tuple[list[float], tuple[float, float, float], pb.Pose]:
    """(true_q as a plain list, true_base_pose, true_ee_pose) with one `has_truth` test: for the metrics'
    loops over every state of a run (a numpy array per state costs more than the rest of the loop)."""
    if has_truth(msg):
        return msg.q_true[:], (msg.base_x_true, msg.base_y_true, msg.base_yaw_true), msg.T_world_ee_true
    return msg.q[:], (msg.base_x, msg.base_y, msg.base_yaw), msg.T_world_ee


# ---------------------------------------------------------------- the base alone (--arm external)

BASE_CATCH_UP_STEPS = 1000
"""Base steps at most per robot state: a base sim that joined a robot run late catches up over a few
states (~40 ms of stepping each) instead of holding the robot's state stream back for seconds."""


class BaseFollower:
    """The base-only sim's stepping, pure (no bus, no clock): the core's base stepped to each robot cycle
    seen on sim/state, so the base runs on the robot's clock, the bus's one clock (franky-sim's robot time
    runs slower than the wall's on a loaded host; the arm's physics and the base's stay in step).

    The core's tick is the robot's tick of the current robot run (the franka service's, 0 at its run's
    first state): `on_robot_state(run_id, tick)` steps the core up to `tick`, at most BASE_CATCH_UP_STEPS a
    call, each step with `base_for(state)` (the scenario's profile at the state's sim time, as the sim's
    `--base-source profile`; None for `none`) or, with `commanded`, the newest base command once (the core
    holds it until its watchdog, as the sim's realtime clock applies one). A new robot run (another
    run_id) starts the world again: the core back at the scenario's start. The core's arm is never driven:
    it holds at the start pose (its hold law); nothing reads it, the robot's arm is the franka service's."""

    def __init__(
        self,
        core: SimCore,
        base_for: Callable[[SimState], tuple[float, ...] | None],
        commanded: bool = False,
        max_steps: int = BASE_CATCH_UP_STEPS,
    ) -> None:
        if max_steps < 1:
            raise ServicesError(f"max_steps must be >= 1, got {max_steps}")
        self.core, self._base_for, self.commanded, self.max_steps = core, base_for, commanded, max_steps
        self.run_id: int | None = None
        self._cmd: tuple[float, ...] | None = None  # the newest base command, not applied yet
        self._cmd_for_tick = -1
        self.counters = {
            "robot_states": 0,
            "robot_runs": 0,
            "base_steps": 0,
            "catching_up": 0,
            "robot_states_behind": 0,
            "base_cmd_stale": 0,
        }

    def on_base_cmd(self, for_tick: int, cmd: tuple[float, ...]) -> bool:
        """A base command computed from the robot state of `for_tick`; False (counted) when it is not newer
        than the one taken last."""
        if for_tick <= self._cmd_for_tick:
            self.counters["base_cmd_stale"] += 1
            return False
        self._cmd, self._cmd_for_tick = cmd, int(for_tick)
        return True

    def on_robot_state(self, run_id: int, tick: int) -> SimState | None:
        """Step the base to the robot's `tick` of run `run_id`; the base's state then, or None when there
        was nothing to step (a tick the base is at or past already)."""
        c = self.counters
        c["robot_states"] += 1
        if run_id != self.run_id:
            if self.run_id is not None:
                self.core.reset()
                self._cmd, self._cmd_for_tick = None, -1
            self.run_id = run_id
            c["robot_runs"] += 1
        core = self.core
        if tick <= core.tick:
            if tick < core.tick:
                c["robot_states_behind"] += 1
            return None
        n = min(tick - core.tick, self.max_steps)
        if n < tick - core.tick:
            c["catching_up"] += 1
        state = core.state
        for _ in range(n):
            if self.commanded:
                cmd, self._cmd = self._cmd, None
            else:
                cmd = self._base_for(state)
            state = core.step(None, cmd)
        c["base_steps"] += n
        return state


def base_state_msg(
    state: SimState, msg: pb.BaseState, *, clock_run_id: int, source: str, fidelity: str = "ideal"
) -> pb.BaseState:
    """Fill a (reused) BaseState from a SimState of a BaseFollower's core (its tick is the robot's): what
    the controllers read (`state.meas`, or the truth when the profile senses nothing) and the truth;
    header.seq and wall time are the publisher's."""
    msg.header.sim_time_ns = state.sim_time_ns
    msg.header.wall_time_ns = 0
    msg.tick = state.tick
    msg.clock_run_id = clock_run_id
    x, y, yaw = (float(v) for v in state.base_pose)
    msg.x_true, msg.y_true, msg.yaw_true = x, y, yaw
    msg.v_true, msg.omega_true = state.base_v_mps, state.base_omega_radps
    msg.v_lateral_true = state.base_v_lateral_mps
    m = state.meas
    if m is None:
        msg.x, msg.y, msg.yaw = x, y, yaw
        msg.v, msg.omega, msg.v_lateral = state.base_v_mps, state.base_omega_radps, state.base_v_lateral_mps
        msg.acc_v, msg.acc_omega = state.base_acc_v_mps2, state.base_acc_omega_radps2
        msg.acc_lateral = state.base_acc_lateral_mps2
        msg.pose_cov[:] = ()
    else:
        msg.x, msg.y, msg.yaw = (float(v) for v in m.base_pose)
        msg.v, msg.omega, msg.v_lateral = m.base_v_mps, m.base_omega_radps, m.base_v_lateral_mps
        msg.acc_v, msg.acc_omega = m.base_acc_v_mps2, m.base_acc_omega_radps2
        msg.acc_lateral = m.base_acc_lateral_mps2
        msg.pose_cov[:] = () if m.base_pose_cov is None else m.base_pose_cov.ravel().tolist()
    msg.holding = state.base_holding
    msg.rejected_commands = state.rejected_commands
    msg.contacts = state.contacts
    msg.source = source
    msg.fidelity = fidelity
    return msg
