"""The service as users run it: ``facecodec-service`` under uvicorn on a loopback port, its
models fetched over HTTP and over zenoh, a restart, and deletion down to the last byte."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from launch.processes import ProcessGroup
from proto.artifact import artifact_from_bytes
from proto.keys import SERVICE_LIVELINESS, model_key
from tests.helpers.files import files_under
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port, wait_for

pytestmark = pytest.mark.slow


class Process:
    """``facecodec-service`` in a subprocess, through the one process harness."""

    def __init__(self, data_dir: Path, key_file: Path, http_port: int, zenoh_port: int, log: Path) -> None:
        self.base = f"http://127.0.0.1:{http_port}"
        self.group = ProcessGroup(log.parent, drop_env_prefix="FACECODEC_")
        self.proc = self.group.start_module(
            log.stem,
            "service",
            "--data-dir",
            str(data_dir),
            "--port",
            str(http_port),
            "--admin-key-file",
            str(key_file),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}",
            "--log-level",
            "warning",
        )
        self.group.wait_http(self.proc, self.base + "/healthz")

    def request(self, method, path, *, headers=None, body=None, json_body=None):
        data, head = body, dict(headers or {})
        if json_body is not None:
            data, head["Content-Type"] = json.dumps(json_body).encode(), "application/json"
        req = urllib.request.Request(self.base + path, data=data, method=method, headers=head)
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, r.headers, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.headers, e.read()

    def stop(self) -> int:
        return self.group.stop(self.proc, timeout=30)


def test_service_process_enrols_distributes_over_zenoh_restarts_and_forgets(tmp_path, enrolment_zip):
    import zenoh

    from transport.config import zenoh_config

    data_dir = tmp_path / "data"
    key_file = tmp_path / "admin.key"
    key_file.write_text(ADMIN_KEY + "\n")
    http_port, zenoh_port = free_port(), free_port()
    log = tmp_path / "service.log"
    admin = {"Authorization": f"Bearer {ADMIN_KEY}"}

    service = Process(data_dir, key_file, http_port, zenoh_port, log)
    try:
        assert service.request("POST", "/v1/tenants", headers=admin, json_body={"name": "acme"})[0] == 201
        status, _, body = service.request("POST", "/v1/tenants/acme/keys", headers=admin)
        tenant = {"Authorization": f"Bearer {json.loads(body)['key']}"}
        jobs = {}
        for speaker in ("demo-a", "twin"):  # two enrolments at once
            assert (
                service.request("POST", "/v1/speakers", headers=tenant, json_body={"name": speaker})[0] == 201
            )
            status, _, body = service.request(
                "POST",
                f"/v1/speakers/{speaker}/enrolments",
                headers={**tenant, "Content-Type": "application/zip"},
                body=enrolment_zip,
            )
            assert status == 202, body
            jobs[speaker] = json.loads(body)["id"]

        def finished():
            states = {
                s: json.loads(service.request("GET", f"/v1/jobs/{j}", headers=tenant)[2])["state"]
                for s, j in jobs.items()
            }
            return states if all(v not in ("queued", "running") for v in states.values()) else None

        assert wait_for(finished, timeout=180, interval=0.5) == {"demo-a": "succeeded", "twin": "succeeded"}

        status, headers, artifact = service.request(
            "GET", "/v1/speakers/demo-a/models/current", headers=tenant
        )
        assert status == 200
        assert hashlib.sha256(artifact).hexdigest() == headers["X-Content-SHA256"]
        version = artifact_from_bytes(artifact).version_id
        assert headers["ETag"] == f'"{version}"'

        # The same model over zenoh, by version and as current; the service is visible by liveliness.
        conf = zenoh_config(mode="peer", connect=[f"tcp/127.0.0.1:{zenoh_port}"])
        with zenoh.open(conf) as session:

            def alive():
                return [
                    str(r.ok.key_expr)
                    for r in session.liveliness().get(SERVICE_LIVELINESS, timeout=2.0)
                    if r.ok
                ]

            assert wait_for(alive, timeout=10) == ["facecodec/_service/main"]
            for which in (version, "current"):
                replies = list(session.get(model_key("acme", "demo-a", which), timeout=10.0))
                assert [r.ok is not None for r in replies] == [True]
                assert replies[0].ok.payload.to_bytes() == artifact
                assert replies[0].ok.attachment.to_bytes().decode() == version
            # Whatever is unknown, the same reply: no confirmation of which speaker names exist.
            answers = set()
            for key in (
                model_key("acme", "nobody", "current"),
                model_key("acme", "demo-a", "0" * 64),
                model_key("globex", "demo-a", "current"),
            ):
                missing = list(session.get(key, timeout=10.0))
                assert [r.err is not None for r in missing] == [True]
                answers.add(missing[0].err.payload.to_string())
            assert answers == {"no model at this key"}
        assert service.stop() == 0

        # A restart keeps everything.
        service = Process(data_dir, key_file, http_port, zenoh_port, log)
        status, _, again = service.request("GET", f"/v1/speakers/demo-a/models/{version}", headers=tenant)
        assert status == 200 and again == artifact
        listed = json.loads(service.request("GET", "/v1/speakers", headers=tenant)[2])
        assert [s["name"] for s in listed] == ["demo-a", "twin"]

        # Both speakers shared the corpus and the model blobs; deleting one keeps them for the other,
        # deleting both leaves nothing.
        assert service.request("DELETE", "/v1/speakers/demo-a", headers=tenant)[0] == 204
        assert service.request("GET", "/v1/speakers/twin/models/current", headers=tenant)[2] == artifact
        assert service.request("DELETE", "/v1/speakers/twin", headers=tenant)[0] == 204
        assert service.request("GET", "/v1/speakers/demo-a", headers=tenant)[0] == 404
        assert files_under(data_dir / "blobs") == []
        assert files_under(data_dir / "work") == []
        database = (data_dir / "facecodec.sqlite3").read_bytes()
        assert b"demo-a" not in database and b"twin" not in database and version.encode() not in database
    finally:
        if service.proc.poll() is None:
            assert service.stop() == 0
    assert "Traceback" not in log.read_text(), log.read_text()


def test_service_refuses_to_start_without_a_strong_admin_key(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("FACECODEC_")}
    common = [
        sys.executable,
        "-m",
        "service",
        "--data-dir",
        str(tmp_path),
        "--no-zenoh",
        "--port",
        str(free_port()),
    ]
    missing = subprocess.run(common, env=env, capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "no admin key" in missing.stderr
    weak = subprocess.run(
        common, env={**env, "FACECODEC_ADMIN_KEY": "hunter2"}, capture_output=True, text=True, timeout=60
    )
    assert weak.returncode == 2 and "at least 32" in weak.stderr
