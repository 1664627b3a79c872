"""Checks that an enrolment corpus's images, points and labels belong together, before a model
is built from it (the enrolment quality gate, :mod:`encoder.modelling.speaker`).

A corpus can be self-consistent and still wrong: la_lin trained on images that are all shifted
from their points, on another speaker's images, or on blurred images tracks its own enrolment
images well and real frames badly. These checks look at what the images and points must share
whatever the face looks like (skin, lip colour, lighting):

``alignment``
    The mouth opening. In every viseme whose lips are apart, the inner lip contour (group
    ``lip_inner``, else the MPEG-4 feature points ``2.*``) projected with the viseme's points and
    pose bounds the mouth cavity, which is darker or brighter than the lips in any face (shadow,
    teeth): the luminance changes across it. The change across the contour (the luminance
    derivative along the contour's normal, its magnitude) is averaged along the contour for image
    shifts of up to :data:`SEARCH_PX` pixels; the best shift, and the centre of the best shifts
    (along each axis, the band within :data:`ALIGNMENT_BAND` of the best), estimate the offset
    between images and points (about 0 for a right corpus; the farther is reported),
    ``misaligned_images`` the fraction of open visemes whose
    own best shift is more than 6 px (images of another speaker or paired with other points: each
    viseme then fits elsewhere; a focal length 10 % off moves the projected mouth corners by
    about 7 px, which does the same). The lips meet at the corners, and the opening may taper to
    nothing before them: the contour is tried with its corners and cut across them (the chord
    between each corner's neighbours); a right corpus fits both at its points, and the worse
    figures of the two are reported.
``sharpness``
    Luminance detail between 1 and 2 px over detail between 2 and 4 px around the mouth: blur
    removes the first before the second. On a blurred corpus la_lin learns descriptors that
    sharp camera frames never show.
``labels``
    Where the labels follow a known naming (``neutral``; bilabials ``apa``, ``ama``, ``aba`` or a
    class made of bilabial letters such as ``pbm``; the open vowel ``a``; spread ``i`` and
    rounded ``u``, ``o``, ``y``), the lips of the points must agree: ``neutral`` and the bilabials
    among the most closed visemes, ``a`` among the most open, ``i`` among the widest, the rounded
    vowels among the narrowest. A corpus whose labels were shuffled against their points fails
    most of these.

Lip aperture here is the signed head-frame gap (:func:`encoder.metrics.lip_measures`).
Pure computation over decoded images and the corpus's arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.metrics import lip_aperture, lip_measures
from proto.camera import Intrinsics, camera_from_head, project_points

__all__ = ["CorpusChecks", "check_corpus", "mouth_slit_indices"]

F64 = NDArray[np.float64]

#: Largest image-to-points offset searched, px, and the search step.
SEARCH_PX = 28
SEARCH_STEP_PX = 2
#: An image whose own best offset is farther than this from 0 counts as misaligned, px.
MISALIGNED_PX = 6.0
#: ... when the best fit within MISALIGNED_PX is below this fraction of its best fit anywhere.
MISALIGNED_RATIO = 0.95
#: Visemes whose lip aperture (cm) is at least this show the mouth cavity and are checked.
MOUTH_OPEN_CM = 0.25
#: A second estimate of the offset, along each axis the centre of the band of shifts whose mean
#: fit is within this of the best (per-image fits are normalised to 1 at their best): an open
#: mouth's fit is flat or two-peaked along x (its width is seen only at the corners, and a cavity
#: drawn a few pixels past the inner contour's corners fits at both), where the best shift alone
#: can sit at either peak. Set on the development speakers (bench-gate's cases): with 0.02 a right
#: corpus's band centre is at most 4.7 px from 0, one shifted 8 px in x at least 6.7 px (the best
#: shift alone: 6.0 and 6.0).
ALIGNMENT_BAND = 0.02
#: The luminance derivative is taken at this scale, px.
EDGE_SIGMA_PX = 1.0
BILABIALS = frozenset("pbm")
ROUNDED_VOWELS = frozenset({"u", "o", "y"})
SPREAD_VOWELS = frozenset({"i"})


@dataclass(frozen=True, slots=True)
class CorpusChecks:
    """What :func:`check_corpus` measured; ``None`` where a check does not apply.

    Attributes
    ----------
    alignment_offset_px
        ``(dx, dy)``: the image shift that puts the projected mouth opening on the strongest
        luminance change, over the open visemes (the farther of the best shift and the centre of
        the best shifts, px).
    alignment_contrast
        Edge strength at the given positions in standard deviations above the median over shifts.
    sharpness
        Detail between 1 and 2 px over detail between 2 and 4 px, median over the images.
    label_violations, labels_checked
        How many of the checkable labels disagree with their points' lips.
    label_examples
        A few of the disagreeing labels with their lips (cm), for the message.
    misaligned_images
        Fraction of the open visemes whose own best shift is more than :data:`MISALIGNED_PX`:
        about 0 for a right corpus, large when the images show another face or other postures.
    open_visemes
        How many visemes showed an open mouth and were used for the alignment figures.
    """

    alignment_offset_px: tuple[float, float] | None
    alignment_contrast: float | None
    sharpness: float | None
    label_violations: int
    labels_checked: int
    label_examples: tuple[str, ...]
    misaligned_images: float | None = None
    open_visemes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The figures as JSON values (as the quality report shows them)."""

        def r(x: float | None) -> float | None:
            return None if x is None else round(float(x), 6)

        return {
            "alignment_offset_px": None
            if self.alignment_offset_px is None
            else list(self.alignment_offset_px),
            "alignment_contrast": r(self.alignment_contrast),
            "sharpness": r(self.sharpness),
            "label_disagreements": self.label_violations,
            "labels_checked": self.labels_checked,
            "misaligned_images": r(self.misaligned_images),
            "open_visemes": self.open_visemes,
        }


