"""One experiment in one process: the services' cores in the lockstep order, without a bus.

`run_inproc(scenario, planner, settings)` gives the same figures as `run_experiment` (every service its own
process on a Zenoh bus, services/experiments/runner.py) for the same seed and settings, only faster: no
processes, no serialization on the loop's critical path. It drives the cores the services drive, built
from the same settings the runner hands the services, fed as each shell feeds its core:

* sim: `sim.physics.SimCore` built as services/sim/service.py builds it (the fidelity profile and the
  scenario's tool included; with the profile's `timing` component the clock's commands go through the
  core's late links, as the service's `_late`), scheduled by the same pure clock
  (`services.sim.clock.LockstepClock`): tick k publishes the state of tick k; the clock says which tick's
  torque (k - torque_delay_ticks) and base command (on MPC ticks: k - base_cmd_delay_periods · period) the
  step waits for, and gets exactly that answer (every service is alive and answers every tick in order,
  so no deadline ever passes: the clock decides each step in one call, `LockstepClock.step_in_order`, the
  decision its events give);
* arm: `services.arm.core.ArmController` (warmed up as the service warms it), fed the state through the
  same conversion (`state_to_msg`, `measurement_from_msg`; without messages `measurement_from_sim`, the
  same measurement to the bit), at the task time of its `TaskClock` (no service ever goes down here, so
  task time is sim time), with the joint plans' posture target and the EE horizon of every MPC tick
  computed as services/arm/service.py computes them;
* irm-* planners: `services.mpc.core.MpcCore` built by the service's own `build_core` (with the fallback
  grid of `--fallback-map`), `begin` / `finish` around the IRM query as services/mpc/service.py does it,
  through the same messages (`build_query`, `answer_query` of the IRM core, `guide_from_answer`);
* other planners: `services.planner.core.PlannerCore`, with the prediction of services/planner/service.py;
* figures: `compute_figures` over the RobotState (measured and true fields, `state_to_msg` with the
  profile's name) and MpcPlan messages a recording would hold, and what it reads of the ArmTorque ones
  (their tick and task time, as `metrics.TorqueTimes` columns: no message per tick).

The conversions through protobuf are exact (every field on the way is a double or an integer; the one
float32 field, the IRM map's cells, feeds no planner), and they are kept where a service has them. A run
that keeps no messages (`keep_messages=False`: a sweep's worker needs figures only) skips those that only
copy: the arm reads its measurement from the SimState, a RobotState is built for the planner's ticks
alone, and the figures read the states' fields from `metrics.StateColumns` recorded tick by tick; the
same numbers, so the same figures to the bit (tests/services/test_inproc_columns.py holds them equal).
"""

from __future__ import annotations

import gc
import operator
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from irm_model.backend import IrmBackend
from irm_model.errors import IrmError
from irm_model.grid import DEFAULT_MAP_PATH, UnreachableWarning
from irm_model.learned import DEFAULT_WEIGHTS_PATH, LearnedBackend
from schemas import irmpc_pb2 as pb
from services.arm.core import (
    ArmController,
    HorizonSampler,
    PostureBook,
    TaskClock,
    joint_plan_from_msg,
    measurement_from_msg,
)
from services.arm.service import ArmSettings, warm_up
from services.errors import ServicesError
from services.experiments.metrics import RunFigures, StateColumns, TimeSeries, TorqueTimes, compute_figures
from services.experiments.runner import (
    PLANNERS,
    SCENARIOS,
    RunSettings,
    cached_grid,
    check_base_kind,
    load_run_robot,
    map_file_key,
    mpc_overrides,
    reference_grid,
)
from services.irm.core import CoreConfig, IrmServiceCore
from services.irm.messages import answer_query
from services.irm.service import IrmSettings
from services.mpc.core import IrmRequest, MpcCore
from services.mpc.messages import irm_guide, irm_query, plan_to_msg, state_from_msg, wants_map
from services.mpc.service import MpcServiceConfig, build_core
from services.planner.core import PHYSICS_TICK_NS, PlannerCore, joint_plan_message, plan_message
from services.planner.service import PlannerServiceConfig
from services.planning.horizon import Horizon, HorizonBook
from services.planning.irm_guide import BackendIrm, IrmGuide
from services.settings import load_robot_setting
from services.sim.clock import LockstepClock, Step
from services.sim.core import SimServiceConfig, build_world, state_to_msg
from sim.physics import SimCore, SimState, base_command
from sim.scenario import Scenario, load_scenario

