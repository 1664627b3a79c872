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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array
from proto.fap import AU_RAD, FAP_BY_NUMBER, ROTATION_FAPS, FapMapping, euler_jacobian_at_zero, fap_limits
from proto.parameters import FaceParameters

if TYPE_CHECKING:
    from proto.artifact import SpeakerModel

F64 = NDArray[np.float64]

__all__ = [
    "ALPHA_BUDGET_CM",
    "CONTRACT_METADATA_KEYS",
    "DEFAULT_NEUTRAL_POSE",
    "SpeakerContract",
    "FAP_PREDICTOR_SHIFT",
    "FapPredictor",
    "dequantise",
    "derive_steps",
    "fap_predictor",
    "model_fap_predictor",
    "quantisation_steps",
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


def quantisation_steps(model: SpeakerModel) -> tuple[float, ...]:
    """The model's quantisation steps (its :class:`SpeakerContract`): the one accessor."""
    assert model.contract is not None  # set by SpeakerModel.__post_init__
    return model.contract.steps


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


def model_fap_predictor(model: SpeakerModel) -> FapPredictor | None:
    """The model's stored FAP predictor (its contract's: what every decoder of a v2 FAP section
    must use bit for bit), or one derived for a model built before it was stored; ``None`` when
    the model cannot give FAPs (a FAPU it lacks)."""
    from proto.fap import model_fap_mapping

    assert model.contract is not None
    if model.contract.fap_predictor is not None:
        return model.contract.fap_predictor
    try:
        return fap_predictor(model_fap_mapping(model), quantisation_steps(model))
    except ValueError:
        return None


#: The enrolment pose of models that stored none (format 1 artifacts of early builds).
DEFAULT_NEUTRAL_POSE = (0.0, -2.0, 28.0, 0.0, 0.0, 0.0)
#: Where format 1 artifacts kept the contract, in their metadata.
CONTRACT_METADATA_KEYS = ("neutral_alpha", "neutral_pose", "pose_std", "wire")


@dataclass(frozen=True, slots=True)
class SpeakerContract:
    """What the encoder, the wire and every decoder of one speaker model agree on.

    Artifact format 2 stores it typed (manifest ``contract``); format 1 artifacts kept it in
    their metadata (``neutral_alpha``, ``neutral_pose``, ``pose_std``, ``wire.steps``) and get it
    derived there (:meth:`from_metadata`), keeping their version id.

    Attributes
    ----------
    neutral_alpha
        ``(n_params,)`` the rest posture: where tracking starts and FAPs are zero.
    neutral_pose
        ``(6,)`` the enrolment mean pose ``[t (cm), r (rotation vector, rad)]``.
    steps
        ``n_params + 6`` quantisation steps of ``[alpha, t, r]`` (module docstring).
    pose_std
        ``(6,)`` spread of the enrolment poses, or ``None`` (models built before it was kept).
    fap_predictor
        The integer FAP predictor of wire v2 FAP sections, or ``None``.
    """

    neutral_alpha: F64
    neutral_pose: F64
    steps: tuple[float, ...]
    pose_std: F64 | None = None
    fap_predictor: FapPredictor | None = None

    def __post_init__(self) -> None:
        a = frozen_array(self.neutral_alpha, dtype=np.float64, shape=(None,), name="neutral_alpha")
        object.__setattr__(self, "neutral_alpha", a)
        object.__setattr__(
            self,
            "neutral_pose",
            frozen_array(self.neutral_pose, dtype=np.float64, shape=(6,), name="neutral_pose"),
        )
        if self.pose_std is not None:
            std = frozen_array(self.pose_std, dtype=np.float64, shape=(6,), name="pose_std")
            object.__setattr__(self, "pose_std", std)
        steps = tuple(float(x) for x in self.steps)
        if len(steps) != a.size + 6 or not all(math.isfinite(x) and x > 0 for x in steps):
            raise ValueError(f"steps: {a.size + 6} positive numbers expected, got {list(steps)}")
        object.__setattr__(self, "steps", steps)
        if self.fap_predictor is not None and {len(r) for r in self.fap_predictor.weights} != {a.size + 6}:
            raise ValueError("fap_predictor: rows must have n_params + 6 weights")

    def to_json(self) -> dict[str, Any]:
        """The manifest's ``contract`` object (artifact format 2)."""
        out: dict[str, Any] = {
            "neutral_alpha": [round(float(x), 9) for x in self.neutral_alpha],
            "neutral_pose": [round(float(x), 9) for x in self.neutral_pose],
            "steps": list(self.steps),
        }
        if self.pose_std is not None:
            out["pose_std"] = [round(float(x), 9) for x in self.pose_std]
        if self.fap_predictor is not None:
            out["fap_predictor"] = self.fap_predictor.to_json()
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SpeakerContract:
        """Parse :meth:`to_json`'s form.

        Raises
        ------
        ValueError
            A missing or malformed field (named).
        """
        if not isinstance(data, Mapping):
            raise ValueError("contract must be an object")
        unknown = set(data) - {"neutral_alpha", "neutral_pose", "steps", "pose_std", "fap_predictor"}
        if unknown:
            raise ValueError(f"contract: unknown fields {sorted(unknown)}")
        try:
            predictor = data.get("fap_predictor")
            return cls(
                neutral_alpha=np.asarray(data["neutral_alpha"], dtype=np.float64),
                neutral_pose=np.asarray(data["neutral_pose"], dtype=np.float64),
                steps=tuple(float(x) for x in data["steps"]),
                pose_std=None
                if data.get("pose_std") is None
                else np.asarray(data["pose_std"], dtype=np.float64),
                fap_predictor=None if predictor is None else FapPredictor.from_json(predictor),
            )
        except KeyError as exc:
            raise ValueError(f"contract: missing field {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"contract: malformed ({exc})") from None

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, Any], *, X0: ArrayLike, M_X: ArrayLike) -> SpeakerContract:
        """The contract a format 1 artifact kept in its metadata (defaults for what early builds
        lacked: zeros, :data:`DEFAULT_NEUTRAL_POSE`, derived steps)."""
        k = np.asarray(M_X).shape[2]
        wire = metadata.get("wire")
        steps: Sequence[float] = derive_steps(X0=X0, M_X=M_X)
        predictor = None
        if isinstance(wire, Mapping):
            if isinstance(wire.get("steps"), list) and len(wire["steps"]) == k + 6:
                steps = wire["steps"]
            if isinstance(wire.get("fap_predictor"), Mapping):
                predictor = FapPredictor.from_json(wire["fap_predictor"])
        std = metadata.get("pose_std")
        return cls(
            neutral_alpha=np.asarray(metadata.get("neutral_alpha", np.zeros(k)), dtype=np.float64),
            neutral_pose=np.asarray(metadata.get("neutral_pose", DEFAULT_NEUTRAL_POSE), dtype=np.float64),
            steps=tuple(float(x) for x in steps),
            pose_std=None if std is None else np.asarray(std, dtype=np.float64),
            fap_predictor=predictor,
        )
