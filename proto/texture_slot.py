"""The texture slot of a speaker model (``tex_lin``, ``tex_cst``): its one parser and its one
synthesis, shared by the encoder's texture appearance and the decoder's delegate.

A texture slot holds samples on the mesh surface (paper section 3.2): sample ``s`` lies in
triangle ``sample_triangle[s]`` at barycentric coordinates ``barycentric[s]``; its RGB colour is
``I_tex = I0 + M_I @ alpha`` (``tex_lin``; paper eq. 4) or ``I0`` alone (``tex_cst``, whose
``M_I`` is zero).

Pure: numpy and the artifact types.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array
from proto.artifact import AppearanceModel, ArtifactError

F64 = NDArray[np.float64]

__all__ = ["SKIN_SLOT", "TEXTURE_KINDS", "TextureSlot", "parse_texture_slot", "synthesize_texture"]

TEXTURE_KINDS = ("tex_lin", "tex_cst")
#: The appearance slot (of kind ``tex_lin``) holding the delegate's texture: the face's own
#: pixels only, no background or mouth (models built since issue 24). Older models have only the
#: tracking texture, ``tex_lin``, whose silhouette carries the enrolment images' background.
SKIN_SLOT = "skin"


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
        )
    except KeyError as exc:
        raise ArtifactError(f"texture slot {slot.kind}: missing {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise ArtifactError(f"texture slot {slot.kind}: {exc}") from None
