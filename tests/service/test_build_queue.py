"""Builds on the task queue (``--builds queue``): real ``facecodec-service`` instances and
``facecodec-service worker`` processes on one real PostgreSQL and a real object store (weed),
each worker with a data directory of its own (so it reads nothing of the instance that took the
upload)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from launch.processes import ProcessGroup, build_processes_under
from launch.scaled import ScaledProcesses, api_call, partial_upload
from service.build_queue import REQUEUE_EVERY_S, STALLED_AFTER_S, libpq_conninfo
from service.settings import ServiceSettings
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port, wait_for
from tests.service.conftest import bucket_of

pytestmark = pytest.mark.slow

#: The room-key secret of every instance on the module's database (another would be refused).
ROOM_SECRET = os.urandom(32).hex()


class Deployment(ScaledProcesses):
    """Instances and workers of one test (``launch/scaled.py``)."""

    def __init__(self, root: Path, database_url: str, object_store) -> None:
        group = ProcessGroup(root / "logs", drop_env_prefix="FACECODEC_")
        super().__init__(
            group,
            root,
            database_url=database_url,
            object_store=object_store,
            admin_key=ADMIN_KEY,
            room_secret_hex=ROOM_SECRET,
        )

    def start(self, name: str) -> str:
        return self.instance(name, free_port())

    def building_in(self, name: str) -> list[int]:
        """The pids of the build processes working under worker ``name``'s data directory."""
        return build_processes_under(self.data_dir(name))


def _tenant_with_speakers(base: str, *speakers: str) -> str:
    """A new tenant (of a name of its own: the module's tests share one database) and its key."""
    tenant = f"t-{os.urandom(4).hex()}"
    assert (
        api_call(
            base, "POST", "/v1/tenants", ADMIN_KEY, json.dumps({"name": tenant}).encode(), "application/json"
        )[0]
        == 201
    )
    key = api_call(base, "POST", f"/v1/tenants/{tenant}/keys", ADMIN_KEY)[1]["key"]
    for speaker in speakers:
        body = json.dumps({"name": speaker}).encode()
        assert api_call(base, "POST", "/v1/speakers", key, body, "application/json")[0] == 201
    return key


def _enrol(base: str, key: str, speaker: str, archive: bytes) -> str:
    status, job = api_call(
        base, "POST", f"/v1/speakers/{speaker}/enrolments", key, archive, "application/zip"
    )
    assert status == 202, job
    return job["id"]


def _finished(base: str, key: str, job_id: str, *, timeout: float = 240) -> dict:
    """The job once it is final (seen through ``base``)."""
    final = ("succeeded", "failed", "cancelled")
    found = wait_for(lambda: (j := _job(base, key, job_id))["state"] in final and j, timeout=timeout)
    assert isinstance(found, dict)
    return found


def _job(base: str, key: str, job_id: str) -> dict:
    status, job = api_call(base, "GET", f"/v1/jobs/{job_id}", key)
    assert status == 200, job
    return job


@pytest.fixture
def deployment(tmp_path, postgres_url, object_store, request):
    bucket = request.node.name.replace("_", "-")[:50].strip("-").lower()
    deployment = Deployment(tmp_path, postgres_url, bucket_of(object_store, bucket))
    try:
        yield deployment
    finally:
        deployment.group.stop_all()


def test_a_build_queued_on_one_instance_is_built_by_a_worker_and_seen_from_another(
    deployment, enrolment_zip
) -> None:
    a, b = deployment.start("svc-a"), deployment.start("svc-b")
    key = _tenant_with_speakers(a, "demo-a")
    # No worker yet: the build waits, and the instances say why they are degraded.
    job_id = _enrol(a, key, "demo-a", enrolment_zip)
    status, health = api_call(b, "GET", "/healthz", ADMIN_KEY)
    assert status == 503 and any("no build worker" in p for p in health["problems"]), health
    assert health["queued_builds"] == 1
    deployment.worker("worker-1")
    percents = []

    def done() -> dict | None:
        job = _job(b, key, job_id)  # progress seen from the instance that did not take the upload
        percents.append(job["percent"])
        return job if job["state"] in ("succeeded", "failed", "cancelled") else None

    job = wait_for(done, timeout=240, interval=0.5)
    assert job is not None and job["state"] == "succeeded", job
    assert len({p for p in percents if 0 < p < 100}) >= 2  # it progressed in steps, seen from B
    status, model = api_call(b, "GET", "/v1/speakers/demo-a", key)
    assert status == 200 and model["current_version"] == job["version_id"]
    # The worker kept nothing of the build, and the upload's instance unpacked nothing to build.
    assert not any((deployment.root / "worker-1" / "work").iterdir())
    assert not any((deployment.root / "svc-a" / "work").iterdir())
    assert api_call(a, "GET", "/healthz", ADMIN_KEY)[0] == 200


