"""The enrolment corpus's types and the limits of its format (``docs/enrolment-corpus.md``):
what :mod:`~encoder.corpus.reader` returns and :mod:`~encoder.corpus.writer` writes.

Pure: numpy and the standard library.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from proto.camera import Intrinsics

FORMAT_NAME = "facecodec-enrolment-corpus"
FORMAT_VERSION = 1
MIN_VISEMES = 12
MAX_POINTS = 10_000
MAX_FRAMES = 100_000
MAX_ARRAY_BYTES = 1 << 30
# Ranges of the corpus values that size a build's allocations: checked when the corpus
# is read, every refusal names the field and the accepted range. Outside them a build tried to
# allocate 12.9 GB (fx = 12000) or 96 GiB (a pose with tz = 0).
MIN_POINTS = 4
IMAGE_SIDE_PX = (16, 4096)
FOCAL_PER_SIDE = (0.3, 5.0)  # fx / width and fy / height
DISTORTION_MAX = 10.0  # |k1|, |k2|, |p1|, |p2|, |k3|
HEAD_DEPTH_CM = (5.0, 200.0)  # t_z of every pose
MAX_HEAD_OFFSET_CM = 200.0  # |t_x|, |t_y|
MAX_POINT_COORDINATE_CM = 100.0  # |x|, |y|, |z| of every head-frame point
MIN_VISEME_SPREAD_CM = 1e-3  # some point must move at least this much across the visemes
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


class CorpusError(ValueError):
    """An enrolment corpus is malformed; the message names the file and the problem."""


@dataclass(frozen=True, slots=True)
class CorpusPoint:
    """One model point: its name, the groups it belongs to, its MPEG-4 feature point if any."""

    name: str
    groups: tuple[str, ...] = ()
    feature_point: str | None = None


@dataclass(frozen=True, slots=True)
class VisemeSet:
    """The labelled viseme postures.

    Attributes
    ----------
    labels
        ``n_visemes`` labels (``"a"``, ``"apa"``, ...).
    points
        ``(n_visemes, n_points, 3)`` head-frame points, cm.
    poses
        ``(n_visemes, 6)`` head poses ``[t (cm), r (rotation vector)]``, camera from head.
    image_paths
        One front-view image per viseme.
    """

    labels: tuple[str, ...]
    points: NDArray[np.float64]
    poses: NDArray[np.float64]
    image_paths: tuple[Path, ...]


@dataclass(frozen=True, slots=True)
class CorpusSequence:
    """An image sequence with per-frame 3D points of the marked points and head poses.

    Attributes
    ----------
    name
        Sequence name (``"headmotion"``, ``"teleconference"``).
    fps
        Frame rate, Hz.
    frame_paths
        One image per frame.
    points
        ``(n_frames, n_points, 3)`` head-frame points, cm; NaN outside ``marked_points``.
    poses
        ``(n_frames, 6)`` head poses, camera from head.
    marked_points
        Indices of the points measured in every frame (beads), sorted.
    extras
        Optional per-frame arrays (``n_frames`` rows each), e.g. the demo's latent ``controls``.
    """

    name: str
    fps: float
    frame_paths: tuple[Path, ...]
    points: NDArray[np.float64]
    poses: NDArray[np.float64]
    marked_points: tuple[int, ...]
    extras: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.frame_paths)


#: At most this many vertices in a corpus's mouth interior.
MAX_MOUTH_VERTICES = 20_000


@dataclass(frozen=True, slots=True)
class MouthInteriorSection:
    """The optional mouth interior of a corpus (``docs/enrolment-corpus.md``): a render-only
    mesh of the inside of the mouth (teeth, gums, tongue, cavity, inner lips) at the neutral
    posture, head frame, cm, with an RGB colour per vertex.

    Attributes
    ----------
    points
        ``(M, 3)`` vertices, head frame, cm.
    triangles
        ``(N, 3)`` indices into ``points``.
    colours
        ``(M, 3)`` uint8 RGB.
    """

    points: NDArray[np.float64]
    triangles: NDArray[np.int32]
    colours: NDArray[np.uint8]


@dataclass(frozen=True, slots=True)
class EnrolmentCorpus:
    """A validated enrolment corpus (see ``docs/enrolment-corpus.md``)."""

    root: Path
    speaker_id: str
    intrinsics: Intrinsics
    points: tuple[CorpusPoint, ...]
    visemes: VisemeSet
    sequences: tuple[CorpusSequence, ...] = ()
    triangles: NDArray[np.int32] | None = None
    uv: NDArray[np.float64] | None = None
    fapu_cm: Mapping[str, float] = field(default_factory=dict)
    generator: Mapping[str, Any] = field(default_factory=dict)
    mouth_interior: MouthInteriorSection | None = None

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def point_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.points)

    @property
    def point_groups(self) -> dict[str, tuple[int, ...]]:
        """Group name -> sorted point indices."""
        groups: dict[str, list[int]] = {}
        for i, point in enumerate(self.points):
            for group in point.groups:
                groups.setdefault(group, []).append(i)
        return {k: tuple(v) for k, v in sorted(groups.items())}

    @property
    def feature_points(self) -> dict[str, int]:
        """MPEG-4 feature point label -> point index."""
        return {p.feature_point: i for i, p in enumerate(self.points) if p.feature_point}

    def sequence(self, name: str) -> CorpusSequence:
        for seq in self.sequences:
            if seq.name == name:
                return seq
        raise KeyError(f"corpus {self.speaker_id}: no sequence named {name!r}")
