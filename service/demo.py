"""`make demo`: generate the demo speaker, build its geometric model, print what it explains.

For now (foundation) this is the model-building half of the product: it writes the demo
corpus and the speaker-model artifact under the data folder and prints the variance table and
the oracle floor (the best 3D error the linear model allows) on the demo sequences.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from decoder.artifact_files import ARTIFACT_SUFFIX, save_artifact
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import oracle_floor
from service.modelling.build import build_geometric_model


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.demo", description=__doc__)
    parser.add_argument("--data", type=Path, default=Path("data"), help="data folder (default: data)")
    parser.add_argument("--speaker", default="demo-a", help="demo speaker id (demo-a or demo-b)")
    args = parser.parse_args(argv)

    print(f"demo speaker {args.speaker}: generating or reusing the enrolment corpus ...", flush=True)
    corpus = ensure_demo_corpus(args.data, args.speaker)
    print(
        f"  {corpus.root}: {corpus.n_points} points, {len(corpus.visemes.labels)} visemes, "
        + ", ".join(f"{s.name} {s.n_frames} frames" for s in corpus.sequences)
    )
    model, report = build_geometric_model(corpus)
    path = save_artifact(args.data / args.speaker / f"model{ARTIFACT_SUFFIX}", model)
    print(f"  speaker model {model.version_id[:16]} -> {path}")
    print("\nguided PCA, cumulative variance explained")
    previous = 0.0
    for name, cumulative in zip(report.parameter_names, report.variance_explained, strict=True):
        print(f"  {name:6s} +{100 * (cumulative - previous):5.1f} %   {100 * cumulative:5.1f} %")
        previous = cumulative
    print(f"  training reconstruction RMS {report.training_rms_cm:.3f} cm")
    print("\noracle floor (best alpha for the true points, true pose), RMS 3D error over all points")
    for seq in corpus.sequences:
        rms, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
        print(
            f"  {seq.name:15s} mean {rms.mean():.3f} cm   p95 {np.percentile(rms, 95):.3f} cm   "
            f"max {rms.max():.3f} cm"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
