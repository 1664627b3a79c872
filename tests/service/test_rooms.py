"""Room keys at the service: who gets which key, rotation when anyone leaves, tenants apart."""

from __future__ import annotations

import pytest

from proto.sframe import RoomKeyBundle, epoch_of
from service.rooms import (
    MAX_ROOMS_PER_TENANT,
    MIN_ROTATION_INTERVAL_S,
    RoomFullError,
    RoomKeyAuthority,
    SpeakerTakenError,
)


def _join(service, headers, room: str, participant: str, speaker: str | None = None) -> RoomKeyBundle:
    """Join ``room``: to receive with ``headers`` (a tenant key), or to send as ``speaker`` with
    that speaker's own key (the service admits no other sender)."""
    body = {} if speaker is None else {"speaker": speaker}
    if speaker is not None:
        headers = service.sender(headers, speaker)
    r = service.client.post(f"/v1/rooms/{room}/participants/{participant}", json=body, headers=headers)
    assert r.status_code == 200, r.text
    return RoomKeyBundle.from_json(r.json())


def test_senders_get_own_keys_receivers_get_all_and_a_leave_rotates_every_key(service) -> None:
    acme = service.tenant("acme")
    a = _join(service, acme, "standup", "enc-a", "demo-a")
    b = _join(service, acme, "standup", "enc-b", "demo-b")
    viewer = _join(service, acme, "standup", "dec-1")
    assert a.own is not None and a.own.speaker == "demo-a" and viewer.own is None
    assert {s.speaker for s in viewer.senders} == {"demo-a", "demo-b"}
    assert viewer.sender("demo-a") == a.own and viewer.sender("demo-b") == b.own
    assert viewer.sender("demo-a").model_version is None  # no model enrolled: nothing vouched
    assert a.own.base_key != b.own.base_key and a.epoch == viewer.epoch == 0
    # Renewing changes nothing; the viewer leaving replaces every key (it held them all).
    assert _join(service, acme, "standup", "dec-1") == viewer
    r = service.client.delete("/v1/rooms/standup/participants/dec-1", headers=acme)
    assert r.status_code == 204
    after = _join(service, acme, "standup", "enc-a", "demo-a")
    assert after.epoch == 1 and epoch_of(after.own.kid) == 1
    assert after.own.base_key != a.own.base_key
    assert after.sender("demo-b").base_key != b.own.base_key
    assert service.client.delete("/v1/rooms/standup/participants/dec-1", headers=acme).status_code == 404


def test_tenants_rooms_are_apart_and_keys_need_a_tenant_key(service) -> None:
    acme, other = service.tenant("acme"), service.tenant("other")
    _join(service, acme, "standup", "enc-a", "demo-a")
    theirs = _join(service, other, "standup", "dec-x")
    assert theirs.tenant == "other" and theirs.senders == ()
    r = service.client.post("/v1/rooms/standup/participants/x", json={})
    assert r.status_code == 401
    r = service.client.post("/v1/rooms/standup/participants/x", json={}, headers=service.admin)
    assert r.status_code == 403
    another = service.client.post("/v1/speakers/demo-a/keys", headers=acme).json()["key"]
    r = service.client.post(
        "/v1/rooms/standup/participants/enc-2",
        json={"speaker": "demo-a"},
        headers={"Authorization": f"Bearer {another}"},
    )
    assert r.status_code == 409 and "already sending" in r.json()["detail"]
    r = service.client.post("/v1/rooms/Bad*/participants/x", json={}, headers=acme)
    assert r.status_code == 422


def test_a_participant_silent_past_its_lease_is_gone_and_the_room_rotates() -> None:
    now = [0.0]
    versions = {("acme", "demo-a"): "cd" * 32}
    authority = RoomKeyAuthority(
        model_version_of=lambda t, s: versions.get((t, s)), lease_s=10.0, clock=lambda: now[0]
    )
    first = authority.join("acme", "r", "enc-a", speaker="demo-a")
    authority.join("acme", "r", "dec-1")
    assert first.sender("demo-a").model_version == "cd" * 32
    now[0] = 8.0
    authority.join("acme", "r", "enc-a", speaker="demo-a")  # renewed; dec-1 is not
    now[0] = 12.0
    renewed = authority.join("acme", "r", "enc-a", speaker="demo-a")
    assert renewed.epoch == 1 and authority.rotations == 1
    assert renewed.own.base_key != first.own.base_key
    with pytest.raises(SpeakerTakenError):
        authority.join("acme", "r", "enc-other", speaker="demo-a")
    # The service now vouches for a re-enrolled model: the next bundle says so.
    versions[("acme", "demo-a")] = "ef" * 32
    assert authority.join("acme", "r", "enc-a", speaker="demo-a").own.model_version == "ef" * 32
    assert authority.leave("acme", "r", "enc-a") and authority.epoch("acme", "r") is None


