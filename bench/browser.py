"""`make bench-browser`: the meeting page in headless Chromium -> results/browser.json.

One machine (2 cores) runs everything: the deployment launcher's router (mutual TLS, the tenant's
ACL), the service behind nginx, the tenant's zenoh bridge, Debian's Chromium (``--disable-gpu``:
WebGL2 on SwiftShader) with the page, and the **replayers**: the real encoder's publishing path
(``encoder.process.EncoderLoop``: sealing with the room's keys, signatures, presence, key-frame,
hash and sign queryables, one zenoh session per speaker with its own device certificate) fed
with the speakers' pre-tracked ``conversation`` parameters instead of the tracker, so that the
cores measure transport, decoding and rendering, not tracking (as ``bench/meeting.py``).

Measured for 1, 4 and 16 speakers (the 16 models of ``bench/meeting.py``, each enrolled through
the service): frames shown per second per speaker (a frame counts when it is presented in an
animation frame after ``gl.finish``), per-delegate decode (SFrame open and wire decode), texture
(the texture image of ``alpha``) and render (WebGL2 draw and its share of ``gl.finish``) ms,
glass to glass (capture timestamp to presentation), the page's JS heap and Chromium's memory.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.meeting import MEETING_SPEAKERS  # noqa: E402

TENANT = "bench"
WARMUP_S = 8.0
MEASURE_S = 12.0


@dataclass(frozen=True, slots=True)
class Replayed:
    """What :class:`ReplayTracker` gives the encoder loop for each frame (the tracker's answer)."""

    published: Any
    lost: bool = False
    confidence: float = 1.0
    reinitialised: bool = False


class ReplayTracker:
    """Stands in for the tracker: the next row of pre-tracked parameters ``(frames, k + 6)``."""

    def __init__(self, params: np.ndarray, phase: int) -> None:
        self.params, self.frame = params, phase

    def track(self, image: Any) -> Replayed:
        from proto.parameters import FaceParameters

        row = self.params[self.frame % len(self.params)]
        self.frame += 1
        return Replayed(published=FaceParameters.from_vector(row))


def role_replay(args: argparse.Namespace) -> int:
    """Publish each ``--speaker name,model,params,key_file,zenoh_config`` at 25 fps for
    ``--duration`` s through the encoder's own loop."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from encoder.process import EncoderLoop, EncoderOptions
    from encoder.sources import CapturedFrame
    from proto.signing import public_key_bytes
    from transport.artifact_files import load_artifact
    from transport.config import zenoh_config
    from transport.room_keys import RoomKeyClient, RoomKeyWatcher
    from transport.session import open_zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    loops, watchers, sessions = [], [], []
    image = np.zeros((2, 2, 3), np.uint8)
    try:
        for i, spec in enumerate(args.speaker):
            name, model_file, params_file, key_file, config_file = spec.split(",")
            model = load_artifact(Path(model_file))
            signing = Ed25519PrivateKey.generate()
            client = RoomKeyClient(
                args.service_url,
                api_key=Path(key_file).read_text().strip(),
                tenant=TENANT,
                room=args.room,
                participant=f"replay-{name}",
                speaker=name,
                signing_key=public_key_bytes(signing),
            )
            watcher = RoomKeyWatcher(client, first=client.join()).start()
            watchers.append(watcher)
            session_cm = open_zenoh(
                zenoh_config(mode="client", connect=[args.connect], config_file=config_file)
            )
            session = session_cm.__enter__()
            sessions.append(session_cm)
            options = EncoderOptions(tenant=TENANT, room=args.room, speaker=name, fps=25.0)
            loop = EncoderLoop(
                session,
                model=model,
                options=options,
                room_keys=lambda w=watcher: w.latest,
                signing_key=signing,
            )
            loop.tracker = ReplayTracker(np.load(params_file), phase=7 * i)  # type: ignore[assignment]
            loops.append(loop)
        period = 1 / 25.0
        start = time.monotonic()
        frame = 0
        while not stop.is_set() and time.monotonic() - start < args.duration:
            delay = start + frame * period - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            now_us = time.time_ns() // 1000
            for loop in loops:
                loop.step(CapturedFrame(image=image, capture_us=now_us, index=frame))
            frame += 1
        elapsed = time.monotonic() - start
        print(
            json.dumps(
                {
                    "frames_per_speaker": frame,
                    "seconds": round(elapsed, 3),
                    "cpu_cores": round(time.process_time() / elapsed, 3),
                }
            ),
            flush=True,
        )
    finally:
        for loop in loops:
            loop.close()
        for cm in sessions:
            cm.__exit__(None, None, None)
        for watcher in watchers:
            watcher.close()
    return 0


def _deployment(tmp: Path, speakers: list[str]) -> Path:
    lines = [
        f'[meeting]\ntenant = "{TENANT}"\nroom = "b1"\nrun_dir = "run"',
        '[restart]\npolicy = "on-failure"',
        '[router]\nkind = "python"\nport = 0',
        f"[service]\nport = 0\nhttps = true\nhttps_port = 0\ndata_dir = {json.dumps(str(tmp / 'service'))}",
        "[browser]\nenabled = true",
    ]
    # Each speaker gets its device certificate and its ACL; no encoder process is started (its
    # key file is never written): the replayers publish in their place.
    lines += [f'[[encoder]]\nspeaker = "{s}"\nkey_file = "never/{s}.key"' for s in speakers]
    path = tmp / "meeting.toml"
    path.write_text("\n\n".join(lines) + "\n")
    return path


def _process_kind(cmdline: list[bytes]) -> str | None:
    """Which part of the bench a process is, from its command line (None: not ours)."""
    if not cmdline or not cmdline[0]:
        return None
    # Chromium's children rewrite their command line into one string: look for words in it.
    text = b" ".join(cmdline)
    exe = Path(text.split(b" ")[0].decode(errors="replace")).name
    if "chromium" in exe or "chrome" in exe:
        kind = re.search(rb"--type=([\w-]+)", text)
        sub = re.search(rb"--utility-sub-type=([\w.]+)", text)
        name = kind.group(1).decode() if kind else "browser"
        return f"chromium {name}" + (f" {sub.group(1).decode().split('.')[0]}" if sub else "")
    if exe.startswith("zenohd"):
        return "zenoh router"
    if exe.startswith("zenoh-bridge"):
        return "zenoh bridge"
    if exe.startswith("nginx"):
        return "nginx"
    if b"drive.mjs" in text:
        return "page driver (node)"
    if b"bench/browser.py replay" in text:
        return "replayers"
    if b"transport.router" in text:
        return "zenoh router"
    if b"facecodec-service" in text or b"service.cli" in text or b"uvicorn" in text:
        return "service"
    return None


def _processes() -> dict[int, tuple[str, int, int]]:
    """Every process of the bench: pid -> (kind, CPU clock ticks so far, resident kB)."""
    out = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            kind = _process_kind((proc / "cmdline").read_bytes().split(b"\0"))
            if kind is None:
                continue
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
            status = (proc / "status").read_text().splitlines()
            rss = next((int(x.split()[1]) for x in status if x.startswith("VmRSS:")), 0)
        except (OSError, IndexError, ValueError):
            continue
        out[int(proc.name)] = (kind, int(fields[11]) + int(fields[12]), rss)
    return out


def _machine_ticks() -> tuple[int, int]:
    """The machine's (busy, total) CPU clock ticks so far (/proc/stat)."""
    values = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]
    return sum(values) - idle, sum(values)


