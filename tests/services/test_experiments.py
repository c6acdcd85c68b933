"""The experiment runner: metrics from a recording (pure), and `irmpc compare` as a user runs it."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from schemas import irmpc_pb2 as pb
from services.experiments.metrics import compute_figures
from services.experiments.report import figure, markdown_table
from services.experiments.runner import RunSettings, service_commands
from services.procs import ROOT
from sim.kinematics import ArmKinematics
from sim.robot import load_robot
from sim.scenario import load_scenario

ROBOT = load_robot()
SC = load_scenario("linear")


def _state(tick: int, q: np.ndarray, base: tuple[float, float, float], offset_m: float, contacts: int = 0):
    """A RobotState whose EE is `offset_m` above the trajectory's reference at its time."""
    t_s = tick * 1e-3
    ref = SC.trajectory.sample(t_s)
    m = pb.RobotState(tick=tick, base_x=base[0], base_y=base[1], base_yaw=base[2], contacts=contacts)
    m.header.sim_time_ns = tick * 1_000_000
    m.q.extend(q.tolist())
    p = ref.pos_m + np.array([0.0, 0.0, offset_m])
    m.T_world_ee.x, m.T_world_ee.y, m.T_world_ee.z = p
    m.T_world_ee.qw, m.T_world_ee.qx, m.T_world_ee.qy, m.T_world_ee.qz = ref.quat_wxyz
    return m


def test_figures_from_states_are_what_the_states_say():
    q = ROBOT.q_home
    offsets = [0.0, 0.001, 0.002, 0.003]
    states = [_state(k, q, (0.1 * k, 0.0, 0.0), offsets[k]) for k in range(4)]
    states[2].contacts = 2  # one contact episode
    fig, series = compute_figures(SC, ROBOT, states, planner="test", seed=3, expected_ticks=4)
    assert fig.ee_pos_rms_m == pytest.approx(math.sqrt(np.mean(np.square(offsets))), rel=1e-9)
    assert fig.ee_pos_max_m == pytest.approx(0.003, rel=1e-9)
    assert fig.ee_rot_max_rad == pytest.approx(0.0, abs=1e-9)
    assert fig.manip_mean == pytest.approx(ArmKinematics(ROBOT).compute(q).manipulability, rel=1e-9)
    assert fig.base_path_m == pytest.approx(0.3)
    assert fig.collisions == 1 and fig.contact_ticks == 1
    assert not fig.success  # a collision is never a success
    assert fig.completed and fig.ticks == 4 and fig.seed == 3
    assert series.t_s[0] == 0.0


def test_a_short_run_is_not_complete_and_not_a_success():
    states = [_state(k, ROBOT.q_home, (0.0, 0.0, 0.0), 0.0) for k in range(3)]
    fig, _ = compute_figures(SC, ROBOT, states, planner="t", seed=0, expected_ticks=10)
    assert not fig.completed and not fig.success


def test_no_states_is_said_in_the_figures_never_a_crash():
    fig, _ = compute_figures(SC, ROBOT, [], planner="t", seed=0)
    assert not fig.success and fig.ticks == 0 and "no usable sim/state" in fig.no_data_reason


def test_every_planner_gets_the_same_sim_limits_and_arm():
    """The runner starts every planner against the same sim, with the same arm controller."""
    cmds = {
        p: service_commands(
            "linear", p, RunSettings(irm_map=Path("m.npz")), "tcp/127.0.0.1:1", Path("r.mcap")
        )
        for p in ("irm-grid", "irm-learned", "wholebody", "offset", "fixed")
    }
    for planner, c in cmds.items():
        sim = c["sim"]
        assert sim[sim.index("--clock") + 1] == "lockstep"
        assert sim[sim.index("--base-source") + 1] == "mpc"
        assert list(c)[:3] == ["sim", "recorder", "arm"]  # the arm before the planners
        base_service = "mpc" if planner.startswith("irm-") else "planner"
        assert sim[sim.index("--base-service") + 1] == base_service and base_service in c
        arm = [a for a in c["arm"] if a != "--nullspace" and a != "posture"]
        assert arm == cmds["irm-grid"]["arm"]  # one controller for all, posture mode aside
    assert cmds["irm-learned"]["irm"][cmds["irm-learned"]["irm"].index("--backend") + 1] == "learned"
    irm = cmds["irm-learned"]["irm"]
    assert irm[irm.index("--latency-budget-ms") + 1] == "0"  # lockstep: no wall-clock fallback
    realtime = service_commands(
        "linear", "irm-learned", RunSettings(clock="realtime"), "tcp/127.0.0.1:1", Path("r.mcap")
    )["irm"]
    assert float(realtime[realtime.index("--latency-budget-ms") + 1]) > 0


def _compare(out: Path, map_path: Path) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "services.cli", "compare", "--scenario", "linear"]
    argv += ["--planners", "irm-grid,offset", "--duration-s", "2", "--map", str(map_path), "--out", str(out)]
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)


def _why_runs_differ(runs: list[Path]) -> str:
    """Each run's table, service summaries and service logs."""
    out = []
    for folder in runs:
        out.append(f"== {folder}\n{(folder / 'table.md').read_text()}")
        for planner_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
            summaries = planner_dir / "summaries.json"
            if summaries.exists():
                out.append(f"-- {planner_dir.name} summaries.json\n{summaries.read_text()}")
            for log in sorted((planner_dir / "logs").glob("*.log")):
                lines = [ln for ln in log.read_text().splitlines() if not ln.startswith("[out] {")]
                out.append(f"-- {planner_dir.name} {log.name}\n" + "\n".join(lines[-30:]))
    return "\n".join(out)


