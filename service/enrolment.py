"""Accepting an enrolment: the upload, its checks and its build job, without HTTP.

:func:`reserve_upload` reserves the upload's share of the tenant's quota in the database
(:mod:`service.stores.uploads`: counted while the upload is in progress, across service
instances); :func:`receive_upload` streams the archive to disk within its size and time limits,
growing that reservation as bytes arrive; :func:`accept_upload` unpacks and validates it, keeps
the archive as a blob and queues its build (the job's row replaces the reservation), all or
nothing; :func:`override_refusal` queues a new build of a
corpus the quality gate refused. They raise the domain errors below (and the store's
:class:`~service.records.NotFoundError`, the runner's :class:`~service.jobs.QueueFullError`);
the routes map them to HTTP answers (:func:`service.routes.common.http_error`).
"""

from __future__ import annotations

import asyncio
import shutil
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

from encoder.corpus import CorpusError, unpack_corpus_archive
from service.jobs import Builds
from service.records import AuditNote, ConflictError, JobRecord, QuotaExceededError, TooManyUploadsError
from service.store import Store

__all__ = [
    "CorpusGoneError",
    "CorpusRejectedError",
    "EnrolmentError",
    "MalformedLengthError",
    "Reservation",
    "QuotaExceededError",
    "UploadEmptyError",
    "UploadLimits",
    "TooManyUploadsError",
    "UploadTimeoutError",
    "UploadTooLargeError",
    "accept_upload",
    "check_declared_length",
    "override_refusal",
    "receive_upload",
    "reserve_upload",
]

#: How much more of the quota an upload of undeclared length reserves each time it outgrows its
#: reservation (one database transaction per step).
RESERVATION_STEP_BYTES = 4 << 20
#: A reservation outlives the upload's time limit by this much (then it counts for nothing).
RESERVATION_SLACK_S = 60.0


class EnrolmentError(Exception):
    """An enrolment refused; the message says why, for the client."""


class UploadTooLargeError(EnrolmentError):
    """The upload is larger than the service accepts."""


class MalformedLengthError(EnrolmentError):
    """The declared length is not a number."""


class UploadEmptyError(EnrolmentError):
    """Nothing was uploaded."""


class CorpusRejectedError(EnrolmentError):
    """The archive does not unpack to a valid corpus (the reader's message)."""


class UploadTimeoutError(EnrolmentError):
    """The body stalled, or took longer than the upload's time limit."""


class CorpusGoneError(EnrolmentError):
    """The corpus a job was built from is no longer stored."""


@dataclass(frozen=True, slots=True)
class UploadLimits:
    """The bounds of one enrolment upload.

    Attributes
    ----------
    max_upload_bytes
        The archive as sent.
    max_archive_members, max_unpacked_bytes
        The archive unpacked (:func:`encoder.corpus.unpack_corpus_archive`).
    tenant_quota_bytes
        Everything the tenant keeps, this corpus and its uploads in progress included.
    max_uploads_in_progress
        Uploads of one tenant at once (across service instances on one database).
    idle_timeout_s, time_limit_s
        The longest pause in the body, and the longest an upload may take, in seconds.
    """

    max_upload_bytes: int
    max_archive_members: int
    max_unpacked_bytes: int
    tenant_quota_bytes: int
    max_uploads_in_progress: int = 2
    idle_timeout_s: float = 30.0
    time_limit_s: float = 900.0


def check_declared_length(value: str | None, *, limit: int) -> None:
    """Refuse a declared length (``Content-Length``) that is not a number or beyond ``limit``."""
    if value is None:
        return
    if not value.isdigit():
        raise MalformedLengthError(f"Content-Length {value!r} is not a number")
    if int(value) > limit:
        raise UploadTooLargeError(f"the upload is {int(value)} bytes; the limit is {limit} bytes")


@dataclass(frozen=True, slots=True)
class Reservation:
    """An upload's hold on its tenant's quota: the row ``id`` of ``uploads``, ``nbytes`` held."""

    id: str
    nbytes: int


def reserve_upload(
    store: Store, *, tenant: str, speaker: str, declared_bytes: int | None, limits: UploadLimits
) -> Reservation:
    """Reserve the quota of a new upload (``declared_bytes``, or one step when the length is not
    declared), for :func:`receive_upload` and :func:`accept_upload`.

    Raises
    ------
    QuotaExceededError
        The tenant's stored bytes and uploads in progress leave no room for it.
    TooManyUploadsError
        The tenant has ``limits.max_uploads_in_progress`` uploads in progress.
    """
    nbytes = min(
        RESERVATION_STEP_BYTES if declared_bytes is None else declared_bytes, limits.max_upload_bytes
    )
    upload_id = store.uploads.reserve(
        tenant,
        speaker,
        nbytes,
        quota_bytes=limits.tenant_quota_bytes,
        max_in_progress=limits.max_uploads_in_progress,
        lifetime_s=limits.time_limit_s + RESERVATION_SLACK_S,
    )
    return Reservation(upload_id, nbytes)


