"""What every data term shares: the per-frame :class:`Objective`, the :class:`DataTerm` contract
and the registry from appearance class to term (:mod:`encoder.tracking.terms`)."""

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
    ``region_margin_px``). The built-in terms register when :mod:`encoder.tracking.terms` is
    imported."""
    factory = _REGISTRY.get(type(appearance))
    if factory is None:
        known = ", ".join(sorted(t.__name__ for t in _REGISTRY))
        raise TypeError(f"no tracker data term for {type(appearance).__name__} (registered: {known})")
    return factory(model, appearance, **options)
