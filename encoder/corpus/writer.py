"""The enrolment corpus writer: writes a corpus folder atomically, and validates it with the
reader when it is finished. An I/O adapter (files, image encoding).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.corpus.reader import read_corpus
from encoder.corpus.types import (
    FORMAT_NAME,
    FORMAT_VERSION,
    IMAGE_SUFFIXES,
    CorpusError,
    CorpusPoint,
    EnrolmentCorpus,
    MouthInteriorSection,
)
from proto.camera import Intrinsics


@dataclass
class _SequenceBuffer:
    fps: float
    marked_points: tuple[int, ...] | None
    frames: list[str] = field(default_factory=list)
    points: list[NDArray[np.float64]] = field(default_factory=list)
    poses: list[NDArray[np.float64]] = field(default_factory=list)
    extras: dict[str, list[NDArray[np.float64]]] = field(default_factory=dict)


def _stack(rows: list[NDArray[np.float64]], shape: tuple[int, ...]) -> NDArray[np.float64]:
    if not rows:
        return np.zeros((0, *shape))
    try:
        return np.stack(rows)
    except ValueError as exc:
        raise ValueError(f"corpus writer: rows of different shapes ({exc})") from None


class CorpusWriter:
    """Write an enrolment corpus folder, atomically.

    Images are written as they are added; arrays and ``manifest.json`` on :meth:`finish`, which
    validates the result with :func:`read_corpus` and only then moves the folder into place.
    Until then everything lives in ``<root>.partial``; nothing half-written is ever at ``root``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        speaker_id: str,
        intrinsics: Intrinsics,
        points: Sequence[CorpusPoint],
        triangles: ArrayLike | None = None,
        uv: ArrayLike | None = None,
        fapu_cm: Mapping[str, float] | None = None,
        generator: Mapping[str, Any] | None = None,
        jpeg_quality: int | None = 90,
        mouth_interior: MouthInteriorSection | None = None,
    ) -> None:
        self.root = Path(root)
        if self.root.exists():
            raise FileExistsError(f"{self.root}: already exists")
        self._tmp = self.root.with_name(self.root.name + ".partial")
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        self._tmp.mkdir(parents=True)
        self.speaker_id = speaker_id
        self.intrinsics = intrinsics
        self.points = tuple(points)
        self.triangles = None if triangles is None else np.asarray(triangles, dtype=np.int32)
        self.uv = None if uv is None else np.asarray(uv, dtype=np.float64)
        self.fapu_cm = dict(fapu_cm or {})
        self.generator = dict(generator or {})
        self.mouth_interior = mouth_interior
        self.jpeg_quality = jpeg_quality
        self._viseme_labels: list[str] = []
        self._viseme_points: list[NDArray[np.float64]] = []
        self._viseme_poses: list[NDArray[np.float64]] = []
        self._viseme_images: list[str] = []
        self._sequences: dict[str, _SequenceBuffer] = {}

    def _write_image(self, relative: str, image: NDArray[np.uint8]) -> str:
        if image.dtype != np.uint8 or image.shape != (
            self.intrinsics.height,
            self.intrinsics.width,
            3,
        ):
            raise ValueError(
                f"{relative}: expected a ({self.intrinsics.height}, {self.intrinsics.width}, 3) uint8 image"
            )
        suffix = ".png" if self.jpeg_quality is None else ".jpg"
        params = [] if self.jpeg_quality is None else [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)]
        ok, encoded = cv2.imencode(suffix, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise ValueError(f"{relative}: image could not be encoded")
        path = self._tmp / (relative + suffix)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(encoded.tobytes())
        return relative + suffix

    def _copy_image(self, relative: str, source: Path) -> str:
        """Copy an encoded PNG or JPEG file as it is (no second compression); the reader checks it."""
        suffix = source.suffix.lower()
        if suffix not in IMAGE_SUFFIXES:
            raise ValueError(f"{source}: expected a PNG or JPEG file, not {suffix or 'no suffix'}")
        path = self._tmp / (relative + suffix)
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, path)
        return relative + suffix

    def _image(self, relative: str, image: NDArray[np.uint8] | Path) -> str:
        if isinstance(image, Path):
            return self._copy_image(relative, image)
        return self._write_image(relative, image)

    def add_viseme(
        self, *, label: str, points: ArrayLike, pose: ArrayLike, image: NDArray[np.uint8] | Path
    ) -> None:
        """Add one viseme: ``(n_points, 3)`` head-frame points, ``(6,)`` pose, its image (decoded
        RGB, or the path of a PNG or JPEG file to copy byte for byte)."""
        index = len(self._viseme_labels)
        safe = "".join(c if c.isalnum() else "_" for c in label)
        self._viseme_images.append(self._image(f"visemes/images/{index:03d}_{safe}", image))
        self._viseme_labels.append(label)
        self._viseme_points.append(np.asarray(points, dtype=np.float64))
        self._viseme_poses.append(np.asarray(pose, dtype=np.float64))

    def add_frame(
        self,
        sequence: str,
        *,
        fps: float,
        points: ArrayLike,
        pose: ArrayLike,
        image: NDArray[np.uint8] | Path,
        marked_points: Sequence[int] | None = None,
        extras: Mapping[str, ArrayLike] | None = None,
    ) -> None:
        """Append one frame to ``sequence`` (created on its first frame); ``image`` as in
        :meth:`add_viseme`."""
        buffer = self._sequences.get(sequence)
        if buffer is None:
            buffer = _SequenceBuffer(
                fps=fps, marked_points=None if marked_points is None else tuple(marked_points)
            )
            self._sequences[sequence] = buffer
        index = len(buffer.frames)
        buffer.frames.append(self._image(f"sequences/{sequence}/frames/{index:05d}", image))
        buffer.points.append(np.asarray(points, dtype=np.float64))
        buffer.poses.append(np.asarray(pose, dtype=np.float64))
        for key, value in (extras or {}).items():
            buffer.extras.setdefault(key, []).append(np.asarray(value, dtype=np.float64).reshape(-1))

    def _save(self, relative: str, array: NDArray[Any]) -> str:
        path = self._tmp / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, np.ascontiguousarray(array), allow_pickle=False)
        return relative

    def finish(self, *, check_images: bool = True) -> EnrolmentCorpus:
        """Write arrays and manifest, validate, and move the corpus to ``root``."""
        manifest: dict[str, Any] = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "speaker_id": self.speaker_id,
            "units": "cm",
            "camera": self.intrinsics.to_dict(),
            "points": [
                {"name": p.name, "groups": list(p.groups), "feature_point": p.feature_point}
                for p in self.points
            ],
            "mesh": None,
            "fapu_cm": self.fapu_cm,
            "visemes": {
                "labels": self._viseme_labels,
                "points": self._save(
                    "visemes/points.npy", _stack(self._viseme_points, (len(self.points), 3))
                ),
                "poses": self._save("visemes/poses.npy", _stack(self._viseme_poses, (6,))),
                "images": self._viseme_images,
            },
            "sequences": [],
            "generator": self.generator,
        }
        if self.triangles is not None and self.uv is not None:
            manifest["mesh"] = {
                "triangles": self._save("mesh/triangles.npy", self.triangles),
                "uv": self._save("mesh/uv.npy", self.uv),
            }
        if self.mouth_interior is not None:
            m = self.mouth_interior
            manifest["mouth_interior"] = {
                "points": self._save("mouth/points.npy", np.asarray(m.points, dtype=np.float64)),
                "triangles": self._save("mouth/triangles.npy", np.asarray(m.triangles, dtype=np.int32)),
                "colours": self._save("mouth/colours.npy", np.asarray(m.colours, dtype=np.uint8)),
            }
        for name, buffer in self._sequences.items():
            base = f"sequences/{name}"
            spec: dict[str, Any] = {
                "name": name,
                "fps": buffer.fps,
                "frames": buffer.frames,
                "points": self._save(f"{base}/points.npy", np.stack(buffer.points)),
                "poses": self._save(f"{base}/poses.npy", np.stack(buffer.poses)),
                "marked_points": None if buffer.marked_points is None else list(buffer.marked_points),
            }
            if buffer.extras:
                spec["extras"] = {
                    key: self._save(f"{base}/{key}.npy", np.stack(rows))
                    for key, rows in buffer.extras.items()
                }
            manifest["sequences"].append(spec)
        text = json.dumps(manifest, indent=1, allow_nan=False)
        (self._tmp / "manifest.json").write_text(text, encoding="utf-8")
        try:
            read_corpus(self._tmp, check_images=check_images)
        except CorpusError:
            self.abort()
            raise
        for dirpath, _, filenames in os.walk(self._tmp):
            for filename in filenames:
                with open(os.path.join(dirpath, filename), "rb+") as handle:
                    os.fsync(handle.fileno())
        os.replace(self._tmp, self.root)
        return read_corpus(self.root, check_images=False)

    def abort(self) -> None:
        """Remove everything written so far."""
        shutil.rmtree(self._tmp, ignore_errors=True)
