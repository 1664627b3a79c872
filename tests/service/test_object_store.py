"""Blobs in a real S3-compatible object store: SeaweedFS's ``weed server`` (``make seaweedfs``,
built by ``.ci/run``) on loopback ports, through boto3; the same contract as the local blob
store (content addressed, whole or absent, checked on every read, corrupt blobs quarantined)."""

from __future__ import annotations

import hashlib
import io
from collections.abc import Iterator
from pathlib import Path

import pytest

from launch.objectstore import SEAWEEDFS_VERSION
from service.storage.blobs import BlobTooLargeError, CorruptBlobError
from tests.helpers.waiting import free_port, wait_for
from tests.service.conftest import bucket_of

pytestmark = pytest.mark.slow


@pytest.fixture
def blobs(object_store, tmp_path) -> Iterator:
    from service.storage.objects import ObjectBlobStore

    yield ObjectBlobStore(object_store, spool_dir=tmp_path / "spool", prefix=f"{tmp_path.name}/")


def test_the_pinned_seaweedfs_is_the_makefiles() -> None:
    makefile = (Path(__file__).resolve().parents[2] / "Makefile").read_text()
    assert f"SEAWEEDFS_VERSION := {SEAWEEDFS_VERSION}\n" in makefile


def test_blobs_are_content_addressed_whole_and_checked(blobs, tmp_path) -> None:
    data = bytes(range(256)) * 5000  # 1.28 MB: a multi-chunk stream
    digest = blobs.put_stream(io.BytesIO(data), max_bytes=len(data))
    assert digest == hashlib.sha256(data).hexdigest()
    assert blobs.put_bytes(data) == digest and list(blobs.digests()) == [digest]  # one copy
    assert blobs.exists(digest) and blobs.read(digest) == data
    target = tmp_path / "corpus.zip"
    blobs.fetch_to(digest, target)
    assert target.read_bytes() == data and not list(tmp_path.glob(".fetching-*"))
    # A stream over its limit stores nothing, and leaves no spool file behind.
    with pytest.raises(BlobTooLargeError):
        blobs.put_stream(iter([b"x" * 10, b"y" * 10]), max_bytes=15)
    assert list(blobs.digests()) == [digest] and not list(blobs.spool_dir.iterdir())
    with pytest.raises(FileNotFoundError, match="not stored"):
        blobs.read("0" * 64)
    with pytest.raises(ValueError, match="not a sha256"):
        blobs.read("../../etc/passwd")
    assert blobs.delete(digest) and not blobs.exists(digest) and not blobs.delete(digest)


