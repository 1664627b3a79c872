"""Anatomy and nonlinear articulation of the synthetic demo face.

The face is a surface ``z = h(x, y)`` over a rest (parametric) plane, in the head frame of
:mod:`proto.camera` (cm; ``x`` to the speaker's left, ``y`` down, ``z`` into the head), with the
origin at the centre of the closed mouth slit. Every surface point is named by its rest
coordinates ``(x, y)`` and a ``side``: inside the mouth slit (``y = 0``, ``|x| < a_in``) the
upper lip (``side = -1``) and the lower lip (``side = +1``) are separate points that coincide
at rest, so the mouth really opens. Teeth and a dark mouth cavity sit behind the lips.

Articulation is driven by six latent controls, one per default model parameter, and is
deliberately *not* linear in them:

``jaw1``
    Jaw opening: a rotation about the condyle axis (up to ``0.18`` rad) blended by smooth
    skinning weights, plus the forward glide of the condyle.
``lips1``
    Rounding (> 0) / spreading (< 0): width and protrusion change quadratically.
``lips2``
    Upper-lip raising, saturating (``tanh``).
``lips3``
    Lower-lip raising / lowering independent of the jaw; raising also tucks the lip back
    (quadratic).
``jaw2``
    Jaw advance (forward / back), carried by the jaw skinning weights.
``lar1``
    Larynx height: a bump in the throat skin that slides up and down.

After all movements the lips are kept from interpenetrating: where the lower inner lip would
cross the upper one, both are compressed back onto the contact line with a smooth (C1) hinge.
A small random smooth deformation (``deformation_cm``) stands for everything else.

The same articulation function moves the model points, the dense rendering surface, the teeth
and the cavity, so the 3D ground truth and the images agree exactly, while the renderer sees a
surface four times denser than the model (no inverse crime).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

CONTROL_NAMES = ("jaw1", "lips1", "lips2", "lips3", "jaw2", "lar1")

# Rest-plane domain covered by the face surface and its texture, cm.
X_RANGE = (-7.0, 7.0)
Y_RANGE = (-5.5, 10.0)


@dataclass(frozen=True, slots=True)
class FaceAnatomy:
    """Speaker-specific proportions of the demo face, cm (drawn from a seed)."""

    mouth_half_width: float = 2.5
    upper_lip_height: float = 0.8
    lower_lip_height: float = 1.0
    nose_protrusion: float = 2.0
    nose_tip_y: float = -2.6
    chin_y: float = 4.8
    face_half_width: float = 6.5
    neck_half_width: float = 4.3
    larynx_y: float = 7.8
    skin_rgb: tuple[float, float, float] = (196.0, 148.0, 124.0)
    lip_rgb: tuple[float, float, float] = (170.0, 92.0, 96.0)

    @property
    def inner_half_width(self) -> float:
        """Half width of the mouth slit (inner lip corners), cm."""
        return self.mouth_half_width - 0.3

    @classmethod
    def from_seed(cls, seed: int) -> FaceAnatomy:
        """A plausible individual face; ``seed = 0`` gives the reference proportions."""
        if seed == 0:
            return cls()
        rng = np.random.default_rng([seed, 7])
        tone = rng.uniform(-1.0, 1.0)
        skin = (
            196.0 - 40.0 * max(tone, 0),
            148.0 - 38.0 * max(tone, 0),
            124.0 - 30.0 * max(tone, 0),
        )
        return cls(
            mouth_half_width=float(rng.uniform(2.3, 2.7)),
            upper_lip_height=float(rng.uniform(0.7, 0.9)),
            lower_lip_height=float(rng.uniform(0.9, 1.1)),
            nose_protrusion=float(rng.uniform(1.8, 2.3)),
            nose_tip_y=float(rng.uniform(-2.8, -2.4)),
            chin_y=float(rng.uniform(4.5, 5.1)),
            face_half_width=float(rng.uniform(6.2, 6.8)),
            neck_half_width=float(rng.uniform(4.0, 4.6)),
            larynx_y=float(rng.uniform(7.4, 8.2)),
            skin_rgb=skin,
            lip_rgb=(skin[0] - 26.0, skin[1] - 56.0, skin[2] - 28.0),
        )

    @classmethod
    def for_family(cls, seed: int) -> FaceAnatomy:
        """A member of the seeded speaker family: face width, height and mouth width within
        about 10 % of the reference face, a skin tone drawn across the published range of facial
        CIELAB values (ITA -50 to 60 degrees, every class of ``skin-appearance.md``; ``L*``
        25-68, ``a*`` 12-22, ``b*`` 10-22), lips redder in hue than the skin and darker unless the
        skin is dark."""
        rng = np.random.default_rng([seed, 2026, 7])
        ref = cls()

        def around(value: float, fraction: float = 0.1) -> float:
            return float(value * rng.uniform(1.0 - fraction, 1.0 + fraction))

        # The individual typology angle ITA = atan((L* - 50) / b*) uniform over -50..60 degrees
        # (every COLIPA class), b* 10-22, L* within the facial range 25-68; a* nearly flat.
        slope = float(np.tan(np.radians(rng.uniform(-50.0, 60.0))))
        if abs(slope) < 1e-3:
            L, b = 50.0, float(rng.uniform(10.0, 22.0))
        else:
            lo, hi = sorted((50.0 + 10.0 * slope, 50.0 + 22.0 * slope))
            L = float(rng.uniform(max(lo, 25.0), max(min(hi, 68.0), max(lo, 25.0))))
            b = float(np.clip((L - 50.0) / slope, 8.0, 24.0))
        a = float(rng.uniform(12.0, 22.0))
        dark = L < 40.0
        lip_lab = (
            L + (rng.uniform(-2.0, 3.0) if dark else -rng.uniform(4.0, 10.0)),
            a + rng.uniform(8.0, 16.0),
            b - rng.uniform(3.0, 8.0),
        )
        height = rng.uniform(0.9, 1.1)
        return cls(
            mouth_half_width=around(ref.mouth_half_width),
            upper_lip_height=around(ref.upper_lip_height, 0.15),
            lower_lip_height=around(ref.lower_lip_height, 0.15),
            nose_protrusion=around(ref.nose_protrusion),
            nose_tip_y=float(ref.nose_tip_y * height),
            chin_y=float(ref.chin_y * height),
            face_half_width=around(ref.face_half_width),
            neck_half_width=around(ref.neck_half_width),
            larynx_y=float(ref.larynx_y * rng.uniform(0.95, 1.05)),
            skin_rgb=lab_to_rgb((L, a, b)),
            lip_rgb=lab_to_rgb(lip_lab),
        )


def lab_to_rgb(lab: tuple[float, float, float]) -> tuple[float, float, float]:
    """sRGB ``[0, 255]`` (D65) of a CIELAB colour."""
    import cv2

    pixel = np.array([[lab]], dtype=np.float32)
    rgb = cv2.cvtColor(pixel, cv2.COLOR_Lab2RGB)[0, 0]
    r, g, b = (float(np.clip(255.0 * c, 0.0, 255.0)) for c in rgb)
    return r, g, b


def rgb_to_lab(rgb: ArrayLike) -> FloatArray:
    """CIELAB (D65) of sRGB values ``(..., 3)`` in ``[0, 255]``."""
    import cv2

    pixels = np.asarray(rgb, dtype=np.float32).reshape(-1, 1, 3) / 255.0
    lab = cv2.cvtColor(pixels, cv2.COLOR_RGB2Lab).reshape(np.shape(rgb))
    return lab.astype(np.float64)


@dataclass(frozen=True, slots=True)
class SkinLook:
    """Procedural skin and lip structure of a family speaker (the "photographic" look), at
    several scales; the texture atlas has about 74 texels per cm, the camera about 28 px per cm.

    Attributes
    ----------
    pore_density_per_cm2, pore_contrast
        Dark pores (0.1-0.3 mm) on cheeks, nose and chin, and how much they darken.
    wrinkle_contrast
        Fine lines: horizontal on chin and neck, vertical above the upper lip.
    fold_depth
        Darkening of the nasolabial folds (nose wing to beyond the mouth corner).
    mottling
        Amplitude of the melanin and haemoglobin fields (optical density), cm-scale unevenness.
    stubble_density_per_cm2
        Beard hairs on the upper lip, chin, jaw and neck (0: clean-shaven).
    lip_furrow_contrast
        Vertical lip-print furrows on the vermilion.
    """

    pore_density_per_cm2: float
    pore_contrast: float
    wrinkle_contrast: float
    fold_depth: float
    mottling: float
    stubble_density_per_cm2: float
    lip_furrow_contrast: float

    @classmethod
    def from_seed(cls, seed: int) -> SkinLook:
        rng = np.random.default_rng([seed, 2026, 11])
        return cls(
            pore_density_per_cm2=float(rng.uniform(40.0, 150.0)),
            pore_contrast=float(rng.uniform(0.06, 0.16)),
            wrinkle_contrast=float(rng.uniform(0.03, 0.09)),
            fold_depth=float(rng.uniform(0.08, 0.25)),
            mottling=float(rng.uniform(0.04, 0.10)),
            stubble_density_per_cm2=float(rng.uniform(20.0, 80.0)) if rng.random() < 0.35 else 0.0,
            lip_furrow_contrast=float(rng.uniform(0.05, 0.12)),
        )


def _smoothstep(t: FloatArray) -> FloatArray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def jaw_line_y(anatomy: FaceAnatomy, x: FloatArray) -> FloatArray:
    """Rest ``y`` of the lower jaw border at lateral position ``x`` (the chin at ``x = 0``)."""
    u = np.clip(np.abs(x) / anatomy.face_half_width, 0.0, 1.0)
    return anatomy.chin_y - (anatomy.chin_y - 2.0) * u * u


def inside_outline(anatomy: FaceAnatomy, x: FloatArray, y: FloatArray) -> NDArray[np.bool_]:
    """Whether rest points belong to the face-and-neck region covered by the surface."""
    face = (np.abs(x) <= anatomy.face_half_width) & (y <= jaw_line_y(anatomy, x) + 0.8)
    neck = (np.abs(x) <= anatomy.neck_half_width) & (y <= Y_RANGE[1])
    return (face | neck) & (y >= Y_RANGE[0]) & (y <= Y_RANGE[1])


def lip_outer_heights(anatomy: FaceAnatomy, x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Heights (cm, positive) of the upper and lower vermilion above / below the slit at ``x``."""
    a = anatomy.mouth_half_width
    u = np.clip(1.0 - (x / a) ** 2, 0.0, 1.0)
    bow = 1.0 + 0.18 * np.exp(-(((np.abs(x) - 0.45) / 0.28) ** 2)) - 0.12 * np.exp(-((x / 0.2) ** 2))
    upper = anatomy.upper_lip_height * u**0.6 * bow
    lower = anatomy.lower_lip_height * u**0.5
    return upper, lower


