"""What a consumer checks before it takes a message off the bus: pure, no session.

Every check raises `Rejected(reason, detail)`; `reason` is one of REASONS and keys the consumer's counter
(`bad_input/<reason>@<key>` in its status, `BadInput.reject`), `detail` says what was wrong and what is valid.
In the order a consumer runs them:

1. `check_encoding(encoding, msg_type)`: the sample's Zenoh encoding must name the expected type exactly
   (`application/protobuf;irmpc.v1.ArmTorque`); missing (`zenoh/bytes`), bare `application/protobuf` or
   another type: "encoding". The recorder uses the same parse (`schemas.codec.parse_encoding`).
2. `parse(payload, msg_type)`: bytes that do not parse: "decode".
3. The message's own checks (`check_arm_torque`, `check_base_cmd`, `check_robot_state`, `check_base_state`,
   `check_ee_horizon`, `check_joint_plan`): lengths ("length": the arm's joint count is the consumer's robot's,
   `n_joints`), finite values ("not_finite"), magnitudes up to MAX_ABS_VALUE
   ("huge").
4. Ticks against the consumer's own clock: `check_tick_window` for commands ("tick_ahead", "tick_behind"),
   `StateSequence` for states ("tick_ahead", "tick_behind": a state must continue the sim's stream; a
   restart is a new `header.run_id`, announced by the sim, never inferred from a tick).

Windows: a command answers a state the sim published, so it is never for a later tick than the sim's last
(ahead = 0), and one older than COMMAND_BEHIND_PERIODS MPC periods is of no use to anyone. A state follows
the last by 1 tick (lockstep) or a few (realtime, a consumer that fell behind); more than
STATE_MAX_JUMP_TICKS ahead, or behind in the same run, is not the sim's.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from google.protobuf.message import DecodeError, Message

from schemas import codec
from schemas import irmpc_pb2 as pb
from schemas.errors import SchemaError

REASONS: tuple[str, ...] = (
    "encoding",
    "decode",
    "length",
    "not_finite",
    "huge",
    "tick_ahead",
    "tick_behind",
    "duplicate",
    "bad_value",
)
"""Why a sample was rejected: the `<reason>` of a `bad_input/<reason>@<key>` counter."""

MAX_ABS_VALUE = 1e6
"""No quantity on this bus comes near it (positions [m], angles [rad], torques [N·m], speeds [m/s]); beyond
it a value is garbage (1e308), not a command to clamp."""
COMMAND_BEHIND_PERIODS = 4
"""A command older than this many MPC periods behind the sim's tick is rejected (`tick_behind`): the sim
takes base commands one period late, torques at once or one tick late; 4 periods (200 ticks at the
defaults) leaves room for a late answer the clock counts as stale."""
STATE_MAX_JUMP_TICKS = 200
"""A state more than this many ticks after the last one of its run is rejected (`tick_ahead`): 4 MPC
periods; the sim publishes every tick."""
HORIZON_WINDOW_NS = 200_000_000
"""An EE horizon or joint plan stamped more than this [ns] (4 MPC periods) after the consumer's newest state
is rejected (`tick_ahead`): the arm stamps them with the state it answers."""
MAX_PLAN_STEPS = 1000
"""Rows of an EE horizon or joint plan accepted (the MPC's are 20)."""


class Rejected(ValueError):
    """A sample a consumer does not take: `reason` (one of REASONS) and what was wrong."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


def check_encoding(encoding: object, msg_type: type[Message]) -> None:
    """The encoding must be `application/protobuf;<msg_type's full name>`."""
    want = codec.type_name(msg_type)
    try:
        named = codec.parse_encoding(encoding)
    except SchemaError as exc:
        raise Rejected("encoding", f"{exc.reason}; expected application/protobuf;{want}") from None
    if named != want:
        raise Rejected(
            "encoding", f"encoding names {named or 'no type'!r}, expected application/protobuf;{want}"
        )


def parse(payload: bytes, msg_type: type[Message]) -> Message:
    msg = msg_type()
    try:
        msg.ParseFromString(payload)
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise Rejected("decode", f"not a {msg_type.DESCRIPTOR.name}: {exc}") from None
    return msg


def check_values(name: str, values: Iterable[float], limit: float = MAX_ABS_VALUE) -> None:
    """Every value finite and |v| <= limit."""
    for i, v in enumerate(values):
        if not math.isfinite(v):
            raise Rejected("not_finite", f"{name}[{i}] = {v}; every value must be finite")
        if abs(v) > limit:
            raise Rejected("huge", f"{name}[{i}] = {v:g}; at most {limit:g} in magnitude")


def check_length(name: str, values: object, n: int) -> None:
    if len(values) != n:
        raise Rejected("length", f"{name} has {len(values)} values, expected {n}")


def _pose(name: str, p: pb.Pose) -> None:
    check_values(name, (p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz))


def check_tick_window(name: str, tick: int, now_tick: int, behind: int, ahead: int = 0) -> None:
    """`tick` within [now_tick - behind, now_tick + ahead] (the consumer's clock is `now_tick`)."""
    if tick > now_tick + ahead:
        raise Rejected(
            "tick_ahead", f"{name} {tick} is ahead of this consumer's tick {now_tick} (at most +{ahead})"
        )
    if tick < now_tick - behind:
        raise Rejected(
            "tick_behind", f"{name} {tick} is behind this consumer's tick {now_tick} (at most -{behind})"
        )


def check_arm_torque(msg: pb.ArmTorque, n_joints: int) -> None:
    """`n_joints`: the consumer's robot's arm joints (7 on the Panda)."""
    check_length("tau", msg.tau, n_joints)
    check_values("tau", msg.tau)


def check_base_cmd(msg: pb.BaseCmd) -> None:
    check_values("v, omega, vy", (msg.v, msg.omega, msg.vy))


def check_pose_cov(cov: object) -> None:
    """A base pose covariance: none, or 3x3 row-major, finite, symmetric (to 1e-9 of its diagonal) and
    with a non-negative diagonal (variances)."""
    if len(cov) == 0:
        return
    if len(cov) != 9:
        raise Rejected("length", f"base_pose_cov has {len(cov)} values, expected 9 (3x3 row-major) or none")
    check_values("base_pose_cov", cov)
    diag = (cov[0], cov[4], cov[8])
    if min(diag) < 0.0:
        raise Rejected("bad_value", f"base_pose_cov's diagonal {diag} has a negative variance")
    tol = 1e-9 * max(diag) + 1e-300
    for i, j in ((1, 3), (2, 6), (5, 7)):
        if abs(cov[i] - cov[j]) > tol:
            raise Rejected(
                "bad_value", f"base_pose_cov is not symmetric: [{i}] = {cov[i]:g}, [{j}] = {cov[j]:g}"
            )


def check_robot_state(msg: pb.RobotState, n_joints: int) -> None:
    """`n_joints`: the consumer's robot's arm joints (7 on the Panda)."""
    check_length("q", msg.q, n_joints)
    check_length("qd", msg.qd, n_joints)
    if len(msg.tau) not in (0, n_joints):
        raise Rejected("length", f"tau has {len(msg.tau)} values, expected {n_joints} (or none)")
    check_values("q", msg.q)
    check_values("qd", msg.qd)
    check_values("tau", msg.tau)
    check_values(
        "base",
        (
            msg.base_x,
            msg.base_y,
            msg.base_yaw,
            msg.base_v,
            msg.base_omega,
            msg.base_acc_v,
            msg.base_acc_omega,
            msg.base_v_lateral,
            msg.base_acc_lateral,
        ),
    )
    _pose("T_world_ee", msg.T_world_ee)
    check_pose_cov(msg.base_pose_cov)
    if msg.header.sim_time_ns < 0:
        raise Rejected("bad_value", f"header.sim_time_ns = {msg.header.sim_time_ns}; must be >= 0")


BASE_SOURCES: tuple[str, ...] = ("profile", "mpc", "none")
"""What a BaseState's `source` may say (the sim's --base-source)."""


def check_base_state(msg: pb.BaseState) -> None:
    """A base-only sim's state: finite values, a covariance as RobotState's, a known source, a time >= 0."""
    check_values(
        "base",
        (msg.x, msg.y, msg.yaw, msg.v, msg.omega, msg.v_lateral, msg.acc_v, msg.acc_omega, msg.acc_lateral),
    )
    check_values(
        "base truth", (msg.x_true, msg.y_true, msg.yaw_true, msg.v_true, msg.omega_true, msg.v_lateral_true)
    )
    check_pose_cov(msg.pose_cov)
    if msg.source not in BASE_SOURCES:
        raise Rejected("bad_value", f"source {msg.source!r}; valid: {', '.join(BASE_SOURCES)}")
    if msg.header.sim_time_ns < 0:
        raise Rejected("bad_value", f"header.sim_time_ns = {msg.header.sim_time_ns}; must be >= 0")


def _stamped_rows(name: str, times: object, n: int) -> None:
    if n == 0 or n > MAX_PLAN_STEPS:
        raise Rejected("length", f"{name} has {n} steps; 1 to {MAX_PLAN_STEPS}")
    check_length(f"{name} sim_time_ns", times, n)


def check_stamp(name: str, stamp_ns: int, now_ns: int | None, window_ns: int = HORIZON_WINDOW_NS) -> None:
    """A stamp at most `window_ns` after the consumer's newest state (None: no state yet, anything goes)."""
    if now_ns is not None and stamp_ns > now_ns + window_ns:
        raise Rejected(
            "tick_ahead",
            f"{name} stamped {stamp_ns} ns, ahead of this consumer's {now_ns} ns by > {window_ns} ns",
        )


def check_ee_horizon(msg: pb.EeHorizon, now_ns: int | None = None) -> None:
    n = len(msg.T_world_ee)
    _stamped_rows("EeHorizon", msg.sim_time_ns, n)
    for i, p in enumerate(msg.T_world_ee):
        _pose(f"T_world_ee[{i}]", p)
    if len(msg.twist) not in (0, 6 * n):
        raise Rejected("length", f"twist has {len(msg.twist)} values, expected {6 * n} (or none)")
    check_values("twist", msg.twist)
    check_stamp("EeHorizon", int(msg.header.sim_time_ns), now_ns)


def check_joint_plan(msg: pb.JointPlan, n_joints: int, now_ns: int | None = None) -> None:
    """`n_joints`: the consumer's robot's arm joints (7 on the Panda), per row."""
    n = int(msg.n_steps)
    _stamped_rows("JointPlan", msg.sim_time_ns, n)
    check_length("q", msg.q, n_joints * n)
    if len(msg.qd) not in (0, n_joints * n):
        raise Rejected("length", f"qd has {len(msg.qd)} values, expected {n_joints * n} (or none)")
    check_values("q", msg.q)
    check_values("qd", msg.qd)
    check_stamp("JointPlan", int(msg.header.sim_time_ns), now_ns)


RESYNC_STATES = 3
"""States in a row, each continuing the one before, that move a StateSequence past a gap wider than its
window (a realtime consumer cut off from the sim for a while); one stray state cannot."""


class StateSequence:
    """The sim's state stream as one consumer sees it: `check(run_id, tick)` says what a state is, or
    raises Rejected for one that does not continue the stream.

    * the first state seen, or a new `run_id` (the sim restarted; it announces it so): "first" / "restart"
      (the consumer resets on a restart);
    * the last tick again: "duplicate";
    * 1 to STATE_MAX_JUMP_TICKS ticks after the last: "next";
    * further ahead: Rejected ("tick_ahead"), the stream not moved; but RESYNC_STATES such states in a row
      (no state of the stream between them), each 1 to STATE_MAX_JUMP_TICKS after the one before, are the
      sim's stream seen again after a gap: the last of them is "resync" (taken as next);
    * behind in the same run: Rejected ("tick_behind"), or "behind" with `allow_behind`.
    """

    def __init__(self, max_jump_ticks: int = STATE_MAX_JUMP_TICKS, *, allow_behind: bool = False) -> None:
        """allow_behind: take states behind the last one too (a recorder fetching a publisher's history);
        the far-ahead ones are still rejected and do not move the stream."""
        self.max_jump_ticks = max_jump_ticks
        self.allow_behind = allow_behind
        self.run_id: int | None = None
        self.tick = -1
        self._ahead: list[int] = []  # far-ahead ticks in a row that continue each other

    def check(self, run_id: int, tick: int) -> str:
        if self.run_id is None or run_id != self.run_id:
            what = "first" if self.run_id is None else "restart"
            self.run_id, self.tick, self._ahead = run_id, tick, []
            return what
        if tick == self.tick:
            return "duplicate"
        if tick < self.tick and self.allow_behind:
            return "behind"
        if tick < self.tick:
            raise Rejected(
                "tick_behind", f"state tick {tick} is behind the last one {self.tick} of run {run_id}"
            )
        if tick > self.tick + self.max_jump_ticks:
            ahead = self._ahead
            if ahead and not ahead[-1] < tick <= ahead[-1] + self.max_jump_ticks:
                ahead.clear()
            ahead.append(tick)
            if len(ahead) >= RESYNC_STATES:
                self.tick, self._ahead = tick, []
                return "resync"
            raise Rejected(
                "tick_ahead",
                f"state tick {tick} is more than {self.max_jump_ticks} ticks after the last one {self.tick}",
            )
        self.tick, self._ahead = tick, []
        return "next"


class ContentCheck:
    """What a recorder keeps as good, per key (`check(key, msg)` -> None, or "reason: detail" for a sample to
    keep raw as rejected): the message checks of the topics above, and for `sim/state` a StateSequence
    that allows states behind (history comes late) but not far ahead of the stream, and not a tick of the
    run recorded already ("duplicate": a copy of an old state is no history). One recorder calls it from
    its Zenoh threads one sample at a time per key."""

    def __init__(self, n_joints: int) -> None:
        """`n_joints`: the recorded robot's arm joints (7 on the Panda)."""
        self.n_joints = n_joints
        self._sequences: dict[str, StateSequence] = {}
        self._ticks: dict[tuple[str, int], set[int]] = {}  # the ticks taken, per key and run

    def __call__(self, key: str, msg: Message) -> str | None:
        topic = "/".join(key.split("/")[2:])
        try:
            if topic == "sim/state":
                check_robot_state(msg, self.n_joints)
                run_id, tick = int(msg.header.run_id), int(msg.tick)
                self._sequences.setdefault(key, StateSequence(allow_behind=True)).check(run_id, tick)
                taken = self._ticks.setdefault((key, run_id), set())
                if tick in taken:
                    raise Rejected("duplicate", f"state tick {tick} of run {run_id} is recorded already")
                taken.add(tick)
            elif topic == "sim/base_state":
                check_base_state(msg)
            elif topic == "arm/torque":
                check_arm_torque(msg, self.n_joints)
            elif topic == "mpc/cmd_vel":
                check_base_cmd(msg)
            elif topic == "arm/ee_horizon":
                check_ee_horizon(msg)
            elif topic == "planner/joint_plan":
                check_joint_plan(msg, self.n_joints)
        except Rejected as exc:
            return str(exc)
        return None
