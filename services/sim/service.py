"""The sim service: `irmpc service sim --scenario linear --clock lockstep|realtime`.

A thin shell around `sim.physics.SimCore`: publishes `sim/state` (RobotState) every physics tick, takes
`arm/torque` (ArmTorque) and `mpc/cmd_vel` (BaseCmd), and steps the core. Holds `irmpc/<robot>/sim/alive`,
publishes `sim/status` (counters) at 1 Hz, and prints one JSON summary line on stdout when it ends (the
session, token, status and summary are services/sim/shell.serve's, shared with the base-only sim). What
each tick waits for is the pure clock's to decide (services/sim/clock.py); the shell feeds it the Zenoh
callbacks and the wall clock and acts on its decisions.

Clocks:

* `lockstep`: tick k publishes the state of tick k, then waits for the ArmTorque with `for_tick == k`
  (k - 1 with `--torque-delay-ticks 1`), and, on MPC ticks (k % mpc_period_ticks == 0, with
  `--base-source mpc`), for the BaseCmd with `for_tick == k - base_cmd_delay_periods * mpc_period_ticks`;
  then steps. A run is reproducible
  bit for bit (all but `header.wall_time_ns` and `header.run_id`). The wait is for services that are
  alive (liveliness), as long as they are: a live service silent past `--tick-timeout-ms` (a long bound,
  60 s by default) fails the run (LockstepStall: non-zero exit, the wait named), it never steps on
  without its answer, so a loaded machine cannot change a lockstep run. A dead planner is not waited
  for: its token vanishes, the tick goes on without (`lockstep_timeouts`). The arm is (`--arm-outage
  wait`, the default): a lockstep world does not step without its arm, so sim time stands while the arm
  is down (up to `--start-timeout-s`, then LockstepStall), and when its token is back the states it owes
  answers to go out again on `sim/state_resend` (the last RESEND_STATES kept, as published). With
  `--arm-outage hold` a killed arm is not waited for: the sim runs on and the arm's watchdog holds it
  5 ms of sim time later; a restarted arm is waited for again from the tick its token appears (the
  realtime clock always steps on so). Before tick 0 the
  sim waits (`--start-timeout-s`) for the services of `--wait-for` (default: arm, plus the base service
  with `--base-source mpc`).
  No hand-off on the loop's critical path: the callback whose command completes a tick's inputs (Zenoh's
  thread) steps the core and publishes the next state itself. The stepping thread watches the deadlines
  and takes the ticks that need nobody's answer (before the first torque, a dead arm, an answer that
  came early) and the events that found the lock taken. One lock orders them; the sequence of core
  steps, hence the run, is the same either way. Stopped (SIGINT / SIGTERM), a tick still waiting is not
  stepped: the last state published stands.
* `realtime`: paced by the wall clock (1 tick per `timestep_s`); each tick applies the newest command
  that arrived (if it is fresh: newer than the last applied and at most arm_timeout old), never waits.
  A tick that starts later than the end of its slot counts as a deadline miss; the schedule re-anchors
  after a lag of 20 ticks (counted as `resyncs`).

Fidelity: `--fidelity ideal|realistic|FILE.toml` (sim/fidelity.py) and `--fidelity-off friction,...`
choose how the plant and the sensing differ from the controllers' model; the states carry the measured
fields and the truth (`*_true`). With the `timing` component, every torque and base command passes
through the core's LateLink (`arm_link`, `base_link`) after the lockstep wait: it may apply a few ticks
later than the lockstep's own delay (seeded, so lockstep runs still repeat).

With `--arm external --clock robot` another service has the arm (the franka service publishes sim/state):
the sim runs its base alone on the robot's cycles and publishes sim/base_state (services/sim/base_only.py).

Base commands: `--base-source profile` (default) applies the scenario's scripted (v, ω) profile inside
the sim each tick (no MPC); `mpc` takes `mpc/cmd_vel`; `none` leaves the base
at rest. Commands are taken as services/bus/validate.py says (the encoding names the type, one finite torque per joint of the robot,
finite speeds, `for_tick` no later than the last published state and at most COMMAND_BEHIND_PERIODS + the
base delay MPC periods behind it; rejections counted as `bad_input/<reason>@<key>`), then the core clamps
out-of-range values (counted). Every state carries `header.run_id` (this sim's start time [ns]): consumers
take a new one as a restart.

With `--checkpoint FILE` the core's snapshot goes to FILE every `--checkpoint-every-ticks` (sim/checkpoint.py);
with `--resume` a (re)started sim continues from it, its state stream's seq included.

Frames: with every TF_EVERY_TICKS-th state (50 Hz; from a thread of its own, `FramePublisher`, off the
tick's critical path) the sim publishes `sim/tf`, three Foxglove
FrameTransforms stamped with the state's sim time: world -> base_link, base_link -> panda_link0 (the
arm's mount) and panda_link0 -> ee (`frame_transforms`), so Foxglove's 3-D panel shows the robot's frames
from any recording. Every state carries `task_time_ns`, the task time of the newest ArmTorque taken: a
restarted arm resumes the task from it (services/arm/core.TaskClock); a checkpoint keeps it. With a base the sim scripts itself
(`--base-source profile|none`) the task runs on sim time, as that base does, and `task_time_ns` is the
state's sim time.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque
from pathlib import Path
from queue import SimpleQueue

import numpy as np
import zenoh
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

from schemas import foxglove as fg
from schemas import irmpc_pb2 as pb
from services.bus import BadInput, BusConfig, Publisher, Shutdown, decode_put, service_of, watch_alive
from services.bus.liveliness import alive_key
from services.bus.validate import check_arm_torque, check_tick_window
from services.errors import ServicesError
from services.settings import add_settings_arguments, settings_from_args
from services.sim.base_only import BaseOnlySim
from services.sim.clock import HOLD, Decision, LockstepClock, RealtimeClock, Step, Wait
from services.sim.core import (
    SimServiceConfig,
    build_world,
    check_base_cmd_for,
    state_to_msg,
    true_base_pose,
    true_ee_pose,
)
from services.sim.shell import SERVICE, serve, wait_for_services
from sim.checkpoint import read_checkpoint, restore_checkpoint, write_checkpoint
from sim.errors import SimError
from sim.physics import SimState, base_command
from sim.trajectory import quat_to_matrix, shepperd_wxyz

__all__ = ["SERVICE", "SimService", "SimServiceConfig", "add_arguments", "main", "state_to_msg"]

log = logging.getLogger("irmpc.sim")

_TORQUE, _BASE_CMD, _PEER = 0, 1, 2  # the kinds of event the callbacks queue
_CALLBACK_LOCK_S = (
    0.002  # a callback waits this long for the lock, then leaves its event to the stepping thread
)
_POLL_S = 0.05  # the stepping thread's longest sleep


TF_EVERY_TICKS = 20
RESEND_STATES = 4  # states kept to send again: the awaited torque is at most torque_delay_ticks (1) behind
"""sim/tf goes out with every 20th state (50 Hz at 1 kHz physics): enough for a 3-D view, a fiftieth
of the state stream's load."""
ARMBASE_FRAME = "panda_link0"  # the default robot's; another robot's is its arm base link