def rest_depth(anatomy: FaceAnatomy, x: FloatArray, y: FloatArray) -> FloatArray:
    """Rest surface depth ``z = h(x, y)`` (cm, into the head) of the neutral face."""
    a = anatomy.mouth_half_width
    ax = np.abs(x)
    z = 6.5 * (1.0 - np.sqrt(np.clip(1.0 - (x / 8.0) ** 2, 0.05, 1.0)))
    z += 0.12 * np.clip(-y - 3.0, 0.0, None) ** 2
    tip = anatomy.nose_tip_y
    z -= anatomy.nose_protrusion * np.exp(-((x / 0.75) ** 2) - ((y - tip) / 0.95) ** 2)
    z -= 1.1 * np.exp(-((x / 0.55) ** 2) - ((y - tip + 1.6) / 1.3) ** 2)
    z -= 0.5 * np.exp(-(((ax - 1.15) / 0.45) ** 2) - ((y - tip - 0.7) / 0.45) ** 2)
    lips = np.exp(-((x / a) ** 4))
    z -= 0.35 * lips * np.exp(-(((y + 0.35) / 0.45) ** 2))
    z -= 0.40 * lips * np.exp(-(((y - 0.45) / 0.5) ** 2))
    z += 0.25 * np.exp(-((x / 2.0) ** 2) - ((y - 1.7) / 0.5) ** 2)
    z -= 0.35 * np.exp(-((x / 1.6) ** 2) - ((y - anatomy.chin_y + 1.2) / 1.0) ** 2)
    z -= 0.30 * np.exp(-(((ax - 3.5) / 1.5) ** 2) - ((y + 1.5) / 1.8) ** 2)
    below_jaw = y - jaw_line_y(anatomy, x)
    z += 2.2 * _smoothstep(below_jaw / 1.6)
    z -= 0.55 * np.exp(-((x / 1.2) ** 2) - ((y - anatomy.larynx_y) / 0.9) ** 2)
    return z


