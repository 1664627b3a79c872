"""Quantisation of parameter frames: steps derived from the speaker model.

The steps make the reconstructed 3D points' quantisation error at most 0.005 cm RMS (uniform
quantisation, error variance ``step^2 / 12``, independent errors):

- ``alpha_k``: ``0.004 * sqrt(12 / K) / rms_k`` where ``rms_k`` is the RMS over points of the
  3D length of mode ``k`` (cm per unit): the K articulatory parameters share 0.004 cm;
- translation: 0.004 cm per axis (0.002 cm RMS in 3D);
- rotation vector: ``0.002 * sqrt(6 / mean |X0|^2)`` rad (0.002 cm RMS over the points);

so the total is ``sqrt(0.004^2 + 0.002^2 + 0.002^2) = 0.0049`` cm. Each step is rounded *down*
to 3 significant digits. The build stores the steps in the speaker contract (:mod:`proto.contract`),
which both ends of a stream hold (the key frame names the model version), so they never have to
be recomputed or sent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.fap import AU_RAD, FAP_BY_NUMBER, ROTATION_FAPS, FapMapping, euler_jacobian_at_zero, fap_limits
from proto.parameters import FaceParameters

F64 = NDArray[np.float64]

__all__ = [
    "ALPHA_BUDGET_CM",
    "FAP_PREDICTOR_SHIFT",
    "FapPredictor",
    "dequantise",
    "derive_steps",
    "fap_predictor",
    "quantise",
]

#: Fixed-point fraction bits of :class:`FapPredictor` weights.
FAP_PREDICTOR_SHIFT = 16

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


def quantise(parameters: FaceParameters, *, steps: Sequence[float]) -> tuple[int, ...]:
    """Integers ``round(value / step)`` of ``[alpha, t, r]`` (what the wire carries).

    Raises
    ------
    ValueError
        A step count other than ``n_alpha + 6``.
    """
    values = parameters.vector
    if values.size != len(steps):
        raise ValueError(f"{values.size} values for {len(steps)} steps")
    return tuple(int(v) for v in np.rint(values / np.asarray(steps)))


def dequantise(values: Sequence[int], steps: Sequence[float]) -> FaceParameters:
    """The :class:`~proto.parameters.FaceParameters` of quantised integers (``value * step``)."""
    return FaceParameters.from_vector(
        np.asarray(values, dtype=np.float64) * np.asarray(steps, dtype=np.float64)
    )


@dataclass(frozen=True, slots=True)
class FapPredictor:
    """The model's FAPs of a frame's own quantised values, in integers (wire v2, ``SPEC.md``
    section 6.4), so that every decoder predicts the FAP section bit for bit.

    ``pred_k = clamp((sum_j weights[k][j] * q_j + bias[k] + 2^(shift - 1)) >> shift, low_k,
    high_k)`` with ``>>`` the floor shift, ``q`` the frame's ``n_alpha + 6`` quantised values,
    and ``[low_k, high_k] = [0 or -I max, I max]`` of FAP ``numbers[k]`` (quantised units).

    Attributes
    ----------
    numbers
        FAP numbers, ascending.
    weights
        ``len(numbers)`` rows of ``n_alpha + 6`` integers.
    bias
        ``len(numbers)`` integers.
    shift
        Fraction bits.
    """

    numbers: tuple[int, ...]
    weights: tuple[tuple[int, ...], ...]
    bias: tuple[int, ...]
    shift: int = FAP_PREDICTOR_SHIFT

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.numbers) or len(self.bias) != len(self.numbers):
            raise ValueError("FAP predictor: one row of weights and one bias per FAP")
        if len({len(row) for row in self.weights}) > 1:
            raise ValueError("FAP predictor: rows of different lengths")
        if not 0 < self.shift <= 30:
            raise ValueError("FAP predictor: shift must be 1 to 30")

    def predict(self, values: Sequence[int], numbers: Sequence[int]) -> tuple[int, ...]:
        """The predicted quantised FAPs ``numbers`` (a subset of :attr:`numbers`) of ``values``.

        Raises
        ------
        KeyError
            A FAP the predictor does not know.
        """
        index = {n: i for i, n in enumerate(self.numbers)}
        half = 1 << (self.shift - 1)
        out = []
        for number in numbers:
            i = index[number]
            total = sum(w * q for w, q in zip(self.weights[i], values, strict=True)) + self.bias[i]
            low, high = fap_limits(number)
            qp = FAP_BY_NUMBER[number].qp
            out.append(min(max((total + half) >> self.shift, low // qp), high // qp))
        return tuple(out)

    def to_json(self) -> dict[str, Any]:
        """The artifact's JSON form (``contract.fap_predictor``)."""
        return {
            "numbers": list(self.numbers),
            "weights": [list(r) for r in self.weights],
            "bias": list(self.bias),
            "shift": self.shift,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> FapPredictor:
        """Parse :meth:`to_json`'s form (``ValueError`` naming what is wrong)."""
        try:
            return cls(
                numbers=tuple(int(n) for n in data["numbers"]),
                weights=tuple(tuple(int(w) for w in row) for row in data["weights"]),
                bias=tuple(int(b) for b in data["bias"]),
                shift=int(data["shift"]),
            )
        except KeyError as exc:
            raise ValueError(f"fap_predictor: missing field {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"fap_predictor: malformed ({exc})") from None


def fap_predictor(mapping: FapMapping, steps: Sequence[float]) -> FapPredictor:
    """The integer :class:`FapPredictor` of a model's FAP map and quantisation steps: translational
    FAPs ``M (alpha - alpha_n) / QP`` exactly linear; head FAPs 48-50 their small-angle
    linearisation in the rotation vector (the wire codes the rest as a residual)."""
    k = mapping.neutral_alpha.size
    if len(steps) != k + 6:
        raise ValueError(f"{len(steps)} steps for {k} parameters")
    scale = float(1 << FAP_PREDICTOR_SHIFT)
    step = np.asarray(steps, dtype=np.float64)
    rows: dict[int, tuple[F64, float]] = {}
    matrix = np.asarray(mapping.matrix)
    for i, number in enumerate(mapping.numbers):
        qp = FAP_BY_NUMBER[number].qp
        row = np.zeros(k + 6)
        row[:k] = matrix[i] * step[:k] / qp
        rows[number] = (row, float(-matrix[i] @ mapping.neutral_alpha / qp))
    jacobian = euler_jacobian_at_zero()
    for i, number in enumerate(ROTATION_FAPS):
        row = np.zeros(k + 6)
        row[k + 3 :] = jacobian[i] * step[k + 3 :] / (AU_RAD * FAP_BY_NUMBER[number].qp)
        rows[number] = (row, 0.0)
    numbers = tuple(sorted(rows))
    return FapPredictor(
        numbers=numbers,
        weights=tuple(tuple(int(round(w * scale)) for w in rows[n][0]) for n in numbers),
        bias=tuple(int(round(rows[n][1] * scale)) for n in numbers),
    )
