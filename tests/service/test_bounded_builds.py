"""Issue 16, items 1-3: corpora whose values would size a build's allocations out of bounds are
refused at validation with the field and its range; degenerate corpora are refused by name;
builds run in a process of their own that a memory limit, a time limit and cancellation stop,
with a message saying which, and nothing kept."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from tests.helpers.files import files_under, mutated_corpus
from tests.helpers.service import ADMIN_KEY, CheckedClient, Service, settings_for
from tests.helpers.waiting import wait_for

from .test_api import ZIP, assert_nothing_kept, finished_job


def _camera(**fields):
    def mutate(folder, manifest):
        manifest["camera"].update(fields)

    return mutate


def _poses(column, value):
    def mutate(folder, manifest):
        path = folder / manifest["visemes"]["poses"]
        poses = np.load(path)
        poses[:, column] = value
        np.save(path, poses)

    return mutate


def _points(change):
    def mutate(folder, manifest):
        path = folder / manifest["visemes"]["points"]
        np.save(path, change(np.load(path)))

    return mutate


def _one_point(folder, manifest):
    manifest["points"] = manifest["points"][:1]
    manifest["mesh"] = None
    path = folder / manifest["visemes"]["points"]
    np.save(path, np.load(path)[:, :1])


def _huge_image(folder, manifest):
    cv2.imwrite(str(folder / manifest["visemes"]["images"][0]), np.zeros((4000, 4000, 3), np.uint8))


def _big_at(points):
    out = points.copy()
    out[0, 0, 0] = 1e300
    return out


BOUNDED = {
    # name: (mutation, words the refusal must contain)
    "focal length of 12000 px": (_camera(fx=12000.0), ["fx / camera.width", "accepted 0.3 to 5"]),
    "camera of 100000 px": (_camera(width=100_000), ["camera.width is 100000", "accepted 16 to 4096"]),
    "distortion given as a string": (_camera(distortion=["0.1", 0, 0, 0, 0]), ["must be numbers"]),
    "head at the camera (tz = 0)": (_poses(2, 0.0), ["head depth t_z is 0 cm", "accepted 5 to 200 cm"]),
    "head behind the camera (tz < 0)": (_poses(2, -30.0), ["head depth t_z is -30 cm"]),
    "points of 1e300": (_points(_big_at), ["point coordinate", "+-100 cm"]),
    "identical visemes": (_points(lambda p: np.repeat(p[:1], len(p), axis=0)), ["visemes do not differ"]),
    "all-zero points": (_points(np.zeros_like), ["visemes do not differ"]),
    "visemes of one point": (_one_point, ["1 points", "at least 4"]),
    "a 4000x4000 image": (_huge_image, ["image is 4000x4000", "camera is"]),
}


@pytest.mark.parametrize("case", sorted(BOUNDED))
def test_out_of_bound_and_degenerate_corpora_are_refused_by_name_and_nothing_is_kept(
    service, small_product_corpus, tmp_path, case
):
    mutate, words = BOUNDED[case]
    upload = mutated_corpus(small_product_corpus.root, tmp_path / "bad", mutate)
    tenant = service.tenant("acme")
    service.client.post("/v1/speakers", json={"name": "eve"}, headers=tenant)
    r = service.client.post("/v1/speakers/eve/enrolments", content=upload, headers={**tenant, **ZIP})
    assert r.status_code == 422, r.text
    for word in words:
        assert word in r.json()["detail"], r.json()
    assert_nothing_kept(service, tenant, "eve")


def _service_with(tmp_path, **limits) -> TestClient:
    return CheckedClient(
        create_app(settings_for(tmp_path / "service", **limits)), raise_server_exceptions=True
    )


def _enrol(client, service_dir, upload):
    s = Service(client, service_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})
    tenant = s.tenant("acme")
    client.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
    r = client.post("/v1/speakers/bob/enrolments", content=upload, headers={**tenant, **ZIP})
    assert r.status_code == 202, r.text
    return s, tenant, r.json()["id"]


@pytest.mark.parametrize(
    ("limits", "message"),
    [
        ({"build_memory_mb": 48}, "memory limit of 48 MB"),
        ({"build_time_limit_s": 0.5}, "time limit of 0.5 s"),
    ],
)
def test_a_build_that_reaches_a_limit_fails_saying_which_and_keeps_nothing(
    tmp_path, enrolment_zip, limits, message
):
    with _service_with(tmp_path, **limits) as client:
        s, tenant, job_id = _enrol(client, tmp_path / "service", enrolment_zip)
        done = finished_job(client, tenant, job_id)
        assert done["state"] == "failed" and message in done["error"], done
        assert client.get("/v1/speakers/bob/models", headers=tenant).json() == []
        wait_for(lambda: not files_under(tmp_path / "service" / "work"), timeout=10)
        assert message in done["log"]


def test_cancelling_a_running_build_stops_its_process_within_a_second(tmp_path, enrolment_zip):
    with _service_with(tmp_path) as client:
        s, tenant, job_id = _enrol(client, tmp_path / "service", enrolment_zip)
        # Wait until the build process is past its start-up (it reports its steps).
        wait_for(
            lambda: (
                client.get(f"/v1/jobs/{job_id}", headers=tenant).json()["stage"]
                not in ("queued", "reading corpus")
            ),
            timeout=60,
            interval=0.05,
        )
        started = time.monotonic()
        assert client.post(f"/v1/jobs/{job_id}/cancel", headers=tenant).status_code == 200
        wait_for(lambda: not files_under(tmp_path / "service" / "work"), timeout=5, interval=0.05)
        assert time.monotonic() - started < 1.5
        assert client.get(f"/v1/jobs/{job_id}", headers=tenant).json()["state"] == "cancelled"
        assert client.get("/v1/speakers/bob/models", headers=tenant).json() == []


def test_a_successful_build_reports_its_peak_memory(service, enrolment_zip):
    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
    job = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP}).json()
    done = finished_job(c, tenant, job["id"])
    assert done["state"] == "succeeded", done
    peak = float(done["log"].split("peak memory ")[1].split(" MB")[0])
    assert 50 < peak < 2048, done["log"]  # the demo-sized corpus, well inside the default limit


def _zip(members: dict[str, bytes]) -> bytes:
    import io
    import zipfile

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("members", "message"),
    [
        ({"a": b"x", "a/b": b"y"}, "clashes with another member's name"),
        ({"a/b": b"y", "a": b"x"}, "clashes with another member's name"),
        # 70,000 directory entries (zip64 end record): refused from the count alone.
        ({f"d{i}/": b"" for i in range(70_000)}, "more than 2000 members (70000)"),
    ],
)
def test_archives_whose_names_clash_or_whose_entries_are_too_many_are_refused(service, members, message):
    tenant = service.tenant("acme")
    service.client.post("/v1/speakers", json={"name": "eve"}, headers=tenant)
    started = time.monotonic()
    r = service.client.post("/v1/speakers/eve/enrolments", content=_zip(members), headers={**tenant, **ZIP})
    assert r.status_code == 422 and message in r.json()["detail"], r.text
    assert time.monotonic() - started < 10
    assert_nothing_kept(service, tenant, "eve")


def test_the_accepted_line_comes_first_and_concurrent_log_lines_are_all_kept(service, enrolment_zip):
    import threading

    c = service.client
    tenant = service.tenant("acme")
    c.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
    job = c.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP}).json()
    assert job["log"].splitlines()[0].split(" ", 1)[1].startswith("corpus ")
    assert "accepted" in job["log"].splitlines()[0]
    c.post(f"/v1/jobs/{job['id']}/cancel", headers=tenant)
    # The store's log append under 8 threads at once: no line lost.
    from service.store import Store

    store = Store(service.data_dir / "race")
    made = store.tenants.create("t")
    assert made.name == "t"
    store.speakers.create("t", "s")
    record = store.jobs.create("t", "s", "0" * 64, log_line="first")

    def append(k: int) -> None:
        for i in range(25):
            store.jobs.update(record.id, log_line=f"line {k}-{i}")

    threads = [threading.Thread(target=append, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log = store.jobs.get("t", record.id).log
    assert log.splitlines()[0].endswith("first")
    assert all(f"line {k}-{i}" in log for k in range(8) for i in range(25))
    store.close()


def test_an_upload_beyond_the_tenant_quota_is_refused_and_nothing_is_kept(tmp_path, enrolment_zip):
    with _service_with(tmp_path, tenant_quota_mb=1) as client:
        s = Service(client, tmp_path / "service", {"Authorization": f"Bearer {ADMIN_KEY}"})
        tenant = s.tenant("acme")
        client.post("/v1/speakers", json={"name": "bob"}, headers=tenant)
        r = client.post("/v1/speakers/bob/enrolments", content=enrolment_zip, headers={**tenant, **ZIP})
        assert r.status_code == 413 and "storage quota of 1 MB would be exceeded" in r.json()["detail"], (
            r.text
        )
        assert_nothing_kept(s, tenant, "bob")


def test_failed_and_cancelled_jobs_and_their_corpora_go_after_the_retention(tmp_path, enrolment_zip):
    with _service_with(tmp_path, retention_days=0) as client:
        s, tenant, job_id = _enrol(client, tmp_path / "service", enrolment_zip)
        client.post(f"/v1/jobs/{job_id}/cancel", headers=tenant)
        # The worker's end of the cancelled build applies the retention (0 days: at once).
        wait_for(
            lambda: client.get(f"/v1/jobs/{job_id}", headers=tenant).status_code == 404,
            timeout=60,
            interval=0.1,
        )
        assert client.get("/v1/speakers/bob/jobs", headers=tenant).json() == []
        wait_for(lambda: not files_under(tmp_path / "service" / "blobs"), timeout=10)
    # A kept one (the default 7 days) is still there after a restart.
    with _service_with(tmp_path / "second") as client:
        s, tenant, job_id = _enrol(client, tmp_path / "second" / "service", enrolment_zip)
        client.post(f"/v1/jobs/{job_id}/cancel", headers=tenant)
    with _service_with(tmp_path / "second") as client:
        assert client.get(f"/v1/jobs/{job_id}", headers=tenant).json()["state"] == "cancelled"


def test_a_build_predicted_beyond_its_memory_limit_is_refused_before_it_starts(
    tmp_path, small_product_corpus, enrolment_zip
):
    from service.build_worker import predicted_peak_mb

    k = small_product_corpus.intrinsics
    predicted = predicted_peak_mb(
        n_images=len(small_product_corpus.visemes.image_paths), width=k.width, height=k.height
    )
    # The demo-sized corpus (55 images of 640x480) is predicted near its measured 241 MB peak,
    # 55 images of 4096x4096 far beyond the default limit.
    assert 230 < predicted_peak_mb(n_images=55, width=640, height=480) < 260
    assert predicted_peak_mb(n_images=55, width=4096, height=4096) > 2048
    limit = int(predicted) - 1
    with _service_with(tmp_path, build_memory_mb=limit) as client:
        s, tenant, job_id = _enrol(client, tmp_path / "service", enrolment_zip)
        done = finished_job(client, tenant, job_id)
        assert done["state"] == "failed", done
        assert f"would need about {predicted:.0f} MB" in done["error"]
        assert f"memory limit of {limit} MB; nothing was built" in done["error"]
        assert client.get("/v1/speakers/bob/models", headers=tenant).json() == []


def test_the_texture_stage_is_predicted_and_refused_before_it_starts(small_product_corpus):
    from encoder.appearance.texture import predicted_texture_samples, texture_layout
    from encoder.corpus import load_image
    from encoder.modelling.build import build_geometric_model
    from encoder.modelling.speaker import BuildResourceError, build_speaker_model

    corpus = small_product_corpus
    model, _ = build_geometric_model(corpus)
    v = corpus.visemes
    neutral = v.labels.index("neutral")
    shape = np.asarray(model.X0)  # any posture: the prediction and the layout must agree
    options = {
        "neutral_shape": shape,
        "triangles": model.triangles,
        "neutral_pose": v.poses[neutral],
        "intrinsics": model.intrinsics,
    }
    assert predicted_texture_samples(**options) == texture_layout(**options).n_samples
    images = [load_image(p) for p in v.image_paths]
    # A budget the tracking-ladder stage fits in (its own prediction) and the texture stage not.
    budget = 1.05 * len(images) * model.n_points * 8 * 8 * 4 / 2**20
    with pytest.raises(BuildResourceError, match=r"texture stage would need about \d+ MB .* more than the"):
        build_speaker_model(corpus, images, memory_budget_mb=budget)


def _wrapping_triangles(folder, manifest):
    path = folder / manifest["mesh"]["triangles"]
    triangles = np.load(path).astype(np.int64)
    triangles[0, 0] = (1 << 32) + 1  # as int32 this would wrap to 1, a valid index
    np.save(path, triangles)


def test_triangle_indices_beyond_int32_are_refused_not_wrapped(service, small_product_corpus, tmp_path):
    upload = mutated_corpus(small_product_corpus.root, tmp_path / "bad", _wrapping_triangles)
    tenant = service.tenant("acme")
    service.client.post("/v1/speakers", json={"name": "eve"}, headers=tenant)
    r = service.client.post("/v1/speakers/eve/enrolments", content=upload, headers={**tenant, **ZIP})
    assert r.status_code == 422 and "out of the int32 range" in r.json()["detail"], r.text
    assert_nothing_kept(service, tenant, "eve")


def test_a_corpus_error_in_the_build_names_files_relative_to_the_corpus(tmp_path, small_product_corpus):
    import shutil

    from service.build_worker import run

    corpus = tmp_path / "work" / "job" / "corpus"
    shutil.copytree(small_product_corpus.root, corpus)
    first = corpus / json.loads((corpus / "manifest.json").read_text())["visemes"]["images"][0]
    first.write_bytes(first.read_bytes()[:200])  # its header still says 640x480; it does not decode
    out = tmp_path / "work" / "job" / "out"
    assert run(corpus, out, memory_mb=0) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["state"] == "failed" and result["kind"] == "corpus"
    assert "does not decode" in result["error"] and str(tmp_path) not in result["error"], result


def test_the_tracking_ladder_stage_is_predicted_too(small_product_corpus):
    from encoder.corpus import load_image
    from encoder.modelling.speaker import BuildResourceError, build_speaker_model

    images = [load_image(p) for p in small_product_corpus.visemes.image_paths]
    with pytest.raises(BuildResourceError, match=r"tracking-ladder stage would need about \d+ MB"):
        build_speaker_model(small_product_corpus, images, memory_budget_mb=0.01)


def test_a_sequence_of_20000_frames_on_one_image_is_validated_in_bounded_time(tmp_path, small_product_corpus):
    """The request checks image headers, not decodes: 20,000 frames took 38.6 s before."""
    import shutil

    from encoder.corpus import read_corpus

    folder = tmp_path / "corpus"
    shutil.copytree(small_product_corpus.root, folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    n_points = len(manifest["points"])
    frame = manifest["visemes"]["images"][0]
    np.save(folder / "seq_points.npy", np.zeros((20_000, n_points, 3)))
    poses = np.tile(np.load(folder / manifest["visemes"]["poses"])[:1], (20_000, 1))
    np.save(folder / "seq_poses.npy", poses)
    manifest["sequences"] = [
        {
            "name": "long",
            "fps": 25,
            "frames": [frame] * 20_000,
            "points": "seq_points.npy",
            "poses": "seq_poses.npy",
        }
    ]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    started = time.monotonic()
    corpus = read_corpus(folder)
    assert corpus.sequence("long").n_frames == 20_000
    assert time.monotonic() - started < 10


def test_validation_in_the_request_has_a_time_limit(tmp_path, small_product_corpus):
    import shutil

    from encoder.corpus import CorpusError, read_corpus

    folder = tmp_path / "corpus"
    shutil.copytree(small_product_corpus.root, folder)
    with pytest.raises(CorpusError, match="validating the corpus took longer than 0 s"):
        read_corpus(folder, time_limit_s=0.0)
    assert read_corpus(folder, time_limit_s=30.0).speaker_id == small_product_corpus.speaker_id


def test_a_build_process_ends_when_its_service_is_killed(tmp_path, small_product_corpus):
    """The build worker asks the kernel to end it with the process that started it
    (``--parent-pid``): a kill -9 of that process ends the build at once, before it writes."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "out"
    parent = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import os, subprocess, sys, time\n"
            "p = subprocess.Popen([sys.executable, '-m', 'service.build_worker', '--corpus', sys.argv[1],"
            " '--out', sys.argv[2], '--memory-mb', '0', '--parent-pid', str(os.getpid())])\n"
            "print(p.pid, flush=True)\n"
            "time.sleep(120)\n",
            str(small_product_corpus.root),
            str(out),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        worker = int(parent.stdout.readline())

        def ended() -> bool:
            try:
                state = Path(f"/proc/{worker}/stat").read_text().split(")")[-1].split()[0]
            except FileNotFoundError:
                return True
            return state in ("Z", "X")

        time.sleep(1.0)  # importing and reading the corpus: the build takes seconds more
        assert not ended()  # building
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        wait_for(ended, timeout=5, interval=0.05)
        assert not (out / "result.json").exists() and not (out / "model.fcmodel").exists()
    finally:
        parent.kill()
        parent.wait(timeout=10)
        parent.stdout.close()
        try:
            os.kill(worker, signal.SIGKILL)
        except (ProcessLookupError, UnboundLocalError):
            pass
