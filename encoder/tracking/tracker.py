"""Analysis-by-synthesis tracking (paper section 4).

For a frame ``I^a`` the tracker minimises over ``p = [alpha, t, r]``

    eps(p) = 1 / (N N_d) sum_i sum_j (D^a_ij(p) - D^s_ij(p))^2 + A(alpha)

where ``D^a`` are the descriptors of the analysed image at the model's projection and ``D^s`` those
the appearance model synthesises for ``alpha`` (local appearance: ``d0 + M_D alpha`` at the
selected points; texture: ``I0 + M_I alpha`` over the texture samples, luminance-normalised and
weighted by image area). ``A`` is the exponential penalty of :class:`ArticulatoryPrior`.

The paper-faithful solver is Nelder-Mead's downhill simplex (``scipy.optimize.minimize``), its
initial simplex centred on the start (for a sequence, the previous frame's answer). The public
entry point is :meth:`Tracker.track`: image and start in, an immutable :class:`TrackResult` out;
the tracker keeps no per-frame state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from encoder.appearance.image_ops import (
    GaussianDerivativeFilter,
    Region,
    bilinear_sample,
    rgb_to_paper_ycbcr,
)
from encoder.appearance.local import LocalAppearance
from encoder.appearance.texture import TextureAppearance, luminance_normalised, smooth_for_texture
from proto._arrays import frozen_array
from proto.artifact import SpeakerModel
from proto.camera import camera_from_head, project_points, rotation_matrix

F64 = NDArray[np.float64]
Appearance = LocalAppearance | TextureAppearance

__all__ = [
    "CoarseToFineTracker",
    "predict_start",
    "ArticulatoryPrior",
    "FaceParameters",
    "NelderMeadOptions",
    "TrackResult",
    "Tracker",
]


@dataclass(frozen=True, slots=True)
class FaceParameters:
    """``p = [alpha, t, r]`` (paper eq. 1): articulatory parameters, translation (cm) and rotation
    vector (radians), camera from head (see :mod:`proto.camera`)."""

    alpha: F64
    translation: F64
    rotation: F64

    def __post_init__(self) -> None:
        a = np.asarray(self.alpha)
        object.__setattr__(self, "alpha", frozen_array(a, dtype=np.float64, shape=(a.size,), name="alpha"))
        object.__setattr__(
            self,
            "translation",
            frozen_array(self.translation, dtype=np.float64, shape=(3,), name="translation"),
        )
        object.__setattr__(
            self,
            "rotation",
            frozen_array(self.rotation, dtype=np.float64, shape=(3,), name="rotation"),
        )

    @property
    def pose(self) -> F64:
        """``(6,)`` ``[t, r]``."""
        return np.concatenate([self.translation, self.rotation])

    @classmethod
    def from_pose(cls, alpha: ArrayLike, pose: ArrayLike) -> FaceParameters:
        p = np.asarray(pose, dtype=np.float64)
        return cls(alpha=np.asarray(alpha, dtype=np.float64), translation=p[:3], rotation=p[3:])


@dataclass(frozen=True, slots=True)
class TrackResult:
    """The answer for one frame.

    Attributes
    ----------
    parameters
        The fitted ``p``.
    cost
        ``eps(p)``, data term plus prior.
    data_cost, prior_cost
        Its two parts.
    n_evaluations
        Evaluations of ``eps`` for this frame (function plus Jacobian evaluations for LM).
    converged
        Whether the solver met its tolerances within its evaluation budget.
    confidence
        ``min(1, 1.5 c / data_cost)`` with ``c`` the appearance model's data term at its training
        answers: 1 while the fit is as good as on training images (up to 1.5 times their residual),
        falling as ``1 / ratio`` beyond. A score for "is this frame still tracked", not a probability.
    """

    parameters: FaceParameters
    cost: float
    data_cost: float
    prior_cost: float
    n_evaluations: int
    converged: bool
    confidence: float = 1.0


@dataclass(frozen=True, slots=True)
class ArticulatoryPrior:
    """``A(alpha) = weight * sum_k exp(beta * (sqrt(z_k^2 + eps) - tau))``, ``z = (alpha - mean) / std``
    (method notes section 6): negligible inside ``|z| < tau - 1`` (``< 0.2 %`` of ``weight`` per
    parameter at ``z = 0``), one ``weight`` per parameter at ``|z| = tau``, growing by ``e^beta``
    per further standard deviation."""

    mean: F64
    std: F64
    weight: float
    tau: float = 2.5
    beta: float = 2.0
    eps: float = 1e-3

    def cost(self, alpha: ArrayLike) -> float:
        z = (np.asarray(alpha, dtype=np.float64) - self.mean) / self.std
        return float(self.weight * np.exp(self.beta * (np.sqrt(z * z + self.eps) - self.tau)).sum())

    @classmethod
    def from_model(cls, model: SpeakerModel, *, weight: float) -> ArticulatoryPrior:
        """The prior of the model's training distribution ``alpha_training``."""
        a = np.asarray(model.alpha_training)
        return cls(mean=a.mean(axis=0), std=np.maximum(a.std(axis=0), 1e-9), weight=weight)