@pytest.mark.slow
def test_compare_twice_gives_the_same_table_and_files(tmp_path, small_map_path):
    runs = []
    for i in range(2):
        res = _compare(tmp_path / f"c{i}", small_map_path)
        assert res.returncode == 0, res.stdout + res.stderr
        folder = tmp_path / f"c{i}" / "linear"
        for name in ("table.md", "table.csv", "compare.json", "compare.png"):
            assert (folder / name).stat().st_size > 0
        for planner in ("irm-grid", "offset"):  # before: no run.rrd, or an older run's, beside run.mcap
            mcap, rrd = folder / planner / "run.mcap", folder / planner / "run.rrd"
            assert rrd.stat().st_mtime >= mcap.stat().st_mtime
        runs.append(folder)
    table = (runs[0] / "table.md").read_text()
    # lockstep: the same table, bit for bit (else what each run's services said, to find why)
    assert table == (runs[1] / "table.md").read_text(), _why_runs_differ(runs)
    assert "| irm-grid |" in table and "| offset |" in table
    figures = json.loads((runs[0] / "compare.json").read_text())["planners"]
    for planner in ("irm-grid", "offset"):
        f = figures[planner]
        assert f["completed"] and f["collisions"] == 0 and f["success"]
        assert f["ee_pos_rms_m"] < 1e-3 and f["ee_pos_max_m"] < 3e-3
        assert f["ticks"] == 2001
        assert f["task_paused_ticks"] == 0  # no fault: the task never paused
    assert set(figures["irm-grid"]["irm_backends"]) == {"grid"}
    # the runner's recording reads back, and its states are the ones the metrics counted
    from services.replay import read_recording

    rec = read_recording(runs[0] / "irm-grid" / "run.mcap", "robot0")
    assert len(rec.get("sim/state")) == figures["irm-grid"]["ticks"]
    answers, queries = rec.get("irm/answer"), rec.get("irm/query_copy")
    assert len(answers) >= 40  # one IRM answer per MPC tick, recorded
    assert len(queries) == len(answers)  # and the query it answers, as the MPC sent it
    assert [a.query_seq for a in answers] == [q.header.seq for q in queries]
    # stamped at the tick the plan is computed from (as the plan), not at the predicted time it asks about
    plans = {p.header.sim_time_ns for p in rec.get("mpc/plan")}
    assert {a.header.sim_time_ns for a in answers} <= plans
    assert all(q.sim_time_ns[0] > q.header.sim_time_ns for q in queries)


def test_markdown_table_has_one_row_per_planner():
    states = [_state(k, ROBOT.q_home, (0.0, 0.0, 0.0), 0.0) for k in range(3)]
    a, _ = compute_figures(SC, ROBOT, states, planner="a", seed=0)
    b, _ = compute_figures(SC, ROBOT, states, planner="b", seed=0)
    rows = markdown_table([a, b]).splitlines()
    assert len(rows) == 4 and rows[2].startswith("| a |") and rows[3].startswith("| b |")


def test_compare_figure_axes_are_in_the_tables_units_with_plain_labels(tmp_path):
    # micrometre errors on a base path whose y wanders by 0.1 mm: before, the labels read "2.1619×10⁻³" (mm)
    # and "−1.02933×10⁻⁴" (an offset)
    states = [
        _state(k, ROBOT.q_home, (0.01 * k, -1.03e-4 + 1e-6 * k, 0.0), 1.1e-6 * (k % 3)) for k in range(40)
    ]
    figs, series = zip(
        *(compute_figures(SC, ROBOT, states, planner=p, seed=0) for p in ("a", "b")), strict=True
    )
    fig = figure(list(figs), list(series), tmp_path / "compare.png", "t")
    assert (tmp_path / "compare.png").stat().st_size > 0
    assert "[µm]" in fig.axes[0].get_ylabel()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            labels = [t.get_text() for t in axis.get_ticklabels()]
            assert labels and all(re.fullmatch(r"[−-]?\d+(\.\d+)?", t) for t in labels if t), labels
            assert axis.get_offset_text().get_text() == ""
    err_ticks = [float(t.get_text().replace("−", "-")) for t in fig.axes[0].yaxis.get_ticklabels()]
    assert 0.5 < max(err_ticks) < 10  # µm values: the errors of 0-2.2 µm fill the axis


def test_unknown_planner_or_scenario_is_refused_with_the_valid_ones():
    res = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", "--scenario", "moon", "--planner", "fixed"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2 and "linear, spray, inspection" in res.stderr


def test_a_run_without_faults_whose_service_left_or_paused_the_task_is_a_failure(tmp_path):
    from services.experiments.runner import unmolested_failure

    ok = {"sim": 0, "recorder": 0, "arm": 0, "planner": 0}
    assert unmolested_failure(ok, [], 0, tmp_path) is None
    why = unmolested_failure({**ok, "planner": 1}, ["planner"], 0, tmp_path)
    assert "planner exited with 1 before the run's end" in why and "planner.log" in why
    assert "recorder exited with -15 when stopped" in unmolested_failure(
        {**ok, "recorder": -15}, [], 0, tmp_path
    )
    assert "paused the task for 1900 ticks" in unmolested_failure(ok, [], 1900, tmp_path)
