"""The processes of the scaled service on one machine: ``facecodec-service`` instances and
``facecodec-service worker`` build workers sharing one PostgreSQL, one object store (or, for
the embedded baseline, neither) and one set of secrets, each process with a data directory and
loopback port of its own. The tests of the task queue and ``make bench-scale`` start them from
here; processes on this machine stand in for hosts."""

from __future__ import annotations

import dataclasses
import json
import secrets
import socket
import ssl
import subprocess
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from launch.certificates import write_private
from launch.processes import ProcessGroup
from service.storage.objects import ObjectStoreSettings

__all__ = ["ScaledProcesses", "api_call", "partial_upload"]


def api_call(
    base: str,
    method: str,
    path: str,
    key: str,
    body: bytes | None = None,
    content_type: str = "",
    *,
    timeout: float = 60.0,
    context: ssl.SSLContext | None = None,
) -> tuple[int, Any]:
    """One call of a service's HTTP API with a bearer key: ``(status, body)``, the body parsed
    when it is JSON (errors included), else its bytes (an artifact); status 0 when nothing
    answered (the instance is down). ``context``: the TLS trust of an ``https`` base."""
    headers = {"Authorization": f"Bearer {key}"}
    if content_type:
        headers["Content-Type"] = content_type
    request = urllib.request.Request(base + path, data=body, method=method, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=timeout, context=context) as answer:
            return answer.status, _body(answer.headers.get("content-type", ""), answer.read())
    except urllib.error.HTTPError as error:
        return error.code, _body(error.headers.get("content-type", ""), error.read())
    except OSError:
        return 0, b""


def partial_upload(base: str, path: str, key: str, body: bytes, content_type: str) -> socket.socket:
    """A POST to ``base + path`` that has sent half of ``body`` (its connection left open, for
    the caller to close): an upload in progress when its instance dies."""
    host, port = base.removeprefix("http://").split(":")
    conn = socket.create_connection((host, int(port)), timeout=10)
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {key}\r\n"
        f"Content-Type: {content_type}\r\nContent-Length: {len(body)}\r\n\r\n"
    )
    conn.sendall(head.encode() + body[: len(body) // 2])
    return conn


def _body(content_type: str, raw: bytes) -> Any:
    if content_type.startswith("application/json"):
        return json.loads(raw) if raw else {}
    return raw


class ScaledProcesses:
    """Instances and workers in ``group``, their files under ``root``.

    Parameters
    ----------
    database_url
        The shared PostgreSQL (SQLAlchemy URL).
    object_store
        The shared bucket; ``None``: blobs in each process's data directory (one instance then).
    admin_key
        The admin key of every instance.
    room_secret_hex
        The room-key secret (64 hex digits) of every instance on the database; default: a new one.
    """

    def __init__(
        self,
        group: ProcessGroup,
        root: Path,
        *,
        database_url: str,
        object_store: ObjectStoreSettings | None,
        admin_key: str,
        room_secret_hex: str | None = None,
    ) -> None:
        self.group, self.root, self.database_url = group, root, database_url
        root.mkdir(parents=True, exist_ok=True)
        self.admin_key_file = write_private(root / "admin.key", (admin_key + "\n").encode())
        secret = room_secret_hex or secrets.token_hex(32)
        self.room_key_file = write_private(root / "room-keys.secret", (secret + "\n").encode())
        self.objects_file = None
        if object_store is not None:
            self.objects_file = write_private(
                root / "objects.json", json.dumps(dataclasses.asdict(object_store)).encode()
            )
        self.processes: dict[str, subprocess.Popen[bytes]] = {}

    def _shared(self) -> list[str]:
        args = ["--database-url", self.database_url]
        if self.objects_file is not None:
            args += ["--object-store-file", str(self.objects_file)]
        return args

    def instance(self, name: str, port: int, *, builds: str = "queue", extra: tuple[str, ...] = ()) -> str:
        """Start a service instance on ``port`` (no zenoh) and wait until it answers; its URL."""
        proc = self.group.start_module(
            name,
            "service",
            *("--data-dir", str(self.root / name), "--port", str(port), "--no-zenoh"),
            *("--admin-key-file", str(self.admin_key_file), "--room-key-file", str(self.room_key_file)),
            *self._shared(),
            *("--builds", builds, "--instance", name, "--log-level", "warning", *extra),
        )
        self.processes[name] = proc
        base = f"http://127.0.0.1:{port}"
        self.group.wait_http(proc, base + "/openapi.json")
        return base

    def worker(self, name: str) -> subprocess.Popen[bytes]:
        """Start a build worker (its data directory ``root/name``)."""
        proc = self.group.start_module(
            name,
            "service",
            "worker",
            *("--data-dir", str(self.root / name), *self._shared()),
            *("--name", name, "--log-level", "info"),
        )
        self.processes[name] = proc
        return proc

    def data_dir(self, name: str) -> Path:
        return self.root / name
