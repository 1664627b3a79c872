"""The enrolment gate refuses corpora whose images, points and labels do not belong together,
naming the likely cause and the remedy, and accepts a right bead-free corpus."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from encoder.corpus import load_image
from service.modelling.speaker import QUALITY_THRESHOLDS, BuildQualityError, build_speaker_model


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
    assert shown["corpus_checks"]["alignment_offset_px"] == [0.0, 0.0]
    assert shown["corpus_checks"]["label_disagreements"] == 0
    assert model.metadata["quality"]["thresholds"] == QUALITY_THRESHOLDS
    # Other thresholds are the ones reported.
    strict = {**QUALITY_THRESHOLDS, "max_appearance_fit_rms_cm": 0.001}
    with pytest.raises(BuildQualityError, match="la_lin tracks its own enrolment images") as error:
        build_speaker_model(small_product_corpus, images, thresholds=strict)
    assert error.value.report.to_dict()["thresholds"]["max_appearance_fit_rms_cm"] == 0.001


def test_images_shifted_from_their_points_are_refused(small_product_corpus, images):
    shift = np.float32([[1, 0, 20], [0, 1, 0]])
    shifted = [
        cv2.warpAffine(i, shift, (i.shape[1], i.shape[0]), borderMode=cv2.BORDER_REPLICATE) for i in images
    ]
    message, report = refusal(small_product_corpus, shifted)
    assert "the images do not line up with their points" in message and "+20 px" in message
    assert "check that each image was taken with its points and pose" in message
    assert report.checks.alignment_offset_px == (20.0, 0.0)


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
