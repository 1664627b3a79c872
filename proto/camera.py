"""Camera model and the geometric conventions of facecodec, written down once.

Units
    Lengths in centimetres, angles in radians, image coordinates in pixels.

Head frame
    Rigidly attached to the skull (the paper's bite-plane referential). Origin at the centre of
    the mouth slit in the neutral posture; ``x`` towards the speaker's left (the image right in a
    frontal view), ``y`` down (towards the chin), ``z`` into the head (away from a frontal camera).
    The axes are those of a camera that looks at the face from the front, so a frontal head pose
    has rotation ``r = 0`` and the rotation vector stays far from its singularity at ``pi``.

Camera frame
    OpenCV's: ``x`` right, ``y`` down, ``z`` along the optical axis into the scene.

Pose
    ``p = [alpha (6), t (3, cm), r (3, rotation vector)]``: the articulatory parameters, then the
    camera-from-head transform ``X_cam = R(r) @ X_head + t``, with ``R(r)`` the Rodrigues
    exponential of the rotation vector ``r`` (axis times angle, right-handed).

Pixels
    ``(u, v)`` with ``u`` to the right and ``v`` down, origin at the *centre* of the top-left
    pixel: pixel ``[row, col]`` covers ``u in [col - 0.5, col + 0.5]``,
    ``v in [row - 0.5, row + 0.5]``.

Intrinsics
    Pinhole ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` with optional radial-tangential
    distortion in OpenCV's model ``(k1, k2, p1, p2, k3)``. :func:`project_points` honours the
    distortion; rendering assumes it has been removed from the images (undistorted input).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "Intrinsics",
    "camera_from_head",
    "left_jacobian",
    "skew_rows",
    "project_points",
    "rotation_matrix",
    "rotation_vector",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """A calibrated pinhole camera (see the module docstring for conventions).

    Attributes
    ----------
    width, height
        Image size in pixels.
    fx, fy
        Focal lengths in pixels.
    cx, cy
        Principal point in pixels (origin at the centre of the top-left pixel).
    distortion
        OpenCV ``(k1, k2, p1, p2, k3)``; all zero for an ideal pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics: image size must be positive, got {self.width}x{self.height}")
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(np.isfinite(v) for v in values):
            raise ValueError("intrinsics: fx, fy, cx, cy and distortion must be finite")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics: focal lengths must be positive, got {self.fx}, {self.fy}")
        if len(self.distortion) != 5:
            raise ValueError("intrinsics: distortion must have 5 coefficients (k1, k2, p1, p2, k3)")

    @property
    def matrix(self) -> FloatArray:
        """The 3x3 matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return any(c != 0.0 for c in self.distortion)

    def scaled(self, factor: int) -> Intrinsics:
        """The same camera sampled ``factor`` times more densely (for supersampling).

        With the pixel-centre convention a pixel centre ``u`` maps to ``factor * u + (factor-1)/2``,
        so averaging each ``factor x factor`` block of the dense image gives back this camera.
        """
        if factor < 1:
            raise ValueError(f"scale factor must be >= 1, got {factor}")
        offset = (factor - 1) / 2.0
        return Intrinsics(
            width=self.width * factor,
            height=self.height * factor,
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=self.cx * factor + offset,
            cy=self.cy * factor + offset,
            distortion=self.distortion,
        )

    def downscaled(self, factor: int) -> Intrinsics:
        """The same camera sampled ``factor`` times more coarsely (a delegate rendered for a
        small tile): the inverse of :meth:`scaled`, pixel centre ``u`` maps to
        ``(u + 0.5) / factor - 0.5``; the sides are divided and rounded down."""
        if factor < 1:
            raise ValueError(f"scale factor must be >= 1, got {factor}")
        if factor == 1:
            return self
        return Intrinsics(
            width=max(self.width // factor, 1),
            height=max(self.height // factor, 1),
            fx=self.fx / factor,
            fy=self.fy / factor,
            cx=(self.cx + 0.5) / factor - 0.5,
            cy=(self.cy + 0.5) / factor - 0.5,
            distortion=self.distortion,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready mapping (the ``camera`` object of manifests)."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "distortion": list(self.distortion),
        }

    @classmethod
    def from_dict(cls, data: Any, *, where: str = "camera") -> Intrinsics:
        """Parse the ``camera`` object of a manifest, with errors naming ``where``."""
        if not isinstance(data, dict):
            raise ValueError(f"{where}: expected an object with width, height, fx, fy, cx, cy")
        unknown = set(data) - {"width", "height", "fx", "fy", "cx", "cy", "distortion"}
        if unknown:
            raise ValueError(f"{where}: unknown fields {sorted(unknown)}")
        try:
            width, height = data["width"], data["height"]
            if not (isinstance(width, int) and isinstance(height, int)):
                raise ValueError(f"{where}: width and height must be integers")
            numbers = [data[k] for k in ("fx", "fy", "cx", "cy")]
            coefficients = data.get("distortion", [0.0] * 5)
            if not isinstance(coefficients, list | tuple):
                raise ValueError(f"{where}: distortion must be a list of 5 numbers")
            if not all(
                isinstance(c, int | float) and not isinstance(c, bool) for c in [*numbers, *coefficients]
            ):
                raise ValueError(f"{where}: fx, fy, cx, cy and the distortion must be numbers, not strings")
            fx, fy, cx, cy = (float(c) for c in numbers)
            distortion = tuple(float(c) for c in coefficients)
        except KeyError as exc:
            raise ValueError(f"{where}: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            if str(exc).startswith(where):
                raise
            raise ValueError(f"{where}: fields must be numbers ({exc})") from None
        if len(distortion) != 5:
            raise ValueError(f"{where}: distortion must have 5 coefficients (k1, k2, p1, p2, k3)")
        try:
            return cls(width, height, fx, fy, cx, cy, distortion=distortion)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None


def _skew(v: FloatArray) -> FloatArray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotation_matrix(rotation_vector: ArrayLike) -> FloatArray:
    """Rodrigues exponential map: rotation vector ``(3,)`` (radians) to a 3x3 rotation matrix.

    Accurate near zero (second-order series below 1e-8 rad).
    """
    r = np.asarray(rotation_vector, dtype=np.float64).reshape(3)
    theta = float(np.sqrt(r @ r))
    k = _skew(r)
    if theta < 1e-8:
        return np.eye(3) + k + 0.5 * (k @ k)
    a = np.sin(theta) / theta
    b = (1.0 - np.cos(theta)) / (theta * theta)
    matrix: FloatArray = np.eye(3) + a * k + b * (k @ k)
    return matrix


def rotation_vector(matrix: ArrayLike) -> FloatArray:
    """Logarithm map: 3x3 rotation matrix to a rotation vector ``(3,)``, angle in ``[0, pi]``."""
    m = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    cos_theta = np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if theta < 1e-6:
        small: FloatArray = 0.5 * w
        return small
    if np.pi - theta < 1e-2:
        # Near pi the antisymmetric part vanishes: read the axis from the symmetric part, which is
        # exactly cos(theta) I + (1 - cos(theta)) a a^T for a rotation about the unit axis a.
        outer = ((m + m.T) / 2.0 - cos_theta * np.eye(3)) / (1.0 - cos_theta)
        axis = outer[int(np.argmax(np.diag(outer)))]
        axis = axis / np.linalg.norm(axis)
        if w @ axis < 0:
            axis = -axis
        result: FloatArray = theta * axis
        return result
    vector: FloatArray = theta / (2.0 * np.sin(theta)) * w
    return vector


def camera_from_head(points_head: ArrayLike, *, translation: ArrayLike, rotation: ArrayLike) -> FloatArray:
    """Apply the pose: ``X_cam = R(rotation) @ X_head + translation``.

    Parameters
    ----------
    points_head
        ``(n, 3)`` points in the head frame, cm.
    translation
        ``(3,)`` cm.
    rotation
        ``(3,)`` rotation vector, radians.

    Returns
    -------
    ``(n, 3)`` points in the camera frame, cm.
    """
    points = np.asarray(points_head, dtype=np.float64)
    return points @ rotation_matrix(rotation).T + np.asarray(translation, dtype=np.float64)


def project_points(points_camera: ArrayLike, intrinsics: Intrinsics) -> FloatArray:
    """Project camera-frame points to pixels, honouring the distortion model.

    Parameters
    ----------
    points_camera
        ``(n, 3)`` points in the camera frame (cm), ``Z > 0``.
    intrinsics
        The camera.

    Returns
    -------
    ``(n, 2)`` pixel coordinates ``(u, v)`` (origin at the centre of the top-left pixel).
    Points at or behind the camera centre give non-finite coordinates.
    """
    points = np.asarray(points_camera, dtype=np.float64)
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(z > 0, points[:, 0] / z, np.nan)
        y = np.where(z > 0, points[:, 1] / z, np.nan)
    if intrinsics.has_distortion:
        k1, k2, p1, p2, k3 = intrinsics.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    return np.stack([intrinsics.fx * x + intrinsics.cx, intrinsics.fy * y + intrinsics.cy], axis=1)


def skew_rows(v: FloatArray) -> FloatArray:
    """``(n, 3, 3)`` cross-product matrices of ``(n, 3)`` vectors."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def left_jacobian(r: ArrayLike) -> FloatArray:
    """The left Jacobian ``J_l`` of SO(3) at rotation vector ``r``:
    ``d/dr (exp([r]x) y) = -[exp([r]x) y]x J_l(r)``."""
    v = np.asarray(r, dtype=np.float64)
    theta = float(np.sqrt(v @ v))
    k = skew_rows(v[None])[0]
    if theta < 1e-6:
        series: FloatArray = np.eye(3) + 0.5 * k + (k @ k) / 6.0
        return series
    a = (1.0 - np.cos(theta)) / theta**2
    b = (theta - np.sin(theta)) / theta**3
    out: FloatArray = np.eye(3) + a * k + b * (k @ k)
    return out
