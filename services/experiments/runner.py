"""One experiment: a scenario and a planner, every service its own process on a loopback Zenoh bus.

`run_experiment` starts the sim (which listens), the recorder, the planner's services and the arm (which
connect to it as peers, multicast off), waits for the sim to finish the scenario in lockstep, stops the
rest (SIGINT: the recorder closes its file), reads the recording back and computes the figures
(services/experiments/metrics.py). Each process's output goes to `<out>/logs/<name>.log`.

Faults: `run_experiment(..., during=f)` calls `f(procs, cmds, out_dir)` once every process is ready and
before the runner waits for the sim; `f` may kill services and start them again (`restart`: the same argv,
a recorder writes the run's next segment, `run.<n>.mcap`: services.recorder.core.segments_of), putting the new `Proc` into `procs` so that the runner stops it at the end.
The runner reads back every segment of the run (one a killed recorder left without a footer is mended
first with `services.recorder.core.recover`, into `<name>.recovered.mcap`), in segment order;
a message in more than one of them (a restarted recorder fetches what its publishers cached, which
overlaps what the killed one wrote) is kept once and counted in `RunResult.duplicates`.

Buses (`RunSettings.bus`, `BUSES`): `peer` (the default, above) or `router`: a router process
(`irmpc service router`) listens on the loopback endpoint and every service is a Zenoh client of it
(`connect/timeout_ms: -1`, so a client started while the router is down waits for it instead of failing;
clients reconnect by themselves after a router restart, retrying after 0.25, 0.5, 1, 2, 2... s). The
router is started first and stopped last.

Planners (`PLANNERS`):
* `irm-grid` / `irm-learned`: the IRM service (voxel grid / network backend) and the MPC service;
* `wholebody`: the whole-body kinematic MPC baseline (the planner service), its joint plan tracked by the
  arm in the null space (`--nullspace posture`);
* `offset`: the base follows the EE at a fixed offset; `fixed`: the base does not move.
Every planner drives the base through the same sim (`--base-source mpc`), the same limits and the same
arm controller, so differences come from the planning alone.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TextIO

from services.bus.sessions import SESSION_FILE, announce
from services.errors import ServicesError
from services.experiments.metrics import RunFigures, TimeSeries, compute_figures
from services.mpc.config import estimate_overrides
from services.procs import Proc, free_port, loopback
from services.recorder.core import segments_of
from services.replay import Recording, read_segments
from sim.errors import SimError
from sim.fidelity import for_robot, load_profile
from sim.robot import Robot, load_robot
from sim.scenario import load_scenario

PLANNERS: tuple[str, ...] = ("irm-grid", "irm-learned", "wholebody", "offset", "fixed")
BUSES: tuple[str, ...] = ("peer", "router")
CLOCKS: tuple[str, ...] = ("lockstep", "realtime")
LOCKSTEP_STALL_S = 120.0
"""Lockstep: a live service silent this long [s] fails the run (the sim's --tick-timeout-ms, the planners'
--lockstep-stall-s); shorter waits never step on without it."""
SCENARIOS: tuple[str, ...] = ("linear", "spray", "inspection")
UNICYCLE_KINDS: tuple[str, ...] = ("skid_steer", "diff_drive")
UNICYCLE_PLANNERS: tuple[str, ...] = ("offset",)
"""Planners that are a unicycle's law (services/planner/simple.py): refused on another base kind. The MPC
(irm-grid, irm-learned) and the whole-body baseline plan every base kind (services/planning/dynamics.py)."""
SERVICE_MODULE = "services.registry"
SIM_CHECKPOINT = "sim.ckpt.npz"
REPLAY_FILE = "run.rrd"  # the replay of run.mcap: removed when a run starts, written from the new one
READY = "irmpc {name}: ready"


@dataclass
class RunSettings:
    """What one run needs besides scenario and planner."""

    seed: int = 0
    duration_s: float | None = None  # None: the scenario's own
    mpc_period_ticks: int = 50  # 20 Hz MPC at 1 kHz physics
    torque_delay_ticks: int = 1  # the arm's torque for tick k applies at k + 1 (see services/sim/service.py)
    # the base command of MPC tick k applies at k + this many MPC periods (the sim's and planners' flag)
    base_cmd_delay_periods: int = 1
    irm_map: Path | None = None  # the voxel map (irm-* planners, and the MPC's in-process fallback)
    irm_weights: Path | None = None  # the network (irm-learned)
    start_timeout_s: float = 300.0  # a loaded machine starts six Python processes (torch, MuJoCo) slowly
    namespace: str = "robot0"  # the bus namespace, the `<robot>` chunk of every key (--namespace)
    bus: str = "peer"  # one of BUSES: peer to peer (the sim listens), or clients of a router process
    clock: str = "lockstep"  # the sim's: lockstep (repeatable) or realtime (1 kHz wall clock)
    # the sim checkpoints every 100 ticks to <out>/sim.ckpt.npz and a restarted one resumes from it
    sim_checkpoint: bool = False
    recorder_history: bool = False  # the recorder fetches publishers' caches (recorder --history)
    # the sim's fidelity profile (sim/fidelity.py: ideal, realistic or a .toml file) and the components of
    # it switched off (the ablation); metrics.json and the recording name the profile
    fidelity: str = "ideal"
    fidelity_off: tuple[str, ...] = ()
    # the robot (--robot NAME|FILE: sim.robot.load_robot); None: the Panda on the Scout, whose runs' argv
    # stay what they were (no --robot flag)
    robot: str | None = None

    def __post_init__(self) -> None:
        try:
            load_profile(self.fidelity, tuple(self.fidelity_off))  # a bad profile fails before anything runs
        except SimError as exc:
            raise ServicesError(str(exc)) from None


@dataclass
class RunResult:
    """A finished run: where its files are and its figures."""

    out_dir: Path
    recording: Path
    figures: RunFigures
    series: TimeSeries
    sim_summary: dict = field(default_factory=dict)
    wall_s: float = 0.0
    recordings: list[Path] = field(default_factory=list)  # every file read back (mended ones as mended)
    exit_codes: dict[str, int] = field(default_factory=dict)  # of the processes running at the end
    duplicates: int = 0  # messages found in more than one recording, kept once

    def write(self) -> None:
        (self.out_dir / "metrics.json").write_text(json.dumps(self.figures.as_dict(), indent=2) + "\n")
        (self.out_dir / "series.json").write_text(json.dumps(self.series.__dict__) + "\n")
        (self.out_dir / "sim_summary.json").write_text(json.dumps(self.sim_summary, indent=2) + "\n")


def _check(scenario: str, planner: str, bus: str = "peer", clock: str = "lockstep") -> None:
    if bus not in BUSES:
        raise ServicesError(f"unknown bus {bus!r}; valid: {', '.join(BUSES)}")
    if clock not in CLOCKS:
        raise ServicesError(f"unknown clock {clock!r}; valid: {', '.join(CLOCKS)}")
    if planner not in PLANNERS:
        raise ServicesError(f"unknown planner {planner!r}; valid: {', '.join(PLANNERS)}")
    if scenario not in SCENARIOS and not Path(scenario).is_file():
        raise ServicesError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)} or a .toml file")


def mpc_overrides(settings: RunSettings) -> list[str]:
    """The MPC's settings a run's fidelity profile implies (`--set` items): what its base estimate has not
    calibrated (services.mpc.config.estimate_overrides; none under `ideal`, whose estimate is exact, nor on
    a robot the profile's localization is off for: sim.fidelity.for_robot)."""
    profile = load_profile(settings.fidelity, tuple(settings.fidelity_off))
    if profile.localization.enabled:  # as the sim applies it to the robot (off on an omni base)
        profile, _ = for_robot(profile, load_run_robot(settings.robot))
    return estimate_overrides(profile.localization)


def service_commands(
    scenario: str, planner: str, settings: RunSettings, endpoint: str, recording: Path
) -> dict:
    """The argv (after `python -m`) of every process of the run, by name, in start order."""
    svc = [SERVICE_MODULE]
    cmds: dict[str, list[str]] = {}
    if settings.bus == "router":
        cmds["router"] = [*svc, "router", "--listen", endpoint, "--namespace", settings.namespace]
        client = ["--mode", "client", "--connect", endpoint, "--namespace", settings.namespace]
        # wait for a router that is down instead of failing; after a restart, reconnect within ~2 s
        # (the retry schedule of deploy's client configs, services/deploy/zenoh_config.client_config)
        client += ["--cfg", "connect/timeout_ms:-1"]
        client += ["--cfg", "connect/retry:{period_init_ms:250,period_max_ms:2000,period_increase_factor:2}"]
        listen = peer = client
    else:
        listen = ["--mode", "peer", "--listen", endpoint, "--namespace", settings.namespace]
        peer = ["--mode", "peer", "--connect", endpoint, "--namespace", settings.namespace]
    period = ["--mpc-period-ticks", str(settings.mpc_period_ticks)]
    # every service that touches the robot loads the same one (the recorder and the router do not)
    robot = [] if settings.robot is None else ["--robot", settings.robot]
    base_planner = "mpc" if planner.startswith("irm-") else "planner"
    sim = [*svc, "sim", *listen, *robot, "--scenario", scenario, "--clock", settings.clock]
    sim += ["--seed", str(settings.seed)]
    sim += ["--base-source", "mpc", "--base-service", base_planner, *period]
    sim += ["--torque-delay-ticks", str(settings.torque_delay_ticks)]
    # the services' default (1) is left implicit: the argv of a default run stays what it was
    delay = (
        []
        if settings.base_cmd_delay_periods == 1
        else ["--base-cmd-delay-periods", str(settings.base_cmd_delay_periods)]
    )
    sim += delay
    sim += ["--fidelity", settings.fidelity]
    if settings.fidelity_off:
        sim += ["--fidelity-off", ",".join(settings.fidelity_off)]
    sim += ["--wait-for", f"arm,recorder,{base_planner}"]
    # lockstep: a live service is waited for as long as it is alive (a dead one not at all), and one silent
    # for LOCKSTEP_STALL_S fails the run: load never changes a lockstep run, a hung service ends it loudly
    stall = ["--lockstep-stall-s", str(LOCKSTEP_STALL_S)] if settings.clock == "lockstep" else []
    sim += ["--start-timeout-s", str(settings.start_timeout_s)]
    sim += ["--tick-timeout-ms", str(int(LOCKSTEP_STALL_S * 1000))]
    if settings.duration_s is not None:
        sim += ["--duration-s", str(settings.duration_s)]
    if settings.sim_checkpoint:
        sim += ["--checkpoint", str(recording.with_name(SIM_CHECKPOINT)), "--resume"]
    cmds["sim"] = sim
    cmds["recorder"] = [*svc, "recorder", *peer, *robot, "--out", str(recording)]
    if settings.recorder_history:
        cmds["recorder"].append("--history")
    arm = [*svc, "arm", *peer, *robot, "--scenario", scenario, *period]
    # the task pauses while its base planner is down (and the IRM, when the MPC has no map to fall
    # back on); a run without a fault never pauses (services/arm/core.TaskClock)
    if planner.startswith("irm-") and not settings.irm_map:
        arm += ["--task-needs", f"{base_planner},irm"]  # the arm's default: the base planner alone
    if planner == "wholebody":
        arm += ["--nullspace", "posture"]
    if settings.fidelity != "ideal":  # the profile's [arm_compensation] (an ideal run's argv as it was)
        arm += ["--fidelity", settings.fidelity]
    # the arm before the planners: they then know it is alive (and wait for its EE horizon) from tick 0
    cmds["arm"] = arm
    map_args = ["--map", str(settings.irm_map)] if settings.irm_map else []
    if planner.startswith("irm-"):
        backend = planner.removeprefix("irm-")
        # no latency budget in lockstep: a wall-clock fallback would make its runs differ under load
        budget_ms = "0" if settings.clock == "lockstep" else "1000"
        irm = [*svc, "irm", *peer, *robot, "--backend", backend, *map_args, "--latency-budget-ms", budget_ms]
        if settings.irm_weights:
            irm += ["--weights", str(settings.irm_weights)]
        cmds["irm"] = irm
        # lockstep runs wait for the IRM's answer (a wall-clock timeout would make them differ under load);
        # the sim still goes on if the MPC itself dies (its liveliness), and realtime runs use the defaults
        mpc = [*svc, "mpc", *peer, *robot, "--scenario", scenario, *period, "--irm-timeout-ms", "800"]
        mpc += ["--horizon-wait-ms", "500", "--wait-for-peers", "arm,irm", *delay, *stall]
        if settings.irm_map:
            mpc += ["--fallback-map", str(settings.irm_map)]
        for item in mpc_overrides(settings):
            mpc += ["--set", item]
        cmds["mpc"] = mpc
    else:
        cmds["planner"] = [*svc, "planner", *peer, *robot, "--planner", planner, "--scenario", scenario]
        cmds["planner"] += [*period, "--horizon-wait-ms", "500", *delay, *stall]
    return cmds


During = Callable[[dict[str, Proc], dict[str, list[str]], Path], None]
"""`during(procs, cmds, out_dir)`: called while the run goes on (see the module docstring)."""


class _Procs(dict):
    """The run's processes by name; remembers every one ever put in (restarts included)."""

    def __init__(self) -> None:
        super().__init__()
        self.history: list[Proc] = []

    def __setitem__(self, name: str, proc: Proc) -> None:
        self.history.append(proc)
        super().__setitem__(name, proc)


def restart(
    procs: dict[str, Proc],
    cmds: dict[str, list[str]],
    name: str,
    out_dir: Path,
    timeout_s: float = 120.0,
) -> Proc:
    """Start service `name` again with its argv (a recorder then writes the run's next segment,
    `run.<n>.mcap`: it never overwrites), wait for its ready line, put it into `procs`; its output goes
    to `<out>/logs/<name>.<n>.log`. Kill the old one first (this does not)."""
    out_dir = Path(out_dir)
    n = 1
    while (out_dir / "logs" / f"{name}.{n}.log").exists():
        n += 1
    argv = list(cmds[name])
    log: TextIO = open(out_dir / "logs" / f"{name}.{n}.log", "w")  # closed by the runner at the end
    proc = Proc([sys.executable, "-m", *argv], name, log=log)
    proc.log_file = log
    procs[name] = proc
    proc.wait_line(READY.format(name=name), timeout_s)
    return proc


def unmolested_failure(
    exit_codes: dict[str, int], gone: list[str], task_paused_ticks: int, logs: Path
) -> str | None:
    """Why a run without faults is not one (None: it is): a service that left before the sim's end
    (`gone`), one that exited non-zero when stopped, or a task the arm paused (it saw a service it needs
    go down). Such a run's figures are not the planner's: they are reported as a failure, never a table."""
    if gone:
        return "; ".join(
            f"{n} exited with {exit_codes.get(n)} before the run's end (see {logs / (n + '.log')})"
            for n in gone
        )
    bad_exit = [n for n, code in exit_codes.items() if code != 0]
    if bad_exit:
        return "; ".join(f"{n} exited with {exit_codes[n]} when stopped" for n in bad_exit)
    if task_paused_ticks:
        return (
            f"the arm paused the task for {task_paused_ticks} ticks in a run without faults: it saw a service "
            f"the task needs go down (see {logs / 'arm.log'})"
        )
    return None


def _json_or_none(proc: Proc) -> dict | None:
    """A stopped service's JSON summary line, None when it printed none (killed, or failed early)."""
    try:
        return proc.json_out()
    except ValueError:
        return None


# A map file takes seconds to read and every run of a sweep or a comparison reads the same one: each
# process reads it once (and again when the file changed: its modification time). The backends keep no
# state between queries, so a shared one answers as a fresh one would.
_GRIDS: dict[tuple[str, int, str], object] = {}


def map_file_key(path: Path) -> tuple[str, int]:
    """(resolved path, modification time [ns]) of a map or weights file; OSError where it has none."""
    path = Path(path).resolve()
    return str(path), path.stat().st_mtime_ns


def cached_grid(path: Path, robot: Robot | None = None) -> object:
    """irm_model.grid.GridBackend.from_file(path, robot), read once per process (IrmError as from_file)."""
    from irm_model.errors import IrmError
    from irm_model.grid import GridBackend  # here: torch's import only where a map is read

    try:
        key = map_file_key(path)
    except OSError as exc:
        raise IrmError(f"map {path}: {exc}") from None
    key = (*key, robot.model_hash if robot is not None else "")
    if key not in _GRIDS:
        _GRIDS[key] = GridBackend.from_file(path, robot)
    return _GRIDS[key]


def reference_grid(path: Path | None, robot: Robot | None = None) -> object | None:
    """The voxel map (of `robot`, default the Panda's) the IRM ratio of a run is measured on (whatever
    planned it), or None without one; read once per process (`cached_grid`)."""
    if path is None or not Path(path).exists():
        return None
    return cached_grid(path, robot)


def read_recordings(
    paths: list[Path], robot: str, counts: dict[str, int] | None = None
) -> tuple[Recording, list[Path]]:
    """Every recording in `paths` as one (services.replay.read_segments: mended, duplicates dropped)."""
    return read_segments(paths, robot, counts)


def robot_arg(spec: str | None) -> str | None:
    """A `--robot` value for the services, which start in the repository root: a robot file's path made
    absolute against the caller's directory; a shipped robot's name (or None) as it is."""
    if spec is not None and Path(spec).suffix == ".toml":
        return str(Path(spec).resolve())
    return spec


def check_base_kind(robot: Robot, planner: str) -> None:
    """ServicesError when `planner` would move a base whose kind the sim and the planners do not model."""
    if robot.base.kind not in UNICYCLE_KINDS and planner in UNICYCLE_PLANNERS:
        raise ServicesError(
            f"robot {robot.name}: its base is {robot.base.kind!r}; planner {planner!r} is a unicycle's law, for "
            f"{', '.join(UNICYCLE_KINDS)} bases: run it with irm-grid, irm-learned, wholebody or fixed"
        )


def load_run_robot(spec: str | None) -> Robot:
    """The run's robot (sim.robot.load_robot); ServicesError naming the flag and what is valid."""
    try:
        return load_robot(spec)
    except SimError as exc:
        raise ServicesError(f"--robot {spec}: {exc}") from None


def run_experiment(
    scenario: str,
    planner: str,
    out_dir: Path,
    settings: RunSettings | None = None,
    during: During | None = None,
    say: Callable[[str], None] | None = None,
) -> RunResult:
    """Run `scenario` with `planner`; files under `out_dir`; figures from the recording(s).
    `during(procs, cmds, out_dir)`, if given, runs once every process is ready (e.g. to inject faults).
    The bus endpoint and the IRM files used go to `<out_dir>/session.json` (and the running sessions'
    folder, services/bus/sessions.py, so `irmpc irm switch` finds the run); `say`, if given, gets them
    as lines for people, before the services start."""
    settings = settings or RunSettings()
    _check(scenario, planner, settings.bus, settings.clock)
    # the services start in the repository root: every path they get is made absolute here, against
    # the caller's directory, so that a relative --out (or map, or scenario file) means what it says
    out_dir = Path(out_dir).resolve()
    scenario = str(Path(scenario).resolve()) if scenario not in SCENARIOS else scenario
    settings = replace(
        settings,
        irm_map=None if settings.irm_map is None else Path(settings.irm_map).resolve(),
        irm_weights=None if settings.irm_weights is None else Path(settings.irm_weights).resolve(),
        robot=robot_arg(settings.robot),
    )
    robot = load_run_robot(settings.robot)
    check_base_kind(robot, planner)
    (out_dir / "logs").mkdir(parents=True, exist_ok=True)
    recording = out_dir / "run.mcap"
    (out_dir / SIM_CHECKPOINT).unlink(missing_ok=True)  # another run's: never resume from it
    for old in [*segments_of(recording), *out_dir.glob("*.recovered.mcap")]:
        old.unlink()  # another run's recording: this run's recorder starts a new one, not a segment of it
    (out_dir / REPLAY_FILE).unlink(missing_ok=True)  # another run's: never beside this run's recording
    endpoint = loopback(free_port())
    cmds = service_commands(scenario, planner, settings, endpoint, recording)
    sc = load_scenario(scenario, robot)
    duration_s = settings.duration_s if settings.duration_s is not None else sc.duration_s
    t0 = time.perf_counter()
    procs = _Procs()
    exit_codes: dict[str, int] = {}
    with ExitStack() as stack:
        stack.enter_context(
            announce(
                endpoint,
                settings.namespace,
                out_dir,
                scenario=scenario,
                planner=planner,
                irm_map=str(settings.irm_map or ""),
                irm_weights=str(settings.irm_weights or ""),
            )
        )
        if say is not None:
            say(
                f"bus {endpoint} (namespace {settings.namespace}; in {out_dir / SESSION_FILE}, "
                "found by `irmpc irm switch`)"
            )
        for name, argv in cmds.items():
            log = stack.enter_context(open(out_dir / "logs" / f"{name}.log", "w"))
            proc = Proc([sys.executable, "-m", *argv], name, log=log)
            procs[name] = proc
            stack.callback(proc.terminate, 10.0)
            try:
                proc.wait_line(READY.format(name=name), settings.start_timeout_s)
            except TimeoutError as exc:
                raise ServicesError(
                    f"{name} did not start; see {out_dir / 'logs' / (name + '.log')}\n{exc}"
                ) from None
        if during is not None:
            first = len(procs.history)
            try:
                during(procs, cmds, out_dir)
            finally:
                for proc in procs.history[first:]:  # started by `during`: stopped (and logs closed) here
                    log_file = getattr(proc, "log_file", None)
                    if log_file is not None:
                        stack.callback(log_file.close)
                    stack.callback(proc.terminate, 10.0)
        sim = procs["sim"]
        # lockstep may run slower than real time on a loaded machine: allow 10x, plus start-up
        rc = sim.wait(timeout_s=settings.start_timeout_s + 10 * duration_s + 60)
        failure = None if rc == 0 else f"sim exited with {rc}; see {out_dir / 'logs' / 'sim.log'}"
        exit_codes["sim"] = rc
        summary = sim.json_out() if rc == 0 else {}
        # without faults every service runs to the sim's end: one that left early changed the run
        gone = [n for n, p in procs.items() if n != "sim" and not p.running()] if during is None else []
        for name in reversed(list(procs)):
            if name != "sim":
                exit_codes[name] = procs[name].stop(timeout_s=30)
        summaries = {name: _json_or_none(proc) for name, proc in procs.items()}
    (out_dir / "summaries.json").write_text(json.dumps(summaries, indent=2) + "\n")
    wall_s = time.perf_counter() - t0
    # every segment the run's recorders wrote (a restarted one writes the next: segments_of)
    paths = segments_of(recording)
    read_counts: dict[str, int] = {"duplicates": 0}
    rec: Recording | None = None
    read: list[Path] = []
    if paths:
        rec, read = read_recordings(paths, settings.namespace, read_counts)
    if rec is None or (failure is None and not rec.get("sim/state")):
        failure = failure or f"no recording at {recording}: the recorder wrote nothing"
    figures, series = compute_figures(
        sc,
        robot,
        rec.get("sim/state") if rec is not None else [],
        rec.get("mpc/plan") if rec is not None else [],
        planner=planner,
        seed=settings.seed,
        expected_ticks=int(round(duration_s * 1000)),
        irm_grid=reference_grid(settings.irm_map, robot),
        skipped=rec.skipped_by_reason if rec is not None else {},
        torques=rec.get("arm/torque") if rec is not None else [],
    )
    if failure is None and during is None:  # a run without faults: every service to the end, no pause
        failure = unmolested_failure(exit_codes, gone, figures.task_paused_ticks, out_dir / "logs")
    if failure is not None and figures.no_data_reason is None:
        figures.no_data_reason, figures.success = failure, False
    result = RunResult(
        out_dir, recording, figures, series, summary, wall_s, read, exit_codes, read_counts["duplicates"]
    )
    result.write()  # metrics.json always: a failed run's says why (success false, no_data_reason)
    if failure is not None and rc != 0:
        raise ServicesError(failure)
    return result
