"""Reading back what ``facecodec-decoder --record-dir`` wrote, and checking that its delegates
were rendered right.

Per speaker the decoder writes ``<name>.mp4`` (one video frame per rendered delegate frame) and
``<name>.jsonl`` (one JSON line per decoded frame, ``"rendered": true`` for those in the video,
with the parameters they were rendered at). :func:`recorded_delegate_frames` pairs the two;
:func:`check_delegates` re-renders every recorded frame at its recorded parameters and compares,
so that a broken render (a torn mesh, another speaker's buffers, an empty tile) is caught, not
just a missing file. ``make demo`` and the end-to-end tests use it.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from decoder.delegate import BACKGROUND, DelegateRenderer
from proto.artifact import SpeakerModel
from proto.frame_record import FrameRecord, parse_frame_records

__all__ = ["DelegateCheck", "check_delegates", "read_records", "recorded_delegate_frames"]

#: Mean absolute difference (grey levels, over all pixels and channels) between a recorded
#: delegate frame and a fresh render at its parameters above which the frame counts as wrong.
#: mp4v compression alone leaves about 1-2; a torn or swapped mesh 10 or more.
MAX_RENDER_DIFFERENCE = 6.0
#: A delegate frame must differ from the empty tile on at least this fraction of its pixels.
MIN_FACE_FRACTION = 0.05
#: ... and from the other speakers' delegate frames by at least this mean difference.
MIN_SPEAKER_DIFFERENCE = 3.0


def read_records(path: Path) -> list[FrameRecord]:
    """The frame records of a decoder's (or an encoder's) record file
    (:func:`proto.frame_record.parse_frame_records`); empty when the file is absent."""
    if not path.exists():
        return []
    return parse_frame_records(path.read_text(encoding="utf-8").splitlines(), source=str(path))


def recorded_delegate_frames(
    record_dir: Path, speaker: str
) -> Iterator[tuple[FrameRecord, NDArray[np.uint8]]]:
    """``(record, image)`` for every rendered frame of ``speaker`` in ``record_dir``, in order;
    ``image`` is ``(height, width, 3)`` uint8 RGB as decoded from the video."""
    rendered = [r for r in read_records(record_dir / f"{speaker}.jsonl") if r.rendered]
    capture = cv2.VideoCapture(str(record_dir / f"{speaker}.mp4"))
    try:
        for record in rendered:
            ok, bgr = capture.read()
            if not ok:
                return
            yield record, np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    finally:
        capture.release()


@dataclass(frozen=True, slots=True)
class DelegateCheck:
    """How one speaker's recorded delegate frames compare with fresh renders.

    Attributes
    ----------
    frames
        Frames checked.
    median_difference, worst_difference
        Mean absolute difference to a fresh render at the recorded parameters (grey levels).
    min_face_fraction
        Smallest fraction of a frame's pixels that differ from the empty tile.
    min_speaker_difference
        Smallest mean difference to another speaker's frame at the same position (``inf``
        alone).
    problems
        What is wrong, one sentence each; empty when the delegate was rendered right.
    """

    frames: int
    median_difference: float
    worst_difference: float
    min_face_fraction: float
    min_speaker_difference: float
    problems: tuple[str, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "median_difference": round(self.median_difference, 3),
            "worst_difference": round(self.worst_difference, 3),
            "min_face_fraction": round(self.min_face_fraction, 4),
            "min_speaker_difference": round(self.min_speaker_difference, 3),
            "problems": list(self.problems),
        }


def _mean_difference(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def check_delegates(
    models: Mapping[str, SpeakerModel],
    frames: Mapping[str, Sequence[tuple[FrameRecord, NDArray[np.uint8]]]],
) -> dict[str, DelegateCheck]:
    """Check each speaker's recorded delegate frames (``frames[name]``, as from
    :func:`recorded_delegate_frames`) against its model ``models[name]``: each must match a
    fresh render at its recorded parameters, differ from the empty tile, and differ from the
    frames at the same position of the other speakers with a different model (two participants
    with the same model may legitimately show the same posture at the same moment)."""
    checks = {}
    for name, pairs in frames.items():
        problems: list[str] = []
        if not pairs:
            checks[name] = DelegateCheck(
                0, float("nan"), float("nan"), 0.0, float("inf"), ("no frame recorded",)
            )
            continue
        differences, faces = [], []
        with DelegateRenderer(models[name]) as renderer:
            empty = np.empty_like(pairs[0][1])
            empty[...] = np.asarray(BACKGROUND, dtype=np.uint8)
            for record, image in pairs:
                fresh = renderer.render(record.parameters)
                differences.append(_mean_difference(image, fresh))
                faces.append(float((np.abs(image.astype(np.int16) - empty).max(axis=2) > 20).mean()))
        others = [
            _mean_difference(image, frames[other][i][1])
            for other in frames
            if other != name and models[other].version_id != models[name].version_id
            for i, (_, image) in enumerate(pairs[: len(frames[other])])
        ]
        worst = int(np.argmax(differences))
        if differences[worst] > MAX_RENDER_DIFFERENCE:
            bad = sum(d > MAX_RENDER_DIFFERENCE for d in differences)
            problems.append(
                f"{bad} of {len(pairs)} delegate frames differ from a fresh render at their parameters "
                f"(worst: frame {worst}, mean difference {differences[worst]:.1f} grey levels, "
                f"limit {MAX_RENDER_DIFFERENCE})"
            )
        if min(faces) < MIN_FACE_FRACTION:
            problems.append(
                f"a delegate frame is nearly empty ({min(faces):.1%} of its pixels show the face, "
                f"at least {MIN_FACE_FRACTION:.0%} expected)"
            )
        min_other = min(others, default=float("inf"))
        if min_other < MIN_SPEAKER_DIFFERENCE:
            problems.append(
                f"a delegate frame is the same as another speaker's (mean difference {min_other:.1f})"
            )
        checks[name] = DelegateCheck(
            frames=len(pairs),
            median_difference=float(np.median(differences)),
            worst_difference=float(differences[worst]),
            min_face_fraction=min(faces),
            min_speaker_difference=min_other,
            problems=tuple(problems),
        )
    return checks
