"""Launch manifests: the committed ones load, mistakes are refused naming what would be valid."""

import json
import subprocess
import sys

import pytest

from services.deploy.manifest import load_manifest, parse_manifest
from services.errors import DeployError
from services.launch import Backoff, make_plan, should_restart
from tests.deploy.conftest import ROOT

MANIFESTS = ROOT / "deploy" / "manifests"


def _base(**over) -> dict:
    data = {
        "deployment": {"namespace": "r0", "security": "none", "run_dir": "run"},
        "router": {"listen": ["tcp/127.0.0.1:7447"], "connect": ["tcp/127.0.0.1:7447"]},
        "hosts": {"ops": {"services": ["router", "recorder"]}},
    }
    data.update(over)
    return data


COMMITTED = ["local.toml", "three_hosts.toml", "three_hosts_linear.toml", "two_machines.toml"]


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_manifests_load(name, certs):
    m = load_manifest(MANIFESTS / name, certs=certs.path if name != "local.toml" else None)
    assert m.router_host in m.hosts
    placed = [s for h in m.hosts.values() for s in h.services]
    assert len(placed) == len(set(placed))
    assert {"router", "sim", "arm", "irm", "mpc", "recorder"} <= set(placed)


@pytest.mark.parametrize("name", ["three_hosts.toml", "three_hosts_linear.toml"])
def test_three_hosts_places_services_as_the_issue_says(name, certs):
    m = load_manifest(MANIFESTS / name, certs=certs.path)
    assert {h: set(x.services) for h, x in m.hosts.items()} == {
        "robot": {"sim", "arm"},
        "planner": {"irm", "mpc"},
        "ops": {"router", "recorder"},
    }


@pytest.mark.parametrize("name", COMMITTED)
def test_committed_manifests_give_flags_their_services_accept(name, certs, tmp_path):
    """Every child's command line parses with its service's own flags: a typo fails here, not on a host."""
    from services.registry import load, service_parser

    m = load_manifest(MANIFESTS / name, certs=certs.path if name != "local.toml" else None, run_dir=tmp_path)
    for host in m.hosts:
        for child in make_plan(m, host).children:
            assert child.argv[3:5] == ("service", child.name)
            args = service_parser(child.name, load(child.name)).parse_args(list(child.argv[5:]))
            assert args.mode in ("router", "client")


def test_linear_manifest_runs_the_scenario_with_the_irm_and_mpc_pair(certs, tmp_path):
    m = load_manifest(MANIFESTS / "three_hosts_linear.toml", certs=certs.path, run_dir=tmp_path)
    sim = m.service_args["sim"]
    assert sim[sim.index("--scenario") + 1] == "linear" and sim[sim.index("--clock") + 1] == "lockstep"
    assert sim[sim.index("--base-source") + 1] == "mpc" and sim[sim.index("--base-service") + 1] == "mpc"
    assert set(sim[sim.index("--wait-for") + 1].split(",")) == {"arm", "recorder", "mpc"}
    irm = m.service_args["irm"]
    assert irm[irm.index("--backend") + 1] == "grid"
    mpc = m.service_args["mpc"]
    assert mpc[mpc.index("--scenario") + 1] == "linear"

    def flag(args: tuple[str, ...], name: str) -> float:
        return float(args[args.index(name) + 1])

    # lockstep over a slow link: the sim waits longer per tick than the MPC's worst case, so that a late
    # command is applied, not dropped; and the lease outlasts TCP's retransmission stalls under loss
    mpc_worst_ms = flag(mpc, "--horizon-wait-ms") + flag(mpc, "--irm-timeout-ms")
    assert flag(sim, "--tick-timeout-ms") > mpc_worst_ms
    assert m.lease_ms >= 5000


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (
            _base(hosts={"ops": {"services": ["router", "recoder"]}}),
            "unknown service 'recoder'; valid: router, ",
        ),
        (_base(hosts={"a": {"services": ["router"]}, "b": {"services": ["router"]}}), "on hosts 'a' and 'b'"),
        (_base(hosts={"ops": {"services": ["recorder"]}}), "no host runs the router"),
        (_base(router={"listen": ["tls/0.0.0.0:7447"], "connect": ["tcp/1.2.3.4:7447"]}), "must be tcp/"),
        (_base(extra={}), r"unknown key\(s\) extra .*valid: deployment, hosts, router, services, supervise"),
        (_base(supervise={"restart": "sometimes"}), "valid: on-failure, always, never"),
        (_base(services={"recorder": {"args": ["--namespace", "x"]}}), "--namespace is set by launch"),
        (_base(services={"recorder": {"args": ["--robot", "tiago"]}}), "--robot is set by launch"),
        (
            _base(deployment={"security": "none", "robot": "robot0"}),
            r"\[deployment\] robot: .*robot0.*the bus namespace, once `robot`, is `namespace`",
        ),
        (_base(deployment={"security": "tls"}), "needs .deployment. certs"),
        (_base(deployment={"security": "ssl"}), "valid: tls, none"),
        (_base(deployment={"security": "none", "lease_ms": 50}), "lease_ms must be an integer >= 100"),
        (_base(deployment={"security": "none", "lease_ms": "5s"}), "lease_ms must be an integer >= 100"),
    ],
)
def test_bad_manifests_are_refused_with_the_valid_choices(tmp_path, data, match):
    with pytest.raises(DeployError, match=match):
        parse_manifest(data, tmp_path / "m.toml")


