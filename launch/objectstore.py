"""The S3-compatible object store of the scaled deployment: SeaweedFS (Apache-2.0), its ``weed``
built from the Go module proxy at :data:`SEAWEEDFS_VERSION` by ``make seaweedfs`` (like ``make
zenohd``), run as one ``weed server`` holding a master, a volume server, a filer and the S3
gateway, every port on loopback unless told otherwise.

Its S3 credentials are one identity (access key, secret key) in an owner-only JSON file the
gateway reads (:func:`s3_identities`); the service reads the same pair from its own owner-only
settings (:func:`service.storage.objects.object_store_settings`).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from launch.processes import ProcessGroup
from service.storage.objects import ObjectBlobStore, ObjectStoreSettings

__all__ = [
    "SEAWEEDFS_MODULE",
    "SEAWEEDFS_VERSION",
    "ObjectStoreServer",
    "WeedPorts",
    "find_weed",
    "free_weed_ports",
    "s3_identities",
    "weed_command",
]

SEAWEEDFS_MODULE = "github.com/seaweedfs/seaweedfs/weed"
#: The release ``make seaweedfs`` builds (the Go module proxy's pseudo-version of 2026-11-09).
SEAWEEDFS_VERSION = "v0.0.0-20261109003541-7506e5f91cd6"
LOCAL_BUILD = Path(__file__).resolve().parents[1] / ".seaweedfs" / "bin" / "weed"


def find_weed() -> Path | None:
    """``$FACECODEC_WEED``, else ``make seaweedfs``'s build, else ``weed`` on the PATH."""
    given = os.environ.get("FACECODEC_WEED")
    if given:
        return Path(given)
    if LOCAL_BUILD.is_file():
        return LOCAL_BUILD
    found = shutil.which("weed")
    return None if found is None else Path(found)


@dataclass(frozen=True, slots=True)
class WeedPorts:
    """The HTTP ports of one ``weed server`` (each gRPC port is its HTTP port + 10000)."""

    master: int
    volume: int
    filer: int
    s3: int


def s3_identities(*, access_key: str, secret_key: str) -> dict[str, Any]:
    """The gateway's ``-s3.config``: one identity allowed everything on every bucket."""
    return {
        "identities": [
            {
                "name": "facecodec",
                "credentials": [{"accessKey": access_key, "secretKey": secret_key}],
                "actions": ["Admin", "Read", "List", "Tagging", "Write"],
            }
        ]
    }


