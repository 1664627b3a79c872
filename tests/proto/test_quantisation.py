import numpy as np
import pytest

from encoder.metrics import rms_3d_error
from proto.geometry import posed_shape
from proto.parameters import FaceParameters
from proto.quantisation import dequantise, derive_steps, quantise
from proto.speaker import quantisation_steps
from tests.helpers.face_model import synthetic_face_model


def test_quantisation_error_on_the_3d_points_is_at_most_0_005_cm():
    model = synthetic_face_model()
    steps = quantisation_steps(model)
    assert steps == derive_steps(X0=model.X0, M_X=model.M_X)  # stored in the artifact at build time
    assert len(steps) == model.n_params + 6
    rng = np.random.default_rng(0)
    std = np.asarray(model.alpha_training).std(axis=0)
    errors = []
    for _ in range(400):
        alpha = rng.normal(0, 1, model.n_params) * std
        t = np.array([0.0, -2.0, 28.0]) + rng.normal(0, 1, 3)
        r = rng.normal(0, 0.08, 3)
        q = quantise(FaceParameters(alpha=alpha, translation=t, rotation=r), steps=steps)
        back = dequantise(q, steps)
        exact = posed_shape(X0=model.X0, M_X=model.M_X, alpha=alpha, translation=t, rotation=r)
        rebuilt = posed_shape(
            X0=model.X0, M_X=model.M_X, alpha=back.alpha, translation=back.translation, rotation=back.rotation
        )
        errors.append(float(rms_3d_error(rebuilt, exact)))
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert 0.002 < rms <= 0.005  # as coarse as the budget allows, and within it


def test_steps_are_rounded_down_to_three_significant_digits():
    modes = np.zeros((4, 3, 2))
    modes[:, 1, 0] = 0.3
    modes[:, 2, 1] = 0.07
    steps = derive_steps(X0=np.ones((4, 3)), M_X=modes)
    assert steps[0] == pytest.approx(0.0326)  # 0.004 * sqrt(6) / 0.3 = 0.03266 -> 0.0326
    assert steps[2:5] == (0.004, 0.004, 0.004)
    with pytest.raises(ValueError, match="7 values for 8 steps"):
        quantise(FaceParameters(alpha=[1.0], translation=[0.0] * 3, rotation=[0.0] * 3), steps=steps)
