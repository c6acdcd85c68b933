"""Kinematics speed: one configuration for control, batched throughput for the IRM.

`--robot NAME|FILE` times that robot's arm (its joint count; default the Panda on the Scout), reported as
`robot` and `n_joints`."""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from services.bench import add_robot_argument, bench_robot
from services.stats import median_p99
from sim.batch_kinematics import BatchKinematics
from sim.kinematics import ArmDynamics, ArmKinematics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_robot_argument(parser)
    parser.add_argument("--single-iters", type=int, default=20000, help="timed single-configuration steps")
    parser.add_argument("--batch-reps", type=int, default=5, help="timed repetitions per batch size")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd batched path")


def _throughput(batch: BatchKinematics, B: int, reps: int, generator: torch.Generator) -> float:
    q = batch.sample(B, generator)
    batch.compute(q)  # warm-up (and compilation)
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        batch.compute(q)
        best = min(best, time.perf_counter() - t0)
    return B / best


def run(args: argparse.Namespace) -> dict:
    robot = bench_robot(args)
    n = robot.n_joints
    kin, dyn = ArmKinematics(robot), ArmDynamics(robot=robot)
    rng = np.random.default_rng(0)
    qs = rng.uniform(robot.q_lower, robot.q_upper, size=(256, n))
    qds = rng.normal(size=(256, n))
    times = np.empty(args.single_iters)
    for i in range(args.single_iters):
        q, qd = qs[i % 256], qds[i % 256]
        t0 = time.perf_counter()
        kin.compute(q, qd)  # FK + J + J̇q̇ + H + ∇H
        dyn.compute(q, qd)  # M + C
        times[i] = time.perf_counter() - t0
    # the arm controller's algebra in its numpy form: one MuJoCo pass (M, C, EE pose and Jacobian), the rest
    # from J. The controller itself runs the compiled kernels of the same algebra (sim/kinematics_jit.py,
    # services/arm/law_jit.py, bit for bit this code's): `irmpc bench loop`'s arm_step_cpu_us times that
    control = np.empty(args.single_iters)
    base_pose, base_vel, qdd = np.zeros(3), np.zeros(3), np.zeros(n)
    for i in range(args.single_iters):
        q, qd = qs[i % 256], qds[i % 256]
        t0 = time.perf_counter()
        dyn.forward(q, qd, base_pose, base_vel)
        _, _, J_world = dyn.ee_kinematics()
        kin.differential(J_world.reshape(6, n), qd)
        dyn.torque_now(qdd)
        control[i] = time.perf_counter() - t0

    g = torch.Generator().manual_seed(0)
    result = {
        "robot": robot.name,
        "n_joints": n,
        "single_step_us": median_p99(times[100:] * 1e6, extra=("mean",)),
        "single_step_includes": "FK + J + Jdot*qd + H + grad H (numpy) + M + C (MuJoCo)",
        "control_path_us": median_p99(control[100:] * 1e6, extra=("mean",)),
        "control_path_includes": "M + C + EE pose + J (one MuJoCo pass) + Jdot*qd + H + grad H + M qdd + c, "
        "numpy (the controller's compiled step: bench loop's arm_step_cpu_us)",
        "torch_threads": torch.get_num_threads(),
    }
    eager = BatchKinematics(robot, dtype=torch.float32)
    rates = {f"eager_b{B}": _throughput(eager, B, args.batch_reps, g) for B in (10_000, 100_000)}
    if not args.no_compile:
        try:
            compiled = BatchKinematics(robot, dtype=torch.float32, compile=True)
            t0 = time.perf_counter()
            rates.update(
                {f"compiled_b{B}": _throughput(compiled, B, args.batch_reps, g) for B in (10_000, 100_000)}
            )
            result["compile_and_run_s"] = time.perf_counter() - t0
        except Exception as exc:  # compilation needs a C++ toolchain; report, don't fail the bench
            result["compile_error"] = f"{type(exc).__name__}: {exc}"[:300]
    best = {B: max(v for k, v in rates.items() if k.endswith(f"_b{B}")) for B in (10_000, 100_000)}
    result["batched_samples_per_s"] = {"b10000": best[10_000], "b100000": best[100_000], **rates}
    result["batched_includes"] = "FK + J + H, float32, CPU; best of eager and torch.compile"
    return result
