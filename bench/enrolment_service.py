"""`make bench-service`: the enrolment service under uvicorn, measured from outside ->
results/service.json.

Starts ``facecodec-service`` (SQLite, loopback HTTP and zenoh ports, 2 build workers) in a
subprocess and measures

- ``enrol_build_s``: wall clock from the start of the upload of the demo speaker's visemes (zip)
  to the job's ``succeeded``, polled every 0.1 s;
- ``model_fetch_ms_p50`` (and p99) of the current model, over HTTP (one keep-alive connection)
  and over zenoh (a peer session connected to the service's), 50 fetches each;
- ``requests_per_s`` of ``GET /v1/speakers/{id}`` with 16 concurrent clients (threads with a
  keep-alive connection each) for 5 s, in this same process: on 2 cores the clients compete with
  the server for CPU, so this is a lower bound;
- ``build_peak_rss_mb``: the build process's peak memory for the demo corpus (from the job log);
- ``memory_bombs``: the corpora that took the service to 12.9 GB, 96 GiB or 3.1 GB before issue
  16 (fx = 12000, a pose at tz = 0, a 4000x4000 image): the answer, its time, and the growth of
  the service's resident memory;
- ``cancel_s``: from the cancel request of a running build to its working directory gone (its
  process killed);
- ``slow_connections``: ``GET /healthz`` while 300 clients hold connections open with unfinished
  headers, straight to uvicorn and through ``deploy/nginx/`` (when Debian's nginx is installed):
  the answer and its time (timeout 10 s).
"""

from __future__ import annotations

import argparse
import http.client
import json
import secrets
import socket
import ssl
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from encoder.corpus import pack_corpus_archive
from encoder.demo.generate import ensure_demo_corpus
from launch.processes import ProcessGroup, find_nginx
from proto.keys import model_key
from transport.config import free_loopback_port, zenoh_config


