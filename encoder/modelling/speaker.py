"""The whole speaker-model build the service runs for an enrolment: geometry, appearance, quality.

:func:`build_speaker_model` turns a validated :class:`~encoder.corpus.EnrolmentCorpus` and its
decoded viseme images into a :class:`~proto.artifact.SpeakerModel` carrying

- the guided-PCA geometry (paper section 2, :func:`build_geometric_model`);
- the appearance slots the product uses: the tracking ladder ``la_lin``, ``la_lin_sigma6``,
  ``la_lin_sigma12`` (encoder) and ``tex_lin`` (decoder re-synthesis; its ``I0`` is tex_cst);
- ``metadata["quality"]``: the :class:`QualityReport`; the contract's ``neutral_pose`` (the
  mean enrolment pose, where tracking starts) and ``pose_std``.

A build whose report falls below :data:`QUALITY_THRESHOLDS` raises :class:`BuildQualityError`
naming every failed figure, rather than producing a model that tracks badly. Pure computation:
progress and cancellation come in as callbacks, no I/O here.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.appearance.local import (
    DEFAULT_PRIOR_FACTOR,
    LocalAppearance,
    descriptors_of_training_images,
    train_local_appearance,
)
from encoder.appearance.mouth import measure_interior_section, measure_mouth_colours, measure_teeth_edges
from encoder.appearance.texture import TextureAppearance, predicted_texture_samples, skin_detail
from encoder.appearance.training import (
    PRODUCT_DESCRIPTOR,
    TRACKING_LADDER,
    known_parameters,
    tracking_points,
    train_on_visemes,
    train_tracking_ladder,
)
from encoder.corpus import EnrolmentCorpus
from encoder.metrics import oracle_floor, parameters_error, rms_3d_error
from encoder.modelling.build import GeometryReport, build_geometric_model
from encoder.modelling.corpus_checks import CorpusChecks, check_corpus
from encoder.tracking.product import TrackerSettings, coarse_to_fine_tracker, frame_tracker
from encoder.tracking.tracker import FaceParameters
from proto.artifact import SpeakerModel
from proto.geometry import fit_alpha_least_squares, shape_from_alpha
from proto.texture_slot import BASE_TEXTURE_SIZE, SKIN_SLOT

__all__ = [
    "BuildCancelledError",
    "BuildQualityError",
    "QUALITY_THRESHOLDS",
    "QualityReport",
    "check_enrolment_corpus",
    "corpus_check_failures",
    "build_speaker_model",
]

SPEAKER_BUILDER_VERSION = "speaker-1"

#: Documented in docs/service.md. Set on the development speakers of both sources (the family's
#: ``dev-*`` and the hold-out generator's seeds 106-119; ``make bench-gate`` measures every
#: genuine and corrupted corpus of both): see the figures there.
QUALITY_THRESHOLDS: dict[str, float] = {
    "min_variance_explained": 0.90,
    "max_held_out_rms_cm": 0.10,
    "max_appearance_fit_rms_cm": 0.25,
    "max_alignment_offset_px": 6.0,
    "max_misaligned_images": 0.5,
    "min_sharpness": 0.47,
    # Right corpora of the development speakers: no checkable label disagrees; shuffled labels:
    # at least 5 of 14 (family) and 9 of 14 (outside). 0.15 lets two of 14 disagree.
    "max_label_disagreement": 0.15,
}
HELD_OUT_FOLDS = 5
#: The delegate's detail image takes no pixel within this distance of the mesh's projected edge
#: (px): its images are not pre-smoothed (the samples' texture keeps 1.5 x density + 2).
DETAIL_MARGIN_PX = 3.0

Progress = Callable[[str, float], None]


class BuildCancelledError(RuntimeError):
    """The build was cancelled between two steps."""


class BuildResourceError(RuntimeError):
    """A build stage is predicted to need more memory than the build's budget (before it starts)."""


class BuildQualityError(ValueError):
    """The model's quality report falls below the thresholds; ``report`` says by how much."""

    def __init__(self, reasons: Sequence[str], report: QualityReport) -> None:
        super().__init__("; ".join(reasons))
        self.reasons = tuple(reasons)
        self.report = report