def _pose_of(T: np.ndarray) -> pb.Pose:
    qw, qx, qy, qz = shepperd_wxyz(T[:3, :3])
    return pb.Pose(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3]), qw=qw, qx=qx, qy=qy, qz=qz)


def frame_transforms(
    state: pb.RobotState, T_base_armbase: np.ndarray, armbase_frame: str = ARMBASE_FRAME
) -> list[FrameTransform]:
    """sim/tf of one state (Foxglove FrameTransforms, stamped with its sim time), of the sim's truth:
    world -> base_link (the base on the floor at its pose), base_link -> panda_link0 (the arm's mount) and
    panda_link0 -> ee (the EE in the arm base: T_world_armbase⁻¹ T_world_ee)."""
    t_ns = state.header.sim_time_ns
    x, y, yaw = true_base_pose(state)  # where the robot is, whatever a fidelity profile let it measure
    qw, qx, qy, qz = fg.yaw_quat_wxyz(yaw)
    base = pb.Pose(x=x, y=y, z=0.0, qw=qw, qx=qx, qy=qy, qz=qz)
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = quat_to_matrix([base.qw, base.qx, base.qy, base.qz])
    T_world_base[:3, 3] = (base.x, base.y, base.z)
    e = true_ee_pose(state)
    T_world_ee = np.eye(4)
    T_world_ee[:3, :3] = quat_to_matrix([e.qw, e.qx, e.qy, e.qz])
    T_world_ee[:3, 3] = (e.x, e.y, e.z)
    T_armbase_ee = np.linalg.inv(T_world_base @ T_base_armbase) @ T_world_ee
    out = []
    for parent, child, pose in (
        (fg.WORLD_FRAME, fg.BASE_FRAME, base),
        (fg.BASE_FRAME, armbase_frame, _pose_of(T_base_armbase)),
        (armbase_frame, fg.EE_FRAME, _pose_of(T_armbase_ee)),
    ):
        tf = FrameTransform(parent_frame_id=parent, child_frame_id=child, timestamp=fg.timestamp(t_ns))
        tf.translation.x, tf.translation.y, tf.translation.z = pose.x, pose.y, pose.z
        tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = pose.qw, pose.qx, pose.qy, pose.qz
        out.append(tf)
    return out


