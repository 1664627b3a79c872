"""The enrolment service in-process: authentication, tenant isolation, enrolment, jobs, models,
deletion, restart, and every kind of bad input (each changes nothing)."""

from __future__ import annotations

import hashlib
import io
import json
import zipfile

import numpy as np
import pytest

from proto.artifact import artifact_from_bytes
from service.api import create_app
from service.settings import ServiceSettings, WeakAdminKeyError, check_admin_key
from service.store import Store
from tests.helpers.files import files_under, mutated_corpus, tar_folder
from tests.helpers.service import ADMIN_KEY, CheckedClient, settings_for
from tests.helpers.waiting import wait_for

ZIP = {"Content-Type": "application/zip"}


def finished_job(client, headers, job_id, timeout=120.0):
    def done():
        job = client.get(f"/v1/jobs/{job_id}", headers=headers).json()
        return job if job["state"] not in ("queued", "running") else None

    return wait_for(done, timeout=timeout)


def assert_nothing_kept(service, headers, speaker):
    """A refused upload leaves no job, no blob and no working files."""
    assert service.client.get(f"/v1/speakers/{speaker}/jobs", headers=headers).json() == []
    assert files_under(service.data_dir / "blobs") == []
    assert files_under(service.data_dir / "work") == []


# -- authentication and isolation -------------------------------------------------------------
def test_requests_without_a_valid_key_get_401_and_the_wrong_kind_of_key_403(service):
    c = service.client
    r = c.get("/v1/speakers")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert c.get("/v1/speakers", headers={"Authorization": "Basic abc"}).status_code == 401
    assert c.get("/v1/speakers", headers={"Authorization": "Bearer fck_nope"}).json()["detail"] == (
        "unknown or revoked API key"
    )
    tenant = service.tenant("acme")
    assert c.get("/v1/tenants", headers=tenant).status_code == 403
    assert c.get("/v1/speakers", headers=service.admin).status_code == 403
    assert c.get("/v1/speakers", headers=tenant).status_code == 200


def test_revoked_keys_stop_working_and_keys_are_stored_only_as_hashes(service):
    c = service.client
    tenant = service.tenant("acme")
    secret = tenant["Authorization"].split()[1]
    key_id = c.get("/v1/tenants/acme/keys", headers=service.admin).json()[0]["id"]
    assert secret.encode() not in (service.data_dir / "facecodec.sqlite3").read_bytes()
    assert c.delete(f"/v1/tenants/acme/keys/{key_id}", headers=service.admin).json()["revoked_at"] is not None
    assert c.get("/v1/speakers", headers=tenant).status_code == 401


def test_one_tenant_never_sees_another_tenants_speakers(service):
    c = service.client
    a, b = service.tenant("alpha"), service.tenant("beta")
    assert c.post("/v1/speakers", json={"name": "alice"}, headers=a).status_code == 201
    assert c.get("/v1/speakers", headers=b).json() == []
    for method, path in (
        ("get", "/v1/speakers/alice"),
        ("delete", "/v1/speakers/alice"),
        ("get", "/v1/speakers/alice/models"),
        ("get", "/v1/speakers/alice/models/current"),
        ("get", "/v1/speakers/alice/jobs"),
    ):
        assert getattr(c, method)(path, headers=b).status_code == 404, path
    # Beta may have its own alice.
    assert c.post("/v1/speakers", json={"name": "alice"}, headers=b).status_code == 201
    assert c.get("/v1/speakers/alice", headers=a).status_code == 200


def test_admin_key_must_be_strong_outside_development():
    for weak in (None, "", "short-key", "a" * 40, "0123456789" * 4, "my-facecodec-key-0123456789abcdefghij"):
        with pytest.raises(WeakAdminKeyError):
            check_admin_key(weak)
    with pytest.raises(WeakAdminKeyError):
        ServiceSettings(data_dir="x", admin_key="weak")
    assert ServiceSettings(data_dir="x", admin_key="weak", dev=True).dev
    assert check_admin_key(ADMIN_KEY) == ADMIN_KEY


