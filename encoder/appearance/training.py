"""Training the four appearance models of the paper from images with known parameters.

"Known" parameters are always the least-squares ``alpha`` of the true 3D points (the paper's
direct inversion of the geometric model, from the beads when only beads are measured), never a
generator's latent controls; descriptors and textures are sampled at the *model* shape for that
``alpha`` under the true pose, which is where the tracker samples them at the right answer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from encoder.appearance.local import (
    LocalAppearance,
    descriptors_of_training_images,
    spread_points,
    train_local_appearance,
)
from encoder.appearance.texture import TextureAppearance, texture_layout, train_texture_appearance
from proto.artifact import SpeakerModel
from proto.geometry import fit_alpha_least_squares, shape_from_alpha

F64 = NDArray[np.float64]

__all__ = [
    "APPEARANCE_KINDS",
    "bead_exclusion_candidates",
    "known_parameters",
    "train_appearance",
    "train_on_visemes",
    "train_tracking_ladder",
    "TRACKING_LADDER",
    "PRODUCT_DESCRIPTOR",
    "PRODUCT_LA_POINTS",
    "PRODUCT_SELECTION",
]

APPEARANCE_KINDS = ("la_lin", "la_cst", "tex_lin", "tex_cst")
DEFAULT_SIGMA0_PX = 3.0
DEFAULT_TEXTURE_DENSITY_PX = 4.0
# The default la_lin point count of train_tracking_ladder (the enrolment build chooses its own,
# encoder.modelling.speaker.choose_tracking_settings): more points than the paper's N = 63,
# which leave a bead-free face too little data (docs/evaluation.md).
PRODUCT_LA_POINTS = 320
# How the product's la_lin points are chosen: "spread+lips" (up to LIP_POINTS points of the lips
# added to points spread over the face, see tracking_points); "spread" alone (farthest-point
# sampling over the face, encoder.appearance.local.spread_points); "signal" is the paper's
# selection by descriptor change, which on another mesh picks mostly lip points that the linear
# model fits badly (docs/evaluation.md).
PRODUCT_SELECTION = "spread+lips"
# Slot name -> filter scale (px) of the la_lin models the stream tracker uses, fine first; the
# coarser ones serve coarse-to-fine re-initialisation (method notes 4).
TRACKING_LADDER = {"la_lin": 3.0, "la_lin_sigma6": 6.0, "la_lin_sigma12": 12.0}
# The descriptor filter of the tracking ladder: the "pyramid" filter
# (encoder/appearance/image_ops.py), one filter on a 4x-64x smaller plane instead of nine on the
# full-resolution region. Models enrolled before it carry "gaussian" and still track (slower).
PRODUCT_DESCRIPTOR = "pyramid"


def known_parameters(
    model: SpeakerModel, points_head: ArrayLike, *, marked_points: Sequence[int] | None = None
) -> F64:
    """Least-squares ``alpha`` ``(n, k)`` of true head-frame points ``(n, n_points, 3)``, from
    the ``marked_points`` only when given (e.g. beads)."""
    mask = None
    if marked_points is not None:
        mask = np.zeros(model.n_points, dtype=bool)
        mask[list(marked_points)] = True
    return fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=points_head, point_mask=mask)


def bead_exclusion_candidates(
    model: SpeakerModel, *, beads: Sequence[int], radius_cm: float = 0.8
) -> NDArray[np.intp]:
    """Points farther than ``radius_cm`` (mean shape) from every bead: the la candidates of the
    paper's teleconference setting ("points in the neighborhood of a bead have been removed")."""
    x0 = np.asarray(model.X0)
    bead_pos = x0[list(beads)]
    distance = np.linalg.norm(x0[:, None, :] - bead_pos[None, :, :], axis=2).min(axis=1)
    return np.nonzero(distance > radius_cm)[0].astype(np.intp)


