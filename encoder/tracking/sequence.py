"""Tracking a stream of frames: temporal prediction, confidence and failure recovery.

:class:`Tracker` is stateless (one frame, one start). :class:`SequenceTracker` holds the little
state a live stream needs: the last two answers (for the damped constant-velocity start, which
uses past answers only and so adds no latency) and the last *good* answer (confidence at or above
``min_confidence``). When a frame's confidence falls below that threshold the tracker
re-initialises: coarse-to-fine from the starts (the last good answer, the neutral posture at the
last good pose, the neutral posture at the enrolment's mean pose) and keeps the one with the
lowest data term. The search is spread over frames (``recovery_starts_per_frame``, 1 in the
product): each frame tries the next start in turn, so that no frame costs more than one
coarse-to-fine fit on top of the ordinary one, and all starts have been tried within 3 frames;
while the face is lost the ordinary fit is skipped (recovery start 1 is the same start,
coarse to fine) and the frame is published held. The per-frame :class:`StreamTrackResult` says
whether it re-initialised, whether that recovered the face, and whether the face is lost; while
it is lost the next frame starts again from the last good answer, never from the lost one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from encoder.appearance.local import LocalAppearance
from encoder.appearance.training import TRACKING_LADDER
from encoder.tracking.solvers import LevenbergMarquardtOptions
from encoder.tracking.tracker import (
    CoarseToFineTracker,
    FaceParameters,
    Tracker,
    TrackResult,
    predict_start,
)
from proto.artifact import SpeakerModel

__all__ = [
    "PRODUCT_TRACKER_OPTIONS",
    "StreamTrackResult",
    "product_tracker_options",
    "SequenceTracker",
    "coarse_to_fine_slots",
    "recovery_stages",
    "stream_tracker",
]

#: How the product's trackers differ from the paper's (each measured on the development speakers
#: of the family, ``make bench-speakers`` reports the ablation on the test speakers):
#: ``weighted``: residuals divided by their training standard deviation per point and component
#: (Gaussian maximum likelihood). Unweighted, the high-variance lip descriptors dominate and LM
#: started at the truth slides to a pose 0.6 degrees and 1 mm off where the unweighted cost is
#: half that at the truth (dev-1002: 0.038 -> 0.133 cm; weighted 0.078); over 120 frames of the 4
#: development speakers 0.172 -> 0.068 cm mean, p95 0.39 -> 0.12 cm (150 points).
#: ``lm_options``: LM stops at relative changes of 1e-4 instead of 1e-6: the same accuracy to
#: 0.0001 cm on the development speakers (150 frames each: 0.0579 cm both) in about two thirds
#: of the time (17.7 against 27.3 ms per frame, median over the speakers, one run).
PRODUCT_TRACKER_OPTIONS: dict[str, Any] = {
    "weighted": True,
    "lm_options": LevenbergMarquardtOptions(xtol=1e-4, ftol=1e-4),
}


def product_tracker_options(appearance: LocalAppearance) -> dict[str, Any]:
    """The product's tracker options for one speaker's la_lin: :data:`PRODUCT_TRACKER_OPTIONS`
    with the weighting the enrolment chose for this speaker when it recorded one
    (``appearance.weighted``; the articulatory prior's weight comes from
    ``appearance.prior_factor`` in :class:`~encoder.tracking.tracker.Tracker`)."""
    if appearance.weighted is None:
        return dict(PRODUCT_TRACKER_OPTIONS)
    return {**PRODUCT_TRACKER_OPTIONS, "weighted": appearance.weighted}


#: The LM settings of each coarse-to-fine re-initialisation stage: a bounded budget of 15
#: evaluations, so that a recovery start costs at most 3 x 15 (issue 13: the frame's p99 within
#: 10 ms); the next frame's ordinary fit refines what a recovered frame's last stage left.
#: Measured on the 4 development speakers with injected loss: 20 evaluations at tolerance 1e-3
#: p99 9.0-13.7 ms, 15 at 1e-4 7.0-8.0 ms, recovery 0 frames and the same RMS (to 0.0001 cm)
#: both ways, against 60 unbounded evaluations: p99 14-20 ms.
RECOVERY_LM_OPTIONS = LevenbergMarquardtOptions(xtol=1e-4, ftol=1e-4, max_evaluations=15)


@dataclass(frozen=True, slots=True)
class StreamTrackResult:
    """One frame of a stream.

    Attributes
    ----------
    result
        The answer kept for this frame (from the ordinary fit, or from re-initialisation).
    reinitialised
        The ordinary fit's confidence was below the threshold, so re-initialisation ran.
    recovered
        Re-initialisation ran and its answer is above the threshold.
    lost
        The kept answer is below the threshold (the face is not tracked in this frame).
    n_evaluations
        All evaluations spent on the frame (ordinary fit plus every re-initialisation start).
    held
        What to publish for a lost frame: the last good answer of the stream (the neutral
        posture before any); ``None`` when the frame is tracked.
    """

    result: TrackResult
    reinitialised: bool
    recovered: bool
    lost: bool
    n_evaluations: int
    held: FaceParameters | None = None

    @property
    def published(self) -> FaceParameters:
        """The parameters to publish: the fit, or the held posture of a lost frame (a lost
        frame is never published as if it were tracked)."""
        return self.held if self.held is not None else self.result.parameters

    @property
    def parameters(self) -> FaceParameters:
        return self.result.parameters

    @property
    def confidence(self) -> float:
        return self.result.confidence


class SequenceTracker:
    """Frame-to-frame tracking with prediction and re-initialisation.

    Parameters
    ----------
    tracker
        The per-frame tracker (typically la_lin with ``solver="lm"``).
    neutral
        The neutral posture at the enrolment's mean pose: the first frame's start and one of the
        re-initialisation starts.
    recovery
        The coarse-to-fine tracker used to re-initialise; ``None`` disables recovery.
    min_confidence
        Below this a frame is re-initialised (and, if that fails, reported lost).
    predict
        Start each frame from the damped constant-velocity prediction instead of the previous answer.
    damping
        Of the prediction (see :func:`predict_start`).
    recovery_starts_per_frame
        Re-initialisation starts tried per frame (the next ones on the following frames);
        ``None`` tries them all in the frame that lost the face.
    """

    def __init__(
        self,
        tracker: Tracker,
        *,
        neutral: FaceParameters,
        recovery: CoarseToFineTracker | None = None,
        min_confidence: float = 0.3,
        predict: bool = True,
        damping: float = 0.5,
        recovery_starts_per_frame: int | None = 1,
    ) -> None:
        if not 0.0 < min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in (0, 1], got {min_confidence}")
        if recovery_starts_per_frame is not None and recovery_starts_per_frame < 1:
            raise ValueError(f"recovery_starts_per_frame must be at least 1, got {recovery_starts_per_frame}")
        self.recovery_starts_per_frame = recovery_starts_per_frame
        self.tracker = tracker
        self.recovery = recovery
        self.neutral = neutral
        self.min_confidence = min_confidence
        self.predict = predict
        self.damping = damping
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next frame starts from the neutral posture."""
        self._previous: FaceParameters | None = None
        self._before: FaceParameters | None = None
        self._last_good: FaceParameters | None = None
        self._recovering = False  # the last frame was lost: go on with the recovery starts
        self._next_start = 0

    def _start(self) -> FaceParameters:
        if self._previous is None:
            return self._last_good or self.neutral
        if self.predict:
            return predict_start(self._previous, self._before, damping=self.damping)
        return self._previous

    def _recovery_starts(self) -> list[FaceParameters]:
        starts = [self.neutral]
        good = self._last_good
        if good is not None:
            starts = [
                good,
                FaceParameters(
                    alpha=self.neutral.alpha, translation=good.translation, rotation=good.rotation
                ),
                self.neutral,
            ]
        return starts

    def track(self, image: ArrayLike) -> StreamTrackResult:
        """Track the next frame of the stream (RGB ``(height, width, 3)``)."""
        frame = np.asarray(image)
        result: TrackResult | None = None
        evaluations = 0
        spread = self.recovery_starts_per_frame is not None
        if not (self._recovering and self.recovery is not None):
            result = self.tracker.track(frame, start=self._start())
            evaluations = result.n_evaluations
        reinitialised = recovered = False
        # Spread: the frame whose ordinary fit failed is published held, and the starts are
        # tried from the next frame on (so that no frame pays for both).
        failed_now = result is not None and result.confidence < self.min_confidence
        if self.recovery is not None and (result is None or (failed_now and not spread)):
            reinitialised = True
            starts = self._recovery_starts()
            budget = self.recovery_starts_per_frame
            if budget is None:
                budget, self._next_start = len(starts), 0
            for _ in range(budget):
                start = starts[self._next_start % len(starts)]
                self._next_start += 1
                candidate = self.recovery.track(frame, start=start)
                evaluations += candidate.n_evaluations
                if result is None or candidate.data_cost < result.data_cost:
                    result = candidate
                if candidate.confidence >= self.min_confidence:
                    break  # good enough: spend no more of the frame's budget
            recovered = result is not None and result.confidence >= self.min_confidence
        assert result is not None
        lost = result.confidence < self.min_confidence
        if lost:
            # Do not extrapolate from a lost answer: the next frame starts from the last good one.
            self._previous = self._before = None
            self._recovering = True
        else:
            self._before, self._previous = self._previous, result.parameters
            self._last_good = result.parameters
            self._recovering, self._next_start = False, 0
        return StreamTrackResult(
            result=result,
            reinitialised=reinitialised,
            recovered=recovered,
            lost=lost,
            n_evaluations=evaluations,
            held=(self._last_good or self.neutral) if lost else None,
        )


