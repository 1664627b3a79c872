"""Issue 25, an HTTP edge that holds, straight at uvicorn as docs/service.md starts it: 1,000
idle connections (no bytes) from 127.0.0.2-9 no longer make it answer 503 (uvicorn counted them
against its connection limit for as long as they were held); headers are bounded in size and
count; a slow sender of headers is dropped; progress-event streams are bounded per tenant."""

from __future__ import annotations

import socket
import statistics
import time
import urllib.error
import urllib.request

import pytest

pytestmark = pytest.mark.slow


def idle_connections(port: int, n: int) -> list[socket.socket]:
    """``n`` connections from 127.0.0.2-9 that send nothing."""
    held = []
    for k in range(n):
        conn = socket.socket()
        conn.bind((f"127.0.0.{2 + k % 8}", 0))
        conn.settimeout(5)
        try:
            conn.connect(("127.0.0.1", port))
        except OSError:
            conn.close()
            continue
        held.append(conn)
    return held


def timed_get(url: str, headers=None) -> tuple[int, float]:
    t = time.perf_counter()
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=10) as r:
            return r.status, time.perf_counter() - t
    except urllib.error.HTTPError as exc:
        return exc.code, time.perf_counter() - t


def port_of(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def test_1000_idle_connections_do_not_stop_the_service_and_are_dropped(start_service):
    api, _, log = start_service("--header-timeout", "3")
    held = idle_connections(port_of(api.url), 1000)
    try:
        answers = [timed_get(api.url + "/healthz") for _ in range(20)]
        codes = [code for code, _ in answers]
        seconds = sorted(s for _, s in answers)
        assert codes == [200] * 20, codes
        assert seconds[-1] < 1.0, f"median {statistics.median(seconds):.3f} s, slowest {seconds[-1]:.3f} s"
        # One address holds at most 64: the rest were closed at once; the others go at the
        # header timeout.
        time.sleep(4)
        still_open = 0
        for conn in held:
            conn.settimeout(0.01)
            try:
                still_open += conn.recv(1) != b""
            except TimeoutError:
                still_open += 1
            except OSError:
                pass
        assert still_open == 0, f"{still_open} idle connections still open after the header timeout"
    finally:
        for conn in held:
            conn.close()
    assert "Traceback" not in log.read_text()


def raw_request(port: int, head: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as conn:
        conn.sendall(head)
        answer = b""
        while chunk := conn.recv(65536):
            answer += chunk
            if b"\r\n\r\n" in answer:
                break
        return answer


def test_headers_are_bounded_in_size_and_count(start_service):
    api, _, _ = start_service()
    port = port_of(api.url)
    long_line = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Long: " + b"a" * 100_000 + b"\r\n\r\n"
    headers = b"".join(b"X-%d: 1\r\n" % i for i in range(5000))
    many = b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + headers + b"\r\n"
    for head in (long_line, many):
        answer = raw_request(port, head)
        assert answer.startswith((b"HTTP/1.1 431", b"HTTP/1.1 400")), answer[:100]
    assert raw_request(port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").startswith(b"HTTP/1.1 200")


def test_a_client_that_does_not_finish_its_headers_is_dropped(start_service):
    api, _, _ = start_service("--header-timeout", "2")
    with socket.create_connection(("127.0.0.1", port_of(api.url)), timeout=10) as conn:
        conn.sendall(b"GET /healthz HTTP/1.1\r\nHost: slow\r\nX-Slow: ")
        t = time.perf_counter()
        assert conn.recv(1024) == b""
        assert 1.5 < time.perf_counter() - t < 5


def test_event_streams_are_bounded_per_tenant(start_service, enrolment_zip):
    api, _, _ = start_service("--max-event-streams", "2", "--workers", "1")
    tenant = api.tenant("acme")
    api.speaker(tenant, "bob")
    code, job = api.enrol(tenant, "bob", enrolment_zip)
    assert code == 202, job
    url = f"{api.url}/v1/jobs/{job['id']}/events"
    request = urllib.request.Request(url, headers=tenant)
    streams = [urllib.request.urlopen(request, timeout=10) for _ in range(2)]
    try:
        assert all(s.status == 200 for s in streams)
        assert timed_get(url, tenant)[0] == 429
    finally:
        for s in streams:
            s.close()
    time.sleep(1.5)  # the streams notice the disconnection at their next poll
    with urllib.request.urlopen(urllib.request.Request(url, headers=tenant), timeout=10) as again:
        assert again.status == 200
    api.call("POST", f"/v1/jobs/{job['id']}/cancel", None, tenant)


def _other_addresses() -> list[str]:
    """This machine's IPv4 addresses other than the loopback's (from ``ip -4 -o addr``)."""
    import subprocess

    done = subprocess.run(["ip", "-4", "-o", "addr", "show"], capture_output=True, text=True)
    found = [line.split()[3].split("/")[0] for line in done.stdout.splitlines() if len(line.split()) > 3]
    return [a for a in found if not a.startswith("127.")]


def test_the_service_as_documented_is_not_reachable_from_other_addresses(start_service):
    # docs/service.md and the systemd unit bind it to 127.0.0.1 (the default --host): only
    # nginx on the same host reaches it.
    others = _other_addresses()
    if not others:
        pytest.skip("this machine has no address besides the loopback's")
    api, _, _ = start_service()
    port = port_of(api.url)
    for address in others:
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection((address, port), timeout=2).close()
    assert timed_get(api.url + "/healthz")[0] == 200
