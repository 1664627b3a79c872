"""Import a speaker folder of the hold-out generator's layout into an enrolment corpus.

The layout (one folder per speaker; ``../shared/outside/README.md`` in the project's workspace):

``mesh.npz``
    ``triangles`` (T, 3), ``uv`` (V, 2), ``neutral`` (V, 3), ``groups`` (V,) codes into ``names``,
    ``K`` (3, 3), ``image_size`` ``[width, height]``, ``lip_index`` ``[corner, corner, upper-lip mid
    edge, lower-lip mid edge]``, ``landmark_names`` / ``landmark_index``.
``enrolment/img_NNN.png``, ``enrolment/visemes.npz`` (``points`` (N, V, 3), ``labels``),
``enrolment/poses.npz`` (``rvec``, ``tvec`` (N, 3))
    The visemes.
``sequence/frame_NNNN.jpg``, ``sequence/truth.npz`` (``points``, ``rvec``, ``tvec``, ``fps``, ...)
    An optional sequence with its ground truth.

Its head frame has y up and z out of the face, ours (``docs/conventions.md``) y down and z into
the head, with the same origin (the neutral mouth centre) and the same x (image right). So
``X_ours = D @ X_theirs`` with ``D = diag(1, -1, -1)``, a rotation by pi about x, and a pose
``X_cam = R @ X_theirs + t`` becomes ``X_cam = (R @ D) @ X_ours + t``: the same camera-frame
points, with a rotation near zero instead of near pi.

What the importer adds from the mesh alone:

- the group names of the corpus format (``lips``, ``lip_upper``, ``lip_lower``, ``jaw``,
  ``throat``, ``rigid``, ``cheeks``; the corners in both lips) and ``lip_inner`` (the two edges
  of the mouth slit). No ``lip_outer``: the generator's lip regions are wider than the
  vermilion its photo shows, so their border is not the outer lip contour;
- the lower-lip edge of the slit, which the generator labels ``nose_midface``: the vertices
  that coincide at rest with an upper-lip vertex and share no edge with it;
- the MPEG-4 feature points of the landmarks (``8.3`` is the corner at +x, the speaker's left);
- optionally (``drop_rows``) another topology: every second grid row dropped and the grid
  re-triangulated, the rows of the mouth slit and their neighbours kept.

Images are copied byte for byte. The texture photo and the mouth interior are not part of the
corpus format and are left out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from encoder.corpus import CorpusError, CorpusPoint, CorpusWriter, EnrolmentCorpus, MouthInteriorSection
from proto.camera import Intrinsics, rotation_matrix, rotation_vector

__all__ = ["FLIP_YZ", "HoldoutMesh", "import_holdout_speaker", "read_holdout_interior", "read_holdout_mesh"]

F64 = NDArray[np.float64]

#: Their head frame to ours: x kept, y and z reversed (a rotation by pi about x).
FLIP_YZ: F64 = np.diag([1.0, -1.0, -1.0])
#: Their group names to ours (docs/enrolment-corpus.md, "Point groups").
GROUPS_OF: Mapping[str, tuple[str, ...]] = {
    "nose_midface": ("rigid", "nose"),
    "cheek": ("cheeks",),
    "upper_lip": ("lips", "lip_upper"),
    "lower_lip": ("lips", "lip_lower"),
    "jaw_chin": ("jaw",),
    "throat": ("throat",),
}
#: Landmark name -> MPEG-4 feature point; the corners are assigned by the sign of x.
FEATURE_POINT_OF: Mapping[str, str] = {
    "upper_lip_mid": "2.2",
    "lower_lip_mid": "2.3",
    "upper_lip_top": "8.1",
    "lower_lip_bottom": "8.2",
    "nose_tip": "9.3",
    "subnasale": "9.15",
    "chin": "2.10",
    "menton": "2.1",
}
#: Their per-frame truth arrays kept as sequence extras, under the corpus format's names.
EXTRAS_OF: Mapping[str, str] = {
    "controls": "controls",
    "lip_width": "lip_width_cm",
    "lip_aperture": "lip_aperture_cm",
}
#: FAPU distances the points cannot give (the mesh has no eyes): adult averages, cm.
DEFAULT_FAPU_CM: Mapping[str, float] = {"ES0": 6.4, "ENS0": 3.1, "IRISD0": 1.15}
#: Neutral positions closer than this are the same place (the two edges of the closed slit).
COINCIDENT_CM = 1e-6


@dataclass(frozen=True, slots=True)
class HoldoutMesh:
    """The mesh of a speaker folder in our conventions, after the importer's fixes.

    Attributes
    ----------
    vertices
        Indices into the folder's vertex order of the vertices kept (all of them unless rows
        were dropped), ``(P,)``.
    triangles
        ``(T, 3)`` indices into ``vertices``.
    uv
        ``(P, 2)`` texture coordinates.
    points
        The corpus points (name, groups, feature point) in the order of ``vertices``.
    intrinsics
        The camera.
    moved_to_lower_lip
        Folder indices of the slit's lower edge that the generator labelled otherwise.
    """

    vertices: NDArray[np.intp]
    triangles: NDArray[np.int32]
    uv: F64
    points: tuple[CorpusPoint, ...]
    intrinsics: Intrinsics
    moved_to_lower_lip: tuple[int, ...]


def _load(path: Path, keys: Sequence[str]) -> dict[str, Any]:
    if not path.is_file():
        raise CorpusError(f"{path}: missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise CorpusError(f"{path}: no array {', '.join(missing)}")
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise CorpusError(f"{path}: not a readable .npz file ({exc})") from exc


def _edges(triangles: NDArray[np.int32]) -> set[tuple[int, int]]:
    pairs = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    pairs.sort(axis=1)
    return {(int(a), int(b)) for a, b in pairs}


def _grid_rows(neutral: F64) -> list[NDArray[np.intp]]:
    """The generator's vertex rows: its vertex order runs along x row by row."""
    breaks = np.flatnonzero(np.diff(neutral[:, 0]) < 0) + 1
    return [np.asarray(r, dtype=np.intp) for r in np.split(np.arange(len(neutral)), breaks)]


