"""Content-addressed blob store: corpora and artifacts under one data directory.

A blob is named by the sha256 of its bytes and lives at ``<root>/<aa>/<bb>/<sha256>``. Every
write is atomic: the bytes go to a temporary file in the same directory, are fsynced, renamed
into place and the directory is fsynced, so a crash never leaves a half-written blob visible.
Which blobs are still referenced is the database's business; :meth:`BlobStore.delete` removes
one for good (faces are biometric data: deleting a speaker must leave nothing behind).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

__all__ = [
    "BlobStore",
    "BlobStoreUnavailableError",
    "BlobTooLargeError",
    "CorruptBlobError",
    "is_digest",
    "spool",
]

CHUNK = 1 << 20


class BlobTooLargeError(ValueError):
    """A stream is longer than the limit it was written with."""


class CorruptBlobError(OSError):
    """A stored blob's bytes no longer hash to its name; it has been moved to quarantine."""


class BlobStoreUnavailableError(OSError):
    """The blob store does not answer (an object store's outage): nothing was changed; retry
    later."""


def is_digest(value: str) -> bool:
    """Whether ``value`` is a sha256 in lower-case hex (a blob's name)."""
    return len(value) == 64 and all(c in "0123456789abcdef" for c in value)


class BlobStore:
    """Blobs by sha256 under ``root`` (created if missing)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, digest: str) -> Path:
        """Where blob ``digest`` lives (whether or not it exists)."""
        if not is_digest(digest):
            raise ValueError(f"not a sha256 hex digest: {digest!r}")
        return self.root / digest[:2] / digest[2:4] / digest

    def put_bytes(self, data: bytes) -> str:
        """Store ``data``; returns its sha256 (storing the same bytes twice keeps one copy)."""
        return self.put_stream(iter([data]), max_bytes=len(data))

    def put_stream(self, chunks: Iterable[bytes] | BinaryIO, *, max_bytes: int) -> str:
        """Store a stream of chunks (or a binary file object) of at most ``max_bytes``.

        Raises
        ------
        BlobTooLargeError
            When the stream exceeds ``max_bytes``; nothing is stored.
        """
        fd, tmp_name = tempfile.mkstemp(prefix=".incoming-", dir=self.root)
        tmp = Path(tmp_name)
        try:
            name = spool(chunks, fd, max_bytes=max_bytes)
            target = self.path(name)
            target.parent.mkdir(parents=True, exist_ok=True)
            if target.exists():
                tmp.unlink()
            else:
                os.replace(tmp, target)
                _fsync_dir(target.parent)
            return name
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def writable(self) -> bool:
        """Whether the store's folder is there and writable (the health check)."""
        return self.root.is_dir() and os.access(self.root, os.W_OK)

    def exists(self, digest: str) -> bool:
        return self.path(digest).is_file()

    @property
    def quarantine(self) -> Path:
        """Where corrupt blobs go (beside the store, so that they are never listed or served)."""
        return self.root.parent / "quarantine"

    def read(self, digest: str) -> bytes:
        """The blob's bytes, verified against its name. ``FileNotFoundError`` when it is not
        stored; :class:`CorruptBlobError` when its bytes do not hash to ``digest`` (the file is
        then moved to :attr:`quarantine`, so that it is never served)."""
        path = self.path(digest)
        data = path.read_bytes()
        if hashlib.sha256(data).hexdigest() != digest:
            self.quarantine.mkdir(mode=0o700, exist_ok=True)
            target = self.quarantine / f"{digest}.{os.getpid()}.{len(data)}"
            os.replace(path, target)
            raise CorruptBlobError(
                f"blob {digest} is corrupt (its bytes hash elsewhere); quarantined as {target.name}"
            )
        return data

    def size(self, digest: str) -> int | None:
        """The stored blob's length in bytes (``None``: not stored)."""
        path = self.path(digest)
        return path.stat().st_size if path.is_file() else None

    def fetch_to(self, digest: str, target: Path) -> None:
        """Write the blob to ``target``, verified, whole or not at all (``FileNotFoundError``
        when it is not stored, :class:`CorruptBlobError` when its bytes hash elsewhere)."""
        data = self.read(digest)
        fd, tmp_name = tempfile.mkstemp(prefix=".fetching-", dir=target.parent)
        try:
            spool(iter([data]), fd, max_bytes=len(data))
            os.replace(tmp_name, target)
        finally:
            Path(tmp_name).unlink(missing_ok=True)

    def delete(self, digest: str) -> bool:
        """Remove a blob; returns whether it existed. Empty fan-out directories are removed too."""
        target = self.path(digest)
        try:
            target.unlink()
        except FileNotFoundError:
            return False
        _fsync_dir(target.parent)
        for directory in (target.parent, target.parent.parent):
            try:
                directory.rmdir()
            except OSError:
                break
        return True

    def digests(self, *, min_age_s: float = 0.0) -> Iterator[str]:
        """Every stored blob at least ``min_age_s`` old (for consistency checks and garbage
        collection)."""
        newest = time.time() - min_age_s
        for path in self.root.glob("??/??/*"):
            if path.is_file() and is_digest(path.name) and path.stat().st_mtime <= newest:
                yield path.name

    def remove_incomplete(self) -> int:
        """Delete temporary files left by a crash during a write; returns how many."""
        count = 0
        for path in self.root.glob(".incoming-*"):
            path.unlink(missing_ok=True)
            count += 1
        return count


def spool(chunks: Iterable[bytes] | BinaryIO, fd: int, *, max_bytes: int) -> str:
    """Write a stream of at most ``max_bytes`` to the open file ``fd`` (closed, fsynced);
    returns its sha256. :class:`BlobTooLargeError` beyond the limit."""
    digest = hashlib.sha256()
    size = 0
    with os.fdopen(fd, "wb") as handle:
        for chunk in _chunks(chunks):
            size += len(chunk)
            if size > max_bytes:
                raise BlobTooLargeError(f"stream exceeds the limit of {max_bytes} bytes")
            digest.update(chunk)
            handle.write(chunk)
        handle.flush()
        os.fsync(handle.fileno())
    return digest.hexdigest()


def _chunks(source: Iterable[bytes] | BinaryIO) -> Iterator[bytes]:
    if hasattr(source, "read"):
        reader = source
        while chunk := reader.read(CHUNK):
            yield chunk
    else:
        for chunk in source:
            if chunk:
                yield bytes(chunk)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
