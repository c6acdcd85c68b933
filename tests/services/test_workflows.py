"""The workflows as a user meets them: a run says where its bus is and which IRM files it uses, and
`irmpc irm switch` finds the run by itself and returns fast; the README's Workflow 2 lines, pasted
beside a running `irmpc run`, swap the backend and back."""

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from irm_model.grid import GridMap
from irm_model.learned import save_weights
from irm_model.network import IrmNet, NetConfig
from irm_model.sampling import build_grid
from irm_model.storage import save_grid
from services.bus import BusConfig, open_session, subscribe
from services.bus.sessions import SESSION_FILE, SessionInfo, announce, live_sessions
from services.experiments.artifacts import choose_irm_artifacts
from sim.robot import load_robot
from tests.maps import tiny_build_config

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
ROBOT = load_robot()


@pytest.fixture
def sessions(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "sessions"
    monkeypatch.setenv("IRMPC_SESSIONS", str(folder))
    return folder


@pytest.fixture(scope="module")
def irm_files(tmp_path_factory) -> Path:
    """A small map and a small network for it (what `irm build` / `irm train` would write)."""
    d = tmp_path_factory.mktemp("irm_files")
    torch.manual_seed(0)
    cfg = tiny_build_config(300_000)
    save_grid(GridMap.from_build(build_grid(cfg, ROBOT), ROBOT.model_hash), d / "grid.npz")
    net = IrmNet(NetConfig(hidden=16, depth=1, n_freqs=2))
    with torch.no_grad():
        net.mlp[-1].bias.fill_(2.0)
    save_weights(net, d / "learned.safetensors", robot_hash=ROBOT.model_hash)
    return d


def test_a_session_is_found_while_its_process_lives(sessions, tmp_path):
    out = tmp_path / "run"
    with announce("tcp/127.0.0.1:40001", "robot7", out, planner="irm-grid") as info:
        assert SessionInfo.read(out / SESSION_FILE) == info
        assert live_sessions() == [info]
    assert live_sessions() == []  # unregistered when the run ends
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True)
    stale = SessionInfo("tcp/127.0.0.1:40002", "robot0", int(dead.stdout), str(out))
    sessions.mkdir(parents=True, exist_ok=True)
    (sessions / "stale.json").write_text(stale.to_json())
    assert live_sessions() == [] and not (sessions / "stale.json").exists()  # a dead run's file is dropped


