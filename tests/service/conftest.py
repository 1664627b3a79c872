from __future__ import annotations

import glob
import os
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.api import create_app
from tests.helpers.files import zip_folder
from tests.helpers.service import ADMIN_KEY, CheckedClient, Service, settings_for
from tests.helpers.waiting import free_port


@pytest.fixture(scope="session")
def enrolment_zip(small_product_corpus) -> bytes:
    """The small bead-free demo corpus's visemes as an enrolment upload."""
    return zip_folder(Path(small_product_corpus.root))


@pytest.fixture
def service(tmp_path) -> Iterator[Service]:
    """The app in-process (real SQLite, real files, real build workers; no zenoh)."""
    data_dir = tmp_path / "service"
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as client:
        yield Service(client, data_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})


def _pg_bin() -> Path | None:
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(found[-1]).parent if found else None


class PostgresCluster:
    """A throwaway PostgreSQL cluster on a loopback port (Debian's server binaries), started;
    :meth:`stop` and :meth:`start` it for the outage tests."""

    def __init__(self, bindir: Path) -> None:
        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="facecodec-pg-"))
        self.data = self.root / "data"
        self.port = free_port()
        # initdb refuses to run as root: run the server as the 'postgres' user then.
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


@pytest.fixture(scope="module")
def postgres() -> Iterator[PostgresCluster]:
    """A PostgreSQL cluster for the module; skipped with a message when the server binaries are
    absent."""
    bindir = _pg_bin()
    if bindir is None or shutil.which("runuser") is None and os.geteuid() == 0:
        pytest.skip("PostgreSQL server binaries are absent (.ci/run installs Debian's postgresql)")
    cluster = PostgresCluster(bindir)
    try:
        yield cluster
    finally:
        cluster.remove()


@pytest.fixture(scope="module")
def postgres_url(postgres: PostgresCluster) -> str:
    """The URL of the module's PostgreSQL database ``facecodec``."""
    return postgres.url
