"""`make bench-gate`: the enrolment gate on genuine and corrupted corpora -> results/gate.json.

Genuine: bead-free family corpora (development, test, demo and meeting speakers) and the outside
speakers (the hold-out generator, ``../shared/outside``), each as it is, with the lip/skin chroma
contrast halved and blurred by 1 px: all must be accepted. Corrupted, of each corpus: images
shifted 8, 12 and 20 px in x and in y, another speaker's images of the same source and of the
other source, shuffled labels, images blurred by 3 px, the focal length off by 10 %: all must be
refused. The gate is the service's (``build_speaker_model`` with ``QUALITY_THRESHOLDS``); a
corrupted corpus that passes the corpus checks goes through the whole build, appearance fit
included.

``--checks-only`` runs the corpus and geometry checks without the appearance stages (fast; the
appearance fit is then not judged), for tuning. Thresholds are set on the development speakers
(``--set dev``: family ``dev-*`` and outside 106-119); ``--set all`` (the default) adds the
family's test, demo and meeting speakers and outside 100-105, which are only measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import OUTSIDE_DEV_SEEDS, OUTSIDE_TEST_SEEDS, ensure_outside_corpus

from encoder.corpus import EnrolmentCorpus, load_image
from encoder.demo.generate import (
    FAMILY_DEV_SEEDS,
    FAMILY_MEETING_SEEDS,
    FAMILY_TEST_SEEDS,
    ensure_demo_corpus,
)
from encoder.modelling.speaker import (
    QUALITY_THRESHOLDS,
    BuildQualityError,
    build_speaker_model,
    check_enrolment_corpus,
    corpus_check_failures,
)

Images = list[np.ndarray]


def shifted(images: Images, dx: float, dy: float) -> Images:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return [
        cv2.warpAffine(im, m, (im.shape[1], im.shape[0]), borderMode=cv2.BORDER_REPLICATE) for im in images
    ]


def blurred(images: Images, sigma: float) -> Images:
    return [cv2.GaussianBlur(im, (0, 0), sigma) for im in images]


def chroma_halved(images: Images) -> Images:
    """Lip/skin chroma contrast halved: Cr and Cb pulled halfway to their mean over the image."""
    out = []
    for im in images:
        ycc = cv2.cvtColor(im, cv2.COLOR_RGB2YCrCb).astype(np.float32)
        for c in (1, 2):
            ycc[..., c] = ycc[..., c].mean() + 0.5 * (ycc[..., c] - ycc[..., c].mean())
        out.append(cv2.cvtColor(np.clip(ycc + 0.5, 0, 255).astype(np.uint8), cv2.COLOR_YCrCb2RGB))
    return out


def judge(corpus: EnrolmentCorpus, images: Images, *, checks_only: bool) -> dict[str, Any]:
    """The gate's verdict and its figures."""
    t0 = time.perf_counter()
    thresholds = dict(QUALITY_THRESHOLDS)
    try:
        if checks_only:
            checks = check_enrolment_corpus(corpus, images)
            reasons = corpus_check_failures(checks, thresholds)
            return {
                "accepted": not reasons,
                "reasons": reasons,
                "checks": checks.to_dict(),
                "seconds": round(time.perf_counter() - t0, 1),
            }
        _, report = build_speaker_model(corpus, images, thresholds=thresholds)
        return {
            "accepted": True,
            "reasons": [],
            "appearance_fit_rms_cm": round(report.appearance_fit_rms_cm, 4),
            "checks": report.to_dict()["corpus_checks"],
            "seconds": round(time.perf_counter() - t0, 1),
        }
    except BuildQualityError as exc:
        return {
            "accepted": False,
            "reasons": list(exc.reasons),
            "checks": exc.report.to_dict()["corpus_checks"],
            "appearance_fit_rms_cm": None
            if not np.isfinite(exc.report.appearance_fit_rms_cm)
            else round(exc.report.appearance_fit_rms_cm, 4),
            "seconds": round(time.perf_counter() - t0, 1),
        }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/gate.json"))
    parser.add_argument(
        "--outside", type=Path, help="the hold-out generator's folder (default ../shared/outside)"
    )
    parser.add_argument("--set", choices=("dev", "all"), default="all")
    parser.add_argument("--checks-only", action="store_true")
    parser.add_argument("--only", help="only corpora whose name contains this")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    started = time.monotonic()
    family = [f"dev-{s}" for s in FAMILY_DEV_SEEDS]
    outside_seeds = list(OUTSIDE_DEV_SEEDS)
    if args.set == "all":
        family += [f"test-{s}" for s in FAMILY_TEST_SEEDS] + ["demo-a", "demo-b"]
        family += [f"meet-{s}" for s in FAMILY_MEETING_SEEDS]
        outside_seeds = list(OUTSIDE_TEST_SEEDS) + outside_seeds
    corpora: dict[str, tuple[str, EnrolmentCorpus]] = {}
    for name in family:
        corpora[name] = ("family", ensure_demo_corpus(args.data, name))
    for seed in outside_seeds:
        corpora[f"outside-{seed}"] = (
            "outside",
            ensure_outside_corpus(args.data, seed, generator=args.outside),
        )
    names = [n for n in corpora if args.only is None or args.only in n]
    by_source = {src: [n for n in corpora if corpora[n][0] == src] for src in ("family", "outside")}
    rows: list[dict[str, Any]] = []
    for name in names:
        source, corpus = corpora[name]
        images = [load_image(p) for p in corpus.visemes.image_paths]
        same = by_source[source][(by_source[source].index(name) + 1) % len(by_source[source])]
        other_source = "outside" if source == "family" else "family"
        other = by_source[other_source][by_source[source].index(name) % len(by_source[other_source])]

        def images_of(other_name: str, n: int = len(images)) -> Images:
            paths = corpora[other_name][1].visemes.image_paths
            return [load_image(paths[i % len(paths)]) for i in range(n)]

        rng = np.random.default_rng(zlib.crc32(name.encode()))
        k = corpus.intrinsics
        cases: list[tuple[str, bool, EnrolmentCorpus, Images]] = [
            ("as it is", True, corpus, images),
            ("chroma contrast halved", True, corpus, chroma_halved(images)),
            ("blur 1 px", True, corpus, blurred(images, 1.0)),
        ]
        cases += [(f"shift {d} px in x", False, corpus, shifted(images, d, 0)) for d in (8, 12, 20)]
        cases += [(f"shift {d} px in y", False, corpus, shifted(images, 0, d)) for d in (8, 12, 20)]
        cases += [
            (f"images of {same} (same source)", False, corpus, images_of(same)),
            (f"images of {other} (other source)", False, corpus, images_of(other)),
            (
                "shuffled labels",
                False,
                replace(
                    corpus,
                    visemes=replace(
                        corpus.visemes,
                        labels=tuple(np.array(corpus.visemes.labels)[rng.permutation(len(images))]),
                    ),
                ),
                images,
            ),
            ("blur 3 px", False, corpus, blurred(images, 3.0)),
            (
                "focal length +10 %",
                False,
                replace(corpus, intrinsics=replace(k, fx=k.fx * 1.1, fy=k.fy * 1.1)),
                images,
            ),
        ]
        for case, genuine, variant, imgs in cases:
            verdict = judge(variant, imgs, checks_only=args.checks_only)
            right = verdict["accepted"] == genuine
            rows.append(
                {"corpus": name, "source": source, "case": case, "genuine": genuine, "right": right} | verdict
            )
            checks = verdict.get("checks") or {}
            print(
                f"{name:14s} {case:38s} {'accept' if verdict['accepted'] else 'refuse'}"
                f"{'' if right else '  <-- WRONG'}  offset {checks.get('alignment_offset_px')} "
                f"misaligned {checks.get('misaligned_images')} "
                f"sharp {checks.get('sharpness')} "
                f"labels {checks.get('label_disagreements')}/{checks.get('labels_checked')}"
                f" fit {verdict.get('appearance_fit_rms_cm')}",
                flush=True,
            )

    def fraction(source: str | None, genuine: bool) -> float | None:
        sel = [r for r in rows if r["genuine"] == genuine and (source is None or r["source"] == source)]
        return round(float(np.mean([r["right"] for r in sel])), 4) if sel else None

    summary = {
        src or "both": {
            "genuine_accepted": fraction(src, True),
            "corrupted_refused": fraction(src, False),
        }
        for src in ("family", "outside", None)
    }
    result = {
        "set": args.set,
        "checks_only": args.checks_only,
        "thresholds": QUALITY_THRESHOLDS,
        "summary": summary,
        "wrong": [r for r in rows if not r["right"]],
        "rows": rows,
        "seconds": round(time.monotonic() - started, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"gate -> {args.out} ({result['seconds']} s): {summary}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
