"""`make bench-scale`: the scaled service (``--builds queue``) on this machine -> results/scale.json.

Everything is real and on loopback: a PostgreSQL cluster of its own (``launch/postgres.py``),
SeaweedFS's ``weed server`` (``launch/objectstore.py``), ``facecodec-service`` instances and
``facecodec-service worker`` processes (``launch/scaled.py``). Processes on this machine stand
in for hosts: its 2 cores are shared by every worker, instance, PostgreSQL and weed.

- ``enrolment``: enrolments per minute of ``--jobs`` builds of the demo speaker's visemes (one
  speaker each), by the embedded runner (SQLite, local blobs, one build thread: the default
  deployment) and by 1, 2 and 4 workers of the task queue. On the queue the corpora are all
  uploaded before the workers start; the window runs from the first job seen running to the last
  seen finished (jobs polled every 0.5 s). The embedded runner starts building at the first
  upload, so its window includes the other uploads (``uploads_s`` says how long they took).
  Every build process is single-threaded (``OMP_NUM_THREADS=1`` etc.).
- ``model_fetches``: ``GET /v1/speakers/{s}/models/current`` (the artifact, from the bucket) by 4
  clients on each of two instances for ``--window`` s.
- ``renewals``: room key-bundle renewals (``POST /v1/rooms/{r}/participants/{p}``) by 4 clients
  on each of two instances for ``--window`` s.
- ``faults``: a worker killed mid-build (the time to the build's success by the other worker,
  and that it is built once); instance A killed during renewals (B's failures, the keys kept);
  PostgreSQL stopped for 10 s during renewals (the answers meanwhile, the time to the first
  success after its return, the epoch kept); the object store stopped for 10 s during model
  fetches (the same).
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import secrets
import signal
import statistics
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from encoder.corpus import pack_corpus_archive
from encoder.demo.generate import ensure_demo_corpus
from launch.objectstore import ObjectStoreServer, find_weed
from launch.postgres import PostgresCluster, find_postgres_bin
from launch.processes import ProcessGroup, build_processes_under
from launch.scaled import ScaledProcesses, api_call, partial_upload
from transport.config import free_loopback_port

FINAL = ("succeeded", "failed", "cancelled")
ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class Tenant:
    """A tenant of the bench (its key), made through ``base``."""

    def __init__(self, base: str, admin_key: str, name: str) -> None:
        self.base, self.name = base, name
        body = json.dumps({"name": name}).encode()
        status, _ = api_call(base, "POST", "/v1/tenants", admin_key, body, "application/json")
        assert status == 201, status
        self.key = api_call(base, "POST", f"/v1/tenants/{name}/keys", admin_key)[1]["key"]

    def speakers(self, names: list[str]) -> None:
        for name in names:
            body = json.dumps({"name": name}).encode()
            assert api_call(self.base, "POST", "/v1/speakers", self.key, body, "application/json")[0] == 201

    def enrol(self, speaker: str, upload: bytes) -> str:
        path = f"/v1/speakers/{speaker}/enrolments"
        status, job = api_call(self.base, "POST", path, self.key, upload, "application/zip")
        assert status == 202, (status, job)
        return str(job["id"])

    def via(self, base: str) -> Tenant:
        """The same tenant, through another instance."""
        other = copy.copy(self)
        other.base = base
        return other

    def job(self, job_id: str) -> dict[str, Any]:
        status, job = api_call(self.base, "GET", f"/v1/jobs/{job_id}", self.key)
        return job if status == 200 else {"state": "unknown"}


def wait_jobs(tenant: Tenant, job_ids: list[str], *, timeout: float = 900.0) -> dict[str, Any]:
    """Poll the jobs every 0.5 s until all are final: the window from the first seen running to
    the last seen final, and their states."""
    first_running: float | None = None
    finished: dict[str, tuple[float, str]] = {}
    deadline = time.monotonic() + timeout
    while len(finished) < len(job_ids) and time.monotonic() < deadline:
        for job_id in job_ids:
            if job_id in finished:
                continue
            state = tenant.job(job_id)["state"]
            now = time.monotonic()
            if state != "queued" and first_running is None:
                first_running = now
            if state in FINAL:
                finished[job_id] = (now, state)
        time.sleep(0.5)
    if len(finished) < len(job_ids) or first_running is None:
        raise RuntimeError(f"builds did not finish within {timeout} s: {len(finished)} of {len(job_ids)}")
    window = max(t for t, _ in finished.values()) - first_running
    states = Counter(state for _, state in finished.values())
    return {
        "jobs": len(job_ids),
        "window_s": round(window, 2),
        "per_minute": round(60.0 * len(job_ids) / window, 2),
        "states": dict(states),
    }


def embedded_throughput(
    group: ProcessGroup, root: Path, upload: bytes, admin_key: str, jobs: int, label: str
) -> dict[str, Any]:
    """The embedded default: SQLite, local blobs, one build thread."""
    port = free_loopback_port()
    proc = group.start_module(
        label,
        "service",
        *("--data-dir", str(root / label), "--port", str(port), "--no-zenoh"),
        *("--workers", "1", "--queue-size", str(jobs + 1), "--log-level", "info"),
        env={"FACECODEC_ADMIN_KEY": admin_key, **ONE_THREAD},
    )
    base = f"http://127.0.0.1:{port}"
    group.wait_http(proc, base + "/healthz")
    tenant = Tenant(base, admin_key, "embedded")
    speakers = [f"spk-{i}" for i in range(jobs)]
    tenant.speakers(speakers)
    started = time.monotonic()
    job_ids = [tenant.enrol(s, upload) for s in speakers]
    uploads_s = time.monotonic() - started
    result = wait_jobs(tenant, job_ids)
    result["uploads_s"] = round(uploads_s, 2)
    group.stop(proc)
    result["build_s"] = build_seconds(group, [label])
    return result


def queue_throughput(
    scaled: ScaledProcesses, base: str, upload: bytes, admin_key: str, jobs: int, workers: int, label: str
) -> dict[str, Any]:
    """``jobs`` builds uploaded first, then ``workers`` workers started: the window."""
    tenant = Tenant(base, admin_key, label)
    speakers = [f"spk-{i}" for i in range(jobs)]
    tenant.speakers(speakers)
    job_ids = [tenant.enrol(s, upload) for s in speakers]
    procs = [scaled.worker(f"{label}-w{i}") for i in range(workers)]
    try:
        result = wait_jobs(tenant, job_ids)
    finally:
        for proc in procs:
            scaled.group.stop(proc)
    result["build_s"] = build_seconds(scaled.group, [f"{label}-w{i}" for i in range(workers)])
    return result


def build_seconds(group: ProcessGroup, names: list[str]) -> dict[str, float]:
    """The builds' own durations (from taking the job to recording its end, as their runner
    logged them): median and sum, to tell the builds' cost from the time between them."""
    took = []
    for name in names:
        text = (group.log_dir / f"{name}.log").read_text(errors="replace")
        took += [float(m) for m in re.findall(r"build \w+: succeeded in ([\d.]+) s", text)]
    if not took:
        return {}
    return {"median": round(statistics.median(took), 2), "sum": round(sum(took), 1), "count": len(took)}


