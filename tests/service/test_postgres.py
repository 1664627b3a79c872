"""The same service code on a real PostgreSQL (Debian's postgresql, a throwaway cluster started
for this module on a loopback port; skipped with a message when the server binaries are absent)."""

from __future__ import annotations

import hashlib

import pytest
import sqlalchemy as sa

from proto.artifact import artifact_from_bytes
from service.api import create_app
from service.store import ConflictError, NotFoundError, Store
from tests.helpers.files import files_under
from tests.helpers.service import ADMIN_KEY, CheckedClient, settings_for
from tests.helpers.waiting import wait_for
from tests.service.test_upload_quota import MB, reserve_from_threads

pytestmark = pytest.mark.slow


def test_store_on_postgres(postgres_url, tmp_path):
    store = Store(tmp_path / "data", database_url=postgres_url)
    try:
        assert not store.db.is_sqlite
        store.tenants.create("acme")
        with pytest.raises(ConflictError):
            store.tenants.create("acme")
        key, secret = store.tenants.issue_key("acme")
        assert store.tenants.owner_of(secret).tenant == "acme"
        store.tenants.revoke_key("acme", key.id)
        assert store.tenants.owner_of(secret) is None
        store.speakers.create("acme", "bob")
        job = store.jobs.create("acme", "bob", "ab" * 32)
        assert store.jobs.update(job.id, state="running", stage="geometry", percent=5.0, log_line="started")
        assert store.jobs.fail_interrupted() == [job.id]
        failed = store.jobs.get("acme", job.id)
        assert failed.state == "failed" and "restart" in failed.error and "started" in failed.log
        record = store.models.add(
            "acme", "bob", artifact=b"model bytes", version_id="cd" * 32, report={"x": 1}, job_id=job.id
        )
        assert store.speakers.get("acme", "bob").current_version == record.version_id
        assert store.models.read("acme", "bob", "current")[1] == b"model bytes"
        assert store.counts()["models"] == 1
        store.speakers.delete("acme", "bob")
        with pytest.raises(NotFoundError):
            store.speakers.get("acme", "bob")
        assert files_under(tmp_path / "data" / "blobs") == []
    finally:
        store.close()


def test_two_instances_on_postgres_never_reserve_past_the_quota(postgres_url, tmp_path):
    # Two service instances (two Stores, two engines) on one PostgreSQL database: the tenant's
    # row lock makes their concurrent reservations take turns.
    first = Store(tmp_path / "a", database_url=postgres_url)
    second = Store(tmp_path / "b", database_url=postgres_url)
    try:
        first.tenants.create("quota")
        outcome = reserve_from_threads([first, second], 10, int(1.7 * MB), quota=5 * MB, tenant="quota")
        assert outcome.count("reserved") == 2 and outcome.count("quota") == 8, outcome
        assert second.uploads.in_progress("quota") == (2, 2 * int(1.7 * MB))
    finally:
        with first.db.tx() as conn:
            conn.execute(sa.text("DELETE FROM tenants WHERE name = 'quota'"))
        first.close()
        second.close()


def test_enrolment_through_the_api_on_postgres(postgres_url, tmp_path, enrolment_zip):
    admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
    settings = settings_for(tmp_path / "data", database_url=postgres_url)
    with CheckedClient(create_app(settings), raise_server_exceptions=True) as c:
        assert c.post("/v1/tenants", json={"name": "pg"}, headers=admin).status_code == 201
        tenant = {"Authorization": f"Bearer {c.post('/v1/tenants/pg/keys', headers=admin).json()['key']}"}
        assert c.post("/v1/speakers", json={"name": "demo-a"}, headers=tenant).status_code == 201
        job = c.post(
            "/v1/speakers/demo-a/enrolments",
            content=enrolment_zip,
            headers={**tenant, "Content-Type": "application/zip"},
        ).json()

        def done():
            state = c.get(f"/v1/jobs/{job['id']}", headers=tenant).json()
            return state if state["state"] not in ("queued", "running") else None

        assert wait_for(done, timeout=120)["state"] == "succeeded"
        model = c.get("/v1/speakers/demo-a/models/current", headers=tenant)
        assert hashlib.sha256(model.content).hexdigest() == model.headers["x-content-sha256"]
        assert model.headers["etag"] == f'"{artifact_from_bytes(model.content).version_id}"'
        assert c.delete("/v1/speakers/demo-a", headers=tenant).status_code == 204
        assert files_under(tmp_path / "data" / "blobs") == []


def _fresh_database(url: str, name: str) -> str:
    """A new empty database on the test cluster; its URL."""
    base = url.rsplit("/", 1)[0]
    engine = sa.create_engine(base + "/postgres", isolation_level="AUTOCOMMIT")
    with engine.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    engine.dispose()
    return f"{base}/{name}"


def test_migrations_on_postgres_from_empty_and_from_the_schema_before_them(postgres_url, tmp_path):
    from .test_migrations import BEFORE_MIGRATIONS

    empty = Store(tmp_path / "a", database_url=_fresh_database(postgres_url, "migrate_empty"))
    try:
        assert empty.schema_version == "0009"
        assert "jobs_by_state" in {i["name"] for i in sa.inspect(empty.db.engine).get_indexes("jobs")}
        tables = set(sa.inspect(empty.db.engine).get_table_names())
        assert {"procrastinate_jobs", "procrastinate_workers"} <= tables  # the build queue's
    finally:
        empty.close()
    url = _fresh_database(postgres_url, "migrate_old")
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        for statement in BEFORE_MIGRATIONS:
            conn.execute(sa.text(statement))
        conn.execute(sa.text("INSERT INTO tenants (name, created_at) VALUES ('acme', 1.0)"))
    engine.dispose()
    old = Store(tmp_path / "b", database_url=url)
    try:
        assert old.schema_version == "0009"
        assert [t.name for t in old.tenants.all()] == ["acme"]
        assert "jobs_by_state" in {i["name"] for i in sa.inspect(old.db.engine).get_indexes("jobs")}
    finally:
        old.close()
