"""BusConfig: flags -> config -> Zenoh config, and back to flags."""

import argparse
import json

import pytest

from services.bus import DEFAULT_ROUTER_ENDPOINT, BusConfig, BusError, add_bus_arguments


def parse(*argv: str) -> BusConfig:
    return BusConfig.from_args(add_bus_arguments(argparse.ArgumentParser()).parse_args(list(argv)))


def test_defaults_connect_a_peer_to_the_local_router():
    cfg = parse()
    assert (cfg.mode, cfg.connect, cfg.listen, cfg.multicast_scouting) == (
        "peer",
        [DEFAULT_ROUTER_ENDPOINT],
        [],
        False,
    )
    router = parse("--mode", "router")
    assert (router.connect, router.listen) == ([], [DEFAULT_ROUTER_ENDPOINT])


def test_explicit_endpoints_and_overrides_reach_the_zenoh_config():
    cfg = parse(
        "--mode", "client", "--connect", "tcp/127.0.0.1:1234", "--connect", "tcp/127.0.0.1:1235",
        "--namespace", "scout7", "--cfg", "timestamping/enabled:true",
    )  # fmt: skip
    conf = cfg.zenoh_config()
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1234", "tcp/127.0.0.1:1235"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("timestamping/enabled")) is True
    assert cfg.key("sim/state") == "irmpc/scout7/sim/state"


def test_to_args_round_trips():
    cfg = BusConfig(mode="client", connect=["tcp/127.0.0.1:9"], listen=["tcp/127.0.0.1:10"], namespace="a",
                    multicast_scouting=True, overrides=[("x/y", "1")])  # fmt: skip
    assert parse(*cfg.to_args()) == cfg


def test_config_file_is_loaded_and_flags_override_it(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:5555"] } }')
    conf = parse("--config", str(path), "--listen", "tcp/127.0.0.1:6666").zenoh_config()
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:5555"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:6666"]
    assert json.loads(conf.get_json("mode")) == "peer"


def test_errors_name_the_valid_choices(tmp_path):
    with pytest.raises(BusError, match="peer, client, router"):
        BusConfig(mode="bridge")
    with pytest.raises(BusError, match="namespace"):
        BusConfig(namespace="a/b")
    with pytest.raises(BusError, match="KEY:VALUE"):
        parse("--cfg", "novalue")
    with pytest.raises(BusError, match="not found"):
        BusConfig(config_file=tmp_path / "missing.json5").zenoh_config()
