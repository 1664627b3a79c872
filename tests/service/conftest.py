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


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """A throwaway PostgreSQL cluster for the module (Debian's server binaries, a loopback port);
    skipped with a message when they are absent."""
    bindir = _pg_bin()
    if bindir is None or shutil.which("runuser") is None and os.geteuid() == 0:
        pytest.skip("PostgreSQL server binaries are absent (.ci/run installs Debian's postgresql)")
    root = Path(tempfile.mkdtemp(prefix="facecodec-pg-"))
    data = root / "data"
    port = free_port()
    # initdb refuses to run as root: run the server as the 'postgres' user then.
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    if as_user:
        shutil.chown(root, user="postgres")
    run = {"check": True, "capture_output": True, "timeout": 120}
    subprocess.run(
        [*as_user, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres"], **run
    )
    subprocess.run(
        [
            *as_user,
            str(bindir / "pg_ctl"),
            "-D",
            str(data),
            "-l",
            str(root / "log"),
            "-o",
            f"-p {port} -h 127.0.0.1 -k {root}",
            "-w",
            "start",
        ],
        **run,
    )
    try:
        subprocess.run(
            [str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "facecodec"],
            **run,
        )
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/facecodec"
    finally:
        subprocess.run(
            [*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "stop"], capture_output=True
        )
        shutil.rmtree(root, ignore_errors=True)
