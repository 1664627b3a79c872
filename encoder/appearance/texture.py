"""Texture-mapping (``tex``) appearance models (paper section 3.1, eq. 3).

The normalised-shape texture referential is a fixed set of surface samples on the model mesh:
each triangle gets ``L^2`` samples (the centroids of its ``L``-fold regular subdivision, in
barycentric coordinates), with ``L`` chosen so that at the neutral posture ``p0`` one sample
covers about ``density_px^2`` image pixels. The referential depends only on ``p0``. A sample's
3D position is linear in ``alpha`` (``S0 + S_M alpha``), like the mesh vertices.

Texture: ``I_tex = I0 + M_I @ alpha`` over the samples, RGB (``tex_lin``), or ``I0`` alone
(``tex_cst``: the mean of the training textures, or a single image such as the first frame).
Descriptors are luminance-normalised RGB, ``(R, G, B) / (R + G + B)``, as in the paper.

Synthesis and comparison use an *inverse mapping* rather than rendering (documented choice):
instead of rendering the textured mesh and comparing over the set S of rendered pixels, each
texture sample is projected into the analysed image, the (slightly pre-smoothed) image is
sampled there, and the squared differences are averaged with weights equal to the projected
image area each sample stands for (its triangle's projected area over ``L^2``). This is the same
sum over the face's image area as the paper's sum over S, discretised on the texture grid
instead of the pixel grid, and it needs no render per evaluation. Triangles that face away from
the camera get zero weight; occlusion by other parts of the face (the nose, at large head
rotations) is not modelled. The moderngl renderer (``decoder.renderer``) draws the same texture
for the decoder's delegates.

Pure: numpy and OpenCV array functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.appearance.image_ops import bilinear_sample
from proto._arrays import frozen_array
from proto.artifact import AppearanceModel
from proto.camera import Intrinsics, camera_from_head, project_points
from proto.texture_slot import (
    DETAIL_OFFSET,
    nearest_sample_map,
    parse_texture_slot,
    sample_uv,
    synthesize_texture,
)

F64 = NDArray[np.float64]

__all__ = [
    "TextureAppearance",
    "TextureLayout",
    "luminance_normalised",
    "predicted_texture_samples",
    "sample_texture",
    "signed_areas",
    "skin_detail",
    "smooth_for_texture",
    "texel_surface",
    "texture_layout",
    "train_texture_appearance",
]


@dataclass(frozen=True, slots=True)
class TextureLayout:
    """The texture referential: which triangle and where in it each sample lies.

    Attributes
    ----------
    triangles
        ``(n_triangles, 3)`` model mesh.
    sample_triangle
        ``(n_samples,)`` triangle of each sample.
    barycentric
        ``(n_samples, 3)`` barycentric coordinates.
    samples_per_triangle
        ``(n_triangles,)`` ``L^2`` (0 for triangles without samples).
    orientation
        +1 or -1: the sign of a front-facing triangle's projected signed area.
    """

    triangles: NDArray[np.int32]
    sample_triangle: NDArray[np.intp]
    barycentric: F64
    samples_per_triangle: F64
    orientation: float

    @property
    def n_samples(self) -> int:
        return len(self.sample_triangle)

    def positions(self, shape: ArrayLike) -> F64:
        """``(n_samples, 3)`` sample positions on a mesh shape ``(n_points, 3)``."""
        corners = np.asarray(shape, dtype=np.float64)[self.triangles[self.sample_triangle]]
        out: F64 = np.einsum("sc,scx->sx", self.barycentric, corners)
        return out

    def sample_weights(self, uv_vertices: ArrayLike) -> F64:
        """Image-area weight of each sample from projected mesh vertices ``(n_points, 2)``:
        projected triangle area over ``L^2``, zero for back-facing triangles."""
        signed = signed_areas(np.asarray(uv_vertices, dtype=np.float64), self.triangles)
        area = np.where(signed * self.orientation > 0, np.abs(signed), 0.0)
        per_sample = np.divide(
            area,
            self.samples_per_triangle,
            out=np.zeros_like(area),
            where=self.samples_per_triangle > 0,
        )
        weights: F64 = np.nan_to_num(per_sample[self.sample_triangle], nan=0.0)
        return weights


def signed_areas(uv_vertices: F64, triangles: NDArray[np.int32]) -> F64:
    """Signed areas ``(n_triangles,)`` of ``triangles`` over projected vertices ``(n_points, 2)``, px^2."""
    a, b, c = (uv_vertices[triangles[:, k]] for k in range(3))
    areas: F64 = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    return areas


def _subdivision_centroids(level: int) -> F64:
    """Barycentric centroids of the ``level^2`` sub-triangles of a regular subdivision."""
    points = []
    for i in range(level):
        for j in range(level - i):
            points.append(((i + 1.0 / 3.0) / level, (j + 1.0 / 3.0) / level))
            if i + j <= level - 2:
                points.append(((i + 2.0 / 3.0) / level, (j + 2.0 / 3.0) / level))
    ij = np.array(points)
    return np.column_stack([1.0 - ij.sum(axis=1), ij[:, 0], ij[:, 1]])


def _subdivision_levels(
    *,
    neutral_shape: ArrayLike,
    triangles: NDArray[np.int32],
    neutral_pose: ArrayLike,
    intrinsics: Intrinsics,
    density_px: float,
) -> tuple[NDArray[np.int_], float]:
    """Per triangle, its subdivision level (``level**2`` samples; 0 for a back-facing one), and
    the orientation (+1 or -1) of the front-facing triangles in the image."""
    pose = np.asarray(neutral_pose, dtype=np.float64)
    cam = camera_from_head(neutral_shape, translation=pose[:3], rotation=pose[3:])
    signed = signed_areas(project_points(cam, intrinsics), triangles)
    orientation = 1.0 if np.median(signed) > 0 else -1.0
    front = signed * orientation > 0
    levels: NDArray[np.int_] = np.where(
        front, np.maximum(1, np.rint(np.sqrt(np.abs(signed)) / density_px)), 0
    ).astype(int)
    return levels, orientation


def predicted_texture_samples(
    *,
    neutral_shape: ArrayLike,
    triangles: ArrayLike,
    neutral_pose: ArrayLike,
    intrinsics: Intrinsics,
    density_px: float = 4.0,
) -> int:
    """How many samples :func:`texture_layout` would make, without making them (the texture
    stage's allocations scale with it, so a build bounds them before the stage starts)."""
    levels, _ = _subdivision_levels(
        neutral_shape=neutral_shape,
        triangles=np.asarray(triangles, dtype=np.int32),
        neutral_pose=neutral_pose,
        intrinsics=intrinsics,
        density_px=density_px,
    )
    return int((levels.astype(np.int64) ** 2).sum())


def texture_layout(
    *,
    neutral_shape: ArrayLike,
    triangles: ArrayLike,
    neutral_pose: ArrayLike,
    intrinsics: Intrinsics,
    density_px: float = 4.0,
) -> TextureLayout:
    """The referential at the neutral posture ``p0`` (shape ``(n_points, 3)``, pose ``(6,)``)."""
    tris = np.asarray(triangles, dtype=np.int32)
    levels, orientation = _subdivision_levels(
        neutral_shape=neutral_shape,
        triangles=tris,
        neutral_pose=neutral_pose,
        intrinsics=intrinsics,
        density_px=density_px,
    )
    sample_triangle = []
    barycentric = []
    for t, level in enumerate(levels):
        if level == 0:
            continue
        bary = _subdivision_centroids(int(level))
        sample_triangle.append(np.full(len(bary), t))
        barycentric.append(bary)
    return TextureLayout(
        triangles=tris,
        sample_triangle=np.concatenate(sample_triangle).astype(np.intp),
        barycentric=np.concatenate(barycentric),
        samples_per_triangle=(levels**2).astype(np.float64),
        orientation=orientation,
    )


def smooth_for_texture(image_rgb: ArrayLike, *, density_px: float) -> NDArray[np.float32]:
    """Pre-smooth an RGB image before sampling it on the texture grid (anti-aliasing:
    Gaussian with ``sigma = density_px / 2``)."""
    img = np.asarray(image_rgb, dtype=np.float32)
    out: NDArray[np.float32] = np.asarray(cv2.GaussianBlur(img, (0, 0), density_px / 2.0), dtype=np.float32)
    return out


def luminance_normalised(rgb: ArrayLike) -> F64:
    """``(..., 3)`` RGB to ``(R, G, B) / (R + G + B)`` (paper section 3.2, last paragraph)."""
    c = np.asarray(rgb, dtype=np.float64)
    out: F64 = c / np.maximum(c.sum(axis=-1, keepdims=True), 1.0)
    return out


def sample_texture(
    smoothed_image: ArrayLike,
    layout: TextureLayout,
    *,
    shape_head: ArrayLike,
    pose: ArrayLike,
    intrinsics: Intrinsics,
) -> tuple[F64, F64]:
    """Warp an image into the referential: RGB ``(n_samples, 3)`` and area weights ``(n_samples,)``
    for a model shape ``(n_points, 3)`` seen with ``pose`` ``(6,)``."""
    return _sample_posed(smoothed_image, layout, _Posed.of(layout, shape_head, pose, intrinsics), intrinsics)


@dataclass(frozen=True, slots=True)
class _Posed:
    """A shape posed and projected once for the texture functions: camera-frame vertices
    ``(n_points, 3)``, their projections ``(n_points, 2)`` and the samples' ``(n_samples, 2)``."""

    cam: F64
    uv_vertices: F64
    uv_samples: F64

    @classmethod
    def of(
        cls, layout: TextureLayout, shape_head: ArrayLike, pose: ArrayLike, intrinsics: Intrinsics
    ) -> _Posed:
        p = np.asarray(pose, dtype=np.float64)
        cam = camera_from_head(shape_head, translation=p[:3], rotation=p[3:])
        return cls(cam, project_points(cam, intrinsics), project_points(layout.positions(cam), intrinsics))


def _sample_posed(
    smoothed_image: ArrayLike, layout: TextureLayout, posed: _Posed, intrinsics: Intrinsics
) -> tuple[F64, F64]:
    """:func:`sample_texture` of an already posed shape."""
    uv, uv_vertices = posed.uv_samples, posed.uv_vertices
    inside = (
        (uv[:, 0] >= 0)
        & (uv[:, 0] <= intrinsics.width - 1)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] <= intrinsics.height - 1)
    )
    weights = layout.sample_weights(uv_vertices) * inside
    return bilinear_sample(smoothed_image, uv[:, 0], uv[:, 1]), weights