def _drop_every_second_row(
    neutral: F64, triangles: NDArray[np.int32], slit_rows: set[int], required: set[int]
) -> tuple[NDArray[np.intp], NDArray[np.int32]]:
    """Keep every second full grid row (and the slit's rows with their neighbours, and the rows
    holding a ``required`` vertex), and triangulate between consecutive kept rows; triangles
    between adjacent kept rows are kept as they are. Returns the kept vertices (folder indices)
    and triangles over folder indices."""
    rows = _grid_rows(neutral)
    width = max(len(r) for r in rows)
    near_slit = set(slit_rows) | {min(slit_rows) - 1, max(slit_rows) + 1}
    near_slit |= {r for r, members in enumerate(rows) if required & set(members.tolist())}
    keep = [i for i in range(len(rows)) if i in near_slit or (i % 2 == 0) or i == len(rows) - 1]
    kept_vertices = set(int(v) for i in keep for v in rows[i])
    out = [t for t in triangles.tolist() if all(int(v) in kept_vertices for v in t)]
    for a, b in zip(keep, keep[1:], strict=False):
        if b == a + 1 or len(rows[a]) != width or len(rows[b]) != width:
            continue  # adjacent rows keep their own triangles
        top, bottom = rows[a], rows[b]
        for c in range(width - 1):
            out.append([int(top[c]), int(bottom[c]), int(top[c + 1])])
            out.append([int(top[c + 1]), int(bottom[c]), int(bottom[c + 1])])
    return np.array(sorted(kept_vertices), dtype=np.intp), np.asarray(out, dtype=np.int32)