# -- enrolment, models, deletion, restart -------------------------------------------------------
def test_enrol_download_restart_and_delete(tmp_path, enrolment_zip):
    data_dir = tmp_path / "service"
    admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as c:
        assert c.post("/v1/tenants", json={"name": "acme"}, headers=admin).status_code == 201
        tenant = {"Authorization": f"Bearer {c.post('/v1/tenants/acme/keys', headers=admin).json()['key']}"}
        assert c.post("/v1/speakers", json={"name": "demo-a"}, headers=tenant).status_code == 201
        r = c.post("/v1/speakers/demo-a/enrolments", content=enrolment_zip, headers={**tenant, **ZIP})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["state"] in ("queued", "running")
        # Server-sent events follow the job to its end.
        events = c.get(f"/v1/jobs/{job['id']}/events", headers=tenant)
        assert events.headers["content-type"].startswith("text/event-stream")
        kinds = [line.split(": ", 1)[1] for line in events.text.splitlines() if line.startswith("event: ")]
        assert kinds[-1] == "end" and "progress" in kinds
        done = finished_job(c, tenant, job["id"])
        assert done["state"] == "succeeded", done
        assert done["percent"] == 100.0 and "model" in done["log"]
        report = done["report"]
        assert report["variance_explained"] > 0.9 and report["held_out_rms_cm"] < 0.1
        assert set(report) >= {"variance_explained_per_parameter", "appearance_fit_rms_cm", "oracle_floor_cm"}

        model = c.get("/v1/speakers/demo-a/models/current", headers=tenant)
        assert model.status_code == 200
        assert hashlib.sha256(model.content).hexdigest() == model.headers["x-content-sha256"]
        parsed = artifact_from_bytes(model.content)
        assert model.headers["etag"] == f'"{parsed.version_id}"' == f'"{done["version_id"]}"'
        assert set(parsed.appearance) >= {"la_lin", "la_lin_sigma6", "la_lin_sigma12", "tex_lin"}
        assert parsed.metadata["quality"]["variance_explained"] == report["variance_explained"]
        unchanged = c.get(
            f"/v1/speakers/demo-a/models/{parsed.version_id}",
            headers={**tenant, "If-None-Match": model.headers["etag"]},
        )
        assert unchanged.status_code == 304 and unchanged.content == b""
        listed = c.get("/v1/speakers/demo-a/models", headers=tenant).json()
        assert [(m["version_id"], m["current"]) for m in listed] == [(parsed.version_id, True)]
        assert (
            c.put(
                "/v1/speakers/demo-a/models/current", json={"version_id": "0" * 64}, headers=tenant
            ).status_code
            == 404
        )
        assert (
            c.put(
                "/v1/speakers/demo-a/models/current", json={"version_id": parsed.version_id}, headers=tenant
            ).json()["current_version"]
            == parsed.version_id
        )
        assert c.get("/metrics").status_code == 401  # behind a key
        assert c.get("/metrics", headers=tenant).status_code == 401  # a tenant's key does not do
        metrics = c.get("/metrics", headers={"Authorization": f"Bearer {ADMIN_KEY}"}).text
        assert 'facecodec_builds_total{state="succeeded"} 1.0' in metrics
        assert "facecodec_speakers 1.0" in metrics

    # A restart finds everything.
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as c:
        again = c.get("/v1/speakers/demo-a/models/current", headers=tenant)
        assert again.content == model.content
        assert c.get(f"/v1/jobs/{job['id']}", headers=tenant).json()["state"] == "succeeded"
        # Deleting the speaker leaves nothing of it on disk.
        assert c.delete("/v1/speakers/demo-a", headers=tenant).status_code == 204
        assert c.get("/v1/speakers/demo-a", headers=tenant).status_code == 404
        assert files_under(data_dir / "blobs") == []
        assert files_under(data_dir / "work") == []
        database = (data_dir / "facecodec.sqlite3").read_bytes()
        for trace in (b"demo-a", parsed.version_id.encode(), job["id"].encode()):
            assert trace not in database


def test_builds_interrupted_by_a_crash_are_marked_failed_at_start(tmp_path):
    data_dir = tmp_path / "service"
    store = Store(data_dir)
    store.tenants.create("acme")
    store.speakers.create("acme", "bob")
    job = store.jobs.create("acme", "bob", "ab" * 32)
    store.jobs.update(job.id, state="running", stage="appearance")
    (data_dir / "work" / job.id).mkdir()
    store.close()
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True):
        pass
    store = Store(data_dir)
    after = store.jobs.get("acme", job.id)
    assert after.state == "failed" and "restart" in (after.error or "")
    assert not (data_dir / "work" / job.id).exists()
    store.close()


