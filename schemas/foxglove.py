"""Foxglove well-known messages built from this project's own, published alongside them.

Foxglove and Rerun's MCAP import understand these without this project's code: the base and EE as
`FrameTransform`s, plans as `PosesInFrame`, the IRM slice as a `Grid`, obstacles as a `SceneUpdate`.
Frames: "world" (z-up, fixed), "base_link" (the Scout, URDF root), "ee" (the tool point).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Pose_pb2 import Pose as FgPose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.timestamp_pb2 import Timestamp

from schemas import irmpc_pb2 as pb

WORLD_FRAME = "world"
BASE_FRAME = "base_link"
EE_FRAME = "ee"


def timestamp(stamp_ns: int) -> Timestamp:
    """A google.protobuf.Timestamp for a time in [ns]."""
    return Timestamp(seconds=int(stamp_ns) // 1_000_000_000, nanos=int(stamp_ns) % 1_000_000_000)


def yaw_quat_wxyz(yaw: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation by `yaw` [rad] about z."""
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _fg_pose(p: pb.Pose) -> FgPose:
    out = FgPose()
    out.position.x, out.position.y, out.position.z = p.x, p.y, p.z
    out.orientation.w, out.orientation.x, out.orientation.y, out.orientation.z = p.qw, p.qx, p.qy, p.qz
    return out


def _transform(stamp_ns: int, parent: str, child: str, p: pb.Pose) -> FrameTransform:
    tf = FrameTransform(parent_frame_id=parent, child_frame_id=child, timestamp=timestamp(stamp_ns))
    tf.translation.x, tf.translation.y, tf.translation.z = p.x, p.y, p.z
    tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z = p.qw, p.qx, p.qy, p.qz
    return tf


def base_pose(state: pb.RobotState) -> pb.Pose:
    """T_world_base of a state: the base on the floor (z = 0) at (base_x, base_y, base_yaw)."""
    qw, qx, qy, qz = yaw_quat_wxyz(state.base_yaw)
    return pb.Pose(x=state.base_x, y=state.base_y, z=0.0, qw=qw, qx=qx, qy=qy, qz=qz)


def state_transforms(state: pb.RobotState) -> list[FrameTransform]:
    """sim/tf: world->base_link and world->ee of one state, stamped with its sim time."""
    t = state.header.sim_time_ns
    return [
        _transform(t, WORLD_FRAME, BASE_FRAME, base_pose(state)),
        _transform(t, WORLD_FRAME, EE_FRAME, state.T_world_ee),
    ]


def plan_poses(plan: pb.MpcPlan) -> PosesInFrame:
    """mpc/plan_poses: the predicted base poses of a plan in the world frame."""
    out = PosesInFrame(frame_id=WORLD_FRAME, timestamp=timestamp(plan.header.sim_time_ns))
    for x, y, yaw in zip(plan.x, plan.y, plan.yaw, strict=False):
        qw, qx, qy, qz = yaw_quat_wxyz(yaw)
        out.poses.append(_fg_pose(pb.Pose(x=x, y=y, qw=qw, qx=qx, qy=qy, qz=qz)))
    return out


def horizon_poses(horizon: pb.EeHorizon) -> PosesInFrame:
    """arm/ee_horizon_poses: the EE reference poses of a horizon in the world frame."""
    out = PosesInFrame(frame_id=WORLD_FRAME, timestamp=timestamp(horizon.header.sim_time_ns))
    out.poses.extend(_fg_pose(p) for p in horizon.T_world_ee)
    return out


def map_scores_xy(geometry: pb.MapGeometry) -> np.ndarray:
    """The map's scores as an (ny, nx) float32 array, the best over yaw per cell."""
    nx, ny, nyaw = int(geometry.nx), int(geometry.ny), max(int(geometry.nyaw), 1)
    cells = np.asarray(geometry.cells, dtype=np.float32)
    if cells.size != nx * ny * nyaw:
        raise ValueError(f"map has {cells.size} cells, geometry says {nx}*{ny}*{nyaw}")
    return cells.reshape(ny, nx, nyaw).max(axis=2)  # (ny, nx)


def map_grid(answer: pb.IrmAnswer) -> Grid | None:
    """irm/grid: the answer's map slice as a float32 Grid on the ground; None when it has no map."""
    g = answer.map
    if not g.nx or not g.ny:
        return None
    scores = map_scores_xy(g)
    out = Grid(
        frame_id=WORLD_FRAME,
        timestamp=timestamp(answer.header.sim_time_ns),
        column_count=int(g.nx),
        row_stride=4 * int(g.nx),
        cell_stride=4,
        data=scores.astype("<f4").tobytes(),
    )
    out.pose.position.x, out.pose.position.y = g.x0, g.y0
    out.pose.orientation.w = 1.0
    out.cell_size.x = out.cell_size.y = g.resolution
    out.fields.append(PackedElementField(name="score", offset=0, type=PackedElementField.FLOAT32))
    return out


@dataclass(frozen=True)
class Box:
    """An obstacle: an axis-aligned box (centre [m], size [m]) in the world."""

    id: str
    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]


def obstacles_scene(boxes: Sequence[Box], stamp_ns: int) -> SceneUpdate:
    """sim/scene: obstacles as one SceneEntity of cubes each."""
    out = SceneUpdate()
    for box in boxes:
        entity = out.entities.add(id=box.id, frame_id=WORLD_FRAME, timestamp=timestamp(stamp_ns))
        cube = entity.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = box.center_m
        cube.pose.orientation.w = 1.0
        cube.size.x, cube.size.y, cube.size.z = box.size_m
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = 0.8, 0.3, 0.2, 0.6
    return out
