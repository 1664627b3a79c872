"""`make bench-tracker`: speed and accuracy of the two solvers on the same objective ->
results/tracker.json (baseline for the real-time tracker issue).

la_lin is trained on the enrolment visemes (the product setting) and tracks ``teleconference``
and ``headmotion`` with Nelder-Mead and with Levenberg-Marquardt (analytic Jacobian), in one
process on one thread, each frame warm-started from the previous answer (``lm_predicted``: from
the damped constant-velocity prediction instead). Per solver and sequence:
fps and ms per frame (p50, p99) from the decoded RGB frame to the result, evaluations per frame
(function + Jacobian), RMS 3D error (mean, max), and, apart, the cost of the colour conversion and
the filtering alone, so that the limit is visible.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import track_sequence

from encoder.appearance.image_ops import GaussianDerivativeFilter, Region, rgb_to_paper_ycbcr
from encoder.appearance.training import known_parameters, train_on_visemes
from encoder.corpus import load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import oracle_floor
from encoder.tracking.tracker import FaceParameters, Tracker
from proto.camera import camera_from_head, project_points
from service.modelling.build import build_geometric_model


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/tracker.json"))
    parser.add_argument("--speaker", default="demo-a")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    corpus = ensure_demo_corpus(args.data, args.speaker)
    model, _ = build_geometric_model(corpus)
    v = corpus.visemes
    alpha = known_parameters(model, v.points)
    neutral = v.labels.index("neutral")
    app = train_on_visemes(
        "la_lin",
        model=model,
        images=[load_image(p) for p in v.image_paths],
        points=v.points,
        poses=v.poses,
        labels=v.labels,
    )
    result: dict[str, Any] = {}
    for name in ("teleconference", "headmotion"):
        seq = corpus.sequence(name)
        floor, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
        entry: dict[str, Any] = {"oracle_floor_rms_cm": round(float(floor.mean()), 4)}
        for label, solver, predict in (
            ("nelder_mead", "nelder_mead", False),
            ("lm", "lm", False),
            ("lm_predicted", "lm", True),
        ):
            tracker = Tracker(model, app, solver=solver)
            start = FaceParameters.from_pose(alpha[neutral], v.poses.mean(axis=0))
            run = track_sequence(model, tracker, seq, start, predict=predict)
            ms, evals, rms, confidence = run["ms"], run["evals"], run["rms"], run["confidence"]
            entry[label] = {
                "fps": round(1000.0 / float(np.mean(ms)), 2),
                "ms_per_frame_p50": round(float(np.percentile(ms, 50)), 2),
                "ms_per_frame_p99": round(float(np.percentile(ms, 99)), 2),
                "evals_per_frame": round(float(np.mean(evals)), 1),
                "rms_cm": round(float(np.mean(rms)), 4),
                "rms_max_cm": round(float(np.max(rms)), 4),
                "frames_below_confidence_0_5": int(np.sum(np.array(confidence) < 0.5)),
            }
            print(f"{name} {label}: {entry[label]}", flush=True)
        # The per-frame cost of colour conversion and filtering alone, over the same region.
        bank = GaussianDerivativeFilter(app.sigma0)
        shape = np.asarray(model.X0)[np.asarray(app.point_indices)]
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        "tracker: "
        + ", ".join(
            f"{s} LM {result[s]['lm']['fps']:.1f} fps {result[s]['lm']['evals_per_frame']:.0f} evals "
            f"{result[s]['lm']['rms_cm']:.3f} cm vs NM {result[s]['nelder_mead']['fps']:.1f} fps "
            f"{result[s]['nelder_mead']['evals_per_frame']:.0f} evals "
            f"{result[s]['nelder_mead']['rms_cm']:.3f} cm"
            for s in result
        )
        + f" -> {args.out}"
    )


if __name__ == "__main__":
    main()
