"""What every end derives from a speaker model the same way: its neutral posture, its
quantisation steps, its FAP mapping and its FAP predictor (all from the model's
:class:`~proto.contract.SpeakerContract`, which every model has).

Pure: numpy and the standard library.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from proto.artifact import SpeakerModel
from proto.contact import lip_contact_pairs
from proto.fap import FapMapping, fap_mapping
from proto.quantisation import FapPredictor, fap_predictor

F64 = NDArray[np.float64]

__all__ = ["model_fap_mapping", "model_fap_predictor", "neutral_posture", "quantisation_steps"]


def neutral_posture(model: SpeakerModel) -> tuple[F64, F64]:
    """The model's neutral ``alpha`` ``(n_params,)`` and enrolment pose ``(6,)``: where tracking
    starts, where FAPs are zero, and the pose a FAP-driven delegate is shown in."""
    return np.array(model.contract.neutral_alpha), np.array(model.contract.neutral_pose)


def quantisation_steps(model: SpeakerModel) -> tuple[float, ...]:
    """The model's ``n_params + 6`` quantisation steps of ``[alpha, t, r]``
    (:mod:`proto.quantisation`)."""
    return model.contract.steps


def model_fap_mapping(model: SpeakerModel) -> FapMapping:
    """The :class:`~proto.fap.FapMapping` of a speaker model, with its training prior: the one
    every encoder, decoder and player of that model uses."""
    return fap_mapping(
        X0=model.X0,
        M_X=model.M_X,
        feature_points=model.feature_points,
        neutral_alpha=model.contract.neutral_alpha,
        given_fapu_cm=model.fapu_cm,
        alpha_training=model.alpha_training,
        contact=lip_contact_pairs(X0=model.X0, point_groups=model.point_groups),
    )


def model_fap_predictor(model: SpeakerModel) -> FapPredictor | None:
    """The model's stored FAP predictor (what every decoder of a v2 FAP section must use bit for
    bit), or one derived for a model built before it was stored; ``None`` when the model cannot
    give FAPs (a FAPU it lacks)."""
    if model.contract.fap_predictor is not None:
        return model.contract.fap_predictor
    try:
        return fap_predictor(model_fap_mapping(model), quantisation_steps(model))
    except ValueError:
        return None
