"""Small, fully specified test objects built from a seed."""

from __future__ import annotations

import numpy as np

from proto.artifact import AppearanceModel, SpeakerModel
from proto.camera import Intrinsics
from proto.contract import SpeakerContract

CAMERA = Intrinsics(640, 480, 800.0, 800.0, 319.5, 239.5)


def random_speaker_model(
    seed: int = 0, *, n_points: int = 12, n_params: int = 6, appearance: bool = True
) -> SpeakerModel:
    rng = np.random.default_rng(seed)
    names = tuple(f"p{i:02d}" for i in range(n_points))
    slots = {}
    if appearance:
        slots["la_lin"] = AppearanceModel(
            kind="la_lin",
            params={"sigma0": 2.5, "points": [1, 2, 3]},
            arrays={"d0": rng.normal(size=(3, 8)), "M_D": rng.normal(size=(3, 8, n_params))},
        )
    X0 = rng.normal(size=(n_points, 3))
    M_X = rng.normal(size=(n_points, 3, n_params))
    return SpeakerModel(
        speaker_id=f"speaker-{seed}",
        intrinsics=CAMERA,
        point_names=names,
        point_groups={"lips": (0, 1, 2), "jaw": (3, 4, 5), "rigid": (6, 7, 8)},
        feature_points={"8.3": 0, "8.4": 1},
        triangles=np.array([[0, 1, 2], [3, 4, 5]]),
        uv=rng.uniform(0, 1, (n_points, 2)),
        X0=X0,
        M_X=M_X,
        parameter_names=tuple(f"a{k}" for k in range(n_params)),
        alpha_training=rng.normal(size=(10, n_params)),
        contract=SpeakerContract.from_metadata({}, X0=X0, M_X=M_X),
        fapu_cm={"ES0": 6.4},
        appearance=slots,
        metadata={"note": "test", "variance": [0.5, 0.9]},
    )


TINY_CAMERA = Intrinsics(64, 48, 80.0, 80.0, 31.5, 23.5)


def write_tiny_corpus(root, *, n_visemes: int = 12, n_points: int = 5, n_frames: int = 3, seed: int = 0):
    """A small valid corpus written through the real writer (64x48 images)."""
    from encoder.corpus import CorpusPoint, CorpusWriter

    rng = np.random.default_rng(seed)
    points = [
        CorpusPoint(
            name=f"p{i}",
            groups=("lips",) if i < 2 else ("jaw",),
            feature_point="8.3" if i == 0 else None,
        )
        for i in range(n_points)
    ]
    writer = CorpusWriter(
        root,
        speaker_id="tiny",
        intrinsics=TINY_CAMERA,
        points=points,
        fapu_cm={"ES0": 6.0},
        jpeg_quality=None,
    )
    for v in range(n_visemes):
        image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        writer.add_viseme(
            label=f"v{v}",
            points=rng.normal(size=(n_points, 3)),
            pose=[0, 0, 30, 0, 0, 0],
            image=image,
        )
    for _ in range(n_frames):
        pts = rng.normal(size=(n_points, 3))
        pts[n_points - 1] = np.nan
        writer.add_frame(
            "seq",
            fps=25.0,
            points=pts,
            pose=[0, 0, 30, 0, 0, 0],
            image=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
            marked_points=list(range(n_points - 1)),
            extras={"controls": rng.normal(size=6)},
        )
    return writer.finish()


def delegate_model(corpus):
    """What a decoder needs of a speaker, built fast from a corpus: the guided-PCA geometry and
    the ``tex_lin`` slot (no tracking ladder, no quality gate)."""
    from dataclasses import replace

    from encoder.appearance.training import train_on_visemes
    from encoder.corpus import load_image
    from encoder.modelling.build import build_geometric_model

    model, _ = build_geometric_model(corpus)
    v = corpus.visemes
    images = [load_image(p) for p in v.image_paths]
    texture = train_on_visemes(
        "tex_lin", model=model, images=images, points=v.points, poses=v.poses, labels=v.labels
    )
    contract = replace(model.contract, neutral_pose=np.asarray(v.poses).mean(axis=0))
    return replace(model, appearance={"tex_lin": texture.to_slot()}, contract=contract)
