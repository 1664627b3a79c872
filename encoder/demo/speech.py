"""Speech for the demo speaker: viseme targets, the 55-posture enrolment set, smooth articulatory
trajectories through viseme targets, and head motion.

Labels use X-SAMPA-like ASCII: vowels ``a e E i o O u y 2 9`` (``2`` = /ø/, ``9`` = /œ/), the
rest posture ``neutral``, and vowel-consonant-vowel items such as ``apa``, ``ifi``, ``uSu``
(``S`` = /ʃ/, ``Z`` = /ʒ/, ``R`` = uvular r), as in the paper's /asa/ and /iki/.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# Latent controls: jaw1, lips1 (round +), lips2 (upper lip up), lips3 (lower lip up), jaw2, lar1.
VOWEL_TARGETS: dict[str, tuple[float, ...]] = {
    "neutral": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "a": (0.95, -0.15, 0.15, -0.15, 0.05, -0.3),
    "e": (0.45, -0.65, 0.1, 0.05, 0.1, 0.2),
    "E": (0.65, -0.45, 0.1, -0.1, 0.05, 0.0),
    "i": (0.25, -0.95, 0.2, 0.15, 0.15, 0.5),
    "o": (0.45, 0.7, 0.05, -0.05, 0.0, -0.45),
    "O": (0.7, 0.45, 0.05, -0.15, 0.0, -0.35),
    "u": (0.2, 1.0, -0.05, 0.05, 0.0, -0.7),
    "y": (0.15, 0.95, 0.1, 0.2, 0.1, 0.35),
    "2": (0.3, 0.8, 0.1, 0.1, 0.05, 0.1),
    "9": (0.5, 0.55, 0.1, 0.0, 0.0, -0.05),
}

# Consonant targets: control index -> value; unspecified controls keep the vowel context.
CONSONANT_TARGETS: dict[str, dict[int, float]] = {
    "p": {0: 0.0, 2: -0.2, 3: 0.75},
    "m": {0: 0.0, 2: -0.15, 3: 0.7, 5: -0.2},
    "f": {0: 0.05, 2: 0.45, 3: 1.0, 4: -0.7},
    "v": {0: 0.08, 2: 0.4, 3: 0.9, 4: -0.6},
    "t": {0: 0.2, 4: 0.2},
    "s": {0: 0.1, 1: -0.35, 4: 0.35},
    "S": {0: 0.25, 1: 0.85, 2: 0.6, 3: -0.6},
    "Z": {0: 0.3, 1: 0.75, 2: 0.55, 3: -0.5},
    "k": {0: 0.4, 5: 0.4},
    "l": {0: 0.35, 2: 0.1},
    "R": {0: 0.3, 1: 0.3, 5: 0.6},
}

CONTEXT_VOWELS = ("a", "i", "u", "y")
CONSONANT_WEIGHT = 0.8
# Bilabials and labiodentals reach their lip target whatever the vowel context.
CLOSURES = frozenset("pmfv")
CLOSURE_WEIGHT = 0.95


def viseme_labels() -> tuple[str, ...]:
    """The 55 enrolment postures: 10 vowels, the neutral rest, and 11 consonants x 4 contexts."""
    vowels = tuple(VOWEL_TARGETS)
    vcv = tuple(f"{v}{c}{v}" for c in CONSONANT_TARGETS for v in CONTEXT_VOWELS)
    return vowels + vcv


def viseme_target(label: str) -> FloatArray:
    """Latent controls ``(6,)`` of a viseme label (a vowel, ``neutral`` or a VCV item)."""
    if label in VOWEL_TARGETS:
        return np.array(VOWEL_TARGETS[label], dtype=np.float64)
    if len(label) == 3 and label[0] == label[2] and label[0] in VOWEL_TARGETS:
        consonant = CONSONANT_TARGETS.get(label[1])
        if consonant is not None:
            target = np.array(VOWEL_TARGETS[label[0]], dtype=np.float64)
            weight = CLOSURE_WEIGHT if label[1] in CLOSURES else CONSONANT_WEIGHT
            for index, value in consonant.items():
                target[index] = weight * value + (1.0 - weight) * target[index]
            return target
    raise ValueError(f"unknown viseme label {label!r}")


def viseme_controls(rng: np.random.Generator, *, jitter: float = 0.06) -> tuple[tuple[str, ...], FloatArray]:
    """Labels and latent controls ``(55, 6)`` of the enrolment postures, with natural variation
    (``jitter``, in control units; the neutral posture is exact)."""
    labels = viseme_labels()
    controls = np.stack([viseme_target(label) for label in labels])
    noise = rng.normal(0.0, jitter, controls.shape)
    noise[labels.index("neutral")] = 0.0
    return labels, controls + noise


@dataclass(frozen=True, slots=True)
class Trajectory:
    """Per-frame latent controls and the label of the target each frame moves towards."""

    controls: FloatArray  # (n_frames, 6)
    labels: tuple[str, ...]


def speech_trajectory(
    rng: np.random.Generator, *, n_frames: int, fps: float, rate_hz: float = 5.0
) -> Trajectory:
    """A smooth utterance: random viseme targets at about ``rate_hz`` per second, joined by
    cosine transitions with a short hold on each target, starting and ending at rest."""
    labels = [label for label in viseme_labels() if label != "neutral"]
    duration = n_frames / fps
    times = [0.0]
    targets = [viseme_target("neutral")]
    names = ["neutral"]
    while times[-1] < duration:
        times.append(times[-1] + rng.uniform(0.7, 1.3) / rate_hz)
        name = str(rng.choice(labels))
        names.append(name)
        targets.append(viseme_target(name) + rng.normal(0.0, 0.05, 6))
    times.append(times[-1] + 1.0 / rate_hz)
    targets.append(viseme_target("neutral"))
    names.append("neutral")
    t = np.arange(n_frames) / fps
    controls = np.empty((n_frames, 6))
    frame_labels = []
    key = np.array(times)
    for i, ti in enumerate(t):
        k = int(np.searchsorted(key, ti, side="right")) - 1
        k = min(max(k, 0), len(key) - 2)
        span = key[k + 1] - key[k]
        hold = 0.25 * span
        s = np.clip((ti - key[k] - hold) / (span - hold), 0.0, 1.0)
        w = 0.5 - 0.5 * np.cos(np.pi * s)
        controls[i] = (1.0 - w) * targets[k] + w * targets[k + 1]
        frame_labels.append(names[k + 1])
    return Trajectory(controls=controls, labels=tuple(frame_labels))


def count_closures(trajectory: Trajectory) -> int:
    """Lip closures in a trajectory: runs of frames moving towards a bilabial or labiodental
    target (``apa``, ``umu``, ``ifi``, ...)."""
    closing = [len(label) == 3 and label[1] in CLOSURES for label in trajectory.labels]
    return sum(1 for i, c in enumerate(closing) if c and (i == 0 or not closing[i - 1]))


def head_motion(
    rng: np.random.Generator,
    *,
    n_frames: int,
    fps: float,
    rest_translation: tuple[float, float, float],
    rotation_amplitude_rad: float,
    translation_amplitude_cm: float,
) -> FloatArray:
    """Smooth head poses ``(n_frames, 6)``: ``[t (cm), r (rotation vector)]`` around the rest
    translation, sums of slow sinusoids with random phases (0.1-0.6 Hz)."""
    t = np.arange(n_frames) / fps
    poses = np.zeros((n_frames, 6))
    poses[:, :3] = rest_translation
    for axis in range(6):
        amplitude = translation_amplitude_cm if axis < 3 else rotation_amplitude_rad
        if axis == 2:
            amplitude *= 0.5  # depth moves less than the image-plane directions
        for _ in range(2):
            freq = rng.uniform(0.1, 0.6)
            phase = rng.uniform(0.0, 2.0 * np.pi)
            poses[:, axis] += 0.5 * amplitude * (np.sin(2.0 * np.pi * freq * t + phase) - np.sin(phase))
    return poses