def train_appearance(
    kind: str,
    *,
    model: SpeakerModel,
    images: Sequence[ArrayLike],
    poses: ArrayLike,
    alpha: ArrayLike,
    neutral_alpha: ArrayLike,
    neutral_pose: ArrayLike,
    sigma0: float = DEFAULT_SIGMA0_PX,
    n_points: int = 63,
    candidates: Sequence[int] | None = None,
    point_indices: Sequence[int] | None = None,
    density_px: float = DEFAULT_TEXTURE_DENSITY_PX,
    descriptor: str = "gaussian",
    texture_shapes: ArrayLike | None = None,
    skin_only: bool = False,
) -> LocalAppearance | TextureAppearance:
    """Train one of ``la_lin``, ``la_cst``, ``tex_lin``, ``tex_cst``.

    Parameters
    ----------
    kind
        Which model.
    model
        The speaker's geometric model.
    images, poses, alpha
        Training images (RGB), their poses ``(n, 6)`` and known parameters ``(n, k)``.
    neutral_alpha, neutral_pose
        The neutral posture ``p0`` that defines the texture referential.
    sigma0
        Local-appearance filter scale, pixels.
    n_points, candidates, point_indices
        Local-appearance point selection (see :func:`train_local_appearance`). ``la_cst`` uses
        ``la_lin``'s selection when ``point_indices`` is not given.
    density_px
        Texture sample spacing at ``p0``, pixels.
    descriptor
        Local-appearance descriptor filter
        (:data:`~encoder.appearance.image_ops.DESCRIPTOR_FILTERS`; the paper's ``"gaussian"`` by
        default, the product's tracking ladder uses ``"pyramid"``).
    texture_shapes
        ``(n, n_points, 3)`` head-frame shapes a texture is sampled on (default: the model's at
        ``alpha``). The training images' true points, where known, put each texture sample on
        the surface point it stands for, also where the model's fit of them misses (a lip
        tucked under the teeth): its colour is that point's, not a neighbour's or the mouth's.
    skin_only
        A texture of the face's own pixels only (the delegate's; :func:`train_texture_appearance`).
    """
    if kind not in APPEARANCE_KINDS:
        raise ValueError(f"unknown appearance model {kind!r}; choose from {APPEARANCE_KINDS}")
    a = np.asarray(alpha, dtype=np.float64)
    shapes = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=a)
    if kind.startswith("la"):
        descriptors = descriptors_of_training_images(
            images,
            shapes_head=shapes,
            poses=poses,
            intrinsics=model.intrinsics,
            sigma0=sigma0,
            descriptor=descriptor,
        )
        return _train_local(
            kind,
            descriptors,
            a,
            sigma0=sigma0,
            n_points=n_points,
            candidates=candidates,
            point_indices=point_indices,
            descriptor=descriptor,
        )
    on = shapes if texture_shapes is None else np.asarray(texture_shapes, dtype=np.float64)
    return _train_texture(
        kind, model, images, on, poses, a, neutral_alpha, neutral_pose, density_px, skin_only
    )


def _train_texture(
    kind: str,
    model: SpeakerModel,
    images: Sequence[ArrayLike],
    shapes: F64,
    poses: ArrayLike,
    alpha: F64,
    neutral_alpha: ArrayLike,
    neutral_pose: ArrayLike,
    density_px: float,
    skin_only: bool,
) -> TextureAppearance:
    """:func:`train_appearance` of ``tex_lin`` or ``tex_cst`` on these shapes."""
    layout = texture_layout(
        neutral_shape=shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=neutral_alpha),
        triangles=model.triangles,
        neutral_pose=neutral_pose,
        intrinsics=model.intrinsics,
        density_px=density_px,
    )
    return train_texture_appearance(
        images,
        layout=layout,
        shapes_head=shapes,
        poses=poses,
        alpha=alpha,
        intrinsics=model.intrinsics,
        linear=kind == "tex_lin",
        density_px=density_px,
        skin_only=skin_only,
    )


def _train_local(
    kind: str,
    descriptors: F64,
    alpha: F64,
    *,
    sigma0: float,
    n_points: int,
    candidates: Sequence[int] | None,
    point_indices: Sequence[int] | None,
    descriptor: str,
) -> LocalAppearance:
    """``la_lin`` or ``la_cst`` from the training images' descriptors; ``la_cst`` on the points
    ``la_lin`` would select when ``point_indices`` is not given."""
    chosen = point_indices
    if chosen is None and kind == "la_cst":
        selection = train_local_appearance(
            descriptors, alpha, sigma0=sigma0, n_points=n_points, candidates=candidates
        )
        chosen = list(selection.point_indices)
    return train_local_appearance(
        descriptors,
        alpha,
        sigma0=sigma0,
        n_points=n_points,
        linear=kind == "la_lin",
        candidates=candidates,
        point_indices=chosen,
        descriptor=descriptor,
    )


def train_on_visemes(
    kind: str,
    *,
    model: SpeakerModel,
    images: Sequence[ArrayLike],
    points: ArrayLike,
    poses: ArrayLike,
    labels: Sequence[str],
    indices: Sequence[int] | None = None,
    **options: Any,
) -> LocalAppearance | TextureAppearance:
    """Train ``kind`` on an enrolment corpus's visemes (all, or ``indices``): known parameters by
    least squares of the true points, the texture referential at the ``neutral`` viseme (the mean
    posture when there is none); a ``skin_only`` texture is sampled on the true points.
    ``options`` go to :func:`train_appearance`."""
    all_points = np.asarray(points, dtype=np.float64)
    all_poses = np.asarray(poses, dtype=np.float64)
    alpha = known_parameters(model, all_points)
    if "neutral" in labels:
        n = list(labels).index("neutral")
        neutral_alpha, neutral_pose = alpha[n], all_poses[n]
    else:
        neutral_alpha, neutral_pose = alpha.mean(axis=0), all_poses.mean(axis=0)
    idx = np.arange(len(alpha)) if indices is None else np.asarray(indices, dtype=np.intp)
    return train_appearance(
        kind,
        model=model,
        images=[images[i] for i in idx],
        poses=all_poses[idx],
        alpha=alpha[idx],
        neutral_alpha=neutral_alpha,
        neutral_pose=neutral_pose,
        texture_shapes=all_points[idx] if options.get("skin_only") else None,
        **options,
    )


