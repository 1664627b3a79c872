"""`make bench-tracker`: the product tracker's speed on speakers nobody tuned on ->
results/tracker.json (issue 13).

The speakers are the family's bead-free test speakers (``FAMILY_TEST_SEEDS``; ``--speakers dev``
for the development ones), each enrolled as the service does (``build_speaker_model``), then the
250-frame ``conversation`` tracked by the encoder's stream tracker
(``encoder.process.product_tracker(model)``) on one thread, every frame, with the injected
loss of ``bench/speakers.py`` (black frames, a hand over the mouth, the head leaving the frame,
frames of another speaker): re-initialisations are in the figures.

Per speaker and pooled over all frames of all speakers: ms per frame p50 / p99 / max from the
decoded RGB frame to the result (colour conversion and filtering included; decoding the stored
PNG is timed apart), fps, evaluations per frame, mean / p95 RMS 3D error over the frames outside
the injected loss beside the oracle floor and beside the figure the product reached before issue
13 (``bench-speakers`` at commit 8302afc), unflagged lost frames, frames to recover after each
injected loss. When ``mediapipe`` is installed (``make mediapipe``), MediaPipe FaceMesh (video
mode, 468 landmarks) on the same frames in the same run, and the ratio of the two p50 times.
Then the per-stage profile of the tracker (cProfile over one speaker's run, grouped by stage),
and the convergence rate from perturbed starts, single scale against coarse to fine.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import time
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import OUTSIDE_DEV_SEEDS, OUTSIDE_TEST_SEEDS, ensure_outside_corpus, track_sequence
from numpy.typing import NDArray
from speakers import INJECTED, enrol, frames_to_recover, inject_loss, score, truth

from encoder.appearance.local import LocalAppearance
from encoder.appearance.training import known_parameters, train_tracking_ladder
from encoder.corpus import load_image
from encoder.demo.generate import FAMILY_DEV_SEEDS, FAMILY_TEST_SEEDS, ensure_demo_corpus
from encoder.metrics import tracking_error
from encoder.tracking.product import TrackerSettings, frame_tracker, product_tracker
from encoder.tracking.solvers import LevenbergMarquardt
from encoder.tracking.tracker import CoarseToFineTracker, FaceParameters

BOUND_CM = 0.3
#: The product's mean RMS (cm) on each test speaker's conversation before issue 13
#: (``make bench-speakers`` at commit 8302afc, ``speakers.<id>.product.rms_mean_cm``).
BEFORE_RMS_CM = {5201: 0.0636, 5202: 0.0557, 5203: 0.0527, 5204: 0.0606, 5205: 0.0509, 5206: 0.0459}
TARGETS = {"ms_p50": 3.3, "ms_p99": 10.0, "rms_increase_cm": 0.005, "recovery_frames": 3}

#: Profile stages: (name, functions whose time belongs to it: ``file:function`` suffixes).
STAGES = (
    ("colour, halving and Gaussian (term.frame)", ("local.py:frame",), "cum"),
    ("residual and Jacobian kernel (numba)", ("kernels.py:local_appearance_residuals",), "self"),
    ("LM normal equations (numpy)", ("solvers.py:_solve_normal_equations", "_linalg.py:solve"), "self"),
    (
        "priors and stacking",
        ("tracker.py:prior_residuals", "tracker.py:jacobian", "tracker.py:residuals"),
        "self",
    ),
)


def mediapipe_times(frames: list[NDArray[np.uint8]]) -> dict[str, Any] | None:
    """FaceMesh in video mode on ``frames``: ms per frame and faces found; None without mediapipe."""
    try:
        import mediapipe as mp  # installed by `make mediapipe` only
    except ImportError:
        return None
    mesh = mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False)
    mesh.process(frames[0])  # the graph's first run builds it
    ms, found = [], 0
    for frame in frames:
        t0 = time.perf_counter()
        result = mesh.process(frame)
        ms.append(1000 * (time.perf_counter() - t0))
        found += int(bool(result.multi_face_landmarks))
    mesh.close()
    return {"ms": ms, "faces_found": found}


def stage_profile(tracker: Any, frames: list[NDArray[np.uint8]]) -> dict[str, Any]:
    """Per-stage ms per frame of ``tracker`` over ``frames`` (cProfile), and the top functions."""
    profiler = cProfile.Profile()
    profiler.enable()
    t0 = time.perf_counter()
    for image in frames:
        tracker.track(image)
    wall = time.perf_counter() - t0
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    per_frame = 1000.0 / len(frames)
    named = {f"{Path(file).name}:{func}": (tt, ct) for (file, _, func), (_, _, tt, ct, _) in stats.items()}
    stages: dict[str, float] = {}
    accounted = 0.0
    for name, functions, which in STAGES:
        seconds = sum(named.get(f, (0.0, 0.0))[0 if which == "self" else 1] for f in functions)
        stages[name] = round(seconds * per_frame, 3)
        accounted += seconds
    total = sum(tt for tt, _ in named.values())
    stages["everything else (Python glue, scipy, allocation)"] = round((total - accounted) * per_frame, 3)
    top = sorted(((tt, name) for name, (tt, _) in named.items()), reverse=True)[:12]
    return {
        "frames": len(frames),
        "ms_per_frame_profiled": round(total * per_frame, 3),
        "ms_per_frame_wall_under_profiler": round(wall * per_frame, 3),
        "stages_ms_per_frame": stages,
        "top_self_time_ms_per_frame": {name: round(tt * per_frame, 3) for tt, name in top},
    }


def perturbed_starts(model: Any, seq: Any, ladder: list[LocalAppearance]) -> dict[str, Any]:
    """Convergence below 0.3 cm from starts 1.5 std, 8 mm and 5 degrees off the truth."""
    truth_alpha = known_parameters(model, seq.points)
    std = np.asarray(model.alpha_training).std(axis=0)
    # Levenberg-Marquardt at its default tolerances, weighted.
    single = frame_tracker(model, ladder[-1], TrackerSettings(), solver=LevenbergMarquardt())
    c2f = CoarseToFineTracker(
        [frame_tracker(model, app, TrackerSettings(), solver=LevenbergMarquardt()) for app in ladder]
    )
    converged = {"single_scale": 0, "coarse_to_fine": 0}
    trials = list(range(0, seq.n_frames, 10))
    for f in trials:
        rng = np.random.default_rng(f)
        start = FaceParameters(
            alpha=truth_alpha[f] + 1.5 * std * np.sign(rng.normal(size=len(std))),
            translation=seq.poses[f, :3] + 0.8 * _unit(rng),
            rotation=seq.poses[f, 3:] + np.radians(5) * _unit(rng),
        )
        image = load_image(seq.frame_paths[f])
        for label, tracker in (("single_scale", single), ("coarse_to_fine", c2f)):
            p = tracker.track(image, start=start).parameters
            error = tracking_error(
                X0=model.X0,
                M_X=model.M_X,
                alpha=p.alpha,
                translation=p.translation,
                rotation=p.rotation,
                points_head=seq.points[f],
                pose=seq.poses[f],
            )
            converged[label] += int(error < BOUND_CM)
    return {
        "trials": len(trials),
        "perturbation": "1.5 std in every alpha, 8 mm translation, 5 deg rotation",
        "converged_below_0_3_cm": {k: round(c / len(trials), 3) for k, c in converged.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/tracker.json"))
    parser.add_argument("--speakers", choices=("test", "dev"), default="test")
    parser.add_argument("--source", choices=("both", "family", "outside"), default="both")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    family = FAMILY_TEST_SEEDS if args.speakers == "test" else FAMILY_DEV_SEEDS
    outside = OUTSIDE_TEST_SEEDS if args.speakers == "test" else OUTSIDE_DEV_SEEDS
    corpora: dict[str, Any] = {}
    if args.source in ("both", "family"):
        corpora |= {
            f"{args.speakers}-{s}": ensure_demo_corpus(args.data, f"{args.speakers}-{s}") for s in family
        }
    if args.source in ("both", "outside"):
        corpora |= {f"outside-{s}": ensure_outside_corpus(args.data, s) for s in outside}
    seeds = list(corpora)
    injected = set().union(*INJECTED.values())
    result: dict[str, Any] = {
        "split": args.speakers,
        "speaker_names": seeds,
        "targets": TARGETS,
        "speakers": {},
    }
    pooled_ms: list[float] = []
    pooled_mp: list[float] = []
    pooled_before: list[float] = []
    profiled: tuple[Any, list[NDArray[np.uint8]]] | None = None
    for name, corpus in corpora.items():
        seed = int(name.split("-")[1])
        model, enrolment = enrol(corpus)
        seq = corpus.sequence("conversation")
        same = [n for n in seeds if n.startswith("outside") == name.startswith("outside")]
        other_seq = corpora[same[(same.index(name) + 1) % len(same)]].sequence("conversation")
        other = [
            load_image(p) for p in other_seq.frame_paths[INJECTED["other"].start : INJECTED["other"].stop]
        ]
        decode_ms, frames = [], []
        for f, path in enumerate(seq.frame_paths):
            t0 = time.perf_counter()
            image = load_image(path)
            decode_ms.append(1000 * (time.perf_counter() - t0))
            frames.append(inject_loss(f, image, other=other))
        tracker = product_tracker(model)
        run = track_sequence(model, tracker, seq, corrupt=partial(inject_loss, other=other))
        gt = truth(model, seq)
        keep = np.array([f not in injected for f in range(seq.n_frames)])
        clean = {k: np.asarray(v)[keep] for k, v in run.items()}
        s = score(clean, {k: v[keep] for k, v in gt.items()}, flagged_by="lost")
        whole = score(run, gt, flagged_by="lost")
        ms = np.asarray(run["ms"])
        pooled_ms += list(ms)
        # Side by side, same frames, same run: the tracker before issue 22's point choice (320
        # points spread over the face, no lips added).
        v = corpus.visemes
        before_ladder = train_tracking_ladder(
            model=model,
            images=[load_image(p) for p in v.image_paths],
            points=v.points,
            poses=v.poses,
            labels=v.labels,
            n_points=320,
            selection="spread",
        )
        before = product_tracker(model, ladder=before_ladder)
        before_run = track_sequence(model, before, seq, corrupt=partial(inject_loss, other=other))
        before_ms = np.asarray(before_run["ms"])
        pooled_before += list(before_ms)
        before_clean = score(
            {k: np.asarray(v)[keep] for k, v in before_run.items()},
            {k: v[keep] for k, v in gt.items()},
            flagged_by="lost",
        )
        entry: dict[str, Any] = {
            "enrolment": enrolment,
            "ms_per_frame_p50": round(float(np.percentile(ms, 50)), 3),
            "ms_per_frame_p99": round(float(np.percentile(ms, 99)), 3),
            "ms_per_frame_max": round(float(ms.max()), 2),
            "png_decode_ms_p50": round(float(np.median(decode_ms)), 3),
            "evals_per_frame_p50": float(np.median(run["evals"])),
            "rms_mean_cm": s["rms_mean_cm"],
            "rms_p95_cm": s["rms_p95_cm"],
            "oracle_floor_cm": s["oracle_floor_cm"],
            "rms_mean_before_cm": BEFORE_RMS_CM.get(seed),
            "points": len(LocalAppearance.from_slot(model.appearance["la_lin"]).point_indices),
            "before_issue22": {
                "points": len(before_ladder["la_lin"].point_indices),
                "ms_per_frame_p50": round(float(np.percentile(before_ms, 50)), 3),
                "ms_per_frame_p99": round(float(np.percentile(before_ms, 99)), 3),
                "rms_mean_cm": before_clean["rms_mean_cm"],
                "lip_aperture_rmse_cm": before_clean["lip_aperture_rmse_cm"],
            },
            "ratio_p50_to_before_issue22": round(
                float(np.percentile(ms, 50) / np.percentile(before_ms, 50)), 3
            ),
            "ratio_p99_to_before_issue22": round(
                float(np.percentile(ms, 99) / np.percentile(before_ms, 99)), 3
            ),
            "lip_aperture_rmse_cm": s["lip_aperture_rmse_cm"],
            "unflagged_lost_frames": whole["unflagged_lost_frames"],
            "flag_recall": whole["flag_recall"],
            "reinitialised_frames": whole["reinitialised_frames"],
            "frames_to_recover": {
                k: frames_to_recover(np.asarray(run["rms"]), r.stop) for k, r in INJECTED.items()
            },
        }
        mp = mediapipe_times(frames)
        if mp is not None:
            mp_ms = np.asarray(mp["ms"])
            pooled_mp += list(mp_ms)
            entry["mediapipe_ms_p50"] = round(float(np.percentile(mp_ms, 50)), 3)
            entry["mediapipe_ms_p99"] = round(float(np.percentile(mp_ms, 99)), 3)
            entry["mediapipe_faces_found"] = mp["faces_found"]
            entry["ratio_p50_ours_to_mediapipe"] = round(
                entry["ms_per_frame_p50"] / entry["mediapipe_ms_p50"], 3
            )
        result["speakers"][name] = entry
        print(f"{name}: {entry}", flush=True)
        if profiled is None:
            ladder = [
                LocalAppearance.from_slot(model.appearance[s]) for s in ("la_lin_sigma12", "la_lin_sigma6")
            ]
            ladder.append(LocalAppearance.from_slot(model.appearance["la_lin"]))
            result["perturbed_starts"] = perturbed_starts(model, seq, ladder)
            profiled = (product_tracker(model), frames)
    assert profiled is not None
    result["profile"] = stage_profile(*profiled)
    ms = np.asarray(pooled_ms)
    entries = list(result["speakers"].values())
    rms_increase = [
        e["rms_mean_cm"] - e["rms_mean_before_cm"] for e in entries if e["rms_mean_before_cm"] is not None
    ]
    pooled: dict[str, Any] = {
        "frames": len(ms),
        "ms_per_frame_p50": round(float(np.percentile(ms, 50)), 3),
        "ms_per_frame_p99": round(float(np.percentile(ms, 99)), 3),
        "ms_per_frame_max": round(float(ms.max()), 2),
        "fps_mean": round(1000.0 / float(ms.mean()), 1),
        "before_issue22_ms_per_frame_p50": round(float(np.percentile(pooled_before, 50)), 3),
        "before_issue22_ms_per_frame_p99": round(float(np.percentile(pooled_before, 99)), 3),
        "rms_mean_cm": round(float(np.mean([e["rms_mean_cm"] for e in entries])), 4),
        "oracle_floor_cm": round(float(np.mean([e["oracle_floor_cm"] for e in entries])), 4),
        "max_rms_increase_over_before_cm": round(max(rms_increase), 4) if rms_increase else None,
        "unflagged_lost_frames": sum(e["unflagged_lost_frames"] for e in entries),
        "max_frames_to_recover": max(
            (v for e in entries for v in e["frames_to_recover"].values() if v is not None), default=None
        ),
    }
    if pooled_mp:
        mp_ms = np.asarray(pooled_mp)
        pooled["mediapipe_ms_p50"] = round(float(np.percentile(mp_ms, 50)), 3)
        pooled["mediapipe_ms_p99"] = round(float(np.percentile(mp_ms, 99)), 3)
        pooled["ratio_p50_ours_to_mediapipe"] = round(
            pooled["ms_per_frame_p50"] / pooled["mediapipe_ms_p50"], 3
        )
    else:
        pooled["mediapipe"] = "not installed (make mediapipe)"
    result["pooled"] = pooled
    result["targets_met"] = {
        "ms_p50": pooled["ms_per_frame_p50"] <= TARGETS["ms_p50"],
        "ms_p99": pooled["ms_per_frame_p99"] <= TARGETS["ms_p99"],
        "rms_within_0_005_cm_of_before": pooled["max_rms_increase_over_before_cm"] is None
        or pooled["max_rms_increase_over_before_cm"] <= TARGETS["rms_increase_cm"],
        "recovery_within_3_frames": pooled["max_frames_to_recover"] is not None
        and pooled["max_frames_to_recover"] <= TARGETS["recovery_frames"],
        "no_unflagged_lost_frame": pooled["unflagged_lost_frames"] == 0,
        "issue22_p50_p99_within_1.2x_of_before": all(
            e["ratio_p50_to_before_issue22"] <= 1.2 and e["ratio_p99_to_before_issue22"] <= 1.2
            for e in entries
        ),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"pooled: {pooled}\ntargets met: {result['targets_met']}\nprofile: {result['profile']} -> {args.out}"
    )


def _unit(rng: np.random.Generator) -> NDArray[np.float64]:
    d = rng.normal(size=3)
    out: NDArray[np.float64] = d / np.linalg.norm(d)
    return out


if __name__ == "__main__":
    main()