#: A skin-only texture's sample is its own where the images' weights sum to at least this (else
#: the nearest such sample's), and its dependence on ``alpha`` is drawn towards 0 with the weight
#: of ``SKIN_PRIOR_IMAGES`` images.
SKIN_MIN_IMAGES = 2.0
SKIN_PRIOR_IMAGES = 2.0


def skin_coverage(
    layout: TextureLayout,
    *,
    shape_head: ArrayLike,
    pose: ArrayLike,
    intrinsics: Intrinsics,
    margin_px: float,
    ramp_px: float = 2.0,
) -> F64:
    """How surely each sample's image neighbourhood is the face itself, ``(n_samples,)`` in [0, 1].

    The posed mesh's front-facing triangles are rasterised into a coverage mask; a sample's
    weight is 0 within ``margin_px`` of the mask's edge (the silhouette against the background,
    and the inner lip edge against the mouth), rising to 1 over ``ramp_px``, times the cosine
    between its triangle's normal and the viewing ray (0 at grazing angles). Training weights
    from it keep background and mouth pixels out of the texture (issue 24): ``margin_px`` should
    cover the pre-smoothing's support (:func:`smooth_for_texture`) and the mesh's fitting error.
    """
    posed = _Posed.of(layout, shape_head, pose, intrinsics)
    return _coverage_posed(layout, posed, intrinsics, margin_px=margin_px, ramp_px=ramp_px)


