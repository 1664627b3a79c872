"""Skin only from skin (issue 24, Required 2): the delegate's texture takes no colour from the
background behind the enrolment images, however saturated it is and however close it comes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from encoder.appearance.texture import DETAIL_SIZE, TextureAppearance, skin_detail
from encoder.appearance.training import known_parameters, train_on_visemes
from encoder.corpus import load_image
from encoder.modelling.speaker import DETAIL_MARGIN_PX, build_speaker_model
from proto.camera import camera_from_head, project_points
from proto.texture_slot import BASE_TEXTURE_SIZE, SKIN_SLOT

GREEN = np.array([0.0, 255.0, 0.0])


def behind_the_face(image, *, model, points, pose, colour):
    """``image`` with every pixel outside the mesh's projection (at the true points) replaced
    by ``colour``, right up to the silhouette."""
    cam = camera_from_head(points, translation=pose[:3], rotation=pose[3:])
    uv = project_points(cam, model.intrinsics)
    mask = np.zeros(image.shape[:2], np.uint8)
    triangles = [np.rint(uv[t] * 16).astype(np.int32) for t in np.asarray(model.triangles)]
    cv2.fillPoly(mask, triangles, 1, lineType=cv2.LINE_8, shift=4)
    out = image.copy()
    out[mask == 0] = colour.astype(np.uint8)
    return out


@pytest.fixture(scope="module")
def on_green(small_product_corpus):
    """The corpus's model, its enrolment images, and the same images with a pure green background
    behind the face."""
    v = small_product_corpus.visemes
    images = [load_image(p) for p in v.image_paths]
    model, _ = build_speaker_model(small_product_corpus, images)
    green = [
        behind_the_face(image, model=model, points=v.points[i], pose=v.poses[i], colour=GREEN)
        for i, image in enumerate(images)
    ]
    return model, images, green


def test_a_saturated_background_reaches_no_texel(small_product_corpus, on_green):
    v = small_product_corpus.visemes
    model, images, green = on_green
    assert (np.asarray(green[0]) == GREEN).all(axis=-1).mean() > 0.3  # most of the frame is green
    # The delegate's texture, as the build trains it (its slot is what the decoder paints with).
    assert SKIN_SLOT in model.appearance
    textures = [
        train_on_visemes(
            "tex_lin",
            model=model,
            images=imgs,
            points=v.points,
            poses=v.poses,
            labels=v.labels,
            skin_only=True,
        )
        for imgs in (images, green)
    ]
    own, on_green = (np.asarray(t.I0) for t in textures)
    np.testing.assert_allclose(own, model.appearance[SKIN_SLOT].arrays["I0"])
    # How much greener each texel became: green's rise over red's and blue's, grey levels.
    change = on_green - own
    greener = change[:, 1] - 0.5 * (change[:, 0] + change[:, 2])
    assert greener.max() < 6.0, f"{(greener >= 6).sum()} of {len(greener)} texels took the background's green"
    # Nor does any texel look green, nor does any stay unfilled (black) where no image saw it well.
    excess = on_green[:, 1] - np.maximum(on_green[:, 0], on_green[:, 2])
    assert excess.max() < 20.0
    assert on_green.sum(axis=1).min() > 60.0


def test_nor_does_it_reach_the_detail_image(small_product_corpus, on_green):
    """The delegate's detail image (the static residual over the samples' texture) takes no
    colour from a saturated background either; with no margin at the silhouette it would."""
    v = small_product_corpus.visemes
    model, images, green = on_green
    skin = TextureAppearance.from_slot(model.appearance[SKIN_SLOT], triangles=model.triangles)
    shipped = model.appearance[SKIN_SLOT].arrays["detail"]
    assert shipped.shape == (DETAIL_SIZE, DETAIL_SIZE, 3) and shipped.dtype == np.uint8

    def detail(imgs, **margin):
        return skin_detail(
            skin,
            uv=model.uv,
            images=imgs,
            shapes_head=v.points,
            poses=v.poses,
            alpha=known_parameters(model, v.points),
            intrinsics=model.intrinsics,
            base_size=BASE_TEXTURE_SIZE,
            **({"margin_px": DETAIL_MARGIN_PX} | margin),
        ).astype(np.float64)

    own = detail(images)
    np.testing.assert_array_equal(own, shipped)  # what the build ships
    assert np.abs(own - 128).max() > 20  # it carries detail at all

    def greener(d):
        change = d - own
        return change[..., 1] - 0.5 * (change[..., 0] + change[..., 2])

    assert greener(detail(green)).max() < 6.0
    assert greener(detail(green, margin_px=0.0, ramp_px=0.01)).max() > 20.0
