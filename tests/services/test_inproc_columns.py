"""The in-process runner without messages (`keep_messages=False`: no RobotState per tick, the figures from
`metrics.StateColumns`) gives the figures of the message path to the bit: the arm's measurement read from
the SimState is the one read back from its message, the columns are the messages' fields, and
compute_figures cleans columns as it cleans messages."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from irm_model.learned import save_weights
from irm_model.network import IrmNet, NetConfig
from schemas import irmpc_pb2 as pb
from services.arm.core import measurement_from_msg, measurement_from_sim
from services.experiments import inproc, metrics
from services.sim.core import SimServiceConfig, build_world, state_to_msg
from sim.robot import load_robot
from sim.scenario import load_scenario

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROBOT = load_robot()
ROOT = Path(__file__).resolve().parents[2]
# the bitcheck's six runs (scenario, planner, fidelity, seed): both base kinds of planner, both backends
RUNS = [
    ("linear", "irm-grid", "realistic", 0),
    ("linear", "irm-learned", "ideal", 0),
    ("linear", "wholebody", "realistic", 3),
    ("spray", "irm-grid", "realistic", 1),
    ("inspection", "irm-learned", "realistic", 2),
    ("linear", "irm-grid", "ideal", 0),
]
DURATION_S = 3.0


@pytest.fixture(scope="module")
def weights_path(tmp_path_factory):
    """A small network for the irm-learned runs (what `irmpc irm train` would write)."""
    torch.manual_seed(0)
    net = IrmNet(NetConfig(hidden=16, depth=1, n_freqs=2))
    with torch.no_grad():
        net.mlp[-1].bias.fill_(2.0)
    path = tmp_path_factory.mktemp("learned") / "learned.safetensors"
    save_weights(net, path, robot_hash=ROBOT.model_hash)
    return path


def _same(a: object, b: object) -> bool:
    """Equal to the bit and of one type (arrays: dtype, shape and bytes; NaN equals NaN)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


@pytest.mark.parametrize("fidelity", ["ideal", "realistic"])
def test_the_measurement_from_the_state_is_the_one_read_back_from_its_message(fidelity):
    world = build_world(
        SimServiceConfig(scenario="spray", clock="lockstep", duration_s=1.0, seed=4, fidelity=fidelity)
    )
    sim, n = world.core, ROBOT.n_joints
    rng = np.random.default_rng(0)
    state, checked = sim.state, 0
    for k in range(300):  # the base turns (lateral slip, accelerations); the arm under random torques
        if k % 20 == 0:
            msg = state_to_msg(state, pb.RobotState(), fidelity)
            a, b = measurement_from_msg(msg, n), measurement_from_sim(state)
            assert a._fields == b._fields
            for name in a._fields:
                assert _same(getattr(a, name), getattr(b, name)), (k, name)
            checked += 1
        state = sim.step(rng.normal(0.0, 2.0, n), (0.3, 0.5) if k % 50 == 0 else None)
    assert checked == 15
    assert (state.meas is not None) == (fidelity == "realistic")  # sensed, or the truth itself


@pytest.mark.parametrize("batch", [7, inproc.STATE_LOG_BATCH])  # copied in batches, and all at the end
def test_the_state_log_holds_the_fields_of_the_messages(batch):
    sc = load_scenario("linear", ROBOT)
    world = build_world(SimServiceConfig(scenario="linear", clock="lockstep", seed=1, fidelity="realistic"))
    sim = world.core
    log = inproc._StateLog(51, ROBOT.n_joints, sim.profile.name, batch=batch)
    msgs = []
    state = sim.state
    for k in range(51):
        log.add(state, 1_000_000 * k)
        msg = state_to_msg(state, pb.RobotState(), sim.profile.name)
        msg.task_time_ns = 1_000_000 * k
        msgs.append(msg)
        state = sim.step(np.zeros(ROBOT.n_joints), (0.2, 0.1))
    got = log.columns()
    _, want, skipped = metrics._clean_messages(msgs, ROBOT.n_joints)
    assert skipped == {} and len(got) == len(want) == 51
    for name in ("tick", "sim_time_ns", "truth", "contacts", "arm_holding", "base_holding", "task_time_ns"):
        assert _same(getattr(got, name), getattr(want, name)), name
    assert got.fidelity == want.fidelity == "realistic"
    a = metrics.compute_figures(sc, ROBOT, msgs, planner="p", seed=1)
    b = metrics.compute_figures(sc, ROBOT, got, planner="p", seed=1)
    assert a == b


def _raw_columns(states: list[pb.RobotState]) -> metrics.StateColumns:
    """The columns of every state as recorded, none left out (the messages' truth fields)."""
    rows = [[*s.q_true, s.base_x_true, s.base_y_true, s.base_yaw_true] for s in states]
    T = [s.T_world_ee_true for s in states]
    ee = [[p.x, p.y, p.z, p.qw, p.qx, p.qy, p.qz] for p in T]
    return metrics.StateColumns(
        np.array([s.tick for s in states], dtype=np.uint64),
        np.array([s.header.sim_time_ns for s in states], dtype=np.int64),
        np.hstack((np.array(rows), np.array(ee))),
        np.array([s.contacts for s in states], dtype=np.int64),
        np.array([s.arm_holding for s in states]),
        np.array([s.base_holding for s in states]),
        np.array([s.task_time_ns for s in states], dtype=np.int64),
        states[0].fidelity,
    )