def _coverage_posed(
    layout: TextureLayout, posed: _Posed, intrinsics: Intrinsics, *, margin_px: float, ramp_px: float = 2.0
) -> F64:
    """:func:`skin_coverage` of an already posed shape."""
    inside, facing = _edge_distance_and_facing(posed, layout.triangles, layout.orientation, intrinsics)
    uv = posed.uv_samples
    depth = bilinear_sample(inside[..., None], uv[:, 0], uv[:, 1])[:, 0]
    coverage = np.clip((depth - margin_px) / ramp_px, 0.0, 1.0)
    weights: F64 = coverage * facing[layout.sample_triangle]
    return weights


def _edge_distance_and_facing(
    posed: _Posed, tris: NDArray[np.int32], orientation: float, intrinsics: Intrinsics
) -> tuple[F64, F64]:
    """The distance (px) of each pixel inside the posed mesh's front-facing triangles from the
    edge of their union ``(height, width)`` (0 outside), and per triangle the cosine between its
    normal and the viewing ray (0 for a triangle facing away) ``(n_triangles,)``."""
    cam = posed.cam
    signed = signed_areas(posed.uv_vertices, tris)
    front = (signed * orientation > 0) & np.isfinite(signed)
    mask = np.zeros((intrinsics.height, intrinsics.width), np.uint8)
    shift = 4  # sub-pixel vertices: 1/16 px
    polygons = np.rint(posed.uv_vertices[tris[front]] * (1 << shift)).astype(np.int32)
    cv2.fillPoly(mask, list(polygons), 1, lineType=cv2.LINE_8, shift=shift)
    inside = np.asarray(cv2.distanceTransform(mask, cv2.DIST_L2, 5), dtype=np.float64)
    corners = cam[tris]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    rays = corners.mean(axis=1)
    cosine = np.abs(np.einsum("tx,tx->t", normals, rays)) / np.maximum(
        np.linalg.norm(normals, axis=1) * np.linalg.norm(rays, axis=1), 1e-12
    )
    facing: F64 = np.where(front, np.nan_to_num(cosine), 0.0)
    return inside, facing