@dataclass(frozen=True, slots=True)
class SurfacePoints:
    """Points named by their rest coordinates and lip side.

    Attributes
    ----------
    x, y
        ``(n,)`` rest-plane coordinates, cm.
    side
        ``(n,)`` ``-1`` upper lip copy, ``+1`` lower lip copy (inside the slit), ``0`` elsewhere.
    layer
        ``(n,)`` 0 skin, 1 upper teeth, 2 lower teeth, 3 mouth cavity.
    """

    x: FloatArray
    y: FloatArray
    side: NDArray[np.int8]
    layer: NDArray[np.int8]

    def __len__(self) -> int:
        return len(self.x)

    def rest_positions(self, anatomy: FaceAnatomy) -> FloatArray:
        """``(n, 3)`` rest positions, cm (teeth and cavity behind the lips)."""
        x, y = self.x, self.y
        z = rest_depth(anatomy, x, y)
        behind = rest_depth(anatomy, x, np.zeros_like(y))
        a = anatomy.mouth_half_width
        teeth = behind + 0.75 + 0.25 * (x / 1.9) ** 2
        z = np.where(self.layer == 1, teeth, z)
        z = np.where(self.layer == 2, teeth + 0.05, z)
        cavity = behind + 1.7 + 0.5 * (x / a) ** 2
        z = np.where(self.layer == 3, cavity, z)
        return np.stack([x, y, z], axis=1)

    @staticmethod
    def concatenate(parts: list[SurfacePoints]) -> SurfacePoints:
        return SurfacePoints(
            x=np.concatenate([p.x for p in parts]),
            y=np.concatenate([p.y for p in parts]),
            side=np.concatenate([p.side for p in parts]),
            layer=np.concatenate([p.layer for p in parts]),
        )


def _band(anatomy: FaceAnatomy, x: FloatArray) -> FloatArray:
    """1 well inside the mouth slit, 0 at and beyond the inner corners (smooth)."""
    a_in = anatomy.inner_half_width
    return 1.0 - _smoothstep((np.abs(x) - (a_in - 0.7)) / 0.7)


def _lower_side(points: SurfacePoints) -> FloatArray:
    return np.where(points.side != 0, points.side > 0, points.y > 0).astype(np.float64)


def _jaw_weight(anatomy: FaceAnatomy, points: SurfacePoints) -> FloatArray:
    """Skinning weight of the jaw: 1 on the chin and lower lip, 0 above the slit, smooth beyond."""
    x, y = points.x, points.y
    far = _smoothstep((y + 0.5) / 3.0)
    c = _band(anatomy, x)
    weight = c * _lower_side(points) + (1.0 - c) * far
    neck = 1.0 - 0.75 * _smoothstep((y - jaw_line_y(anatomy, x) - 0.3) / 2.5)
    weight = weight * neck
    weight = np.where(points.layer == 1, 0.0, weight)
    weight = np.where(points.layer == 2, 1.0, weight)
    cavity = _smoothstep((y + 0.4) / 1.4)
    return np.where(points.layer == 3, cavity, weight)


def _lip_side_weight(anatomy: FaceAnatomy, points: SurfacePoints, *, lower: bool) -> FloatArray:
    """Weight of the upper (``lower=False``) or lower lip movements, continuous at the corners."""
    a = anatomy.mouth_half_width
    x, y = points.x, points.y
    lateral = np.exp(-((x / (a + 0.3)) ** 4))
    if lower:
        profile = np.exp(-(((np.maximum(y, 0.0) - 0.45) / 0.9) ** 2))
        common = lateral * np.exp(-(((y - 0.45) / 0.9) ** 2))
        own = _lower_side(points)
    else:
        profile = np.exp(-(((np.minimum(y, 0.0) + 0.4) / 0.9) ** 2))
        common = lateral * np.exp(-(((y + 0.4) / 0.9) ** 2))
        own = 1.0 - _lower_side(points)
    specific = lateral * profile * own
    c = _band(anatomy, x)
    weight = c * specific + (1.0 - c) * common
    return np.where(points.layer == 0, weight, 0.0)


def _rotate_x(offset: FloatArray, angle: float) -> FloatArray:
    c, s = np.cos(angle), np.sin(angle)
    y = offset[:, 1] * c - offset[:, 2] * s
    z = offset[:, 1] * s + offset[:, 2] * c
    return np.stack([offset[:, 0], y, z], axis=1)


CONDYLE = np.array([0.0, -3.0, 8.5])
MAX_JAW_ANGLE = 0.18
CONTACT_SOFTNESS = 0.04


