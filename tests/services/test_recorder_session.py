"""A scripted 10 s session at 1 kHz, recorded by two recorders through a router: one is stopped
cleanly and holds every message published; the other is SIGKILLed and `irmpc record recover` gets
back all but at most the last 100 ms of traffic."""

import collections
import os
import signal
import subprocess
import sys
import time

import pytest
from mcap.reader import NonSeekingReader, make_reader

from tests.procs import ROOT, router, start

LOSS_BOUND_NS = 100_000_000


def _messages(path) -> list[tuple[str, bytes, int]]:
    with open(path, "rb") as f:
        return [(c.topic, m.data, m.log_time) for _, c, m in make_reader(f).iter_messages()]


@pytest.mark.slow
def test_ten_second_session_is_recorded_whole_and_a_killed_recording_recovers(tmp_path):
    full, killed, mended = tmp_path / "full.mcap", tmp_path / "killed.mcap", tmp_path / "mended.mcap"
    with router() as bus:
        with (
            start(["services.cli", "record", "--out", str(full), *bus.client_args()],
                  ready="irmpc recorder: ready", name="recorder-full") as rec_full,
            start(["services.cli", "service", "recorder", "--out", str(killed), *bus.client_args()],
                  ready="irmpc recorder: ready", name="recorder-killed") as rec_killed,
        ):  # fmt: skip
            with start(
                ["services.bus.probe", "session", "--name", "script", "--duration", "10", "--state-hz", "1000",
                 *bus.client_args()],
                ready="irmpc script: ready",
                name="script",
            ) as script:  # fmt: skip
                time.sleep(6.0)
                t_kill_ns = time.time_ns()
                os.kill(rec_killed.pid, signal.SIGKILL)
                assert script.wait(60) == 0, script.output()
                published = script.json_out()["published"]
            time.sleep(0.5)
            assert rec_full.stop(signal.SIGTERM) == 0, rec_full.output()
            rec_killed.popen.wait(timeout=10)

    # every message published is in the clean recording, per key
    with open(full, "rb") as f:
        reader = make_reader(f)
        counts = collections.Counter(c.topic for _, c, _ in reader.iter_messages())
        stats = reader.get_summary().statistics
    assert sum(published.values()) >= 22_000 and published[f"irmpc/{bus.namespace}/sim/state"] == 10_000
    assert {k: counts[k] for k in published} == published
    with open(full, "rb") as f:
        non_seeking = collections.Counter(c.topic for _, c, _ in NonSeekingReader(f).iter_messages())
    assert non_seeking == counts and stats.message_count == sum(counts.values())

    # Rerun's own MCAP import reads it
    rrd = tmp_path / "full.rrd"
    conv = subprocess.run(
        [os.path.join(os.path.dirname(sys.executable), "rerun"), "mcap", "convert", str(full), "-o", str(rrd)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert conv.returncode == 0, conv.stderr
    from rerun.chunk import RrdReader

    columns: dict[str, set[str]] = collections.defaultdict(set)
    for chunk in RrdReader(rrd).stream().to_chunks():
        columns[chunk.entity_path].update(f.name for f in chunk.to_record_batch().schema)
    for key in published:
        assert f"/{key}" in columns, (key, sorted(columns))
    # the Foxglove well-known messages arrive as Rerun archetypes, without this project's code
    assert "Transform3D:translation" in columns[f"/irmpc/{bus.namespace}/sim/tf"]
    assert "InstancePoses3D:translations" in columns[f"/irmpc/{bus.namespace}/mpc/plan_poses"]

    # the killed recording: no footer; recover writes a valid file missing at most the last 100 ms
    rc = subprocess.run(
        [sys.executable, "-m", "services.cli", "record", "recover", str(killed), "-o", str(mended)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert rc.returncode == 0, rc.stderr
    have = collections.Counter((topic, data) for topic, data, _ in _messages(mended))
    assert sum(have.values()) > 10_000
    assert sum(n for (topic, _), n in have.items() if topic.endswith("/sim/state")) > 3_000
    missing = []
    for topic, data, log_time in _messages(full):
        if log_time > t_kill_ns or topic not in published:
            continue  # after the kill, or the recorders' and router's own status
        if have[(topic, data)] > 0:
            have[(topic, data)] -= 1
        else:
            missing.append(log_time)
    oldest_lost_ns = t_kill_ns - min(missing) if missing else 0
    print(f"SIGKILL lost {len(missing)} messages, the oldest {oldest_lost_ns / 1e6:.1f} ms before the kill")
    assert oldest_lost_ns <= LOSS_BOUND_NS, (
        f"lost {len(missing)} messages, up to {oldest_lost_ns / 1e6:.1f} ms"
    )
