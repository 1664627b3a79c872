"""The product's tracker, built one way: :class:`TrackerSettings` and :func:`product_tracker`.

The encoder, the enrolment's quality gate and the benchmarks all build their trackers here:
:func:`product_tracker` for a stream (la_lin frame to frame at the finest scale of the tracking
ladder, coarse to fine over the ladder to re-initialise), :func:`frame_tracker` for one frame
from a given start (the enrolment's held-out criterion, the objective-bias figures) and
:func:`coarse_to_fine_tracker` for one frame from far (the gate's self-fit). What differs from
the paper's tracker is a field of :class:`TrackerSettings`, with the reason beside it; the
speaker-specific part (the la_lin's points, scale, prior weight and weighting) comes from the
model, chosen at enrolment (:func:`encoder.modelling.speaker.choose_tracking_settings`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from encoder.appearance.local import LocalAppearance
from encoder.appearance.texture import TextureAppearance
from encoder.appearance.training import TRACKING_LADDER
from encoder.tracking.sequence import SequenceTracker
from encoder.tracking.solvers import LevenbergMarquardt, LevenbergMarquardtOptions, Solver
from encoder.tracking.tracker import CoarseToFineTracker, FaceParameters, Tracker
from proto.artifact import SpeakerModel
from proto.speaker import neutral_posture

__all__ = [
    "APPEARANCE_SLOTS",
    "FRAME_LM_OPTIONS",
    "RECOVERY_LM_OPTIONS",
    "TrackerSettings",
    "coarse_to_fine_slots",
    "coarse_to_fine_tracker",
    "frame_tracker",
    "product_tracker",
    "tracking_ladder",
]

#: The appearance slots a stream can be tracked with (``facecodec-encoder --appearance``).
APPEARANCE_SLOTS = ("la_lin", "tex_lin", "tex_cst")

#: The frame fit's Levenberg-Marquardt: it stops at relative changes of 1e-4 instead of 1e-6, the
#: same accuracy to 0.0001 cm on the family's development speakers in about two thirds of the
#: time (docs/evaluation.md).
FRAME_LM_OPTIONS = LevenbergMarquardtOptions(xtol=1e-4, ftol=1e-4)
#: Each coarse-to-fine re-initialisation stage: a bounded budget of 15 evaluations, so that a
#: recovery start costs at most 3 x 15 and the frame's p99 stays within 10 ms; the next frame's
#: ordinary fit refines what a recovered frame's last stage left.
RECOVERY_LM_OPTIONS = LevenbergMarquardtOptions(xtol=1e-4, ftol=1e-4, max_evaluations=15)


def _frame_solver() -> Solver:
    return LevenbergMarquardt(FRAME_LM_OPTIONS)


def _recovery_solver() -> Solver:
    return LevenbergMarquardt(RECOVERY_LM_OPTIONS)


@dataclass(frozen=True, slots=True)
class TrackerSettings:
    """How the product tracks, beyond what the speaker model carries.

    Attributes
    ----------
    weighted
        Local-appearance residuals divided by their training spread per point and component
        (Gaussian maximum likelihood): unweighted, the high-variance lip descriptors dominate
        and LM started at the truth slides away from it. :meth:`for_appearance` takes the
        enrolment's choice for the speaker.
    pose_prior_weight
        The head-pose prior's weight (0: none; the paper has none).
    frame_solver
        The frame-to-frame fit's solver (Levenberg-Marquardt, :data:`FRAME_LM_OPTIONS`).
    recovery_solver
        Each re-initialisation stage's solver (:data:`RECOVERY_LM_OPTIONS`).
    min_confidence
        Below this a frame is re-initialised, and reported lost if that fails.
    predict
        Start each frame from the damped constant-velocity prediction.
    """

    weighted: bool = True
    pose_prior_weight: float = 0.0
    frame_solver: Solver = field(default_factory=_frame_solver)
    recovery_solver: Solver = field(default_factory=_recovery_solver)
    min_confidence: float = 0.3
    predict: bool = True

    @classmethod
    def for_appearance(cls, appearance: LocalAppearance, **changes: Any) -> TrackerSettings:
        """The product's settings for a speaker's fine la_lin: its enrolment's weighting when it
        recorded one (models before that were tracked weighted), then ``changes``."""
        weighted = True if appearance.weighted is None else appearance.weighted
        return replace(cls(weighted=weighted), **changes)


def coarse_to_fine_slots() -> list[str]:
    """The slots of :data:`~encoder.appearance.training.TRACKING_LADDER`, coarsest first (the
    re-initialisation order)."""
    return sorted(TRACKING_LADDER, key=lambda slot: -TRACKING_LADDER[slot])


def tracking_ladder(model: SpeakerModel) -> dict[str, LocalAppearance]:
    """The model's tracking-ladder slots, or a :class:`ValueError` naming what is missing."""
    missing = [slot for slot in TRACKING_LADDER if slot not in model.appearance]
    if missing:
        raise ValueError(
            f"the model lacks the tracking slots {missing} (it has {sorted(model.appearance) or 'none'}): "
            "it was not built by the enrolment service; enrol the speaker again to rebuild it"
        )
    return {slot: LocalAppearance.from_slot(model.appearance[slot]) for slot in TRACKING_LADDER}


