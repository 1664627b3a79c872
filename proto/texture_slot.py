"""The texture slot of a speaker model (``tex_lin``, ``tex_cst``): its one parser and its one
synthesis, shared by the encoder's texture appearance and the decoder's delegate.

A texture slot holds samples on the mesh surface (paper section 3.2): sample ``s`` lies in
triangle ``sample_triangle[s]`` at barycentric coordinates ``barycentric[s]``; its RGB colour is
``I_tex = I0 + M_I @ alpha`` (``tex_lin``; paper eq. 4) or ``I0`` alone (``tex_cst``, whose
``M_I`` is zero).

A slot may also hold a ``detail`` image (the skin slot of models built since issue 24's
sharpness work): ``(D, D, 3)`` uint8 over the same UV layout as the model's mesh, the static
residual of the enrolment images over the samples' texture, offset by 128. The delegate's
colour is the samples' texture, splatted into a :data:`BASE_TEXTURE_SIZE` UV image
(:func:`nearest_sample_map`) and sampled bilinearly, plus ``(detail - DETAIL_OFFSET) / 255``:
the camera's sharpness, with the samples' dependence on ``alpha`` kept.

Pure: numpy, scipy and the artifact types.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array
from proto.artifact import AppearanceModel, ArtifactError

F64 = NDArray[np.float64]

__all__ = [
    "BASE_TEXTURE_SIZE",
    "DETAIL_OFFSET",
    "SKIN_SLOT",
    "TEXTURE_KINDS",
    "TextureSlot",
    "nearest_sample_map",
    "parse_texture_slot",
    "sample_uv",
    "synthesize_texture",
]

TEXTURE_KINDS = ("tex_lin", "tex_cst")
#: The appearance slot (of kind ``tex_lin``) holding the delegate's texture: the face's own
#: pixels only, no background or mouth (models built since issue 24). Older models have only the
#: tracking texture, ``tex_lin``, whose silhouette carries the enrolment images' background.
SKIN_SLOT = "skin"
#: Side (texels) of the UV image a slot's samples are splatted into for a full-size delegate.
BASE_TEXTURE_SIZE = 256
#: A detail texel's value for "no correction".
DETAIL_OFFSET = 128
#: Sides a detail image may have.
DETAIL_SIZES = (64, 128, 256, 512, 1024, 2048)


@dataclass(frozen=True, slots=True)
class TextureSlot:
    """A parsed texture slot.

    Attributes
    ----------
    kind
        ``"tex_lin"`` or ``"tex_cst"``.
    sample_triangle
        ``(m,)`` triangle of each sample.
    barycentric
        ``(m, 3)`` barycentric coordinates of each sample in its triangle.
    samples_per_triangle
        ``(n_triangles,)`` sample count per triangle.
    I0
        ``(m, 3)`` mean texture, RGB 0-255.
    M_I
        ``(m, 3, n_params)`` dependence on ``alpha``, RGB per unit.
    density_px, orientation, training_cost, explained_variance
        The slot's scalar parameters.
    detail
        ``(D, D, 3)`` uint8 static residual over the base texture (offset
        :data:`DETAIL_OFFSET`), or ``None``.
    """

    kind: str
    sample_triangle: NDArray[np.intp]
    barycentric: F64
    samples_per_triangle: F64
    I0: F64
    M_I: F64
    density_px: float
    orientation: float
    training_cost: float
    explained_variance: float
    detail: NDArray[np.uint8] | None = None

    def synthesize(self, alpha: ArrayLike) -> F64:
        """``I_tex = I0 + M_I alpha`` ``(m, 3)`` RGB (:func:`synthesize_texture`)."""
        return synthesize_texture(I0=self.I0, M_I=self.M_I, alpha=alpha)


def synthesize_texture(*, I0: ArrayLike, M_I: ArrayLike, alpha: ArrayLike) -> F64:
    """``I_tex = I0 + M_I alpha`` (paper eq. 4) as one matrix-vector product over the flattened
    samples.

    Parameters
    ----------
    I0
        ``(m, 3)``.
    M_I
        ``(m, 3, k)``.
    alpha
        ``(k,)``.

    Returns
    -------
    ``(m, 3)`` RGB, not clipped.
    """
    i0 = np.asarray(I0, dtype=np.float64)
    modes = np.asarray(M_I, dtype=np.float64)
    flat = modes.reshape(-1, modes.shape[-1])
    out: F64 = (i0.reshape(-1) + flat @ np.asarray(alpha, dtype=np.float64)).reshape(i0.shape)
    return out


def parse_texture_slot(slot: AppearanceModel, *, n_triangles: int, n_params: int) -> TextureSlot:
    """The :class:`TextureSlot` of an artifact slot, every array checked.

    Raises
    ------
    ArtifactError
        Another kind, a missing array or parameter, or arrays that do not fit each other, the
        mesh (``n_triangles``) or the parameters (``n_params``).
    """
    if slot.kind not in TEXTURE_KINDS:
        raise ArtifactError(f"texture slot: kind {slot.kind!r} is not one of {TEXTURE_KINDS}")
    try:
        arrays, params = slot.arrays, slot.params
        sample_triangle = np.asarray(arrays["sample_triangle"])
        m = sample_triangle.shape[0] if sample_triangle.ndim == 1 else -1
        if m <= 0:
            raise ValueError("sample_triangle must be a non-empty vector")
        if sample_triangle.min() < 0 or sample_triangle.max() >= n_triangles:
            raise ValueError(f"sample_triangle indices must be in [0, {n_triangles})")
        return TextureSlot(
            kind=slot.kind,
            sample_triangle=frozen_array(sample_triangle, dtype=np.intp, shape=(m,), name="sample_triangle"),
            barycentric=frozen_array(
                arrays["barycentric"], dtype=np.float64, shape=(m, 3), name="barycentric"
            ),
            samples_per_triangle=frozen_array(
                arrays["samples_per_triangle"],
                dtype=np.float64,
                shape=(n_triangles,),
                name="samples_per_triangle",
            ),
            I0=frozen_array(arrays["I0"], dtype=np.float64, shape=(m, 3), name="I0"),
            M_I=frozen_array(arrays["M_I"], dtype=np.float64, shape=(m, 3, n_params), name="M_I"),
            density_px=float(params["density_px"]),
            orientation=float(params["orientation"]),
            training_cost=float(params["training_cost"]),
            explained_variance=float(params["explained_variance"]),
            detail=_parse_detail(arrays.get("detail")),
        )
    except KeyError as exc:
        raise ArtifactError(f"texture slot {slot.kind}: missing {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f"texture slot {slot.kind}: {exc}") from None


def _parse_detail(array: NDArray[np.generic] | None) -> NDArray[np.uint8] | None:
    """A slot's optional ``detail`` image, checked: ``(D, D, 3)`` uint8 with D in DETAIL_SIZES."""
    if array is None:
        return None
    a = np.asarray(array)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape[0] != a.shape[1]:
        raise ValueError(f"detail must be (D, D, 3) uint8, got {a.shape} {a.dtype}")
    if a.shape[0] not in DETAIL_SIZES:
        raise ValueError(f"detail side {a.shape[0]} is not one of {DETAIL_SIZES}")
    out: NDArray[np.uint8] = frozen_array(a, dtype=np.uint8, shape=a.shape, name="detail", finite=False)
    return out


