"""Image operations of the appearance models: the paper's colour space, the two descriptor
filters of a region of interest, and bilinear sampling.

Descriptor filters (:data:`DESCRIPTOR_FILTERS`; a local-appearance model records the one it was
trained with, and the tracker samples with the same one):

``"gaussian"``
    The paper's: exact Gaussian derivatives G0, G1x, G1y of Y, Cb, Cr at scale ``sigma`` on the
    full-resolution image (nine separable filters, :class:`GaussianDerivativeFilter`).
``"pyramid"``
    The product's: the region is halved ``L`` times by 2x2 averaging (until the scale
    left is about 1.5 px of the reduced image), converted to Y Cb Cr and smoothed once with the
    Gaussian that brings the total blur to ``sigma`` full-resolution pixels; first derivatives
    are central differences of the smoothed planes one reduced pixel apart
    (:class:`PyramidFilter`, :func:`pyramid_descriptors`). Same 8 components, same scale
    normalisation; at ``sigma = 3`` px a 4x smaller plane and one filter instead of nine.
    (``cv2.pyrDown``'s binomial aliases less but cost 3x the 2x2 average on 8-bit images here.)

Pure: numpy and OpenCV's array functions only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

__all__ = [
    "PAPER_YCBCR",
    "DESCRIPTOR_FILTERS",
    "DESCRIPTOR_NAMES",
    "GaussianDerivativeFilter",
    "PyramidFilter",
    "SmoothedRegion",
    "pyramid_descriptors",
    "pyramid_level",
    "Region",
    "bilinear_sample",
    "gaussian_kernels",
    "rgb_to_paper_ycbcr",
]

# Odisio & Bailly, section 3.2 (not BT.601): rows Y, Cb, Cr over (R, G, B, 1).
PAPER_YCBCR = np.array(
    [
        [0.2220, 0.7067, 0.0713, 0.0],
        [-0.1195, -0.3805, 0.5000, 127.5],
        [0.5000, -0.4542, -0.0458, 127.5],
    ],
    dtype=np.float64,
)

# The 8 descriptor components: Gaussian and first derivatives of Y, Cb, Cr, without Y*G0.
DESCRIPTOR_NAMES = ("Y_x", "Y_y", "Cb", "Cb_x", "Cb_y", "Cr", "Cr_x", "Cr_y")
DESCRIPTOR_FILTERS = ("gaussian", "pyramid")
# Position of each descriptor component in the 9-channel filter stack laid out as
# [G0(Y, Cb, Cr), G1x(Y, Cb, Cr), G1y(Y, Cb, Cr)].
_STACK_INDEX = np.array([3, 6, 1, 4, 7, 2, 5, 8])


def rgb_to_paper_ycbcr(image: ArrayLike) -> F32:
    """``(h, w, 3)`` RGB (0-255, any numeric dtype) to float32 ``(Y, Cb, Cr)``, the paper's matrix."""
    rgb = np.asarray(image, dtype=np.float32)
    out: F32 = np.asarray(cv2.transform(rgb, PAPER_YCBCR.astype(np.float32)), dtype=np.float32)
    return out


def gaussian_kernels(sigma: float) -> tuple[F32, F32]:
    """Sampled, normalised 1D Gaussian ``g`` and scale-normalised derivative kernel ``sigma * g'``
    as *correlation* kernels (``cv2.sepFilter2D`` correlates), truncated at ``4 sigma``.

    With these, ``sepFilter2D(I, dx, g)`` is ``sigma * d/dx (I * G_sigma)`` (Lindeberg's
    gamma = 1 normalisation, method notes section 3).
    """
    radius = max(1, int(np.ceil(4.0 * sigma)))
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (k / sigma) ** 2)
    g /= g.sum()
    # d/dx sum_k I(x - k) g(k) = sum_j I(x + j) * (j / sigma^2) g(j): correlation kernel +j g(j) / s^2.
    dg = sigma * (k / sigma**2) * g
    return g.astype(np.float32), dg.astype(np.float32)


@dataclass(frozen=True, slots=True)
class Region:
    """A region of interest ``[x0, x0 + width) x [y0, y0 + height)`` in image pixels."""

    x0: int
    y0: int
    width: int
    height: int

    @staticmethod
    def around(uv: ArrayLike, *, margin: float, image_width: int, image_height: int) -> Region:
        """The bounding box of pixel positions ``(n, 2)`` grown by ``margin``, clipped to the image."""
        p = np.asarray(uv, dtype=np.float64)
        finite = p[np.all(np.isfinite(p), axis=1)]
        if finite.size == 0:
            return Region(0, 0, image_width, image_height)
        x0 = int(np.clip(np.floor(finite[:, 0].min() - margin), 0, image_width - 1))
        y0 = int(np.clip(np.floor(finite[:, 1].min() - margin), 0, image_height - 1))
        x1 = int(np.clip(np.ceil(finite[:, 0].max() + margin) + 1, x0 + 1, image_width))
        y1 = int(np.clip(np.ceil(finite[:, 1].max() + margin) + 1, y0 + 1, image_height))
        return Region(x0, y0, x1 - x0, y1 - y0)


