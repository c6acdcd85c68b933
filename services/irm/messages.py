"""IrmQuery -> arrays -> IrmResult -> IrmAnswer: the protobuf side of the IRM service (pure, no session)."""

from __future__ import annotations

import itertools
import math

import numba
import numpy as np

from schemas import irmpc_pb2 as pb
from services.irm.core import IrmResult, IrmServiceCore

DEFAULT_SIGMA_M = 0.3  # when a query leaves sigma_m at 0 (services.mpc.config.IrmConfig's default)


class QueryError(ValueError):
    """A query whose fields do not make a horizon (lengths differ, a zero quaternion, ...)."""


def poses_to_matrices(poses: list[pb.Pose]) -> np.ndarray:
    """T (K, 4, 4) of Pose messages; quaternions are normalized (a zero one gives NaN rows)."""
    # one pass over the messages: (position, quaternion wxyz) per pose
    rows = np.array([(q.x, q.y, q.z, q.qw, q.qx, q.qy, q.qz) for q in poses], dtype=np.float64)
    rows = rows.reshape(len(poses), 7)
    return _matrices_kernel(rows[:, :3], rows[:, 3:])


@numba.njit(cache=True)
def _matrices_kernel(p, q):  # noqa: ANN001, ANN202 - numba: the types of the call
    """numpy's normalization (np.linalg.norm: the squares summed in order from 0) and
    irm_model.voxel.matrix_from_quat, operation for operation, without their ~40 small-array passes."""
    K = len(p)
    T = np.zeros((K, 4, 4))
    for k in range(K):
        n = math.sqrt(0.0 + q[k, 0] * q[k, 0] + q[k, 1] * q[k, 1] + q[k, 2] * q[k, 2] + q[k, 3] * q[k, 3])
        if n > 1e-9:
            w, x, y, z = q[k, 0] / n, q[k, 1] / n, q[k, 2] / n, q[k, 3] / n
        else:
            w = x = y = z = np.nan
        T[k, 0, 0], T[k, 0, 1], T[k, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        T[k, 1, 0], T[k, 1, 1], T[k, 1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        T[k, 2, 0], T[k, 2, 1], T[k, 2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        T[k, 0, 3], T[k, 1, 3], T[k, 2, 3], T[k, 3, 3] = p[k, 0], p[k, 1], p[k, 2], 1.0
    return T


def query_arrays(query: pb.IrmQuery) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_ee (K, 4, 4), base_xy_yaw (K, 3)) of a query; QueryError when the lengths differ."""
    K = len(query.T_world_ee)
    lens = {len(query.base_x), len(query.base_y), len(query.base_yaw)}
    if lens != {K}:
        raise QueryError(
            f"query has {K} EE poses but {len(query.base_x)}/{len(query.base_y)}/{len(query.base_yaw)} "
            "base x/y/yaw values; all must have one per horizon step"
        )
    T = poses_to_matrices(query.T_world_ee)
    xyz = itertools.chain(query.base_x, query.base_y, query.base_yaw)
    b = np.fromiter(xyz, np.float64, 3 * K).reshape(3, K).T.copy()  # (K, 3), C order
    return T, b


def result_to_answer(result: IrmResult, query: pb.IrmQuery, robot_hash: str) -> pb.IrmAnswer:
    """The IrmAnswer for a result; header.sim_time_ns is the query's (the sim's clock, not the wall)."""
    ans = pb.IrmAnswer(
        backend=result.backend,
        robot_hash=robot_hash,
        status=result.status,
        fallback_reason=result.fallback_reason,
        query_seq=query.header.seq,
        compute_ms=float(result.compute_ms),
    )
    ans.header.sim_time_ns = query.header.sim_time_ns
    ans.score.extend(result.score.tolist())
    ans.grad_x.extend(result.grad[:, 0].tolist())
    ans.grad_y.extend(result.grad[:, 1].tolist())
    ans.grad_yaw.extend(result.grad[:, 2].tolist())
    ans.centroid_x.extend(result.centroid[:, 0].tolist())
    ans.centroid_y.extend(result.centroid[:, 1].tolist())
    ans.centroid_yaw.extend(result.centroid[:, 2].tolist())
    if result.map is not None:
        m = result.map
        nx, ny = m.scores.shape
        g = ans.map
        g.x0, g.y0, g.resolution = m.x0_m, m.y0_m, m.resolution_m
        g.nx, g.ny, g.nyaw, g.yaw0, g.step = nx, ny, 1, -np.pi, 0
        g.cells.extend(m.scores.T.reshape(-1).tolist())  # cells[(iy * nx + ix) * nyaw + iyaw]
    return ans


def answer_query(core: IrmServiceCore, query: pb.IrmQuery) -> pb.IrmAnswer:
    """Decode, answer with the core, encode. Never raises on a bad query: an "error" answer says why."""
    if query.robot_hash and query.robot_hash != core.robot_hash:
        result = core.reject(
            f"query for robot model {query.robot_hash}, this IRM service serves {core.robot_hash}"
        )
        return result_to_answer(result, query, core.robot_hash)
    steps = max(len(query.T_world_ee), len(query.base_x), len(query.base_y), len(query.base_yaw))
    over = core.over_limit(steps, query.sigma_m, query.map_radius_m if query.want_map else 0.0)
    if over is not None:  # before the arrays are built: a query of 10^6 poses costs nothing
        return result_to_answer(core.refuse_over_limit(over), query, core.robot_hash)
    try:
        T, b = query_arrays(query)
    except QueryError as exc:
        return result_to_answer(core.reject(f"bad query: {exc}"), query, core.robot_hash)
    sigma = query.sigma_m if query.sigma_m != 0 else DEFAULT_SIGMA_M
    result = core.answer(T, b, sigma, want_map=query.want_map, map_radius_m=query.map_radius_m)
    return result_to_answer(result, query, core.robot_hash)