# what the runner hands the services (services/experiments/runner.py, service_commands)
IRM_LATENCY_BUDGET_MS = 0.0  # irm --latency-budget-ms: none in lockstep (the runner's)
KEEP_PLANS = 8  # the arm keeps this many joint plans (services/arm/service.py)


@dataclass
class InprocResult:
    """A finished in-process run: its figures, series, and what a recording of it would hold."""

    figures: RunFigures
    series: TimeSeries
    states: list[pb.RobotState] = field(default_factory=list)
    plans: list[pb.MpcPlan] = field(default_factory=list)
    sim_time_s: float = 0.0
    wall_s: float = 0.0
    clock_counters: dict[str, int] = field(default_factory=dict)
    qpos: dict[int, np.ndarray] = field(default_factory=dict)  # the sim's MuJoCo qpos at snapshot_ticks


# ------------------------------------------------------------------------------------------ the arm shell


class _Arm:
    """What services/arm/service.py's ArmService does per state, without the bus: the posture target of
    the joint plans (services.arm.core.PostureBook), the controller's step, the EE horizon on MPC ticks
    (services.arm.core.HorizonSampler: `horizon`, its message's decoded horizon to the bit, without the
    message)."""

    def __init__(self, controller: ArmController, settings: ArmSettings) -> None:
        self.controller = controller
        # no liveliness here: every service the task needs stays up, so the task never pauses (task time
        # is sim time bit for bit, as in a distributed run without faults)
        self.clock = TaskClock(tuple(n.strip() for n in settings.task_needs.split(",") if n.strip()))
        self.mpc_period_ticks = settings.mpc_period_ticks
        self.horizons = HorizonSampler(controller.trajectory, settings.horizon_steps, settings.horizon_dt_s)
        self.postures = PostureBook(settings.mpc_period_ticks, KEEP_PLANS)
        self._started = False  # the task clock has seen a state (TaskClock.start_at acts only before)

    def add_plan(self, msg: pb.JointPlan) -> None:
        self.postures.add(joint_plan_from_msg(msg, self.controller.n_joints))

    def step(self, msg: pb.RobotState) -> tuple[np.ndarray, int, Horizon | None]:
        """The torque (n,) [N·m] for a state message, its task time [ns], and the EE horizon on MPC
        ticks."""
        meas = measurement_from_msg(msg, self.controller.n_joints)
        tick, sim_ns = meas.tick, meas.sim_time_ns
        task_ns, paused = self._task(tick, sim_ns, int(msg.task_time_ns))
        q_posture = self.postures.target(sim_ns, tick)
        cmd = self.controller.step(meas, task_ns * 1e-9, q_posture, hold=paused)
        horizon = None if tick % self.mpc_period_ticks else self.horizons.horizon(sim_ns, task_ns, paused)
        return cmd.tau, task_ns, horizon

    def step_sim(self, state: SimState, echo_task_ns: int) -> tuple[np.ndarray, int, Horizon | None]:
        """`step` of the message `state_to_msg` would make of `state` (its `task_time_ns`: `echo_task_ns`),
        read from the state itself (`ArmController.step_state`: `measurement_from_sim`'s measurement, the
        same to the bit)."""
        tick, sim_ns = state.tick, state.sim_time_ns
        if self._started:  # the clock alone (start_at acts only on the first state)
            task_ns, paused = self.clock.at_tick(tick, sim_ns)
        else:
            task_ns, paused = self._task(tick, sim_ns, echo_task_ns)
        q_posture = self.postures.target(sim_ns, tick)
        # a fresh array each step (the sim copies what it takes): the values an ArmTorque would carry
        tau = self.controller.step_state(state, task_ns * 1e-9, q_posture, hold=paused)
        horizon = None if tick % self.mpc_period_ticks else self.horizons.horizon(sim_ns, task_ns, paused)
        return tau, task_ns, horizon

    def _task(self, tick: int, sim_time_ns: int, echo_task_ns: int) -> tuple[int, bool]:
        """The task time [ns] of a state and whether the task is paused (the service's TaskClock calls)."""
        if not self._started:
            self._started = True
            if echo_task_ns > 0:  # as the service (a restarted arm); no effect after the first tick
                self.clock.start_at(tick, sim_time_ns, echo_task_ns)
        return self.clock.at_tick(tick, sim_time_ns)


