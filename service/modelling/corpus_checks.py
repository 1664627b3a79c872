"""Checks that an enrolment corpus's images, points and labels belong together, before a model
is built from it (the enrolment quality gate, :mod:`service.modelling.speaker`).

A corpus can be self-consistent and still wrong: la_lin trained on images that are all shifted
from their points, on another speaker's images, or on blurred images tracks its own enrolment
images well and real frames badly. These checks look at what the images and points must share:

``alignment``
    The outer lip contour (group ``lip_outer``, else the MPEG-4 feature points ``8.*``) projected
    with each viseme's points and pose must lie on the vermilion border: the red-green chroma
    ``Cr`` falls from the lips outwards. That fall (the chroma derivative along the direction
    from the contour's centre) is averaged over the contour points and the images for image
    shifts of up to :data:`SEARCH_PX` pixels;
    the best shift is the offset between images and points (about 0 for a right corpus) and
    ``alignment_contrast`` says how much stronger the edge is at the given positions than at a
    typical shift (low when the images show another face).
``sharpness``
    Luminance detail finer than 1 px over detail between 1 and 4 px around the mouth (skin grain,
    pores, sensor noise): blur removes the first long before the second. On a blurred corpus
    la_lin learns descriptors that sharp camera frames never show.
``labels``
    Where the labels follow the corpus documentation's naming (``neutral``, vowels, VCV items such
    as ``apa``), the lip aperture of the points must agree: ``neutral`` and the bilabial items
    (``apa``, ``ama``, ``aba``) among the most closed visemes, the open vowel ``a`` among the most
    open. A corpus whose labels were shuffled against their points fails most of these.

Pure computation over decoded images and the corpus's arrays.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.camera import Intrinsics, camera_from_head, project_points

__all__ = ["CorpusChecks", "check_corpus", "lip_contour_indices"]

F64 = NDArray[np.float64]

#: Largest image-to-points offset searched, px, and the search step.
SEARCH_PX = 28
SEARCH_STEP_PX = 4
BILABIALS = frozenset("pbm")


@dataclass(frozen=True, slots=True)
class CorpusChecks:
    """What :func:`check_corpus` measured; ``None`` where a check does not apply.

    Attributes
    ----------
    alignment_offset_px
        ``(dx, dy)``: the image shift that puts the lip contour on the strongest edge.
    alignment_contrast
        Edge strength at the given positions in standard deviations above the median over shifts.
    sharpness
        Edge strength at 1 px over that at 3 px (scale-normalised), median over the images.
    label_violations, labels_checked
        How many of the checkable labels disagree with their points' lip aperture.
    label_examples
        A few of the disagreeing labels with their aperture (cm), for the message.
    misaligned_images
        Fraction of the checked images whose own best shift is more than 6 px: about 0 for a
        right corpus, large when the images show another face (each viseme then fits elsewhere).
    """

    alignment_offset_px: tuple[float, float] | None
    alignment_contrast: float | None
    sharpness: float | None
    label_violations: int
    labels_checked: int
    label_examples: tuple[str, ...]
    misaligned_images: float | None = None


def lip_contour_indices(
    point_groups: Mapping[str, Sequence[int]], feature_points: Mapping[str, int]
) -> list[int]:
    """The outer lip contour's point indices: the ``lip_outer`` group, else feature points 8.*."""
    if point_groups.get("lip_outer"):
        return sorted(int(i) for i in point_groups["lip_outer"])
    return sorted(int(i) for label, i in feature_points.items() if label.startswith("8."))


def _chroma_gradient(image: NDArray[np.uint8], sigma: float) -> tuple[F64, F64]:
    """Gradient ``(gx, gy)`` of ``Cr`` (red-green chroma: lips are redder than skin) at ``sigma``."""
    rgb = np.asarray(image, dtype=np.float32)
    cr = 0.5 * rgb[..., 0] - 0.4187 * rgb[..., 1] - 0.0813 * rgb[..., 2]
    smooth = cv2.GaussianBlur(cr, (0, 0), sigma)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return gx.astype(np.float64), gy.astype(np.float64)


def _sample(image: F64, uv: F64) -> F64:
    h, w = image.shape
    u = np.clip(np.rint(uv[:, 0]).astype(np.intp), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.intp), 0, h - 1)
    out: F64 = image[v, u]
    return out


def _lip_border_strength(gradient: tuple[F64, F64], uv: F64, shift: F64) -> float:
    """How much redder inside than outside the contour ``uv`` (moved by ``shift``) is: minus the
    chroma derivative along the outward direction from the contour's centre, averaged."""
    at = uv + shift
    outward = uv - uv.mean(axis=0)
    outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)
    gx, gy = _sample(gradient[0], at), _sample(gradient[1], at)
    return float(-(gx * outward[:, 0] + gy * outward[:, 1]).mean())


