"""`make bench-geometry`: guided-PCA geometry figures on the demo speaker -> results/geometry.json.

- variance_explained: cumulative fractions after each of the 6 parameters (all 55 visemes);
- heldout_rms_cm: RMS 3D reconstruction error (least-squares alpha) of 11 held-out visemes
  from a model built on the other 44 (fixed split, seed 0), mean over the 11, plus each one;
- oracle_floor_rms_cm: per sequence, the mean RMS 3D error of the best alpha for the true
  points with the true pose (also p95 and max);
- the same variance table with the generator's random deformation switched off, to show that
  the unexplained part comes from the nonlinear articulation.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from encoder.demo import face, speech
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import oracle_floor, rms_3d_error
from encoder.modelling.build import build_geometric_model
from encoder.modelling.guided_pca import fit_guided_pca
from proto.geometry import fit_alpha_least_squares, shape_from_alpha

SPLIT_SEED = 0
N_TEST = 11


def noise_free_variance(seed: int) -> list[float]:
    """Variance explained on the 55 visemes regenerated without the random deformation."""
    anatomy = face.FaceAnatomy.from_seed(seed)
    points = face.model_points(anatomy)
    _, controls = speech.viseme_controls(np.random.default_rng([seed, 2024]))
    shapes = np.stack([face.articulate(anatomy, points.points, c) for c in controls])
    model = fit_guided_pca(shapes, point_groups=points.groups)
    return [round(float(v), 6) for v in model.variance_explained]


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/geometry.json"))
    parser.add_argument("--speaker", default="paper-a")  # the paper's beaded setting
    args = parser.parse_args()

    corpus = ensure_demo_corpus(args.data, args.speaker)
    t0 = time.perf_counter()
    model, report = build_geometric_model(corpus)
    build_s = time.perf_counter() - t0

    n = len(corpus.visemes.labels)
    order = np.random.default_rng(SPLIT_SEED).permutation(n)
    test, train = np.sort(order[:N_TEST]), np.sort(order[N_TEST:])
    split_model, _ = build_geometric_model(corpus, viseme_indices=train)
    truth = corpus.visemes.points[test]
    alpha = fit_alpha_least_squares(X0=split_model.X0, M_X=split_model.M_X, shape=truth)
    heldout = rms_3d_error(shape_from_alpha(X0=split_model.X0, M_X=split_model.M_X, alpha=alpha), truth)

    floors = {}
    for seq in corpus.sequences:
        rms, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
        floors[seq.name] = {
            "mean": round(float(rms.mean()), 5),
            "p95": round(float(np.percentile(rms, 95)), 5),
            "max": round(float(rms.max()), 5),
        }
    result = {
        "speaker": corpus.speaker_id,
        "parameter_names": list(report.parameter_names),
        "variance_explained": [round(v, 6) for v in report.variance_explained],
        "variance_explained_without_random_deformation": noise_free_variance(
            int(corpus.generator.get("seed", 0))
        ),
        "training_rms_cm": round(report.training_rms_cm, 5),
        "heldout_rms_cm": round(float(heldout.mean()), 5),
        "heldout_rms_max_cm": round(float(heldout.max()), 5),
        "heldout_visemes": {
            corpus.visemes.labels[i]: round(float(e), 5) for i, e in zip(test, heldout, strict=True)
        },
        "oracle_floor_rms_cm": {k: v["mean"] for k, v in floors.items()},
        "oracle_floor": floors,
        "n_points": corpus.n_points,
        "n_visemes": n,
        "build_s": round(build_s, 4),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"geometry: variance explained {100 * report.variance_explained[-1]:.1f} % "
        f"({100 * result['variance_explained_without_random_deformation'][-1]:.1f} % "
        "without random deformation), "
        f"held-out RMS {result['heldout_rms_cm']:.3f} cm, oracle floor "
        + ", ".join(f"{k} {v:.3f} cm" for k, v in result["oracle_floor_rms_cm"].items())
        + f" -> {args.out}"
    )


if __name__ == "__main__":
    main()