# ------------------------------------------------------------------------------------------ the planners


class _Mpc:
    """services/mpc/service.py's MpcService.tick without the bus: the core's tick (`MpcCore.tick`) with
    the IRM core answering the query."""

    def __init__(self, core: MpcCore, irm: IrmServiceCore, cfg: MpcServiceConfig) -> None:
        self.core, self.irm, self.cfg = core, irm, cfg
        self._query_seq = 0
        self._ticks = 0

    def tick(self, msg: pb.RobotState, horizon: Horizon | None) -> tuple[tuple[float, ...], pb.MpcPlan, None]:
        measured = state_from_msg(msg)
        # the service's "now" is the newest state it saw, at most a period past this one: far inside the
        # state timeout, so the stale check never fires in lockstep and the stamp itself is as good
        plan = self.core.tick(
            measured, horizon, measured.stamp_ns, lambda r: self._ask_irm(r, measured.stamp_ns)
        )
        self._ticks += 1
        v, vy, omega = plan.cmd_twist
        cmd = base_command(v, omega, vy)
        out = plan_to_msg(plan)
        out.header.sim_time_ns = measured.stamp_ns if measured.finite() else msg.header.sim_time_ns
        return cmd, out, None

    def _ask_irm(self, request: IrmRequest, asked_at_ns: int) -> tuple[IrmGuide | None, str]:
        """The service's `_ask_irm` with the IRM core answering: the query stamped at the state's tick."""
        self._query_seq += 1
        want_map = wants_map(self._ticks, self.cfg.irm_map_every)
        core = self.core
        q = irm_query(
            request,
            self._query_seq,
            core.robot_hash,
            core.config.irm.sigma_m,
            asked_at_ns,
            want_map,
            self.cfg.irm_map_radius_m,
        )
        return irm_guide(answer_query(self.irm, q), q, request, core.dt_ns)


class _Planner:
    """services/planner/service.py's PlannerService.tick without the bus (`PlannerCore.tick`)."""

    def __init__(self, core: PlannerCore, period_ticks: int, cmd_delay_periods: int) -> None:
        self.core = core
        self.delay_ns = cmd_delay_periods * period_ticks * PHYSICS_TICK_NS

    def tick(
        self, msg: pb.RobotState, horizon: Horizon | None
    ) -> tuple[tuple[float, ...], pb.MpcPlan, pb.JointPlan | None]:
        measured_ns = int(msg.header.sim_time_ns)
        out = self.core.tick(msg, horizon, self.delay_ns)
        joint = joint_plan_message(out, measured_ns, self.core.name)
        return base_command(out.v_mps, out.omega_radps, out.vy_mps), plan_message(out, measured_ns), joint


# ------------------------------------------------------------------------------------------ building


def _check(scenario: str, planner: str) -> None:
    if planner not in PLANNERS:
        raise ServicesError(f"unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
    if scenario not in SCENARIOS and not Path(scenario).is_file():
        raise ServicesError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)} or a .toml file")