class FramePublisher:
    """sim/tf off the tick's critical path: the stepping callback hands a copy of every TF_EVERY_TICKS-th
    state to this thread, which computes `frame_transforms` and puts them. Three puts and a matrix inverse
    in the callback held the next tick back by ~60 us a tick on average (thread CPU time, 5000 lockstep
    ticks), and no controller reads sim/tf, so a lockstep run's figures cannot depend on when they go out.
    `close()` publishes what is queued, then stops."""

    def __init__(
        self, publisher: Publisher, T_base_armbase: np.ndarray, armbase_frame: str = ARMBASE_FRAME
    ) -> None:
        self._pub = publisher
        self._T_base_armbase = T_base_armbase
        self._armbase_frame = armbase_frame
        self._queue: SimpleQueue[pb.RobotState | None] = SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="sim-tf", daemon=True)
        self._thread.start()

    def submit(self, state: pb.RobotState) -> None:
        snapshot = pb.RobotState()
        snapshot.CopyFrom(state)  # the service reuses its message for the next tick
        self._queue.put(snapshot)

    def _run(self) -> None:
        while (state := self._queue.get()) is not None:
            try:
                for tf in frame_transforms(state, self._T_base_armbase, self._armbase_frame):
                    self._pub.put(tf)
            except Exception:  # a frame the view misses is no reason to stop the robot's stream
                log.debug("sim/tf failed", exc_info=True)

    def close(self, timeout_s: float = 10.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout_s)


