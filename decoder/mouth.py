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
    lips: NDArray[np.intp]  # every lip point: the teeth stay behind them
    triangles: NDArray[np.int32]  # into the interior's own vertices
    parts: tuple[str, ...]  # per interior vertex, its colour block
    colours: dict[str, tuple[int, int, int]]  # RGB per part (the model's, else the defaults)
    affine: _AffineMap  # the vertices from the shape (:meth:`vertices`), by the model's geometry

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
        lips = np.array(sorted(int(i) for i in groups.get("lips", ())) or inner, dtype=np.intp)
        affine = _affine_map(
            ring=ring,
            upper=upper,
            lower=lower,
            jaw=jaw,
            X0=x0,
            width=float(np.ptp(x0[inner, 0])),
            geometry=mouth_geometry(model.metadata),
        )
        return cls(ring, upper, lower, jaw, lips, triangles, parts, mouth_colours(model.metadata), affine)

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
        """``(n_vertices, 3)`` head-frame interior vertices for a model shape ``(n_points, 3)``:
        an affine function of the shape's ring and jaw points (:func:`_affine_map`), but for
        the depth of the teeth and the tongue, set by the lips' deepest point."""
        x = np.asarray(shape, dtype=np.float64)
        m = self.affine
        used = x[m.columns]
        out = np.empty_like(m.constant)
        out[:, :2] = m.linear_xy @ used[:, :2]
        out[:, 2] = m.linear_z @ used[:, 2]
        out += m.constant
        out[m.behind_lips, 2] += x[self.lips, 2].max()  # behind every lip point, retracted or not
        return out


@dataclass(frozen=True)
class _AffineMap:
    """The interior's vertices from the shape's points ``columns``: ``linear_xy @ x[columns, :2]``
    and ``linear_z @ x[columns, 2]``, plus ``constant`` ``(n_vertices, 3)``, plus the lips'
    deepest z on the rows ``behind_lips``."""

    columns: NDArray[np.intp]
    linear_xy: F64
    linear_z: F64
    constant: F64
    behind_lips: NDArray[np.bool_]


def _affine_map(
    *,
    ring: NDArray[np.intp],
    upper: NDArray[np.intp],
    lower: NDArray[np.intp],
    jaw: NDArray[np.intp],
    X0: F64,
    width: float,
    geometry: dict[str, float | None],
) -> _AffineMap:
    """The geometry of this module's docstring as an affine map, in the vertex order of
    :func:`_topology`: ring, deep ring, cap, upper teeth (top row, edge row), lower teeth (edge
    row, bottom row), tongue. The cavity follows the current ring (its deep ring at 70 % around
    the ring's centre, ``depth`` behind it; its cap 0.1 w lower and 1.2 ``depth`` behind);
    the teeth bands are the mean shape's inner-lip edges narrowed to 85 %, the lower one and the
    tongue moved by the jaw points' mean displacement from ``X0`` in x and y."""
    w = width
    depth = 0.5 * w if geometry["cavity_depth_cm"] is None else float(geometry["cavity_depth_cm"])
    behind, upper_edge, lower_edge = (
        cast(float, geometry[k]) for k in ("teeth_behind_cm", "upper_teeth_edge_cm", "lower_teeth_edge_cm")
    )
    columns = np.unique(np.concatenate([ring, jaw]))
    column = {int(c): k for k, c in enumerate(columns)}
    n_ring = len(ring)
    on_ring = np.zeros((n_ring, len(columns)))
    on_ring[np.arange(n_ring), [column[int(i)] for i in ring]] = 1.0
    centre = on_ring.mean(axis=0)
    jaw_mean = np.zeros(len(columns))
    jaw_mean[[column[int(i)] for i in jaw]] = 1.0 / len(jaw)
    jaw_rest = X0[jaw].mean(axis=0)

    def band(edge: F64, top: float, bottom: float) -> F64:
        narrowed = edge.mean(axis=0) + np.array([0.85, 1.0, 0.0]) * (edge - edge.mean(axis=0))
        narrowed[:, 2] = behind
        return np.vstack([narrowed + [0.0, top, 0.0], narrowed + [0.0, bottom, 0.0]])

    mid = X0[lower].mean(axis=0) - jaw_rest
    tongue = np.array(
        [[-0.3 * w, 0.15, 0.3], [0.3 * w, 0.15, 0.3], [-0.25 * w, 0.05, 1.3], [0.25 * w, 0.05, 1.3]]
    ) + [mid[0], mid[1], behind]
    lower_band = band(X0[lower], lower_edge, lower_edge + 0.38) - [jaw_rest[0], jaw_rest[1], 0.0]
    cavity = np.vstack([on_ring, 0.7 * on_ring + 0.3 * centre, centre[None]])
    n_teeth = 2 * (len(upper) + len(lower))
    still = np.zeros((2 * len(upper), len(columns)))
    moved_by_jaw = np.vstack([still, np.tile(jaw_mean, (2 * len(lower) + 4, 1))])  # lower teeth, tongue
    constant = np.vstack(
        [
            np.zeros((n_ring, 3)),
            np.tile([0.0, 0.0, depth], (n_ring, 1)),
            [[0.0, 0.1 * w, 1.2 * depth]],
            band(X0[upper], upper_edge - 0.42, upper_edge),
            lower_band,
            tongue,
        ]
    )
    behind_lips = np.r_[np.zeros(2 * n_ring + 1, bool), np.ones(n_teeth + 4, bool)]
    linear_xy = np.vstack([cavity, moved_by_jaw])
    linear_z = np.vstack([cavity, np.zeros((n_teeth + 4, len(columns)))])
    for array in (columns, linear_xy, linear_z, constant, behind_lips):
        array.setflags(write=False)
    return _AffineMap(columns, linear_xy, linear_z, constant, behind_lips)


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
