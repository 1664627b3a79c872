"""Model builds outside the request: where a job waits and which process builds it.

Two runners meet one interface (:class:`Builds`): :class:`BuildRunner`, the embedded default, a
bounded queue in this process and a few worker threads, each running one build at a time
(:class:`service.builds.JobBuilder`); and :class:`service.build_queue.QueuedBuilds`, a task
queue on PostgreSQL whose build workers run on any host (``facecodec-service worker``). An
enrolment request validates and stores the corpus, creates a ``queued`` job and hands its id to
``submit``; a full local queue refuses at once (:class:`QueueFullError`), never blocks the
request. Cancelling marks the job row ``cancelled`` at once and stops a running build. A
cancelled, failed or succeeded job is final. With the local runner, jobs left active by a crash
are marked failed at the next start (:meth:`service.stores.jobs.JobStore.fail_interrupted`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Protocol

from service.builds import BuildLimits, JobBuilder
from service.store import Store

__all__ = ["BuildRunner", "Builds", "QueueFullError"]

log = logging.getLogger("facecodec.service.jobs")


class Builds(Protocol):
    """Where the service's jobs are built (the routes see only this)."""

    def submit(self, job_id: str) -> None:
        """Queue the build of a ``queued`` job whose corpus is stored (:class:`QueueFullError`)."""

    def cancel(self, job_id: str) -> bool:
        """Mark the job ``cancelled`` and stop its build; whether it was still active."""

    @property
    def queued(self) -> int:
        """Jobs waiting for a worker."""

    def health_problem(self) -> str | None:
        """What is wrong with the build workers, for ``/healthz``; ``None``: nothing."""

    @property
    def alive_workers(self) -> int:
        """Build workers alive."""

    def close(self, timeout: float = 10.0) -> None:
        """Stop (the local runner cancels its builds; a task queue leaves them to its workers)."""


class QueueFullError(RuntimeError):
    """The build queue is at capacity; retry later."""


class BuildRunner:
    """Worker threads in this process running model builds from a bounded queue.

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
    limits
        The bounds of each build.
    """

    def __init__(
        self,
        store: Store,
        *,
        workers: int = 2,
        queue_size: int = 8,
        on_finished: Callable[[str, str, float], None] | None = None,
        limits: BuildLimits | None = None,
    ) -> None:
        if workers < 1 or queue_size < 1:
            raise ValueError("workers and queue_size must be at least 1")
        self.store = store
        self.builder = JobBuilder(store, limits=limits or BuildLimits(), work_dir=store.work_dir)
        self.workers = workers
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
        """Queue the build of a ``queued`` job whose corpus is stored."""
        with self._lock:
            self._cancel[job_id] = threading.Event()
        try:
            self._queue.put_nowait(job_id)
        except queue.Full:
            with self._lock:
                self._cancel.pop(job_id, None)
            raise QueueFullError("the build queue is full; retry later") from None
        log.info("build %s: queued (%d waiting)", job_id, self._queue.qsize())

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    @property
    def alive_workers(self) -> int:
        return sum(thread.is_alive() for thread in self._threads)

    def health_problem(self) -> str | None:
        dead = self.workers - self.alive_workers
        return f"{dead} of {self.workers} build workers are dead" if dead else None

    def cancel(self, job_id: str) -> bool:
        """Ask a job to stop; returns whether it was still active here. The job row becomes
        ``cancelled`` at once (a running build stops within 0.1 s)."""
        with self._lock:
            event = self._cancel.get(job_id)
        if event is not None:
            event.set()
        changed = self.builder.update(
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
            with self._lock:
                event = self._cancel.get(job_id) or threading.Event()
            started = time.monotonic()
            state = "failed"
            try:
                state = self.builder.build(job_id, should_stop=event.is_set)
            except Exception:  # a worker must survive any build; the job records why it failed
                log.exception("build %s crashed", job_id)
                self.builder.update(
                    job_id,
                    state="failed",
                    stage="failed",
                    error="internal error during the build (see the service log)",
                    log_line="internal error",
                )
            finally:
                with self._lock:
                    self._cancel.pop(job_id, None)
                took = time.monotonic() - started
                log.info("build %s: %s in %.1f s", job_id, state, took)
                if self._on_finished is not None:
                    self._on_finished(job_id, state, took)
