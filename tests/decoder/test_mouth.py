"""The delegate's mouth interior (decoder.mouth): an open mouth shows a cavity and teeth, never
the tile's background, and the interior moves with the parameters."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from decoder.delegate import DelegateRenderer
from decoder.mouth import MouthInterior
from encoder.appearance.training import known_parameters
from encoder.metrics import lip_measures
from proto.camera import camera_from_head, project_points
from proto.contact import lip_contact_pairs
from proto.geometry import delegate_shape
from proto.mouth import DEFAULT_MOUTH_RGB
from proto.parameters import FaceParameters
from transport.artifact_files import load_artifact

GREEN = (0.0, 255.0, 0.0)


def _widest_open_viseme(model, corpus) -> int:
    v = corpus.visemes
    apertures = [lip_measures(p, feature_points=model.feature_points)[1] for p in v.points]
    return int(np.argmax(apertures))


def _mouth_pixels(model, alpha, pose, image_shape) -> np.ndarray:
    """The inner-lip polygon of the delegate's shape, projected, eroded by 2 px."""
    shape = delegate_shape(
        model, alpha, contact=lip_contact_pairs(X0=model.X0, point_groups=model.point_groups)
    )
    mouth = MouthInterior.from_model(model)
    assert mouth is not None
    uv = project_points(
        camera_from_head(shape[mouth.ring], translation=pose[:3], rotation=pose[3:]), model.intrinsics
    )
    mask = np.zeros(image_shape[:2], np.uint8)
    cv2.fillPoly(mask, [np.rint(uv * 16).astype(np.int32)], 1, shift=4)
    return cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0


def _render(model, alpha, pose, **options):
    parameters = FaceParameters(alpha=alpha, translation=pose[:3], rotation=pose[3:])
    with DelegateRenderer(model, background=GREEN, **options) as renderer:
        return renderer.render(parameters), renderer.mouth


def test_an_open_mouth_shows_its_interior_never_the_background(
    built_model_file, small_product_corpus, monkeypatch
):
    model = load_artifact(built_model_file)
    i = _widest_open_viseme(model, small_product_corpus)
    pose = np.asarray(small_product_corpus.visemes.poses[i])
    alpha = known_parameters(model, small_product_corpus.visemes.points[i][None])[0]
    image, mouth = _render(model, alpha, pose)
    assert mouth is not None
    inside = _mouth_pixels(model, alpha, pose, image.shape)
    assert inside.sum() > 100, "the viseme's mouth should be open"
    pixels = image[inside].astype(float)
    assert np.linalg.norm(pixels - GREEN, axis=1).min() > 60  # no background pixel in the mouth
    cavity = np.linalg.norm(pixels - DEFAULT_MOUTH_RGB["cavity"], axis=1) < 60
    assert cavity.mean() > 0.3  # mostly dark red: the cavity
    # Without the interior the same mouth was the background (today's code before issue 24).
    monkeypatch.setattr("decoder.delegate.MouthInterior.from_model", classmethod(lambda cls, m: None))
    hole, none = _render(model, alpha, pose)
    assert none is None
    assert (np.linalg.norm(hole[inside].astype(float) - GREEN, axis=1) < 5).mean() > 0.5


def test_the_lower_teeth_and_tongue_follow_the_jaw_the_upper_teeth_do_not(built_model_file):
    model = load_artifact(built_model_file)
    mouth = MouthInterior.from_model(model)
    assert mouth is not None
    x0 = np.asarray(model.X0)
    jaw_open = x0.copy()
    jaw_open[mouth.jaw, 1] += 0.8  # the jaw points 0.8 cm lower
    rest, opened = mouth.vertices(x0), mouth.vertices(jaw_open)
    parts = np.array(mouth.parts)
    moved = (opened - rest)[:, 1]
    teeth = np.nonzero(parts == "teeth")[0]
    upper, lower = teeth[: 2 * len(mouth.upper)], teeth[2 * len(mouth.upper) :]
    np.testing.assert_allclose(moved[upper], 0.0, atol=1e-9)
    assert moved[lower] == pytest.approx(0.8)
    assert moved[parts == "tongue"] == pytest.approx(0.8)
    assert len(mouth.triangles) > 0 and mouth.triangles.max() < mouth.n_vertices