def sim_config(scenario: str, planner: str, settings: RunSettings) -> SimServiceConfig:
    """The sim service's settings as the runner's argv gives them (services/experiments/runner.py)."""
    return SimServiceConfig(
        robot=settings.robot,
        scenario=scenario,
        clock="lockstep",
        duration_s=settings.duration_s,
        seed=settings.seed,
        base_source="mpc",
        mpc_period_ticks=settings.mpc_period_ticks,
        base_service="mpc" if planner.startswith("irm-") else "planner",
        torque_delay_ticks=settings.torque_delay_ticks,
        base_cmd_delay_periods=settings.base_cmd_delay_periods,
        fidelity=settings.fidelity,
        fidelity_off=list(settings.fidelity_off),
    )


def build_sim(cfg: SimServiceConfig) -> tuple[Scenario, SimCore]:
    """The scenario and the SimCore as services/sim/service.py's SimService builds them (build_world)."""
    world = build_world(cfg)
    return world.scenario, world.core


def build_arm(scenario: str, planner: str, settings: RunSettings) -> _Arm:
    arm = ArmSettings(
        robot=settings.robot,
        scenario=scenario,
        nullspace="posture" if planner == "wholebody" else "manip",
        mpc_period_ticks=settings.mpc_period_ticks,
        fidelity=settings.fidelity,
    )
    robot = load_robot_setting(arm.robot)
    sc = load_scenario(arm.scenario, robot)
    controller = ArmController(
        sc.trajectory, arm.gains(), robot=robot, nullspace=arm.nullspace, compensation=arm.compensation()
    )
    warm_up(controller, sc)
    return _Arm(controller, arm)


def build_planner(scenario: str, planner: str, settings: RunSettings) -> _Mpc | _Planner:
    """The base planner's core as its service builds it from the runner's argv."""
    if planner.startswith("irm-"):
        irm_settings = IrmSettings(
            robot=settings.robot,
            backend=planner.removeprefix("irm-"),
            map_path=settings.irm_map or DEFAULT_MAP_PATH,
            weights_path=settings.irm_weights or DEFAULT_WEIGHTS_PATH,
            latency_budget_ms=IRM_LATENCY_BUDGET_MS,
        )
        if irm_settings.torch_threads > 0:  # as the irm service: torch's reductions depend on the threads
            torch.set_num_threads(irm_settings.torch_threads)
        irm = _irm_core(irm_settings)
        cfg = MpcServiceConfig(
            robot=settings.robot,
            scenario=scenario,
            mpc_period_ticks=settings.mpc_period_ticks,
            fallback_map=settings.irm_map,
            cmd_delay_periods=settings.base_cmd_delay_periods,
        )
        core, config, _ = build_core(cfg, mpc_overrides(settings))  # as the runner's --set
        if cfg.fallback_map is not None:
            # services.mpc.fallback.FallbackGrid of the map, loaded: the same BackendIrm on the same map
            try:
                fallback = cached_grid(cfg.fallback_map, load_robot_setting(cfg.robot))
                core.fallback_irm = BackendIrm.from_config(fallback, config.irm)
            except IrmError:
                pass  # as a map that does not load: the chain ends at hold
        return _Mpc(core, irm, cfg)
    cfg = PlannerServiceConfig(
        planner=planner,
        robot=settings.robot,
        scenario=scenario,
        mpc_period_ticks=settings.mpc_period_ticks,
        cmd_delay_periods=settings.base_cmd_delay_periods,
    )
    robot = load_robot_setting(cfg.robot)
    core = PlannerCore(cfg.planner, cfg.mpc_period_ticks * cfg.tick_s, cfg.wholebody_config, robot)
    return _Planner(core, cfg.mpc_period_ticks, cfg.cmd_delay_periods)


