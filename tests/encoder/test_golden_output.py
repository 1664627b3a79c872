"""Golden output: what the enrolment build, the product tracker and the encoder make of 50 frames
of two speakers (the family's ``demo-a`` and the hold-out generator's seed 106), pinned so that
code moved or reshaped changes no figure.

Per frame: the published parameters and confidence as the encoder records them, the RMS 3D error
and lip aperture against the ground truth, and what a decoder reads from the wire (the
dequantised parameters, the confidence byte, the FAPs). Compared to 4 decimals (the wire's
integers exactly). When a change is meant to change the output, write the files anew and say so
in the commit::

    .venv/bin/python -m pytest tests/encoder/test_golden_output.py --write-golden
"""

from __future__ import annotations

import json
import shutil
import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from encoder.corpus import EnrolmentCorpus, load_image, read_corpus
from encoder.demo.generate import DEMO_SPEAKERS, generate_demo_corpus
from encoder.importers.holdout import import_holdout_speaker
from encoder.metrics import lip_measures, tracking_error
from encoder.modelling.speaker import build_speaker_model
from encoder.process import EncoderOptions, run_encoder
from encoder.sources import OfflineSource
from proto.geometry import delegate_shape
from proto.keys import RoomKeys
from proto.speaker import model_fap_predictor, quantisation_steps
from proto.stream import StreamDecoder
from transport.session import MemoryBus

GOLDEN = Path(__file__).resolve().parents[1] / "vectors" / "golden"
FRAMES = 50
DECIMALS = 4


@pytest.fixture(scope="module")
def family_speaker(tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    root = tmp_path_factory.mktemp("golden-demo-a") / "corpus"
    return generate_demo_corpus(root, replace(DEMO_SPEAKERS["demo-a"], n_conversation_frames=FRAMES))


@pytest.fixture(scope="module")
def outside_corpus(outside_speaker: Path, tmp_path_factory: pytest.TempPathFactory) -> EnrolmentCorpus:
    root = tmp_path_factory.mktemp("golden-outside") / "corpus"
    import_holdout_speaker(outside_speaker, root)
    return read_corpus(root)


def golden_output(corpus: EnrolmentCorpus, frames_dir: Path) -> dict[str, Any]:
    """Enrol ``corpus`` as the service does, run the encoder's loop over the first
    :data:`FRAMES` frames of its first sequence on the in-memory bus (v2 with FAPs), and gather
    what the golden files hold."""
    images = [load_image(p) for p in corpus.visemes.image_paths]
    model, _ = build_speaker_model(corpus, images)
    seq = corpus.sequences[0]
    n = min(FRAMES, seq.n_frames)
    frames_dir.mkdir()
    for path in seq.frame_paths[:n]:
        shutil.copyfile(path, frames_dir / Path(path).name)
    keys = RoomKeys("golden", "room")
    bus = MemoryBus()
    published: list[bytes] = []
    bus.session().subscribe(keys.params("speaker"), lambda s: published.append(s.payload))
    source = OfflineSource(str(frames_dir), fps=25.0)
    source.open()
    record = frames_dir.parent / "record.jsonl"
    run_encoder(
        bus.session(),
        model=model,
        source=source,
        options=EncoderOptions(tenant="golden", room="room", speaker="speaker", faps=True, record=record),
        stop=threading.Event(),
        report=lambda line: None,
    )
    lines = [json.loads(line) for line in record.read_text().splitlines()]
    decoder = StreamDecoder(steps=quantisation_steps(model), fap_predictor=model_fap_predictor(model))
    out: list[dict[str, Any]] = []
    for f, (line, data) in enumerate(zip(lines, published, strict=True)):
        alpha, pose = np.array(line["alpha"]), np.array(line["pose"])
        decoded = decoder.decode(data)
        assert decoded is not None
        shown = delegate_shape(model, alpha)
        _, aperture = lip_measures(shown, feature_points=model.feature_points)
        rms = tracking_error(
            X0=model.X0,
            M_X=model.M_X,
            alpha=alpha,
            translation=pose[:3],
            rotation=pose[3:],
            points_head=seq.points[f],
            pose=seq.poses[f],
        )
        out.append(
            {
                "alpha": [round(float(x), DECIMALS) for x in alpha],
                "pose": [round(float(x), DECIMALS) for x in pose],
                "confidence": round(float(line["confidence"]), DECIMALS),
                "lost": bool(line["lost"]),
                "rms_cm": round(float(rms), DECIMALS),
                "aperture_cm": round(float(aperture), DECIMALS),
                "wire": {
                    "key": decoded.key,
                    "bytes": len(data),
                    "confidence": round(decoded.confidence * 255),
                    "parameters": [round(float(x), 6) for x in decoded.parameters.vector],
                    "faps": {str(k): round(float(v), 3) for k, v in sorted(decoded.faps.items())},
                },
            }
        )
    return {"frames": n, "n_points": model.n_points, "per_frame": out}


def _check(name: str, got: dict[str, Any], request: pytest.FixtureRequest) -> None:
    path = GOLDEN / f"{name}.json"
    if request.config.getoption("--write-golden"):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
    expected = json.loads(path.read_text())
    assert got["frames"] == expected["frames"] == FRAMES and got["n_points"] == expected["n_points"]
    for f, (g, e) in enumerate(zip(got["per_frame"], expected["per_frame"], strict=True)):
        assert g == e, f"{name}, frame {f}: {g} != {e}"


@pytest.mark.slow
def test_the_family_speaker_gives_the_golden_output(family_speaker, tmp_path, request) -> None:
    _check("demo-a", golden_output(family_speaker, tmp_path / "frames"), request)


@pytest.mark.slow
def test_an_outside_speaker_gives_the_golden_output(outside_corpus, tmp_path, request) -> None:
    _check("outside-106", golden_output(outside_corpus, tmp_path / "frames"), request)
