from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.settings import ServiceSettings

from .helpers import ADMIN_KEY, zip_folder


@pytest.fixture(scope="session")
def enrolment_zip(small_product_corpus) -> bytes:
    """The small bead-free demo corpus's visemes as an enrolment upload."""
    return zip_folder(Path(small_product_corpus.root))


@dataclass
class Service:
    client: TestClient
    data_dir: Path
    admin: dict[str, str]

    def tenant(self, name: str) -> dict[str, str]:
        """Create a tenant and return the headers of a fresh key for it."""
        r = self.client.post("/v1/tenants", json={"name": name}, headers=self.admin)
        assert r.status_code in (201, 409), r.text
        key = self.client.post(f"/v1/tenants/{name}/keys", headers=self.admin)
        assert key.status_code == 201, key.text
        return {"Authorization": f"Bearer {key.json()['key']}"}


def settings_for(data_dir: Path, **overrides) -> ServiceSettings:
    options = {
        "data_dir": data_dir,
        "admin_key": ADMIN_KEY,
        "max_upload_bytes": 32 << 20,
        "max_unpacked_bytes": 64 << 20,
        "max_archive_members": 2000,
    }
    options.update(overrides)
    return ServiceSettings(**options)


@pytest.fixture
def service(tmp_path) -> Iterator[Service]:
    """The app in-process (real SQLite, real files, real build workers; no zenoh)."""
    data_dir = tmp_path / "service"
    with TestClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as client:
        yield Service(client, data_dir, {"Authorization": f"Bearer {ADMIN_KEY}"})