#: Side (texels) of the delegate's detail image (``skin_detail``): 512 gives 1.8 texels per
#: camera pixel on the family's and the outside generator's faces (median; make bench-quality).
DETAIL_SIZE = 512


def texel_surface(triangles: ArrayLike, uv: ArrayLike, size: int) -> tuple[NDArray[np.intp], F64]:
    """Where each texel centre of a ``size`` x ``size`` UV image lies on the mesh: its triangle
    ``(size, size)`` (-1 where no triangle's UV covers it) and barycentric coordinates
    ``(size, size, 3)``. Row ``i`` is ``v = (i + 0.5) / size``, column ``j`` is ``u``."""
    tris = np.asarray(triangles, dtype=np.intp)
    corners = np.asarray(uv, dtype=np.float64)[tris] * size - 0.5  # texel-centre coordinates
    owner = np.full((size, size), -1, dtype=np.int32)
    shift = 4
    for index, corner in enumerate(np.rint(corners * (1 << shift)).astype(np.int32)):
        cv2.fillConvexPoly(owner, corner, index, lineType=cv2.LINE_8, shift=shift)
    rows, cols = np.nonzero(owner >= 0)
    which = owner[rows, cols]
    a, b, c = corners[which, 0], corners[which, 1], corners[which, 2]
    p = np.stack([cols, rows], axis=1).astype(np.float64)
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    w1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    w2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    bary = np.zeros((size, size, 3))
    bary[rows, cols] = np.clip(np.stack([1 - w1 - w2, w1, w2], axis=1), 0.0, 1.0)
    bary /= np.maximum(bary.sum(axis=-1, keepdims=True), 1e-12)
    return owner.astype(np.intp), bary