class Hammer:
    """``clients`` threads per base URL repeating ``one(base) -> status`` until stopped; every
    answer with its time."""

    def __init__(self, bases: list[str], one: Callable[[str], int], clients: int = 4) -> None:
        self.answers: list[tuple[float, str, int]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._run, args=(base, one), daemon=True)
            for base in bases
            for _ in range(clients)
        ]

    def _run(self, base: str, one: Callable[[str], int]) -> None:
        while not self._stop.is_set():
            status = one(base)
            with self._lock:
                self.answers.append((time.monotonic(), base, status))
            if status != 200:
                time.sleep(0.05)  # bounded: a failing service is not hammered flat out

    def __enter__(self) -> Hammer:
        self.started = time.monotonic()
        for thread in self._threads:
            thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=60)
        self.stopped = time.monotonic()

    def rate(self) -> dict[str, Any]:
        ok = [a for a in self.answers if a[2] == 200]
        took = self.stopped - self.started
        return {
            "per_s": round(len(ok) / took, 1),
            "answers": dict(Counter(str(a[2]) for a in self.answers)),
            "seconds": round(took, 1),
        }

    def first_ok_after(self, moment: float) -> float | None:
        """Seconds from ``moment`` to the first 200 after it."""
        later = [t for t, _, status in self.answers if t >= moment and status == 200]
        return None if not later else round(min(later) - moment, 2)

    def statuses_between(self, start: float, end: float) -> dict[str, int]:
        return dict(Counter(str(s) for t, _, s in self.answers if start <= t < end))


