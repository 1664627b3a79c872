"""Issue 26, Required 4 in part: roles within a tenant and the audit log. A member's key (one
colleague's) changes only the speakers it created: the outside test re-enrolled a colleague's
speaker and made its model current over REST alone. Every change is in the audit log, with the
key that made it."""

from __future__ import annotations

from service.records import erased_tag


def key(service, role: str | None = None) -> tuple[dict[str, str], str]:
    body = None if role is None else {"role": role}
    issued = service.client.post("/v1/tenants/acme/keys", json=body, headers=service.admin)
    assert issued.status_code == 201, issued.text
    return {"Authorization": f"Bearer {issued.json()['key']}"}, issued.json()["id"]


def test_a_members_key_changes_only_its_own_speakers_and_a_manager_any(service, enrolment_zip) -> None:
    c = service.client
    service.tenant("acme")
    (carol, carol_id), (dave, _) = key(service, "member"), key(service, "member")
    manager, manager_id = key(service)
    assert c.post("/v1/speakers", json={"name": "carol"}, headers=carol).status_code == 201
    zip_type = {"Content-Type": "application/zip"}
    for answer in (  # dave, another member, may look but not change carol's speaker
        c.post("/v1/speakers/carol/enrolments", content=enrolment_zip, headers={**dave, **zip_type}),
        c.put("/v1/speakers/carol/models/current", json={"version_id": "ab" * 32}, headers=dave),
        c.post("/v1/speakers/carol/keys", headers=dave),
        c.delete("/v1/speakers/carol", headers=dave),
    ):
        assert answer.status_code == 403 and "created by another key" in answer.json()["detail"], answer.text
    assert c.get("/v1/speakers/carol", headers=dave).status_code == 200
    job = c.post("/v1/speakers/carol/enrolments", content=enrolment_zip, headers={**carol, **zip_type})
    assert job.status_code == 202, job.text
    c.post(f"/v1/jobs/{job.json()['id']}/cancel", headers=carol)
    issued = c.post("/v1/speakers/carol/keys", headers=manager)  # a manager may
    assert issued.status_code == 201
    newest = c.get("/v1/audit", headers=dave).json()[:2]
    assert [(e["action"], e["speaker"], e["detail"]) for e in newest] == [
        ("speaker key issued", "carol", issued.json()["id"]),
        ("enrolment accepted", "carol", f"job {job.json()['id']}"),
    ]
    assert c.delete("/v1/speakers/carol", headers=manager).status_code == 204
    log = c.get("/v1/audit", headers=dave).json()
    erased = erased_tag("acme", "carol")  # an erased speaker's name is not kept, even here
    assert [(e["action"], e["speaker"], e["actor"]) for e in reversed(log)] == [
        ("speaker created", erased, carol_id),
        ("enrolment accepted", erased, carol_id),
        ("speaker key issued", erased, manager_id),
        ("speaker erased", erased, manager_id),
    ]
    assert all(e["detail"] == "" for e in log)  # nor its jobs' or keys' ids


def test_a_key_role_must_be_manager_or_member(service) -> None:
    answer = service.client.post("/v1/tenants", json={"name": "acme"}, headers=service.admin)
    assert answer.status_code == 201
    bad = service.client.post("/v1/tenants/acme/keys", json={"role": "owner"}, headers=service.admin)
    assert bad.status_code == 422
    assert key(service, "member")[0] and key(service)[0]
