"""The mouth interior's colours, measured on the enrolment visemes that show it (issue 24).

On every viseme whose true lip aperture is at least :data:`MIN_APERTURE_CM`, the pixels inside
the inner-lip ring (projected at the true points, eroded by 2 px so that no lip pixel is taken)
are collected. The teeth are the median of the bright, unsaturated pixels among them (luma above
its 85th percentile, chroma below 60), when at least 2 % of the pixels are such; the cavity, the
median of the others; the back of the cavity is the cavity at 90 % (what a camera sees of the
mouth is mostly its back); the tongue stays
the default (a frontal camera hardly sees it). Too few pixels (below 200): the defaults of
:data:`proto.mouth.DEFAULT_MOUTH_RGB`, ``source`` "default". Pure: numpy and OpenCV arrays.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike

from encoder.metrics import lip_measures
from proto.camera import Intrinsics, camera_from_head, project_points
from proto.mouth import DEFAULT_MOUTH_RGB, inner_lip_ring

__all__ = ["MIN_APERTURE_CM", "measure_mouth_colours"]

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
        cam = camera_from_head(pts[i][ring], translation=pose[i, :3], rotation=pose[i, 3:])
        uv = project_points(cam, intrinsics)
        img = np.asarray(image)
        mask = np.zeros(img.shape[:2], np.uint8)
        cv2.fillPoly(mask, [np.rint(uv * 16).astype(np.int32)], 1, shift=4)
        inside = cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0
        if inside.any():
            pixels.append(img[inside].reshape(-1, 3).astype(np.float64))
            used += 1
    colours: dict[str, Any] = {k: list(v) for k, v in DEFAULT_MOUTH_RGB.items()}
    if not pixels or sum(len(p) for p in pixels) < MIN_PIXELS:
        return {"source": "default", "visemes": used, **colours}
    rgb = np.vstack(pixels)
    luma = rgb @ np.array([0.299, 0.587, 0.114])
    chroma = rgb.max(axis=1) - rgb.min(axis=1)
    bright = (luma >= np.percentile(luma, 85)) & (chroma < 60)
    cavity = np.median(rgb[~bright], axis=0)
    colours["cavity"] = [int(round(c)) for c in cavity]
    colours["deep"] = [int(round(0.9 * c)) for c in cavity]
    if bright.mean() >= 0.02:
        colours["teeth"] = [int(round(c)) for c in np.median(rgb[bright], axis=0)]
    return {"source": "corpus", "visemes": used, **colours}