@dataclass(frozen=True, slots=True)
class PosePrior:
    """``P(t, r) = weight * sum_j ((pose_j - mean_j) / std_j)^2`` over ``pose = [t, r]``: a
    Gaussian prior on the head pose relative to the camera. Not in the paper. Why: a head-mounted
    camera moves with the head, so the pose stays near the enrolment poses (the family's within
    4 degrees and 0.5 cm); without it, LM on a bead-free face slides in depth (``t_z`` 1-8 cm
    towards the camera on enrolment images, issue 12), which the local descriptors hardly see.

    ``mean``: the enrolment mean pose (``metadata["neutral_pose"]``); ``std``: the enrolment
    poses' spread (``metadata["pose_std"]``), floored at 0.3 cm and 1.5 degrees so that a camera
    re-mounted slightly differently is still reachable."""

    mean: F64
    std: F64
    weight: float

    def cost(self, translation: ArrayLike, rotation: ArrayLike) -> float:
        z = (np.concatenate([translation, rotation]) - self.mean) / self.std
        return float(self.weight * (z * z).sum())

    @classmethod
    def from_model(cls, model: SpeakerModel, *, weight: float) -> PosePrior:
        mean = np.asarray(
            model.metadata.get("neutral_pose", (0.0, -2.0, 28.0, 0.0, 0.0, 0.0)), dtype=np.float64
        )
        spread = np.asarray(
            model.metadata.get("pose_std", (0.3,) * 3 + (np.radians(1.5),) * 3), dtype=np.float64
        )
        floor = np.array([0.3] * 3 + [np.radians(1.5)] * 3)
        return cls(mean=mean, std=np.maximum(spread, floor), weight=weight)


@dataclass(frozen=True, slots=True)
class NelderMeadOptions:
    """Downhill-simplex settings. Steps (method notes section 6) define the initial simplex and
    the scaled coordinates in which ``xatol`` applies; ``fatol`` is relative to the appearance
    model's training cost. The tolerances are 10x looser than the method notes' defaults: on the
    demo ``headmotion`` sequence (30 frames, tex_lin and la_lin) that cut evaluations by 30 %
    for the same RMS 3D error (0.058 vs 0.058 cm, 0.194 vs 0.192 cm)."""

    step_alpha_std: float = 0.5
    step_rotation_rad: float = float(np.radians(2.0))
    step_translation_cm: float = 0.3
    xatol: float = 1e-2
    fatol_relative: float = 1e-3
    max_evaluations_per_parameter: int = 200
    adaptive: bool = True


def _frozen(x: F64) -> F64:
    x.setflags(write=False)
    return x


@dataclass
class _Objective:
    """Per-frame data term: closes over the prepared image (one frame only). ``jacobian`` gives
    ``d residuals / d [alpha, t, r]`` when it is known analytically."""

    residuals: Callable[[F64, F64, F64], F64]
    jacobian: Callable[[F64, F64, F64], F64] | None = None


@dataclass(frozen=True, slots=True)
class LevenbergMarquardtOptions:
    """``scipy.optimize.least_squares(method="lm")`` settings for the fast solver."""

    xtol: float = 1e-6
    ftol: float = 1e-6
    max_evaluations: int = 60


