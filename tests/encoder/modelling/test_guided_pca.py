import numpy as np
import pytest

from encoder.demo import face, speech
from encoder.modelling.guided_pca import DEFAULT_STEPS, GuidedStep, fit_guided_pca
from proto.geometry import fit_alpha_least_squares, shape_from_alpha


def planted_model(seed=0, n_samples=40, per_group=5):
    """Shapes from a known linear model whose step k leaves the subsets of steps < k untouched,
    with scores that are exactly zero-mean, unit-variance and uncorrelated."""
    rng = np.random.default_rng(seed)
    k = len(DEFAULT_STEPS)
    names = ["jaw", "lips", "lip_upper", "lip_lower", "throat", "other"]
    groups = {g: tuple(range(i * per_group, (i + 1) * per_group)) for i, g in enumerate(names)}
    n_points = per_group * len(names)
    steps = [
        GuidedStep(
            s.name,
            (names[i] if i < 4 else ("throat" if i == 5 else "other"),),
            "xyz",
            s.sign_axis,
            s.sign,
        )
        for i, s in enumerate(DEFAULT_STEPS)
    ]
    loadings = rng.normal(size=(n_points, 3, k))
    for j, step in enumerate(steps):
        for later in range(j + 1, k):
            loadings[list(groups[step.groups[0]]), :, later] = 0.0  # later parameters leave S_j alone
    scores = rng.normal(size=(n_samples, k))
    scores -= scores.mean(axis=0)
    q, _ = np.linalg.qr(scores)
    scores = q * np.sqrt(n_samples)  # population std 1, uncorrelated
    x0 = rng.normal(size=(n_points, 3))
    shapes = x0 + np.einsum("pck,nk->npc", loadings, scores)
    return shapes, groups, steps, x0, loadings, scores


def test_recovers_a_planted_linear_model_exactly():
    shapes, groups, steps, x0, loadings, scores = planted_model()
    model = fit_guided_pca(shapes, point_groups=groups, steps=steps)
    np.testing.assert_allclose(model.X0, x0, atol=1e-10)
    for k in range(len(steps)):
        sign = np.sign(model.scores[:, k] @ scores[:, k])
        np.testing.assert_allclose(sign * model.scores[:, k], scores[:, k], atol=1e-9)
        np.testing.assert_allclose(sign * model.M_X[..., k], loadings[..., k], atol=1e-9)
    np.testing.assert_allclose(model.variance_explained[-1], 1.0, atol=1e-12)
    assert np.all(np.diff(model.variance_explained) >= 0)


def test_parameters_are_uncorrelated_and_normalised_on_the_demo_speaker():
    anatomy = face.FaceAnatomy()
    points = face.model_points(anatomy)
    rng = np.random.default_rng(0)
    _, controls = speech.viseme_controls(rng)
    shapes = np.stack(
        [
            face.articulate(
                anatomy,
                points.points,
                c,
                deformation=face.random_deformation(rng, amplitude_cm=0.02),
            )
            for c in controls
        ]
    )
    model = fit_guided_pca(shapes, point_groups=points.groups)
    corr = np.corrcoef(model.scores.T)
    np.testing.assert_allclose(corr, np.eye(6), atol=1e-9)
    np.testing.assert_allclose(model.scores.mean(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(model.scores.std(axis=0), 1.0, atol=1e-12)
    # Orientation: positive jaw1 moves the chin down (+y), positive lips1 protrudes (-z).
    chin = points.feature_points["2.1"]
    assert model.M_X[chin, 1, 0] > 0
    lips = list(points.groups["lips"])
    assert model.M_X[lips, 2, 1].mean() < 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_demo_visemes_are_explained_like_real_data_and_not_more(seed):
    """93-99 % with the random deformation; at most 99 % without it (the rest is nonlinear)."""
    anatomy = face.FaceAnatomy.from_seed(seed)
    points = face.model_points(anatomy)
    for amplitude, low, high in [(0.02, 0.93, 0.99), (0.0, 0.93, 0.99)]:
        rng = np.random.default_rng([seed, 2024])
        _, controls = speech.viseme_controls(rng)
        shapes = np.stack(
            [
                face.articulate(
                    anatomy,
                    points.points,
                    c,
                    deformation=face.random_deformation(rng, amplitude_cm=amplitude),
                )
                for c in controls
            ]
        )
        explained = fit_guided_pca(shapes, point_groups=points.groups).variance_explained[-1]
        assert low <= explained <= high, (amplitude, explained)


def test_least_squares_inversion_recovers_parameters_and_honours_masks():
    shapes, groups, steps, *_ = planted_model(1)
    model = fit_guided_pca(shapes, point_groups=groups, steps=steps)
    rng = np.random.default_rng(2)
    alpha = rng.normal(size=(7, 6))
    synth = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
    np.testing.assert_allclose(
        fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=synth), alpha, atol=1e-9
    )
    np.testing.assert_allclose(
        fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=synth[0]), alpha[0], atol=1e-9
    )
    mask = np.ones(len(model.X0), bool)
    mask[:5] = False  # drop the jaw points: every parameter still moves some remaining point
    partial = synth.copy()
    partial[:, ~mask] = np.nan
    np.testing.assert_allclose(
        fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=partial, point_mask=mask),
        alpha,
        atol=1e-8,
    )
    with pytest.raises(ValueError, match="NaN"):
        fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=partial)


def test_errors_name_the_problem():
    shapes, groups, steps, *_ = planted_model()
    with pytest.raises(ValueError, match="unknown point group 'nose'"):
        fit_guided_pca(shapes, point_groups=groups, steps=[GuidedStep("x", ("nose",), "xyz", "y", 1)])
    with pytest.raises(ValueError, match="needs more than 6 samples"):
        fit_guided_pca(shapes[:6], point_groups=groups, steps=steps)
    with pytest.raises(ValueError, match="NaN"):
        bad = shapes.copy()
        bad[0, 0, 0] = np.nan
        fit_guided_pca(bad, point_groups=groups, steps=steps)
    with pytest.raises(ValueError, match="axes must be letters"):
        GuidedStep("x", ("jaw",), "xw", "y", 1)
    with pytest.raises(ValueError, match="no variance left"):
        fit_guided_pca(shapes, point_groups=groups, steps=[steps[0], steps[0]])
