"""A small speaker model with a face's geometry, for the tests of what follows from a model
(FAPs, lip contact, quantisation): the demo face's 55 viseme shapes (``encoder.demo``) built
into a geometric model (``encoder.modelling.build``) in about a second, without rendering or
writing a corpus."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

from encoder.corpus import EnrolmentCorpus, VisemeSet
from encoder.demo import speech
from encoder.demo.generate import DEMO_FAPU_CM, DemoSpeaker
from encoder.modelling.build import build_geometric_model
from proto.artifact import SpeakerModel


@cache
def synthetic_face_model(seed: int = 0) -> SpeakerModel:
    """The geometric model (no appearance) of demo face ``seed`` from its viseme shapes at the
    rest pose; the same model every call."""
    rng = np.random.default_rng([seed, 2024])
    with DemoSpeaker(seed) as speaker:
        labels, controls = speech.viseme_controls(rng)
        shapes = np.stack([speaker.model_shape(c) for c in controls])
        rest = np.concatenate([np.asarray(speaker.scene.rest_translation), np.zeros(3)])
        corpus = EnrolmentCorpus(
            root=Path("synthetic"),
            speaker_id=f"synthetic-{seed}",
            intrinsics=speaker.intrinsics,
            points=tuple(speaker.corpus_points()),
            visemes=VisemeSet(
                labels=tuple(labels),
                points=shapes,
                poses=np.tile(rest, (len(labels), 1)),
                image_paths=tuple(Path(f"viseme-{i:02d}.png") for i in range(len(labels))),
            ),
            triangles=speaker.model.triangles,
            uv=speaker.model.uv,
            fapu_cm=DEMO_FAPU_CM,
        )
    model, _ = build_geometric_model(corpus)
    return model
