"""The IRM service: `irmpc service irm [--backend learned|grid] [flags]`.

A thin Zenoh shell around services/irm/core.py:

* queryable `irmpc/<robot>/irm/query` (IrmQuery -> IrmAnswer); the recorder sees no queries or replies,
  so every query is also published as it came on `irm/query_copy`, every answer on `irm/answer`, and
  its map slice, when asked for, on `irm/grid` as a Foxglove Grid;
* subscribes `irm/backend` (BackendSwitch): switches the answering backend at run time; the switch runs on
  a worker thread, so the old backend keeps answering while the new one loads;
* `irm/status` (ServiceStatus) every second and on each change of backend: state "running" when the
  requested backend answers, "degraded" when the grid stands in, with the reason in `detail`;
* liveliness token `irmpc/<robot>/irm/alive`.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
from dataclasses import dataclass
from pathlib import Path

import torch
from foxglove_schemas_protobuf.Grid_pb2 import Grid

from irm_model.grid import DEFAULT_MAP_PATH, default_map_path
from irm_model.learned import DEFAULT_WEIGHTS_PATH, default_weights_path
from schemas import foxglove as fg
from schemas import irmpc_pb2 as pb
from services.bus import (
    BadInput,
    BusConfig,
    Publisher,
    Shutdown,
    StatusReporter,
    announce_ready,
    declare_alive,
    open_session,
    serve,
    subscribe,
)
from services.errors import ServicesError
from services.irm.core import BACKENDS, CoreConfig, IrmServiceCore, load_core
from services.irm.messages import answer_query
from services.settings import (
    add_settings_arguments,
    load_robot_setting,
    robot_setting,
    setting,
    settings_from_args,
)

SERVICE = "irm"
log = logging.getLogger("irmpc.irm")


@dataclass(frozen=True)
class IrmSettings:
    """The irm service's settings: which backend answers, its files and its time budget."""

    robot: str | None = robot_setting()
    backend: str = setting("learned", "backend to answer with", choices=BACKENDS)
    weights_path: Path = setting(
        DEFAULT_WEIGHTS_PATH, "learned weights (default: the robot's; the Panda's here)", flag="--weights"
    )
    map_path: Path = setting(
        DEFAULT_MAP_PATH, "grid map file (default: the robot's; the Panda's here)", flag="--map"
    )
    device: str = setting("cpu", "torch device of the learned backend: cpu, cuda, cuda:1")
    latency_budget_ms: float = setting(
        CoreConfig.latency_budget_ms,
        "answer time budget of the learned backend [ms]; 0: none (lockstep runs)",
    )
    latency_strikes: int = setting(
        CoreConfig.latency_strikes, "budget misses in a row before the grid takes over"
    )
    torch_threads: int = setting(1, "torch intra-op threads (small batches)")
    status_period_s: float = setting(1.0, "status period [s]")


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    add_settings_arguments(parser, IrmSettings)
    return parser