def skin_detail(
    texture: TextureAppearance,
    *,
    uv: ArrayLike,
    images: Sequence[ArrayLike],
    shapes_head: ArrayLike,
    poses: ArrayLike,
    alpha: ArrayLike,
    intrinsics: Intrinsics,
    base_size: int,
    size: int = DETAIL_SIZE,
    margin_px: float,
    ramp_px: float = 2.0,
) -> NDArray[np.uint8]:
    """The delegate's detail image ``(size, size, 3)`` uint8 (:mod:`proto.texture_slot`): per texel,
    the enrolment images' colour at its surface point minus the texture's own prediction there
    (``texture`` at each image's ``alpha``, splatted into a ``base_size`` UV image as the decoder
    does and sampled bilinearly), averaged over the images with :func:`skin_coverage`'s weights
    (no pixel within ``margin_px`` of the mesh's projected edge, grazing angles falling off), plus
    :data:`~proto.texture_slot.DETAIL_OFFSET`. Texels no triangle covers, or fewer than
    ``SKIN_MIN_IMAGES`` images' weight, and the base's last texel row (the mouth interior's
    colours) get the offset alone: no correction.

    Parameters
    ----------
    texture
        The delegate's samples' texture (the skin slot).
    uv
        ``(n_vertices, 2)`` the mesh's texture coordinates.
    images, shapes_head, poses, alpha
        The enrolment images ``(h, w, 3)`` RGB, their true head-frame shapes ``(n, n_points, 3)``
        (cm), poses ``(n, 6)`` and known parameters ``(n, k)``.
    """
    layout = texture.layout
    owner, bary = texel_surface(layout.triangles, uv, size)
    covered = owner >= 0
    tri = layout.triangles[owner[covered]]  # (c, 3)
    w_bary = bary[covered]  # (c, 3)
    base_map = nearest_sample_map(sample_uv(layout, triangles=layout.triangles, uv=uv), base_size)
    total = np.zeros((int(covered.sum()), 3))
    weight = np.zeros(int(covered.sum()))
    for image, shape, pose, a in zip(
        images, np.asarray(shapes_head), np.asarray(poses), np.asarray(alpha), strict=True
    ):
        posed = _Posed.of(layout, shape, pose, intrinsics)
        points = np.einsum("cv,cvx->cx", w_bary, posed.cam[tri])
        xy = project_points(points, intrinsics)
        inside, facing = _edge_distance_and_facing(posed, layout.triangles, layout.orientation, intrinsics)
        depth = bilinear_sample(inside[..., None], xy[:, 0], xy[:, 1])[:, 0]
        w = np.clip((depth - margin_px) / ramp_px, 0.0, 1.0) * facing[owner[covered]]
        base = np.rint(np.clip(texture.synthesize(a), 0, 255)).astype(np.float32)[base_map]
        base_hi = np.asarray(cv2.resize(base, (size, size), interpolation=cv2.INTER_LINEAR), dtype=np.float64)
        colour = bilinear_sample(np.asarray(image, dtype=np.float32), xy[:, 0], xy[:, 1])
        total += w[:, None] * (colour - base_hi[covered])
        weight += w
    residual = np.zeros((size, size, 3))
    known = weight >= SKIN_MIN_IMAGES
    residual_covered = np.zeros_like(total)
    residual_covered[known] = total[known] / weight[known, None]
    residual[covered] = residual_covered
    residual[size - size // base_size - 1 :] = 0.0  # the mouth interior's texel row, and one more
    out: NDArray[np.uint8] = np.clip(np.rint(residual + DETAIL_OFFSET), 1, 255).astype(np.uint8)
    return out


def _fill_from_nearest(values: F64, known: NDArray[np.bool_], positions: F64) -> F64:
    """``values`` (first axis: samples) with each unknown sample given its nearest known
    sample's value (nearest on the mesh surface at ``positions``, ``(n_samples, 3)``)."""
    if known.all() or not known.any():
        return values
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(positions[known]).query(positions[~known])
    out = values.copy()
    out[~known] = values[known][nearest]
    return out


@dataclass(frozen=True, slots=True)
class TextureAppearance:
    """A trained texture model over a :class:`TextureLayout`.

    Attributes
    ----------
    kind
        ``"tex_lin"`` or ``"tex_cst"``.
    layout
        The referential.
    density_px
        Sample spacing at ``p0`` (pixels); the image is smoothed with ``sigma = density_px / 2``.
    I0
        ``(n_samples, 3)`` mean texture, RGB.
    M_I
        ``(n_samples, 3, n_params)`` linear dependence on ``alpha`` (zeros for ``tex_cst``).
    training_cost
        Weighted mean squared residual of the normalised descriptors on the training images.
    explained_variance
        Fraction of the training textures' variance the model explains (paper: about 50 %).
    detail
        The delegate's static detail image over the samples (:func:`skin_detail`), or ``None``.
    """

    kind: str
    layout: TextureLayout
    density_px: float
    I0: F64
    M_I: F64
    training_cost: float
    explained_variance: float
    detail: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("tex_lin", "tex_cst"):
            raise ValueError(f"texture kind must be tex_lin or tex_cst, got {self.kind!r}")
        m = self.layout.n_samples
        k = np.asarray(self.M_I).shape[-1]
        object.__setattr__(self, "I0", frozen_array(self.I0, dtype=np.float64, shape=(m, 3), name="I0"))
        object.__setattr__(self, "M_I", frozen_array(self.M_I, dtype=np.float64, shape=(m, 3, k), name="M_I"))

    def synthesize(self, alpha: ArrayLike) -> F64:
        """``I_tex = I0 + M_I alpha``, ``(n_samples, 3)`` RGB
        (:func:`proto.texture_slot.synthesize_texture`)."""
        return synthesize_texture(I0=self.I0, M_I=self.M_I, alpha=alpha)

    def to_slot(self) -> AppearanceModel:
        """The artifact slot form."""
        layout = self.layout
        arrays: dict[str, NDArray[Any]] = {
            "sample_triangle": layout.sample_triangle.astype(np.int64),
            "barycentric": layout.barycentric,
            "samples_per_triangle": layout.samples_per_triangle,
            # float32: half the artifact's largest arrays (a tex_lin slot's M_I was 0.95 MB of a
            # 2.5 MB model), 1e-5 grey levels off at most.
            "I0": self.I0.astype(np.float32),
            "M_I": self.M_I.astype(np.float32),
        }
        if self.detail is not None:
            arrays["detail"] = self.detail
        return AppearanceModel(
            kind=self.kind,
            params={
                "density_px": self.density_px,
                "training_cost": self.training_cost,
                "explained_variance": self.explained_variance,
                "orientation": layout.orientation,
            },
            arrays=arrays,
        )

    @classmethod
    def from_slot(cls, slot: AppearanceModel, *, triangles: ArrayLike) -> TextureAppearance:
        """Rebuild from an artifact slot (:func:`proto.texture_slot.parse_texture_slot`) and the
        model mesh."""
        mesh = np.asarray(triangles, dtype=np.int32)
        parsed = parse_texture_slot(
            slot, n_triangles=len(mesh), n_params=np.asarray(slot.arrays["M_I"]).shape[-1]
        )
        layout = TextureLayout(
            triangles=mesh,
            sample_triangle=parsed.sample_triangle,
            barycentric=parsed.barycentric,
            samples_per_triangle=parsed.samples_per_triangle,
            orientation=parsed.orientation,
        )
        return cls(
            kind=parsed.kind,
            layout=layout,
            density_px=parsed.density_px,
            I0=parsed.I0,
            M_I=parsed.M_I,
            training_cost=parsed.training_cost,
            detail=parsed.detail,
            explained_variance=parsed.explained_variance,
        )


def _warped_images(
    images: Sequence[ArrayLike],
    layout: TextureLayout,
    *,
    shapes: F64,
    poses: F64,
    intrinsics: Intrinsics,
    density_px: float,
    skin_margin_px: float | None,
) -> tuple[F64, F64]:
    """Every training image warped into the referential, ``(n, n_samples, 3)``, and each
    sample's weight in it, ``(n, n_samples)``: 1 where visible, times :func:`skin_coverage`
    with a ``skin_margin_px``."""
    textures = np.empty((len(shapes), layout.n_samples, 3))
    visible = np.empty((len(shapes), layout.n_samples))
    for f, image in enumerate(images):
        smoothed = smooth_for_texture(image, density_px=density_px)
        posed = _Posed.of(layout, shapes[f], poses[f], intrinsics)
        textures[f], w = _sample_posed(smoothed, layout, posed, intrinsics)
        visible[f] = w > 0
        if skin_margin_px is not None:
            visible[f] *= _coverage_posed(layout, posed, intrinsics, margin_px=skin_margin_px)
    return textures, visible


def _weighted_linear_fit(
    textures: F64, visible: F64, alpha: F64, *, ridge: float, prior_images: float
) -> tuple[F64, F64]:
    """Per sample, ``I0`` ``(n_samples, 3)`` and ``M_I`` ``(n_samples, 3, k)`` by weighted
    least squares of ``textures`` ``(n, n_samples, 3)`` on ``alpha`` ``(n, k)`` (paper eq. 3),
    ``M_I`` drawn towards 0 with the weight of ``prior_images`` images."""
    n, k = alpha.shape
    design = np.hstack([np.ones((n, 1)), alpha])  # (n, k+1)
    prior = ridge * np.eye(k + 1)
    prior[1:, 1:] += prior_images * np.diag(np.mean(alpha**2, axis=0) + 1e-12)
    normal = np.einsum("fs,fi,fj->sij", visible, design, design) + prior
    rhs = np.einsum("fs,fi,fsc->sic", visible, design, textures)
    coef = np.linalg.solve(normal, rhs)  # (s, k+1, 3)
    return coef[:, 0, :], coef[:, 1:, :].transpose(0, 2, 1)


def _fit_figures(textures: F64, visible: F64, *, mean: F64, predicted: F64) -> tuple[float, float]:
    """The weighted mean squared residual of the normalised descriptors, and the fraction of the
    textures' variance the fit explains."""
    total = (visible[..., None] * (textures - mean[None]) ** 2).sum()
    resid = (visible[..., None] * (textures - predicted) ** 2).sum()
    diff = luminance_normalised(textures) - luminance_normalised(predicted)
    cost = float((visible[..., None] * diff**2).sum() / max(3.0 * visible.sum(), 1.0))
    return cost, float(1.0 - resid / max(total, 1e-12))


def train_texture_appearance(
    images: Sequence[ArrayLike],
    *,
    layout: TextureLayout,
    shapes_head: ArrayLike,
    poses: ArrayLike,
    alpha: ArrayLike,
    intrinsics: Intrinsics,
    linear: bool = True,
    density_px: float = 4.0,
    ridge: float = 1e-6,
    skin_only: bool = False,
    margin_px: float | None = None,
) -> TextureAppearance:
    """Warp training images into the referential and fit ``tex_lin`` or ``tex_cst``.

    The paper's texture (for tracking) takes every sample an image shows, the background blended
    in at the silhouette included (the tracker matches it too). ``skin_only`` (the delegate's,
    issue 24) weights each image's samples by :func:`skin_coverage`, so that no background or
    mouth pixel reaches it; a sample no image sees well takes its nearest well-seen sample's.

    Parameters
    ----------
    images
        RGB training images.
    layout
        The referential (:func:`texture_layout`).
    shapes_head, poses, alpha
        Model shapes ``(n, n_points, 3)`` at the known parameters, their poses ``(n, 6)`` and the
        parameters ``(n, k)``.
    linear
        ``tex_lin`` when true; ``tex_cst`` (visibility-weighted mean texture) otherwise. A
        ``tex_cst`` from a single image is the paper's "first image" model.
    skin_only, margin_px
        With ``skin_only``, no pixel within ``margin_px`` of the mesh's projected edge is used
        (default: the pre-smoothing's support, ``1.5 * density_px``, plus 2 px).
    """
    shapes = np.asarray(shapes_head, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    n, k = a.shape
    margin = 1.5 * density_px + 2.0 if margin_px is None else float(margin_px)
    textures, visible = _warped_images(
        images,
        layout,
        shapes=shapes,
        poses=pose,
        intrinsics=intrinsics,
        density_px=density_px,
        skin_margin_px=margin if skin_only else None,
    )
    weight_sum = np.maximum(visible.sum(axis=0), 1e-12)
    mean = np.einsum("fs,fsc->sc", visible, textures) / weight_sum[:, None]
    if linear:
        if n <= k + 1:
            raise ValueError(f"tex_lin needs more than {k + 1} training images, got {n}")
        # A skin-only sample seen well in few images must not extrapolate: M_I is drawn towards
        # 0 with the weight of SKIN_PRIOR_IMAGES images (negligible where dozens see it).
        i0, m_i = _weighted_linear_fit(
            textures, visible, a, ridge=ridge, prior_images=SKIN_PRIOR_IMAGES if skin_only else 0.0
        )
    else:
        i0 = mean
        m_i = np.zeros((layout.n_samples, 3, k))
    # Samples no image sees away from an edge (the mesh's rim, an always-grazing strip): their
    # nearest well-seen sample's texture rather than a background-tinted or empty one.
    if skin_only:
        known, positions = visible.sum(axis=0) >= SKIN_MIN_IMAGES, layout.positions(shapes.mean(axis=0))
        i0, m_i = _fill_from_nearest(i0, known, positions), _fill_from_nearest(m_i, known, positions)
    predicted = i0[None] + np.einsum("sck,fk->fsc", m_i, a)
    cost, explained = _fit_figures(textures, visible, mean=mean, predicted=predicted)
    return TextureAppearance(
        kind="tex_lin" if linear else "tex_cst",
        layout=layout,
        density_px=float(density_px),
        I0=i0,
        M_I=m_i,
        training_cost=cost,
        explained_variance=explained,
    )
