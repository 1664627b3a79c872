import numpy as np
import pytest

from encoder.appearance.image_ops import (
    GaussianDerivativeFilter,
    Region,
    bilinear_sample,
    gaussian_kernels,
    rgb_to_paper_ycbcr,
)
from encoder.appearance.local import sample_descriptors, select_points, train_local_appearance
from encoder.appearance.texture import (
    luminance_normalised,
    texture_layout,
    train_texture_appearance,
)
from proto.camera import Intrinsics, project_points

K = Intrinsics(200, 150, 300.0, 300.0, 99.5, 74.5)


def test_colour_space_is_the_papers_matrix():
    rgb = np.array([[[255, 255, 255], [255, 0, 0], [0, 255, 0], [0, 0, 255]]], dtype=np.uint8)
    ycc = rgb_to_paper_ycbcr(rgb)[0]
    np.testing.assert_allclose(ycc[0], [255.0, 127.5, 127.5], atol=1e-3)
    np.testing.assert_allclose(ycc[1], [0.2220 * 255, 127.5 - 0.1195 * 255, 127.5 + 0.5 * 255], atol=1e-3)
    np.testing.assert_allclose(ycc[2], [0.7067 * 255, 127.5 - 0.3805 * 255, 127.5 - 0.4542 * 255], atol=1e-3)
    np.testing.assert_allclose(ycc[3], [0.0713 * 255, 127.5 + 0.5 * 255, 127.5 - 0.0458 * 255], atol=1e-3)


def direct_descriptor(ycc, row, col, sigma):
    """Direct convolution at an integer pixel: sum_k I(x - k) G(k), G sampled and normalised."""
    r = int(np.ceil(4 * sigma))
    k = np.arange(-r, r + 1)
    g = np.exp(-0.5 * (k / sigma) ** 2)
    g /= g.sum()
    dg = -k / sigma**2 * g * sigma  # sigma * G'(k), applied as a convolution
    patch = ycc[row - k[:, None], col - k[None, :]]  # patch[i, j] = I(row - k_i, col - k_j)
    g0 = np.einsum("i,j,ijc->c", g, g, patch)
    gx = np.einsum("i,j,ijc->c", g, dg, patch)
    gy = np.einsum("i,j,ijc->c", dg, g, patch)
    y, cb, cr = range(3)
    return np.array([gx[y], gy[y], g0[cb], gx[cb], gy[cb], g0[cr], gx[cr], gy[cr]])


@pytest.mark.parametrize("sigma", [2.0, 3.0])
def test_descriptors_match_a_direct_convolution_at_integer_positions(sigma):
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (K.height, K.width, 3)).astype(np.uint8)
    pixels = np.array([[60, 40], [100, 75], [140, 100], [77, 91]], dtype=float)  # (u, v)
    z = 30.0
    points = np.column_stack(
        [(pixels[:, 0] - K.cx) * z / K.fx, (pixels[:, 1] - K.cy) * z / K.fy, np.full(4, z)]
    )
    np.testing.assert_allclose(project_points(points, K), pixels, atol=1e-9)
    ours = sample_descriptors(image, points_camera=points, intrinsics=K, sigma0=sigma)
    ycc = rgb_to_paper_ycbcr(image).astype(np.float64)
    expected = np.stack([direct_descriptor(ycc, int(v), int(u), sigma) for u, v in pixels])
    np.testing.assert_allclose(ours, expected, rtol=1e-4, atol=1e-3)


def test_derivative_sign_and_scale_on_a_ramp():
    cols = np.arange(K.width, dtype=np.float32)
    grey = np.repeat((50 + 0.5 * cols)[None, :, None], K.height, axis=0).repeat(3, axis=2)
    bank = GaussianDerivativeFilter(2.5)
    stack = bank.filter(rgb_to_paper_ycbcr(grey), Region(50, 50, 60, 40))
    d = GaussianDerivativeFilter.descriptors(stack[20, 30])
    assert d[0] == pytest.approx(2.5 * 0.5, rel=1e-3)  # sigma * dY/dx, Y of grey = grey
    assert d[1] == pytest.approx(0.0, abs=1e-4)


def test_bilinear_sampling_is_exact_for_linear_images():
    rows, cols = np.mgrid[0:20, 0:30].astype(np.float64)
    image = np.stack([2 * cols + 3 * rows, rows - cols], axis=2)
    u = np.array([0.0, 3.25, 17.5, 28.99])
    v = np.array([0.0, 4.75, 10.1, 18.5])
    np.testing.assert_allclose(
        bilinear_sample(image, u, v), np.column_stack([2 * u + 3 * v, v - u]), atol=1e-9
    )
    clamped = bilinear_sample(image, np.array([-5.0, np.nan]), np.array([100.0, 0.0]))
    np.testing.assert_allclose(clamped[:, 0], [3 * 18.999999, 0.0], atol=1e-4)


