"""The speaker contract: what the encoder, the wire and every decoder of one speaker model agree on.

A :class:`~proto.artifact.SpeakerModel` always has one (artifact format 2 stores it in its
manifest; a format 1 artifact's is derived from its metadata when it is read).

Pure: numpy and the standard library.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array
from proto.quantisation import FapPredictor, derive_steps

F64 = NDArray[np.float64]

__all__ = ["CONTRACT_METADATA_KEYS", "DEFAULT_NEUTRAL_POSE", "SpeakerContract"]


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