def mouth_slit_indices(
    point_groups: Mapping[str, Sequence[int]], feature_points: Mapping[str, int]
) -> list[int]:
    """The inner lip contour's point indices: the ``lip_inner`` group, else feature points 2.2-2.9."""
    if point_groups.get("lip_inner"):
        return sorted(int(i) for i in point_groups["lip_inner"])
    inner = {f"2.{k}" for k in range(2, 10)}
    return sorted(int(i) for label, i in feature_points.items() if label in inner)


def _closed_polygon(uv: F64, *, cut_corners: bool) -> F64:
    """The contour's points in order around their centre (an open mouth is star-shaped about it),
    with ``cut_corners`` without the two corners (the leftmost and rightmost points): where the
    opening tapers to nothing before them, the image shows its edge along the chord between each
    corner's neighbours."""
    centre = uv.mean(axis=0)
    keep = np.arange(len(uv))
    if cut_corners:
        keep = np.setdiff1d(keep, [int(np.argmin(uv[:, 0])), int(np.argmax(uv[:, 0]))])
    inner = uv[keep]
    order = np.argsort(np.arctan2(inner[:, 1] - centre[1], inner[:, 0] - centre[0]))
    ordered: F64 = inner[order]
    return ordered


def _contour_samples(polygon: F64, step_px: float = 1.0) -> tuple[F64, F64]:
    """Points every ``step_px`` along the closed ``polygon`` and the unit normal of their side."""
    points, normals = [], []
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        d = b - a
        length = float(np.hypot(d[0], d[1]))
        if length < 1e-6:
            continue
        n = max(int(length / step_px), 1)
        t = (np.arange(n) + 0.5) / n
        points.append(a + t[:, None] * d)
        normals.append(np.repeat([[-d[1] / length, d[0] / length]], n, axis=0))
    return np.concatenate(points), np.concatenate(normals)


def _luminance_gradient(image: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    y = cv2.cvtColor(np.asarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    smooth = cv2.GaussianBlur(y, (0, 0), EDGE_SIGMA_PX)
    gx = np.asarray(cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3), dtype=np.float32) / np.float32(8.0)
    gy = np.asarray(cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3), dtype=np.float32) / np.float32(8.0)
    return gx, gy


