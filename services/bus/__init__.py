"""The bus layer: Zenoh sessions from config, typed pub/sub/query, liveliness, clean shutdown.

A service is a thin shell around a pure core:

    from services.bus import BusConfig, Publisher, Shutdown, add_bus_arguments, open_session, subscribe

    def main(args) -> int:                      # args from a parser given add_bus_arguments()
        cfg = BusConfig.from_args(args)
        stop = Shutdown.install()               # SIGINT / SIGTERM -> stop
        with open_session(cfg) as session:      # always closed, or the process hangs at exit
            token = declare_alive(session, cfg.namespace, "arm")
            pub = Publisher(session, cfg.key("arm/torque"), ArmTorque, source="arm")
            sub = subscribe(session, cfg.key("sim/state"), lambda key, msg: pub.put(core.step(msg)))
            announce_ready("arm")
            stop.wait()
        return 0

Bad input (undecodable bytes, a wrong type on a key, an unknown key) is counted per key in a
`BadInput`, logged once per key with the reason, and dropped: nothing crashes on it. What a consumer takes
off the bus is checked by services/bus/validate.py (`decode_put(sample, type, bad, check)`): the encoding
names the type, lengths, finite values, ticks within a window of its own clock; rejections are counted
as `bad_input/<reason>@<key>`.
"""

from services.bus.config import (
    DEFAULT_NAMESPACE,
    DEFAULT_ROUTER_ENDPOINT,
    MODES,
    BusConfig,
    add_bus_arguments,
)
from services.bus.errors import BusError
from services.bus.liveliness import alive_key, alive_now, declare_alive, service_of, watch_alive
from services.bus.pubsub import (
    BAD_INPUT,
    BadInput,
    HistorySubscriber,
    MissCounter,
    Publisher,
    decode_checked,
    decode_put,
    fetch_history,
    subscribe,
    zenoh_encoding,
)
from services.bus.query import query, serve
from services.bus.runtime import READY_FMT, StatusReporter, announce_ready
from services.bus.session import open_session
from services.bus.shutdown import Shutdown

__all__ = [
    "decode_checked",
    "decode_put",
    "BAD_INPUT",
    "DEFAULT_NAMESPACE",
    "DEFAULT_ROUTER_ENDPOINT",
    "MODES",
    "READY_FMT",
    "BadInput",
    "BusConfig",
    "BusError",
    "HistorySubscriber",
    "MissCounter",
    "Publisher",
    "Shutdown",
    "StatusReporter",
    "add_bus_arguments",
    "alive_key",
    "alive_now",
    "announce_ready",
    "declare_alive",
    "fetch_history",
    "open_session",
    "query",
    "serve",
    "service_of",
    "subscribe",
    "watch_alive",
    "zenoh_encoding",
]