# ------------------------------------------------------------------------------------------ the maps

# A map file takes seconds to read and every run of a sweep reads the same one: each process reads it once
# (the voxel maps: services.experiments.runner.cached_grid, which the runner's figures share).
# The backends keep no state between queries, so a shared one answers as a fresh one would.
_LEARNED: dict[tuple[str, int, str], IrmBackend] = {}


def _irm_core(s: IrmSettings) -> IrmServiceCore:
    """services.irm.core.load_core's core, its backends read once per process."""
    robot = load_robot_setting(s.robot)
    grid, grid_error = None, ""
    try:
        grid = cached_grid(s.map_path, robot)
    except IrmError as exc:
        grid_error = str(exc)
    warnings.simplefilter("ignore", UnreachableWarning)  # as load_core: an all-zero slice is an answer

    def learned_loader() -> IrmBackend:
        key = (*map_file_key(s.weights_path), s.device)
        if key not in _LEARNED:
            _LEARNED[key] = LearnedBackend(s.weights_path, robot=robot, device=s.device)
        return _LEARNED[key]

    config = CoreConfig(latency_budget_ms=s.latency_budget_ms, latency_strikes=s.latency_strikes)
    return IrmServiceCore(
        grid, learned_loader, s.backend, robot_hash=robot.model_hash, config=config, grid_error=grid_error
    )


# ------------------------------------------------------------------------------------------ the run


# the state log copies this many states into its columns at a time: a few numpy calls per batch, not per
# tick, and a bounded number of states kept alive in between
STATE_LOG_BATCH = 256
# what StateColumns.truth holds of a SimState, in its order
_TRUTH_FIELDS = (
    operator.attrgetter("q"),
    operator.attrgetter("base_pose"),
    operator.attrgetter("ee_pos_m"),
    operator.attrgetter("ee_quat_wxyz"),
)


class _StateLog:
    """What the figures read of each state (`metrics.StateColumns`), recorded tick by tick in place of
    the RobotState `state_to_msg` would make: the same values (the message copies doubles and integers
    exactly). The states are kept as they come and copied into the columns `batch` at a time (and at
    `columns`): a SimState's arrays are its own, nothing writes them after its tick (sim.physics.SimState),
    so a copy made later holds the values of the tick."""

    def __init__(self, n_states: int, n_joints: int, fidelity: str, batch: int = STATE_LOG_BATCH) -> None:
        # StateColumns.truth's parts, each flat (state after state): true q [rad], base pose (x m, y m,
        # yaw rad), EE position [m], EE orientation (wxyz)
        self._widths = (n_joints, 3, 3, 4)
        self._parts = tuple(np.empty(n_states * k) for k in self._widths)
        self._rows: list[tuple[int, int, int, bool, bool, int]] = []
        self._fidelity = fidelity
        self._batch = batch
        self._pending: list[tuple[SimState, int]] = []  # (state, echoed task time) not yet copied

    def add(self, state: SimState, task_time_ns: int) -> None:
        """The state, with the task time the sim echoes with it [ns]."""
        pending = self._pending
        pending.append((state, task_time_ns))
        if len(pending) >= self._batch:
            self._flush()

    def _flush(self) -> None:
        """Copy the pending states into the columns: each part of every state in one concatenation (into
        the part's rows, which lie one after another)."""
        pending = self._pending
        if not pending:
            return
        at, to = len(self._rows), len(self._rows) + len(pending)
        states = [s for s, _ in pending]
        for part, k, values in zip(self._parts, self._widths, _TRUTH_FIELDS, strict=True):
            np.concatenate([values(s) for s in states], out=part[at * k : to * k])
        self._rows += [
            (s.tick, s.sim_time_ns, s.contacts, s.arm_holding, s.base_holding, task_ns)
            for s, task_ns in pending
        ]
        pending.clear()

    def columns(self) -> StateColumns:
        """The states recorded so far."""
        self._flush()
        n = len(self._rows)
        tick, sim_ns, contacts, arm_holding, base_holding, task_ns = (
            zip(*self._rows, strict=True) if n else [()] * 6
        )
        return StateColumns(
            np.array(tick, dtype=np.uint64),
            np.array(sim_ns, dtype=np.int64),
            np.concatenate(
                [part[: n * k].reshape(n, k) for part, k in zip(self._parts, self._widths, strict=True)],
                axis=1,
            ),
            np.array(contacts, dtype=np.int64),
            np.array(arm_holding, dtype=bool),
            np.array(base_holding, dtype=bool),
            np.array(task_ns, dtype=np.int64),
            self._fidelity,
        )


