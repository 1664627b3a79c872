"""What the speaker model says about its mouth interior (issue 24): the inner-lip ring and the
interior's colours, shared by the build (``encoder.appearance.mouth``) and the decoder
(``decoder.mouth``).

A model built since issue 24 has ``metadata["mouth_interior"]``::

    {"source": "corpus" | "default", "visemes": <open visemes measured>,
     "cavity": [r, g, b], "deep": [r, g, b], "teeth": [r, g, b], "tongue": [r, g, b]}

(integers 0-255); older models have none, and the decoder uses :data:`DEFAULT_MOUTH_RGB`.
Pure: numpy only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["DEFAULT_MOUTH_RGB", "MOUTH_PARTS", "inner_lip_ring", "mouth_colours"]

#: The interior's parts, in the order of their texel blocks (``decoder.mouth``).
MOUTH_PARTS = ("cavity", "deep", "teeth", "tongue")
#: RGB of each part when the corpus does not show it (documented default).
DEFAULT_MOUTH_RGB: Mapping[str, tuple[int, int, int]] = {
    "cavity": (72, 26, 30),
    "deep": (44, 14, 18),
    "teeth": (224, 218, 202),
    "tongue": (150, 62, 66),
}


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
