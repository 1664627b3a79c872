"""Builds on a task queue in PostgreSQL (procrastinate), run by build workers on any host.

The service's instances defer one procrastinate job a build (:class:`QueuedBuilds`, the
:class:`service.jobs.Builds` of the scaled mode); ``facecodec-service worker`` processes
(:func:`run_worker`) take them one at a time, each with the limits of the embedded runner
(:class:`service.builds.JobBuilder`: memory, time, cancel). The job row in the service's
``jobs`` table stays the one truth clients see; the procrastinate job only carries its id (and
takes it as its ``lock`` and ``queueing_lock``, so one job is never built twice at once nor
queued twice).

- **Progress** is written to the job row by the worker, so ``GET /v1/jobs/{id}`` and its event
  stream show it from any instance.
- **Cancel** marks the row ``cancelled`` and asks procrastinate to abort the job: a waiting job
  is never started, and the worker running one hears of it at once (PostgreSQL
  ``LISTEN/NOTIFY``, procrastinate's ``abort_job_requested``; polled every
  :data:`ABORT_POLL_S` as a fallback) and kills the build process within 0.1 s.
- **A worker that dies** (its host, ``kill -9``) stops sending heartbeats; after
  :data:`STALLED_AFTER_S` any other worker puts its job back in the queue
  (:func:`_requeue_stalled`), and the next attempt builds it again, or finds the model the
  dead attempt stored and says so. A job whose workers die :data:`MAX_ATTEMPTS` times fails
  with that reason. A worker stopped by a signal gives its running build back the same way.

The queue's tables are procrastinate's, made by the service's migrations on PostgreSQL
(``service/migrations/versions/0009_build_queue.py``).
"""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from service.builds import BuildLimits, JobBuilder
from service.jobs import QueueFullError
from service.store import Store

__all__ = [
    "BUILD_TASK",
    "MAX_ATTEMPTS",
    "QueuedBuilds",
    "libpq_conninfo",
    "run_worker",
]

log = logging.getLogger("facecodec.service.build_queue")

#: The procrastinate task and queue of model builds.
BUILD_TASK = "facecodec.build"
BUILD_QUEUE = "builds"
#: How often a worker says it is alive, and after how long without a word it is taken for dead.
HEARTBEAT_S = 2.0
STALLED_AFTER_S = 10.0
#: How often a worker looks for the jobs of dead workers, and for abort requests it missed.
REQUEUE_EVERY_S = 5.0
ABORT_POLL_S = 2.0
#: Attempts of one build whose worker dies before the job fails saying so.
MAX_ATTEMPTS = 3


class BuildInterrupted(Exception):
    """The worker is stopping with this build unfinished: it goes back to the queue."""


def libpq_conninfo(database_url: str) -> str:
    """The libpq connection string of a SQLAlchemy PostgreSQL URL (``postgresql+psycopg://...``).

    Raises
    ------
    ValueError
        The URL is not PostgreSQL's: the task queue needs PostgreSQL.
    """
    url = sa.engine.make_url(database_url)
    if url.get_backend_name() != "postgresql":
        raise ValueError(
            f"builds on the task queue need PostgreSQL; the database is {url.get_backend_name()} "
            "(give --database-url postgresql+psycopg://...)"
        )
    return url.set(drivername="postgresql").render_as_string(hide_password=False)


class QueuedBuilds:
    """The service's side of the task queue: defer, cancel, count.

    Parameters
    ----------
    store
        The service's store, on PostgreSQL (its engine counts the queue and the workers).
    database_url
        The same database, for procrastinate's connections.
    queue_size
        Builds that may wait, across all instances (a new one beyond is refused).
    """

    def __init__(self, store: Store, *, database_url: str, queue_size: int = 64) -> None:
        import procrastinate

        if queue_size < 1:
            raise ValueError("queue_size must be at least 1")
        self.store, self.queue_size = store, queue_size
        self._app = procrastinate.App(
            connector=procrastinate.SyncPsycopgConnector(conninfo=libpq_conninfo(database_url))
        )
        self._app.open()

    def submit(self, job_id: str) -> None:
        """Defer the build of ``job_id`` (:class:`QueueFullError` when the queue is full)."""
        waiting = self.queued
        if waiting >= self.queue_size:
            raise QueueFullError(f"the build queue is full ({waiting} waiting); retry later")
        deferrer = self._app.configure_task(BUILD_TASK, queue=BUILD_QUEUE, lock=job_id, queueing_lock=job_id)
        queued_id = deferrer.defer(job_id=job_id)
        log.info("build %s: queued as task %s (%d waiting)", job_id, queued_id, waiting + 1)

    def cancel(self, job_id: str) -> bool:
        """Mark the job ``cancelled`` and abort its queued task (a running build stops)."""
        changed = self.store.jobs.update(
            job_id, state="cancelled", stage="cancelled", log_line="cancelled by request"
        )
        aborted = False
        for task_id in self._tasks_of(job_id):
            aborted |= self._app.job_manager.cancel_job_by_id(task_id, abort=True)
        if changed:
            log.info("build %s: cancelled by request", job_id)
        return changed or aborted

    def _tasks_of(self, job_id: str) -> list[int]:
        with self.store.db.engine.connect() as conn:
            rows = conn.execute(
                sa.text("SELECT id FROM procrastinate_jobs WHERE lock = :j AND status IN ('todo', 'doing')"),
                {"j": job_id},
            ).all()
        return [int(row[0]) for row in rows]

    @property
    def queued(self) -> int:
        with self.store.db.engine.connect() as conn:
            count = conn.execute(
                sa.text("SELECT COUNT(*) FROM procrastinate_jobs WHERE queue_name = :q AND status = 'todo'"),
                {"q": BUILD_QUEUE},
            ).scalar_one()
        return int(count)

    @property
    def alive_workers(self) -> int:
        """Workers that sent a heartbeat within :data:`STALLED_AFTER_S`."""
        with self.store.db.engine.connect() as conn:
            count = conn.execute(
                sa.text(
                    "SELECT COUNT(*) FROM procrastinate_workers "
                    "WHERE last_heartbeat > NOW() - make_interval(secs => :s)"
                ),
                {"s": STALLED_AFTER_S},
            ).scalar_one()
        return int(count)

    def health_problem(self) -> str | None:
        if self.alive_workers == 0:
            return (
                f"no build worker has sent a heartbeat in {STALLED_AFTER_S:g} s: builds wait "
                "(start facecodec-service worker)"
            )
        return None

    def close(self, timeout: float = 10.0) -> None:
        """Close the queue's connections; queued and running builds carry on with the workers."""
        self._app.close()


