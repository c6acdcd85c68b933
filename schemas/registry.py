"""The topic registry: which message type travels on which key expression.

Keys are `irmpc/<robot>/<module>/<topic>`; TOPICS maps `<module>/<topic>` to a `Topic`. Any module
may publish its `ServiceStatus` on `<module>/status`. Foxglove well-known messages are published
next to this project's own so that Foxglove and Rerun's MCAP import show a recording unaided.

    >>> key("robot0", "sim/state")
    'irmpc/robot0/sim/state'
    >>> topic_for_key("irmpc/robot0/sim/state").msg_type.DESCRIPTOR.full_name
    'irmpc.v1.RobotState'
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message

from schemas import irmpc_pb2 as pb
from schemas.errors import SchemaError

KEY_ROOT = "irmpc"
"""First chunk of every key expression of the project."""
ALL_KEYS = f"{KEY_ROOT}/**"
"""What the recorder subscribes to."""
STATUS_TOPIC = "status"
"""`<module>/status` carries ServiceStatus for any module."""

_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class Topic:
    """One entry of the contract.

    Attributes:
        name: `<module>/<topic>`, e.g. "sim/state".
        msg_type: the protobuf class published (or, for a queryable, sent as the query payload).
        reply_type: for a queryable, the class of its replies; None for publications.
        doc: one line on what it is and its rate.
        copies: the topic whose messages this one sends again as they were (their header.seq numbers
            are that stream's, so a gap in them is no loss); None: its own stream.
    """

    name: str
    msg_type: type[Message]
    reply_type: type[Message] | None = None
    doc: str = ""
    copies: str | None = None

    @property
    def is_query(self) -> bool:
        return self.reply_type is not None

    @property
    def module(self) -> str:
        return self.name.split("/", 1)[0]


def _topics(*entries: Topic) -> dict[str, Topic]:
    return {t.name: t for t in entries}


TOPICS: dict[str, Topic] = _topics(
    Topic("sim/state", pb.RobotState, doc="measured robot state, every physics tick (1 kHz)"),
    Topic(
        "sim/state_resend",
        pb.RobotState,
        doc="lockstep: the states a restarted arm owes answers to, sent again as they were published",
        copies="sim/state",
    ),
    Topic(
        "sim/base_state",
        pb.BaseState,
        doc="the base alone (a base-only sim beside a real arm), one per robot cycle seen on sim/state",
    ),
    Topic("sim/tf", FrameTransform, doc="foxglove: world->base_link and world->ee transforms"),
    Topic("sim/scene", SceneUpdate, doc="foxglove: obstacles as scene entities"),
    Topic("arm/torque", pb.ArmTorque, doc="arm torque command, one per tick"),
    Topic("arm/ee_horizon", pb.EeHorizon, doc="EE reference over the MPC horizon"),
    Topic("arm/ee_horizon_poses", PosesInFrame, doc="foxglove: the EE horizon as poses in the world"),
    Topic("mpc/cmd_vel", pb.BaseCmd, doc="base velocity command"),
    Topic("mpc/plan", pb.MpcPlan, doc="MPC plan of one solve"),
    Topic("mpc/plan_poses", PosesInFrame, doc="foxglove: the predicted base poses in the world"),
    Topic("planner/joint_plan", pb.JointPlan, doc="joint plan of a whole-body planner (arm posture)"),
    Topic("irm/query", pb.IrmQuery, reply_type=pb.IrmAnswer, doc="queryable: IRM scores over base poses"),
    Topic("irm/answer", pb.IrmAnswer, doc="published copy of every irm/query reply"),
    Topic("irm/query_copy", pb.IrmQuery, doc="published copy of every irm/query request, as it came"),
    Topic("irm/grid", Grid, doc="foxglove: the IRM map slice as a grid on the ground"),
    Topic("irm/backend", pb.BackendSwitch, doc="switch the IRM backend at run time"),
    Topic("run/metrics", pb.RunMetrics, doc="figures of the run"),
)
STATUS = Topic(f"*/{STATUS_TOPIC}", pb.ServiceStatus, doc="a service's state and counters")


def valid_topics() -> list[str]:
    """Every `<module>/<topic>` of the contract, status included as `<module>/status`."""
    return sorted(TOPICS) + [f"<module>/{STATUS_TOPIC}"]


def check_name(name: str, what: str = "name") -> str:
    """A robot or module name: one key chunk of letters, digits, `_`, `-`, `.`."""
    if not _NAME_RE.match(name or ""):
        raise SchemaError(f"{what} {name!r} must be one key chunk of [A-Za-z0-9_.-]")
    return name


def topic(name: str) -> Topic:
    """The Topic for `<module>/<topic>`; SchemaError listing the valid topics otherwise."""
    found = TOPICS.get(name)
    if found is not None:
        return found
    parts = name.split("/")
    if len(parts) == 2 and parts[1] == STATUS_TOPIC and _NAME_RE.match(parts[0]):
        return Topic(name, pb.ServiceStatus, doc=STATUS.doc)
    raise SchemaError(f"unknown topic {name!r}; valid: {', '.join(valid_topics())}")


def key(robot: str, topic_name: str) -> str:
    """`irmpc/<robot>/<module>/<topic>` for a known topic."""
    check_name(robot, "robot")
    topic(topic_name)
    return f"{KEY_ROOT}/{robot}/{topic_name}"


def parse_key(key_expr: str) -> tuple[str, str]:
    """Split `irmpc/<robot>/<module>/<topic>` into (robot, `<module>/<topic>`)."""
    parts = str(key_expr).split("/")
    if len(parts) != 4 or parts[0] != KEY_ROOT or not all(_NAME_RE.match(p) for p in parts[1:]):
        raise SchemaError(f"not of the form {KEY_ROOT}/<robot>/<module>/<topic>", key=str(key_expr))
    return parts[1], f"{parts[2]}/{parts[3]}"


def topic_for_key(key_expr: str) -> Topic:
    """The Topic a concrete key expression carries; SchemaError naming the key otherwise."""
    _, name = parse_key(key_expr)
    try:
        return topic(name)
    except SchemaError as exc:
        raise SchemaError(exc.reason, key=str(key_expr)) from None


def message_types() -> dict[str, type[Message]]:
    """Every message type of the contract by full protobuf name (irmpc.v1.* and the foxglove ones)."""
    found: dict[str, type[Message]] = {}
    for name in pb.DESCRIPTOR.message_types_by_name:
        cls = getattr(pb, name)
        found[cls.DESCRIPTOR.full_name] = cls
    for t in TOPICS.values():
        for cls in (t.msg_type, t.reply_type):
            if cls is not None:
                found[cls.DESCRIPTOR.full_name] = cls
    return found
