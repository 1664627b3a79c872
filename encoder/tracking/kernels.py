"""Compiled kernels of the tracker's inner loop: the local-appearance residuals and
their analytic Jacobian for the ``"pyramid"`` descriptor filter, in one pass over the points.

The mathematics is that of :mod:`encoder.tracking.terms.local` (method notes section 4) and of
:func:`encoder.appearance.image_ops.pyramid_descriptors`; tests hold the kernel to both (residuals
against the numpy reference, the Jacobian against finite differences).

Why numba: in numpy the residual and Jacobian code took about a third of the tracker's
19.1 ms a frame (cProfile on dev-1001: einsums 2.1 ms, bilinear samples 1.7, the rest of the
numpy code and MINPACK about 2.5), spent in numpy's per-call overhead on arrays of a few hundred
points (``make bench-tracker`` publishes today's profile). A compiled loop over the points removes it. Numba
was chosen over Cython, Rust (PyO3 + maturin) and C++ (pybind11) because it installs as a wheel
from the package registry with no compiler or build step (the two README commands keep working on
a fresh machine), the kernel stays readable Python next to the numpy reference it must match, and
``cache=True`` keeps the compilation (a few seconds) to the first run on a machine.

Pure: numpy and numba only, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

__all__ = ["local_appearance_residuals"]


@njit(cache=True, nogil=True, inline="always")
def _sample(plane: F32, p: float, q: float) -> tuple[float, float, float]:
    """Bilinear sample of the 3 channels at plane position ``(p, q)`` (column, row), clamped to
    the plane like :func:`encoder.appearance.image_ops.bilinear_sample` (NaN to the origin)."""
    h, w = plane.shape[0], plane.shape[1]
    if p != p:
        p = 0.0
    if q != q:
        q = 0.0
    p = min(max(p, 0.0), w - 1.000001)
    q = min(max(q, 0.0), h - 1.000001)
    x0, y0 = int(p), int(q)
    fx, fy = p - x0, q - y0
    out0 = out1 = out2 = 0.0
    for c in range(3):
        a = plane[y0, x0, c]
        top = a + fx * (plane[y0, x0 + 1, c] - a)
        b = plane[y0 + 1, x0, c]
        bottom = b + fx * (plane[y0 + 1, x0 + 1, c] - b)
        value = top + fy * (bottom - top)
        if c == 0:
            out0 = value
        elif c == 1:
            out1 = value
        else:
            out2 = value
    return out0, out1, out2


@njit(cache=True, nogil=True, inline="always")
def _descriptor(plane: F32, p: float, q: float, half_sigma: float, out: F64) -> None:
    """The 8 pyramid descriptors at ``(p, q)`` into ``out`` (order of ``DESCRIPTOR_NAMES``)."""
    c0, c1, c2 = _sample(plane, p, q)
    xp0, xp1, xp2 = _sample(plane, p + 1.0, q)
    xm0, xm1, xm2 = _sample(plane, p - 1.0, q)
    yp0, yp1, yp2 = _sample(plane, p, q + 1.0)
    ym0, ym1, ym2 = _sample(plane, p, q - 1.0)
    out[0] = half_sigma * (xp0 - xm0)
    out[1] = half_sigma * (yp0 - ym0)
    out[2] = c1
    out[3] = half_sigma * (xp1 - xm1)
    out[4] = half_sigma * (yp1 - ym1)
    out[5] = c2
    out[6] = half_sigma * (xp2 - xm2)
    out[7] = half_sigma * (yp2 - ym2)


@njit(cache=True, nogil=True)
def _rotation_and_left_jacobian(r: F64) -> tuple[F64, F64]:
    """Rodrigues ``R(r)`` and the left Jacobian ``J_l(r)`` (as :mod:`proto.camera`)."""
    theta = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2] = -r[2], r[1]
    k[1, 0], k[1, 2] = r[2], -r[0]
    k[2, 0], k[2, 1] = -r[1], r[0]
    kk = k @ k
    eye = np.eye(3)
    if theta < 1e-8:
        rot = eye + k + 0.5 * kk
    else:
        rot = eye + (math.sin(theta) / theta) * k + ((1.0 - math.cos(theta)) / (theta * theta)) * kk
    if theta < 1e-6:
        jl = eye + 0.5 * k + kk / 6.0
    else:
        a = (1.0 - math.cos(theta)) / theta**2
        b = (theta - math.sin(theta)) / theta**3
        jl = eye + a * k + b * kk
    return rot, jl


@njit(cache=True, nogil=True)
def local_appearance_residuals(
    plane: F32,
    origin_x: float,
    origin_y: float,
    scale: float,
    sigma: float,
    X0: F64,
    M_X: F64,
    d0: F64,
    M_D: F64,
    inv_std: F64,
    alpha: F64,
    t: F64,
    r: F64,
    camera: F64,
    residuals: F64,
    jacobian: F64,
    with_jacobian: bool,
) -> None:
    """Residuals ``(D^a - D^s) / std`` ``(n * 8,)`` and, with ``with_jacobian``, their Jacobian
    ``(n * 8, k + 6)`` over ``[alpha, t, r]``, written into ``residuals`` and ``jacobian``.

    Parameters
    ----------
    plane, origin_x, origin_y, scale, sigma
        The :class:`~encoder.appearance.image_ops.SmoothedRegion`: ``(h, w, 3)`` float32 planes,
        the full-resolution position of plane pixel ``[0, 0]``, full-resolution pixels per
        plane pixel, the descriptor scale in plane pixels.
    X0, M_X
        ``(n, 3)`` and ``(n, 3, k)`` geometry of the selected points (cm, head frame).
    d0, M_D, inv_std
        ``(n, 8)``, ``(n, 8, k)``, ``(n, 8)``: the appearance model and the residual weights.
    alpha, t, r
        ``(k,)``, ``(3,)`` cm, ``(3,)`` rotation vector: the parameters.
    camera
        ``(9,)`` ``fx, fy, cx, cy, k1, k2, p1, p2, k3``: the projection honours the distortion;
        the Jacobian uses the pinhole part, as :mod:`encoder.tracking.terms.local` does.
    """
    n, k = X0.shape[0], alpha.shape[0]
    fx, fy, cx, cy = camera[0], camera[1], camera[2], camera[3]
    k1, k2, p1, p2, k3 = camera[4], camera[5], camera[6], camera[7], camera[8]
    distorted = k1 != 0.0 or k2 != 0.0 or p1 != 0.0 or p2 != 0.0 or k3 != 0.0
    inv_scale = 1.0 / scale
    half_sigma = 0.5 * sigma
    rot, jl = _rotation_and_left_jacobian(r)
    desc = np.empty(8)
    plus = np.empty(8)
    minus = np.empty(8)
    grad_u = np.empty(8)
    grad_v = np.empty(8)
    head = np.empty(3)
    rotated = np.empty(3)
    rm = np.empty((3, k))
    b = np.empty((3, 3))
    for i in range(n):
        for c in range(3):
            s = X0[i, c]
            for j in range(k):
                s += M_X[i, c, j] * alpha[j]
            head[c] = s
        for c in range(3):
            rotated[c] = rot[c, 0] * head[0] + rot[c, 1] * head[1] + rot[c, 2] * head[2]
        xc, yc, zc = rotated[0] + t[0], rotated[1] + t[1], rotated[2] + t[2]
        if zc > 0.0:
            xn, yn = xc / zc, yc / zc
        else:
            xn = yn = math.nan
        if distorted:
            r2 = xn * xn + yn * yn
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xn, yn = (
                xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn),
                yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn,
            )
        p = (fx * xn + cx - origin_x) * inv_scale
        q = (fy * yn + cy - origin_y) * inv_scale
        _descriptor(plane, p, q, half_sigma, desc)
        for d in range(8):
            s = d0[i, d]
            for j in range(k):
                s += M_D[i, d, j] * alpha[j]
            residuals[i * 8 + d] = (desc[d] - s) * inv_std[i, d]
        if not with_jacobian:
            continue
        # Image gradient of the descriptors per full-resolution pixel: central differences of
        # the descriptor function half a plane pixel either side (as the numpy term does).
        _descriptor(plane, p + 0.5, q, half_sigma, plus)
        _descriptor(plane, p - 0.5, q, half_sigma, minus)
        for d in range(8):
            grad_u[d] = (plus[d] - minus[d]) * inv_scale
        _descriptor(plane, p, q + 0.5, half_sigma, plus)
        _descriptor(plane, p, q - 0.5, half_sigma, minus)
        for d in range(8):
            grad_v[d] = (plus[d] - minus[d]) * inv_scale
        # dX/dalpha = R M_X, dX/dt = I, dX/dr = -[R X]x J_l(r).
        for c in range(3):
            for j in range(k):
                rm[c, j] = rot[c, 0] * M_X[i, 0, j] + rot[c, 1] * M_X[i, 1, j] + rot[c, 2] * M_X[i, 2, j]
        x, y, z = rotated[0], rotated[1], rotated[2]
        for c in range(3):
            b[0, c] = -(-z * jl[1, c] + y * jl[2, c])
            b[1, c] = -(z * jl[0, c] - x * jl[2, c])
            b[2, c] = -(-y * jl[0, c] + x * jl[1, c])
        du_dx, du_dz = fx / zc, -fx * xc / (zc * zc)
        dv_dy, dv_dz = fy / zc, -fy * yc / (zc * zc)
        for d in range(8):
            row = i * 8 + d
            w = inv_std[i, d]
            f0 = grad_u[d] * du_dx
            f1 = grad_v[d] * dv_dy
            f2 = grad_u[d] * du_dz + grad_v[d] * dv_dz
            for j in range(k):
                jacobian[row, j] = (f0 * rm[0, j] + f1 * rm[1, j] + f2 * rm[2, j] - M_D[i, d, j]) * w
            jacobian[row, k] = f0 * w
            jacobian[row, k + 1] = f1 * w
            jacobian[row, k + 2] = f2 * w
            for c in range(3):
                jacobian[row, k + 3 + c] = (f0 * b[0, c] + f1 * b[1, c] + f2 * b[2, c]) * w