def test_cancel_stops_a_build(service, enrolment_zip):
    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
    job = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP}).json()
    cancelled = c.post(f"/v1/jobs/{job['id']}/cancel", headers=tenant)
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    assert c.post(f"/v1/jobs/{job['id']}/cancel", headers=tenant).status_code == 409
    wait_for(lambda: not files_under(service.data_dir / "work"), timeout=60)
    assert c.get("/v1/speakers/bob/models", headers=tenant).json() == []
    assert c.get(f"/v1/jobs/{job['id']}", headers=tenant).json()["state"] == "cancelled"


def test_a_build_below_the_quality_thresholds_fails_with_the_reason(service, small_product_corpus, tmp_path):
    def scramble(folder, manifest):
        points = np.load(folder / "visemes" / "points.npy")
        rng = np.random.default_rng(0)
        points = points + rng.normal(0, 0.5, points.shape)  # 5 mm of noise on every point
        np.save(folder / "visemes" / "points.npy", points)

    upload = mutated_corpus(small_product_corpus.root, tmp_path / "noisy", scramble)
    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "noisy"}, headers=tenant)
    job = c.post("/v1/speakers/noisy/enrolments", content=upload, headers={**tenant, **ZIP}).json()
    done = finished_job(c, tenant, job["id"])
    assert done["state"] == "failed"
    assert "quality check failed" in done["error"] and "variance" in done["error"]
    assert done["report"]["variance_explained"] < 0.9
    assert c.get("/v1/speakers/noisy/models", headers=tenant).json() == []

    # Only the administrator may override the refusal, with a reason, and only a refusal.
    url = f"/v1/tenants/acme/jobs/{job['id']}/override"
    reason = {"reason": "noisy motion capture accepted for a demo; re-enrol in January"}
    assert c.post(url, json=reason, headers=tenant).status_code == 403
    assert c.post(url, json={"reason": "ok"}, headers=service.admin).status_code == 422  # too short
    assert (
        c.post(f"/v1/tenants/other/jobs/{job['id']}/override", json=reason, headers=service.admin).status_code
        == 404
    )
    override = c.post(url, json=reason, headers=service.admin)
    assert override.status_code == 202, override.text
    built = finished_job(c, tenant, override.json()["id"])
    assert built["state"] == "succeeded", built
    assert built["quality_override"] == {"reason": reason["reason"], "overrides_job": job["id"]}
    assert "quality gate overridden by the administrator" in built["log"]
    # The model says so too, with the refusals it overrode.
    artifact = c.get(f"/v1/speakers/noisy/models/{built['version_id']}", headers=tenant)
    recorded = artifact_from_bytes(artifact.content).metadata["quality_override"]
    assert recorded["reason"] == reason["reason"]
    assert any("variance" in refusal for refusal in recorded["refusals"])
    # A job that succeeded is no refusal to override.
    again = c.post(f"/v1/tenants/acme/jobs/{built['id']}/override", json=reason, headers=service.admin)
    assert again.status_code == 409 and "only a quality-gate refusal" in again.json()["detail"]


def test_a_tar_gz_upload_is_accepted(service, small_product_corpus):
    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "tarred"}, headers=tenant)
    r = c.post(
        "/v1/speakers/tarred/enrolments",
        content=tar_folder(small_product_corpus.root),
        headers={**tenant, "Content-Type": "application/gzip"},
    )
    assert r.status_code == 202, r.text
    c.post(f"/v1/jobs/{r.json()['id']}/cancel", headers=tenant)


