from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from service.api import create_app
from tests.helpers.files import zip_folder
from tests.helpers.service import ADMIN_KEY, CheckedClient, Service, settings_for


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
