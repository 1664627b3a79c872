import numpy as np
import pytest

from encoder.appearance.local import LocalAppearance
from encoder.appearance.training import TRACKING_LADDER, known_parameters, train_tracking_ladder
from encoder.corpus import load_image
from encoder.metrics import tracking_error
from encoder.modelling.build import build_geometric_model
from encoder.tracking.product import RECOVERY_LM_OPTIONS, product_tracker
from encoder.tracking.sequence import SequenceTracker
from encoder.tracking.solvers import LevenbergMarquardt
from encoder.tracking.tracker import FaceParameters, Tracker


@pytest.fixture(scope="module")
def product(small_demo_corpus):
    corpus = small_demo_corpus
    model, _ = build_geometric_model(corpus)
    v = corpus.visemes
    images = [load_image(p) for p in v.image_paths]
    ladder = train_tracking_ladder(
        model=model, images=images, points=v.points, poses=v.poses, labels=v.labels
    )
    alpha = known_parameters(model, v.points)
    neutral = FaceParameters.from_pose(alpha[v.labels.index("neutral")], v.poses.mean(axis=0))
    return corpus, model, ladder, neutral


def error_of(model, seq, f, p):
    return tracking_error(
        X0=model.X0,
        M_X=model.M_X,
        alpha=p.alpha,
        translation=p.translation,
        rotation=p.rotation,
        points_head=seq.points[f],
        pose=seq.poses[f],
    )


def test_ladder_shares_one_point_selection_across_scales(product):
    _, _, ladder, _ = product
    assert set(ladder) == set(TRACKING_LADDER)
    for slot, sigma in TRACKING_LADDER.items():
        assert ladder[slot].sigma0 == sigma
        np.testing.assert_array_equal(ladder[slot].point_indices, ladder["la_lin"].point_indices)


def test_stream_flags_black_frames_lost_and_recovers_within_three_frames(product):
    corpus, model, ladder, neutral = product
    seq = corpus.sequence("headmotion")
    tracker = product_tracker(model, ladder=ladder, neutral=neutral)
    black = {4, 5}
    frames = []
    for f, path in enumerate(seq.frame_paths):
        image = load_image(path)
        frames.append(tracker.track(np.zeros_like(image) if f in black else image))
    errors = [error_of(model, seq, f, r.parameters) for f, r in enumerate(frames)]
    for f in black:
        assert frames[f].lost and not frames[f].recovered
    # The search is spread over frames: the frame whose fit failed is held without a search,
    # the next one tries one recovery start (coarse to fine, each stage's budget bounded).
    assert not frames[4].reinitialised
    assert frames[5].reinitialised
    assert frames[5].n_evaluations <= 3 * RECOVERY_LM_OPTIONS.max_evaluations
    assert all(not r.lost for f, r in enumerate(frames) if f not in black)
    assert max(errors[f] for f in range(4)) < 0.3, errors
    # Back under 0.3 cm within three frames of the image returning, and staying there.
    assert min(errors[6:9]) < 0.3, errors
    assert max(errors[9:]) < 0.3, errors
    # A lost frame is published as the held last good posture, never as the failed fit.
    for f in black:
        assert frames[f].held is not None and frames[f].published is frames[f].held
        np.testing.assert_array_equal(frames[f].held.alpha, frames[3].parameters.alpha)
        assert not np.array_equal(frames[f].published.alpha, frames[f].parameters.alpha)
    assert all(r.held is None and r.published is r.parameters for f, r in enumerate(frames) if f not in black)


def test_unspread_recovery_tries_every_start_in_the_failing_frame(product):
    corpus, model, ladder, neutral = product
    seq = corpus.sequence("headmotion")
    spread = product_tracker(model, ladder=ladder, neutral=neutral)
    tracker = SequenceTracker(
        spread.tracker, neutral=neutral, recovery=spread.recovery, recovery_starts_per_frame=None
    )
    tracker.track(load_image(seq.frame_paths[0]))
    black = tracker.track(np.zeros_like(load_image(seq.frame_paths[1])))
    assert black.reinitialised and black.lost
    # The ordinary fit and all three starts (last good, neutral there, neutral): more than one.
    assert black.n_evaluations > black.result.n_evaluations
    with pytest.raises(ValueError, match="recovery_starts_per_frame"):
        SequenceTracker(spread.tracker, neutral=neutral, recovery_starts_per_frame=0)