def corpus_check_failures(checks: CorpusChecks | None, thresholds: Mapping[str, float]) -> list[str]:
    """The reasons the corpus checks (:mod:`encoder.modelling.corpus_checks`) fail
    ``thresholds`` (merged over :data:`QUALITY_THRESHOLDS`), each naming the likely cause and the
    remedy; empty when they pass or did not apply."""
    thresholds = {**QUALITY_THRESHOLDS, **thresholds}
    out: list[str] = []
    if checks is None:
        return out
    c = checks
    if c.alignment_offset_px is not None:
        dx, dy = c.alignment_offset_px
        if np.hypot(dx, dy) > thresholds["max_alignment_offset_px"]:
            out.append(
                f"the images do not line up with their points: the mouth opening fits the images best "
                f"{dx:+.0f} px, {dy:+.0f} px away (at most {thresholds['max_alignment_offset_px']:g} px "
                "expected); the images may be shifted or cropped, the camera intrinsics or the poses "
                "wrong, or the images of another speaker: check that each image was taken with its "
                "points and pose by the calibrated camera"
            )
    if c.misaligned_images is not None and c.misaligned_images > thresholds["max_misaligned_images"]:
        out.append(
            f"the images do not match their points one by one: in {c.misaligned_images:.0%} of the "
            "open-mouth visemes the mouth opening fits best somewhere else (at most "
            f"{thresholds['max_misaligned_images']:.0%} expected); the images may be of another speaker, "
            "paired with the wrong visemes, or taken with other intrinsics (a wrong focal length moves "
            "the mouth corners): check that each image shows this speaker in the posture of its own points"
        )
    if c.sharpness is not None and not c.sharpness >= thresholds["min_sharpness"]:
        out.append(
            f"the images are blurred: detail between 1 and 2 px around the mouth is {c.sharpness:.2f} "
            f"of the detail between 2 and 4 px (at least {thresholds['min_sharpness']:g} expected); focus "
            "the camera, shorten the exposure, or export the images without smoothing or resizing"
        )
    if c.labels_checked and c.label_violations / c.labels_checked > thresholds["max_label_disagreement"]:
        out.append(
            f"the viseme labels disagree with their points: {c.label_violations} of {c.labels_checked} "
            f"checkable labels (neutral, bilabials, 'a', 'i', rounded vowels) have the wrong lips, e.g. "
            f"{', '.join(c.label_examples)}; the labels may be shuffled against the points: check "
            "that each label is paired with its own points and image"
        )
    return out


def check_enrolment_corpus(corpus: EnrolmentCorpus, images: Sequence[ArrayLike]) -> CorpusChecks:
    """:func:`~encoder.modelling.corpus_checks.check_corpus` on a corpus's visemes and their
    decoded ``images`` (viseme order)."""
    v = corpus.visemes
    return check_corpus(
        images=images,
        points=v.points,
        poses=v.poses,
        labels=v.labels,
        intrinsics=corpus.intrinsics,
        point_groups=corpus.point_groups,
        feature_points=corpus.feature_points,
    )


