"""The fault matrix on real runs: SIGKILL one service mid-run, restart it, measure hold / resume / loss.

One run of the experiment runner per fault (`--scenario linear`, `--planner offset`: no IRM map needed),
every service its own process on the runner's loopback peer bus, lockstep. `--kill-after-s` seconds
(wall clock) after every process is ready, the service is SIGKILLed; `--restart-after-s` later it is
started again with the same argv (the recorder with a new `--out`; the killed recorder's file is mended
with `services.recorder.recover` and both files are read back). Measured with `services.faults` on the
recorded `sim/state` stream:

* `hold_ms` / `resume_ms`: sim time [ms] from the kill (the state the sim had published when the kill
  came) to the first state holding (`arm_holding` or `base_holding`) and the first one after it with both
  clear; `hold_wall_ms` / `resume_wall_ms`: the same in wall time (the states' `header.wall_time_ns`);
* `messages_lost`: gaps in the states' `header.seq` across the recording(s).

Torque delay: the runner's (1). A restarted service answers the tick it first sees; the lockstep sim takes
an answer to a later tick than the one it waits for as "that one is skipped" and goes on (counted as
`torque_skipped` / `base_cmd_skipped`), and it stops waiting for a service the moment its liveliness token
goes, so the arm is held by the sim's watchdog, not by a wait. Without the arm the sim runs fast, so
`--duration-s` must cover the dead time at that pace (the default does).

Not injected (listed with `skipped` and the reason): `router` (the runner's bus is peer to peer, no router)
and `sim` (see SIM_REASON).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from services.errors import ServicesError
from services.experiments.runner import PLANNERS, RunSettings, read_recordings, restart, run_experiment
from services.faults import Fault, StateSample, lost_in, measure
from services.procs import Proc

INJECTED: tuple[str, ...] = ("arm", "planner", "recorder")
SKIPPED: dict[str, str] = {
    "router": "the experiment runner's bus is peer to peer (the sim listens on loopback, the others "
    "connect to it): no router takes part in the run",
    "sim": "the sim holds the run (its physics state and the listening endpoint every peer connects to): "
    "a restarted sim starts the scenario over at tick 0 with a fresh robot, so the recording would hold "
    "two runs, not one run that recovered; measured by tests/deploy/test_faults.py on scripted streams",
}
ALL: tuple[str, ...] = (*INJECTED, *SKIPPED)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="linear")
    parser.add_argument("--planner", default="offset", choices=PLANNERS)
    parser.add_argument(
        "--duration-s", type=float, default=30.0, help="sim time of each run [s] (default 30)"
    )
    parser.add_argument(
        "--faults", default=",".join(ALL), help=f"services to kill, comma-separated (default {','.join(ALL)})"
    )
    parser.add_argument(
        "--kill-after-s", type=float, default=3.0, help="wall time after start-up to the kill [s] (default 3)"
    )
    parser.add_argument(
        "--restart-after-s", type=float, default=1.0, help="wall time from the kill to the restart [s]"
    )
    parser.add_argument(
        "--torque-delay-ticks",
        type=int,
        default=1,
        help="the sim's torque delay (default 1, the runner's)",
    )
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here (default: temporary)")


def _skipped(service: str) -> dict:
    return {
        "fault": Fault(service).name,
        "hold_ms": None,
        "resume_ms": None,
        "messages_lost": None,
        "skipped": True,
        "reason": SKIPPED[service],
    }


def run_fault(
    service: str,
    out_dir: Path,
    *,
    scenario: str = "linear",
    planner: str = "offset",
    duration_s: float = 8.0,
    kill_after_s: float = 3.0,
    restart_after_s: float = 1.0,
    torque_delay_ticks: int = 0,
) -> dict:
    """One run with `service` SIGKILLed and restarted; its entry of the bench's `faults` list."""
    if service in SKIPPED:
        return _skipped(service)
    if service not in INJECTED:
        raise ServicesError(f"unknown fault service {service!r}; valid: {', '.join(ALL)}")
    seen: dict = {}

    def during(procs: dict[str, Proc], cmds: dict[str, list[str]], out: Path) -> None:
        time.sleep(kill_after_s)
        if not procs["sim"].running():
            raise ServicesError(f"the sim ended before the kill: make --duration-s longer than {duration_s}")
        victim = procs[service]
        seen["kill_wall_ns"] = time.time_ns()
        victim.popen.kill()  # SIGKILL
        seen["killed_exit_code"] = victim.popen.wait(timeout=10)
        time.sleep(restart_after_s)
        restart(procs, cmds, service, out)
        seen["restart_ready_wall_ms"] = round((time.time_ns() - seen["kill_wall_ns"]) / 1e6, 1)

    result = run_experiment(
        scenario,
        planner,
        out_dir,
        RunSettings(duration_s=duration_s, torque_delay_ticks=torque_delay_ticks),
        during=during,
    )
    rec, _ = read_recordings(result.recordings, "robot0")
    states = rec.get("sim/state")
    t_kill = seen["kill_wall_ns"]
    by_sim = [StateSample(s.header.sim_time_ns, s.header.seq, s.arm_holding, s.base_holding) for s in states]
    by_wall = [
        StateSample(s.header.wall_time_ns, s.header.seq, s.arm_holding, s.base_holding) for s in states
    ]
    before = [s for s in states if s.header.wall_time_ns <= t_kill]
    kill_sim_ns = before[-1].header.sim_time_ns if before else 0
    fault = Fault(service, at_s=kill_sim_ns * 1e-9)
    sim_r = measure(fault, by_sim, kill_sim_ns)
    wall_r = measure(fault, by_wall, t_kill)
    figures = result.figures
    return {
        **sim_r.as_json(),
        "messages_lost": lost_in(by_sim),
        "hold_wall_ms": wall_r.hold_ms,
        "resume_wall_ms": wall_r.resume_ms,
        "kill_sim_s": round(kill_sim_ns * 1e-9, 3),
        "restart_ready_wall_ms": seen["restart_ready_wall_ms"],
        "killed_exit_code": seen["killed_exit_code"],
        "exit_codes": result.exit_codes,
        "completed": figures.completed,
        "ticks": figures.ticks,
        "states_recorded": len(states),
        "holding_states": sum(1 for s in by_sim if s.holding),
        "lockstep_timeouts": result.sim_summary.get("counters", {}).get("lockstep_timeouts"),
        "recordings": [p.name for p in result.recordings],
        "wall_s": round(result.wall_s, 2),
    }


def run(args: argparse.Namespace) -> dict:
    services = [s.strip() for s in args.faults.split(",") if s.strip()]
    unknown = [s for s in services if s not in ALL]
    if unknown:
        raise ServicesError(f"unknown fault services {unknown}; valid: {', '.join(ALL)}")
    faults = []
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        for service in services:
            faults.append(
                run_fault(
                    service,
                    root / service,
                    scenario=args.scenario,
                    planner=args.planner,
                    duration_s=args.duration_s,
                    kill_after_s=args.kill_after_s,
                    restart_after_s=args.restart_after_s,
                    torque_delay_ticks=args.torque_delay_ticks,
                )
            )
    return {
        "scenario": args.scenario,
        "planner": args.planner,
        "duration_s": args.duration_s,
        "kill_after_s": args.kill_after_s,
        "restart_after_s": args.restart_after_s,
        "torque_delay_ticks": args.torque_delay_ticks,
        "time_base": "hold_ms / resume_ms: sim time from the kill; *_wall_ms: wall time from the kill",
        "faults": faults,
    }
