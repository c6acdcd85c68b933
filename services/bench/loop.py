"""The 1 kHz loop: lockstep ticks/s of sim + arm over Zenoh, the arm core's step time, realtime misses.

Three measurements:

* `lockstep_ticks_per_s`: `irmpc service sim --clock lockstep` and `irmpc service arm` as two processes on
  a peer bus (the sim listens on a free loopback port, multicast off), `--ticks` ticks of the linear
  scenario; the sim's own count over its wall time (target >= 1500/s, 1.5x real time at 1 kHz).
  `lockstep_ticks_per_s_torque_delay_1`: the same with `--torque-delay-ticks 1` (tick k's torque applied at
  k + 1, so arm and sim overlap), the mode the experiments run in.
* `arm_step_us`: `ArmController.step` in this process, over the states of a pure-core run (median, p99;
  target p99 < 300 us), wall clock; `arm_step_cpu_us` the same in thread CPU time (without preemption).
* `realtime_deadline_misses_per_10s`: the same two processes with `--clock realtime` for
  `--realtime-s` seconds of wall time, scaled to 10 s.

The machine's load is reported next to the figures (other work on the cores skews every one of them).
`--robot NAME|FILE` runs that robot (both processes get the flag; default the Panda on the Scout, whose
processes' argv stay as they were), reported as `robot`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from services.arm.closed_loop import run_closed_loop
from services.bench import add_robot_argument, bench_robot, bench_scenario
from services.experiments.runner import robot_arg
from services.stats import median_p99

ROOT = Path(__file__).resolve().parents[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ticks", type=int, default=5000, help="lockstep ticks to time (default 5000)")
    parser.add_argument("--realtime-s", type=float, default=5.0, help="realtime run length [s] (default 5)")
    parser.add_argument("--step-ticks", type=int, default=3000, help="arm core steps to time (default 3000)")
    parser.add_argument("--scenario", default="linear")
    add_robot_argument(parser)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "service", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )


def _wait_ready(proc: subprocess.Popen, name: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        if f"irmpc {name}: ready" in line:
            return
    raise RuntimeError(f"bench loop: {name} did not start (exit code {proc.poll()})")


def _run_pair(
    scenario: str, clock: str, duration_s: float, torque_delay_ticks: int = 0, robot: str | None = None
) -> dict:
    """Start sim + arm (of `robot`, a --robot value; None: the default) on a fresh peer bus; the sim's JSON
    summary."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    namespace = f"bench{os.getpid()}{clock}"
    common = ["--namespace", namespace, "--mode", "peer", *([] if robot is None else ["--robot", robot])]
    sim = _spawn(
        ["sim", *common, "--listen", endpoint, "--scenario", scenario, "--clock", clock]
        + ["--duration-s", f"{duration_s}", "--wait-for", "arm"]
        + (["--torque-delay-ticks", str(torque_delay_ticks)] if clock == "lockstep" else [])
    )
    arm = None
    try:
        _wait_ready(sim, "sim")
        arm = _spawn(["arm", *common, "--connect", endpoint, "--scenario", scenario])
        _wait_ready(arm, "arm")
        out, _ = sim.communicate(timeout=600)
        for line in reversed(out.splitlines()):
            if line.startswith("{"):
                return json.loads(line)
        raise RuntimeError(f"bench loop: the sim printed no summary (exit code {sim.returncode})")
    finally:
        for p in (arm, sim):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


def run(args: argparse.Namespace) -> dict:
    robot = bench_robot(args)
    sc = bench_scenario(args.scenario, robot)
    spec = robot_arg(args.robot)  # a robot file's path made absolute: the processes start in the repo root
    load0 = os.getloadavg()[0]
    pure = run_closed_loop(sc, duration_s=args.step_ticks / 1000.0, robot=robot)
    step = pure.step_us[100:]  # the first calls warm caches up
    cpu = pure.step_cpu_us[100:]
    lock = _run_pair(args.scenario, "lockstep", args.ticks / 1000.0, robot=spec)
    # the same with the one-tick torque delay (the arm computes while the sim steps): what the runs use
    lock1 = _run_pair(args.scenario, "lockstep", args.ticks / 1000.0, torque_delay_ticks=1, robot=spec)
    rt = _run_pair(args.scenario, "realtime", args.realtime_s, robot=spec)
    rt_ticks = rt["ticks"]
    return {
        "lockstep_ticks_per_s": round(lock["ticks_per_s"], 1),
        "lockstep_ticks_per_s_torque_delay_1": round(lock1["ticks_per_s"], 1),
        "lockstep_ticks": lock["ticks"],
        "lockstep_timeouts": lock["counters"]["lockstep_timeouts"],
        "arm_step_us": {**median_p99(step, digits=1), "samples": int(step.size)},
        # thread CPU time: the step without the preemption a loaded machine adds
        "arm_step_cpu_us": median_p99(cpu, digits=1),
        "realtime_deadline_misses_per_10s": round(rt["deadline_misses_per_10s"], 2),
        "realtime": {
            "wall_s": round(rt["wall_s"], 3),
            "ticks": rt_ticks,
            "deadline_misses": rt["counters"]["deadline_misses"],
            "resyncs": rt["counters"]["resyncs"],
            "torque_received": rt["counters"]["torque_received"],
            "arm_hold_ticks": rt["counters"]["arm_hold_ticks"],
        },
        "targets": {"lockstep_ticks_per_s": 1500, "arm_step_us.p99": 300},
        "machine": {
            "cpus": os.cpu_count(),
            "loadavg_1min_before": round(load0, 2),
            "loadavg_1min_after": round(os.getloadavg()[0], 2),
        },
        "scenario": sc.name,
        "robot": robot.name,
    }
