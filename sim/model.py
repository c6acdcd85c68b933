"""The MuJoCo model of the robot, compiled from the URDF with MjSpec.

The URDF gives links, inertias, collision shapes and arm joints; MjSpec adds what a URDF cannot say:
the base's planar joints (x, y slides and a yaw hinge, in that order, so the base pose is
T(x, y) Rz(yaw)), the EE site on the flange (with the tool frame), the arm's torque motors, the base's
velocity actuators, the floor and the physics options. qpos = [base_x, base_y, base_yaw, q1..q7] on the
Panda-Scout; any robot's link names come from its `Robot` (robot file), and `qpos_index` / `dof_index` take
the robot whose arm joints they look up (default: the Panda's).

Contact bits: robot links have contype 1 / conaffinity 2 and the base contype 2 / conaffinity 1, so the
arm touches the base but not itself (adjacent Panda links overlap by design); obstacles added by scenes
use contype 2|4 / conaffinity 1|4 so they touch the arm and the base (bit 4 for the base, see below).
"""

from __future__ import annotations

import mujoco
import numpy as np

from sim.robot import ARM_JOINTS, Robot, load_robot

BASE_JOINTS: tuple[str, ...] = ("base_x", "base_y", "base_yaw")
EE_SITE = "ee"
PHYSICS_DT_S = 0.001  # 1 kHz physics

# contact bit masks
ARM_CONTYPE, ARM_CONAFFINITY = 1, 2
BASE_CONTYPE, BASE_CONAFFINITY = 2 | 4, 1
OBSTACLE_CONTYPE, OBSTACLE_CONAFFINITY = 2, 1 | 4
# base translational / yaw velocity-actuator gains (N per m/s, N m per rad/s): time constants ~5 ms
BASE_KV_LINEAR = 2.0e4
BASE_KV_YAW = 2.0e3


def _matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return quat


