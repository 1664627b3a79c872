"""`make bench-signatures`: what sender signatures cost a meeting -> results/signatures.json.

Issue 26's budget: at most +5 ms glass to glass at p99 and +0.6 kbit/s per speaker over today's
sealed figures. One real encoder (demo camera, tracking, demo-a's own key) and one decoder
through a router, sealed end to end with the room keys of a real service, in three interleaved
pairs of 60 s runs: signed (the default) and unsigned (``--no-sign``), alternating which comes
first. Reported: each run's glass-to-glass p50/p99 and frames, the per-pair p99 differences and
their median, the signatures' kbit/s from ``bench/bitrate.py``'s computation on this run's
frames, and the decoder's withdrawn frames (zero expected: nothing forged here).
"""

from __future__ import annotations

import argparse
import json
import secrets
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from meeting import tracked_run

from encoder.corpus import load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.modelling.speaker import build_speaker_model
from launch.processes import ProcessGroup
from proto.artifact import artifact_to_bytes
from service.store import Store
from transport.config import free_loopback_port
from transport.models import ModelCache

TENANT, SPEAKER = "bench", "demo-a"  # bench/meeting.py's tenant
PAIRS = 3
SECONDS = 60.0


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/signatures.json"))
    parser.add_argument("--seconds", type=float, default=SECONDS)
    parser.add_argument("--pairs", type=int, default=PAIRS)
    args = parser.parse_args()
    corpus = ensure_demo_corpus(args.data, SPEAKER)
    model, _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-signatures-") as name:
        tmp = Path(name)
        model_file = tmp / "demo-a.fcm"
        model_file.write_bytes(artifact_to_bytes(model))
        cache = tmp / "cache"
        ModelCache(cache).put(model, tenant=TENANT, speaker=SPEAKER)
        store = Store(tmp / "service")
        store.tenants.create(TENANT)
        _, tenant_key = store.tenants.issue_key(TENANT)
        store.speakers.create(TENANT, SPEAKER)
        store.models.add(
            TENANT,
            SPEAKER,
            artifact=artifact_to_bytes(model),
            version_id=model.version_id,
            report={},
            job_id=None,
        )
        _, speaker_key = store.tenants.issue_key(TENANT, speaker=SPEAKER)
        store.close()
        (tmp / "tenant.key").write_text(tenant_key)
        (tmp / "speaker.key").write_text(speaker_key)
        (tmp / "admin.key").write_text(secrets.token_urlsafe(32))
        port = free_loopback_port()
        url = f"http://127.0.0.1:{port}"
        with ProcessGroup(tmp / "service-logs", drop_env_prefix="FACECODEC_") as group:
            service = group.start_module(
                "service",
                "service",
                "--data-dir",
                str(tmp / "service"),
                "--port",
                str(port),
                "--admin-key-file",
                str(tmp / "admin.key"),
                "--no-zenoh",
                "--log-level",
                "warning",
            )
            group.wait_http(service, f"{url}/healthz", timeout=120)
            decoder_keys = ["--service-url", url, "--api-key-file", str(tmp / "tenant.key")]
            encoder_keys = ["--service-url", url, "--api-key-file", str(tmp / "speaker.key")]
            for pair in range(args.pairs):
                order = ("signed", "unsigned") if pair % 2 == 0 else ("unsigned", "signed")
                for variant in order:
                    extra = [] if variant == "signed" else ["--no-sign"]
                    run_dir = tmp / f"run-{pair}-{variant}"
                    run_dir.mkdir()
                    result = tracked_run(
                        run_dir,
                        data=args.data,
                        model_file=model_file,
                        cache=cache,
                        seconds=args.seconds,
                        decoder_keys=decoder_keys,
                        encoder_keys=[*encoder_keys, *extra],
                    )
                    summary = json.loads((run_dir / "summary-tracked.json").read_text())
                    speaker = summary["speakers"].get(SPEAKER, {})
                    result.update(
                        pair=pair,
                        variant=variant,
                        signed=speaker.get("signed"),
                        frames_withdrawn=speaker.get("frames_withdrawn"),
                        decoder_kbit_per_s=speaker.get("kbit_per_s"),
                    )
                    runs.append(result)
                    print(
                        f"pair {pair} {variant}: p50 {result['latency_ms_p50']} "
                        f"p99 {result['latency_ms_p99']} ms, {result['frames']} frames, "
                        f"withdrawn {result['frames_withdrawn']}",
                        flush=True,
                    )
                    time.sleep(1.0)
    differences = []
    for pair in range(args.pairs):
        by = {r["variant"]: r for r in runs if r["pair"] == pair}
        differences.append(round(by["signed"]["latency_ms_p99"] - by["unsigned"]["latency_ms_p99"], 2))
    median = statistics.median(differences)
    bitrate = Path("results/bitrate.json")
    signatures_kbit = None
    if bitrate.exists():
        doc = json.loads(bitrate.read_text())
        signatures_kbit = doc["headmotion"]["product_tracker"]["v2_params_faps"]["sframe"]["signatures"][
            "kbit_per_s"
        ]
    result = {
        "runs": runs,
        "p99_differences_ms": differences,
        "median_p99_difference_ms": median,
        "signatures_kbit_per_s": signatures_kbit,
        "targets": {
            "added_p99_ms": {"target": 5.0, "measured": median, "met": median <= 5.0},
            "added_kbit_per_s": {
                "target": 0.6,
                "measured": signatures_kbit,
                "met": signatures_kbit is not None and signatures_kbit <= 0.6,
            },
            "no_frame_withdrawn": all(r["frames_withdrawn"] == 0 for r in runs if r["variant"] == "signed"),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"signatures -> {args.out}: {result['targets']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