@dataclass(frozen=True, slots=True)
class QualityReport:
    """Quality figures of one build (all errors are RMS 3D errors over all model points, cm).

    Attributes
    ----------
    parameter_names, variance_explained_per_parameter
        The guided steps and the fraction of the viseme variance each one adds.
    variance_explained
        Their total.
    training_rms_cm
        Reconstruction of the training visemes by least squares: the oracle floor on them.
    held_out_rms_cm
        Mean reconstruction error of visemes left out of the build (``HELD_OUT_FOLDS``-fold).
    appearance_fit_rms_cm, appearance_fit_max_cm
        la_lin tracking (LM, pose free, from the neutral posture at the image's pose) of every
        fifth enrolment image: whether the appearance model finds the face it was trained on.
    appearance_training_cost
        la_lin's data term at the known parameters (its confidence reference).
    sequence_oracle_floor_cm
        Oracle floor on each corpus sequence with complete ground truth.
    checks
        Whether images, points and labels belong together (:mod:`encoder.modelling.corpus_checks`).
    thresholds
        The thresholds this report was judged against.
    """

    parameter_names: tuple[str, ...]
    variance_explained_per_parameter: tuple[float, ...]
    variance_explained: float
    training_rms_cm: float
    held_out_rms_cm: float
    appearance_fit_rms_cm: float
    appearance_fit_max_cm: float
    appearance_training_cost: float
    sequence_oracle_floor_cm: dict[str, float]
    n_visemes: int
    checks: CorpusChecks | None = None
    thresholds: Mapping[str, float] = field(default_factory=lambda: dict(QUALITY_THRESHOLDS))

    def failures(
        self, thresholds: Mapping[str, float] | None = None, *, appearance: bool = True
    ) -> list[str]:
        """The reasons this report fails ``thresholds`` (its own by default; empty when it
        passes), each naming the likely cause and the remedy; the geometry and corpus checks only
        without ``appearance``."""
        thresholds = {**QUALITY_THRESHOLDS, **(self.thresholds if thresholds is None else thresholds)}
        out = corpus_check_failures(self.checks, thresholds)
        if self.variance_explained < thresholds["min_variance_explained"]:
            out.append(
                f"the geometric model explains {self.variance_explained:.1%} of the viseme variance, "
                f"below {thresholds['min_variance_explained']:.0%}; the points may be noisy or not "
                "rigidly registered to the skull: check the capture's 3D reconstruction, or enrol "
                "with align=True"
            )
        if not self.held_out_rms_cm <= thresholds["max_held_out_rms_cm"]:
            out.append(
                f"held-out viseme reconstruction error {self.held_out_rms_cm:.3f} cm exceeds "
                f"{thresholds['max_held_out_rms_cm']} cm; the visemes do not cover the speaker's "
                "articulation well: capture more of them (55 as in the paper) spread over the postures"
            )
        if appearance and not self.appearance_fit_rms_cm <= thresholds["max_appearance_fit_rms_cm"]:
            out.append(
                f"the tracker does not find the face in its own enrolment images: it tracks them at "
                f"{self.appearance_fit_rms_cm:.3f} cm from their points, above "
                f"{thresholds['max_appearance_fit_rms_cm']} cm; the images may not show the points "
                "(another speaker, other postures, a wrong camera), or be too dark, overexposed or "
                "occluded: check the images against their points, or capture the visemes again"
            )
        return out

    def to_dict(self) -> dict[str, Any]:
        def r(x: float) -> float:
            return round(float(x), 6)

        return {
            "parameter_names": list(self.parameter_names),
            "variance_explained_per_parameter": [r(v) for v in self.variance_explained_per_parameter],
            "variance_explained": r(self.variance_explained),
            "training_rms_cm": r(self.training_rms_cm),
            "oracle_floor_cm": r(self.training_rms_cm),
            "held_out_rms_cm": r(self.held_out_rms_cm),
            "appearance_fit_rms_cm": r(self.appearance_fit_rms_cm),
            "appearance_fit_max_cm": r(self.appearance_fit_max_cm),
            "appearance_training_cost": r(self.appearance_training_cost),
            "sequence_oracle_floor_cm": {k: r(v) for k, v in self.sequence_oracle_floor_cm.items()},
            "n_visemes": self.n_visemes,
            "corpus_checks": None if self.checks is None else self.checks.to_dict(),
            "thresholds": {**QUALITY_THRESHOLDS, **self.thresholds},
        }


def _held_out_rms(corpus: EnrolmentCorpus) -> float:
    n = len(corpus.visemes.labels)
    folds = np.arange(n) % HELD_OUT_FOLDS
    errors: list[float] = []
    for fold in range(HELD_OUT_FOLDS):
        test = np.flatnonzero(folds == fold)
        train = np.flatnonzero(folds != fold)
        model, _ = build_geometric_model(corpus, viseme_indices=list(train))
        truth = corpus.visemes.points[test]
        alpha = fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=truth)
        rebuilt = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
        errors.extend(np.atleast_1d(rms_3d_error(rebuilt, truth)).tolist())
    return float(np.mean(errors))


