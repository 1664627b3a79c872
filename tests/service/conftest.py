from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pytest

from launch.objectstore import ObjectStoreServer, find_weed
from launch.postgres import PostgresCluster, find_postgres_bin
from launch.processes import ProcessGroup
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


@pytest.fixture(scope="module")
def postgres() -> Iterator[PostgresCluster]:
    """A PostgreSQL cluster for the module; skipped with a message when the server binaries are
    absent."""
    bindir = find_postgres_bin()
    if bindir is None:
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


#: The test object store's S3 identity.
ACCESS_KEY, SECRET_KEY = "facecodec-test", "a-secret-only-for-these-tests-0123456789"


@pytest.fixture(scope="module")
def object_store_server(tmp_path_factory) -> Iterator[ObjectStoreServer]:
    """A running ``weed server`` with the S3 gateway and a bucket, for the module (it can be
    stopped and started again: outages)."""
    if find_weed() is None:
        pytest.skip("SeaweedFS's weed is absent (make seaweedfs; .ci/run builds it)")
    root = tmp_path_factory.mktemp("seaweedfs")
    group = ProcessGroup(root / "logs", drop_env_prefix="FACECODEC_")
    server = ObjectStoreServer(group, root, access_key=ACCESS_KEY, secret_key=SECRET_KEY)
    try:
        server.start()
        yield server
    finally:
        group.stop_all()


@pytest.fixture(scope="module")
def object_store(object_store_server: ObjectStoreServer):
    """The module's object store's settings (:class:`ObjectStoreSettings`)."""
    return object_store_server.settings


def bucket_of(object_store, name: str):
    """The test object store's settings with a bucket of this test's own."""
    return dataclasses.replace(object_store, bucket=name)
