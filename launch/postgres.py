"""A PostgreSQL cluster of its own on a loopback port, from Debian's server binaries
(``postgresql``, which ``.ci/run`` installs): for the tests, ``make bench-scale`` and a scaled
deployment on one machine. Trust authentication on 127.0.0.1 only; the server runs as the
``postgres`` user when this process is root (``initdb`` refuses root)."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

__all__ = ["PostgresCluster", "find_postgres_bin"]


def find_postgres_bin() -> Path | None:
    """The newest ``/usr/lib/postgresql/<version>/bin`` holding ``initdb``; ``None``: absent (or
    unusable: root without ``runuser``)."""
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if not found or (os.geteuid() == 0 and shutil.which("runuser") is None):
        return None
    return Path(found[-1]).parent


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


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
        self.port = _free_port()
        self.as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self.as_user:
            shutil.chown(self.root, user="postgres")
        self._run(self.as_user, "initdb", "-D", str(self.data), "-A", "trust", "-U", "postgres")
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
