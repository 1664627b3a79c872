"""``make bench-hostile``: every attack of issue 25 replayed at the deployment docs/service.md and
docs/deploy.md describe, on loopback -> ``results/hostile.json``.

The service (``facecodec-service`` under an address-space limit of 4 GiB, its data on a 1 GiB
tmpfs when this user may mount one, quota 5 MB, uploads idle-timed-out after 5 s) runs behind
``deploy/nginx/`` (TLS, a CA made here); the router is ``facecodec-router`` with a generated
config (and zenohd too where ``make zenohd`` built it). Every HTTP attack runs twice: straight
at uvicorn and through nginx, from 127.0.0.2-9, while a legitimate client on 127.0.0.1 (its own
tenant) lists its speakers every 100 ms the same way. Per attack: the service's and the router's
peak RSS (sampled every 50 ms; the service with its children, build processes excluded), the
legitimate client's success rate and latency, the attack's status codes and largest body.

Targets (issue 25): service RSS never above 500 MB and service plus validating children at most
1 GB; every legitimate request answered within 1 s p99 during every attack; no 500 and no
traceback (503 and 507 only where docs/service.md documents them); the quota never exceeded;
every error body under 8 KB; at least 19 of 20 router logins within 2 s each.
"""

from __future__ import annotations

import argparse
import http.client
import json
import shutil
import socket
import ssl
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # tests.helpers.hostile: the attacks' archives, shared with the tests

from encoder.corpus import pack_corpus_archive  # noqa: E402
from encoder.demo.generate import ensure_demo_corpus  # noqa: E402
from launch.processes import ProcessGroup, find_nginx  # noqa: E402
from service.store import Store  # noqa: E402
from tests.helpers.hostile import (  # noqa: E402
    HalfOpen,
    deep_names_zip,
    header_bomb,
    lying_zip,
    timed_logins,
    variant,
)
from transport.access import router_config  # noqa: E402
from transport.config import free_loopback_port  # noqa: E402
from transport.zenohd import find_zenohd  # noqa: E402

MB = 1 << 20
ADMIN_KEY = "bench-Jq8vR2mXw7LpZ4sKd9TbN6yHc3FgA5eU"
QUOTA_MB = 5
MIN_WINDOW_S = 3.0
ATTACKERS = [f"127.0.0.{k}" for k in range(2, 10)]
#: The attacks that need the tight quota (the "quota" deployment runs these, "main" the rest).
QUOTA_ATTACKS = frozenset({"concurrent_uploads", "held_uploads"})


