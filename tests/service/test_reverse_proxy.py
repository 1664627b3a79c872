"""deploy/nginx/ in front of a real facecodec-service on loopback: the header timeouts uvicorn
lacks, tested with the slow-connection case of issue 16 (300 clients that never finish their
headers), and an upload through the proxy."""

from __future__ import annotations

import json
import shutil
import socket
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from launch.processes import ProcessGroup, nginx_config
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port


@pytest.fixture
def proxied(tmp_path) -> Iterator[tuple[str, str]]:
    """(proxy URL, service URL): the service under uvicorn and nginx in front of it."""
    nginx = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if nginx is None:
        pytest.skip("Debian's nginx is not installed (deploy/install-test-deps.sh installs it)")
    service_port, proxy_port = free_port(), free_port()
    with ProcessGroup(tmp_path / "logs", drop_env_prefix="FACECODEC_") as group:
        service = group.start_module(
            "service",
            "service",
            "--data-dir",
            str(tmp_path / "data"),
            "--port",
            str(service_port),
            "--no-zenoh",
            "--log-level",
            "warning",
            env={"FACECODEC_ADMIN_KEY": ADMIN_KEY},
        )
        group.wait_http(service, f"http://127.0.0.1:{service_port}/healthz")
        run_dir = tmp_path / "nginx"
        run_dir.mkdir()
        conf = nginx_config(run_dir, listen=proxy_port, service=service_port)
        proxy = group.start("nginx", [nginx, "-c", str(conf), "-g", "daemon off;"])
        group.wait_http(proxy, f"http://127.0.0.1:{proxy_port}/healthz", timeout=30)
        yield f"http://127.0.0.1:{proxy_port}", f"http://127.0.0.1:{service_port}"


def slow_clients(port: int, n: int) -> list[socket.socket]:
    """``n`` connections that send the start of their headers and then nothing."""
    sockets = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: slow\r\nX-Slow: ")
        sockets.append(s)
    return sockets


def timed_get(url: str) -> tuple[int, float]:
    t = time.perf_counter()
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.status, time.perf_counter() - t


def test_the_proxy_keeps_the_service_answering_while_300_clients_stall(proxied):
    proxy_url, _ = proxied
    port = int(proxy_url.rsplit(":", 1)[1])
    stalled = slow_clients(port, 300)
    try:
        status, seconds = timed_get(proxy_url + "/healthz")
        assert status == 200 and seconds < 2.0, seconds
        body = json.loads(urllib.request.urlopen(proxy_url + "/healthz", timeout=10).read())
        assert body["status"] == "ok"
    finally:
        for s in stalled:
            s.close()


def test_an_enrolment_upload_goes_through_the_proxy(proxied, enrolment_zip):
    proxy_url, _ = proxied
    admin = {"Authorization": f"Bearer {ADMIN_KEY}", "Content-Type": "application/json"}

    def call(method, path, body=None, headers=None):
        req = urllib.request.Request(proxy_url + path, data=body, method=method, headers=headers or admin)
        with urllib.request.urlopen(req, timeout=60) as r:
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


@pytest.mark.slow
def test_the_proxy_drops_a_client_that_does_not_finish_its_headers(proxied):
    """nginx's client_header_timeout (10 s in deploy/nginx/): the connection is closed; uvicorn
    alone has no such timeout and keeps it open."""
    proxy_url, service_url = proxied
    (through_proxy,) = slow_clients(int(proxy_url.rsplit(":", 1)[1]), 1)
    (direct,) = slow_clients(int(service_url.rsplit(":", 1)[1]), 1)
    try:
        through_proxy.settimeout(15)
        t = time.perf_counter()
        assert through_proxy.recv(1024) == b""  # closed by the proxy, nothing sent
        assert 8 < time.perf_counter() - t < 14
        direct.settimeout(0.5)
        with pytest.raises(TimeoutError):  # still open, waiting for the rest of the headers
            direct.recv(1024)
    finally:
        through_proxy.close()
        direct.close()