def renewal(tenant: Tenant, rooms: int = 8) -> Callable[[str], int]:
    """A receiver's renewal in one of ``rooms`` rooms (participants spread over them)."""
    counter = iter(range(1 << 62))

    def one(base: str) -> int:
        k = next(counter) % (rooms * 4)
        path = f"/v1/rooms/bench-{k % rooms}/participants/dec-{k}"
        return int(api_call(base, "POST", path, tenant.key, b"{}", "application/json")[0])

    return one


def enrolment_throughput(
    group: ProcessGroup, root: Path, scaled: ScaledProcesses, upload: bytes, admin_key: str, jobs: int
) -> dict[str, Any]:
    """The embedded runner and one worker in turns, twice each (this machine is shared: the
    medians are compared), then 2 and 4 workers."""
    a = scaled.instance("svc-a", free_loopback_port(), extra=("--queue-size", "64"))
    runs: dict[str, list[dict[str, Any]]] = {"embedded": [], "workers_1": []}
    for turn in range(2):
        runs["embedded"].append(embedded_throughput(group, root, upload, admin_key, jobs, f"embedded-{turn}"))
        runs["workers_1"].append(queue_throughput(scaled, a, upload, admin_key, jobs, 1, f"one-{turn}"))
    enrolment: dict[str, Any] = {
        name: {"per_minute": statistics.median(r["per_minute"] for r in done), "runs": done}
        for name, done in runs.items()
    }
    for workers in (2, 4):
        run = queue_throughput(scaled, a, upload, admin_key, jobs, workers, f"many-{workers}")
        enrolment[f"workers_{workers}"] = {"per_minute": run["per_minute"], "runs": [run]}
    one = enrolment["workers_1"]["per_minute"]
    enrolment["speedup_2_vs_1"] = round(enrolment["workers_2"]["per_minute"] / one, 2)
    enrolment["speedup_4_vs_1"] = round(enrolment["workers_4"]["per_minute"] / one, 2)
    enrolment["workers_1_vs_embedded"] = round(one / enrolment["embedded"]["per_minute"], 2)
    enrolment["_instance"] = a
    return enrolment


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/scale.json"))
    parser.add_argument("--jobs", type=int, default=8, help="builds per enrolment measure (default 8)")
    parser.add_argument("--window", type=float, default=10.0, help="seconds of each rate (default 10)")
    args = parser.parse_args()
    bindir = find_postgres_bin()
    if bindir is None or find_weed() is None:
        raise SystemExit("bench-scale needs PostgreSQL's server binaries and weed (make seaweedfs)")
    corpus = ensure_demo_corpus(args.data, "demo-a")
    upload = pack_corpus_archive(corpus.root, sequences=False)
    admin_key = secrets.token_urlsafe(32)
    with (
        tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp,
        ProcessGroup(Path(tmp) / "logs", drop_env_prefix="FACECODEC_") as group,
    ):
        root = Path(tmp)
        postgres = PostgresCluster(bindir)  # a folder of its own: the server may run as postgres
        try:
            weed = ObjectStoreServer(
                group, root / "weed", access_key="bench", secret_key=secrets.token_hex(20)
            )
            result = run(group, root, postgres, weed, upload, admin_key, args)
        finally:
            postgres.remove()
    result["upload_bytes"] = len(upload)
    result["machine"] = "one host with 2 cores: processes stand in for hosts, sharing its cores"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    e = result["enrolment"]
    print(
        f"scale: enrolments/min embedded {e['embedded']['per_minute']}, workers 1/2/4 "
        f"{e['workers_1']['per_minute']}/{e['workers_2']['per_minute']}/{e['workers_4']['per_minute']} "
        f"(2 vs 1: {e['speedup_2_vs_1']}x); model fetches {result['model_fetches']['per_s']}/s; "
        f"renewals {result['renewals']['per_s']}/s -> {args.out}"
    )


