"""The MPC's messages, pure: the base state of a RobotState, the IrmQuery of a tick's `IrmRequest` and the
`IrmGuide` of its answer, the MpcPlan of a `BasePlan`. The service (services/mpc/service.py) moves them over
the bus; the in-process runner (services/experiments/inproc.py) hands them to the IRM core directly."""

from __future__ import annotations

import itertools
import math

import numba
import numpy as np

from schemas import irmpc_pb2 as pb
from services.mpc.core import BasePlan, BaseState, IrmRequest
from services.planning.irm_guide import IrmGuide
from sim.rotation_jit import shepperd_wxyz

SOURCE = "mpc"  # the header.source of the MPC service's messages


def state_from_msg(msg: pb.RobotState) -> BaseState:
    """The base state of a RobotState, stamped with its sim time (its sideways speed: base_v_lateral)."""
    cov = msg.base_pose_cov
    return BaseState(
        int(msg.header.sim_time_ns),
        float(msg.base_x),
        float(msg.base_y),
        float(msg.base_yaw),
        float(msg.base_v),
        float(msg.base_omega),
        float(msg.base_v_lateral),
        np.fromiter(cov, np.float64, 9).reshape(3, 3) if len(cov) == 9 else None,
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
    poses = msg.T_world_ee
    for x, y, z, qw, qx, qy, qz in pose_rows(T_world_ee).tolist():
        p = poses.add()
        p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz = x, y, z, qw, qx, qy, qz
    msg.base_x.extend(base_xy_yaw[:, 0].tolist())
    msg.base_y.extend(base_xy_yaw[:, 1].tolist())
    msg.base_yaw.extend(base_xy_yaw[:, 2].tolist())
    msg.sim_time_ns.extend(np.asarray(times_ns, dtype=np.int64).tolist())
    return msg


def pose_rows(T_world_ee: np.ndarray) -> np.ndarray:
    """(K, 7) (x, y, z, qw, qx, qy, qz) of poses (K, 4, 4): the Pose fields services.planning.horizon.matrix_to_pose fills, value
    for value (Shepperd's quaternion, w >= 0), compiled: per pose its Python maths cost ~1 us."""
    T = np.ascontiguousarray(T_world_ee, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"pose_rows: want poses (K, 4, 4), got {T.shape}")
    return _pose_rows_kernel(T)


@numba.njit(cache=True)
def _pose_rows_kernel(T):  # noqa: ANN001, ANN202 - numba: the types of the call
    """sim.trajectory.shepperd_wxyz and matrix_to_pose's sign, operation for operation."""
    out = np.empty((T.shape[0], 7))
    for k in range(T.shape[0]):
        r00, r01, r02 = T[k, 0, 0], T[k, 0, 1], T[k, 0, 2]
        r10, r11, r12 = T[k, 1, 0], T[k, 1, 1], T[k, 1, 2]
        r20, r21, r22 = T[k, 2, 0], T[k, 2, 1], T[k, 2, 2]
        w, x, y, z = shepperd_wxyz(r00, r01, r02, r10, r11, r12, r20, r21, r22)
        sign = -1.0 if w < 0 else 1.0
        out[k, 0], out[k, 1], out[k, 2] = T[k, 0, 3], T[k, 1, 3], T[k, 2, 3]
        out[k, 3], out[k, 4], out[k, 5], out[k, 6] = sign * w, sign * x, sign * y, sign * z
    return out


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
        score=np.fromiter(answer.score, np.float64, K),
        grad=_columns(K, answer.grad_x, answer.grad_y, answer.grad_yaw),
        centroid=_columns(K, answer.centroid_x, answer.centroid_y, answer.centroid_yaw),
        stamp_ns=int(stamp_ns),
        dt_ns=int(dt_ns),
        backend=answer.backend,
        robot_hash=answer.robot_hash,
    )
    return guide, ""


def _columns(K: int, *fields: object) -> np.ndarray:
    """(K, len(fields)) float64 of repeated double fields of K values each, one per column (C order)."""
    return np.fromiter(itertools.chain(*fields), np.float64, K * len(fields)).reshape(len(fields), K).T.copy()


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
    x, y, yaw = np.asarray(plan.states, dtype=np.float64).T.tolist()
    msg.x.extend(x)
    msg.y.extend(y)
    msg.yaw.extend(yaw)
    inputs = np.asarray(plan.inputs, dtype=np.float64)
    if inputs.shape[1] == 3:  # an omni base's plan, (vx, vy, ω); a unicycle's (v, ω) has no vy
        v, vy, omega = inputs.T.tolist()
        msg.vy.extend(vy)
    else:
        v, omega = inputs.T.tolist()
    msg.v.extend(v)
    msg.omega.extend(omega)
    msg.sim_time_ns.extend(np.asarray(plan.times_ns, dtype=np.int64).tolist())
    ref_x, ref_y, ref_yaw = np.asarray(plan.refs, dtype=np.float64).T.tolist()
    msg.ref_x.extend(ref_x)
    msg.ref_y.extend(ref_y)
    msg.ref_yaw.extend(ref_yaw)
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
