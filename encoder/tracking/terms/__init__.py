"""Data terms of the tracker: one module per kind of appearance model.

A data term turns one frame into the residuals ``D^a(p) - D^s(p)`` of the paper's ``eps`` (section
4) as a function of ``p = [alpha, t, r]``, and, when it knows it, their Jacobian. The tracker
(:class:`encoder.tracking.tracker.Tracker`) only sums squares, adds the priors and runs a solver:
it does not know what a descriptor is. A new appearance model is one new module here that defines
its term and registers it for its appearance class with :func:`register`.

Contract of a term (:class:`DataTerm`): ``typical_cost``, the mean squared residual at the
training answers (the confidence's reference), and ``frame(image, start)``, the
:class:`Objective` of one frame, prepared once (filtering, smoothing) around the start.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from proto.artifact import SpeakerModel

F64 = NDArray[np.float64]

__all__ = ["DataTerm", "Objective", "data_term_for", "frozen", "register"]


def frozen(x: F64) -> F64:
    """``x`` made read-only (a term's precomputed model arrays)."""
    x.setflags(write=False)
    return x


@dataclass
class Objective:
    """Per-frame data term: closes over the prepared image (one frame only). ``jacobian`` gives
    ``d residuals / d [alpha, t, r]`` when it is known analytically (else finite differences)."""

    residuals: Callable[[F64, F64, F64], F64]
    jacobian: Callable[[F64, F64, F64], F64] | None = None


class DataTerm(Protocol):
    typical_cost: float

    def frame(self, image: NDArray[np.generic], start: Any) -> Objective: ...


_REGISTRY: dict[type, Callable[..., DataTerm]] = {}


def register(appearance_type: type) -> Callable[[Callable[..., DataTerm]], Callable[..., DataTerm]]:
    """Class decorator: the term for appearance models of ``appearance_type``."""

    def add(factory: Callable[..., DataTerm]) -> Callable[..., DataTerm]:
        _REGISTRY[appearance_type] = factory
        return factory

    return add


def data_term_for(model: SpeakerModel, appearance: Any, **options: Any) -> DataTerm:
    """The registered term of ``appearance`` (``options``: the term's own, e.g. ``weighted``,
    ``region_margin_px``)."""
    from encoder.tracking.terms import local, texture  # noqa: F401  (register the built-in terms)

    factory = _REGISTRY.get(type(appearance))
    if factory is None:
        known = ", ".join(sorted(t.__name__ for t in _REGISTRY))
        raise TypeError(f"no tracker data term for {type(appearance).__name__} (registered: {known})")
    return factory(model, appearance, **options)