def test_the_interior_colours_are_measured_on_the_corpus_and_drawn(built_model_file):
    model = load_artifact(built_model_file)
    measured = model.metadata["mouth_interior"]
    assert measured["source"] == "corpus" and measured["visemes"] >= 3
    cavity, teeth = np.array(measured["cavity"]), np.array(measured["teeth"])
    assert cavity.sum() < 300 and cavity[0] > cavity[1]  # dark and red
    assert teeth.min() > 150 and np.ptp(teeth) < 60  # bright and nearly grey
    mouth = MouthInterior.from_model(model)
    assert mouth is not None and mouth.colours["cavity"] == tuple(measured["cavity"])
    texture = np.zeros((64, 64, 4), np.uint8)
    mouth.paint(texture)
    assert tuple(texture[-1, 40, :3]) == tuple(measured["teeth"])  # the teeth's block: columns 32-47


def test_malformed_interior_colours_fall_back_to_the_defaults():
    from proto.mouth import DEFAULT_MOUTH_RGB, mouth_colours

    assert mouth_colours({}) == DEFAULT_MOUTH_RGB
    odd = {
        "mouth_interior": {"cavity": [1, 2], "teeth": [300, 0, 0], "deep": [True, 0, 0], "tongue": [9, 8, 7]}
    }
    assert mouth_colours(odd) == {**DEFAULT_MOUTH_RGB, "tongue": (9, 8, 7)}


def test_the_silhouette_is_blended_into_the_tile_not_cut_out(built_model_file):
    """The delegate's outline pixels lie between the face and the tile's colour (against the same
    delegate with a hard edge); away from the outline nothing changes, and the inner lips' rim,
    in front of the mouth interior, is not blended with the tile."""
    from proto.speaker import neutral_posture

    model = load_artifact(built_model_file)
    alpha, pose = neutral_posture(model)
    smooth, _ = _render(model, alpha, pose)
    hard, _ = _render(model, alpha, pose, smooth_outline=False)
    smooth, hard = smooth.astype(int), hard.astype(int)
    face = (np.abs(hard - GREEN).sum(axis=2) > 0).astype(np.uint8)
    far_outside = cv2.dilate(face, np.ones((5, 5), np.uint8)) == 0
    inner = cv2.erode(face, np.ones((7, 7), np.uint8)) > 0
    np.testing.assert_array_equal(smooth[far_outside], hard[far_outside])
    np.testing.assert_array_equal(smooth[inner], hard[inner])
    changed = np.abs(smooth - hard).sum(axis=2) > 0
    rim = (face > 0) & (cv2.erode(face, np.ones((3, 3), np.uint8)) == 0)  # the face's last pixels
    assert changed[rim].mean() > 0.5  # most outline pixels mix in the tile's colour
    greener = (smooth[..., 1] - hard[..., 1])[rim & changed]
    assert (greener > 0).mean() > 0.9  # towards the tile (pure green here), not away
    outside = (face == 0) & changed  # and the tile's pixels at the edge take some face colour
    assert outside.sum() > 20
    assert (smooth[outside, 1] < 255).all()


def test_the_interior_takes_the_models_geometry_within_bounds(built_model_file):
    from dataclasses import replace

    from proto.mouth import DEFAULT_MOUTH_GEOMETRY, mouth_geometry

    model = load_artifact(built_model_file)
    # demo-a's corpus has no interior section: the teeth's edges come from its open visemes.
    measured = model.metadata["mouth_interior"]["geometry"]
    assert measured["source"] == "teeth edges from the visemes"
    assert set(measured) == {"source", "upper_teeth_edge_cm", "lower_teeth_edge_cm"}
    got = mouth_geometry(model.metadata)
    assert got == {**DEFAULT_MOUTH_GEOMETRY, **{k: v for k, v in measured.items() if k != "source"}}
    # demo-a's teeth show about 1.5 mm under the upper lip, the lower ones at the lower lip.
    assert 0.05 < got["upper_teeth_edge_cm"] < 0.3 and -0.15 < got["lower_teeth_edge_cm"] < 0.15
    model = replace(model, metadata={**model.metadata, "mouth_interior": {}})
    shaped = {
        "teeth_behind_cm": 0.6,
        "upper_teeth_edge_cm": -0.1,
        "lower_teeth_edge_cm": 0.2,
        "cavity_depth_cm": 3.0,
    }
    metadata = {**model.metadata, "mouth_interior": {**model.metadata["mouth_interior"], "geometry": shaped}}
    mouth = MouthInterior.from_model(replace(model, metadata=metadata))
    default = MouthInterior.from_model(model)
    assert mouth is not None and default is not None
    x0 = np.asarray(model.X0)
    parts = np.array(mouth.parts)
    teeth = np.nonzero(parts == "teeth")[0]
    upper = teeth[: 2 * len(mouth.upper)]
    lips_z = x0[mouth.lips, 2].max()
    np.testing.assert_allclose(mouth.vertices(x0)[teeth, 2], lips_z + 0.6)
    np.testing.assert_allclose(default.vertices(x0)[teeth, 2], lips_z + 0.25)
    # The upper teeth's edge row sits 0.1 cm above the upper inner lip's edge (y down).
    edge_rows = mouth.vertices(x0)[upper[len(mouth.upper) :], 1]
    np.testing.assert_allclose(edge_rows, x0[mouth.upper, 1] - 0.1)
    ring = x0[mouth.ring]
    deep = mouth.vertices(x0)[parts == "deep"][:-1]
    np.testing.assert_allclose(
        deep[:, 2], ring.mean(axis=0)[2] + 0.7 * (ring[:, 2] - ring.mean(axis=0)[2]) + 3.0
    )
    # Values out of bounds, or not numbers, are not used.
    odd = {"mouth_interior": {"geometry": {"teeth_behind_cm": 40.0, "cavity_depth_cm": "deep"}}}
    assert mouth_geometry(odd) == DEFAULT_MOUTH_GEOMETRY


