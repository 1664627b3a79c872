"""Image operations of the appearance models: the paper's colour space, Gaussian-derivative
filtering of a region of interest into preallocated buffers, and bilinear sampling.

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
    "DESCRIPTOR_NAMES",
    "GaussianDerivativeFilter",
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
        self._planes = [np.empty((0, 0, 3), dtype=np.float32) for _ in range(3)]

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
