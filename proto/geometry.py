"""The speaker model's geometry: face shape from articulatory parameters and pose (paper eq.
1-2), the delegate's shape (with lip contact), and the least-squares inverse.

Conventions (frames, units, rotation vector) are those of :mod:`proto.camera`. Pure: numpy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.artifact import SpeakerModel
from proto.camera import camera_from_head
from proto.contact import LipContact, lip_contact, lip_contact_pairs

FloatArray = NDArray[np.float64]

__all__ = [
    "delegate_shape",
    "fit_alpha_least_squares",
    "posed_shape",
    "shape_from_alpha",
]


def shape_from_alpha(*, X0: ArrayLike, M_X: ArrayLike, alpha: ArrayLike) -> FloatArray:
    """Head-frame shape ``X = X0 + M_X @ alpha`` (paper eq. 2).

    Parameters
    ----------
    X0
        ``(n_points, 3)`` mean shape, cm.
    M_X
        ``(n_points, 3, n_params)`` modes.
    alpha
        ``(n_params,)`` or ``(n_frames, n_params)`` parameters.

    Returns
    -------
    ``(n_points, 3)`` or ``(n_frames, n_points, 3)`` points, cm.
    """
    x0 = np.asarray(X0, dtype=np.float64)
    modes = np.asarray(M_X, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    shape: FloatArray = x0 + modes @ a if a.ndim == 1 else x0[None] + np.einsum("pck,fk->fpc", modes, a)
    return shape


def delegate_shape(model: SpeakerModel, alpha: ArrayLike, *, contact: LipContact | None = None) -> FloatArray:
    """The head-frame shape a delegate shows for ``alpha``: the linear shape (paper eq. 2) with
    the lip-contact rule of :mod:`proto.contact` (``proto/SPEC.md`` 2.2) applied. Renderers, the
    FAP encoder and the lip figures use it; the tracker's objective and the 3D error use the
    linear shape.

    Parameters
    ----------
    model
        The speaker model.
    alpha
        ``(n_params,)`` or ``(n_frames, n_params)`` parameters.
    contact
        The model's pairs when the caller keeps them (:func:`~proto.contact.lip_contact_pairs`);
        found from the model otherwise.

    Returns
    -------
    ``(n_points, 3)`` or ``(n_frames, n_points, 3)`` points, cm.
    """
    if contact is None:
        contact = lip_contact_pairs(X0=model.X0, point_groups=model.point_groups)
    return lip_contact(shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha), contact)


def posed_shape(
    *, X0: ArrayLike, M_X: ArrayLike, alpha: ArrayLike, translation: ArrayLike, rotation: ArrayLike
) -> FloatArray:
    """Camera-frame model points for ``p = [alpha, t, r]`` (paper eq. 1): ``(n_points, 3)`` cm."""
    return camera_from_head(
        shape_from_alpha(X0=X0, M_X=M_X, alpha=alpha), translation=translation, rotation=rotation
    )


def fit_alpha_least_squares(
    *,
    X0: ArrayLike,
    M_X: ArrayLike,
    shape: ArrayLike,
    point_mask: ArrayLike | None = None,
) -> FloatArray:
    """Least-squares inversion ``alpha = argmin ||X - X0 - M_X alpha||`` of the geometric model.

    ``M_X`` is not orthogonal, so this is a least-squares solve, not a projection (method notes,
    section 1.2). Used for the "known" parameters of training and evaluation data: the paper's
    "direct inversion of the geometric model" from 3D points.

    Parameters
    ----------
    X0, M_X
        The geometric model, ``(n_points, 3)`` and ``(n_points, 3, n_params)``.
    shape
        ``(n_points, 3)`` or ``(n_frames, n_points, 3)`` head-frame points, cm. Points outside
        ``point_mask`` may be NaN.
    point_mask
        ``(n_points,)`` booleans: only these points enter the fit (e.g. beads). Default: all.

    Returns
    -------
    ``(n_params,)`` or ``(n_frames, n_params)``.
    """
    x0 = np.asarray(X0, dtype=np.float64)
    modes = np.asarray(M_X, dtype=np.float64)
    target = np.asarray(shape, dtype=np.float64)
    mask = np.ones(x0.shape[0], dtype=bool) if point_mask is None else np.asarray(point_mask, bool)
    a_mat = modes[mask].reshape(-1, modes.shape[2])
    single = target.ndim == 2
    frames = target[None] if single else target
    rhs = (frames[:, mask] - x0[mask][None]).reshape(frames.shape[0], -1).T
    if not np.all(np.isfinite(rhs)):
        raise ValueError("fit_alpha_least_squares: selected points contain NaN or infinite values")
    solution, *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
    alpha: FloatArray = solution.T
    return alpha[0] if single else alpha