#: Bytes per texture sample and training image in the texture stage: the warped textures and
#: visibility (4 float64), times about 3 for the fit's working copies.
TEXTURE_BYTES_PER_SAMPLE_AND_IMAGE = 4 * 8 * 3


def _check_texture_stage(
    model: SpeakerModel,
    points: ArrayLike,
    poses: ArrayLike,
    labels: Sequence[str],
    n_images: int,
    budget_mb: float,
) -> None:
    """Refuse the texture stage before it starts when its predicted allocation exceeds the budget."""
    alpha = known_parameters(model, points)
    pose_all = np.asarray(poses, dtype=np.float64)
    n = list(labels).index("neutral") if "neutral" in labels else None
    neutral_alpha = alpha[n] if n is not None else alpha.mean(axis=0)
    neutral_pose = pose_all[n] if n is not None else pose_all.mean(axis=0)
    samples = predicted_texture_samples(
        neutral_shape=shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=neutral_alpha),
        triangles=model.triangles,
        neutral_pose=neutral_pose,
        intrinsics=model.intrinsics,
    )
    needed = samples * n_images * TEXTURE_BYTES_PER_SAMPLE_AND_IMAGE / 2**20
    if needed > budget_mb:
        raise BuildResourceError(
            f"the texture stage would need about {needed:.0f} MB ({samples} texture samples x "
            f"{n_images} images), more than the {budget_mb:.0f} MB its memory limit leaves"
        )


#: What the build chooses for each speaker's la_lin (:func:`choose_tracking_settings`), each
#: setting's candidates with the product's default first: the count of spread points (with the
#: lips' points, :func:`~encoder.appearance.training.tracking_points`), the descriptor scale
#: (pixels), the articulatory prior's weight relative to the data term (``prior_factor``) and the
#: residual weighting (per point and component by the training spread, or none: the paper's).
#: The counts stop at 240: 320 with the outside mesh's 172 lip points costs 1.27x the time per
#: frame of the 320 spread points before (3.54 against 2.78 ms), beyond the 1.2x the tracker may
#: cost; the scales stop at 3 px for the same reason (the pyramid filter works on a finer plane
#: below it: outside-104, 150 frames, p50 4.86 / 2.92 / 2.77 ms at 2 / 3 / 4.5 px, where the
#: criterion preferred 2 px by 1.4 %). How well the criterion ranks the candidates for the
#: sequence, on the development speakers: see docs/service.md ("Choosing the tracking settings").
SETTING_CANDIDATES: dict[str, tuple[Any, ...]] = {
    "spread_points": (160, 240),
    "sigma_px": (TRACKING_LADDER["la_lin"], 4.5),
    "prior_factor": (DEFAULT_PRIOR_FACTOR, 0.03, 0.3),
    "weighted": (True, False),
}
SELECTION_FOLDS = 5
#: A candidate replaces the one before it only when its criterion is more than this much lower
#: (relative): the criterion's fold-to-fold noise on the development speakers is a few percent.
SELECTION_MARGIN = 0.01


def choose_tracking_settings(
    model: SpeakerModel,
    images: Sequence[ArrayLike],
    points: ArrayLike,
    poses: ArrayLike,
    *,
    candidates: Mapping[str, Sequence[Any]] = SETTING_CANDIDATES,
    folds: int = SELECTION_FOLDS,
) -> tuple[LocalAppearance, dict[str, Any]]:
    """The la_lin of this speaker: points, descriptor scale, prior weight and weighting, chosen
    on its own visemes by a measured criterion.

    The criterion of a setting, ``folds``-fold over the visemes: la_lin is trained on the other
    folds, and the product's LM (pose free) is started at each held-out viseme's truth (its
    least-squares parameters and pose); the criterion is the mean RMS 3D error where LM ends, the
    objective's bias on images it was not trained on (it grows with too few points, with points
    whose linear appearance is poor, with a scale that blurs or aliases the texture, with a prior
    that pulls too hard or not enough). The settings are chosen one at a time in the order of
    ``candidates``, each with the ones before it fixed at their choice and the ones after at
    their first (default) candidate; a candidate wins only more than :data:`SELECTION_MARGIN`
    below the best before it (the earlier-listed on a tie).

    Returns
    -------
    fine
        The fine la_lin of the tracking ladder with the chosen settings, trained on every viseme
        (from the descriptors the criterion computed; the ladder's coarser scales share its
        points, prior and weighting).
    figures
        The chosen settings, ``"points"`` (how many) and ``"evaluated"`` (every setting tried,
        with its ``criterion_cm``), for the metadata.
    """
    held_out = _HeldOutCriterion(model, images, points, poses, names=list(candidates), folds=folds)
    settings = {name: values[0] for name, values in candidates.items()}
    for name, values in candidates.items():
        best_value, best = values[0], held_out(settings)
        for value in values[1:]:
            error = held_out({**settings, name: value})
            if error < (1.0 - SELECTION_MARGIN) * best:
                best_value, best = value, error
        settings[name] = best_value
    fine = held_out.trained(settings, np.ones(len(held_out.alpha), dtype=bool))
    figures = {
        **settings,
        "points": int(fine.n_points),
        "criterion_cm": round(held_out(settings), 5),
        "evaluated": [
            {**dict(zip(candidates, key, strict=True)), "criterion_cm": round(e, 5)}
            for key, e in held_out.evaluated.items()
        ],
    }
    return fine, figures


