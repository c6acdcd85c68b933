"""One filled-in example of every message on the bus, for tests, probes and documentation.

Every field is set to a value other than its default, so a round trip through the codec or the bus
checks them all. Values are plausible (a Panda on a Scout near the origin), not meaningful.
"""

from __future__ import annotations

from google.protobuf.message import Message

from schemas import foxglove as fg
from schemas import irmpc_pb2 as pb
from schemas.registry import TOPICS, topic

Q_HOME_RAD: tuple[float, ...] = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)
"""The Panda's usual ready configuration, panda_joint1..7 [rad]."""


def header(seq: int = 1, sim_time_ns: int = 1_000_000, source: str = "example") -> pb.Header:
    return pb.Header(seq=seq, sim_time_ns=sim_time_ns, wall_time_ns=1_700_000_000_000_000_000, source=source)


def pose(x: float = 0.5, y: float = 0.1, z: float = 0.8) -> pb.Pose:
    return pb.Pose(x=x, y=y, z=z, qw=0.0, qx=1.0, qy=0.0, qz=0.0)


def robot_state(seq: int = 1, sim_time_ns: int = 1_000_000) -> pb.RobotState:
    return pb.RobotState(
        header=header(seq, sim_time_ns, "sim"),
        base_x=0.1,
        base_y=-0.2,
        base_yaw=0.05,
        base_v=0.2,
        base_omega=0.01,
        q=Q_HOME_RAD,
        qd=[0.01 * i for i in range(1, 8)],
        tau=[0.5 * i for i in range(1, 8)],
        T_world_ee=pose(),
        arm_holding=True,
        base_holding=True,
        rejected_commands=3,
        contacts=1,
        base_acc_v=0.05,
        base_acc_omega=-0.01,
        base_v_lateral=0.0002,
        base_acc_lateral=-0.001,
        tick=sim_time_ns // 1_000_000,
        # the truth beside the measurement (a realistic profile: they differ)
        q_true=[v + 1e-5 for v in Q_HOME_RAD],
        qd_true=[0.01 * i + 1e-3 for i in range(1, 8)],
        base_x_true=0.102,
        base_y_true=-0.199,
        base_yaw_true=0.051,
        base_v_true=0.198,
        base_omega_true=0.0095,
        base_v_lateral_true=0.0003,
        T_world_ee_true=pose(),
        task_time_ns=sim_time_ns // 2,  # the task stood still half the time (paused)
        fidelity="realistic",
        # an EKF's P: σ 4 mm along, 2.8 mm across, 2 mrad in yaw, the yaw correlated with the cross-track
        base_pose_cov=[1.6e-5, 0.0, 0.0, 0.0, 7.8e-6, 1.5e-6, 0.0, 1.5e-6, 4.0e-6],
    )


