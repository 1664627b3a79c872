import numpy as np
import pytest

from encoder.modelling.alignment import align_rigidly, fit_rigid_transform
from proto.camera import rotation_matrix


def test_kabsch_recovers_a_rigid_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    r = rotation_matrix([0.3, -0.2, 0.5])
    t = np.array([1.0, -2.0, 3.0])
    rot, trans = fit_rigid_transform(src, src @ r.T + t)
    np.testing.assert_allclose(rot, r, atol=1e-12)
    np.testing.assert_allclose(trans, t, atol=1e-12)
    with pytest.raises(ValueError, match="n >= 3"):
        fit_rigid_transform(src[:2], src[:2])


def test_alignment_undoes_planted_capture_misalignment():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(30, 3)) * 4
    rigid = list(range(10))
    shapes = np.repeat(base[None], 8, axis=0)
    shapes[:, 10:] += rng.normal(0, 0.3, (8, 20, 3))  # articulation moves only the other points
    truth = shapes.copy()
    moved = np.stack([s @ rotation_matrix(rng.normal(0, 0.05, 3)).T + rng.normal(0, 0.5, 3) for s in shapes])
    aligned, rotations, translations = align_rigidly(moved, rigid_points=rigid)
    # Up to one common rigid transform (the frame of the moved data's mean), the truth returns.
    r, t = fit_rigid_transform(aligned[:, rigid].reshape(-1, 3), truth[:, rigid].reshape(-1, 3))
    np.testing.assert_allclose(aligned @ r.T + t, truth, atol=1e-9)
    np.testing.assert_allclose(np.einsum("kij,kpj->kpi", rotations, moved) + translations[:, None], aligned)