def run(
    group: ProcessGroup,
    root: Path,
    postgres: PostgresCluster,
    weed: ObjectStoreServer,
    upload: bytes,
    admin_key: str,
    args: argparse.Namespace,
) -> dict[str, Any]:
    settings = weed.start()
    scaled = ScaledProcesses(
        group, root / "scaled", database_url=postgres.url, object_store=settings, admin_key=admin_key
    )
    enrolment = enrolment_throughput(group, root, scaled, upload, admin_key, args.jobs)
    a = enrolment.pop("_instance")
    b = scaled.instance("svc-b", free_loopback_port(), extra=("--queue-size", "64"))
    tenant = Tenant(a, admin_key, "meetings")
    tenant.speakers(["demo-a"])
    scaled.worker("w-fetch")
    first = wait_jobs(tenant, [tenant.enrol("demo-a", upload)])
    assert first["states"] == {"succeeded": 1}, first

    def fetch(base: str) -> int:
        return int(api_call(base, "GET", "/v1/speakers/demo-a/models/current", tenant.key)[0])

    with Hammer([a, b], fetch) as fetches:
        time.sleep(args.window)
    with Hammer([a, b], renewal(tenant)) as renewals:
        time.sleep(args.window)
    faults = {
        "worker_killed_mid_build": worker_killed(scaled, tenant, upload),
        "object_store_stopped_10s": object_store_outage(weed, [a, b], fetch),
        "postgres_stopped_10s": postgres_outage(postgres, [a, b], tenant),
        "instance_killed_during_upload_build_renewals": instance_killed(scaled, a, b, tenant, upload),
    }
    return {
        "enrolment": enrolment,
        "model_fetches": {**fetches.rate(), "instances": 2, "clients_per_instance": 4},
        "renewals": {**renewals.rate(), "instances": 2, "clients_per_instance": 4},
        "faults": faults,
    }


def worker_killed(scaled: ScaledProcesses, tenant: Tenant, upload: bytes) -> dict[str, Any]:
    """Two workers; the one building is killed mid-build: when does the build succeed?"""
    tenant.speakers(["killed-build"])
    second = scaled.worker("w-second")
    job_id = tenant.enrol("killed-build", upload)
    deadline = time.monotonic() + 60
    builder = None
    while builder is None and time.monotonic() < deadline:
        builder = next(
            (n for n in ("w-fetch", "w-second") if build_processes_under(scaled.data_dir(n))), None
        )
        time.sleep(0.1)
    assert builder is not None, "no worker took the build"
    time.sleep(2.0)
    scaled.processes[builder].send_signal(signal.SIGKILL)
    killed = time.monotonic()
    outcome = wait_jobs(tenant, [job_id])
    job = tenant.job(job_id)
    models = api_call(tenant.base, "GET", "/v1/speakers/killed-build/models", tenant.key)[1]
    scaled.group.stop(second)
    return {
        "state": job["state"],
        "recovered_s": round(time.monotonic() - killed, 1),
        "attempt_2_logged": "attempt 2" in job.get("log", ""),
        "models_kept": len(models),
        "window": outcome,
    }