async def receive_upload(
    chunks: AsyncIterator[bytes],
    path: Path,
    *,
    limits: UploadLimits,
    reserved_bytes: int | None = None,
    grow: Callable[[int], Awaitable[None]] | None = None,
) -> int:
    """Write ``chunks`` to ``path``; its size in bytes.

    ``reserved_bytes`` of the quota are held for it; past them ``grow(n)`` is awaited to hold
    ``n`` in all (it raises :class:`QuotaExceededError` when the quota has no room), one
    :data:`RESERVATION_STEP_BYTES` at a time.

    Raises
    ------
    UploadTooLargeError
        Beyond ``limits.max_upload_bytes`` (the caller removes the partial file).
    UploadTimeoutError
        No bytes for ``limits.idle_timeout_s``, or the whole upload longer than ``limits.time_limit_s``.
    UploadEmptyError
        Nothing was sent.
    """
    max_bytes = limits.max_upload_bytes
    loop = asyncio.get_running_loop()
    deadline = loop.time() + limits.time_limit_s
    reserved = max_bytes if reserved_bytes is None or grow is None else reserved_bytes
    stream = aiter(chunks)
    size = 0
    with open(path, "wb") as out:
        while True:
            remaining = deadline - loop.time()
            try:
                if remaining <= 0:
                    raise TimeoutError
                chunk = await asyncio.wait_for(anext(stream), timeout=min(limits.idle_timeout_s, remaining))
            except StopAsyncIteration:
                break
            except TimeoutError:
                raise UploadTimeoutError(
                    f"the upload stalled or took too long ({size} bytes received; the body may pause "
                    f"at most {limits.idle_timeout_s:g} s and take at most {limits.time_limit_s:g} s)"
                ) from None
            size += len(chunk)
            if size > max_bytes:
                raise UploadTooLargeError(f"the upload exceeds the limit of {max_bytes} bytes")
            if size > reserved and grow is not None:
                reserved = min(max(size, reserved + RESERVATION_STEP_BYTES), max_bytes)
                await grow(reserved)
            out.write(chunk)
    if size == 0:
        raise UploadEmptyError("the upload is empty: send the corpus archive")
    return size


def _unpack(archive: Path, target: Path, limits: UploadLimits, *, label: str) -> None:
    unpack_corpus_archive(
        archive,
        target,
        max_members=limits.max_archive_members,
        max_bytes=limits.max_unpacked_bytes,
        label=label,
    )


def accept_upload(
    store: Store,
    runner: Builds,
    *,
    tenant: str,
    speaker: str,
    archive: Path,
    upload_dir: Path,
    limits: UploadLimits,
    upload_id: str,
    note: AuditNote | None = None,
) -> JobRecord:
    """Unpack and validate ``archive`` (into ``upload_dir/corpus``, removed again), then keep it:
    blob, job row (which replaces the quota reservation ``upload_id``: the bytes were counted
    against the quota while they arrived), queue; the build fetches the blob wherever it runs.
    On any failure nothing is kept (the caller releases the reservation).

    Raises
    ------
    CorpusRejectedError
        The archive is not a valid corpus.
    NotFoundError
        The speaker was deleted meanwhile.
    QueueFullError
        The build queue is full.
    """
    try:
        _unpack(archive, upload_dir / "corpus", limits, label="corpus upload")
    except CorpusError as exc:
        raise CorpusRejectedError(str(exc)) from None
    finally:
        shutil.rmtree(upload_dir / "corpus", ignore_errors=True)
    size = archive.stat().st_size
    with open(archive, "rb") as handle:
        corpus_sha = store.blobs.put_stream(handle, max_bytes=size)
    job: JobRecord | None = None
    try:
        accepted = f"corpus {corpus_sha} accepted ({size} bytes); queued"
        with store.db.blob_lock:
            # Stored outside the lock (it may take a while), so a clean-up may have removed
            # it meanwhile as unreferenced: stored again then, before the row refers to it.
            if not store.blobs.exists(corpus_sha):
                with open(archive, "rb") as handle:
                    store.blobs.put_stream(handle, max_bytes=size)
            job = store.jobs.create(
                tenant,
                speaker,
                corpus_sha,
                corpus_bytes=size,
                log_line=accepted,
                upload_id=upload_id,
                note=note,
            )
        runner.submit(job.id)  # the job's first log line is written already
        return store.jobs.get(tenant, job.id)
    except BaseException:
        if job is not None:
            store.jobs.delete(job.id)
        store.discard_blob(corpus_sha)
        raise


def override_refusal(store: Store, runner: Builds, *, tenant: str, job_id: str, reason: str) -> JobRecord:
    """Queue a new build of the corpus the quality gate refused in job ``job_id``, whose build
    reports the gate's checks without enforcing them; ``reason`` is kept with the job.

    Raises
    ------
    NotFoundError
        No such job of this tenant.
    ConflictError
        The job was not refused by the quality gate.
    CorpusGoneError
        Its corpus is no longer stored.
    QueueFullError
        The build queue is full.
    """
    refused = store.jobs.get(tenant, job_id)
    if refused.state != "failed" or refused.stage != "quality check":
        raise ConflictError(
            f"job {job_id} was not refused by the quality gate (it is {refused.state} at {refused.stage!r}); "
            "only a quality-gate refusal can be overridden"
        )
    if not store.blobs.exists(refused.corpus_sha256):
        raise CorpusGoneError(f"the corpus of job {job_id} is no longer stored: upload it again")
    reason = " ".join(reason.split())
    job = store.jobs.create(
        tenant,
        refused.speaker,
        refused.corpus_sha256,
        corpus_bytes=refused.corpus_bytes,
        log_line=f"quality gate overridden by the administrator (job {job_id} was refused): {reason}",
        override_reason=reason,
        overrides_job=job_id,
        note=AuditNote("admin", "quality gate overridden", f"over job {job_id}: {reason}"),
    )
    try:
        runner.submit(job.id)
    except BaseException:
        store.jobs.delete(job.id)
        raise
    return store.jobs.get(tenant, job.id)
