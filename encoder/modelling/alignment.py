"""Rigid alignment of corpus shapes to a common head frame (generalised Procrustes, no scale).

Used when corpus points come from a capture rig whose frame is not exactly the skull's: each
posture is rotated and translated so that its rigid points (group ``"rigid"``: forehead, nose,
upper cheeks, which speech does not move) match their mean. The final frame is that of the
mean of the input rigid points, so already aligned data stay (nearly) where they are.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

__all__ = ["align_rigidly", "fit_rigid_transform"]


def fit_rigid_transform(source: ArrayLike, target: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Least-squares rotation ``R`` and translation ``t`` with ``target ~ source @ R.T + t``
    (Kabsch), for ``(n, 3)`` point sets, ``n >= 3``."""
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise ValueError(
            f"fit_rigid_transform: need two (n >= 3, 3) point sets, got {src.shape}, {dst.shape}"
        )
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    h = (src - mu_s).T @ (dst - mu_d)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, mu_d - mu_s @ rotation.T


def align_rigidly(
    shapes: ArrayLike, *, rigid_points: Sequence[int], iterations: int = 5
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Align ``(n_samples, n_points, 3)`` shapes on their rigid points.

    Returns
    -------
    aligned
        ``(n_samples, n_points, 3)`` aligned shapes.
    rotations
        ``(n_samples, 3, 3)`` applied rotations.
    translations
        ``(n_samples, 3)`` applied translations: ``aligned = shape @ R.T + t``.
    """
    data = np.asarray(shapes, dtype=np.float64)
    rigid = np.asarray(rigid_points, dtype=np.intp)
    if rigid.size < 3:
        raise ValueError("align_rigidly: need at least 3 rigid points")
    frame = data[:, rigid].mean(axis=0)
    reference = frame.copy()
    rotations = np.tile(np.eye(3), (len(data), 1, 1))
    translations = np.zeros((len(data), 3))
    for _ in range(iterations):
        for k in range(len(data)):
            rotations[k], translations[k] = fit_rigid_transform(data[k, rigid], reference)
        aligned_rigid = np.einsum("kij,kpj->kpi", rotations, data[:, rigid]) + translations[:, None]
        mean = aligned_rigid.mean(axis=0)
        r, t = fit_rigid_transform(mean, frame)  # keep the input's frame
        reference = mean @ r.T + t
    aligned = np.einsum("kij,kpj->kpi", rotations, data) + translations[:, None]
    return aligned, rotations, translations
