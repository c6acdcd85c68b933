"""`irmpc run --robot R` for robots other than the Panda (#18): the Tiago end to end over the bus, the UR5
(6 joints) on its omnidirectional base with the IRM MPC, with the whole-body baseline (its omni base and
6 joints in one QP) and with its base standing still, the 6-joint arm's controller without a null space, a
map of another robot refused by the IRM service."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import re

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from irm_model.grid import GridMap
from irm_model.sampling import build_grid
from irm_model.storage import save_grid
from schemas import irmpc_pb2 as pb
from services.arm.core import ArmController, ArmMeasurement
from services.cli import main
from services.errors import ServicesError
from services.experiments.inproc import run_inproc
from services.experiments.runner import RunSettings
from services.irm.core import load_core
from services.planner.core import PlannerCore
from services.planning.horizon import EeHorizon
from sim.robot import load_robot
from sim.scenario import load_scenario
from tests.figures import figure_differences
from tests.maps import tiny_build_config


def tiny_map(name: str, tmp_path_factory):
    """A tiny map of robot `name` (200k samples, seeded): enough cells along linear's start for a run."""
    torch.manual_seed(0)
    robot = load_robot(name)
    path = tmp_path_factory.mktemp(name) / f"grid-{name}.npz"
    save_grid(GridMap.from_build(build_grid(tiny_build_config(200_000), robot), robot.model_hash), path)
    return path


@pytest.fixture(scope="module")
def tiago_map(tmp_path_factory):
    return tiny_map("tiago", tmp_path_factory)


@pytest.fixture(scope="module")
def tiago_run(tiago_map, tmp_path_factory) -> dict:
    """The figures `irmpc run --robot tiago --json` prints: lockstep, 2 s of the linear path; the sim, arm,
    IRM, MPC and recorder processes all load the Tiago."""
    out = tmp_path_factory.mktemp("tiago-run")
    argv = ["run", "--robot", "tiago", "--scenario", "linear", "--planner", "irm-grid"]
    argv += ["--map", str(tiago_map), "--duration-s", "2", "--no-rrd", "--json", "--out", str(out)]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(argv) == 0
    return json.loads(stdout.getvalue())


def test_irmpc_run_drives_the_tiago_through_every_service(tiago_run):
    assert tiago_run["success"] is True and tiago_run["completed"] is True
    assert tiago_run["ticks"] == 2001
    assert math.isfinite(tiago_run["ee_pos_rms_m"]) and math.isfinite(tiago_run["ee_pos_max_m"])
    assert tiago_run["ee_pos_max_m"] < 1e-4  # an ideal plant: computed torque tracks to micrometres
    assert tiago_run["manip_min"] > 0 and tiago_run["plan_fallbacks"] == {"none": 41}


def test_the_in_process_runner_equals_the_tiago_s_distributed_run(tiago_run, tiago_map):
    settings = RunSettings(duration_s=2.0, irm_map=tiago_map, robot="tiago")
    mine = run_inproc("linear", "irm-grid", settings, keep_messages=False).figures.as_dict()
    assert figure_differences(mine, tiago_run, 1e-9, skip={"solve_ms_median", "solve_ms_p99"}) == []


@pytest.fixture(scope="module")
def ur5_map(tmp_path_factory):
    return tiny_map("ur5_omni", tmp_path_factory)