def test_columns_are_cleaned_as_messages_are():
    """A NaN, a state off the run's clock, one past its end, a repeated tick, two out of order and
    contacts, holds and a task that lags: the same figures (and reasons) from the columns."""
    sc = load_scenario("linear", ROBOT)
    rng = np.random.default_rng(3)
    states = []
    for k in range(40):
        m = pb.RobotState(tick=k, fidelity="realistic", contacts=int(k in (5, 6, 20)))
        m.header.sim_time_ns = k * 1_000_000
        m.arm_holding, m.base_holding = k % 7 == 0, k % 5 == 0
        m.task_time_ns = max(0, k - 3) * 1_000_000
        m.q_true.extend(rng.uniform(ROBOT.q_lower, ROBOT.q_upper).tolist())
        m.q.extend(m.q_true)
        ref = sc.trajectory.sample(k * 1e-3)
        T = m.T_world_ee_true
        T.x, T.y, T.z = (ref.pos_m + rng.normal(0.0, 1e-3, 3)).tolist()
        T.qw, T.qx, T.qy, T.qz = ref.quat_wxyz.tolist()
        m.base_x_true, m.base_y_true = 0.01 * k, 0.002 * k
        states.append(m)
    states[9].q_true[2] = math.nan
    states[12].header.sim_time_ns += 7  # not one of the sim's states
    states[30].tick, states[30].header.sim_time_ns = 99, 99 * 1_000_000  # past the run's end
    states.insert(15, states[14])  # a tick twice
    states[21], states[22] = states[22], states[21]  # out of order
    torques = metrics.TorqueTimes(list(range(0, 40, 2)), [max(0, k - 3) * 1_000_000 for k in range(0, 40, 2)])
    for kwargs in ({}, {"torques": torques}):
        a, sa = metrics.compute_figures(sc, ROBOT, states, planner="p", seed=0, expected_ticks=39, **kwargs)
        b, sb = metrics.compute_figures(
            sc, ROBOT, _raw_columns(states), planner="p", seed=0, expected_ticks=39, **kwargs
        )
        assert a.skipped_samples == {
            "state_non_finite": 1,
            "state_inconsistent_time": 1,
            "state_tick_out_of_range": 1,
            "state_duplicate_tick": 1,
        }
        assert asdict(a) == asdict(b) and sa == sb
        assert a.collisions == 2 and a.arm_hold_ticks > 0 and a.base_hold_ticks > 0


def test_columns_that_do_not_fit_are_refused():
    n = 3
    good = dict(
        tick=np.arange(n, dtype=np.uint64),
        sim_time_ns=np.arange(n, dtype=np.int64),
        truth=np.zeros((n, ROBOT.n_joints + 10)),
        contacts=np.zeros(n, dtype=np.int64),
        arm_holding=np.zeros(n, dtype=bool),
        base_holding=np.zeros(n, dtype=bool),
        task_time_ns=np.zeros(n, dtype=np.int64),
    )
    with pytest.raises(ValueError, match=r"StateColumns.contacts needs 3 values"):
        metrics.StateColumns(**{**good, "contacts": np.zeros(2)})
    with pytest.raises(ValueError, match=r"StateColumns.truth needs \(3, joints \+ 10\)"):
        metrics.StateColumns(**{**good, "truth": np.zeros((2, 17))})
    short = metrics.StateColumns(**{**good, "truth": np.zeros((n, 16))})
    with pytest.raises(ValueError, match=r"needs 7 joints \+ 10"):
        metrics.compute_figures(load_scenario("linear", ROBOT), ROBOT, short, planner="p", seed=0)


# One run in a fresh process: a run's last bits may depend on what ran before it in the process (seen
# after other tests' runs, whatever the mode), so each mode's run starts from the same history.
_RUN_ONE = """
import json, sys, torch
from dataclasses import asdict
from services.experiments.inproc import run_inproc
from services.experiments.runner import RunSettings
torch.set_num_threads(1)
scenario, planner, fidelity, seed, grid, weights, duration_s, keep = json.loads(sys.argv[1])
settings = RunSettings(seed=seed, duration_s=duration_s, fidelity=fidelity, irm_map=grid, irm_weights=weights)
res = run_inproc(scenario, planner, settings, keep_messages=keep)
figures = asdict(res.figures)
for wall_clock in ("solve_ms_median", "solve_ms_p99"):  # the QP's solve time is not the run's
    del figures[wall_clock]
print(json.dumps({"figures": figures, "series": asdict(res.series), "states": len(res.states),
                  "sim_time_s": res.sim_time_s, "clock": res.clock_counters}))
"""


def _run_in_a_fresh_process(keep_messages: bool, *args: object) -> dict:
    argv = json.dumps([*args, keep_messages])
    out = subprocess.run(
        [sys.executable, "-c", _RUN_ONE, argv], capture_output=True, text=True, check=True, cwd=ROOT
    )
    return json.loads(out.stdout.splitlines()[-1])  # JSON floats are repr's: to the bit


@pytest.mark.slow
@pytest.mark.parametrize(("scenario", "planner", "fidelity", "seed"), RUNS)
def test_a_run_without_messages_has_the_figures_of_one_with_them(
    scenario, planner, fidelity, seed, small_map_path, weights_path
):
    args = (scenario, planner, fidelity, seed, str(small_map_path), str(weights_path), DURATION_S)
    with_msgs = _run_in_a_fresh_process(True, *args)
    without = _run_in_a_fresh_process(False, *args)
    assert with_msgs["states"] == int(DURATION_S * 1000) + 1 and without["states"] == 0
    assert with_msgs["figures"]["ticks"] == with_msgs["states"]
    del with_msgs["states"], without["states"]
    assert json.dumps(with_msgs) == json.dumps(without)  # as text: -0.0 is not 0.0, NaN is NaN
