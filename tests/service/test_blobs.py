import hashlib
import io

import pytest

from service.storage.blobs import BlobStore, BlobTooLargeError


def test_put_read_and_deduplicate(tmp_path):
    store = BlobStore(tmp_path / "blobs")
    digest = store.put_bytes(b"face model")
    assert digest == hashlib.sha256(b"face model").hexdigest()
    assert store.read(digest) == b"face model"
    assert store.put_bytes(b"face model") == digest
    assert list(store.digests()) == [digest]
    assert store.path(digest) == tmp_path / "blobs" / digest[:2] / digest[2:4] / digest


def test_streams_are_size_limited_and_leave_nothing_when_refused(tmp_path):
    store = BlobStore(tmp_path)
    with pytest.raises(BlobTooLargeError, match="exceeds the limit of 10 bytes"):
        store.put_stream([b"12345", b"67890", b"x"], max_bytes=10)
    assert list(tmp_path.rglob("*")) == []
    digest = store.put_stream(io.BytesIO(b"a" * 3_000_000), max_bytes=3_000_000)
    assert len(store.read(digest)) == 3_000_000


def test_delete_removes_the_file_and_empty_directories(tmp_path):
    store = BlobStore(tmp_path)
    digest = store.put_bytes(b"corpus")
    assert store.delete(digest) and not store.exists(digest)
    assert not store.delete(digest)
    assert list(tmp_path.rglob("*")) == []


def test_incomplete_writes_are_cleaned_and_bad_digests_refused(tmp_path):
    store = BlobStore(tmp_path)
    (tmp_path / ".incoming-abc").write_bytes(b"half")
    assert store.remove_incomplete() == 1
    with pytest.raises(ValueError, match="not a sha256 hex digest"):
        store.path("../../etc/passwd")
    with pytest.raises(FileNotFoundError):
        store.read("0" * 64)


def test_the_database_and_the_blobs_are_owner_only(tmp_path):
    import stat

    from service.store import Store

    store = Store(tmp_path / "data")
    digest = store.blobs.put_bytes(b"x" * 100)
    assert stat.S_IMODE(store.db.database_path.stat().st_mode) == 0o600
    blob = next(p for p in (tmp_path / "data" / "blobs").rglob("*") if p.is_file() and digest in p.name)
    assert stat.S_IMODE(blob.stat().st_mode) == 0o600