def test_irmpc_run_drives_the_ur5_on_its_omni_base_with_the_irm_mpc(ur5_map, tmp_path, capsys):
    """The MPC plans (vx, vy, ω) for the UR5's omnidirectional base and the sim's omni base follows it."""
    argv = ["run", "--robot", "ur5_omni", "--scenario", "linear", "--planner", "irm-grid"]
    argv += ["--map", str(ur5_map), "--duration-s", "2", "--no-rrd", "--json", "--out", str(tmp_path)]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["success"] is True and figures["ticks"] == 2001
    assert figures["ee_pos_max_m"] < 1e-4  # an ideal plant: micrometres, as the Panda's
    assert figures["base_path_m"] > 0.05 and figures["plan_fallbacks"] == {"none": 41}
    vy = []
    with open(tmp_path / "linear" / "irm-grid" / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("mpc/cmd_vel"):
                cmd = pb.BaseCmd()
                cmd.ParseFromString(message.data)
                vy.append(cmd.vy)
    assert len(vy) == 41 and max(abs(v) for v in vy) > 1e-3  # it drives sideways too
    print(
        f"UR5 omni, 2 s: EE RMS {figures['ee_pos_rms_m'] * 1e6:.2f} um, base path {figures['base_path_m']:.3f} m"
    )


def test_irmpc_run_drives_the_ur5_s_six_joints_with_its_base_standing(tmp_path, capsys):
    argv = ["run", "--robot", "ur5_omni", "--scenario", "linear", "--planner", "fixed"]
    argv += ["--duration-s", "2", "--no-rrd", "--json", "--out", str(tmp_path)]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["success"] is True and figures["ticks"] == 2001
    assert math.isfinite(figures["ee_pos_rms_m"]) and figures["ee_pos_max_m"] < 0.05
    assert figures["base_path_m"] < 1e-3  # held by its velocity servo at zero: the arm's reaction, µm


def test_irmpc_run_drives_the_ur5_s_omni_base_and_six_joints_with_the_wholebody_baseline(
    ur5_map, tmp_path, capsys
):
    """Lockstep, 2 s of the linear path: every wholebody tick solves a QP in (vx, vy, ω, q̇_1..6)."""
    argv = ["run", "--robot", "ur5_omni", "--scenario", "linear", "--planner", "wholebody"]
    argv += ["--map", str(ur5_map), "--duration-s", "2", "--no-rrd", "--json", "--out", str(tmp_path)]
    assert main(argv) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["success"] is True and figures["completed"] is True and figures["ticks"] == 2001
    assert math.isfinite(figures["ee_pos_rms_m"]) and math.isfinite(figures["ee_pos_max_m"])
    assert figures["ee_pos_max_m"] < 1e-4  # an ideal plant: computed torque tracks to micrometres
    assert figures["plan_fallbacks"] == {"none": 41}  # no tick dropped its state or failed its solve
    assert figures["manip_min"] > 0


def test_a_unicycle_planner_on_an_omni_base_is_refused_before_anything_runs(tmp_path, capsys):
    assert (
        main(["run", "--robot", "ur5_omni", "--planner", "offset", "--no-rrd", "--out", str(tmp_path)]) == 2
    )
    said = capsys.readouterr().err
    assert re.search(
        r"ur5_omni: its base is 'omni'; planner 'offset'.*irm-grid, irm-learned, wholebody or fixed", said
    )
    assert not (tmp_path / "linear").exists()


def test_a_six_joint_arm_has_no_null_space_and_says_so_once(caplog):
    ur5 = load_robot("ur5_omni")
    tiago = load_robot("tiago")
    sc = load_scenario("linear", tiago)  # any trajectory: the controller is what is checked
    with caplog.at_level(logging.INFO, logger="services.arm.core"):
        arm = ArmController(sc.trajectory, robot=ur5)
    said = [r.getMessage() for r in caplog.records if "no null-space term" in r.getMessage()]
    assert len(said) == 1 and "6 arm joints" in said[0]
    assert not arm.redundant
    meas = ArmMeasurement(0, 0, np.zeros(3), 0.0, 0.0, ur5.q_home, np.zeros(6))
    cmd = arm.step(meas)
    assert cmd.tau.shape == (6,) and np.all(np.isfinite(cmd.tau))
    # the gains of the null space change nothing on a 6-joint arm: there is none
    arm2 = ArmController(sc.trajectory, robot=ur5)
    arm2.gains = type(arm.gains)(alpha=50.0, beta=20.0)
    np.testing.assert_array_equal(arm2.step(meas).tau, arm.step(meas).tau)
    assert ArmController(sc.trajectory, robot=tiago).redundant


def test_the_irm_service_refuses_a_map_of_another_robot(tiago_map):
    with pytest.raises(ServicesError, match=r"(?s)built for robot model .*tiago.*expected .*panda_scout"):
        load_core("grid", map_path=tiago_map)
    load_core("grid", map_path=tiago_map, robot=load_robot("tiago"))  # its own robot's: taken


def test_irmpc_sweep_takes_the_robot_too(tmp_path, capsys):
    argv = ["sweep", "--robot", "ur5_omni", "--planners", "fixed", "--seeds", "1", "--duration-s", "0.5"]
    assert main([*argv, "--jobs", "1", "--json", "--out", str(tmp_path)]) == 0
    runs = json.loads((tmp_path / "linear" / "runs.json").read_text())
    assert [r["success"] for r in runs] == [True] and runs[0]["ticks"] == 501
    assert not (tmp_path / "linear" / "fig3.png").exists()  # Fig. 3 draws the Panda only
    capsys.readouterr()
    assert main(["sweep", "--robot", "ur5_omni", "--planners", "offset", "--out", str(tmp_path)]) == 2
    assert "its base is 'omni'" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["panda_scout", "tiago"])
def test_the_offset_planner_limits_its_commands_to_the_robot_s_base(name):
    robot = load_robot(name)
    core = PlannerCore("offset", 0.05, robot=robot)
    T_far = np.eye(4)
    T_far[0, 3] = 10.0  # far ahead: the command is rate-limited from rest, by the base's acceleration
    ee = EeHorizon(np.array([0, 10**9]), np.stack([T_far, T_far]))
    out = core.step(0, np.zeros(3), np.zeros(2), robot.q_home, ee)
    assert out.v_mps == pytest.approx(robot.base.a_max_mps2 * 0.05, rel=1e-12)


@pytest.mark.parametrize(
    ("name", "notes"),
    [
        ("tiago", ("friction is off for tiago",)),
        ("ur5_omni", ("friction is off for ur5_omni", "localization is off")),
    ],
)
def test_the_realistic_profile_runs_on_the_tiago_and_the_ur5(name, notes, caplog):
    """1 s of linear in process under `realistic` (#18): the robot's own links perturbed, its encoders per
    joint, and each component it cannot have off with one log line (no identified friction; on the UR5's
    omni base no wheel odometry)."""
    with caplog.at_level(logging.WARNING, logger="sim.physics"):
        res = run_inproc(
            "linear", "fixed", RunSettings(seed=0, duration_s=1.0, fidelity="realistic", robot=name)
        )
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == len(notes) and all(n in s for n, s in zip(notes, said, strict=True)), said
    f = res.figures.as_dict()
    assert f["completed"] and f["success"] and f["ticks"] == 1001 and f["fidelity"] == "realistic"
    assert all(math.isfinite(f[k]) for k in ("ee_pos_rms_m", "ee_pos_max_m", "ee_rot_rms_rad", "manip_mean"))
    assert 0 < f["ee_pos_max_m"] < 0.02 and f["collisions"] == 0
    # the sensing reached the controllers: the measured joints differ from the truth, per joint
    st = res.states[-1]
    n = load_robot(name).n_joints
    assert len(st.q) == len(st.q_true) == n and list(st.q) != list(st.q_true)
    print(
        f"{name} realistic, 1 s: EE RMS {f['ee_pos_rms_m'] * 1e6:.1f} um, max {f['ee_pos_max_m'] * 1e6:.1f} um"
    )
