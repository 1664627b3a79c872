"""Model builds outside the request: a bounded queue, a few worker threads, one build process each.

An enrolment request validates and stores the corpus, creates a ``queued`` job and hands its id
to :meth:`BuildRunner.submit`; a worker thread starts ``python -m service.build_worker`` on the
job's working directory (the corpus the request unpacked), with a memory limit the process sets
on itself and a time limit this thread enforces, relays the process's progress lines to the job
row, stores the artifact it wrote and removes the working directory. Cancelling, the time
limit, or a deleted speaker kill the process (checked every 0.1 s); a build that reaches a limit
fails with a message naming it, and nothing is kept. A full queue refuses at once
(:class:`QueueFullError`), never blocks the request. A cancelled, failed or succeeded job is
final. Jobs left active by a crash are marked failed at the next start
(:meth:`Store.fail_interrupted_jobs`).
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
from pathlib import Path
from typing import Any

from service.build_result import BuildResult
from service.build_worker import memory_limit_message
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
    memory_mb
        Memory limit of each build process (its heap and anonymous mappings), MB; 0: none.
    time_limit_s
        Wall-clock limit of each build, seconds.
    """

    def __init__(
        self,
        store: Store,
        *,
        workers: int = 2,
        queue_size: int = 8,
        on_finished: Callable[[str, str, float], None] | None = None,
        memory_mb: int = 2048,
        time_limit_s: float = 120.0,
    ) -> None:
        if workers < 1 or queue_size < 1:
            raise ValueError("workers and queue_size must be at least 1")
        if memory_mb < 0 or not time_limit_s > 0:
            raise ValueError("memory_mb must be >= 0 and time_limit_s positive")
        self.memory_mb, self.time_limit_s = memory_mb, time_limit_s
        self.store = store
        self._queue: queue.Queue[str | None] = queue.Queue(maxsize=queue_size)
        self._cancel: dict[str, threading.Event] = {}
        self._stage_logged: dict[str, str] = {}  # the stage last logged per running job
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
        log.info("build %s: queued (%d waiting)", job_id, self._queue.qsize())

    @property
    def queued(self) -> int:
        return self._queue.qsize()

    @property
    def alive_workers(self) -> int:
        return sum(thread.is_alive() for thread in self._threads)

    def cancel(self, job_id: str) -> bool:
        """Ask a job to stop; returns whether it was still active here. The job row becomes
        ``cancelled`` at once (a running build stops at its next step)."""
        with self._lock:
            event = self._cancel.get(job_id)
        if event is not None:
            event.set()
        changed = self._update(job_id, state="cancelled", stage="cancelled", log_line="cancelled by request")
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
                self._update(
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
                self._stage_logged.pop(job_id, None)
                took = time.monotonic() - started
                log.info("build %s: %s in %.1f s", job_id, state, took)
                if self._on_finished is not None:
                    self._on_finished(job_id, state, took)

    def _update(self, job_id: str, **changes: Any) -> bool:
        """Change the job's row, and log the change: its new state, stage or log line."""
        changed = self.store.jobs.update(job_id, **changes)
        said = changes.get("log_line") or changes.get("error")
        if changed and (said or "state" in changes):
            parts = [str(p) for p in (changes.get("state"), said) if p]
            log.info("build %s: %s", job_id, ": ".join(parts))
        return changed

    def _run(self, job_id: str) -> str:
        with self._lock:
            event = self._cancel.get(job_id) or threading.Event()
        store = self.store
        if event.is_set() or not self._update(job_id, state="running", stage="reading corpus", percent=1.0):
            return "cancelled"
        job = store.jobs.by_id(job_id)
        if job is None:
            return "cancelled"
        self._update(job_id, log_line="build started")
        work = store.work_dir / job_id
        if job.override_reason is not None:
            self._update(
                job_id, log_line="the quality gate is overridden: its refusals are reported, not enforced"
            )
        result = self._build_process(job_id, work, event, override_reason=job.override_reason)
        if result is None:
            self._update(job_id, log_line="build process stopped (cancelled)")
            return "cancelled"
        peak = "" if result.peak_rss_mb is None else f" (peak memory {result.peak_rss_mb} MB)"
        if not result.succeeded:
            error = result.error or "the build failed"
            self._update(
                job_id,
                state="failed",
                stage="quality check" if result.refused_by_the_gate else "failed",
                error=error,
                report=None if result.report is None else dict(result.report),
                log_line=f"{error}{peak}",
            )
            return "failed"
        assert result.version_id is not None and result.report is not None  # BuildResult checks
        if event.is_set():
            return "cancelled"
        self._update(job_id, stage="storing", percent=97.0, log_line=f"storing the artifact{peak}")
        try:
            record = store.models.add(
                job.tenant,
                job.speaker,
                artifact=(work / "out" / "model.fcmodel").read_bytes(),
                version_id=result.version_id,
                report=dict(result.report),
                job_id=job_id,
            )
        except NotFoundError:
            return "cancelled"  # the speaker was deleted while it built
        if not self._update(
            job_id,
            state="succeeded",
            stage="done",
            percent=100.0,
            report=dict(result.report),
            version_id=record.version_id,
            log_line=f"model {record.version_id} stored ({record.size_bytes} bytes)",
        ):
            return "cancelled"
        return "succeeded"

    def _build_command(self, work: Path, *, override_reason: str | None) -> list[str]:
        """The build process's command line for the job in ``work``."""
        command = [
            sys.executable,
            "-m",
            "service.build_worker",
            "--corpus",
            str(work / "corpus"),
            "--out",
            str(work / "out"),
            "--memory-mb",
            str(self.memory_mb),
            # The kernel's backstop should the service die: twice the wall-clock limit of CPU.
            "--cpu-s",
            str(max(1, int(2 * self.time_limit_s))),
            # The build ends when this process does, even by kill -9 (the kernel's parent-death
            # signal fires when the forking thread ends: this worker thread waits for the build).
            "--parent-pid",
            str(os.getpid()),
        ]
        if override_reason is not None:
            command += ["--override-reason", override_reason]
        return command

    def _build_process(
        self, job_id: str, work: Path, event: threading.Event, *, override_reason: str | None = None
    ) -> BuildResult | None:
        """Run the build process: its ``result.json``, ``None`` when cancelled, or a failure
        saying which limit stopped it or how it died."""
        out = work / "out"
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
        deadline = time.monotonic() + self.time_limit_s
        stopped: str | None = None
        try:
            while proc.poll() is None:
                if event.wait(0.1):
                    stopped = "cancelled"
                elif time.monotonic() > deadline:
                    stopped = (
                        f"the build reached its time limit of {self.time_limit_s:g} s "
                        "(a corpus this large or this odd cannot be built)"
                    )
                if stopped is not None:
                    proc.kill()
                    proc.wait()
                    return None if stopped == "cancelled" else BuildResult.failure("limit", stopped)
                self._relay(job_id, lines, event)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            reader.join(timeout=1.0)
            if proc.stdout is not None:
                proc.stdout.close()
        self._relay(job_id, lines, event)
        result_path = out / "result.json"
        if not result_path.is_file():
            code = proc.returncode
            tail = (work / "build.log").read_bytes()[-2000:].decode("utf-8", "replace")
            log.warning("build %s: process ended with code %s without a result: %s", job_id, code, tail)
            if "MemoryError" in tail and self.memory_mb > 0:
                # So short of memory that even the report of it failed (a few MB of limit).
                return BuildResult.failure("memory", memory_limit_message(self.memory_mb))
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
            if "MemoryError" in tail and self.memory_mb > 0:  # e.g. an import that ran out of memory
                return BuildResult.failure("memory", memory_limit_message(self.memory_mb))
            log.error("build %s crashed in the build process:\n%s", job_id, tail)
        return result

    def _relay(self, job_id: str, lines: queue.Queue[bytes], event: threading.Event) -> None:
        """Copy the build process's progress lines to the job row (a deleted job cancels)."""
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
            if not self.store.jobs.update(
                job_id, stage=stage, percent=round(100 * fraction, 1), log_line=stage
            ):
                event.set()  # cancelled or deleted meanwhile
            elif stage != self._stage_logged.get(job_id):  # one log line a stage, not a step
                self._stage_logged[job_id] = stage
                log.info("build %s: stage %s", job_id, stage)


def _read_lines(proc: subprocess.Popen[bytes], lines: queue.Queue[bytes], limit: int = 10_000) -> None:
    """Queue the process's stdout lines (at most ``limit``; the rest is read and dropped)."""
    assert proc.stdout is not None
    count = 0
    for line in proc.stdout:
        if count < limit:
            lines.put(line[:4096])
        count += 1