def _articulate_without_contact(
    anatomy: FaceAnatomy, points: SurfacePoints, controls: FloatArray
) -> FloatArray:
    jaw, rounding, upper, lower, advance, larynx = (float(c) for c in controls)
    rest = points.rest_positions(anatomy)
    x, y = points.x, points.y
    a = anatomy.mouth_half_width
    skin = (points.layer == 0).astype(np.float64)
    disp = np.zeros_like(rest)
    # lips1: rounding narrows and protrudes (quadratic), spreading widens a little.
    lip_zone = skin * np.exp(-((x / (a + 0.8)) ** 4) - ((y - 0.1) / 1.6) ** 2)
    vermilion = np.exp(-((y / 1.2) ** 2))
    opening = max(jaw, 0.0)
    disp[:, 0] -= x * lip_zone * (0.16 * rounding + 0.07 * rounding**2) * (1.0 + 1.0 * opening)
    # Protrusion is smaller when the lips are stretched over an open jaw (interaction).
    disp[:, 2] -= lip_zone * vermilion * (0.35 * rounding + 0.25 * rounding**2) * (1.0 - 0.5 * opening)
    # Rounding an open mouth makes the opening rounder: the lips part vertically (interaction).
    part = 0.08 * rounding**2 + 0.5 * max(rounding, 0.0) * opening
    disp[:, 1] += part * lip_zone * np.tanh(y / 0.5)
    # Spreading pulls the lip corners back around the teeth (quadratic, corners only).
    corners = lip_zone * np.exp(-(((np.abs(x) - a) / 0.9) ** 2) - (y / 0.9) ** 2)
    disp[:, 2] += 0.45 * min(rounding, 0.0) ** 2 * corners
    # ... and bunches the cheeks beside them forward (the nasolabial bulge of /i/).
    cheek = skin * np.exp(-(((np.abs(x) - a - 1.3) / 1.1) ** 2) - ((y + 0.6) / 1.4) ** 2)
    disp[:, 2] -= 0.4 * min(rounding, 0.0) ** 2 * cheek
    # lips2: upper-lip raising, saturating.
    w_up = _lip_side_weight(anatomy, points, lower=False)
    raise_up = 0.35 * np.tanh(1.4 * upper) / np.tanh(1.4)
    disp[:, 1] -= w_up * raise_up
    disp[:, 2] -= 0.12 * w_up * raise_up
    # lips3: lower lip up / down, tucked back when raised far.
    w_low = _lip_side_weight(anatomy, points, lower=True)
    disp[:, 1] -= 0.32 * w_low * lower
    disp[:, 2] += 0.1 * w_low * lower**2
    # Raised far (labiodentals), the lower lip rolls in under the upper teeth.
    tuck = max(lower - 0.7, 0.0) ** 2 / 0.09
    disp[:, 2] += 0.6 * w_low * tuck
    disp[:, 1] += 0.15 * w_low * tuck
    moved = rest + disp
    # jaw1 + jaw2: rotation about the condyle, forward glide, advance; skinned.
    w_jaw = _jaw_weight(anatomy, points)
    angle = MAX_JAW_ANGLE * jaw
    rotated = _rotate_x(moved - CONDYLE, angle) + CONDYLE
    # The condyle glides down and forward along the articular eminence as the jaw opens wide,
    # so the chin follows a curved path (quadratic in the opening).
    glide = np.array([0.0, 0.15, -0.4]) * opening**2
    jaw_target = rotated + glide + np.array([0.0, 0.05 * advance**2, -0.4 * advance])
    # Soft tissue lags behind a wide opening: the partial skinning weights of the cheeks and the
    # throat fall off as the jaw opens (weight ** (1 + 6 opening)), a strong nonlinearity.
    w_jaw = np.where((w_jaw > 0.0) & (w_jaw < 1.0), w_jaw ** (1.0 + 6.0 * opening), w_jaw)
    moved = moved + w_jaw[:, None] * (jaw_target - moved)
    # The lower lip rolls out and thins when the jaw opens far (quadratic).
    w_lower_lip = _lip_side_weight(anatomy, points, lower=True)
    moved[:, 2] -= 0.35 * w_lower_lip * opening**2
    moved[:, 1] -= 0.15 * w_lower_lip * opening**2
    # The skin between lower lip and chin is stretched flat over a wide-open jaw.
    sulcus = skin * np.exp(-((x / 2.0) ** 2) - ((y - 1.7) / 0.7) ** 2)
    moved[:, 2] -= 0.35 * sulcus * opening**2
    # lar1: the larynx bump slides vertically and drags the throat skin.
    lateral = skin * np.exp(-((x / 1.4) ** 2))
    shift = -1.2 * larynx
    bump_now = np.exp(-(((y - anatomy.larynx_y - shift) / 0.9) ** 2))
    bump_rest = np.exp(-(((y - anatomy.larynx_y) / 0.9) ** 2))
    moved[:, 2] -= 0.9 * lateral * (bump_now - bump_rest)
    moved[:, 1] += 0.45 * shift * lateral * np.exp(-(((y - anatomy.larynx_y) / 1.8) ** 2))
    result: FloatArray = moved
    return result


def _contact_hinge(gap: FloatArray, softness: float) -> FloatArray:
    """C1 hinge: 0 below ``-softness``, ``gap`` above ``softness``, quadratic between."""
    mid = (gap + softness) ** 2 / (4.0 * softness)
    return np.where(gap <= -softness, 0.0, np.where(gap >= softness, gap, mid))


def articulate(
    anatomy: FaceAnatomy,
    points: SurfacePoints,
    controls: FloatArray,
    *,
    deformation: FloatArray | None = None,
) -> FloatArray:
    """Head-frame positions ``(n, 3)`` (cm) of ``points`` for the six latent ``controls``.

    Parameters
    ----------
    anatomy
        The face.
    points
        Which surface points.
    controls
        ``(6,)`` latent controls in :data:`CONTROL_NAMES` order, roughly in ``[-1, 1]``.
    deformation
        ``(k, 7)`` random smooth bumps ``(cx, cy, cz, dx, dy, dz, radius)`` (see
        :func:`random_deformation`), or ``None``.
    """
    moved = _articulate_without_contact(anatomy, points, controls)
    # Lips never interpenetrate: evaluate the two inner-lip edges at each point's x and compress
    # both lips back onto the contact line where they would cross.
    # The push vanishes continuously at the inner corners (the two edges coincide there), so it
    # can act with full weight along the whole slit.
    in_slit = np.abs(points.x) < anatomy.inner_half_width
    near_slit = in_slit * np.exp(-((points.y / 0.8) ** 2)) * (points.layer == 0)
    active = np.nonzero(near_slit > 1e-6)[0]
    if active.size:
        edge_x = points.x[active]
        n = active.size
        zeros = np.zeros(n)
        layer = np.zeros(n, dtype=np.int8)
        upper = _articulate_without_contact(
            anatomy, SurfacePoints(edge_x, zeros, -np.ones(n, np.int8), layer), controls
        )
        lower = _articulate_without_contact(
            anatomy, SurfacePoints(edge_x, zeros, np.ones(n, np.int8), layer), controls
        )
        gap = lower[:, 1] - upper[:, 1]
        push = (_contact_hinge(gap - CONTACT_SOFTNESS, CONTACT_SOFTNESS) - gap) * near_slit[active]
        is_lower = _lower_side(points)[active]
        moved[active, 1] += push * (0.6 * is_lower - 0.4 * (1.0 - is_lower))
        moved[active, 2] -= 0.8 * push  # lips pressed together bulge forward
    if deformation is not None and len(deformation):
        rest = points.rest_positions(anatomy)
        for cx, cy, cz, dx, dy, dz, radius in deformation:
            d2 = ((rest - np.array([cx, cy, cz])) ** 2).sum(axis=1)
            moved += np.exp(-d2 / (2.0 * radius**2))[:, None] * np.array([dx, dy, dz])
    return moved