class IrmShell:
    """Wires the core to the bus; `handle` is the queryable's handler, `request_switch` the subscriber's."""

    def __init__(self, core: IrmServiceCore, status: StatusReporter, grid_pub: Publisher | None) -> None:
        self.core = core
        self.status = status
        self.grid_pub = grid_pub
        self.sim_time_ns = 0
        self._published = ("", "", "")
        self._switches: queue.Queue[str | None] = queue.Queue()
        self._worker = threading.Thread(target=self._switch_loop, name="irm-switch", daemon=True)
        self._worker.start()

    def handle(self, query: pb.IrmQuery) -> pb.IrmAnswer:
        self.sim_time_ns = max(self.sim_time_ns, int(query.header.sim_time_ns))
        ans = answer_query(self.core, query)
        ans.header.source = SERVICE
        if self.grid_pub is not None and ans.map.nx:
            grid = fg.map_grid(ans)
            if grid is not None:
                self.grid_pub.put(grid)
        self.update_status()
        return ans

    def request_switch(self, key: str, msg: pb.BackendSwitch) -> None:
        self._switches.put(msg.backend)

    def _switch_loop(self) -> None:
        while True:
            name = self._switches.get()
            if name is None:
                return
            try:
                active = self.core.switch(name)
                log.info("switch to %r: %s answers", name, active or "no backend")
            except ServicesError as exc:
                log.warning("backend switch refused: %s", exc)
                self.status.detail = f"{self._detail()}; last switch refused: {exc}"
                self.status.publish()
                continue
            self.update_status()

    def _detail(self) -> str:
        st = self.core.state()
        detail = f"backend={st.active or 'none'} requested={st.requested}"
        return detail + (f"; fallback: {st.fallback_reason}" if st.fallback_reason else "")

    def update_status(self, force: bool = False) -> None:
        st = self.core.state()
        now = (st.active, st.requested, st.fallback_reason)
        if now == self._published and not force:
            return
        self._published = now
        self.status.state = "running" if st.active == st.requested and not st.fallback_reason else "degraded"
        self.status.detail = self._detail()
        if st.fallback_reason:
            log.warning("IRM answered by %s: %s", st.active or "no backend", st.fallback_reason)
        self.status.publish()

    def close(self) -> None:
        self._switches.put(None)
        self._worker.join(timeout=5.0)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    stop = Shutdown.install()
    cfg = BusConfig.from_args(args)
    settings = settings_from_args(IrmSettings, args)
    if settings.torch_threads > 0:
        torch.set_num_threads(settings.torch_threads)
    if settings.latency_strikes < 1 or not settings.latency_budget_ms >= 0:
        raise ServicesError(
            f"--latency-strikes must be >= 1 (got {settings.latency_strikes}) and --latency-budget-ms >= 0 "
            f"(got {settings.latency_budget_ms:g}; 0: no budget)"
        )
    robot = load_robot_setting(settings.robot)
    # the defaults are the Panda's files: another robot's are its own (irm_model names them per robot)
    map_path = default_map_path(robot) if settings.map_path == DEFAULT_MAP_PATH else settings.map_path
    weights = settings.weights_path
    weights_path = default_weights_path(robot) if weights == DEFAULT_WEIGHTS_PATH else weights
    core = load_core(
        settings.backend,
        map_path=map_path,
        weights_path=weights_path,
        device=settings.device,
        config=CoreConfig(
            latency_budget_ms=settings.latency_budget_ms, latency_strikes=settings.latency_strikes
        ),
        robot=robot,
    )
    bad = BadInput(log)
    with open_session(cfg) as session:
        answers = Publisher(session, cfg.key("irm/answer"), pb.IrmAnswer, source=SERVICE)
        queries = Publisher(session, cfg.key("irm/query_copy"), pb.IrmQuery, source=SERVICE)
        grids = Publisher(session, cfg.key("irm/grid"), Grid, source=SERVICE)
        shell: IrmShell | None = None

        def counters() -> dict[str, int]:
            return {**core.counters(), **bad.counters()}

        status = StatusReporter(
            session,
            cfg,
            SERVICE,
            counters=counters,
            sim_time_ns=lambda: shell.sim_time_ns if shell is not None else 0,
            period_s=settings.status_period_s,
        )
        shell = IrmShell(core, status, grids)
        qbl = serve(
            session,
            cfg.key("irm/query"),
            shell.handle,
            publish_to=answers,
            publish_requests_to=queries,
            bad_input=bad,
        )
        sub = subscribe(session, cfg.key("irm/backend"), shell.request_switch, bad_input=bad)
        token = declare_alive(session, cfg.namespace, SERVICE)
        status.start("running")
        shell.update_status(force=True)
        announce_ready(SERVICE)
        try:
            stop.wait()
        finally:
            status.stop()
            shell.close()
            sub.undeclare()
            qbl.undeclare()
            token.undeclare()
    return 0