class Client:
    def __init__(self, port: int, token: str) -> None:
        self.conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
        self.auth = {"Authorization": f"Bearer {token}"}

    def call(
        self, method: str, path: str, body: bytes | None = None, ctype: str | None = None
    ) -> tuple[int, bytes]:
        headers = dict(self.auth)
        if ctype:
            headers["Content-Type"] = ctype
        self.conn.request(method, path, body=body, headers=headers)
        r = self.conn.getresponse()
        return r.status, r.read()

    def json(self, method: str, path: str, value: Any = None) -> Any:
        status, body = self.call(
            method, path, None if value is None else json.dumps(value).encode(), "application/json"
        )
        if status >= 300:
            raise RuntimeError(f"{method} {path}: {status} {body[:200]!r}")
        return json.loads(body) if body else None


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/service.json"))
    args = parser.parse_args()
    corpus = ensure_demo_corpus(args.data, "demo-a")
    upload = pack_corpus_archive(corpus.root, sequences=False)
    http_port, zenoh_port = free_loopback_port(), free_loopback_port()
    admin_key = secrets.token_urlsafe(32)
    with (
        tempfile.TemporaryDirectory(prefix="bench-service-") as tmp,
        ProcessGroup(Path(tmp) / "logs", drop_env_prefix="FACECODEC_") as procs,
    ):
        proc = procs.start_module(
            "service",
            "service",
            "--data-dir",
            str(Path(tmp) / "data"),
            "--port",
            str(http_port),
            "--zenoh-listen",
            f"tcp/127.0.0.1:{zenoh_port}",
            "--log-level",
            "warning",
            env={"FACECODEC_ADMIN_KEY": admin_key},
        )
        procs.wait_http(proc, f"http://127.0.0.1:{http_port}/healthz")
        result = run(http_port, zenoh_port, admin_key, upload)
        result.update(hostile(http_port, admin_key, corpus.root, Path(tmp), proc.pid, upload))
        result["slow_connections"] = slow_connections(procs, http_port, Path(tmp))
    result["upload_bytes"] = len(upload)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    fetch = result["model_fetch_ms_p50"]
    print(
        f"service: enrol+build {result['enrol_build_s']:.1f} s, model fetch p50 HTTP "
        f"{fetch['http']:.1f} ms / zenoh {fetch['zenoh']:.1f} ms, "
        f"{result['requests_per_s']:.0f} GET/s with 16 clients -> {args.out}"
    )


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def hostile(
    http_port: int, admin_key: str, corpus_root: Path, tmp: Path, pid: int, upload: bytes
) -> dict[str, Any]:
    """The memory-bomb corpora and a cancelled build (see the module docstring)."""
    import shutil

    import cv2

    def bomb(name: str, change: Any) -> bytes:
        folder = tmp / f"bomb-{name}"
        shutil.copytree(corpus_root, folder)
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["sequences"] = []
        change(folder, manifest)
        (folder / "manifest.json").write_text(json.dumps(manifest))
        return pack_corpus_archive(folder, sequences=False)

    def focal(folder: Path, manifest: dict[str, Any]) -> None:
        manifest["camera"]["fx"] = 12000.0

    def depth(folder: Path, manifest: dict[str, Any]) -> None:
        path = folder / manifest["visemes"]["poses"]
        poses = np.load(path)
        poses[0, 2] = 0.0
        np.save(path, poses)

    def image(folder: Path, manifest: dict[str, Any]) -> None:
        big = np.zeros((4000, 4000, 3), np.uint8)
        for name in manifest["visemes"]["images"]:
            cv2.imwrite(str(folder / name), big)

    admin = Client(http_port, admin_key)
    admin.json("POST", "/v1/tenants", {"name": "hostile"})
    client = Client(http_port, admin.json("POST", "/v1/tenants/hostile/keys")["key"])
    client.json("POST", "/v1/speakers", {"name": "eve"})
    bombs: dict[str, Any] = {}
    for name, change in (("fx_12000", focal), ("pose_tz_0", depth), ("image_4000x4000", image)):
        data = bomb(name, change)
        before = rss_mb(pid)
        t = time.perf_counter()
        status, body = client.call("POST", "/v1/speakers/eve/enrolments", data, "application/zip")
        seconds = time.perf_counter() - t
        bombs[name] = {
            "status": status,
            "request_s": round(seconds, 3),
            "service_rss_growth_mb": round(rss_mb(pid) - before, 1),
            "message": json.loads(body).get("detail") if body else None,
        }
    # Cancel a running build: time until its working directory is gone.
    status, body = client.call("POST", "/v1/speakers/eve/enrolments", upload, "application/zip")
    if status != 202:
        raise RuntimeError(f"enrolment refused: {status} {body[:300]!r}")
    job = json.loads(body)["id"]
    for _ in range(600):  # bounded: 60 s
        if client.json("GET", f"/v1/jobs/{job}")["stage"] not in ("queued", "reading corpus"):
            break
        time.sleep(0.1)
    work = tmp / "data" / "work"
    t = time.perf_counter()
    client.json("POST", f"/v1/jobs/{job}/cancel")
    for _ in range(1000):  # bounded: 10 s
        if not any(work.iterdir()):
            break
        time.sleep(0.01)
    return {"memory_bombs": bombs, "cancel_s": round(time.perf_counter() - t, 3)}


def slow_connections(procs: ProcessGroup, http_port: int, tmp: Path, n: int = 300) -> dict[str, Any]:
    """``/healthz`` with ``n`` stalled clients, direct and through nginx (see the docstring)."""
    import urllib.request

    def probe(port: int, tls: ssl.SSLContext | None = None) -> dict[str, Any]:
        stalled = []
        try:
            for _ in range(n):
                s = socket.create_connection(("127.0.0.1", port), timeout=5)
                if tls is not None:
                    s = tls.wrap_socket(s, server_hostname="localhost")
                s.sendall(b"GET /healthz HTTP/1.1\r\nHost: slow\r\nX-Slow: ")
                stalled.append(s)
            t = time.perf_counter()
            scheme = "https" if tls else "http"
            try:
                with urllib.request.urlopen(
                    f"{scheme}://127.0.0.1:{port}/healthz", timeout=10, context=tls
                ) as r:
                    status: int | str = r.status
            except OSError as exc:
                status = f"failed: {exc}"
            return {"status": status, "seconds": round(time.perf_counter() - t, 3)}
        finally:
            for s in stalled:
                s.close()

    out: dict[str, Any] = {"stalled_clients": n, "direct": probe(http_port)}
    if find_nginx() is None:
        out["nginx"] = "not installed"
        return out
    certs = tmp / "certs"
    make_ca = Path(__file__).resolve().parents[1] / "deploy" / "make-test-ca.sh"
    subprocess.run(["bash", str(make_ca), str(certs)], check=True, capture_output=True)
    port = free_loopback_port()
    proxy = procs.start_nginx(
        "nginx",
        listen=port,
        service=http_port,
        certificate=certs / "router.pem",
        private_key=certs / "router.pk8.key",
    )
    out["through_nginx"] = probe(port, ssl.create_default_context(cafile=str(certs / "ca.pem")))
    procs.stop(proxy)
    return out


