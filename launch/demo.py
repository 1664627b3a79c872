"""`make demo`: the product end to end on one machine, in about a minute.

1. Generates (or reuses) the two demo speakers' corpora under ``data/``.
2. Writes the run as a ``facecodec-meeting`` deployment file (``results/demo/meeting.toml``,
   :mod:`launch.deployment`) and runs it with the same supervisor: a CA of the run, a key pair
   and certificate per device (mutual TLS; the common name is its ACL subject; keys 0600), a zenoh
   router (``facecodec-router``) holding the tenant's ACL, and the enrolment service
   (``facecodec-service``, SQLite in ``data/demo-service``, a generated admin key, loopback ports).
3. Enrols ``demo-a`` and ``demo-b`` over REST, with a progress bar.
4. Starts a decoder and two encoders (each on the demo camera playing its speaker's bead-free
   ``conversation`` sequence) in one room, for about 10 s; they take the room's end-to-end keys
   from the service (``--service-url``, the tenant key in ``results/demo/api.key``).
5. Leaves in ``results/demo/``: ``side_by_side.mp4`` (camera input | re-synthesised delegate, one
   row per speaker), ``lips.png`` (lip aperture and width of the delegate against ground truth),
   ``summary.json`` (``frames``, ``rms_cm`` beside the oracle floor, ``latency_ms_p50``/``p99``,
   ``kbit_per_s``, ``encoder_fps``, ``decoder_fps``, per speaker too), and the processes' logs
   (``logs/``, timestamped, rotated past 10 MB).

Everything it starts is stopped at the end, also on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from encoder.corpus import EnrolmentCorpus, load_image, pack_corpus_archive
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import lip_measures, oracle_floor, tracking_error
from launch.certificates import write_private
from launch.deployment import PreparedFiles, load_deployment, prepare, process_specs
from launch.supervisor import Supervisor
from proto.frame_record import FrameRecord
from proto.geometry import delegate_shape

SPEAKERS = ("demo-a", "demo-b")
TENANT, ROOM = "demo", "demo-room"


class Http:
    def __init__(self, port: int, token: str) -> None:
        self.port, self.base, self.token = port, f"http://127.0.0.1:{port}", token

    def call(self, method: str, path: str, *, body: bytes | None = None, ctype: str | None = None) -> Any:
        headers = {"Authorization": f"Bearer {self.token}"}
        if ctype:
            headers["Content-Type"] = ctype
        req = urllib.request.Request(self.base + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                data = r.read()
        except urllib.error.HTTPError as e:
            raise RuntimeError(f"{method} {path}: {e.code} {e.read()[:300]!r}") from None
        return json.loads(data) if data else None

    def json(self, method: str, path: str, value: Any = None) -> Any:
        return self.call(
            method,
            path,
            body=json.dumps(value).encode() if value is not None else None,
            ctype="application/json",
        )


def progress_bar(states: dict[str, dict[str, Any]]) -> str:
    parts = []
    for name, s in states.items():
        filled = int(s["percent"] / 10)
        # Both speakers on one line of at most 80 columns, redrawn in place with \r.
        parts.append(
            f"{name} [{'#' * filled}{'.' * (10 - filled)}] {s['percent']:3.0f}% {s['stage'][:13]:13s}"
        )
    return "\r" + "  ".join(parts)


def enrol(http: Http, corpora: dict[str, EnrolmentCorpus]) -> None:
    jobs = {}
    for name, corpus in corpora.items():
        http.json("POST", "/v1/speakers", {"name": name})
        jobs[name] = http.call(
            "POST",
            f"/v1/speakers/{name}/enrolments",
            body=pack_corpus_archive(corpus.root, sequences=False),
            ctype="application/zip",
        )["id"]
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        states = {name: http.json("GET", f"/v1/jobs/{job}") for name, job in jobs.items()}
        print(progress_bar(states), end="", flush=True)
        if all(s["state"] not in ("queued", "running") for s in states.values()):
            print()
            failed = {n: s["error"] for n, s in states.items() if s["state"] != "succeeded"}
            if failed:
                raise RuntimeError(f"enrolment failed: {failed}")
            return
        time.sleep(0.3)
    raise RuntimeError("enrolment did not finish within 10 minutes")


def analyse(out_dir: Path, corpora: dict[str, EnrolmentCorpus], duration: float) -> dict[str, Any]:
    """Side-by-side video, lip plot and summary from the encoders' and the decoder's records."""
    from decoder.layout import VideoFile
    from decoder.recording import check_delegates, read_records, recorded_delegate_frames
    from transport.artifact_files import load_artifact

    rec = out_dir / "rec"
    decoder_summary = json.loads((out_dir / "decoder-summary.json").read_text())
    per_speaker: dict[str, Any] = {}
    rows: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    lips: dict[str, dict[str, list[float]]] = {}
    all_latency: list[float] = []
    all_rms: list[float] = []
    models: dict[str, Any] = {}
    recorded: dict[str, list[tuple[FrameRecord, np.ndarray]]] = {}
    for name, corpus in corpora.items():
        seq = corpus.sequences[0]  # what the demo camera plays
        encoded = {e.sequence: e for e in read_records(out_dir / f"encoder-{name}.jsonl")}
        frames = list(recorded_delegate_frames(rec, name))
        model = _cached_model(out_dir, name, corpus, load_artifact)
        if model is None or not frames:
            per_speaker[name] = {"frames": 0}
            continue
        models[name], recorded[name] = model, frames
        scored, rows[name] = _scored_frames(model, seq, encoded, frames)
        rms, floors, latency = scored.pop("rms"), scored.pop("floor"), scored.pop("latency")
        lips[name] = scored
        encoder_frames = len(encoded)
        dec = decoder_summary["speakers"].get(name, {})
        per_speaker[name] = {
            "frames": len(rms),
            "rms_cm": round(float(np.mean(rms)), 4),
            "oracle_floor_cm": round(float(np.mean(floors)), 4),
            "latency_ms_p50": round(float(np.percentile(latency, 50)), 2),
            "latency_ms_p99": round(float(np.percentile(latency, 99)), 2),
            "kbit_per_s": dec.get("kbit_per_s"),
            "frames_lost": dec.get("frames_lost"),
            "encoder_fps": round(encoder_frames / duration, 2),
        }
        all_latency += latency
        all_rms += rms

    # Side by side: one row per speaker, camera | delegate, frames paired by order.
    n = min((len(p) for p in rows.values()), default=0)
    if n:
        video = VideoFile(out_dir / "side_by_side.mp4", fps=25.0)
        for i in range(n):
            video.write(np.vstack([np.hstack(rows[name][i]) for name in sorted(rows)]))
        video.close()
    _plot_lips(out_dir / "lips.png", lips)
    # The delegates of the side-by-side video, checked: each matches a fresh render at its
    # recorded parameters, shows a face, and is not another speaker's.
    checks = check_delegates(models, recorded)
    for name in per_speaker:
        if name in checks:
            per_speaker[name]["delegate_check"] = checks[name].to_dict()
    valid = [s for s in per_speaker.values() if s.get("frames")]
    return {
        "delegate_problems": {n: list(c.problems) for n, c in checks.items() if c.problems}
        | {n: ["no delegate frame was recorded"] for n in corpora if n not in checks},
        "frames": int(sum(s["frames"] for s in valid)),
        "rms_cm": round(float(np.mean(all_rms)), 4) if all_rms else None,
        "oracle_floor_cm": round(float(np.mean([s["oracle_floor_cm"] for s in valid])), 4) if valid else None,
        "latency_ms_p50": round(float(np.percentile(all_latency, 50)), 2) if all_latency else None,
        "latency_ms_p99": round(float(np.percentile(all_latency, 99)), 2) if all_latency else None,
        "kbit_per_s": round(float(np.mean([s["kbit_per_s"] or 0 for s in valid])), 3) if valid else None,
        "encoder_fps": round(float(np.mean([s["encoder_fps"] for s in valid])), 2) if valid else None,
        "decoder_fps": decoder_summary.get("decoder_fps"),
        "speakers": per_speaker,
    }


def _cached_model(out_dir: Path, name: str, corpus: EnrolmentCorpus, load: Callable[[Path], Any]) -> Any:
    """The model the decoder fetched for ``name`` (its cache keeps each model under the speaker
    it was fetched for), the corpus speaker's; ``None`` if it fetched none."""
    model = None
    for path in sorted((out_dir / "cache" / TENANT / name).glob("*.fcmodel")):
        candidate = load(path)
        if candidate.speaker_id == corpus.speaker_id:
            model = candidate
    return model