def frame_tracker(
    model: SpeakerModel,
    appearance: LocalAppearance | TextureAppearance,
    settings: TrackerSettings,
    *,
    solver: Solver | None = None,
) -> Tracker:
    """One frame from a given start with ``settings`` (``solver``: instead of the frame solver;
    a texture is never weighted)."""
    return Tracker(
        model,
        appearance,
        solver=solver or settings.frame_solver,
        weighted=settings.weighted and isinstance(appearance, LocalAppearance),
        pose_prior_weight=settings.pose_prior_weight,
    )


def coarse_to_fine_tracker(
    model: SpeakerModel,
    ladder: Mapping[str, LocalAppearance],
    settings: TrackerSettings,
    *,
    solver: Solver | None = None,
) -> CoarseToFineTracker:
    """One frame from far: every slot of the ladder, coarsest first, each from the previous
    one's answer (``solver``: instead of the frame solver, e.g. the recovery's)."""
    return CoarseToFineTracker(
        [frame_tracker(model, ladder[slot], settings, solver=solver) for slot in coarse_to_fine_slots()]
    )


def product_tracker(
    model: SpeakerModel,
    *,
    appearance: str = "la_lin",
    ladder: Mapping[str, LocalAppearance] | None = None,
    settings: TrackerSettings | None = None,
    neutral: FaceParameters | None = None,
) -> SequenceTracker:
    """The stream tracker for ``appearance`` (one of :data:`APPEARANCE_SLOTS`), the product's.

    Frame to frame: la_lin at the ladder's finest scale, or the texture model (``tex_cst`` comes
    from the model's ``tex_lin`` slot, its ``I0`` with ``M_I = 0``, when the model has no slot of
    its own). Every slot re-initialises the same way when a frame's confidence drops: coarse to
    fine over the la_lin ladder (sigma 12, 6, then the fine scale), then, for a texture slot,
    the texture model from there.

    Parameters
    ----------
    model
        The speaker model.
    appearance
        The appearance slot to track with.
    ladder
        The tracking ladder (default: the model's slots; a benchmark may pass another).
    settings
        Default :meth:`TrackerSettings.for_appearance` of the ladder's fine la_lin.
    neutral
        Where a stream starts and re-initialisation's last start (default: the model's neutral
        posture at the enrolment's mean pose).
    """
    if appearance not in APPEARANCE_SLOTS:
        raise ValueError(f"--appearance: one of {', '.join(APPEARANCE_SLOTS)}, not {appearance!r}")
    if ladder is None:
        ladder = tracking_ladder(model)
    elif missing := [slot for slot in TRACKING_LADDER if slot not in ladder]:
        raise ValueError(f"tracking ladder lacks the appearance slots {missing}")
    if settings is None:
        settings = TrackerSettings.for_appearance(ladder["la_lin"])
    if neutral is None:
        neutral = FaceParameters.from_pose(*neutral_posture(model))
    recovery = [
        frame_tracker(model, ladder[slot], settings, solver=settings.recovery_solver)
        for slot in coarse_to_fine_slots()
    ]
    if appearance == "la_lin":
        fine = frame_tracker(model, ladder["la_lin"], settings)
    else:
        source = appearance if appearance in model.appearance else "tex_lin"
        if source not in model.appearance:
            raise ValueError(
                f"the model has no {appearance!r} or tex_lin appearance; enrol the speaker again"
            )
        texture = TextureAppearance.from_slot(model.appearance[source], triangles=model.triangles)
        if appearance == "tex_cst" and source == "tex_lin":
            texture = replace(texture, M_I=np.zeros_like(np.asarray(texture.M_I)))
        # The texture fit: Levenberg-Marquardt with finite differences at its default tolerances.
        fine = Tracker(model, texture, solver=LevenbergMarquardt())
        recovery.append(fine)
    return SequenceTracker(
        fine,
        neutral=neutral,
        recovery=CoarseToFineTracker(recovery),
        min_confidence=settings.min_confidence,
        predict=settings.predict,
    )