def test_switch_imports_no_torch_and_knows_every_backend():
    from services.commands.irm_switch import SWITCH_BACKENDS
    from services.irm.core import BACKENDS

    assert SWITCH_BACKENDS == BACKENDS
    code = (
        "import sys; from services.cli import build_parser; "
        "build_parser('irm', 'switch').parse_args(['irm', 'switch', 'grid']); print('torch' in sys.modules)"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.stdout.strip() == "False", res.stderr  # before: torch (1.2 s of imports) came with it


def test_a_run_uses_what_irm_build_and_train_wrote_and_says_so(irm_files, tmp_path):
    built = choose_irm_artifacts(
        None,
        None,
        need_map=True,
        need_weights=True,
        built_map=irm_files / "grid.npz",
        built_weights=irm_files / "learned.safetensors",
    )
    assert (built.map_path, built.weights_path) == (irm_files / "grid.npz", irm_files / "learned.safetensors")
    assert "(irmpc irm build)" in built.describe() and "(irmpc irm train)" in built.describe()
    given = choose_irm_artifacts(
        tmp_path / "mine.npz", None, need_map=True, need_weights=False, built_map=irm_files / "grid.npz"
    )
    assert given.map_path == tmp_path / "mine.npz" and given.describe().endswith("no network")
    assert "(--map)" in given.describe()
    # the demo's table is the demo map's: the demo does not take the built ones
    demo = choose_irm_artifacts(
        tmp_path / "mine.npz",
        irm_files / "learned.safetensors",
        need_map=True,
        need_weights=True,
        prefer_built=False,
        built_map=irm_files / "grid.npz",
    )
    assert demo.map_origin == "--map" and demo.weights_origin == "--weights"


def workflow2_live_lines() -> list[str]:
    """The README's Workflow 2 block that runs beside a running `irmpc run`."""
    text = README.read_text()
    section = text[text.index("## Workflow 2") : text.index("## Workflow 3")]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    commands = [
        [ln for ln in b.splitlines() if ln.strip() and not ln.lstrip().startswith("#")] for b in blocks
    ]
    live = [c for c in commands if c and all("irm switch" in ln for ln in c)]
    assert len(live) == 1, blocks
    return live[0]


@pytest.mark.slow
def test_readme_workflow2_swaps_the_backend_of_a_running_run_and_back(irm_files, sessions, tmp_path):
    lines = workflow2_live_lines()
    assert [re.search(r"irm switch (\w+)", line).group(1) for line in lines] == ["grid", "learned"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "runs"
    argv = [sys.executable, "-m", "services.cli", "run", "--scenario", "linear", "--planner", "irm-learned"]
    argv += ["--duration-s", "60", "--map", str(irm_files / "grid.npz")]
    argv += ["--weights", str(irm_files / "learned.safetensors"), "--out", str(out), "--no-rrd"]
    run = subprocess.Popen(
        argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    run_dir = out / "linear" / "irm-learned"
    seen: list[str] = []
    cond = threading.Condition()

    def on_answer(key, msg) -> None:
        with cond:
            seen.append(msg.backend)
            cond.notify_all()

    def wait_for_answer_from(backend: str, timeout_s: float = 120.0) -> None:
        end = time.monotonic() + timeout_s
        with cond:
            start = len(seen)
            while backend not in seen[start:] and time.monotonic() < end and run.poll() is None:
                cond.wait(0.2)
            assert backend in seen[start:], f"no answer from {backend}; {seen[-5:]}"

    try:
        end = time.monotonic() + 300
        while not (run_dir / SESSION_FILE).is_file():
            assert run.poll() is None and time.monotonic() < end, run.stdout.read() if run.stdout else ""
            time.sleep(0.1)
        endpoint = json.loads((run_dir / SESSION_FILE).read_text())["endpoint"]
        with open_session(BusConfig(connect=[endpoint])) as session:
            sub = subscribe(session, "irmpc/robot0/irm/answer", on_answer)
            wait_for_answer_from("learned", 300)  # the run is under way
            walls = []
            for line in lines:
                # exactly the README's line, with the venv's irmpc being this interpreter's CLI
                cmd = line.replace(".venv/bin/irmpc", f"{sys.executable} -m services.cli")
                t0 = time.perf_counter()
                res = subprocess.run(["bash", "-c", cmd], cwd=ROOT, env=env, capture_output=True, text=True)
                walls.append(time.perf_counter() - t0)
                assert res.returncode == 0, res.stdout + res.stderr
                backend = re.search(r"irm switch (\w+)", line).group(1)
                assert f"backend={backend} requested={backend}" in res.stdout
                assert str(run_dir) in res.stderr  # it found the run by itself
                wait_for_answer_from(backend)
            sub.undeclare()
        stdout, _ = run.communicate(timeout=600)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, stdout
    session = json.loads((run_dir / SESSION_FILE).read_text())
    assert f"bus {session['endpoint']}" in stdout  # the run printed where its bus is
    assert f"map {irm_files / 'grid.npz'} (--map)" in stdout
    from services.replay import read_recording

    answers = read_recording(run_dir / "run.mcap").get("irm/answer")
    backends = [a.backend for a in answers]
    runs = [b for i, b in enumerate(backends) if i == 0 or backends[i - 1] != b]
    assert runs == ["learned", "grid", "learned"], runs
    assert all(a.fallback_reason for a in answers if a.status == "degraded")  # degraded says why
    print(f"switch wall times [s]: {[round(w, 2) for w in walls]}")
    assert max(walls) < 1.5  # each returns within a second of the service's answer (1.5: a loaded CI)
