"""Accepting an enrolment: the upload, its checks and its build job, without HTTP.

:func:`receive_upload` streams a corpus archive to disk within its size limit;
:func:`accept_upload` unpacks and validates it, checks the tenant's quota, keeps the archive as a
blob and queues its build, all or nothing; :func:`override_refusal` queues a new build of a
corpus the quality gate refused. They raise the domain errors below (and the store's
:class:`~service.records.NotFoundError`, the runner's :class:`~service.jobs.QueueFullError`);
the routes map them to HTTP answers (:func:`service.routes.common.http_error`).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

from encoder.corpus import CorpusError, unpack_corpus_archive
from service.jobs import BuildRunner
from service.records import ConflictError, JobRecord
from service.store import Store

__all__ = [
    "CorpusGoneError",
    "CorpusRejectedError",
    "EnrolmentError",
    "MalformedLengthError",
    "QuotaExceededError",
    "UploadEmptyError",
    "UploadLimits",
    "UploadTooLargeError",
    "accept_upload",
    "check_declared_length",
    "override_refusal",
    "receive_upload",
]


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


class QuotaExceededError(EnrolmentError):
    """Keeping the corpus would exceed the tenant's storage quota."""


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
        Everything the tenant keeps, this corpus included.
    """

    max_upload_bytes: int
    max_archive_members: int
    max_unpacked_bytes: int
    tenant_quota_bytes: int


def check_declared_length(value: str | None, *, limit: int) -> None:
    """Refuse a declared length (``Content-Length``) that is not a number or beyond ``limit``."""
    if value is None:
        return
    if not value.isdigit():
        raise MalformedLengthError(f"Content-Length {value!r} is not a number")
    if int(value) > limit:
        raise UploadTooLargeError(f"the upload is {int(value)} bytes; the limit is {limit} bytes")


async def receive_upload(chunks: AsyncIterator[bytes], path: Path, *, max_bytes: int) -> int:
    """Write ``chunks`` to ``path``; its size in bytes.

    Raises
    ------
    UploadTooLargeError
        Beyond ``max_bytes`` (the caller removes the partial file).
    UploadEmptyError
        Nothing was sent.
    """
    size = 0
    with open(path, "wb") as out:
        async for chunk in chunks:
            size += len(chunk)
            if size > max_bytes:
                raise UploadTooLargeError(f"the upload exceeds the limit of {max_bytes} bytes")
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
    runner: BuildRunner,
    *,
    tenant: str,
    speaker: str,
    archive: Path,
    upload_dir: Path,
    limits: UploadLimits,
) -> JobRecord:
    """Unpack and validate ``archive`` (into ``upload_dir/corpus``), then keep it: blob, job row,
    working directory, queue. On any failure nothing is kept.

    Raises
    ------
    CorpusRejectedError
        The archive is not a valid corpus.
    QuotaExceededError
        The tenant's quota would be exceeded.
    NotFoundError
        The speaker was deleted meanwhile.
    QueueFullError
        The build queue is full.
    """
    try:
        _unpack(archive, upload_dir / "corpus", limits, label="corpus upload")
    except CorpusError as exc:
        raise CorpusRejectedError(str(exc)) from None
    size = archive.stat().st_size
    stored = store.tenant_bytes(tenant)
    quota = limits.tenant_quota_bytes
    if stored + size > quota:
        raise QuotaExceededError(
            f"the tenant's storage quota of {quota >> 20} MB would be exceeded ({stored / 2**20:.1f} MB "
            f"stored, this corpus {size / 2**20:.1f} MB): delete speakers or models first"
        )
    with open(archive, "rb") as handle:
        corpus_sha = store.blobs.put_stream(handle, max_bytes=size)
    job: JobRecord | None = None
    try:
        accepted = f"corpus {corpus_sha} accepted ({size} bytes); queued"
        job = store.jobs.create(tenant, speaker, corpus_sha, log_line=accepted)
        job_dir = store.work_dir / job.id
        job_dir.mkdir()
        os.replace(upload_dir / "corpus", job_dir / "corpus")
        runner.submit(job.id)  # the job's first log line is written already
        return store.jobs.get(tenant, job.id)
    except BaseException:
        if job is not None:
            store.jobs.delete(job.id)
            shutil.rmtree(store.work_dir / job.id, ignore_errors=True)
        store.discard_blob(corpus_sha)
        raise


def override_refusal(
    store: Store, runner: BuildRunner, *, tenant: str, job_id: str, reason: str, limits: UploadLimits
) -> JobRecord:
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
    archive = store.blobs.path(refused.corpus_sha256)
    if not archive.is_file():
        raise CorpusGoneError(f"the corpus of job {job_id} is no longer stored: upload it again")
    reason = " ".join(reason.split())
    job = store.jobs.create(
        tenant,
        refused.speaker,
        refused.corpus_sha256,
        log_line=f"quality gate overridden by the administrator (job {job_id} was refused): {reason}",
        override_reason=reason,
        overrides_job=job_id,
    )
    job_dir = store.work_dir / job.id
    try:
        job_dir.mkdir()
        _unpack(archive, job_dir / "corpus", limits, label="stored corpus")
        runner.submit(job.id)
    except BaseException:
        store.jobs.delete(job.id)
        shutil.rmtree(job_dir, ignore_errors=True)
        raise
    return store.jobs.get(tenant, job.id)
