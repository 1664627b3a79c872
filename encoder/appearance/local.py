"""Local appearance (``la``) models (paper section 3.2, eq. 4-5).

Each selected 3D point ``i`` has a descriptor ``d_i`` (8 Gaussian-derivative responses in the
paper's Y Cb Cr space, at scale ``sigma0``, sampled at the point's projection under the full
camera model) modelled linearly by the articulatory parameters,
``d_i = d0_i + M_D_i @ alpha`` (``la_lin``), or constant, ``M_D = 0`` (``la_cst``).

Training data are descriptors sampled in images whose parameters are known: the least-squares
``alpha`` of the true 3D points ("direct inversion of the geometric model"), sampled at the
projection of the *model* points ``X0 + M_X alpha`` under the true pose, i.e. where the tracker
will sample them at the right answer.

Point selection (paper: "for each articulatory parameter, a few points are automatically selected
according to the variance of the data reconstructed by the corresponding column of M_D^i"):
for parameter ``j`` the score of point ``i`` is ``||M_D_i[:, j]||^2 Var(alpha_j)``, the variance of
its descriptor explained by that column; parameters take turns picking their best remaining
point until ``n_points`` are chosen (union, no duplicates). Candidates within an exclusion radius
of a bead (rest head frame, cm) can be removed, as in the paper's teleconference setting.

Pure: numpy and OpenCV array functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.appearance.image_ops import (
    DESCRIPTOR_FILTERS,
    GaussianDerivativeFilter,
    PyramidFilter,
    Region,
    bilinear_sample,
    pyramid_descriptors,
    rgb_to_paper_ycbcr,
)
from proto._arrays import frozen_array
from proto.artifact import AppearanceModel
from proto.camera import Intrinsics, camera_from_head, project_points

F64 = NDArray[np.float64]

__all__ = [
    "DEFAULT_PRIOR_FACTOR",
    "spread_points",
    "LocalAppearance",
    "sample_descriptors",
    "select_points",
    "train_local_appearance",
]

N_DESCRIPTOR = 8
#: The articulatory prior's weight relative to the data term's typical cost when the enrolment
#: recorded none (the paper leaves it open; method notes). The enrolment chooses it per speaker
#: (encoder.modelling.speaker.choose_tracking_settings).
DEFAULT_PRIOR_FACTOR = 0.1


@dataclass(frozen=True, slots=True)
class LocalAppearance:
    """A trained local-appearance model.

    Attributes
    ----------
    kind
        ``"la_lin"`` or ``"la_cst"``.
    sigma0
        Filter scale, pixels.
    point_indices
        ``(n,)`` indices of the selected model points.
    d0
        ``(n, 8)`` mean descriptors (intercepts).
    M_D
        ``(n, 8, n_params)`` linear dependence on ``alpha`` (zeros for ``la_cst``).
    residual_std
        ``(n, 8)`` standard deviation of the training residuals.
    training_cost
        Mean squared training residual (the paper's data term at the training answers).
    descriptor
        The descriptor filter the model was trained with, one of
        :data:`~encoder.appearance.image_ops.DESCRIPTOR_FILTERS` (``"gaussian"``, the paper's,
        for models stored before the filter was recorded).
    prior_factor
        The weight of the articulatory prior ``A(alpha)`` to track with, relative to the data
        term's typical cost (the paper leaves it open; 0.1, :data:`DEFAULT_PRIOR_FACTOR`, unless
        the enrolment chose another for this speaker).
    weighted
        Whether to track with residuals divided by ``residual_std`` (the enrolment's choice for
        this speaker); ``None`` when not recorded (older models, the paper's models):
        the caller decides.
    """

    kind: str
    sigma0: float
    point_indices: NDArray[np.intp]
    d0: F64
    M_D: F64
    residual_std: F64
    training_cost: float
    descriptor: str = "gaussian"
    prior_factor: float = DEFAULT_PRIOR_FACTOR
    weighted: bool | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.prior_factor) and self.prior_factor >= 0):
            raise ValueError(
                f"local appearance prior_factor must be finite and >= 0, got {self.prior_factor}"
            )
        if self.kind not in ("la_lin", "la_cst"):
            raise ValueError(f"local appearance kind must be la_lin or la_cst, got {self.kind!r}")
        if self.descriptor not in DESCRIPTOR_FILTERS:
            raise ValueError(
                f"local appearance descriptor must be one of {DESCRIPTOR_FILTERS}, got {self.descriptor!r}"
            )
        n = len(np.asarray(self.point_indices))
        k = np.asarray(self.M_D).shape[-1]
        object.__setattr__(
            self,
            "point_indices",
            frozen_array(self.point_indices, dtype=np.intp, shape=(n,), name="point_indices"),
        )
        object.__setattr__(self, "d0", frozen_array(self.d0, dtype=np.float64, shape=(n, 8), name="d0"))
        object.__setattr__(self, "M_D", frozen_array(self.M_D, dtype=np.float64, shape=(n, 8, k), name="M_D"))
        object.__setattr__(
            self,
            "residual_std",
            frozen_array(self.residual_std, dtype=np.float64, shape=(n, 8), name="residual_std"),
        )

    @property
    def n_points(self) -> int:
        return len(self.point_indices)

    def synthesize(self, alpha: ArrayLike) -> F64:
        """Synthesised descriptors ``D^s = d0 + M_D alpha``, ``(n, 8)``."""
        out: F64 = self.d0 + self.M_D @ np.asarray(alpha, dtype=np.float64)
        return out

    def to_slot(self) -> AppearanceModel:
        """The artifact slot form (:class:`proto.artifact.AppearanceModel`)."""
        return AppearanceModel(
            kind=self.kind,
            params={
                "sigma0": self.sigma0,
                "training_cost": self.training_cost,
                "descriptor": self.descriptor,
                "prior_factor": self.prior_factor,
                **({} if self.weighted is None else {"weighted": self.weighted}),
            },
            arrays={
                "point_indices": np.asarray(self.point_indices, dtype=np.int64),
                "d0": self.d0,
                "M_D": self.M_D,
                "residual_std": self.residual_std,
            },
        )

    @classmethod
    def from_slot(cls, slot: AppearanceModel) -> LocalAppearance:
        """Rebuild from an artifact slot."""
        return cls(
            kind=slot.kind,
            sigma0=float(slot.params["sigma0"]),
            point_indices=np.asarray(slot.arrays["point_indices"], dtype=np.intp),
            d0=slot.arrays["d0"],
            M_D=slot.arrays["M_D"],
            residual_std=slot.arrays["residual_std"],
            training_cost=float(slot.params["training_cost"]),
            descriptor=str(slot.params.get("descriptor", "gaussian")),
            prior_factor=float(slot.params.get("prior_factor", DEFAULT_PRIOR_FACTOR)),
            weighted=None if "weighted" not in slot.params else bool(slot.params["weighted"]),
        )


def sample_descriptors(
    image_rgb: ArrayLike,
    *,
    points_camera: ArrayLike,
    intrinsics: Intrinsics,
    sigma0: float,
    descriptor: str = "gaussian",
    margin: float = 4.0,
) -> F64:
    """Descriptors ``(n, 8)`` of camera-frame points ``(n, 3)`` in one RGB image, with the
    ``descriptor`` filter (:data:`~encoder.appearance.image_ops.DESCRIPTOR_FILTERS`).

    Filters only the region the points project into (plus the kernel and ``margin`` pixels).
    """
    uv = project_points(points_camera, intrinsics)
    region = Region.around(
        uv, margin=margin + 1.0, image_width=intrinsics.width, image_height=intrinsics.height
    )
    if descriptor == "pyramid":
        smoothed = PyramidFilter(sigma0).smooth(image_rgb, region)
        return pyramid_descriptors(smoothed, uv[:, 0], uv[:, 1])
    if descriptor != "gaussian":
        raise ValueError(f"descriptor must be one of {DESCRIPTOR_FILTERS}, got {descriptor!r}")
    bank = GaussianDerivativeFilter(sigma0)
    stack = bank.filter(rgb_to_paper_ycbcr(image_rgb), region)
    samples = bilinear_sample(stack, uv[:, 0] - region.x0, uv[:, 1] - region.y0)
    return GaussianDerivativeFilter.descriptors(samples)


def _fit_linear(descriptors: F64, alpha: F64) -> tuple[F64, F64, F64]:
    """Least squares ``d = d0 + M alpha`` per point and component over samples.

    ``descriptors`` ``(n_samples, n_points, 8)``, ``alpha`` ``(n_samples, k)``.
    """
    n_samples, n_points, n_d = descriptors.shape
    design = np.hstack([np.ones((n_samples, 1)), alpha])
    coef, *_ = np.linalg.lstsq(design, descriptors.reshape(n_samples, -1), rcond=None)
    d0: F64 = np.asarray(coef[0].reshape(n_points, n_d), dtype=np.float64)
    m_d: F64 = np.ascontiguousarray(coef[1:].reshape(alpha.shape[1], n_points, n_d).transpose(1, 2, 0))
    residual: F64 = descriptors - (d0[None] + np.einsum("pdk,sk->spd", m_d, alpha))
    return d0, m_d, residual


def select_points(
    M_D: ArrayLike,
    alpha_variance: ArrayLike,
    *,
    n_points: int,
    candidates: Sequence[int] | None = None,
) -> NDArray[np.intp]:
    """Automatic point selection (paper section 3.2), see the module docstring.

    Parameters
    ----------
    M_D
        ``(n_all, 8, k)`` linear descriptor models of all candidate points.
    alpha_variance
        ``(k,)`` training variance of each parameter.
    n_points
        How many points to select.
    candidates
        Allowed point indices (default all).

    Returns
    -------
    ``(n_points,)`` sorted indices.
    """
    m = np.asarray(M_D, dtype=np.float64)
    var = np.asarray(alpha_variance, dtype=np.float64)
    allowed = (
        np.arange(m.shape[0]) if candidates is None else np.asarray(sorted(set(candidates)), dtype=np.intp)
    )
    if n_points > len(allowed):
        raise ValueError(f"cannot select {n_points} points from {len(allowed)} candidates")
    score = (m[allowed] ** 2).sum(axis=1) * var[None, :]  # (n_allowed, k)
    order = np.argsort(-score, axis=0)
    chosen: list[int] = []
    taken = np.zeros(len(allowed), dtype=bool)
    cursor = np.zeros(m.shape[2], dtype=np.intp)
    while len(chosen) < n_points:
        for j in range(m.shape[2]):
            while taken[order[cursor[j], j]]:
                cursor[j] += 1
            pick = order[cursor[j], j]
            taken[pick] = True
            chosen.append(int(allowed[pick]))
            if len(chosen) == n_points:
                break
    return np.sort(np.array(chosen, dtype=np.intp))


def spread_points(neutral_shape: ArrayLike, *, n_points: int) -> NDArray[np.intp]:
    """``n_points`` model points spread evenly over the face: farthest-point sampling of the
    ``(n_all, 3)`` neutral shape (head frame, cm) from the point nearest the mouth centre.

    Coverage, not appearance change: the selection of :func:`select_points` (the paper's) takes
    the points whose descriptors move most with the parameters, which on a mesh dense at the lips
    are nearly all lip points (153 of 250 on an 844-vertex outside mesh), whose linear appearance
    fits badly and which say little about the head pose. Spread points fit both meshes of the
    benchmarks alike (``make bench-speakers``).

    Returns
    -------
    ``(min(n_points, n_all),)`` sorted indices.
    """
    x = np.asarray(neutral_shape, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"neutral shape must be (n_points, 3), got {x.shape}")
    n = min(int(n_points), len(x))
    chosen = [int(np.argmin(np.linalg.norm(x, axis=1)))]
    distance = np.linalg.norm(x - x[chosen[0]], axis=1)
    while len(chosen) < n:
        nxt = int(np.argmax(distance))
        chosen.append(nxt)
        distance = np.minimum(distance, np.linalg.norm(x - x[nxt], axis=1))
    return np.sort(np.array(chosen, dtype=np.intp))


def train_local_appearance(
    descriptors: ArrayLike,
    alpha: ArrayLike,
    *,
    sigma0: float,
    n_points: int = 63,
    linear: bool = True,
    candidates: Sequence[int] | None = None,
    point_indices: Sequence[int] | None = None,
    descriptor: str = "gaussian",
) -> LocalAppearance:
    """Train ``la_lin`` (``linear=True``) or ``la_cst`` from descriptors of all model points.

    Parameters
    ----------
    descriptors
        ``(n_samples, n_all_points, 8)`` descriptors of every model point in each training image.
    alpha
        ``(n_samples, k)`` known parameters of the training images.
    sigma0
        The scale the descriptors were computed at (stored with the model).
    n_points
        Points to select (paper: 63, or 51 in the teleconference setting).
    linear
        ``la_lin`` when true, else ``la_cst``.
    candidates
        Points allowed in the selection (e.g. those away from beads).
    point_indices
        Use exactly these points instead of selecting (e.g. ``la_cst`` on ``la_lin``'s points).
    descriptor
        The filter the descriptors were computed with (stored with the model).
    """
    d = np.asarray(descriptors, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)
    if d.ndim != 3 or d.shape[2] != N_DESCRIPTOR or a.shape != (d.shape[0], a.shape[1]):
        raise ValueError(f"descriptors (n, points, 8) and alpha (n, k) disagree: {d.shape}, {a.shape}")
    if d.shape[0] <= a.shape[1] + 1:
        raise ValueError(f"need more than {a.shape[1] + 1} training images, got {d.shape[0]}")
    d0_all, m_all, _ = _fit_linear(d, a)
    if point_indices is None:
        chosen = select_points(m_all, a.var(axis=0), n_points=n_points, candidates=candidates)
    else:
        chosen = np.asarray(point_indices, dtype=np.intp)
    if linear:
        d0, m_d = d0_all[chosen], m_all[chosen]
    else:
        d0, m_d = d[:, chosen].mean(axis=0), np.zeros_like(m_all[chosen])
    residual = d[:, chosen] - (d0[None] + np.einsum("pdk,sk->spd", m_d, a))
    return LocalAppearance(
        kind="la_lin" if linear else "la_cst",
        sigma0=float(sigma0),
        point_indices=chosen,
        d0=d0,
        M_D=m_d,
        residual_std=residual.std(axis=0),
        training_cost=float((residual**2).mean()),
        descriptor=descriptor,
    )


def descriptors_of_training_images(
    images: Sequence[ArrayLike],
    *,
    shapes_head: ArrayLike,
    poses: ArrayLike,
    intrinsics: Intrinsics,
    sigma0: float,
    descriptor: str = "gaussian",
) -> F64:
    """Descriptors ``(n_images, n_points, 8)`` of all model points, from model shapes
    ``(n_images, n_points, 3)`` (head frame) posed with ``poses`` ``(n_images, 6)``, with the
    ``descriptor`` filter."""
    shapes = np.asarray(shapes_head, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    out = np.empty((len(images), shapes.shape[1], N_DESCRIPTOR))
    for f, image in enumerate(images):
        cam = camera_from_head(shapes[f], translation=pose[f, :3], rotation=pose[f, 3:])
        out[f] = sample_descriptors(
            image, points_camera=cam, intrinsics=intrinsics, sigma0=sigma0, descriptor=descriptor
        )
    return out