def _cpu_cores_by_kind(
    before: dict[int, tuple[str, int, int]], after: dict[int, tuple[str, int, int]], wall_s: float
) -> dict[str, float]:
    """Cores each kind of process used between two snapshots (processes alive at both)."""
    hz = os.sysconf("SC_CLK_TCK")
    cores: dict[str, float] = {}
    for pid, (kind, ticks, _) in after.items():
        if pid in before and before[pid][0] == kind:
            cores[kind] = cores.get(kind, 0.0) + (ticks - before[pid][1]) / hz / wall_s
    return {k: round(v, 3) for k, v in sorted(cores.items(), key=lambda kv: -kv[1])}


def _chromium_memory_mb(processes: dict[int, tuple[str, int, int]]) -> float:
    """The resident memory of every Chromium process (MB)."""
    return round(sum(rss for kind, _, rss in processes.values() if kind.startswith("chromium")) / 1024, 1)


def _median(values: list[float]) -> float | None:
    clean = [v for v in values if v is not None]
    return round(float(np.median(clean)), 3) if clean else None


def measure(ctx: dict[str, Any], n: int) -> dict[str, Any]:
    """N replayed speakers in a room of their own, the page joined first."""
    from launch.browser import BrowserPage

    room = f"b{n}"
    speakers = ctx["speakers"][:n]
    page = BrowserPage(
        f"{ctx['page_origin']}/meet/?tenant={TENANT}&room={room}#key={ctx['tenant_key']}",
        console_log=ctx["tmp"] / f"page-{n}.log",
    )
    replay = None
    try:
        deadline = time.monotonic() + 60
        while (page.eval("window.facecodec && window.facecodec.stats().status") or "") != "connected":
            if time.monotonic() > deadline:
                raise RuntimeError("the page did not connect")
            time.sleep(0.3)
        args = [sys.executable, __file__, "replay", "--room", room, "--connect", ctx["router"]]
        args += ["--service-url", ctx["service_url"], "--duration", str(WARMUP_S + MEASURE_S + 6)]
        for s in speakers:
            args += ["--speaker", ",".join(str(x) for x in ctx["sources"][s])]
        replay = ctx["group"].start(f"replay-{n}", args, env={"SSL_CERT_FILE": str(ctx["ca"])})
        time.sleep(WARMUP_S)
        first = page.eval("window.facecodec.samples(0).next")
        before = page.eval("window.facecodec.stats()")
        processes_before, machine_before = _processes(), _machine_ticks()
        t0 = time.monotonic()
        time.sleep(MEASURE_S)
        after = page.eval("window.facecodec.stats()")
        wall = time.monotonic() - t0
        processes_after, machine_after = _processes(), _machine_ticks()
        samples = page.eval(f"window.facecodec.samples({first}).samples")
        # Where the page's main thread goes (the DevTools profiler, 3 s).
        profile = page.profile(3.0)
        heap = page.eval("window.facecodec.memory()")
        chromium_mb = _chromium_memory_mb(processes_after)
        replay.wait(timeout=60)
        replayed = json.loads(ctx["group"].log(f"replay-{n}").strip().splitlines()[-1])
    finally:
        if replay is not None and replay.poll() is None:
            ctx["group"].stop(replay)
        page.close()
    per = {}
    for s in speakers:
        a, b = after["speakers"].get(s, {}), before["speakers"].get(s, {})
        per[s] = {
            "shown_fps": round((a.get("shown", 0) - b.get("shown", 0)) / wall, 2),
            "decode_ms": a.get("decodeMs"),
            "texture_ms": a.get("textureMs"),
            "render_ms": a.get("renderMs"),
            "rejected": a.get("rejected"),
            "dropped": a.get("dropped"),
        }
    glass = [g for _, g in samples]
    return {
        "speakers": n,
        # Where an animation frame goes (medians over the page's last 250): the interval
        # between two, the CPU side of drawing, and gl.finish.
        "animation_frame_interval_ms": after.get("animationFrameMs"),
        "draw_cpu_ms_per_animation_frame": after.get("drawMs"),
        "gl_finish_ms_per_animation_frame": after.get("finishMs"),
        "shown_fps_per_speaker_min": min(p["shown_fps"] for p in per.values()),
        "shown_fps_per_speaker_median": _median([p["shown_fps"] for p in per.values()]),
        "decode_ms_median": _median([p["decode_ms"] for p in per.values()]),
        "texture_ms_median": _median([p["texture_ms"] for p in per.values()]),
        "render_ms_median": _median([p["render_ms"] for p in per.values()]),
        "glass_to_glass_ms_p50": round(float(np.percentile(glass, 50)), 1) if glass else None,
        "glass_to_glass_ms_p99": round(float(np.percentile(glass, 99)), 1) if glass else None,
        "frames_measured": len(glass),
        "page_js_heap_mb": None if heap is None else round(heap / 1e6, 1),
        "chromium_rss_mb": chromium_mb,
        "replayer_cpu_cores": replayed["cpu_cores"],
        # Where the machine's cores go in the window: each kind of process, and the machine.
        "cpu_cores_by_process": _cpu_cores_by_kind(processes_before, processes_after, wall),
        "machine_busy_cores": round(
            (os.cpu_count() or 1)
            * (machine_after[0] - machine_before[0])
            / max(machine_after[1] - machine_before[1], 1),
            3,
        ),
        "main_thread_profile_3s": profile,
        "per_speaker": per,
    }


