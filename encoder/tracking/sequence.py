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

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from encoder.tracking.tracker import (
    CoarseToFineTracker,
    FaceParameters,
    Tracker,
    TrackResult,
    predict_start,
)

__all__ = ["SequenceTracker", "StreamTrackResult"]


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
        The per-frame tracker (typically la_lin with Levenberg-Marquardt).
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
