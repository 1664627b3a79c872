"""Guided PCA: the speaker's linear articulatory model ``X = X0 + M_X alpha`` (paper section 2.2,
eq. 2; method notes section 1.2).

At each step ``k`` a PCA is run on an *a-priori* subset ``S_k`` of the residual coordinates
(e.g. the jaw points' ``y`` and ``z``). Its first component, normalised to zero mean and unit
variance, is the parameter ``p_k`` over the training postures; the *whole* residual is regressed
on it, ``a_k = R^T p_k / (p_k^T p_k)``, and the prediction is subtracted, ``R <- R - p_k a_k^T``.
The loadings ``a_k`` are the columns of ``M_X``. Because each ``p_k`` is a combination of the
residual after the earlier steps, the parameters come out uncorrelated over the training set.

Pure numpy: no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array

FloatArray = NDArray[np.float64]

__all__ = ["DEFAULT_STEPS", "GuidedPCAModel", "GuidedStep", "fit_guided_pca"]

_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True, slots=True)
class GuidedStep:
    """One step of guided PCA.

    Attributes
    ----------
    name
        Parameter name (``jaw1``, ``lips1``, ...).
    groups
        Point groups whose coordinates form the subset ``S_k``.
    axes
        Which coordinates of those points (``"xyz"``, ``"yz"``, ...).
    sign_axis, sign
        Orientation: the mean loading of the subset points along ``sign_axis`` has the sign of
        ``sign`` (e.g. ``jaw1`` positive moves the jaw points down, ``+y``).
    """

    name: str
    groups: tuple[str, ...]
    axes: str
    sign_axis: str
    sign: int

    def __post_init__(self) -> None:
        if not self.axes or any(a not in _AXES for a in self.axes):
            raise ValueError(f"step {self.name}: axes must be letters of 'xyz', got {self.axes!r}")
        if self.sign_axis not in _AXES or self.sign not in (-1, 1):
            raise ValueError(f"step {self.name}: sign_axis must be x, y or z and sign +1 or -1")


DEFAULT_STEPS: tuple[GuidedStep, ...] = (
    GuidedStep("jaw1", ("jaw",), "yz", "y", +1),  # jaw opening: chin down
    GuidedStep("lips1", ("lips",), "xz", "z", -1),  # rounding: lips forward (protrusion)
    GuidedStep("lips2", ("lip_upper",), "xyz", "y", -1),  # upper lip raising
    GuidedStep("lips3", ("lip_lower",), "xyz", "y", -1),  # lower lip raising
    GuidedStep("jaw2", ("jaw",), "z", "z", -1),  # jaw advance: chin forward
    GuidedStep("lar1", ("throat",), "yz", "y", -1),  # larynx up
)


@dataclass(frozen=True, slots=True)
class GuidedPCAModel:
    """Result of :func:`fit_guided_pca`.

    Attributes
    ----------
    X0
        ``(n_points, 3)`` mean shape, cm.
    M_X
        ``(n_points, 3, n_params)`` loadings, cm per unit parameter.
    scores
        ``(n_samples, n_params)`` the guided-PCA parameters of the training shapes (zero mean,
        unit variance, uncorrelated). Not identical to the least-squares inversion of ``M_X``.
    variance_explained
        ``(n_params,)`` cumulative fraction of the total variance explained after each step.
    parameter_names
        Names of the steps.
    """

    X0: FloatArray
    M_X: FloatArray
    scores: FloatArray
    variance_explained: FloatArray
    parameter_names: tuple[str, ...]

    def __post_init__(self) -> None:
        n = np.asarray(self.X0).shape[0]
        k = len(self.parameter_names)
        object.__setattr__(self, "X0", frozen_array(self.X0, dtype=np.float64, shape=(n, 3), name="X0"))
        object.__setattr__(self, "M_X", frozen_array(self.M_X, dtype=np.float64, shape=(n, 3, k), name="M_X"))
        object.__setattr__(
            self,
            "scores",
            frozen_array(self.scores, dtype=np.float64, shape=(None, k), name="scores"),
        )
        object.__setattr__(
            self,
            "variance_explained",
            frozen_array(self.variance_explained, dtype=np.float64, shape=(k,), name="variance_explained"),
        )


def fit_guided_pca(
    shapes: ArrayLike,
    *,
    point_groups: Mapping[str, Sequence[int]],
    steps: Sequence[GuidedStep] = DEFAULT_STEPS,
) -> GuidedPCAModel:
    """Build the linear articulatory model from aligned training shapes by guided PCA.

    Parameters
    ----------
    shapes
        ``(n_samples, n_points, 3)`` head-frame training postures (visemes), cm.
    point_groups
        Group name -> point indices, naming the subsets used by ``steps``.
    steps
        The guided steps, in order (default :data:`DEFAULT_STEPS`).

    Returns
    -------
    GuidedPCAModel

    Raises
    ------
    ValueError
        Too few samples, an unknown group, an empty subset, or a subset with no variance left.
    """
    data = np.asarray(shapes, dtype=np.float64)
    if data.ndim != 3 or data.shape[2] != 3:
        raise ValueError(f"shapes: expected (n_samples, n_points, 3), got {data.shape}")
    n_samples, n_points, _ = data.shape
    if n_samples <= len(steps):
        raise ValueError(f"guided PCA needs more than {len(steps)} samples, got {n_samples}")
    if not np.all(np.isfinite(data)):
        raise ValueError("shapes: contains NaN or infinite values")
    flat = data.reshape(n_samples, n_points * 3)
    x0 = flat.mean(axis=0)
    residual = flat - x0
    total = float((residual**2).sum())
    if total <= 0:
        raise ValueError("shapes: the training postures do not vary")
    loadings = np.zeros((n_points * 3, len(steps)))
    scores = np.zeros((n_samples, len(steps)))
    explained = np.zeros(len(steps))
    for k, step in enumerate(steps):
        columns = _subset_columns(step, point_groups, n_points)
        sub = residual[:, columns]
        _, singular, vt = np.linalg.svd(sub, full_matrices=False)
        if singular[0] <= 1e-12 * np.sqrt(total):
            raise ValueError(f"step {step.name}: no variance left in its subset")
        p = sub @ vt[0]
        p = p - p.mean()
        p = p / p.std()
        a = residual.T @ p / (p @ p)
        sign_cols = columns[columns % 3 == _AXES[step.sign_axis]]
        if sign_cols.size == 0:
            sign_cols = np.array([c - c % 3 + _AXES[step.sign_axis] for c in columns])
        if np.sign(a[sign_cols].mean()) != step.sign:
            p, a = -p, -a
        residual = residual - np.outer(p, a)
        loadings[:, k] = a
        scores[:, k] = p
        explained[k] = 1.0 - float((residual**2).sum()) / total
    return GuidedPCAModel(
        X0=x0.reshape(n_points, 3),
        M_X=loadings.reshape(n_points, 3, len(steps)),
        scores=scores,
        variance_explained=explained,
        parameter_names=tuple(s.name for s in steps),
    )


def _subset_columns(step: GuidedStep, groups: Mapping[str, Sequence[int]], n_points: int) -> NDArray[np.intp]:
    indices: set[int] = set()
    for group in step.groups:
        if group not in groups:
            raise ValueError(f"step {step.name}: unknown point group {group!r}")
        indices.update(int(i) for i in groups[group])
    if not indices:
        raise ValueError(f"step {step.name}: its point groups are empty")
    if min(indices) < 0 or max(indices) >= n_points:
        raise ValueError(f"step {step.name}: point index out of range")
    points = np.array(sorted(indices))
    axes = np.array([_AXES[a] for a in step.axes])
    columns: NDArray[np.intp] = (points[:, None] * 3 + axes[None, :]).ravel()
    return columns