def run(http_port: int, zenoh_port: int, admin_key: str, upload: bytes) -> dict[str, Any]:
    import zenoh

    admin = Client(http_port, admin_key)
    admin.json("POST", "/v1/tenants", {"name": "bench"})
    key = admin.json("POST", "/v1/tenants/bench/keys")["key"]
    tenant = Client(http_port, key)
    tenant.json("POST", "/v1/speakers", {"name": "demo-a"})

    t0 = time.perf_counter()
    status, body = tenant.call("POST", "/v1/speakers/demo-a/enrolments", upload, "application/zip")
    if status != 202:
        raise RuntimeError(f"enrolment refused: {status} {body[:300]!r}")
    job = json.loads(body)["id"]
    for _ in range(6000):  # bounded: 10 minutes
        state = tenant.json("GET", f"/v1/jobs/{job}")
        if state["state"] not in ("queued", "running"):
            break
        time.sleep(0.1)
    enrol_build_s = time.perf_counter() - t0
    if state["state"] != "succeeded":
        raise RuntimeError(f"build {state['state']}: {state['error']}")

    http_ms = []
    for _ in range(50):
        t = time.perf_counter()
        status, artifact = tenant.call("GET", "/v1/speakers/demo-a/models/current")
        http_ms.append(1000 * (time.perf_counter() - t))
    zenoh_ms = []
    with zenoh.open(zenoh_config(mode="peer", connect=[f"tcp/127.0.0.1:{zenoh_port}"])) as session:
        time.sleep(0.5)
        key_expr = model_key("bench", "demo-a", "current")
        for _ in range(50):
            t = time.perf_counter()
            replies = [r for r in session.get(key_expr, timeout=10.0) if r.ok]
            zenoh_ms.append(1000 * (time.perf_counter() - t))
            if not replies or replies[0].ok.payload.to_bytes() != artifact:
                raise RuntimeError("zenoh fetch returned a different model")

    counts = [0] * 16
    stop = threading.Event()

    def hammer(i: int) -> None:
        client = Client(http_port, key)
        while not stop.is_set():
            status, _ = client.call("GET", "/v1/speakers/demo-a")
            if status != 200:
                raise RuntimeError(f"GET speaker: {status}")
            counts[i] += 1

    threads = [threading.Thread(target=hammer, args=(i,)) for i in range(16)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    time.sleep(5.0)
    stop.set()
    for th in threads:
        th.join(timeout=30)
    elapsed = time.perf_counter() - t
    return {
        "enrol_build_s": round(enrol_build_s, 2),
        "model_bytes": len(artifact),
        "model_fetch_ms_p50": {
            "http": round(float(np.median(http_ms)), 2),
            "zenoh": round(float(np.median(zenoh_ms)), 2),
        },
        "model_fetch_ms_p99": {
            "http": round(float(np.percentile(http_ms, 99)), 2),
            "zenoh": round(float(np.percentile(zenoh_ms, 99)), 2),
        },
        "requests_per_s": round(sum(counts) / elapsed, 1),
        "concurrent_clients": 16,
        "build_peak_rss_mb": float(state["log"].split("peak memory ")[1].split(" MB")[0]),
        "quality": state["report"],
    }


if __name__ == "__main__":
    main()
