"""Rooms kept in the service's database: an SQLite service keeps them over a restart, every
instance on one PostgreSQL shares them (a participant joins on one and renews on another, and
losing an instance loses no room), their keys sealed at rest with the room-key secret."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa

from launch.processes import ProcessGroup
from proto.sframe import RoomKeyBundle
from service.migrations import migrate_to_head
from service.rooms import LEASE_S, RoomKeyAuthority, room_secret
from service.stores.rooms import RoomRows
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port

SECRET = bytes(range(32))


@pytest.fixture
def rows_on() -> Iterator[Callable[[str], RoomRows]]:
    """Room rows on a database URL (its schema migrated); their engines closed at the end."""
    engines: list[sa.Engine] = []

    def make(url: str) -> RoomRows:
        engine = sa.create_engine(url)
        engines.append(engine)
        migrate_to_head(engine)
        return RoomRows(engine)

    yield make
    for engine in engines:
        engine.dispose()


def _authority(rows: RoomRows, now: list[float], secret: bytes = SECRET) -> RoomKeyAuthority:
    return RoomKeyAuthority(
        model_version_of=lambda t, s: None, rows=rows, secret=secret, clock=lambda: now[0]
    )


def test_an_sqlite_services_rooms_outlive_its_restart_and_their_keys_are_sealed(tmp_path, rows_on) -> None:
    url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    now = [1000.0]
    first = _authority(rows_on(url), now)
    sent = first.join("acme", "standup", "enc-a", speaker="demo-a")
    seen = first.join("acme", "standup", "dec-1")
    # A new authority on the same database (the service restarted): the same room, epoch, keys.
    now[0] += 2.0
    again_rows = rows_on(url)
    again = _authority(again_rows, now)
    assert again.join("acme", "standup", "dec-1") == seen
    assert again.join("acme", "standup", "enc-a", speaker="demo-a").own == sent.own
    # The database holds no key in the clear: each is sealed under the secret and its context.
    with again_rows.engine.connect() as conn:
        stored = conn.execute(sa.text("SELECT state FROM rooms")).scalar_one()
    assert sent.own is not None and sent.own.base_key.hex() not in stored
    assert json.loads(stored)["senders"]["demo-a"]["key"] != sent.own.base_key.hex()
    # Another secret on the same database is refused at once, saying what to do.
    with pytest.raises(ValueError, match="same secret file"):
        _authority(rows_on(url), now, secret=bytes(32))


def test_a_lapsed_rooms_row_is_deleted_by_the_sweep(tmp_path, rows_on) -> None:
    rows = rows_on(f"sqlite:///{tmp_path / 'service.sqlite3'}")
    now = [1000.0]
    authority = _authority(rows, now)
    authority.join("acme", "r1", "dec-1")
    authority.join("acme", "r2", "dec-2")
    now[0] += LEASE_S / 2
    authority.join("acme", "r2", "dec-2")  # r2 is renewed, r1 is not
    now[0] += LEASE_S / 2 + 1
    assert authority.sweep() == 1
    assert rows.rooms_of("acme") == ["r2"] and authority.epoch("acme", "r1") is None


def test_the_room_key_secret_file_is_made_owner_only_and_checked(tmp_path) -> None:
    path = tmp_path / "room-keys.secret"
    made = room_secret(path)
    assert len(made) == 32 and path.stat().st_mode & 0o777 == 0o600
    assert room_secret(path) == made  # kept, not replaced
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        room_secret(path)
    path.chmod(0o600)
    path.write_text("not hex\n")
    with pytest.raises(ValueError, match="64 hex digits"):
        room_secret(path)


# -- on PostgreSQL ---------------------------------------------------------------------------
@pytest.mark.slow
def test_instances_on_one_postgres_share_rooms_and_join_one_room_at_once(postgres_url, rows_on) -> None:
    now = [5000.0]
    a, b = _authority(rows_on(postgres_url), now), _authority(rows_on(postgres_url), now)
    bundles: dict[str, RoomKeyBundle] = {}
    errors: list[BaseException] = []

    def join(authority: RoomKeyAuthority, k: int) -> None:
        try:
            bundles[f"enc-{k}"] = authority.join("acme", "big", f"enc-{k}", speaker=f"spk-{k}")
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=join, args=(a if k % 2 else b, k)) for k in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    # Sixteen senders through two instances at once: sixteen distinct slots, no key lost.
    final = a.join("acme", "big", "dec-1")
    assert len(final.senders) == 16 and len({s.kid for s in final.senders}) == 16
    assert b.join("acme", "big", "dec-1") == final
    for k in range(16):
        assert final.sender(f"spk-{k}").base_key == bundles[f"enc-{k}"].own.base_key
    # A leave on one instance rotates the room for both.
    assert b.leave("acme", "big", "enc-3")
    assert a.join("acme", "big", "dec-1").epoch == final.epoch + 1


class _Instance:
    """``facecodec-service`` on the shared PostgreSQL (its own data directory and port)."""

    def __init__(self, root: Path, name: str, database_url: str, room_key: Path, admin_key: Path) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.group = ProcessGroup(root / name, drop_env_prefix="FACECODEC_")
        self.proc = self.group.start_module(
            name,
            "service",
            *("--data-dir", str(root / name / "data"), "--port", str(self.port)),
            *("--admin-key-file", str(admin_key), "--database-url", database_url),
            *("--room-key-file", str(room_key), "--instance", name, "--log-level", "warning"),
        )
        self.group.wait_http(self.proc, self.base + "/healthz")

    def call(self, method: str, path: str, key: str, body: dict | None = None) -> tuple[int, dict]:
        data = None if body is None else json.dumps(body).encode()
        headers = {"Authorization": f"Bearer {key}", "Content-Type": "application/json"}
        request = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=30) as r:
                raw = r.read()
                return r.status, json.loads(raw) if raw else {}
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"{}")


@pytest.mark.slow
def test_a_renewal_on_instance_b_after_instance_a_is_killed_keeps_keys_and_room(
    postgres_url, tmp_path
) -> None:
    admin_key = tmp_path / "admin.key"
    admin_key.write_text(ADMIN_KEY + "\n")
    room_key = tmp_path / "room-keys.secret"
    # Made at set-up, given to both instances (this module's database already holds rooms
    # sealed with SECRET: another secret would be refused, as the first test shows).
    room_key.write_text(SECRET.hex() + "\n")
    room_key.chmod(0o600)
    a = _Instance(tmp_path, "svc-a", postgres_url, room_key, admin_key)
    b = _Instance(tmp_path, "svc-b", postgres_url, room_key, admin_key)
    try:
        assert a.call("POST", "/v1/tenants", ADMIN_KEY, {"name": "acme"})[0] == 201
        tenant = a.call("POST", "/v1/tenants/acme/keys", ADMIN_KEY)[1]["key"]
        assert a.call("POST", "/v1/speakers", tenant, {"name": "demo-a"})[0] == 201
        speaker = a.call("POST", "/v1/speakers/demo-a/keys", tenant)[1]["key"]
        status, sent = a.call("POST", "/v1/rooms/standup/participants/enc-a", speaker, {"speaker": "demo-a"})
        assert status == 200, sent
        status, seen = a.call("POST", "/v1/rooms/standup/participants/dec-1", tenant, {})
        assert status == 200, seen
        a.proc.kill()  # instance A is lost, mid-meeting
        a.proc.wait(timeout=30)
        # Both participants renew on B: the same room, epoch and keys (nothing rotated).
        status, renewed = b.call(
            "POST", "/v1/rooms/standup/participants/enc-a", speaker, {"speaker": "demo-a"}
        )
        assert status == 200, renewed
        assert RoomKeyBundle.from_json(renewed).own == RoomKeyBundle.from_json(sent).own
        status, viewer = b.call("POST", "/v1/rooms/standup/participants/dec-1", tenant, {})
        assert status == 200 and RoomKeyBundle.from_json(viewer) == RoomKeyBundle.from_json(seen)
        # And a leave on B rotates the room A made.
        assert b.call("DELETE", "/v1/rooms/standup/participants/dec-1", tenant)[0] == 204
        status, after = b.call("POST", "/v1/rooms/standup/participants/enc-a", speaker, {"speaker": "demo-a"})
        assert status == 200 and after["epoch"] == seen["epoch"] + 1
    finally:
        for instance in (a, b):
            instance.group.stop_all()


@pytest.mark.slow
def test_while_postgres_is_down_renewals_fail_cleanly_and_succeed_at_once_on_its_return(
    postgres, rows_on
) -> None:
    now = [1000.0]
    authority = _authority(rows_on(postgres.url), now)
    before = authority.join("acme", "outage", "enc-a", speaker="demo-a")
    authority.join("acme", "outage", "dec-1")
    postgres.stop()
    try:
        # A renewal meanwhile fails as the database's fault (the service answers 503 with
        # Retry-After); the participants keep the keys they hold (transport/room_keys.py).
        now[0] += 5.0
        with pytest.raises(sa.exc.OperationalError):
            authority.join("acme", "outage", "enc-a", speaker="demo-a")
    finally:
        postgres.start()
    back_at = time.monotonic()
    now[0] += 2 * LEASE_S  # the outage outlasted the lease: nobody could renew
    renewed = authority.join("acme", "outage", "enc-a", speaker="demo-a")
    # The first renewal after the server returned succeeds (the pool tests each connection
    # before use); leases count again from the return, so nobody lapsed and nothing rotated.
    assert time.monotonic() - back_at < 2.0
    assert renewed.epoch == before.epoch and renewed.own == before.own
    assert {s.speaker for s in authority.join("acme", "outage", "dec-1").senders} == {"demo-a"}
    # From then on leases run as ever: a participant silent for a lease is gone.
    now[0] += LEASE_S / 2
    authority.join("acme", "outage", "enc-a", speaker="demo-a")
    now[0] += LEASE_S / 2 + 1
    after = authority.join("acme", "outage", "enc-a", speaker="demo-a")
    assert after.epoch == before.epoch + 1 and after.session == before.session


def test_the_service_refuses_to_start_with_a_bad_secret_or_object_store_file(tmp_path, capsys) -> None:
    from service.cli import main

    key = tmp_path / "admin.key"
    key.write_text(ADMIN_KEY + "\n")
    common = ["--data-dir", str(tmp_path / "data"), "--admin-key-file", str(key), "--no-zenoh"]
    shared = tmp_path / "room-keys.secret"
    shared.write_text(SECRET.hex() + "\n")
    shared.chmod(0o644)
    assert main([*common, "--room-key-file", str(shared)]) == 2
    assert "readable by others: chmod 600 it" in capsys.readouterr().err
    assert main([*common, "--object-store-file", str(tmp_path / "missing.json")]) == 2
    err = capsys.readouterr().err
    assert "refusing to start: cannot read" in err and "missing.json" in err


@pytest.mark.slow
def test_a_participant_silent_through_a_postgres_outage_longer_than_its_lease_keeps_its_room(
    postgres, tmp_path
) -> None:
    # Through the service: its renewals during the outage fail at the key check, before they
    # reach the rooms; the 503 they get still tells the rooms that nobody could renew.
    from service.api import create_app
    from tests.helpers.service import CheckedClient, settings_for

    room_key = tmp_path / "room-keys.secret"
    room_key.write_text(SECRET.hex() + "\n")
    room_key.chmod(0o600)
    settings = settings_for(tmp_path / "svc", database_url=postgres.url, room_key_file=room_key)
    admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with CheckedClient(create_app(settings), raise_server_exceptions=True) as c:
        assert c.post("/v1/tenants", json={"name": "quiet"}, headers=admin).status_code == 201
        key = {"Authorization": f"Bearer {c.post('/v1/tenants/quiet/keys', headers=admin).json()['key']}"}
        before = c.post("/v1/rooms/silent/participants/dec-1", json={}, headers=key).json()
        joined = time.monotonic()
        postgres.stop()
        try:
            refused = c.post("/v1/rooms/silent/participants/dec-1", json={}, headers=key)
            assert refused.status_code == 503 and refused.headers["retry-after"]
            time.sleep(max(0.0, LEASE_S + 1.0 - (time.monotonic() - joined)))
        finally:
            postgres.start()
        after = c.post("/v1/rooms/silent/participants/dec-1", json={}, headers=key)
        assert after.status_code == 200, after.text
        assert (after.json()["session"], after.json()["epoch"]) == (before["session"], before["epoch"])
