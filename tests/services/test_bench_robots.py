"""`irmpc bench NAME --robot R` (#18): the benches time the robot they are given (its joint count, its base,
its scenario start), report it as `robot`, and a bad robot or a scenario without its start is a clear error."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from services.bench import mpc as bench_mpc
from sim.scenario import scenario_path


def irmpc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=300
    )


def mpc_bench(*argv: str) -> dict:
    parser = argparse.ArgumentParser()
    bench_mpc.add_arguments(parser)
    return bench_mpc.run(parser.parse_args(["--irm", "analytic", "--ticks", "12", "--runs", "1", *argv]))


def test_bench_kinematics_times_the_ur5s_six_joints():
    out = irmpc(
        "bench", "kinematics", "--robot", "ur5_omni", "--json",
        "--single-iters", "200", "--batch-reps", "1", "--no-compile",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["robot"] == "ur5_omni" and res["n_joints"] == 6
    assert res["single_step_us"]["median"] > 0 and res["batched_samples_per_s"]["b10000"] > 0


def test_bench_mpc_runs_the_tiago_and_the_default_robot():
    tiago = mpc_bench("--robot", "tiago")
    assert tiago["robot"] == "tiago" and tiago["plant"] == "ideal unicycle, 20 substeps a tick"
    assert tiago["statuses"] == {"solved": 12} and tiago["ticks"] == 12 - bench_mpc.WARMUP_TICKS
    default = mpc_bench()
    assert default["robot"] == "panda_scout"
    # the Tiago starts elsewhere on linear (its own [robots.tiago.start]), so its base travels otherwise
    assert tiago["base_path_m"] != default["base_path_m"]


def test_bench_mpc_drives_the_ur5s_omni_base_with_the_omni_plant():
    res = mpc_bench("--robot", "ur5_omni")
    assert res["robot"] == "ur5_omni" and res["plant"] == "ideal omni, 20 substeps a tick"
    assert res["statuses"] == {"solved": 12}


def test_bench_with_a_bad_robot_names_the_flag_and_the_shipped_robots():
    out = irmpc("bench", "kinematics", "--robot", "no_such_robot", "--json")
    assert out.returncode == 2
    assert "--robot no_such_robot" in out.stderr and "panda_scout" in out.stderr and "tiago" in out.stderr
    assert "Traceback" not in out.stderr


def test_bench_on_a_scenario_without_the_robots_start_is_a_clear_error(tmp_path):
    # linear without its per-robot starts: [start] is the Panda's 7 angles, the UR5 has 6 joints
    text = scenario_path("linear").read_text().split("[robots.")[0]
    scenario = tmp_path / "panda_only.toml"
    scenario.write_text(text)
    out = irmpc("bench", "mpc", "--robot", "ur5_omni", "--scenario", str(scenario), "--irm", "analytic")
    assert out.returncode == 2, out.stderr
    assert "--robot ur5_omni" in out.stderr and "[robots.ur5_omni.start]" in out.stderr
    assert "Traceback" not in out.stderr
