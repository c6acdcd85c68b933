"""`irmpc bench faults` on a real run: the arm SIGKILLed mid-run and restarted (one fault, a short run)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from services.procs import ROOT

KEYS = {"fault", "hold_ms", "resume_ms", "messages_lost"}


@pytest.mark.slow
def test_arm_kill_holds_within_the_watchdog_and_resumes(tmp_path):
    argv = [sys.executable, "-m", "services.cli", "bench", "faults", "--json", "--faults", "arm"]
    argv += [
        "--duration-s",
        "30",  # without an arm the lockstep sim runs far faster than real time: cover the restart
        "--kill-after-s",
        "0.5",
        "--restart-after-s",
        "1.2",
        "--out",
        str(tmp_path),
    ]
    proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = json.loads(proc.stdout)
    (arm,) = out["faults"]
    assert KEYS <= set(arm) and arm["fault"] == "sigkill:arm"
    # the sim holds the arm 5 ms (sim time) after its last torque
    assert arm["hold_ms"] is not None and 0 < arm["hold_ms"] <= 10.0, arm
    assert (
        arm["resume_ms"] is not None and math.isfinite(arm["resume_ms"]) and arm["resume_ms"] > arm["hold_ms"]
    )
    assert arm["messages_lost"] == 0
    assert arm["ticks"] == 30001, arm  # the sim ran every tick
    assert arm["killed_exit_code"] == -9
    assert arm["exit_codes"] == {"sim": 0, "recorder": 0, "arm": 0, "planner": 0}, arm
