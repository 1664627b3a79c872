"""Content-addressed blobs in an S3-compatible object store (the scaled deployment's blobs).

The same contract as :class:`service.storage.blobs.BlobStore`: a blob is named by the sha256 of
its bytes, at the key ``<prefix><aa>/<bb>/<sha256>`` of one bucket; a write is whole or absent
(an S3 PUT is visible only once complete; the bytes are first spooled to a local file and hashed,
so that a stream over its limit stores nothing); every read is checked against the name, and a
blob whose bytes hash elsewhere is moved under ``quarantine/`` and never served. The client is
boto3 (``pip install -e '.[s3]'``) with bounded retries and timeouts: no loop over the network
is unbounded.

Where the store is and its credentials come from an owner-only JSON file
(:func:`object_store_settings`)::

    {"endpoint": "https://s3.example:8333", "bucket": "facecodec", "region": "us-east-1",
     "access_key": "...", "secret_key": "...", "ca_bundle": "/etc/facecodec/ca.pem"}
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from service.storage.blobs import CHUNK, BlobStoreUnavailableError, CorruptBlobError, is_digest, spool

__all__ = ["ObjectBlobStore", "ObjectStoreSettings", "object_store_settings"]

#: Pages of 1000 keys a listing reads at most (a billion blobs): the loop is bounded.
MAX_LIST_PAGES = 1_000_000


@dataclass(frozen=True, slots=True)
class ObjectStoreSettings:
    """An S3-compatible bucket and how to reach it."""

    endpoint: str
    bucket: str
    access_key: str = field(repr=False)
    secret_key: str = field(repr=False)
    region: str = "us-east-1"
    #: A CA bundle to verify the endpoint's certificate with (``None``: the system's).
    ca_bundle: str | None = None
    connect_timeout_s: float = 5.0
    read_timeout_s: float = 60.0
    max_attempts: int = 3


def object_store_settings(path: Path) -> ObjectStoreSettings:
    """The settings in the owner-only JSON file ``path``.

    Raises
    ------
    ValueError
        The file is readable by others, is not a JSON object, or lacks a field (named).
    """
    if path.stat().st_mode & 0o077:
        raise ValueError(
            f"the object-store settings {path} hold a secret and are readable by others: chmod 600"
        )
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"the object-store settings {path} are not JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"the object-store settings {path} must be a JSON object")
    missing = [
        k for k in ("endpoint", "bucket", "access_key", "secret_key") if not isinstance(doc.get(k), str)
    ]
    if missing:
        raise ValueError(f"the object-store settings {path} lack {', '.join(missing)} (strings)")
    known = set(ObjectStoreSettings.__dataclass_fields__)
    unknown = sorted(set(doc) - known)
    if unknown:
        raise ValueError(f"the object-store settings {path} have unknown fields: {', '.join(unknown)}")
    return ObjectStoreSettings(**doc)


def _is_missing(exc: Exception) -> bool:
    response = getattr(exc, "response", None) or {}
    code = str(response.get("Error", {}).get("Code", ""))
    status = response.get("ResponseMetadata", {}).get("HTTPStatusCode")
    return code in ("404", "NoSuchKey", "NotFound") or status == 404


@contextlib.contextmanager
def _reaching(endpoint: str) -> Iterator[None]:
    """Failures to reach the store (no connection, a timeout, a 5xx answer after boto3's
    retries) as :class:`BlobStoreUnavailableError`; its other answers as they are."""
    from botocore.exceptions import BotoCoreError, ClientError

    try:
        yield
    except ClientError as exc:
        status = int(exc.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
        if status < 500:
            raise
        raise BlobStoreUnavailableError(f"the object store {endpoint} answers {status}: {exc}") from exc
    except BotoCoreError as exc:
        raise BlobStoreUnavailableError(f"the object store {endpoint} does not answer: {exc}") from exc


class _ReachingClient:
    """boto3's S3 client whose every call goes through :func:`_reaching`."""

    def __init__(self, client: Any, endpoint: str) -> None:
        self._client, self._endpoint = client, endpoint

    def __getattr__(self, name: str) -> Any:
        method = getattr(self._client, name)

        def call(*args: Any, **kwargs: Any) -> Any:
            with _reaching(self._endpoint):
                return method(*args, **kwargs)

        return call


