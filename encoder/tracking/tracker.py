"""Analysis-by-synthesis tracking (paper section 4).

For a frame ``I^a`` the tracker minimises over ``p = [alpha, t, r]``

    eps(p) = 1 / (N N_d) sum_i sum_j (D^a_ij(p) - D^s_ij(p))^2 + A(alpha)

where ``D^a`` are the descriptors of the analysed image at the model's projection and ``D^s`` those
the appearance model synthesises for ``alpha`` (local appearance: ``d0 + M_D alpha`` at the
selected points; texture: ``I0 + M_I alpha`` over the texture samples, luminance-normalised and
weighted by image area). ``A`` is the exponential penalty of :class:`ArticulatoryPrior`.

The tracker has two seams: the data term ``D^a - D^s`` is one module per kind of appearance model
(:mod:`encoder.tracking.terms`), the minimisation one class per solver
(:mod:`encoder.tracking.solvers`: the paper-faithful Nelder-Mead downhill simplex, its initial
simplex centred on the start, or Levenberg-Marquardt). The tracker itself adds the priors and
turns the answer into a result. The public entry point is :meth:`Tracker.track`: image and start
in, an immutable :class:`TrackResult` out; the tracker keeps no per-frame state.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.appearance.local import DEFAULT_PRIOR_FACTOR, LocalAppearance
from encoder.appearance.texture import TextureAppearance
from encoder.tracking.solvers import NelderMead, Problem, Solver
from encoder.tracking.terms import Objective, data_term_for
from proto.artifact import SpeakerModel
from proto.parameters import FaceParameters
from proto.speaker import neutral_posture

F64 = NDArray[np.float64]
Appearance = LocalAppearance | TextureAppearance

__all__ = [
    "CoarseToFineTracker",
    "predict_start",
    "ArticulatoryPrior",
    "FaceParameters",
    "ParameterSteps",
    "TrackResult",
    "Tracker",
]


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
    4 degrees and 0.5 cm); with the paper's unweighted objective LM on a bead-free face slides in
    depth (``t_z`` 1-8 cm towards the camera on enrolment images). Measured: it helps the
    unweighted objective (dev speakers 0.172 -> 0.150 cm) but not the product's weighted one
    (test speakers 0.062 against 0.055 cm without it), so the product leaves it off.

    ``mean``: the enrolment mean pose (the contract's ``neutral_pose``); ``std``: the enrolment
    poses' spread (its ``pose_std``), floored at 0.3 cm and 1.5 degrees so that a camera
    re-mounted slightly differently is still reachable."""

    mean: F64
    std: F64
    weight: float

    def cost(self, translation: ArrayLike, rotation: ArrayLike) -> float:
        z = (np.concatenate([translation, rotation]) - self.mean) / self.std
        return float(self.weight * (z * z).sum())

    @classmethod
    def from_model(cls, model: SpeakerModel, *, weight: float) -> PosePrior:
        _, mean = neutral_posture(model)
        stored = model.contract.pose_std
        spread = np.asarray(
            (0.3,) * 3 + (np.radians(1.5),) * 3 if stored is None else stored, dtype=np.float64
        )
        floor = np.array([0.3] * 3 + [np.radians(1.5)] * 3)
        return cls(mean=mean, std=np.maximum(spread, floor), weight=weight)


