"""deploy/nginx/ in front of a real facecodec-service on loopback, with TLS from a CA the test
makes (deploy/make-test-ca.sh): the header timeouts, tested with the slow-connection case of
issue 16 (300 clients that never finish their headers); an upload through the proxy; plain
HTTP refused on the TLS port; the per-address connection limit (issue 25)."""

from __future__ import annotations

import json
import socket
import ssl
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from launch.processes import ProcessGroup, find_nginx
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port

DEPLOY = Path(__file__).parents[2] / "deploy"


@dataclass
class Proxied:
    proxy_url: str  # https://127.0.0.1:port
    service_url: str  # http://127.0.0.1:port, straight at uvicorn
    tls: ssl.SSLContext  # trusts the test CA

    @property
    def proxy_port(self) -> int:
        return int(self.proxy_url.rsplit(":", 1)[1])


@pytest.fixture
def proxied(tmp_path) -> Iterator[Proxied]:
    """The service under uvicorn (behind its proxy: ``--trusted-proxy 127.0.0.1``) and nginx
    in front of it, TLS with a certificate of a CA made for the test."""
    if find_nginx() is None:
        pytest.skip("Debian's nginx is not installed (deploy/install-test-deps.sh installs it)")
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "make-test-ca.sh"), str(certs)], check=True, capture_output=True)
    service_port, proxy_port = free_port(), free_port()
    with ProcessGroup(tmp_path / "logs", drop_env_prefix="FACECODEC_") as group:
        service = group.start_module(
            "service",
            "service",
            *("--data-dir", str(tmp_path / "data"), "--port", str(service_port), "--no-zenoh"),
            *("--log-level", "warning", "--trusted-proxy", "127.0.0.1"),
            env={"FACECODEC_ADMIN_KEY": ADMIN_KEY},
        )
        group.wait_http(service, f"http://127.0.0.1:{service_port}/healthz")
        group.start_nginx(
            "nginx",
            listen=proxy_port,
            service=service_port,
            certificate=certs / "router.pem",
            private_key=certs / "router.pk8.key",
        )
        tls = ssl.create_default_context(cafile=str(certs / "ca.pem"))
        yield Proxied(f"https://127.0.0.1:{proxy_port}", f"http://127.0.0.1:{service_port}", tls)


def slow_clients(port: int, n: int, *, tls: ssl.SSLContext | None = None) -> list[socket.socket]:
    """``n`` connections that send the start of their headers and then nothing."""
    sockets = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        if tls is not None:
            s = tls.wrap_socket(s, server_hostname="localhost")
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: slow\r\nX-Slow: ")
        sockets.append(s)
    return sockets


def timed_get(url: str, tls: ssl.SSLContext | None = None) -> tuple[int, float]:
    t = time.perf_counter()
    with urllib.request.urlopen(url, timeout=10, context=tls) as r:
        return r.status, time.perf_counter() - t


def test_the_proxy_keeps_the_service_answering_while_300_clients_stall(proxied):
    stalled = slow_clients(proxied.proxy_port, 300, tls=proxied.tls)
    try:
        status, seconds = timed_get(proxied.proxy_url + "/healthz", proxied.tls)
        assert status == 200 and seconds < 2.0, seconds
        body = json.loads(
            urllib.request.urlopen(proxied.proxy_url + "/healthz", timeout=10, context=proxied.tls).read()
        )
        assert body["status"] == "ok"
    finally:
        for s in stalled:
            s.close()


def test_an_enrolment_upload_goes_through_the_proxy(proxied, enrolment_zip):
    admin = {"Authorization": f"Bearer {ADMIN_KEY}", "Content-Type": "application/json"}

    def call(method, path, body=None, headers=None):
        req = urllib.request.Request(
            proxied.proxy_url + path, data=body, method=method, headers=headers or admin
        )
        with urllib.request.urlopen(req, timeout=60, context=proxied.tls) as r:
            return r.status, json.loads(r.read() or b"null")

    call("POST", "/v1/tenants", json.dumps({"name": "acme"}).encode())
    _, key = call("POST", "/v1/tenants/acme/keys")
    tenant = {"Authorization": f"Bearer {key['key']}", "Content-Type": "application/json"}
    call("POST", "/v1/speakers", json.dumps({"name": "bob"}).encode(), tenant)
    status, job = call(
        "POST",
        "/v1/speakers/bob/enrolments",
        enrolment_zip,
        {"Authorization": tenant["Authorization"], "Content-Type": "application/zip"},
    )
    assert status == 202 and job["state"] in ("queued", "running")
    call("POST", f"/v1/jobs/{job['id']}/cancel", None, tenant)


def test_plain_http_is_refused_on_the_tls_port_and_one_address_holds_at_most_64(proxied):
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(f"http://127.0.0.1:{proxied.proxy_port}/healthz", timeout=10)
    assert refused.value.code == 400  # "The plain HTTP request was sent to HTTPS port"
    refused.value.close()
    held = []
    try:
        for _ in range(80):
            conn = socket.socket()
            conn.bind(("127.0.0.2", 0))
            conn.settimeout(5)
            conn.connect(("127.0.0.1", proxied.proxy_port))
            held.append(proxied.tls.wrap_socket(conn, server_hostname="localhost"))
        answers = []
        for conn in held:
            conn.sendall(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        for conn in held:
            answers.append(conn.recv(64).split(b" ")[1])
        assert answers.count(b"429") >= 80 - 64 and b"200" in answers, answers
    finally:
        for conn in held:
            conn.close()
    assert timed_get(proxied.proxy_url + "/healthz", proxied.tls)[0] == 200  # another address


@pytest.mark.slow
def test_the_proxy_and_the_service_drop_a_client_that_does_not_finish_its_headers(proxied):
    """nginx's client_header_timeout (10 s in deploy/nginx/) and the service's own
    --header-timeout (10 s; before issue 25 uvicorn kept such a connection open for ever): both
    close the connection, sending nothing."""
    (through_proxy,) = slow_clients(proxied.proxy_port, 1, tls=proxied.tls)
    (direct,) = slow_clients(int(proxied.service_url.rsplit(":", 1)[1]), 1)
    try:
        t = time.perf_counter()
        for conn in (through_proxy, direct):
            conn.settimeout(15)
            assert conn.recv(1024) == b""  # closed, nothing sent
            assert 8 < time.perf_counter() - t < 14
    finally:
        through_proxy.close()
        direct.close()