def random_deformation(rng: np.random.Generator, *, amplitude_cm: float, n_bumps: int = 6) -> FloatArray:
    """Random smooth non-articulatory deformation, ``(n_bumps, 7)``, for :func:`articulate`."""
    if amplitude_cm <= 0:
        return np.zeros((0, 7))
    centres = np.stack(
        [
            rng.uniform(-6.0, 6.0, n_bumps),
            rng.uniform(-5.0, 9.0, n_bumps),
            rng.uniform(-1.0, 2.0, n_bumps),
        ],
        axis=1,
    )
    displacement = rng.normal(0.0, amplitude_cm, (n_bumps, 3))
    radius = rng.uniform(1.5, 3.0, (n_bumps, 1))
    return np.hstack([centres, displacement, radius])


# --------------------------------------------------------------------------------------------
# Model points: fleshpoints plus about 30 lip points.


@dataclass(frozen=True, slots=True)
class ModelPointSet:
    """The demo speaker's model points and their annotations."""

    points: SurfacePoints
    names: tuple[str, ...]
    groups: dict[str, tuple[int, ...]]
    feature_points: dict[str, int]
    triangles: NDArray[np.int32]
    uv: FloatArray


def rest_uv(x: FloatArray, y: FloatArray) -> FloatArray:
    """Texture coordinates of rest-plane points: the face texture spans :data:`X_RANGE` x
    :data:`Y_RANGE` (``u`` to the right, ``v`` down)."""
    u = (x - X_RANGE[0]) / (X_RANGE[1] - X_RANGE[0])
    v = (y - Y_RANGE[0]) / (Y_RANGE[1] - Y_RANGE[0])
    return np.stack([u, v], axis=1)


