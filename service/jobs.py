"""Model builds outside the request: a bounded queue and a few worker threads.

An enrolment request validates and stores the corpus, creates a ``queued`` job and hands its id
to :meth:`BuildRunner.submit`; a worker unpacks nothing (the request already did), reads the
corpus from the job's working directory, runs :func:`~service.modelling.speaker.build_speaker_model`
with progress written to the job row, stores the artifact and removes the working directory.
A full queue refuses at once (:class:`QueueFullError`), never blocks the request. Cancelling sets
a flag the build polls between steps; a cancelled, failed or succeeded job is final. Jobs left
active by a crash are marked failed at the next start (:meth:`Store.fail_interrupted_jobs`).
"""

from __future__ import annotations

import logging
import queue
import shutil
import threading
import time
from collections.abc import Callable

from encoder.corpus import CorpusError, load_image, read_corpus
from proto.artifact import artifact_to_bytes
from service.modelling.speaker import BuildCancelledError, BuildQualityError, build_speaker_model
from service.store import NotFoundError, Store

__all__ = ["BuildRunner", "QueueFullError"]

log = logging.getLogger("facecodec.service.jobs")


class QueueFullError(RuntimeError):
    """The build queue is at capacity; retry later."""


class BuildRunner:
    """Worker threads running model builds from a bounded queue.

    Parameters
    ----------
    store
        Where jobs, corpora and models live.
    workers
        Concurrent builds.
    queue_size
        Jobs that may wait beyond the running ones.
    on_finished
        Called with ``(job_id, state, seconds)`` after each build (metrics).
    """

    def __init__(
        self,
        store: Store,
        *,
        workers: int = 2,
        queue_size: int = 8,
        on_finished: Callable[[str, str, float], None] | None = None,
    ) -> None:
        if workers < 1 or queue_size < 1:
            raise ValueError("workers and queue_size must be at least 1")
        self.store = store
        self._queue: queue.Queue[str | None] = queue.Queue(maxsize=queue_size)
        self._cancel: dict[str, threading.Event] = {}
        self._lock = threading.Lock()
        self._on_finished = on_finished
        self._threads = [
            threading.Thread(target=self._work, name=f"build-worker-{i}", daemon=True) for i in range(workers)
        ]
        for thread in self._threads:
            thread.start()

    def submit(self, job_id: str) -> None:
        """Queue a job whose corpus is unpacked at ``store.work_dir / job_id / "corpus"``."""
        with self._lock:
            self._cancel[job_id] = threading.Event()
        try:
            self._queue.put_nowait(job_id)
        except queue.Full:
            with self._lock:
                self._cancel.pop(job_id, None)
            raise QueueFullError("the build queue is full; retry later") from None

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    def cancel(self, job_id: str) -> bool:
        """Ask a job to stop; returns whether it was still active here. The job row becomes
        ``cancelled`` at once (a running build stops at its next step)."""
        with self._lock:
            event = self._cancel.get(job_id)
        if event is not None:
            event.set()
        changed = self.store.update_job(
            job_id, state="cancelled", stage="cancelled", log_line="cancelled by request"
        )
        return changed or event is not None

    def close(self, timeout: float = 10.0) -> None:
        """Cancel everything and stop the workers (waits up to ``timeout`` in total)."""
        with self._lock:
            for event in self._cancel.values():
                event.set()
        for _ in self._threads:
            try:
                self._queue.put(None, timeout=1.0)
            except queue.Full:
                # Drain queued jobs: they will be marked failed at the next start.
                try:
                    self._queue.get_nowait()
                    self._queue.put_nowait(None)
                except (queue.Empty, queue.Full):
                    pass
        deadline = time.monotonic() + timeout
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))

    # -- worker --------------------------------------------------------------------------------
    def _work(self) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None:
                return
            started = time.monotonic()
            state = "failed"
            try:
                state = self._run(job_id)
            except Exception:  # a worker must survive any build; the job records why it failed
                log.exception("build %s crashed", job_id)
                self.store.update_job(
                    job_id,
                    state="failed",
                    stage="failed",
                    error="internal error during the build (see the service log)",
                    log_line="internal error",
                )
            finally:
                with self._lock:
                    self._cancel.pop(job_id, None)
                shutil.rmtree(self.store.work_dir / job_id, ignore_errors=True)
                if self._on_finished is not None:
                    self._on_finished(job_id, state, time.monotonic() - started)

    def _run(self, job_id: str) -> str:
        with self._lock:
            event = self._cancel.get(job_id) or threading.Event()
        store = self.store
        if event.is_set() or not store.update_job(
            job_id, state="running", stage="reading corpus", percent=1.0
        ):
            return "cancelled"
        job = store.job_by_id(job_id)
        if job is None:
            return "cancelled"
        store.update_job(job_id, log_line="build started")
        try:
            corpus = read_corpus(store.work_dir / job_id / "corpus")
            images = [load_image(path) for path in corpus.visemes.image_paths]
        except CorpusError as exc:
            store.update_job(
                job_id, state="failed", stage="failed", error=str(exc), log_line=f"corpus: {exc}"
            )
            return "failed"

        def progress(stage: str, fraction: float) -> None:
            if not store.update_job(job_id, stage=stage, percent=round(100 * fraction, 1), log_line=stage):
                event.set()  # cancelled or deleted meanwhile

        try:
            model, report = build_speaker_model(corpus, images, progress=progress, cancelled=event.is_set)
        except BuildCancelledError:
            return "cancelled"
        except BuildQualityError as exc:
            store.update_job(
                job_id,
                state="failed",
                stage="quality check",
                error=f"quality check failed: {exc}",
                report=exc.report.to_dict(),
                log_line=f"quality check failed: {exc}",
            )
            return "failed"
        if event.is_set():
            return "cancelled"
        store.update_job(job_id, stage="storing", percent=97.0, log_line="storing the artifact")
        try:
            record = store.add_model(
                job.tenant,
                job.speaker,
                artifact=artifact_to_bytes(model),
                version_id=model.version_id,
                report=report.to_dict(),
                job_id=job_id,
            )
        except NotFoundError:
            return "cancelled"  # the speaker was deleted while it built
        if not store.update_job(
            job_id,
            state="succeeded",
            stage="done",
            percent=100.0,
            report=report.to_dict(),
            version_id=record.version_id,
            log_line=f"model {record.version_id} stored ({record.size_bytes} bytes)",
        ):
            return "cancelled"
        return "succeeded"
