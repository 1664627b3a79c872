"""The enrolment gate refuses corpora whose images, points and labels do not belong together,
naming the likely cause and the remedy, and accepts a right bead-free corpus."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from encoder.appearance.local import LocalAppearance
from encoder.corpus import load_image
from encoder.modelling.speaker import (
    QUALITY_THRESHOLDS,
    SELECTION_MARGIN,
    SETTING_CANDIDATES,
    BuildQualityError,
    build_speaker_model,
)


@pytest.fixture(scope="module")
def images(small_product_corpus):
    return [load_image(p) for p in small_product_corpus.visemes.image_paths]


def refusal(corpus, images, **replace_visemes):
    from dataclasses import replace

    if replace_visemes:
        corpus = replace(corpus, visemes=replace(corpus.visemes, **replace_visemes))
    with pytest.raises(BuildQualityError) as error:
        build_speaker_model(corpus, images)
    return str(error.value), error.value.report


def test_a_right_bead_free_corpus_is_accepted_and_its_report_shows_the_thresholds(
    small_product_corpus, images
):
    model, report = build_speaker_model(small_product_corpus, images)
    assert report.failures() == []
    shown = report.to_dict()
    assert shown["thresholds"] == QUALITY_THRESHOLDS
    dx, dy = shown["corpus_checks"]["alignment_offset_px"]
    assert np.hypot(dx, dy) <= QUALITY_THRESHOLDS["max_alignment_offset_px"] and dy == 0.0
    assert shown["corpus_checks"]["label_disagreements"] == 0
    assert model.metadata["quality"]["thresholds"] == QUALITY_THRESHOLDS
    # The la_lin settings were chosen by the held-out criterion, one setting at a time: each
    # chosen value is its setting's best tried (within the margin, the earlier candidate on a tie).
    chosen = model.metadata["tracking_settings"]
    tried = chosen["evaluated"]
    assert all(0 < t["criterion_cm"] < 0.5 for t in tried)
    names = list(SETTING_CANDIDATES)
    for name in names:
        assert chosen[name] in SETTING_CANDIDATES[name]
        values = {t[name] for t in tried}
        assert set(SETTING_CANDIDATES[name]) <= values
    defaults = next(t for t in tried if all(t[n] == SETTING_CANDIDATES[n][0] for n in names))
    assert chosen["criterion_cm"] <= defaults["criterion_cm"]
    assert chosen["criterion_cm"] <= min(t["criterion_cm"] for t in tried) / (1 - SELECTION_MARGIN)
    fine = LocalAppearance.from_slot(model.appearance["la_lin"])
    indices = set(np.asarray(fine.point_indices).tolist())
    assert fine.sigma0 == chosen["sigma_px"] and fine.prior_factor == chosen["prior_factor"]
    assert fine.weighted is chosen["weighted"]
    assert set(model.point_groups["lips"]) <= indices and len(indices) == chosen["points"]
    # Other thresholds are the ones reported.
    strict = {**QUALITY_THRESHOLDS, "max_appearance_fit_rms_cm": 0.001}
    with pytest.raises(
        BuildQualityError, match="does not find the face in its own enrolment images"
    ) as error:
        build_speaker_model(small_product_corpus, images, thresholds=strict)
    assert error.value.report.to_dict()["thresholds"]["max_appearance_fit_rms_cm"] == 0.001


def test_images_shifted_from_their_points_are_refused(small_product_corpus, images):
    shift = np.float32([[1, 0, 0], [0, 1, 20]])
    shifted = [
        cv2.warpAffine(i, shift, (i.shape[1], i.shape[0]), borderMode=cv2.BORDER_REPLICATE) for i in images
    ]
    message, report = refusal(small_product_corpus, shifted)
    assert "the images do not line up with their points" in message and "+20 px away" in message
    assert "check that each image was taken with its points and pose" in message
    dx, dy = report.checks.alignment_offset_px
    assert dy == 20.0 and abs(dx) <= QUALITY_THRESHOLDS["max_alignment_offset_px"]


def test_images_of_another_speaker_are_refused(small_product_corpus, small_product_corpus_b, images):
    other = [load_image(p) for p in small_product_corpus_b.visemes.image_paths]
    message, _ = refusal(small_product_corpus, other)
    assert "another speaker" in message


def test_shuffled_labels_are_refused(small_product_corpus, images):
    labels = tuple(np.random.default_rng(0).permutation(small_product_corpus.visemes.labels))
    message, report = refusal(small_product_corpus, images, labels=labels)
    assert "the viseme labels disagree with their points" in message and "shuffled" in message
    assert report.checks.label_violations >= 4


def test_blurred_images_are_refused(small_product_corpus, images):
    blurred = [cv2.GaussianBlur(i, (0, 0), 3.0) for i in images]
    message, report = refusal(small_product_corpus, blurred)
    assert "the images are blurred" in message and "focus the camera" in message
    assert report.checks.sharpness < QUALITY_THRESHOLDS["min_sharpness"]


def test_a_wrong_focal_length_is_refused(small_product_corpus, images):
    from dataclasses import replace

    k = small_product_corpus.intrinsics
    wrong = replace(small_product_corpus, intrinsics=replace(k, fx=k.fx * 1.1, fy=k.fy * 1.1))
    message, _ = refusal(wrong, images)
    assert "the images do not match their points one by one" in message and "focal length" in message


def test_the_checks_judge_an_outside_speakers_mouth_not_its_look(outside_speaker, tmp_path):
    """A speaker of the independent generator (another mesh, a photographic skin whose lips are
    barely redder than the skin) passes the corpus checks; its images shifted by 8 px do not."""
    from encoder.importers.holdout import import_holdout_speaker
    from encoder.modelling.speaker import check_enrolment_corpus, corpus_check_failures

    corpus = import_holdout_speaker(outside_speaker, tmp_path / "corpus")
    outside_images = [load_image(p) for p in corpus.visemes.image_paths]

    def failures(imgs):
        checks = check_enrolment_corpus(corpus, imgs)
        return checks, corpus_check_failures(checks, QUALITY_THRESHOLDS)

    checks, reasons = failures(outside_images)
    assert reasons == [] and checks.alignment_offset_px == (0.0, 0.0) and checks.labels_checked >= 12
    shift = np.float32([[1, 0, 0], [0, 1, 8]])
    shifted = [
        cv2.warpAffine(i, shift, (i.shape[1], i.shape[0]), borderMode=cv2.BORDER_REPLICATE)
        for i in outside_images
    ]
    checks, reasons = failures(shifted)
    assert checks.alignment_offset_px == (0.0, 8.0)
    assert any("do not line up with their points" in r for r in reasons)