def _scored_frames(
    model: Any, seq: Any, encoded: dict[int, FrameRecord], frames: list[tuple[FrameRecord, np.ndarray]]
) -> tuple[dict[str, list[float]], list[tuple[np.ndarray, np.ndarray]]]:
    """Per recorded delegate frame that the encoder sent: RMS, oracle floor, latency, the lips
    shown and true against the capture clock; and the (camera, delegate) image pairs."""
    out: dict[str, list[float]] = {
        k: []
        for k in ("rms", "floor", "latency", "time_s", "width", "aperture", "width_true", "aperture_true")
    }
    pairs = []
    first_us = 0
    for d, delegate in frames:
        e = encoded.get(d.sequence)
        if e is None or e.source_index is None:
            continue
        f = e.source_index
        alpha = np.asarray(d.parameters.alpha)
        out["rms"].append(
            tracking_error(
                X0=model.X0,
                M_X=model.M_X,
                alpha=alpha,
                translation=d.parameters.translation,
                rotation=d.parameters.rotation,
                points_head=seq.points[f],
                pose=seq.poses[f],
            )
        )
        floor, _ = oracle_floor(
            X0=model.X0, M_X=model.M_X, points_head=seq.points[f : f + 1], poses=seq.poses[f : f + 1]
        )
        out["floor"].append(float(floor[0]))
        out["latency"].append(float("nan") if d.latency_ms is None else d.latency_ms)
        w, a = lip_measures(delegate_shape(model, alpha), feature_points=model.feature_points)
        wt, at = lip_measures(seq.points[f], feature_points=model.feature_points)
        # Time on the capture clock, not in the sequence: the demo camera loops its sequence,
        # and plotting by sequence time drew lines back to its start at every loop.
        timestamp_us = d.timestamp_us or 0
        first_us = first_us if out["time_s"] else timestamp_us
        out["time_s"].append((timestamp_us - first_us) / 1e6)
        out["width"].append(w)
        out["aperture"].append(a)
        out["width_true"].append(wt)
        out["aperture_true"].append(at)
        pairs.append((load_image(seq.frame_paths[f]), delegate))
    return out, pairs


