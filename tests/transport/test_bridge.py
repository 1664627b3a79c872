"""The meeting page's zenoh bridge (transport/bridge.py): pinned to the router's version, built
by the Makefile's target, configured as the tenant's decoder, its admin space closed."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from transport.bridge import BRIDGE_VERSION, bridge_command, bridge_config, find_bridge
from transport.zenohd import ZENOHD_VERSION

ROOT = Path(__file__).parents[2]


def test_the_bridge_is_pinned_to_the_routers_version_and_the_makefile_builds_it() -> None:
    assert BRIDGE_VERSION == ZENOHD_VERSION
    makefile = (ROOT / "Makefile").read_text()
    assert "cargo install zenoh-bridge-remote-api --version $(ZENOHD_VERSION) --locked" in makefile
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make bridge" in ci and "FACECODEC_BRIDGE=" in ci


def test_the_bridge_is_the_tenants_decoder_by_password_or_certificate() -> None:
    by_password = bridge_config(tenant="acme", connect="tcp/127.0.0.1:7447", password="secret")
    assert by_password["transport"]["auth"]["usrpwd"] == {"user": "decoder-acme", "password": "secret"}
    assert by_password["mode"] == "client" and by_password["listen"]["endpoints"] == []
    assert by_password["scouting"]["multicast"]["enabled"] is False
    tls = {"root_ca_certificate": "ca.pem", "connect_certificate": "c.pem", "connect_private_key": "c.key"}
    by_certificate = bridge_config(tenant="acme", connect="tls/localhost:7447", tls=tls)
    assert by_certificate["transport"] == {"link": {"tls": tls}}
    with pytest.raises(ValueError, match="one of them"):
        bridge_config(tenant="acme", connect="tcp/127.0.0.1:7447")
    with pytest.raises(ValueError, match="tenant"):
        bridge_config(tenant="a/b", connect="tcp/127.0.0.1:7447", password="x")


@pytest.mark.skipif(find_bridge() is None, reason="zenoh-bridge-remote-api is not installed (make bridge)")
def test_the_installed_bridge_is_checked_and_run_on_loopback_with_its_admin_space_closed(tmp_path) -> None:
    check = subprocess.run(
        [sys.executable, "-m", "transport.bridge", "--check"], capture_output=True, text=True
    )
    assert check.returncode == 0, check.stderr
    assert f"zenoh-bridge-remote-api {ZENOHD_VERSION}" in check.stdout
    config = tmp_path / "bridge.json5"
    config.write_text(json.dumps(bridge_config(tenant="acme", connect="tcp/127.0.0.1:1", password="x")))
    command = bridge_command(config, ws_port=12345)
    assert command[-4:] == ["--ws-port", "127.0.0.1:12345", "--adminspace-permissions", "none"]
    fake = tmp_path / "fake-bridge"
    fake.write_text("#!/bin/sh\necho 'zenoh-bridge-remote-api v1.9.0'\n")
    fake.chmod(0o755)
    wrong = subprocess.run(
        [sys.executable, "-m", "transport.bridge", "--check", str(fake)], capture_output=True, text=True
    )
    assert wrong.returncode == 1 and re.search(r"1\.9\.0 at .* is not the router's", wrong.stderr)