#: At most this many points of the ``lips`` group join the spread points (spread over the lips
#: themselves). Measured on outside development speakers (240 spread points; mean RMS / floor,
#: aperture RMSE, ms per frame): all their ~180 lip points 1.30 / 0.094 cm / 3.10 ms (outside-106),
#: 1.69 / 0.057 / 3.04 (109), 1.39 / 0.080 / 3.09 (107); 100 of them 1.25 / 0.110 / 2.88, 1.68 /
#: 0.061 / 2.70, 1.35 / 0.094 / 2.45; 60: 1.24 / 0.125, 1.69 / 0.068, 1.33 / 0.109; no lip points
#: added (320 spread) 1.23 / 0.150 / 2.78, 1.71 / 0.096, 1.36 / 0.142 / 2.50. All of them cost
#: 1.16-1.33x the time per frame of the 320 spread points (bench-tracker), beyond the 1.2x allowed;
#: 100 keep it at 0.9-1.0x. The family's meshes have fewer lip points than that.
LIP_POINTS = 100


def tracking_points(
    model: SpeakerModel, *, n_spread: int, selection: str = PRODUCT_SELECTION
) -> NDArray[np.intp]:
    """The la_lin points of a selection: ``"spread"``, ``n_spread`` points spread over the face
    (:func:`~encoder.appearance.local.spread_points`); ``"spread+lips"``, those and up to
    :data:`LIP_POINTS` points of the model's ``lips`` group spread over the lips (the lips' points
    carry the aperture, which the face-wide spread undersamples). Sorted indices."""
    x0 = np.asarray(model.X0)
    spread = spread_points(x0, n_points=n_spread)
    if selection == "spread":
        return spread
    if selection != "spread+lips":
        raise ValueError(f"selection: 'spread' or 'spread+lips', not {selection!r}")
    lips = np.asarray(sorted(model.point_groups.get("lips", ())), dtype=np.intp)
    if len(lips) > LIP_POINTS:
        lips = lips[spread_points(x0[lips], n_points=LIP_POINTS)]
    out: NDArray[np.intp] = np.union1d(spread, lips).astype(np.intp)
    return out


def train_tracking_ladder(
    *,
    model: SpeakerModel,
    images: Sequence[ArrayLike],
    points: ArrayLike,
    poses: ArrayLike,
    labels: Sequence[str],
    n_points: int = PRODUCT_LA_POINTS,
    descriptor: str = PRODUCT_DESCRIPTOR,
    selection: str = PRODUCT_SELECTION,
    fine: LocalAppearance | None = None,
) -> dict[str, LocalAppearance]:
    """The la_lin models of :data:`TRACKING_LADDER` trained on the enrolment visemes with the
    ``descriptor`` filter, the fine model's point selection, prior factor and weighting shared by
    all scales. ``fine``: the fine model when the caller has trained it already (the enrolment
    build's ``choose_tracking_settings``, which also chooses its scale), else trained here on
    ``n_points`` chosen by ``selection`` (:func:`tracking_points`, or ``"signal"``: the paper's,
    by descriptor change)."""
    if selection not in ("spread", "spread+lips", "signal"):
        raise ValueError(f"selection: 'spread', 'spread+lips' or 'signal', not {selection!r}")
    if fine is None:
        chosen = None
        if selection != "signal":
            chosen = list(tracking_points(model, n_spread=n_points, selection=selection))
        trained = train_on_visemes(
            "la_lin",
            model=model,
            images=images,
            points=points,
            poses=poses,
            labels=labels,
            n_points=n_points,
            point_indices=chosen,
            sigma0=TRACKING_LADDER["la_lin"],
            descriptor=descriptor,
        )
        assert isinstance(trained, LocalAppearance)
        fine = trained
    ladder = {"la_lin": fine}
    for slot, sigma in TRACKING_LADDER.items():
        if slot == "la_lin":
            continue
        coarse = train_on_visemes(
            "la_lin",
            model=model,
            images=images,
            points=points,
            poses=poses,
            labels=labels,
            point_indices=list(np.asarray(fine.point_indices)),
            sigma0=sigma,
            descriptor=descriptor,
        )
        assert isinstance(coarse, LocalAppearance)
        ladder[slot] = replace(coarse, prior_factor=fine.prior_factor, weighted=fine.weighted)
    return ladder