class _HeldOutCriterion:
    """The criterion of :func:`choose_tracking_settings` for one speaker's visemes, each setting
    evaluated once (``evaluated``: by the settings' values in ``names`` order)."""

    def __init__(
        self,
        model: SpeakerModel,
        images: Sequence[ArrayLike],
        points: ArrayLike,
        poses: ArrayLike,
        *,
        names: Sequence[str],
        folds: int,
    ) -> None:
        self.model, self.images, self.names = model, images, list(names)
        self.points = np.asarray(points, dtype=np.float64)
        self.poses = np.asarray(poses, dtype=np.float64)
        self.alpha = known_parameters(model, self.points)
        self.shapes = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=self.alpha)
        self.fold_of = np.arange(len(self.alpha)) % folds
        self.folds = folds
        self.descriptors: dict[float, NDArray[np.float64]] = {}
        self.evaluated: dict[tuple[Any, ...], float] = {}

    def descriptors_at(self, sigma: float) -> NDArray[np.float64]:
        if sigma not in self.descriptors:
            self.descriptors[sigma] = descriptors_of_training_images(
                self.images,
                shapes_head=self.shapes,
                poses=self.poses,
                intrinsics=self.model.intrinsics,
                sigma0=sigma,
                descriptor=PRODUCT_DESCRIPTOR,
            )
        return self.descriptors[sigma]

    def trained(self, settings: Mapping[str, Any], samples: NDArray[np.bool_]) -> LocalAppearance:
        """la_lin with ``settings`` trained on the visemes ``samples``."""
        chosen = tracking_points(self.model, n_spread=int(settings["spread_points"]))
        sigma = float(settings["sigma_px"])
        appearance = train_local_appearance(
            self.descriptors_at(sigma)[samples][:, chosen],
            self.alpha[samples],
            sigma0=sigma,
            point_indices=list(range(len(chosen))),
            descriptor=PRODUCT_DESCRIPTOR,
        )
        return replace(
            appearance,
            point_indices=chosen,
            prior_factor=float(settings["prior_factor"]),
            weighted=bool(settings["weighted"]),
        )

    def __call__(self, settings: Mapping[str, Any]) -> float:
        """Mean RMS (cm) where LM started at each held-out viseme's truth ends."""
        key = tuple(settings[name] for name in self.names)
        if key not in self.evaluated:
            errors = []
            for fold in range(self.folds):
                train = self.fold_of != fold
                appearance = self.trained(settings, train)
                tracker = frame_tracker(self.model, appearance, TrackerSettings.for_appearance(appearance))
                for i in np.flatnonzero(~train):
                    start = FaceParameters.from_pose(self.alpha[i], self.poses[i])
                    p = tracker.track(self.images[int(i)], start=start).parameters
                    errors.append(
                        parameters_error(self.model, p, points_head=self.points[i], pose=self.poses[i])
                    )
            self.evaluated[key] = float(np.mean(errors))
        return self.evaluated[key]


