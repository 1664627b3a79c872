"""``facecodec-service migrate``: an embedded deployment (SQLite, local blobs), used through its
API, moved into a real PostgreSQL and a real object store (weed), then served from there."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import sqlalchemy as sa

from service.api import create_app
from service.cli import main
from tests.helpers.service import ADMIN_KEY, CheckedClient, settings_for
from tests.service.conftest import bucket_of
from tests.service.test_api import ZIP, finished_job

pytestmark = pytest.mark.slow


def _objects_file(path: Path, settings) -> Path:
    path.write_text(json.dumps(dataclasses.asdict(settings)))
    path.chmod(0o600)
    return path


def _rows(url: str, query: str) -> list[tuple]:
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(row) for row in conn.execute(sa.text(query)).all()]
    finally:
        engine.dispose()


def _embedded_deployment(data_dir: Path, enrolment_zip: bytes) -> dict:
    """A tenant, a speaker built from the corpus, its own key, a room: what the API gave."""
    admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as c:
        assert c.post("/v1/tenants", json={"name": "acme"}, headers=admin).status_code == 201
        tenant = {"Authorization": f"Bearer {c.post('/v1/tenants/acme/keys', headers=admin).json()['key']}"}
        assert c.post("/v1/speakers", json={"name": "demo-a"}, headers=tenant).status_code == 201
        job = c.post(
            "/v1/speakers/demo-a/enrolments", content=enrolment_zip, headers={**tenant, **ZIP}
        ).json()
        assert finished_job(c, tenant, job["id"])["state"] == "succeeded"
        own = c.post("/v1/speakers/demo-a/keys", headers=tenant).json()["key"]
        sender = {"Authorization": f"Bearer {own}"}
        keys = c.post("/v1/rooms/standup/participants/enc-a", json={"speaker": "demo-a"}, headers=sender)
        assert keys.status_code == 200, keys.text
        model = c.get("/v1/speakers/demo-a/models/current", headers=tenant).content
        audit = c.get("/v1/audit", headers=tenant)
    return {
        "tenant": tenant,
        "sender": sender,
        "job": job["id"],
        "model": model,
        "keys": keys.json(),
        "audit": audit,
    }


def test_an_embedded_deployment_moves_whole_into_postgresql_and_a_bucket(
    tmp_path, postgres_url, object_store, enrolment_zip, capsys
) -> None:
    source = tmp_path / "embedded"
    before = _embedded_deployment(source, enrolment_zip)
    objects = _objects_file(tmp_path / "objects.json", bucket_of(object_store, "migrated"))
    args = ["migrate", "--from-data-dir", str(source), "--to-database-url", postgres_url]
    args += ["--to-object-store-file", str(objects), "--to-data-dir", str(tmp_path / "copy")]
    assert main(args) == 0
    said = capsys.readouterr()
    assert "--room-key-file" in said.out and "table models: 1 rows" in said.err
    rooms = "SELECT tenant, room, state FROM rooms ORDER BY room"
    copied = _rows(f"sqlite:///{source}/facecodec.sqlite3", rooms)
    assert [r[:2] for r in copied] == [("acme", "standup")] and _rows(postgres_url, rooms) == copied
    # The scaled deployment serves what the embedded one had, from PostgreSQL and the bucket.
    scaled = settings_for(
        tmp_path / "scaled",
        database_url=postgres_url,
        object_store_file=objects,
        room_key_file=source / "room-keys.secret",
        builds="queue",
    )
    with CheckedClient(create_app(scaled), raise_server_exceptions=True) as c:
        tenant, sender = before["tenant"], before["sender"]
        assert c.get("/v1/speakers/demo-a/models/current", headers=tenant).content == before["model"]
        assert c.get(f"/v1/jobs/{before['job']}", headers=tenant).json()["state"] == "succeeded"
        assert c.get("/v1/audit", headers=tenant).json() == before["audit"].json()
        # The instance started with the embedded secret (another is refused), and the room's
        # row is the embedded one: its keys, sealed, as they were.
        renewed = c.post("/v1/rooms/standup/participants/enc-a", json={"speaker": "demo-a"}, headers=sender)
        assert renewed.status_code == 200, renewed.text
    assert _rows(postgres_url, "SELECT COUNT(*) FROM uploads") == [(0,)]
    # Run again: the target is no longer empty, and nothing is merged.
    assert main(args) == 1
    assert "holds tenants already" in capsys.readouterr().err


def test_migrate_refuses_what_it_cannot_read(tmp_path, capsys) -> None:
    assert main(["migrate", "--from-data-dir", str(tmp_path / "none"), "--to-database-url", "sqlite://"]) == 2
    assert "no embedded deployment" in capsys.readouterr().err
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "facecodec.sqlite3").write_bytes(b"")
    loose = tmp_path / "objects.json"
    loose.write_text("{}")
    loose.chmod(0o644)
    args = ["migrate", "--from-data-dir", str(tmp_path / "src"), "--to-database-url", "sqlite://"]
    assert main([*args, "--to-object-store-file", str(loose)]) == 2
    assert "readable by others" in capsys.readouterr().err
