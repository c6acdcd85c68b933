"""The fault matrix on real runs: SIGKILL one service mid-run, restart it, measure hold / resume / loss.

One run of the experiment runner per fault (`--scenario linear`, `--planner offset`: no IRM map needed),
every service its own process, of the robot `--robot NAME|FILE` names (default the Panda on the Scout;
reported as `robot`; the offset planner is a unicycle's law, so an omni base runs `--planner fixed`). `--kill-after-s` seconds (wall clock) after every process is ready, the
service is SIGKILLed; `--restart-after-s` later it is started again with the same argv (the recorder
writes the run's next segment, `run.1.mcap`; the killed recorder's file is mended with `services.recorder.core.recover` and both files
are read back, a message both hold kept once: `duplicates_dropped`). Measured with `services.faults` on
the recorded `sim/state` stream:

* `hold_ms` / `resume_ms`: sim time [ms] from the kill (the state the sim had published when the kill
  came) to the first state holding (`arm_holding` or `base_holding`) and the first one after it with both
  clear; `hold_wall_ms` / `resume_wall_ms`: the same in wall time (the states' `header.wall_time_ns`);
  in realtime runs tracking has resumed once clear for REALTIME_SETTLE_MS (`settle_ms`; a loaded machine
  misses a torque deadline now and then, `holds_after_kill` counts every holding stretch);
* `messages_lost`: states the sim published (its summary's `published`) that no recording holds, each
  state counted once (the gaps, and a tail lost after the last state recorded); `seq_gaps`: the
  `header.seq` numbers between the first and the last recorded state that no segment holds (so
  `messages_lost` = `seq_gaps` + the lost tail; both 0 when the recording is whole); `out_of_order`:
  steps back in `header.seq` in the merged sim-time order (a sim resumed from its checkpoint);
* `ee_pos_rms_m` / `ee_pos_max_m` / `success`: the whole run's EE error and success, as `irmpc run`
  reports them (services/experiments/metrics.py), and `skipped_samples`;
* `recorder`: the recorders' last counters, summed: `from_history` (samples fetched from publishers'
  caches), `missed` (header.seq numbers a recorder's own segment lacks between its first and last of a
  key: services.recorder.core.SeqCoverage; a segment's gap that another segment fills still counts
  there, `seq_gaps` is the run's);
* `timeline`: what happened when, in wall ms from the kill (and sim ms where a state says it): the
  kill, the restart, the restarted service ready, the robot holding, tracking resumed.

Injected (`INJECTED`):

* `arm`, `planner`: on the runner's peer bus, lockstep (`--clock`, `--bus` change that). Torque delay:
  the runner's (1). The lockstep sim does not step without its arm (the sim's `--arm-outage wait`):
  while the arm is down sim time stands still (`stood_wall_ms`: the longest wall-clock gap between two
  recorded states after the kill), and when its token is back the sim sends the restarted arm the
  states it owes answers to (`states_resent`), so nothing holds (`hold_ms` None) and the run's EE error
  is that of an unmolested run. The arm's watchdog hold is the realtime clock's (the `router` row). A
  restarted planner answers the tick it first sees; the lockstep sim takes an answer to a later tick
  than the one it waits for as "that one is skipped" and goes on (`base_cmd_skipped`); the task pauses
  while the planner is down (services/arm/core.TaskClock).
* `recorder`: publishers keep their last seconds (`--history-s`, default 10 s; services/bus/pubsub.py)
  and the restarted recorder fetches them (Zenoh advanced pub/sub, and one sweep of every cache 1 s
  later for what Zenoh's history missed: a peer it had not discovered yet, replies dropped from a full
  queue; see services/recorder/service.py), so the recording loses what neither
  the killed file nor the caches hold: nothing, when the restart takes less than the cache (measured:
  0 lost; 2147, the ~2 s it was down, with plain pub/sub). The robot never holds. Behind the TLS + ACL
  router of services/deploy the caches' `@adv` keys need rules of their own; without them the restarted
  recorder gets live samples only.
* `router` (`ROUTED`): always on the routed bus (`RunSettings.bus = "router"`: every service a client of
  an `irmpc service router` process) and, unless `--clock` says otherwise, the realtime clock. The
  router's death takes every liveliness token with it, so the sim waits for nobody: the arm holds on
  its 5 ms watchdog and the base on its 100 ms one; the restarted router is back in 1-2 s, the clients
  reconnect by themselves, the sim waits for them again and tracking resumes; the states published in
  between are fetched from the sim's cache (gap recovery; measured: hold 5-7 ms, resume 1.0-1.7 s after
  the kill with `--restart-after-s` 0.5-1, 0 lost). In lockstep (`--clock lockstep`) the sim does not
  step without the arm's token (the router took it) and sends the arm the states it owes when it is back
  (measured: EE RMS 0.0024 mm, success, 0 lost); realtime stays the default, as the watchdogs' test.

* `irm`, `mpc` (`IRM_PLANNED`): on an `irm-grid` run (`--map`; skipped, with the reason, without a
  map). A killed irm service: the MPC's fallback chain answers (its last answer, then its in-process
  grid: `MpcPlan.fallback`), the base does not stop. A killed mpc: the base stops on its 100 ms
  watchdog and the task pauses (the arm's reference time stops when the MPC's token goes:
  services/arm/core.TaskClock; the arm holds its pose); the restarted MPC plans again from the tick it
  first sees and the task resumes from where it stood, so the run's EE error stays that of an
  unmolested run. A killed `planner` (the `offset` planner's service) pauses the task the same way.
* `sim`: the run's sim checkpoints every 100 ticks (`RunSettings.sim_checkpoint`: the sim service
  `--checkpoint <out>/sim.ckpt.npz --resume`); the restarted sim continues from its last checkpoint with
  the same ticks and seq numbers, and the peers (which connect to the sim's endpoint) reconnect. While
  it is down there is no robot to hold and sim time stands still, so `hold_ms` is None; the ticks since
  the checkpoint are simulated, published and recorded twice (`duplicates_dropped` does not count
  them: their wall times differ), `messages_lost` counts seq gaps.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from services.bench import add_robot_argument, bench_robot, bench_scenario
from services.errors import ServicesError
from services.experiments.runner import (
    BUSES,
    CLOCKS,
    PLANNERS,
    RunSettings,
    check_base_kind,
    load_run_robot,
    read_recordings,
    restart,
    robot_arg,
    run_experiment,
)
from services.faults import Fault, StateSample, hold_stretches, measure
from services.procs import Proc

INJECTED: tuple[str, ...] = ("arm", "planner", "recorder", "router", "sim", "irm", "mpc")
IRM_PLANNED: tuple[str, ...] = ("irm", "mpc")
"""Faults of services only an IRM-guided run has: run with the `irm-grid` planner on `--map`."""
ROUTED: tuple[str, ...] = ("router",)
"""Faults that always run on the routed bus (every service a client of a router process)."""
SKIPPED: dict[str, str] = {}
ALL: tuple[str, ...] = (*INJECTED, *SKIPPED)
REALTIME_SETTLE_MS = 20.0
"""Realtime runs: tracking has resumed at a clear state that stays clear this long [ms]."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="linear")
    add_robot_argument(parser)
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
    parser.add_argument(
        "--bus",
        choices=BUSES,
        default="peer",
        help="the runs' bus: peer to peer (default) or clients of a router (the router fault always is)",
    )
    parser.add_argument(
        "--clock",
        choices=CLOCKS,
        default=None,
        help="the sim's clock (default: lockstep, realtime for the router fault)",
    )
    parser.add_argument(
        "--map",
        type=Path,
        default=None,
        help="voxel IRM of the irm and mpc faults' irm-grid runs (default: the robot's, "
        "irm_model.grid.default_map_path)",
    )
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here (default: temporary)")


