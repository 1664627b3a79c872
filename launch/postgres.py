"""A PostgreSQL cluster of its own on a loopback port, from Debian's server binaries
(``postgresql``, which ``.ci/run`` installs): for the tests, ``make bench-scale`` and a scaled
deployment on one machine. Trust authentication on 127.0.0.1 only; the server runs as the
``postgres`` user when this process is root (``initdb`` refuses root)."""

from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from launch.certificates import write_private
from transport.config import free_loopback_port

__all__ = ["PostgresCluster", "find_postgres_bin", "init_cluster", "server_command", "server_tls_files"]


def find_postgres_bin() -> Path | None:
    """The newest ``/usr/lib/postgresql/<version>/bin`` holding ``initdb``; ``None``: absent (or
    unusable: root without ``runuser``)."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found or (os.geteuid() == 0 and shutil.which("runuser") is None):
        return None
    return Path(found[-1]).parent


def _as_postgres() -> list[str]:
    """The prefix that runs a server tool as ``postgres`` when this process is root."""
    return ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []


def init_cluster(bindir: Path, data: Path) -> None:
    """``initdb`` a new cluster in ``data`` (trust authentication, superuser ``postgres``); as
    root, ``data``'s parent is given to the ``postgres`` user, who runs the server."""
    data.parent.mkdir(parents=True, exist_ok=True)
    prefix = _as_postgres()
    if prefix:
        shutil.chown(data.parent, user="postgres")
    subprocess.run(
        [*prefix, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres"],
        check=True,
        capture_output=True,
        timeout=120,
    )


def server_tls_files(data: Path, *, certificate: Path, private_key: Path) -> tuple[Path, Path]:
    """The server's certificate and key copied beside ``data`` for its ``-c ssl_*`` settings
    (owned by ``postgres`` when this process is root: the server refuses a key others can read)."""
    cert, key = data.parent / "server.pem", data.parent / "server.key"
    shutil.copyfile(certificate, cert)
    write_private(key, private_key.read_bytes())
    if _as_postgres():
        for path in (cert, key):
            shutil.chown(path, user="postgres")
    return cert, key


def server_command(bindir: Path, data: Path, *, port: int, tls: tuple[Path, Path] | None = None) -> list[str]:
    """The server in the foreground (a supervised process), on 127.0.0.1:``port``, its socket
    beside ``data``; with ``tls`` (:func:`server_tls_files`), TLS on."""
    settings = (
        []
        if tls is None
        else ["-c", "ssl=on", "-c", f"ssl_cert_file={tls[0]}", "-c", f"ssl_key_file={tls[1]}"]
    )
    return [
        *_as_postgres(),
        str(bindir / "postgres"),
        "-D",
        str(data),
        "-h",
        "127.0.0.1",
        "-p",
        str(port),
        "-k",
        str(data.parent),
        *settings,
    ]


class PostgresCluster:
    """A throwaway cluster (initialised, started, with a database ``facecodec``); :meth:`stop`
    and :meth:`start` it (outages), :meth:`remove` it at the end.

    Attributes
    ----------
    url
        The SQLAlchemy URL of the database ``facecodec``.
    port
        Its loopback port.
    """

    def __init__(self, bindir: Path, *, root: Path | None = None) -> None:
        """``root``: where the cluster lives (default a new temporary folder; as root, one the
        ``postgres`` user can reach)."""
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="facecodec-pg-")) if root is None else root
        self.root.mkdir(parents=True, exist_ok=True)
        self.data = self.root / "data"
        self.port = free_loopback_port()
        self.as_user = _as_postgres()
        init_cluster(bindir, self.data)
        self.start()
        self._run([], "createdb", "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres", "facecodec")
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/facecodec"

    def _run(self, prefix: list[str], tool: str, *args: str) -> None:
        subprocess.run(
            [*prefix, str(self.bindir / tool), *args], check=True, capture_output=True, timeout=120
        )

    def start(self) -> None:
        options = f"-p {self.port} -h 127.0.0.1 -k {self.root}"
        log = str(self.root / "log")
        self._run(self.as_user, "pg_ctl", "-D", str(self.data), "-l", log, "-o", options, "-w", "start")

    def stop(self) -> None:
        self._run(self.as_user, "pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")

    def remove(self) -> None:
        subprocess.run(
            [*self.as_user, str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "fast", "stop"],
            capture_output=True,
        )
        shutil.rmtree(self.root, ignore_errors=True)
