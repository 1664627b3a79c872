"""The enrolment corpus: reader (with full validation) and writer.

The format is specified in ``docs/enrolment-corpus.md``; this module is its one implementation.
Every consumer (the service, the experiments, the benchmarks) reads corpora only through
:func:`read_corpus`, and the demo generator writes them only through :class:`CorpusWriter`.

This is an I/O adapter (files, image decoding); the numeric core never imports it.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array
from proto.camera import Intrinsics
from proto.npy import NpyError, parse_npy

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MIN_VISEMES",
    "CorpusError",
    "CorpusPoint",
    "CorpusSequence",
    "CorpusWriter",
    "EnrolmentCorpus",
    "VisemeSet",
    "load_image",
    "read_corpus",
    "pack_corpus_archive",
    "unpack_corpus_archive",
]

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
_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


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


def load_image(path: Path) -> NDArray[np.uint8]:
    """Read an image file as ``(height, width, 3)`` uint8 RGB.

    Raises
    ------
    CorpusError
        When the file is missing or does not decode.
    """
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise CorpusError(f"{path}: image file is missing")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise CorpusError(f"{path}: image does not decode")
    return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def _check_camera(k: Intrinsics) -> None:
    """The camera's values within the ranges that bound a build (see :data:`IMAGE_SIDE_PX`)."""
    low, high = IMAGE_SIDE_PX
    for name, side in (("width", k.width), ("height", k.height)):
        if not low <= side <= high:
            raise CorpusError(f"manifest.json: camera.{name} is {side}; accepted {low} to {high} px")
    low_f, high_f = FOCAL_PER_SIDE
    for name, ratio in (("fx / camera.width", k.fx / k.width), ("fy / camera.height", k.fy / k.height)):
        if not low_f <= ratio <= high_f:
            raise CorpusError(f"manifest.json: camera.{name} is {ratio:.3g}; accepted {low_f} to {high_f}")
    if not (0 <= k.cx <= k.width and 0 <= k.cy <= k.height):
        raise CorpusError("manifest.json: camera.cx and camera.cy must lie in the image")
    if max(abs(c) for c in k.distortion) > DISTORTION_MAX:
        raise CorpusError(f"manifest.json: camera.distortion coefficients must be within +-{DISTORTION_MAX}")


def _check_poses(poses: NDArray[np.float64], where: str) -> None:
    """Head poses ``(n, 6)`` within the ranges that bound a build (see :data:`HEAD_DEPTH_CM`)."""
    low, high = HEAD_DEPTH_CM
    tz = poses[:, 2]
    if tz.size and not (low <= tz.min() and tz.max() <= high):
        bad = float(tz[(tz < low) | (tz > high)][0])
        raise CorpusError(f"{where}: a head depth t_z is {bad:g} cm; accepted {low:g} to {high:g} cm")
    if tz.size and np.abs(poses[:, :2]).max() > MAX_HEAD_OFFSET_CM:
        raise CorpusError(f"{where}: t_x and t_y must be within +-{MAX_HEAD_OFFSET_CM:g} cm")
    if tz.size and np.linalg.norm(poses[:, 3:], axis=1).max() > np.pi + 1e-9:
        raise CorpusError(f"{where}: a rotation vector is longer than pi (angle in radians)")


