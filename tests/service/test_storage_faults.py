"""Issue 16, item 4: a full disk (a small tmpfs) and a corrupt blob."""

from __future__ import annotations

import errno
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.api import create_app
from tests.helpers.files import files_under
from tests.helpers.service import ADMIN_KEY, CheckedClient, Service, settings_for

from .test_api import ZIP, finished_job


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """A 24 MB tmpfs (mounting needs root, as in CI; skipped with a message elsewhere)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=24m,mode=700", "tmpfs", str(mount)],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip() or done.returncode}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def fill(disk: Path, *, leave_bytes: int = 0) -> Path:
    """Write a filler file until the disk is full (or ``leave_bytes`` are left)."""
    filler = disk / "filler"
    chunk = b"\0" * (64 << 10)
    with open(filler, "wb") as f:
        try:
            while True:
                if leave_bytes and shutil.disk_usage(disk).free <= leave_bytes + len(chunk):
                    break
                f.write(chunk)
                f.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


def test_a_full_disk_answers_507_deletion_still_works_and_health_says_why(small_disk, enrolment_zip):
    data_dir = small_disk / "service"
    with CheckedClient(create_app(settings_for(data_dir, min_free_mb=4)), raise_server_exceptions=True) as c:
        s = Service(c, data_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})
        tenant = s.tenant("acme")
        for name in ("bob", "eve"):
            assert c.post("/v1/speakers", json={"name": name}, headers=tenant).status_code == 201
        assert c.get("/healthz").status_code == 200
        filler = fill(small_disk)
        r = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP})
        assert r.status_code == 507, r.text
        assert "insufficient storage" in r.json()["detail"] and "disk is full" in r.json()["detail"]
        assert files_under(data_dir / "work") == [] and files_under(data_dir / "blobs") == []
        assert c.get("/healthz").json() == {"status": "degraded"}  # anyone: the status only
        health = c.get("/healthz", headers=s.admin)
        assert health.status_code == 503 and health.json()["status"] == "degraded"
        assert any("free space" in p for p in health.json()["problems"]), health.json()
        # Deleting a speaker still works on the full disk.
        assert c.delete("/v1/speakers/eve", headers=tenant).status_code == 204
        assert c.get("/v1/speakers/eve", headers=tenant).status_code == 404
        filler.unlink()
        assert c.get("/healthz").status_code == 200
        r = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP})
        assert r.status_code == 202, r.text
        c.post(f"/v1/jobs/{r.json()['id']}/cancel", headers=tenant)


def test_running_out_of_space_while_unpacking_says_so(small_disk, enrolment_zip):
    data_dir = small_disk / "service"
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as c:
        s = Service(c, data_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})
        tenant = s.tenant("acme")
        c.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
        # Room for the upload itself but not for the corpus it unpacks to.
        fill(small_disk, leave_bytes=len(enrolment_zip) + (256 << 10))
        r = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP})
        assert r.status_code == 507, r.text
        assert "while unpacking" in r.json()["detail"], r.json()
        assert files_under(data_dir / "work") == []


def test_a_corrupt_blob_is_quarantined_and_never_served(service, enrolment_zip):
    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
    job = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP}).json()
    assert finished_job(c, tenant, job["id"])["state"] == "succeeded"
    model = c.get("/v1/speakers/bob/models", headers=tenant).json()[0]
    blob = service.data_dir / "blobs" / model["sha256"][:2] / model["sha256"][2:4] / model["sha256"]
    data = bytearray(blob.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte
    blob.write_bytes(bytes(data))
    r = c.get("/v1/speakers/bob/models/current", headers=tenant)
    assert r.status_code == 503 and "corrupt" in r.json()["detail"] and "quarantined" in r.json()["detail"]
    assert not blob.exists()
    quarantined = files_under(service.data_dir / "quarantine")
    assert len(quarantined) == 1 and quarantined[0].name.startswith(model["sha256"])
    assert c.get("/v1/speakers/bob/models/current", headers=tenant).status_code == 503  # still not served


def test_creating_a_speaker_or_a_key_on_a_full_disk_answers_507_not_500(small_disk):
    # The outside test's case: both gave 500 with a traceback (SQLite's "database or disk is
    # full" is not an OSError).
    data_dir = small_disk / "service"
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=False) as c:
        s = Service(c, data_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})
        tenant = s.tenant("acme")
        (data_dir / ".space-reserve").unlink()  # no reserve left to release
        filler = fill(small_disk)
        for answer in (
            c.post("/v1/speakers", json={"name": "x" * 60}, headers=tenant),
            c.post("/v1/tenants/acme/keys", headers=s.admin),
        ):
            assert answer.status_code == 507, answer.text
            assert "disk is full" in answer.json()["detail"]
        filler.unlink()
        assert c.post("/v1/speakers", json={"name": "bob"}, headers=tenant).status_code == 201


def test_a_database_locked_by_another_process_answers_503_within_a_second(tmp_path):
    # The outside test's case: requests hung 30 s, then 500.
    data_dir = tmp_path / "service"
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=False) as c:
        s = Service(c, data_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})
        tenant = s.tenant("acme")
        holder = subprocess.Popen(
            [
                sys.executable,
                "-c",
                "import sqlite3, sys, time; db = sqlite3.connect(sys.argv[1], isolation_level=None); "
                "db.execute('BEGIN EXCLUSIVE'); print('locked', flush=True); time.sleep(60)",
                str(data_dir / "facecodec.sqlite3"),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert holder.stdout.readline().strip() == "locked"
            for method, path, body in (
                ("GET", "/v1/speakers", None),
                ("POST", "/v1/speakers", {"name": "bob"}),
            ):
                t = time.perf_counter()
                answer = c.request(method, path, json=body, headers=tenant)
                assert time.perf_counter() - t < 1.0
                assert answer.status_code == 503 and answer.headers["retry-after"] == "1", answer.text
                assert "database is busy" in answer.json()["detail"]
        finally:
            holder.kill()
            holder.wait()
            holder.stdout.close()
        assert c.post("/v1/speakers", json={"name": "bob"}, headers=tenant).status_code == 201


def test_a_405_names_every_method_of_the_path(service):
    answer = service.client.request("PATCH", "/v1/speakers", headers=service.tenant("acme"))
    assert answer.status_code == 405
    assert answer.headers["allow"] == "GET, HEAD, POST", answer.headers
