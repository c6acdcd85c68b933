"""`irmpc bench bus --json` runs end to end and reports the figures the acceptance names."""

import json
import subprocess
import sys

import pytest

from tests.procs import ROOT


@pytest.mark.slow
def test_bench_bus_json_has_the_figures():
    run = subprocess.run(
        [sys.executable, "-m", "services.cli", "bench", "bus", "--json", "--quick"],
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    figures = json.loads(run.stdout)
    for mode in ("peer", "router"):
        lat = figures["latency_us"][mode]
        assert 0 < lat["median"] <= lat["p99"], (mode, lat)
        assert lat["received"] == lat["sent"]
    rec = figures["recorder"]
    assert rec["msgs_per_s"] > 0 and 0 < rec["cpu_share"] < 2.0
    assert rec["flood_recorded"] == rec["flood_published"]