def test_local_appearance_recovers_a_planted_linear_model():
    rng = np.random.default_rng(1)
    n_samples, n_points, k = 60, 40, 6
    alpha = rng.normal(size=(n_samples, k))
    d0 = rng.normal(0, 10, (n_points, 8))
    m_d = rng.normal(0, 0.05, (n_points, 8, k))
    strong = [3, 11, 17, 29]
    for j, p in enumerate(strong):
        m_d[p, :, j] = rng.normal(0, 5, 8)  # point p carries parameter j
    descriptors = d0 + np.einsum("pdk,sk->spd", m_d, alpha) + rng.normal(0, 1e-3, (n_samples, n_points, 8))
    model = train_local_appearance(descriptors, alpha, sigma0=2.0, n_points=4)
    assert set(model.point_indices) == set(strong)
    np.testing.assert_allclose(model.d0, d0[model.point_indices], atol=1e-2)
    np.testing.assert_allclose(model.M_D, m_d[model.point_indices], atol=1e-2)
    assert model.training_cost == pytest.approx(1e-6, rel=0.3)
    constant = train_local_appearance(descriptors, alpha, sigma0=2.0, linear=False, point_indices=strong)
    assert constant.kind == "la_cst" and not np.any(constant.M_D)
    np.testing.assert_allclose(constant.d0, descriptors[:, strong].mean(axis=0))
    back = type(model).from_slot(model.to_slot())
    np.testing.assert_array_equal(back.M_D, model.M_D)


def test_point_selection_takes_turns_and_honours_candidates():
    m = np.zeros((10, 8, 2))
    m[0, :, 0], m[1, :, 0], m[2, :, 1], m[3, :, 1] = 4.0, 3.0, 2.0, 1.0
    assert list(select_points(m, np.ones(2), n_points=2)) == [0, 2]
    assert list(select_points(m, np.ones(2), n_points=4)) == [0, 1, 2, 3]
    assert list(select_points(m, np.ones(2), n_points=2, candidates=[1, 3, 5])) == [1, 3]
    with pytest.raises(ValueError, match="cannot select 4 points from 3"):
        select_points(m, np.ones(2), n_points=4, candidates=[1, 3, 5])


def square_mesh():
    shape = np.array([[-3.0, -3.0, 0.0], [3.0, -3.0, 0.0], [3.0, 3.0, 0.0], [-3.0, 3.0, 0.0]])
    return shape, np.array([[0, 1, 2], [0, 2, 3]])


def test_texture_layout_weights_cover_the_projected_area():
    shape, tris = square_mesh()
    pose = np.array([0.0, 0.0, 40.0, 0.0, 0.0, 0.0])
    layout = texture_layout(
        neutral_shape=shape, triangles=tris, neutral_pose=pose, intrinsics=K, density_px=3.0
    )
    uv = project_points(shape + pose[:3], K)
    area = np.ptp(uv[:, 0]) * np.ptp(uv[:, 1])
    assert layout.sample_weights(uv).sum() == pytest.approx(area, rel=1e-9)
    assert layout.n_samples == pytest.approx(area / 9.0, rel=0.15)
    assert np.all(layout.sample_weights(uv[:, ::-1] * [1, 1]) >= 0)
    flipped = uv.copy()
    flipped[:, 0] = -flipped[:, 0] + 200  # mirror: the square now faces away
    assert layout.sample_weights(flipped).sum() == 0.0


def test_texture_model_recovers_a_planted_linear_appearance():
    shape, tris = square_mesh()
    pose = np.array([0.0, 0.0, 40.0, 0.0, 0.0, 0.0])
    layout = texture_layout(
        neutral_shape=shape, triangles=tris, neutral_pose=pose, intrinsics=K, density_px=4.0
    )
    rng = np.random.default_rng(2)
    alpha = rng.normal(size=(12, 2))
    c0, m = np.array([120.0, 90.0, 60.0]), np.array([[10.0, -3.0], [0.0, 5.0], [-4.0, 2.0]])
    images = [np.broadcast_to(c0 + m @ a, (K.height, K.width, 3)).astype(np.float32) for a in alpha]
    shapes = np.repeat(shape[None], 12, axis=0)
    poses = np.repeat(pose[None], 12, axis=0)
    tex = train_texture_appearance(
        images, layout=layout, shapes_head=shapes, poses=poses, alpha=alpha, intrinsics=K
    )
    np.testing.assert_allclose(tex.I0, np.broadcast_to(c0, tex.I0.shape), atol=1e-3)
    np.testing.assert_allclose(tex.M_I, np.broadcast_to(m, tex.M_I.shape), atol=1e-3)
    assert tex.explained_variance == pytest.approx(1.0, abs=1e-6)
    cst = train_texture_appearance(
        images,
        layout=layout,
        shapes_head=shapes,
        poses=poses,
        alpha=alpha,
        intrinsics=K,
        linear=False,
    )
    np.testing.assert_allclose(cst.I0[0], np.mean([c0 + m @ a for a in alpha], axis=0), atol=1e-3)
    back = type(tex).from_slot(tex.to_slot(), triangles=tris)
    # Stored as float32 (half the artifact): within its precision, and exactly so a second time.
    np.testing.assert_allclose(back.M_I, tex.M_I, rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(back.M_I, back.M_I.astype(np.float32))
    np.testing.assert_allclose(luminance_normalised([[10.0, 20.0, 70.0]]), [[0.1, 0.2, 0.7]])


def test_gaussian_kernels_are_normalised():
    g, dg = gaussian_kernels(2.0)
    assert g.sum() == pytest.approx(1.0)
    assert dg.sum() == pytest.approx(0.0, abs=1e-7)
    k = np.arange(-8, 9)
    assert (k * dg).sum() == pytest.approx(2.0, rel=1e-3)  # sigma * d/dx of x is sigma
