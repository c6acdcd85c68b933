"""The MPC service: `irmpc service mpc --scenario linear [--mpc-config deploy/mpc.toml] [--fallback-map F]`.

A thin Zenoh shell around `services.mpc.core.MpcCore`:

* subscribes `sim/state` (RobotState) and `arm/ee_horizon` (EeHorizon); time comes only from the states'
  `header.sim_time_ns` (the newest one seen is "now");
* on every MPC tick (a state whose `tick % --mpc-period-ticks == 0`, the ticks on which the sim's lockstep
  waits for `mpc/cmd_vel` with `for_tick == tick`) it takes the EE horizon of that tick (waiting up to
  `--horizon-wait-ms` for it while the arm, or `--horizon-source`, is alive; else the newest one) and
  moves messages: `core.begin(state, horizon, now)` gives the `IrmRequest` (or a refusal); the shell asks
  `irm/query` about it within `--irm-timeout-ms` (`--irm-first-timeout-ms` for the first answer, and for
  the first after the irm service's token reappears while the core would otherwise hold; not at all while
  the irm service is absent), turns the answer into an `IrmGuide` and hands it, or None and why it is
  missing ("irm_absent", "irm_timeout", "irm_error:<why>", "irm_refused:<why>"), to `core.finish`; then
  it publishes `mpc/cmd_vel` (BaseCmd, `for_tick`), `mpc/plan` (MpcPlan) and the Foxglove `mpc/plan_poses`;
* the prediction (the state when the command takes effect, `--base-cmd-delay-periods`), the fallback chain
  (last map, then the in-process grid of `--fallback-map`, services.mpc.fallback, then hold) and the
  refusals are the core's; `MpcPlan.fallback` reads e.g. "irm_timeout+last_map";
* bad input never crashes it: a state or horizon that does not decode is counted and dropped (no command
  for it: the sim's watchdog holds the base); a non-finite or stale state, a horizon with NaNs and a
  wrong-robot or malformed IRM answer are refused by the core, which brakes the base to a stop ("refused"
  plans, reason in `MpcPlan.reason`), and the command still goes out for the tick;
* holds `irmpc/<robot>/mpc/alive`, publishes `mpc/status` (counters, tick-time figures) at 1 Hz and prints
  one JSON summary line on stdout when it stops.

The fallback map is loaded at start, before the readiness line (a grid map and torch take seconds: loaded
on first use, the first fallback tick would miss the sim's lockstep deadline and make the run depend on
the wall clock). A map that does not load is logged and named in the status; the chain then ends at hold.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

from schemas import foxglove as fg
from schemas import irmpc_pb2 as pb
from services.bus import (
    BusConfig,
    BusError,
    Publisher,
    Shutdown,
    open_session,
    query,
    service_of,
)
from services.mpc.config import MpcConfig
from services.mpc.core import BasePlan, IrmRequest, IrmSource, MpcCore
from services.mpc.fallback import FallbackGrid
from services.mpc.messages import (
    build_query,
    guide_from_answer,
    irm_guide,
    irm_query,
    plan_to_msg,
    state_from_msg,
    wants_map,
)
from services.mpc.obstacles import ObstacleMap
from services.planning.horizon import Horizon, horizon_from_msg, pose_to_matrix
from services.planning.irm_guide import IrmGuide
from services.planning.shell import PlannerShell, PlannerStall
from services.settings import (
    add_settings_arguments,
    comma_list,
    load_robot_setting,
    robot_setting,
    setting,
    settings_from_args,
)
from services.stats import percentiles_us
from sim.scenario import Scenario, load_scenario

SERVICE = "mpc"
PHYSICS_TICK_NS = 1_000_000  # the sim's 1 kHz tick
LOCKSTEP_REASK_S = 0.05  # lockstep: an IRM query that found no queryable is asked again this much later [s]
log = logging.getLogger("irmpc.mpc")


# ------------------------------------------------------------------------------------------ the shell


@dataclass(frozen=True)
class MpcServiceConfig:
    """The service's settings, each also a flag (services.settings); the core's tuning is MpcConfig
    (deploy/mpc.toml, `--mpc-config`, `--set TABLE.KEY=VALUE`)."""

    robot: str | None = robot_setting()
    scenario: str = setting("linear", "linear | spray | inspection | FILE.toml")
    mpc_config: Path | None = setting(None, "MPC settings (default: deploy/mpc.toml)")
    mpc_period_ticks: int = setting(50, "solve on ticks k %% N == 0")
    fallback_map: Path | None = setting(
        None, "grid map for the in-process fallback IRM (default: none; the chain ends at hold)"
    )
    irm_timeout_s: float = setting(0.04, "IRM query budget [ms]", flag="--irm-timeout-ms", scale=1e-3)
    irm_first_timeout_s: float = setting(
        2.0,
        "budget of the first IRM query after the irm service appears [ms]",
        flag="--irm-first-timeout-ms",
        scale=1e-3,
    )
    horizon_wait_s: float = setting(
        0.02, "wait this long for the EE horizon of the tick [ms]", flag="--horizon-wait-ms", scale=1e-3
    )
    horizon_source: str = setting("arm", "service whose liveliness token means an EE horizon is coming")
    wait_for_peers: list[str] = setting(
        help="comma-separated services whose liveliness to see before announcing ready (e.g. arm,irm)",
        parse=comma_list,
        default_factory=list,
    )
    peers_timeout_s: float = setting(10.0, "how long to wait for them [s]")
    # the sim applies the command of MPC tick k from tick k + delay (the sim service's flag of this name):
    # the core then plans from the state predicted at that time under the command still being applied
    cmd_delay_periods: int = setting(
        1,
        "MPC periods between a tick's state and its command taking effect (as the sim's flag)",
        flag="--base-cmd-delay-periods",
        choices=(0, 1),
    )
    lockstep_stall_s: float = setting(
        0.0,
        "the sim runs lockstep: wait for a live arm's EE horizon and a live irm's answer as long as they "
        "are alive, up to this bound [s], then fail the run (0: realtime, the per-tick budgets above)",
    )
    irm_map_every: int = setting(20, "ask for the IRM map slice every N MPC ticks (0: never)")
    irm_map_radius_m: float = setting(1.0, "radius of the IRM map slice asked for [m]")

    def __post_init__(self) -> None:
        if self.cmd_delay_periods not in (0, 1):
            raise BusError(f"cmd_delay_periods must be 0 or 1, got {self.cmd_delay_periods}")
        if self.mpc_period_ticks < 1:
            raise BusError(f"mpc_period_ticks must be >= 1, got {self.mpc_period_ticks}")
        if not (self.irm_timeout_s > 0 and self.irm_first_timeout_s > 0 and self.horizon_wait_s >= 0):
            raise BusError("IRM timeouts must be > 0 and the horizon wait >= 0")

    @property
    def cmd_delay_ns(self) -> int:
        """Sim time from a tick's state to its command taking effect [ns]."""
        return self.cmd_delay_periods * self.mpc_period_ticks * PHYSICS_TICK_NS


