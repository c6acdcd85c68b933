"""`irmpc bench faults` on real runs: the arm, and the recorder, SIGKILLed mid-run and restarted (one
fault per run, short runs)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.procs import ROOT

KEYS = {"fault", "hold_ms", "resume_ms", "messages_lost"}


def _bench(
    fault: str, tmp_path, timeout_s: float, duration_s: str, kill_after_s: str, restart_after_s: str
) -> dict:
    """`irmpc bench faults --json` for one fault, as a user runs it; its one row."""
    argv = [sys.executable, "-m", "services.cli", "bench", "faults", "--json", "--faults", fault]
    argv += ["--duration-s", duration_s, "--kill-after-s", kill_after_s, "--restart-after-s", restart_after_s]
    proc = subprocess.run(
        [*argv, "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=timeout_s
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (row,) = json.loads(proc.stdout)["faults"]
    return row


@pytest.mark.slow
def test_arm_kill_stands_the_lockstep_sim_until_the_arm_is_back_and_the_run_tracks_as_unmolested(tmp_path):
    arm = _bench("arm", tmp_path, 120, "8", "0.5", "1.2")
    why = json.dumps(arm, indent=1)  # the whole row: pytest cuts a dict short
    assert KEYS <= set(arm) and arm["fault"] == "sigkill:arm"
    # the sim stepped no tick without its arm: nothing held, sim time stood while the arm restarted
    assert arm["hold_ms"] is None and arm["sim_arm_hold_events"] == 0, why
    assert arm["stood_wall_ms"] is not None and arm["stood_wall_ms"] >= 1000.0, why  # restart after 1.2 s
    assert arm["states_resent"] >= 1, why  # the states the restarted arm owed answers to
    assert arm["messages_lost"] == 0
    assert arm["ticks"] == 8001, why  # the sim ran every tick
    assert arm["success"] and arm["ee_pos_rms_m"] < 5e-3, why
    assert arm["killed_exit_code"] == -9
    assert arm["exit_codes"] == {"sim": 0, "recorder": 0, "arm": 0, "planner": 0}, why


@pytest.mark.slow
def test_recorder_kill_loses_at_most_100_ms_of_states(tmp_path):
    """The restarted recorder fetches what the publishers cached while it was down (Zenoh advanced
    pub/sub); read back from the real MCAP files, the merged states have no gap over 100 ms worth."""
    from services.experiments.runner import read_recordings
    from services.faults import StateSample, lost_in

    rec = _bench("recorder", tmp_path, 180, "8", "1.0", "1.0")
    assert KEYS <= set(rec) and rec["fault"] == "sigkill:recorder"
    assert rec["hold_ms"] is None and rec["resume_ms"] is None, rec  # the robot never needed to hold
    assert rec["messages_lost"] <= 100, rec  # 100 ms at 1 kHz
    assert rec["killed_exit_code"] == -9 and rec["completed"], rec
    assert rec["recorder"]["from_history"] > 0, rec  # the restarted one did fetch the cached samples
    # read back independently from the files the bench kept
    files = [tmp_path / "recorder" / name for name in rec["recordings"]]
    assert len(files) == 2 and all(f.is_file() for f in files), files
    merged, _ = read_recordings(files, "robot0")
    states = merged.get("sim/state")
    samples = [StateSample(s.header.wall_time_ns, s.header.seq, False, False) for s in states]
    assert lost_in(samples) == rec["messages_lost"]
    seqs = [s.header.seq for s in states]
    assert len(seqs) == len(set(seqs)), "a state recorded twice"
    assert seqs == sorted(seqs)  # one sim, in order across both files
    assert seqs[0] == 0 and seqs[-1] + 1 == len(seqs) + rec["messages_lost"]


@pytest.mark.slow
def test_router_kill_holds_resumes_and_the_recording_recovers(tmp_path):
    """Every service a client of a router process, realtime clock: the router SIGKILLed and restarted;
    the arm holds on its 5 ms watchdog, tracking resumes once the clients are back, and the states
    published meanwhile are fetched from the sim's cache."""
    router = _bench("router", tmp_path, 240, "12", "2.0", "0.5")
    assert KEYS <= set(router) and router["fault"] == "sigkill:router"
    assert router["bus"] == "router" and router["clock"] == "realtime", router
    why = json.dumps(router, indent=1)
    assert router["hold_ms"] is not None and 0 <= router["hold_ms"] <= 10.0, why
    assert router["resume_ms"] is not None and router["resume_ms"] > router["hold_ms"], why
    assert router["messages_lost"] <= 100, why
    assert router["killed_exit_code"] == -9 and router["completed"], why
    assert router["exit_codes"] == {"router": 0, "sim": 0, "recorder": 0, "arm": 0, "planner": 0}, why
    # the report says what happened and when
    events = [e["event"] for e in router["timeline"]]
    assert events[0].startswith("SIGKILL router") and "router ready" in events, why
    assert any(e.endswith("holding") for e in events) and "tracking resumed" in events, why
    assert [e["wall_ms"] for e in router["timeline"]] == sorted(e["wall_ms"] for e in router["timeline"])