def test_a_build_cancelled_on_another_instance_stops_in_its_worker_at_once(deployment, enrolment_zip) -> None:
    a, b = deployment.start("svc-a"), deployment.start("svc-b")
    key = _tenant_with_speakers(a, "demo-a")
    deployment.worker("worker-1")
    job_id = _enrol(a, key, "demo-a", enrolment_zip)
    assert wait_for(lambda: deployment.building_in("worker-1") or None, timeout=60, interval=0.1)
    status, _ = api_call(b, "POST", f"/v1/jobs/{job_id}/cancel", key)
    assert status in (200, 202, 204)
    cancelled_at = time.monotonic()
    assert wait_for(lambda: not deployment.building_in("worker-1") or None, timeout=10, interval=0.05)
    stopped_in = time.monotonic() - cancelled_at
    assert stopped_in < 2.0, f"the build process outlived its cancel by {stopped_in:.1f} s"
    job = _job(a, key, job_id)
    assert job["state"] == "cancelled" and job["version_id"] is None
    assert api_call(a, "GET", "/v1/speakers/demo-a/models", key)[1] == []
    # The worker takes the next build as ever.
    job_id = _enrol(b, key, "demo-a", enrolment_zip)
    job = _finished(a, key, job_id)
    assert job and job["state"] == "succeeded", job


def test_a_build_whose_worker_is_killed_is_built_once_by_another_worker(deployment, enrolment_zip) -> None:
    a = deployment.start("svc-a")
    key = _tenant_with_speakers(a, "demo-a")
    deployment.worker("worker-1")
    job_id = _enrol(a, key, "demo-a", enrolment_zip)
    assert wait_for(lambda: deployment.building_in("worker-1") or None, timeout=60, interval=0.1)
    time.sleep(2.0)  # mid-build
    deployment.processes["worker-1"].send_signal(signal.SIGKILL)
    deployment.processes["worker-1"].wait(timeout=10)
    # Its build process dies with it (the kernel's parent-death signal).
    assert wait_for(lambda: not deployment.building_in("worker-1") or None, timeout=5, interval=0.05)
    killed_at = time.monotonic()
    deployment.worker("worker-2")
    job = _finished(a, key, job_id, timeout=STALLED_AFTER_S + REQUEUE_EVERY_S + 240)
    assert job and job["state"] == "succeeded", job
    took = time.monotonic() - killed_at
    assert "attempt 2" in job["log"], job["log"]
    models = api_call(a, "GET", "/v1/speakers/demo-a/models", key)[1]
    assert [m["version_id"] for m in models] == [job["version_id"]]  # built once, kept once
    # Noticed within STALLED_AFTER_S + REQUEUE_EVERY_S of the kill, then built again.
    assert took < STALLED_AFTER_S + REQUEUE_EVERY_S + 120, took


def test_builds_on_the_queue_need_postgresql(tmp_path, capsys) -> None:
    from service.cli import main

    with pytest.raises(ValueError, match="need PostgreSQL"):
        libpq_conninfo(f"sqlite:///{tmp_path}/x.sqlite3")
    assert libpq_conninfo("postgresql+psycopg://u:p@127.0.0.1:5/db") == "postgresql://u:p@127.0.0.1:5/db"
    with pytest.raises(ValueError, match="need PostgreSQL"):
        ServiceSettings(data_dir=tmp_path, admin_key=ADMIN_KEY, builds="queue")
    assert main(["worker", "--data-dir", str(tmp_path / "w"), "--database-url", "sqlite:///x"]) == 2
    assert "need PostgreSQL" in capsys.readouterr().err