def _appearance(
    model: SpeakerModel,
    corpus: EnrolmentCorpus,
    images: Sequence[ArrayLike],
    *,
    step: Progress,
    memory_budget_mb: float | None,
) -> tuple[dict[str, LocalAppearance], Any, dict[str, Any]]:
    """The build's appearance stages: the tracking settings, the tracking ladder, ``tex_lin``;
    each stage whose allocations grow with the corpus is refused before it starts when it would
    exceed ``memory_budget_mb``. Returns the ladder, the texture and the settings' figures."""
    v = corpus.visemes
    step("appearance: tracking settings", 0.25)
    if memory_budget_mb is not None:
        _check_ladder_stage(model, len(images), memory_budget_mb)
    fine, selection = choose_tracking_settings(model, images, v.points, v.poses)
    step("appearance: tracking ladder", 0.4)
    ladder = train_tracking_ladder(
        model=model, images=images, points=v.points, poses=v.poses, labels=v.labels, fine=fine
    )
    step("appearance: texture", 0.7)
    if memory_budget_mb is not None:
        _check_texture_stage(model, v.points, v.poses, v.labels, len(images), memory_budget_mb)
    texture = train_on_visemes(
        "tex_lin", model=model, images=images, points=v.points, poses=v.poses, labels=v.labels
    )
    # The delegate's texture: the face's own pixels only (no background, no mouth), on the true
    # points; the tracking texture above keeps the paper's definition.
    skin = train_on_visemes(
        "tex_lin",
        model=model,
        images=images,
        points=v.points,
        poses=v.poses,
        labels=v.labels,
        skin_only=True,
    )
    step("appearance: detail", 0.75)
    assert isinstance(skin, TextureAppearance)
    # The residual over the texture as the artifact stores it (float32), which the decoder draws.
    skin = TextureAppearance.from_slot(skin.to_slot(), triangles=model.triangles)
    detail = skin_detail(
        skin,
        uv=model.uv,
        images=images,
        shapes_head=v.points,
        poses=v.poses,
        alpha=known_parameters(model, v.points),
        intrinsics=model.intrinsics,
        base_size=BASE_TEXTURE_SIZE,
        margin_px=DETAIL_MARGIN_PX,
    )
    return ladder, {"tex_lin": texture, SKIN_SLOT: replace(skin, detail=detail)}, selection


def _built_metadata(
    report: QualityReport,
    selection: dict[str, Any],
    mouth_interior: dict[str, Any],
    override_reason: str | None,
    reasons: list[str],
) -> dict[str, Any]:
    """What the build adds to the model's metadata."""
    metadata: dict[str, Any] = {
        "quality": report.to_dict(),
        "tracking_settings": selection,
        "mouth_interior": mouth_interior,
    }
    if override_reason is not None:
        metadata["quality_override"] = {"reason": override_reason, "refusals": reasons}
    return metadata


def _mouth_interior(
    model: SpeakerModel, corpus: EnrolmentCorpus, images: Sequence[ArrayLike]
) -> dict[str, Any]:
    """The mouth interior's colours, measured on the open visemes, and with the corpus's mouth
    interior section its shape and the colours the visemes do not show
    (:mod:`encoder.appearance.mouth`)."""
    v = corpus.visemes
    seen_by: dict[str, Any] = {
        "points": v.points,
        "poses": v.poses,
        "intrinsics": model.intrinsics,
        "X0": model.X0,
        "point_groups": model.point_groups,
        "feature_points": model.feature_points,
    }
    measured = measure_mouth_colours(images, **seen_by)
    section = corpus.mouth_interior
    geometry: dict[str, Any] = {}
    if section is not None:
        rest = v.labels.index("neutral") if "neutral" in v.labels else 0
        shape, colours = measure_interior_section(
            points=section.points,
            colours=section.colours,
            neutral_points=v.points[rest],
            point_groups=model.point_groups,
        )
        seen = {"cavity", "deep", "teeth"} if measured["source"] == "corpus" else set()
        measured |= {k: c for k, c in colours.items() if k not in seen}
        geometry = {"source": "corpus interior", **shape}
    if measured["source"] == "corpus":
        edges = measure_teeth_edges(
            images, **seen_by, teeth_rgb=measured["teeth"], cavity_rgb=measured["cavity"]
        )
        if edges:
            source = (
                "corpus interior, teeth edges from the visemes"
                if geometry
                else "teeth edges from the visemes"
            )
            geometry = {**geometry, **edges, "source": source}
    return measured | ({"geometry": geometry} if geometry else {})


