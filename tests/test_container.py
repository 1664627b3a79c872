"""The container images (deploy/container/): built from Debian packages by build.sh and started
with podman; the service in its image answers /healthz through the router in its own image.

Skipped, saying why, where podman or mmdebstrap is missing or podman cannot start a container
(deploy/install-test-deps.sh installs them where it may). Several minutes the first time (the
base root filesystem and every wheel); about one when the base image and pip's cache exist.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest

from tests.helpers.waiting import free_port
from transport.zenohd import find_zenohd

ROOT = Path(__file__).resolve().parents[1]
BUILD = ROOT / "deploy" / "container" / "build.sh"
BASE = "localhost/facecodec-base:bookworm"
#: Where podman's defaults cannot run (this sandbox: an open-files hard limit below podman's
#: default, hybrid cgroups that crun refuses), these do.
CONSTRAINED_FLAGS = ("--runtime", "runc", "--ulimit", "nofile=20000:20000", "--ulimit", "nproc=1000:1000")


def version() -> str:
    for line in (ROOT / "pyproject.toml").read_text().splitlines():
        if line.startswith("version = "):
            return line.split('"')[1]
    raise AssertionError("pyproject.toml has no version")


def podman(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["podman", *args], capture_output=True, text=True, timeout=timeout)


def working_flags() -> tuple[str, ...]:
    """Podman's run flags that start a container here: none, or the constrained ones."""
    for flags in ((), CONSTRAINED_FLAGS):
        if podman("run", "--rm", *flags, BASE, "true").returncode == 0:
            return flags
    pytest.skip(f"podman cannot start a container here: {podman('run', '--rm', BASE, 'true').stderr[-300:]}")


