"""The local-appearance data term (paper section 3.2, ``la_lin`` / ``la_cst``): Gaussian-derivative
descriptors of the analysed image at the projections of the selected points, against the
appearance model's ``d0 + M_D alpha``, with the analytic Jacobian (method notes section 4).

With ``weighted`` the residuals are divided by their training standard deviation per point and
component (Gaussian maximum likelihood; method notes section 3); the product's trackers use it
(:class:`encoder.tracking.product.TrackerSettings`).

The frame is filtered with the descriptor filter the model was trained with
(``appearance.descriptor``): the paper's ``"gaussian"`` stack, sampled with numpy below, or the
product's ``"pyramid"`` planes, evaluated by the compiled kernel
:func:`encoder.tracking.kernels.local_appearance_residuals` (the same mathematics in one pass).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from encoder.appearance.image_ops import (
    GaussianDerivativeFilter,
    PyramidFilter,
    Region,
    bilinear_sample,
    rgb_to_paper_ycbcr,
)
from encoder.appearance.local import LocalAppearance
from encoder.tracking.kernels import local_appearance_residuals
from encoder.tracking.terms.base import Objective, frozen, register
from proto.artifact import SpeakerModel
from proto.camera import camera_from_head, left_jacobian, project_points, rotation_matrix, skew_rows

F64 = NDArray[np.float64]

__all__ = ["LocalAppearanceTerm"]


@register(LocalAppearance)
class LocalAppearanceTerm:
    """Residuals ``(N * 8,)`` of one frame; see the module docstring.

    Parameters
    ----------
    model, appearance
        The speaker model and its local appearance model.
    weighted
        Whiten the residuals by their training standard deviation.
    region_margin_px
        Extra pixels around the start's projection filtered for the frame.
    """

    def __init__(
        self,
        model: SpeakerModel,
        appearance: LocalAppearance,
        *,
        weighted: bool = False,
        region_margin_px: float = 40.0,
    ) -> None:
        self.model, self.appearance = model, appearance
        self.weighted, self.region_margin_px = weighted, region_margin_px
        # The data term at the training answers: 1 per component when whitened.
        self.typical_cost = 1.0 if weighted else float(appearance.training_cost)
        idx = np.asarray(appearance.point_indices)
        self._x0 = frozen(np.asarray(model.X0)[idx].copy())
        self._mx = frozen(np.asarray(model.M_X)[idx].copy())
        self._pyramid = PyramidFilter(appearance.sigma0) if appearance.descriptor == "pyramid" else None
        self._filter = GaussianDerivativeFilter(appearance.sigma0)
        std = np.maximum(np.asarray(appearance.residual_std), 1e-6)
        self._inv_std = frozen(1.0 / std if weighted else np.ones_like(std))
        self._d0 = frozen(np.ascontiguousarray(appearance.d0, dtype=np.float64))
        self._md = frozen(np.ascontiguousarray(appearance.M_D, dtype=np.float64))
        k = model.intrinsics
        self._camera = frozen(np.array([k.fx, k.fy, k.cx, k.cy, *k.distortion], dtype=np.float64))
        if self._pyramid is not None:
            self._warm_up()

    def _kernel(
        self,
        plane: NDArray[np.float32],
        origin: tuple[float, float, float, float],
        alpha: F64,
        t: F64,
        r: F64,
        residuals: F64,
        jacobian: F64,
        with_jacobian: bool,
    ) -> None:
        """:func:`local_appearance_residuals` on this term's model arrays; ``origin`` is the
        smoothed plane's ``(x0, y0, scale, sigma)``."""
        local_appearance_residuals(
            plane,
            *origin,
            self._x0,
            self._mx,
            self._d0,
            self._md,
            self._inv_std,
            np.ascontiguousarray(alpha, dtype=np.float64),
            np.ascontiguousarray(t, dtype=np.float64),
            np.ascontiguousarray(r, dtype=np.float64),
            self._camera,
            residuals,
            jacobian,
            with_jacobian,
        )

    def _warm_up(self) -> None:
        """Run the kernel once with this term's argument types, so that loading (or, on a new
        machine, compiling) it happens here and not in the first frame (340 ms measured)."""
        n_rows, n_params = 8 * len(self._x0), self._mx.shape[2]
        self._kernel(
            np.zeros((4, 4, 3), dtype=np.float32),
            (0.0, 0.0, 1.0, 1.0),
            np.zeros(n_params),
            np.array([0.0, 0.0, 50.0]),
            np.zeros(3),
            np.empty(n_rows),
            np.empty((n_rows, n_params + 6)),
            True,
        )

    def frame(self, image: NDArray[np.generic], start: Any) -> Objective:
        intrinsics = self.model.intrinsics
        shape = self._x0 + self._mx @ start.alpha
        uv = project_points(
            camera_from_head(shape, translation=start.translation, rotation=start.rotation),
            intrinsics,
        )
        radius = self._filter.radius if self._pyramid is None else self._pyramid.padding
        region = Region.around(
            uv,
            margin=self.region_margin_px + radius,
            image_width=intrinsics.width,
            image_height=intrinsics.height,
        )
        if self._pyramid is not None:
            return self._pyramid_objective(image, region)
        return self._gaussian_objective(image, region)

    def _pyramid_objective(self, image: NDArray[np.generic], region: Region) -> Objective:
        assert self._pyramid is not None
        smoothed = self._pyramid.smooth(image, region)
        plane = smoothed.plane
        origin = (smoothed.x0, smoothed.y0, float(smoothed.scale), smoothed.sigma)
        n_rows, n_cols = 8 * len(self._x0), self._mx.shape[2] + 6
        no_jacobian = np.empty((0, 0))

        def pyramid_residuals(alpha: F64, t: F64, r: F64) -> F64:
            residuals = np.empty(n_rows)
            self._kernel(plane, origin, alpha, t, r, residuals, no_jacobian, False)
            return residuals

        def pyramid_jacobian(alpha: F64, t: F64, r: F64) -> F64:
            jacobian = np.empty((n_rows, n_cols))
            self._kernel(plane, origin, alpha, t, r, np.empty(n_rows), jacobian, True)
            return jacobian

        return Objective(pyramid_residuals, pyramid_jacobian)

    def _gaussian_objective(self, image: NDArray[np.generic], region: Region) -> Objective:
        intrinsics = self.model.intrinsics
        # The float32 9-channel stack is sampled as is; the 8 descriptor components are
        # selected from the samples (converting the whole region first cost 5 ms a frame).
        stack = self._filter.filter(rgb_to_paper_ycbcr(image), region)
        select = GaussianDerivativeFilter.descriptors
        offset = np.array([region.x0, region.y0], dtype=np.float64)
        x0, mx, d0, md = self._x0, self._mx, self._d0, self._md
        inv_std = self._inv_std if self.weighted else None

        def la_residuals(alpha: F64, t: F64, r: F64) -> F64:
            cam = (x0 + mx @ alpha) @ rotation_matrix(r).T + t
            uv = project_points(cam, intrinsics) - offset
            observed = select(bilinear_sample(stack, uv[:, 0], uv[:, 1]))
            diff = observed - (d0 + md @ alpha)
            out: F64 = (diff if inv_std is None else diff * inv_std).ravel()
            return out

        fx, fy = intrinsics.fx, intrinsics.fy
        half = 0.5

        def la_jacobian(alpha: F64, t: F64, r: F64) -> F64:
            # d r_i / d theta = grad F(u_i) . du/dX . dX/dtheta - dD^s_i/dtheta (method notes 4):
            # image gradients by central differences of the bilinear samples (+-0.5 px), the
            # pinhole Jacobian, dX/dalpha = R M_X, dX/dt = I, dX/dr = -[R X]x J_l(r).
            rot = rotation_matrix(r)
            head = x0 + mx @ alpha
            rotated = head @ rot.T
            cam = rotated + t
            uv = project_points(cam, intrinsics) - offset
            u, v = uv[:, 0], uv[:, 1]
            gx = select(bilinear_sample(stack, u + half, v) - bilinear_sample(stack, u - half, v)) / (
                2 * half
            )
            gy = select(bilinear_sample(stack, u, v + half) - bilinear_sample(stack, u, v - half)) / (
                2 * half
            )
            z = cam[:, 2]
            du_dx = np.zeros((len(cam), 2, 3))
            du_dx[:, 0, 0] = fx / z
            du_dx[:, 0, 2] = -fx * cam[:, 0] / z**2
            du_dx[:, 1, 1] = fy / z
            du_dx[:, 1, 2] = -fy * cam[:, 1] / z**2
            grad = np.stack([gx, gy], axis=2)  # (n, 8, 2)
            dF_dX = np.einsum("ndc,ncx->ndx", grad, du_dx)  # (n, 8, 3)
            dX_dalpha = np.einsum("xy,nyk->nxk", rot, mx)  # (n, 3, k)
            dX_dr = -skew_rows(rotated) @ left_jacobian(r)  # (n, 3, 3)
            j_alpha = np.einsum("ndx,nxk->ndk", dF_dX, dX_dalpha) - md
            j_t = dF_dX
            j_r = np.einsum("ndx,nxy->ndy", dF_dX, dX_dr)
            jac = np.concatenate([j_alpha, j_t, j_r], axis=2)
            if inv_std is not None:
                jac = jac * inv_std[..., None]
            out: F64 = jac.reshape(-1, jac.shape[2])
            return out

        return Objective(la_residuals, la_jacobian)