def _plot_lips(path: Path, lips: dict[str, dict[str, list[float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(lips) or 1, 1, figsize=(9, 3.2 * max(1, len(lips))), squeeze=False)
    for ax, (name, v) in zip(axes[:, 0], sorted(lips.items()), strict=False):
        t = v["time_s"]
        ax.plot(t, v["aperture_true"], "k.-", lw=1, ms=3, label="aperture, ground truth")
        ax.plot(t, v["aperture"], "r.-", lw=1, ms=3, label="aperture, delegate")
        ax.plot(t, v["width_true"], "k.--", lw=1, ms=3, label="width, ground truth")
        ax.plot(t, v["width"], "b.--", lw=1, ms=3, label="width, delegate")
        ax.set_title(name)
        ax.set_xlabel("time since the speaker's first decoded frame (s); one point per decoded frame")
        ax.set_ylabel("cm")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def demo_deployment(out: Path, data: Path, seconds: float) -> Path:
    """The demo as a ``facecodec-meeting`` deployment file, ``<out>/meeting.toml`` (its run
    folder is ``out``): free loopback ports, the service on its embedded defaults with its data in
    ``data/demo-service``, a decoder that records, one encoder per speaker on the demo camera for
    ``seconds``. No restarts: the demo reports every exit code."""
    data = data.resolve()
    browser = _browser_possible()
    lines = [
        "# Written by make demo (launch/demo.py); `facecodec-meeting up` runs the same file.",
        "[meeting]",
        f'tenant = "{TENANT}"',
        f'room = "{ROOM}"',
        'run_dir = "."',
        "[restart]",
        'policy = "never"',
        "[router]",
        "port = 0",
        "[service]",
        "port = 0",
        # The meeting page needs nginx in front (its zenoh WebSocket goes through it).
        f"https = {'true' if browser else 'false'}",
        "https_port = 0",
        f"data_dir = {json.dumps(str(data / 'demo-service'))}",
        "[browser]",
        f"enabled = {'true' if browser else 'false'}",
        "[[decoder]]",
        'name = "viewer"',
        'key_file = "api.key"',
        'options = ["--record-dir", "rec", "--cache-dir", "cache", "--video", "meeting.mp4", '
        '"--summary", "decoder-summary.json"]',
    ]
    for name in SPEAKERS:
        lines += [
            "[[encoder]]",
            f'speaker = "{name}"',
            'source = "demo"',
            f'key_file = "{name}.key"',
            f'options = ["--data", {json.dumps(str(data))}, "--duration", "{seconds:g}", '
            f'"--record", "encoder-{name}.jsonl"]',
        ]
    path = out / "meeting.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _browser_possible() -> bool:
    """Whether this machine can show the meeting in a browser (nginx and the zenoh bridge are
    installed); the demo says what is missing otherwise."""
    from launch.processes import find_nginx
    from transport.bridge import find_bridge

    missing = [what for what, found in (("nginx", find_nginx()), ("make bridge", find_bridge())) if not found]
    if missing:
        print(f"facecodec demo: no meeting page this time (needs {' and '.join(missing)})", flush=True)
    return not missing


def _fresh_folder(out: Path) -> None:
    """Each run starts from an empty folder: logs and recordings of an earlier run (or of one
    interrupted with Ctrl-C) never mix with this one's."""
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    print(f"facecodec demo: {out} emptied for this run", flush=True)


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m launch.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"), help="corpora folder (default data)")
    parser.add_argument("--out", type=Path, default=Path("results/demo"), help="default results/demo")
    parser.add_argument("--seconds", type=float, default=10.0, help="how long the encoders run (default 10)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = _arguments(argv)
    out: Path = args.out
    _fresh_folder(out)
    print("facecodec demo: preparing the demo speakers' corpora (generated once) ...", flush=True)
    corpora = {name: ensure_demo_corpus(args.data, name) for name in SPEAKERS}
    config = demo_deployment(out, args.data, args.seconds)
    deployment = load_deployment(config)
    files = prepare(deployment)
    supervisor = Supervisor(
        process_specs(deployment, files, bin_dir=Path(sys.executable).parent),
        restart=deployment.restart,
        run_dir=out,
        cwd=out,
    )

    def on_signal(*_: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)  # also when started with SIGINT ignored (a background job)
    try:
        codes = _run_meeting(supervisor, files, out, corpora, args.seconds)
    except KeyboardInterrupt:
        print("\ninterrupted: stopping everything", flush=True)
        supervisor.stop()
        return 130
    summary = analyse(out, corpora, args.seconds)
    summary["exit_codes"] = codes
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    problems = _print_summary(summary, out, codes)
    return 0 if all(c == 0 for c in codes.values()) and not problems else 1


def _run_meeting(
    supervisor: Supervisor,
    files: PreparedFiles,
    out: Path,
    corpora: dict[str, EnrolmentCorpus],
    seconds: float,
) -> dict[str, int]:
    """Router and service, enrolment, then the decoder and the encoders, through the supervisor
    (each member starts when its key file is written); the exit codes."""
    try:
        supervisor.start_group("infrastructure")
        print(
            f"router {files.router_endpoint} (mutual TLS), service {files.service_url}, "
            f"deployment {out / 'meeting.toml'}, logs in {out / 'logs'}"
        )
        admin = Http(files.service_port, files.admin_key.read_text().strip())
        tenant_key = _fresh_tenant(admin)
        tenant = Http(files.service_port, tenant_key)
        print("enrolling demo-a and demo-b over REST:")
        enrol(tenant, corpora)
        write_private(out / "api.key", tenant_key.encode())
        if files.page_url is not None:
            print(
                f"meeting page: open {files.page_url}#key={tenant_key} in a browser (the run's CA "
                f"is {files.ca_certificate}; the page runs while the encoders do)",
                flush=True,
            )
        _poll_for(supervisor, 1.0)  # the decoder joins first
        for name in SPEAKERS:
            write_private(
                out / f"{name}.key", tenant.json("POST", f"/v1/speakers/{name}/keys")["key"].encode()
            )
        print(
            f"meeting: two encoders (demo camera, bead-free conversation) and a decoder in room {ROOM!r}, "
            f"{seconds:g} s ..."
        )
        encoders = [f"encoder-{name}" for name in SPEAKERS]
        deadline = time.monotonic() + seconds + 120
        while time.monotonic() < deadline:
            _poll_for(supervisor, 0.2)
            if all(supervisor.processes[n].state in ("exited", "failed") for n in encoders):
                break
        _poll_for(supervisor, 0.5)
        member_codes = {n: supervisor.processes[n].exit_code for n in encoders}
    finally:
        stopped = supervisor.stop()
    codes = {"decoder": stopped.get("decoder-viewer", -1)}
    codes |= {n: -1 if c is None else c for n, c in member_codes.items()}
    return codes | {k: v for k, v in stopped.items() if k in ("router", "service")}


def _poll_for(supervisor: Supervisor, seconds: float) -> None:
    """Let the supervisor start what became ready and note exits, for ``seconds``."""
    end = time.monotonic() + seconds
    while True:
        for line in supervisor.poll():
            print(line, flush=True)
        if time.monotonic() >= end:
            return
        time.sleep(0.1)


def _fresh_tenant(admin: Http) -> str:
    """A new key of the demo's tenant (made if missing), its speakers of a previous run erased."""
    if TENANT not in {t["name"] for t in admin.json("GET", "/v1/tenants")}:
        admin.json("POST", "/v1/tenants", {"name": TENANT})
    key: str = admin.json("POST", f"/v1/tenants/{TENANT}/keys")["key"]
    tenant = Http(admin.port, key)
    for s in tenant.json("GET", "/v1/speakers"):
        tenant.call("DELETE", f"/v1/speakers/{s['name']}")
    return key


def _print_summary(summary: dict[str, Any], out: Path, codes: dict[str, int]) -> dict[str, Any]:
    """Say what the demo measured and where to look; the delegate problems found."""
    print(
        f"\nsummary ({out / 'summary.json'}): {summary['frames']} frames, "
        f"RMS 3D error {summary['rms_cm']} cm (oracle floor {summary['oracle_floor_cm']} cm), "
        f"glass-to-glass latency p50 {summary['latency_ms_p50']} ms / p99 {summary['latency_ms_p99']} ms, "
        f"{summary['kbit_per_s']} kbit/s per speaker, "
        f"encoder {summary['encoder_fps']} fps, decoder {summary['decoder_fps']} fps"
    )
    print(
        f"look at: {out / 'side_by_side.mp4'} (camera | delegate, one row per speaker), "
        f"{out / 'lips.png'} (lips against ground truth), {out / 'meeting.mp4'} (the decoder's layout)"
    )
    print(f"exit codes {codes}")
    problems: dict[str, Any] = summary["delegate_problems"]
    for name, reasons in sorted(problems.items()):
        for reason in reasons:
            print(f"DEMO FAILED: {name}'s delegate: {reason}", file=sys.stderr)
    if not problems:
        print(
            "delegates checked: every recorded frame matches a fresh render at its parameters "
            + ", ".join(
                f"({n}: {s['delegate_check']['frames']} frames, median difference "
                f"{s['delegate_check']['median_difference']} grey levels)"
                for n, s in sorted(summary["speakers"].items())
                if "delegate_check" in s
            )
        )
    return problems


if __name__ == "__main__":
    sys.exit(main())
