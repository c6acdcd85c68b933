"""No planner reads the truth: the controllers' inputs are the measurements, the metrics the truth."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from schemas import irmpc_pb2 as pb
from services.arm.core import measurement_from_msg
from services.experiments.metrics import compute_figures
from services.sim.core import state_to_msg
from sim.fidelity import load_profile
from sim.physics import SimConfig, SimCore
from sim.robot import load_robot
from sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
TRUTH_FIELDS = {f.name for f in pb.RobotState.DESCRIPTOR.fields if f.name.endswith("_true")}
TRUTH_READERS = {"true_q", "true_base_pose", "true_ee_pose", "true_fields", "has_truth"}
# who may read the truth: the sim and the franka service that fill it (a real arm's state is its own
# truth), the metrics, the replay that shows it
ALLOWED = ("services/sim/", "services/franka/", "services/experiments/metrics.py", "services/replay.py")


def run_messages(profile_name: str, n: int = 300) -> list[pb.RobotState]:
    sc = load_scenario("linear")
    profile = load_profile(profile_name)
    sim = SimCore(
        sc.build_model(), sc.base_start, sc.q_start, SimConfig(seed=1), profile=profile, tool=sc.tool
    )
    msgs = []
    for k in range(n):
        st = sim.step(sim.data.qfrc_bias[sim._vadr_arm].copy(), (0.2, 0.1) if k % 50 == 0 else None)
        msgs.append(state_to_msg(st, pb.RobotState(), profile.name))
    return msgs


def test_truth_fields_are_the_ones_declared():
    assert TRUTH_FIELDS == {
        "q_true", "qd_true", "base_x_true", "base_y_true", "base_yaw_true", "base_v_true", "base_omega_true",
        "base_v_lateral_true", "T_world_ee_true",
    }  # fmt: skip


def test_ideal_messages_carry_the_truth_in_both():
    for m in run_messages("ideal", 50):
        assert list(m.q) == list(m.q_true) and list(m.qd) == list(m.qd_true)
        assert (m.base_x, m.base_y, m.base_yaw) == (m.base_x_true, m.base_y_true, m.base_yaw_true)
        assert m.T_world_ee == m.T_world_ee_true and m.fidelity == "ideal"


def test_the_estimate_s_covariance_is_published_under_realistic_and_none_under_ideal():
    assert all(len(m.base_pose_cov) == 0 for m in run_messages("ideal", 20))
    msgs = run_messages("realistic", 300)
    covs = np.array([m.base_pose_cov for m in msgs]).reshape(-1, 3, 3)
    assert np.all(np.linalg.eigvalsh(covs) > 0.0)  # a covariance: symmetric positive definite
    np.testing.assert_allclose(covs, np.swapaxes(covs, 1, 2), rtol=1e-9, atol=0.0)
    # it is the EKF's own P over the pose, which the fixes keep bounded: its xy σ about the fix noise's
    loc = load_profile("realistic").localization
    sigma_xy = np.sqrt(covs[-1, [0, 1], [0, 1]])
    assert np.all(sigma_xy < 2.0 * loc.fix_noise_xy_m), (sigma_xy, loc.fix_noise_xy_m)


def test_realistic_arm_inputs_differ_from_the_truth_and_metrics_use_the_truth():
    msgs = run_messages("realistic")
    last = msgs[-1]
    assert last.fidelity == "realistic"
    meas = measurement_from_msg(last, 7)  # what the arm service's controller gets
    assert not np.array_equal(meas.q, np.array(last.q_true))
    assert not np.array_equal(meas.qd, np.array(last.qd_true))
    assert tuple(meas.base_pose) != (last.base_x_true, last.base_y_true, last.base_yaw_true)
    assert meas.base_v_mps != last.base_v_true
    assert last.T_world_ee != last.T_world_ee_true
    # the figures depend on the truth alone: scrambling every measured field changes nothing
    sc, robot = load_scenario("linear"), load_robot()
    figs, _ = compute_figures(sc, robot, msgs, planner="x", seed=1)
    scrambled = []
    for m in msgs:
        s = pb.RobotState()
        s.CopyFrom(m)
        s.q[:] = [0.1] * 7
        s.base_x, s.base_y, s.base_yaw = 9.0, 9.0, 1.0
        s.T_world_ee.x = 7.0
        scrambled.append(s)
    figs2, _ = compute_figures(sc, robot, scrambled, planner="x", seed=1)
    assert figs2.as_dict() == figs.as_dict() and figs.fidelity == "realistic"
    # and they are of the truth: scrambling the truth does change them
    for s in scrambled:
        s.T_world_ee_true.x += 0.01
    assert (
        compute_figures(sc, robot, scrambled, planner="x", seed=1)[0].ee_pos_rms_m > figs.ee_pos_rms_m + 5e-3
    )


def truth_reads(path: Path) -> list[str]:
    """`.x_true` attributes, truth-reader calls and truth field names as strings in one module."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and node.attr in TRUTH_FIELDS | TRUTH_READERS:
            found.append(f"{path}:{node.lineno} .{node.attr}")
        elif isinstance(node, ast.Name) and node.id in TRUTH_READERS:
            found.append(f"{path}:{node.lineno} {node.id}")
        elif isinstance(node, ast.alias) and node.name in TRUTH_READERS:
            found.append(f"{path}:{node.lineno} import {node.name}")
        elif isinstance(node, ast.Constant) and node.value in TRUTH_FIELDS:
            found.append(f"{path}:{node.lineno} {node.value!r}")
    return found


def test_no_consumer_reads_the_truth():
    offenders, allowed_hits = [], []
    for path in sorted((ROOT / "services").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        hits = truth_reads(path)
        (allowed_hits if rel.startswith(ALLOWED) else offenders).extend(hits)
    assert not offenders, "modules outside the sim, the metrics and the replay read the truth:\n" + "\n".join(
        offenders
    )
    assert any("metrics.py" in h for h in allowed_hits)  # the scan sees them where they are read
