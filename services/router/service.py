"""The router service: `irmpc service router [--listen tcp/0.0.0.0:7447]`.

A Python process in Zenoh router mode, so no zenohd binary is needed: clients and peers exchange
publications, queries and liveliness through it. Listens on 127.0.0.1:7447 unless told otherwise;
holds `irmpc/<robot>/router/alive` and publishes `router/status`.

It keeps no state of its own: a SIGKILLed router started again on the same endpoint is the same router
to its clients, which reconnect by themselves (their connect/retry settings), get their subscriptions
and liveliness back, and fetch what they missed meanwhile from the publishers' caches (history,
services/bus/pubsub.py); `irmpc bench faults --faults router` measures it.
"""

from __future__ import annotations

import argparse
import logging

from services.bus import (
    BusConfig,
    Shutdown,
    StatusReporter,
    announce_ready,
    declare_alive,
    open_session,
)
from services.router.core import check_router_config, status_detail

SERVICE = "router"


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.set_defaults(mode="router")
    return parser


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    cfg = BusConfig.from_args(args)
    check_router_config(cfg)
    stop = Shutdown.install()
    with open_session(cfg) as session:
        token = declare_alive(session, cfg.namespace, SERVICE)
        status = StatusReporter(session, cfg, SERVICE).start()
        status.detail = status_detail(session.info.zid(), cfg)
        announce_ready(SERVICE)
        stop.wait()
        status.stop()
        token.undeclare()
    return 0
