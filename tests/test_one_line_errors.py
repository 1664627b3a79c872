"""The common faults answer with one line that says what to do (issue 27, Required 5): a router
that cannot be reached (encoder, decoder, service), a wrong zenoh password, a speaker that is not
enrolled, a service that cannot be reached, a wrong API key. Each run is the real command."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from launch.processes import ProcessGroup
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port
from transport.access import router_config
from transport.config import free_loopback_port

zenoh = pytest.importorskip("zenoh")


def run(
    *command: str, timeout: float = 60.0, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *command], capture_output=True, text=True, timeout=timeout, env=env
    )


def assert_one_line(result: subprocess.CompletedProcess[str], *words: str) -> str:
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stderr[-2000:]
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    last = lines[-1]
    for word in words:
        assert word in last, last
    return last


def test_a_router_that_cannot_be_reached_is_one_line_in_every_process(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"  # nothing listens there
    client = ["--zenoh-mode", "client", "--zenoh-connect", endpoint]
    encoder = run(
        "encoder.cli", "--tenant", "acme", "--room", "r", "--speaker", "alice", "--source", "demo", *client
    )
    assert_one_line(encoder, "cannot open a zenoh session", endpoint, "check that the router runs")
    decoder = run(
        "decoder.cli", "--tenant", "acme", "--room", "r", *client, "--cache-dir", str(tmp_path / "c")
    )
    assert_one_line(decoder, "cannot open a zenoh session", endpoint)
    (tmp_path / "admin.key").write_text(ADMIN_KEY)
    service = run(
        "service",
        *("--data-dir", str(tmp_path / "service"), "--port", str(free_port())),
        *("--admin-key-file", str(tmp_path / "admin.key"), *client),
    )
    assert_one_line(service, "cannot open a zenoh session", endpoint, "--no-zenoh")


def test_a_wrong_zenoh_password_and_a_speaker_not_enrolled(tmp_path) -> None:
    users = tmp_path / "users.txt"
    users.write_text("encoder-acme:right\nservice:svc\n")
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    config = router_config(["acme"], listen=[endpoint], users=str(users), tls=False)

    def credentials(user: str, password: str) -> str:
        path = tmp_path / f"{user}-{password}.json5"
        path.write_text(
            f'{{"transport": {{"auth": {{"usrpwd": {{"user": "{user}", "password": "{password}"}}}}}}}}'
        )
        return str(path)

    (tmp_path / "admin.key").write_text(ADMIN_KEY)
    http = free_port()
    with ProcessGroup(tmp_path / "logs", drop_env_prefix="FACECODEC_") as group:
        group.start_router("router", config, port=port)
        common = ["--tenant", "acme", "--room", "r", "--speaker", "nobody", "--source", "demo"]
        wrong = run(
            "encoder.cli", *common, "--zenoh-mode", "client", "--zenoh-connect", endpoint,
            "--zenoh-config", credentials("encoder-acme", "wrong"),
        )  # fmt: skip
        assert_one_line(wrong, "cannot open a zenoh session", "user name and password")
        service = group.start_module(
            "service",
            "service",
            *("--data-dir", str(tmp_path / "service"), "--port", str(http)),
            *("--admin-key-file", str(tmp_path / "admin.key"), "--zenoh-mode", "client"),
            *("--zenoh-connect", endpoint, "--zenoh-config", credentials("service", "svc")),
        )
        group.wait_http(service, f"http://127.0.0.1:{http}/healthz")
        started = time.monotonic()
        missing = run(
            "encoder.cli", *common, "--zenoh-mode", "client", "--zenoh-connect", endpoint,
            "--zenoh-config", credentials("encoder-acme", "right"),
        )  # fmt: skip
        took = time.monotonic() - started
        assert_one_line(
            missing, "nobody of tenant acme has no model", "enrol it first", "/v1/speakers/nobody"
        )
        assert took < 20, f"{took:.1f} s before saying so (it retried for 37 s)"


def test_a_service_that_cannot_be_reached_and_a_wrong_api_key(tmp_path, start_service) -> None:
    key = tmp_path / "key"
    key.write_text("not-a-key-of-this-service")
    common = ["--tenant", "acme", "--room", "r", "--zenoh-mode", "peer", "--api-key-file", str(key)]
    nowhere = f"http://127.0.0.1:{free_port()}"
    encoder = run("encoder.cli", *common, "--speaker", "alice", "--source", "demo", "--service-url", nowhere)
    assert_one_line(encoder, "room keys", "unreachable", nowhere)
    api, _, _ = start_service()
    decoder = run("decoder.cli", *common, "--service-url", api.url, "--cache-dir", str(tmp_path / "c"))
    assert_one_line(decoder, "401", "unknown or revoked API key")


def test_a_camera_that_cannot_be_opened_is_named_before_anything_is_published(tmp_path) -> None:
    from proto.artifact import artifact_to_bytes
    from tests.helpers.factories import random_speaker_model

    model = tmp_path / "alice.fcmodel"
    model.write_bytes(artifact_to_bytes(random_speaker_model(5)))
    encoder = run(
        "encoder.cli", "--tenant", "acme", "--room", "r", "--speaker", "alice", "--source", "9",
        "--model-file", str(model), "--zenoh-mode", "peer",
    )  # fmt: skip
    assert_one_line(encoder, "camera 9 cannot be opened", "/dev/video9")
    assert "publishing" not in encoder.stderr and "WARN" not in encoder.stderr