class _PointList:
    """The model points as they are named: name, rest position, slit side, feature point."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.xs: list[float] = []
        self.ys: list[float] = []
        self.sides: list[int] = []
        self.fps: dict[str, int] = {}

    def add(self, name: str, x: float, y: float, side: int = 0, fp: str | None = None) -> None:
        if fp is not None:
            self.fps[fp] = len(self.names)
        self.names.append(name)
        self.xs.append(float(x))
        self.ys.append(float(y))
        self.sides.append(side)


def _add_lip_points(anatomy: FaceAnatomy, pl: _PointList) -> None:
    """The 28 lip points: upper and lower outer contour, inner contour on both sides of the slit."""
    a, a_in = anatomy.mouth_half_width, anatomy.inner_half_width

    def up_h(v: float) -> float:
        return float(lip_outer_heights(anatomy, np.array([v]))[0][0])

    def lo_h(v: float) -> float:
        return float(lip_outer_heights(anatomy, np.array([v]))[1][0])

    pl.add("lip_corner_left", a, 0.0, 0, "8.3")
    pl.add("lip_corner_right", -a, 0.0, 0, "8.4")
    for label, x, fp in [
        ("upper_outer_mid", 0.0, "8.1"),
        ("upper_outer_bow_left", 0.45, "8.10"),
        ("upper_outer_bow_right", -0.45, "8.9"),
        ("upper_outer_left", a / 2, "8.5"),
        ("upper_outer_right", -a / 2, "8.6"),
        ("upper_outer_far_left", 0.8 * a, None),
        ("upper_outer_far_right", -0.8 * a, None),
    ]:
        pl.add(label, x, -up_h(x), 0, fp)
    for label, x, fp in [
        ("lower_outer_mid", 0.0, "8.2"),
        ("lower_outer_near_left", 0.25 * a, None),
        ("lower_outer_near_right", -0.25 * a, None),
        ("lower_outer_left", a / 2, "8.7"),
        ("lower_outer_right", -a / 2, "8.8"),
        ("lower_outer_far_left", 0.8 * a, None),
        ("lower_outer_far_right", -0.8 * a, None),
    ]:
        pl.add(label, x, lo_h(x), 0, fp)
    pl.add("inner_corner_left", a_in, 0.0, 0, "2.4")
    pl.add("inner_corner_right", -a_in, 0.0, 0, "2.5")
    for side_sign, prefix, fps_side in [
        (-1, "upper_inner", ("2.2", "2.6", "2.7")),
        (1, "lower_inner", ("2.3", "2.8", "2.9")),
    ]:
        for label, x, fp in [
            ("mid", 0.0, fps_side[0]),
            ("left", a_in / 2, fps_side[1]),
            ("right", -a_in / 2, fps_side[2]),
            ("far_left", 0.8 * a_in, None),
            ("far_right", -0.8 * a_in, None),
        ]:
            pl.add(f"{prefix}_{label}", x, 0.0, side_sign, fp)


def _add_flesh_points(anatomy: FaceAnatomy, pl: _PointList, *, n_lip: int, spacing: float) -> None:
    """The named fleshpoints that are MPEG-4 feature points, then a jittered grid of fleshpoints
    away from the lips and the named points."""
    chin_bottom = anatomy.chin_y
    special = [
        ("chin_bottom", 0.0, chin_bottom, "2.1"),
        ("chin_boss", 0.0, chin_bottom - 1.2, "2.10"),
        ("nose_tip", 0.0, anatomy.nose_tip_y, "9.3"),
        ("nose_lip_junction", 0.0, anatomy.nose_tip_y + 1.05, "9.15"),
        ("nostril_left", 1.15, anatomy.nose_tip_y + 0.6, "9.1"),
        ("nostril_right", -1.15, anatomy.nose_tip_y + 0.6, "9.2"),
    ]
    for label, x, y, fp in special:
        pl.add(label, x, y, 0, fp)
    rng = np.random.default_rng(1234)
    gx = np.arange(X_RANGE[0] + 0.5, X_RANGE[1] - 0.49, spacing)
    gy = np.arange(Y_RANGE[0] + 0.5, Y_RANGE[1] - 0.49, spacing)
    grid_x, grid_y = (g.ravel() for g in np.meshgrid(gx, gy))
    grid_x = grid_x + rng.uniform(-0.12, 0.12, grid_x.shape)
    grid_y = grid_y + rng.uniform(-0.12, 0.12, grid_y.shape)
    a = anatomy.mouth_half_width
    up, lo = lip_outer_heights(anatomy, grid_x)
    on_lips = (np.abs(grid_x) < a + 0.3) & (grid_y > -up - 0.3) & (grid_y < lo + 0.3)
    keep = inside_outline(anatomy, grid_x, grid_y) & ~on_lips
    taken = np.array([[pl.xs[i], pl.ys[i]] for i in range(n_lip, len(pl.names))])
    for gxi, gyi in zip(grid_x[keep], grid_y[keep], strict=True):
        if np.min(np.hypot(taken[:, 0] - gxi, taken[:, 1] - gyi)) < 0.45:
            continue
        pl.add(f"flesh_{len(pl.names) - n_lip:03d}", gxi, gyi)


def _point_groups(
    anatomy: FaceAnatomy,
    names: Sequence[str],
    x_arr: FloatArray,
    y_arr: FloatArray,
    side: NDArray[np.int8],
    n_lip: int,
) -> dict[str, tuple[int, ...]]:
    """The point groups of the model points (the lips are the first ``n_lip``)."""
    idx = np.arange(len(names))
    lips = idx < n_lip
    lower = lips & ((side > 0) | (y_arr > 0.01))
    upper = lips & ((side < 0) | (y_arr < -0.01))
    corners = lips & (side == 0) & (np.abs(y_arr) < 0.01)
    jaw = ~lips & (y_arr > 1.5) & (y_arr <= jaw_line_y(anatomy, x_arr) + 0.3)
    throat = ~lips & (y_arr > jaw_line_y(anatomy, x_arr) + 0.8)
    rigid = ~lips & (y_arr < -1.2)
    nose = ~lips & (np.abs(x_arr) < 1.6) & (y_arr < anatomy.nose_tip_y + 0.8) & (y_arr > -5.0)
    cheeks = ~lips & ~jaw & ~throat & ~rigid
    groups = {
        "lips": tuple(idx[lips]),
        "lip_upper": tuple(idx[upper | corners]),
        "lip_lower": tuple(idx[lower | corners]),
        "lip_outer": tuple(i for i in idx[lips] if "outer" in names[i] or names[i].startswith("lip_corner")),
        "lip_inner": tuple(i for i in idx[lips] if "inner" in names[i]),
        "jaw": tuple(idx[jaw]),
        "throat": tuple(idx[throat]),
        "rigid": tuple(idx[rigid]),
        "nose": tuple(idx[nose]),
        "cheeks": tuple(idx[cheeks]),
        "flesh": tuple(idx[~lips]),
    }
    return {k: tuple(int(i) for i in v) for k, v in groups.items()}


def model_points(anatomy: FaceAnatomy, *, spacing: float = 0.75) -> ModelPointSet:
    """Fleshpoints on a jittered grid (lips excluded) plus 28 lip-contour points."""
    pl = _PointList()
    _add_lip_points(anatomy, pl)
    n_lip = len(pl.names)
    _add_flesh_points(anatomy, pl, n_lip=n_lip, spacing=spacing)
    x_arr, y_arr = np.array(pl.xs), np.array(pl.ys)
    side = np.array(pl.sides, dtype=np.int8)
    return ModelPointSet(
        points=SurfacePoints(x_arr, y_arr, side, np.zeros(len(pl.xs), np.int8)),
        names=tuple(pl.names),
        groups=_point_groups(anatomy, pl.names, x_arr, y_arr, side, n_lip),
        feature_points=pl.fps,
        triangles=_triangulate_model(anatomy, x_arr, y_arr, side, spacing),
        uv=rest_uv(x_arr, y_arr),
    )


def _triangulate_model(
    anatomy: FaceAnatomy, x: FloatArray, y: FloatArray, side: NDArray[np.int8], spacing: float
) -> NDArray[np.int32]:
    from scipy.spatial import Delaunay

    y_split = y + 0.06 * side  # open the slit in the plane so the two lip copies are distinct
    tri = Delaunay(np.stack([x, y_split], axis=1)).simplices
    v_side = np.where(side != 0, side, np.sign(np.where(np.abs(y) < 1e-9, 0.0, y))).astype(int)
    crosses = (v_side[tri] < 0).any(axis=1) & (v_side[tri] > 0).any(axis=1)
    centre_x = x[tri].mean(axis=1)
    crosses &= np.abs(centre_x) < anatomy.mouth_half_width
    p = np.stack([x, y_split], axis=1)[tri]
    edges = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]], axis=1)
    longest = np.linalg.norm(edges, axis=2).max(axis=1)
    keep = ~crosses & (longest < 2.3 * spacing)
    kept: NDArray[np.int32] = tri[keep].astype(np.int32)
    return kept


# --------------------------------------------------------------------------------------------
# Dense rendering surface.


@dataclass(frozen=True, slots=True)
class DenseMesh:
    """The surface the demo camera renders: skin, teeth and cavity in one textured mesh."""

    points: SurfacePoints
    triangles: NDArray[np.int32]
    uv: FloatArray


def _grid_mesh(
    xs: FloatArray, ys: FloatArray, *, layer: int, mask: NDArray[np.bool_] | None = None
) -> tuple[SurfacePoints, NDArray[np.int32]]:
    gx, gy = np.meshgrid(xs, ys)
    nr, nc = gx.shape
    index = np.arange(nr * nc).reshape(nr, nc)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    pts = SurfacePoints(
        gx.ravel().astype(np.float64),
        gy.ravel().astype(np.float64),
        np.zeros(nr * nc, np.int8),
        np.full(nr * nc, layer, np.int8),
    )
    if mask is not None:
        tris = tris[mask.ravel()[tris].all(axis=1)]
    return pts, tris.astype(np.int32)


def dense_mesh(anatomy: FaceAnatomy, *, spacing: float = 0.18) -> DenseMesh:
    """A grid surface about four times denser than the model, with a real mouth slit."""
    a_in = anatomy.inner_half_width
    xs = np.arange(X_RANGE[0], X_RANGE[1] + 1e-9, spacing)
    xs = np.unique(np.concatenate([xs, [-a_in, a_in]]))
    n_above = int(np.ceil(-Y_RANGE[0] / spacing))
    n_below = int(np.ceil(Y_RANGE[1] / spacing))
    ys = np.concatenate(
        [np.linspace(Y_RANGE[0], 0.0, n_above + 1), np.linspace(0.0, Y_RANGE[1], n_below + 1)[1:]]
    )
    gx, gy = np.meshgrid(xs, ys)
    mask = inside_outline(anatomy, gx, gy)
    skin, tris = _grid_mesh(xs, ys, layer=0, mask=mask)
    # Duplicate the slit row inside the mouth: rows above use the upper copy.
    row0 = n_above
    nc = len(xs)
    slit_cols = np.nonzero(np.abs(xs) < a_in - 1e-9)[0]
    old = row0 * nc + slit_cols
    new = len(skin) + np.arange(len(slit_cols))
    remap = np.arange(len(skin) + len(slit_cols))
    remap[old] = new
    lower_rows: NDArray[np.bool_] = np.any(skin.y[tris] > 1e-9, axis=1)
    tris = np.where(lower_rows[:, None], remap[tris], tris)
    side = skin.side.copy()
    side[old] = -1
    skin = SurfacePoints(
        np.concatenate([skin.x, skin.x[old]]),
        np.concatenate([skin.y, skin.y[old]]),
        np.concatenate([side, np.ones(len(old), np.int8)]),
        np.concatenate([skin.layer, skin.layer[old]]),
    )
    parts = [skin]
    all_tris = [tris]
    offset = len(skin)
    for layer, (x0, x1, y0, y1) in [
        (1, (-1.9, 1.9, -0.85, 0.02)),
        (2, (-1.8, 1.8, -0.02, 0.8)),
        (3, (-anatomy.mouth_half_width - 0.3, anatomy.mouth_half_width + 0.3, -1.4, 1.9)),
    ]:
        pts, t = _grid_mesh(np.linspace(x0, x1, 24), np.linspace(y0, y1, 8), layer=layer)
        parts.append(pts)
        all_tris.append(t + offset)
        offset += len(pts)
    points = SurfacePoints.concatenate(parts)
    uv = rest_uv(points.x, points.y) * np.array([TEXTURE_FACE_FRACTION, 1.0])
    uv[points.layer == 1] = TEETH_UV
    uv[points.layer == 2] = TEETH_UV
    uv[points.layer == 3] = CAVITY_UV
    return DenseMesh(points=points, triangles=np.concatenate(all_tris).astype(np.int32), uv=uv)


# --------------------------------------------------------------------------------------------
# Texture atlas: the face over the rest plane, plus teeth and cavity swatches on the right.

TEXTURE_ROWS = 1152
TEXTURE_FACE_COLS = 1024
TEXTURE_COLS = 1152
TEXTURE_FACE_FRACTION = TEXTURE_FACE_COLS / TEXTURE_COLS
TEETH_UV = (1.0 - 64.0 / TEXTURE_COLS, 0.25)
CAVITY_UV = (1.0 - 64.0 / TEXTURE_COLS, 0.75)


def _fractal_noise(rng: np.random.Generator, shape: tuple[int, int], scales: list[float]) -> FloatArray:
    import cv2

    out = np.zeros(shape)
    for sigma in scales:
        layer = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape), (0, 0), sigma)
        out += layer / (layer.std() + 1e-12)
    return out / len(scales)


def _oriented_lines(
    rng: np.random.Generator, shape: tuple[int, int], *, along: float, across: float
) -> FloatArray:
    """Thin random line segments: ridges of noise blurred ``along`` texels in one direction and
    ``across`` in the other (``along > across``: lines along x), normalised to ``[0, 1]``."""
    import cv2

    noise = cv2.GaussianBlur(rng.normal(0.0, 1.0, shape), (0, 0), sigmaX=along, sigmaY=across)
    ridges = np.clip(np.asarray(noise, dtype=np.float64) / (noise.std() + 1e-12) - 1.2, 0.0, None)
    out: FloatArray = ridges / (ridges.max() + 1e-12)
    return out


def _photographic_skin(
    anatomy: FaceAnatomy,
    look: SkinLook,
    rng: np.random.Generator,
    x: FloatArray,
    y: FloatArray,
    skin: FloatArray,
    lip: FloatArray,
    lip_weight: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Skin and lip colours ``(rows, cols, 3)`` with structure at several scales (see
    :class:`SkinLook`); ``x, y`` are the rest coordinates of every texel (cm)."""
    import cv2

    shape = x.shape
    texels_per_cm2 = shape[0] / (Y_RANGE[1] - Y_RANGE[0]) * shape[1] / (X_RANGE[1] - X_RANGE[0])
    # Mottling in optical density: melanin absorbs blue most, haemoglobin green (Tsumura 2003).
    melanin = _fractal_noise(rng, shape, [25.0, 60.0, 140.0])
    haemoglobin = _fractal_noise(rng, shape, [12.0, 35.0])
    density = look.mottling * (
        melanin[..., None] * np.array([0.5, 0.75, 1.0]) + haemoglobin[..., None] * np.array([0.1, 0.6, 0.35])
    )
    skin = skin * np.exp(-density)
    # Pores: sparse dark dots of 1-3 texels (0.1-0.4 mm) away from the lips.
    pores = (rng.random(shape) < look.pore_density_per_cm2 / texels_per_cm2).astype(np.float64)
    pores = cv2.GaussianBlur(pores, (0, 0), float(rng.uniform(0.8, 1.3)))
    pores /= pores.max() + 1e-12
    cheeks = 1.0 - np.exp(-((x / 1.2) ** 2) - ((y + 0.1) / 1.0) ** 2)  # fewer pores around the mouth
    skin = skin * (1.0 - look.pore_contrast * np.clip(2.0 * pores * cheeks, 0.0, 1.0))[..., None]
    # Fine wrinkles: horizontal on chin and neck, vertical above the upper lip.
    neck = _smoothstep((y - anatomy.chin_y + 1.5) / 1.5)
    horizontal = _oriented_lines(rng, shape, along=14.0, across=1.0)
    perioral = np.exp(-((x / (anatomy.mouth_half_width + 0.3)) ** 4)) * np.exp(-(((y + 0.9) / 0.7) ** 2))
    vertical = _oriented_lines(rng, shape, along=1.0, across=9.0)
    lines = np.clip(horizontal * (0.4 + 0.6 * neck) + vertical * perioral, 0.0, 1.0)
    skin = skin * (1.0 - look.wrinkle_contrast * lines)[..., None]
    # Nasolabial folds: a dark crease from the nose wing to beyond the mouth corner, lit above.
    tip = anatomy.nose_tip_y
    t = np.linspace(0.0, 1.0, 40)
    for side in (-1.0, 1.0):
        p0 = np.array([side * 1.4, tip + 0.8])
        p1 = np.array([side * (anatomy.mouth_half_width + 0.3), tip + 1.6])
        p2 = np.array([side * (anatomy.mouth_half_width + 0.45), 1.4])
        curve = (1 - t)[:, None] ** 2 * p0 + 2 * ((1 - t) * t)[:, None] * p1 + (t**2)[:, None] * p2
        d = np.full(shape, np.inf)
        for cx, cy in curve:
            d = np.minimum(d, np.hypot(x - cx, y - cy))
        crease = np.exp(-((d / 0.22) ** 2)) * (0.35 + 0.65 * _smoothstep(1.0 - (y - tip) / 4.5))
        skin = skin * (1.0 - look.fold_depth * crease)[..., None]
    # Lips: vertical furrows, the lower lip a little lighter and redder than the upper.
    furrows = _oriented_lines(rng, shape, along=0.8, across=4.0)
    lower = (y > 0).astype(np.float64)
    lip = lip * (1.0 - look.lip_furrow_contrast * furrows)[..., None]
    lip = lip * (1.0 + 0.05 * lower[..., None] * np.array([1.0, 0.6, 0.7]))
    # Stubble: dark hairs of 1-2 texels on the beard area (not on the lips).
    if look.stubble_density_per_cm2 > 0:
        beard = (
            _smoothstep((y - tip - 0.7) / 0.5)
            * (1.0 - _smoothstep((y - jaw_line_y(anatomy, x) - 2.5) / 1.0))
            * (1.0 - _smoothstep((np.abs(x) - anatomy.face_half_width + 1.0) / 1.0))
            * (1.0 - lip_weight)
        )
        hairs = (rng.random(shape) < look.stubble_density_per_cm2 / texels_per_cm2).astype(np.float64)
        hairs = cv2.GaussianBlur(hairs, (0, 0), sigmaX=0.7, sigmaY=1.2)
        hairs = np.clip(hairs / (hairs.max() + 1e-12) * 2.5, 0.0, 1.0) * beard
        hair_rgb = np.array([48.0, 36.0, 30.0])
        skin = skin * (1.0 - 0.6 * hairs[..., None]) + 0.6 * hairs[..., None] * hair_rgb
    return skin, lip