class SurfaceSamples(Protocol):
    """Where surface samples lie: a :class:`TextureSlot`, or the encoder's texture layout."""

    @property
    def sample_triangle(self) -> NDArray[np.intp]: ...

    @property
    def barycentric(self) -> F64: ...


def sample_uv(samples: SurfaceSamples, *, triangles: ArrayLike, uv: ArrayLike) -> F64:
    """Each sample's texture coordinates ``(m, 2)``: the barycentric combination of its
    triangle's vertex UVs (``triangles`` ``(n_triangles, 3)``, ``uv`` ``(n_vertices, 2)``)."""
    corners = np.asarray(uv, dtype=np.float64)[np.asarray(triangles)[samples.sample_triangle]]  # (m, 3, 2)
    out: F64 = np.einsum("sc,scx->sx", samples.barycentric, corners)
    return out


def nearest_sample_map(sample_uvs: ArrayLike, size: int) -> NDArray[np.intp]:
    """The sample nearest in UV to each texel centre of a ``size`` x ``size`` UV image (row ``i``
    is ``v = (i + 0.5) / size``, column ``j`` is ``u``): ``(size, size)`` sample indices. The
    delegate's base texture is ``colours[map]``."""
    from scipy.spatial import cKDTree

    centres = (np.arange(size) + 0.5) / size
    grid = np.stack(np.meshgrid(centres, centres), axis=-1).reshape(-1, 2)  # (u, v), row = v
    _, nearest = cKDTree(np.asarray(sample_uvs, dtype=np.float64)).query(grid)
    out: NDArray[np.intp] = np.asarray(nearest, dtype=np.intp).reshape(size, size)
    return out