# -- bad input ------------------------------------------------------------------------------------
def _zip_of(members: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buffer.getvalue()


def _drop_visemes(folder, manifest):
    keep = 5
    v = manifest["visemes"]
    v["labels"], v["images"] = v["labels"][:keep], v["images"][:keep]
    for name in ("points", "poses"):
        np.save(folder / v[name], np.load(folder / v[name])[:keep])


def _nan_points(folder, manifest):
    path = folder / manifest["visemes"]["points"]
    points = np.load(path)
    points[3, 7, 1] = np.nan
    np.save(path, points)


def _wrong_shape(folder, manifest):
    path = folder / manifest["visemes"]["points"]
    np.save(path, np.load(path)[..., :2])


def _pickled(folder, manifest):
    path = folder / manifest["visemes"]["poses"]
    np.save(path, np.array([{"x": 1}] * 3, dtype=object), allow_pickle=True)


def _broken_image(folder, manifest):
    (folder / manifest["visemes"]["images"][0]).write_bytes(b"\xff\xd8\xff this is not a JPEG")


def _unknown_field(folder, manifest):
    manifest["colour_of_the_sky"] = "blue"


CORPUS_MUTATIONS = {
    "too few visemes": (_drop_visemes, "visemes"),
    "NaN points": (_nan_points, "NaN"),
    "wrong shape": (_wrong_shape, "shape"),
    "pickle": (_pickled, "pickle"),
    "undecodable image": (_broken_image, "image"),
    "unknown field": (_unknown_field, "colour_of_the_sky"),
}


@pytest.mark.parametrize("case", sorted(CORPUS_MUTATIONS))
def test_invalid_corpora_are_refused_with_the_reason_and_nothing_is_kept(
    service, small_demo_corpus, tmp_path, case
):
    mutate, expected = CORPUS_MUTATIONS[case]
    upload = mutated_corpus(small_demo_corpus.root, tmp_path / "bad", mutate)
    tenant = service.tenant("acme")
    service.client.post("/v1/speakers", json={"name": "eve"}, headers=tenant)
    r = service.client.post("/v1/speakers/eve/enrolments", content=upload, headers={**tenant, **ZIP})
    assert r.status_code == 422, r.text
    assert expected.lower() in r.json()["detail"].lower(), r.json()
    assert_nothing_kept(service, tenant, "eve")


ARCHIVES = {
    "not an archive": (b"just some bytes, not a zip", 422, "not a zip or tar"),
    "empty": (b"", 422, "empty"),
    "path traversal": (_zip_of({"../../escape.txt": b"x", "manifest.json": b"{}"}), 422, "leaves the corpus"),
    "absolute path": (_zip_of({"/etc/evil": b"x"}), 422, "leaves the corpus"),
    "bomb": (_zip_of({"manifest.json": b"{}", "zeros.bin": bytes(80 << 20)}), 422, "more than"),
    "too many members": (_zip_of({f"f{i}.txt": b"x" for i in range(2100)}), 422, "members"),
    "truncated zip": (_zip_of({"manifest.json": b"{}" * 1000})[:-30], 422, "zip or tar"),
}


@pytest.mark.parametrize("case", sorted(ARCHIVES))
def test_unsafe_or_broken_archives_are_refused_and_nothing_is_kept(service, case):
    data, code, expected = ARCHIVES[case]
    tenant = service.tenant("acme")
    service.client.post("/v1/speakers", json={"name": "eve"}, headers=tenant)
    r = service.client.post("/v1/speakers/eve/enrolments", content=data, headers={**tenant, **ZIP})
    assert r.status_code == code, r.text
    assert expected in r.json()["detail"], r.json()
    assert_nothing_kept(service, tenant, "eve")


def test_oversized_uploads_and_wrong_content_types_are_refused(service):
    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "eve"}, headers=tenant)
    big = c.post("/v1/speakers/eve/enrolments", content=bytes((32 << 20) + 1), headers={**tenant, **ZIP})
    assert big.status_code == 413 and "limit" in big.json()["detail"]
    typed = c.post(
        "/v1/speakers/eve/enrolments", content=b"x", headers={**tenant, "Content-Type": "text/plain"}
    )
    assert typed.status_code == 415
    assert (
        c.post("/v1/speakers/nobody/enrolments", content=b"x", headers={**tenant, **ZIP}).status_code == 404
    )
    assert_nothing_kept(service, tenant, "eve")


@pytest.mark.parametrize(
    "body",
    [
        {"name": "ok", "extra": 1},
        {"name": "../etc"},
        {"name": "UPPER"},
        {"name": "x" * 65},
        {"name": 5},
        {},
        [],
        "name",
    ],
)
def test_malformed_json_bodies_get_422_and_create_nothing(service, body):
    tenant = service.tenant("acme")
    r = service.client.post("/v1/speakers", json=body, headers=tenant)
    assert r.status_code == 422, r.text
    assert service.client.get("/v1/speakers", headers=tenant).json() == []


def test_malformed_json_text_gets_422(service):
    tenant = service.tenant("acme")
    r = service.client.post(
        "/v1/speakers", content=b'{"name": "a"', headers={**tenant, "Content-Type": "application/json"}
    )
    assert r.status_code == 422
    assert json.loads(r.text)["detail"]
