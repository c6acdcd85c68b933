"""The MPC's messages, pure: the base state of a RobotState, the IrmQuery of a tick's `IrmRequest` and the
`IrmGuide` of its answer, the MpcPlan of a `BasePlan`. The service (services/mpc/service.py) moves them over
the bus; the in-process runner (services/experiments/inproc.py) hands them to the IRM core directly."""

from __future__ import annotations

import math

import numpy as np

from schemas import irmpc_pb2 as pb
from services.mpc.core import BasePlan, BaseState, IrmRequest
from services.planning.horizon import matrix_to_pose
from services.planning.irm_guide import IrmGuide

SOURCE = "mpc"  # the header.source of the MPC service's messages


def state_from_msg(msg: pb.RobotState) -> BaseState:
    """The base state of a RobotState, stamped with its sim time (its sideways speed: base_v_lateral)."""
    return BaseState(
        int(msg.header.sim_time_ns),
        float(msg.base_x),
        float(msg.base_y),
        float(msg.base_yaw),
        float(msg.base_v),
        float(msg.base_omega),
        float(msg.base_v_lateral),
        np.array(msg.base_pose_cov, dtype=np.float64).reshape(3, 3) if len(msg.base_pose_cov) == 9 else None,
    )


def build_query(
    seq: int,
    robot_hash: str,
    stamp_ns: int,
    times_ns: np.ndarray,
    T_world_ee: np.ndarray,
    base_xy_yaw: np.ndarray,
    sigma_m: float,
    want_map: bool = False,
    map_radius_m: float = 1.0,
) -> pb.IrmQuery:
    """The IrmQuery for K steps: EE poses (K, 4, 4) and predicted base poses (K, 3) at times (K,) [ns]."""
    msg = pb.IrmQuery(robot_hash=robot_hash, sigma_m=sigma_m, want_map=want_map, map_radius_m=map_radius_m)
    msg.header.seq = seq
    msg.header.sim_time_ns = int(stamp_ns)
    msg.header.source = SOURCE
    for T in T_world_ee:
        matrix_to_pose(T, msg.T_world_ee.add())
    msg.base_x.extend(base_xy_yaw[:, 0].tolist())
    msg.base_y.extend(base_xy_yaw[:, 1].tolist())
    msg.base_yaw.extend(base_xy_yaw[:, 2].tolist())
    msg.sim_time_ns.extend(int(t) for t in times_ns)
    return msg


def guide_from_answer(
    answer: pb.IrmAnswer, query_msg: pb.IrmQuery, base_xy_yaw: np.ndarray, stamp_ns: int, dt_ns: int
) -> tuple[IrmGuide | None, str]:
    """(guide, "") for an answer the core may use, or (None, why) for one that carries no usable values.

    The guide keeps the answer's robot hash and values as they came: the core refuses another robot's map
    and non-finite or out-of-range values itself, and names them (`irm_refused:wrong_robot:<hash>`, ...).
    """
    if answer.status == "error":
        return None, f"irm_error:{answer.fallback_reason[:80] or 'no reason given'}"
    if answer.query_seq != query_msg.header.seq:
        return None, f"irm_refused:query_seq:{answer.query_seq}!={query_msg.header.seq}"
    K = len(base_xy_yaw)
    lens = {
        len(answer.score),
        len(answer.grad_x),
        len(answer.grad_y),
        len(answer.grad_yaw),
        len(answer.centroid_x),
        len(answer.centroid_y),
        len(answer.centroid_yaw),
    }
    if lens != {K}:
        return None, f"irm_refused:shape:{sorted(lens)}!={K}"
    guide = IrmGuide(
        base_xy_yaw=np.array(base_xy_yaw, dtype=np.float64),
        score=np.array(answer.score, dtype=np.float64),
        grad=np.stack((answer.grad_x, answer.grad_y, answer.grad_yaw), axis=1).astype(np.float64),
        centroid=np.stack((answer.centroid_x, answer.centroid_y, answer.centroid_yaw), axis=1).astype(
            np.float64
        ),
        stamp_ns=int(stamp_ns),
        dt_ns=int(dt_ns),
        backend=answer.backend,
        robot_hash=answer.robot_hash,
    )
    return guide, ""


def plan_to_msg(plan: BasePlan) -> pb.MpcPlan:
    """The MpcPlan of a core plan."""
    msg = pb.MpcPlan(
        status=plan.status,
        solve_ms=float(plan.timing_ms.get("qp", 0.0)),
        fallback=plan.fallback_name,
        iterations=int(plan.iterations),
        irm_backend=plan.irm_backend,
        reason=plan.reason,
    )
    msg.header.sim_time_ns = int(plan.stamp_ns)
    msg.x.extend(plan.states[:, 0].tolist())
    msg.y.extend(plan.states[:, 1].tolist())
    msg.yaw.extend(plan.states[:, 2].tolist())
    twists = plan.input_twists  # (N, 3) (v, vy, ω)
    msg.v.extend(twists[:, 0].tolist())
    msg.omega.extend(twists[:, 2].tolist())
    if plan.inputs.shape[1] == 3:  # an omni base's plan; a unicycle's has no vy
        msg.vy.extend(twists[:, 1].tolist())
    msg.sim_time_ns.extend(int(t) for t in plan.times_ns)
    msg.ref_x.extend(plan.refs[:, 0].tolist())
    msg.ref_y.extend(plan.refs[:, 1].tolist())
    msg.ref_yaw.extend(plan.refs[:, 2].tolist())
    for name, value in plan.cost_terms.items():
        if math.isfinite(value):
            msg.cost_terms[name] = float(value)
    return msg


def irm_query(
    request: IrmRequest,
    seq: int,
    robot_hash: str,
    sigma_m: float,
    asked_at_ns: int,
    want_map: bool = False,
    map_radius_m: float = 1.0,
) -> pb.IrmQuery:
    """The IrmQuery of a tick's request, number `seq`, stamped `asked_at_ns` (the sim time of the state the
    tick plans from, as its plan is; the times it asks about start one command delay later)."""
    return build_query(
        seq,
        robot_hash,
        asked_at_ns,
        request.times_ns,
        request.T_world_ee,
        request.base_xy_yaw,
        sigma_m,
        want_map=want_map,
        map_radius_m=map_radius_m,
    )


def irm_guide(
    answer: pb.IrmAnswer, query_msg: pb.IrmQuery, request: IrmRequest, dt_ns: int
) -> tuple[IrmGuide | None, str]:
    """`guide_from_answer` for the answer to a tick's request (its nominal base poses, its state's stamp)."""
    return guide_from_answer(answer, query_msg, request.base_xy_yaw, request.state.stamp_ns, dt_ns)


def wants_map(tick_index: int, every: int) -> bool:
    """Whether the tick numbered `tick_index` asks for the IRM's map slice (every `every` ticks; 0: never)."""
    return every > 0 and tick_index % every == 0
