"""The mouth interior's colours, measured on the enrolment visemes that show it (issue 24).

On every viseme whose true lip aperture is at least :data:`MIN_APERTURE_CM`, the pixels inside
the inner-lip ring (projected at the true points, eroded by 2 px so that no lip pixel is taken)
are collected. The teeth are the median of the bright, unsaturated pixels among them (luma above
its 85th percentile, chroma below 60), when at least 2 % of the pixels are such; the cavity, the
median of the others; the back of the cavity is the cavity at 90 % (what a camera sees of the
mouth is mostly its back); the tongue stays
the default (a frontal camera hardly sees it). Too few pixels (below 200): the defaults of
:data:`proto.mouth.DEFAULT_MOUTH_RGB`, ``source`` "default".

A corpus with a mouth interior section (``docs/enrolment-corpus.md``) also gives the interior's
shape (:func:`measure_interior_section`): its vertices are split by colour into teeth (bright,
unsaturated: luma at least 140, chroma below 60), the cavity (luma below 60) and the rest
(tongue, gums, inner lips); the teeth's front depth behind the lips, their edges against the
inner lips at rest, and the cavity's depth, measured against the corpus's neutral viseme. The
tongue's colour is the rest's median (the visemes do not show it); teeth and cavity keep the
visemes' colours when the visemes measured them (what the camera sees, lit), else the
section's.

Where the teeth's edges lie is measured on the open visemes themselves when they show teeth
(:func:`measure_teeth_edges`): what the camera sees of them, which a corpus's section at rest
cannot say (the lips cover the teeth at rest). Pure: numpy and OpenCV arrays.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.metrics import lip_measures
from proto.camera import Intrinsics, camera_from_head, project_points
from proto.mouth import DEFAULT_MOUTH_RGB, inner_lip_halves, inner_lip_ring, middle_height

__all__ = ["MIN_APERTURE_CM", "measure_interior_section", "measure_mouth_colours", "measure_teeth_edges"]

MIN_APERTURE_CM = 0.4
MIN_PIXELS = 200


def measure_mouth_colours(
    images: Sequence[ArrayLike],
    *,
    points: ArrayLike,
    poses: ArrayLike,
    intrinsics: Intrinsics,
    X0: ArrayLike,
    point_groups: Mapping[str, Sequence[int]],
    feature_points: Mapping[str, int],
) -> dict[str, Any]:
    """``metadata["mouth_interior"]`` of a model (:mod:`proto.mouth`) from its visemes: RGB
    ``images``, true head-frame ``points`` ``(n, n_points, 3)`` and ``poses`` ``(n, 6)``."""
    ring = inner_lip_ring(X0, point_groups)
    pts, pose = np.asarray(points, dtype=np.float64), np.asarray(poses, dtype=np.float64)
    pixels, used = [], 0
    for i, image in enumerate(images):
        if ring.size < 3 or lip_measures(pts[i], feature_points=feature_points)[1] < MIN_APERTURE_CM:
            continue
        img = np.asarray(image)
        _, inside = _open_mouth(pts[i][ring], pose[i], intrinsics, img.shape[:2], erode_px=2)
        if inside.any():
            pixels.append(img[inside].reshape(-1, 3).astype(np.float64))
            used += 1
    colours: dict[str, Any] = {k: list(v) for k, v in DEFAULT_MOUTH_RGB.items()}
    if not pixels or sum(len(p) for p in pixels) < MIN_PIXELS:
        return {"source": "default", "visemes": used, **colours}
    rgb = np.vstack(pixels)
    luma, chroma = _luma_chroma(rgb)
    bright = (luma >= np.percentile(luma, 85)) & (chroma < 60)
    cavity = np.median(rgb[~bright], axis=0)
    colours["cavity"] = [int(round(c)) for c in cavity]
    colours["deep"] = [int(round(0.9 * c)) for c in cavity]
    if bright.mean() >= 0.02:
        colours["teeth"] = [int(round(c)) for c in np.median(rgb[bright], axis=0)]
    return {"source": "corpus", "visemes": used, **colours}


def measure_interior_section(
    *,
    points: ArrayLike,
    colours: ArrayLike,
    neutral_points: ArrayLike,
    point_groups: Mapping[str, Sequence[int]],
) -> tuple[dict[str, float], dict[str, list[int]]]:
    """The interior's geometry (:data:`proto.mouth.DEFAULT_MOUTH_GEOMETRY`'s keys, those the
    section shows) and colours (``teeth``, ``cavity``, ``deep``, ``tongue``: those it has) from
    a corpus's mouth interior: vertices ``(M, 3)`` and RGB ``(M, 3)`` at rest, head frame, cm,
    against the neutral viseme's points ``(n_points, 3)``."""
    p = np.asarray(points, dtype=np.float64)
    rgb = np.asarray(colours, dtype=np.float64)
    x = np.asarray(neutral_points, dtype=np.float64)
    luma, chroma = _luma_chroma(rgb)
    teeth = (luma >= 140) & (chroma < 60)
    cavity = luma < 60
    rest = ~teeth & ~cavity
    colour: dict[str, list[int]] = {}
    for name, chosen in (("teeth", teeth), ("cavity", cavity), ("tongue", rest)):
        if chosen.sum() >= 3:
            colour[name] = [int(round(c)) for c in np.median(rgb[chosen], axis=0)]
    if cavity.sum() >= 3:
        colour["deep"] = [int(round(c)) for c in np.percentile(rgb[cavity], 10, axis=0)]
    geometry: dict[str, float] = {}
    inner = np.array(sorted(int(i) for i in point_groups.get("lip_inner", ())), dtype=np.intp)
    lips = np.array(sorted(int(i) for i in point_groups.get("lips", ())), dtype=np.intp)
    if inner.size == 0 or lips.size == 0:
        return geometry, colour
    centre = x[inner].mean(axis=0)
    upper_lip, lower_lip = inner_lip_halves(x, point_groups)
    if teeth.sum() >= 3:
        geometry["teeth_behind_cm"] = float(p[teeth, 2].min() - x[lips, 2].max())
        upper_teeth = teeth & (p[:, 1] <= centre[1])
        lower_teeth = teeth & (p[:, 1] > centre[1])
        if upper_teeth.sum() >= 3 and upper_lip.size:
            geometry["upper_teeth_edge_cm"] = float(p[upper_teeth, 1].max() - middle_height(x, upper_lip))
        if lower_teeth.sum() >= 3 and lower_lip.size:
            geometry["lower_teeth_edge_cm"] = float(p[lower_teeth, 1].min() - middle_height(x, lower_lip))
    geometry["cavity_depth_cm"] = float(p[:, 2].max() - centre[2])
    return {k: round(v, 4) for k, v in geometry.items()}, colour