def index_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A slice for contiguous ascending indices (cheaper to index with), else the indices themselves."""
    idx = np.asarray(idx)
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


def build_spec(robot: Robot | None = None, timestep_s: float = PHYSICS_DT_S) -> mujoco.MjSpec:
    """The robot on a floor, ready for a scene to add obstacles, then `spec.compile()`."""
    robot = robot or load_robot()
    spec = mujoco.MjSpec.from_string(robot.urdf_text)
    spec.option.timestep = timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST

    base = spec.body(robot.base_link)
    base.add_joint(name="base_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0])
    base.add_joint(name="base_y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0])
    base.add_joint(name="base_yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1])

    T_ee = robot.T_flange_tool
    flange = spec.body(robot.flange_link)
    flange.add_site(name=EE_SITE, pos=T_ee[:3, 3].tolist(), quat=_matrix_to_quat_wxyz(T_ee[:3, :3]).tolist())

    for body in spec.bodies:
        for geom in body.geoms:
            if body.name == robot.base_link:
                geom.contype, geom.conaffinity = BASE_CONTYPE, BASE_CONAFFINITY
            else:
                geom.contype, geom.conaffinity = ARM_CONTYPE, ARM_CONAFFINITY
    # the arm base and the first arm link (link0 and link1 on the Panda) sit on the base's top plate: not a collision
    for link in (robot.arm_base_link, robot.arm_links[0]):
        spec.add_exclude(bodyname1=robot.base_link, bodyname2=link)

    for spec_joint in robot.joints:
        # a URDF's <dynamics> (the Tiago's: 1 N·m·s/rad damping, 1 N·m dry friction per arm joint) would be
        # plant friction the controllers do not model: friction is the fidelity profiles' (sim/fidelity.py),
        # so the ideal plant has none (the Panda's URDF has none either)
        joint = spec.joint(spec_joint.name)
        joint.damping, joint.frictionloss = np.zeros(3), 0.0  # (3,): MuJoCo 4 has polynomial damping
        spec.add_actuator(
            name=f"tau_{spec_joint.name}",
            target=spec_joint.name,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            ctrlrange=[-spec_joint.effort_nm, spec_joint.effort_nm],
            ctrllimited=True,
        )
    for joint, kv in zip(BASE_JOINTS, (BASE_KV_LINEAR, BASE_KV_LINEAR, BASE_KV_YAW), strict=True):
        # velocity servo: force = kv (ctrl - qvel)
        spec.add_actuator(
            name=f"vel_{joint}",
            target=joint,
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gaintype=mujoco.mjtGain.mjGAIN_FIXED,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE,
            gainprm=[kv] + [0] * 9,
            biasprm=[0, 0, -kv] + [0] * 7,
        )

    floor = spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20, 20, 0.1], rgba=[0.8, 0.8, 0.8, 1]
    )
    floor.contype, floor.conaffinity = 0, 0  # the base is kinematically on the floor; nothing rests on it
    spec.worldbody.add_light(pos=[0, 0, 4], dir=[0, 0, -1])
    return spec


def build_model(robot: Robot | None = None, timestep_s: float = PHYSICS_DT_S) -> mujoco.MjModel:
    """The compiled robot-on-a-floor model (no obstacles)."""
    return build_spec(robot, timestep_s).compile()


def qpos_index(model: mujoco.MjModel, robot: Robot | None = None) -> tuple[np.ndarray, np.ndarray]:
    """qpos addresses of (base_x, base_y, base_yaw) and of the robot's arm joints (default: the Panda's 7)."""
    base = np.array([model.joint(n).qposadr[0] for n in BASE_JOINTS])
    arm = np.array([model.joint(n).qposadr[0] for n in (robot.arm_joint_names if robot else ARM_JOINTS)])
    return base, arm


def dof_index(model: mujoco.MjModel, robot: Robot | None = None) -> tuple[np.ndarray, np.ndarray]:
    """qvel addresses of (base_x, base_y, base_yaw) and of the robot's arm joints (default: the Panda's 7)."""
    base = np.array([model.joint(n).dofadr[0] for n in BASE_JOINTS])
    arm = np.array([model.joint(n).dofadr[0] for n in (robot.arm_joint_names if robot else ARM_JOINTS)])
    return base, arm


def _triangle_ok(inertia: np.ndarray) -> bool:
    a, b, c = (float(v) for v in inertia)
    return bool(min(a, b, c) > 0 and a <= b + c and b <= a + c and c <= a + b)


def perturb_arm_inertials(
    model: mujoco.MjModel,
    rng: np.random.Generator,
    mass_rel_std: float,
    com_std_m: float,
    inertia_rel_std: float,
    links: tuple[str, ...],
) -> None:
    """Perturb the arm links' masses, centres of mass and principal inertias of `model` in place.

    `links`: the bodies the arm's joints move, from the arm base out (`Robot.arm_links`: each arm joint's
    child link; panda_link1..7 on the Panda). Per link, in that order: mass × (1 + mass_rel_std n), CoM + com_std_m n (3,) [m] in the body frame,
    each principal moment × (1 + inertia_rel_std n); the factors are clipped to [0.5, 1.5] so masses and
    moments stay positive, and a draw that breaks the triangle inequality (I_a <= I_b + I_c) is drawn
    again (the nominal moments after 100 tries). Then the model's derived constants are recomputed.
    """
    for name in links:
        i = model.body(name).id
        model.body_mass[i] *= float(np.clip(1.0 + mass_rel_std * rng.standard_normal(), 0.5, 1.5))
        model.body_ipos[i] += com_std_m * rng.standard_normal(3)
        nominal = model.body_inertia[i].copy()
        for _ in range(100):
            moments = nominal * np.clip(1.0 + inertia_rel_std * rng.standard_normal(3), 0.5, 1.5)
            if _triangle_ok(moments):
                model.body_inertia[i] = moments
                break
    mujoco.mj_setConst(model, mujoco.MjData(model))


def attach_payload(
    model: mujoco.MjModel, body: str, mass_kg: float, com_m: np.ndarray, inertia_kgm2: np.ndarray
) -> None:
    """Add a rigid payload (mass, CoM and principal inertias about its CoM, both in the body's frame) to
    `body` of `model` in place: the combined mass, CoM and inertia (parallel-axis theorem), rediagonalized."""
    i = model.body(body).id
    m1, c1 = float(model.body_mass[i]), model.body_ipos[i].copy()
    R1 = np.empty(9)
    mujoco.mju_quat2Mat(R1, model.body_iquat[i])
    R1 = R1.reshape(3, 3)
    I1 = R1 @ np.diag(model.body_inertia[i]) @ R1.T  # (3, 3) about c1, body frame
    m2, c2, I2 = (
        float(mass_kg),
        np.asarray(com_m, dtype=float),
        np.diag(np.asarray(inertia_kgm2, dtype=float)),
    )
    m = m1 + m2
    c = (m1 * c1 + m2 * c2) / m

    def shifted(I: np.ndarray, mk: float, d: np.ndarray) -> np.ndarray:
        return I + mk * (float(d @ d) * np.eye(3) - np.outer(d, d))

    inertia = shifted(I1, m1, c1 - c) + shifted(I2, m2, c2 - c)
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(axes).ravel())
    model.body_mass[i] = m
    model.body_ipos[i] = c
    model.body_iquat[i] = quat
    model.body_inertia[i] = moments
    mujoco.mj_setConst(model, mujoco.MjData(model))