def _slit_pairs(neutral: F64, triangles: NDArray[np.int32], group: list[str]) -> dict[int, int]:
    """The mouth slit's lower edge: each vertex (not of the upper lip) that coincides at rest
    with an upper-lip vertex, with no edge between them, mapped to that upper-lip vertex."""
    edges = _edges(triangles)
    upper = np.flatnonzero(np.array(group) == "upper_lip")
    pairs: dict[int, int] = {}
    for i in range(len(neutral)):
        if group[i] == "upper_lip":
            continue
        distance = np.linalg.norm(neutral[upper] - neutral[i], axis=1)
        j = int(upper[int(np.argmin(distance))])
        if distance.min() < COINCIDENT_CM and (min(i, j), max(i, j)) not in edges:
            pairs[i] = j
    return pairs


def _feature_points(mesh: dict[str, Any], neutral: F64, lip: list[int]) -> dict[int, str]:
    """MPEG-4 feature point labels by vertex: the mouth corners (8.3 is the speaker's left, +x
    in both frames), the generator's named landmarks, the lip midpoints 2.2 and 2.3."""
    n = len(neutral)
    feature_of: dict[int, str] = {}
    left, right = sorted((lip[0], lip[1]), key=lambda i: -neutral[i, 0])
    feature_of[left], feature_of[right] = "8.3", "8.4"
    landmark_names = [str(x) for x in mesh.get("landmark_names", [])]
    landmark_index = [int(i) for i in np.asarray(mesh.get("landmark_index", [])).reshape(-1)]
    for name, index in zip(landmark_names, landmark_index, strict=False):
        label = FEATURE_POINT_OF.get(name)
        if label is not None and 0 <= index < n and index not in feature_of:
            feature_of[index] = label
    feature_of.setdefault(lip[2], "2.2")
    feature_of.setdefault(lip[3], "2.3")
    return feature_of


def read_holdout_mesh(folder: str | Path, *, drop_rows: bool = False) -> HoldoutMesh:
    """Read ``folder/mesh.npz`` and derive the corpus points (see the module docstring)."""
    path = Path(folder) / "mesh.npz"
    mesh = _load(path, ("triangles", "uv", "neutral", "groups", "names", "K", "image_size", "lip_index"))
    neutral = np.asarray(mesh["neutral"], dtype=np.float64)
    n = len(neutral)
    triangles = np.asarray(mesh["triangles"], dtype=np.int32)
    if neutral.ndim != 2 or neutral.shape[1] != 3 or triangles.ndim != 2 or triangles.shape[1] != 3:
        raise CorpusError(f"{path}: neutral must be (V, 3) and triangles (T, 3)")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= n):
        raise CorpusError(f"{path}: triangles index vertices outside 0..{n - 1}")
    names = [str(x) for x in mesh["names"]]
    codes = np.asarray(mesh["groups"], dtype=np.int64)
    if codes.shape != (n,) or codes.min() < 0 or codes.max() >= len(names):
        raise CorpusError(f"{path}: groups must be ({n},) codes into names")
    unknown = sorted(set(names) - set(GROUPS_OF))
    if unknown:
        raise CorpusError(f"{path}: unknown vertex groups {unknown}; expected {sorted(GROUPS_OF)}")
    group = [names[c] for c in codes]
    lip = [int(i) for i in np.asarray(mesh["lip_index"]).reshape(-1)]
    if len(lip) != 4 or not all(0 <= i < n for i in lip):
        raise CorpusError(f"{path}: lip_index must hold 4 vertex indices")

    slit_pairs = _slit_pairs(neutral, triangles, group)
    moved = sorted(slit_pairs)
    for i in moved:
        group[i] = "lower_lip"
    lower_edge, upper_edge = set(slit_pairs), set(slit_pairs.values())
    corners = (lip[0], lip[1])

    feature_of = _feature_points(mesh, neutral, lip)

    if drop_rows:
        rows = _grid_rows(neutral)
        slit_rows = {r for r, members in enumerate(rows) if lower_edge & set(members.tolist())}
        slit_rows |= {r for r, members in enumerate(rows) if upper_edge & set(members.tolist())}
        if not slit_rows:
            raise CorpusError(f"{path}: cannot drop rows: no mouth slit found")
        vertices, folder_triangles = _drop_every_second_row(
            neutral, triangles, slit_rows, {*lip, *feature_of}
        )
    else:
        vertices, folder_triangles = np.arange(n, dtype=np.intp), triangles
    position = {int(v): k for k, v in enumerate(vertices)}
    kept_triangles = np.vectorize(position.__getitem__, otypes=[np.int32])(folder_triangles)

    points = []
    for v in vertices.tolist():
        groups = set(GROUPS_OF[group[v]])
        if v in corners:
            groups |= {"lips", "lip_upper", "lip_lower"}
        if v in lower_edge or v in upper_edge or v in corners:
            groups.add("lip_inner")
        points.append(
            CorpusPoint(name=f"v{v:04d}", groups=tuple(sorted(groups)), feature_point=feature_of.get(v))
        )

    k = np.asarray(mesh["K"], dtype=np.float64)
    width, height = (int(x) for x in np.asarray(mesh["image_size"]).reshape(-1)[:2])
    return HoldoutMesh(
        vertices=vertices,
        triangles=kept_triangles,
        uv=np.clip(np.asarray(mesh["uv"], dtype=np.float64)[vertices], 0.0, 1.0),
        points=tuple(points),
        intrinsics=Intrinsics(
            width=width,
            height=height,
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
        ),
        moved_to_lower_lip=tuple(moved),
    )