class GaussianDerivativeFilter:
    """Filter a YCbCr region into the 8 local-appearance channels at scale ``sigma`` (pixels).

    The three responses G0, G1x, G1y of all three channels are computed once per frame over the
    region into preallocated buffers (``cv2.sepFilter2D`` with ``dst=``); descriptors are then
    sampled from them bilinearly (:func:`bilinear_sample`), never convolved per point.
    Buffers grow to the largest region seen and are reused.
    """

    def __init__(self, sigma: float) -> None:
        if not sigma > 0:
            raise ValueError(f"sigma must be positive, got {sigma}")
        self.sigma = float(sigma)
        self._g, self._dg = gaussian_kernels(self.sigma)
        self._stack = np.empty((0, 0, 9), dtype=np.float32)
        self._planes: list[F32] = [np.empty((0, 0, 3), dtype=np.float32) for _ in range(3)]

    @property
    def radius(self) -> int:
        """Kernel half-width in pixels."""
        return (len(self._g) - 1) // 2

    def filter(self, ycbcr: ArrayLike, region: Region) -> F32:
        """The ``(height, width, 9)`` stack ``[G0(Y,Cb,Cr), G1x(Y,Cb,Cr), G1y(Y,Cb,Cr)]`` over
        ``region`` of a ``(H, W, 3)`` float32 YCbCr image. The returned array is a view of an
        internal buffer, valid until the next call. Borders are reflected (OpenCV default)."""
        image = np.asarray(ycbcr, dtype=np.float32)
        r = self.radius
        h_img, w_img = image.shape[:2]
        # Filter a padded window so that values inside the region do not see the window border.
        px0, py0 = max(region.x0 - r, 0), max(region.y0 - r, 0)
        px1, py1 = (
            min(region.x0 + region.width + r, w_img),
            min(region.y0 + region.height + r, h_img),
        )
        window = image[py0:py1, px0:px1]
        shape = window.shape
        if self._planes[0].shape != shape:
            self._planes = [np.empty(shape, dtype=np.float32) for _ in range(3)]
        g, dg = self._g, self._dg
        cv2.sepFilter2D(window, cv2.CV_32F, g, g, dst=self._planes[0])
        cv2.sepFilter2D(window, cv2.CV_32F, dg, g, dst=self._planes[1])
        cv2.sepFilter2D(window, cv2.CV_32F, g, dg, dst=self._planes[2])
        oy, ox = region.y0 - py0, region.x0 - px0
        if self._stack.shape[:2] != (region.height, region.width):
            self._stack = np.empty((region.height, region.width, 9), dtype=np.float32)
        crop = [plane[oy : oy + region.height, ox : ox + region.width] for plane in self._planes]
        cv2.merge(crop, dst=self._stack)  # one C pass (strided numpy copies cost 2.5x more)
        return self._stack

    @staticmethod
    def descriptors(stack_samples: ArrayLike) -> F64:
        """Select the 8 descriptor components from ``(..., 9)`` stack samples."""
        s = np.asarray(stack_samples)
        return np.ascontiguousarray(s[..., _STACK_INDEX], dtype=np.float64)


def bilinear_sample(image: ArrayLike, u: ArrayLike, v: ArrayLike) -> F64:
    """Bilinear interpolation of ``(h, w, c)`` ``image`` at pixel positions ``u`` (columns) and
    ``v`` (rows), each ``(n,)``; positions are clamped to the image (NaN to the origin).
    Returns ``(n, c)`` float64. Exact (no fixed-point weights, unlike ``cv2.remap``)."""
    img = np.asarray(image)
    h, w = img.shape[:2]
    flat = img.reshape(h * w, -1)
    uu = np.asarray(u, dtype=np.float64)
    vv = np.asarray(v, dtype=np.float64)
    uu = np.clip(np.where(np.isnan(uu), 0.0, uu), 0.0, w - 1.000001)
    vv = np.clip(np.where(np.isnan(vv), 0.0, vv), 0.0, h - 1.000001)
    x0 = uu.astype(np.intp)
    y0 = vv.astype(np.intp)
    weight_dtype = flat.dtype if flat.dtype.kind == "f" else np.dtype(np.float64)
    fx = (uu - x0).astype(weight_dtype)[:, None]
    fy = (vv - y0).astype(weight_dtype)[:, None]
    i00 = y0 * w + x0
    a = np.take(flat, i00, axis=0)
    b = np.take(flat, i00 + 1, axis=0)
    c = np.take(flat, i00 + w, axis=0)
    d = np.take(flat, i00 + w + 1, axis=0)
    top = a + fx * (b - a)
    out: F64 = (top + fy * ((c + fx * (d - c)) - top)).astype(np.float64)
    return out


def pyramid_level(sigma: float) -> int:
    """The pyramid level the ``"pyramid"`` filter works at for scale ``sigma`` (full-resolution
    pixels): the deepest ``L`` with ``sigma / 2**L >= 1.4`` (sigma 3 -> 1, 6 -> 2, 12 -> 3), so
    that the smoothed plane is still sampled finely enough for bilinear interpolation."""
    level = 0
    while sigma / 2 ** (level + 1) >= 1.4:
        level += 1
    return level


