"""Solvers of the tracker: one class per method, behind :class:`Solver`.

A solver minimises one frame's :class:`Problem` (built by
:class:`encoder.tracking.tracker.Tracker` from a data term and the priors) and returns the
answer with its evaluation count. A new solver is one new class here; the tracker is given a
solver object (:data:`SOLVERS` names them for command lines).

- ``nelder_mead``: the paper's downhill simplex (``scipy.optimize.minimize``) on ``eps`` in
  scaled coordinates, its initial simplex centred on the start.
- ``lm``: Levenberg-Marquardt on the stacked residuals. With the data term's analytic Jacobian
  it solves the damped normal equations ``(J^T J + lambda diag(J^T J)) dx = -J^T r`` itself (12
  unknowns: a 12x12 system per step, where MINPACK's QR of the full Jacobian and its copies cost
  about 1 ms a frame, a quarter of the product tracker's time); without one (texture)
  it is MINPACK's ``lmdif`` with finite differences (``scipy.optimize.least_squares``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

__all__ = [
    "SOLVERS",
    "LevenbergMarquardt",
    "LevenbergMarquardtOptions",
    "NelderMead",
    "NelderMeadOptions",
    "Problem",
    "Solution",
    "Solver",
]


@dataclass(frozen=True, slots=True)
class NelderMeadOptions:
    """Downhill-simplex settings. ``xatol`` applies in the problem's scaled coordinates (the
    tracker's :class:`~encoder.tracking.tracker.ParameterSteps`, which also size the initial
    simplex); ``fatol`` is relative to the appearance model's training cost. The tolerances are
    10x looser than the method notes' defaults: on the demo ``headmotion`` sequence (30 frames,
    tex_lin and la_lin) that cut evaluations by 30 % for the same RMS 3D error (0.058 vs 0.058 cm,
    0.194 vs 0.192 cm)."""

    xatol: float = 1e-2
    fatol_relative: float = 1e-3
    max_evaluations_per_parameter: int = 200
    adaptive: bool = True


@dataclass(frozen=True, slots=True)
class LevenbergMarquardtOptions:
    """Levenberg-Marquardt settings (MINPACK's meaning): stop when the scaled step is below
    ``xtol`` relative to the scaled parameters, or the cost's relative decrease below ``ftol``,
    or after ``max_evaluations`` residual plus Jacobian evaluations."""

    xtol: float = 1e-6
    ftol: float = 1e-6
    max_evaluations: int = 60


@dataclass(frozen=True, slots=True)
class Problem:
    """One frame's minimisation over the fitted parameters ``x`` (``alpha``, or ``[alpha, t, r]``).

    Attributes
    ----------
    x_start, scale
        The start and the typical step of each parameter.
    eps
        ``eps(x)``: mean squared data residual plus the priors (the paper's objective).
    residuals
        ``residuals(x)``: data residuals stacked with prior residuals, whose sum of squares is
        ``n_data * eps(x)``.
    jacobian
        ``d residuals / d x``, or ``None`` (finite differences).
    typical_cost
        The data term at the training answers (the scale of ``eps``).
    """

    x_start: F64
    scale: F64
    eps: Callable[[F64], float]
    residuals: Callable[[F64], F64]
    jacobian: Callable[[F64], F64] | None
    typical_cost: float


@dataclass(frozen=True, slots=True)
class Solution:
    x: F64
    n_evaluations: int
    converged: bool


class Solver(Protocol):
    def solve(self, problem: Problem) -> Solution: ...


class NelderMead:
    """The paper's downhill simplex."""

    def __init__(self, options: NelderMeadOptions | None = None) -> None:
        self.options = options or NelderMeadOptions()

    def solve(self, problem: Problem) -> Solution:
        from scipy.optimize import minimize

        opts = self.options
        n = len(problem.x_start)
        simplex = np.vstack([np.zeros(n), np.eye(n)])
        simplex -= simplex.mean(axis=0)  # centroid at the start (the previous frame's answer)

        def scaled(z: F64) -> float:
            return problem.eps(problem.x_start + problem.scale * z)

        result = minimize(
            scaled,
            np.zeros(n),
            method="Nelder-Mead",
            options={
                "initial_simplex": simplex,
                "xatol": opts.xatol,
                "fatol": opts.fatol_relative * max(problem.typical_cost, 1e-12),
                "maxfev": opts.max_evaluations_per_parameter * n,
                "adaptive": opts.adaptive,
            },
        )
        x = problem.x_start + problem.scale * np.asarray(result.x)
        return Solution(x=x, n_evaluations=int(result.nfev) + 1, converged=bool(result.success))


class LevenbergMarquardt:
    """Levenberg-Marquardt (the module docstring says how)."""

    def __init__(self, options: LevenbergMarquardtOptions | None = None) -> None:
        self.options = options or LevenbergMarquardtOptions()

    def solve(self, problem: Problem) -> Solution:
        if problem.jacobian is not None:
            return self._solve_normal_equations(problem, problem.jacobian)
        from scipy.optimize import least_squares

        opts = self.options
        result = least_squares(
            problem.residuals,
            problem.x_start,
            jac="2-point",
            method="lm",
            x_scale=problem.scale,
            xtol=opts.xtol,
            ftol=opts.ftol,
            max_nfev=opts.max_evaluations,
        )
        return Solution(
            x=np.asarray(result.x), n_evaluations=int(result.nfev) + 1, converged=bool(result.status > 0)
        )

    def _solve_normal_equations(self, problem: Problem, jacobian: Callable[[F64], F64]) -> Solution:
        """LM with Marquardt's scaling on the normal equations (Nocedal and Wright 10.3): the
        damping ``lambda`` falls by 3 after an accepted step and grows by 10 after a rejected
        one. Counts one evaluation per residual and per Jacobian call."""
        opts = self.options
        x = np.array(problem.x_start, dtype=np.float64)
        scale = np.asarray(problem.scale, dtype=np.float64)
        r = problem.residuals(x)
        cost = float(r @ r)
        j = jacobian(x)
        evaluations, damping, converged = 2, 1e-3, False
        while evaluations < opts.max_evaluations and not converged:
            a, g = j.T @ j, j.T @ r
            diag = np.maximum(np.diag(a), 1e-12 * max(float(np.max(np.diag(a))), 1e-300))
            accepted = False
            while evaluations < opts.max_evaluations:
                try:
                    step = np.linalg.solve(a + damping * np.diag(diag), -g)
                except np.linalg.LinAlgError:
                    step = None
                if step is None or not np.all(np.isfinite(step)):
                    damping *= 10.0
                    if damping > 1e9:
                        break  # the damped system stays singular: stop where we are
                    continue
                x_new = x + step
                r_new = problem.residuals(x_new)
                evaluations += 1
                cost_new = float(r_new @ r_new)
                if np.isfinite(cost_new) and cost_new <= cost:
                    small_step = np.linalg.norm(step / scale) <= opts.xtol * (
                        opts.xtol + np.linalg.norm(x_new / scale)
                    )
                    small_gain = cost - cost_new <= opts.ftol * cost
                    x, r, cost = x_new, r_new, cost_new
                    damping = max(damping / 3.0, 1e-9)
                    accepted, converged = True, bool(small_step or small_gain)
                    break
                damping *= 10.0
                if damping > 1e9:
                    converged = True  # no step along the gradient lowers the cost: a minimum
                    break
            if not accepted or converged or evaluations >= opts.max_evaluations:
                break
            j = jacobian(x)
            evaluations += 1
        return Solution(x=x, n_evaluations=evaluations, converged=converged)


#: Solver name (command lines, benchmark tables) -> the solver with its default options.
SOLVERS: dict[str, Callable[[], Solver]] = {
    "nelder_mead": NelderMead,
    "lm": LevenbergMarquardt,
}
