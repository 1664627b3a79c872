import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto.camera import (
    Intrinsics,
    camera_from_head,
    project_points,
    rotation_matrix,
    rotation_vector,
)

finite = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)


@given(st.tuples(finite, finite, finite))
@settings(max_examples=200, deadline=None)
def test_rotation_vector_round_trip(r):
    r = np.array(r)
    angle = np.linalg.norm(r)
    m = rotation_matrix(r)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0)
    back = rotation_vector(m)
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(back, r, atol=1e-7)
    np.testing.assert_allclose(rotation_matrix(back), m, atol=1e-7)


def test_rotation_matches_opencv_rodrigues():
    rng = np.random.default_rng(0)
    for r in rng.normal(0, 0.8, (20, 3)):
        np.testing.assert_allclose(rotation_matrix(r), cv2.Rodrigues(r)[0], atol=1e-12)
    np.testing.assert_allclose(rotation_matrix([1e-10, 0, 0]), np.eye(3), atol=1e-9)


def test_projection_matches_opencv_with_distortion():
    k = Intrinsics(640, 480, 810.0, 790.0, 322.0, 236.5, distortion=(-0.21, 0.08, 0.001, -0.002, 0.01))
    rng = np.random.default_rng(1)
    head = rng.uniform(-6, 6, (50, 3))
    t, r = np.array([0.5, -1.0, 30.0]), np.array([0.05, -0.1, 0.02])
    ours = project_points(camera_from_head(head, translation=t, rotation=r), k)
    theirs, _ = cv2.projectPoints(head, r, t, k.matrix, np.array(k.distortion))
    np.testing.assert_allclose(ours, theirs.reshape(-1, 2), atol=1e-9)


def test_points_behind_the_camera_do_not_project():
    k = Intrinsics(640, 480, 800.0, 800.0, 319.5, 239.5)
    uv = project_points(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 10.0]]), k)
    assert not np.isfinite(uv[0]).any()
    np.testing.assert_allclose(uv[1], [319.5, 239.5])


def test_scaled_intrinsics_keep_pixel_centres():
    k = Intrinsics(640, 480, 800.0, 800.0, 319.5, 239.5)
    dense = k.scaled(3)
    p = np.array([[1.0, -2.0, 28.0]])
    u, v = project_points(p, k)[0]
    ud, vd = project_points(p, dense)[0]
    assert ud == pytest.approx(3 * u + 1.0)
    assert vd == pytest.approx(3 * v + 1.0)
    assert (dense.width, dense.height) == (1920, 1440)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ([], "expected an object"),
        ({"width": 640, "height": 480, "fx": 800, "fy": 800, "cx": 1}, "missing field 'cy'"),
        (
            {"width": 640, "height": 480, "fx": 800, "fy": 800, "cx": 1, "cy": 2, "skew": 0},
            "unknown fields",
        ),
        (
            {"width": 640.5, "height": 480, "fx": 800, "fy": 800, "cx": 1, "cy": 2},
            "must be integers",
        ),
        (
            {"width": 640, "height": 480, "fx": -1, "fy": 800, "cx": 1, "cy": 2},
            "focal lengths must be positive",
        ),
        (
            {
                "width": 640,
                "height": 480,
                "fx": 800,
                "fy": 800,
                "cx": 1,
                "cy": 2,
                "distortion": [0, 0],
            },
            "5 coeff",
        ),
        ({"width": 640, "height": 480, "fx": "a", "fy": 800, "cx": 1, "cy": 2}, "must be numbers"),
    ],
)
def test_intrinsics_parsing_errors(data, message):
    with pytest.raises(ValueError, match=message):
        Intrinsics.from_dict(data)


def test_intrinsics_dict_round_trip():
    k = Intrinsics(720, 576, 900.0, 905.0, 359.5, 287.5, distortion=(0.1, 0.0, 0.0, 0.0, 0.0))
    assert Intrinsics.from_dict(k.to_dict()) == k