def outage(
    stop: Callable[[], None], start: Callable[[], object], hammer: Hammer, seconds: float = 10.0
) -> dict[str, Any]:
    """Stop something for ``seconds`` while ``hammer`` runs: the answers before, during, after."""
    time.sleep(2.0)
    stopped = time.monotonic()
    stop()
    time.sleep(max(0.0, seconds - (time.monotonic() - stopped)))
    restarting = time.monotonic()
    start()  # returns once it serves again (weed: a blob written and read back)
    back = time.monotonic()
    time.sleep(5.0)
    failed = [t for t, _, status in hammer.answers if t >= stopped and status != 200]
    return {
        "down_s": round(back - stopped, 1),
        "restart_s": round(back - restarting, 1),
        "failing_for_s": round(max(failed) - min(failed), 1) if failed else 0.0,
        "first_success_after_restart_began_s": hammer.first_ok_after(restarting),
        "answers_during": hammer.statuses_between(stopped, back),
        "first_success_after_return_s": hammer.first_ok_after(back),
        "answers_after": hammer.statuses_between(back, time.monotonic()),
    }


def object_store_outage(
    weed: ObjectStoreServer, bases: list[str], fetch: Callable[[str], int]
) -> dict[str, Any]:
    with Hammer(bases, fetch, clients=1) as hammer:
        return outage(weed.stop, weed.start, hammer)


def postgres_outage(postgres: PostgresCluster, bases: list[str], tenant: Tenant) -> dict[str, Any]:
    path = "/v1/rooms/outage/participants/dec-pg"
    before = api_call(bases[0], "POST", path, tenant.key, b"{}", "application/json")[1]
    with Hammer(bases, renewal(tenant), clients=1) as hammer:
        result = outage(postgres.stop, postgres.start, hammer)
    after = api_call(bases[1], "POST", path, tenant.key, b"{}", "application/json")[1]
    result["room_kept"] = _same_room(before, after)
    return result


def instance_killed(scaled: ScaledProcesses, a: str, b: str, tenant: Tenant, upload: bytes) -> dict[str, Any]:
    """Instance A killed with a build it took running in a worker, an upload to it half sent,
    and renewals going on on B."""
    tenant.speakers(["a-build", "a-upload"])
    worker = scaled.worker("w-third")
    job_id = tenant.enrol("a-build", upload)
    deadline = time.monotonic() + 60
    while not build_processes_under(scaled.data_dir("w-third")) and time.monotonic() < deadline:
        time.sleep(0.1)
    half = partial_upload(a, "/v1/speakers/a-upload/enrolments", tenant.key, upload, "application/zip")
    path = "/v1/rooms/killed/participants/dec-kill"
    before = api_call(a, "POST", path, tenant.key, b"{}", "application/json")[1]
    with Hammer([b], renewal(tenant), clients=2) as hammer:
        time.sleep(2.0)
        killed = time.monotonic()
        scaled.processes["svc-a"].send_signal(signal.SIGKILL)
        time.sleep(5.0)
        during = hammer.statuses_between(killed, time.monotonic())
    half.close()
    after = api_call(b, "POST", path, tenant.key, b"{}", "application/json")[1]
    on_b = tenant.via(b)
    build = wait_jobs(on_b, [job_id])
    build["finished_s_after_the_kill"] = round(time.monotonic() - killed, 1)
    left = api_call(b, "GET", "/v1/speakers/a-upload/jobs", tenant.key)[1]
    again = on_b.enrol("a-upload", upload)
    retried = wait_jobs(on_b, [again])
    scaled.group.stop(worker)
    return {
        "answers_on_b_after_a_killed": during,
        "room_kept": _same_room(before, after),
        "build_taken_by_a": build,
        "half_upload_left_jobs": len(left),
        "upload_again_on_b": retried["states"],
    }


def _same_room(before: object, after: object) -> bool:
    """The same room (its session) at the same epoch: nothing rotated, nothing lost."""
    if not isinstance(before, dict) or not isinstance(after, dict):
        return False
    return bool(before["session"] == after["session"] and before["epoch"] == after["epoch"])


if __name__ == "__main__":
    main()