class SimService:
    """The shell: owns a SimCore, its clock, the publishers and the subscriptions; `run_lockstep()` /
    `run_realtime()` drive the core.

    The callbacks queue their events (`_events`); whoever holds `_lock` feeds them to the clock and acts
    on its decision (`_pump`, `_step`)."""

    def __init__(self, session: zenoh.Session, bus: BusConfig, cfg: SimServiceConfig, stop: Shutdown) -> None:
        self.bus, self.cfg, self.stop = bus, cfg, stop
        self.robot, self.scenario, self.profile, self.core = build_world(cfg)
        self.bad = BadInput(log)
        first_seq, self.resumed_from_tick = 0, None
        self._task_time_ns = 0  # of the newest ArmTorque taken (RobotState.task_time_ns; a checkpoint's)
        if cfg.resume and cfg.checkpoint is not None and Path(cfg.checkpoint).exists():
            first_seq = self._resume(Path(cfg.checkpoint))
        self.counters: dict[str, int] = {"ticks": 0}
        self._checkpoints = 0
        self._torques_received = self._cmds_received = 0
        self._base_from_bus = cfg.base_source == "mpc"
        self._timing = self.core.arm_link is not None  # the timing component's links are on
        self.clock: LockstepClock | RealtimeClock
        if cfg.clock == "lockstep":
            self.clock = LockstepClock(
                tick_timeout_s=cfg.tick_timeout_s,
                start_timeout_s=cfg.start_timeout_s,
                torque_delay_ticks=cfg.torque_delay_ticks,
                base_cmds=self._base_from_bus,
                mpc_period_ticks=cfg.mpc_period_ticks,
                base_cmd_delay_periods=cfg.base_cmd_delay_periods,
                base_service=cfg.base_service,
                wait_while_down=("arm",) if cfg.arm_outage == "wait" else (),
            )
        else:
            self.clock = RealtimeClock(
                timestep_s=self.core.config.timestep_s,
                stale_ticks=self.core.config.arm_timeout_ticks,
                base_cmds=self._base_from_bus,
            )
        self._now = time.perf_counter  # the clock's time (monotonic)
        self._alive: set[str] = set()
        self._events: deque[tuple[int, object, object]] = (
            deque()
        )  # from the callbacks, for whoever holds _lock
        self._lock = threading.Lock()  # over the clock, the core and the state publisher
        self._wake = threading.Event()  # an event to take, a service came or went, the run ended
        self._callbacks_step = False  # lockstep, once running: a callback may step the tick it completes
        self._lockstep = cfg.clock == "lockstep"
        self._last_out = False  # lockstep: the last state is out, its answers awaited
        self._done = False
        self._error: BaseException | None = None  # raised in a callback: the stepping thread raises it
        self._n: int | None = None
        self._state = self.core.state  # the state published last
        self._msg = pb.RobotState()
        # a new run for the consumers (they reset on a new run_id, never on a tick that looks like one)
        self.run_id = time.time_ns()
        self._msg.header.run_id = self.run_id
        self._published_tick = -1  # the commands' clock: none may answer a later tick than this
        self._behind_ticks = cfg.behind_ticks()
        self._pub = Publisher(
            session, bus.key("sim/state"), pb.RobotState, source=SERVICE, first_seq=first_seq
        )
        self._tf_pub = Publisher(session, bus.key("sim/tf"), FrameTransform, source=SERVICE)
        # lockstep: the states a restarted arm owes answers to, sent again (their payloads as published)
        self._resend_pub = Publisher(session, bus.key("sim/state_resend"), pb.RobotState, history_s=0)
        self._recent: deque[tuple[int, bytes]] = deque(maxlen=RESEND_STATES)
        self._resent = 0
        self._T_base_armbase = self.robot.T_base_armbase
        self._frames = FramePublisher(self._tf_pub, self._T_base_armbase, self.robot.arm_base_link)
        self._last_checkpoint_tick = -1
        self._subs = [
            session.declare_subscriber(bus.key("arm/torque"), self._on_torque),
            session.declare_subscriber(bus.key("mpc/cmd_vel"), self._on_cmd),
        ]
        self._watch = watch_alive(session, alive_key(bus.namespace, "*"), self._on_alive)

    # ------------------------------------------------------------ Zenoh callbacks (lean: no logging per tick)

    def _check_for_tick(self, for_tick: int) -> None:
        """A command answers a state this sim published: not a later tick, nor one long gone."""
        check_tick_window("for_tick", for_tick, self._published_tick, behind=self._behind_ticks)

    def _check_torque(self, msg: pb.ArmTorque) -> None:
        check_arm_torque(msg, self.robot.n_joints)
        self._check_for_tick(msg.for_tick)

    def _check_cmd(self, msg: pb.BaseCmd) -> None:
        check_base_cmd_for(msg, self.core.robot.base.kind, self._published_tick, self._behind_ticks)

    def _on_torque(self, sample: zenoh.Sample) -> None:
        msg = decode_put(sample, pb.ArmTorque, self.bad, self._check_torque)
        if msg is None:
            return
        self._torques_received += 1
        # echoed in every state: a restarted arm resumes the task from the newest torque's task time
        self._task_time_ns = max(0, int(msg.task_time_ns))
        self._deliver((_TORQUE, int(msg.for_tick), list(msg.tau)))  # ranges are the core's to clamp

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        msg = decode_put(sample, pb.BaseCmd, self.bad, self._check_cmd)
        if msg is None:
            return
        self._cmds_received += 1
        self._deliver((_BASE_CMD, int(msg.for_tick), base_command(msg.v, msg.omega, msg.vy)))

    def _on_alive(self, key: str, alive: bool) -> None:
        service = service_of(key)
        self._deliver((_PEER, service, alive))
        self._wake.set()

    def _deliver(self, event: tuple[int, object, object]) -> None:
        """Queue an event; in a running lockstep, take it to the clock here and, when it completes the
        awaited tick's inputs, step that tick and publish the next state in this thread. The next tick, if
        it needs no answer, is the stepping thread's (not Zenoh's)."""
        self._events.append(event)
        if not self._callbacks_step:
            return
        if not self._lock.acquire(timeout=_CALLBACK_LOCK_S):
            self._wake.set()  # the stepping thread holds the lock (ticks that need no answer): it takes it
            return
        try:
            if self._done or self._error is not None:
                return
            d = self._pump()
            if type(d) is Step and type(self._step(d)) is Step:
                self._wake.set()
        except BaseException as exc:  # never into Zenoh's thread: the stepping thread raises it
            self._error = exc
            self._wake.set()
        finally:
            self._lock.release()

    def alive(self, service: str) -> bool:
        return service in self._alive

    # ------------------------------------------------------------ acting on the clock (with _lock held)

    def _pump(self) -> Decision:
        """The queued events into the clock; its decision now."""
        clock, events, now = self.clock, self._events, self._now()
        while events:
            kind, key, value = events.popleft()
            if kind == _TORQUE:
                clock.on_torque(key, value, now)
            elif kind == _BASE_CMD:
                clock.on_base_cmd(key, value, now)
            else:
                if value:
                    self._alive.add(key)
                else:
                    self._alive.discard(key)
                clock.on_peer(key, value, now)
                ticks = clock.take_resend()
                if ticks is not None:
                    self._send_again(*ticks)
        return clock.on_time(now)

    def _send_again(self, first: int, last: int) -> None:
        """The states of ticks first..last again, in order, on sim/state_resend (for an arm that came
        back: it answers them as if it had seen them first)"""
        for tick, payload in self._recent:
            if first <= tick <= last:
                self._resend_pub.put_bytes(payload)
                self._resent += 1
        log.info("%s back: the states of ticks %d-%d sent again", "arm", first, last)

    def _step(self, d: Step) -> Decision:
        """Step the core from the published state with d's inputs, publish the new state; the clock's next
        decision (HOLD when the run is over: the last state is out)."""
        if self._last_out:  # the last state's answers are in: the run is over
            self._done = True
            self._wake.set()
            return HOLD
        base = d.base_cmd if self._base_from_bus else self._base_for(self._state)
        tau = d.tau
        if self._timing:
            tau, base = self._late(d.tick, tau, base)
        state = self.core.step(tau, base)
        self.counters["ticks"] += 1
        self.clock.on_stepped(d.tick)
        self._state = state
        self._publish(state)
        if self._n is not None and state.tick >= self._n and not self.stop.is_set() and self._lockstep:
            self._last_out = True  # lockstep: the run ends once the services have answered this state
            return self.clock.on_last(state.tick, self._now())
        if (self._n is not None and state.tick >= self._n) or self.stop.is_set():
            self._done = True
            self._wake.set()
            return HOLD
        return self.clock.on_published(state.tick, self._now())

    def _start(self) -> bool:
        """Publish the first state; False when the run is over already (0 ticks to go, or stopped)."""
        self._n = self._n_ticks()
        state = self._state = self.core.state
        self._publish(state)
        if (self._n is not None and state.tick >= self._n) or self.stop.is_set():
            self._done = True
            return False
        self._pump()  # what came before the start: early answers, the services' tokens
        self.clock.on_published(state.tick, self._now())
        return True

    # ------------------------------------------------------------ counters and status

    def status_detail(self) -> str:
        return f"scenario {self.scenario.name}, clock {self.cfg.clock}, base {self.cfg.base_source}"

    def summary(self, wall_s: float) -> dict:
        """The JSON line the service prints when it ends (services/sim/shell.serve)."""
        counters = self.all_counters()
        ticks = counters["ticks"]
        return {
            "service": SERVICE,
            "scenario": self.scenario.name,
            "clock": self.cfg.clock,
            "fidelity": self.profile.name,
            "ticks": ticks,
            "sim_time_s": self.core.sim_time_ns * 1e-9,
            "resumed_from_tick": self.resumed_from_tick,
            "wall_s": wall_s,
            "ticks_per_s": ticks / wall_s if wall_s > 0 else 0.0,
            "deadline_misses_per_10s": counters["deadline_misses"] * 10.0 / wall_s if wall_s > 0 else 0.0,
            "final_q": np.round(self.core.state.q, 6).tolist(),
            "counters": counters,
        }

    def all_counters(self) -> dict[str, int]:
        out = {
            "ticks": self.counters["ticks"],
            "published": self._pub.seq,
            "torque_received": self._torques_received,
            "base_cmd_received": self._cmds_received,
            "states_resent": self._resent,
        }
        out.update(self.clock.counters)
        if self.cfg.checkpoint is not None:
            out["checkpoints"] = self._checkpoints
        for k, v in self.core.counters.as_dict().items():
            out[k] = v
        for name, link in (("torque", self.core.arm_link), ("base_cmd", self.core.base_link)):
            if link is not None:
                out[f"{name}_late"], out[f"{name}_overtaken"] = link.late, link.dropped
        out.update(self.bad.counters())
        return out

    def _publish(self, state: SimState) -> None:
        cfg = self.cfg
        if (
            cfg.checkpoint is not None
            and state.tick % cfg.checkpoint_every_ticks == 0
            and state.tick != self._last_checkpoint_tick
        ):
            # the seq the state gets: a resumed sim's stream goes on from it
            # and the task time it echoes: a restarted arm takes the task up from it (before any torque)
            meta = {
                "scenario": self.scenario.name,
                "pub_seq": self._pub.seq,
                "task_time_ns": self._task_time_ns,
            }
            write_checkpoint(self.core, cfg.checkpoint, meta)
            self._last_checkpoint_tick = state.tick
            self._checkpoints += 1
        msg = state_to_msg(state, self._msg, self.profile.name)
        # a base the sim scripts itself (profile, none) runs on sim time: so does the task, and a restarted
        # arm picks the reference up where the base is, not where the killed arm left it
        msg.task_time_ns = self._task_time_ns if cfg.base_source == "mpc" else state.sim_time_ns
        self._published_tick = state.tick  # before the put: an answer may come before put returns
        self._recent.append((state.tick, self._pub.put(msg)))
        if state.tick % TF_EVERY_TICKS == 0:
            self._frames.submit(msg)

    def _resume(self, path: Path) -> int:
        """Restore the core from a checkpoint file; returns the seq of its state. ServicesError when the
        file is of another scenario or robot, or unreadable."""
        try:
            ckpt = read_checkpoint(path)
        except SimError as exc:
            raise ServicesError(str(exc)) from None
        scenario = ckpt.meta.get("scenario")
        if scenario != self.scenario.name or ckpt.robot_hash != self.core.robot.model_hash:
            raise ServicesError(
                f"checkpoint {path} is of scenario {scenario!r}, robot {ckpt.robot_hash!r}; this sim runs "
                f"{self.scenario.name!r} on {self.core.robot.model_hash!r}"
            )
        try:
            first_seq = int(ckpt.meta["pub_seq"])
            self._task_time_ns = max(0, int(ckpt.meta.get("task_time_ns", 0)))
            state = restore_checkpoint(self.core, ckpt)
        except (KeyError, TypeError, ValueError) as exc:
            raise ServicesError(f"checkpoint {path}: no seq of the state stream ({exc})") from None
        except SimError as exc:
            raise ServicesError(f"checkpoint {path}: {exc}") from None
        self.resumed_from_tick = state.tick
        log.info("resumed from %s at tick %d", path, state.tick)
        return first_seq

    def _base_for(self, state: SimState) -> tuple[float, float] | None:
        if self.cfg.base_source == "profile":
            return self.scenario.base_profile.command(state.sim_time_ns * 1e-9)
        return None

    def _late(self, tick: int, tau: object | None, base: object | None) -> tuple:
        """The commands the clock gives the step from the state of `tick`, through the timing component's
        links: each may come out a few ticks later (seeded), a newer one due first drops it."""
        arm, base_link = self.core.arm_link, self.core.base_link
        if tau is not None:
            arm.push(tick, tick, tau)
        if base is not None:
            base_link.push(tick, tick, base)
        return arm.pop(tick), base_link.pop(tick)

    def _missing(self, wanted: list[str]) -> list[str]:
        self._wake.clear()
        with self._lock:
            self._pump()
        return [s for s in wanted if not self.alive(s)]

    def wait_for_services(self) -> None:
        """Block until every service of cfg.start_services() holds its token (ServicesError after the
        timeout)."""
        wait_for_services(self.cfg, self.bus.namespace, self.stop, self._missing, self._wake.wait)

    # ------------------------------------------------------------ the clocks

    def _n_ticks(self) -> int | None:
        return self.cfg.run_ticks(self.scenario.duration_s, self.core.config.timestep_s)

    def run(self) -> None:
        """The run on the settings' clock: run_lockstep() or run_realtime()."""
        if self.cfg.clock == "lockstep":
            self.run_lockstep()
        else:
            self.run_realtime()

    def run_lockstep(self) -> None:
        """The stepping thread: steps the ticks no callback completes, gives up on answers at their
        deadline; returns when the run is over (duration reached, or stopped: the last state stands)."""
        with self._lock:
            if not self._start():
                return
            self._callbacks_step = True
        try:
            while True:
                self._wake.clear()  # before the checks: a later set() ends the wait below
                with self._lock:
                    if self._error is not None:
                        raise self._error
                    if self._done:
                        return
                    if self.stop.is_set():
                        self._done = True
                        return
                    d = self._pump()
                    if type(d) is Step:
                        self._step(d)
                        continue
                left = d.until - self._now() if type(d) is Wait else _POLL_S
                self._wake.wait(min(max(left, 0.0), _POLL_S))
        finally:
            with self._lock:
                self._callbacks_step = False
                self._done = True

    def run_realtime(self) -> None:
        """Paced by the wall clock: each tick at the end of its slot, with the inputs that are fresh."""
        with self._lock:
            if not self._start():
                return
        while not self.stop.is_set():
            with self._lock:
                d = self._pump()
                if type(d) is Step:
                    self._step(d)
                    if self._done:
                        return
                    continue
            # Wait: the end of the tick's slot
            time.sleep(max(d.until - self._now(), 0.0) if type(d) is Wait else self.core.config.timestep_s)

    def close(self) -> None:
        self._frames.close()  # the last frames out before the run's end is announced
        for s in self._subs:
            s.undeclare()
        self._watch.undeclare()


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_settings_arguments(parser, SimServiceConfig)
    return parser


def config_from_args(args: argparse.Namespace) -> SimServiceConfig:
    return settings_from_args(SimServiceConfig, args)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = config_from_args(args)
    bus = BusConfig.from_args(args)
    # --arm external: a real arm publishes sim/state, the base runs alone on the robot's clock
    return serve(BaseOnlySim if cfg.arm == "external" else SimService, cfg, bus)
