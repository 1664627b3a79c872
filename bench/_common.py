"""Shared by the benchmark scripts: tracking a corpus sequence frame by frame."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from encoder.corpus import CorpusError, CorpusSequence, EnrolmentCorpus, load_image, read_corpus
from encoder.importers.holdout import import_holdout_speaker
from encoder.metrics import lip_measures, tracking_error
from encoder.tracking.sequence import SequenceTracker
from encoder.tracking.tracker import CoarseToFineTracker, FaceParameters, Tracker, predict_start
from proto.artifact import SpeakerModel
from proto.geometry import delegate_shape

Corrupt = Callable[[int, NDArray[np.uint8]], NDArray[np.uint8]]


def first_frames(seq: CorpusSequence, n: int | None) -> CorpusSequence:
    """The sequence cut to its first ``n`` frames (all of them for ``None``)."""
    if n is None or seq.n_frames <= n:
        return seq
    return replace(
        seq,
        frame_paths=seq.frame_paths[:n],
        points=seq.points[:n],
        poses=seq.poses[:n],
        extras={k: v[:n] for k, v in seq.extras.items()},
    )


def track_sequence(
    model: SpeakerModel,
    tracker: Tracker | CoarseToFineTracker | SequenceTracker,
    seq: CorpusSequence,
    start: FaceParameters | None = None,
    *,
    predict: bool = False,
    corrupt: Corrupt | None = None,
) -> dict[str, Any]:
    """Track every frame. A :class:`SequenceTracker` keeps its own starts (prediction,
    re-initialisation) and is scored as published (a lost frame: the held posture); a per-frame
    tracker starts each frame from the previous answer (or from the damped constant-velocity
    prediction with ``predict``), the first from ``start``. ``corrupt(f,
    image)`` may replace frames (simulated tracking loss). Times only the tracking call (decoded
    RGB frame to result). Returns per-frame ``rms`` (cm, camera frame, as published), ``rms_fit``
    (the fit's error, also for a lost frame), ``evals``, ``ms``,
    ``confidence``, ``reinitialised``, ``recovered``, ``lost``, ``params`` (``[alpha, t, r]``),
    ``lip_width`` and ``lip_aperture`` (cm)."""
    keys = ("rms", "rms_fit", "evals", "ms", "confidence", "reinitialised", "recovered", "lost", "params")
    out: dict[str, list[Any]] = {k: [] for k in (*keys, "lip_width", "lip_aperture")}
    if not isinstance(tracker, SequenceTracker) and start is None:
        raise ValueError("a per-frame tracker needs the first frame's start")
    previous, before = start, None
    for f, path in enumerate(seq.frame_paths):
        image = load_image(path)
        if corrupt is not None:
            image = corrupt(f, image)
        if isinstance(tracker, SequenceTracker):
            t0 = time.perf_counter()
            streamed = tracker.track(image)
            out["ms"].append(1000.0 * (time.perf_counter() - t0))
            # Scored as published: a lost frame carries the held posture, not the failed fit.
            fit = streamed.result.parameters
            result = replace(streamed.result, parameters=streamed.published)
            evals = streamed.n_evaluations
            flags = (streamed.reinitialised, streamed.recovered, streamed.lost)
        else:
            assert previous is not None
            begin = predict_start(previous, before) if predict else previous
            t0 = time.perf_counter()
            result = tracker.track(image, start=begin)
            out["ms"].append(1000.0 * (time.perf_counter() - t0))
            before, previous = previous, result.parameters
            evals, flags = result.n_evaluations, (False, False, False)
            fit = result.parameters
        p = result.parameters

        def error(q: FaceParameters, f: int = f) -> float:
            return tracking_error(
                X0=model.X0,
                M_X=model.M_X,
                alpha=q.alpha,
                translation=q.translation,
                rotation=q.rotation,
                points_head=seq.points[f],
                pose=seq.poses[f],
            )

        out["rms"].append(error(p))
        out["rms_fit"].append(error(fit))
        out["evals"].append(evals)
        out["confidence"].append(result.confidence)
        for key, flag in zip(("reinitialised", "recovered", "lost"), flags, strict=True):
            out[key].append(flag)
        out["params"].append(np.concatenate([p.alpha, p.translation, p.rotation]))
        # The lips as the delegate shows them (the lip-contact rule, proto/SPEC.md 2.2).
        width, aperture = lip_measures(delegate_shape(model, p.alpha), feature_points=model.feature_points)
        out["lip_width"].append(width)
        out["lip_aperture"].append(aperture)
    return {k: np.array(v) if k in ("rms", "params") else v for k, v in out.items()}


# ---------------------------------------------------------------------------------------------
# Speakers of the independent hold-out generator (``../shared/outside/``: called, never copied)

#: Seeds anything may be tuned on, and seeds that are only measured (its README's split).
OUTSIDE_DEV_SEEDS: tuple[int, ...] = tuple(range(106, 120))
OUTSIDE_TEST_SEEDS: tuple[int, ...] = tuple(range(100, 106))
OUTSIDE_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "outside"


def outside_generator(folder: Path | None = None) -> Path:
    """The hold-out generator's folder (``--outside``, else ``../shared/outside``); raises
    ``FileNotFoundError`` naming what is missing."""
    where = folder or OUTSIDE_DEFAULT
    if not (where / "holdout.py").is_file():
        raise FileNotFoundError(
            f"{where}/holdout.py not found: the outside speakers need the hold-out generator "
            "(pass --outside DIR)"
        )
    return where


def ensure_outside_corpus(
    data_dir: Path, seed: int, *, drop_rows: bool = False, generator: Path | None = None
) -> EnrolmentCorpus:
    """The imported corpus of outside speaker ``seed`` (``outside-<seed>``, or
    ``outside-<seed>-coarse`` with every second grid row dropped) under ``data_dir``: the
    generator's folder is made once (``data_dir/outside/seed-<seed>``, about 30 s), then imported
    with :func:`encoder.importers.holdout.import_holdout_speaker`."""
    name = f"outside-{seed}" + ("-coarse" if drop_rows else "")
    root = data_dir / name / "corpus"
    if root.exists():
        try:
            return read_corpus(root, check_images=False)
        except CorpusError:
            shutil.rmtree(root)
    raw = data_dir / "outside" / f"seed-{seed}"
    if not (raw / "sequence" / "truth.npz").is_file():
        script = outside_generator(generator) / "holdout.py"
        shutil.rmtree(raw, ignore_errors=True)
        raw.parent.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            [sys.executable, str(script), "generate", "--out", str(raw), "--seed", str(seed)],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    return import_holdout_speaker(raw, root, speaker_id=name, drop_rows=drop_rows)