def to_our_points(points: F64) -> F64:
    """``(..., V, 3)`` head-frame points of the folder in our head frame."""
    out: F64 = np.asarray(points, dtype=np.float64) * np.diag(FLIP_YZ)
    return out


def to_our_pose(rvec: F64, tvec: F64) -> F64:
    """``(N, 6)`` poses ``[t, r]`` in our convention from the folder's ``rvec``, ``tvec`` ``(N, 3)``."""
    r = np.asarray(rvec, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(tvec, dtype=np.float64).reshape(-1, 3)
    ours = [rotation_vector(rotation_matrix(rv) @ FLIP_YZ) for rv in r]
    return np.concatenate([t, np.array(ours).reshape(-1, 3)], axis=1)


def _frames(folder: Path, pattern: str, count: int) -> list[Path]:
    paths = sorted(folder.glob(pattern))
    if len(paths) != count:
        raise CorpusError(f"{folder}: {len(paths)} images {pattern}, expected {count}")
    return paths


#: The folder's interior arrays (``mesh.npz``): the render-only mouth interior at rest.
INTERIOR_KEYS = ("interior_neutral", "interior_triangles", "interior_colors")


def read_holdout_interior(folder: str | Path) -> MouthInteriorSection | None:
    """The folder's mouth interior (``interior_neutral`` in its head frame, ``interior_triangles``,
    ``interior_colors`` RGB in [0, 1]) as a corpus section in our head frame with 8-bit colours;
    ``None`` when ``mesh.npz`` has none."""
    arrays = _load(Path(folder) / "mesh.npz", ())
    if not all(k in arrays for k in INTERIOR_KEYS):
        return None
    points = np.asarray(arrays["interior_neutral"], dtype=np.float64)
    colours = np.asarray(arrays["interior_colors"], dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or colours.shape != points.shape:
        raise CorpusError(f"{folder}/mesh.npz: interior_neutral and interior_colors must be (M, 3) alike")
    return MouthInteriorSection(
        points=to_our_points(points),
        triangles=np.asarray(arrays["interior_triangles"], dtype=np.int32),
        colours=np.clip(np.rint(255.0 * colours), 0, 255).astype(np.uint8),
    )


def import_holdout_speaker(
    folder: str | Path,
    destination: str | Path,
    *,
    speaker_id: str | None = None,
    sequence_name: str = "conversation",
    drop_rows: bool = False,
    fapu_cm: Mapping[str, float] = DEFAULT_FAPU_CM,
) -> EnrolmentCorpus:
    """Write the enrolment corpus of the speaker ``folder`` at ``destination`` (atomically; see
    :class:`~encoder.corpus.CorpusWriter`) and return it validated.

    Parameters
    ----------
    folder
        The speaker folder (``mesh.npz``, ``enrolment/``, optionally ``sequence/``).
    destination
        The corpus folder to create; it must not exist.
    speaker_id
        The corpus's speaker id (default: the folder's name).
    sequence_name
        The name of the imported sequence.
    drop_rows
        Import the coarser topology (every second grid row dropped).
    fapu_cm
        FAPU distances the points cannot give.

    Raises
    ------
    CorpusError
        A file is missing or malformed; the message names it.
    """
    src = Path(folder)
    mesh = read_holdout_mesh(src, drop_rows=drop_rows)
    keep = mesh.vertices
    visemes = _load(src / "enrolment" / "visemes.npz", ("points", "labels"))
    poses = _load(src / "enrolment" / "poses.npz", ("rvec", "tvec"))
    points = np.asarray(visemes["points"], dtype=np.float64)
    labels = [str(x) for x in visemes["labels"]]
    images = _frames(src / "enrolment", "img_*.png", len(labels)) if labels else []
    if points.ndim != 3 or points.shape[0] != len(labels):
        raise CorpusError(f"{src}/enrolment/visemes.npz: points must be ({len(labels)}, V, 3)")
    viseme_poses = to_our_pose(poses["rvec"], poses["tvec"])
    if len(viseme_poses) != len(labels):
        raise CorpusError(f"{src}/enrolment/poses.npz: {len(viseme_poses)} poses for {len(labels)} visemes")
    writer = CorpusWriter(
        destination,
        speaker_id=speaker_id or src.name,
        intrinsics=mesh.intrinsics,
        points=mesh.points,
        triangles=mesh.triangles,
        uv=mesh.uv,
        fapu_cm=dict(fapu_cm),
        generator={
            "name": "hold-out generator, imported by encoder.importers.holdout",
            "source": str(src.resolve()),
            "topology": "every second grid row dropped" if drop_rows else "as generated",
            "lower_lip_edge_relabelled": len(mesh.moved_to_lower_lip),
        },
        mouth_interior=read_holdout_interior(src),
    )
    try:
        ours = to_our_points(points[:, keep])
        for i, label in enumerate(labels):
            writer.add_viseme(label=label, points=ours[i], pose=viseme_poses[i], image=images[i])
        _add_sequence(writer, src, sequence_name, keep)
        return writer.finish()
    except BaseException:
        writer.abort()
        raise


def _add_sequence(writer: CorpusWriter, src: Path, name: str, keep: NDArray[np.intp]) -> None:
    """The speaker folder's sequence (``sequence/truth.npz`` and its frames), when it has one,
    as the corpus sequence ``name`` on the kept vertices ``keep``."""
    truth_path = src / "sequence" / "truth.npz"
    if not truth_path.exists():
        return
    truth = _load(truth_path, ("points", "rvec", "tvec", "fps"))
    seq_points = to_our_points(np.asarray(truth["points"], dtype=np.float64)[:, keep])
    seq_poses = to_our_pose(truth["rvec"], truth["tvec"])
    frames = _frames(src / "sequence", "frame_*.jpg", len(seq_points))
    extras = {
        ours_key: np.asarray(truth[key], dtype=np.float64).reshape(len(seq_points), -1)
        for key, ours_key in EXTRAS_OF.items()
        if key in truth
    }
    fps = float(np.asarray(truth["fps"]).reshape(-1)[0])
    for f, frame in enumerate(frames):
        writer.add_frame(
            name,
            fps=fps,
            points=seq_points[f],
            pose=seq_poses[f],
            image=frame,
            extras={k: v[f] for k, v in extras.items()},
        )
