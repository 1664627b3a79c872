"""The speaker-model artifact: type, canonical serialisation, content hash and file format.

An artifact is one zip file (format version 2; version 1 still loads) holding

``manifest.json``
    Format name and version, the model version id (sha256 of the canonical serialisation), the
    speaker id, units, camera intrinsics, point names, groups and MPEG-4 feature points, the
    articulatory parameter names, FAPU distances, the speaker contract (format 2:
    :class:`~proto.contract.SpeakerContract`, the neutral posture, enrolment pose spread,
    quantisation steps and FAP predictor that encoder, wire and decoders share; format 1 kept
    these in ``metadata``), metadata, and a table of the arrays.
``arrays/<name>.npy``
    Each array in NumPy's ``.npy`` format, little-endian, read with ``allow_pickle=False``.

The model version id is the sha256 over the manifest (sorted keys, compact separators, without
the ``model_version`` field) followed, for each array in sorted name order, by its name, dtype,
shape and raw C-order bytes. The same model therefore always gets the same id, and the file
bytes are deterministic too (fixed zip timestamps). Loading verifies the id, so a corrupted or
tampered artifact is refused. Nothing in a file is ever executed: JSON and ``.npy`` only.

A format 1 artifact loads as a model of ``format_version`` 1 whose contract is derived from its
metadata; it serialises back to the same bytes and keeps its version id. Models built now are
format 2 and get new ids.

Appearance models (issue: appearance and tracking) live in :attr:`SpeakerModel.appearance` as
named :class:`AppearanceModel` slots: a kind, JSON parameters and read-only arrays.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from proto._arrays import frozen_array
from proto.camera import Intrinsics
from proto.contract import CONTRACT_METADATA_KEYS, SpeakerContract
from proto.npy import NpyError, parse_npy

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "AppearanceModel",
    "ArtifactError",
    "SpeakerModel",
    "artifact_from_bytes",
    "artifact_to_bytes",
]

FORMAT_NAME = "facecodec-speaker-model"
FORMAT_VERSION = 2
_SUPPORTED_VERSIONS = (1, 2)
MAX_ARTIFACT_BYTES = 512 * 1024 * 1024
_ZIP_DATE = (2020, 1, 1, 0, 0, 0)
_ALLOWED_DTYPES = ("<f8", "<f4", "<i4", "<i8", "|u1", "|b1")


class ArtifactError(ValueError):
    """A speaker-model artifact is malformed, of an unknown version, or inconsistent."""


def _frozen_mapping(value: Mapping[str, Any]) -> Mapping[str, Any]:
    return MappingProxyType(dict(value))


def _canonical_json(value: Any) -> bytes:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


@dataclass(frozen=True, slots=True)
class AppearanceModel:
    """One appearance model slot of a speaker model.

    Attributes
    ----------
    kind
        What the arrays mean, e.g. ``"la_lin"``, ``"tex_cst"``; interpreted by the encoder.
    params
        JSON-serialisable scalars and lists (scale sigma0, selected point count, ...).
    arrays
        Read-only numpy arrays by name.
    """

    kind: str
    params: Mapping[str, Any] = field(default_factory=dict)
    arrays: Mapping[str, NDArray[Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.kind or not self.kind.replace("_", "").isalnum():
            raise ArtifactError(f"appearance kind must be an identifier, got {self.kind!r}")
        try:
            _canonical_json(dict(self.params))
        except (TypeError, ValueError) as exc:
            raise ArtifactError(f"appearance {self.kind}: params are not JSON ({exc})") from None
        frozen = {}
        for key, value in self.arrays.items():
            _check_array_name(key)
            array = np.asarray(value)
            frozen[key] = frozen_array(
                array,
                dtype=array.dtype,
                shape=tuple(array.shape),
                name=f"appearance/{key}",
                finite=False,
            )
        object.__setattr__(self, "params", _frozen_mapping(json.loads(_canonical_json(dict(self.params)))))
        object.__setattr__(self, "arrays", _frozen_mapping(frozen))


def _check_array_name(name: str) -> None:
    if not name or not all(c.isalnum() or c in "_-" for c in name):
        raise ArtifactError(f"array name {name!r} must use letters, digits, '_' or '-'")


@dataclass(frozen=True, slots=True)
class SpeakerModel:
    """A speaker-specific face model (Odisio & Bailly, section 2, eq. 2).

    Geometry: ``X = X0 + M_X @ alpha`` with ``X0`` of shape ``(n_points, 3)`` and ``M_X`` of shape
    ``(n_points, 3, n_params)`` (the paper's ``(3 n, 6)`` matrix, reshaped), in cm, head frame
    (see :mod:`proto.camera`).

    Attributes
    ----------
    speaker_id
        Stable identifier of the speaker.
    intrinsics
        The camera the model was enrolled with.
    point_names
        ``n_points`` unique names.
    point_groups
        Group name -> sorted point indices (``"jaw"``, ``"lips"``, ``"lip_upper"``, ...).
    feature_points
        MPEG-4 feature point label (e.g. ``"8.3"``) -> point index.
    triangles
        ``(n_triangles, 3)`` int32 point indices: the model mesh.
    uv
        ``(n_points, 2)`` texture coordinates in ``[0, 1]``.
    X0
        ``(n_points, 3)`` mean shape, cm.
    M_X
        ``(n_points, 3, n_params)`` articulatory modes, cm per unit parameter.
    parameter_names
        ``n_params`` names (``jaw1``, ``lips1``, ...).
    alpha_training
        ``(n_samples, n_params)`` least-squares parameters of the training postures: the training
        distribution for the prior ``A(alpha)``.
    fapu_cm
        MPEG-4 FAPU distances in cm that the mesh cannot provide (``ES0``, ``ENS0``, ...).
    appearance
        Named appearance model slots.
    metadata
        JSON-serialisable build information (variance explained, corpus hash, ...).
    contract
        The :class:`~proto.contract.SpeakerContract` (required). A format 1 model keeps it in
        its metadata keys (``neutral_alpha``, ``neutral_pose``, ``pose_std``, ``wire``), so its
        contract must be the one those keys give (:meth:`SpeakerContract.from_metadata`); a
        format 2 model keeps it here only, and such metadata keys that say otherwise are refused
        (``replace(v1_model, format_version=2)`` converts).
    format_version
        The artifact format the model serialises to: 2, or 1 for a model loaded from a format 1
        artifact (same bytes, same version id).
    """

    speaker_id: str
    intrinsics: Intrinsics
    point_names: tuple[str, ...]
    point_groups: Mapping[str, tuple[int, ...]]
    feature_points: Mapping[str, int]
    triangles: NDArray[np.int32]
    uv: NDArray[np.float64]
    X0: NDArray[np.float64]
    M_X: NDArray[np.float64]
    parameter_names: tuple[str, ...]
    alpha_training: NDArray[np.float64]
    contract: SpeakerContract
    fapu_cm: Mapping[str, float] = field(default_factory=dict)
    appearance: Mapping[str, AppearanceModel] = field(default_factory=dict)
    metadata: Mapping[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if not self.speaker_id or len(self.speaker_id) > 128:
            raise ArtifactError("speaker_id must be 1 to 128 characters")
        n = len(self.point_names)
        if n == 0 or len(set(self.point_names)) != n:
            raise ArtifactError("point_names must be non-empty and unique")
        k = len(self.parameter_names)
        if k == 0 or len(set(self.parameter_names)) != k:
            raise ArtifactError("parameter_names must be non-empty and unique")
        try:
            object.__setattr__(self, "X0", frozen_array(self.X0, dtype=np.float64, shape=(n, 3), name="X0"))
            object.__setattr__(
                self, "M_X", frozen_array(self.M_X, dtype=np.float64, shape=(n, 3, k), name="M_X")
            )
            object.__setattr__(self, "uv", frozen_array(self.uv, dtype=np.float64, shape=(n, 2), name="uv"))
            object.__setattr__(
                self,
                "triangles",
                frozen_array(self.triangles, dtype=np.int32, shape=(None, 3), name="triangles"),
            )
            object.__setattr__(
                self,
                "alpha_training",
                frozen_array(self.alpha_training, dtype=np.float64, shape=(None, k), name="alpha_training"),
            )
        except ValueError as exc:
            raise ArtifactError(str(exc)) from None
        if self.triangles.size and (self.triangles.min() < 0 or self.triangles.max() >= n):
            raise ArtifactError(f"triangles: indices must be in [0, {n})")
        groups = {}
        for name, indices in self.point_groups.items():
            idx = tuple(sorted(int(i) for i in indices))
            if any(i < 0 or i >= n for i in idx):
                raise ArtifactError(f"point group {name!r}: indices must be in [0, {n})")
            groups[str(name)] = idx
        object.__setattr__(self, "point_groups", _frozen_mapping(groups))
        fps = {}
        for label, index in self.feature_points.items():
            if not 0 <= int(index) < n:
                raise ArtifactError(f"feature point {label}: index {index} out of range")
            fps[str(label)] = int(index)
        object.__setattr__(self, "feature_points", _frozen_mapping(fps))
        fapu = {}
        for key, value in self.fapu_cm.items():
            if not (np.isfinite(value) and value > 0):
                raise ArtifactError(f"fapu_cm {key}: must be a positive number, got {value}")
            fapu[str(key)] = float(value)
        object.__setattr__(self, "fapu_cm", _frozen_mapping(fapu))
        for slot, model in self.appearance.items():
            _check_array_name(slot)
            if not isinstance(model, AppearanceModel):
                raise ArtifactError(f"appearance {slot!r}: expected an AppearanceModel")
        object.__setattr__(self, "appearance", _frozen_mapping(self.appearance))
        try:
            metadata = json.loads(_canonical_json(dict(self.metadata)))
        except (TypeError, ValueError) as exc:
            raise ArtifactError(f"metadata is not JSON-serialisable ({exc})") from None
        if self.format_version not in _SUPPORTED_VERSIONS:
            raise ArtifactError(f"format_version must be one of {list(_SUPPORTED_VERSIONS)}")
        self._check_contract(metadata)
        if self.format_version == 2:
            metadata = {key: value for key, value in metadata.items() if key not in CONTRACT_METADATA_KEYS}
        object.__setattr__(self, "metadata", _frozen_mapping(metadata))

    def _check_contract(self, metadata: Mapping[str, Any]) -> None:
        contract = self.contract
        if not isinstance(contract, SpeakerContract):
            raise ArtifactError("contract: expected a SpeakerContract")
        if contract.neutral_alpha.size != self.n_params:
            raise ArtifactError(
                f"contract: neutral_alpha has {contract.neutral_alpha.size} values, expected {self.n_params}"
            )
        legacy = [key for key in CONTRACT_METADATA_KEYS if key in metadata]
        if not legacy and self.format_version != 1:
            return
        try:
            derived = SpeakerContract.from_metadata(metadata, X0=self.X0, M_X=self.M_X)
        except ValueError as exc:
            raise ArtifactError(f"metadata: {exc}") from None
        if contract.to_json() == derived.to_json():
            return
        if self.format_version == 1:
            raise ArtifactError(
                "contract: a format 1 model keeps its contract in its metadata, and the metadata "
                f"(keys {legacy}) gives another one"
            )
        raise ArtifactError(
            f"metadata keys {legacy} say otherwise than the contract: a format 2 model keeps its "
            "contract in 'contract' only"
        )

    @property
    def n_points(self) -> int:
        """Number of model points."""
        return len(self.point_names)

    @property
    def n_params(self) -> int:
        """Number of articulatory parameters."""
        return len(self.parameter_names)

    @property
    def version_id(self) -> str:
        """sha256 hex digest of the canonical serialisation (the model version id)."""
        manifest, arrays = _canonical_parts(self)
        return _content_hash(manifest, arrays)


def _canonical_parts(model: SpeakerModel) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
    arrays: dict[str, NDArray[Any]] = {
        "X0": model.X0,
        "M_X": model.M_X,
        "uv": model.uv,
        "triangles": model.triangles,
        "alpha_training": model.alpha_training,
    }
    appearance: dict[str, Any] = {}
    for slot in sorted(model.appearance):
        app = model.appearance[slot]
        appearance[slot] = {
            "kind": app.kind,
            "params": dict(app.params),
            "arrays": sorted(app.arrays),
        }
        for key, value in app.arrays.items():
            arrays[f"appearance.{slot}.{key}"] = value
    groups_of: list[list[str]] = [[] for _ in model.point_names]
    for group in sorted(model.point_groups):
        for i in model.point_groups[group]:
            groups_of[i].append(group)
    fp_of = {i: label for label, i in model.feature_points.items()}
    manifest = {
        "format": FORMAT_NAME,
        "format_version": model.format_version,
        "speaker_id": model.speaker_id,
        "units": "cm",
        "camera": model.intrinsics.to_dict(),
        "points": [
            {"name": name, "groups": groups_of[i], "feature_point": fp_of.get(i)}
            for i, name in enumerate(model.point_names)
        ],
        "parameters": list(model.parameter_names),
        "fapu_cm": dict(model.fapu_cm),
        "appearance": appearance,
        "metadata": dict(model.metadata),
        "arrays": {
            name: {"dtype": _dtype_str(a), "shape": list(a.shape)} for name, a in sorted(arrays.items())
        },
    }
    if model.format_version >= 2:
        manifest["contract"] = model.contract.to_json()
    return manifest, arrays


def _dtype_str(array: NDArray[Any]) -> str:
    return array.dtype.newbyteorder("<").str if array.dtype.byteorder != "|" else array.dtype.str


def _content_hash(manifest: Mapping[str, Any], arrays: Mapping[str, NDArray[Any]]) -> str:
    digest = hashlib.sha256()
    digest.update(_canonical_json({k: v for k, v in manifest.items() if k != "model_version"}))
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        le = a.astype(a.dtype.newbyteorder("<"), copy=False)
        digest.update(_canonical_json([name, _dtype_str(a), list(a.shape)]))
        digest.update(le.tobytes())
    return digest.hexdigest()


def artifact_to_bytes(model: SpeakerModel) -> bytes:
    """Serialise ``model`` to the artifact file format (deterministic bytes)."""
    manifest, arrays = _canonical_parts(model)
    manifest["model_version"] = _content_hash(manifest, arrays)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        info = zipfile.ZipInfo("manifest.json", date_time=_ZIP_DATE)
        info.compress_type = zipfile.ZIP_DEFLATED
        archive.writestr(info, json.dumps(manifest, sort_keys=True, indent=1).encode())
        for name in sorted(arrays):
            a = arrays[name]
            npy = io.BytesIO()
            np.lib.format.write_array(
                npy, a.astype(a.dtype.newbyteorder("<"), copy=False), allow_pickle=False
            )
            info = zipfile.ZipInfo(f"arrays/{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            archive.writestr(info, npy.getvalue())
    return buffer.getvalue()


def _read_member(archive: zipfile.ZipFile, name: str, budget: list[int]) -> bytes:
    try:
        info = archive.getinfo(name)
    except KeyError:
        raise ArtifactError(f"artifact: missing member {name}") from None
    if info.file_size > budget[0]:
        raise ArtifactError(f"artifact: member {name} is too large ({info.file_size} bytes)")
    try:
        with archive.open(info) as handle:
            data = handle.read(budget[0] + 1)
    except (
        zipfile.BadZipFile,
        zlib.error,
        EOFError,
        OSError,
        NotImplementedError,
        RuntimeError,
        ValueError,
    ) as exc:
        raise ArtifactError(f"artifact: member {name} is corrupt ({exc})") from None
    if len(data) > budget[0]:
        raise ArtifactError(f"artifact: member {name} is larger than declared")
    budget[0] -= len(data)
    return data


def artifact_from_bytes(data: bytes, *, max_bytes: int = MAX_ARTIFACT_BYTES) -> SpeakerModel:
    """Parse and verify an artifact.

    Raises
    ------
    ArtifactError
        Not a zip, an unknown format or version, a missing or malformed member, an array of the
        wrong dtype or shape, or a content hash that does not match the manifest.
    """
    if len(data) > max_bytes:
        raise ArtifactError(f"artifact: {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, NotImplementedError, RuntimeError):
        raise ArtifactError("artifact: not a zip file") from None
    budget = [max_bytes]
    with archive:
        try:
            manifest = json.loads(_read_member(archive, "manifest.json", budget))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ArtifactError(f"artifact: manifest.json is not valid JSON ({exc})") from None
        if not isinstance(manifest, dict):
            raise ArtifactError("artifact: manifest.json must be an object")
        if manifest.get("format") != FORMAT_NAME:
            raise ArtifactError(f"artifact: format is {manifest.get('format')!r}, expected {FORMAT_NAME!r}")
        version = manifest.get("format_version")
        if version not in _SUPPORTED_VERSIONS:
            raise ArtifactError(
                f"artifact: unsupported format_version {version!r} "
                f"(this build reads {list(_SUPPORTED_VERSIONS)})"
            )
        return _parse(archive, manifest, budget, version)


def _parse(
    archive: zipfile.ZipFile, manifest: dict[str, Any], budget: list[int], version: int
) -> SpeakerModel:
    try:
        table = manifest["arrays"]
        if not isinstance(table, dict):
            raise ArtifactError("artifact: manifest 'arrays' must be an object")
        arrays: dict[str, NDArray[Any]] = {}
        for name, spec in table.items():
            if not isinstance(name, str) or not all(c.isalnum() or c in "_-." for c in name):
                raise ArtifactError(f"artifact: bad array name {name!r}")
            raw = _read_member(archive, f"arrays/{name}.npy", budget)
            try:
                array = parse_npy(raw, allowed_dtypes=_ALLOWED_DTYPES)
            except NpyError as exc:
                raise ArtifactError(f"artifact: array {name} is not a valid .npy ({exc})") from None
            if (
                not isinstance(spec, dict)
                or spec.get("dtype") != array.dtype.str
                or spec.get("shape") != list(array.shape)
            ):
                raise ArtifactError(f"artifact: array {name} does not match its manifest entry")
            arrays[name] = array
        if manifest.get("units") != "cm":
            raise ArtifactError(f"artifact: units must be 'cm', got {manifest.get('units')!r}")
        expected = manifest.get("model_version")
        actual = _content_hash(manifest, arrays)
        if expected != actual:
            raise ArtifactError(
                f"artifact: content hash mismatch (manifest says {expected!r}, content is {actual})"
            )
        points = manifest["points"]
        if not isinstance(points, list):
            raise ArtifactError("artifact: manifest 'points' must be a list")
        groups: dict[str, list[int]] = {}
        feature_points: dict[str, int] = {}
        for i, point in enumerate(points):
            for group in point["groups"]:
                groups.setdefault(str(group), []).append(i)
            if point.get("feature_point") is not None:
                feature_points[str(point["feature_point"])] = i
        appearance = {}
        for slot, spec in manifest["appearance"].items():
            appearance[slot] = AppearanceModel(
                kind=spec["kind"],
                params=spec["params"],
                arrays={key: arrays[f"appearance.{slot}.{key}"] for key in spec["arrays"]},
            )
        return SpeakerModel(
            speaker_id=str(manifest["speaker_id"]),
            intrinsics=Intrinsics.from_dict(manifest["camera"]),
            point_names=tuple(str(p["name"]) for p in points),
            point_groups={k: tuple(v) for k, v in groups.items()},
            feature_points=feature_points,
            triangles=arrays["triangles"],
            uv=arrays["uv"],
            X0=arrays["X0"],
            M_X=arrays["M_X"],
            parameter_names=tuple(str(p) for p in manifest["parameters"]),
            alpha_training=arrays["alpha_training"],
            fapu_cm=manifest["fapu_cm"],
            appearance=appearance,
            metadata=manifest["metadata"],
            contract=_parse_contract(manifest) if version >= 2 else _metadata_contract(manifest, arrays),
            format_version=version,
        )
    except ArtifactError:
        raise
    except KeyError as exc:
        raise ArtifactError(f"artifact: missing field or array {exc.args[0]!r}") from None
    except (TypeError, ValueError, AttributeError) as exc:
        raise ArtifactError(f"artifact: malformed manifest ({exc})") from None


def _metadata_contract(manifest: Mapping[str, Any], arrays: Mapping[str, NDArray[Any]]) -> SpeakerContract:
    """A format 1 artifact's contract, from its metadata (defaults for what early builds lacked)."""
    metadata = manifest["metadata"]
    if not isinstance(metadata, Mapping):
        raise ArtifactError("artifact: manifest 'metadata' must be an object")
    try:
        return SpeakerContract.from_metadata(metadata, X0=arrays["X0"], M_X=arrays["M_X"])
    except ValueError as exc:
        raise ArtifactError(f"metadata: {exc}") from None


def _parse_contract(manifest: Mapping[str, Any]) -> SpeakerContract:
    if "contract" not in manifest:
        raise ArtifactError("artifact: format 2 needs a 'contract'")
    try:
        return SpeakerContract.from_json(manifest["contract"])
    except ValueError as exc:
        raise ArtifactError(f"artifact: {exc}") from None
