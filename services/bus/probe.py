"""Scripted bus participants for tests, benchmarks and by-hand checks (a mock node, dora-style).

    python -m services.bus.probe talk     [bus flags]   one example of every message, then an IRM query
    python -m services.bus.probe answer   --out S.json  count what arrives, answer IRM queries
    python -m services.bus.probe session  --duration 10 a scripted pipeline: state and torque at
                                                        1 kHz, tf 100 Hz, plans / horizons / IRM 20 Hz
    python -m services.bus.probe pub-state --count N    states at --hz, for latency figures
    python -m services.bus.probe flood    --duration S  states as fast as possible

Each holds `irmpc/<robot>/<--name>/alive`, prints the readiness line, and prints a JSON summary on
stdout when done (what it published, per key). The scripted motion is deterministic: the base drives
along x at 0.2 m/s with a slow sway in y, the arm's joints swing about the ready pose.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator

from google.protobuf.json_format import MessageToDict
from google.protobuf.message import Message

from schemas import codec
from schemas import foxglove as fg
from schemas import irmpc_pb2 as pb
from schemas.examples import Q_HOME_RAD, example, example_topics
from schemas.registry import topic
from services.bus.config import BusConfig, add_bus_arguments
from services.bus.liveliness import declare_alive
from services.bus.pubsub import BadInput, Publisher, subscribe
from services.bus.query import query, serve
from services.bus.runtime import announce_ready
from services.bus.session import open_session
from services.bus.shutdown import Shutdown

log = logging.getLogger("irmpc.probe")

DT_NS = 1_000_000  # 1 kHz physics tick [ns]
SCRIPTED_OBSTACLES: tuple[fg.Box, ...] = (fg.Box("box0", (3.0, 0.8, 0.25), (0.4, 0.4, 0.5)),)


def _strip_stamp(msg: Message) -> Message:
    """A copy without what the publisher stamps (seq, wall time), for comparing with an example."""
    out = type(msg)()
    out.CopyFrom(msg)
    if "header" in out.DESCRIPTOR.fields_by_name:
        out.header.seq = 0
        out.header.wall_time_ns = 0
    return out


class _Pubs:
    """Publishers by topic, created on first use, counting what they put per key."""

    def __init__(self, session: object, cfg: BusConfig, source: str) -> None:
        self._session, self._cfg, self._source = session, cfg, source
        self.pubs: dict[str, Publisher] = {}

    def get(self, topic_name: str) -> Publisher:
        pub = self.pubs.get(topic_name)
        if pub is None:
            t = topic(topic_name)
            pub = Publisher(self._session, self._cfg.key(topic_name), t.msg_type, source=self._source)
            self.pubs[topic_name] = pub
        return pub

    def put(self, topic_name: str, msg: Message) -> None:
        self.get(topic_name).put(msg)

    def counts(self) -> dict[str, int]:
        return {p.key_expr: p.seq for p in self.pubs.values() if p.seq}

    def wait_matching(self, topic_names: list[str], timeout_s: float) -> list[str]:
        """Declare and wait for subscribers on each; returns those still unmatched."""
        end = time.monotonic() + timeout_s
        missing = []
        for name in topic_names:
            if not self.get(name).wait_matching(max(0.0, end - time.monotonic())):
                missing.append(name)
        return missing


# ---- talk / answer: every message type once ----------------------------------------------------


def talk(session: object, cfg: BusConfig, args: argparse.Namespace, stop: Shutdown) -> dict:
    pubs = _Pubs(session, cfg, args.name)
    names = [n for n in example_topics() if not topic(n).is_query]
    missing = pubs.wait_matching(names, args.wait_s)
    announce_ready(args.name)
    for i in range(args.count):
        for name in names:
            pubs.put(name, example(name, seq=i, sim_time_ns=(i + 1) * DT_NS))
    answer = None
    error = ""
    deadline = time.monotonic() + args.wait_s
    while answer is None and time.monotonic() < deadline and not stop.is_set():
        try:
            answer = query(session, cfg.key("irm/query"), example("irm/query"), timeout_s=1.0)
        except Exception as exc:  # no queryable yet: retry until the deadline
            error = str(exc)
            time.sleep(0.05)
    return {
        "published": pubs.counts(),
        "unmatched": missing,
        "answer": MessageToDict(answer) if answer is not None else None,
        "query_error": "" if answer is not None else error,
    }


def answer(session: object, cfg: BusConfig, args: argparse.Namespace, stop: Shutdown) -> dict:
    bad = BadInput(log)
    lock = threading.Lock()
    received: dict[str, dict] = {}

    def on_msg(key: str, msg: Message) -> None:
        _, name = key.split("/", 1)[1].split("/", 1)
        has_header = "header" in msg.DESCRIPTOR.fields_by_name
        if has_header and msg.header.source == args.name:
            return  # our own copies of IRM answers
        seq = msg.header.seq if has_header else 0
        same = _strip_stamp(msg) == _strip_stamp(example(name, seq=seq, sim_time_ns=msg_time(msg)))
        with lock:
            entry = received.setdefault(
                key, {"type": codec.type_name(msg), "count": 0, "matches_example": True}
            )
            entry["count"] += 1
            entry["matches_example"] = entry["matches_example"] and same

    def msg_time(msg: Message) -> int:
        t = codec.sim_time_ns(msg)
        return DT_NS if t is None else t

    def on_query(q: Message) -> Message:
        ans = example("irm/answer")
        ans.query_seq = q.header.seq
        ans.header.sim_time_ns = q.header.sim_time_ns
        ans.header.source = args.name  # so our own subscriber can tell its copies apart
        return ans

    sub = subscribe(session, f"irmpc/{cfg.namespace}/**", on_msg, bad_input=bad)
    ans_pub = Publisher(session, cfg.key("irm/answer"), pb.IrmAnswer, source=args.name)
    qbl = serve(session, cfg.key("irm/query"), on_query, publish_to=ans_pub, bad_input=bad)
    announce_ready(args.name)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    while not stop.wait(0.05):
        if deadline is not None and time.monotonic() >= deadline:
            break
    qbl.undeclare()
    sub.undeclare()
    with lock:
        summary = {"received": received, "bad_input": bad.counts(), "bad_reasons": bad.reasons()}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=2, sort_keys=True)
    return summary


# ---- session: a scripted pipeline ---------------------------------------------------------------


def scripted_state(tick: int) -> pb.RobotState:
    """The scripted robot state at physics tick `tick` (1 kHz): the Panda's joints (schemas.examples)."""
    t = tick * DT_NS * 1e-9
    base_x, base_y = 0.2 * t, 0.1 * math.sin(0.5 * t)
    base_yaw = math.atan2(0.05 * math.cos(0.5 * t), 0.2)
    q = [qh + 0.3 * math.sin(0.7 * t + j) for j, qh in enumerate(Q_HOME_RAD)]
    qd = [0.21 * math.cos(0.7 * t + j) for j in range(len(q))]
    ee = pb.Pose(
        x=base_x + 0.5 + 0.05 * math.sin(t),
        y=base_y + 0.05 * math.cos(t),
        z=0.8,
        qw=0.0,
        qx=1.0,
        qy=0.0,
        qz=0.0,
    )
    return pb.RobotState(
        header=pb.Header(sim_time_ns=tick * DT_NS),
        base_x=base_x,
        base_y=base_y,
        base_yaw=base_yaw,
        base_v=0.2,
        base_omega=0.0,
        q=q,
        qd=qd,
        tau=[0.1 * j for j in range(len(q))],
        T_world_ee=ee,
        tick=tick,
    )


