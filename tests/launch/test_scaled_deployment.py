"""``[scale]`` in a deployment file: two service instances behind nginx on a PostgreSQL and a
weed server of the deployment's own, two build workers, the router; started by the real
``facecodec-meeting up``, used through nginx, one instance killed."""

from __future__ import annotations

import json
import os
import signal
import ssl
import subprocess
import time
import tomllib
from pathlib import Path

import pytest

from launch.deployment import load_deployment, parse_deployment, prepare, process_specs
from launch.objectstore import find_weed
from launch.postgres import find_postgres_bin
from launch.processes import executable, find_nginx
from launch.scaled import api_call
from tests.helpers.files import zip_folder
from tests.helpers.processes import meeting_up

MINIMAL = '[meeting]\ntenant = "acme"\nroom = "standup"\n'
EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "meeting" / "scaled.toml"


def test_the_shipped_scaled_example_parses_with_its_documented_defaults() -> None:
    d = load_deployment(EXAMPLE)
    assert d.scale is not None
    assert (d.scale.instances, d.scale.workers, d.scale.database_url, d.scale.object_store_file) == (
        2,
        2,
        None,
        None,
    )
    assert d.service_https and d.run_dir == EXAMPLE.parent / "run-scaled"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[scale]\ninstances = 0\n", r"instances must be 1 to 16"),
        ('[scale]\ndatabase_url = "sqlite:///x"\n', r"database_url must be PostgreSQL's"),
        ("[service]\nhttps = false\n[scale]\ninstances = 2\n", r"needs \[service\] https = true"),
        ("[scale]\nreplicas = 2\n", r"\[scale\] unknown key\(s\): replicas"),
    ],
)
def test_a_bad_scale_table_is_refused_naming_the_key(tmp_path, text, message) -> None:
    with pytest.raises(ValueError, match=message):
        parse_deployment(tomllib.loads(MINIMAL + text), base=tmp_path, source=tmp_path / "d.toml")


def test_a_given_database_and_object_store_start_no_server_of_their_own(tmp_path) -> None:
    objects = tmp_path / "objects.json"
    text = MINIMAL + "[router]\nport = 0\n[service]\nport = 0\nhttps = false\n"
    text += '[scale]\ninstances = 1\nworkers = 3\ndatabase_url = "postgresql+psycopg://db/x"\n'
    text += f'object_store_file = "{objects}"\n'
    (tmp_path / "d.toml").write_text(text)
    d = load_deployment(tmp_path / "d.toml")
    files = prepare(d)
    names = [s.name for s in process_specs(d, files, bin_dir=Path("/bin"))]
    assert names == ["router", "worker-1", "worker-2", "worker-3", "service-1"]
    instance = next(s for s in process_specs(d, files, bin_dir=Path("/bin")) if s.name == "service-1")
    assert "--builds" in instance.args and "postgresql+psycopg://db/x" in instance.args
    assert (files.scale.room_key_file.stat().st_mode & 0o777) == 0o600


@pytest.mark.slow
def test_facecodec_meeting_runs_the_scaled_service_and_survives_losing_an_instance(
    tmp_path, small_product_corpus
) -> None:
    if find_nginx() is None or find_postgres_bin() is None or find_weed() is None:
        pytest.skip("needs nginx, PostgreSQL's server binaries and weed (.ci/run installs them)")
    config = tmp_path / "scaled.toml"
    config.write_text(
        MINIMAL
        + "[restart]\nbackoff_s = 0.2\n[router]\nport = 0\n[service]\nport = 0\nhttps_port = 0\n"
        + "[scale]\ninstances = 2\nworkers = 2\n"
    )
    up, state = meeting_up(config, timeout=180)
    run = tmp_path / "run"
    try:
        names = list(state["processes"])
        assert names[:8] == [
            "router",
            "postgres",
            "weed",
            "worker-1",
            "worker-2",
            "service-1",
            "service-2",
            "nginx",
        ], names
        port = (run / "nginx" / "nginx.conf").read_text().split(" ssl;")[0].rsplit(":", 1)[1]
        base = f"https://localhost:{port}"
        trust = ssl.create_default_context(cafile=str(run / "certs" / "ca.pem"))

        def call(*args):  # through nginx, trusting the deployment's CA
            return api_call(base, *args, context=trust)

        admin = (run / "admin.key").read_text().strip()
        body = json.dumps({"name": "acme"}).encode()
        assert call("POST", "/v1/tenants", admin, body, "application/json")[0] == 201
        key = call("POST", "/v1/tenants/acme/keys", admin)[1]["key"]
        body = json.dumps({"name": "demo-a"}).encode()
        assert call("POST", "/v1/speakers", key, body, "application/json")[0] == 201
        archive = zip_folder(Path(small_product_corpus.root))
        status, job = call("POST", "/v1/speakers/demo-a/enrolments", key, archive, "application/zip")
        assert status == 202, job
        # One instance lost: nginx sends everything to the other; the build goes on in its worker.
        os.kill(state["processes"]["service-1"]["pid"], signal.SIGKILL)
        answers = [call("GET", f"/v1/jobs/{job['id']}", key)[0] for _ in range(10)]
        assert answers == [200] * 10, answers
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            done = call("GET", f"/v1/jobs/{job['id']}", key)[1]
            if done.get("state") in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.5)
        assert done["state"] == "succeeded", done
        room = call("POST", "/v1/rooms/standup/participants/wall", key, b"{}", "application/json")
        assert room[0] == 200, room
        down = subprocess.run(
            [executable("facecodec-meeting"), "down", str(config)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert down.returncode == 0, down.stdout + down.stderr
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGTERM)
        out = up.communicate(timeout=120)[0]
    assert up.returncode == 0, out
    assert "service-1: exited with -9" in out