def test_a_join_and_leave_flood_rotates_a_room_at_most_once_per_interval() -> None:
    # The outside test's flood: 39 join + leave a second from one client collapsed a meeting.
    now = [0.0]
    authority = RoomKeyAuthority(model_version_of=lambda t, s: None, clock=lambda: now[0])
    authority.join("acme", "r", "enc-a", speaker="demo-a")
    for i in range(390):  # 10 s of the flood
        now[0] = i / 39
        if i % 78 == 0:
            authority.join("acme", "r", "enc-a", speaker="demo-a")  # the genuine encoder renews
        authority.join("acme", "r", f"flood-{i}")
        assert authority.leave("acme", "r", f"flood-{i}")
    assert authority.rotations <= 10 / MIN_ROTATION_INTERVAL_S + 1, authority.rotations
    # The last leave is settled by the next renewal after the interval: nothing is left unrotated.
    epoch = authority.epoch("acme", "r")
    now[0] += MIN_ROTATION_INTERVAL_S
    assert authority.join("acme", "r", "enc-a", speaker="demo-a").epoch == epoch + 1


def test_rooms_whose_participants_lapsed_are_swept_and_free_the_tenants_limit() -> None:
    # The outside test's case: after 1,024 rooms of crashed clients the tenant could not open a
    # room until the service restarted.
    now = [0.0]
    authority = RoomKeyAuthority(model_version_of=lambda t, s: None, lease_s=10.0, clock=lambda: now[0])
    for k in range(MAX_ROOMS_PER_TENANT):
        authority.join("acme", f"room-{k}", "dec-1")
    with pytest.raises(RoomFullError):
        authority.join("acme", "one-more", "dec-1")
    assert authority.join("globex", "theirs", "dec-1").epoch == 0  # other tenants are not held up
    now[0] = 11.0  # every acme participant has lapsed (their clients crashed)
    assert authority.join("acme", "one-more", "dec-1").epoch == 0
    assert authority.rooms("acme") == 1 and authority.rooms("globex") == 0


def test_a_senders_signing_key_is_bound_to_its_speaker_with_its_keys_issue_time(service) -> None:
    acme = service.tenant("acme")
    public = "ab" * 32
    body = {"speaker": "demo-a", "signing_key": public}
    demo_a = service.sender(acme, "demo-a")
    r = service.client.post("/v1/rooms/standup/participants/enc-a", json=body, headers=demo_a)
    assert r.status_code == 200, r.text
    sender = RoomKeyBundle.from_json(r.json()).own
    assert sender is not None and sender.signing_key == bytes.fromhex(public) and sender.issued_at > 1.7e9
    viewer = _join(service, acme, "standup", "dec-1")
    assert viewer.sender("demo-a") == sender  # every receiver learns whose signatures to accept
    # Another signing key under the same participant is a leave and a new join: the keys rotate.
    other = {"speaker": "demo-a", "signing_key": "cd" * 32}
    r = service.client.post("/v1/rooms/standup/participants/enc-a", json=other, headers=demo_a)
    assert r.status_code == 200
    assert RoomKeyBundle.from_json(r.json()).own.signing_key == bytes.fromhex("cd" * 32)
    # Only a sender signs, and a signing key is 64 hex digits.
    r = service.client.post(
        "/v1/rooms/standup/participants/dec-2", json={"signing_key": public}, headers=acme
    )
    assert r.status_code == 422 and "only a sender" in r.text
    bad = {"speaker": "demo-b", "signing_key": "zz" * 32}
    r = service.client.post(
        "/v1/rooms/standup/participants/enc-b", json=bad, headers=service.sender(acme, "demo-b")
    )
    assert r.status_code == 422


def test_one_callers_leaves_are_rate_limited_across_rooms() -> None:
    # Rotations per caller: a key leaving one room after another (each leave rotates that room)
    # is held to LEAVES_PER_S after a burst of LEAVE_BURST; other keys are not.
    from service.rooms import LEAVE_BURST, LEAVES_PER_S, RotationsLimitedError

    now = [0.0]
    authority = RoomKeyAuthority(model_version_of=lambda t, s: None, clock=lambda: now[0])
    for i in range(LEAVE_BURST + 1):
        authority.join("acme", f"room-{i}", "p", caller="flooder")
    for i in range(LEAVE_BURST):
        assert authority.leave("acme", f"room-{i}", "p", caller="flooder")
    with pytest.raises(RotationsLimitedError, match="more than 1 times a second"):
        authority.leave("acme", f"room-{LEAVE_BURST}", "p", caller="flooder")
    authority.join("acme", "room-x", "q", caller="colleague")
    assert authority.leave("acme", "room-x", "q", caller="colleague")
    now[0] += 1.0 / LEAVES_PER_S
    assert authority.leave("acme", f"room-{LEAVE_BURST}", "p", caller="flooder")


def test_the_leave_route_answers_429_to_a_leave_flood(service) -> None:
    acme = service.tenant("acme")
    statuses = []
    for i in range(14):
        _join(service, acme, f"r{i}", "p")
        statuses.append(service.client.delete(f"/v1/rooms/r{i}/participants/p", headers=acme).status_code)
    assert statuses.count(204) >= 10 and statuses[-1] == 429