def test_an_interior_section_gives_the_shape_and_the_tongue():
    from encoder.appearance.mouth import measure_interior_section

    # Lips at rest: an inner ring at z = 0 around the origin (y down), lips reaching z = 0.3.
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False) + np.pi / 12  # no point on y = 0
    lips = np.stack([2.0 * np.cos(angles), 0.3 * np.sin(angles), np.zeros(12)], axis=1)
    lips[:, 2] = np.where(np.arange(12) % 2 == 0, 0.0, 0.3)
    groups = {"lip_inner": tuple(range(12)), "lips": tuple(range(12))}
    # Teeth 0.2 cm behind the lips, upper edge 0.1 below the upper lip, lower top 0.05 below the lower lip.
    # The lips' edges at the mouth's middle (x = 0), half-way between the two points either side.
    upper_lip_y, lower_lip_y = -0.3 * np.cos(np.pi / 12), 0.3 * np.cos(np.pi / 12)
    teeth = [[x, y, 0.5] for x in (-1, 0, 1) for y in (upper_lip_y + 0.1 - 0.4, upper_lip_y + 0.1)]
    teeth += [[x, y, 0.5] for x in (-1, 0, 1) for y in (lower_lip_y + 0.05, lower_lip_y + 0.45)]
    cavity = [[x, 0.0, z] for x in (-1, 1) for z in (1.0, 4.0)]
    tongue = [[x, 0.3, 1.5] for x in (-1, 0, 1)]
    points = np.array(teeth + cavity + tongue)
    colours = np.array([[220, 215, 200]] * 12 + [[40, 12, 14]] * 4 + [[160, 70, 75]] * 3)
    geometry, found = measure_interior_section(
        points=points, colours=colours, neutral_points=lips, point_groups=groups
    )
    assert geometry["teeth_behind_cm"] == pytest.approx(0.2)
    assert geometry["upper_teeth_edge_cm"] == pytest.approx(0.1)
    assert geometry["lower_teeth_edge_cm"] == pytest.approx(0.05)
    assert geometry["cavity_depth_cm"] == pytest.approx(4.0 - lips[:, 2].mean())
    assert (
        found["tongue"] == [160, 70, 75]
        and found["teeth"] == [220, 215, 200]
        and found["cavity"] == [40, 12, 14]
    )


def test_the_teeth_runs_are_measured_from_each_lip_inwards():
    from encoder.appearance.mouth import _teeth_runs

    mask = np.zeros((40, 60), bool)
    mask[10:30, 10:50] = True  # a 20 px high mouth
    teeth = np.zeros_like(mask)
    teeth[11:16] = True  # 5 px of upper teeth under a 1 px lip edge
    teeth[27:30] = True  # 3 px of lower teeth on the lower lip
    assert _teeth_runs(mask, teeth) == (5.0, 3.0)
    assert _teeth_runs(mask, np.zeros_like(mask)) == (0.0, 0.0)
    assert _teeth_runs(np.zeros_like(mask), teeth) is None