class MpcService(PlannerShell):
    """Decode, query, step the core, encode and publish; counters and timings for the status."""

    def __init__(
        self,
        session: zenoh.Session,
        bus: BusConfig,
        core: MpcCore,
        cfg: MpcServiceConfig,
        stop: Shutdown,
    ) -> None:
        super().__init__(
            session,
            bus,
            stop,
            service=SERVICE,
            period_ticks=cfg.mpc_period_ticks,
            horizon_wait_s=cfg.horizon_wait_s,
            watch="*",
            log=log,
            lockstep_stall_s=cfg.lockstep_stall_s,
            horizon_source=cfg.horizon_source,
            n_joints=load_robot_setting(cfg.robot).n_joints,
        )
        self.core, self.cfg = core, cfg
        self.fallbacks: Counter[str] = Counter()
        self.timing_ms: dict[str, list[float]] = {"tick": [], "irm_query": [], "core": [], "qp": []}
        self._alive: set[str] = set()
        self._irm_answered = False  # since the irm service's token (re)appeared
        self._irm_ever_answered = False  # since this service started
        self._query_seq = 0
        self._poses_pub = Publisher(session, bus.key("mpc/plan_poses"), PosesInFrame, source=SERVICE)

    def reset_core(self) -> None:
        self.core.reset()
        self._irm_ever_answered = False  # a new run waits for its first answer as the first run did

    def handle(self, msg: pb.RobotState) -> BasePlan:
        return self.tick(msg)

    def on_alive(self, key: str, alive: bool) -> None:
        service = service_of(key)
        with self._lock:
            if alive:
                if service == "irm" and "irm" not in self._alive:
                    self._irm_answered = False  # its first answer may be slow
                self._alive.add(service)
            else:
                self._alive.discard(service)

    def alive(self, service: str) -> bool:
        with self._lock:
            return service in self._alive

    def _ask_irm(
        self, request: IrmRequest, tick_index: int, asked_at_ns: int
    ) -> tuple[IrmGuide | None, str, float]:
        """The guide from the irm service for `request`, or None and why; and the query's wall time [ms].
        The query (and so its answer) is stamped `asked_at_ns`, the sim time of the state the tick plans
        from, as the plan is; the times it asks about (`sim_time_ns`) start one command delay later."""
        if not self.alive("irm"):
            return None, "irm_absent", 0.0
        self._query_seq += 1
        want_map = wants_map(tick_index, self.cfg.irm_map_every)
        q = irm_query(
            request,
            self._query_seq,
            self.core.robot_hash,
            self.core.config.irm.sigma_m,
            asked_at_ns,
            want_map,
            self.cfg.irm_map_radius_m,
        )
        with self._lock:
            first = not self._irm_answered
            ever = self._irm_ever_answered
        # after the first answer, the long budget only while the core has nothing else: a liveliness flap on
        # a lossy link would block the tick for seconds while the base runs its last command (it wanders)
        first = first and (not ever or request.without_answer == "hold")
        timeout_s = self.cfg.irm_first_timeout_s if first else self.cfg.irm_timeout_s
        lockstep = self.cfg.lockstep_stall_s > 0
        if lockstep:  # a live irm's answer is waited for: a wall-clock budget would make runs differ
            timeout_s = self.cfg.lockstep_stall_s
        t0 = time.perf_counter()
        while True:
            left_s = timeout_s - (time.perf_counter() - t0)
            try:
                answer = query(self.session, self.bus.key("irm/query"), q, timeout_s=max(left_s, 1e-3))
                break
            except BusError as exc:
                ms = 1e3 * (time.perf_counter() - t0)
                text = str(exc)
                if "no reply" not in text:
                    return None, f"irm_error:{text.partition('failed: ')[2][:80]}", ms
                if not lockstep:
                    return None, "irm_timeout", ms
                if ms < 1e3 * timeout_s:
                    # no reply before the budget: no queryable (a killed irm whose token has not gone yet,
                    # or a restarted one not declared yet); ask again while its token stands
                    time.sleep(LOCKSTEP_REASK_S)
                    if not self.alive("irm"):
                        return None, "irm_absent", 1e3 * (time.perf_counter() - t0)
                    continue
                raise PlannerStall(
                    f"lockstep: irm is alive but did not answer query {q.header.seq} within "
                    f"{timeout_s:g} s (--lockstep-stall-s); the run fails rather than planning without it"
                ) from None
        ms = 1e3 * (time.perf_counter() - t0)
        with self._lock:
            self._irm_answered = self._irm_ever_answered = True
        guide, why = irm_guide(answer, q, request, self.core.dt_ns)
        return guide, why, ms

    def tick(self, msg: pb.RobotState) -> BasePlan:
        """One MPC tick for the state `msg`: the core begins, the IRM is asked, the core finishes; publish."""
        t0 = time.perf_counter()
        measured = state_from_msg(msg)
        with self._lock:
            now_ns = self._now_ns
            tick_index = self.counters["ticks"]
        asked: list[tuple[IrmGuide | None, float]] = []  # the query's guide and wall time [ms], if asked

        def ask(request: IrmRequest) -> tuple[IrmGuide | None, str]:
            guide, why, ms = self._ask_irm(request, tick_index, measured.stamp_ns)
            asked.append((guide, ms))
            return guide, why

        horizon = self.horizon_for(measured.stamp_ns)
        t1 = time.perf_counter()
        plan = self.core.tick(measured, horizon, now_ns, ask)
        guide, query_ms = asked[0] if asked else (None, 0.0)
        core_s = time.perf_counter() - t1 - 1e-3 * query_ms
        v, vy, omega = plan.cmd_twist
        cmd = pb.BaseCmd(v=v, omega=omega, vy=vy, for_tick=int(msg.tick))
        cmd.header.sim_time_ns = measured.stamp_ns if measured.finite() else now_ns
        self._cmd_pub.put(cmd)
        out = plan_to_msg(plan)
        out.header.sim_time_ns = (
            cmd.header.sim_time_ns
        )  # computed at this tick; its states start one delay later
        self._plan_pub.put(out)
        self._poses_pub.put(fg.plan_poses(out))
        tick_ms = 1e3 * (time.perf_counter() - t0)
        with self._lock:
            self.counters["ticks"] += 1
            self.counters["commands"] += 1
            self.statuses[plan.status] += 1
            self.fallbacks[out.fallback or "none"] += 1
            if plan.status == "refused":
                self.counters["refused"] += 1
            if guide is not None:
                self.counters["irm_replies"] += 1  # answers with values (the core may still refuse them)
            for name, value in (
                ("tick", tick_ms),
                ("irm_query", query_ms),
                ("core", 1e3 * core_s),
                ("qp", plan.timing_ms.get("qp", 0.0)),
            ):
                series = self.timing_ms[name]
                series.append(value)
                if len(series) > 100_000:
                    del series[:-10_000]
        return plan

    # ------------------------------------------------------------ status and summary

    def all_counters(self) -> dict[str, int]:
        with self._lock:
            out = self.base_counters()
            for name, series in self.timing_ms.items():
                out.update(percentiles_us(series, name))
        out.update(self.bad.counters())
        return out

    def summary(self) -> dict:
        with self._lock:

            def stats(name: str) -> dict[str, float]:
                a = np.asarray(self.timing_ms[name])
                if a.size == 0:
                    return {}
                return {
                    "median": round(float(np.median(a)), 3),
                    "p99": round(float(np.percentile(a, 99)), 3),
                    "max": round(float(a.max()), 3),
                }

            return {
                "service": SERVICE,
                "ticks": self.counters["ticks"],
                "statuses": dict(self.statuses),
                "fallbacks": dict(self.fallbacks),
                "timing_ms": {name: stats(name) for name in self.timing_ms},
                "counters": {**dict(self.counters), **self.bad.counters()},
            }