@dataclass(frozen=True, slots=True)
class ParameterSteps:
    """The typical step of each fitted parameter (method notes section 6): the scaled coordinates
    a solver works in (Nelder-Mead's initial simplex and ``xatol``, Levenberg-Marquardt's
    ``x_scale``). ``alpha`` in standard deviations of its training distribution."""

    alpha_std: float = 0.5
    rotation_rad: float = float(np.radians(2.0))
    translation_cm: float = 0.3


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
        Weight of ``A(alpha)``; default the local appearance's ``prior_factor`` (0.1 for a
        texture) times the data term's typical cost (the training cost; 1 when weighted).
    solver
        The minimisation (:mod:`encoder.tracking.solvers`): the paper's downhill simplex
        (:class:`~encoder.tracking.solvers.NelderMead`, the default) or Levenberg-Marquardt on the
        residuals (:class:`~encoder.tracking.solvers.LevenbergMarquardt`, with the analytic
        Jacobian for local appearance and finite differences for texture), with its options.
    steps
        The parameters' typical steps (the solver's scaled coordinates).
    region_margin_px
        Extra pixels around the start's projection filtered for local appearance.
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
        solver: Solver | None = None,
        steps: ParameterSteps | None = None,
        region_margin_px: float = 40.0,
        weighted: bool = False,
        pose_prior_weight: float = 0.0,
    ) -> None:
        self.model = model
        self.appearance = appearance
        self.fix_pose = fix_pose
        self.steps = steps or ParameterSteps()
        self.region_margin_px = region_margin_px
        if solver is not None and not callable(getattr(solver, "solve", None)):
            raise TypeError(f"solver must be a solver object (encoder.tracking.solvers), got {solver!r}")
        self.solver: Solver = solver or NelderMead()
        # The data term: one module per kind of appearance model (encoder/tracking/terms/).
        self.term = data_term_for(model, appearance, weighted=weighted, region_margin_px=region_margin_px)
        self._typical_cost = self.term.typical_cost
        factor = appearance.prior_factor if isinstance(appearance, LocalAppearance) else DEFAULT_PRIOR_FACTOR
        weight = factor * self._typical_cost if prior_weight is None else prior_weight
        self.prior = ArticulatoryPrior.from_model(model, weight=weight)
        self.pose_prior = (
            PosePrior.from_model(model, weight=pose_prior_weight * self._typical_cost)
            if pose_prior_weight > 0 and not fix_pose
            else None
        )
        self._k = model.n_params

    # -- objective -----------------------------------------------------------------------------
    def _objective(self, image: NDArray[np.generic], start: FaceParameters) -> Objective:
        return self.term.frame(image, start)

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
        """Fit ``p`` to one RGB frame ``(height, width, 3)`` from ``start`` with the solver.

        With ``fix_pose`` the pose stays at ``start``'s; otherwise all 12 parameters are fitted.
        """
        frame = np.asarray(image)
        expected = (self.model.intrinsics.height, self.model.intrinsics.width, 3)
        if frame.shape != expected:
            raise ValueError(f"image: expected shape {expected}, got {frame.shape}")
        objective = self._objective(frame, start)
        problem, unpack = self._problem(objective, start)
        solution = self.solver.solve(problem)
        alpha, t, r = unpack(solution.x)
        res = objective.residuals(alpha, t, r)
        data_cost = float(np.mean(res * res))
        prior_cost = self.prior_cost(alpha, t, r)
        return TrackResult(
            parameters=FaceParameters(alpha=alpha, translation=t, rotation=r),
            cost=data_cost + prior_cost,
            data_cost=data_cost,
            prior_cost=prior_cost,
            n_evaluations=solution.n_evaluations,
            converged=solution.converged,
            confidence=self.confidence(data_cost),
        )

    def _problem(
        self, objective: Objective, start: FaceParameters
    ) -> tuple[Problem, Callable[[F64], tuple[F64, F64, F64]]]:
        """The frame's :class:`Problem` over ``alpha`` (``fix_pose``) or ``[alpha, t, r]``, and
        the function splitting its ``x`` into ``(alpha, t, r)``."""
        k = self._k
        steps = self.steps
        alpha_scale = np.asarray(self.prior.std) * steps.alpha_std
        t_fixed, r_fixed = np.asarray(start.translation), np.asarray(start.rotation)
        if self.fix_pose:
            x_start, scale = np.asarray(start.alpha, dtype=np.float64), alpha_scale
        else:
            x_start = np.concatenate([start.alpha, start.translation, start.rotation])
            pose_steps = [np.full(3, steps.translation_cm), np.full(3, steps.rotation_rad)]
            scale = np.concatenate([alpha_scale, *pose_steps])

        def unpack(x: F64) -> tuple[F64, F64, F64]:
            if self.fix_pose:
                return x, t_fixed, r_fixed
            return x[:k], x[k : k + 3], x[k + 3 : k + 6]

        n_data = objective.residuals(*unpack(x_start)).size
        pose = self.pose_prior
        pose_scale = None if pose is None else np.sqrt(n_data * pose.weight) / pose.std

        def eps(x: F64) -> float:
            alpha, t, r = unpack(x)
            res = objective.residuals(alpha, t, r)
            return float(np.mean(res * res)) + self.prior_cost(alpha, t, r)

        def residuals(x: F64) -> F64:
            alpha, t, r = unpack(x)
            rho, _ = self.prior_residuals(alpha, n_data)
            parts = [objective.residuals(alpha, t, r), rho]
            if pose is not None and pose_scale is not None:  # sum of squares = n_data * P(t, r)
                parts.append(pose_scale * (np.concatenate([t, r]) - pose.mean))
            return np.concatenate(parts)

        jacobian: Callable[[F64], F64] | None = None
        data_jacobian = objective.jacobian
        if data_jacobian is not None:

            def jacobian(x: F64) -> F64:
                alpha, t, r = unpack(x)
                j = data_jacobian(alpha, t, r)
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

        problem = Problem(x_start, scale, eps, residuals, jacobian, self._typical_cost)
        return problem, unpack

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
    stages
        One :class:`Tracker` per scale, ordered coarse to fine (typically la_lin at decreasing
        ``sigma0``, possibly ending with a texture model's).
    """

    def __init__(self, stages: Sequence[Tracker]) -> None:
        if not stages:
            raise ValueError("coarse-to-fine needs at least one stage")
        self.stages = list(stages)

    def track(self, image: ArrayLike, *, start: FaceParameters) -> TrackResult:
        """One frame, coarse to fine; see :meth:`Tracker.track`."""
        total = 0
        result: TrackResult | None = None
        for stage in self.stages:
            result = stage.track(image, start=start if result is None else result.parameters)
            total += result.n_evaluations
        assert result is not None
        return replace(result, n_evaluations=total)
