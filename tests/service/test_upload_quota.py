"""Issue 25, quota and uploads: the quota is reserved in the database in the transaction that
makes the in-progress upload (so concurrent uploads, in one process or in two instances on one
database, never both take the last of it), counted while the upload is in progress, released by
a body timeout; uploads of one tenant at once are bounded; an aborted upload leaves one log line
and no traceback."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

from service.records import QuotaExceededError, TooManyUploadsError
from service.store import Store
from tests.helpers.files import files_under
from tests.helpers.hostile import variant
from tests.helpers.waiting import wait_for

MB = 1 << 20


def reserve_from_threads(
    stores: list[Store], n: int, nbytes: int, *, quota: int, tenant: str = "acme"
) -> list[str]:
    """``n`` threads (over ``stores`` in turn) each reserve ``nbytes`` at once; what each got."""
    barrier = threading.Barrier(n)
    outcome: list[str] = [""] * n

    def one(k: int) -> None:
        barrier.wait()
        try:
            stores[k % len(stores)].uploads.reserve(
                tenant, "bob", nbytes, quota_bytes=quota, max_in_progress=n, lifetime_s=60
            )
            outcome[k] = "reserved"
        except QuotaExceededError:
            outcome[k] = "quota"

    threads = [threading.Thread(target=one, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return outcome


def test_concurrent_reservations_from_two_instances_never_exceed_the_quota(tmp_path):
    first = Store(tmp_path / "data")
    second = Store(tmp_path / "data")  # a second service instance on the same database
    first.tenants.create("acme")
    first.speakers.create("acme", "bob")
    outcome = reserve_from_threads([first, second], 10, int(1.7 * MB), quota=5 * MB)
    assert outcome.count("reserved") == 2 and outcome.count("quota") == 8, outcome
    count, held = first.uploads.in_progress("acme")
    assert (count, held) == (2, 2 * int(1.7 * MB))
    first.close()
    second.close()


def test_a_reservation_grows_within_the_quota_and_expired_ones_count_for_nothing(tmp_path):
    store = Store(tmp_path / "data")
    store.tenants.create("acme")
    first = store.uploads.reserve("acme", "bob", MB, quota_bytes=5 * MB, max_in_progress=3, lifetime_s=60)
    store.uploads.grow("acme", first, 4 * MB, quota_bytes=5 * MB)
    with pytest.raises(QuotaExceededError, match="4.0 MB in 1 other upload"):
        store.uploads.reserve("acme", "bob", 2 * MB, quota_bytes=5 * MB, max_in_progress=3, lifetime_s=60)
    with pytest.raises(QuotaExceededError):
        store.uploads.grow("acme", first, 6 * MB, quota_bytes=5 * MB)
    store.uploads.reserve("acme", "bob", MB, quota_bytes=5 * MB, max_in_progress=3, lifetime_s=0.05)
    with pytest.raises(TooManyUploadsError, match="2 uploads in progress"):
        store.uploads.reserve("acme", "bob", 0, quota_bytes=5 * MB, max_in_progress=2, lifetime_s=60)
    time.sleep(0.1)  # the second has expired: it holds nothing and no longer counts
    assert store.uploads.in_progress("acme") == (1, 4 * MB)
    assert store.uploads.expire() == 1
    store.uploads.release(first)
    assert store.uploads.in_progress("acme") == (0, 0)
    store.close()


# -- through the HTTP API of a real service (uvicorn) ----------------------------------------


def stored_corpora(data: Path) -> int:
    """Bytes of the corpora the service keeps (every blob that is a zip archive)."""
    return sum(p.stat().st_size for p in files_under(data / "blobs") if p.read_bytes()[:2] == b"PK")


def test_ten_concurrent_uploads_under_a_5_mb_quota_store_at_most_5_mb(start_service, enrolment_zip):
    # The outside test's case: 10 concurrent 1.7 MB uploads under a 5 MB quota stored 17 MB
    # (MB here and in the service: 2**20 bytes).
    assert 1.5 * MB < len(enrolment_zip) < 2.5 * MB
    api, data, _ = start_service(
        "--tenant-quota-mb", "5", "--max-uploads-per-tenant", "10", "--queue-size", "16"
    )
    tenant = api.tenant("acme")
    api.speaker(tenant, "bob")
    archives = [variant(enrolment_zip, k) for k in range(10)]
    barrier = threading.Barrier(10)
    answers: list[tuple[int, dict]] = [(0, {})] * 10

    def upload(k: int) -> None:
        barrier.wait()
        answers[k] = api.enrol(tenant, "bob", archives[k])

    threads = [threading.Thread(target=upload, args=(k,)) for k in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    codes = [code for code, _ in answers]
    fit = (5 * MB) // len(archives[0])  # the uploads the quota has room for
    assert set(codes) == {202, 413} and codes.count(202) == fit, codes
    assert stored_corpora(data) <= 5 * MB
    refusal = next(body for code, body in answers if code == 413)
    assert "storage quota of 5 MB would be exceeded" in refusal["detail"], refusal
    for code, body in answers:
        if code == 202:
            api.call("POST", f"/v1/jobs/{body['id']}/cancel", None, tenant)


def held_upload(
    url: str, tenant: dict[str, str], speaker: str, *, declared: int, sent: bytes
) -> socket.socket:
    """An upload that declares ``declared`` bytes, sends ``sent`` and then holds the connection."""
    host, port = url.removeprefix("http://").split(":")
    conn = socket.create_connection((host, int(port)), timeout=30)
    head = (
        f"POST /v1/speakers/{speaker}/enrolments HTTP/1.1\r\nHost: {host}\r\n"
        f"Authorization: {tenant['Authorization']}\r\nContent-Type: application/zip\r\n"
        f"Content-Length: {declared}\r\n\r\n"
    )
    conn.sendall(head.encode() + sent)
    return conn


def read_answer(conn: socket.socket) -> bytes:
    """One HTTP answer on ``conn``: its head and its ``content-length`` bytes of body."""
    data = b""
    while b"\r\n\r\n" not in data:
        data += conn.recv(4096) or b"\r\n\r\n"
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(
        (
            int(line.split(b":")[1])
            for line in head.split(b"\r\n")
            if line.lower().startswith(b"content-length")
        ),
        0,
    )
    while len(body) < length and (more := conn.recv(4096)):
        body += more
    return head + b"\r\n\r\n" + body


def test_a_held_upload_counts_against_the_quota_until_its_body_timeout(start_service, enrolment_zip):
    # The outside test's case: uploads held open were not counted and had no body timeout.
    api, data, log = start_service("--tenant-quota-mb", "3", "--upload-idle-timeout", "2")
    tenant = api.tenant("acme")
    api.speaker(tenant, "bob")
    held = held_upload(api.url, tenant, "bob", declared=2 * MB, sent=enrolment_zip[: 256 << 10])
    try:
        time.sleep(0.5)
        code, body = api.enrol(tenant, "bob", enrolment_zip)
        assert code == 413 and "2.0 MB in 1 other upload(s) in progress" in body["detail"], body
        # The body timeout answers the held upload 408 and ends its reservation.
        held.settimeout(10)
        t = time.monotonic()
        answer = read_answer(held)
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert b"stalled or took too long" in answer and time.monotonic() - t < 5
    finally:
        held.close()
    code, body = api.enrol(tenant, "bob", enrolment_zip)
    assert code == 202, body
    api.call("POST", f"/v1/jobs/{body['id']}/cancel", None, tenant)
    assert not [p for p in files_under(data / "work") if p.parent.name.startswith("upload-")]


def test_uploads_in_progress_per_tenant_are_bounded_and_an_abort_leaves_no_traceback(
    start_service, enrolment_zip
):
    api, data, log = start_service("--max-uploads-per-tenant", "2")
    tenant, other = api.tenant("acme"), api.tenant("globex")
    api.speaker(tenant, "bob")
    api.speaker(other, "eve")
    held = [held_upload(api.url, tenant, "bob", declared=len(enrolment_zip), sent=b"PK") for _ in range(2)]
    try:
        time.sleep(0.5)
        code, body = api.enrol(tenant, "bob", enrolment_zip)
        assert code == 429 and "2 uploads in progress" in body["detail"], body
        code, body = api.enrol(other, "eve", enrolment_zip)  # another tenant is not held up
        assert code == 202, body
        api.call("POST", f"/v1/jobs/{body['id']}/cancel", None, other)
    finally:
        for conn in held:
            conn.close()  # aborted mid-body
    wait_for(lambda: "disconnected before the body ended" in log.read_text(), timeout=10)
    assert "Traceback" not in log.read_text() and "ClientDisconnect" not in log.read_text()
    code, body = api.enrol(tenant, "bob", enrolment_zip)  # the aborted uploads hold nothing
    assert code == 202, body
    api.call("POST", f"/v1/jobs/{body['id']}/cancel", None, tenant)
