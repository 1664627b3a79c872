"""`make bench-meeting`: transport and decoding at meeting scale -> results/meeting.json.

Roles (this script runs them as separate processes, through one ``facecodec-router``):

- ``replay``: N speakers' pre-tracked parameter streams (the demo speakers' ``conversation``
  ground-truth parameters; speaker i is demo-a, demo-b, demo-a, ... with its own model, one
  phase per speaker) encoded and published at 25 fps with real
  capture timestamps, each speaker with its presence token, info and key-frame queryables: they
  stand in for encoders, so that the 2 cores measure transport and decoding, not tracking.
- the real ``facecodec-decoder`` joins the room (its model cache pre-filled) and records every
  frame; latency is capture timestamp to end of rendering.
- ``count``: a bare subscriber counting messages and sequence gaps (the 200-speaker router load).

Measured: for N = 1, 4, 16 replayed speakers and one decoder, ``latency_ms_p50``/``p99``,
``frames_lost``, ``decoder_fps`` and CPU per process; one router carrying 200 replayed speakers to
a subscriber for 10 s (messages per second, loss); the decoder's delegate rendering throughput
alone; and glass-to-glass latency for one speaker with tracking included (a real encoder on the
demo camera), broken down into tracking, transport and decoding+rendering.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from decoder.recording import read_records
from launch.processes import ProcessGroup, executable
from proto.parameters import FaceParameters
from transport.config import free_loopback_port

ROOT = Path(__file__).resolve().parents[1]
TENANT = "bench"
#: The 16 different replayed speakers (speaker i of a room of N has model i): the demo speakers,
#: then the family's development, test and meeting speakers.
MEETING_SPEAKERS = (
    "demo-a",
    "demo-b",
    "dev-1001",
    "dev-1002",
    "dev-1003",
    "dev-1004",
    "test-5201",
    "test-5202",
    "test-5203",
    "test-5204",
    "test-5205",
    "test-5206",
    "meet-7001",
    "meet-7002",
    "meet-7003",
    "meet-7004",
)
#: (model file, parameters .npy of shape (frames, k + 6)) per replayed speaker model.
Sources = list[tuple[Path, Path]]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# -- roles run as subprocesses ---------------------------------------------------------------------
def role_replay(args: argparse.Namespace) -> int:
    import zenoh

    from proto.keys import RoomKeys
    from proto.speaker import quantisation_steps
    from proto.stream import StreamEncoder
    from transport.artifact_files import load_artifact
    from transport.config import zenoh_config

    if len(args.model_file) != len(args.params) or not args.model_file:
        raise SystemExit("replay: give --model-file and --params in pairs")
    sources = [(load_artifact(m), np.load(p)) for m, p in zip(args.model_file, args.params, strict=True)]
    keys = RoomKeys(TENANT, args.room)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    names = [f"spk-{i:03d}" for i in range(args.n)]
    with zenoh.open(zenoh_config(mode="client", connect=[args.connect])) as session:
        speakers = []
        declared: list[Any] = []
        for i, name in enumerate(names):
            model, params = sources[i % len(sources)]  # params: (frames, k + 6)
            stream = StreamEncoder(
                model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25.0
            )
            wanted = threading.Event()

            def on_key(query: Any, wanted: threading.Event = wanted, name: str = name) -> None:
                with query:
                    wanted.set()
                    query.reply(keys.keyframe(name), b"ok")

            info = json.dumps(
                {"tenant": TENANT, "speaker": name, "model_version": model.version_id, "fps": 25.0}
            )

            def on_info(query: Any, info: str = info, name: str = name) -> None:
                with query:
                    query.reply(keys.info(name), info)

            pub = session.declare_publisher(keys.params(name))
            declared += [pub]
            if not args.bare:
                declared += [
                    session.declare_queryable(keys.keyframe(name), on_key),
                    session.declare_queryable(keys.info(name), on_info),
                    session.liveliness().declare_token(keys.presence(name)),
                ]
            speakers.append((stream, wanted, pub, params, (7 * i) % len(params)))
        time.sleep(args.warmup)
        period = 1 / 25.0
        start = time.monotonic()
        frame = 0
        while not stop.is_set() and time.monotonic() - start < args.duration:
            due = start + frame * period
            delay = due - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            now_us = time.time_ns() // 1000
            for stream, wanted, pub, params, phase in speakers:
                if wanted.is_set():
                    wanted.clear()
                    stream.request_key_frame()
                p = params[(phase + frame) % len(params)]
                pub.put(stream.encode(FaceParameters.from_vector(p), timestamp_us=now_us))
            frame += 1
        for thing in reversed(declared):
            thing.undeclare()
    elapsed = time.monotonic() - start
    print(
        json.dumps(
            {
                "frames_per_speaker": frame,
                "seconds": round(elapsed, 3),
                "speakers": args.n,
                "cpu_cores": round(time.process_time() / elapsed, 3),
            }
        ),
        flush=True,
    )
    return 0


def role_count(args: argparse.Namespace) -> int:
    import zenoh

    from transport.config import zenoh_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    counts: dict[str, int] = {}
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        with lock:
            counts[key] = counts.get(key, 0) + 1

    with zenoh.open(zenoh_config(mode="client", connect=[args.connect])) as session:
        sub = session.declare_subscriber(f"facecodec/{TENANT}/rooms/{args.room}/*/params", on_sample)
        stop.wait(args.duration)
        sub.undeclare()
    with lock:
        total = sum(counts.values())
    print(json.dumps({"messages": total, "speakers_seen": len(counts)}), flush=True)
    return 0


# -- the benchmark ----------------------------------------------------------------------------------
class Run(ProcessGroup):
    """This benchmark's processes (:class:`launch.processes.ProcessGroup`): one thread of
    OpenMP/BLAS each, logs in ``tmp``."""

    def __init__(self, tmp: Path) -> None:
        super().__init__(tmp, env={"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}, cwd=ROOT)

    def router(self, name: str) -> tuple[subprocess.Popen[bytes], str]:
        """Start a ``facecodec-router`` on a loopback port of its own: the process and its endpoint."""
        port = free_loopback_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        proc = self.start(name, [_bin("facecodec-router"), "--zenoh-listen", endpoint])
        self.wait_port(proc, port, timeout=30)
        return proc, endpoint

    def replay(
        self,
        name: str,
        *,
        n: int,
        room: str,
        router: str,
        sources: Sources,
        seconds: float,
        warmup: float,
        bare: bool = False,
    ) -> subprocess.Popen[bytes]:
        """Start the ``replay`` role of this script (see the module docstring)."""
        args = [sys.executable, __file__, "replay", "--n", str(n), "--room", room, "--connect", router]
        for model_file, params in sources:
            args += ["--model-file", str(model_file), "--params", str(params)]
        args += ["--duration", str(seconds), "--warmup", str(warmup)]
        return self.start(name, args + (["--bare"] if bare else []))

    def close(self) -> None:
        self.stop_all(timeout=5.0)


_bin = executable


def decoder_run(
    tmp: Path,
    *,
    n: int,
    sources: Sources,
    cache: Path,
    seconds: float,
    check_delegates_of_n: int = 4,
    record: bool = True,
) -> dict[str, Any]:
    """N replayed speakers and the real decoder; at N = ``check_delegates_of_n`` every recorded
    delegate frame is checked against a fresh render (:mod:`decoder.recording`). Without
    ``record`` the decoder keeps no per-speaker video (which renders at the model's resolution
    and encodes a video per speaker), only the per-frame lines, and renders at its tiles' size.
    Latency is measured over the frames captured after the warm-up (joins, models, key frames)."""
    run = Run(tmp)
    room = f"n{n}"
    rec = tmp / f"rec-{n}"
    recording = ["--record-dir", str(rec)] + ([] if record else ["--no-record-video"])
    try:
        router_proc, router = run.router(f"router-{n}")
        decoder = run.start(
            f"decoder-{n}",
            [
                _bin("facecodec-decoder"),
                "--tenant",
                TENANT,
                "--room",
                room,
                "--zenoh-connect",
                router,
                "--cache-dir",
                str(cache),
                *recording,
                "--summary",
                str(tmp / f"summary-{n}.json"),
            ],
        )
        time.sleep(1.0)
        replay = run.replay(
            f"replay-{n}",
            n=n,
            room=room,
            router=router,
            sources=sources,
            seconds=seconds,
            warmup=2,
        )
        # Warm-up: the replayer's start-up, joins (a renderer each), models, key frames; the
        # measurement covers the rest of the run.
        time.sleep(5.0)
        measured_from_us = time.time_ns() // 1000
        c0 = {
            "decoder": cpu_seconds(decoder.pid),
            "replay": cpu_seconds(replay.pid),
            "router": cpu_seconds(router_proc.pid),
        }
        t0 = time.monotonic()
        replay.wait(timeout=seconds + 60)
        wall = time.monotonic() - t0
        c1 = {"decoder": cpu_seconds(decoder.pid), "router": cpu_seconds(router_proc.pid)}
        cpu = {k: round((c1[k] - c0[k]) / wall, 3) for k in c1}
        time.sleep(0.5)
        run.stop(decoder)
        run.stop(router_proc)
    finally:
        run.close()
    summary = json.loads((tmp / f"summary-{n}.json").read_text())
    replayed = json.loads((tmp / f"replay-{n}.log").read_text().strip().splitlines()[-1])
    latency: list[float] = []
    gaps = steady_frames = steady_skipped = 0
    for path in rec.glob("*.jsonl"):
        records = read_records(path)
        steady = [d for d in records if (d.timestamp_us or 0) >= measured_from_us]
        latency += [d.latency_ms for d in steady if d.rendered and d.latency_ms is not None]
        steady_frames += len(steady)
        steady_skipped += sum(not d.rendered for d in steady)
        sequences = [d.sequence for d in records]  # 32-bit sequence numbers (proto/SPEC.md)
        gaps += sum((b - a) % (1 << 32) != 1 for a, b in zip(sequences, sequences[1:], strict=False))
    spk = summary["speakers"]
    p50 = round(float(np.percentile(latency, 50)), 2) if latency else None
    p99 = round(float(np.percentile(latency, 99)), 2) if latency else None
    per_speaker_fps = [s.get("frames_rendered", 0) / replayed["seconds"] for s in spk.values()]
    checked: dict[str, Any] = {}
    if check_delegates_of_n == n:
        from decoder.recording import check_delegates, recorded_delegate_frames
        from transport.artifact_files import load_artifact

        models = {f"spk-{i:03d}": load_artifact(sources[i % len(sources)][0]) for i in range(n)}
        frames = {name: list(recorded_delegate_frames(rec, name)) for name in models}
        checks = check_delegates(models, frames)
        checked = {
            "delegates_checked": {
                "frames": int(sum(c.frames for c in checks.values())),
                "worst_difference": round(max(c.worst_difference for c in checks.values()), 3),
                "problems": {name: list(c.problems) for name, c in checks.items() if c.problems},
            }
        }
    return {
        **checked,
        "speakers": n,
        "speakers_seen": len(spk),
        "recorded": record,
        "latency_ms_p50": p50,
        "latency_ms_p99": p99,
        "frames_received": int(sum(s.get("frames_received", 0) for s in spk.values())),
        "frames_lost": int(sum(s.get("frames_lost", 0) for s in spk.values())),
        "sequence_gaps": gaps,
        "frames_rendered": int(sum(s.get("frames_rendered", 0) for s in spk.values())),
        "frames_skipped": int(sum(s.get("frames_skipped", 0) for s in spk.values())),
        # After the warm-up (joins build a renderer each, 40-100 ms, while frames queue up):
        "steady_frames": steady_frames,
        "steady_frames_skipped": steady_skipped,
        "rendered_fps_per_speaker_min": round(min(per_speaker_fps), 2) if per_speaker_fps else None,
        "decoder_fps": summary["decoder_fps"],
        "render_ms_p50": summary["render_ms_p50"],
        "cpu_cores": {**cpu, "replay": replayed["cpu_cores"]},
    }


def router_load(tmp: Path, *, sources: Sources, n: int, seconds: float) -> dict[str, Any]:
    run = Run(tmp)
    try:
        r, router = run.router("router-load")
        counter = run.start(
            "count",
            [
                sys.executable,
                __file__,
                "count",
                "--room",
                "big",
                "--connect",
                router,
                "--duration",
                str(seconds + 6),
            ],
        )
        time.sleep(1.0)
        replay = run.replay(
            "replay-load",
            n=n,
            room="big",
            router=router,
            sources=sources,
            seconds=seconds,
            warmup=1,
            bare=True,
        )
        c0 = cpu_seconds(r.pid)
        t0 = time.monotonic()
        replay.wait(timeout=seconds + 60)
        wall = time.monotonic() - t0
        router_cpu = (cpu_seconds(r.pid) - c0) / wall
        counter.wait(timeout=seconds + 30)
        run.stop(r)
    finally:
        run.close()
    sent = json.loads((tmp / "replay-load.log").read_text().strip().splitlines()[-1])
    got = json.loads((tmp / "count.log").read_text().strip().splitlines()[-1])
    expected = sent["frames_per_speaker"] * n
    return {
        "speakers": n,
        "seconds": seconds,
        "messages_sent": expected,
        "messages_received": got["messages"],
        "messages_per_s": round(got["messages"] / seconds, 1),
        "loss_fraction": round(1 - got["messages"] / expected, 5) if expected else None,
        "router_cpu_cores": round(router_cpu, 3),
    }


def tracked_run(
    tmp: Path,
    *,
    data: Path,
    model_file: Path,
    cache: Path,
    seconds: float,
    decoder_keys: Sequence[str] = (),
    encoder_keys: Sequence[str] = (),
) -> dict[str, Any]:
    """One real encoder (demo camera, tracking) and one decoder through a router; with
    ``decoder_keys`` and ``encoder_keys`` (room-key options: ``--service-url`` ...) sealed end
    to end (``bench/signatures.py``)."""
    run = Run(tmp)
    rec = tmp / "rec-tracked"
    shutil.rmtree(rec, ignore_errors=True)
    try:
        router_proc, router = run.router("router-tracked")
        common = ["--tenant", TENANT, "--room", "tracked", "--zenoh-connect", router]
        decoder = run.start(
            "decoder-tracked",
            [
                _bin("facecodec-decoder"),
                *common,
                "--cache-dir",
                str(cache),
                "--record-dir",
                str(rec),
                "--no-record-video",  # the per-frame lines give the breakdown; no video to encode
                "--summary",
                str(tmp / "summary-tracked.json"),
                *decoder_keys,
            ],
        )
        time.sleep(1.0)
        encoder = run.start(
            "encoder-tracked",
            [
                _bin("facecodec-encoder"),
                *common,
                "--speaker",
                "demo-a",
                "--source",
                "demo",
                "--data",
                str(data),
                "--model-file",
                str(model_file),
                "--duration",
                str(seconds),
                "--record",
                str(tmp / "encoder-tracked.jsonl"),
                *encoder_keys,
            ],
        )
        # The encoder's CPU at 25 fps, over the run after its start-up (enrolment loading, warm-up).
        time.sleep(5.0)
        c0, t0 = cpu_seconds(encoder.pid), time.monotonic()
        time.sleep(max(seconds - 8.0, 1.0))
        encoder_cpu = (cpu_seconds(encoder.pid) - c0) / (time.monotonic() - t0)
        encoder.wait(timeout=seconds + 60)
        time.sleep(0.5)
        run.stop(decoder)
        run.stop(router_proc)
    finally:
        run.close()
    sent = {e.sequence: e for e in read_records(tmp / "encoder-tracked.jsonl")}
    rows = [d for d in read_records(rec / "demo-a.jsonl") if d.rendered]
    total, tracking, transport, decoding = [], [], [], []
    for d in rows:
        e = sent.get(d.sequence)
        if e is None or abs((e.capture_us or 0) - (d.timestamp_us or 0)) > 1000:
            continue
        total.append(d.latency_ms or 0.0)
        tracking.append(((e.published_us or 0) - (e.capture_us or 0)) / 1000)
        transport.append(((d.arrived_us or 0) - (e.published_us or 0)) / 1000)
        decoding.append(((d.rendered_us or 0) - (d.arrived_us or 0)) / 1000)

    def p(values: list[float], q: float) -> float | None:
        return round(float(np.percentile(values, q)), 2) if values else None

    records = list(sent.values())
    reinit = [e.ms or 0.0 for e in records if e.reinitialised]
    normal = [e.ms or 0.0 for e in records if not e.reinitialised]
    return {
        "encoder_ms_p50": p(normal, 50),
        "encoder_ms_p99": p(normal, 99),
        "reinitialised_frames": len(reinit),
        "reinitialised_ms_p50": p(reinit, 50),
        "frames": len(total),
        "latency_ms_p50": p(total, 50),
        "latency_ms_p99": p(total, 99),
        "tracking_and_encoding_ms_p50": p(tracking, 50),
        "transport_ms_p50": p(transport, 50),
        "transport_ms_p99": p(transport, 99),
        "decode_and_render_ms_p50": p(decoding, 50),
        "decode_and_render_ms_p99": p(decoding, 99),
        "tracking_and_encoding_ms_p99": p(tracking, 99),
        "encoder_fps": round(len(sent) / seconds, 2),
        "encoder_cpu_cores": round(encoder_cpu, 3),
        "seconds": seconds,
    }


def render_throughput(model_file: Path, params: Path, *, frames: int = 200) -> dict[str, Any]:
    from decoder.delegate import DelegateRenderer
    from transport.artifact_files import load_artifact

    model = load_artifact(model_file)
    p = np.load(params)
    with DelegateRenderer(model) as renderer:
        for i in range(10):
            renderer.render(FaceParameters.from_vector(p[i]))
        times = []
        for i in range(frames):
            q = p[i % len(p)]
            t = time.perf_counter()
            renderer.render(FaceParameters.from_vector(q))
            times.append(time.perf_counter() - t)
    return {
        "delegate_frames_per_s": round(1 / float(np.mean(times)), 1),
        "render_ms_p50": round(1000 * float(np.median(times)), 2),
        "size": [model.intrinsics.width, model.intrinsics.height],
    }


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("role", nargs="?", default="bench", choices=("bench", "replay", "count"))
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/meeting.json"))
    parser.add_argument("--n", type=int, default=1)
    parser.add_argument("--room", default="r")
    parser.add_argument("--connect", default="")
    parser.add_argument("--model-file", type=Path, action="append", default=[])
    parser.add_argument("--params", type=Path, action="append", default=[])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--warmup", type=float, default=1.0)
    parser.add_argument(
        "--bare", action="store_true", help="replay: publishers only (no presence, queryables)"
    )
    args = parser.parse_args()
    if args.role == "replay":
        return role_replay(args)
    if args.role == "count":
        return role_count(args)

    import tempfile

    from encoder.appearance.training import known_parameters
    from encoder.corpus import load_image
    from encoder.demo.generate import ensure_demo_corpus
    from encoder.modelling.speaker import build_speaker_model
    from transport.artifact_files import save_artifact
    from transport.models import ModelCache

    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-meeting-") as name:
        tmp = Path(name)
        cache = tmp / "cache"
        sources: Sources = []
        built = []
        for speaker in MEETING_SPEAKERS:
            corpus = ensure_demo_corpus(args.data, speaker)
            model, _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
            seq = corpus.sequences[0]  # the bead-free conversation
            model_file = save_artifact(tmp / f"{speaker}.fcmodel", model)
            np.save(
                tmp / f"{speaker}-params.npy", np.hstack([known_parameters(model, seq.points), seq.poses])
            )
            built.append(model)
            sources.append((model_file, tmp / f"{speaker}-params.npy"))
        # The decoders' caches hold each model for the names it is shown under (models are bound
        # to their speaker): replayed speaker i has model i, the tracked one is demo-a.
        for i in range(16):
            ModelCache(cache).put(built[i % len(built)], tenant=TENANT, speaker=f"spk-{i:03d}")
        ModelCache(cache).put(built[0], tenant=TENANT, speaker="demo-a")
        result["replayed_models"] = list(MEETING_SPEAKERS)
        result["render"] = render_throughput(*sources[0])
        print(f"render: {result['render']}", flush=True)
        # Glass to glass over at least 60 s of the recorded demo camera (issue 13).
        result["one_speaker_tracked"] = tracked_run(
            tmp, data=args.data, model_file=sources[0][0], cache=cache, seconds=60
        )
        print(f"one speaker with tracking: {result['one_speaker_tracked']}", flush=True)
        result["replayed"] = {}
        for n in (1, 4, 16):
            # N = 16 as a meeting runs: no per-speaker recordings, delegates at their tiles' size.
            result["replayed"][str(n)] = decoder_run(
                tmp, n=n, sources=sources, cache=cache, seconds=10, record=n != 16
            )
            print(f"replayed N={n}: {result['replayed'][str(n)]}", flush=True)
        result["router_200"] = router_load(tmp, sources=sources, n=200, seconds=10)
        print(f"router, 200 speakers: {result['router_200']}", flush=True)
    result["targets"] = {
        "glass_to_glass_p99_ms_one_speaker_tracked": {
            "target": 15,
            "measured": result["one_speaker_tracked"]["latency_ms_p99"],
        },
        "frames_lost_16_speakers": {"target": 0, "measured": result["replayed"]["16"]["frames_lost"]},
        "decoder_fps_16_speakers": {"target": 16 * 24.5, "measured": result["replayed"]["16"]["decoder_fps"]},
        "latency_p99_ms_16_speakers": {"target": 50, "measured": result["replayed"]["16"]["latency_ms_p99"]},
        "encoder_cpu_cores_one_speaker": {
            "target": 0.15,
            "measured": result["one_speaker_tracked"]["encoder_cpu_cores"],
        },
        "delegate_frames_per_s": {"target": 100, "measured": result["render"]["delegate_frames_per_s"]},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"meeting -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
