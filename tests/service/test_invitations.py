"""Rooms by invitation (issue 26, Required 4): a room with invitations admits only the speakers
and tenant keys invited and managers' keys; inviting or withdrawing removes at once who is no
longer admitted; only a manager invites; the invitations are in the audit log; the command line
does the same over a real service."""

from __future__ import annotations

import json
import subprocess
import sys

from proto.sframe import RoomKeyBundle


def _bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _join(service, headers, participant: str, speaker: str | None = None, room: str = "board"):
    body = {} if speaker is None else {"speaker": speaker}
    return service.client.post(f"/v1/rooms/{room}/participants/{participant}", json=body, headers=headers)


def test_an_invited_room_admits_only_its_invitees_and_managers(service) -> None:
    manager = service.tenant("acme")
    alice, bob = service.sender(manager, "alice"), service.sender(manager, "bob")
    member = service.client.post(
        "/v1/tenants/acme/keys", json={"role": "member"}, headers=service.admin
    ).json()
    viewer = service.client.post(
        "/v1/tenants/acme/keys", json={"role": "member"}, headers=service.admin
    ).json()
    # Open until the first invitation: everyone of the tenant joins.
    assert _join(service, bob, "enc-bob", "bob").status_code == 200
    assert _join(service, _bearer(member["key"]), "dec-member").status_code == 200
    r = service.client.post("/v1/rooms/board/invitations", json={"speaker": "alice"}, headers=manager)
    assert r.status_code == 201, r.text
    alice_invitation = r.json()
    r = service.client.post("/v1/rooms/board/invitations", json={"key_id": viewer["id"]}, headers=manager)
    assert r.status_code == 201
    # Who is not invited was removed at once: the room's keys no longer name bob.
    bundle = RoomKeyBundle.from_json(_join(service, manager, "dec-manager").content)
    assert [s.speaker for s in bundle.senders] == []
    refused = _join(service, bob, "enc-bob", "bob")
    assert refused.status_code == 403 and "not invited" in refused.json()["detail"]
    assert _join(service, _bearer(member["key"]), "dec-member").status_code == 403
    assert _join(service, alice, "enc-alice", "alice").status_code == 200
    assert _join(service, _bearer(viewer["key"]), "dec-viewer").status_code == 200
    # Only a manager invites; a member's key cannot invite itself.
    r = service.client.post(
        "/v1/rooms/board/invitations", json={"key_id": member["id"]}, headers=_bearer(member["key"])
    )
    assert r.status_code == 403
    # Unknown speakers and keys, a second invitation of the same, neither or both named.
    assert (
        service.client.post(
            "/v1/rooms/board/invitations", json={"speaker": "nobody"}, headers=manager
        ).status_code
        == 404
    )
    assert (
        service.client.post(
            "/v1/rooms/board/invitations", json={"key_id": "0" * 16}, headers=manager
        ).status_code
        == 404
    )
    assert (
        service.client.post(
            "/v1/rooms/board/invitations", json={"speaker": "alice"}, headers=manager
        ).status_code
        == 409
    )
    assert service.client.post("/v1/rooms/board/invitations", json={}, headers=manager).status_code == 422
    listed = service.client.get("/v1/rooms/board/invitations", headers=manager).json()
    assert [(i["speaker"], i["key_id"]) for i in listed] == [("alice", None), (None, viewer["id"])]
    # Withdrawing alice's invitation removes her encoder at once; other rooms stay open.
    r = service.client.delete(f"/v1/rooms/board/invitations/{alice_invitation['id']}", headers=manager)
    assert r.status_code == 200
    bundle = RoomKeyBundle.from_json(_join(service, manager, "dec-manager").content)
    assert bundle.senders == ()
    assert _join(service, bob, "enc-bob", "bob", room="standup").status_code == 200
    audit = service.client.get("/v1/audit", headers=manager).json()
    assert {"room.invite", "room.uninvite"} <= {e["action"] for e in audit}


def test_erasing_a_speaker_withdraws_its_invitations(service) -> None:
    manager = service.tenant("acme")
    service.sender(manager, "alice")
    service.client.post("/v1/rooms/board/invitations", json={"speaker": "alice"}, headers=manager)
    assert service.client.delete("/v1/speakers/alice", headers=manager).status_code in (200, 204)
    assert service.client.get("/v1/rooms/board/invitations", headers=manager).json() == []


def test_the_command_line_invites_lists_and_withdraws(start_service, tmp_path) -> None:
    service, _, _ = start_service()
    tenant = service.tenant("acme")
    service.speaker(tenant, "alice")
    key_file = tmp_path / "manager.key"
    key_file.write_text(tenant["Authorization"].split()[1])

    def rooms(*args: str) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-m", "transport.rooms_cli", "--service-url", service.url]
        return subprocess.run(
            [*command, "--api-key-file", str(key_file), *args], capture_output=True, text=True
        )

    invited = rooms("invite", "board", "--speaker", "alice")
    assert invited.returncode == 0, invited.stderr
    invitation = json.loads(invited.stdout)
    listed = rooms("invitations", "board")
    assert [i["id"] for i in json.loads(listed.stdout)] == [invitation["id"]]
    missing = rooms("invite", "board", "--speaker", "nobody")
    assert missing.returncode == 1 and "404" in missing.stderr and "no speaker" in missing.stderr
    assert rooms("uninvite", "board", invitation["id"]).returncode == 0
    assert json.loads(rooms("invitations", "board").stdout) == []
    bad = rooms("invitations", "Bad*Room")
    assert bad.returncode == 2 and "room 'Bad*Room'" in bad.stderr


def test_an_unknown_speaker_is_answered_with_how_to_create_it(service) -> None:
    manager = service.tenant("acme")
    r = service.client.get("/v1/speakers/nobody", headers=manager)
    assert r.status_code == 404
    assert (
        r.json()["detail"] == 'no speaker \'nobody\': create it first (POST /v1/speakers {"name": "nobody"})'
    )
