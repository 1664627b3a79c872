"""`make bench-tracker`: speed, accuracy and robustness of the real-time tracker ->
results/tracker.json.

la_lin is trained on the enrolment visemes (the product setting: 150 points, plus sigma 6 and
12 px models for re-initialisation) and tracks ``teleconference`` and ``headmotion`` in one
process on one thread (the Makefile sets ``OMP_NUM_THREADS=1`` etc.; OpenCV is set to one thread
here). Solvers on the same objective:

- ``nelder_mead``: the paper's downhill simplex, each frame warm-started from the previous
  answer, no re-initialisation (it would cost seconds per frame);
- ``lm``: the product's stream tracker (:func:`encoder.tracking.sequence.stream_tracker`):
  Levenberg-Marquardt with the analytic Jacobian, damped constant-velocity start, coarse-to-fine
  multi-start re-initialisation when the confidence drops.

Per solver and sequence: fps and ms per frame (p50, p99) from the decoded RGB frame to the result
(colour conversion and filtering included), evaluations per frame (function + Jacobian; frames
that needed re-initialisation counted apart), RMS 3D error (mean, max) and the frames it
re-initialised and recovered. Apart: the per-frame cost of colour conversion and filtering alone,
and a cProfile of the LM tracker, so that the limit is visible.

Robustness: (1) convergence rate from starts perturbed by 1.5 std in alpha, 5 degrees and 8 mm
(single scale vs coarse-to-fine); (2) a tracking loss injected into ``headmotion`` (black frames,
then a heavily occluded stretch): frames until the error is back under 0.3 cm after each.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import track_sequence
from numpy.typing import NDArray

from encoder.appearance.image_ops import GaussianDerivativeFilter, Region, rgb_to_paper_ycbcr
from encoder.appearance.training import known_parameters, train_tracking_ladder
from encoder.corpus import load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import oracle_floor, tracking_error
from encoder.tracking.sequence import stream_tracker
from encoder.tracking.tracker import CoarseToFineTracker, FaceParameters, Tracker
from proto.camera import camera_from_head, project_points
from service.modelling.build import build_geometric_model

BOUND_CM = 0.3
BLACK = range(60, 63)  # three black frames
OCCLUDED = range(120, 124)  # four frames with the lower half of the face covered


def summarise(run: dict[str, Any], *, exclude: frozenset[int] | set[int] = frozenset()) -> dict[str, Any]:
    ms = np.array(run["ms"])
    evals = np.array(run["evals"])
    reinit = np.array(run["reinitialised"], dtype=bool)
    keep = np.array([f not in exclude for f in range(len(ms))])
    rms = run["rms"][keep]
    return {
        "fps": round(1000.0 / float(np.mean(ms)), 2),
        "ms_per_frame_p50": round(float(np.percentile(ms, 50)), 2),
        "ms_per_frame_p99": round(float(np.percentile(ms, 99)), 2),
        "evals_per_frame": round(float(np.mean(evals[~reinit])), 1) if (~reinit).any() else None,
        "evals_per_reinitialised_frame": round(float(np.mean(evals[reinit])), 1) if reinit.any() else None,
        "rms_cm": round(float(np.mean(rms)), 4),
        "rms_max_cm": round(float(np.max(rms)), 4),
        "frames_above_0_3_cm": int(np.sum(rms > BOUND_CM)),
        "reinitialised_frames": int(reinit.sum()),
        "recovered_failures": int(np.sum(run["recovered"])),
        "lost_frames": int(np.sum(run["lost"])),
    }


def corrupt(f: int, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if f in BLACK:
        return np.zeros_like(image)
    if f in OCCLUDED:
        out = image.copy()
        out[image.shape[0] // 2 - 20 :] = 90  # a grey hand over mouth and jaw
        return out
    return image


def frames_to_recover(rms: NDArray[np.float64], after: int) -> int | None:
    for k in range(after, len(rms)):
        if rms[k] < BOUND_CM:
            return k - after
    return None


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/tracker.json"))
    parser.add_argument("--speaker", default="paper-a")  # the paper's beaded setting
    args = parser.parse_args()
    cv2.setNumThreads(1)
    corpus = ensure_demo_corpus(args.data, args.speaker)
    model, _ = build_geometric_model(corpus)
    v = corpus.visemes
    alpha = known_parameters(model, v.points)
    neutral_index = v.labels.index("neutral")
    images = [load_image(p) for p in v.image_paths]
    ladder = train_tracking_ladder(
        model=model, images=images, points=v.points, poses=v.poses, labels=v.labels
    )
    fine = ladder["la_lin"]
    neutral = FaceParameters.from_pose(alpha[neutral_index], v.poses.mean(axis=0))
    result: dict[str, Any] = {"la_points": len(fine.point_indices)}
    for name in ("teleconference", "headmotion"):
        seq = corpus.sequence(name)
        floor, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
        entry: dict[str, Any] = {"oracle_floor_rms_cm": round(float(floor.mean()), 4)}
        runs = {
            "nelder_mead": track_sequence(model, Tracker(model, fine, solver="nelder_mead"), seq, neutral),
            "lm": track_sequence(model, stream_tracker(model, ladder, neutral=neutral), seq),
        }
        for label, run in runs.items():
            entry[label] = summarise(run)
            if label == "nelder_mead":
                entry[label]["recovered_failures"] = None  # no re-initialisation in the paper's solver
            print(f"{name} {label}: {entry[label]}", flush=True)
        # The per-frame cost of colour conversion and filtering alone, over the tracker's region.
        bank = GaussianDerivativeFilter(fine.sigma0)
        shape = np.asarray(model.X0)[np.asarray(fine.point_indices)]
        uv = project_points(
            camera_from_head(shape, translation=seq.poses[0, :3], rotation=seq.poses[0, 3:]), model.intrinsics
        )
        region = Region.around(
            uv,
            margin=40 + bank.radius,
            image_width=model.intrinsics.width,
            image_height=model.intrinsics.height,
        )
        colour, filtering = [], []
        for image in (load_image(p) for p in seq.frame_paths):
            t0 = time.perf_counter()
            ycc = rgb_to_paper_ycbcr(image)
            t1 = time.perf_counter()
            bank.filter(ycc, region)
            t2 = time.perf_counter()
            colour.append(1000 * (t1 - t0))
            filtering.append(1000 * (t2 - t1))
        entry["colour_ms_p50"] = round(float(np.median(colour)), 3)
        entry["filter_ms_p50"] = round(float(np.median(filtering)), 3)
        entry["filter_region_px"] = [region.width, region.height]
        result[name] = entry

    # Tracking loss injected into headmotion.
    seq = corpus.sequence("headmotion")
    run = track_sequence(model, stream_tracker(model, ladder, neutral=neutral), seq, corrupt=corrupt)
    excluded = set(BLACK) | set(OCCLUDED)
    loss = summarise(run, exclude=excluded)
    loss["black_frames"] = [BLACK.start, BLACK.stop - 1]
    loss["occluded_frames"] = [OCCLUDED.start, OCCLUDED.stop - 1]
    loss["frames_to_recover_after_black"] = frames_to_recover(run["rms"], BLACK.stop)
    loss["frames_to_recover_after_occlusion"] = frames_to_recover(run["rms"], OCCLUDED.stop)
    loss["rms_during_loss_cm"] = [round(float(run["rms"][f]), 3) for f in sorted(excluded)]
    loss["lost_flagged_during_loss"] = int(sum(run["lost"][f] for f in excluded))
    result["headmotion_with_loss"] = loss
    print(f"headmotion with loss: {loss}", flush=True)

    # Convergence from perturbed starts: single scale vs coarse-to-fine.
    truth_alpha = known_parameters(model, seq.points)
    std = np.asarray(model.alpha_training).std(axis=0)
    single = Tracker(model, fine, solver="lm")
    c2f = CoarseToFineTracker(model, [ladder["la_lin_sigma12"], ladder["la_lin_sigma6"], fine], solver="lm")
    converged = {"single_scale": 0, "coarse_to_fine": 0}
    trials = list(range(0, len(seq.frame_paths), 5))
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
    result["perturbed_starts"] = {
        "trials": len(trials),
        "perturbation": "1.5 std in every alpha, 8 mm translation, 5 deg rotation",
        "converged_below_0_3_cm": {k: round(c / len(trials), 3) for k, c in converged.items()},
    }
    print(f"perturbed starts: {result['perturbed_starts']}", flush=True)

    # Where the LM tracker's time goes.
    tracker = stream_tracker(model, ladder, neutral=neutral)
    frames = [load_image(p) for p in seq.frame_paths[:60]]
    profiler = cProfile.Profile()
    profiler.enable()
    for image in frames:
        tracker.track(image)
    profiler.disable()
    stats = pstats.Stats(profiler, stream=io.StringIO())
    total = stats.total_tt  # type: ignore[attr-defined]
    rows = []
    for (file, line, func), (_, _, tottime, cumtime, _) in stats.stats.items():  # type: ignore[attr-defined]
        rows.append((tottime, cumtime, f"{Path(file).name}:{line}({func})"))
    rows.sort(reverse=True)
    result["profile_lm_headmotion"] = {
        "ms_per_frame": round(1000 * total / len(frames), 2),
        "top_self_time_ms_per_frame": {
            where: round(1000 * tottime / len(frames), 2) for tottime, _, where in rows[:12]
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        "tracker: "
        + ", ".join(
            f"{s} LM {result[s]['lm']['fps']:.1f} fps {result[s]['lm']['evals_per_frame']} evals "
            f"{result[s]['lm']['rms_cm']:.3f} cm vs NM {result[s]['nelder_mead']['fps']:.1f} fps "
            f"{result[s]['nelder_mead']['evals_per_frame']:.0f} evals "
            f"{result[s]['nelder_mead']['rms_cm']:.3f} cm (floor {result[s]['oracle_floor_rms_cm']:.3f})"
            for s in ("teleconference", "headmotion")
        )
        + f" -> {args.out}"
    )


def _unit(rng: np.random.Generator) -> NDArray[np.float64]:
    d = rng.normal(size=3)
    out: NDArray[np.float64] = d / np.linalg.norm(d)
    return out


if __name__ == "__main__":
    main()
