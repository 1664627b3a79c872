"""``facecodec-score``: score an encoder record against a corpus sequence with 3D ground truth.

For people with capture rigs: film a speaker whose corpus sequence has true 3D points (beads,
motion capture, a synthetic generator), run the encoder on the frames with ``--offline
--record enc.jsonl`` (every frame exactly once), then::

    facecodec-score --record enc.jsonl --corpus CORPUS --sequence NAME --model M.fcmodel --out DIR

It writes ``DIR/frames.csv`` (one row per scored frame), ``DIR/summary.json`` and
``DIR/plot.png`` (lip aperture and width against the truth, and the RMS error per frame), and
prints the summary. Errors are the RMS 3D error over the model points in the camera frame, cm,
as published (a lost frame counts with the held posture the encoder sent), over the points the
sequence measures (every point for complete ground truth, else its marked points); beside them
the oracle floor (the best parameters of the linear model) and the neutral baseline (the neutral
posture on every frame) on the same frames when the ground truth is complete. The command line,
the record format (``docs/evaluation.md``) and these outputs are kept stable.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from encoder.corpus import CorpusError, read_corpus
from encoder.metrics import lip_measures, oracle_floor
from proto.artifact import ArtifactError, SpeakerModel
from proto.camera import camera_from_head
from proto.frame_record import FrameRecord, parse_frame_records
from proto.geometry import delegate_shape, shape_from_alpha
from proto.speaker import neutral_posture
from transport.artifact_files import load_artifact
from transport.options import add_version_argument, plain

F64 = NDArray[np.float64]
LOST_CM = 0.3


def read_record(path: Path) -> list[FrameRecord]:
    """The encoder record's frames (:mod:`proto.frame_record`; lines with or without ``format``).

    Raises
    ------
    ValueError
        ``"<path>:<line>: not a frame record (...)"``, or a decoder's record.
    """
    return parse_frame_records(path.read_text(encoding="utf-8").splitlines(), source=str(path), end="encoder")


def _rms(predicted: F64, truth: F64) -> float:
    keep = np.all(np.isfinite(truth), axis=1)
    return float(np.sqrt(np.mean(np.sum((predicted[keep] - truth[keep]) ** 2, axis=1))))


def _lips(points: F64, model: SpeakerModel) -> tuple[float, float]:
    try:
        width, aperture = lip_measures(points, feature_points=model.feature_points)
    except KeyError:
        return float("nan"), float("nan")
    return width, aperture


def score(model: SpeakerModel, record: list[FrameRecord], points: F64, poses: F64) -> dict[str, Any]:
    """Per-frame rows and the summary of a record against ``points`` ``(n_frames, n_points, 3)``
    (head frame, NaN where not measured) and ``poses`` ``(n_frames, 6)``."""
    if record and model.n_params != record[0].parameters.n_alpha:
        raise ValueError("the record's alpha does not have the model's parameter count")
    rows = []
    for entry in record:
        f = entry.source_index
        if f is None:
            raise ValueError(f"record frame {entry.sequence}: no source_index (a decoder's record?)")
        if not 0 <= f < len(poses):
            raise ValueError(f"record frame {f} is outside the sequence's {len(poses)} frames")
        alpha, pose = entry.parameters.alpha, entry.parameters.pose
        shape = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
        predicted = camera_from_head(shape, translation=pose[:3], rotation=pose[3:])
        truth = camera_from_head(points[f], translation=poses[f, :3], rotation=poses[f, 3:])
        # The lips as a decoder shows them (the contact rule); the 3D error of the linear shape.
        width, aperture = _lips(delegate_shape(model, alpha), model)
        true_width, true_aperture = _lips(points[f], model)
        rows.append(
            {
                "frame": f,
                "rms_cm": _rms(predicted, truth),
                "lip_width_cm": width,
                "lip_width_true_cm": true_width,
                "lip_aperture_cm": aperture,
                "lip_aperture_true_cm": true_aperture,
                "confidence": entry.confidence,
                "lost": bool(entry.lost),
            }
        )
    frames = np.array([r["frame"] for r in rows], dtype=np.intp)
    rms = np.array([r["rms_cm"] for r in rows])

    def rmse(a: str, b: str) -> float | None:
        d = np.array([r[a] - r[b] for r in rows])
        d = d[np.isfinite(d)]
        return round(float(np.sqrt(np.mean(d * d))), 4) if len(d) else None

    complete = bool(np.all(np.isfinite(points[frames])))
    summary: dict[str, Any] = {
        "frames_scored": len(rows),
        "frames_in_sequence": int(len(poses)),
        "frames_missing": int(len(poses) - len(set(frames.tolist()))),
        "rms_mean_cm": round(float(rms.mean()), 4),
        "rms_p95_cm": round(float(np.percentile(rms, 95)), 4),
        "rms_max_cm": round(float(rms.max()), 4),
        "lip_width_rmse_cm": rmse("lip_width_cm", "lip_width_true_cm"),
        "lip_aperture_rmse_cm": rmse("lip_aperture_cm", "lip_aperture_true_cm"),
        "frames_above_0_3_cm": int(np.sum(rms > LOST_CM)),
        "frames_flagged_lost": int(sum(r["lost"] for r in rows)),
        "ground_truth": "all points" if complete else "marked points only",
        "oracle_floor_cm": None,
        "neutral_baseline_cm": None,
    }
    if complete:
        floor, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=points[frames], poses=poses[frames])
        alpha0, pose0 = neutral_posture(model)
        neutral = camera_from_head(
            shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha0),
            translation=pose0[:3],
            rotation=pose0[3:],
        )
        baseline = [
            _rms(neutral, camera_from_head(points[f], translation=poses[f, :3], rotation=poses[f, 3:]))
            for f in frames
        ]
        summary["oracle_floor_cm"] = round(float(np.mean(floor)), 4)
        summary["neutral_baseline_cm"] = round(float(np.mean(baseline)), 4)
    return {"rows": rows, "summary": summary}


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    """Lip aperture and width (tracked against true) and the RMS error per frame, drawn with
    OpenCV (no plotting library needed)."""
    width, height, margin = 900, 520, 50
    image = np.full((height, width, 3), 255, np.uint8)
    frames = np.array([r["frame"] for r in rows], dtype=np.float64)
    panels = [
        ("lip aperture and width (cm): black truth, red/blue tracked", 20, 300),
        ("RMS 3D error (cm); grey line 0.3 cm", 330, 500),
    ]
    x = margin + (frames - frames.min()) / max(np.ptp(frames), 1.0) * (width - 2 * margin)
    for title, top, bottom in panels:
        cv2.rectangle(image, (margin, top), (width - margin, bottom), (200, 200, 200), 1)
        cv2.putText(image, title, (margin, top + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)

    def curve(
        values: list[float], top: int, bottom: int, lo: float, hi: float, colour: tuple[int, int, int]
    ) -> None:
        v = np.array(values, dtype=np.float64)
        y = bottom - (np.clip(v, lo, hi) - lo) / max(hi - lo, 1e-9) * (bottom - top - 20)
        pts = np.stack([x, y], axis=1)
        good = np.isfinite(pts).all(axis=1)
        if good.sum() >= 2:
            cv2.polylines(image, [np.round(pts[good]).astype(np.int32)], False, colour, 1, cv2.LINE_AA)

    lips = [r[k] for r in rows for k in ("lip_width_true_cm", "lip_aperture_true_cm")]
    hi = float(np.nanmax(lips)) * 1.1 if np.isfinite(lips).any() else 1.0
    top_rms = max(0.5, float(np.max([r["rms_cm"] for r in rows])) * 1.1)
    _axes(image, frames, margin=margin, panels=((20, 300, hi), (330, 500, top_rms)))
    curve([r["lip_aperture_true_cm"] for r in rows], 20, 300, 0.0, hi, (0, 0, 0))
    curve([r["lip_aperture_cm"] for r in rows], 20, 300, 0.0, hi, (0, 0, 220))
    curve([r["lip_width_true_cm"] for r in rows], 20, 300, 0.0, hi, (0, 0, 0))
    curve([r["lip_width_cm"] for r in rows], 20, 300, 0.0, hi, (220, 0, 0))
    curve([LOST_CM] * len(rows), 330, 500, 0.0, top_rms, (160, 160, 160))
    curve([r["rms_cm"] for r in rows], 330, 500, 0.0, top_rms, (0, 120, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)


def _axes(
    image: np.ndarray, frames: np.ndarray, *, margin: int, panels: tuple[tuple[int, int, float], ...]
) -> None:
    """Values on the plot's axes: five cm ticks on the left of each panel (``(top, bottom,
    highest value)``, the lowest is 0, as :func:`plot` maps them), frame numbers under the last."""
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (225, 225, 225)
    width = image.shape[1]
    for top, bottom, hi in panels:
        for value in np.linspace(0.0, hi, 5):
            y = int(round(bottom - value / max(hi, 1e-9) * (bottom - top - 20)))
            cv2.line(image, (margin, y), (width - margin, y), grey, 1)
            cv2.line(image, (margin - 4, y), (margin, y), black, 1)
            cv2.putText(image, f"{value:.2f}", (4, y + 4), font, 0.35, black, 1, cv2.LINE_AA)
    bottom = panels[-1][1]
    first, last = float(frames.min()), float(frames.max())
    for value in np.linspace(first, last, 6):
        x = int(round(margin + (value - first) / max(last - first, 1.0) * (width - 2 * margin)))
        cv2.line(image, (x, bottom), (x, bottom + 4), black, 1)
        cv2.putText(image, f"{value:.0f}", (x - 10, bottom + 15), font, 0.35, black, 1, cv2.LINE_AA)
    cv2.putText(image, "frame", (width - margin + 14, bottom + 15), font, 0.35, black, 1, cv2.LINE_AA)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="facecodec-score", description=plain(__doc__.splitlines()[0]))
    add_version_argument(p)
    p.add_argument("--record", type=Path, required=True, help="the encoder's --record file")
    p.add_argument("--corpus", type=Path, required=True, help="the corpus folder holding the sequence")
    p.add_argument("--sequence", required=True, help="the corpus sequence the encoder was given")
    p.add_argument("--model", type=Path, required=True, help="the speaker model the encoder used (.fcmodel)")
    p.add_argument("--out", type=Path, required=True, help="folder for frames.csv, summary.json, plot.png")
    args = p.parse_args(argv)
    try:
        model = load_artifact(args.model)
        corpus = read_corpus(args.corpus, check_images=False)
        seq = corpus.sequence(args.sequence)
        record = read_record(args.record)
        if not record:
            raise ValueError(f"{args.record}: no frame")
        if corpus.n_points != model.n_points:
            raise ValueError(f"the corpus has {corpus.n_points} points, the model {model.n_points}")
        result = score(model, record, np.asarray(seq.points), np.asarray(seq.poses))
    except (OSError, ValueError, KeyError, CorpusError, ArtifactError) as exc:
        print(f"facecodec-score: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "frames.csv", "w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(result["rows"][0]))
        writer.writeheader()
        for row in result["rows"]:
            writer.writerow({k: round(v, 5) if isinstance(v, float) else v for k, v in row.items()})
    summary = {"sequence": args.sequence, **result["summary"]}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot(result["rows"], args.out / "plot.png")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
