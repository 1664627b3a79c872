"""The texture-mapping data term (paper section 3.1, ``tex_lin`` / ``tex_cst``): the analysed image
sampled at the model's texture samples, luminance-normalised, against the appearance model's
``I0 + M_I alpha``, weighted by image area; no analytic Jacobian (the solver uses finite
differences).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from encoder.appearance.image_ops import bilinear_sample
from encoder.appearance.texture import TextureAppearance, luminance_normalised, smooth_for_texture
from encoder.tracking.terms.base import Objective, frozen, register
from proto.artifact import SpeakerModel
from proto.camera import project_points, rotation_matrix

F64 = NDArray[np.float64]

__all__ = ["TextureTerm"]


@register(TextureAppearance)
class TextureTerm:
    """Residuals ``(m * 3,)`` of one frame over the texture samples; see the module docstring."""

    def __init__(self, model: SpeakerModel, appearance: TextureAppearance, **options: Any) -> None:
        if options.get("weighted"):
            raise ValueError("weighted residuals are defined for local appearance models only")
        self.model, self.appearance = model, appearance
        self.typical_cost = float(appearance.training_cost)
        self._k = model.n_params
        self._x0 = frozen(np.asarray(model.X0).copy())
        self._mx = frozen(np.asarray(model.M_X).copy())
        # Texture samples are linear in alpha, like the vertices: S = S0 + S_M alpha.
        layout = appearance.layout
        self._s0 = frozen(layout.positions(model.X0))
        corners = np.asarray(model.M_X)[layout.triangles[layout.sample_triangle]]  # (m, 3, 3, k)
        self._sm = frozen(np.einsum("sc,scxk->sxk", layout.barycentric, corners).reshape(-1, model.n_params))

    def frame(self, image: NDArray[np.generic], start: Any) -> Objective:
        intrinsics = self.model.intrinsics
        app = self.appearance
        smoothed = smooth_for_texture(image, density_px=app.density_px)
        layout = app.layout
        x0_all, mx_all, s0, sm = self._x0, self._mx, self._s0, self._sm
        i0, mi = np.asarray(app.I0), np.asarray(app.M_I).reshape(-1, self._k)
        w_img, h_img = intrinsics.width, intrinsics.height

        def tex_residuals(alpha: F64, t: F64, r: F64) -> F64:
            rot = rotation_matrix(r).T
            uv_vertices = project_points((x0_all + mx_all @ alpha) @ rot + t, intrinsics)
            uv = project_points((s0 + (sm @ alpha).reshape(-1, 3)) @ rot + t, intrinsics)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w_img - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h_img - 1)
            weights = layout.sample_weights(uv_vertices) * inside
            total = weights.sum()
            if total <= 0:  # the face is out of the image: a large cost, of the usual size for LM
                return np.full(3 * len(weights), 10.0)
            observed = luminance_normalised(bilinear_sample(smoothed, uv[:, 0], uv[:, 1]))
            synthetic = luminance_normalised(i0 + (mi @ alpha).reshape(-1, 3))
            scale = np.sqrt(weights * (len(weights) / total))[:, None]
            out: F64 = (scale * (observed - synthetic)).ravel()
            return out

        return Objective(tex_residuals)
