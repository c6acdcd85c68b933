"""The linear scenario across three hosts in network namespaces, each started by `irmpc launch
deploy/manifests/three_hosts_linear.toml --host H --certs DIR`: `robot` (sim, arm), `planner` (irm, mpc),
`ops` (router, recorder), over TLS with mutual authentication and the router's ACL.

Runs of the lockstep scenario, each read back from the recorder's MCAP and measured
(services/experiments/metrics.py):
- clean, the whole scenario: it completes and tracks the EE as a one-host run does;
- 20 % loss and 5 ms delay each way on the planner's link from the start: it completes; its figures
  (slower; degraded where a stall outlasts one of the manifest's budgets) are printed next to the clean
  run's, nothing is asserted on them;
- a silent cut of the planner's link mid-run, until the robot's side sees the MPC's token go: the base
  stops (the sim's 100 ms base watchdog, `base_holding` in the states) and moves again once the link is
  back and the MPC has reconnected.
The lockstep sim waits for every torque and base command, which cross the router and TLS (the clean 35 s
scenario takes about a minute here); over the lossy link each IRM query waits for TCP's retransmissions
(about 10x slower), so the impaired and the cut runs are cut short: `--duration-s`, added to a copy of the
shipped manifest (IRMPC_NETNS_IMPAIRED_S sets the impaired run's, IRMPC_NETNS_LINEAR_S cuts the clean one
too). The IRM is a small voxel map built here. No assertion is on a duration.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest

from services.experiments.metrics import RunFigures, compute_figures
from services.procs import ROOT, Proc
from sim.robot import load_robot
from sim.scenario import load_scenario
from tests.deploy import netns

MANIFEST = ROOT / "deploy" / "manifests" / "three_hosts_linear.toml"
SCENARIO = "linear"
_env_s = os.environ.get("IRMPC_NETNS_LINEAR_S")
CLEAN_DURATION_S = float(_env_s) if _env_s else load_scenario(SCENARIO).duration_s  # the whole scenario
IMPAIRED_DURATION_S = float(os.environ.get("IRMPC_NETNS_IMPAIRED_S", "5.0"))
CUT_DURATION_S = 8.0
PLANNER_DELAY_MS = 5.0
PLANNER_LOSS = 0.2
CUT_AFTER_S = 2.0  # wall time after the robot's services are up: the run is under way
CUT_MAX_S = 5.0  # the longest cut, when the robot's side does not see the MPC go
# as a one-host run of the same planner (tests/services/test_experiments.py)
CLEAN_EE_RMS_M = 1e-3
CLEAN_EE_MAX_M = 3e-3


@pytest.fixture(scope="module")
def small_map(small_map_path) -> Path:
    netns.require()  # the shared map (tests/conftest.py), where the test can run
    return small_map_path


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def _toml(data: dict, prefix: str = "") -> str:
    """A manifest back to TOML (tables of scalars and lists; enough for manifests)."""
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    out = [f"[{prefix}]"] if prefix and scalars else []
    out += [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, v in data.items():
        if isinstance(v, dict):
            out += ["", _toml(v, f"{prefix}.{k}" if prefix else k)]
    return "\n".join(out)


def _manifest(path: Path, duration_s: float, sim_args: tuple[str, ...] = ()) -> Path:
    """The shipped manifest with the sim cut to `duration_s` of sim time, and `sim_args` (the last flag
    wins)."""
    data = tomllib.loads(MANIFEST.read_text())
    data["services"]["sim"]["args"] += ["--duration-s", f"{duration_s:g}", *sim_args]
    path.write_text(_toml(data) + "\n")
    assert tomllib.loads(path.read_text()) == data
    return path


def _json_line(proc, service: str) -> dict:
    """The last JSON summary a child printed (`[service] {...}` on its launcher's stdout)."""
    prefix = f"[{service}] {{"
    for line in reversed(list(proc.stdout)):
        if line.startswith(prefix):
            return json.loads(line[len(service) + 3 :])
    raise AssertionError(f"{proc.name}: no JSON summary of {service}\n{proc.output()}")


During = Callable[[netns.Network, Proc], dict]
"""`during(net, robot_launcher)`: called once the robot's launcher has started the sim; its figures."""


def _run(
    certs,
    small_map: Path,
    out: Path,
    *,
    duration_s: float,
    impaired: bool = False,
    during: During | None = None,
    sim_args: tuple[str, ...] = (),
) -> dict:
    """One run of the scenario across the three hosts: its figures and counters."""
    from services.replay import read_recording

    run_dir = out / "run"
    run_dir.mkdir(parents=True)
    shutil.copy(small_map, run_dir / "grid.npz")  # the manifest's `--map grid.npz`, from run_dir
    manifest = _manifest(out / "three_hosts_linear.toml", duration_s, sim_args)
    robot = tomllib.loads(manifest.read_text())["deployment"]["namespace"]
    res: dict = {"impaired": impaired, "duration_s": duration_s}
    procs: list[Proc] = []

    with netns.Network(("robot", "planner"), impairable=("planner",)) as net:
        res["backend"] = net.backend
        if impaired:
            net.impair("planner", delay_ms=PLANNER_DELAY_MS, loss=PLANNER_LOSS)

        def launch(host: str, ready: str):
            argv = ["services.cli", "launch", str(manifest), "--host", host]
            argv += ["--certs", str(certs.path), "--run-dir", str(run_dir)]
            return net.start(host, argv, ready=ready, timeout_s=300, name=f"launch-{host}")

        t0 = time.monotonic()
        try:
            # ops (the router) first; the planner before the robot, so that the MPC has its IRM before
            # the sim's tick 0; the sim then waits for the arm, the recorder and the MPC
            with launch("ops", r"irmpc launch: ready") as ops:
                procs.append(ops)
                with launch("planner", r"irmpc launch: ready") as planner:
                    procs.append(planner)
                    with launch("robot", r"irmpc launch: sim started") as robot_host:
                        procs.append(robot_host)
                        if during is not None:
                            res["during"] = during(net, robot_host)
                        # a hang guard only: lockstep over a lossy link is slow
                        line = robot_host.wait_line(
                            r"irmpc launch: sim exited", timeout_s=120 + 60 * duration_s
                        )
                        res["wall_s"] = round(time.monotonic() - t0, 1)
                        res["sim_rc"] = int(re.search(r"rc (-?\d+)", line).group(1))
                        res["sim"] = _json_line(robot_host, "sim")
                        res["relay_frames_forwarded_dropped"] = net.relay_stats("planner")
                        # the planner first (the MPC prints its summary), then the robot, then ops: the
                        # recorder closes its file on SIGTERM
                        assert planner.stop(signal.SIGTERM, timeout_s=120) == 0, planner.output()
                        res["mpc"] = _json_line(planner, "mpc")
                        assert robot_host.stop(signal.SIGTERM, timeout_s=120) == 0, robot_host.output()
                assert ops.stop(signal.SIGTERM, timeout_s=120) == 0, ops.output()
                wrote = [x for x in ops.stdout if x.startswith("[recorder] irmpc recorder: wrote")]
                res["recorder"] = wrote[-1].removeprefix("[recorder] irmpc recorder: ") if wrote else None
        finally:
            for p in procs:  # the launchers' output (their children's too), for a look afterwards
                (out / f"{p.name}.log").write_text(p.output() + "\n")
        res["restarts"] = {
            p.name: sum(1 for x in p.stdout if re.search(r"irmpc launch: \w+ restarted", x)) for p in procs
        }

    rec = read_recording(run_dir / "run.mcap", robot)
    res["states"] = rec.get("sim/state")
    res["cmds"] = rec.get("mpc/cmd_vel")
    res["figures"], _ = compute_figures(
        load_scenario(SCENARIO),
        load_robot(),
        res["states"],
        rec.get("mpc/plan"),
        planner="irm-grid",
        seed=0,
        expected_ticks=int(round(duration_s * 1000)),
    )
    res["irm_answers"] = len(rec.get("irm/answer"))
    return res


def _summary(res: dict) -> dict:
    """The figures worth printing side by side."""
    f: RunFigures = res["figures"]
    sim_c = res["sim"]["counters"]
    mpc = res["mpc"]
    return {
        "completed": f.completed,
        "ticks": f.ticks,
        "sim_time_s": round(f.sim_time_s, 3),
        "wall_s": res["wall_s"],
        "ee_pos_rms_mm": round(f.ee_pos_rms_m * 1e3, 3),
        "ee_pos_max_mm": round(f.ee_pos_max_m * 1e3, 3),
        "ee_rot_max_mrad": round(f.ee_rot_max_rad * 1e3, 3),
        "manip_mean": round(f.manip_mean, 4),
        "manip_min": round(f.manip_min, 4),
        "base_path_m": round(f.base_path_m, 4),
        "base_hold_ticks": f.base_hold_ticks,
        "arm_hold_ticks": f.arm_hold_ticks,
        "collisions": f.collisions,
        "plan_fallbacks": f.plan_fallbacks,
        "irm_answers": res["irm_answers"],
        "solve_ms_median": round(f.solve_ms_median, 2),
        "mpc_ticks": mpc.get("ticks"),
        "mpc_tick_ms": mpc.get("timing_ms", {}).get("tick"),
        "mpc_irm_query_ms": mpc.get("timing_ms", {}).get("irm_query"),
        "states_recorded_of": (f.ticks, int(round(res["duration_s"] * 1000)) + 1),
        "recorder": res["recorder"],
        "sim_counters": {
            k: v
            for k, v in sim_c.items()
            if v and any(s in k for s in ("skipped", "timeout", "stale", "rejected", "clamped"))
        },
        "restarts": res["restarts"],
        "relay_frames_forwarded_dropped": res["relay_frames_forwarded_dropped"],
        **({"during": res["during"]} if "during" in res else {}),
    }


def _check_completed(res: dict, *, every_state: bool) -> None:
    """The sim reached the (cut) scenario's end; the recorder has every state (`every_state`), or nearly:
    under loss on the planner's link it has missed a burst of the robot's samples now and then."""
    f: RunFigures = res["figures"]
    assert res["sim_rc"] == 0, res["sim"]
    assert res["sim"]["sim_time_s"] >= res["duration_s"] - 1e-6, res["sim"]
    expected = int(round(res["duration_s"] * 1000)) + 1
    if every_state:
        assert f.completed and f.ticks == expected, (f, res["recorder"])
    else:
        assert f.ticks >= 0.99 * expected, (f, res["recorder"])
    assert f.collisions == 0, f
    assert res["mpc"]["ticks"] > 0 and res["irm_answers"] > 0, "the IRM + MPC pair did the planning"


@pytest.fixture
def netns_ok():
    netns.require()  # skips, with the reason printed, before anything is made


@pytest.mark.slow
def test_linear_scenario_across_three_hosts_clean_and_with_a_lossy_planner_link(
    netns_ok, certs, small_map, tmp_path
):
    clean = _run(certs, small_map, tmp_path / "clean", duration_s=CLEAN_DURATION_S)
    impaired = _run(certs, small_map, tmp_path / "impaired", duration_s=IMPAIRED_DURATION_S, impaired=True)
    table = {
        "clean": _summary(clean),
        f"planner {PLANNER_LOSS:.0%} loss, {PLANNER_DELAY_MS:g} ms": _summary(impaired),
    }
    print("netns linear figures:\n" + json.dumps(table, indent=1))

    _check_completed(clean, every_state=True)
    cf: RunFigures = clean["figures"]
    assert cf.ee_pos_rms_m < CLEAN_EE_RMS_M and cf.ee_pos_max_m < CLEAN_EE_MAX_M, cf
    # degraded, but complete: the figures above say how much
    _check_completed(impaired, every_state=False)
    stats = impaired["relay_frames_forwarded_dropped"]
    if stats is not None:
        assert stats["a_to_b"][1] > 0 and stats["b_to_a"][1] > 0, "the loss was not applied"


def _count(proc: Proc, pattern: str) -> int:
    rx = re.compile(pattern)
    return sum(1 for x in list(proc.stdout) if rx.search(x))


def _cut_mid_run(net: netns.Network, robot_host: Proc) -> dict:
    """Cut the planner's link while the sim runs; give it back once the robot's side has seen the MPC
    go (its token), or after CUT_MAX_S when it does not (the router may keep a cut TLS session)."""
    robot_host.wait_line(r"irmpc launch: ready", timeout_s=300)  # sim and arm up: tick 0 is near
    time.sleep(CUT_AFTER_S)
    assert not any("sim exited" in x for x in robot_host.stdout), "the run ended before the cut"
    lost = r"irmpc launch: mpc lost liveliness token"
    lost_before = _count(robot_host, lost)
    cut_ns = time.time_ns()
    net.cut("planner")
    end = time.monotonic() + CUT_MAX_S
    while _count(robot_host, lost) == lost_before and time.monotonic() < end:
        time.sleep(0.05)
    noticed_s = (time.time_ns() - cut_ns) * 1e-9
    net.restore("planner")
    return {
        "cut_wall_ns": cut_ns,
        "restore_wall_ns": time.time_ns(),
        "robot_saw_mpc_go_after_s": round(noticed_s, 2) if _count(robot_host, lost) > lost_before else None,
    }


@pytest.mark.slow
def test_a_cut_planner_link_holds_the_base_and_the_run_resumes(netns_ok, certs, small_map, tmp_path):
    # no loss here: the sim waits for the cut MPC while its token stands (lockstep never steps on without a
    # live service's answer); once the robot's side sees the token go, it steps on and the base's watchdog
    # (2 MPC periods) runs out within the cut
    res = _run(
        certs,
        small_map,
        tmp_path / "cut",
        duration_s=CUT_DURATION_S,
        during=_cut_mid_run,
        sim_args=("--tick-timeout-ms", "60000"),
    )
    _check_completed(res, every_state=False)
    states, cmds = res["states"], res["cmds"]
    cut_ns, restore_ns = res["during"]["cut_wall_ns"], res["during"]["restore_wall_ns"]
    # the states' wall clock is the one of this machine (namespaces share it)
    tick_cut = next(s.tick for s in states if s.header.wall_time_ns >= cut_ns)
    tick_restore = next((s.tick for s in states if s.header.wall_time_ns >= restore_ns), None)
    assert tick_restore is not None, "the run ended during the cut"
    held = [s.tick for s in states if s.base_holding and s.tick >= tick_cut]
    assert held, "the base never held during the cut"
    resumed = [s.tick for s in states if not s.base_holding and s.tick > held[-1]]
    cmd_ticks = sorted(c.for_tick for c in cmds)
    after = [k for k in cmd_ticks if k > tick_restore]
    figures = {
        **_summary(res),
        "tick_cut": tick_cut,
        "tick_restore": tick_restore,
        "base_held_ticks_from_cut": len(held),
        "base_held_first_last": (held[0], held[-1]),
        "base_moving_again_tick": resumed[0] if resumed else None,
        "first_cmd_after_restore_tick": after[0] if after else None,
    }
    print("netns linear cut figures:\n" + json.dumps(figures, indent=1))
    assert resumed, "the base never moved again after the cut"
    assert after, "no base command after the link came back"