def test_a_blob_whose_bytes_changed_in_the_store_is_quarantined_not_served(blobs, tmp_path) -> None:
    digest = blobs.put_bytes(b"a genuine model")
    # Someone with write access to the bucket replaces the bytes under the same name.
    blobs._client.put_object(Bucket=blobs.settings.bucket, Key=blobs.key(digest), Body=b"a forged model")
    with pytest.raises(CorruptBlobError, match="quarantined"):
        blobs.read(digest)
    assert not blobs.exists(digest)  # never served again
    listed = blobs._client.list_objects_v2(Bucket=blobs.settings.bucket, Prefix="quarantine/")
    assert any(item["Key"].startswith(f"quarantine/{digest}.") for item in listed.get("Contents", []))
    digest2 = blobs.put_bytes(b"another genuine model")
    blobs._client.put_object(Bucket=blobs.settings.bucket, Key=blobs.key(digest2), Body=b"forged again")
    with pytest.raises(CorruptBlobError):
        blobs.fetch_to(digest2, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_object_store_settings_file_is_owner_only_and_complete(tmp_path) -> None:
    from service.storage.objects import object_store_settings

    path = tmp_path / "objects.json"
    path.write_text('{"endpoint": "http://127.0.0.1:1", "bucket": "b", "access_key": "k"}')
    path.chmod(0o644)
    with pytest.raises(ValueError, match="readable by others"):
        object_store_settings(path)
    path.chmod(0o600)
    with pytest.raises(ValueError, match="lack secret_key"):
        object_store_settings(path)
    path.write_text('{"endpoint": "e", "bucket": "b", "access_key": "k", "secret_key": "s", "colour": 1}')
    with pytest.raises(ValueError, match="unknown fields: colour"):
        object_store_settings(path)
    path.write_text('{"endpoint": "e", "bucket": "b", "access_key": "k", "secret_key": "s"}')
    assert object_store_settings(path).bucket == "b"


def test_a_store_keeps_its_models_in_the_bucket_and_erases_them_there(object_store, tmp_path) -> None:
    from service.storage.objects import ObjectBlobStore
    from service.store import Store

    settings = bucket_of(object_store, "store-models")
    store = Store(tmp_path / "data", object_store=settings)
    try:
        assert isinstance(store.blobs, ObjectBlobStore)
        store.tenants.create("acme")
        store.speakers.create("acme", "demo-a")
        artifact = b"PK\x03\x04 not a real model, but bytes to keep" * 100
        record = store.models.add(
            "acme", "demo-a", artifact=artifact, version_id="ab" * 32, report={}, job_id=None
        )
        assert store.models.read("acme", "demo-a", "current") == (record, artifact)
        assert list(store.blobs.digests()) == [record.blob_sha256]
        assert not (tmp_path / "data" / "blobs").exists() or not any((tmp_path / "data" / "blobs").rglob("*"))
        assert store.tenant_bytes("acme") == len(artifact)
        # Erasing the speaker erases its model from the bucket.
        store.speakers.delete("acme", "demo-a")
        assert list(store.blobs.digests()) == [] and not store.blobs.exists(record.blob_sha256)
    finally:
        store.close()


def test_instances_on_one_postgres_take_turns_at_blob_references(
    postgres_url, object_store, tmp_path
) -> None:
    import threading
    import time

    from service.store import Store

    settings = bucket_of(object_store, "blob-lock")
    a = Store(tmp_path / "a", database_url=postgres_url, object_store=settings)
    b = Store(tmp_path / "b", database_url=postgres_url, object_store=settings)
    entered = threading.Event()
    try:
        with a.db.blob_lock:

            def other_instance() -> None:
                with b.db.blob_lock:
                    entered.set()

            thread = threading.Thread(target=other_instance)
            thread.start()
            time.sleep(0.5)
            assert not entered.is_set()  # instance B waits while A adds or deletes a reference
        thread.join(timeout=10)
        assert entered.is_set()
    finally:
        a.close()
        b.close()


def test_of_two_instances_one_answers_model_queries_and_the_other_takes_over(
    postgres_url, object_store, tmp_path
) -> None:
    import time

    import zenoh

    from proto.keys import model_key
    from service.distribution import LEASE_POLL_S, ModelDistributor
    from service.store import Store
    from transport.config import zenoh_config
    from transport.options import ZenohOptions

    settings = bucket_of(object_store, "two-instances")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))
    stores = [Store(tmp_path / n, database_url=postgres_url, object_store=settings) for n in ("a", "b")]
    client = ZenohOptions(mode="client", connect=(endpoint,))
    distributors = [ModelDistributor(s, client, instance=n) for s, n in zip(stores, ("a", "b"), strict=True)]
    querier = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
    try:
        stores[0].tenants.create("acme")
        stores[0].speakers.create("acme", "demo-a")
        artifact = b"a model both instances can read from the bucket" * 50
        stores[0].models.add(
            "acme", "demo-a", artifact=artifact, version_id="cd" * 32, report={}, job_id=None
        )
        for d in distributors:
            d.start()
        time.sleep(2 * LEASE_POLL_S)

        def replies() -> list[bytes]:
            key = model_key("acme", "demo-a", "current")
            return [r.ok.payload.to_bytes() for r in querier.get(key, timeout=5.0) if r.ok is not None]

        # Every queryable is asked (as decoders ask): one instance answers, once.
        assert [d.answering for d in distributors].count(True) == 1
        assert replies() == [artifact]
        leader = next(d for d in distributors if d.answering)
        other = next(d for d in distributors if not d.answering)
        leader.close()  # its instance is gone: its connection, and so its lease, with it
        assert wait_for(lambda: other.answering or None, timeout=5 * LEASE_POLL_S + 5, interval=0.2)
        assert wait_for(lambda: replies() == [artifact] or None, timeout=10, interval=0.5)
    finally:
        for d in distributors:
            d.close()
        querier.close()
        router.close()
        for s in stores:
            s.close()
