"""`irmpc launch` supervising real children over TLS + ACL: restart after SIGKILL, restart of a hung
(SIGSTOPped) child found by its missing liveliness token, and a clean stop on SIGTERM."""

import json
import os
import re
import signal
import time

import pytest

from tests.procs import free_port, start, unique_namespace

MANIFEST = """
[deployment]
namespace = "{robot}"
security = "tls"
certs = "{certs}"
run_dir = "{run_dir}"

[router]
listen = ["tls/127.0.0.1:{port}"]
connect = ["tls/127.0.0.1:{port}"]

[hosts.ops]
services = ["router", "recorder"]

[services.recorder]
args = ["--out", "rec.mcap"]

[supervise]
backoff_initial_s = 0.2
start_timeout_s = 60
alive_timeout_s = 1.0
stop_timeout_s = 5
"""


def _pid(line: str) -> int:
    return int(re.search(r"pid (\d+)", line).group(1))


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie is gone for our purposes: it runs nothing
    with open(f"/proc/{pid}/stat") as f:
        return f.read().split(") ", 1)[1].startswith("Z")


def _wait_after(proc, after: str, line: str, timeout_s: float = 60.0) -> None:
    """Wait for a stdout line equal to `line` that comes after the first line containing `after`."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        out = list(proc.stdout)
        start_i = next((i for i, x in enumerate(out) if after in x), None)
        if start_i is not None and line in out[start_i:]:
            return
        time.sleep(0.05)
    raise TimeoutError(f"no {line!r} after {after!r} within {timeout_s} s\n{proc.output()}")


@pytest.fixture
def launched(certs, tmp_path):
    robot = unique_namespace("ln")
    path = tmp_path / "m.toml"
    path.write_text(
        MANIFEST.format(robot=robot, certs=certs.path, run_dir=tmp_path / "run", port=free_port())
    )
    with start(
        ["services.cli", "launch", str(path), "--host", "ops"],
        ready=r"irmpc launch: ready",
        timeout_s=90,
        name="launch",
    ) as proc:
        yield proc, tmp_path / "run" / "ops" / "events.jsonl"


def test_sigkilled_child_is_restarted_and_its_token_comes_back(launched):
    proc, events = launched
    first = _pid(proc.wait_line(r"recorder started pid \d+"))
    router = _pid(proc.wait_line(r"router started pid \d+"))
    os.kill(first, signal.SIGKILL)
    proc.wait_line(r"recorder exited pid \d+ rc -9 restart in")
    second = _pid(proc.wait_line(r"recorder restarted pid \d+", timeout_s=30))
    assert second != first
    # liveliness back: a "recorder alive" event after the restart
    _wait_after(proc, f"recorder restarted pid {second}", "irmpc launch: recorder alive liveliness token")
    assert not _gone(router), "the router is untouched"

    proc.stop(signal.SIGTERM, timeout_s=60)
    assert proc.popen.returncode == 0, proc.output()
    assert _gone(second) and _gone(router)
    kinds = [json.loads(x)["what"] for x in events.read_text().splitlines()]
    assert kinds[-1] == "stopped" and "restarted" in kinds


def test_hung_child_is_found_by_its_missing_token_and_restarted(launched):
    proc, _events = launched
    pid = _pid(proc.wait_line(r"recorder started pid \d+"))
    os.kill(pid, signal.SIGSTOP)  # hung: socket open, nothing answers; the router drops it after the lease
    proc.wait_line(r"recorder lost liveliness token", timeout_s=30)
    proc.wait_line(r"recorder hung pid \d+ no liveliness token", timeout_s=30)
    new = _pid(proc.wait_line(r"recorder restarted pid \d+", timeout_s=30))
    assert new != pid and _gone(pid)
    proc.stop(signal.SIGTERM, timeout_s=60)
    assert _gone(new)


def test_sigterm_stops_every_child(launched):
    proc, _events = launched
    pids = [_pid(proc.wait_line(rf"{name} started pid \d+")) for name in ("router", "recorder")]
    assert proc.stop(signal.SIGTERM, timeout_s=60) == 0
    assert all(_gone(p) for p in pids)
    assert any("recorder stopping" in line for line in proc.stdout)
    assert proc.stdout.index(next(x for x in proc.stdout if "router stopping" in x)) > proc.stdout.index(
        next(x for x in proc.stdout if "recorder stopping" in x)
    ), "the router is stopped last"