def _recorder_counters(statuses: list) -> dict[str, int]:
    """The last counters each recorder process reported (its final status), summed over them:
    `recorded`, `from_history` (fetched from publishers' caches), `missed` (seq numbers missing from
    its own segment), `zenoh_missed` (found missing by Zenoh and not fetched again), `rejected`. A killed recorder's last status is up to 1 s old."""
    by_process: list[dict[str, int]] = []  # a restarted recorder's status seq counts from 0 again
    prev_seq = None
    for st in statuses:
        if prev_seq is None or st.header.seq <= prev_seq:
            by_process.append({})
        by_process[-1] = dict(st.counters)
        prev_seq = st.header.seq
    out: dict[str, int] = {}
    for c in by_process:
        for k in ("recorded", "from_history", "missed", "zenoh_missed", "rejected"):
            out[k] = out.get(k, 0) + int(c.get(k, 0))
    out["processes"] = len(by_process)
    return out


def _skipped(service: str, reason: str | None = None) -> dict:
    return {
        "fault": Fault(service).name,
        "hold_ms": None,
        "resume_ms": None,
        "messages_lost": None,
        "skipped": True,
        "reason": reason or SKIPPED[service],
    }


def _stood_wall_ms(states: list, t_kill_ns: int) -> float | None:
    """The longest wall-clock gap [ms] between two states in sim-time order, from the last state
    recorded before the kill on: how long the sim stood (lockstep, waiting for a service) or a stream
    stalled. The last one before the kill counts: a sim that stands from the very state it published
    just before the kill stands in the gap that begins there."""
    walls = [int(s.header.wall_time_ns) for s in sorted(states, key=lambda s: s.header.sim_time_ns)]
    first = max((i for i, w in enumerate(walls) if w < t_kill_ns), default=0)
    walls = walls[first:]
    gaps = [b - a for a, b in zip(walls, walls[1:], strict=False)]
    return round(max(gaps) / 1e6, 1) if gaps else None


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
    bus: str = "peer",
    clock: str | None = None,
    irm_map: Path | None = None,
    robot: str | None = None,
) -> dict:
    """One run with `service` SIGKILLed and restarted; its entry of the bench's `faults` list.
    `clock` None: lockstep, realtime for a ROUTED fault (see the module docstring). `robot`: a --robot
    value (None: the Panda on the Scout)."""
    if service in ROUTED:
        bus = "router"
    if clock is None:
        clock = "realtime" if service in ROUTED else "lockstep"
    if service in SKIPPED:
        return _skipped(service)
    if service in IRM_PLANNED:
        from irm_model.grid import default_map_path

        irm_map = Path(irm_map or default_map_path(None if robot is None else load_run_robot(robot)))
        if not irm_map.exists():
            build = "irmpc irm build" + ("" if robot is None else f" --robot {robot}")
            return _skipped(service, f"no voxel map at {irm_map} for the irm-grid run: `{build}`")
        planner = "irm-grid"
    if service not in INJECTED:
        raise ServicesError(f"unknown fault service {service!r}; valid: {', '.join(ALL)}")
    seen: dict = {}

    def during(procs: dict[str, Proc], cmds: dict[str, list[str]], out: Path) -> None:
        time.sleep(kill_after_s)
        if not procs["sim"].running():
            raise ServicesError(f"the sim ended before the kill: make --duration-s longer than {duration_s}")
        victim = procs[service]
        seen["pid"] = victim.popen.pid
        seen["kill_wall_ns"] = time.time_ns()
        victim.popen.kill()  # SIGKILL
        seen["killed_exit_code"] = victim.popen.wait(timeout=10)
        time.sleep(restart_after_s)
        seen["restart_wall_ms"] = round((time.time_ns() - seen["kill_wall_ns"]) / 1e6, 1)
        restart(procs, cmds, service, out)
        seen["restart_ready_wall_ms"] = round((time.time_ns() - seen["kill_wall_ns"]) / 1e6, 1)

    result = run_experiment(
        scenario,
        planner,
        out_dir,
        RunSettings(
            duration_s=duration_s,
            torque_delay_ticks=torque_delay_ticks,
            bus=bus,
            clock=clock,
            sim_checkpoint=service == "sim",
            recorder_history=True,
            irm_map=irm_map if service in IRM_PLANNED else None,
            robot=robot_arg(robot),
        ),
        during=during,
    )
    rec, _ = read_recordings(result.recordings, "robot0")
    recorder_counters = _recorder_counters(rec.get("recorder/status"))
    states = rec.get("sim/state")
    t_kill = seen["kill_wall_ns"]
    by_sim = [StateSample(s.header.sim_time_ns, s.header.seq, s.arm_holding, s.base_holding) for s in states]
    by_wall = [
        StateSample(s.header.wall_time_ns, s.header.seq, s.arm_holding, s.base_holding) for s in states
    ]
    before = [s for s in states if s.header.wall_time_ns <= t_kill]
    kill_sim_ns = before[-1].header.sim_time_ns if before else 0
    fault = Fault(service, at_s=kill_sim_ns * 1e-9)
    # realtime on a loaded machine holds the arm for a tick now and then: resumed = clear for a while
    settle_ms = REALTIME_SETTLE_MS if clock == "realtime" else 0.0
    sim_r = measure(fault, by_sim, kill_sim_ns, settle_ms=settle_ms)
    wall_r = measure(fault, by_wall, t_kill, settle_ms=settle_ms)
    holds_after_kill = len(hold_stretches([x for x in by_sim if x.wall_ns >= kill_sim_ns]))
    figures = result.figures
    counters = result.sim_summary.get("counters", {})
    published = counters.get("published")
    unique_seqs = sorted({x.seq for x in by_sim})
    # seq numbers never recorded between the first and the last recorded state (in any order)
    gaps = unique_seqs[-1] - unique_seqs[0] + 1 - len(unique_seqs) if unique_seqs else 0
    # what the sim published and no recording holds (one sim: one seq per state): the gaps,
    # and a tail lost after the last state recorded; without the sim's count, the gaps
    lost = int(published) - len({x.seq for x in by_sim}) if published is not None else gaps
    out_of_order = sum(1 for a, b in zip(by_sim, by_sim[1:], strict=False) if b.seq <= a.seq)
    held = next((x for x in by_sim if x.wall_ns >= kill_sim_ns and x.holding), None)
    timeline = [
        {"wall_ms": 0.0, "sim_ms": 0.0, "event": f"SIGKILL {service} (pid {seen['pid']})"},
        {"wall_ms": seen["restart_wall_ms"], "event": f"{service} started again"},
        {"wall_ms": seen["restart_ready_wall_ms"], "event": f"{service} ready"},
    ]
    if sim_r.hold_ms is not None and held is not None:
        what = " and ".join(n for n, on in (("arm", held.arm_holding), ("base", held.base_holding)) if on)
        timeline.append({"wall_ms": wall_r.hold_ms, "sim_ms": sim_r.hold_ms, "event": f"{what} holding"})
    if sim_r.resume_ms is not None:
        timeline.append({"wall_ms": wall_r.resume_ms, "sim_ms": sim_r.resume_ms, "event": "tracking resumed"})
    timeline.sort(key=lambda e: e["wall_ms"] if e["wall_ms"] is not None else float("inf"))
    return {
        **sim_r.as_json(),
        "messages_lost": lost,
        "seq_gaps": gaps,
        "out_of_order": out_of_order,
        "states_published": published,
        "planner": planner,
        "bus": bus,
        "clock": clock,
        "duplicates_dropped": result.duplicates,
        "recorder": recorder_counters,
        "settle_ms": settle_ms,
        "holds_after_kill": holds_after_kill,
        "hold_wall_ms": wall_r.hold_ms,
        "resume_wall_ms": wall_r.resume_ms,
        "kill_sim_s": round(kill_sim_ns * 1e-9, 3),
        "restart_ready_wall_ms": seen["restart_ready_wall_ms"],
        "killed_exit_code": seen["killed_exit_code"],
        "exit_codes": result.exit_codes,
        "completed": figures.completed,
        # the whole run's EE error against the task's reference, and its success (metrics.py)
        "ee_pos_rms_m": figures.ee_pos_rms_m,
        "ee_pos_max_m": figures.ee_pos_max_m,
        "success": figures.success,
        "skipped_samples": figures.skipped_samples,
        "ticks": figures.ticks,
        "states_recorded": len(states),
        "holding_states": sum(1 for s in by_sim if s.holding),
        "lockstep_timeouts": counters.get("lockstep_timeouts"),
        "sim_arm_hold_events": counters.get("arm_hold_events"),
        "sim_base_hold_events": counters.get("base_hold_events"),
        "states_resent": counters.get("states_resent"),
        "stood_wall_ms": _stood_wall_ms(states, t_kill),
        "recordings": [p.name for p in result.recordings],
        "wall_s": round(result.wall_s, 2),
        "timeline": timeline,
    }


def run(args: argparse.Namespace) -> dict:
    services = [s.strip() for s in args.faults.split(",") if s.strip()]
    unknown = [s for s in services if s not in ALL]
    if unknown:
        raise ServicesError(f"unknown fault services {unknown}; valid: {', '.join(ALL)}")
    # a bad robot, a scenario without its start, or a planner its base cannot run: refused before any run
    robot = bench_robot(args)
    bench_scenario(args.scenario, robot)
    if any(s not in IRM_PLANNED for s in services):
        check_base_kind(robot, args.planner)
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
                    bus=args.bus,
                    clock=args.clock,
                    irm_map=args.map,
                    robot=args.robot,
                )
            )
    return {
        "scenario": args.scenario,
        "planner": args.planner,
        "robot": robot.name,
        "duration_s": args.duration_s,
        "kill_after_s": args.kill_after_s,
        "restart_after_s": args.restart_after_s,
        "torque_delay_ticks": args.torque_delay_ticks,
        "bus": args.bus,
        "clock": args.clock or "lockstep; router: realtime",
        "time_base": "hold_ms / resume_ms: sim time from the kill; *_wall_ms: wall time from the kill",
        "faults": faults,
    }
