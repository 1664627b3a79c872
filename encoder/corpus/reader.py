"""The enrolment corpus reader, with full validation (``docs/enrolment-corpus.md``): the one way
every consumer reads a corpus folder. An I/O adapter (files, image decoding).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from types import MappingProxyType
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from encoder.corpus.types import (
    DISTORTION_MAX,
    FOCAL_PER_SIDE,
    FORMAT_NAME,
    FORMAT_VERSION,
    HEAD_DEPTH_CM,
    IMAGE_SIDE_PX,
    IMAGE_SUFFIXES,
    MAX_ARRAY_BYTES,
    MAX_FRAMES,
    MAX_HEAD_OFFSET_CM,
    MAX_MOUTH_VERTICES,
    MAX_POINT_COORDINATE_CM,
    MAX_POINTS,
    MIN_POINTS,
    MIN_VISEME_SPREAD_CM,
    MIN_VISEMES,
    NAME_CHARS,
    CorpusError,
    CorpusPoint,
    CorpusSequence,
    EnrolmentCorpus,
    MouthInteriorSection,
    VisemeSet,
)
from proto._arrays import frozen_array
from proto.camera import Intrinsics
from proto.npy import NpyError, parse_npy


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
    if not speaker_id or len(speaker_id) > 128 or not set(speaker_id) <= NAME_CHARS:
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
    mouth = _read_mouth_interior(reader, manifest.get("mouth_interior"))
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
        mouth_interior=mouth,
    )


def _read_mouth_interior(reader: _Reader, spec: Any) -> MouthInteriorSection | None:
    """The optional mouth interior: vertices ``(M, 3)`` near the mouth, triangles over them,
    colours ``(M, 3)`` uint8."""
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise CorpusError("manifest.json: mouth_interior must be an object or null")
    _check_keys(spec, {"points", "triangles", "colours"}, "mouth_interior")
    points = reader.array(spec.get("points"), "mouth_interior.points", shape=(None, 3), dtype=np.float64)
    m = points.shape[0]
    if not 3 <= m <= MAX_MOUTH_VERTICES:
        raise CorpusError(f"{spec['points']}: {m} vertices; accepted 3 to {MAX_MOUTH_VERTICES}")
    if np.abs(points).max() > MAX_POINT_COORDINATE_CM:
        raise CorpusError(f"{spec['points']}: coordinates beyond {MAX_POINT_COORDINATE_CM} cm (not cm?)")
    triangles = reader.array(
        spec.get("triangles"), "mouth_interior.triangles", shape=(None, 3), dtype=np.int32
    )
    if triangles.shape[0] == 0 or triangles.min() < 0 or triangles.max() >= m:
        raise CorpusError(f"{spec['triangles']}: needs triangles with indices in [0, {m})")
    colours = reader.array(spec.get("colours"), "mouth_interior.colours", shape=(m, 3), dtype=np.int32)
    if colours.min() < 0 or colours.max() > 255:
        raise CorpusError(f"{spec['colours']}: colours must be 8-bit RGB (0-255)")
    rgb = frozen_array(colours.astype(np.uint8), dtype=np.uint8, shape=(m, 3), name="mouth_interior.colours")
    return MouthInteriorSection(points=points, triangles=triangles, colours=rgb)


def _missing_manifest(root_path: Path) -> str:
    """Why the corpus has no manifest, with what its top level holds instead (names relative to
    the corpus, never a server path)."""
    entries = sorted(root_path.iterdir(), key=lambda p: p.name)
    found = ", ".join(p.name + ("/" if p.is_dir() else "") for p in entries[:8]) or "nothing"
    if len(entries) > 8:
        found += f", ... ({len(entries)} entries)"
    deeper = [p.name for p in entries if p.is_dir() and (p / "manifest.json").is_file()]
    hint = (
        f"; {deeper[0]}/manifest.json is one folder deeper: pack the contents of {deeper[0]}/, not the folder"
        if deeper
        else "; a corpus folder holds manifest.json, visemes/ and sequences/ (docs/enrolment-corpus.md)"
    )
    return f"manifest.json: not at the top of the corpus (found: {found}){hint}"


def _read_manifest(root_path: Path, reader: _Reader) -> dict[str, Any]:
    """The manifest as a JSON object of this format and version, with known top-level keys."""
    if not root_path.is_dir():
        raise CorpusError(f"{root_path}: corpus folder does not exist")
    if not reader.manifest_path.is_file():
        raise CorpusError(_missing_manifest(root_path))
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
            "mouth_interior",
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
    if not (np.all(np.isfinite(uv)) and uv.min() >= 0.0 and uv.max() <= 1.0):
        raise CorpusError(f"{mesh['uv']}: texture coordinates must be in [0, 1]")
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
        if not name or not set(name) <= NAME_CHARS:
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
    if not name or not set(name) <= NAME_CHARS:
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