class ObjectBlobStore:
    """Blobs by sha256 in ``settings.bucket`` under ``prefix``; ``spool_dir`` holds a write's
    bytes while they are hashed (created if missing).

    Parameters
    ----------
    settings
        Where the bucket is (:func:`object_store_settings`).
    spool_dir
        A local directory for writes in progress and :meth:`fetch_to`'s partial files.
    prefix
        The keys' prefix in the bucket.
    """

    def __init__(self, settings: ObjectStoreSettings, *, spool_dir: Path, prefix: str = "blobs/") -> None:
        import boto3
        from botocore.config import Config

        self.settings = settings
        self.prefix = prefix
        self.spool_dir = Path(spool_dir)
        self.spool_dir.mkdir(parents=True, exist_ok=True)
        client = boto3.session.Session().client(
            "s3",
            endpoint_url=settings.endpoint,
            region_name=settings.region,
            aws_access_key_id=settings.access_key,
            aws_secret_access_key=settings.secret_key,
            verify=settings.ca_bundle if settings.ca_bundle else True,
            config=Config(
                connect_timeout=settings.connect_timeout_s,
                read_timeout=settings.read_timeout_s,
                retries={"max_attempts": settings.max_attempts, "mode": "standard"},
                s3={"addressing_style": "path"},
                # S3-compatible servers differ in the checksums they accept: send the classic
                # Content-MD5-free PUT; every read is checked against the name anyway.
                request_checksum_calculation="when_required",
                response_checksum_validation="when_required",
            ),
        )
        self._client: Any = _ReachingClient(client, settings.endpoint)
        from botocore.exceptions import ClientError

        self._client_error = ClientError

    def key(self, digest: str) -> str:
        """The object key of blob ``digest``."""
        if not is_digest(digest):
            raise ValueError(f"not a sha256 hex digest: {digest!r}")
        return f"{self.prefix}{digest[:2]}/{digest[2:4]}/{digest}"

    def ensure_bucket(self) -> None:
        """Create the bucket if it does not exist (at set-up)."""
        try:
            self._client.head_bucket(Bucket=self.settings.bucket)
        except self._client_error as exc:
            if not _is_missing(exc):
                raise
            self._client.create_bucket(Bucket=self.settings.bucket)

    def put_bytes(self, data: bytes) -> str:
        """Store ``data``; returns its sha256 (storing the same bytes twice keeps one copy)."""
        return self.put_stream(iter([data]), max_bytes=len(data))

    def put_stream(self, chunks: Iterable[bytes] | BinaryIO, *, max_bytes: int) -> str:
        """Store a stream of at most ``max_bytes``; :class:`BlobTooLargeError` (nothing stored)
        beyond it."""
        fd, tmp_name = tempfile.mkstemp(prefix=".incoming-", dir=self.spool_dir)
        tmp = Path(tmp_name)
        try:
            name = spool(chunks, fd, max_bytes=max_bytes)
            if not self.exists(name):
                self._client.upload_file(str(tmp), self.settings.bucket, self.key(name))
            return name
        finally:
            tmp.unlink(missing_ok=True)

    def writable(self) -> bool:
        """Whether the bucket answers (the health check; the credentials allow writing)."""
        try:
            self._client.head_bucket(Bucket=self.settings.bucket)
        except Exception:  # any failure to reach it is the answer "no"
            return False
        return True

    def exists(self, digest: str) -> bool:
        return self.size(digest) is not None

    def size(self, digest: str) -> int | None:
        """The stored blob's length in bytes (``None``: not stored)."""
        try:
            head = self._client.head_object(Bucket=self.settings.bucket, Key=self.key(digest))
        except self._client_error as exc:
            if _is_missing(exc):
                return None
            raise
        return int(head["ContentLength"])

    def read(self, digest: str) -> bytes:
        """The blob's bytes, verified against its name. ``FileNotFoundError`` when it is not
        stored; :class:`CorruptBlobError` when its bytes hash elsewhere (it is then moved under
        ``quarantine/``)."""
        with self._body(digest) as body, _reaching(self.settings.endpoint):
            data = body.read()
        if hashlib.sha256(data).hexdigest() != digest:
            self._quarantine(digest, len(data))
        return bytes(data)

    def _body(self, digest: str) -> Any:
        """The blob's streaming body; ``FileNotFoundError`` when it is not stored."""
        try:
            return self._client.get_object(Bucket=self.settings.bucket, Key=self.key(digest))["Body"]
        except self._client_error as exc:
            if _is_missing(exc):
                raise FileNotFoundError(f"blob {digest} is not stored") from None
            raise

    def fetch_to(self, digest: str, target: Path) -> None:
        """Write the blob to ``target`` (a build's local corpus), verified, whole or not at all."""
        fd, tmp_name = tempfile.mkstemp(prefix=".fetching-", dir=target.parent)
        tmp = Path(tmp_name)
        try:
            hasher, size = hashlib.sha256(), 0
            reaching = _reaching(self.settings.endpoint)
            with self._body(digest) as body, os.fdopen(fd, "wb") as handle, reaching:
                while chunk := body.read(CHUNK):
                    hasher.update(chunk)
                    size += len(chunk)
                    handle.write(chunk)
                handle.flush()
                os.fsync(handle.fileno())
            if hasher.hexdigest() != digest:
                self._quarantine(digest, size)
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)

    def _quarantine(self, digest: str, size: int) -> None:
        name = f"quarantine/{digest}.{os.getpid()}.{size}"
        bucket = self.settings.bucket
        self._client.copy_object(
            Bucket=bucket, Key=name, CopySource={"Bucket": bucket, "Key": self.key(digest)}
        )
        self._client.delete_object(Bucket=bucket, Key=self.key(digest))
        raise CorruptBlobError(f"blob {digest} is corrupt (its bytes hash elsewhere); quarantined as {name}")

    def delete(self, digest: str) -> bool:
        """Remove a blob; returns whether it existed."""
        if not self.exists(digest):
            return False
        self._client.delete_object(Bucket=self.settings.bucket, Key=self.key(digest))
        return True

    def digests(self, *, min_age_s: float = 0.0) -> Iterator[str]:
        """Every stored blob at least ``min_age_s`` old (for consistency checks and garbage
        collection: another instance's blob whose row is still to come is younger)."""
        newest = datetime.datetime.now(datetime.UTC) - datetime.timedelta(seconds=min_age_s)
        pages = self._client.get_paginator("list_objects_v2").paginate(
            Bucket=self.settings.bucket,
            Prefix=self.prefix,
            PaginationConfig={"MaxItems": 1000 * MAX_LIST_PAGES},
        )
        with _reaching(self.settings.endpoint):
            listed = [item for page in pages for item in page.get("Contents", [])]
        for item in listed:  # at most MAX_LIST_PAGES pages of 1000
            name = str(item["Key"]).rsplit("/", 1)[-1]
            if is_digest(name) and item["Key"] == self.key(name) and item["LastModified"] <= newest:
                yield name

    def remove_incomplete(self, *, min_age_s: float = 3600.0) -> int:
        """Delete this instance's local spool files and abort the multipart uploads under the
        prefix begun at least ``min_age_s`` ago (a crash's; younger ones may be another
        instance's, in flight); returns how many."""
        count = 0
        for path in self.spool_dir.glob(".incoming-*"):
            path.unlink(missing_ok=True)
            count += 1
        oldest = datetime.datetime.now(datetime.UTC) - datetime.timedelta(seconds=min_age_s)
        listing = self._client.list_multipart_uploads(Bucket=self.settings.bucket, Prefix=self.prefix)
        for upload in listing.get("Uploads", []):
            if upload["Initiated"] > oldest:
                continue
            self._client.abort_multipart_upload(
                Bucket=self.settings.bucket, Key=upload["Key"], UploadId=upload["UploadId"]
            )
            count += 1
        return count