def _check_points(points: NDArray[np.float64], where: str) -> None:
    """Head-frame points within +-:data:`MAX_POINT_COORDINATE_CM` (NaN allowed where unmarked)."""
    finite = points[np.isfinite(points)]
    if finite.size and np.abs(finite).max() > MAX_POINT_COORDINATE_CM:
        raise CorpusError(
            f"{where}: a point coordinate is {float(np.abs(finite).max()):.3g} cm; accepted within "
            f"+-{MAX_POINT_COORDINATE_CM:g} cm of the head frame's origin"
        )


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG file from its header, without decoding it (bounded:
    at most the first 1 MB is read). Raises :class:`CorpusError` for anything else."""
    with open(path, "rb") as f:
        head = f.read(1 << 20)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24 and head[12:16] == b"IHDR":
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if head[:2] == b"\xff\xd8":
        i = 2
        while i + 9 <= len(head):
            if head[i] != 0xFF:
                break
            marker = head[i + 1]
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            length = int.from_bytes(head[i + 2 : i + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                height = int.from_bytes(head[i + 5 : i + 7], "big")
                width = int.from_bytes(head[i + 7 : i + 9], "big")
                return width, height
            if length < 2:
                break
            i += 2 + length
    raise CorpusError(f"{path.name}: not a PNG or JPEG image (its header does not say its size)")


# ---------------------------------------------------------------------------------------------
# Reading


class _Reader:
    def __init__(self, root: Path, *, check_images: bool, time_limit_s: float | None = None) -> None:
        self.root = root
        self.check_images = check_images
        self.manifest_path = root / "manifest.json"
        self.time_limit_s = time_limit_s
        self.deadline = None if time_limit_s is None else time.monotonic() + time_limit_s

    def on_time(self) -> None:
        """Refuse once the validation's time limit has passed (checked per file)."""
        if self.deadline is not None and time.monotonic() > self.deadline:
            raise CorpusError(
                f"validating the corpus took longer than {self.time_limit_s:g} s: it is too large "
                "to validate in the request (fewer frames or smaller files)"
            )

    def fail(self, where: str, problem: str) -> CorpusError:
        return CorpusError(f"{where}: {problem}")

    def resolve(self, relative: Any, where: str) -> Path:
        if not isinstance(relative, str) or not relative:
            raise self.fail("manifest.json", f"{where} must be a relative file path")
        pure = Path(relative)
        if pure.is_absolute() or ".." in pure.parts or "\\" in relative:
            raise self.fail("manifest.json", f"{where}: path {relative!r} leaves the corpus folder")
        path = self.root / pure
        if path.is_symlink():
            raise self.fail(relative, "symbolic links are not allowed in a corpus")
        if not path.is_file():
            raise self.fail(relative, "file is missing")
        return path

    def array(
        self,
        relative: Any,
        where: str,
        *,
        shape: tuple[int | None, ...],
        dtype: Any,
        allow_nan: bool = False,
    ) -> NDArray[Any]:
        self.on_time()
        path = self.resolve(relative, where)
        if path.stat().st_size > MAX_ARRAY_BYTES:
            raise self.fail(str(relative), f"array file is larger than {MAX_ARRAY_BYTES} bytes")
        try:
            raw = parse_npy(path.read_bytes())
        except NpyError as exc:
            raise self.fail(str(relative), f"not a valid .npy array ({exc})") from None
        kind = np.dtype(dtype).kind
        if kind == "f" and raw.dtype.kind not in "fiu" or kind == "i" and raw.dtype.kind not in "iu":
            raise self.fail(str(relative), f"expected {np.dtype(dtype).name} values, got {raw.dtype}")
        if kind == "i" and raw.size:
            # Checked before the conversion: int64 indices beyond int32 would wrap into range.
            limits = np.iinfo(dtype)
            if int(raw.min()) < limits.min or int(raw.max()) > limits.max:
                span = f"[{limits.min}, {limits.max}]"
                raise self.fail(str(relative), f"values out of the {np.dtype(dtype).name} range {span}")
        try:
            return frozen_array(raw, dtype=dtype, shape=shape, name=str(relative), finite=not allow_nan)
        except ValueError as exc:
            raise CorpusError(str(exc)) from None

    def image(self, relative: Any, where: str, intrinsics: Intrinsics) -> Path:
        self.on_time()
        path = self.resolve(relative, where)
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise self.fail(str(relative), f"image must be one of {', '.join(IMAGE_SUFFIXES)}")
        if self.check_images:
            # The header only: bounded work per image (a corpus may list 100,000 frames); the
            # images are decoded where they are used (the build), which says if one does not.
            try:
                width, height = image_size(path)
            except OSError as exc:
                raise self.fail(str(relative), f"image cannot be read ({exc.strerror})") from None
            except CorpusError:
                raise self.fail(str(relative), "image does not decode (not a PNG or JPEG)") from None
            if (height, width) != (intrinsics.height, intrinsics.width):
                raise self.fail(
                    str(relative),
                    f"image is {width}x{height}, camera is {intrinsics.width}x{intrinsics.height}",
                )
        return path


