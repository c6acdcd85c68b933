"""The foundation's commands, run as a user would: `irmpc info`, `irmpc kin`, `irmpc bench kinematics`."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sim.kinematics import ArmKinematics, T_world_base
from sim.robot import load_robot


def irmpc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_info_json_has_joints_limits_and_mount():
    out = irmpc("info", "--json")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    robot = load_robot()
    assert [j["name"] for j in info["arm_joints"]] == [f"panda_joint{i}" for i in range(1, 8)]
    assert [j["upper_rad"] for j in info["arm_joints"]] == robot.q_upper.tolist()
    np.testing.assert_allclose(info["T_base_armbase"], robot.T_base_armbase)
    assert info["model_hash"] == robot.model_hash
    assert info["base"]["v_max_mps"] == robot.base.v_max_mps


def test_kin_json_matches_the_library():
    q = [0.1, -0.5, 0.2, -2.0, 0.3, 1.8, 0.4]
    out = irmpc("kin", "--q", ",".join(map(str, q)), "--base", "1.5,-0.5,0.7", "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    state = ArmKinematics().compute(np.array(q))
    np.testing.assert_allclose(res["T_armbase_ee"], state.T_armbase_ee, atol=1e-12)
    T_world = T_world_base(1.5, -0.5, 0.7) @ load_robot().T_base_armbase @ state.T_armbase_ee
    np.testing.assert_allclose(res["T_world_ee"], T_world, atol=1e-12)
    assert np.array(res["jacobian"]).shape == (6, 7)
    assert res["manipulability"] == pytest.approx(state.manipulability)
    np.testing.assert_allclose(res["manipulability_grad"], state.manipulability_grad)
    assert res["outside_joint_limits"] == []


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--q", "0,1,2"], "--q must be 7"),
        (["--q", "0,0,0,nan,0,0,0"], "finite"),
        (["--q", "0,0,0,-1,0,1,0", "--base", "1,2"], "--base must be 3"),
    ],
)
def test_kin_bad_input_is_a_clear_error(args, message):
    out = irmpc("kin", *args)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr


def test_kin_warns_outside_joint_limits():
    out = irmpc("kin", "--q", "0,0,0,0.5,0,1,0", "--json")
    assert out.returncode == 0
    assert json.loads(out.stdout)["outside_joint_limits"] == ["q4=0.5000 not in [-3.0718, -0.0698]"]


def test_bench_kinematics_reports_the_contract_keys():
    out = irmpc("bench", "kinematics", "--json", "--single-iters", "300", "--batch-reps", "1", "--no-compile")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    for key in ("median", "p99"):
        assert res["single_step_us"][key] > 0
    for key in ("b10000", "b100000"):
        assert res["batched_samples_per_s"][key] > 0
