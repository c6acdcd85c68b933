"""Every robot's own start in every packaged scenario ([robots.<name>.start]): its IK converges on the first
pose, inside the joint limits, well away from a singularity, and clear of the scenario's obstacles and of
its own base. No bus, no run: the scenario's IK and the sim's model only.

The UR5's and the Tiago's URDFs come without collision shapes for their arms (their meshes are dropped,
sim/robot/files.py), so the sim's contacts see only what shapes there are (the UR5's base box, the Tiago's
wheels, torso and wrist); the arm's clearance is measured here along the chain of its joint origins.
"""

import math

import mujoco
import numpy as np
import pytest

from sim.kinematics import ArmKinematics, T_world_base
from sim.model import qpos_index
from sim.robot import load_robot
from sim.scenario import SCENARIOS, Obstacle, load_scenario
from sim.trajectory import matrix_to_quat, rotation_error
from tests.sim.test_robot_files import robot_param

ROBOTS = ("ur5_omni", "tiago")  # the robots with their own starts; the Panda's [start] is test_scenario's
CLEARANCE_M = 0.05  # the arm's joint chain from each obstacle and, past the shoulder, from its own base
MANIP_MIN = 0.05  # sqrt(det(J Jᵀ)) at the start: the linear starts have 0.071 (Tiago) and 0.085 (UR5)
LIMIT_MARGIN_RAD = 0.1  # every joint this far inside its range


@pytest.fixture(scope="module", params=[robot_param(n) for n in ROBOTS])
def robot(request):
    return load_robot(request.param)


def _chain_points_m(kin: ArmKinematics, q: np.ndarray, base: np.ndarray, per_segment: int = 10) -> np.ndarray:
    """Points (k, 3) along the segments between consecutive joint origins and on to the EE, world frame."""
    frames, T_ee = kin.joint_frames(q)
    T = T_world_base(*base) @ kin.robot.T_base_armbase
    origins = [(T @ f)[:3, 3] for f in frames] + [(T @ T_ee)[:3, 3]]
    u = np.linspace(0.0, 1.0, per_segment)[:, None]
    return np.concatenate([a + u * (b - a) for a, b in zip(origins[:-1], origins[1:], strict=True)])


def _distance_m(p: np.ndarray, ob: Obstacle) -> np.ndarray:
    """Signed distance of points p (k, 3) from a box (half sizes) or a vertical cylinder."""
    d = p - ob.pos_m
    if ob.type == "cylinder":
        radius, half_h = ob.size_m
        dr, dz = np.hypot(d[:, 0], d[:, 1]) - radius, np.abs(d[:, 2]) - half_h
        return np.hypot(np.maximum(dr, 0), np.maximum(dz, 0)) + np.minimum(np.maximum(dr, dz), 0)
    c, s = math.cos(ob.yaw_rad), math.sin(ob.yaw_rad)
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    e = np.abs(local) - ob.size_m
    return np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(axis=1), 0)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_each_robot_s_start_reaches_the_first_pose_well_and_clear(robot, scenario):
    sc = load_scenario(scenario, robot)  # [robots.<name>.start]; the IK raises when out of reach
    kin = ArmKinematics(robot)
    q, base = sc.q_start, sc.base_start

    T = kin.T_world_ee(q, tuple(base))
    first = sc.trajectory.sample(sc.trajectory.t_start_s)
    assert np.linalg.norm(T[:3, 3] - first.pos_m) < 1e-6
    assert np.linalg.norm(rotation_error(first.quat_wxyz, matrix_to_quat(T[:3, :3]))) < 1e-6

    margin = np.minimum(q - robot.q_lower, robot.q_upper - q)
    assert margin.min() > LIMIT_MARGIN_RAD, (
        f"joint {int(margin.argmin()) + 1} {margin.min():.3f} rad from its limit"
    )
    assert kin.compute(q).manipulability > MANIP_MIN

    # the sim's own contacts at the start (what a run counts as a collision)
    model = sc.build_model(robot)
    data = mujoco.MjData(model)
    base_adr, arm_adr = qpos_index(model, robot)
    data.qpos[base_adr], data.qpos[arm_adr] = base, q
    mujoco.mj_forward(model, data)
    assert data.ncon == 0, [(model.geom(c.geom1).name, model.geom(c.geom2).name) for c in data.contact]

    points = _chain_points_m(kin, q, base)
    for ob in sc.obstacles:
        assert _distance_m(points, ob).min() > CLEARANCE_M, f"the arm within {CLEARANCE_M} m of {ob.name}"
    # past the shoulder (its first two joints sit on the top plate) the arm stays off its own base's box
    b = robot.base
    body = Obstacle(
        "base",
        "box",
        np.array([base[0], base[1], b.height_m / 2]),
        np.array([b.length_m / 2, b.width_m / 2, b.height_m / 2]),
        float(base[2]),
    )
    past_shoulder = _chain_points_m(kin, q, base)[2 * 10 :]
    assert _distance_m(past_shoulder, body).min() > CLEARANCE_M
    assert past_shoulder[:, 2].min() > CLEARANCE_M  # and off the floor
