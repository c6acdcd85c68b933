"""The planner service's pure core: a base planner (wholebody, offset, fixed) as (state, EE horizon) ->
command and plans, and the messages of one output. No session, no clock of its own: a test or an experiment
drives it synchronously; services/planner/service.py is its bus shell."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas import irmpc_pb2 as pb
from services.errors import ServicesError
from services.planner import get_planner
from services.planner.errors import PlannerError
from services.planner.simple import OffsetConfig
from services.planning import dynamics
from services.planning.horizon import EeHorizon, Horizon
from sim.robot import Robot, load_robot

SERVICE = "planner"
PHYSICS_TICK_NS = 1_000_000  # the sim's 1 kHz tick
PLANNERS: tuple[str, ...] = ("wholebody", "offset", "fixed")


@dataclass
class PlannerOutput:
    """One tick's result: the base command, what the plan message says, and the joint plan if any."""

    v_mps: float
    omega_radps: float
    status: str  # "solved" | "refused" | the wholebody solver's status
    reason: str = ""
    solve_ms: float = 0.0
    tick_ms: float = 0.0
    base_plan: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) x m, y m, yaw rad
    base_times_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cost_terms: dict[str, float] = field(default_factory=dict)
    joint_times_ns: np.ndarray | None = None  # (M,) with joint_q (M, n), joint_qd (M, n): wholebody only
    joint_q: np.ndarray | None = None
    joint_qd: np.ndarray | None = None
    vy_mps: float = 0.0  # sideways speed command (base frame y) [m/s]: the omni wholebody's; 0 otherwise