def test_reinitialisation_recovers_a_frame_that_starts_far_away(product):
    corpus, model, ladder, neutral = product
    seq = corpus.sequence("headmotion")
    far = FaceParameters(
        alpha=neutral.alpha,
        translation=np.asarray(neutral.translation) + [0.8, -0.5, 0.0],
        rotation=np.asarray(neutral.rotation) + np.radians([4.0, -3.0, 0.0]),
    )
    image = load_image(seq.frame_paths[3])
    plain = Tracker(model, ladder["la_lin"], solver=LevenbergMarquardt()).track(image, start=far)
    assert plain.confidence < 0.3  # the fine scale alone does not get there from this start
    tracker = product_tracker(model, ladder=ladder, neutral=far)
    first = tracker.track(image)
    assert first.lost and not first.reinitialised  # held; the search starts with the next frame
    result = tracker.track(image)
    assert result.reinitialised and result.recovered and not result.lost
    assert error_of(model, seq, 3, result.parameters) < 0.3


def test_the_product_tracker_needs_every_ladder_slot_and_a_sane_threshold(product):
    _, model, ladder, neutral = product
    with pytest.raises(ValueError, match="la_lin_sigma12"):
        product_tracker(
            model, ladder={k: v for k, v in ladder.items() if k != "la_lin_sigma12"}, neutral=neutral
        )
    with pytest.raises(ValueError, match="min_confidence"):
        SequenceTracker(
            Tracker(model, ladder["la_lin"], solver=LevenbergMarquardt()), neutral=neutral, min_confidence=0.0
        )


@pytest.fixture(scope="module")
def product_model(small_product_corpus):
    from encoder.modelling.speaker import build_speaker_model

    corpus = small_product_corpus
    model, _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
    return corpus, model


@pytest.mark.parametrize("appearance", ["tex_lin", "tex_cst"])
def test_every_appearance_slot_tracks_and_recovers_the_same_way(product_model, appearance):
    from encoder.process import build_tracker

    corpus, model = product_model
    assert "tex_cst" not in model.appearance  # derived from tex_lin's constant part
    seq = corpus.sequence("conversation")
    tracker = build_tracker(model, appearance)
    results = []
    for f in range(5):
        image = load_image(seq.frame_paths[f])
        results.append(tracker.track(np.zeros_like(image) if f == 2 else image))
    assert results[2].lost and results[2].held is not None
    assert results[3].reinitialised  # the search of the frame after the lost one
    errors = [error_of(model, seq, f, r.published) for f, r in enumerate(results)]
    assert max(errors[f] for f in (0, 1, 3, 4)) < 0.3, errors
    assert not any(results[f].lost for f in (0, 1, 3, 4))


def test_an_unknown_appearance_or_a_model_without_the_ladder_is_refused_by_name(product_model):
    from dataclasses import replace

    from encoder.process import build_tracker

    _, model = product_model
    with pytest.raises(ValueError, match="one of la_lin, tex_lin, tex_cst"):
        build_tracker(model, "la_cst")
    bare = replace(model, appearance={"tex_lin": model.appearance["tex_lin"]})
    with pytest.raises(ValueError, match="enrol the speaker again to rebuild it"):
        build_tracker(bare, "la_lin")


def test_a_model_enrolled_before_the_bead_free_tracker_still_tracks(product_model, caplog):
    """Models built before issue 12 have a 150-point ladder and no ``pose_std``, and before
    issue 13 Gaussian-derivative descriptors with no ``descriptor`` recorded: the product tracker
    (weighted residuals) uses them as they are, and says how to rebuild them."""
    from dataclasses import replace

    from encoder.process import build_tracker
    from proto.artifact import AppearanceModel

    corpus, model = product_model
    v = corpus.visemes
    ladder = train_tracking_ladder(
        model=model,
        images=[load_image(p) for p in v.image_paths],
        points=v.points,
        poses=v.poses,
        labels=v.labels,
        n_points=150,
        descriptor="gaussian",
        selection="spread",
    )
    contract = replace(model.contract, pose_std=None)

    def as_stored_before(slot):
        params = {k: val for k, val in slot.params.items() if k != "descriptor"}
        return AppearanceModel(kind=slot.kind, params=params, arrays=dict(slot.arrays))

    old = replace(
        model,
        appearance={**model.appearance, **{s: as_stored_before(a.to_slot()) for s, a in ladder.items()}},
        contract=contract,
    )
    assert len(LocalAppearance.from_slot(old.appearance["la_lin"]).point_indices) == 150
    assert LocalAppearance.from_slot(old.appearance["la_lin"]).descriptor == "gaussian"
    seq = corpus.sequence("conversation")
    with caplog.at_level("WARNING", logger="facecodec.encoder"):
        tracker = build_tracker(old, "la_lin")
    assert "enrol the speaker again to rebuild it" in caplog.text
    errors = [
        error_of(old, seq, f, tracker.track(load_image(seq.frame_paths[f])).published) for f in range(6)
    ]
    assert max(errors) < 0.2, errors