def _edge_strength(
    gradient: tuple[NDArray[np.float32], NDArray[np.float32]], points: F64, normals: F64, offsets: F64
) -> F64:
    """Mean magnitude of the luminance derivative across the contour, for each of the
    ``offsets`` ``(S, n_samples, 2)`` added to the sample ``points`` ``(n_samples, 2)``."""
    at = (points[None] + offsets).astype(np.float32)
    gx = cv2.remap(gradient[0], at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    gy = cv2.remap(gradient[1], at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    across = np.abs(gx * normals[None, :, 0] + gy * normals[None, :, 1])
    out: F64 = across.mean(axis=1).astype(np.float64)
    return out


def _band_centre(profile: F64, shifts: F64) -> float:
    """The centre of the run of ``shifts`` around the best one where ``profile`` is within
    :data:`ALIGNMENT_BAND` of its best, its ends interpolated between grid steps."""
    best = int(np.argmax(profile))
    level = float(profile[best]) - ALIGNMENT_BAND

    def end(direction: int) -> float:
        i = best
        while 0 <= i + direction < len(profile) and profile[i + direction] >= level:
            i += direction
        j = i + direction
        if not 0 <= j < len(profile):
            return float(shifts[i])
        # Where the profile crosses the level between shifts[i] (above) and shifts[j] (below).
        t = (float(profile[i]) - level) / max(float(profile[i] - profile[j]), 1e-12)
        return float(shifts[i] + t * (shifts[j] - shifts[i]))

    return 0.5 * (end(-1) + end(1))


def _band_ratio(image: NDArray[np.uint8], uv: F64) -> float:
    """Luminance detail between 1 and 2 px over detail between 2 and 4 px, in the box around the
    mouth (blur removes the first before the second)."""
    y = cv2.cvtColor(np.asarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    h, w = y.shape
    x0, y0 = np.clip(uv.min(axis=0) - 30, 0, [w - 1, h - 1]).astype(int)
    x1, y1 = np.clip(uv.max(axis=0) + 30, 0, [w - 1, h - 1]).astype(int)
    box = y[y0 : y1 + 1, x0 : x1 + 1]
    if box.shape[0] < 16 or box.shape[1] < 16:
        return float("nan")
    b1, b2, b4 = (cv2.GaussianBlur(box, (0, 0), s) for s in (1.0, 2.0, 4.0))
    return float(np.std(b1 - b2) / max(float(np.std(b2 - b4)), 1e-9))


def _label_kind(label: str) -> str | None:
    """``closed``, ``open``, ``spread``, ``rounded`` or ``None`` (not checkable)."""
    if label == "neutral":
        return "closed"
    if len(label) == 3 and label[0] == label[2] and label[1] in BILABIALS and label[0] not in BILABIALS:
        return "closed"  # VCV items: apa, ama, ...
    if label and set(label) <= BILABIALS:
        return "closed"  # a bilabial class: pbm, p, m
    if label == "a":
        return "open"
    if label in SPREAD_VOWELS:
        return "spread"
    if label in ROUNDED_VOWELS:
        return "rounded"
    return None


def _label_checks(
    labels: Sequence[str], points: F64, feature_points: Mapping[str, int]
) -> tuple[int, int, tuple[str, ...]]:
    if len(labels) < 12 or not {"2.2", "2.3", "8.3", "8.4"} <= set(feature_points):
        return 0, 0, ()
    lips = np.array([lip_measures(p, feature_points=feature_points) for p in points], dtype=np.float64)

    def rank(values: F64) -> F64:
        ranked: F64 = np.argsort(np.argsort(values)) / max(len(values) - 1, 1)
        return ranked

    width_rank, aperture_rank = rank(lips[:, 0]), rank(lips[:, 1])  # 0 = narrowest / most closed
    violations, checked = 0, 0
    examples: list[str] = []
    for i, label in enumerate(labels):
        kind = _label_kind(label)
        if kind is None:
            continue
        checked += 1
        wrong = {
            "closed": aperture_rank[i] > 0.4,
            "open": aperture_rank[i] < 0.6,
            "spread": width_rank[i] < 0.6,
            "rounded": width_rank[i] > 0.4,
        }[kind]
        if wrong:
            violations += 1
            if len(examples) < 3:
                measure = "lip width" if kind in ("spread", "rounded") else "lip aperture"
                value = lips[i, 0] if kind in ("spread", "rounded") else lips[i, 1]
                examples.append(f"'{label}' ({measure} {value:.2f} cm)")
    return violations, checked, tuple(examples)


def check_corpus(
    *,
    images: Sequence[ArrayLike],
    points: ArrayLike,
    poses: ArrayLike,
    labels: Sequence[str],
    intrinsics: Intrinsics,
    point_groups: Mapping[str, Sequence[int]],
    feature_points: Mapping[str, int],
    max_images: int = 16,
) -> CorpusChecks:
    """Run the checks of the module docstring on the visemes (``images`` decoded RGB uint8,
    ``points`` ``(V, P, 3)`` head frame cm, ``poses`` ``(V, 6)``): the alignment on at most
    ``max_images`` open visemes, evenly spread, the sharpness on as many of all visemes."""
    pts = np.asarray(points, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    slit = mouth_slit_indices(point_groups, feature_points)
    violations, checked, examples = _label_checks(labels, pts, feature_points)
    lips = sorted(set(point_groups.get("lips", ())) | set(slit))

    def projected(i: int, indices: Sequence[int]) -> F64:
        cam = camera_from_head(pts[i, list(indices)], translation=pose[i, :3], rotation=pose[i, 3:])
        return project_points(cam, intrinsics)

    spread = np.unique(np.linspace(0, len(images) - 1, min(max_images, len(images))).round().astype(int))
    detail = (
        [_band_ratio(np.asarray(images[i], dtype=np.uint8), projected(i, lips)) for i in spread]
        if lips
        else []
    )
    sharpness = float(np.nanmedian(detail)) if detail and np.isfinite(detail).any() else None
    if len(slit) < 4 or not {"2.2", "2.3"} <= set(feature_points):
        return CorpusChecks(None, None, sharpness, violations, checked, examples)
    open_visemes = np.flatnonzero(lip_aperture(pts, feature_points=feature_points) >= MOUTH_OPEN_CM)
    if len(open_visemes) < 3:
        return CorpusChecks(
            None, None, sharpness, violations, checked, examples, open_visemes=len(open_visemes)
        )
    chosen = open_visemes[
        np.unique(
            np.linspace(0, len(open_visemes) - 1, min(max_images, len(open_visemes))).round().astype(int)
        )
    ]
    offset, contrast, misaligned = _alignment(images, chosen, lambda i: projected(i, slit))
    return CorpusChecks(
        alignment_offset_px=(round(float(offset[0]), 1), round(float(offset[1]), 1)),
        alignment_contrast=contrast,
        sharpness=sharpness,
        label_violations=violations,
        labels_checked=checked,
        label_examples=examples,
        misaligned_images=misaligned,
        open_visemes=len(open_visemes),
    )


def _alignment(
    images: Sequence[ArrayLike], chosen: NDArray[np.intp], contour: Callable[[int], F64]
) -> tuple[F64, float, float]:
    """The alignment figures over the ``chosen`` open visemes (``contour(i)``: viseme ``i``'s
    projected inner lip contour): the reported offset ``(dx, dy)``, the contrast at no shift and
    the misaligned fraction (module docstring)."""
    shifts = np.arange(-SEARCH_PX, SEARCH_PX + 1, SEARCH_STEP_PX, dtype=np.float64)
    grid = np.stack(np.meshgrid(shifts, shifts), axis=-1).reshape(-1, 2)  # (S, 2) as (dx, dy)
    # Raw edge strength per image and shift, for the contour with its corners and without.
    raw = np.zeros((2, len(chosen), len(grid)))
    for n, i in enumerate(chosen):
        uv = contour(int(i))
        gradient = _luminance_gradient(np.asarray(images[i], dtype=np.uint8))
        for variant, cut in enumerate((False, True)):
            samples, normals = _contour_samples(_closed_polygon(uv, cut_corners=cut))
            offsets = np.broadcast_to(grid[:, None, :], (len(grid), len(samples), 2))
            raw[variant, n] = _edge_strength(gradient, samples, normals, offsets)
    zero = int(np.flatnonzero((grid == 0).all(axis=1))[0])
    near = np.hypot(grid[:, 0], grid[:, 1]) <= MISALIGNED_PX
    # Per contour (with corners, without): per image normalised to 1 at its own best shift.
    per_image = raw / np.maximum(raw.max(axis=2, keepdims=True), 1e-9)
    mean = per_image.mean(axis=1)  # (2, S)
    # Per contour two estimates: the best shift, and the centre of the best shifts (along x the
    # best fit over y for each x shift, along y likewise).
    surface = mean.reshape(2, len(shifts), len(shifts))  # (contour, dy, dx)
    centres = [
        [_band_centre(surface[c].max(axis=0), shifts), _band_centre(surface[c].max(axis=1), shifts)]
        for c in range(2)
    ]
    offsets = np.concatenate([grid[np.argmax(mean, axis=1)], np.array(centres)])  # (4, 2) as (dx, dy)
    # An image is misaligned when its contour fits clearly better (per_image is 1 at its best)
    # farther than MISALIGNED_PX than anywhere within it: a flat optimum (the mouth's width is
    # seen only at its corners) does not count.
    misaligned = np.mean(per_image[:, :, near].max(axis=2) < MISALIGNED_RATIO, axis=1)  # (2,)
    contrast = (mean[:, zero] - np.median(mean, axis=1)) / np.maximum(np.std(mean, axis=1), 1e-9)
    # Whether the opening reaches the corners is not known, and a right corpus fits both
    # contours at its points by both estimates: the worse figures are reported.
    farther = int(np.argmax(np.hypot(offsets[:, 0], offsets[:, 1])))
    return offsets[farther], float(contrast.min()), float(misaligned.max())
