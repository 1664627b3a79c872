"""Shared by the benchmark scripts: tracking a corpus sequence frame by frame."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from decoder.geometry import shape_from_alpha
from encoder.corpus import CorpusSequence, load_image
from encoder.metrics import lip_measures, tracking_error
from encoder.tracking.tracker import CoarseToFineTracker, FaceParameters, Tracker, predict_start
from proto.artifact import SpeakerModel


def track_sequence(
    model: SpeakerModel,
    tracker: Tracker | CoarseToFineTracker,
    seq: CorpusSequence,
    start: FaceParameters,
    *,
    predict: bool = False,
) -> dict[str, Any]:
    """Track every frame, each started from the previous answer (or from the damped
    constant-velocity prediction with ``predict``). Times only ``tracker.track`` (decoded RGB frame
    to result). Returns per-frame ``rms`` (cm, camera frame), ``evals``, ``ms``, ``confidence``,
    ``params`` (``[alpha, t, r]``), ``lip_width`` and ``lip_aperture`` (cm)."""
    out: dict[str, list[Any]] = {
        k: [] for k in ("rms", "evals", "ms", "confidence", "params", "lip_width", "lip_aperture")
    }
    previous, before = start, None
    for f, path in enumerate(seq.frame_paths):
        image = load_image(path)
        begin = predict_start(previous, before) if predict else previous
        t0 = time.perf_counter()
        result = tracker.track(image, start=begin)
        out["ms"].append(1000.0 * (time.perf_counter() - t0))
        before, previous = previous, result.parameters
        p = result.parameters
        out["rms"].append(
            tracking_error(
                X0=model.X0,
                M_X=model.M_X,
                alpha=p.alpha,
                translation=p.translation,
                rotation=p.rotation,
                points_head=seq.points[f],
                pose=seq.poses[f],
            )
        )
        out["evals"].append(result.n_evaluations)
        out["confidence"].append(result.confidence)
        out["params"].append(np.concatenate([p.alpha, p.translation, p.rotation]))
        width, aperture = lip_measures(
            shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=p.alpha), feature_points=model.feature_points
        )
        out["lip_width"].append(width)
        out["lip_aperture"].append(aperture)
    return {k: np.array(v) if k in ("rms", "params") else v for k, v in out.items()}
