"""Fixtures of the deployment tests: a certificate directory made by deploy/certs.sh (once per session),
and a summary line for every test skipped because network namespaces are unavailable (never silent)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from services.deploy.zenoh_config import CertDir
from tests.deploy import netns

ROOT = Path(__file__).resolve().parents[2]
CERTS_SH = ROOT / "deploy" / "certs.sh"
NETNS_ROUTER_SAN = f"IP:{netns.ROUTER_ADDRESS}"


@pytest.fixture(scope="session")
def certs(tmp_path_factory) -> CertDir:
    """CA + router sim arm irm mpc recorder launch runner guest, and intruder (another CA)."""
    if shutil.which("openssl") is None:
        pytest.fail("openssl is needed by deploy/certs.sh and is not installed")
    out = tmp_path_factory.mktemp("certs")
    proc = subprocess.run(
        ["bash", str(CERTS_SH), str(out), "--router-san", NETNS_ROUTER_SAN],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return CertDir(out)


def pytest_terminal_summary(terminalreporter) -> None:
    for reason in netns.SKIPPED:
        terminalreporter.write_line(f"tests/deploy: network-namespace test skipped: {reason}", yellow=True)
