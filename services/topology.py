"""Who may publish, subscribe, query and serve what: the bus topology as data, per participant.

The access-control list of the router (`zenoh_config.acl_config`) is rendered from ROLES, so the ACL and
this table cannot drift apart. A participant is a certificate common name (CN): the service names plus
`launch` (the supervisor: health only), `runner` (the experiment runner: reads everything, publishes the
run's metrics and backend switches). A certificate whose CN is not here (e.g. `guest`) may connect (it is
signed by the bus CA) but is granted nothing: it can neither publish nor read.

Topics are `<module>/<topic>` names of `schemas.registry.TOPICS`; ALL means every key (`irmpc/**`).
Each role may also publish its own `<name>/status`, hold its own `irmpc/<robot>/<name>/alive` token and
watch every `alive` token (health is not a secret among authenticated participants).

What each service needs (DESIGN.md, "Processes and the bus"):

    sim ──state──► arm ──torque──► sim
     │             └──ee_horizon──► irm ◄──query── mpc ──cmd_vel──► sim
     └──state──────────────────────────────────────► mpc
    recorder: everything

    a real arm (deploy/manifests/real_arm.toml): franka in the sim's arm place, the sim base-only
    franka ──state──► arm, mpc, irm, sim ──base_state──► franka ◄──torque── arm
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.registry import STATUS_TOPIC, TOPICS
from services.errors import DeployError

ALL = "**"
"""Every key of the project (`irmpc/**`), for subscribes."""
STATUS_ALL = f"*/{STATUS_TOPIC}"
"""Every service's status topic."""


@dataclass(frozen=True)
class Role:
    """What one participant (certificate CN) is granted.

    Attributes:
        name: the CN, also the `<module>` chunk of its status and alive keys.
        publishes: topics it may put (its own `<name>/status` is always added).
        subscribes: topics it may subscribe to and receive (ALL: every key).
        queries: queryable topics it may query (and receive the replies of).
        serves: queryable topics it may declare a queryable on and answer.
        doc: one line on what it is.
    """

    name: str
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    doc: str = ""

    @property
    def status_topic(self) -> str:
        return f"{self.name}/{STATUS_TOPIC}"

    def all_publishes(self) -> tuple[str, ...]:
        return (*self.publishes, self.status_topic)


def _roles(*entries: Role) -> dict[str, Role]:
    return {r.name: r for r in entries}


ROLES: dict[str, Role] = _roles(
    Role("router", doc="the Zenoh router (its own session is local: only status and alive)"),
    Role(
        "sim",
        # base-only (`--arm external`): sim/base_state, paced by the robot's sim/state
        publishes=("sim/state", "sim/state_resend", "sim/tf", "sim/scene", "sim/base_state"),
        subscribes=("arm/torque", "mpc/cmd_vel", "sim/state"),
        doc="physics; applies torques and base commands, holds on stale ones",
    ),
    Role(
        "arm",
        publishes=("arm/torque", "arm/ee_horizon", "arm/ee_horizon_poses"),
        subscribes=("sim/state", "sim/state_resend", "mpc/plan", "planner/joint_plan"),
        doc="task-space computed torque; the only publisher of torques",
    ),
    Role(
        "irm",
        publishes=("irm/answer", "irm/query_copy", "irm/grid"),
        subscribes=("sim/state", "sim/scene", "arm/ee_horizon", "irm/backend"),
        serves=("irm/query",),
        doc="inverse reachability map; answers irm/query",
    ),
    Role(
        "mpc",
        # the non-IRM base planners (`irmpc service planner`) run with this identity too
        publishes=("mpc/cmd_vel", "mpc/plan", "mpc/plan_poses", "planner/joint_plan"),
        subscribes=("sim/state", "sim/scene", "arm/ee_horizon", "irm/answer", "irm/grid"),
        queries=("irm/query",),
        doc="base MPC; the only publisher of cmd_vel",
    ),
    Role(
        "franka",
        # the real arm in the sim's place: its state on the sim's key, the torques taken from the arm
        publishes=("sim/state",),
        subscribes=("arm/torque", "sim/base_state"),
        doc="a Panda or FR3 through libfranka (franky); publishes the arm's state, applies the torques",
    ),
    Role("recorder", subscribes=(ALL,), doc="records every key to MCAP; reads everything, commands nothing"),
    Role("launch", subscribes=(STATUS_ALL,), doc="the supervisor (irmpc launch): health from liveliness"),
    Role(
        "runner",
        publishes=("run/metrics", "irm/backend"),
        subscribes=(ALL,),
        queries=("irm/query",),
        doc="the experiment runner: reads everything, publishes metrics and backend switches",
    ),
)

COMMAND_TOPICS: tuple[str, ...] = ("arm/torque", "mpc/cmd_vel")
"""Topics that move the robot; each has exactly one granted publisher."""


def role(name: str) -> Role:
    """The Role for a CN; DeployError listing the valid ones otherwise."""
    found = ROLES.get(name)
    if found is None:
        raise DeployError(f"no bus role {name!r}; valid: {', '.join(ROLES)}")
    return found


def publishers_of(topic_name: str) -> list[str]:
    """The roles granted to publish `topic_name`."""
    return [r.name for r in ROLES.values() if topic_name in r.all_publishes()]


def check_roles(roles: dict[str, Role] | None = None) -> None:
    """Every topic named is in the registry (or ALL / `*/status`); each command topic has one publisher."""
    roles = ROLES if roles is None else roles
    for r in roles.values():
        for what, names in (
            ("publishes", r.publishes),
            ("subscribes", r.subscribes),
            ("queries", r.queries),
            ("serves", r.serves),
        ):
            for name in names:
                if name in (ALL, STATUS_ALL):
                    continue
                t = TOPICS.get(name)
                if t is None:
                    raise DeployError(
                        f"role {r.name!r} {what} unknown topic {name!r}; valid: {', '.join(sorted(TOPICS))}"
                    )
                if (what in ("queries", "serves")) != t.is_query:
                    kind = "a queryable" if t.is_query else "a publication"
                    raise DeployError(f"role {r.name!r} {what} {name!r}, which is {kind}")
    for name in COMMAND_TOPICS:
        pubs = [r.name for r in roles.values() if name in r.all_publishes()]
        if len(pubs) != 1:
            raise DeployError(f"command topic {name!r} must have exactly one publisher, has {pubs}")
