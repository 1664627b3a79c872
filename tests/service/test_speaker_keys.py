"""Issue 26, Required 4 in part: a speaker's own keys (the credentials of its encoder devices)
send only as that speaker and do nothing else; a restarted encoder with its key is admitted at
once; by default (``senders_need_speaker_keys``) a tenant key only receives (no impersonation,
no squatting); revoking a key removes its participants at once; deleting the speaker deletes its
keys."""

from __future__ import annotations

import pytest

from proto.sframe import RoomKeyBundle
from service.api import create_app
from tests.helpers.service import ADMIN_KEY, CheckedClient, Service, settings_for


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def join(client, headers, participant: str, speaker: str | None = None, room: str = "standup"):
    body = {} if speaker is None else {"speaker": speaker}
    return client.post(f"/v1/rooms/{room}/participants/{participant}", json=body, headers=headers)


@pytest.fixture
def acme(service):
    """Tenant acme with speakers alice and bob, and a speaker key of alice's."""
    tenant = service.tenant("acme")
    for name in ("alice", "bob"):
        assert service.client.post("/v1/speakers", json={"name": name}, headers=tenant).status_code == 201
    issued = service.client.post("/v1/speakers/alice/keys", headers=tenant)
    assert issued.status_code == 201 and issued.json()["speaker"] == "alice", issued.text
    return service.client, tenant, bearer(issued.json()["key"]), issued.json()["id"]


def test_a_speaker_key_sends_only_as_its_speaker_and_does_nothing_else(acme) -> None:
    client, _, alice_key, _ = acme
    joined = join(client, alice_key, "enc-alice-1", "alice")
    assert joined.status_code == 200 and RoomKeyBundle.from_json(joined.content).own.speaker == "alice"
    for answer in (
        join(client, alice_key, "enc-bob-1", "bob"),  # another speaker: impersonation
        join(client, alice_key, "dec-1"),  # receiving
        client.get("/v1/speakers", headers=alice_key),
        client.post("/v1/speakers/alice/enrolments", content=b"PK", headers=alice_key),
        client.post("/v1/speakers/alice/keys", headers=alice_key),
    ):
        assert answer.status_code == 403, answer.text
    assert "alice" in join(client, alice_key, "dec-1").json()["detail"]


def test_a_restarted_encoder_is_admitted_at_once_under_its_own_key(acme) -> None:
    # The outside test's case: an encoder restarted within its 10 s lease was refused (409) and
    # exited.
    client, tenant, alice_key, _ = acme
    first = RoomKeyBundle.from_json(join(client, alice_key, "enc-alice-1", "alice").content)
    restarted = join(client, alice_key, "enc-alice-2", "alice")  # a new run, a new participant name
    assert restarted.status_code == 200, restarted.text
    again = RoomKeyBundle.from_json(restarted.content)
    assert again.epoch == first.epoch + 1 and again.own.base_key != first.own.base_key
    # Someone else (a tenant key) still cannot take alice's place.
    assert join(client, tenant, "enc-squat", "alice").status_code == 403
    # Nor can another of alice's keys (another device) while the first sends: two senders of one
    # speaker would share its key and counters.
    other = client.post("/v1/speakers/alice/keys", headers=tenant).json()["key"]
    assert join(client, bearer(other), "enc-alice-3", "alice").status_code == 409


def test_by_default_a_tenant_key_only_receives(service) -> None:
    # The outside test's impersonation: any tenant-key holder got a sending key for any speaker.
    client = service.client
    tenant = service.tenant("acme")
    client.post("/v1/speakers", json={"name": "alice"}, headers=tenant)
    alice_key = bearer(client.post("/v1/speakers/alice/keys", headers=tenant).json()["key"])
    squat = join(client, tenant, "enc-squat", "alice")
    assert squat.status_code == 403 and "speaker's own key" in squat.json()["detail"]
    assert join(client, alice_key, "enc-alice-1", "alice").status_code == 200
    receiver = RoomKeyBundle.from_json(join(client, tenant, "dec-1").content)
    assert receiver.own is None and [s.speaker for s in receiver.senders] == ["alice"]


def test_while_moving_to_speaker_keys_a_service_may_let_tenant_keys_send(tmp_path) -> None:
    # --no-senders-need-speaker-keys: the migration's first step (docs/deploy.md).
    data_dir = tmp_path / "service"
    settings = settings_for(data_dir, senders_need_speaker_keys=False)
    with CheckedClient(create_app(settings), raise_server_exceptions=True) as client:
        tenant = Service(client, data_dir, bearer(ADMIN_KEY)).tenant("acme")
        joined = join(client, tenant, "enc-legacy", "alice")
        assert joined.status_code == 200 and RoomKeyBundle.from_json(joined.content).own.speaker == "alice"


def test_revoking_a_speaker_key_removes_its_participants_at_once(acme) -> None:
    client, tenant, alice_key, key_id = acme
    join(client, alice_key, "enc-alice-1", "alice")
    before = RoomKeyBundle.from_json(join(client, tenant, "dec-1").content)
    assert [s.speaker for s in before.senders] == ["alice"]
    # Another member cannot remove alice's encoder with alice's key... nor alice remove others.
    assert client.delete("/v1/rooms/standup/participants/dec-1", headers=alice_key).status_code == 404
    revoked = client.delete(f"/v1/speakers/alice/keys/{key_id}", headers=tenant)
    assert revoked.status_code == 200 and revoked.json()["revoked_at"] is not None
    after = RoomKeyBundle.from_json(join(client, tenant, "dec-1").content)
    assert after.senders == () and after.epoch == before.epoch + 1  # gone now, not after 10 s
    assert join(client, alice_key, "enc-alice-1", "alice").status_code == 401
    listed = client.get("/v1/speakers/alice/keys", headers=tenant).json()
    assert [k["id"] for k in listed] == [key_id] and listed[0]["revoked_at"] is not None


def test_deleting_a_speaker_deletes_its_keys(acme) -> None:
    client, tenant, alice_key, _ = acme
    assert client.delete("/v1/speakers/alice", headers=tenant).status_code == 204
    assert join(client, alice_key, "enc-alice-1", "alice").status_code == 401
    assert client.post("/v1/speakers/nobody/keys", headers=tenant).status_code == 404
