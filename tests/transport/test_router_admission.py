"""Issue 25, a router that keeps admitting: an outsider holding 1,000 half-open TCP connections
(no bytes sent, re-opened as soon as the router drops one) from 127.0.0.2-9 no longer stops the
logins of a legitimate client on 127.0.0.1 (zenoh's default 100 handshakes in progress did: 0 of
20 logins); and the host firewall's per-address rule (``deploy/nftables/``) on loopback where
this user may load it."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from launch.processes import ProcessGroup
from tests.helpers.hostile import HalfOpen, timed_logins
from transport.access import ROUTER_ADMISSION, router_config
from transport.config import free_loopback_port
from transport.zenohd import find_zenohd

zenoh = pytest.importorskip("zenoh")
pytestmark = pytest.mark.slow

DEPLOY = Path(__file__).parents[2] / "deploy"
USER, PASSWORD = "decoder-acme", "d-acme"
HOLDERS = 1000
LOGINS = 20


ROUTERS = [
    "python",
    "python-flags",
    pytest.param(
        "zenohd",
        marks=pytest.mark.skipif(find_zenohd() is None, reason="zenohd is not installed (make zenohd)"),
    ),
]


@pytest.mark.parametrize("link", ["tcp", "tls"])
@pytest.mark.parametrize("kind", ROUTERS)
def test_logins_succeed_while_1000_half_open_connections_are_held(tmp_path, kind, link):
    if kind == "python-flags" and link == "tls":
        pytest.skip("facecodec-router's flags alone give a plain TCP router")
    users = tmp_path / "users.txt"
    users.write_text(f"{USER}:{PASSWORD}\n")
    port = free_loopback_port()
    ca = None
    files = {}
    if link == "tls":
        certs = tmp_path / "certs"
        subprocess.run(["bash", str(DEPLOY / "make-test-ca.sh"), str(certs)], check=True, capture_output=True)
        ca = certs / "ca.pem"
        files = {"certificate": str(certs / "router.pem"), "private_key": str(certs / "router.pk8.key")}
        files["ca"] = str(ca)
    with ProcessGroup(tmp_path / "logs") as group:
        if kind == "python-flags":
            # No config file: facecodec-router's own admission limits.
            command = [sys.executable, "-m", "transport.router", "--zenoh-listen", f"tcp/127.0.0.1:{port}"]
            proc = group.start("router", [*command, "--users", str(users), "--tenant", "acme"])
            group.wait_port(proc, port)
        else:
            config = router_config(
                ["acme"], listen=[f"{link}/127.0.0.1:{port}"], users=str(users), tls=link == "tls", **files
            )
            group.start_router("router", config, port=port, kind=kind)
        attacker = HalfOpen(port, HOLDERS)
        try:
            time.sleep(0.5)
            assert attacker.held == HOLDERS
            seconds = timed_logins(port, user=USER, password=PASSWORD, tls_ca=ca, n=LOGINS)
        finally:
            attacker.close()
    succeeded = sum(s < 2.0 for s in seconds)
    assert succeeded >= 19, f"{succeeded} of {LOGINS} logins within 2 s: {[round(s, 2) for s in seconds]}"
    assert ROUTER_ADMISSION["accept_pending"] > HOLDERS


def test_the_per_address_rule_caps_one_address_and_spares_the_others(tmp_path):
    """deploy/nftables/facecodec-router.nft loaded for a test table and port: one address gets
    at most its limit of connections, another is not affected."""
    nft = shutil.which("nft")
    if nft is None or os.geteuid() != 0:
        pytest.skip("nft (Debian's nftables) and root are needed to load the per-address rule")
    port, limit = free_loopback_port(), 32
    table = f"facecodec_test_{os.getpid()}"
    rules = (DEPLOY / "nftables" / "facecodec-router.nft").read_text()
    rules = rules.replace("table inet facecodec", f"table inet {table}")
    rules = rules.replace("define ROUTER_PORT = 7447", f"define ROUTER_PORT = {port}")
    rules = rules.replace("ct count over 256", f"ct count over {limit}")
    path = tmp_path / "rules.nft"
    path.write_text(rules)
    loaded = subprocess.run([nft, "-f", str(path)], capture_output=True, text=True)
    assert "syntax error" not in loaded.stderr, loaded.stderr
    if loaded.returncode != 0:
        pytest.skip(f"this machine's kernel does not take the rule: {loaded.stderr.strip()}")
    server = socket.create_server(("127.0.0.1", port), backlog=512)
    held: list[socket.socket] = []
    try:
        refused = 0
        for _ in range(limit + 20):
            conn = socket.socket()
            conn.bind(("127.0.0.2", 0))
            conn.settimeout(2)
            try:
                conn.connect(("127.0.0.1", port))
                held.append(conn)
            except OSError:
                refused += 1
                conn.close()
        assert (len(held), refused) == (limit, 20)
        with socket.create_connection(("127.0.0.1", port), timeout=2):
            pass  # another address still connects
    finally:
        subprocess.run([nft, "delete", "table", "inet", table], check=False)
        for conn in held:
            conn.close()
        server.close()
