"""The planner service: `irmpc service planner --planner wholebody|offset|fixed --scenario linear`.

The base planners that are not the IRM-guided MPC (services/planner/), behind the same bus contract as
the MPC service, so the sim, the recorder and the access rules treat every base planner alike:

* subscribes `sim/state` and `arm/ee_horizon`; time comes only from the states' sim time;
* on every MPC tick (`tick % --mpc-period-ticks == 0`, the ticks the sim's lockstep waits for) it plans
  from the measured state and the EE reference of that tick, and publishes `mpc/cmd_vel` (BaseCmd with
  `for_tick`) and `mpc/plan` (MpcPlan: status, solve time, the predicted base poses where the planner has
  them); `wholebody` first publishes `planner/joint_plan` (JointPlan: the measured configuration, then
  the planned one at each horizon step), the arm's null-space posture target (`--nullspace posture`);
* `PlannerCore` is the pure part (state and horizon in, command and plans out, no session): a test or an
  experiment can drive it synchronously;
* bad input (a non-finite state, a horizon with NaNs, no horizon yet) and a failed wholebody solve give a
  held base (v = ω = 0; "refused" or the solver's status in the plan) and no joint plan; nothing crashes;
* holds `irmpc/<robot>/planner/alive`, publishes `planner/status` at 1 Hz and prints a JSON summary line
  on stdout when it stops.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from schemas import irmpc_pb2 as pb
from services.bus import (
    BusConfig,
    Publisher,
    Shutdown,
    open_session,
)
from services.errors import ServicesError
from services.planner.core import (
    PHYSICS_TICK_NS,
    PLANNERS,
    SERVICE,
    PlannerCore,
    PlannerOutput,
    joint_plan_message,
    plan_message,
)
from services.planning.horizon import Horizon
from services.planning.shell import PlannerShell
from services.settings import (
    add_settings_arguments,
    load_robot_setting,
    robot_setting,
    setting,
    settings_from_args,
)
from services.stats import percentiles_us
from sim.scenario import load_scenario

log = logging.getLogger("irmpc.planner")


class PlannerService(PlannerShell):
    """The shell (services.planning.shell): steps the core on MPC ticks, encodes and publishes."""

    def __init__(
        self,
        session: zenoh.Session,
        bus: BusConfig,
        core: PlannerCore,
        period_ticks: int,
        stop: Shutdown,
        horizon_wait_s: float = 0.02,
        cmd_delay_periods: int = 1,
        lockstep_stall_s: float = 0.0,
    ) -> None:
        super().__init__(
            session,
            bus,
            stop,
            service=SERVICE,
            period_ticks=period_ticks,
            horizon_wait_s=horizon_wait_s,
            watch="arm",
            log=log,
            lockstep_stall_s=lockstep_stall_s,
            n_joints=core.n_joints,
        )
        self.core = core
        self.cmd_delay_periods = cmd_delay_periods
        self.tick_ms: list[float] = []
        self.solve_ms: list[float] = []
        self._joint_pub = Publisher(session, bus.key("planner/joint_plan"), pb.JointPlan, source=SERVICE)

    def reset_core(self) -> None:
        self.core.reset()

    def handle(self, msg: pb.RobotState) -> PlannerOutput:
        return self.tick(msg, self.horizon_for(int(msg.header.sim_time_ns)))

    def tick(self, msg: pb.RobotState, horizon: Horizon | None) -> PlannerOutput:
        # the sim applies this command from tick + delay (its --base-cmd-delay-periods): the core plans
        # from the state predicted then (PlannerCore.tick)
        measured_ns = int(msg.header.sim_time_ns)  # messages are stamped with the tick they were computed at
        out = self.core.tick(msg, horizon, self.cmd_delay_periods * self.period_ticks * PHYSICS_TICK_NS)
        joint = joint_plan_message(out, measured_ns, self.core.name)
        if joint is not None:  # before the command: the arm has it before the sim's next tick
            self._joint_pub.put(joint)
        cmd = pb.BaseCmd(
            v=float(out.v_mps), omega=float(out.omega_radps), vy=float(out.vy_mps), for_tick=int(msg.tick)
        )
        cmd.header.sim_time_ns = measured_ns
        self._cmd_pub.put(cmd)
        self._plan_pub.put(plan_message(out, measured_ns))
        with self._lock:
            self.counters["ticks"] += 1
            self.counters["commands"] += 1
            self.counters["joint_plans"] += int(joint is not None)
            self.statuses[out.status] += 1
            self.tick_ms.append(out.tick_ms)
            self.solve_ms.append(out.solve_ms)
            if len(self.tick_ms) > 100_000:
                del self.tick_ms[:-10_000], self.solve_ms[:-10_000]
        return out

    def all_counters(self) -> dict[str, int]:
        with self._lock:
            out = self.base_counters()
            out.update(percentiles_us(self.tick_ms, "tick"))
            out.update(percentiles_us(self.solve_ms, "solve"))
        out.update(self.bad.counters())
        return out

    def summary(self) -> dict:
        with self._lock:
            a = np.asarray(self.tick_ms)
            timing = {}
            if a.size:
                timing = {
                    "median": round(float(np.median(a)), 3),
                    "p99": round(float(np.percentile(a, 99)), 3),
                }
            return {
                "service": SERVICE,
                "planner": self.core.name,
                "ticks": self.counters["ticks"],
                "statuses": dict(self.statuses),
                "tick_ms": timing,
                "counters": {**dict(self.counters), **self.bad.counters()},
            }


@dataclass(frozen=True)
class PlannerServiceConfig:
    """The planner service's settings, each also a flag (services.settings)."""

    planner: str = setting("", "the base planner to run (required)", choices=PLANNERS)
    robot: str | None = robot_setting()
    scenario: str = setting("linear", "linear | spray | inspection | FILE.toml")
    mpc_period_ticks: int = setting(50, "plan on ticks k %% N == 0")
    tick_s: float = setting(0.001, "the sim's physics tick [s]")
    wholebody_config: Path | None = setting(None, "wholebody settings (default: deploy/wholebody.toml)")
    horizon_wait_s: float = setting(
        0.02, "wait this long for the EE horizon of the tick [ms]", flag="--horizon-wait-ms", scale=1e-3
    )
    cmd_delay_periods: int = setting(
        1,
        "MPC periods between a tick's state and its command taking effect (as the sim's flag)",
        flag="--base-cmd-delay-periods",
        choices=(0, 1),
    )
    lockstep_stall_s: float = setting(
        0.0,
        "the sim runs lockstep: wait for a live arm's EE horizon as long as it is alive, up to this bound "
        "[s], then fail the run (0: realtime, --horizon-wait-ms)",
    )

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ServicesError(f"--planner {self.planner!r}; valid: {', '.join(PLANNERS)}")
        if self.mpc_period_ticks < 1:
            raise ServicesError(f"--mpc-period-ticks must be >= 1, got {self.mpc_period_ticks}")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_settings_arguments(parser, PlannerServiceConfig)
    return parser


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = settings_from_args(PlannerServiceConfig, args)
    robot = load_robot_setting(cfg.robot)
    scenario = load_scenario(cfg.scenario, robot)  # checks it; the reference itself comes from the arm
    core = PlannerCore(cfg.planner, cfg.mpc_period_ticks * cfg.tick_s, cfg.wholebody_config, robot)
    bus = BusConfig.from_args(args)
    stop = Shutdown.install()
    with open_session(bus) as session:
        svc = PlannerService(
            session,
            bus,
            core,
            cfg.mpc_period_ticks,
            stop,
            cfg.horizon_wait_s,
            cfg.cmd_delay_periods,
            cfg.lockstep_stall_s,
        )
        svc.serve(f"planner {cfg.planner}, scenario {scenario.name}, period {cfg.mpc_period_ticks} ticks")
    print(json.dumps(svc.summary()), flush=True)
    sys.stdout.flush()
    if svc.fatal is not None:
        print(f"irmpc planner: {svc.fatal}", file=sys.stderr, flush=True)
        return 1
    return 0
