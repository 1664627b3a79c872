"""Lip contact: the one nonlinear rule on top of the linear shape model (``proto/SPEC.md`` 2.2).

Six linear parameters cannot close every speaker's lips: the oracle's parameters of a true
closure leave the mouth slit up to a millimetre apart, and a tracker's a little more. Lips in
real contact do not interpenetrate or hover; so every renderer, the FAP encoder and the lip
figures apply this rule to the linear shape ``X = X0 + M_X alpha`` (paper eq. 2):

**Pairs.** The model's mouth-slit points are the group ``lip_inner``; its upper edge is
``lip_inner`` and ``lip_upper`` but not ``lip_lower`` (the corners, in both lips, are not paired),
its lower edge likewise with the two lips swapped. Each upper-edge point, in ascending index
order, is paired with the lower-edge point nearest to it in ``x`` of the mean shape ``X0`` (the
lowest index on a tie). A model without both edges has no pairs and the rule does nothing.

**Gap and contact.** The gap of a pair is ``g = y_lower - y_upper`` in the head frame (``y`` down,
:mod:`proto.camera`): positive when the slit is open. With ``tau`` = :data:`LIP_CONTACT_GAP_CM`
the contact gap is

    g' = 0              if g <= tau
    g' = 2 (g - tau)    if tau < g < 2 tau
    g' = g              otherwise

(continuous: a slit opens from contact without a jump), and the two points of the pair move
towards each other along ``y`` by ``(g - g') / 2`` each. Nothing else moves. So lips that the
linear model leaves within ``tau`` of each other touch, and lips it lets cross (``g < 0``) meet
at their midline instead.

``tau`` was set on the development speakers (the family's ``dev-1001``, ``dev-1002``, the outside
generator's seeds 106-109, the product tracker over their 250-frame sequences): 0.10 cm takes the
fraction of true closures tracked under 0.1 cm of aperture from 72 % to 87-90 % on the family,
and from 47-75 % to 63-88 % on the outside speakers, with at most 3.4 % of frames whose true
aperture is 0.2 cm or more shown under 0.1 cm; 0.12 cm closes more and opens wrongly more
(4.0 %), 0.08 cm closes too few (76-83 %). The 3D error of the shape changes by under 1e-4 cm.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array

__all__ = [
    "LIP_CONTACT_GAP_CM",
    "LipContact",
    "contact_gap",
    "contact_shift",
    "lip_contact",
    "lip_contact_pairs",
]

#: The rule's ``tau`` (cm): lips the linear model leaves closer than this touch.
LIP_CONTACT_GAP_CM = 0.10

F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class LipContact:
    """The contact pairs of a model.

    Attributes
    ----------
    upper, lower
        ``(n_pairs,)`` point indices: ``upper[k]`` touches ``lower[k]``.
    """

    upper: NDArray[np.intp]
    lower: NDArray[np.intp]

    def __post_init__(self) -> None:
        upper = frozen_array(self.upper, dtype=np.intp, shape=(None,), name="upper")
        lower = frozen_array(self.lower, dtype=np.intp, shape=(upper.size,), name="lower")
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "lower", lower)

    @property
    def n_pairs(self) -> int:
        return int(self.upper.size)


def lip_contact_pairs(*, X0: ArrayLike, point_groups: Mapping[str, Sequence[int]]) -> LipContact:
    """The contact pairs of a model from its groups and mean shape (rule "Pairs" above).

    Parameters
    ----------
    X0
        ``(n_points, 3)`` mean shape, cm, head frame.
    point_groups
        The model's groups; ``lip_inner``, ``lip_upper`` and ``lip_lower`` are read.
    """
    x0 = np.asarray(X0, dtype=np.float64)
    inner = set(int(i) for i in point_groups.get("lip_inner", ()))
    upper_lip = set(int(i) for i in point_groups.get("lip_upper", ()))
    lower_lip = set(int(i) for i in point_groups.get("lip_lower", ()))
    upper = np.array(sorted((inner & upper_lip) - lower_lip), dtype=np.intp)
    lower_edge = np.array(sorted((inner & lower_lip) - upper_lip), dtype=np.intp)
    if upper.size == 0 or lower_edge.size == 0:
        return LipContact(upper=np.zeros(0, np.intp), lower=np.zeros(0, np.intp))
    # argmin takes the first of equal distances: the lowest index on a tie.
    distance = np.abs(x0[upper, 0][:, None] - x0[lower_edge, 0][None, :])
    return LipContact(upper=upper, lower=lower_edge[np.argmin(distance, axis=1)])


def contact_gap(gap: ArrayLike, *, tau: float = LIP_CONTACT_GAP_CM) -> F64:
    """``g'`` of the rule for gaps ``g`` (cm, any shape)."""
    g = np.asarray(gap, dtype=np.float64)
    out: F64 = np.where(g <= tau, 0.0, np.where(g < 2.0 * tau, 2.0 * (g - tau), g))
    return out


def contact_shift(gap: ArrayLike, *, tau: float = LIP_CONTACT_GAP_CM) -> F64:
    """How far (cm) each point of a pair with gap ``g`` moves towards the other: ``(g - g') / 2``."""
    g = np.asarray(gap, dtype=np.float64)
    out: F64 = (g - contact_gap(g, tau=tau)) / 2.0
    return out


def lip_contact(shape: ArrayLike, contact: LipContact, *, tau: float = LIP_CONTACT_GAP_CM) -> F64:
    """The shape with the lips of ``contact`` touching where the rule says so.

    Parameters
    ----------
    shape
        ``(n_points, 3)`` or ``(n_frames, n_points, 3)`` head-frame points, cm (not changed).
    contact
        The model's pairs (:func:`lip_contact_pairs`).

    Returns
    -------
    A new array of the same shape.
    """
    out: F64 = np.array(shape, dtype=np.float64, copy=True)
    if contact.n_pairs == 0:
        return out
    half = contact_shift(out[..., contact.lower, 1] - out[..., contact.upper, 1], tau=tau)
    out[..., contact.upper, 1] += half
    out[..., contact.lower, 1] -= half
    return out