@pytest.mark.slow
def test_sim_kill_resumes_from_its_checkpoint_and_loses_nothing(tmp_path):
    """The SIGKILLed sim, started again, goes on from its last checkpoint (every 100 ticks): the others
    stay up, the run completes, the state stream (read back from the MCAP) has every tick and no seq gap."""
    sim = _bench("sim", tmp_path, 180, "10", "1.0", "0.5")
    assert KEYS <= set(sim) and sim["fault"] == "sigkill:sim"
    assert sim["killed_exit_code"] == -9 and sim["completed"], sim
    assert sim["exit_codes"] == {"sim": 0, "recorder": 0, "arm": 0, "planner": 0}, sim
    assert sim["messages_lost"] == 0 and sim["seq_gaps"] == 0, sim
    # the ticks between the checkpoint and the kill come twice: at most one checkpoint interval
    assert 10001 <= sim["ticks"] <= 10001 + 100, sim
    assert sim["resume_ms"] is not None, sim


@pytest.mark.slow
def test_mpc_kill_pauses_the_task_and_the_run_still_succeeds(tmp_path, small_map_path):
    """A killed MPC pauses the task (the arm holds the reference, the base stops) until the restarted
    one is back; the run's EE error stays that of an unmolested run, nothing recorded is lost."""
    from services.replay import read_run

    argv = [sys.executable, "-m", "services.cli", "bench", "faults", "--json", "--faults", "mpc"]
    argv += ["--duration-s", "40", "--kill-after-s", "2", "--restart-after-s", "1"]
    argv += ["--map", str(small_map_path)]
    proc = subprocess.run(
        [*argv, "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (row,) = json.loads(proc.stdout)["faults"]
    why = json.dumps(row, indent=1)
    assert row["fault"] == "sigkill:mpc" and row["planner"] == "irm-grid", why
    assert row["hold_ms"] is not None and row["hold_ms"] <= 150.0, why  # the base's 100 ms watchdog
    assert row["resume_ms"] is not None and row["resume_ms"] > row["hold_ms"], why  # the MPC came back
    assert row["success"] and row["completed"] and row["ee_pos_rms_m"] < 0.005, why
    assert row["messages_lost"] == 0 and row["seq_gaps"] == 0, why
    assert row["exit_codes"] == {"sim": 0, "recorder": 0, "arm": 0, "irm": 0, "mpc": 0}, why
    # the recording read back as `irmpc replay` reads it: every state once, in order
    seqs = [s.header.seq for s in read_run(tmp_path / "mpc" / "run.mcap", "robot0").get("sim/state")]
    assert seqs == list(range(len(seqs))) and len(seqs) == row["states_published"], why