def _decide_by_events(
    clock: LockstepClock, tick: int, torques: list[np.ndarray | None], cmds: dict[int, tuple[float, ...]]
) -> tuple[Step, int]:
    """`LockstepClock.step_in_order` by the events the sim service feeds its clock: the state of `tick`
    published, the answers it awaits (`torques[k]`, `cmds[k]`: computed from the state of tick k), the
    step. The step, and the tick whose torque it takes (-1: none)."""
    d = clock.on_published(tick, 0.0)
    taken = clock.awaited("torque")
    if taken is not None:
        d = clock.on_torque(taken, torques[taken], 0.0)
    want = clock.awaited("base_cmd")
    if want is not None:
        d = clock.on_base_cmd(want, cmds[want], 0.0)
    if type(d) is not Step:
        raise ServicesError(f"in-process lockstep: tick {tick} is not ready to step ({d})")
    clock.on_stepped(tick)  # no event comes between the decision and the step
    return d, -1 if taken is None else taken


_frozen = False  # this process's first run froze what its set-up left alive (or found it frozen)


def _freeze_once() -> None:
    """At the process's first run, freeze what is alive (torch, numba, MuJoCo, the maps: ~300k objects):
    it lives as long as the process, and each full collection during a run re-scanned it (0.12 s of CPU).
    Asked once: gc.get_freeze_count walks every frozen object (25-50 ms of CPU each time)."""
    global _frozen
    if not _frozen:
        if not gc.get_freeze_count():
            gc.freeze()
        _frozen = True