@pytest.fixture(scope="module")
def container_images() -> tuple[str, ...]:
    for tool in ("podman", "mmdebstrap"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (deploy/install-test-deps.sh installs it)")
    zenohd = find_zenohd()
    if zenohd is None:
        pytest.skip("no zenohd (make zenohd): the router image cannot be built")
    if podman("image", "exists", BASE).returncode != 0:
        base = subprocess.run(
            ["bash", str(BUILD), "--base-only"], capture_output=True, text=True, timeout=900
        )
        assert base.returncode == 0, base.stderr[-3000:]
    flags = working_flags()
    env = {**os.environ, "PODMAN_RUN_FLAGS": " ".join(flags), "ZENOHD": str(zenohd)}
    built = subprocess.run(["bash", str(BUILD)], capture_output=True, text=True, timeout=1500, env=env)
    assert built.returncode == 0, built.stderr[-3000:]
    return flags


def test_the_service_image_answers_healthz_through_the_router_image(container_images, tmp_path):
    flags = container_images
    router_port, service_port = free_port(), free_port()
    config_dir = tmp_path / "etc"
    config_dir.mkdir()
    config_dir.chmod(0o755)  # read by the images' unprivileged users
    router_config = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{router_port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    (config_dir / "router.json5").write_text(json.dumps(router_config))
    (config_dir / "router.json5").chmod(0o644)
    tag = secrets.token_hex(4)
    names = [f"facecodec-test-router-{tag}", f"facecodec-test-service-{tag}"]
    run = ("run", "-d", "--network", "host", *flags)
    try:
        router = podman(
            *run,
            "--name",
            names[0],
            "-v",
            f"{config_dir}:/etc/facecodec:ro",
            f"localhost/facecodec-router:{version()}",
        )
        assert router.returncode == 0, router.stderr
        service = podman(
            *run,
            "--name",
            names[1],
            "-e",
            f"FACECODEC_ADMIN_KEY={secrets.token_urlsafe(32)}",
            "-v",  # a new volume takes the image's folder and its owner, facecodec
            f"{names[1]}:/var/lib/facecodec",
            f"localhost/facecodec:{version()}",
            "facecodec-service",
            *("--data-dir", "/var/lib/facecodec", "--host", "127.0.0.1", "--port", str(service_port)),
            *(
                "--zenoh-mode",
                "client",
                "--zenoh-connect",
                f"tcp/127.0.0.1:{router_port}",
                "--log-level",
                "info",
            ),
        )
        assert service.returncode == 0, service.stderr
        deadline, answer = time.monotonic() + 120, None
        while time.monotonic() < deadline and answer is None:
            running = podman("inspect", "-f", "{{.State.Running}}", names[1]).stdout.strip()
            assert running == "true", podman("logs", names[1]).stderr[-2000:]
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{service_port}/healthz", timeout=2) as r:
                    answer = (r.status, json.loads(r.read()))
            except OSError:
                time.sleep(0.5)
        assert answer is not None and answer[0] == 200, podman("logs", names[1]).stderr[-2000:]
        logs = podman("logs", names[1])
        assert "GET /healthz 200" in logs.stdout + logs.stderr
        user = podman("exec", names[1], "id", "-un")
        assert user.stdout.strip() == "facecodec"
    finally:
        for name in names:
            podman("rm", "-f", "-t", "5", name)
        podman("volume", "rm", "-f", names[1])


def test_compose_starts_a_tls_router_and_the_service_that_answers_healthz(container_images, tmp_path):
    """deploy/container/compose.yaml with podman-compose, as docs/deploy.md describes it: the
    router with deploy/zenoh/'s TLS config and a CA from deploy/make-test-ca.sh, the service a
    client of it by user name and password over TLS (it does not start without its session)."""
    from transport.access import router_config

    if shutil.which("podman-compose") is None:
        pytest.skip("podman-compose is not installed (deploy/install-test-deps.sh installs it)")
    etc = tmp_path / "etc"
    etc.mkdir()
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-test-ca.sh"), str(etc / "certs")],
        check=True,
        capture_output=True,
    )
    password = secrets.token_urlsafe(18)
    (etc / "router-secure.json5").write_text(json.dumps(router_config(["demo"])))
    (etc / "zenoh-users.txt").write_text(f"service:{password}\n")
    client = {
        "transport": {
            "link": {"tls": {"root_ca_certificate": "/etc/facecodec/certs/ca.pem"}},
            "auth": {"usrpwd": {"user": "service", "password": password}},
        }
    }
    (etc / "zenoh-service.json5").write_text(json.dumps(client))
    (etc / "admin.key").write_text(secrets.token_urlsafe(32) + "\n")
    for path in [etc, *etc.rglob("*")]:  # the images' users differ from the test's
        path.chmod(0o755 if path.is_dir() else 0o644)
    service_port = free_port()
    env = {
        **os.environ,
        "FACECODEC_ETC": str(etc),
        "FACECODEC_ROUTER_PORT": str(free_port()),
        "FACECODEC_SERVICE_PORT": str(service_port),
    }
    project = f"facecodec-test-{secrets.token_hex(4)}"
    compose = [
        "podman-compose",
        "-p",
        project,
        "-f",
        str(ROOT / "deploy" / "container" / "compose.yaml"),
        "--podman-run-args",
        " ".join(container_images),
    ]
    try:
        up = subprocess.run([*compose, "up", "-d"], capture_output=True, text=True, timeout=180, env=env)
        assert up.returncode == 0, up.stdout[-2000:] + up.stderr[-2000:]
        deadline, status = time.monotonic() + 120, None
        while time.monotonic() < deadline and status is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{service_port}/healthz", timeout=2) as r:
                    status = r.status
            except OSError:
                time.sleep(0.5)
        logs = podman("logs", f"{project}_service_1")
        assert status == 200, logs.stdout[-2000:] + logs.stderr[-2000:]
    finally:
        down = [*compose, "down", "-v", "-t", "5"]
        subprocess.run(down, capture_output=True, text=True, timeout=180, env=env)
        podman("network", "rm", "-f", f"{project}_default")
        podman("volume", "rm", "-f", f"{project}_facecodec-data")