def _example(name: str, seq: int, t_ns: int) -> Message:
    steps = 5
    times = [t_ns + k * 100_000_000 for k in range(steps)]
    if name in ("sim/state", "sim/state_resend"):
        return robot_state(seq, t_ns)
    if name == "sim/base_state":
        return pb.BaseState(
            header=header(seq, t_ns, "sim"),
            tick=t_ns // 1_000_000,
            clock_run_id=1_700_000_000_000_000_001,
            x=0.1,
            y=-0.2,
            yaw=0.05,
            v=0.2,
            omega=0.01,
            v_lateral=0.0002,
            acc_v=0.05,
            acc_omega=-0.01,
            acc_lateral=-0.001,
            pose_cov=[1.6e-5, 0.0, 0.0, 0.0, 7.8e-6, 1.5e-6, 0.0, 1.5e-6, 4.0e-6],
            x_true=0.102,
            y_true=-0.199,
            yaw_true=0.051,
            v_true=0.198,
            omega_true=0.0095,
            v_lateral_true=0.0003,
            holding=True,
            rejected_commands=2,
            contacts=1,
            source="profile",
            fidelity="realistic",
        )
    if name == "sim/tf":
        return fg.state_transforms(robot_state(seq, t_ns))[0]
    if name == "sim/scene":
        return fg.obstacles_scene([fg.Box("box0", (2.0, 0.5, 0.25), (0.4, 0.4, 0.5))], t_ns)
    if name == "arm/torque":
        return pb.ArmTorque(
            header=header(seq, t_ns, "arm"),
            tau=[1.0, -2.0, 0.5, 3.0, 0.1, 0.2, -0.3],
            for_tick=t_ns // 1_000_000,
            T_world_ee_ref=pose(0.51),
            manipulability=0.08,
            ee_pos_err_m=0.01,
            ee_rot_err_rad=0.02,
            task_time_ns=t_ns // 2,
            task_paused=True,
        )
    if name == "arm/ee_horizon":
        return pb.EeHorizon(
            header=header(seq, t_ns, "arm"),
            T_world_ee=[pose(0.5 + 0.1 * k) for k in range(steps)],
            sim_time_ns=times,
            twist=[0.1, 0.0, 0.0, 0.0, 0.0, 0.0] * steps,
        )
    if name == "arm/ee_horizon_poses":
        return fg.horizon_poses(_example("arm/ee_horizon", seq, t_ns))
    if name == "mpc/cmd_vel":
        return pb.BaseCmd(  # vy: an omni base's command (a skid-steer's is 0)
            header=header(seq, t_ns, "mpc"), v=0.3, omega=-0.1, for_tick=t_ns // 1_000_000, vy=0.05
        )
    if name == "mpc/plan":
        return pb.MpcPlan(
            header=header(seq, t_ns, "mpc"),
            x=[0.1 * k for k in range(steps + 1)],
            y=[0.01 * k for k in range(steps + 1)],
            yaw=[0.02 * k for k in range(steps + 1)],
            v=[0.3] * steps,
            omega=[0.05] * steps,
            vy=[0.02] * steps,
            cost_terms={"tracking": 1.5, "input": 0.2, "rate": 0.1, "irm": 0.7},
            status="solved",
            solve_ms=1.7,
            fallback="last_map",
            sim_time_ns=times + [times[-1] + 100_000_000],
            ref_x=[0.1 * k + 0.05 for k in range(steps + 1)],
            ref_y=[0.0] * (steps + 1),
            ref_yaw=[0.0] * (steps + 1),
            iterations=2,
            irm_backend="grid",
            reason="qp max_iter after 200 iterations",
        )
    if name == "planner/joint_plan":
        rows = 3
        return pb.JointPlan(
            header=header(seq, t_ns, "planner"),
            q=[v + 0.01 * k for k in range(rows) for v in Q_HOME_RAD],
            qd=[0.1] * (7 * rows),
            sim_time_ns=[t_ns + k * 100_000_000 for k in range(rows)],
            n_steps=rows,
            planner="wholebody",
        )
    if name == "mpc/plan_poses":
        return fg.plan_poses(_example("mpc/plan", seq, t_ns))
    if name in ("irm/query", "irm/query_copy"):
        return pb.IrmQuery(
            header=header(seq, t_ns, "mpc"),
            robot_hash="sha256:0123abcd",
            T_world_ee=[pose(0.5 + 0.1 * k) for k in range(steps)],
            base_x=[0.1 * k for k in range(steps)],
            base_y=[0.0] * steps,
            base_yaw=[0.0] * steps,
            sigma_m=0.3,
            sim_time_ns=times,
            want_map=True,
            map_radius_m=1.0,
        )
    if name in ("irm/answer",):
        nx, ny, nyaw = 4, 3, 2
        return pb.IrmAnswer(
            header=header(seq, t_ns, "irm"),
            backend="grid",
            robot_hash="sha256:0123abcd",
            score=[0.5 + 0.05 * k for k in range(steps)],
            grad_x=[0.1] * steps,
            grad_y=[-0.1] * steps,
            grad_yaw=[0.01] * steps,
            centroid_x=[0.1 * k - 0.3 for k in range(steps)],
            centroid_y=[0.05] * steps,
            centroid_yaw=[0.0] * steps,
            map=pb.MapGeometry(
                x0=-1.0,
                y0=-0.75,
                resolution=0.5,
                nx=nx,
                ny=ny,
                nyaw=nyaw,
                cells=[(i % 7) / 7.0 for i in range(nx * ny * nyaw)],
                yaw0=-3.14159,
                step=1,
            ),
            status="degraded",
            fallback_reason="learned weights missing",
            query_seq=seq,
            compute_ms=0.9,
        )
    if name == "irm/grid":
        grid = fg.map_grid(_example("irm/answer", seq, t_ns))
        assert grid is not None
        return grid
    if name == "irm/backend":
        return pb.BackendSwitch(header=header(seq, t_ns, "cli"), backend="learned")
    if name == "run/metrics":
        return pb.RunMetrics(
            header=header(seq, t_ns, "run"),
            values={"ee_pos_err_rms_m": 0.004, "manipulability_min": 0.05},
            scenario="linear",
            planner="irm-grid",
            final=True,
        )
    if name.endswith("/status"):
        module = name.split("/", 1)[0]
        return pb.ServiceStatus(
            header=header(seq, t_ns, module),
            service=module,
            state="running",
            counters={"published": 10, "bad_input": 1},
            detail="ok",
        )
    raise KeyError(name)


def example(topic_name: str, seq: int = 1, sim_time_ns: int = 1_000_000) -> Message:
    """A filled-in message for `<module>/<topic>` (any `<module>/status` too)."""
    topic(topic_name)  # SchemaError listing the valid topics
    return _example(topic_name, seq, sim_time_ns)


def example_topics() -> list[str]:
    """The topics the examples cover: every TOPICS entry plus a few `<module>/status`."""
    return sorted(TOPICS) + ["sim/status", "irm/status", "recorder/status"]
