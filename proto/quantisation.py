"""Quantisation of parameter frames: steps derived from the speaker model.

The steps make the reconstructed 3D points' quantisation error at most 0.005 cm RMS (uniform
quantisation, error variance ``step^2 / 12``, independent errors):

- ``alpha_k``: ``0.004 * sqrt(12 / K) / rms_k`` where ``rms_k`` is the RMS over points of the
  3D length of mode ``k`` (cm per unit): the K articulatory parameters share 0.004 cm;
- translation: 0.004 cm per axis (0.002 cm RMS in 3D);
- rotation vector: ``0.002 * sqrt(6 / mean |X0|^2)`` rad (0.002 cm RMS over the points);

so the total is ``sqrt(0.004^2 + 0.002^2 + 0.002^2) = 0.0049`` cm. Each step is rounded *down*
to 3 significant digits. The build stores the steps in the artifact (``metadata["wire"]``),
which both ends of a stream hold (the key frame names the model version), so they never have to
be recomputed or sent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.artifact import SpeakerModel

F64 = NDArray[np.float64]

__all__ = ["ALPHA_BUDGET_CM", "dequantise", "derive_steps", "quantisation_steps", "quantise"]

ALPHA_BUDGET_CM = 0.004
TRANSLATION_STEP_CM = 0.004
ROTATION_BUDGET_CM = 0.002


def _round_down(value: float) -> float:
    exponent = math.floor(math.log10(value)) - 2
    return math.floor(value / 10.0**exponent) * 10.0**exponent


def derive_steps(*, X0: ArrayLike, M_X: ArrayLike) -> tuple[float, ...]:
    """The ``K + 6`` steps (alpha, t in cm, r in rad) of a geometric model (module docstring)."""
    modes = np.asarray(M_X, dtype=np.float64)
    k = modes.shape[2]
    rms = np.sqrt((modes**2).sum(axis=1).mean(axis=0))
    alpha = [ALPHA_BUDGET_CM * math.sqrt(12.0 / k) / max(float(v), 1e-9) for v in rms]
    radius2 = float((np.asarray(X0, dtype=np.float64) ** 2).sum(axis=1).mean())
    rotation = ROTATION_BUDGET_CM * math.sqrt(6.0 / max(radius2, 1e-9))
    return tuple(
        _round_down(s)
        for s in (
            *alpha,
            TRANSLATION_STEP_CM,
            TRANSLATION_STEP_CM,
            TRANSLATION_STEP_CM,
            rotation,
            rotation,
            rotation,
        )
    )


def quantisation_steps(model: SpeakerModel) -> tuple[float, ...]:
    """The model's stored steps (``metadata["wire"]["steps"]``), or derived ones."""
    wire = model.metadata.get("wire")
    if isinstance(wire, dict) and "steps" in wire and len(wire["steps"]) == model.n_params + 6:
        return tuple(float(s) for s in wire["steps"])
    return derive_steps(X0=model.X0, M_X=model.M_X)


def quantise(
    *, alpha: ArrayLike, translation: ArrayLike, rotation: ArrayLike, steps: Sequence[float]
) -> tuple[int, ...]:
    """Integers ``round(value / step)`` for ``[alpha, t, r]``."""
    values = np.concatenate([np.ravel(alpha), np.ravel(translation), np.ravel(rotation)]).astype(np.float64)
    if values.size != len(steps):
        raise ValueError(f"{values.size} values for {len(steps)} steps")
    return tuple(int(v) for v in np.rint(values / np.asarray(steps)))


def dequantise(values: Sequence[int], steps: Sequence[float]) -> tuple[F64, F64, F64]:
    """``(alpha, t, r)`` from quantised integers."""
    v = np.asarray(values, dtype=np.float64) * np.asarray(steps, dtype=np.float64)
    k = len(v) - 6
    return v[:k], v[k : k + 3], v[k + 3 :]