@dataclass(frozen=True, slots=True)
class SmoothedRegion:
    """Gaussian-smoothed ``(h, w, 3)`` float32 Y Cb Cr planes of an image region at a pyramid level.

    Plane pixel ``[row, col]`` is centred on full-resolution position
    ``(x0 + scale * col, y0 + scale * row)`` (the 2x2 averages of a halving are centred between
    pixels, so ``x0`` is the window's first pixel plus ``(scale - 1) / 2``). ``sigma`` is the
    descriptor scale in plane pixels (``sigma_full / scale``).
    """

    plane: F32
    x0: float
    y0: float
    scale: int
    sigma: float

    def plane_coordinates(self, u: ArrayLike, v: ArrayLike) -> tuple[F64, F64]:
        """Full-resolution pixel positions to plane positions (columns, rows)."""
        inv = 1.0 / self.scale
        return (
            (np.asarray(u, dtype=np.float64) - self.x0) * inv,
            (np.asarray(v, dtype=np.float64) - self.y0) * inv,
        )


class PyramidFilter:
    """The ``"pyramid"`` descriptor filter at scale ``sigma`` (full-resolution pixels); see the
    module docstring. ``smooth`` reuses its buffers between frames of the same size."""

    def __init__(self, sigma: float) -> None:
        if not sigma > 0:
            raise ValueError(f"sigma must be positive, got {sigma}")
        self.sigma = float(sigma)
        self.level = pyramid_level(self.sigma)
        self.scale: int = 1 << self.level
        # Each halving averages 2x2 pixels (a box of variance 1/4 of its input's pixel^2): blur
        # variance (4^L - 1) / 12 full-resolution px^2 after L levels.
        done = (4**self.level - 1) / 12.0
        self.residual_sigma = float(np.sqrt(max(self.sigma**2 - done, 0.25)) / self.scale)
        self._g, _ = gaussian_kernels(self.residual_sigma)
        self._out: F32 = np.empty((0, 0, 3), dtype=np.float32)

    @property
    def padding(self) -> int:
        """Full-resolution pixels filtered beyond a region so that its values see no border."""
        return int(np.ceil(4.0 * self.sigma)) + 2 * self.scale + 2

    def smooth(self, image_rgb: ArrayLike, region: Region) -> SmoothedRegion:
        """Smooth ``region`` of an ``(H, W, 3)`` RGB image (uint8 or float). The returned plane is
        an internal buffer, valid until the next call."""
        image = np.asarray(image_rgb)
        h_img, w_img = image.shape[:2]
        s, pad = self.scale, self.padding
        # The window starts on a multiple of the scale so that plane pixels fall on whole pixels.
        x0 = max(region.x0 - pad, 0)
        y0 = max(region.y0 - pad, 0)
        # Whole reduced pixels only: the window's sides are multiples of the scale.
        x1 = x0 + ((min(region.x0 + region.width + pad, w_img) - x0) // s) * s
        y1 = y0 + ((min(region.y0 + region.height + pad, h_img) - y0) // s) * s
        reduced = image[y0:y1, x0:x1]
        for _ in range(self.level):
            # At exactly half the size, bilinear resampling is the 2x2 average.
            half = (reduced.shape[1] // 2, reduced.shape[0] // 2)
            reduced = cv2.resize(reduced, half, interpolation=cv2.INTER_LINEAR)
        ycbcr = rgb_to_paper_ycbcr(reduced)
        if self._out.shape != ycbcr.shape:
            self._out = np.empty(ycbcr.shape, dtype=np.float32)
        cv2.sepFilter2D(ycbcr, cv2.CV_32F, self._g, self._g, dst=self._out)
        centre = 0.5 * (s - 1)
        return SmoothedRegion(plane=self._out, x0=x0 + centre, y0=y0 + centre, scale=s, sigma=self.sigma / s)


def pyramid_descriptors(smoothed: SmoothedRegion, u: ArrayLike, v: ArrayLike) -> F64:
    """The 8 ``"pyramid"`` descriptors ``(n, 8)`` at full-resolution pixel positions ``u``, ``v``
    ``(n,)``: bilinear samples of the smoothed planes, derivatives ``sigma * dS/dx`` as central
    differences one plane pixel apart (the reference the tracker's compiled kernel matches)."""
    p, q = smoothed.plane_coordinates(u, v)
    plane = smoothed.plane
    centre = bilinear_sample(plane, p, q)
    half = 0.5 * smoothed.sigma
    d_x = half * (bilinear_sample(plane, p + 1.0, q) - bilinear_sample(plane, p - 1.0, q))
    d_y = half * (bilinear_sample(plane, p, q + 1.0) - bilinear_sample(plane, p, q - 1.0))
    out: F64 = np.stack(
        [d_x[:, 0], d_y[:, 0], centre[:, 1], d_x[:, 1], d_y[:, 1], centre[:, 2], d_x[:, 2], d_y[:, 2]], axis=1
    )
    return out
