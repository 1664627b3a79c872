"""The delegate's mouth interior: a cavity, upper and lower teeth and the tongue's mass, drawn
behind the lips so that an open mouth never shows the tile's background (issue 24, Required 1).

The geometry is built from the model's inner-lip points and scaled to the speaker's mouth (its
width ``w`` at the mean shape), with the depths and teeth edges of
:func:`proto.mouth.mouth_geometry`: measured on the corpus's mouth interior section when it has
one, else the documented defaults quoted below. Head frame, cm (``docs/conventions.md``: x to
the speaker's left, y down, z into the head).

- **Cavity**: a tube from the inner-lip ring (the ``lip_inner`` points, in their current
  positions, so it opens and closes with the lips) to a ring ``0.5 w`` deeper, narrowed to 70 %,
  closed by a cap; dark red, darker at the back.
- **Upper teeth**: a band rigid with the skull in x and y, behind the upper inner lip of the mean
  shape (0.25 cm behind the lips' deepest point in the current shape, so that no lip surface,
  retracted or not, is behind it; from 0.3 cm
  above its edge to 0.12 cm below: their edge shows under the upper lip when the mouth opens),
  85 % of the mouth's width.
- **Lower teeth**: a band behind the lower inner lip of the mean shape (as deep), from 0.02 to 0.4 cm below
  its edge (mostly hidden by the lower lip, as in a frontal camera), moved with the jaw (the mean
  displacement of the ``jaw`` points from the mean shape).
- **Tongue**: a patch from 0.3 to 1.3 cm behind the teeth, moved with the jaw.

Colours: the model's ``metadata["mouth_interior"]`` (measured on the corpus's open visemes,
``encoder.appearance.mouth``), else the defaults (:data:`proto.mouth.DEFAULT_MOUTH_RGB`);
painted into the last texel row of the delegate's texture, which the face's UVs never reach;
every interior vertex samples its colour there.
Pure: numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.artifact import SpeakerModel
from proto.mouth import MOUTH_PARTS, inner_lip_halves, inner_lip_ring, mouth_colours, mouth_geometry

__all__ = ["MouthInterior"]

F64 = NDArray[np.float64]

_BLOCKS = MOUTH_PARTS


@dataclass(frozen=True)
class MouthInterior:
    """The interior's topology and where its vertices come from (:meth:`from_model`)."""

    ring: NDArray[np.intp]  # inner-lip points, in order around the mouth
    upper: NDArray[np.intp]  # upper inner-lip points, from the speaker's right to left
    lower: NDArray[np.intp]  # lower inner-lip points, likewise
    jaw: NDArray[np.intp]
    X0: F64
    width_cm: float
    lips: NDArray[np.intp]  # every lip point: the teeth stay behind them
    triangles: NDArray[np.int32]  # into the interior's own vertices
    parts: tuple[str, ...]  # per interior vertex, its colour block
    colours: dict[str, tuple[int, int, int]]  # RGB per part (the model's, else the defaults)
    geometry: dict[str, float | None]  # proto.mouth.mouth_geometry of the model

    @classmethod
    def from_model(cls, model: SpeakerModel) -> MouthInterior | None:
        """The default interior of ``model``; ``None`` when it has no inner-lip or jaw points."""
        groups = model.point_groups
        inner = np.array(sorted(int(i) for i in groups.get("lip_inner", ())), dtype=np.intp)
        jaw = np.array(sorted(int(i) for i in groups.get("jaw", ())), dtype=np.intp)
        if inner.size < 6 or jaw.size == 0:
            return None
        x0 = np.asarray(model.X0, dtype=np.float64)
        ring = inner_lip_ring(x0, groups)
        upper, lower = inner_lip_halves(x0, groups)
        triangles, parts = _topology(len(ring), len(upper), len(lower))
        width = float(np.ptp(x0[inner, 0]))
        lips = np.array(sorted(int(i) for i in groups.get("lips", ())) or inner, dtype=np.intp)
        return cls(
            ring,
            upper,
            lower,
            jaw,
            x0,
            width,
            lips,
            triangles,
            parts,
            mouth_colours(model.metadata),
            mouth_geometry(model.metadata),
        )

    @property
    def n_vertices(self) -> int:
        return len(self.parts)

    def uv(self, texture_size: int) -> F64:
        """``(n_vertices, 2)`` texture coordinates: the centre of each part's block in the last
        texel row (``texture_size`` texels a side)."""
        v = 1.0 - 0.5 / texture_size
        return np.array([((_BLOCKS.index(p) + 0.5) / len(_BLOCKS), v) for p in self.parts])

    def paint(self, texture: NDArray[np.uint8]) -> None:
        """Write the parts' colours into the last row of ``texture`` ``(size, size, 3 or 4)``."""
        size = texture.shape[1]
        for b, name in enumerate(_BLOCKS):
            texture[-1, b * size // len(_BLOCKS) : (b + 1) * size // len(_BLOCKS), :3] = self.colours[name]

    def vertices(self, shape: ArrayLike) -> F64:
        """``(n_vertices, 3)`` head-frame interior vertices for a model shape ``(n_points, 3)``."""
        x = np.asarray(shape, dtype=np.float64)
        w = self.width_cm
        ring = x[self.ring]
        centre = ring.mean(axis=0)
        g = self.geometry
        depth = 0.5 * w if g["cavity_depth_cm"] is None else float(g["cavity_depth_cm"])
        back = np.array([0.0, 0.0, depth])
        deep = centre + 0.7 * (ring - centre) + back
        cap = centre + np.array([0.0, 0.1 * w, 1.2 * depth])
        jaw = (x[self.jaw] - self.X0[self.jaw]).mean(axis=0)
        # Only the cavity's depth may be None (relative to the width); the rest always has a value.
        behind, upper_edge, lower_edge = (
            cast(float, g[k]) for k in ("teeth_behind_cm", "upper_teeth_edge_cm", "lower_teeth_edge_cm")
        )
        teeth_z = float(x[self.lips, 2].max()) + behind  # behind every lip point, retracted or not
        upper = self._band(self.X0[self.upper], top=upper_edge - 0.42, bottom=upper_edge, z=teeth_z)
        lower = self._band(self.X0[self.lower], top=lower_edge, bottom=lower_edge + 0.38, z=teeth_z)
        lower = lower + jaw * [1, 1, 0]
        mid = self.X0[self.lower].mean(axis=0) + jaw
        mid[2] = teeth_z
        tongue = mid + np.array(
            [[-0.3 * w, 0.15, 0.3], [0.3 * w, 0.15, 0.3], [-0.25 * w, 0.05, 1.3], [0.25 * w, 0.05, 1.3]]
        )
        return np.vstack([ring, deep, cap[None], upper, lower, tongue])

    def _band(self, edge: F64, *, top: float, bottom: float, z: float) -> F64:
        """A teeth band behind an inner-lip edge ``(k, 3)``: ``top`` row then ``bottom`` row, at
        depth ``z``, narrowed to 85 % of the edge's span."""
        centre_x = edge[:, 0].mean()
        narrowed = edge.copy()
        narrowed[:, 0] = centre_x + 0.85 * (edge[:, 0] - centre_x)
        narrowed[:, 2] = z
        offsets = [np.array([0.0, top, 0.0]), np.array([0.0, bottom, 0.0])]
        return np.vstack([narrowed + o for o in offsets])


def _topology(n_ring: int, n_upper: int, n_lower: int) -> tuple[NDArray[np.int32], tuple[str, ...]]:
    """Triangles and per-vertex parts of :meth:`MouthInterior.vertices`' vertex order."""
    triangles: list[tuple[int, int, int]] = []
    ring, deep, cap = 0, n_ring, 2 * n_ring
    for k in range(n_ring):
        j = (k + 1) % n_ring
        triangles += [
            (ring + k, ring + j, deep + k),
            (ring + j, deep + j, deep + k),
            (deep + k, deep + j, cap),
        ]
    start = cap + 1
    for n in (n_upper, n_lower):
        for k in range(n - 1):
            a, b = start + k, start + k + 1
            triangles += [(a, b, a + n), (b, b + n, a + n)]
        start += 2 * n
    triangles += [(start, start + 1, start + 2), (start + 1, start + 3, start + 2)]
    parts = (
        ("cavity",) * n_ring
        + ("deep",) * (n_ring + 1)
        + ("teeth",) * (2 * (n_upper + n_lower))
        + ("tongue",) * 4
    )
    return np.array(triangles, dtype=np.int32), parts