# ------------------------------------------------------------------------------------------ entry point


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_settings_arguments(parser, MpcServiceConfig)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="override one MPC setting, e.g. --set horizon.n_steps=30 (repeatable)",
    )
    return parser


def build_core(cfg: MpcServiceConfig, overrides: list[str] = ()) -> tuple[MpcCore, MpcConfig, Scenario]:
    """The core from the settings: the MPC's config file and `overrides` (TABLE.KEY=VALUE), the robot, the
    scenario's obstacles."""
    robot = load_robot_setting(cfg.robot)
    scenario = load_scenario(cfg.scenario, robot)
    config = MpcConfig.load(cfg.mpc_config, list(overrides))
    if config.horizon.command_period_s is None:
        # commands go out every MPC period: the first step's rate limit is the base's over that long
        period_s = min(cfg.mpc_period_ticks * PHYSICS_TICK_NS * 1e-9, config.horizon.dt_s)
        config = dataclasses.replace(
            config, horizon=dataclasses.replace(config.horizon, command_period_s=period_s)
        )
    obstacles = ObstacleMap.from_scenario(scenario.obstacles).merged(
        ObstacleMap.from_records(config.obstacles.map)
    )
    core = MpcCore(config, robot.base, robot.model_hash, obstacles=obstacles, cmd_delay_ns=cfg.cmd_delay_ns)
    return core, config, scenario


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = settings_from_args(MpcServiceConfig, args)
    bus = BusConfig.from_args(args)
    core, config, scenario = build_core(cfg, args.set)
    fallback: FallbackGrid | None = None
    if cfg.fallback_map is not None:
        fallback = FallbackGrid(cfg.fallback_map, config.irm, load_robot_setting(cfg.robot))
        if fallback.load():
            core.fallback_irm = fallback
            log.info("fallback IRM: grid map %s", cfg.fallback_map)
        else:
            log.warning(
                "fallback map %s does not load (%s): fallbacks end at hold", cfg.fallback_map, fallback.error
            )
    stop = Shutdown.install()
    with open_session(bus) as session:
        svc = MpcService(session, bus, core, cfg, stop)
        fb = "none"
        if fallback is not None:
            fb = f"grid {cfg.fallback_map}" if fallback.loaded else f"failed to load ({fallback.error})"
        detail = (
            f"scenario {scenario.name}, N {config.horizon.n_steps} x {config.horizon.dt_s} s, "
            f"period {cfg.mpc_period_ticks} ticks, fallback map: {fb}"
        )

        def wait_for_peers() -> None:
            # know who is there before the first tick (liveliness history arrives asynchronously): a
            # lockstep run must not plan tick 0 without the IRM that answers every later tick
            end = time.monotonic() + cfg.peers_timeout_s
            while any(not svc.alive(p) for p in cfg.wait_for_peers) and time.monotonic() < end:
                time.sleep(0.01)

        svc.serve(
            detail, "degraded" if fallback is not None and not fallback.loaded else "running", wait_for_peers
        )
    print(json.dumps(svc.summary()), flush=True)
    sys.stdout.flush()
    if svc.fatal is not None:
        print(f"irmpc mpc: {svc.fatal}", file=sys.stderr, flush=True)
        return 1
    return 0


__all__ = [
    "FallbackGrid",
    "Horizon",
    "IrmSource",
    "MpcService",
    "MpcServiceConfig",
    "add_arguments",
    "build_core",
    "build_query",
    "guide_from_answer",
    "horizon_from_msg",
    "main",
    "plan_to_msg",
    "pose_to_matrix",
    "state_from_msg",
]