def coarse_to_fine_slots() -> list[str]:
    """The slots of :data:`TRACKING_LADDER`, coarsest first (the re-initialisation order)."""
    return sorted(TRACKING_LADDER, key=lambda slot: -TRACKING_LADDER[slot])


def recovery_stages(
    model: SpeakerModel, ladder: Mapping[str, LocalAppearance], *, solver: str = "lm", **options: Any
) -> list[Tracker]:
    """The re-initialisation's coarse-to-fine trackers over the ladder (coarsest first), each
    with :data:`RECOVERY_LM_OPTIONS`; ``options`` are the frame tracker's (weighting, ...)."""
    options = {**options, "lm_options": RECOVERY_LM_OPTIONS}
    return [Tracker(model, ladder[s], solver=solver, **options) for s in coarse_to_fine_slots()]


def stream_tracker(
    model: SpeakerModel,
    ladder: Mapping[str, LocalAppearance],
    *,
    neutral: FaceParameters,
    solver: str = "lm",
    min_confidence: float = 0.3,
    predict: bool = True,
    **tracker_options: Any,
) -> SequenceTracker:
    """The product's stream tracker from the slots of :data:`TRACKING_LADDER`: la_lin at the
    finest scale frame to frame, coarse-to-fine over all scales to re-initialise, with
    :func:`product_tracker_options` (``tracker_options`` override them: ``weighted=False`` is
    the paper's objective)."""
    missing = [slot for slot in TRACKING_LADDER if slot not in ladder]
    if missing:
        raise ValueError(f"tracking ladder lacks the appearance slots {missing}")
    options = {**product_tracker_options(ladder["la_lin"]), **tracker_options}
    return SequenceTracker(
        Tracker(model, ladder["la_lin"], solver=solver, **options),
        neutral=neutral,
        recovery=CoarseToFineTracker.from_stages(recovery_stages(model, ladder, solver=solver, **options)),
        min_confidence=min_confidence,
        predict=predict,
    )
