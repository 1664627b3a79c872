"""The project's one renderer: a textured, optionally Lambert-shaded triangle mesh seen by a
calibrated pinhole camera, drawn with moderngl on a headless EGL context (Mesa llvmpipe on CPU).

Used by the demo-speaker generator (the synthetic camera), by the decoder (delegates) and by the
texture-mapping appearance models. Conventions are those of :mod:`proto.camera`: vertices are in
the camera frame (cm), the image has its origin at the centre of the top-left pixel, and lens
distortion is assumed removed. Texture coordinates ``(u, v)`` are in ``[0, 1]``, ``u`` across
texture columns and ``v`` down the rows (row 0 is ``v = 0``).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.camera import Intrinsics

__all__ = [
    "Lighting",
    "MeshRenderer",
    "RendererUnavailableError",
    "Rendering",
    "boundary_edges",
    "vertex_normals",
]

DEBIAN_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"

# Mesh vertices are drawn where they are. The edge blend's quads (MeshRenderer.set_mesh's
# smooth_edges) come after the mesh in the same draw: each quad vertex names its edge's two ends
# and the third vertex of the edge's triangle (on the inside), and which corner it is; it reads
# their current positions from the mesh's own vertex buffer (bound as a storage buffer) and
# lands half the blend's width across the edge in the image, inside or outside, depth_bias cm
# nearer the camera (so the quad wins the depth test against its own face, not against geometry
# in front of it).
_VERTEX_SHADER = """
#version 430
uniform mat4 projection;
uniform vec2 viewport;
uniform float edge_width;
uniform float depth_bias;
layout(std430, binding = 0) readonly buffer Positions { float positions[]; };
layout(std430, binding = 1) readonly buffer Normals { float normals[]; };
in vec3 in_position;
in vec2 in_uv;
in vec3 in_normal;
in ivec4 in_edge;
out vec2 v_uv;
out vec3 v_normal;
out float v_offset;
flat out int v_edge;
vec3 position_of(int i) { return vec3(positions[3 * i], positions[3 * i + 1], positions[3 * i + 2]); }
vec2 window_of(vec4 p) { return (p.xy / p.w * 0.5 + 0.5) * viewport; }
void main() {
    v_uv = in_uv;
    if (in_edge.x < 0) {
        gl_Position = projection * vec4(in_position, 1.0);
        v_normal = in_normal;
        v_offset = 0.0;
        v_edge = 0;
        return;
    }
    vec4 a = projection * vec4(position_of(in_edge.x), 1.0);
    vec4 b = projection * vec4(position_of(in_edge.y), 1.0);
    vec4 c = projection * vec4(position_of(in_edge.z), 1.0);
    vec2 along = normalize(window_of(b) - window_of(a) + vec2(1e-9, 0.0));
    vec2 outwards = vec2(-along.y, along.x);
    if (dot(outwards, window_of(c) - window_of(a)) > 0.0) outwards = -outwards;
    int end = in_edge.w < 2 ? in_edge.x : in_edge.y;
    float offset = (in_edge.w % 2 == 0 ? -0.5 : 0.5) * edge_width;
    vec3 p = position_of(end);
    vec4 clip = projection * vec4(p, 1.0);
    vec4 nearer = projection * vec4(p - vec3(0.0, 0.0, depth_bias), 1.0);
    vec2 w = window_of(clip) + outwards * offset;
    gl_Position = vec4((w / viewport * 2.0 - 1.0) * clip.w, nearer.z / nearer.w * clip.w, clip.w);
    v_normal = vec3(normals[3 * end], normals[3 * end + 1], normals[3 * end + 2]);
    v_offset = offset;
    v_edge = 1;
}
"""

_FRAGMENT_SHADER = """
#version 430
uniform sampler2D albedo;
uniform sampler2D detail;
uniform int detailed;
uniform vec3 light_direction;
uniform float ambient;
uniform float diffuse;
uniform int lit;
uniform float edge_width;
uniform vec3 background;
in vec2 v_uv;
in vec3 v_normal;
in float v_offset;
flat in int v_edge;
out vec4 colour;
void main() {
    vec3 rgb = texture(albedo, v_uv).rgb;
    if (detailed == 1) rgb += texture(detail, v_uv).rgb - 128.0 / 255.0;
    if (lit == 1) {
        vec3 n = normalize(v_normal);
        if (n.z > 0.0) n = -n;  // face the camera whatever the winding
        rgb *= ambient + diffuse * max(dot(n, light_direction), 0.0);
    }
    if (v_edge == 1) {
        // The fraction of the pixel inside the edge, for a box filter edge_width px wide.
        float inside = clamp(0.5 - v_offset / edge_width, 0.0, 1.0);
        colour = vec4(mix(background, rgb, inside), inside);
    } else {
        colour = vec4(rgb, 1.0);
    }
}
"""


#: :meth:`MeshRenderer.set_mesh`'s ``smooth_edges`` blend the mesh into the background over this
#: many output pixels across each edge (1: a box filter, an anti-aliased edge, within 0.005 of a
#: 16x supersampled render's coverage where a hard edge is 0.065 off; more: softer, the area kept).
EDGE_WIDTH_PX = 1.5
#: The edge quads are drawn this much nearer the camera (cm) than their edge, so that they win
#: the depth test against the edge's own face but not against geometry in front of it.
EDGE_DEPTH_BIAS_CM = 0.5


def boundary_edges(triangles: ArrayLike) -> NDArray[np.int32]:
    """The boundary of a triangle mesh ``(n, 3)``: the edges that belong to one triangle only
    (the outline and the rims of holes), as ``(n_edges, 3)`` rows ``(a, b, c)``: the edge's two
    vertices, then the third vertex of its triangle (on the inside of the edge)."""
    tri = np.asarray(triangles, dtype=np.int32).reshape(-1, 3)
    rows = np.vstack([tri[:, [0, 1, 2]], tri[:, [1, 2, 0]], tri[:, [2, 0, 1]]])
    key = np.sort(rows[:, :2], axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return np.ascontiguousarray(rows[counts[inverse.ravel()] == 1], dtype=np.int32)


class RendererUnavailableError(RuntimeError):
    """No headless OpenGL context could be created."""


@dataclass(frozen=True, slots=True)
class Lighting:
    """Lambertian lighting: ``albedo * (ambient + diffuse * max(n . l, 0))``.

    ``direction`` is the unit vector from the surface towards the light, in the camera frame.
    """

    direction: tuple[float, float, float]
    ambient: float
    diffuse: float


@dataclass(frozen=True, slots=True)
class Rendering:
    """A rendered frame.

    Attributes
    ----------
    image
        ``(height, width, 3)`` float32 RGB in ``[0, 255]``.
    coverage
        ``(height, width)`` float32 in ``[0, 1]``: fraction of each pixel covered by the mesh
        (the paper's set S of rendered pixels is ``coverage == 1``).
    """

    image: NDArray[np.float32]
    coverage: NDArray[np.float32]


def vertex_normals(vertices: ArrayLike, triangles: ArrayLike) -> NDArray[np.float32]:
    """Area-weighted vertex normals ``(n_vertices, 3)`` (unit length, float32) of a mesh."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    normals = np.zeros_like(v)
    flat = t.ravel()
    for axis in range(3):
        normals[:, axis] = np.bincount(flat, weights=np.repeat(face[:, axis], 3), minlength=len(v))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    out: NDArray[np.float32] = (normals / np.maximum(length, 1e-12)).astype(np.float32)
    return out


def projection_matrix(intrinsics: Intrinsics, *, near: float, far: float) -> NDArray[np.float64]:
    """OpenGL clip matrix reproducing :func:`proto.camera.project_points` (without distortion).

    Window coordinates have pixel centres at half-integers and ``y`` up; image rows are flipped
    after read-back, so image pixel centre ``(u, v)`` lands on window ``(u + 0.5, H - v - 0.5)``.
    """
    w, h = intrinsics.width, intrinsics.height
    return np.array(
        [
            [2.0 * intrinsics.fx / w, 0.0, 2.0 * (intrinsics.cx + 0.5) / w - 1.0, 0.0],
            [0.0, -2.0 * intrinsics.fy / h, 1.0 - 2.0 * (intrinsics.cy + 0.5) / h, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2.0 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def _create_context() -> Any:
    import moderngl

    errors = []
    tries: list[dict[str, Any]] = [
        {"backend": "egl"},
        {"backend": "egl", "libgl": "libGL.so.1", "libegl": "libEGL.so.1"},
    ]
    for settings in tries:
        try:
            return moderngl.create_standalone_context(**settings)
        except Exception as exc:  # moderngl raises bare Exception for a missing library
            errors.append(str(exc))
    raise RendererUnavailableError(
        f"no headless OpenGL (EGL) context: install the Debian packages {DEBIAN_PACKAGES} "
        f"({'; '.join(errors)})"
    )


class MeshRenderer:
    """Render a textured triangle mesh into an image of the given camera.

    The mesh topology and texture are set once (``set_mesh``, ``set_texture``); each frame then
    passes only vertex positions (and normals when lit). Use as a context manager, or call
    :meth:`close`.

    Each renderer owns its OpenGL context, and every method makes that context current for the
    duration of its OpenGL calls (restoring the previous one after): any number of renderers
    (one delegate per speaker, the synthetic camera, the texture models) can be used in any
    order in one thread. OpenGL object names are per context, so a draw issued while another
    renderer's context is current would write this renderer's vertices into that one's buffers.

    Parameters
    ----------
    intrinsics
        Output camera; distortion is ignored.
    supersample
        Render at this factor and average down (anti-aliasing), e.g. 2 or 3.
    near, far
        Clipping depths, cm.
    background
        RGB in ``[0, 255]`` for pixels the mesh does not cover.
    """

    def __init__(
        self,
        intrinsics: Intrinsics,
        *,
        supersample: int = 1,
        near: float = 1.0,
        far: float = 500.0,
        background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        import moderngl

        self.intrinsics = intrinsics
        self.supersample = int(supersample)
        dense = intrinsics.scaled(self.supersample)
        self._size = (dense.width, dense.height)
        self._background = tuple(c / 255.0 for c in background)
        self._ctx = _create_context()
        with self._ctx:
            self._ctx.enable(moderngl.DEPTH_TEST)
            self._program = self._ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
            self._program["projection"].write(
                projection_matrix(dense, near=near, far=far).T.astype("f4").tobytes()
            )
            self._program["viewport"].value = self._size
            self._program["edge_width"].value = EDGE_WIDTH_PX * self.supersample
            self._program["depth_bias"].value = EDGE_DEPTH_BIAS_CM
            self._program["background"].value = self._background
            self._fbo = self._ctx.framebuffer(
                color_attachments=[self._ctx.renderbuffer(self._size, components=4)],
                depth_attachment=self._ctx.depth_renderbuffer(self._size),
            )
        self._vao: Any = None
        self._buffers: dict[str, Any] = {}
        self._texture: Any = None
        self._spare: Any = None
        self._detail: Any = None
        self._n_vertices = 0
        self._triangles = np.zeros((0, 3), dtype=np.int32)

    def __enter__(self) -> MeshRenderer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Release the OpenGL context (and with it every object of this renderer)."""
        if self._ctx is not None:
            self._ctx.release()
            self._ctx = None

    def _current(self) -> Any:
        """Make this renderer's context current for a ``with`` block (the previous one after)."""
        if self._ctx is None:
            raise RuntimeError("MeshRenderer: used after close()")
        return self._ctx

    def set_mesh(self, *, triangles: ArrayLike, uv: ArrayLike, smooth_edges: ArrayLike | None = None) -> None:
        """Set the topology ``(n_triangles, 3)`` and texture coordinates ``(n_vertices, 2)``.

        ``smooth_edges`` ``(n_edges, 3)``: boundary edges to blend into the background, as
        :func:`boundary_edges` gives them (its rows, or some of them: edges seen against the
        background, such as a delegate's outline). Each pixel within ``EDGE_WIDTH_PX / 2`` of
        such an edge becomes the mix of the mesh's colour and the background by the fraction
        of it inside the mesh (a box filter of that width across the edge), instead of the
        staircase of whole pixels: an anti-aliased silhouette for two thin triangles an edge,
        placed by the vertex shader in the mesh's own draw (llvmpipe: multisampling or
        supersampling tripled a 640x480 delegate's render, issue 24). The coverage of
        :meth:`render` is that fraction there.
        """
        tri = np.ascontiguousarray(triangles, dtype=np.int32)
        uv_f = np.ascontiguousarray(uv, dtype=np.float32)
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise ValueError(f"triangles: expected shape (n, 3), got {tri.shape}")
        if uv_f.ndim != 2 or uv_f.shape[1] != 2:
            raise ValueError(f"uv: expected shape (n, 2), got {uv_f.shape}")
        if tri.size and (tri.min() < 0 or tri.max() >= len(uv_f)):
            raise ValueError("triangles: index out of range of the vertices")
        given = np.zeros((0, 3)) if smooth_edges is None else smooth_edges
        edges = np.ascontiguousarray(given, dtype=np.int32)
        if edges.ndim != 2 or edges.shape[1] != 3:
            raise ValueError(f"smooth_edges: expected shape (n, 3), got {edges.shape}")
        if edges.size and (edges.min() < 0 or edges.max() >= len(uv_f)):
            raise ValueError("smooth_edges: index out of range of the vertices")
        with self._current() as ctx:
            if self._vao is not None:
                self._vao.release()
            for buffer in self._buffers.values():
                buffer.release()
            self._n_vertices = len(uv_f)
            self._triangles = tri
            # The edge quads' vertices follow the mesh's (4 an edge: its first end inside, then
            # outside, its second end likewise), their triangles the mesh's. Their rows of the
            # position and normal buffers are never written: the vertex shader reads their ends'
            # rows instead; they exist because every attribute covers every vertex.
            n, n_quads = self._n_vertices, len(edges)
            ends = np.c_[edges[:, 0], edges[:, 0], edges[:, 1], edges[:, 1]].ravel()
            corner = np.c_[edges[:, :3].repeat(4, axis=0), np.tile(np.arange(4, dtype=np.int32), n_quads)]
            mesh_rows = np.tile(np.array([-1, 0, 0, 0], dtype=np.int32), (n, 1))
            first = n + 4 * np.arange(n_quads, dtype=np.int32)[:, None]
            quads = first + np.array([0, 1, 2, 1, 3, 2], dtype=np.int32)
            self._buffers = {
                "position": ctx.buffer(reserve=(n + 4 * n_quads) * 12),
                "normal": ctx.buffer(
                    np.tile(np.array([0, 0, -1], dtype=np.float32), (n + 4 * n_quads, 1)).tobytes()
                ),
                "uv": ctx.buffer(np.ascontiguousarray(np.vstack([uv_f, uv_f[ends]])).tobytes()),
                "edge": ctx.buffer(np.ascontiguousarray(np.vstack([mesh_rows, corner]), np.int32).tobytes()),
                "index": ctx.buffer(np.ascontiguousarray(np.vstack([tri, quads.reshape(-1, 3)])).tobytes()),
            }
            self._buffers["position"].bind_to_storage_buffer(0)
            self._buffers["normal"].bind_to_storage_buffer(1)
            self._vao = ctx.vertex_array(
                self._program,
                [
                    (self._buffers["position"], "3f", "in_position"),
                    (self._buffers["uv"], "2f", "in_uv"),
                    (self._buffers["normal"], "3f", "in_normal"),
                    (self._buffers["edge"], "4i", "in_edge"),
                ],
                index_buffer=self._buffers["index"],
            )

    def set_texture(self, texture: ArrayLike, *, mipmaps: bool = True) -> None:
        """Set the albedo texture, ``(rows, cols, 3)`` uint8 RGB or ``(rows, cols, 4)`` RGBA (the
        alpha channel is not used; row 0 is ``v = 0``); without ``mipmaps`` it is sampled
        bilinearly (cheaper to update every frame)."""
        with self._current() as ctx:
            self._upload_texture(ctx, texture, mipmaps=mipmaps)

    def set_detail(self, detail: ArrayLike, *, mipmaps: bool = True) -> None:
        """Add a static detail texture ``(rows, cols, 3)`` uint8 to the albedo: each pixel's colour
        is the albedo plus ``(detail - 128) / 255``, sampled bilinearly from the nearest mipmap
        level, or without ``mipmaps`` from the texture as given (a caller that prefilters it to
        the one level its image size needs: llvmpipe's first mipmap build in a context costs
        about 90 ms, 150 ms more to build a delegate)."""
        import moderngl

        tex = np.ascontiguousarray(detail, dtype=np.uint8)
        if tex.ndim != 3 or tex.shape[2] != 3:
            raise ValueError(f"detail: expected shape (rows, cols, 3), got {tex.shape}")
        rgba = np.ascontiguousarray(cv2.cvtColor(tex, cv2.COLOR_RGB2RGBA))
        with self._current() as ctx:
            if self._detail is not None:
                self._detail.release()
            self._detail = ctx.texture((tex.shape[1], tex.shape[0]), 4, rgba.data, alignment=1)
            self._detail.repeat_x = False
            self._detail.repeat_y = False
            # The nearest level, sampled bilinearly: trilinear filtering cost llvmpipe +0.5 ms a
            # 320x240 delegate (+30 %), the nearest level +0.1-0.4 ms (2026-12-24).
            minify = moderngl.LINEAR_MIPMAP_NEAREST if mipmaps else moderngl.LINEAR
            self._detail.filter = (minify, moderngl.LINEAR)
            if mipmaps:
                self._detail.build_mipmaps()
            self._program["detail"].value = 1
            self._program["detailed"].value = 1

    def _upload_texture(self, ctx: Any, texture: ArrayLike, *, mipmaps: bool) -> None:
        """:meth:`set_texture`, inside this renderer's current context ``ctx``."""
        import moderngl

        tex = np.ascontiguousarray(texture, dtype=np.uint8)
        if tex.ndim != 3 or tex.shape[2] not in (3, 4):
            raise ValueError(f"texture: expected shape (rows, cols, 3) or (rows, cols, 4), got {tex.shape}")
        if tex.shape[2] == 3:
            # Stored as RGBA: llvmpipe uploads RGBA 10x faster than RGB (2 against 20 us, 128^2).
            tex = np.asarray(cv2.cvtColor(tex, cv2.COLOR_RGB2RGBA), dtype=np.uint8)
        size = (tex.shape[1], tex.shape[0])
        # Two textures used in turn: a write never waits for the rasteriser to be done with the
        # texture of the draw before (llvmpipe waited 0.35 ms a frame at 16 speakers; used in
        # turn, the write left cProfile's top ten).
        self._spare, self._texture = self._texture, self._spare
        if self._texture is None or self._texture.size != size:
            if self._texture is not None:
                self._texture.release()
            self._texture = ctx.texture(size, 4, alignment=1)
            self._texture.repeat_x = False
            self._texture.repeat_y = False
        self._texture.filter = (
            moderngl.LINEAR_MIPMAP_LINEAR if mipmaps else moderngl.LINEAR,
            moderngl.LINEAR,
        )
        self._texture.write(np.ascontiguousarray(tex).data)
        if mipmaps:
            self._texture.build_mipmaps()

    def draw(
        self,
        *,
        vertices: ArrayLike,
        normals: ArrayLike | None = None,
        lighting: Lighting | None = None,
        texture: ArrayLike | None = None,
    ) -> None:
        """Queue the drawing of the mesh with these camera-frame vertices ``(n_vertices, 3)``
        (cm), with a new ``texture`` (as :meth:`set_texture` without mipmaps) when given;
        :meth:`read_rgb8` returns the picture. Leaving this renderer's context flushes the
        commands, so that the rasteriser's threads draw while the caller prepares the next
        delegate (the decoder draws every speaker of a batch, then reads them back)."""
        if self._vao is None or (self._texture is None and texture is None):
            raise RuntimeError("MeshRenderer: call set_mesh() and set_texture() before render()")
        pos = np.ascontiguousarray(vertices, dtype=np.float32)
        if pos.shape != (self._n_vertices, 3):
            raise ValueError(f"vertices: expected shape ({self._n_vertices}, 3), got {pos.shape}")
        if lighting is not None and normals is None:
            normals = vertex_normals(pos, self._triangles)
        with self._current() as ctx:
            if texture is not None:
                self._upload_texture(ctx, texture, mipmaps=False)
            self._buffers["position"].write(np.ascontiguousarray(pos).data)
            self._program["lit"].value = 0 if lighting is None else 1
            if lighting is not None:
                self._buffers["normal"].write(np.ascontiguousarray(normals, dtype=np.float32).tobytes())
                direction = np.asarray(lighting.direction, dtype=np.float64)
                self._program["light_direction"].value = tuple(direction / np.linalg.norm(direction))
                self._program["ambient"].value = lighting.ambient
                self._program["diffuse"].value = lighting.diffuse
            self._fbo.use()
            self._fbo.clear(*self._background, 0.0)
            self._texture.use(0)
            if self._detail is not None:
                self._detail.use(1)
            self._vao.render()

    def _read(self, *, components: int) -> NDArray[np.uint8]:
        """The framebuffer: ``(dense height, dense width, components)`` uint8, rows top to bottom."""
        with self._current():
            data = self._fbo.read(components=components, dtype="f1", alignment=1)
        raw = np.frombuffer(data, dtype=np.uint8)
        return raw.reshape(self._size[1], self._size[0], components)[::-1]

    def read_rgb8(self) -> NDArray[np.uint8]:
        """The last :meth:`draw` as ``(height, width, 3)`` uint8 RGB."""
        # RGBA, then a conversion: llvmpipe reads 4 components 6x faster than 3 (0.02 against
        # 0.13 ms at 320x240; the conversion 0.02 ms).
        rgba = self._read(components=4)
        if self.supersample > 1:
            size = (self.intrinsics.width, self.intrinsics.height)
            rgba = np.asarray(cv2.resize(rgba, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
        return np.asarray(cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), dtype=np.uint8)

    def render(
        self,
        *,
        vertices: ArrayLike,
        normals: ArrayLike | None = None,
        lighting: Lighting | None = None,
    ) -> Rendering:
        """Draw the mesh with these camera-frame vertex positions ``(n_vertices, 3)`` (cm).

        With ``lighting`` the texture is Lambert-shaded with ``normals`` (computed from the mesh
        when omitted); without it the texture is drawn as is (texture mapping).
        """
        self.draw(vertices=vertices, normals=normals, lighting=lighting)
        rgba = self._read(components=4).astype(np.float32)
        if self.supersample > 1:
            size = (self.intrinsics.width, self.intrinsics.height)
            rgba = np.asarray(cv2.resize(rgba, size, interpolation=cv2.INTER_AREA), dtype=np.float32)
        return Rendering(image=np.ascontiguousarray(rgba[..., :3]), coverage=rgba[..., 3] / 255.0)

    def render_rgb8(
        self,
        *,
        vertices: ArrayLike,
        normals: ArrayLike | None = None,
        lighting: Lighting | None = None,
    ) -> NDArray[np.uint8]:
        """As :meth:`render`, but only the image, as ``(height, width, 3)`` uint8 RGB: the
        decoder's fast path (no float conversion, no coverage)."""
        self.draw(vertices=vertices, normals=normals, lighting=lighting)
        return self.read_rgb8()
