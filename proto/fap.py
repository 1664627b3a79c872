"""MPEG-4 face animation parameters: the 68-FAP table, FAPUs, and the linear map between the
articulatory model and the jaw, lip and head-rotation FAPs (``../shared/reference/mpeg4-fap.md``).

MPEG-4 axes are +x to the face's left, +y up, +z forward; facecodec's head frame
(:mod:`proto.camera`) has y down and z into the head, so ``x_mpeg = x``, ``y_mpeg = -y``,
``z_mpeg = -z``. That flip happens here and nowhere else.

A translational FAP is the displacement of its feature point from the neutral face along its
axis, in FAPU (a FAPU is ``FAPU0 / 1024``): ``FAP_k = s_k (p_k[a_k] - p0_k[a_k]) 1024 / U0_k``.
Because the geometric model is linear, ``FAP = M (alpha - alpha_neutral)`` with a precomputed
matrix ``M``. Lip FAPs are absolute (jaw contribution included), as real encoders write them.
Head rotation FAPs 48-50 are pitch, yaw, roll in 1e-5 rad from the Euler decomposition
``R_mpeg = Rz(roll) Ry(yaw) Rx(pitch)`` of the head rotation relative to the frontal pose (the
order is an assumption; no source fixes it).

Pure: numpy and the standard library.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto._arrays import frozen_array
from proto.camera import rotation_matrix, rotation_vector
from proto.contact import LIP_CONTACT_GAP_CM, LipContact, contact_shift

F64 = NDArray[np.float64]

__all__ = [
    "FAP_BY_NUMBER",
    "FAP_TABLE",
    "TRACKED_FAPS",
    "FapMapping",
    "FapSpec",
    "compute_fapu",
    "FAP_NOISE_FAPU",
    "FapPrior",
    "fap_mapping",
    "euler_jacobian_at_zero",
    "fap_limits",
    "head_angles_au",
    "fap_prior",
    "faps_from_parameters",
    "parameters_from_faps",
    "quantise_faps",
]

AU_RAD = 1e-5


@dataclass(frozen=True, slots=True)
class FapSpec:
    """One row of the FAP table: number, name, unit (MNS, MW, ENS, ES, IRISD, AU), whether
    unidirectional, positive direction, feature point, quantiser step ``QP`` and the default
    quantised ranges ``I max`` (absolute) and ``P max`` (differences)."""

    number: int
    name: str
    fapu: str | None
    unidirectional: bool
    direction: str | None
    feature_point: str | None
    qp: int
    i_max: int
    p_max: int


FAP_TABLE: tuple[FapSpec, ...] = (
    FapSpec(1, "viseme", None, False, None, None, 1, 0, 0),
    FapSpec(2, "expression", None, False, None, None, 1, 0, 0),
    FapSpec(3, "open_jaw", "MNS", True, "down", "2.1", 4, 1080, 360),
    FapSpec(4, "lower_t_midlip", "MNS", False, "down", "2.2", 2, 600, 180),
    FapSpec(5, "raise_b_midlip", "MNS", False, "up", "2.3", 2, 1860, 600),
    FapSpec(6, "stretch_l_cornerlip", "MW", False, "left", "2.4", 2, 600, 180),
    FapSpec(7, "stretch_r_cornerlip", "MW", False, "right", "2.5", 2, 600, 180),
    FapSpec(8, "lower_t_lip_lm", "MNS", False, "down", "2.6", 2, 600, 180),
    FapSpec(9, "lower_t_lip_rm", "MNS", False, "down", "2.7", 2, 600, 180),
    FapSpec(10, "raise_b_lip_lm", "MNS", False, "up", "2.8", 2, 1860, 600),
    FapSpec(11, "raise_b_lip_rm", "MNS", False, "up", "2.9", 2, 1860, 600),
    FapSpec(12, "raise_l_cornerlip", "MNS", False, "up", "2.4", 2, 600, 180),
    FapSpec(13, "raise_r_cornerlip", "MNS", False, "up", "2.5", 2, 600, 180),
    FapSpec(14, "thrust_jaw", "MNS", True, "forward", "2.1", 1, 600, 180),
    FapSpec(15, "shift_jaw", "MW", False, "right", "2.1", 1, 1080, 360),
    FapSpec(16, "push_b_lip", "MNS", False, "forward", "2.3", 1, 1080, 360),
    FapSpec(17, "push_t_lip", "MNS", False, "forward", "2.2", 1, 1080, 360),
    FapSpec(18, "depress_chin", "MNS", False, "up", "2.10", 1, 420, 180),
    FapSpec(19, "close_t_l_eyelid", "IRISD", False, "down", "3.1", 1, 1080, 600),
    FapSpec(20, "close_t_r_eyelid", "IRISD", False, "down", "3.2", 1, 1080, 600),
    FapSpec(21, "close_b_l_eyelid", "IRISD", False, "up", "3.3", 1, 600, 240),
    FapSpec(22, "close_b_r_eyelid", "IRISD", False, "up", "3.4", 1, 600, 240),
    FapSpec(23, "yaw_l_eyeball", "AU", False, "left", "3.5", 128, 1200, 420),
    FapSpec(24, "yaw_r_eyeball", "AU", False, "left", "3.6", 128, 1200, 420),
    FapSpec(25, "pitch_l_eyeball", "AU", False, "down", "3.5", 128, 900, 300),
    FapSpec(26, "pitch_r_eyeball", "AU", False, "down", "3.6", 128, 900, 300),
    FapSpec(27, "thrust_l_eyeball", "ES", False, "forward", "3.5", 1, 600, 180),
    FapSpec(28, "thrust_r_eyeball", "ES", False, "forward", "3.6", 1, 600, 180),
    FapSpec(29, "dilate_l_pupil", "IRISD", False, "growing", "3.5", 1, 420, 120),
    FapSpec(30, "dilate_r_pupil", "IRISD", False, "growing", "3.6", 1, 420, 120),
    FapSpec(31, "raise_l_i_eyebrow", "ENS", False, "up", "4.1", 2, 900, 360),
    FapSpec(32, "raise_r_i_eyebrow", "ENS", False, "up", "4.2", 2, 900, 360),
    FapSpec(33, "raise_l_m_eyebrow", "ENS", False, "up", "4.3", 2, 900, 360),
    FapSpec(34, "raise_r_m_eyebrow", "ENS", False, "up", "4.4", 2, 900, 360),
    FapSpec(35, "raise_l_o_eyebrow", "ENS", False, "up", "4.5", 2, 900, 360),
    FapSpec(36, "raise_r_o_eyebrow", "ENS", False, "up", "4.6", 2, 900, 360),
    FapSpec(37, "squeeze_l_eyebrow", "ES", False, "right", "4.1", 1, 900, 300),
    FapSpec(38, "squeeze_r_eyebrow", "ES", False, "left", "4.2", 1, 900, 300),
    FapSpec(39, "puff_l_cheek", "ES", False, "left", "5.1", 2, 900, 300),
    FapSpec(40, "puff_r_cheek", "ES", False, "right", "5.2", 2, 900, 300),
    FapSpec(41, "lift_l_cheek", "ENS", True, "up", "5.3", 2, 600, 180),
    FapSpec(42, "lift_r_cheek", "ENS", True, "up", "5.4", 2, 600, 180),
    FapSpec(43, "shift_tongue_tip", "MW", False, "right", "6.1", 1, 1080, 420),
    FapSpec(44, "raise_tongue_tip", "MNS", False, "up", "6.1", 1, 1080, 420),
    FapSpec(45, "thrust_tongue_tip", "MW", False, "forward", "6.1", 1, 1080, 420),
    FapSpec(46, "raise_tongue", "MNS", False, "up", "6.2", 1, 1080, 420),
    FapSpec(47, "tongue_roll", "AU", True, "concave upward", "6.3", 512, 1080, 420),
    FapSpec(48, "head_pitch", "AU", False, "down", "7.1", 170, 1860, 600),
    FapSpec(49, "head_yaw", "AU", False, "left", "7.1", 170, 1860, 600),
    FapSpec(50, "head_roll", "AU", False, "right", "7.1", 170, 1860, 600),
    FapSpec(51, "lower_t_midlip_o", "MNS", False, "down", "8.1", 2, 600, 180),
    FapSpec(52, "raise_b_midlip_o", "MNS", False, "up", "8.2", 2, 1860, 600),
    FapSpec(53, "stretch_l_cornerlip_o", "MW", False, "left", "8.3", 2, 600, 180),
    FapSpec(54, "stretch_r_cornerlip_o", "MW", False, "right", "8.4", 2, 600, 180),
    FapSpec(55, "lower_t_lip_lm_o", "MNS", False, "down", "8.5", 2, 600, 180),
    FapSpec(56, "lower_t_lip_rm_o", "MNS", False, "down", "8.6", 2, 600, 180),
    FapSpec(57, "raise_b_lip_lm_o", "MNS", False, "up", "8.7", 2, 1860, 600),
    FapSpec(58, "raise_b_lip_rm_o", "MNS", False, "up", "8.8", 2, 1860, 600),
    FapSpec(59, "raise_l_cornerlip_o", "MNS", False, "up", "8.3", 2, 600, 180),
    FapSpec(60, "raise_r_cornerlip_o", "MNS", False, "up", "8.4", 2, 600, 180),
    FapSpec(61, "stretch_l_nose", "ENS", False, "left", "9.1", 1, 540, 120),
    FapSpec(62, "stretch_r_nose", "ENS", False, "right", "9.2", 1, 540, 120),
    FapSpec(63, "raise_nose", "ENS", False, "up", "9.3", 1, 680, 180),
    FapSpec(64, "bend_nose", "ENS", False, "right", "9.3", 1, 900, 180),
    FapSpec(65, "raise_l_ear", "ENS", False, "up", "10.1", 1, 900, 240),
    FapSpec(66, "raise_r_ear", "ENS", False, "up", "10.2", 1, 900, 240),
    FapSpec(67, "pull_l_ear", "ENS", False, "left", "10.3", 1, 900, 300),
    FapSpec(68, "pull_r_ear", "ENS", False, "right", "10.4", 1, 900, 300),
)
FAP_BY_NUMBER: Mapping[int, FapSpec] = {spec.number: spec for spec in FAP_TABLE}

# Translational FAPs facecodec derives from its model: feature point, MPEG axis, sign, FAPU
# (reference section 8.2): the jaw and lip groups 3-18 and 51-60. A model only yields those whose
# feature point it has (the demo speaker has all, including the chin boss 2.10).
_DISPLACEMENT = {
    3: ("2.1", "y", -1, "MNS"),
    4: ("2.2", "y", -1, "MNS"),
    5: ("2.3", "y", +1, "MNS"),
    6: ("2.4", "x", +1, "MW"),
    7: ("2.5", "x", -1, "MW"),
    8: ("2.6", "y", -1, "MNS"),
    9: ("2.7", "y", -1, "MNS"),
    10: ("2.8", "y", +1, "MNS"),
    11: ("2.9", "y", +1, "MNS"),
    12: ("2.4", "y", +1, "MNS"),
    13: ("2.5", "y", +1, "MNS"),
    14: ("2.1", "z", +1, "MNS"),
    15: ("2.1", "x", -1, "MW"),
    16: ("2.3", "z", +1, "MNS"),
    17: ("2.2", "z", +1, "MNS"),
    18: ("2.10", "y", +1, "MNS"),
    51: ("8.1", "y", -1, "MNS"),
    52: ("8.2", "y", +1, "MNS"),
    53: ("8.3", "x", +1, "MW"),
    54: ("8.4", "x", -1, "MW"),
    55: ("8.5", "y", -1, "MNS"),
    56: ("8.6", "y", -1, "MNS"),
    57: ("8.7", "y", +1, "MNS"),
    58: ("8.8", "y", +1, "MNS"),
    59: ("8.3", "y", +1, "MNS"),
    60: ("8.4", "y", +1, "MNS"),
}
ROTATION_FAPS = (48, 49, 50)
TRACKED_FAPS: tuple[int, ...] = tuple(sorted((*_DISPLACEMENT, *ROTATION_FAPS)))
# facecodec head axis -> (index, factor) of the MPEG axis.
_AXIS = {"x": (0, 1.0), "y": (1, -1.0), "z": (2, -1.0)}
_FLIP = np.diag([1.0, -1.0, -1.0])


def compute_fapu(
    neutral_points: ArrayLike, *, feature_points: Mapping[str, int], given_cm: Mapping[str, float]
) -> dict[str, float]:
    """FAPU0 distances in cm from the neutral face (reference section 2).

    ``MNS0 = y(9.15) - y(2.2)`` and ``MW0 = x(8.3) - x(8.4)`` in MPEG axes, from the points;
    ``ES0``, ``ENS0``, ``IRISD0`` from eye points when present (3.5, 3.6, 3.1, 3.3), else from
    ``given_cm`` (the corpus manifest's ``fapu_cm``), which also overrides the computed ones.

    Raises
    ------
    ValueError
        A FAPU that can be computed neither from points nor from ``given_cm``, or is not positive.
    """
    p = np.asarray(neutral_points, dtype=np.float64)

    def mp(label: str) -> F64 | None:
        if label not in feature_points:
            return None
        out: F64 = p[feature_points[label]] * np.array([1.0, -1.0, -1.0])
        return out

    fapu: dict[str, float] = {}
    pairs = {
        "MNS0": ("9.15", "2.2", 1),
        "MW0": ("8.3", "8.4", 0),
        "ENS0": ("3.5", "9.15", 1),
        "ES0": ("3.5", "3.6", 0),
        "IRISD0": ("3.1", "3.3", 1),
    }
    for name, (a, b, axis) in pairs.items():
        pa, pb = mp(a), mp(b)
        if pa is not None and pb is not None:
            fapu[name] = float(pa[axis] - pb[axis])
    for name, value in given_cm.items():
        fapu[name] = float(value)
    missing = [
        f"{name} (feature points {pairs[name][0]} and {pairs[name][1]}, or fapu_cm.{name})"
        for name in pairs
        if name not in fapu
    ]
    if missing:
        raise ValueError(
            "FAPU " + ", ".join(missing) + " cannot be computed: the model has neither those feature "
            "points nor a fapu_cm value; give them in the corpus manifest's fapu_cm (cm) and enrol again"
        )
    for name in pairs:
        if not fapu[name] > 0:
            raise ValueError(f"FAPU {name} must be positive, got {fapu[name]:.4g} cm")
    return fapu


#: The noise a FAP value is assumed to carry in the fit, FAP units: more than the rounding of a
#: file's integers (0.29) and the wire's QP 2 steps (0.58), so that the prior decides only the
#: directions the FAPs present leave open (``docs/fap.md``).
FAP_NOISE_FAPU = 2.0
#: How far past the training range (as a fraction of its span) a fitted parameter may go.
RANGE_MARGIN = 0.05
# The prior's variance never falls below this (units of alpha squared): a parameter the training
# postures never moved is still allowed to move a little.
_MIN_PRIOR_VARIANCE = 1e-4


@dataclass(frozen=True, slots=True)
class FapPrior:
    """The training distribution of ``alpha`` the fit of FAPs to parameters leans on.

    Attributes
    ----------
    precision
        ``(n_params, n_params)``: the inverse of the training postures' second moment about the
        neutral face (units of ``1 / alpha^2``).
    low, high
        ``(n_params,)``: the training range widened by :data:`RANGE_MARGIN` of its span on each
        side; fitted parameters stay inside.
    fap_low, fap_high
        ``(n_faps,)``, per row of the mapping: the range of each FAP over the training postures
        (and the neutral face, at least ``FAP_NOISE_FAPU`` either side), in FAP units. A FAP at
        or beyond it says only "this far or farther" to the fit (the model shows no more).
    """

    precision: F64
    low: F64
    high: F64
    fap_low: F64
    fap_high: F64

    def __post_init__(self) -> None:
        k = np.asarray(self.low).size
        n = np.asarray(self.fap_low).size
        shapes = {"precision": (k, k), "low": (k,), "high": (k,), "fap_low": (n,), "fap_high": (n,)}
        for name, shape in shapes.items():
            value = frozen_array(getattr(self, name), dtype=np.float64, shape=shape, name=name)
            object.__setattr__(self, name, value)
        if np.any(self.low > self.high) or np.any(self.fap_low > self.fap_high):
            raise ValueError("prior: low must not exceed high")


def _widened(low: F64, high: F64, floor: float) -> tuple[F64, F64]:
    margin = RANGE_MARGIN * np.maximum(high - low, floor)
    return low - margin, high + margin


def fap_prior(*, alpha_training: ArrayLike, neutral_alpha: ArrayLike, matrix: ArrayLike) -> FapPrior:
    """The :class:`FapPrior` of a model's training postures ``(n_samples, n_params)``, for the
    FAP rows ``matrix`` ``(n_faps, n_params)`` of its mapping."""
    a = np.atleast_2d(np.asarray(alpha_training, dtype=np.float64))
    a_n = np.asarray(neutral_alpha, dtype=np.float64)
    if a.shape[1] != a_n.size or a.shape[0] == 0:
        raise ValueError(f"alpha_training must be (n_samples, {a_n.size}), got {a.shape}")
    d = a - a_n
    second_moment = d.T @ d / d.shape[0]
    values, vectors = np.linalg.eigh(second_moment)
    values = np.maximum(values, _MIN_PRIOR_VARIANCE)
    precision = (vectors / values) @ vectors.T
    low, high = _widened(
        np.minimum(a.min(axis=0), a_n), np.maximum(a.max(axis=0), a_n), np.sqrt(_MIN_PRIOR_VARIANCE)
    )
    faps = d @ np.asarray(matrix, dtype=np.float64).T
    # Not widened: the parameters' margin leaves the fit room to reach a FAP's training extremes.
    fap_low = np.minimum(faps.min(axis=0), -FAP_NOISE_FAPU)
    fap_high = np.maximum(faps.max(axis=0), FAP_NOISE_FAPU)
    return FapPrior(
        precision=(precision + precision.T) / 2, low=low, high=high, fap_low=fap_low, fap_high=fap_high
    )


@dataclass(frozen=True, slots=True)
class FapContact:
    """The lip-contact rule (:mod:`proto.contact`) as the FAP encoder applies it.

    Attributes
    ----------
    gap0
        ``(n_pairs,)`` the pairs' gaps of ``X0`` (cm).
    gap_modes
        ``(n_pairs, n_params)`` cm per unit parameter: ``g(alpha) = gap0 + gap_modes @ alpha``.
    gain
        ``(n_faps, n_pairs)`` FAP units per cm that a pair's points move towards each other (the
        FAPs of a feature point that is one of the pair's points, along ``y``; 0 elsewhere).
    neutral_shift
        ``(n_pairs,)`` that movement at the neutral face, where FAPs are 0.
    """

    gap0: F64
    gap_modes: F64
    gain: F64
    neutral_shift: F64

    def __post_init__(self) -> None:
        n = np.asarray(self.gap0).size
        for name, shape in (
            ("gap0", (n,)),
            ("gap_modes", (n, None)),
            ("gain", (None, n)),
            ("neutral_shift", (n,)),
        ):
            value = frozen_array(getattr(self, name), dtype=np.float64, shape=shape, name=name)
            object.__setattr__(self, name, value)

    def shift(self, alpha: ArrayLike) -> F64:
        """``(n_pairs,)`` how far (cm) each pair's points move towards each other at ``alpha``."""
        return contact_shift(self.gap0 + self.gap_modes @ np.asarray(alpha, dtype=np.float64))


@dataclass(frozen=True, slots=True)
class FapMapping:
    """The precomputed linear map of one speaker model.

    Attributes
    ----------
    numbers
        ``(n,)`` translational FAP numbers (ascending).
    matrix
        ``(n, n_params)``: FAP units per unit of each articulatory parameter.
    neutral_alpha
        ``(n_params,)`` the neutral face's parameters (FAPs are 0 there).
    fapu_cm
        The FAPU0 distances used (cm).
    prior
        The training distribution the reverse fit leans on; ``None``: an unregularised fit
        (least squares, no range), for mappings built without training postures.
    contact
        The lip-contact rule's part of the FAPs (``proto/SPEC.md`` 2.2); ``None``: none (a
        model without contact pairs, or a mapping built without them).
    """

    numbers: tuple[int, ...]
    matrix: F64
    neutral_alpha: F64
    fapu_cm: Mapping[str, float]
    prior: FapPrior | None = None
    contact: FapContact | None = None

    def __post_init__(self) -> None:
        k = np.asarray(self.neutral_alpha).size
        object.__setattr__(
            self,
            "matrix",
            frozen_array(self.matrix, dtype=np.float64, shape=(len(self.numbers), k), name="matrix"),
        )
        object.__setattr__(
            self,
            "neutral_alpha",
            frozen_array(self.neutral_alpha, dtype=np.float64, shape=(k,), name="neutral_alpha"),
        )
        if self.prior is not None and (
            self.prior.low.size != k or self.prior.fap_low.size != len(self.numbers)
        ):
            raise ValueError("the prior does not fit the mapping's parameters and FAPs")


def fap_mapping(
    *,
    X0: ArrayLike,
    M_X: ArrayLike,
    feature_points: Mapping[str, int],
    neutral_alpha: ArrayLike,
    given_fapu_cm: Mapping[str, float],
    numbers: Sequence[int] | None = None,
    alpha_training: ArrayLike | None = None,
    contact: LipContact | None = None,
) -> FapMapping:
    """Build ``M[k, j] = s_k * axisflip * M_X[f_k, a_k, j] * 1024 / U0_k`` (reference 8.4) for the
    translational FAPs whose feature points the model has; with ``alpha_training`` (the model's
    training postures) also the prior of the reverse fit; with ``contact`` (the model's
    :func:`~proto.contact.lip_contact_pairs`) the FAPs follow the lip-contact rule: a FAP of a
    paired feature point adds that point's contact movement (``proto/SPEC.md`` 2.2)."""
    x0 = np.asarray(X0, dtype=np.float64)
    modes = np.asarray(M_X, dtype=np.float64)
    a_n = np.asarray(neutral_alpha, dtype=np.float64)
    neutral = x0 + modes @ a_n
    fapu = compute_fapu(neutral, feature_points=feature_points, given_cm=given_fapu_cm)
    wanted = sorted(_DISPLACEMENT) if numbers is None else sorted(n for n in numbers if n in _DISPLACEMENT)
    rows, used, gains = [], [], []
    n_pairs = 0 if contact is None else contact.n_pairs
    for number in wanted:
        fp, axis, sign, unit = _DISPLACEMENT[number]
        if fp not in feature_points:
            continue
        index, factor = _AXIS[axis]
        scale = sign * factor * 1024.0 / fapu[f"{unit}0"]
        rows.append(scale * modes[feature_points[fp], index, :])
        used.append(number)
        gain = np.zeros(n_pairs)
        if contact is not None and axis == "y":
            # An upper point moves down (+y) by the shift, a lower point up by it.
            gain[np.asarray(contact.upper) == feature_points[fp]] += scale
            gain[np.asarray(contact.lower) == feature_points[fp]] -= scale
        gains.append(gain)
    matrix = np.array(rows) if rows else np.zeros((0, modes.shape[2]))
    prior = None
    if alpha_training is not None:
        prior = fap_prior(alpha_training=alpha_training, neutral_alpha=a_n, matrix=matrix)
    fap_contact = None
    if contact is not None and n_pairs and np.any(gains):
        upper, lower = np.asarray(contact.upper), np.asarray(contact.lower)
        gap0, gap_modes = x0[lower, 1] - x0[upper, 1], modes[lower, 1, :] - modes[upper, 1, :]
        fap_contact = FapContact(
            gap0=gap0,
            gap_modes=gap_modes,
            gain=np.array(gains),
            neutral_shift=contact_shift(gap0 + gap_modes @ a_n),
        )
    return FapMapping(
        numbers=tuple(used), matrix=matrix, neutral_alpha=a_n, fapu_cm=fapu, prior=prior, contact=fap_contact
    )


def _euler_from_rotation(rotation: ArrayLike) -> F64:
    r = _FLIP @ rotation_matrix(rotation) @ _FLIP
    pitch = np.arctan2(r[2, 1], r[2, 2])
    yaw = -np.arcsin(np.clip(r[2, 0], -1.0, 1.0))
    roll = np.arctan2(r[1, 0], r[0, 0])
    return np.array([pitch, yaw, roll])


def _rotation_from_euler(pitch: float, yaw: float, roll: float) -> F64:
    cx, sx, cy, sy, cz, sz = (
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
        np.cos(roll),
        np.sin(roll),
    )
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rotation_vector(_FLIP @ (rz @ ry @ rx) @ _FLIP)


def euler_jacobian_at_zero() -> F64:
    """``(3, 3)``: d(pitch, yaw, roll) / d(rotation vector) at the frontal pose (the small-angle
    map of FAPs 48-50, rad per rad)."""
    eps = 1e-6
    columns = [
        (_euler_from_rotation(eps * e) - _euler_from_rotation(-eps * e)) / (2 * eps) for e in np.eye(3)
    ]
    out: F64 = np.round(np.array(columns).T, 6)
    return out


def head_angles_au(rotation: ArrayLike) -> tuple[float, float, float]:
    """FAPs 48-50 (pitch, yaw, roll, 1e-5 rad) of a head rotation vector."""
    pitch, yaw, roll = _euler_from_rotation(rotation) / AU_RAD
    return float(pitch), float(yaw), float(roll)


def faps_from_parameters(mapping: FapMapping, *, alpha: ArrayLike, rotation: ArrayLike) -> dict[int, float]:
    """FAP values (FAP units, unclamped floats) for ``alpha`` and the head rotation vector; with
    the lip-contact rule when the mapping carries it (``proto/SPEC.md`` 2.2)."""
    values = mapping.matrix @ (np.asarray(alpha, dtype=np.float64) - mapping.neutral_alpha)
    if mapping.contact is not None:
        values = values + mapping.contact.gain @ (
            mapping.contact.shift(alpha) - mapping.contact.neutral_shift
        )
    out = {n: float(v) for n, v in zip(mapping.numbers, values, strict=True)}
    for number, angle in zip(ROTATION_FAPS, head_angles_au(rotation), strict=True):
        out[number] = angle
    return out


def fap_limits(number: int) -> tuple[int, int]:
    """The range of FAP ``number`` the standard represents, in FAP units: ``[0 or -I max * QP,
    I max * QP]`` (0 for the unidirectional FAPs 3, 14, 41, 42 and 47)."""
    spec = FAP_BY_NUMBER[number]
    limit = spec.i_max * spec.qp
    return (0 if spec.unidirectional else -limit), limit


def quantise_faps(faps: Mapping[int, float], *, in_steps: bool = False) -> dict[int, int]:
    """The one FAP quantiser: integer FAP values as files and the FAP stream carry them (FAP
    units, rounded, clamped to :func:`fap_limits`), or with ``in_steps`` as the wire carries
    them (``round(FAP / QP)`` clamped to ``[0 or -I max, I max]``)."""
    out = {}
    for number, value in faps.items():
        low, high = fap_limits(number)
        if in_steps:
            qp = FAP_BY_NUMBER[number].qp
            out[number] = int(np.clip(round(float(value) / qp), low // qp, high // qp))
        else:
            out[number] = int(np.clip(round(float(value)), low, high))
    return out


def parameters_from_faps(mapping: FapMapping, faps: Mapping[int, float]) -> tuple[F64, F64]:
    """The reverse path: ``alpha`` and the head rotation vector from whichever FAPs are present.

    ``alpha`` is the regularised fit (``docs/fap.md``)

        minimise  sum_k ((M_k (alpha - alpha_n) - FAP_k) / sigma)^2
                  + (alpha - alpha_n)^T P (alpha - alpha_n)
        subject to  low <= alpha <= high

    over the translational FAPs present, with ``sigma`` = :data:`FAP_NOISE_FAPU` and the prior
    ``P``, ``low``, ``high`` of ``mapping.prior``: where the FAPs determine a parameter the data
    term outweighs the prior by orders of magnitude; where they leave it open the prior holds it
    at the neutral face, the way the training postures co-vary. A unidirectional FAP (3, 14) at 0
    means "at or beyond the standard's neutral face" (encoders clamp it there), so it is an
    inequality ``M_k (alpha - alpha_n) <= 0``, imposed only when the fit would break it; so is a
    FAP at either end of its range ``I max * QP`` (:func:`fap_limits`). Without a
    prior the fit is plain least squares (the minimum-norm solution).

    The rotation comes from FAPs 48-50 (a missing angle is 0: the frontal pose); without any
    jaw or lip FAP ``alpha`` is the neutral face.

    Parameters
    ----------
    mapping
        The model's FAP map (:func:`model_fap_mapping`).
    faps
        FAP number -> value in FAP units; numbers the mapping does not know are ignored.

    Returns
    -------
    alpha
        ``(n_params,)``.
    rotation
        ``(3,)`` rotation vector, rad.
    """
    angles = [float(faps.get(n, 0.0)) * AU_RAD for n in ROTATION_FAPS]
    rotation = _rotation_from_euler(*angles)
    rows = [i for i, n in enumerate(mapping.numbers) if n in faps]
    a_n = np.asarray(mapping.neutral_alpha)
    if not rows:
        return a_n.copy(), rotation
    matrix = np.asarray(mapping.matrix)[rows]
    values = np.array([float(faps[mapping.numbers[i]]) for i in rows])
    # -1: at or below the lowest value the standard represents, +1: at or above the highest.
    # A value past a limit is taken at the limit.
    side = np.zeros(len(rows))
    for j, i in enumerate(rows):
        low, high = fap_limits(mapping.numbers[i])
        if mapping.prior is not None:
            low, high = max(low, mapping.prior.fap_low[i]), min(high, mapping.prior.fap_high[i])
        side[j] = -1.0 if values[j] <= low else (1.0 if values[j] >= high else 0.0)
        values[j] = min(max(values[j], low), high)

    def solve(fit_matrix: F64, fit_values: F64) -> F64:
        imposed = side == 0
        for _ in range(len(rows) + 1):
            delta = _solve_fit(mapping, fit_matrix[imposed], fit_values[imposed])
            broken = ~imposed & (side * (fit_matrix @ delta - fit_values) < -0.5)
            if not broken.any():
                break
            imposed |= broken
        return delta

    contact = mapping.contact
    if contact is None:
        return a_n + solve(matrix, values), rotation
    # The lip-contact rule is affine in alpha within each pair's regime (closed, opening, open):
    # fit within the regimes of the last solution until they no longer change (a few rounds).
    gain = np.asarray(contact.gain)[rows]
    gap_n = contact.gap0 + contact.gap_modes @ a_n
    delta = solve(matrix, values)
    regime: F64 | None = None
    for _ in range(6):
        g = gap_n + contact.gap_modes @ delta
        now = np.where(g <= LIP_CONTACT_GAP_CM, 0.0, np.where(g < 2 * LIP_CONTACT_GAP_CM, 1.0, 2.0))
        if regime is not None and np.array_equal(now, regime):
            break
        regime = now
        # shift = c + s * g in the regime (proto.contact: (g - g') / 2).
        c = np.where(regime == 1.0, LIP_CONTACT_GAP_CM, 0.0)
        slope = np.where(regime == 0.0, 0.5, np.where(regime == 1.0, -0.5, 0.0))
        fit_matrix = matrix + gain @ (slope[:, None] * contact.gap_modes)
        offset = gain @ (c + slope * gap_n - contact.neutral_shift)
        delta = solve(fit_matrix, values - offset)
    alpha: F64 = a_n + delta
    return alpha, rotation


def _solve_fit(mapping: FapMapping, matrix: F64, values: F64) -> F64:
    """``alpha - alpha_n`` of the fit in :func:`parameters_from_faps` for the imposed rows."""
    k = mapping.neutral_alpha.size
    prior = mapping.prior
    if prior is None:
        if not values.size:
            return np.zeros(k)
        delta, *_ = np.linalg.lstsq(matrix, values, rcond=None)
        out: F64 = np.asarray(delta, dtype=np.float64)
        return out
    from scipy.optimize import lsq_linear

    root = np.linalg.cholesky(prior.precision).T
    a = np.vstack([matrix / FAP_NOISE_FAPU, root])
    b = np.concatenate([values / FAP_NOISE_FAPU, np.zeros(k)])
    a_n = np.asarray(mapping.neutral_alpha)
    low, high = prior.low - a_n, prior.high - a_n
    result = lsq_linear(a, b, bounds=(low, high), method="bvls")
    fitted: F64 = np.asarray(np.clip(np.asarray(result.x, dtype=np.float64), low, high), dtype=np.float64)
    return fitted