def run_worker(
    store: Store, *, database_url: str, limits: BuildLimits, work_dir: Path, name: str = "worker"
) -> None:
    """Build jobs from the queue, one at a time, until SIGINT or SIGTERM.

    Parameters
    ----------
    store
        The service's store (the same database and blobs as its instances).
    database_url
        The database of the queue (PostgreSQL).
    limits
        The bounds of each build.
    work_dir
        This worker's working directories (one a build, removed after it).
    name
        The worker's name in the logs.
    """
    import procrastinate

    work_dir.mkdir(parents=True, exist_ok=True)
    builder = JobBuilder(store, limits=limits, work_dir=work_dir)
    app = procrastinate.App(connector=procrastinate.PsycopgConnector(conninfo=libpq_conninfo(database_url)))

    @app.task(
        name=BUILD_TASK,
        queue=BUILD_QUEUE,
        pass_context=True,
        retry=procrastinate.RetryStrategy(max_attempts=MAX_ATTEMPTS, retry_exceptions={BuildInterrupted}),
    )
    def build(context: procrastinate.JobContext, job_id: str) -> str:
        return _build_task(builder, context, job_id)

    async def main() -> None:
        async with app.open_async():
            requeue = asyncio.create_task(_requeue_stalled(app))
            try:
                await app.run_worker_async(
                    queues=[BUILD_QUEUE],
                    concurrency=1,
                    name=name,
                    update_heartbeat_interval=HEARTBEAT_S,
                    stalled_worker_timeout=STALLED_AFTER_S,
                    abort_job_polling_interval=ABORT_POLL_S,
                    shutdown_graceful_timeout=1.0,
                    delete_jobs="successful",
                    install_signal_handlers=True,
                )
            finally:
                requeue.cancel()

    log.info("build worker %s: taking builds from the queue (limits %s)", name, limits)
    asyncio.run(main())


def _build_task(builder: JobBuilder, context: Any, job_id: str) -> str:
    """One attempt at the build of ``job_id``: its final state, or :class:`BuildInterrupted`."""
    from procrastinate.job_context import AbortReason

    attempt = int(context.job.attempts) + 1
    if attempt > MAX_ATTEMPTS:
        builder.update(
            job_id,
            state="failed",
            stage="failed",
            error=f"the build's worker stopped during each of {MAX_ATTEMPTS} attempts",
            log_line="failed: its workers kept stopping",
        )
        return "failed"
    if attempt > 1:
        builder.update(job_id, log_line=f"attempt {attempt}: the previous attempt's worker stopped")
    started = time.monotonic()
    try:
        state = builder.build(job_id, should_stop=context.should_abort)
    except Exception:  # the job records why it failed; the worker takes the next one
        log.exception("build %s crashed", job_id)
        builder.update(
            job_id,
            state="failed",
            stage="failed",
            error="internal error during the build (see the worker's log)",
            log_line="internal error",
        )
        return "failed"
    if state == "cancelled" and context.abort_reason() == AbortReason.SHUTDOWN:
        job = builder.store.jobs.by_id(job_id)
        if job is not None and not job.finished:
            builder.update(job_id, log_line="the worker is stopping: the build goes back to the queue")
            raise BuildInterrupted(job_id)
    log.info("build %s: %s in %.1f s (attempt %d)", job_id, state, time.monotonic() - started, attempt)
    return state


async def _requeue_stalled(app: Any) -> None:
    """Put the builds of dead workers back in the queue, every :data:`REQUEUE_EVERY_S`."""
    while True:
        await asyncio.sleep(REQUEUE_EVERY_S)
        try:
            stalled = await app.job_manager.get_stalled_jobs(
                task_name=BUILD_TASK, seconds_since_heartbeat=STALLED_AFTER_S
            )
        except Exception:  # the database away: try again at the next round
            log.warning("could not look for stalled builds", exc_info=True)
            continue
        for job in stalled:
            try:
                await app.job_manager.retry_job(job)
            except Exception:  # another worker requeued it first
                log.info("stalled build task %s: already taken care of", job.id, exc_info=True)
                continue
            log.warning(
                "build %s: its worker stopped sending heartbeats; back in the queue (task %s)",
                job.task_kwargs.get("job_id"),
                job.id,
            )