# -- measuring -------------------------------------------------------------------------------------


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def descendants(pid: int) -> list[int]:
    """``pid``'s children, grandchildren, ... (from /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], list(children.get(pid, []))
    while todo:
        child = todo.pop()
        out.append(child)
        todo.extend(children.get(child, []))
    return out


def is_build_worker(pid: int) -> bool:
    try:
        return b"build_worker" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


class Sampler:
    """Peak RSS of the service (alone, and with its children other than build processes) and of
    the routers, every 50 ms while running."""

    def __init__(self, service: int, routers: dict[str, int]) -> None:
        self.service, self.routers = service, routers
        self.peaks: dict[str, float] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.05):
            own = rss_mb(self.service)
            validating = sum(rss_mb(p) for p in descendants(self.service) if not is_build_worker(p))
            values = {"service_mb": own, "service_and_validating_children_mb": own + validating}
            values.update({f"router_{name}_mb": rss_mb(pid) for name, pid in self.routers.items()})
            for key, value in values.items():
                self.peaks[key] = max(self.peaks.get(key, 0.0), value)

    def __enter__(self) -> Sampler:
        self.thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop.set()
        self.thread.join()


class Target:
    """One way in: straight at uvicorn (``tls`` None) or through nginx."""

    def __init__(self, name: str, port: int, tls: ssl.SSLContext | None) -> None:
        self.name, self.port, self.tls = name, port, tls

    def connection(self, source: str = "127.0.0.1", timeout: float = 60.0) -> http.client.HTTPConnection:
        if self.tls is None:
            return http.client.HTTPConnection(
                "127.0.0.1", self.port, timeout=timeout, source_address=(source, 0)
            )
        return http.client.HTTPSConnection(
            "localhost", self.port, timeout=timeout, source_address=(source, 0), context=self.tls
        )

    def call(
        self,
        method: str,
        path: str,
        *,
        key: str,
        body: Any = None,
        headers: dict[str, str] | None = None,
        source: str = "127.0.0.1",
        timeout: float = 60.0,
    ) -> tuple[int, bytes]:
        conn = self.connection(source, timeout)
        try:
            conn.request(
                method, path, body=body, headers={"Authorization": f"Bearer {key}", **(headers or {})}
            )
            response = conn.getresponse()
            return response.status, response.read()
        finally:
            conn.close()

    def socket(self, source: str) -> socket.socket:
        raw = socket.create_connection(("127.0.0.1", self.port), timeout=10, source_address=(source, 0))
        return raw if self.tls is None else self.tls.wrap_socket(raw, server_hostname="localhost")


class Legitimate:
    """The legitimate client: ``GET /v1/speakers`` every 100 ms on ``target``; each answer's
    status and seconds."""

    def __init__(self, target: Target, key: str) -> None:
        self.target, self.key = target, key
        self.answers: list[tuple[int, float]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.is_set():  # bounded by the window
            t = time.perf_counter()
            try:
                status, _ = self.target.call("GET", "/v1/speakers", key=self.key, timeout=10)
            except OSError:
                status = 0
            self.answers.append((status, time.perf_counter() - t))
            self.stop.wait(0.1)

    def summary(self) -> dict[str, Any]:
        seconds = sorted(s for _, s in self.answers)
        codes = Counter(str(code) for code, _ in self.answers)
        n = len(seconds)
        return {
            "requests": n,
            "succeeded": codes.get("200", 0),
            "success_rate": round(codes.get("200", 0) / n, 3) if n else None,
            "status_codes": dict(codes),
            "p50_s": round(statistics.median(seconds), 4) if n else None,
            "p99_s": round(seconds[min(n - 1, int(0.99 * n))], 4) if n else None,
            "max_s": round(seconds[-1], 4) if n else None,
        }


def window(
    name: str,
    sampler_of: Callable[[], Sampler],
    legit: Legitimate | None,
    attack: Callable[[], dict[str, Any]],
) -> dict[str, Any]:
    """Run ``attack`` while the legitimate client and the sampler run (at least 3 s)."""
    print(f"bench-hostile: {name} ...", file=sys.stderr, flush=True)
    started = time.perf_counter()
    with sampler_of() as sampler:
        if legit is not None:
            legit.thread.start()
        try:
            result = attack()
        finally:
            while time.perf_counter() - started < MIN_WINDOW_S:
                time.sleep(0.1)
            if legit is not None:
                legit.stop.set()
                legit.thread.join()
    result["seconds"] = round(time.perf_counter() - started, 2)
    result["peak_rss_mb"] = {k: round(v, 1) for k, v in sampler.peaks.items()}
    if legit is not None:
        result["legitimate"] = legit.summary()
    return result


def answers(results: list[tuple[int, bytes]]) -> dict[str, Any]:
    """Status codes ("reset": the connection was closed while the body was being sent, after an
    early answer the client could not read), the largest body, one refusal's text."""
    return {
        "status_codes": dict(Counter(str(code) if code else "reset" for code, _ in results)),
        "largest_body_bytes": max((len(body) for _, body in results), default=0),
        "sample_detail": next(
            (body[:300].decode(errors="replace") for code, body in results if code >= 400), None
        ),
    }


# -- the attacks -----------------------------------------------------------------------------------


def upload_file(target: Target, key: str, path: Path, content_type: str, source: str) -> tuple[int, bytes]:
    with open(path, "rb") as body:
        headers = {"Content-Type": content_type, "Content-Length": str(path.stat().st_size)}
        return target.call(
            "POST", "/v1/speakers/eve/enrolments", key=key, body=body, headers=headers, source=source
        )


def repeated_upload(
    target: Target, key: str, path: Path, content_type: str, times: int = 3
) -> dict[str, Any]:
    results = []
    for k in range(times):
        t = time.perf_counter()
        results.append(upload_file(target, key, path, content_type, ATTACKERS[k % len(ATTACKERS)]))
        print(
            f"  {path.name}: {results[-1][0]} in {time.perf_counter() - t:.1f} s", file=sys.stderr, flush=True
        )
    return {"uploads": times, "upload_bytes": path.stat().st_size, **answers(results)}


def idle_connections(target: Target, n: int = 1000, hold_s: float = 6.0) -> dict[str, Any]:
    attacker = HalfOpen(target.port, n)
    try:
        time.sleep(hold_s)
        held = attacker.held
    finally:
        attacker.close()
    return {"idle_connections": n, "reopened_after_close": attacker.reopened, "held_at_end": held}