def prepare_speakers(ctx: dict[str, Any], data: Path) -> None:
    """Enrol the 16 speakers through the service; each one's replay source."""
    from encoder.appearance.training import known_parameters
    from encoder.demo.generate import ensure_demo_corpus
    from launch.certificates import write_private
    from launch.demo import Http, enrol
    from transport.artifact_files import load_artifact

    tenant = Http(ctx["service_port"], ctx["tenant_key"])
    corpora = {s: ensure_demo_corpus(data, s) for s in ctx["speakers"]}
    names = list(corpora)
    for at in range(0, len(names), 6):  # the service queues 8 builds at most (its default)
        enrol(tenant, {s: corpora[s] for s in names[at : at + 6]})
    for s, corpus in corpora.items():
        model_file = ctx["tmp"] / f"{s}.fcmodel"
        request = urllib.request.Request(
            f"{tenant.base}/v1/speakers/{s}/models/current",
            headers={"Authorization": f"Bearer {tenant.token}"},
        )
        with urllib.request.urlopen(request, timeout=60) as r:
            model_file.write_bytes(r.read())
        model = load_artifact(model_file)
        seq = corpus.sequences[0]
        params = ctx["tmp"] / f"{s}-params.npy"
        np.save(params, np.hstack([known_parameters(model, seq.points), seq.poses]))
        key = write_private(
            ctx["tmp"] / f"{s}.key", tenant.json("POST", f"/v1/speakers/{s}/keys")["key"].encode()
        )
        ctx["sources"][s] = (s, model_file, params, key, ctx["files"].client_configs[f"encoder-{s}"])


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("role", nargs="?", default="bench", choices=("bench", "replay"))
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/browser.json"))
    parser.add_argument("--room", default="b1")
    parser.add_argument("--connect", default="")
    parser.add_argument("--service-url", default="")
    parser.add_argument("--speaker", action="append", default=[])
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--counts", default="1,4,16")
    args = parser.parse_args()
    if args.role == "replay":
        return role_replay(args)

    import tempfile

    from launch.demo import Http
    from launch.deployment import load_deployment, prepare
    from launch.supervisor import running_deployment

    speakers = list(MEETING_SPEAKERS)
    result: dict[str, Any] = {"speakers": speakers}
    with tempfile.TemporaryDirectory(prefix="bench-browser-") as name:
        tmp = Path(name)
        deployment = load_deployment(_deployment(tmp, speakers))
        files = prepare(deployment)
        with running_deployment(deployment, files, poll_s=0.3) as supervisor:
            admin = Http(files.service_port, files.admin_key.read_text().strip())
            admin.json("POST", "/v1/tenants", {"name": TENANT})
            ctx: dict[str, Any] = {
                "tmp": tmp,
                "speakers": speakers,
                "sources": {},
                "files": files,
                "service_port": files.service_port,
                "tenant_key": admin.json("POST", f"/v1/tenants/{TENANT}/keys")["key"],
                "router": files.router_endpoint,
                "service_url": files.service_url,
                "page_origin": files.service_url,
                "ca": files.ca_certificate,
                "group": supervisor.group,
            }
            print("enrolling the 16 speakers through the service ...", flush=True)
            prepare_speakers(ctx, args.data)
            result["runs"] = {}
            for n in (int(x) for x in args.counts.split(",")):
                result["runs"][str(n)] = measure(ctx, n)
                summary = {k: v for k, v in result["runs"][str(n)].items() if k != "per_speaker"}
                print(f"N={n}: {summary}", flush=True)
    runs = result["runs"]
    result["targets"] = {
        "shown_fps_per_speaker_16": {
            "target": 24.5,
            "measured": runs.get("16", {}).get("shown_fps_per_speaker_min"),
        },
        "glass_to_glass_p99_ms_1": {"target": 50, "measured": runs.get("1", {}).get("glass_to_glass_ms_p99")},
    }
    result["machine"] = {"cores": os.cpu_count(), "chromium": "--headless --disable-gpu (SwiftShader WebGL2)"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"browser -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