def _horizon(tick: int, steps: int = 10, step_ns: int = 100_000_000) -> pb.EeHorizon:
    h = pb.EeHorizon(header=pb.Header(sim_time_ns=tick * DT_NS))
    for k in range(steps):
        s = scripted_state(tick + k * step_ns // DT_NS)
        h.T_world_ee.append(s.T_world_ee)
        h.sim_time_ns.append(s.header.sim_time_ns)
    return h


def _plan(tick: int, steps: int = 10) -> pb.MpcPlan:
    plan = pb.MpcPlan(header=pb.Header(sim_time_ns=tick * DT_NS), status="solved", irm_backend="grid")
    for k in range(steps + 1):
        s = scripted_state(tick + k * 100)
        plan.x.append(s.base_x)
        plan.y.append(s.base_y)
        plan.yaw.append(s.base_yaw)
        plan.sim_time_ns.append(s.header.sim_time_ns)
        plan.ref_x.append(s.base_x + 0.02)
        plan.ref_y.append(s.base_y)
        plan.ref_yaw.append(s.base_yaw)
    plan.v.extend([0.2] * steps)
    plan.omega.extend([0.0] * steps)
    plan.cost_terms.update({"tracking": 0.1, "input": 0.02, "rate": 0.01, "irm": 0.3})
    plan.solve_ms = 1.0 + 0.5 * math.sin(tick * 1e-3)
    plan.iterations = 1
    return plan


def _irm_answer(tick: int, with_map: bool) -> pb.IrmAnswer:
    s = scripted_state(tick)
    ans = pb.IrmAnswer(header=pb.Header(sim_time_ns=tick * DT_NS), backend="grid", status="ok")
    ans.score.extend([0.8] * 10)
    ans.centroid_x.extend([s.base_x + 0.02] * 10)
    ans.centroid_y.extend([s.base_y] * 10)
    ans.centroid_yaw.extend([s.base_yaw] * 10)
    if with_map:
        n, res = 20, 0.1
        g = ans.map
        g.x0, g.y0, g.resolution, g.nx, g.ny, g.nyaw = (
            s.T_world_ee.x - 1.0,
            s.T_world_ee.y - 1.0,
            res,
            n,
            n,
            1,
        )
        for iy in range(n):
            for ix in range(n):
                r = math.hypot((ix + 0.5) * res - 1.0, (iy + 0.5) * res - 1.0)
                g.cells.append(max(0.0, 1.0 - abs(r - 0.6) / 0.4))
    return ans


def session_script(session: object, cfg: BusConfig, args: argparse.Namespace, stop: Shutdown) -> dict:
    """Publish `--duration` s of pipeline traffic at `--state-hz`, paced by the wall clock times
    `--speed` (0: as fast as possible)."""
    pubs = _Pubs(session, cfg, args.name)
    state_every = max(1, round(1000 / args.state_hz))  # ticks between states
    n_ticks = int(round(args.duration * 1000))
    missing = pubs.wait_matching(["sim/state"], args.wait_s)
    announce_ready(args.name)
    t0 = time.monotonic()
    boxes = list(SCRIPTED_OBSTACLES)
    tick = 0
    while tick < n_ticks and not stop.is_set():
        if args.speed > 0:
            due = int((time.monotonic() - t0) * 1000 * args.speed)
            if due <= tick:
                time.sleep(0.0005)
                continue
            upto = min(due + 1, n_ticks)
        else:
            upto = min(tick + 100, n_ticks)
        for k in range(tick, upto):
            _publish_tick(pubs, k, state_every, boxes)
        tick = upto
    return {"published": pubs.counts(), "ticks": tick, "unmatched": missing, "wall_s": time.monotonic() - t0}


def scripted_tick(
    k: int, state_every: int = 1, boxes: list[fg.Box] | None = None
) -> Iterator[tuple[str, Message]]:
    """The (topic, message) pairs the scripted pipeline publishes at physics tick `k`: state and
    torque every `state_every` ticks, tf every 10th state, horizon / plan / cmd_vel / IRM answer every
    50 ticks (a map every 500), scene, status and metrics every 1000."""
    t_ns = k * DT_NS
    if k % state_every == 0:
        state = scripted_state(k)
        yield "sim/state", state
        torque = pb.ArmTorque(header=pb.Header(sim_time_ns=t_ns), tau=list(state.tau), for_tick=k)
        torque.T_world_ee_ref.CopyFrom(state.T_world_ee)
        torque.T_world_ee_ref.x += 0.002 * math.sin(k * 1e-3)
        torque.manipulability = 0.08 + 0.01 * math.sin(k * 1e-3)
        torque.ee_pos_err_m = abs(0.002 * math.sin(k * 1e-3))
        yield "arm/torque", torque
        if (k // state_every) % 10 == 0:
            for tf in fg.state_transforms(state):
                yield "sim/tf", tf
    if k % 50 == 0:
        horizon = _horizon(k)
        yield "arm/ee_horizon", horizon
        yield "arm/ee_horizon_poses", fg.horizon_poses(horizon)
        plan = _plan(k)
        yield "mpc/plan", plan
        yield "mpc/plan_poses", fg.plan_poses(plan)
        yield "mpc/cmd_vel", pb.BaseCmd(header=pb.Header(sim_time_ns=t_ns), v=0.2, omega=0.0, for_tick=k)
        ans = _irm_answer(k, with_map=k % 500 == 0)
        yield "irm/answer", ans
        grid = fg.map_grid(ans)
        if grid is not None:
            yield "irm/grid", grid
    if k % 1000 == 0:
        yield "sim/scene", fg.obstacles_scene(boxes or [], t_ns)
        for module in ("sim", "arm", "mpc", "irm"):
            status = pb.ServiceStatus(
                header=pb.Header(sim_time_ns=t_ns), service=module, state="running", counters={"ticks": k}
            )
            yield f"{module}/status", status
        yield (
            "run/metrics",
            pb.RunMetrics(
                header=pb.Header(sim_time_ns=t_ns),
                values={"ee_pos_err_rms_m": 0.002, "manipulability_mean": 0.08},
                scenario="scripted",
                planner="none",
            ),
        )


def _publish_tick(pubs: _Pubs, k: int, state_every: int, boxes: list[fg.Box]) -> None:
    for name, msg in scripted_tick(k, state_every, boxes):
        pubs.put(name, msg)


# ---- latency and throughput --------------------------------------------------------------------


def pub_state(session: object, cfg: BusConfig, args: argparse.Namespace, stop: Shutdown) -> dict:
    """`--count` states at `--hz`, each stamped (header.wall_time_ns) just before it is put."""
    pub = Publisher(session, cfg.key("sim/state"), pb.RobotState, source=args.name, express=args.express)
    matched = pub.wait_matching(args.wait_s)
    announce_ready(args.name)
    time.sleep(0.2)  # let the route settle after the first match
    period = 1.0 / args.hz
    t_next = time.monotonic()
    for i in range(args.count):
        if stop.is_set():
            break
        state = scripted_state(i)
        state.header.wall_time_ns = 0  # stamped by put(), right before sending
        pub.put(state)
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return {"published": {pub.key_expr: pub.seq}, "matched": matched}


def flood(session: object, cfg: BusConfig, args: argparse.Namespace, stop: Shutdown) -> dict:
    """States as fast as one Python thread can put them, for `--duration` s (congestion: block)."""
    pub = Publisher(session, cfg.key("sim/state"), pb.RobotState, source=args.name)
    matched = pub.wait_matching(args.wait_s)
    announce_ready(args.name)
    payload = scripted_state(0)
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < args.duration and not stop.is_set():
        payload.header.sim_time_ns = i * DT_NS
        payload.header.wall_time_ns = 0
        pub.put(payload)
        i += 1
    wall = time.monotonic() - t0
    return {"published": {pub.key_expr: pub.seq}, "matched": matched, "wall_s": wall, "rate": i / wall}


ROLES: dict[str, Callable[..., dict]] = {
    "talk": talk,
    "answer": answer,
    "session": session_script,
    "pub-state": pub_state,
    "flood": flood,
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m services.bus.probe", description=__doc__.splitlines()[0])
    parser.add_argument("role", choices=sorted(ROLES))
    add_bus_arguments(parser)
    parser.add_argument("--name", default="probe", help="service name for the token and header.source")
    parser.add_argument("--count", type=int, default=1, help="talk: copies of each; pub-state: states")
    parser.add_argument("--hz", type=float, default=1000.0, help="pub-state: rate [Hz]")
    parser.add_argument("--express", action="store_true", help="pub-state: express (no batching)")
    parser.add_argument("--duration", type=float, default=None, help="session/flood/answer: seconds")
    parser.add_argument("--state-hz", type=float, default=1000.0, help="session: state rate [Hz]")
    parser.add_argument("--speed", type=float, default=1.0, help="session: times real time (0: unpaced)")
    parser.add_argument("--wait-s", type=float, default=10.0, help="wait this long for subscribers")
    parser.add_argument("--out", default=None, help="answer: write the summary JSON here")
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    if args.role in ("session", "flood") and args.duration is None:
        args.duration = 10.0 if args.role == "session" else 2.0
    cfg = BusConfig.from_args(args)
    stop = Shutdown.install()
    with open_session(cfg) as session:
        token = declare_alive(session, cfg.namespace, args.name)
        summary = ROLES[args.role](session, cfg, args, stop)
        time.sleep(0.1)  # let the last samples leave before the session closes
        token.undeclare()
    print(json.dumps(summary, sort_keys=True), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