def _luma_chroma(rgb: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """BT.601 luma and chroma (max - min of RGB) of colours ``(n, 3)``: how teeth are told apart."""
    luma: NDArray[np.float64] = rgb @ np.array([0.299, 0.587, 0.114])
    chroma: NDArray[np.float64] = rgb.max(axis=1) - rgb.min(axis=1)
    return luma, chroma


def _open_mouth(
    ring_head: NDArray[np.float64],
    pose: NDArray[np.float64],
    intrinsics: Intrinsics,
    shape: tuple[int, ...],
    *,
    erode_px: int,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The inner-lip ring's camera-frame points ``(k, 3)`` and the image pixels inside its
    projected polygon ``shape[:2]``, eroded by ``erode_px`` (no lip pixel taken)."""
    cam = camera_from_head(ring_head, translation=pose[:3], rotation=pose[3:])
    uv = project_points(cam, intrinsics)
    polygon = np.zeros(shape[:2], np.uint8)
    cv2.fillPoly(polygon, [np.rint(uv * 16).astype(np.int32)], 1, shift=4)
    side = 2 * erode_px + 1
    inside: NDArray[np.bool_] = cv2.erode(polygon, np.ones((side, side), np.uint8)) > 0
    return cam, inside


#: The central part of the mouth's width whose columns measure the teeth (fraction).
TEETH_COLUMNS = 0.4


def measure_teeth_edges(
    images: Sequence[ArrayLike],
    *,
    points: ArrayLike,
    poses: ArrayLike,
    intrinsics: Intrinsics,
    X0: ArrayLike,
    point_groups: Mapping[str, Sequence[int]],
    feature_points: Mapping[str, int],
    teeth_rgb: Sequence[int],
    cavity_rgb: Sequence[int],
) -> dict[str, float]:
    """The teeth's edges as the open visemes show them: ``upper_teeth_edge_cm`` and
    ``lower_teeth_edge_cm`` of :data:`proto.mouth.DEFAULT_MOUTH_GEOMETRY` (those measured).

    On each open viseme (true aperture at least :data:`MIN_APERTURE_CM`), in the central
    :data:`TEETH_COLUMNS` of the inner-lip polygon (true points, projected), each column's run of
    teeth-coloured pixels (closer to ``teeth_rgb`` than to ``cavity_rgb``) from the upper lip down
    and from the lower lip up; their medians, turned into cm at the mouth's depth, put the upper
    teeth's edge (rigid with the skull) below the upper inner lip and the lower teeth's (moving
    with the jaw) above the lower one. Each edge is the median over the visemes, relative to the
    mean shape ``X0``'s inner lips at the mouth's middle (:func:`proto.mouth.middle_height`; the
    lower one plus the viseme's mean ``jaw`` displacement), as the decoder places them.
    """
    ring = inner_lip_ring(X0, point_groups)
    x0 = np.asarray(X0, dtype=np.float64)
    jaw = np.array(sorted(int(i) for i in point_groups.get("jaw", ())), dtype=np.intp)
    if ring.size < 3 or jaw.size == 0:
        return {}
    upper, lower = inner_lip_halves(x0, point_groups)
    teeth, cavity = np.asarray(teeth_rgb, dtype=np.float64), np.asarray(cavity_rgb, dtype=np.float64)
    pts, pose = np.asarray(points, dtype=np.float64), np.asarray(poses, dtype=np.float64)
    up_edges, low_edges = [], []
    for i, image in enumerate(images):
        if lip_measures(pts[i], feature_points=feature_points)[1] < MIN_APERTURE_CM:
            continue
        img = np.asarray(image, dtype=np.float64)
        cam, inside = _open_mouth(pts[i][ring], pose[i], intrinsics, img.shape[:2], erode_px=1)
        is_teeth = np.linalg.norm(img - teeth, axis=-1) < np.linalg.norm(img - cavity, axis=-1)
        runs = _teeth_runs(inside, is_teeth)
        if runs is None:
            continue
        cm_per_px = float(cam[:, 2].mean()) / intrinsics.fy
        shift = (pts[i][jaw] - x0[jaw]).mean(axis=0)[1]
        up_edges.append(middle_height(pts[i], upper) + runs[0] * cm_per_px - middle_height(x0, upper))
        low_edges.append(
            middle_height(pts[i], lower) - runs[1] * cm_per_px - middle_height(x0, lower) - shift
        )
    if not up_edges:
        return {}
    return {
        "upper_teeth_edge_cm": round(float(np.median(up_edges)), 4),
        "lower_teeth_edge_cm": round(float(np.median(low_edges)), 4),
    }


def _teeth_runs(mask: NDArray[np.bool_], teeth: NDArray[np.bool_]) -> tuple[float, float] | None:
    """Median lengths (px) of the teeth runs from the top and from the bottom of the mouth's
    central columns; ``None`` when the mouth is under 6 px high there."""
    cols = np.nonzero(mask.any(axis=0))[0]
    if cols.size == 0:
        return None
    middle, half = 0.5 * (cols[0] + cols[-1]), 0.5 * TEETH_COLUMNS * (cols[-1] - cols[0])
    tops, bottoms = [], []
    for c in range(int(np.ceil(middle - half)), int(middle + half) + 1):
        rows = np.nonzero(mask[:, c])[0]
        if rows.size < 6:
            continue
        column = teeth[rows[0] : rows[-1] + 1, c]
        tops.append(_run(column))
        bottoms.append(_run(column[::-1]))
    if not tops:
        return None
    return float(np.median(tops)), float(np.median(bottoms))


def _run(column: NDArray[np.bool_]) -> int:
    """The length of the leading run of True, allowing 1 False pixel first (the lip's edge)."""
    start = 1 if column.size > 1 and not column[0] else 0
    misses = np.nonzero(~column[start:])[0]
    return int(misses[0]) if misses.size else int(column.size - start)
