"""One model build of one job, wherever it runs: the service's own threads (:mod:`service.jobs`)
or a build worker on any host (:mod:`service.build_queue`).

:meth:`JobBuilder.build` reads nothing of the instance that took the upload: it marks the job
``running``, fetches the job's corpus blob from the store (the local blob directory or the
bucket) into a working directory of its own, unpacks it within the upload's bounds, starts
``python -m service.build_worker`` on it, with a memory limit the process sets on itself and a
time limit this thread enforces, relays the process's progress lines to the job row, stores the
artifact it wrote and removes the working directory. Cancelling (``should_stop``), the time
limit, or a deleted job or speaker kill the process (checked every 0.1 s); a build that reaches
a limit fails with a message naming it, and nothing is kept. A model the job stored already (a
worker killed between storing it and saying so, then retried) is not built again.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa

from encoder.corpus import CorpusError, unpack_corpus_archive
from service.build_result import BuildResult
from service.build_worker import memory_limit_message
from service.storage.blobs import BlobStoreUnavailableError
from service.store import NotFoundError, Store

__all__ = ["BuildLimits", "JobBuilder"]

log = logging.getLogger("facecodec.service.jobs")

T = TypeVar("T")

#: How long a build waits for a blob store that does not answer (an object store's outage)
#: before it fails, and how often it tries meanwhile, in seconds.
BLOB_STORE_PATIENCE_S = 120.0
BLOB_STORE_RETRY_S = 2.0


@dataclass(frozen=True, slots=True)
class BuildLimits:
    """The bounds of one build.

    Attributes
    ----------
    memory_mb
        Memory limit of the build process (its heap and anonymous mappings), MB; 0: none.
    time_limit_s
        Wall-clock limit of the build, seconds.
    max_archive_members, max_unpacked_bytes
        The corpus archive unpacked (the upload's bounds, checked again where it is built).
    """

    memory_mb: int = 2048
    time_limit_s: float = 120.0
    max_archive_members: int = 20_000
    max_unpacked_bytes: int = 2 << 30

    def __post_init__(self) -> None:
        if self.memory_mb < 0 or not self.time_limit_s > 0:
            raise ValueError("memory_mb must be >= 0 and time_limit_s positive")
        if self.max_archive_members < 1 or self.max_unpacked_bytes < 1:
            raise ValueError("max_archive_members and max_unpacked_bytes must be positive")


class JobBuilder:
    """Builds jobs of ``store`` in working directories under ``work_dir``.

    Parameters
    ----------
    store
        Where jobs, corpora and models live.
    limits
        The bounds of each build.
    work_dir
        Where a build's corpus is unpacked and its process writes (one folder a job, removed
        after the build).
    """

    def __init__(self, store: Store, *, limits: BuildLimits, work_dir: Path) -> None:
        self.store, self.limits, self.work_dir = store, limits, work_dir
        self._stage_logged: dict[str, str] = {}  # the stage last logged per running job
        self._lock = threading.Lock()

    def build(self, job_id: str, *, should_stop: Callable[[], bool]) -> str:
        """Build job ``job_id``; its final state here (``succeeded``, ``failed`` or
        ``cancelled``). ``should_stop`` is asked every 0.1 s while the build runs."""
        stop = threading.Event()

        def stopped() -> bool:
            if not stop.is_set() and should_stop():
                stop.set()
            return stop.is_set()

        work = self.work_dir / job_id
        try:
            return self._build(job_id, work, stopped, stop)
        finally:
            shutil.rmtree(work, ignore_errors=True)
            with self._lock:
                self._stage_logged.pop(job_id, None)

    def update(self, job_id: str, **changes: Any) -> bool:
        """Change the job's row, and log the change: its new state, stage or log line."""
        changed = self.store.jobs.update(job_id, **changes)
        said = changes.get("log_line") or changes.get("error")
        if changed and (said or "state" in changes):
            parts = [str(p) for p in (changes.get("state"), said) if p]
            log.info("build %s: %s", job_id, ": ".join(parts))
        return changed

    def say(self, job_id: str, line: str) -> None:
        """A line in the job's log, if the database takes it (a progress note is not worth
        waiting for)."""
        try:
            self.update(job_id, log_line=line)
        except sa.exc.OperationalError:
            log.info("build %s: %s (not in the job's log: the database does not answer)", job_id, line)

    def _patiently(self, job_id: str, what: str, action: Callable[[], T], stopped: Callable[[], bool]) -> T:
        """``action()``, tried again every :data:`BLOB_STORE_RETRY_S` while the blob store or
        the database does not answer, for up to :data:`BLOB_STORE_PATIENCE_S` (then its error)."""
        deadline = time.monotonic() + BLOB_STORE_PATIENCE_S
        said = False
        while True:
            try:
                return action()
            except (BlobStoreUnavailableError, sa.exc.OperationalError) as exc:
                if time.monotonic() > deadline or stopped():
                    raise
                if not said:
                    said = True
                    which = "blob store" if isinstance(exc, BlobStoreUnavailableError) else "database"
                    log.warning("build %s: %s: the %s does not answer: %s", job_id, what, which, exc)
                    self.say(
                        job_id,
                        f"{what}: the {which} does not answer; trying again for up to "
                        f"{BLOB_STORE_PATIENCE_S:g} s",
                    )
                time.sleep(BLOB_STORE_RETRY_S)

    def _record(self, job_id: str, stopped: Callable[[], bool], **changes: Any) -> bool:
        """A change of the job's state, waited for through an outage (:meth:`_patiently`)."""
        return self._patiently(
            job_id, "recording the outcome", lambda: self.update(job_id, **changes), stopped
        )

    def _build(self, job_id: str, work: Path, stopped: Callable[[], bool], stop: threading.Event) -> str:
        store = self.store
        if stopped() or not self._record(
            job_id, stopped, state="running", stage="reading corpus", percent=1.0
        ):
            return "cancelled"
        job = store.jobs.by_id(job_id)
        if job is None:
            return "cancelled"
        try:
            stored = [m for m in store.models.all(job.tenant, job.speaker) if m.job_id == job_id]
        except NotFoundError:
            return "cancelled"  # the speaker was deleted meanwhile
        if stored:  # built and stored by an attempt that did not live to say so
            return self._succeeded(job_id, stored[0].version_id, stored[0].size_bytes, None, stopped)
        self.say(job_id, "build started")
        failure = self._patiently(
            job_id, "reading the corpus", lambda: self._fetch_corpus(job.corpus_sha256, work), stopped
        )
        if failure is not None:
            self._record(job_id, stopped, state="failed", stage="failed", error=failure, log_line=failure)
            return "failed"
        if job.override_reason is not None:
            self.say(job_id, "the quality gate is overridden: its refusals are reported, not enforced")
        result = self._build_process(job_id, work, stopped, stop, override_reason=job.override_reason)
        if result is None:
            self.say(job_id, "build process stopped (cancelled)")
            return "cancelled"
        return self._keep(job_id, job.tenant, job.speaker, work, result, stopped)

    def _fetch_corpus(self, corpus_sha: str, work: Path) -> str | None:
        """The job's corpus blob unpacked at ``work/corpus``; ``None``, or why it cannot be."""
        work.mkdir(parents=True, exist_ok=True)
        archive = work / "corpus.archive"
        try:
            self.store.blobs.fetch_to(corpus_sha, archive)
        except FileNotFoundError:
            return "the corpus is no longer stored: upload it again"
        try:
            unpack_corpus_archive(
                archive,
                work / "corpus",
                max_members=self.limits.max_archive_members,
                max_bytes=self.limits.max_unpacked_bytes,
                label="stored corpus",
            )
        except CorpusError as exc:
            return str(exc)
        finally:
            archive.unlink(missing_ok=True)
        return None

    def _keep(
        self,
        job_id: str,
        tenant: str,
        speaker: str,
        work: Path,
        result: BuildResult,
        stopped: Callable[[], bool],
    ) -> str:
        """Record the build's outcome: the failure, or the artifact stored and the job done."""
        peak = "" if result.peak_rss_mb is None else f" (peak memory {result.peak_rss_mb} MB)"
        if not result.succeeded:
            error = result.error or "the build failed"
            self._record(
                job_id,
                stopped,
                state="failed",
                stage="quality check" if result.refused_by_the_gate else "failed",
                error=error,
                report=None if result.report is None else dict(result.report),
                log_line=f"{error}{peak}",
            )
            return "failed"
        assert result.version_id is not None and result.report is not None  # BuildResult checks
        if stopped():
            return "cancelled"
        try:
            self.update(job_id, stage="storing", percent=97.0, log_line=f"storing the artifact{peak}")
        except sa.exc.OperationalError:
            pass  # a progress note: storing waits for the database below
        artifact = (work / "out" / "model.fcmodel").read_bytes()
        version_id, report = result.version_id, dict(result.report)
        try:
            record = self._patiently(
                job_id,
                "storing the artifact",
                lambda: self.store.models.add(
                    tenant, speaker, artifact=artifact, version_id=version_id, report=report, job_id=job_id
                ),
                stopped,
            )
        except NotFoundError:
            return "cancelled"  # the speaker was deleted while it built
        return self._succeeded(job_id, record.version_id, record.size_bytes, report, stopped)

    def _succeeded(
        self,
        job_id: str,
        version_id: str,
        size_bytes: int,
        report: dict[str, Any] | None,
        stopped: Callable[[], bool],
    ) -> str:
        if not self._record(
            job_id,
            stopped,
            state="succeeded",
            stage="done",
            percent=100.0,
            report=report,
            version_id=version_id,
            log_line=f"model {version_id} stored ({size_bytes} bytes)",
        ):
            return "cancelled"
        return "succeeded"

    def _build_command(self, work: Path, *, override_reason: str | None) -> list[str]:
        """The build process's command line for the job in ``work``."""
        limits = self.limits
        command = [
            sys.executable,
            "-m",
            "service.build_worker",
            "--corpus",
            str(work / "corpus"),
            "--out",
            str(work / "out"),
            "--memory-mb",
            str(limits.memory_mb),
            # The kernel's backstop should this process die: twice the wall-clock limit of CPU.
            "--cpu-s",
            str(max(1, int(2 * limits.time_limit_s))),
            # The build ends when this process does, even by kill -9 (the kernel's parent-death
            # signal fires when the forking thread ends: this thread waits for the build).
            "--parent-pid",
            str(os.getpid()),
        ]
        if override_reason is not None:
            command += ["--override-reason", override_reason]
        return command

    def _build_process(
        self,
        job_id: str,
        work: Path,
        stopped: Callable[[], bool],
        stop: threading.Event,
        *,
        override_reason: str | None = None,
    ) -> BuildResult | None:
        """Run the build process: its ``result.json``, ``None`` when cancelled, or a failure
        saying which limit stopped it or how it died."""
        command = self._build_command(work, override_reason=override_reason)
        env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        with open(work / "build.log", "wb") as log_file:
            proc = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=log_file,
                env=env,
                start_new_session=True,
            )
        lines: queue.Queue[bytes] = queue.Queue()
        reader = threading.Thread(target=_read_lines, args=(proc, lines), daemon=True)
        reader.start()
        time_limit_s = self.limits.time_limit_s
        deadline = time.monotonic() + time_limit_s
        try:
            while proc.poll() is None:
                if stop.wait(0.1) or stopped():
                    proc.kill()
                    proc.wait()
                    return None
                if time.monotonic() > deadline:
                    proc.kill()
                    proc.wait()
                    return BuildResult.failure(
                        "limit",
                        f"the build reached its time limit of {time_limit_s:g} s "
                        "(a corpus this large or this odd cannot be built)",
                    )
                self._relay(job_id, lines, stop)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            reader.join(timeout=1.0)
            if proc.stdout is not None:
                proc.stdout.close()
        self._relay(job_id, lines, stop)
        return self._read_result(job_id, work, proc.returncode)

    def _read_result(self, job_id: str, work: Path, code: int | None) -> BuildResult:
        """The ended build process's ``result.json``, or why there is none."""
        memory_mb = self.limits.memory_mb
        result_path = work / "out" / "result.json"
        if not result_path.is_file():
            tail = (work / "build.log").read_bytes()[-2000:].decode("utf-8", "replace")
            log.warning("build %s: process ended with code %s without a result: %s", job_id, code, tail)
            if "MemoryError" in tail and memory_mb > 0:
                # So short of memory that even the report of it failed (a few MB of limit).
                return BuildResult.failure("memory", memory_limit_message(memory_mb))
            if code is not None and code < 0:
                return BuildResult.failure(
                    "limit", f"the build process was stopped by signal {-code} (out of memory?)"
                )
            return BuildResult.failure(
                "internal", f"internal error during the build (the build process ended with code {code})"
            )
        try:
            result = BuildResult.from_json(json.loads(result_path.read_text()))
        except ValueError:
            return BuildResult.failure("internal", "internal error during the build (unreadable result)")
        if result.kind == "internal":
            tail = (work / "build.log").read_bytes()[-4000:].decode("utf-8", "replace")
            if "MemoryError" in tail and memory_mb > 0:  # e.g. an import that ran out of memory
                return BuildResult.failure("memory", memory_limit_message(memory_mb))
            log.error("build %s crashed in the build process:\n%s", job_id, tail)
        return result

    def _relay(self, job_id: str, lines: queue.Queue[bytes], stop: threading.Event) -> None:
        """Copy the build process's progress lines to the job row (a job cancelled or deleted
        meanwhile stops the build)."""
        while True:
            try:
                line = lines.get_nowait()
            except queue.Empty:
                return
            try:
                step = json.loads(line)
                stage, fraction = str(step["stage"]), float(step["fraction"])
            except (ValueError, KeyError, TypeError):
                continue
            try:
                active = self.store.jobs.update(
                    job_id, stage=stage, percent=round(100 * fraction, 1), log_line=stage
                )
            except sa.exc.OperationalError:
                continue  # the database away: this step's progress is not shown, the build goes on
            if not active:
                stop.set()  # cancelled or deleted meanwhile
                continue
            with self._lock:
                first = stage != self._stage_logged.get(job_id)
                self._stage_logged[job_id] = stage
            if first:  # one log line a stage, not a step
                log.info("build %s: stage %s", job_id, stage)


def _read_lines(proc: subprocess.Popen[bytes], lines: queue.Queue[bytes], limit: int = 10_000) -> None:
    """Queue the process's stdout lines (at most ``limit``; the rest is read and dropped)."""
    assert proc.stdout is not None
    count = 0
    for line in proc.stdout:
        if count < limit:
            lines.put(line[:4096])
        count += 1
