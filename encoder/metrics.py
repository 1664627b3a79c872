"""Accuracy measures of the paper (section 5), pure numpy.

``rms_3d_error``
    The paper's measure: RMS over all model points of the 3D distance between estimated and
    true positions, in cm, in the camera frame (so pose errors count). The mouth interior is not
    a model point.
``lip_measures``
    Lip width (outer corners, MPEG-4 points 8.3-8.4) and lip aperture (the signed head-frame
    vertical gap between the inner mid points 2.2-2.3), cm.
``articulatory_measures``
    What a face's FAPs move, in cm in MPEG-4 axes (``docs/fap.md``): jaw opening and advance,
    lip width and aperture, upper and lower lip protrusion, lip-corner height.
``projected_triangle_areas``
    Signed image areas of a mesh's triangles: a sign change against a reference face is a fold.
``oracle_floor``
    The error of the best parameters the linear model allows: the least-squares ``alpha`` of the
    true 3D points, posed with the true pose. No tracker can beat it.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from proto.artifact import SpeakerModel
from proto.camera import Intrinsics, camera_from_head, project_points
from proto.geometry import fit_alpha_least_squares, posed_shape
from proto.parameters import FaceParameters

FloatArray = NDArray[np.float64]

__all__ = [
    "ARTICULATORY_MEASURES",
    "articulatory_measures",
    "lip_aperture",
    "lip_measures",
    "projected_triangle_areas",
    "oracle_floor",
    "rms_3d_error",
    "parameters_error",
    "tracking_error",
]


def rms_3d_error(estimated: ArrayLike, truth: ArrayLike) -> FloatArray:
    """RMS 3D error ``sqrt(mean_i |X_i - X*_i|^2)`` in cm.

    Parameters
    ----------
    estimated, truth
        ``(..., n_points, 3)`` points in the same frame, cm.

    Returns
    -------
    ``(...)`` array (a 0-d array for a single frame).
    """
    diff = np.asarray(estimated, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    rms: FloatArray = np.sqrt((diff**2).sum(axis=-1).mean(axis=-1))
    return rms


def lip_measures(points: ArrayLike, *, feature_points: Mapping[str, int]) -> tuple[float, float]:
    """Lip width and lip aperture of one head-frame shape ``(n_points, 3)``, cm.

    Width is the 3D distance between the outer corners 8.3 and 8.4. Aperture is the signed
    vertical gap in the head frame from the inner upper-lip middle 2.2 down to the inner
    lower-lip middle 2.3 (``y`` points down): 0 while the lips touch, negative where a shape puts
    the lower lip above the upper one (a linear model can). This is the hold-out generator's
    definition (``lip_aperture`` of its ``metrics.py``), so both sources are scored alike.
    """
    p = np.asarray(points, dtype=np.float64)
    width = float(np.linalg.norm(p[feature_points["8.3"]] - p[feature_points["8.4"]]))
    return width, float(lip_aperture(p, feature_points=feature_points))


def lip_aperture(points: ArrayLike, *, feature_points: Mapping[str, int]) -> FloatArray:
    """The signed lip aperture of :func:`lip_measures` (``y`` of 2.3 minus ``y`` of 2.2, head
    frame, cm) of head-frame shapes ``(..., n_points, 3)``; ``(...)`` array."""
    p = np.asarray(points, dtype=np.float64)
    gap: FloatArray = p[..., feature_points["2.3"], 1] - p[..., feature_points["2.2"], 1]
    return gap


#: The measures of :func:`articulatory_measures`, in its order.
ARTICULATORY_MEASURES = (
    "jaw_opening",
    "jaw_advance",
    "lip_width",
    "lip_aperture",
    "upper_lip_protrusion",
    "lower_lip_protrusion",
    "corner_height",
)


def articulatory_measures(points: ArrayLike, *, feature_points: Mapping[str, int]) -> dict[str, float]:
    """The measures FAPs move, of one head-frame shape ``(n_points, 3)``, cm.

    In MPEG-4 axes (``x`` to the face's left, ``y`` up, ``z`` forward): ``jaw_opening`` is
    ``-y(2.1)`` (the chin down), ``jaw_advance`` ``z(2.1)``, ``lip_width`` ``x(8.3) - x(8.4)``,
    ``lip_aperture`` ``y(2.2) - y(2.3)`` (signed: negative when the lips press past each other),
    ``upper_lip_protrusion`` ``z(8.1)``, ``lower_lip_protrusion`` ``z(8.2)``, ``corner_height``
    the mean ``y`` of 8.3 and 8.4. Absolute positions: compare two shapes by difference.
    """
    p = np.asarray(points, dtype=np.float64) * np.array([1.0, -1.0, -1.0])

    def at(label: str) -> FloatArray:
        row: FloatArray = p[feature_points[label]]
        return row

    return {
        "jaw_opening": float(-at("2.1")[1]),
        "jaw_advance": float(at("2.1")[2]),
        "lip_width": float(at("8.3")[0] - at("8.4")[0]),
        "lip_aperture": float(at("2.2")[1] - at("2.3")[1]),
        "upper_lip_protrusion": float(at("8.1")[2]),
        "lower_lip_protrusion": float(at("8.2")[2]),
        "corner_height": float((at("8.3")[1] + at("8.4")[1]) / 2),
    }


def projected_triangle_areas(
    points_head: ArrayLike,
    *,
    triangles: ArrayLike,
    intrinsics: Intrinsics,
    translation: ArrayLike,
    rotation: ArrayLike,
) -> FloatArray:
    """Signed areas in px^2 ``(n_triangles,)`` of the mesh ``triangles`` ``(n_triangles, 3)`` of
    the head-frame shape ``(n_points, 3)`` (cm) posed with ``[t, r]`` and projected: triangles
    whose sign differs between two faces at the same pose are folded over in one of them."""
    p = project_points(camera_from_head(points_head, translation=translation, rotation=rotation), intrinsics)
    tri = np.asarray(triangles)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    areas: FloatArray = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    return areas / 2


def oracle_floor(
    *, X0: ArrayLike, M_X: ArrayLike, points_head: ArrayLike, poses: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Per-frame oracle floor of the linear model.

    Parameters
    ----------
    X0, M_X
        The geometric model.
    points_head
        ``(n_frames, n_points, 3)`` true head-frame points, cm.
    poses
        ``(n_frames, 6)`` true poses ``[t, r]``.

    Returns
    -------
    rms
        ``(n_frames,)`` RMS 3D error (cm, camera frame) of the best parameters.
    alpha
        ``(n_frames, n_params)`` those parameters (least squares).
    """
    truth = np.asarray(points_head, dtype=np.float64)
    pose = np.asarray(poses, dtype=np.float64)
    alpha = fit_alpha_least_squares(X0=X0, M_X=M_X, shape=truth)
    rms = np.empty(len(truth))
    for f in range(len(truth)):
        estimate = posed_shape(X0=X0, M_X=M_X, alpha=alpha[f], translation=pose[f, :3], rotation=pose[f, 3:])
        true_cam = camera_from_head(truth[f], translation=pose[f, :3], rotation=pose[f, 3:])
        rms[f] = rms_3d_error(estimate, true_cam)
    return rms, alpha


def tracking_error(
    *,
    X0: ArrayLike,
    M_X: ArrayLike,
    alpha: ArrayLike,
    translation: ArrayLike,
    rotation: ArrayLike,
    points_head: ArrayLike,
    pose: ArrayLike,
) -> float:
    """RMS 3D error (cm, camera frame) of estimated ``p = [alpha, t, r]`` against the true
    head-frame points ``(n_points, 3)`` seen with the true ``pose`` ``(6,)``."""
    true_pose = np.asarray(pose, dtype=np.float64)
    estimate = posed_shape(X0=X0, M_X=M_X, alpha=alpha, translation=translation, rotation=rotation)
    truth = camera_from_head(points_head, translation=true_pose[:3], rotation=true_pose[3:])
    return float(rms_3d_error(estimate, truth))


def parameters_error(
    model: SpeakerModel, parameters: FaceParameters, *, points_head: ArrayLike, pose: ArrayLike
) -> float:
    """:func:`tracking_error` of a model's ``parameters`` against the true head-frame points
    ``(n_points, 3)`` seen with the true ``pose`` ``(6,)`` (cm, camera frame)."""
    return tracking_error(
        X0=model.X0,
        M_X=model.M_X,
        alpha=parameters.alpha,
        translation=parameters.translation,
        rotation=parameters.rotation,
        points_head=points_head,
        pose=pose,
    )
