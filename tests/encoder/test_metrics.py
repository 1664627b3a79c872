import numpy as np
import pytest

from encoder.metrics import lip_measures, oracle_floor, rms_3d_error
from proto.geometry import shape_from_alpha
from tests.helpers.factories import random_speaker_model


def test_rms_3d_error_is_the_rms_of_point_distances():
    truth = np.zeros((4, 3))
    est = truth.copy()
    est[0] = [3.0, 4.0, 0.0]  # one point 5 cm off
    assert float(rms_3d_error(est, truth)) == pytest.approx(np.sqrt(25 / 4))
    batch = rms_3d_error(np.stack([est, truth]), np.stack([truth, truth]))
    np.testing.assert_allclose(batch, [2.5, 0.0])


def test_lip_measures():
    pts = np.zeros((4, 3))
    pts[0] = [2.5, 0, 0]
    pts[1] = [-2.5, 0, 0]
    pts[3] = [0, 0.8, 0.1]
    width, aperture = lip_measures(pts, feature_points={"8.3": 0, "8.4": 1, "2.2": 2, "2.3": 3})
    assert width == pytest.approx(5.0)
    assert aperture == pytest.approx(0.8)  # the signed vertical gap (y down), not the 3D distance
    pts[3] = [0, -0.2, 0.1]  # the lower lip above the upper one
    _, crossed = lip_measures(pts, feature_points={"8.3": 0, "8.4": 1, "2.2": 2, "2.3": 3})
    assert crossed == pytest.approx(-0.2)


def test_oracle_floor_is_zero_inside_the_model_and_positive_outside():
    model = random_speaker_model(0)
    rng = np.random.default_rng(1)
    alpha = rng.normal(size=(5, 6))
    shapes = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
    poses = np.hstack([rng.normal(0, 1, (5, 3)) + [0, 0, 30], rng.normal(0, 0.1, (5, 3))])
    rms, best = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=shapes, poses=poses)
    np.testing.assert_allclose(rms, 0.0, atol=1e-9)
    np.testing.assert_allclose(best, alpha, atol=1e-9)
    off = shapes + rng.normal(0, 0.1, shapes.shape)
    rms_off, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=off, poses=poses)
    assert np.all(rms_off > 0.02)
    assert np.all(rms_off <= rms_3d_error(shapes, off) + 1e-12)  # the best alpha beats the true one
