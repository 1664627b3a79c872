"""`make paper` / `make bench-paper`: reproduce Odisio & Bailly section 5 on the demo speaker.

Experiments (written to ``results/paper.json`` and ``results/paper/``):

``visemes`` (Fig. 4)
    55 visemes split 44 (appearance training) / 11 (test), seed 0. The geometric model uses all
    55 (as in the paper). Head pose known; only alpha is tracked, from the neutral posture.
``headmotion`` (Fig. 5)
    The Fig. 4 models (trained on the 44 visemes) track the ``headmotion`` sequence, pose and
    alpha, each frame warm-started from the previous answer; the first frame starts from the
    neutral posture at the mean pose of the viseme images.
``teleconference`` (Fig. 7)
    ``tex_cst`` from the first image and ``la_lin`` (N = 51, points within 0.8 cm of a bead
    excluded) trained on the whole 75-frame sequence, with parameters from the beads only
    (least squares on the marked points); the same sequence is tracked.
``product``
    The product's setting, not in the paper: a bead-free speaker (``--product-speaker demo-a``,
    photographic skin), the four models trained on its enrolment visemes only (all 55), tracking
    the first ``--product-frames`` frames of its unseen ``conversation``. ``--only product``
    re-runs just this experiment into an existing ``results/paper.json``.

Every error is the RMS 3D error over all model points in the camera frame (cm), next to the
oracle floor. Timings are per frame from the decoded RGB image to the result, on one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import first_frames, track_sequence

from encoder.appearance.training import (
    APPEARANCE_KINDS,
    bead_exclusion_candidates,
    known_parameters,
    train_appearance,
    train_on_visemes,
)
from encoder.corpus import CorpusSequence, EnrolmentCorpus, load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import lip_measures, oracle_floor, rms_3d_error
from encoder.modelling.build import build_geometric_model
from encoder.tracking.tracker import FaceParameters, Tracker
from proto.artifact import SpeakerModel
from proto.geometry import shape_from_alpha

SPLIT_SEED = 0
N_TEST = 11
PAPER = {
    "teleconference": {"tex_cst": 0.25, "la_lin": 0.13},
    "evals_per_frame": 300,
}


def summarise(rms: np.ndarray, evals: list[int], ms: list[float]) -> dict[str, float]:
    return {
        "rms_cm": round(float(np.mean(rms)), 4),
        "rms_p95_cm": round(float(np.percentile(rms, 95)), 4),
        "rms_max_cm": round(float(np.max(rms)), 4),
        "evals_per_frame": round(float(np.mean(evals)), 1),
        "ms_per_frame": round(float(np.mean(ms)), 2),
        "n_frames": len(rms),
    }


def true_lips(model: SpeakerModel, seq: CorpusSequence) -> tuple[list[float], list[float]]:
    pairs = [lip_measures(p, feature_points=model.feature_points) for p in seq.points]
    return [w for w, _ in pairs], [a for _, a in pairs]


def plot_visemes(
    out: Path,
    per_model: dict[str, dict[str, Any]],
    neutral: np.ndarray,
    floor: np.ndarray,
    labels: list[str],
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["neutral", *per_model, "oracle floor"]
    data = [neutral, *[v["rms"] for v in per_model.values()], floor]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    ax.boxplot(data, tick_labels=names)
    for k, values in enumerate(data[1:-1], start=2):
        worst = np.argsort(values)[-3:]
        for i in worst:
            ax.annotate(
                f"/{labels[i]}/",
                (k, values[i]),
                textcoords="offset points",
                xytext=(6, 0),
                fontsize=7,
            )
    ax.set_ylabel("RMS 3D error (cm)")
    ax.set_title("Fig. 4 on the demo speaker: 11 test visemes, pose known, from neutral")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def plot_sequence(
    out: Path,
    title: str,
    runs: dict[str, dict[str, Any]],
    truth_width: list[float],
    truth_aperture: list[float],
    floor: np.ndarray,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = {"tex_lin": "+", "tex_cst": "x", "la_lin": "D", "la_cst": "*"}
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), dpi=100, sharex=True)
    t = np.arange(len(truth_width))
    for name, run in runs.items():
        m = markers.get(name, ".")
        axes[0].plot(t, run["evals"], marker=m, ms=3, lw=0.6, label=name)
        axes[1].plot(t, run["rms"], marker=m, ms=3, lw=0.6, label=name)
        axes[2].plot(t, run["lip_width"], marker=m, ms=3, lw=0.6, label=name)
        axes[3].plot(t, run["lip_aperture"], marker=m, ms=3, lw=0.6, label=name)
    axes[1].plot(t, floor, "k:", lw=1, label="oracle floor")
    axes[2].plot(t, truth_width, "k-", lw=1.5, label="ground truth")
    axes[3].plot(t, truth_aperture, "k-", lw=1.5, label="ground truth")
    for ax, label in zip(
        axes,
        ["evaluations of eps", "RMS 3D error (cm)", "lip width (cm)", "lip aperture (cm)"],
        strict=True,
    ):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=5, fontsize=8)
    axes[2].legend(fontsize=8)
    axes[3].set_xlabel("frame (25 fps)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def run(
    corpus: EnrolmentCorpus, out_dir: Path, kinds: tuple[str, ...], max_frames: int | None
) -> dict[str, Any]:
    model, _ = build_geometric_model(corpus)
    visemes = corpus.visemes
    images = [load_image(p) for p in visemes.image_paths]
    alpha = known_parameters(model, visemes.points)
    neutral = visemes.labels.index("neutral")
    neutral_alpha, neutral_pose = alpha[neutral], visemes.poses[neutral]
    mean_pose = visemes.poses.mean(axis=0)
    order = np.random.default_rng(SPLIT_SEED).permutation(len(visemes.labels))
    test, train = np.sort(order[:N_TEST]), np.sort(order[N_TEST:])

    def train_kind(kind: str, idx: np.ndarray) -> Any:
        return train_on_visemes(
            kind,
            model=model,
            images=images,
            points=visemes.points,
            poses=visemes.poses,
            labels=visemes.labels,
            indices=idx,
        )

    def seq_of(name: str) -> CorpusSequence:
        return first_frames(corpus.sequence(name), max_frames)

    result: dict[str, Any] = {}
    # -- Fig. 4 -------------------------------------------------------------------------------
    fig4_models = {kind: train_kind(kind, train) for kind in kinds}
    floor_v, _ = oracle_floor(
        X0=model.X0, M_X=model.M_X, points_head=visemes.points[test], poses=visemes.poses[test]
    )
    neutral_shape = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=neutral_alpha)
    neutral_err = rms_3d_error(neutral_shape[None], visemes.points[test])
    per_model: dict[str, dict[str, Any]] = {}
    for kind, app in fig4_models.items():
        tracker = Tracker(model, app, fix_pose=True)
        rms, evals, ms = [], [], []
        for i in test:
            t0 = time.perf_counter()
            res = tracker.track(images[i], start=FaceParameters.from_pose(neutral_alpha, visemes.poses[i]))
            ms.append(1000.0 * (time.perf_counter() - t0))
            est = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=res.parameters.alpha)
            rms.append(float(rms_3d_error(est, visemes.points[i])))
            evals.append(res.n_evaluations)
        per_model[kind] = {"rms": np.array(rms), "evals": evals, "ms": ms}
        print(f"visemes {kind}: {np.mean(rms):.3f} cm", flush=True)
    labels = [visemes.labels[i] for i in test]
    result["visemes"] = {
        kind: summarise(v["rms"], v["evals"], v["ms"])
        | {"per_viseme_cm": {lab: round(float(e), 4) for lab, e in zip(labels, v["rms"], strict=True)}}
        for kind, v in per_model.items()
    }
    result["visemes"]["oracle_floor_rms_cm"] = round(float(floor_v.mean()), 4)
    result["visemes"]["neutral_rms_cm"] = round(float(neutral_err.mean()), 4)
    plot_visemes(out_dir / "fig4_visemes.png", per_model, neutral_err, floor_v, labels)

    # -- Fig. 5 ---------------------------------------------------------------------------------
    for exp_name, models, seq_names in [("headmotion", fig4_models, ["headmotion"])]:
        runs_by_seq: dict[str, dict[str, dict[str, Any]]] = {}
        floors: dict[str, np.ndarray] = {}
        for seq_name in seq_names:
            seq = seq_of(seq_name)
            floors[seq_name], _ = oracle_floor(
                X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses
            )
            runs_by_seq[seq_name] = {}
            for kind, app in models.items():
                start = FaceParameters.from_pose(neutral_alpha, mean_pose)
                runs_by_seq[seq_name][kind] = track_sequence(model, Tracker(model, app), seq, start)
                print(
                    f"{exp_name}/{seq_name} {kind}: {runs_by_seq[seq_name][kind]['rms'].mean():.3f} cm",
                    flush=True,
                )
            tw, ta = true_lips(model, seq)
            plot_sequence(
                out_dir / f"fig5_{seq_name}.png",
                f"{exp_name}: {seq_name} (models trained on 44 visemes)",
                runs_by_seq[seq_name],
                tw,
                ta,
                floors[seq_name],
            )
        entry: dict[str, Any] = {}
        for kind in models:
            rms = np.concatenate([runs_by_seq[s][kind]["rms"] for s in seq_names])
            evals = sum((runs_by_seq[s][kind]["evals"] for s in seq_names), [])
            ms = sum((runs_by_seq[s][kind]["ms"] for s in seq_names), [])
            entry[kind] = summarise(rms, evals, ms)
            if len(seq_names) > 1:
                for s in seq_names:
                    r = runs_by_seq[s][kind]
                    entry[kind][s] = summarise(r["rms"], r["evals"], r["ms"])
        entry["oracle_floor_rms_cm"] = round(float(np.concatenate(list(floors.values())).mean()), 4)
        if len(seq_names) > 1:
            for s in seq_names:
                entry[f"oracle_floor_{s}_rms_cm"] = round(float(floors[s].mean()), 4)
        result[exp_name] = entry

    # -- Teleconference (Fig. 7) --------------------------------------------------------------
    seq = seq_of("teleconference")
    seq_images = [load_image(p) for p in seq.frame_paths]
    seq_alpha = known_parameters(model, seq.points, marked_points=seq.marked_points)
    floor_t, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
    candidates = bead_exclusion_candidates(model, beads=seq.marked_points)
    common = {"model": model, "neutral_alpha": neutral_alpha, "neutral_pose": neutral_pose}
    tele_models = {}
    if "tex_cst" in kinds:
        tele_models["tex_cst"] = train_appearance(
            "tex_cst", images=seq_images[:1], poses=seq.poses[:1], alpha=seq_alpha[:1], **common
        )
    if "la_lin" in kinds:
        tele_models["la_lin"] = train_appearance(
            "la_lin",
            images=seq_images,
            poses=seq.poses,
            alpha=seq_alpha,
            n_points=51,
            candidates=candidates,
            **common,
        )
    tele_runs = {}
    for kind, app in tele_models.items():
        tele_runs[kind] = track_sequence(
            model, Tracker(model, app), seq, FaceParameters.from_pose(neutral_alpha, mean_pose)
        )
        print(f"teleconference {kind}: {tele_runs[kind]['rms'].mean():.3f} cm", flush=True)
    tw, ta = true_lips(model, seq)
    plot_sequence(
        out_dir / "fig7_teleconference.png",
        "teleconference: models trained on the sequence itself",
        tele_runs,
        tw,
        ta,
        floor_t,
    )
    result["teleconference"] = {k: summarise(v["rms"], v["evals"], v["ms"]) for k, v in tele_runs.items()}
    result["teleconference"]["oracle_floor_rms_cm"] = round(float(floor_t.mean()), 4)
    if "la_lin" in tele_models:
        result["teleconference"]["la_lin"]["selected_points"] = [
            model.point_names[i] for i in tele_models["la_lin"].point_indices
        ]
    return result


def run_product(
    corpus: EnrolmentCorpus, out_dir: Path, kinds: tuple[str, ...], max_frames: int | None
) -> dict[str, Any]:
    """The product's setting with the paper's method: a bead-free speaker (``demo-a``), the four
    models trained on all its enrolment visemes, tracking its unseen ``conversation`` with
    Nelder-Mead warm-started frame to frame from the neutral posture at the mean enrolment pose."""
    model, _ = build_geometric_model(corpus)
    visemes = corpus.visemes
    images = [load_image(p) for p in visemes.image_paths]
    alpha = known_parameters(model, visemes.points)
    neutral_alpha = alpha[visemes.labels.index("neutral")]
    mean_pose = visemes.poses.mean(axis=0)
    seq = first_frames(corpus.sequences[0], max_frames)
    floor, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
    runs = {}
    for kind in kinds:
        app = train_on_visemes(
            kind,
            model=model,
            images=images,
            points=visemes.points,
            poses=visemes.poses,
            labels=visemes.labels,
        )
        start = FaceParameters.from_pose(neutral_alpha, mean_pose)
        runs[kind] = track_sequence(model, Tracker(model, app), seq, start)
        print(f"product/{seq.name} {kind}: {runs[kind]['rms'].mean():.3f} cm", flush=True)
    tw, ta = true_lips(model, seq)
    plot_sequence(
        out_dir / f"product_{seq.name}.png",
        f"product: {corpus.speaker_id} {seq.name}, bead-free (models trained on all 55 visemes)",
        runs,
        tw,
        ta,
        floor,
    )
    entry: dict[str, Any] = {k: summarise(v["rms"], v["evals"], v["ms"]) for k, v in runs.items()}
    entry["oracle_floor_rms_cm"] = round(float(floor.mean()), 4)
    entry["speaker"] = corpus.speaker_id
    entry["sequence"] = seq.name
    entry["frames"] = int(seq.n_frames)
    return entry


def markdown_table(result: dict[str, Any]) -> str:
    lines = [
        "| experiment | model | RMS 3D error, mean (cm) | p95 | max | oracle floor "
        "| evaluations / frame | ms / frame | paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for exp in ["visemes", "headmotion", "teleconference", "product"]:
        entry = result.get(exp, {})
        for kind in APPEARANCE_KINDS:
            if kind not in entry:
                continue
            v = entry[kind]
            paper = PAPER["teleconference"].get(kind) if exp == "teleconference" else None
            lines.append(
                f"| {exp} | {kind} | {v['rms_cm']:.3f} | {v['rms_p95_cm']:.3f} | {v['rms_max_cm']:.3f} | "
                f"{entry['oracle_floor_rms_cm']:.3f} | {v['evals_per_frame']:.0f} | "
                f"{v['ms_per_frame']:.0f} | "
                f"{'' if paper is None else f'{paper:.2f}'} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/paper.json"))
    parser.add_argument("--figures", type=Path, default=Path("results/paper"))
    parser.add_argument("--speaker", default="paper-a")  # the paper's beaded setting
    parser.add_argument("--models", default=",".join(APPEARANCE_KINDS))
    parser.add_argument("--max-frames", type=int, default=None, help="truncate sequences (quick runs)")
    parser.add_argument(
        "--product-speaker", default="demo-a", help="the bead-free speaker of the product setting"
    )
    parser.add_argument("--product-frames", type=int, default=100, help="frames of its conversation tracked")
    parser.add_argument(
        "--only", choices=("product",), help="run only this experiment, keeping the others of --out"
    )
    args = parser.parse_args()
    cv2.setNumThreads(1)
    args.figures.mkdir(parents=True, exist_ok=True)
    corpus = ensure_demo_corpus(args.data, args.speaker)
    kinds = tuple(args.models.split(","))
    t0 = time.perf_counter()
    result: dict[str, Any] = {}
    if args.only is None:
        result = run(corpus, args.figures, kinds, args.max_frames)
    elif args.out.exists():
        result = json.loads(args.out.read_text())
    product_corpus = ensure_demo_corpus(args.data, args.product_speaker)
    result["product"] = run_product(product_corpus, args.figures, kinds, args.product_frames)
    result["meta"] = {
        "speaker": corpus.speaker_id,
        "threads": {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "LP_NUM_THREADS")}
        | {"cv2": cv2.getNumThreads()},
        "wall_s": round(time.perf_counter() - t0, 1),
        "paper": PAPER,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    table = markdown_table(result)
    # A partial run (--only) keeps the full table and writes its own rows apart.
    (args.figures / ("table.md" if args.only is None else f"table_{args.only}.md")).write_text(table)
    (args.figures / "paper.json").write_text(json.dumps(result, indent=2) + "\n")
    print(table)
    summary = ", ".join(
        f"{exp} "
        + "/".join(f"{k} {result[exp][k]['rms_cm']:.3f}" for k in APPEARANCE_KINDS if k in result[exp])
        for exp in ["visemes", "headmotion", "teleconference", "product"]
        if exp in result
    )
    print(f"paper: RMS 3D error (cm) {summary} -> {args.out}")


if __name__ == "__main__":
    main()
