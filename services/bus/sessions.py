"""Where a running session's bus is: `irmpc run` writes it, `irmpc irm switch` (and other tools) find it.

A run picks a free loopback port for its bus. `announce(...)` writes a `SessionInfo` as JSON to
`<out>/session.json` beside the run, and a copy named `<pid>-<port>.json` into the session folder
(`$IRMPC_SESSIONS`, else `$XDG_RUNTIME_DIR/irmpc/sessions`, else `/tmp/irmpc-<uid>/sessions`), removed
when the run ends. `live_sessions()` lists the copies whose process is still alive, newest first, so a
tool started with none of `--connect`, `--listen`, `--config` connects to the run without being told.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

SESSION_FILE = "session.json"
ENV_DIR = "IRMPC_SESSIONS"


@dataclass(frozen=True)
class SessionInfo:
    """One running session: its bus endpoint, bus namespace and the process that owns it."""

    endpoint: str  # e.g. "tcp/127.0.0.1:40123"
    namespace: str  # the `<robot>` chunk of its keys
    pid: int
    out_dir: str = ""
    started_unix_s: float = 0.0
    extra: dict = field(default_factory=dict)  # what the run uses (map, weights, planner), for people

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2) + "\n"

    @classmethod
    def read(cls, path: Path) -> SessionInfo:
        d = json.loads(Path(path).read_text())
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


def session_dir() -> Path:
    """The folder of the running sessions' files (see the module docstring)."""
    if os.environ.get(ENV_DIR):
        return Path(os.environ[ENV_DIR])
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and Path(runtime).is_dir():
        return Path(runtime) / "irmpc" / "sessions"
    return Path("/tmp") / f"irmpc-{os.getuid()}" / "sessions"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive, but not ours to use
        return False
    return True


@contextmanager
def announce(endpoint: str, namespace: str, out_dir: Path, **extra: object) -> Iterator[SessionInfo]:
    """Write `<out_dir>/session.json` and register the session until the block ends."""
    info = SessionInfo(endpoint, namespace, os.getpid(), str(out_dir), time.time(), dict(extra))
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    (Path(out_dir) / SESSION_FILE).write_text(info.to_json())
    folder = session_dir()
    folder.mkdir(parents=True, exist_ok=True)
    entry = folder / f"{info.pid}-{endpoint.rsplit(':', 1)[-1]}.json"
    entry.write_text(info.to_json())
    try:
        yield info
    finally:
        entry.unlink(missing_ok=True)


def live_sessions() -> list[SessionInfo]:
    """The registered sessions whose process is alive, newest first (stale files are removed)."""
    folder = session_dir()
    found: list[SessionInfo] = []
    for path in folder.glob("*.json") if folder.is_dir() else ():
        try:
            info = SessionInfo.read(path)
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if _alive(info.pid):
            found.append(info)
        else:
            path.unlink(missing_ok=True)  # its run died without cleaning up
    return sorted(found, key=lambda s: s.started_unix_s, reverse=True)