def test_an_instance_killed_during_an_upload_and_a_build_loses_neither_and_keeps_nothing_half_made(
    deployment, enrolment_zip
) -> None:
    a, b = deployment.start("svc-a"), deployment.start("svc-b")
    key = _tenant_with_speakers(a, "demo-a", "demo-b")
    deployment.worker("worker-1")
    job_id = _enrol(a, key, "demo-a", enrolment_zip)
    assert wait_for(lambda: deployment.building_in("worker-1") or None, timeout=60, interval=0.1)
    upload = partial_upload(a, "/v1/speakers/demo-b/enrolments", key, enrolment_zip, "application/zip")
    time.sleep(0.5)
    deployment.processes["svc-a"].send_signal(signal.SIGKILL)  # mid-upload, mid-build
    deployment.processes["svc-a"].wait(timeout=10)
    upload.close()
    # The build A accepted carries on in its worker, and is seen from B.
    job = _finished(b, key, job_id)
    assert job and job["state"] == "succeeded", job
    # The half upload left no job, and B takes the speaker's upload whole.
    assert api_call(b, "GET", "/v1/speakers/demo-b/jobs", key)[1] == []
    second = _enrol(b, key, "demo-b", enrolment_zip)
    job = _finished(b, key, second)
    assert job and job["state"] == "succeeded", job


def test_the_object_store_stopped_for_10_s_delays_a_build_and_fails_requests_cleanly(
    deployment, object_store_server, enrolment_zip
) -> None:
    a = deployment.start("svc-a")
    key = _tenant_with_speakers(a, "demo-a")
    deployment.worker("worker-1")
    job_id = _enrol(a, key, "demo-a", enrolment_zip)
    assert wait_for(lambda: deployment.building_in("worker-1") or None, timeout=60, interval=0.1)
    object_store_server.stop()  # the build's corpus was read; its artifact is stored in the outage
    stopped = time.monotonic()
    try:
        status, _ = api_call(a, "GET", f"/v1/jobs/{job_id}", key)
        assert status == 200  # the job rows are in PostgreSQL
        status, problem = api_call(
            a, "POST", "/v1/speakers/demo-a/enrolments", key, enrolment_zip, "application/zip"
        )
        assert status == 503 and "blob store" in problem["detail"], (status, problem)
        status, health = api_call(a, "GET", "/healthz", ADMIN_KEY)
        assert status == 503 and health["blob_store"] is False
        time.sleep(max(0.0, 10.0 - (time.monotonic() - stopped)))
    finally:
        object_store_server.start()
    job = _finished(a, key, job_id)
    assert job and job["state"] == "succeeded", job
    # The model is whole: fetched and checked against its hash.
    status, artifact = api_call(a, "GET", "/v1/speakers/demo-a/models/current", key)
    assert status == 200 and len(artifact) > 0
    models = api_call(a, "GET", "/v1/speakers/demo-a/models", key)[1]
    assert [m["version_id"] for m in models] == [job["version_id"]]


def test_postgres_stopped_for_10_s_mid_build_delays_the_build_and_keeps_it_once(
    deployment, postgres, enrolment_zip
) -> None:
    a = deployment.start("svc-a")
    key = _tenant_with_speakers(a, "demo-a")
    deployment.worker("worker-1")
    job_id = _enrol(a, key, "demo-a", enrolment_zip)
    assert wait_for(lambda: deployment.building_in("worker-1") or None, timeout=60, interval=0.1)
    postgres.stop()
    try:
        status, _ = api_call(a, "GET", f"/v1/jobs/{job_id}", key)
        assert status == 503  # the database's fault, said so
        time.sleep(10.0)
    finally:
        postgres.start()
    job = _finished(a, key, job_id)
    assert job and job["state"] == "succeeded", job
    models = api_call(a, "GET", "/v1/speakers/demo-a/models", key)[1]
    assert [m["version_id"] for m in models] == [job["version_id"]]
    assert deployment.processes["worker-1"].poll() is None  # the worker outlived the outage