def face_texture(
    anatomy: FaceAnatomy,
    *,
    bead_xy: FloatArray,
    seed: int,
    bead_rgb: tuple[float, float, float] = (40.0, 90.0, 205.0),
    bead_radius_cm: float = 0.13,
    look: SkinLook | None = None,
) -> NDArray[np.uint8]:
    """The albedo atlas ``(TEXTURE_ROWS, TEXTURE_COLS, 3)`` uint8.

    Skin with low-contrast multi-scale texture and pores, lips in their own colour with a soft
    border, slightly darker nostrils, and coloured beads at the rest positions ``bead_xy``
    ``(n, 2)``. With ``look`` (the family's photographic skin) also melanin and haemoglobin
    mottling, pores, fine wrinkles, nasolabial folds, lip furrows and optional stubble
    (:func:`_photographic_skin`).
    """
    rng = np.random.default_rng([seed, 99])
    rows, cols = TEXTURE_ROWS, TEXTURE_FACE_COLS
    v = (np.arange(rows) + 0.5) / rows
    u = (np.arange(cols) + 0.5) / cols
    x = X_RANGE[0] + u[None, :] * (X_RANGE[1] - X_RANGE[0])
    y = Y_RANGE[0] + v[:, None] * (Y_RANGE[1] - Y_RANGE[0])
    x, y = np.broadcast_arrays(x, y)
    skin = np.array(anatomy.skin_rgb)
    lip = np.array(anatomy.lip_rgb)
    coarse = _fractal_noise(rng, (rows, cols), [40.0, 18.0])
    fine = _fractal_noise(rng, (rows, cols), [1.2, 2.5])
    shade = 1.0 + 0.035 * coarse + 0.02 * fine
    redness = 0.08 * np.exp(-(((np.abs(x) - 3.2) / 1.3) ** 2) - ((y + 0.8) / 1.4) ** 2)
    colour = skin[None, None, :] * shade[..., None]
    colour[..., 0] *= 1.0 + redness
    colour[..., 1] *= 1.0 - 0.5 * redness
    up, lo = lip_outer_heights(anatomy, x)
    inside = np.where(y < 0, -y / np.maximum(up, 1e-6), y / np.maximum(lo, 1e-6))
    in_mouth = np.abs(x) < anatomy.mouth_half_width
    lip_weight = np.where(in_mouth, 1.0 - _smoothstep((inside - 0.85) / 0.3), 0.0)
    lip_colour = lip[None, None, :] * (1.0 + 0.03 * coarse + 0.025 * fine)[..., None]
    if look is not None:
        colour, lip_colour = _photographic_skin(anatomy, look, rng, x, y, colour, lip_colour, lip_weight)
    colour = colour * (1.0 - lip_weight[..., None]) + lip_colour * lip_weight[..., None]
    nostril = np.exp(-(((np.abs(x) - 0.75) / 0.3) ** 2) - ((y - anatomy.nose_tip_y - 0.75) / 0.18) ** 2)
    colour *= (1.0 - 0.45 * nostril)[..., None]
    under_chin = _smoothstep((y - jaw_line_y(anatomy, x) - 0.2) / 1.5)
    colour *= (1.0 - 0.08 * under_chin)[..., None]
    col_per_cm = cols / (X_RANGE[1] - X_RANGE[0])
    row_per_cm = rows / (Y_RANGE[1] - Y_RANGE[0])
    reach = bead_radius_cm + 0.1
    for bx, by in np.asarray(bead_xy, dtype=np.float64).reshape(-1, 2):
        c0 = max(int((bx - reach - X_RANGE[0]) * col_per_cm), 0)
        c1 = min(int((bx + reach - X_RANGE[0]) * col_per_cm) + 2, cols)
        r0 = max(int((by - reach - Y_RANGE[0]) * row_per_cm), 0)
        r1 = min(int((by + reach - Y_RANGE[0]) * row_per_cm) + 2, rows)
        if c0 >= c1 or r0 >= r1:
            continue
        d = np.hypot(x[r0:r1, c0:c1] - bx, y[r0:r1, c0:c1] - by)
        w = (1.0 - _smoothstep((d - bead_radius_cm + 0.03) / 0.06))[..., None]
        colour[r0:r1, c0:c1] = colour[r0:r1, c0:c1] * (1.0 - w) + np.array(bead_rgb) * w
    atlas = np.zeros((rows, TEXTURE_COLS, 3))
    atlas[:, :cols] = colour
    atlas[:, cols:] = (218.0, 212.0, 196.0)  # teeth
    atlas[rows // 2 :, cols:] = (62.0, 22.0, 28.0)  # mouth cavity
    return np.clip(np.rint(atlas), 0, 255).astype(np.uint8)
