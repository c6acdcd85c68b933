"""A run's recording read back whatever it holds: odd samples skipped and counted, never a crash;
a restarted recorder's segments read as one; the recorder's missed count from sequence numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas import codec
from schemas import irmpc_pb2 as pb
from schemas.registry import key
from services.experiments.metrics import compute_figures
from services.recorder.core import McapRecorder, SeqCoverage, next_segment, segments_of
from services.replay import read_recording, read_run
from sim.robot import load_robot
from sim.scenario import load_scenario

ROBOT = load_robot()
SC = load_scenario("linear")
STATE_KEY = key("robot0", "sim/state")
ENC = codec.encoding_for(pb.RobotState)


def _state(tick: int, seq: int | None = None) -> pb.RobotState:
    """A state on the trajectory at tick (EE error 0), stamped like the sim's."""
    ref = SC.trajectory.sample(min(tick, 10**6) * 1e-3)
    m = pb.RobotState(tick=tick)
    m.header.sim_time_ns = tick * 1_000_000
    m.header.seq = tick if seq is None else seq
    m.header.wall_time_ns = 1_000_000_000 + tick
    m.header.source = "sim"
    m.q.extend(ROBOT.q_home.tolist())
    m.T_world_ee.x, m.T_world_ee.y, m.T_world_ee.z = ref.pos_m
    m.T_world_ee.qw, m.T_world_ee.qx, m.T_world_ee.qy, m.T_world_ee.qz = ref.quat_wxyz
    return m


def _write(path, msgs, *, restamp: bool = False) -> McapRecorder:
    with McapRecorder(path) as rec:
        for i, m in enumerate(msgs):
            if restamp and not isinstance(m, bytes):
                m.header.wall_time_ns = 1_000_000_000 + i  # published as it came: logged in this order
            payload = m if isinstance(m, bytes) else m.SerializeToString()
            rec.write(STATE_KEY, payload, ENC, recv_ns=1_000_000_000 + i)
    return rec


def test_odd_samples_are_skipped_and_counted_and_the_figures_stand(tmp_path):
    good = [_state(k) for k in range(10)]
    short = _state(10)
    del short.q[:]  # no joint angles: the "(0,) into (7,)" of the issue
    nan = _state(11)
    nan.q[2] = math.nan
    huge = _state(12)
    huge.q[0] = 1e308
    huge.T_world_ee.x = math.inf
    dup = _state(5)
    ahead = _state(10**9)  # a stray state far ahead, consistent in itself
    wrong = _state(4)
    wrong.tick = 1_500  # a tick that is not its sim time
    late = _state(10)  # logged after the others (a cache fetch): put back in order, kept
    odd = [short, nan, huge, dup, b"\x08\xff\xff\xff\xff\xff\xff\xff\xff\xff\x01garbage", ahead, wrong]
    odd.append(late)
    path = tmp_path / "run.mcap"
    _write(path, good + odd, restamp=True)
    rec = read_recording(path, "robot0")
    assert rec.skipped_by_reason == {"rejected": 1}, rec.skipped_by_reason  # the bytes, kept raw
    fig, series = compute_figures(
        SC, ROBOT, rec.get("sim/state"), planner="t", seed=0, expected_ticks=11, skipped=rec.skipped_by_reason
    )
    assert fig.skipped_samples == {
        "rejected": 1,
        "state_q_length": 1,
        "state_non_finite": 2,
        "state_duplicate_tick": 1,
        "state_tick_out_of_range": 1,
        "state_inconsistent_time": 1,
    }, fig.skipped_samples
    assert fig.ticks == 11 and fig.completed  # ticks 0..10, the late one in its place
    assert series.t_s == sorted(series.t_s)
    assert fig.ee_pos_max_m < 1e-9  # every state kept is on the reference
    assert all(math.isfinite(v) for v in (fig.ee_pos_rms_m, fig.manip_mean, fig.sigma_min_min))
    assert fig.no_data_reason is None and len(series.t_s) >= 1


def test_a_recording_without_a_usable_state_says_so_and_does_not_succeed(tmp_path):
    short = _state(0)
    del short.q[:]
    _write(tmp_path / "run.mcap", [short])
    rec = read_recording(tmp_path / "run.mcap", "robot0")
    fig, _ = compute_figures(SC, ROBOT, rec.get("sim/state"), planner="t", seed=0)
    assert not fig.success and not fig.completed and fig.ticks == 0
    assert "no usable sim/state" in fig.no_data_reason and fig.skipped_samples == {"state_q_length": 1}


def test_a_restarted_recorder_writes_the_next_segment_and_they_read_as_one(tmp_path):
    first = tmp_path / "run.mcap"
    assert next_segment(first) == first
    _write(first, [_state(k) for k in range(0, 6)])
    second = next_segment(first)
    assert second == tmp_path / "run.1.mcap"
    # the restarted recorder fetched ticks 4..5 again from the sim's cache, then live ones
    _write(second, [_state(k) for k in range(4, 10)])
    (tmp_path / "run.recovered.mcap").write_bytes(b"")  # a mended file is no segment
    (tmp_path / "run.01.mcap").write_bytes(b"")
    assert segments_of(first) == [first, second]
    assert next_segment(first) == tmp_path / "run.2.mcap"
    rec = read_run(first, "robot0")
    assert [s.tick for s in rec.get("sim/state")] == list(range(10))
    assert rec.skipped_by_reason == {"duplicate": 2}
    # the first file alone is still what it was: never overwritten
    assert [s.tick for s in read_recording(first, "robot0").get("sim/state")] == list(range(6))


