import cv2
import numpy as np
import pytest

from decoder.renderer import Lighting, MeshRenderer, boundary_edges, vertex_normals
from proto.camera import Intrinsics, project_points

K = Intrinsics(160, 120, 200.0, 200.0, 79.5, 59.5)
QUAD = np.array([[-2.0, -2.0, 30.0], [2.0, -2.0, 30.0], [2.0, 2.0, 30.0], [-2.0, 2.0, 30.0]])
TRIS = np.array([[0, 1, 2], [0, 2, 3]])
UV = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


@pytest.fixture(scope="module")
def renderer():
    with MeshRenderer(K, supersample=4, background=(10, 20, 30)) as r:
        yield r


def half_texture():
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:32] = (255, 0, 0)  # top half (v < 0.5) red
    tex[32:] = (0, 0, 255)
    return tex


def test_coverage_matches_the_projection_of_the_corners(renderer):
    renderer.set_mesh(triangles=TRIS, uv=UV)
    renderer.set_texture(half_texture())
    out = renderer.render(vertices=QUAD)
    (u0, v0), (u1, v1) = project_points(QUAD[[0, 2]], K)
    # The mesh covers [u0, u1] x [v0, v1]; each pixel [c - 0.5, c + 0.5] is covered by its overlap.
    cols = np.arange(K.width)
    expected_col = np.clip(np.minimum(cols + 0.5, u1) - np.maximum(cols - 0.5, u0), 0, 1)
    row = int(round((v0 + v1) / 2))
    np.testing.assert_allclose(out.coverage[row], expected_col, atol=0.13)
    rows = np.arange(K.height)
    expected_row = np.clip(np.minimum(rows + 0.5, v1) - np.maximum(rows - 0.5, v0), 0, 1)
    np.testing.assert_allclose(out.coverage[:, K.width // 2], expected_row, atol=0.13)
    assert out.coverage.sum() == pytest.approx((u1 - u0) * (v1 - v0), rel=0.02)


def test_texture_orientation_and_background(renderer):
    renderer.set_mesh(triangles=TRIS, uv=UV)
    renderer.set_texture(half_texture())
    out = renderer.render(vertices=QUAD)
    (u0, v0), (u1, v1) = project_points(QUAD[[0, 2]], K)
    top = out.image[int(v0) + 3, int((u0 + u1) / 2)]
    bottom = out.image[int(v1) - 3, int((u0 + u1) / 2)]
    np.testing.assert_allclose(top, [255, 0, 0], atol=1)
    np.testing.assert_allclose(bottom, [0, 0, 255], atol=1)
    np.testing.assert_allclose(out.image[2, 2], [10, 20, 30], atol=1)
    assert out.coverage[2, 2] == 0.0


def test_lambert_shading(renderer):
    renderer.set_mesh(triangles=TRIS, uv=UV)
    renderer.set_texture(np.full((8, 8, 3), 200, np.uint8))
    centre = (K.height // 2, K.width // 2)
    for direction, expected in [
        ((0.0, 0.0, -1.0), 0.2 + 0.7),
        ((0.0, 0.6, -0.8), 0.2 + 0.7 * 0.8),
        ((0.0, 0.0, 1.0), 0.2),
    ]:
        out = renderer.render(vertices=QUAD, lighting=Lighting(direction=direction, ambient=0.2, diffuse=0.7))
        assert out.image[centre][0] == pytest.approx(200 * expected, abs=1.5)


def test_depth_test_keeps_the_nearer_surface(renderer):
    near = QUAD.copy()
    near[:, 2] = 20.0
    far = QUAD * [3, 3, 1]
    verts = np.concatenate([far, near])
    tris = np.concatenate([TRIS, TRIS + 4])
    uv = np.concatenate([np.full((4, 2), 0.25), np.full((4, 2), 0.75)])
    renderer.set_mesh(triangles=tris, uv=uv)
    renderer.set_texture(half_texture())
    out = renderer.render(vertices=verts)
    np.testing.assert_allclose(
        out.image[K.height // 2, K.width // 2], [0, 0, 255], atol=1
    )  # the near quad's blue


def test_bad_inputs(renderer):
    with pytest.raises(ValueError, match="index out of range"):
        renderer.set_mesh(triangles=[[0, 1, 9]], uv=UV)
    renderer.set_mesh(triangles=TRIS, uv=UV)
    with pytest.raises(ValueError, match=r"vertices: expected shape \(4, 3\)"):
        renderer.render(vertices=QUAD[:3])
    with pytest.raises(ValueError, match="texture: expected shape"):
        renderer.set_texture(np.zeros((4, 4), np.uint8))


def test_vertex_normals_of_a_plane():
    normals = vertex_normals(QUAD, TRIS)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0, atol=1e-6)


def test_a_detail_texture_adds_its_offset_from_128_to_the_albedo():
    with MeshRenderer(K, background=(10, 20, 30)) as r:
        r.set_mesh(triangles=TRIS, uv=UV)
        r.set_texture(np.full((8, 8, 3), 100, np.uint8))
        centre = (K.height // 2, K.width // 2)
        assert r.render_rgb8(vertices=QUAD)[centre].tolist() == [100, 100, 100]
        detail = np.full((64, 64, 3), 128, np.uint8)
        detail[..., 0], detail[..., 2] = 148, 98  # red +20, blue -30
        r.set_detail(detail)
        np.testing.assert_allclose(r.render_rgb8(vertices=QUAD)[centre], [120, 100, 70], atol=1)
        # A detail texture keeps the background where the mesh does not cover.
        assert r.render_rgb8(vertices=QUAD)[2, 2].tolist() == [10, 20, 30]
        with pytest.raises(ValueError, match="detail"):
            r.set_detail(np.zeros((8, 8), np.uint8))


def _star(n: int = 23, *, z: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """A wavy polygon (a fan around its centre), tilted in depth: edges at every angle."""
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False) + 0.1
    radius = 3.1 + 0.6 * np.sin(3 * angle)
    ring = np.c_[radius * np.cos(angle), radius * np.sin(angle), z + 0.5 * np.cos(angle)]
    vertices = np.vstack([[0.2, 0.1, z], ring])
    triangles = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])
    return vertices, triangles


def test_the_boundary_of_a_mesh_is_its_outline_with_the_inside_vertex():
    vertices, triangles = _star(7)
    edges = boundary_edges(triangles)
    assert sorted(map(tuple, np.sort(edges[:, :2], axis=1))) == sorted(
        (min(1 + i, 1 + (i + 1) % 7), max(1 + i, 1 + (i + 1) % 7)) for i in range(7)
    )
    assert (edges[:, 2] == 0).all()  # the fan's centre is inside every outline edge
    assert len(boundary_edges(TRIS)) == 4  # a quad of two triangles: not the diagonal


def test_smooth_edges_give_the_coverage_of_a_supersampled_render(monkeypatch):
    """White on black: with a 1 px blend, the edge pixels' values are the fraction of the pixel
    inside the mesh, as 16x supersampling measures it, to within a tenth of a hard edge's error,
    and the edge has no bias (the same area); the default blend and a wider one keep the area."""
    from decoder import renderer as renderer_module

    vertices, triangles = _star()
    uv = np.full((len(vertices), 2), 0.5)

    def white(supersample: int, smooth: bool) -> np.ndarray:
        with MeshRenderer(K, supersample=supersample) as r:
            r.set_mesh(triangles=triangles, uv=uv, smooth_edges=boundary_edges(triangles) if smooth else None)
            r.set_texture(np.full((4, 4, 3), 255, np.uint8))
            out = r.render(vertices=vertices)
            np.testing.assert_allclose(out.coverage, out.image[..., 0] / 255, atol=1 / 255)
            return out.coverage

    reference, hard, default = white(16, False), white(1, False), white(1, True)
    band = cv2.dilate(((reference > 0.001) & (reference < 0.999)).astype(np.uint8), np.ones((3, 3))) > 0
    hard_error = np.abs(hard - reference)[band].mean()
    assert hard_error > 0.05
    assert default.sum() == pytest.approx(reference.sum(), abs=3.0)
    monkeypatch.setattr(renderer_module, "EDGE_WIDTH_PX", 1.0)
    box = white(1, True)
    assert np.abs(box - reference)[band].mean() < hard_error / 10
    assert box.sum() == pytest.approx(reference.sum(), abs=3.0)
    monkeypatch.setattr(renderer_module, "EDGE_WIDTH_PX", 3.0)
    wide = white(1, True)
    assert wide.sum() == pytest.approx(reference.sum(), abs=3.0)
    partial = (reference > 0.01) & (reference < 0.99)
    assert ((wide > 0.01) & (wide < 0.99)).sum() > 2 * partial.sum()


def test_a_smooth_edge_behind_a_nearer_surface_stays_hidden():
    """The edge blend passes the depth test only against its own face: a quad in front of the
    outline keeps its colour."""
    vertices, triangles = _star()
    cover = np.array([[-6.0, -1.0, 20.0], [6.0, -1.0, 20.0], [6.0, 1.0, 20.0], [-6.0, 1.0, 20.0]])
    verts = np.vstack([vertices, cover])
    tris = np.vstack([triangles, TRIS + len(vertices)])
    uv = np.vstack([np.full((len(vertices), 2), 0.25), np.full((4, 2), 0.75)])
    with MeshRenderer(K, background=(0, 255, 0)) as r:
        r.set_texture(half_texture())
        r.set_mesh(triangles=tris, uv=uv, smooth_edges=boundary_edges(triangles))
        smooth = r.render_rgb8(vertices=verts)
        r.set_mesh(triangles=tris, uv=uv)
        hard = r.render_rgb8(vertices=verts)
    blue = (hard == [0, 0, 255]).all(axis=2)
    inner_blue = cv2.erode(blue.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert inner_blue.sum() > 200
    np.testing.assert_array_equal(smooth[inner_blue], hard[inner_blue])
    assert (smooth != hard).any()  # the outline outside the quad is blended


def test_smooth_edges_are_checked():
    with MeshRenderer(K) as r:
        with pytest.raises(ValueError, match=r"smooth_edges: expected shape \(n, 3\)"):
            r.set_mesh(triangles=TRIS, uv=UV, smooth_edges=[[0, 1]])
        with pytest.raises(ValueError, match="smooth_edges: index out of range"):
            r.set_mesh(triangles=TRIS, uv=UV, smooth_edges=[[0, 1, 7]])