def _require(mapping: Any, key: str, where: str, kind: type | tuple[type, ...]) -> Any:
    if not isinstance(mapping, dict) or key not in mapping:
        raise CorpusError(f"manifest.json: {where} is missing {key!r}")
    value = mapping[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise CorpusError(f"manifest.json: {where}.{key} has the wrong type")
    return value


def _check_keys(mapping: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = set(mapping) - allowed
    if unknown:
        raise CorpusError(f"manifest.json: {where} has unknown fields {sorted(unknown)}")


def read_corpus(
    root: str | os.PathLike[str], *, check_images: bool = True, time_limit_s: float | None = None
) -> EnrolmentCorpus:
    """Read and validate an enrolment corpus folder.

    Parameters
    ----------
    root
        The corpus folder (holding ``manifest.json``).
    check_images
        Check every image's header: a PNG or JPEG of the camera's size (decoded where used).
    time_limit_s
        Refuse when the validation takes longer (checked per file; ``None``: no limit).

    Raises
    ------
    CorpusError
        One clear message naming the file and the problem: a missing or undecodable file, a
        wrong shape, NaN values, too few visemes, inconsistent point counts, unknown fields.
    """
    root_path = Path(root)
    reader = _Reader(root_path, check_images=check_images, time_limit_s=time_limit_s)
    manifest = _read_manifest(root_path, reader)
    speaker_id = _require(manifest, "speaker_id", "the top level", str)
    if not speaker_id or len(speaker_id) > 128 or not set(speaker_id) <= _NAME_CHARS:
        raise CorpusError("manifest.json: speaker_id must be 1-128 letters, digits, '_', '-' or '.'")
    try:
        intrinsics = Intrinsics.from_dict(_require(manifest, "camera", "the top level", dict))
    except ValueError as exc:
        raise CorpusError(f"manifest.json: {exc}") from None
    _check_camera(intrinsics)
    points = _read_points(_require(manifest, "points", "the top level", list))
    n_points = len(points)
    triangles, uv = _read_mesh(reader, manifest.get("mesh"), n_points)
    fapu = _read_fapu(manifest.get("fapu_cm", {}))
    visemes = _read_visemes(
        reader, _require(manifest, "visemes", "the top level", dict), n_points, intrinsics
    )
    sequences = []
    names = set()
    for k, spec in enumerate(manifest.get("sequences", [])):
        seq = _read_sequence(reader, spec, k, n_points, intrinsics)
        if seq.name in names:
            raise CorpusError(f"manifest.json: sequence name {seq.name!r} appears twice")
        names.add(seq.name)
        sequences.append(seq)
    generator = manifest.get("generator", {})
    if not isinstance(generator, dict):
        raise CorpusError("manifest.json: generator must be an object")
    return EnrolmentCorpus(
        root=root_path,
        speaker_id=speaker_id,
        intrinsics=intrinsics,
        points=points,
        visemes=visemes,
        sequences=tuple(sequences),
        triangles=triangles,
        uv=uv,
        fapu_cm=MappingProxyType(fapu),
        generator=MappingProxyType(generator),
    )


def _read_manifest(root_path: Path, reader: _Reader) -> dict[str, Any]:
    """The manifest as a JSON object of this format and version, with known top-level keys."""
    if not root_path.is_dir():
        raise CorpusError(f"{root_path}: corpus folder does not exist")
    if not reader.manifest_path.is_file():
        raise CorpusError("manifest.json: file is missing")
    try:
        manifest = json.loads(reader.manifest_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CorpusError(f"manifest.json: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise CorpusError("manifest.json: must hold a JSON object")
    if manifest.get("format") != FORMAT_NAME:
        raise CorpusError(f"manifest.json: format must be {FORMAT_NAME!r}, got {manifest.get('format')!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise CorpusError(
            f"manifest.json: unsupported format_version {manifest.get('format_version')!r} "
            f"(this build reads {FORMAT_VERSION})"
        )
    _check_keys(
        manifest,
        {
            "format",
            "format_version",
            "speaker_id",
            "units",
            "camera",
            "points",
            "mesh",
            "fapu_cm",
            "visemes",
            "sequences",
            "generator",
        },
        "the top level",
    )
    if manifest.get("units") != "cm":
        raise CorpusError(f"manifest.json: units must be 'cm', got {manifest.get('units')!r}")
    return manifest


def _read_mesh(
    reader: _Reader, mesh: Any, n_points: int
) -> tuple[NDArray[np.int32] | None, NDArray[np.float64] | None]:
    """The optional mesh: triangles ``(T, 3)`` over the points and their UVs ``(P, 2)``."""
    if mesh is None:
        return None, None
    if not isinstance(mesh, dict):
        raise CorpusError("manifest.json: mesh must be an object or null")
    _check_keys(mesh, {"triangles", "uv"}, "mesh")
    triangles = reader.array(mesh.get("triangles"), "mesh.triangles", shape=(None, 3), dtype=np.int32)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= n_points):
        raise CorpusError(f"{mesh['triangles']}: triangle indices must be in [0, {n_points})")
    uv = reader.array(mesh.get("uv"), "mesh.uv", shape=(n_points, 2), dtype=np.float64)
    return triangles, uv


def _read_fapu(fapu: Any) -> dict[str, float]:
    """The optional FAPUs (cm), each a known FAPU and a positive number."""
    if not isinstance(fapu, dict):
        raise CorpusError("manifest.json: fapu_cm must be an object")
    for key, value in fapu.items():
        if key not in {"ES0", "ENS0", "MNS0", "MW0", "IRISD0"}:
            raise CorpusError(f"manifest.json: fapu_cm has unknown FAPU {key!r}")
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not (math.isfinite(value) and value > 0)
        ):
            raise CorpusError(f"manifest.json: fapu_cm.{key} must be a positive number of cm")
    return {k: float(v) for k, v in fapu.items()}


def _read_points(specs: list[Any]) -> tuple[CorpusPoint, ...]:
    if not specs:
        raise CorpusError("manifest.json: points is empty")
    if len(specs) < MIN_POINTS:
        raise CorpusError(f"manifest.json: {len(specs)} points; a speaker model needs at least {MIN_POINTS}")
    if len(specs) > MAX_POINTS:
        raise CorpusError(f"manifest.json: {len(specs)} points exceeds the limit of {MAX_POINTS}")
    points = []
    seen_names: set[str] = set()
    seen_fps: set[str] = set()
    for i, spec in enumerate(specs):
        where = f"points[{i}]"
        if not isinstance(spec, dict):
            raise CorpusError(f"manifest.json: {where} must be an object")
        _check_keys(spec, {"name", "groups", "feature_point"}, where)
        name = _require(spec, "name", where, str)
        if not name or not set(name) <= _NAME_CHARS:
            raise CorpusError(f"manifest.json: {where}.name must be letters, digits, '_', '-' or '.'")
        if name in seen_names:
            raise CorpusError(f"manifest.json: point name {name!r} appears twice")
        seen_names.add(name)
        groups = spec.get("groups", [])
        if not isinstance(groups, list) or not all(isinstance(g, str) and g for g in groups):
            raise CorpusError(f"manifest.json: {where}.groups must be a list of names")
        fp = spec.get("feature_point")
        if fp is not None:
            parts = fp.split(".") if isinstance(fp, str) else []
            if len(parts) != 2 or not all(p.isdigit() for p in parts):
                raise CorpusError(f"manifest.json: {where}.feature_point must look like '8.3', got {fp!r}")
            if fp in seen_fps:
                raise CorpusError(f"manifest.json: feature point {fp} is given to two points")
            seen_fps.add(fp)
        points.append(CorpusPoint(name=name, groups=tuple(dict.fromkeys(groups)), feature_point=fp))
    return tuple(points)


def _read_visemes(reader: _Reader, spec: dict[str, Any], n_points: int, intrinsics: Intrinsics) -> VisemeSet:
    _check_keys(spec, {"labels", "points", "poses", "images"}, "visemes")
    labels = _require(spec, "labels", "visemes", list)
    if not all(isinstance(label, str) and label for label in labels):
        raise CorpusError("manifest.json: visemes.labels must be non-empty strings")
    n = len(labels)
    if n < MIN_VISEMES:
        raise CorpusError(f"manifest.json: too few visemes ({n}); at least {MIN_VISEMES} are needed")
    points = reader.array(spec.get("points"), "visemes.points", shape=(None, None, 3), dtype=np.float64)
    if points.shape[1] != n_points:
        raise CorpusError(
            f"{spec['points']}: has {points.shape[1]} points per viseme, the manifest lists {n_points}"
        )
    if points.shape[0] != n:
        raise CorpusError(f"{spec['points']}: has {points.shape[0]} visemes, visemes.labels has {n}")
    poses = reader.array(spec.get("poses"), "visemes.poses", shape=(n, 6), dtype=np.float64)
    _check_poses(poses, str(spec["poses"]))
    _check_points(points, str(spec["points"]))
    if float(np.ptp(points, axis=0).max()) < MIN_VISEME_SPREAD_CM:
        raise CorpusError(
            f"{spec['points']}: the visemes do not differ (no point moves {MIN_VISEME_SPREAD_CM:g} cm "
            "across them); the visemes must show different articulations"
        )
    images = _require(spec, "images", "visemes", list)
    if len(images) != n:
        raise CorpusError(f"manifest.json: visemes.images lists {len(images)} images for {n} visemes")
    paths = tuple(reader.image(p, f"visemes.images[{i}]", intrinsics) for i, p in enumerate(images))
    return VisemeSet(labels=tuple(labels), points=points, poses=poses, image_paths=paths)


def _read_sequence(
    reader: _Reader, spec: Any, k: int, n_points: int, intrinsics: Intrinsics
) -> CorpusSequence:
    where = f"sequences[{k}]"
    if not isinstance(spec, dict):
        raise CorpusError(f"manifest.json: {where} must be an object")
    _check_keys(spec, {"name", "fps", "frames", "points", "poses", "marked_points", "extras"}, where)
    name = _require(spec, "name", where, str)
    if not name or not set(name) <= _NAME_CHARS:
        raise CorpusError(f"manifest.json: {where}.name must be letters, digits, '_', '-' or '.'")
    fps = _require(spec, "fps", where, (int, float))
    if not (math.isfinite(fps) and 0 < fps <= 1000):
        raise CorpusError(f"manifest.json: {where}.fps must be in (0, 1000]")
    frames = _require(spec, "frames", where, list)
    n = len(frames)
    if n == 0 or n > MAX_FRAMES:
        raise CorpusError(f"manifest.json: {where}.frames must list 1 to {MAX_FRAMES} images")
    points = reader.array(
        spec.get("points"),
        f"{where}.points",
        shape=(None, None, 3),
        dtype=np.float64,
        allow_nan=True,
    )
    if points.shape[1] != n_points:
        raise CorpusError(
            f"{spec['points']}: has {points.shape[1]} points per frame, the manifest lists {n_points}"
        )
    if points.shape[0] != n:
        raise CorpusError(f"{spec['points']}: has {points.shape[0]} frames, {where}.frames lists {n}")
    poses = reader.array(spec.get("poses"), f"{where}.poses", shape=(n, 6), dtype=np.float64)
    _check_poses(poses, str(spec["poses"]))
    _check_points(points, str(spec["points"]))
    marked = spec.get("marked_points")
    if marked is None:
        marked_idx = tuple(range(n_points))
    else:
        if not isinstance(marked, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in marked
        ):
            raise CorpusError(f"manifest.json: {where}.marked_points must be a list of point indices")
        if not marked or min(marked) < 0 or max(marked) >= n_points or len(set(marked)) != len(marked):
            raise CorpusError(
                f"manifest.json: {where}.marked_points must be distinct indices in [0, {n_points})"
            )
        marked_idx = tuple(sorted(marked))
    if not np.all(np.isfinite(points[:, list(marked_idx)])):
        raise CorpusError(f"{spec['points']}: NaN or infinite values at marked points")
    extras = {}
    extra_specs = spec.get("extras", {})
    if not isinstance(extra_specs, dict):
        raise CorpusError(f"manifest.json: {where}.extras must be an object")
    for key, path in extra_specs.items():
        array = reader.array(path, f"{where}.extras.{key}", shape=(n, None), dtype=np.float64)
        extras[key] = array
    paths = tuple(reader.image(p, f"{where}.frames[{i}]", intrinsics) for i, p in enumerate(frames))
    return CorpusSequence(
        name=name,
        fps=float(fps),
        frame_paths=paths,
        points=points,
        poses=poses,
        marked_points=marked_idx,
        extras=MappingProxyType(extras),
    )


# ---------------------------------------------------------------------------------------------
# Writing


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


# ---------------------------------------------------------------------------------------------
# Archives

MAX_ARCHIVE_MEMBERS = 200_000
MAX_ARCHIVE_BYTES = 4 << 30
MAX_COMPRESSION_RATIO = 200
MAX_VALIDATION_S = 30.0  # the request's own bound on validating an unpacked corpus


def unpack_corpus_archive(
    archive: str | os.PathLike[str],
    destination: str | os.PathLike[str],
    *,
    max_members: int = MAX_ARCHIVE_MEMBERS,
    max_bytes: int = MAX_ARCHIVE_BYTES,
    max_ratio: int = MAX_COMPRESSION_RATIO,
    label: str | None = None,
    max_validation_s: float | None = MAX_VALIDATION_S,
) -> Path:
    """Safely unpack a zip or tar (optionally gzip/bzip2/xz) corpus archive, then validate it.

    The archive holds the corpus folder's contents, either at its top level or inside one top
    folder. Members are never trusted: absolute paths, ``..``, links, devices, more than
    ``max_members`` entries, more than ``max_bytes`` unpacked (counted while reading, not from the
    headers) or more than ``max_ratio`` times the archive's size (at least 1 MiB) are refused.
    The corpus is unpacked into ``<destination>.partial`` and renamed into place only once
    :func:`read_corpus` accepts it. Error messages name the archive ``label`` (default: its file
    name).

    Returns
    -------
    The corpus folder (``destination``).

    Raises
    ------
    CorpusError
        The archive is not a zip or tar, is unsafe, too large, or holds an invalid corpus.
    """
    import lzma
    import tarfile
    import zipfile
    import zlib

    source = Path(archive)
    target = Path(destination)
    if target.exists():
        raise FileExistsError(f"{target}: already exists")
    tmp = target.with_name(target.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    unpacker = _Unpacker(
        tmp,
        label=label or source.name,
        compressed=source.stat().st_size,
        max_members=max_members,
        max_bytes=max_bytes,
        max_ratio=max_ratio,
    )
    try:
        if zipfile.is_zipfile(source):
            unpacker.unpack_zip(source)
        elif tarfile.is_tarfile(source):
            unpacker.unpack_tar(source)
        else:
            raise CorpusError(f"{unpacker.label}: not a zip or tar archive")
        _validate_and_place(tmp, target, max_validation_s=max_validation_s)
        return target
    except CorpusError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except (
        OSError,
        EOFError,
        RuntimeError,
        NotImplementedError,
        ValueError,
        zipfile.BadZipFile,
        tarfile.TarError,
        zlib.error,
        lzma.LZMAError,
    ) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _unpacking_error(exc, unpacker.label) from None


def _unpacking_error(exc: BaseException, label: str) -> BaseException:
    """What an archive's failure while unpacking is raised as: a full disk as itself (not the
    archive's fault: the service answers 507), anything else as a corrupt archive."""
    if isinstance(exc, FileExistsError):
        return exc
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return OSError(exc.errno, f"no space left on the device while unpacking {label}")
    return CorpusError(f"{label}: corrupt archive ({exc})")


def _validate_and_place(tmp: Path, target: Path, *, max_validation_s: float | None) -> None:
    """Validate the corpus unpacked into ``tmp`` (at its top, or inside its one top folder) and
    rename it to ``target``."""
    entries = list(tmp.iterdir())
    root = tmp
    if not (tmp / "manifest.json").exists() and len(entries) == 1 and entries[0].is_dir():
        root = entries[0]
    read_corpus(root, time_limit_s=max_validation_s)
    if root != tmp:
        inner = tmp.with_name(tmp.name + ".inner")
        os.replace(root, inner)
        shutil.rmtree(tmp)
        os.replace(inner, target)
    else:
        os.replace(tmp, target)


class _Unpacker:
    """Members of one archive into ``tmp``, never trusted (see :func:`unpack_corpus_archive`):
    the member and byte budgets are counted while reading, not taken from the headers."""

    def __init__(
        self, tmp: Path, *, label: str, compressed: int, max_members: int, max_bytes: int, max_ratio: int
    ) -> None:
        self.tmp, self.label, self.compressed = tmp, label, compressed
        self.max_members, self.max_bytes, self.max_ratio = max_members, max_bytes, max_ratio
        self.members_left, self.bytes_left = max_members, max_bytes

    def unpack_zip(self, source: Path) -> None:
        import zipfile

        # The entry count from the end record, before zipfile reads every entry into memory
        # (600,000 directory entries took 308 MB that way).
        declared = _zip_entry_count(source)
        if declared is not None and declared > self.max_members:
            raise CorpusError(f"{self.label}: more than {self.max_members} members ({declared})")
        with zipfile.ZipFile(source) as zf:
            for info in zf.infolist():
                path = self.place(info.filename)
                mode = info.external_attr >> 16
                if path is None or info.is_dir():
                    continue
                if mode and (mode & 0o170000) not in (0, 0o100000):
                    raise CorpusError(f"{self.label}: member {info.filename!r} is not a regular file")
                with zf.open(info) as stream:
                    self.copy(stream, path, info.filename)

    def unpack_tar(self, source: Path) -> None:
        import tarfile

        with tarfile.open(source) as tf:
            for member in tf:
                path = self.place(member.name)
                if path is None or member.isdir():
                    continue
                if not member.isfile():
                    raise CorpusError(f"{self.label}: member {member.name!r} is not a regular file")
                extracted = tf.extractfile(member)
                if extracted is None:
                    raise CorpusError(f"{self.label}: member {member.name!r} cannot be read")
                with extracted:
                    self.copy(extracted, path, member.name)

    def place(self, name: str) -> Path | None:
        """Where member ``name`` goes (``None``: the archive's top itself)."""
        parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
        if not parts:
            return None
        if name.startswith(("/", "\\")) or ".." in parts or ":" in parts[0]:
            raise CorpusError(f"{self.label}: member {name!r} leaves the corpus folder")
        self.members_left -= 1
        if self.members_left < 0:
            raise CorpusError(f"{self.label}: more than {self.max_members} members")
        return self.tmp.joinpath(*parts)

    def copy(self, stream: Any, path: Path, name: str) -> None:
        """A member's bytes to ``path``, counted against the budgets as they are read."""
        # A member named like a file before it ("a", then "a/b", or the reverse) is refused.
        clash = path.is_dir() or any(
            parent.exists() and not parent.is_dir() for parent in path.parents if self.tmp in parent.parents
        )
        if clash:
            raise CorpusError(f"{self.label}: member {name!r} clashes with another member's name")
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as out:
            while chunk := stream.read(1 << 20):
                self.bytes_left -= len(chunk)
                if self.bytes_left < 0:
                    raise CorpusError(f"{self.label}: unpacks to more than {self.max_bytes} bytes")
                if self.max_bytes - self.bytes_left > self.max_ratio * max(self.compressed, 1 << 20):
                    raise CorpusError(
                        f"{self.label}: compression ratio above {self.max_ratio} (archive bomb)"
                    )
                out.write(chunk)


def _zip_entry_count(path: Path) -> int | None:
    """The number of entries a zip's end-of-central-directory record (zip64 too) declares, read
    from at most the last 64 KiB plus the zip64 record; ``None`` when it cannot be found."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - (65535 + 22)))
        tail = f.read()
        end = tail.rfind(b"PK\x05\x06")
        if end < 0 or end + 22 > len(tail):
            return None
        count = int.from_bytes(tail[end + 10 : end + 12], "little")
        if count != 0xFFFF:
            return count
        locator = end - 20
        if locator < 0 or tail[locator : locator + 4] != b"PK\x06\x07":
            return None
        offset = int.from_bytes(tail[locator + 8 : locator + 16], "little")
        if offset > size - 56:
            return None
        f.seek(offset)
        record = f.read(56)
        if record[:4] != b"PK\x06\x06":
            return None
        return int.from_bytes(record[32:40], "little")


def pack_corpus_archive(root: str | os.PathLike[str], *, sequences: bool = True) -> bytes:
    """A corpus folder as a zip archive in memory (the enrolment upload the service takes).

    Without ``sequences`` the archive holds the visemes, the mesh and a manifest that lists no
    sequences: what enrolment needs, a fraction of the bytes.
    """
    import io
    import zipfile

    folder = Path(root)
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    if not sequences:
        manifest["sequences"] = []
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder).as_posix()
            if (
                not path.is_file()
                or rel == "manifest.json"
                or (not sequences and rel.startswith("sequences/"))
            ):
                continue
            zf.write(path, rel)
        zf.writestr("manifest.json", json.dumps(manifest))
    return buffer.getvalue()