def run_inproc(
    scenario: str,
    planner: str,
    settings: RunSettings | None = None,
    *,
    snapshot_ticks: tuple[int, ...] = (),
    keep_messages: bool = True,
    lockstep_events: bool = False,
) -> InprocResult:
    """Run `scenario` with `planner` in this process, in lockstep; the figures as `run_experiment` gives
    them (see the module docstring). The sim's whole MuJoCo configuration (qpos) is kept at the ticks of
    `snapshot_ticks` (for rendering); `keep_messages=False` drops the state and plan messages from the
    result (a sweep's workers send back figures only). The clock decides each step in one call
    (`LockstepClock.step_in_order`: every service here answers every state in order);
    `lockstep_events=True` feeds it the events the sim service feeds it instead: the same run, slower."""
    settings = settings or RunSettings()
    _check(scenario, planner)
    check_base_kind(load_run_robot(settings.robot), planner)
    t0 = time.perf_counter()
    cfg = sim_config(scenario, planner, settings)
    sc, sim = build_sim(cfg)
    arm = build_arm(scenario, planner, settings)
    base = build_planner(scenario, planner, settings)
    clock = LockstepClock(
        tick_timeout_s=cfg.tick_timeout_s,
        start_timeout_s=cfg.start_timeout_s,
        torque_delay_ticks=cfg.torque_delay_ticks,
        base_cmds=True,
        mpc_period_ticks=cfg.mpc_period_ticks,
        base_cmd_delay_periods=cfg.base_cmd_delay_periods,
        base_service=cfg.base_service,
    )
    for service in cfg.start_services():
        clock.on_peer(service, True, 0.0)
    duration_s = cfg.duration_s if cfg.duration_s is not None else sc.duration_s
    n_ticks = int(round(duration_s / sim.config.timestep_s))
    period = cfg.mpc_period_ticks
    torque_delay = clock.torque_delay_ticks
    fidelity = sim.profile.name
    arm_link, base_link = sim.arm_link, sim.base_link  # the timing component's links (None: off)
    # the answers to the state of tick k, at k: every service answers every state, in order
    torques: list[np.ndarray | None] = []  # the torque (None once the sim took it)
    task_ns: list[int] = []  # its task time [ns]: with the ticks, what the figures read of the ArmTorques
    cmds: dict[int, tuple[float, ...]] = {}  # the base command of each MPC tick
    states: list[pb.RobotState] = []
    # without messages, what the figures read of each state (ticks 0..n_ticks)
    log = None if keep_messages else _StateLog(n_ticks + 1, sim.robot.n_joints, fidelity)
    plans: list[pb.MpcPlan] = []
    book = HorizonBook()
    snapshots = frozenset(snapshot_ticks)
    qpos: dict[int, np.ndarray] = {}
    task_time_ns = 0
    _freeze_once()
    state = sim.state
    if state.tick != 0:
        raise ServicesError(f"in-process run: the sim starts at tick {state.tick}, not 0")
    while True:
        tick = state.tick
        planner_tick = tick % period == 0
        msg = None
        if keep_messages or planner_tick:  # the planners read a message (built before any service runs)
            msg = state_to_msg(state, pb.RobotState(), fidelity)
            msg.task_time_ns = task_time_ns  # the sim echoes the newest torque's task time
        if tick in snapshots:
            qpos[tick] = sim.data.qpos.copy()
        # the services answer this state (the last one too: its plan is in the recording), the arm first:
        # its EE horizon is what the planner waits for
        if keep_messages:
            states.append(msg)
            tau, tau_task_ns, horizon = arm.step(msg)
        else:
            log.add(state, task_time_ns)
            tau, tau_task_ns, horizon = arm.step_sim(state, task_time_ns)
        torques.append(tau)
        task_ns.append(tau_task_ns)
        if horizon is not None:
            book.add(horizon)
        if planner_tick:
            cmds[tick], plan_msg, joint = base.tick(msg, book.for_stamp(state.sim_time_ns))
            plans.append(plan_msg)
            if joint is not None:
                arm.add_plan(joint)
        if tick >= n_ticks:
            break
        # the sim's clock: the step, with the answers it takes
        if lockstep_events:
            d, taken = _decide_by_events(clock, tick, torques, cmds)
        else:
            d = clock.step_in_order(tick, torques, cmds)
            taken = tick - torque_delay  # the torque it takes (the clock's rule)
        if taken >= 0:
            task_time_ns = task_ns[taken]  # echoed from the next state on
            torques[taken] = None
        tau, base_cmd = d.tau, d.base_cmd
        if arm_link is not None:  # services/sim/service.py's SimService._late: through the late links
            if tau is not None:
                arm_link.push(tick, tick, tau)
            if base_cmd is not None:
                base_link.push(tick, tick, base_cmd)
            tau, base_cmd = arm_link.pop(tick), base_link.pop(tick)
        state = sim.step(tau, base_cmd)
    figures, series = compute_figures(
        sc,
        sim.robot,
        states if keep_messages else log.columns(),
        plans,
        planner=planner,
        seed=settings.seed,
        expected_ticks=int(round(duration_s * 1000)),
        irm_grid=reference_grid(settings.irm_map, sim.robot),
        torques=TorqueTimes(list(range(len(task_ns))), task_ns),
    )
    return InprocResult(
        figures,
        series,
        states if keep_messages else [],
        plans if keep_messages else [],
        sim_time_s=state.sim_time_ns * 1e-9,
        wall_s=time.perf_counter() - t0,
        clock_counters=dict(clock.counters),
        qpos=qpos,
    )