def _fine_detail(image: NDArray[np.uint8], uv: F64) -> float:
    """Luminance detail finer than 1 px over detail between 1 and 4 px, in the box around the
    contour (blur removes the first long before the second)."""
    y = cv2.cvtColor(np.asarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    h, w = y.shape
    x0, y0 = np.clip(uv.min(axis=0) - 30, 0, [w - 1, h - 1]).astype(int)
    x1, y1 = np.clip(uv.max(axis=0) + 30, 0, [w - 1, h - 1]).astype(int)
    box = y[y0 : y1 + 1, x0 : x1 + 1]
    if box.shape[0] < 16 or box.shape[1] < 16:
        return float("nan")
    b1, b4 = cv2.GaussianBlur(box, (0, 0), 1.0), cv2.GaussianBlur(box, (0, 0), 4.0)
    return float(np.std(box - b1) / max(float(np.std(b1 - b4)), 1e-9))


def _aperture(points: F64, feature_points: Mapping[str, int]) -> float | None:
    if "2.2" not in feature_points or "2.3" not in feature_points:
        return None
    return float(np.linalg.norm(points[feature_points["2.2"]] - points[feature_points["2.3"]]))


def _label_checks(
    labels: Sequence[str], points: F64, feature_points: Mapping[str, int]
) -> tuple[int, int, tuple[str, ...]]:
    apertures = [_aperture(p, feature_points) for p in points]
    if any(a is None for a in apertures) or len(labels) < 12:
        return 0, 0, ()
    a = np.array(apertures, dtype=np.float64)
    rank = np.argsort(np.argsort(a)) / max(len(a) - 1, 1)  # 0 = most closed, 1 = most open
    violations, checked = 0, 0
    examples: list[str] = []
    for i, label in enumerate(labels):
        closed = label == "neutral" or (
            len(label) == 3 and label[0] == label[2] and label[1] in BILABIALS and label[0] not in BILABIALS
        )
        open_vowel = label == "a"
        if not (closed or open_vowel):
            continue
        checked += 1
        wrong = rank[i] > 0.4 if closed else rank[i] < 0.6
        if wrong:
            violations += 1
            if len(examples) < 3:
                examples.append(f"'{label}' (lip aperture {a[i]:.2f} cm)")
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
    max_images: int = 12,
) -> CorpusChecks:
    """Run the checks of the module docstring on the visemes (``images`` decoded RGB uint8,
    ``points`` ``(V, P, 3)`` head frame cm, ``poses`` ``(V, 6)``), on at most ``max_images``
    evenly spread images."""
    pts = np.asarray(points, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    contour = lip_contour_indices(point_groups, feature_points)
    violations, checked, examples = _label_checks(labels, pts, feature_points)
    if len(contour) < 4:
        return CorpusChecks(None, None, None, violations, checked, examples)
    chosen = np.unique(np.linspace(0, len(images) - 1, min(max_images, len(images))).round().astype(int))
    shifts = np.arange(-SEARCH_PX, SEARCH_PX + 1, SEARCH_STEP_PX, dtype=np.float64)
    grid = np.stack(np.meshgrid(shifts, shifts), axis=-1).reshape(-1, 2)  # (S, 2) as (dx, dy)
    per_image = np.zeros((len(chosen), len(grid)))
    detail = []
    for n, i in enumerate(chosen):
        image = np.asarray(images[i], dtype=np.uint8)
        cam = camera_from_head(pts[i, contour], translation=pose[i, :3], rotation=pose[i, 3:])
        uv = project_points(cam, intrinsics)
        gradient = _chroma_gradient(image, 2.0)
        for s, shift in enumerate(grid):
            per_image[n, s] = _lip_border_strength(gradient, uv, shift)
        detail.append(_fine_detail(image, uv))
    energy = per_image.mean(axis=0)
    best = int(np.argmax(energy))
    own = grid[np.argmax(per_image, axis=1)]  # each image's own best shift
    misaligned = float(np.mean(np.hypot(own[:, 0], own[:, 1]) > 1.5 * SEARCH_STEP_PX))
    at_zero = energy[int(np.flatnonzero((grid == 0).all(axis=1))[0])]
    spread = float(np.std(energy)) or 1e-9
    return CorpusChecks(
        alignment_offset_px=(float(grid[best, 0]), float(grid[best, 1])),
        alignment_contrast=float((at_zero - np.median(energy)) / spread),
        sharpness=float(np.nanmedian(detail)),
        label_violations=violations,
        labels_checked=checked,
        label_examples=examples,
        misaligned_images=misaligned,
    )
