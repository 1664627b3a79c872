"""`make bench-speakers`: the trackers on speakers nobody tuned on -> results/speakers.json.

The test speakers are the family's :data:`~encoder.demo.generate.FAMILY_TEST_SEEDS` (bead-free,
photographic skin, cluttered background; ``encoder/demo/generate.py``). Rules, so that a figure
here means something:

- Nobody tunes on these speakers: thresholds, point selections and tracker options are chosen
  on the development speakers (``FAMILY_DEV_SEEDS``, ``--speakers dev``) only.
- The generator version (3) and the test seeds were frozen in commit 94effde ("Demo generator v3
  (freezing commit of the family) ..."), before any tracker change. Any later change to the
  generator that changes the test speakers' data must bump ``GENERATOR_VERSION`` and replace
  ``FAMILY_TEST_SEEDS`` with seeds never used before; this docstring then names the new
  freezing commit.

Per test speaker: the enrolment (``build_speaker_model`` over the corpus, as the service runs it;
the quality gate's verdict with the default thresholds is reported, and the model is measured
even when the gate refuses it), then the 250-frame ``conversation`` tracked by

- ``product``: the encoder's stream tracker (``encoder.process.product_tracker(model)``:
  la_lin, LM, coarse-to-fine re-initialisation), every frame, flagged frames included as published;
- ``la_lin_paper``: the paper's la_lin with Nelder-Mead, warm-started frame to frame, on the first
  ``--paper-frames`` frames (about 0.4 s a frame);
- ``tex_lin``: ``product_tracker(model, appearance="tex_lin")`` (LM), on the first ``--tex-frames`` frames
  (about 1 s a frame).

Figures (RMS 3D error over all model points, camera frame, cm): mean / p95 / max, the oracle floor
(best parameters of the linear model) and the neutral baseline (the neutral posture on every
frame) on the same frames, lip width and aperture RMSE, the tracked aperture at true closures
(true aperture below 0.1 cm), loss-flag precision and recall against "lost = error above 0.3 cm"
and the ROC AUC of the confidence for that, ms per frame. The ablation table lists each tracker
variant measured on the same frames.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import OUTSIDE_DEV_SEEDS, OUTSIDE_TEST_SEEDS, ensure_outside_corpus, first_frames, track_sequence

from encoder.appearance.local import LocalAppearance
from encoder.appearance.training import (
    known_parameters,
    train_tracking_ladder,
)
from encoder.corpus import CorpusSequence, load_image
from encoder.demo.generate import FAMILY_DEV_SEEDS, FAMILY_TEST_SEEDS, GENERATOR_VERSION, ensure_demo_corpus
from encoder.metrics import lip_measures, oracle_floor, parameters_error, tracking_error
from encoder.modelling.speaker import (
    QUALITY_THRESHOLDS,
    SETTING_CANDIDATES,
    build_speaker_model,
)
from encoder.tracking.product import TrackerSettings, frame_tracker, product_tracker, tracking_ladder
from encoder.tracking.solvers import NelderMead
from encoder.tracking.tracker import FaceParameters, Tracker
from proto.geometry import delegate_shape
from proto.speaker import neutral_posture

LOST_CM = 0.3
CLOSED_CM = 0.1
#: A true aperture this wide (cm) must not be shown closed (under CLOSED_CM).
OPEN_CM = 0.2
PERMISSIVE = {
    "min_variance_explained": 0.0,
    "max_held_out_rms_cm": 1e9,
    "max_appearance_fit_rms_cm": 1e9,
    "max_alignment_offset_px": 1e9,
    "max_misaligned_images": 1.0,
    "min_sharpness": 0.0,
    "max_label_disagreement": 1.0,
}


#: Injected loss (frame ranges of the 250-frame conversation): ``black`` frames; a hand-like
#: ``occluder`` over mouth and jaw; the head ``leaving`` the frame (the image shifted 380 px
#: sideways, edges smeared in); ``other``: frames of another speaker.
INJECTED = {
    "black": range(40, 43),
    "occluder": range(90, 96),
    "leaving": range(140, 145),
    "other": range(190, 192),
}


def hand_occluder(image: np.ndarray, *, seed: int) -> np.ndarray:
    """A hand over the lower face: a skin-coloured blob with knuckle shading and fingers' edges,
    covering the mouth and jaw (the lower-middle part of the image)."""
    rng = np.random.default_rng(seed)
    h, w = image.shape[:2]
    out = image.astype(np.float32)
    mask = np.zeros((h, w), np.float32)
    centre = (w // 2 + int(rng.integers(-20, 20)), int(h * 0.62))
    cv2.ellipse(mask, centre, (int(w * 0.22), int(h * 0.2)), float(rng.uniform(-15, 15)), 0, 360, 1.0, -1)
    for k in range(4):  # fingers
        x = centre[0] - int(w * 0.16) + k * int(w * 0.1)
        cv2.ellipse(mask, (x, centre[1] - int(h * 0.2)), (int(w * 0.04), int(h * 0.12)), 0, 0, 360, 1.0, -1)
    mask = cv2.GaussianBlur(mask, (0, 0), 3.0)[..., None]
    skin = np.array([205.0, 150.0, 125.0]) * rng.uniform(0.7, 1.1)
    yy, xx = np.mgrid[0:h, 0:w]
    shading = 1.0 + 0.12 * np.sin(xx / 9.0)[..., None] - 0.1 * ((yy - centre[1]) / h)[..., None]
    hand = skin * shading + rng.normal(0.0, 3.0, image.shape)
    return np.clip(out * (1 - mask) + hand * mask, 0, 255).astype(np.uint8)


def inject_loss(f: int, image: np.ndarray, *, other: list[np.ndarray]) -> np.ndarray:
    """Frame ``f`` with the injected loss of :data:`INJECTED` (unchanged outside its ranges)."""
    if f in INJECTED["black"]:
        return np.zeros_like(image)
    if f in INJECTED["occluder"]:
        return hand_occluder(image, seed=f)
    if f in INJECTED["leaving"]:
        shift = np.float32([[1, 0, 380], [0, 1, 0]])
        return cv2.warpAffine(image, shift, (image.shape[1], image.shape[0]), borderMode=cv2.BORDER_REPLICATE)
    if f in INJECTED["other"]:
        return other[f % len(other)]
    return image


def frames_to_recover(rms: np.ndarray, after: int) -> int | None:
    """Frames after ``after`` (the first frame with the face visible again) until the error is
    back under :data:`LOST_CM` (0: at once)."""
    for k in range(after, len(rms)):
        if rms[k] < LOST_CM:
            return k - after
    return None


def roc_points(confidence: np.ndarray, lost: np.ndarray) -> list[dict[str, float]]:
    """The ROC of "confidence below the threshold" for lost frames, at a few thresholds (the
    product's is 0.3): true-positive and false-positive rates."""
    points = []
    for threshold in (0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 0.95):
        flagged = confidence < threshold
        tpr = float((flagged & lost).sum() / max(lost.sum(), 1))
        fpr = float((flagged & ~lost).sum() / max((~lost).sum(), 1))
        points.append({"threshold": threshold, "tpr": round(tpr, 4), "fpr": round(fpr, 4)})
    return points


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` (higher = more likely positive), ties counted half."""
    pos, neg = scores[positive], scores[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return None
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def truth(model: Any, seq: CorpusSequence) -> dict[str, np.ndarray]:
    """Per frame: oracle floor, neutral baseline, true lip width and aperture."""
    floor, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
    alpha0, pose0 = neutral_posture(model)
    neutral = np.array(
        [
            tracking_error(
                X0=model.X0,
                M_X=model.M_X,
                alpha=alpha0,
                translation=pose0[:3],
                rotation=pose0[3:],
                points_head=seq.points[f],
                pose=seq.poses[f],
            )
            for f in range(len(seq.poses))
        ]
    )
    lips = np.array([lip_measures(p, feature_points=model.feature_points) for p in seq.points])
    # The lips of the oracle's parameters (least squares over all points) as the delegate shows
    # them (lip contact): what the shipped model allows, so the floor of the lip figures too.
    oracle_alpha = known_parameters(model, seq.points)
    oracle_lips = np.array(
        [lip_measures(delegate_shape(model, a), feature_points=model.feature_points) for a in oracle_alpha]
    )
    return {
        "floor": floor,
        "neutral": neutral,
        "width": lips[:, 0],
        "aperture": lips[:, 1],
        "oracle_aperture": oracle_lips[:, 1],
    }


def score(run: dict[str, Any], gt: dict[str, np.ndarray], *, flagged_by: str) -> dict[str, Any]:
    n = len(run["rms"])
    rms = np.asarray(run["rms"])
    width, aperture = np.asarray(run["lip_width"]), np.asarray(run["lip_aperture"])
    confidence = np.asarray(run["confidence"], dtype=np.float64)
    lost_truth = np.asarray(run["rms_fit"]) > LOST_CM  # the fit's error, whatever was published
    flagged = np.asarray(run["lost"], dtype=bool) if flagged_by == "lost" else np.zeros(n, dtype=bool)
    closed = gt["aperture"][:n] < CLOSED_CM
    wide = gt["aperture"][:n] >= OPEN_CM
    # Clean-sequence loss: an error above twice the frame's oracle floor.
    above_2x = np.asarray(run["rms_fit"]) > 2 * gt["floor"][:n]
    ms = np.asarray(run["ms"])

    def r(x: float | None, d: int = 4) -> float | None:
        return None if x is None or not np.isfinite(x) else round(float(x), d)

    return {
        "frames": n,
        "rms_mean_cm": r(rms.mean()),
        "rms_p95_cm": r(np.percentile(rms, 95)),
        "rms_max_cm": r(rms.max()),
        "oracle_floor_cm": r(gt["floor"][:n].mean()),
        "neutral_baseline_cm": r(gt["neutral"][:n].mean()),
        "lip_width_rmse_cm": r(np.sqrt(np.mean((width - gt["width"][:n]) ** 2))),
        "lip_aperture_rmse_cm": r(np.sqrt(np.mean((aperture - gt["aperture"][:n]) ** 2))),
        "lip_aperture_rmse_oracle_cm": r(
            np.sqrt(np.mean((gt["oracle_aperture"][:n] - gt["aperture"][:n]) ** 2))
        ),
        "aperture_at_true_closures_cm": r(aperture[closed].mean()) if closed.any() else None,
        "true_closure_frames": int(closed.sum()),
        "closures_shown_closed": r(np.mean(aperture[closed] < CLOSED_CM)) if closed.any() else None,
        "wide_shown_closed": r(np.mean(aperture[wide] < CLOSED_CM)) if wide.any() else None,
        "mean_over_floor": r(rms.mean() / gt["floor"][:n].mean(), 3),
        "frames_above_2x_floor": int(above_2x.sum()),
        "confidence_roc_auc_2x_floor": r(roc_auc(-confidence, above_2x)),
        "lost_frames": int(lost_truth.sum()),
        "flagged_frames": int(flagged.sum()),
        "unflagged_lost_frames": int((lost_truth & ~flagged).sum()),
        "flag_precision": r((lost_truth & flagged).sum() / flagged.sum()) if flagged.any() else None,
        "flag_recall": r((lost_truth & flagged).sum() / lost_truth.sum()) if lost_truth.any() else None,
        "confidence_roc_auc": r(roc_auc(-confidence, lost_truth)),
        "ms_per_frame_p50": r(np.percentile(ms, 50), 2),
        "ms_per_frame_p99": r(np.percentile(ms, 99), 2),
        "reinitialised_frames": int(np.sum(run["reinitialised"])),
    }


def enrol(corpus: Any) -> tuple[Any, dict[str, Any]]:
    images = [load_image(p) for p in corpus.visemes.image_paths]
    t0 = time.perf_counter()
    model, report = build_speaker_model(corpus, images, thresholds=PERMISSIVE)
    build_s = time.perf_counter() - t0
    reasons = report.failures(QUALITY_THRESHOLDS)
    return model, {
        "gate_accepts": not reasons,
        "gate_reasons": reasons,
        "variance_explained": round(report.variance_explained, 4),
        "held_out_rms_cm": round(report.held_out_rms_cm, 4),
        "appearance_fit_rms_cm": round(report.appearance_fit_rms_cm, 4),
        "build_s": round(build_s, 1),
    }


def objective_bias(model: Any, corpus: Any, seq: CorpusSequence, *, n: int = 25) -> dict[str, Any]:
    """LM of the product's la_lin objective started at the true parameters (the oracle's alpha
    and the true pose), on ``n`` enrolment images and ``n`` sequence frames: where it ends, as
    RMS from the truth and as a ratio to the oracle floor of the same frames. An unbiased
    objective stays near the floor; a biased one drifts away from it."""
    fine = LocalAppearance.from_slot(model.appearance["la_lin"])
    tracker = frame_tracker(model, fine, TrackerSettings.for_appearance(fine))
    out: dict[str, Any] = {}
    v = corpus.visemes
    sets = {
        "enrolment": (list(v.image_paths), np.asarray(v.points), np.asarray(v.poses)),
        "sequence": (list(seq.frame_paths), np.asarray(seq.points), np.asarray(seq.poses)),
    }
    for label, (paths, points, poses) in sets.items():
        pick = np.linspace(0, len(paths) - 1, n).round().astype(int)
        floor, alpha = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=points[pick], poses=poses[pick])
        ended = []
        for k, f in enumerate(pick):
            start = FaceParameters(alpha=alpha[k], translation=poses[f, :3], rotation=poses[f, 3:])
            p = tracker.track(load_image(paths[f]), start=start).parameters
            ended.append(parameters_error(model, p, points_head=points[f], pose=poses[f]))
        out[label] = {
            "frames": int(n),
            "ended_rms_cm": round(float(np.mean(ended)), 4),
            "oracle_floor_cm": round(float(np.mean(floor)), 4),
            "ratio": round(float(np.mean(ended) / np.mean(floor)), 3),
        }
    both = [out[k]["ended_rms_cm"] / out[k]["oracle_floor_cm"] for k in sets]
    out["ratio"] = round(float(np.mean(both)), 3)
    return out


def ablation_trackers(model: Any, corpus: Any) -> dict[str, Any]:
    """The tracker variants of the ablation, each a stream tracker on the same frames: what the
    product was before issue 12 (150 points, the paper's unweighted objective), each addition
    alone, and the product (``encoder.tracking.product.product_tracker``)."""
    v = corpus.visemes
    images = [load_image(p) for p in v.image_paths]
    ladder_150 = train_tracking_ladder(
        model=model,
        images=images,
        points=v.points,
        poses=v.poses,
        labels=v.labels,
        n_points=150,
        selection="signal",
    )
    product = tracking_ladder(model)
    settings = TrackerSettings.for_appearance(product["la_lin"])
    # The enrolment's settings at their defaults (each candidate list's first) instead of chosen
    # per speaker: train_tracking_ladder's own training is exactly that (3 px, prior 0.1, weighted).
    ladder_defaults = train_tracking_ladder(
        model=model,
        images=images,
        points=v.points,
        poses=v.poses,
        labels=v.labels,
        n_points=SETTING_CANDIDATES["spread_points"][0],
    )
    return {
        "before: 150 points, unweighted": product_tracker(
            model, ladder=ladder_150, settings=TrackerSettings(weighted=False)
        ),
        "+ weighted residuals (150 points)": product_tracker(model, ladder=ladder_150),
        "+ the product's points (spread + lips, chosen per speaker), unweighted": product_tracker(
            model, ladder=product, settings=replace(settings, weighted=False)
        ),
        "product with the default settings (not chosen per speaker)": product_tracker(
            model, ladder=ladder_defaults
        ),
        "+ head-pose prior 0.05 (product + prior)": product_tracker(
            model, ladder=product, settings=replace(settings, pose_prior_weight=0.05)
        ),
        "product": product_tracker(model),
    }


def loss_figures(run: dict[str, Any], clean: dict[str, Any]) -> dict[str, Any]:
    """Loss detection with injected loss (``run``) and on the clean sequence (``clean``)."""
    rms = np.asarray(run["rms_fit"])
    flagged = np.asarray(run["lost"], dtype=bool)
    lost = rms > LOST_CM
    confidence = np.asarray(run["confidence"], dtype=np.float64)
    published = np.asarray(run["rms"])
    return {
        "lost_frames": int(lost.sum()),
        "flagged_frames": int(flagged.sum()),
        "unflagged_lost_frames": int((lost & ~flagged).sum()),
        "flag_recall": round(float((lost & flagged).sum() / lost.sum()), 4) if lost.any() else None,
        "flag_precision": round(float((lost & flagged).sum() / flagged.sum()), 4) if flagged.any() else None,
        "confidence_roc_auc": roc_auc(-confidence, lost),
        "confidence_roc": roc_points(confidence, lost),
        "flagged_fraction_clean": round(float(np.mean(clean["lost"])), 4),
        "frames_to_recover": {name: frames_to_recover(published, r.stop) for name, r in INJECTED.items()},
        "published_rms_in_injected_frames_cm": round(
            float(np.mean([published[f] for r in INJECTED.values() for f in r])), 4
        ),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/speakers.json"))
    parser.add_argument("--speakers", choices=("test", "dev"), default="test")
    parser.add_argument(
        "--source",
        choices=("both", "family", "outside"),
        default="both",
        help="the family's speakers, the outside generator's (../shared/outside), or both",
    )
    parser.add_argument(
        "--topology",
        choices=("as-generated", "coarse"),
        default="as-generated",
        help="the outside speakers' mesh as generated, or with every second grid row dropped",
    )
    parser.add_argument("--paper-frames", type=int, default=40)
    parser.add_argument("--tex-frames", type=int, default=15)
    parser.add_argument("--limit", type=int, help="only the first N speakers (a quick look)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    family_seeds = FAMILY_TEST_SEEDS if args.speakers == "test" else FAMILY_DEV_SEEDS
    outside_seeds = OUTSIDE_TEST_SEEDS if args.speakers == "test" else OUTSIDE_DEV_SEEDS
    family_seeds = family_seeds[: args.limit] if args.limit else family_seeds
    outside_seeds = outside_seeds[: args.limit] if args.limit else outside_seeds
    started = time.monotonic()
    speakers: dict[str, Any] = {}
    ablation: dict[str, list[dict[str, Any]]] = {}
    # (source, name) -> corpus; injected "other speaker" frames come from the same source.
    corpora: dict[tuple[str, str], Any] = {}
    if args.source in ("both", "family"):
        for seed in family_seeds:
            corpora["family", f"{args.speakers}-{seed}"] = ensure_demo_corpus(
                args.data, f"{args.speakers}-{seed}"
            )
    if args.source in ("both", "outside"):
        for seed in outside_seeds:
            coarse = args.topology == "coarse"
            name = f"outside-{seed}" + ("-coarse" if coarse else "")
            corpora["outside", name] = ensure_outside_corpus(args.data, seed, drop_rows=coarse)
    order = list(corpora)
    for source, name in order:
        corpus = corpora[source, name]
        model, enrolment = enrol(corpus)
        seq = corpus.sequence("conversation")
        gt = truth(model, seq)
        entry: dict[str, Any] = {"source": source, "enrolment": enrolment, "sequence_frames": len(seq.poses)}
        for label, tracker in ablation_trackers(model, corpus).items():
            run = track_sequence(model, tracker, seq)
            scored = score(run, gt, flagged_by="lost")
            ablation.setdefault(label, []).append(scored | {"source": source})
            if label == "product":
                entry["product"], clean = scored, run
        # Injected loss; frames of another speaker come from the next speaker's conversation.
        same = [key for key in order if key[0] == source]
        other_seq = corpora[same[(same.index((source, name)) + 1) % len(same)]].sequence("conversation")
        other = [
            load_image(p) for p in other_seq.frame_paths[INJECTED["other"].start : INJECTED["other"].stop]
        ]
        injected = track_sequence(
            model, product_tracker(model), seq, corrupt=partial(inject_loss, other=other)
        )
        entry["injected_loss"] = loss_figures(injected, clean)
        entry["objective_bias"] = objective_bias(model, corpus, seq)
        neutral = FaceParameters.from_pose(*neutral_posture(model))
        fine = LocalAppearance.from_slot(model.appearance["la_lin"])
        entry["la_lin_paper"] = score(
            track_sequence(
                model,
                Tracker(model, fine, solver=NelderMead()),
                first_frames(seq, args.paper_frames),
                neutral,
            ),
            gt,
            flagged_by="none",
        )
        entry["tex_lin"] = score(
            track_sequence(
                model, product_tracker(model, appearance="tex_lin"), first_frames(seq, args.tex_frames)
            ),
            gt,
            flagged_by="lost",
        )
        speakers[name] = entry
        p, loss = entry["product"], entry["injected_loss"]
        print(
            f"{name}: gate {'accepts' if enrolment['gate_accepts'] else 'refuses'}; product "
            f"{p['rms_mean_cm']} cm (p95 {p['rms_p95_cm']}, floor {p['oracle_floor_cm']}, neutral "
            f"{p['neutral_baseline_cm']}), aperture RMSE {p['lip_aperture_rmse_cm']}, "
            f"{p['ms_per_frame_p50']} ms; "
            f"injected loss: recall {loss['flag_recall']}, AUC {loss['confidence_roc_auc']}, "
            f"recover {loss['frames_to_recover']}; la_lin paper {entry['la_lin_paper']['rms_mean_cm']}, "
            f"tex_lin {entry['tex_lin']['rms_mean_cm']}; "
            f"from truth {entry['objective_bias']['ratio']}x floor; "
            f"closures shown closed {p['closures_shown_closed']}, wide shown closed {p['wide_shown_closed']}",
            flush=True,
        )

    keys = (
        "rms_mean_cm",
        "rms_p95_cm",
        "rms_max_cm",
        "oracle_floor_cm",
        "neutral_baseline_cm",
        "lip_aperture_rmse_cm",
        "lip_aperture_rmse_oracle_cm",
        "unflagged_lost_frames",
        "ms_per_frame_p50",
        "ms_per_frame_p99",
    )

    def mean_over(rows: list[dict[str, Any]], key: str) -> float | None:
        values = [r[key] for r in rows if r[key] is not None]
        return round(float(np.mean(values)), 4) if values else None

    sources = sorted({s for s, _ in order})
    table = [
        {"tracker": label, "source": src, "frames": "all 250"}
        | {k: mean_over([r for r in rows if r["source"] == src], k) for k in keys}
        for label, rows in ablation.items()
        for src in sources
    ]
    table.append(
        {
            "tracker": "la_lin as in the paper (Nelder-Mead, warm start)",
            "frames": f"first {args.paper_frames}",
        }
        | {k: mean_over([s["la_lin_paper"] for s in speakers.values()], k) for k in keys}
    )
    table.append(
        {"tracker": "tex_lin (LM, no re-initialisation)", "frames": f"first {args.tex_frames}"}
        | {k: mean_over([s["tex_lin"] for s in speakers.values()], k) for k in keys}
    )
    products = [s["product"] for s in speakers.values()]
    by_source = {}
    for src in sources:
        of_source = {n: s["product"] for n, s in speakers.items() if s["source"] == src}
        by_source[src] = {
            "speakers": list(of_source),
            "mean_over_floor": mean_over(list(of_source.values()), "mean_over_floor"),
            "rms_mean_cm": mean_over(list(of_source.values()), "rms_mean_cm"),
        }
    losses = [s["injected_loss"] for s in speakers.values()]
    before_ms = mean_over(ablation["before: 150 points, unweighted"], "ms_per_frame_p50")
    targets = {
        "mean_rms_at_most_2x_floor_and_0.12_cm_and_0.3x_neutral": all(
            p["rms_mean_cm"] <= min(2 * p["oracle_floor_cm"], 0.12, 0.3 * p["neutral_baseline_cm"])
            for p in products
        ),
        "p95_at_most_0.2_cm": all(p["rms_p95_cm"] <= 0.2 for p in products),
        "no_unflagged_lost_frame": all(p["unflagged_lost_frames"] == 0 for p in products)
        and all(x["unflagged_lost_frames"] == 0 for x in losses),
        "aperture_rmse_at_most_0.08_cm": all(p["lip_aperture_rmse_cm"] <= 0.08 for p in products),
        "roc_auc_at_least_0.95": all((x["confidence_roc_auc"] or 0) >= 0.95 for x in losses),
        "recall_at_least_0.95": all((x["flag_recall"] or 0) >= 0.95 for x in losses),
        "at_most_2_percent_flagged_clean": all(x["flagged_fraction_clean"] <= 0.02 for x in losses),
        "recovery_within_3_frames": all(
            v is not None and v <= 3 for x in losses for v in x["frames_to_recover"].values()
        ),
        "speed_not_below_before": (mean_over(products, "ms_per_frame_p50") or 0) <= (before_ms or 0),
        "gate_accepts_every_speaker": all(s["enrolment"]["gate_accepts"] for s in speakers.values()),
        # Issue 22's targets.
        "issue22_mean_at_most_1.5x_floor_and_0.09_cm": all(
            p["rms_mean_cm"] <= min(1.5 * p["oracle_floor_cm"], 0.09) for p in products
        ),
        "issue22_p95_at_most_0.15_cm": all(p["rms_p95_cm"] <= 0.15 for p in products),
        "issue22_aperture_rmse_at_most_0.06_cm": all(p["lip_aperture_rmse_cm"] <= 0.06 for p in products),
        "issue22_90pc_closures_shown_closed": all((p["closures_shown_closed"] or 0) >= 0.9 for p in products),
        "issue22_at_most_2pc_wide_shown_closed": all((p["wide_shown_closed"] or 0) <= 0.02 for p in products),
        "issue22_objective_from_truth_at_most_1.3x_floor": all(
            s["objective_bias"]["ratio"] <= 1.3 for s in speakers.values()
        ),
        "issue22_clean_auc_2x_floor_at_least_0.95": all(
            (p["confidence_roc_auc_2x_floor"] or 0) >= 0.95 for p in products
        ),
    }
    if "outside" in by_source and "family" in by_source:
        targets["issue22_outside_mean_over_floor_at_most_1.2x_family"] = (
            by_source["outside"]["mean_over_floor"] or 0
        ) <= 1.2 * (by_source["family"]["mean_over_floor"] or 0)
    result = {
        "generator_version": GENERATOR_VERSION,
        "split": args.speakers,
        "topology": args.topology,
        "seeds": {"family": list(family_seeds), "outside": list(outside_seeds)},
        "by_source": by_source,
        "lost_definition_cm": LOST_CM,
        "injected": {k: [r.start, r.stop - 1] for k, r in INJECTED.items()},
        "speakers": speakers,
        "ablation": table,
        "targets_met": targets,
        "seconds": round(time.monotonic() - started, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"speakers -> {args.out} ({result['seconds']} s); targets met: {targets}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