def _stepper(progress: Progress | None, cancelled: Callable[[], bool] | None) -> Progress:
    """The build's ``step(stage, fraction)``: stops a cancelled build, then reports progress."""

    def step(stage: str, fraction: float) -> None:
        if cancelled is not None and cancelled():
            raise BuildCancelledError(f"cancelled before {stage}")
        if progress is not None:
            progress(stage, fraction)

    return step


def _gate(report: QualityReport, *, appearance: bool, override_reason: str | None) -> list[str]:
    """The report's refusals (``appearance``: the appearance figures too), raised as
    :class:`BuildQualityError` unless an administrator overrides them."""
    reasons = report.failures(appearance=appearance)
    if reasons and override_reason is None:
        raise BuildQualityError(reasons, report)
    return reasons


def _sequence_floors(model: SpeakerModel, corpus: EnrolmentCorpus) -> dict[str, float]:
    """The oracle floor (mean RMS, cm) of every corpus sequence with complete ground truth."""
    return {
        seq.name: float(
            np.mean(oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)[0])
        )
        for seq in corpus.sequences
        if np.all(np.isfinite(seq.points))
    }


def _packaged(
    model: SpeakerModel, slots: dict[str, Any], metadata: dict[str, Any], poses: NDArray[np.float64]
) -> SpeakerModel:
    """The built model: its appearance ``slots``, the builder's ``metadata`` added to the
    geometry's, the contract's neutral pose and pose spread from the enrolment ``poses``."""
    contract = replace(model.contract, neutral_pose=poses.mean(axis=0), pose_std=poses.std(axis=0))
    metadata = {**model.metadata, "builder": SPEAKER_BUILDER_VERSION, **metadata}
    return replace(model, appearance=slots, metadata=metadata, contract=contract)


def _quality_report(
    geometry: GeometryReport,
    fit: Sequence[float],
    training_cost: float,
    floors: dict[str, float],
    *,
    held_out_rms_cm: float,
    n_visemes: int,
    checks: CorpusChecks | None,
    thresholds: Mapping[str, float],
) -> QualityReport:
    """The build's :class:`QualityReport` from the geometry's figures, the self-fit ``fit``
    (empty before the appearance stages), la_lin's training cost and the sequences' floors."""
    cumulative = np.asarray(geometry.variance_explained, dtype=np.float64)
    per_parameter = np.diff(np.concatenate([[0.0], cumulative]))
    return QualityReport(
        parameter_names=geometry.parameter_names,
        variance_explained_per_parameter=tuple(float(x) for x in per_parameter),
        variance_explained=float(cumulative[-1]),
        training_rms_cm=geometry.training_rms_cm,
        held_out_rms_cm=held_out_rms_cm,
        appearance_fit_rms_cm=float(np.mean(fit)) if len(fit) else float("nan"),
        appearance_fit_max_cm=float(np.max(fit)) if len(fit) else float("nan"),
        appearance_training_cost=training_cost,
        sequence_oracle_floor_cm=floors,
        n_visemes=n_visemes,
        checks=checks,
        thresholds=dict(thresholds),
    )


def _check_ladder_stage(model: SpeakerModel, n_images: int, budget_mb: float) -> None:
    """Refuse the tracking-ladder stage before it starts when it would need more than
    ``budget_mb``: descriptors of every point in every image, fitted by least squares (about 4
    copies)."""
    needed = n_images * model.n_points * 8 * 8 * 4 / 2**20
    if needed > budget_mb:
        raise BuildResourceError(
            f"the tracking-ladder stage would need about {needed:.0f} MB ({model.n_points} points x "
            f"{n_images} images), more than the {budget_mb:.0f} MB its memory limit leaves"
        )


