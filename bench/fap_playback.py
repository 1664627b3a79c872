"""`make bench-fap`: MPEG-4 FAP playback both ways (docs/fap.md) -> results/fap.json.

- ``round_trip``: the encoder's FAPs (``faps_from_parameters``, rounded and clamped as the FAP
  stream and files carry them) fitted back (``parameters_from_faps``) against the parameters they
  came from: RMS 3D error over all model points, head frame, cm (the FAP stream has no head
  translation, and rotation is compared apart, in rad). Frames where the standard clamped a FAP
  (a unidirectional FAP below the neutral face, or a FAP beyond ``I max * QP``) are reported
  apart as well as in the total, and so are the frames whose parameters lie outside the fit's
  range (the training range widened by 5 %), which no FAP can reach. Speakers: the bitrate
  benchmark's ``paper-a`` (tex_lin tracks of ``headmotion`` and ``teleconference``, cached by
  ``make bench-bitrate``, and their ground truth) and the meeting speakers ``meet-7001..7004``
  (ground truth of ``conversation``), none of which the fit's constants were set on (those
  were set on dev-1001..1004 and the test corpus).
- ``samples``: every frame of the shared Xface and VREng files on each meeting speaker's model:
  folded triangles (docs/fap.md's criterion) and parameters outside the fit's range.
- ``fit_ms_p50``: time of one fit of all 26 jaw and lip FAPs and the 3 head FAPs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from encoder.appearance.training import known_parameters
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import projected_triangle_areas, rms_3d_error
from encoder.modelling.build import build_geometric_model
from proto.artifact import SpeakerModel
from proto.fap import fap_limits, faps_from_parameters, parameters_from_faps, quantise_faps
from proto.fap_file import parse_fap
from proto.geometry import shape_from_alpha
from proto.speaker import model_fap_mapping, neutral_posture

SHARED = Path(__file__).resolve().parents[2] / "shared" / "fap-samples"


def round_trip(model: SpeakerModel, params: np.ndarray) -> dict[str, Any]:
    mapping = model_fap_mapping(model)
    k = model.n_params
    errors, rotation_errors, clamped, ms, outside = [], [], [], [], []
    for p in params:
        alpha, rotation = p[:k], p[k + 3 :]
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=rotation)
        carried = quantise_faps(faps)
        clamped.append(any(carried[n] != round(v) for n, v in faps.items()))
        outside.append(bool(np.any(alpha < mapping.prior.low) or np.any(alpha > mapping.prior.high)))
        t0 = time.perf_counter()
        back_alpha, back_rotation = parameters_from_faps(mapping, carried)
        ms.append(1000 * (time.perf_counter() - t0))
        truth = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
        errors.append(
            float(rms_3d_error(shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=back_alpha), truth))
        )
        rotation_errors.append(float(np.linalg.norm(back_rotation - rotation)))
    e, c, o = np.array(errors), np.array(clamped), np.array(outside)

    def rms(x: np.ndarray) -> float | None:
        return round(float(np.sqrt(np.mean(x**2))), 5) if x.size else None

    return {
        "frames": len(e),
        "rms_cm": rms(e),
        "max_cm": round(float(e.max()), 5),
        "frames_with_a_clamped_fap": int(c.sum()),
        "rms_cm_clamped_frames": rms(e[c]),
        "rms_cm_other_frames": rms(e[~c]),
        "frames_outside_the_fit_range": int(o.sum()),
        "rms_cm_frames_inside_the_fit_range": rms(e[~o]),
        "rotation_error_rad_max": float(f"{max(rotation_errors):.3g}"),
        "fit_ms_p50": round(float(np.median(ms)), 3),
    }


def sample_folds(model: SpeakerModel, texts: dict[str, str]) -> dict[str, Any]:
    mapping = model_fap_mapping(model)
    _, pose = neutral_posture(model)
    training = np.asarray(model.alpha_training)

    def areas(alpha: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        return projected_triangle_areas(
            shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha),
            triangles=model.triangles,
            intrinsics=model.intrinsics,
            translation=pose[:3],
            rotation=rotation,
        )

    frontal = areas(mapping.neutral_alpha, pose[3:])
    out = {}
    for name, text in texts.items():
        folds = edge_on_folds = outside = 0
        fap = parse_fap(text)
        for frame in fap.frames:
            alpha, rotation = parameters_from_faps(mapping, frame.values)
            outside += int(
                np.any(alpha < mapping.prior.low - 1e-9) or np.any(alpha > mapping.prior.high + 1e-9)
            )
            neutral = areas(mapping.neutral_alpha, rotation)
            own = np.zeros(len(neutral), dtype=bool)
            for posture in training:
                own |= np.sign(areas(posture, rotation)) != np.sign(neutral)
            flipped = (np.sign(areas(alpha, rotation)) != np.sign(neutral)) & ~own
            facing = np.abs(neutral) >= 0.25 * np.abs(frontal)
            folds += int(np.sum(flipped & facing))
            edge_on_folds += int(np.sum(flipped & ~facing))
        out[name] = {
            "frames": len(fap.frames),
            "folded_triangles": folds,
            "folded_edge_on_triangles": edge_on_folds,
            "frames_outside_the_range": outside,
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/fap.json"))
    args = parser.parse_args()
    result: dict[str, Any] = {"round_trip": {}, "samples": {}}
    corpus = ensure_demo_corpus(args.data, "paper-a")
    model, _ = build_geometric_model(corpus)
    tracks = sorted((args.data / "paper-a" / "tracks").glob(f"tex_lin_{model.version_id[:16]}.npz"))
    tracked = dict(np.load(tracks[0], allow_pickle=False)) if tracks else {}
    for seq in corpus.sequences:
        truth = np.hstack([known_parameters(model, seq.points), seq.poses])
        result["round_trip"][f"paper-a/{seq.name}/ground_truth"] = round_trip(model, truth)
        if seq.name in tracked:
            result["round_trip"][f"paper-a/{seq.name}/tracked"] = round_trip(model, tracked[seq.name])
    texts = {}
    if SHARED.is_dir():
        texts = {p.name: p.read_text(encoding="latin-1") for p in sorted(SHARED.glob("*.fap"))}
    for seed in (7001, 7002, 7003, 7004):
        speaker = f"meet-{seed}"
        corpus = ensure_demo_corpus(args.data, speaker)
        model, _ = build_geometric_model(corpus)
        for seq in corpus.sequences:
            truth = np.hstack([known_parameters(model, seq.points), seq.poses])
            result["round_trip"][f"{speaker}/{seq.name}/ground_truth"] = round_trip(model, truth)
        if texts:
            result["samples"][speaker] = sample_folds(model, texts)
    entries = result["round_trip"].values()
    result["worst_rms_cm"] = max(e["rms_cm"] for e in entries)
    result["worst_rms_cm_other_frames"] = max(e["rms_cm_other_frames"] or 0.0 for e in entries)
    result["target_rms_cm"] = 0.02
    result["standard_ranges"] = {str(n): fap_limits(n) for n in (3, 14, 18)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    folds = sum(s["folded_triangles"] for v in result["samples"].values() for s in v.values())
    print(
        f"fap: round trip worst {result['worst_rms_cm']:.4f} cm RMS (target 0.02), "
        f"{sum(e['frames_with_a_clamped_fap'] for e in entries)} frames with a clamped FAP; "
        f"sample folds {folds} -> {args.out}"
    )


if __name__ == "__main__":
    main()