def _skew_rows(v: F64) -> F64:
    """``(n, 3, 3)`` cross-product matrices of ``(n, 3)`` vectors."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def left_jacobian(r: ArrayLike) -> F64:
    """The left Jacobian ``J_l`` of SO(3) at rotation vector ``r``:
    ``d/dr (exp([r]x) y) = -[exp([r]x) y]x J_l(r)``."""
    v = np.asarray(r, dtype=np.float64)
    theta = float(np.sqrt(v @ v))
    k = _skew_rows(v[None])[0]
    if theta < 1e-6:
        series: F64 = np.eye(3) + 0.5 * k + (k @ k) / 6.0
        return series
    a = (1.0 - np.cos(theta)) / theta**2
    b = (theta - np.sin(theta)) / theta**3
    out: F64 = np.eye(3) + a * k + b * (k @ k)
    return out


class Tracker:
    """Analysis-by-synthesis tracker for one speaker model and one appearance model.

    Parameters
    ----------
    model
        Geometry ``X0``, ``M_X``, intrinsics and the training distribution of ``alpha``.
    appearance
        A :class:`LocalAppearance` (``la_lin``/``la_cst``) or :class:`TextureAppearance`
        (``tex_lin``/``tex_cst``).
    fix_pose
        Hold the pose at the start's (the paper's viseme experiment); only ``alpha`` is fitted.
    prior_weight
        Weight of ``A(alpha)``; default ``0.1 * appearance.training_cost``.
    options
        Nelder-Mead settings.
    region_margin_px
        Extra pixels around the start's projection filtered for local appearance.
    solver
        ``"nelder_mead"`` (the paper's downhill simplex) or ``"lm"`` (Levenberg-Marquardt on the
        residuals, with the analytic Jacobian for local appearance and finite differences for
        texture).
    lm_options
        Levenberg-Marquardt settings.
    weighted
        Divide local-appearance residuals by their training standard deviation per point and
        component (Gaussian maximum likelihood; method notes section 3). Not in the paper: a
        variant reported separately.
    pose_prior_weight
        Weight of the :class:`PosePrior` relative to the data term at the training answers
        (``pose_prior_weight * training cost`` per squared standard deviation); 0 (the paper)
        turns it off.
    """

    def __init__(
        self,
        model: SpeakerModel,
        appearance: Appearance,
        *,
        fix_pose: bool = False,
        prior_weight: float | None = None,
        options: NelderMeadOptions | None = None,
        region_margin_px: float = 40.0,
        weighted: bool = False,
        solver: str = "nelder_mead",
        lm_options: LevenbergMarquardtOptions | None = None,
        pose_prior_weight: float = 0.0,
    ) -> None:
        self.model = model
        self.appearance = appearance
        self.fix_pose = fix_pose
        self.options = options or NelderMeadOptions()
        self.region_margin_px = region_margin_px
        if weighted and not isinstance(appearance, LocalAppearance):
            raise ValueError("weighted residuals are defined for local appearance models only")
        self.weighted = weighted
        if solver not in ("nelder_mead", "lm"):
            raise ValueError(f"solver must be 'nelder_mead' or 'lm', got {solver!r}")
        self.solver = solver
        self.lm_options = lm_options or LevenbergMarquardtOptions()
        # The data term at the training answers: 1 per component when weighted (whitened).
        self._typical_cost = 1.0 if weighted else appearance.training_cost
        weight = 0.1 * self._typical_cost if prior_weight is None else prior_weight
        self.prior = ArticulatoryPrior.from_model(model, weight=weight)
        self.pose_prior = (
            PosePrior.from_model(model, weight=pose_prior_weight * self._typical_cost)
            if pose_prior_weight > 0 and not fix_pose
            else None
        )
        self._k = model.n_params
        if isinstance(appearance, LocalAppearance):
            idx = np.asarray(appearance.point_indices)
            self._x0 = _frozen(np.asarray(model.X0)[idx].copy())
            self._mx = _frozen(np.asarray(model.M_X)[idx].copy())
            self._filter = GaussianDerivativeFilter(appearance.sigma0)
        else:
            self._x0 = _frozen(np.asarray(model.X0).copy())
            self._mx = _frozen(np.asarray(model.M_X).copy())
            # Texture samples are linear in alpha, like the vertices: S = S0 + S_M alpha.
            layout = appearance.layout
            self._s0 = _frozen(layout.positions(model.X0))
            corners = np.asarray(model.M_X)[layout.triangles[layout.sample_triangle]]  # (m, 3, 3, k)
            self._sm = _frozen(
                np.einsum("sc,scxk->sxk", layout.barycentric, corners).reshape(-1, model.n_params)
            )

    # -- objective -----------------------------------------------------------------------------
    def _objective(self, image: NDArray[np.generic], start: FaceParameters) -> _Objective:
        intrinsics = self.model.intrinsics
        app = self.appearance
        if isinstance(app, LocalAppearance):
            shape = self._x0 + self._mx @ start.alpha
            uv = project_points(
                camera_from_head(shape, translation=start.translation, rotation=start.rotation),
                intrinsics,
            )
            region = Region.around(
                uv,
                margin=self.region_margin_px + self._filter.radius,
                image_width=intrinsics.width,
                image_height=intrinsics.height,
            )
            # The float32 9-channel stack is sampled as is; the 8 descriptor components are
            # selected from the samples (converting the whole region first cost 5 ms a frame).
            stack = self._filter.filter(rgb_to_paper_ycbcr(image), region)
            select = GaussianDerivativeFilter.descriptors
            offset = np.array([region.x0, region.y0], dtype=np.float64)
            x0, mx, d0, md = self._x0, self._mx, np.asarray(app.d0), np.asarray(app.M_D)
            inv_std = 1.0 / np.maximum(np.asarray(app.residual_std), 1e-6) if self.weighted else None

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
                dX_dr = -_skew_rows(rotated) @ left_jacobian(r)  # (n, 3, 3)
                j_alpha = np.einsum("ndx,nxk->ndk", dF_dX, dX_dalpha) - md
                j_t = dF_dX
                j_r = np.einsum("ndx,nxy->ndy", dF_dX, dX_dr)
                jac = np.concatenate([j_alpha, j_t, j_r], axis=2)
                if inv_std is not None:
                    jac = jac * inv_std[..., None]
                out: F64 = jac.reshape(-1, jac.shape[2])
                return out

            return _Objective(la_residuals, la_jacobian)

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
            if total <= 0:
                return np.full(3, 10.0)
            observed = luminance_normalised(bilinear_sample(smoothed, uv[:, 0], uv[:, 1]))
            synthetic = luminance_normalised(i0 + (mi @ alpha).reshape(-1, 3))
            scale = np.sqrt(weights * (len(weights) / total))[:, None]
            out: F64 = (scale * (observed - synthetic)).ravel()
            return out

        return _Objective(tex_residuals)

    def cost(self, image: ArrayLike, parameters: FaceParameters) -> tuple[float, float]:
        """``(data cost, prior cost)`` of ``parameters`` on ``image`` (the objective, once)."""
        objective = self._objective(np.asarray(image), parameters)
        r = objective.residuals(
            np.asarray(parameters.alpha),
            np.asarray(parameters.translation),
            np.asarray(parameters.rotation),
        )
        return float(np.mean(r * r)), self.prior_cost(
            parameters.alpha, parameters.translation, parameters.rotation
        )

    # -- the per-frame entry point --------------------------------------------------------------
    def track(self, image: ArrayLike, *, start: FaceParameters) -> TrackResult:
        """Fit ``p`` to one RGB frame ``(height, width, 3)`` from ``start`` (Nelder-Mead).

        With ``fix_pose`` the pose stays at ``start``'s; otherwise all 12 parameters are fitted.
        """
        frame = np.asarray(image)
        expected = (self.model.intrinsics.height, self.model.intrinsics.width, 3)
        if frame.shape != expected:
            raise ValueError(f"image: expected shape {expected}, got {frame.shape}")
        objective = self._objective(frame, start)
        opts = self.options
        alpha_scale = np.asarray(self.prior.std) * opts.step_alpha_std
        scale = (
            alpha_scale
            if self.fix_pose
            else np.concatenate(
                [
                    alpha_scale,
                    np.full(3, opts.step_translation_cm),
                    np.full(3, opts.step_rotation_rad),
                ]
            )
        )
        x_start = (
            np.asarray(start.alpha)
            if self.fix_pose
            else np.concatenate([start.alpha, start.translation, start.rotation])
        )
        k = self._k
        t_fixed, r_fixed = np.asarray(start.translation), np.asarray(start.rotation)

        def unpack(z: F64) -> tuple[F64, F64, F64]:
            x = x_start + scale * z
            if self.fix_pose:
                return x, t_fixed, r_fixed
            return x[:k], x[k : k + 3], x[k + 3 :]

        def eps(z: F64) -> float:
            alpha, t, r = unpack(z)
            res = objective.residuals(alpha, t, r)
            return float(np.mean(res * res)) + self.prior_cost(alpha, t, r)

        if self.solver == "lm":
            return self._track_lm(objective, x_start, scale, t_fixed, r_fixed)
        n = len(x_start)
        simplex = np.vstack([np.zeros(n), np.eye(n)])
        simplex -= simplex.mean(axis=0)  # centroid at the start (the previous frame's answer)
        fatol = opts.fatol_relative * max(self._typical_cost, 1e-12)
        result = minimize(
            eps,
            np.zeros(n),
            method="Nelder-Mead",
            options={
                "initial_simplex": simplex,
                "xatol": opts.xatol,
                "fatol": fatol,
                "maxfev": opts.max_evaluations_per_parameter * n,
                "adaptive": opts.adaptive,
            },
        )
        alpha, t, r = unpack(np.asarray(result.x))
        res = objective.residuals(alpha, t, r)
        data_cost = float(np.mean(res * res))
        prior_cost = self.prior_cost(alpha, t, r)
        return TrackResult(
            parameters=FaceParameters(alpha=alpha, translation=t, rotation=r),
            cost=data_cost + prior_cost,
            data_cost=data_cost,
            prior_cost=prior_cost,
            n_evaluations=int(result.nfev) + 1,
            converged=bool(result.success),
            confidence=self.confidence(data_cost),
        )

    def prior_cost(self, alpha: ArrayLike, translation: ArrayLike, rotation: ArrayLike) -> float:
        """``A(alpha)`` plus the pose prior's cost (when on)."""
        cost = self.prior.cost(alpha)
        if self.pose_prior is not None:
            cost += self.pose_prior.cost(translation, rotation)
        return cost

    def confidence(self, data_cost: float) -> float:
        """The :attr:`TrackResult.confidence` of a data term."""
        return float(min(1.0, 1.5 * self._typical_cost / max(data_cost, 1e-300)))

    # -- Levenberg-Marquardt ----------------------------------------------------------------------
    def prior_residuals(self, alpha: ArrayLike, n_data: int) -> tuple[F64, F64]:
        """Residuals ``rho_k`` with ``sum rho_k^2 = n_data * A(alpha)``, and ``d rho / d alpha``
        (diagonal, returned as a vector)."""
        prior = self.prior
        z = (np.asarray(alpha, dtype=np.float64) - prior.mean) / prior.std
        s = np.sqrt(z * z + prior.eps)
        rho = np.sqrt(n_data * prior.weight) * np.exp(0.5 * prior.beta * (s - prior.tau))
        d_rho = rho * 0.5 * prior.beta * (z / s) / prior.std
        return rho, d_rho

    def _track_lm(
        self, objective: _Objective, x_start: F64, scale: F64, t_fixed: F64, r_fixed: F64
    ) -> TrackResult:
        from scipy.optimize import least_squares

        k = self._k
        probe = objective.residuals(x_start[:k], *(self._split_pose(x_start, t_fixed, r_fixed)))
        n_data = probe.size

        def unpack(x: F64) -> tuple[F64, F64, F64]:
            t, r = self._split_pose(x, t_fixed, r_fixed)
            return x[:k], t, r

        pose = self.pose_prior
        pose_scale = None if pose is None else np.sqrt(n_data * pose.weight) / pose.std

        def fun(x: F64) -> F64:
            alpha, t, r = unpack(x)
            rho, _ = self.prior_residuals(alpha, n_data)
            parts = [objective.residuals(alpha, t, r), rho]
            if pose is not None and pose_scale is not None:  # sum of squares = n_data * P(t, r)
                parts.append(pose_scale * (np.concatenate([t, r]) - pose.mean))
            return np.concatenate(parts)

        jac: Callable[[F64], F64] | str = "2-point"
        if objective.jacobian is not None:
            jacobian = objective.jacobian

            def jac_fn(x: F64) -> F64:
                alpha, t, r = unpack(x)
                j = jacobian(alpha, t, r)
                if self.fix_pose:
                    j = j[:, :k]
                _, d_rho = self.prior_residuals(alpha, n_data)
                j_prior = np.zeros((k, j.shape[1]))
                j_prior[np.arange(k), np.arange(k)] = d_rho
                blocks = [j, j_prior]
                if pose_scale is not None:
                    j_pose = np.zeros((6, j.shape[1]))
                    j_pose[np.arange(6), k + np.arange(6)] = pose_scale
                    blocks.append(j_pose)
                return np.vstack(blocks)

            jac = jac_fn
        opts = self.lm_options
        result = least_squares(
            fun,
            x_start,
            jac=jac,
            method="lm",
            x_scale=scale,
            xtol=opts.xtol,
            ftol=opts.ftol,
            max_nfev=opts.max_evaluations,
        )
        alpha, t, r = unpack(np.asarray(result.x))
        res = objective.residuals(alpha, t, r)
        data_cost = float(np.mean(res * res))
        prior_cost = self.prior_cost(alpha, t, r)
        njev = int(result.njev or 0) if objective.jacobian is not None else 0
        return TrackResult(
            parameters=FaceParameters(alpha=alpha, translation=t, rotation=r),
            cost=data_cost + prior_cost,
            data_cost=data_cost,
            prior_cost=prior_cost,
            n_evaluations=int(result.nfev) + njev + 1,
            converged=bool(result.status > 0),
            confidence=self.confidence(data_cost),
        )

    def _split_pose(self, x: F64, t_fixed: F64, r_fixed: F64) -> tuple[F64, F64]:
        if self.fix_pose:
            return t_fixed, r_fixed
        k = self._k
        return x[k : k + 3], x[k + 3 : k + 6]