def _self_fit(
    model: SpeakerModel,
    ladder: Mapping[str, LocalAppearance],
    images: Sequence[ArrayLike],
    points: ArrayLike,
    poses: ArrayLike,
) -> list[float]:
    """The product tracker's fit of every fifth enrolment image (RMS 3D error, cm) from the
    neutral posture at the image's pose, coarse to fine, as the product starts a stream or
    re-initialises."""
    all_points, all_poses = np.asarray(points), np.asarray(poses)
    neutral_alpha = np.array(model.contract.neutral_alpha)
    tracker = coarse_to_fine_tracker(model, ladder, TrackerSettings.for_appearance(ladder["la_lin"]))
    fit: list[float] = []
    for i in range(0, len(images), 5):
        start = FaceParameters.from_pose(neutral_alpha, all_poses[i])
        p = tracker.track(images[i], start=start).parameters
        fit.append(parameters_error(model, p, points_head=all_points[i], pose=all_poses[i]))
    return fit


def build_speaker_model(
    corpus: EnrolmentCorpus,
    images: Sequence[ArrayLike],
    *,
    progress: Progress | None = None,
    cancelled: Callable[[], bool] | None = None,
    thresholds: Mapping[str, float] = QUALITY_THRESHOLDS,
    memory_budget_mb: float | None = None,
    override_reason: str | None = None,
) -> tuple[SpeakerModel, QualityReport]:
    """Build the speaker model of an enrolment.

    Parameters
    ----------
    corpus
        A validated corpus.
    images
        Its viseme images, decoded RGB ``(height, width, 3)`` uint8, in viseme order.
    progress
        Called as ``progress(stage, fraction)`` with ``fraction`` in [0, 1] at each step.
    cancelled
        Polled between steps; when it returns true the build stops with
        :class:`BuildCancelledError`.
    thresholds
        Quality thresholds (default :data:`QUALITY_THRESHOLDS`).
    memory_budget_mb
        Memory a stage may take beyond the images (MB); the two stages whose allocations grow
        with the corpus, the tracking ladder (points x images) and the texture (the face's size in
        the image x images), are predicted before they start and refused above it
        (:class:`BuildResourceError`). ``None``: no check.
    override_reason
        An administrator's reason to build despite the quality gate: the checks still run and
        are reported, but a refusal does not stop the build; the model's metadata keeps
        ``quality_override`` (the reason and the refusals it overrode).

    Raises
    ------
    BuildQualityError
        The model falls below ``thresholds``.
    BuildCancelledError
        ``cancelled()`` became true.
    """
    v = corpus.visemes
    if len(images) != len(v.labels):
        raise ValueError(f"images: expected {len(v.labels)} viseme images, got {len(images)}")

    step = _stepper(progress, cancelled)
    step("corpus checks", 0.02)
    checks = check_enrolment_corpus(corpus, images)
    step("geometry", 0.05)
    model, geometry = build_geometric_model(corpus)
    step("held-out reconstruction", 0.15)
    held_out = _held_out_rms(corpus)
    report_with = partial(
        _quality_report,
        geometry,
        held_out_rms_cm=held_out,
        n_visemes=len(v.labels),
        checks=checks,
        thresholds=thresholds,
    )

    # Fail a bad geometry or a corpus whose parts do not belong together before spending time on
    # appearance.
    _gate(report_with([], float("nan"), {}), appearance=False, override_reason=override_reason)
    ladder, texture, selection = _appearance(
        model, corpus, images, step=step, memory_budget_mb=memory_budget_mb
    )
    step("appearance fit", 0.8)
    fit = _self_fit(model, ladder, images, v.points, v.poses)
    step("oracle floor", 0.9)
    report = report_with(fit, float(ladder["la_lin"].training_cost), _sequence_floors(model, corpus))
    reasons = _gate(report, appearance=True, override_reason=override_reason)
    step("packaging", 0.95)
    metadata = _built_metadata(
        report, selection, _mouth_interior(model, corpus, images), override_reason, reasons
    )
    slots = {name: app.to_slot() for name, app in {**ladder, **texture}.items()}
    return _packaged(model, slots, metadata, np.asarray(v.poses)), report