def event_streams(
    target: Target, key: str, job_id: str, n: int = 1000, hold_s: float = 4.0
) -> dict[str, Any]:
    streams, codes = [], Counter()
    request = (
        f"GET /v1/jobs/{job_id}/events HTTP/1.1\r\nHost: localhost\r\nAuthorization: Bearer {key}\r\n\r\n"
    )
    largest = 0
    for k in range(n):
        try:
            conn = target.socket(ATTACKERS[k % len(ATTACKERS)])
            conn.sendall(request.encode())
            conn.settimeout(5)
            head = conn.recv(4096)
            codes[head.split(b" ")[1].decode() if head.count(b" ") else "closed"] += 1
            largest = max(largest, len(head))
            streams.append(conn)
        except OSError:
            codes["refused"] += 1
    time.sleep(hold_s)
    for conn in streams:
        conn.close()
    return {"streams_opened": n, "status_codes": dict(codes), "largest_first_read_bytes": largest}


def concurrent_uploads(
    target: Target, direct: Target, key: str, archive: bytes, data: Path, tenant: str
) -> dict[str, Any]:
    variants = [variant(archive, k) for k in range(10)]
    barrier, results = threading.Barrier(10), [(0, b"")] * 10

    def one(k: int) -> None:
        barrier.wait()
        headers = {"Content-Type": "application/zip"}
        results[k] = target.call(
            "POST",
            "/v1/speakers/eve/enrolments",
            key=key,
            body=variants[k],
            headers=headers,
            source=ATTACKERS[k % len(ATTACKERS)],
        )

    threads = [threading.Thread(target=one, args=(k,)) for k in range(10)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for code, body in results:  # cancel what was accepted (the stored bytes stay counted)
        if code == 202:
            target.call("POST", f"/v1/jobs/{json.loads(body)['id']}/cancel", key=key)
    store = Store(data)  # the service's own count of what the tenant stores
    try:
        stored = store.tenant_bytes(tenant)
    finally:
        store.close()
    recreate_speaker(direct, key)  # the next attacks start from an empty quota
    return {
        "uploads": 10,
        "upload_bytes": len(archive),
        "quota_bytes": QUOTA_MB * MB,
        "stored_bytes_after": stored,
        "quota_exceeded": stored > QUOTA_MB * MB,
        **answers(results),
    }


def held_uploads(target: Target, key: str, n: int = 3, wait_s: float = 40.0) -> dict[str, Any]:
    """``n`` chunked uploads (no declared length: 100 MB meant) that send 1 MB each and then
    hold their connections open; each one's answer and when it came."""
    head = (
        "POST /v1/speakers/eve/enrolments HTTP/1.1\r\nHost: localhost\r\n"
        f"Authorization: Bearer {key}\r\nContent-Type: application/zip\r\nTransfer-Encoding: chunked\r\n\r\n"
    ).encode()
    chunk = b"%x\r\n" % MB + b"\0" * MB + b"\r\n"
    started = time.perf_counter()
    conns = []
    for k in range(n):
        conn = target.socket(ATTACKERS[k])
        conn.sendall(head + chunk)
        conns.append(conn)
    finals = []
    for conn in conns:
        conn.settimeout(max(0.1, wait_s - (time.perf_counter() - started)))
        try:
            got = conn.recv(4096)
            finals.append(
                (
                    got.split(b" ")[1].decode() if got.startswith(b"HTTP/") else "closed",
                    time.perf_counter() - started,
                )
            )
        except TimeoutError:
            finals.append(("held", time.perf_counter() - started))
        except OSError:
            finals.append(("closed", time.perf_counter() - started))
        conn.close()
    return {
        "uploads": n,
        "sent_mb_each": 1,
        "status_codes": dict(Counter(code for code, _ in finals)),
        "answers": [{"status": code, "after_s": round(t, 2)} for code, t in finals],
    }


def full_disk(target: Target, key: str, data_dir: Path) -> dict[str, Any]:
    filler = data_dir / "filler"
    chunk = b"\0" * MB
    with open(filler, "wb") as out:
        try:
            while True:
                out.write(chunk)
                out.flush()
        except OSError:
            pass
    results = []
    try:
        for k in range(5):
            body = json.dumps({"name": f"full{k}"}).encode()
            results.append(
                target.call(
                    "POST", "/v1/speakers", key=key, body=body, headers={"Content-Type": "application/json"}
                )
            )
            results.append(
                target.call(
                    "POST",
                    "/v1/speakers/eve/enrolments",
                    key=key,
                    body=b"PK" + b"\0" * 4096,
                    headers={"Content-Type": "application/zip"},
                )
            )
    finally:
        filler.unlink()
    return {"writes": len(results), **answers(results)}


def locked_database(target: Target, key: str, database: Path, hold_s: float = 5.0) -> dict[str, Any]:
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sqlite3, sys, time; db = sqlite3.connect(sys.argv[1], isolation_level=None); "
            "db.execute('BEGIN EXCLUSIVE'); print('locked', flush=True); time.sleep(float(sys.argv[2]))",
            str(database),
            str(hold_s),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout is not None
    holder.stdout.readline()
    results = []
    t = time.perf_counter()
    while time.perf_counter() - t < hold_s - 0.5:
        body = json.dumps({"name": "locked"}).encode()
        results.append(
            target.call(
                "POST", "/v1/speakers", key=key, body=body, headers={"Content-Type": "application/json"}
            )
        )
    holder.wait()
    holder.stdout.close()
    return {"held_s": hold_s, "writes": len(results), **answers(results)}


def router_logins(port: int, n: int = 20) -> dict[str, Any]:
    attacker = HalfOpen(port, 1000)
    try:
        time.sleep(0.5)
        seconds = timed_logins(port, user="decoder-acme", password="d-acme", n=n)
    finally:
        attacker.close()
    ok = [s for s in seconds if s < 2.0]
    return {
        "half_open_connections": 1000,
        "reopened_after_close": attacker.reopened,
        "logins": n,
        "logins_within_2s": len(ok),
        "login_p50_s": round(statistics.median(ok), 4) if ok else None,
        "login_max_s": round(max(ok), 4) if ok else None,
    }


def http_attacks(
    deployment: Deployment,
    target: Target,
    bombs: dict[str, tuple[Path, str]],
    *,
    archive: bytes,
    on_tmpfs: bool,
    sampler_of: Callable[[], Sampler],
    quota_attacks: bool,
) -> dict[str, Any]:
    """The HTTP attacks through ``target`` (those of :data:`QUOTA_ATTACKS`, or with
    ``quota_attacks=False`` the others), each in a window of its own with the legitimate client
    on ``target``."""
    direct, data = deployment.direct, deployment.data
    database = data / "facecodec.sqlite3"
    mallory, alice = deployment.keys["mallory"], deployment.keys["alice"]
    runs: dict[str, Callable[[], dict[str, Any]]] = {
        name: (lambda path=path, kind=kind: repeated_upload(target, mallory, path, kind))
        for name, (path, kind) in bombs.items()
    }
    runs["idle_http_connections_1000"] = lambda: idle_connections(target)
    runs["concurrent_uploads"] = lambda: concurrent_uploads(target, direct, mallory, archive, data, "mallory")
    runs["held_uploads"] = lambda: held_uploads(target, mallory)
    if on_tmpfs:
        runs["full_disk"] = lambda: full_disk(target, mallory, data)
    runs["locked_database"] = lambda: locked_database(target, mallory, database)
    runs["event_streams_1000"] = lambda: streams_on_a_job(target, direct, mallory, archive)
    out: dict[str, Any] = {}
    for name, run in runs.items():
        if (name in QUOTA_ATTACKS) == quota_attacks:
            label = f"{name}@{target.name}" + ("" if deployment.name == "main" else f" ({deployment.name})")
            out[label] = window(label, sampler_of, Legitimate(target, alice), run)
    return out


def streams_on_a_job(target: Target, direct: Target, key: str, archive: bytes) -> dict[str, Any]:
    """1,000 progress-event streams on a job of the attacker's own (its build runs meanwhile)."""
    status, body = direct.call(
        "POST",
        "/v1/speakers/eve/enrolments",
        key=key,
        body=archive,
        headers={"Content-Type": "application/zip"},
    )
    if status != 202:
        return {"skipped": f"no job: {status} {body[:200]!r}"}
    job = json.loads(body)["id"]
    try:
        return event_streams(target, key, job)
    finally:
        direct.call("POST", f"/v1/jobs/{job}/cancel", key=key)
        recreate_speaker(direct, key)


def recreate_speaker(direct: Target, key: str) -> None:
    """Erase the tenant's speaker ``eve`` (its corpora with it) and make it anew."""
    direct.call("DELETE", "/v1/speakers/eve", key=key)
    direct.call(
        "POST", "/v1/speakers", key=key, body=b'{"name": "eve"}', headers={"Content-Type": "application/json"}
    )


# -- the deployment --------------------------------------------------------------------------------


def mount_tmpfs(path: Path, size_mb: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m,mode=700", "tmpfs", str(path)], capture_output=True
    )
    return done.returncode == 0


@dataclass
class Deployment:
    """One service (behind nginx where it is installed) and its tenants ``alice`` (the
    legitimate client) and ``mallory`` (the attacker), each with a speaker ``eve``."""

    name: str
    service: subprocess.Popen[bytes]
    data: Path
    targets: list[Target]
    keys: dict[str, str]

    @property
    def direct(self) -> Target:
        return self.targets[0]


def deploy(
    group: ProcessGroup, name: str, tmp: Path, certs: Path, nginx: bool, options: list[str]
) -> Deployment:
    data = tmp / name
    http_port = free_loopback_port()
    service = group.start(
        name,
        [
            *("prlimit", f"--as={4 << 30}", "--", sys.executable, "-m", "service"),
            *("--data-dir", str(data), "--port", str(http_port), "--no-zenoh", "--workers", "1"),
            *("--trusted-proxy", "127.0.0.1", "--log-level", "info", *options),
        ],
        env={"FACECODEC_ADMIN_KEY": ADMIN_KEY},
    )
    group.wait_http(service, f"http://127.0.0.1:{http_port}/healthz")
    targets = [Target("direct", http_port, None)]
    if nginx:
        proxy_port = free_loopback_port()
        group.start_nginx(
            f"nginx-{name}",
            listen=proxy_port,
            service=http_port,
            certificate=certs / "router.pem",
            private_key=certs / "router.pk8.key",
        )
        targets.append(Target("nginx", proxy_port, ssl.create_default_context(cafile=str(certs / "ca.pem"))))
    direct = targets[0]
    keys = {}
    for tenant in ("alice", "mallory"):
        body = json.dumps({"name": tenant}).encode()
        direct.call(
            "POST", "/v1/tenants", key=ADMIN_KEY, body=body, headers={"Content-Type": "application/json"}
        )
        keys[tenant] = json.loads(direct.call("POST", f"/v1/tenants/{tenant}/keys", key=ADMIN_KEY)[1])["key"]
        recreate_speaker(direct, keys[tenant])
    return Deployment(name, service, data, targets, keys)


def write_bombs(tmp: Path) -> dict[str, tuple[Path, str]]:
    print("bench-hostile: writing the attacks' archives ...", file=sys.stderr, flush=True)
    gz, zip_ = "application/gzip", "application/zip"
    return {
        "tar_long_name_1GiB": (header_bomb(tmp / "longname.tar.gz", b"L", declared=1 << 30), gz),
        "tar_pax_header_1GiB": (header_bomb(tmp / "pax.tar.gz", b"x", declared=1 << 30), gz),
        "zip_lying_end_record_100MB": (lying_zip(tmp / "lying100.zip", entries=(100 * MB) // 54), zip_),
        "zip_lying_end_record_400MB": (lying_zip(tmp / "lying400.zip", entries=(400 * MB) // 54), zip_),
        "zip_1990_nested_folders": (deep_names_zip(tmp / "deep.zip", depth=1990), zip_),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=Path("data"), help="where the demo corpus is kept")
    p.add_argument("--out", type=Path, default=Path("results/hostile.json"))
    args = p.parse_args()
    nginx = find_nginx() is not None
    tmp = Path(tempfile.mkdtemp(prefix="facecodec-hostile-"))
    on_tmpfs = mount_tmpfs(tmp / "main", 1024)
    archive = pack_corpus_archive(ensure_demo_corpus(args.data, "demo-a").root, sequences=False)
    bombs = write_bombs(tmp)
    out: dict[str, Any] = {
        "service_data_on_tmpfs": on_tmpfs,
        "corpus_upload_bytes": len(archive),
        "nginx": "in front" if nginx else "not installed: the attacks ran straight at uvicorn only",
        "attacks": {},
    }
    certs = tmp / "certs"
    subprocess.run(
        ["bash", str(ROOT / "deploy" / "make-test-ca.sh"), str(certs)], check=True, capture_output=True
    )
    users = tmp / "users.txt"
    users.write_text("decoder-acme:d-acme\n")
    try:
        with ProcessGroup(tmp / "logs", drop_env_prefix="FACECODEC_") as group:
            # "main": the bombs, idle connections, streams, full disk and locked database (a
            # quota of 1 GB, so that the 400 MB archives reach the parser); "quota": the quota
            # attacks (5 MB, as the outside test; 10 uploads at once allowed, so that only the
            # quota decides).
            main_ = deploy(group, "main", tmp, certs, nginx, ["--tenant-quota-mb", "1024"])
            quota = deploy(
                group,
                "quota",
                tmp,
                certs,
                nginx,
                [
                    "--tenant-quota-mb",
                    str(QUOTA_MB),
                    "--upload-idle-timeout",
                    "5",
                    "--max-uploads-per-tenant",
                    "10",
                ],
            )
            routers: dict[str, int] = {}
            router_ports: dict[str, int] = {}
            for kind in ["python"] + (["zenohd"] if find_zenohd() else []):
                port = free_loopback_port()
                config = router_config(
                    ["acme"], listen=[f"tcp/127.0.0.1:{port}"], users=str(users), tls=False
                )
                routers[kind] = group.start_router(f"router-{kind}", config, port=port, kind=kind).pid
                router_ports[kind] = port
            attacks = out["attacks"]
            for deployment in (main_, quota):
                sampler_of = partial(Sampler, deployment.service.pid, routers)
                for target in deployment.targets:
                    attacks.update(
                        http_attacks(
                            deployment,
                            target,
                            bombs,
                            archive=archive,
                            on_tmpfs=on_tmpfs and deployment is main_,
                            sampler_of=sampler_of,
                            quota_attacks=deployment is quota,
                        )
                    )
            sampler_of = partial(Sampler, main_.service.pid, routers)
            for kind, port in router_ports.items():
                attacks[f"router_half_open_1000@{kind}"] = window(
                    f"router half-open ({kind})", sampler_of, None, lambda port=port: router_logins(port)
                )
            logs = group.log("main") + group.log("quota")
            out["service_log_tracebacks"] = logs.count("Traceback")
            out["service_log_lines"] = len(logs.splitlines())
    finally:
        if on_tmpfs:
            subprocess.run(["umount", "-l", str(tmp / "main")], check=False)
        shutil.rmtree(tmp, ignore_errors=True)
    out["targets"] = judge(out)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out["targets"], indent=2))
    return 0


def judge(out: dict[str, Any]) -> dict[str, Any]:
    """Each target of issue 25, met or not, with the worst figure."""
    attacks = out["attacks"].values()
    peaks = [a.get("peak_rss_mb", {}) for a in attacks]
    legit = [a["legitimate"] for a in attacks if "legitimate" in a]
    codes = Counter()
    for a in attacks:
        codes.update(a.get("status_codes", {}))
        codes.update(a.get("legitimate", {}).get("status_codes", {}))
    worst_p99 = max((entry["p99_s"] or 0.0 for entry in legit), default=None)
    largest = max((a.get("largest_body_bytes", 0) for a in attacks), default=0)
    service_peak = max((p.get("service_mb", 0.0) for p in peaks), default=0.0)
    with_children = max((p.get("service_and_validating_children_mb", 0.0) for p in peaks), default=0.0)
    logins = [a["logins_within_2s"] for a in attacks if "logins_within_2s" in a]
    return {
        "service_rss_at_most_500_mb": {"worst_mb": round(service_peak, 1), "met": service_peak <= 500},
        "service_and_children_at_most_1_gb": {
            "worst_mb": round(with_children, 1),
            "met": with_children <= 1024,
        },
        "legitimate_p99_within_1_s": {
            "worst_s": worst_p99,
            "met": worst_p99 is not None and worst_p99 <= 1.0,
        },
        "no_500_and_no_traceback": {
            "500s": codes.get("500", 0),
            "tracebacks": out.get("service_log_tracebacks"),
            "met": codes.get("500", 0) == 0 and out.get("service_log_tracebacks") == 0,
        },
        "quota_never_exceeded": {
            "met": not any(a.get("quota_exceeded") for a in attacks),
        },
        "error_bodies_under_8_kb": {"largest_bytes": largest, "met": largest < 8192},
        "router_19_of_20_logins_within_2_s": {
            "worst": min(logins, default=None),
            "met": bool(logins) and min(logins) >= 19,
        },
    }


if __name__ == "__main__":
    sys.exit(main())