def test_the_missed_count_is_the_seq_numbers_never_recorded():
    cov = SeqCoverage()
    for seq in [0, 1, 2, 5, 6, 9]:
        cov.add("k", "sim", seq)
    assert cov.missed() == 4 and cov.missed_by_key() == {"k": 4}
    for seq in [4, 3, 7, 8]:  # fetched later from a cache: the gaps close
        cov.add("k", "sim", seq)
    assert cov.missed() == 0
    cov.add("k", "sim", 5)
    cov.add("k", "sim", 0)  # the first of a run that goes on
    assert cov.repeats == 2 and cov.missed() == 0
    rnd = SeqCoverage()  # any order, repeats included: never negative, exactly the numbers not seen
    order = np.random.default_rng(0).integers(0, 200, size=400)
    for seq in order:
        rnd.add("k", "s", int(seq))
    seen = set(order.tolist())
    assert rnd.missed() == max(seen) - min(seen) + 1 - len(seen)
    assert rnd.repeats == len(order) - len(seen)
    cov.add("other", "arm", 10)  # another key and source: its own numbers
    cov.add("other", "arm", 12)
    assert cov.missed_by_key() == {"other": 1}


def test_the_recorder_counts_seq_gaps_per_key(tmp_path):
    rec = _write(tmp_path / "r.mcap", [_state(k) for k in (0, 1, 2, 7, 8)])
    assert rec.seqs.missed() == 4


@pytest.mark.parametrize("n", [1, 3])
def test_segment_names_follow_the_first(tmp_path, n):
    first = tmp_path / "x.mcap"
    for _ in range(n):
        next_segment(first).write_bytes(b"")
    assert [p.name for p in segments_of(first)] == ["x.mcap"] + [f"x.{i}.mcap" for i in range(1, n)]
    assert np.all([p.is_file() for p in segments_of(first)])


def test_a_recorder_started_again_on_the_same_out_writes_a_segment_and_keeps_the_first(tmp_path):
    """The recorder process itself, twice with `--out run.mcap`: the second writes run.1.mcap; both
    read back, and `read_run` reads them as one."""
    import subprocess
    import sys

    from services.procs import ROOT

    out = tmp_path / "run.mcap"
    for _ in range(2):
        res = subprocess.run(
            [sys.executable, "-m", "services.registry", "recorder", "--out", str(out), "--duration", "0.5"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert res.returncode == 0, res.stderr
    assert segments_of(out) == [out, tmp_path / "run.1.mcap"]
    assert "to " + str(tmp_path / "run.1.mcap") in res.stderr
    first, both = read_recording(out), read_run(out)
    # each recorder recorded its own last status: the first file's is still there, and both are in the run
    assert len(first.get("recorder/status")) >= 1
    assert len(both.get("recorder/status")) > len(first.get("recorder/status"))


def test_task_times_hold_over_ticks_without_a_torque_when_the_task_stood_still():
    from services.experiments.metrics import task_times_s

    states = [_state(k) for k in range(10)]
    ms = 1_000_000

    def torque(tick: int, task_ms: int) -> pb.ArmTorque:
        return pb.ArmTorque(for_tick=tick, task_time_ns=task_ms * ms)

    # torques for 0..2, none for 3..6 (a router down), then 7.. with the task 4 ms behind
    torques = [torque(k, k) for k in range(3)] + [torque(k, k - 4) for k in range(7, 9)]
    got = np.round(task_times_s(states, torques) * 1e3, 9).tolist()
    assert got == [0, 1, 2, 3, 3, 3, 3, 3, 4, 5]  # runs on to 3 (b's), stands; after the last: on
    assert task_times_s(states, []).tolist() == [s.header.sim_time_ns * 1e-9 for s in states]


def test_an_arm_down_to_the_end_of_the_run_leaves_the_task_where_the_sim_echoes_it():
    """After the last torque the task runs on with sim time only up to the states' own task_time_ns (the
    sim's echo of the newest torque's): an arm killed near the end paused the task (the EE error of the
    held robot is against the paused reference, not one that drives off at the trajectory's speed)."""
    from services.experiments.metrics import task_times_s

    ms = 1_000_000
    states = [_state(k) for k in range(10)]
    for k, s in enumerate(states):
        s.task_time_ns = min(k, 5) * ms if k >= 2 else 0  # the sim echoes torque 5's time from then on
    torques = [pb.ArmTorque(for_tick=k, task_time_ns=k * ms) for k in range(6)]  # the arm dies after 5
    got = np.round(task_times_s(states, torques) * 1e3, 9).tolist()
    assert got == [0, 1, 2, 3, 4, 5, 5, 5, 5, 5]
