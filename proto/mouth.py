"""What the speaker model says about its mouth interior (issue 24): the inner-lip ring and the
interior's colours, shared by the build (``encoder.appearance.mouth``) and the decoder
(``decoder.mouth``).

A model built since issue 24 has ``metadata["mouth_interior"]``::

    {"source": "corpus" | "default", "visemes": <open visemes measured>,
     "cavity": [r, g, b], "deep": [r, g, b], "teeth": [r, g, b], "tongue": [r, g, b],
     "geometry": {"source": <what measured it>, "teeth_behind_cm": ...,
                  "upper_teeth_edge_cm": ..., "lower_teeth_edge_cm": ..., "cavity_depth_cm": ...}}

(colours integers 0-255; ``geometry``'s values those measured: on the corpus's optional mouth
interior section, and the teeth's edges on its open visemes); older models have none, and the
decoder uses
:data:`DEFAULT_MOUTH_RGB` and :data:`DEFAULT_MOUTH_GEOMETRY`.
Pure: numpy only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_MOUTH_GEOMETRY",
    "DEFAULT_MOUTH_RGB",
    "MOUTH_GEOMETRY_RANGES",
    "MOUTH_PARTS",
    "inner_lip_ring",
    "mouth_colours",
    "mouth_geometry",
]

#: The interior's parts, in the order of their texel blocks (``decoder.mouth``).
MOUTH_PARTS = ("cavity", "deep", "teeth", "tongue")
#: RGB of each part when the corpus does not show it (documented default).
DEFAULT_MOUTH_RGB: Mapping[str, tuple[int, int, int]] = {
    "cavity": (72, 26, 30),
    "deep": (44, 14, 18),
    "teeth": (224, 218, 202),
    "tongue": (150, 62, 66),
}


#: The interior's shape (cm; head frame, y down, z into the head), by default (``decoder.mouth``):
#: the teeth's front this far behind the lips' deepest point; the upper teeth's edge this far
#: below the upper inner lip's edge at rest, the lower teeth's this far below the lower inner
#: lip's; the cavity's back this far behind the inner lips. ``None``: half the mouth's width.
DEFAULT_MOUTH_GEOMETRY: Mapping[str, float | None] = {
    "teeth_behind_cm": 0.25,
    "upper_teeth_edge_cm": 0.12,
    "lower_teeth_edge_cm": 0.02,
    "cavity_depth_cm": None,
}
#: What a model's geometry values may be (outside: the default is used).
MOUTH_GEOMETRY_RANGES: Mapping[str, tuple[float, float]] = {
    "teeth_behind_cm": (0.05, 1.5),
    "upper_teeth_edge_cm": (-0.5, 0.6),
    "lower_teeth_edge_cm": (-0.6, 0.5),
    "cavity_depth_cm": (0.5, 8.0),
}


def mouth_geometry(metadata: Mapping[str, Any]) -> dict[str, float | None]:
    """The interior's shape from a model's metadata (``mouth_interior.geometry``), each value
    that is missing, not a finite number or outside :data:`MOUTH_GEOMETRY_RANGES` from
    :data:`DEFAULT_MOUTH_GEOMETRY`."""
    out = dict(DEFAULT_MOUTH_GEOMETRY)
    given = metadata.get("mouth_interior")
    geometry = given.get("geometry") if isinstance(given, Mapping) else None
    if not isinstance(geometry, Mapping):
        return out
    for key, (low, high) in MOUTH_GEOMETRY_RANGES.items():
        value = geometry.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and low <= float(value) <= high:
            out[key] = float(value)
    return out


def inner_lip_ring(X0: ArrayLike, point_groups: Mapping[str, Sequence[int]]) -> NDArray[np.intp]:
    """The ``lip_inner`` points in order around the mouth (by angle about their centroid in the
    head frame's x-y plane, mean shape ``X0`` ``(n_points, 3)``); empty when there are none."""
    x0 = np.asarray(X0, dtype=np.float64)
    inner = np.array(sorted(int(i) for i in point_groups.get("lip_inner", ())), dtype=np.intp)
    if inner.size == 0:
        return inner
    centre = x0[inner].mean(axis=0)
    angle = np.arctan2(x0[inner, 1] - centre[1], x0[inner, 0] - centre[0])
    ring: NDArray[np.intp] = inner[np.argsort(angle)]
    return ring


def inner_lip_halves(
    X0: ArrayLike, point_groups: Mapping[str, Sequence[int]]
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The upper and the lower ``lip_inner`` points, each from the speaker's right to left (by x
    in the mean shape ``X0`` ``(n_points, 3)``): those also in ``lip_upper`` and ``lip_lower``
    (a corner may be in both), or, when either has fewer than 2, those above and below their
    centroid (y down). The one split that the encoder measures the teeth's edges against and
    the decoder places them by."""
    x0 = np.asarray(X0, dtype=np.float64)
    inner = np.array(sorted(int(i) for i in point_groups.get("lip_inner", ())), dtype=np.intp)
    upper = np.intersect1d(inner, np.asarray(point_groups.get("lip_upper", ()), dtype=np.intp))
    lower = np.intersect1d(inner, np.asarray(point_groups.get("lip_lower", ()), dtype=np.intp))
    if upper.size < 2 or lower.size < 2:
        centre_y = x0[inner, 1].mean() if inner.size else 0.0
        upper, lower = inner[x0[inner, 1] <= centre_y], inner[x0[inner, 1] > centre_y]
    return upper[np.argsort(x0[upper, 0], kind="stable")], lower[np.argsort(x0[lower, 0], kind="stable")]


def middle_height(points: ArrayLike, half: NDArray[np.intp]) -> float:
    """The y (cm, head frame) of an inner-lip half (as :func:`inner_lip_halves` gives it, from
    right to left) at the middle of its x-extent, along its polyline, in a shape ``points``
    ``(n_points, 3)``: where the encoder measures the teeth's edges (the mouth's central columns)
    and where the decoder's teeth band, which follows every point of the half, has that edge."""
    x = np.asarray(points, dtype=np.float64)[half]
    order = np.argsort(x[:, 0], kind="stable")
    xs, ys = x[order, 0], x[order, 1]
    return float(np.interp(0.5 * (xs[0] + xs[-1]), xs, ys))


def mouth_colours(metadata: Mapping[str, Any]) -> dict[str, tuple[int, int, int]]:
    """The interior's RGB per part from a model's metadata, each part that is missing or
    malformed from :data:`DEFAULT_MOUTH_RGB`."""
    given = metadata.get("mouth_interior")
    out = dict(DEFAULT_MOUTH_RGB)
    if not isinstance(given, Mapping):
        return out
    for part in MOUTH_PARTS:
        value = given.get(part)
        if (
            isinstance(value, Sequence)
            and len(value) == 3
            and all(isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 255 for c in value)
        ):
            out[part] = (int(value[0]), int(value[1]), int(value[2]))
    return out
