"""The fast path of issue 13: the "pyramid" descriptor filter, the compiled kernel held to the
numpy reference, and LM on the normal equations."""

import numpy as np
import pytest

from encoder.appearance.image_ops import PyramidFilter, Region, pyramid_descriptors, pyramid_level
from encoder.appearance.local import LocalAppearance, sample_descriptors
from encoder.tracking.kernels import local_appearance_residuals
from encoder.tracking.solvers import LevenbergMarquardt, LevenbergMarquardtOptions, Problem
from proto.camera import Intrinsics, camera_from_head, project_points

H, W = 240, 320


def smooth_image(seed: int = 0) -> np.ndarray:
    """An RGB image of broad colour blobs (smooth at the scale of a few pixels)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    out = np.full((H, W, 3), 90.0)
    for _ in range(12):
        cx, cy, s = rng.uniform(0, W), rng.uniform(0, H), rng.uniform(15, 40)
        colour = rng.uniform(-80, 80, 3)
        out += colour * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def test_pyramid_levels_leave_about_one_and_a_half_pixels_of_scale():
    assert [pyramid_level(s) for s in (1.0, 3.0, 6.0, 12.0)] == [0, 1, 2, 3]
    for sigma in (3.0, 6.0, 12.0):
        f = PyramidFilter(sigma)
        assert 1.4 <= f.residual_sigma <= 1.5
    with pytest.raises(ValueError, match="sigma"):
        PyramidFilter(0.0)


def test_pyramid_planes_sit_where_the_docstring_says_and_derivatives_are_scale_normalised():
    # A horizontal ramp of slope 0.5 grey levels per pixel in all three colours: every plane
    # pixel holds the ramp's value at its stated full-resolution centre, and the Y derivative
    # descriptor is sigma * dY/dx (scale normalised), whatever the level.
    ramp = np.tile((40.0 + 0.5 * np.arange(W))[None, :, None], (H, 1, 3)).astype(np.float32)
    for sigma in (3.0, 6.0):
        smoothed = PyramidFilter(sigma).smooth(ramp, Region(60, 60, 160, 100))
        ys, xs = 10, 10
        centre_u = smoothed.x0 + smoothed.scale * xs
        y_at = smoothed.plane[ys, xs, 0]
        y_luma = (0.2220 + 0.7067 + 0.0713) * (40.0 + 0.5 * centre_u)
        assert y_at == pytest.approx(y_luma, abs=1e-2)
        u = np.array([140.0, 150.3]), np.array([100.0, 111.7])
        d = pyramid_descriptors(smoothed, *u)
        assert d[:, 0] == pytest.approx(sigma * 0.5 * 1.0, rel=1e-3)  # Y_x = sigma dY/dx, Y gain 1
        assert d[:, 1] == pytest.approx(0.0, abs=1e-3)  # Y_y


def test_sample_descriptors_names_an_unknown_filter():
    K = Intrinsics(W, H, 300.0, 300.0, W / 2, H / 2)
    with pytest.raises(ValueError, match="descriptor must be one of"):
        sample_descriptors(
            smooth_image(),
            points_camera=np.array([[0.0, 0.0, 30.0]]),
            intrinsics=K,
            sigma0=3.0,
            descriptor="x",
        )


def kernel_case(distortion=(0.0, 0.0, 0.0, 0.0, 0.0), seed: int = 1):
    rng = np.random.default_rng(seed)
    n, k = 30, 6
    K = Intrinsics(W, H, 320.0, 318.0, W / 2 + 3, H / 2 - 2, distortion=distortion)
    x0 = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-4, 4, n), rng.uniform(-1, 1, n)])
    mx = rng.normal(0, 0.2, (n, 3, k))
    d0 = rng.normal(0, 5, (n, 8))
    md = rng.normal(0, 1, (n, 8, k))
    inv_std = rng.uniform(0.5, 2.0, (n, 8))
    alpha = rng.normal(0, 0.5, k)
    t = np.array([0.3, -0.2, 40.0])
    r = np.array([0.05, -0.08, 0.03])
    image = smooth_image(seed)
    camera = np.array([K.fx, K.fy, K.cx, K.cy, *K.distortion])
    smoothed = PyramidFilter(3.0).smooth(image, Region(20, 20, W - 40, H - 40))

    def run(alpha, t, r, with_jacobian=False):
        res = np.empty(8 * n)
        jac = np.empty((8 * n, k + 6))
        local_appearance_residuals(
            smoothed.plane,
            smoothed.x0,
            smoothed.y0,
            float(smoothed.scale),
            smoothed.sigma,
            x0,
            mx,
            d0,
            md,
            inv_std,
            alpha,
            t,
            r,
            camera,
            res,
            jac,
            with_jacobian,
        )
        return res, jac

    def reference(alpha, t, r):
        uv = project_points(camera_from_head(x0 + mx @ alpha, translation=t, rotation=r), K)
        observed = pyramid_descriptors(smoothed, uv[:, 0], uv[:, 1])
        return ((observed - (d0 + md @ alpha)) * inv_std).ravel()

    return run, reference, (alpha, t, r)


@pytest.mark.parametrize("distortion", [(0.0,) * 5, (-0.2, 0.05, 0.001, -0.002, 0.01)])
def test_kernel_residuals_equal_the_numpy_reference(distortion):
    run, reference, (alpha, t, r) = kernel_case(distortion)
    ours, _ = run(alpha, t, r)
    np.testing.assert_allclose(ours, reference(alpha, t, r), atol=2e-3, rtol=1e-4)


def test_kernel_jacobian_matches_finite_differences_on_a_smooth_image():
    run, _, (alpha, t, r) = kernel_case()
    _, jac = run(alpha, t, r, with_jacobian=True)
    x = np.concatenate([alpha, t, r])
    numeric = np.empty_like(jac)
    for j in range(len(x)):
        h = 1e-4 if j >= len(alpha) + 3 else 1e-3
        plus, minus = x.copy(), x.copy()
        plus[j] += h
        minus[j] -= h
        k = len(alpha)
        numeric[:, j] = (
            run(plus[:k], plus[k : k + 3], plus[k + 3 :])[0]
            - run(minus[:k], minus[k : k + 3], minus[k + 3 :])[0]
        ) / (2 * h)
    error = np.linalg.norm(jac - numeric, axis=0) / np.linalg.norm(numeric, axis=0)
    assert error.max() < 0.05, error


def test_the_descriptor_filter_is_recorded_in_the_slot_and_old_slots_read_as_gaussian():
    n = 3
    app = LocalAppearance(
        kind="la_lin",
        sigma0=3.0,
        point_indices=np.arange(n),
        d0=np.zeros((n, 8)),
        M_D=np.zeros((n, 8, 2)),
        residual_std=np.ones((n, 8)),
        training_cost=1.0,
        descriptor="pyramid",
    )
    slot = app.to_slot()
    assert LocalAppearance.from_slot(slot).descriptor == "pyramid"
    old = type(slot)(kind=slot.kind, params={"sigma0": 3.0, "training_cost": 1.0}, arrays=dict(slot.arrays))
    assert LocalAppearance.from_slot(old).descriptor == "gaussian"
    with pytest.raises(ValueError, match="descriptor must be one of"):
        LocalAppearance(**{**{f: getattr(app, f) for f in app.__slots__}, "descriptor": "box"})


def test_lm_on_the_normal_equations_finds_the_rosenbrock_minimum_within_its_budget():
    def residuals(x):
        return np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])

    def jacobian(x):
        return np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])

    problem = Problem(np.array([-1.2, 1.0]), np.ones(2), lambda x: 0.0, residuals, jacobian, 1.0)
    solution = LevenbergMarquardt(LevenbergMarquardtOptions(max_evaluations=200)).solve(problem)
    np.testing.assert_allclose(solution.x, [1.0, 1.0], atol=1e-4)
    assert solution.converged and solution.n_evaluations <= 200
    tight = LevenbergMarquardt(LevenbergMarquardtOptions(max_evaluations=5)).solve(problem)
    assert tight.n_evaluations <= 5 and not tight.converged