class PlannerCore:
    """A base planner of services/planner as (state, EE horizon) -> PlannerOutput; no session, no clock.

    Args:
        name: one of PLANNERS.
        period_s: the control period (the MPC period) [s]: the offset planner's rate limit uses it.
        wholebody_config: a WholeBodyConfig file (default deploy/wholebody.toml).
        robot: the robot (default: the Panda on the Scout): its joint count, the whole-body model's.
        base_kind: the wholebody planner's base model ("skid_steer" | "diff_drive" | "omni"); None: the
            config's `base_kind`, else the robot's. offset and fixed command (v, ω), which every base takes.
    """

    def __init__(
        self,
        name: str,
        period_s: float,
        wholebody_config: Path | None = None,
        robot: Robot | None = None,
        base_kind: str | None = None,
    ) -> None:
        if name not in PLANNERS:
            raise ServicesError(f"planner {name!r} is not served here; valid: {', '.join(PLANNERS)}")
        if not period_s > 0:
            raise ServicesError(f"period_s must be > 0, got {period_s}")
        self.name, self.period_s = name, period_s
        self.robot = robot or load_robot()
        self.n_joints = self.robot.n_joints
        # the offset planner: the robot's base limits and its offset (its file's, else its home reach)
        self.offset_config = OffsetConfig.for_robot(self.robot)
        self.entry = get_planner(name).load()
        self.wholebody = None
        if name == "wholebody":
            from services.planner.wholebody import WholeBodyConfig

            config = (
                WholeBodyConfig.from_toml(wholebody_config)
                if wholebody_config
                else WholeBodyConfig.from_toml()
            )
            if base_kind is not None:
                config = dataclasses.replace(config, base_kind=base_kind)
            self.wholebody = self.entry(config, self.robot)
        # the base model of the commands: the wholebody's (unicycle or omni); (v, ω) for offset and fixed
        self.model = (
            dynamics.base_model(self.wholebody.base_kind) if self.wholebody is not None else dynamics.UNICYCLE
        )
        self._prev = (0.0, 0.0)
        # the base input (v, ω) or (vx, vy, ω) the sim applies until a tick's command takes effect
        self._last_cmd = np.zeros(self.model.nu)

    @property
    def reach_ns(self) -> int:
        """How far ahead of its state a tick needs the EE reference [ns] (the wholebody horizon; 0 else)."""
        wb = self.wholebody
        return int(round((wb.config.horizon_steps * wb.config.dt_s if wb is not None else 0.0) * 1e9))

    def reset(self) -> None:
        self._prev = (0.0, 0.0)
        self._last_cmd = np.zeros(self.model.nu)
        if self.wholebody is not None:
            self.wholebody.reset()

    def _held(self, status: str, reason: str, t0: float) -> PlannerOutput:
        self._prev = (0.0, 0.0)
        return PlannerOutput(0.0, 0.0, status, reason, tick_ms=1e3 * (time.perf_counter() - t0))

    def step(
        self,
        stamp_ns: int,
        base_xy_yaw: np.ndarray,
        base_twist: np.ndarray,
        q: np.ndarray,
        ee: EeHorizon | None,
    ) -> PlannerOutput:
        """Plan from the base pose (x m, y m, yaw rad) and twist (v m/s, ω rad/s; (vx, vy, ω) for the omni
        wholebody), the joint angles q (n,) [rad], at sim time stamp_ns, toward the EE reference `ee`."""
        t0 = time.perf_counter()
        base = np.asarray(base_xy_yaw, dtype=np.float64)
        twist = np.asarray(base_twist, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        if base.shape != (3,) or twist.shape != (self.model.nu,) or q.shape != (self.n_joints,):
            return self._held("refused", f"bad_state: shapes {base.shape}, {twist.shape}, {q.shape}", t0)
        if not (np.all(np.isfinite(base)) and np.all(np.isfinite(twist)) and np.all(np.isfinite(q))):
            return self._held("refused", "bad_state: not finite", t0)
        if ee is None:
            return self._held("refused", "no_ee_horizon", t0)
        why = ee.problem()
        if why is not None:
            return self._held("refused", f"bad_ee_horizon:{why}", t0)
        if self.name == "fixed":
            cmd = self.entry(base, ee.at(np.array([stamp_ns]))[0])
            out = PlannerOutput(cmd.v, cmd.omega, "solved")
            out.base_plan, out.base_times_ns = base[None].copy(), np.array([stamp_ns], dtype=np.int64)
        elif self.name == "offset":
            cmd = self.entry(
                base,
                ee.at(np.array([stamp_ns]))[0],
                config=self.offset_config,
                v_omega_prev=self._prev,
                dt_s=self.period_s,
            )
            out = PlannerOutput(cmd.v, cmd.omega, "solved")
            out.base_plan, out.base_times_ns = base[None].copy(), np.array([stamp_ns], dtype=np.int64)
        else:
            out = self._wholebody(stamp_ns, base, twist, q, ee)
        self._prev = (out.v_mps, out.omega_radps)
        out.tick_ms = 1e3 * (time.perf_counter() - t0)
        return out

    def tick(self, msg: pb.RobotState, horizon: Horizon | None, delay_ns: int = 0) -> PlannerOutput:
        """One MPC tick of the state `msg` with the EE horizon of its tick (None: none came): the sim applies
        the command from `delay_ns` [ns] of sim time later (its --base-cmd-delay-periods), so the plan starts
        from the state predicted then, under the command it applies until then (joints at their current
        rates), toward the horizon extended over the planner's reach; `step` plans it."""
        stamp = int(msg.header.sim_time_ns) + delay_ns
        base = np.array([msg.base_x, msg.base_y, msg.base_yaw])
        twist = self.model.input_from_twist(msg.base_v, msg.base_v_lateral, msg.base_omega)
        n = self.n_joints
        q = np.array(msg.q) if len(msg.q) == n else np.full(n, np.nan)
        if delay_ns and np.all(np.isfinite(base)):
            base = self.model.step(base, self._last_cmd, delay_ns * 1e-9)
            twist = self._last_cmd.copy()
            if len(msg.qd) == n:
                q = q + np.array(msg.qd) * (delay_ns * 1e-9)
        ee = None
        if horizon is not None:
            ee = horizon.extended(stamp + self.reach_ns, 100_000_000)
        out = self.step(stamp, base, twist, q, ee)
        self._last_cmd = self.model.input_from_twist(out.v_mps, out.vy_mps, out.omega_radps)
        return out

    def _wholebody(
        self, stamp_ns: int, base: np.ndarray, twist: np.ndarray, q: np.ndarray, ee: EeHorizon
    ) -> PlannerOutput:
        wb = self.wholebody
        n, dt_s = wb.config.horizon_steps, wb.config.dt_s
        dt_ns = int(round(dt_s * 1e9))
        times = stamp_ns + dt_ns * np.arange(n + 1, dtype=np.int64)
        try:
            plan = wb.step(base, q, ee.at(times), stamp_ns * 1e-9, base_velocity=twist)
        except PlannerError as exc:
            self.wholebody.reset()
            return PlannerOutput(0.0, 0.0, "refused", f"planner_error: {exc}")
        out = PlannerOutput(
            plan.v,
            plan.omega,
            plan.status,
            "" if plan.ok else f"qp {plan.status}",
            solve_ms=plan.solve_ms,
            cost_terms=dict(plan.cost_terms),
            vy_mps=plan.vy,
        )
        out.base_plan = np.vstack((base[None], plan.base_plan))
        out.base_times_ns = times
        if plan.ok:
            out.joint_times_ns = times
            out.joint_q = np.vstack((q[None], plan.q_plan))
            out.joint_qd = np.vstack((plan.qd_plan, plan.qd_plan[-1:]))
        return out


def plan_message(out: PlannerOutput, stamp_ns: int) -> pb.MpcPlan:
    """The MpcPlan of a planner tick (inputs: the command now; states: the planned base poses)."""
    msg = pb.MpcPlan(
        status=out.status,
        solve_ms=float(out.solve_ms),
        reason=out.reason,
        fallback="hold" if out.status != "solved" else "",
    )
    msg.header.sim_time_ns = int(stamp_ns)
    msg.header.source = SERVICE
    msg.x.extend(out.base_plan[:, 0].tolist())
    msg.y.extend(out.base_plan[:, 1].tolist())
    msg.yaw.extend(out.base_plan[:, 2].tolist())
    msg.sim_time_ns.extend(int(t) for t in out.base_times_ns)
    msg.v.append(float(out.v_mps))
    msg.omega.append(float(out.omega_radps))
    if out.vy_mps != 0.0:  # an omni base's command; a unicycle's plan has no vy
        msg.vy.append(float(out.vy_mps))
    for name, value in out.cost_terms.items():
        if math.isfinite(value):
            msg.cost_terms[name] = float(value)
    return msg


def joint_plan_message(out: PlannerOutput, stamp_ns: int, planner: str) -> pb.JointPlan | None:
    """The JointPlan of a wholebody tick, None when the tick has none."""
    if out.joint_q is None or out.joint_qd is None or out.joint_times_ns is None:
        return None
    msg = pb.JointPlan(n_steps=len(out.joint_times_ns), planner=planner)
    msg.header.sim_time_ns = int(stamp_ns)
    msg.q.extend(out.joint_q.reshape(-1).tolist())
    msg.qd.extend(out.joint_qd.reshape(-1).tolist())
    msg.sim_time_ns.extend(int(t) for t in out.joint_times_ns)
    return msg