def write_s3_identities(path: Path, *, access_key: str, secret_key: str) -> Path:
    """:func:`s3_identities` into ``path``, owner-only."""
    fd = os.open(path, os.O_CREAT | os.O_TRUNC | os.O_WRONLY, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        json.dump(s3_identities(access_key=access_key, secret_key=secret_key), handle)
    os.chmod(path, 0o600)
    return path


def weed_command(
    *,
    data_dir: Path,
    s3_config: Path,
    ports: WeedPorts,
    host: str = "127.0.0.1",
    volume_mb: int = 64,
    max_volumes: int = 0,
    tls: tuple[Path, Path] | None = None,
) -> list[str]:
    """One ``weed server`` with a filer and the S3 gateway, its data under ``data_dir``: volumes
    of ``volume_mb``, at most ``max_volumes`` of them (0: as many as the free disk holds; each
    bucket takes several, and weed's default of 8 refused writes to a third bucket). With
    ``tls`` (certificate, key), the S3 gateway speaks HTTPS.

    Raises
    ------
    FileNotFoundError
        ``weed`` is not installed (``make seaweedfs``).
    """
    weed = find_weed()
    if weed is None:
        raise FileNotFoundError("SeaweedFS's weed is not installed (make seaweedfs)")
    return [
        str(weed),
        "server",
        f"-dir={data_dir}",
        f"-ip={host}",
        f"-ip.bind={host}",
        f"-master.port={ports.master}",
        f"-master.volumeSizeLimitMB={volume_mb}",
        f"-volume.port={ports.volume}",
        f"-volume.max={max_volumes}",
        "-filer",
        f"-filer.port={ports.filer}",
        "-s3",
        f"-s3.port={ports.s3}",
        f"-s3.config={s3_config}",
        # The gateway's Iceberg and Lance catalogues would listen on fixed ports: off.
        "-s3.port.iceberg=0",
        "-s3.port.lance=0",
        *([] if tls is None else [f"-s3.cert.file={tls[0]}", f"-s3.key.file={tls[1]}"]),
    ]


def _port_with_grpc() -> int:
    """A free loopback port whose gRPC twin (+10000) is free too (weed uses both)."""
    for _ in range(100):
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = int(probe.getsockname()[1])
        if port + 10000 > 65535:
            continue
        with socket.socket() as twin:
            try:
                twin.bind(("127.0.0.1", port + 10000))
            except OSError:
                continue
        return port
    raise RuntimeError("no free port pair on the loopback")


def free_weed_ports() -> WeedPorts:
    """Four free loopback ports for one ``weed server``, each with its gRPC twin free too."""
    return WeedPorts(*(_port_with_grpc() for _ in range(4)))


class ObjectStoreServer:
    """One ``weed server`` on loopback ports, in ``group``, with data under ``root``; started by
    :meth:`start`, stopped (SIGTERM) by :meth:`stop` and started again on the same ports and data
    (an outage) by :meth:`start`.

    Attributes
    ----------
    settings
        How the service reaches it (:class:`service.storage.objects.ObjectStoreSettings`),
        bucket ``bucket``, once started.
    """

    def __init__(
        self, group: ProcessGroup, root: Path, *, access_key: str, secret_key: str, bucket: str = "facecodec"
    ) -> None:
        self.group, self.root = group, root
        root.mkdir(parents=True, exist_ok=True)
        self.access_key, self.secret_key, self.bucket = access_key, secret_key, bucket
        self.identities = write_s3_identities(root / "s3.json", access_key=access_key, secret_key=secret_key)
        self.ports: WeedPorts | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self._starts = 0

    def start(self, *, timeout: float = 90.0) -> ObjectStoreSettings:
        """Start weed (on new free ports the first time: a port picked free can be taken before
        weed binds it, eight of them, and then weed exits at once and is started on others) and
        wait until its bucket answers; its settings."""
        failures = []
        for _ in range(1 if self.ports is not None else 3):
            ports = self.ports or free_weed_ports()
            self._starts += 1
            name = f"weed-{self._starts}"
            command = weed_command(data_dir=self.root / "data", s3_config=self.identities, ports=ports)
            (self.root / "data").mkdir(exist_ok=True)
            proc = self.group.start(name, command)
            settings = ObjectStoreSettings(
                endpoint=f"http://127.0.0.1:{ports.s3}",
                bucket=self.bucket,
                access_key=self.access_key,
                secret_key=self.secret_key,
            )
            if self._wait_ready(proc, settings, timeout):
                self.ports, self.proc, self.settings = ports, proc, settings
                return settings
            self.group.stop(proc)
            failures.append((self.group.log_dir / f"{name}.log").read_text()[-1500:])
        raise RuntimeError(f"weed did not start: {failures}")

    def _wait_ready(
        self, proc: subprocess.Popen[bytes], settings: ObjectStoreSettings, timeout: float
    ) -> bool:
        """Until a blob is written and read back (after a restart the gateway answers about the
        bucket some 15 s before the volume server serves reads again)."""
        store = ObjectBlobStore(settings, spool_dir=self.root / "spool", prefix="readiness/")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                return False
            try:
                store.ensure_bucket()
                probe = store.put_bytes(b"ready %d" % self._starts)
                store.read(probe)
                return True
            except Exception:  # not up yet: its S3 gateway starts last
                time.sleep(0.5)
        return False

    def stop(self) -> None:
        """Stop weed: SIGTERM, then SIGKILL after 3 s (weed takes some 20 s to honour SIGTERM)."""
        if self.proc is not None:
            self.group.stop(self.proc, timeout=3.0)
            self.proc = None