def predict_start(
    previous: FaceParameters, before: FaceParameters | None = None, *, damping: float = 0.5
) -> FaceParameters:
    """Damped constant-velocity start for the next frame (method notes section 4):
    ``p_t = p_{t-1} + damping (p_{t-1} - p_{t-2})``; the previous answer alone when there is no
    frame before it. Adds no latency: it uses past answers only."""
    if before is None:
        return previous
    return FaceParameters(
        alpha=np.asarray(previous.alpha) + damping * (np.asarray(previous.alpha) - np.asarray(before.alpha)),
        translation=np.asarray(previous.translation)
        + damping * (np.asarray(previous.translation) - np.asarray(before.translation)),
        rotation=np.asarray(previous.rotation)
        + damping * (np.asarray(previous.rotation) - np.asarray(before.rotation)),
    )


class CoarseToFineTracker:
    """Track with a sequence of appearance models from coarse to fine scale (method notes 4: for
    frames that start far from the answer, e.g. sigma 12 -> 6 -> 3 px), each stage starting from
    the previous stage's answer; the result is the finest stage's, with the evaluations summed.

    Parameters
    ----------
    model
        The speaker model.
    appearances
        Appearance models ordered coarse to fine (typically la_lin at decreasing ``sigma0``).
    **options
        Passed to every stage's :class:`Tracker` (``solver``, ``fix_pose``, ...).
    """

    def __init__(self, model: SpeakerModel, appearances: list[Appearance], **options: object) -> None:
        if not appearances:
            raise ValueError("coarse-to-fine needs at least one appearance model")
        self.stages = [Tracker(model, app, **options) for app in appearances]  # type: ignore[arg-type]

    def track(self, image: ArrayLike, *, start: FaceParameters) -> TrackResult:
        """One frame, coarse to fine; see :meth:`Tracker.track`."""
        total = 0
        result: TrackResult | None = None
        for stage in self.stages:
            result = stage.track(image, start=start if result is None else result.parameters)
            total += result.n_evaluations
        assert result is not None
        return replace(result, n_evaluations=total)
