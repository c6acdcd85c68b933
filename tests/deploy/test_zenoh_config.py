"""The rendered Zenoh configs: grants as the topology says, reference files current, certificates v3."""

import json
import subprocess

import pytest
import zenoh

from schemas.registry import TOPICS
from services.deploy.zenoh_config import (
    ACL_MESSAGES,
    CertDir,
    acl_config,
    client_config,
    example_configs,
    router_config,
    to_zenoh,
)
from services.errors import DeployError
from services.topology import COMMAND_TOPICS, ROLES, Role, check_roles, publishers_of
from tests.deploy.conftest import ROOT


def _granted(acl: dict, cn: str, message: str, flow: str) -> set[str]:
    """Key expressions the ACL allows `cn` for one message kind and flow."""
    subjects = {s["id"] for s in acl["subjects"] if cn in s.get("cert_common_names", [])}
    rule_ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    keys: set[str] = set()
    for rule in acl["rules"]:
        if rule["id"] in rule_ids and message in rule["messages"] and flow in rule["flows"]:
            assert rule["permission"] == "allow"
            keys |= set(rule["key_exprs"])
    return keys


def test_only_arm_may_put_torques_and_only_mpc_cmd_vel():
    acl = acl_config("robot0")
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    for cn in ROLES:
        puts = _granted(acl, cn, "put", "ingress")
        assert ("irmpc/robot0/arm/torque" in puts) == (cn == "arm"), cn
        assert ("irmpc/robot0/mpc/cmd_vel" in puts) == (cn == "mpc"), cn
        # wildcards only inside a topic's own history namespace (its cache's heartbeats), never on data
        data_puts = {k for k in puts if not k.endswith("/@adv/**")}
        assert not any("*" in k for k in data_puts), f"{cn} may put on a wildcard: {puts}"
        assert {k.removesuffix("/@adv/**") for k in puts - data_puts} <= data_puts, puts
    assert publishers_of("arm/torque") == ["arm"] and publishers_of("mpc/cmd_vel") == ["mpc"]


def test_recorder_reads_everything_and_commands_nothing():
    acl = acl_config("robot0")
    assert "irmpc/**" in _granted(acl, "recorder", "declare_subscriber", "ingress")
    assert "irmpc/**" in _granted(acl, "recorder", "put", "egress")
    status = "irmpc/robot0/recorder/status"
    assert _granted(acl, "recorder", "put", "ingress") == {status, f"{status}/@adv/**"}  # + its cache's


def test_an_unlisted_common_name_is_granted_nothing():
    acl = acl_config("robot0")
    for message in ACL_MESSAGES:
        for flow in ("ingress", "egress"):
            assert _granted(acl, "guest", message, flow) == set()


def test_the_irm_query_is_served_by_irm_and_asked_by_mpc():
    acl = acl_config("robot0")
    queryables = _granted(acl, "irm", "declare_queryable", "ingress")
    # the IRM query, and the history caches of its own topics (never another role's)
    assert {k for k in queryables if not k.endswith("/@adv/**")} == {"irmpc/robot0/irm/query"}
    assert all(k.startswith("irmpc/robot0/irm/") for k in queryables), queryables
    assert "irmpc/robot0/irm/query" in _granted(acl, "mpc", "query", "ingress")
    assert _granted(acl, "sim", "query", "ingress") == set()


def test_every_topic_of_the_registry_has_a_granted_publisher():
    check_roles()
    for name in TOPICS:
        if not TOPICS[name].is_query:
            assert publishers_of(name), f"nobody may publish {name}"
    assert set(COMMAND_TOPICS) <= set(TOPICS)


def test_roles_naming_unknown_topics_or_two_command_publishers_are_refused():
    with pytest.raises(DeployError, match="unknown topic 'arm/torques'.*valid: "):
        check_roles({"x": Role("x", publishes=("arm/torques",))})
    with pytest.raises(DeployError, match="exactly one publisher"):
        check_roles({**ROLES, "x": Role("x", publishes=("arm/torque",))})


def test_rendered_configs_are_accepted_by_zenoh(certs):
    router = router_config(["tls/127.0.0.1:7447"], certs, namespace="robot0")
    conf = to_zenoh(router)
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(conf.get_json("access_control"))["default_permission"] == "deny"
    client = to_zenoh(client_config("arm", ["tls/127.0.0.1:7447"], certs))
    assert json.loads(client.get_json("transport/link/tls"))["connect_certificate"].endswith("arm.crt")
    plain = to_zenoh(router_config(["tcp/127.0.0.1:7447"]))
    assert json.loads(plain.get_json("access_control"))["enabled"] is False


def test_missing_certificates_and_wrong_endpoints_are_explained(tmp_path, certs):
    with pytest.raises(DeployError, match="deploy/certs.sh"):
        client_config("arm", ["tls/127.0.0.1:7447"], CertDir(tmp_path / "none"))
    with pytest.raises(DeployError, match="no certificate/key .* for: nobody; there: .*arm"):
        client_config("nobody", ["tls/127.0.0.1:7447"], certs)
    with pytest.raises(DeployError, match="every link is tls"):
        client_config("arm", ["tcp/127.0.0.1:7447"], certs)


def test_reference_files_in_deploy_zenoh_are_current():
    for name, (conf, _header) in example_configs().items():
        path = ROOT / "deploy" / "zenoh" / name
        assert path.is_file(), f"{path} missing: python -m services.deploy.zenoh_config examples deploy/zenoh"
        on_disk = zenoh.Config.from_file(str(path))
        for key in ("mode", "listen/endpoints", "connect/endpoints", "transport/link/tls", "access_control"):
            assert json.loads(on_disk.get_json(key)) == json.loads(to_zenoh(conf).get_json(key)), (
                f"{path} is stale ({key}): python -m services.deploy.zenoh_config examples deploy/zenoh"
            )


def test_certs_script_makes_v3_certificates_with_the_service_name_as_cn(certs):
    for name in ("router", "sim", "arm", "irm", "mpc", "recorder", "launch", "intruder"):
        text = subprocess.run(
            ["openssl", "x509", "-in", str(certs.cert(name)), "-noout", "-text"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        assert "Version: 3" in text, name
        assert f"CN = {name}" in text, name
    ok = subprocess.run(
        ["openssl", "verify", "-CAfile", str(certs.ca), str(certs.cert("arm"))], capture_output=True
    )
    assert ok.returncode == 0
    bad = subprocess.run(
        ["openssl", "verify", "-CAfile", str(certs.ca), str(certs.cert("intruder"))], capture_output=True
    )
    assert bad.returncode != 0
    assert (certs.path / ".gitignore").read_text().strip() == "*"
    assert oct(certs.key("arm").stat().st_mode & 0o777) == "0o600"