def test_the_robot_of_the_manifest_reaches_every_service_that_loads_it(tmp_path):
    hosts = {"ops": {"services": ["router", "recorder", "sim", "arm"]}}
    m = parse_manifest(
        _base(deployment={"namespace": "r0", "security": "none", "robot": "tiago"}, hosts=hosts),
        tmp_path / "m",
    )
    argv = {c.name: c.argv for c in make_plan(m, "ops").children}
    for name in ("recorder", "sim", "arm"):
        i = argv[name].index("--robot")
        assert argv[name][i + 1] == "tiago", name
    assert "--robot" not in argv["router"]
    # a robot file is relative to the manifest
    (tmp_path / "mine.toml").write_text((ROOT / "sim" / "robots" / "tiago.toml").read_text())
    m = parse_manifest(_base(deployment={"security": "none", "robot": "mine.toml"}), tmp_path / "m.toml")
    assert m.robot == str(tmp_path / "mine.toml")


def test_unknown_host_lists_the_valid_ones(tmp_path):
    m = parse_manifest(_base(), tmp_path / "m.toml")
    with pytest.raises(DeployError, match="host 'robot' is not in m.toml; valid: ops"):
        make_plan(m, "robot")


def test_plan_runs_the_router_first_with_rendered_configs(tmp_path, certs):
    m = load_manifest(MANIFESTS / "three_hosts.toml", certs=certs.path, run_dir=tmp_path)
    plan = make_plan(m, "ops")
    assert [c.name for c in plan.children] == ["router", "recorder"]
    router, recorder = plan.children
    assert router.argv[3:] == (
        "service",
        "router",
        "--config",
        str(router.config_path),
        "--mode",
        "router",
        "--namespace",
        "robot0",
    )
    # launch turns the recorder's history on: a restarted one fetches what its publishers cached
    assert recorder.argv[-3:] == ("--out", "run.mcap", "--history")
    assert router.config["access_control"]["enabled"] is True
    assert recorder.config["connect"]["endpoints"] == ["tls/10.77.0.1:7447"]
    plan.write_configs()
    assert router.config_path.is_file() and plan.launch_config_path.is_file()


def test_the_manifest_lease_reaches_every_rendered_config(tmp_path):
    data = _base(deployment={"security": "none", "run_dir": "run", "lease_ms": 5000})
    plan = make_plan(parse_manifest(data, tmp_path / "m.toml"), "ops")
    for conf in [c.config for c in plan.children] + [plan.launch_config]:
        assert conf["transport"]["link"]["tx"]["lease"] == 5000
    default = make_plan(parse_manifest(_base(), tmp_path / "m.toml"), "ops")
    assert default.children[0].config["transport"]["link"]["tx"]["lease"] == 2000


def test_dry_run_prints_the_plan_as_json(tmp_path, certs):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "launch",
            str(MANIFESTS / "three_hosts.toml"),
            "--host",
            "ops",
            "--certs",
            str(certs.path),
            "--run-dir",
            str(tmp_path),
            "--dry-run",
            "--json",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    plan = json.loads(out.stdout)
    assert [c["name"] for c in plan["children"]] == ["router", "recorder"]
    assert not any(tmp_path.iterdir()), "a dry run writes nothing"


def test_dry_run_with_an_unknown_host_fails_with_the_list(certs):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "launch",
            str(MANIFESTS / "three_hosts.toml"),
            "--host",
            "nas",
            "--certs",
            str(certs.path),
            "--dry-run",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "host 'nas' is not in three_hosts.toml; valid: ops, robot, planner" in out.stderr


def test_backoff_doubles_up_to_the_cap_and_resets_after_a_stable_run():
    b = Backoff(initial_s=0.5, factor=2.0, max_s=3.0, stable_after_s=30.0)
    assert [b.next_delay(1.0) for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert b.next_delay(60.0) == 0.5


def test_restart_policies():
    assert should_restart("on-failure", -9) and not should_restart("on-failure", 0)
    assert should_restart("always", 0) and not should_restart("never", 1)


def test_real_arm_manifest_puts_the_franka_service_in_the_sims_place(tmp_path):
    """deploy/manifests/real_arm.toml (#19): the franka service (the arm), the base-only sim (the base) and the
    arm controller on the robot computer (the 1 kHz loop on one host); every child's flags parse with its
    service's own parser."""
    from services.registry import load, service_parser

    m = load_manifest(MANIFESTS / "real_arm.toml", run_dir=tmp_path)
    assert {h: set(x.services) for h, x in m.hosts.items()} == {
        "robot": {"router", "franka", "sim", "arm"},
        "workstation": {"recorder"},
    }
    franka = m.service_args["franka"]
    assert franka[franka.index("--realtime-config") + 1] == "enforce" and "--robot-ip" in franka
    assert franka[franka.index("--base") + 1] == "sim"
    sim = m.service_args["sim"]
    assert sim[sim.index("--arm") + 1] == "external" and sim[sim.index("--clock") + 1] == "robot"
    assert m.supervise.restart == "never"
    for host in m.hosts:
        for child in make_plan(m, host).children:
            args = service_parser(child.name, load(child.name)).parse_args(list(child.argv[5:]))
            assert args.mode in ("router", "client")
