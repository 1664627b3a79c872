from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from launch.processes import ProcessGroup
from service.api import create_app
from tests.helpers.files import zip_folder
from tests.helpers.service import ADMIN_KEY, Api, CheckedClient, Service, settings_for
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


@pytest.fixture
def start_service(tmp_path) -> Iterator:
    """``start_service(*options)``: a real facecodec-service (uvicorn) with those options; the
    API, its data directory and its log."""
    with ProcessGroup(tmp_path / "logs", drop_env_prefix="FACECODEC_") as group:

        def start(*options: str) -> tuple[Api, Path, Path]:
            port = free_port()
            data = tmp_path / "data"
            proc = group.start_module(
                "service",
                "service",
                *("--data-dir", str(data), "--port", str(port), "--no-zenoh", "--workers", "1"),
                *options,
                env={"FACECODEC_ADMIN_KEY": ADMIN_KEY},
            )
            group.wait_http(proc, f"http://127.0.0.1:{port}/healthz")
            return Api(f"http://127.0.0.1:{port}"), data, tmp_path / "logs" / "service.log"

        yield start
