"""Render the demo speakers and write their enrolment corpora (``docs/enrolment-corpus.md``).

Everything is deterministic from the seed. Two kinds of speaker:

- ``paper-a`` (:data:`DEMO_SPEAKERS`), the *classic* look the paper's experiments were run on:
  smooth skin, a flat background, beads on the fleshpoints (``beads="paper"``).
- The seeded *family* (:func:`family_config`) and the meeting's ``demo-a`` and ``demo-b``:
  bead-free, a photographic skin (:class:`~encoder.demo.face.SkinLook`: mottling, pores,
  wrinkles, folds, lip furrows, optional stubble), a skin tone across the published range,
  light within 30 degrees of frontal and 30 % of the reference intensity, a cluttered
  background, the camera at 24-32 cm, intensity-dependent sensor noise and JPEG quality 75-92.
  The family's seeds are split (:data:`FAMILY_DEV_SEEDS`, :data:`FAMILY_TEST_SEEDS`): tune
  only on the development speakers.

A classic corpus holds

``visemes``
    55 labelled postures (:func:`encoder.demo.speech.viseme_labels`), each with its 3D points in
    the head frame, a near-frontal head pose and one image; beads on every fleshpoint.
``headmotion``
    8 s at 25 fps of continuous speech with head motion (up to about 5 degrees and 1 cm),
    beads on every fleshpoint (the paper's validation setting, Fig. 5).
``teleconference``
    75 frames from a head-mounted camera: very small head motion, a few beads and none on the
    lips (the paper's teleconference setting, Fig. 7).

A family corpus holds the 55 visemes (bead-free, head poses within 4 degrees and 0.5 cm of the
rest pose) and ``conversation``: 10 s at 25 fps of speech with at least 10 lip closures and head
motion within 4 degrees and 0.5 cm, as a head-mounted camera sees it.

Each sequence frame stores the true 3D points of *all* model points, the pose, and as extras
the latent controls, the lip width and the lip aperture (cm). Images are Lambert-shaded renders
of a dense surface (four times the model's point density, smooth normals, 2x supersampling)
under a slowly drifting light, with sensor noise and JPEG compression.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from decoder.renderer import Lighting, MeshRenderer
from encoder.corpus import CorpusError, CorpusPoint, CorpusWriter, EnrolmentCorpus, read_corpus
from encoder.demo import face, speech
from encoder.metrics import lip_measures
from proto.camera import Intrinsics, camera_from_head

FloatArray = NDArray[np.float64]

__all__ = [
    "DEMO_CAMERA",
    "DEMO_SPEAKERS",
    "FAMILY_DEV_SEEDS",
    "FAMILY_TEST_SEEDS",
    "FAMILY_MEETING_SEEDS",
    "GENERATOR_VERSION",
    "DemoConfig",
    "DemoSpeaker",
    "demo_config",
    "ensure_demo_corpus",
    "family_config",
    "generate_demo_corpus",
]

# Bump whenever the generated data change, so cached corpora are regenerated. Version 2: the
# seeded bead-free family with the photographic look (the classic speakers are unchanged);
# version 3: family skin tones uniform in ITA over every class (version 2 lacked light skins).
GENERATOR_VERSION = 3

DEMO_CAMERA = Intrinsics(width=640, height=480, fx=800.0, fy=800.0, cx=319.5, cy=239.5)
REST_TRANSLATION = (0.0, -2.0, 28.0)
BACKGROUND_RGB = (46.0, 48.0, 54.0)
# Eye separation, eye-nose separation and iris diameter: the demo mesh has no eyes (cm).
DEMO_FAPU_CM = {"ES0": 6.4, "ENS0": 3.1, "IRISD0": 1.15}


@dataclass(frozen=True, slots=True)
class DemoConfig:
    """What :func:`generate_demo_corpus` produces.

    ``look="classic"`` is the paper-experiment speaker (``headmotion`` and ``teleconference``
    sequences, beads as the paper's with ``beads="paper"``: on every fleshpoint in the visemes and
    ``headmotion``, 14 away from the lips in ``teleconference``); ``look="photographic"`` is a
    family speaker (``conversation`` sequence, the scene drawn from the seed). ``beads="none"``
    renders no bead anywhere.
    """

    seed: int = 0
    speaker_id: str = "demo-a"
    fps: float = 25.0
    n_headmotion_frames: int = 200
    n_teleconference_frames: int = 75
    n_conversation_frames: int = 250
    deformation_cm: float = 0.02
    noise_sigma: float = 1.5
    jpeg_quality: int = 90
    supersample: int = 2
    n_teleconference_beads: int = 14
    beads: str = "none"
    look: str = "classic"

    def __post_init__(self) -> None:
        if self.beads not in ("none", "paper"):
            raise ValueError(f"beads: 'none' or 'paper', not {self.beads!r}")
        if self.look not in ("classic", "photographic"):
            raise ValueError(f"look: 'classic' or 'photographic', not {self.look!r}")

    def sequence_beads(self, sequence: str) -> str:
        """The bead texture (``"all"``, ``"few"``, ``"none"``) of a sequence's images."""
        if self.beads == "none":
            return "none"
        return "few" if sequence == "teleconference" else "all"

    @property
    def viseme_beads(self) -> str:
        return "none" if self.beads == "none" else "all"


@dataclass(frozen=True, slots=True)
class Scene:
    """How the camera sees a speaker: rest pose, light, background and sensor (per speaker)."""

    rest_translation: tuple[float, float, float]
    light_direction: tuple[float, float, float]
    light_gain: float
    background: NDArray[np.float32] | None  # (height, width, 3) RGB, or the flat BACKGROUND_RGB
    noise_a: float  # sensor noise variance a * I + b (grey levels squared)
    noise_b: float

    @classmethod
    def classic(cls, noise_sigma: float) -> Scene:
        return cls(REST_TRANSLATION, (-0.35, -0.45, -0.82), 1.0, None, 0.0, noise_sigma**2)

    @classmethod
    def for_family(cls, seed: int, intrinsics: Intrinsics) -> Scene:
        rng = np.random.default_rng([seed, 2026, 13])
        theta, phi = np.radians(rng.uniform(0.0, 30.0)), rng.uniform(0.0, 2.0 * np.pi)
        direction = (
            float(np.sin(theta) * np.cos(phi)),
            float(np.sin(theta) * np.sin(phi)),
            float(-np.cos(theta)),
        )
        return cls(
            rest_translation=(
                float(rng.uniform(-0.3, 0.3)),
                float(rng.uniform(-2.4, -1.6)),
                float(rng.uniform(24.0, 32.0)),
            ),
            light_direction=direction,
            light_gain=float(rng.uniform(0.7, 1.3)),
            background=cluttered_background(rng, intrinsics.width, intrinsics.height),
            noise_a=float(rng.uniform(0.01, 0.04)),
            noise_b=float(rng.uniform(0.5, 2.0)),
        )


def cluttered_background(rng: np.random.Generator, width: int, height: int) -> NDArray[np.float32]:
    """A room behind the speaker: a lit wall gradient, shelves, frames, objects and cables
    (rectangles, discs and lines in random colours), slightly out of focus, with grain."""
    import cv2

    ys = np.linspace(0.0, 1.0, height)[:, None, None]
    top, bottom = rng.uniform(60, 200, 3), rng.uniform(30, 160, 3)
    image = np.ascontiguousarray(
        np.broadcast_to(top * (1 - ys) + bottom * ys, (height, width, 3)), dtype=np.float32
    )
    for _ in range(int(rng.integers(18, 30))):
        colour = tuple(float(c) for c in rng.uniform(10, 245, 3))
        kind = rng.random()
        x0, y0 = int(rng.integers(-50, width)), int(rng.integers(-50, height))
        if kind < 0.5:
            x1, y1 = x0 + int(rng.integers(20, 260)), y0 + int(rng.integers(10, 200))
            cv2.rectangle(
                image, (x0, y0), (x1, y1), colour, -1 if rng.random() < 0.7 else int(rng.integers(2, 8))
            )
        elif kind < 0.8:
            cv2.circle(image, (x0, y0), int(rng.integers(8, 70)), colour, -1)
        else:
            x1, y1 = int(rng.integers(0, width)), int(rng.integers(0, height))
            cv2.line(image, (x0, y0), (x1, y1), colour, int(rng.integers(1, 6)))
    image = np.asarray(cv2.GaussianBlur(image, (0, 0), float(rng.uniform(1.0, 2.5))), dtype=np.float32)
    image += rng.normal(0.0, 3.0, image.shape).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.float32)


class DemoSpeaker:
    """The synthetic speaker: anatomy, model points, dense surface, textures and a camera.

    Parameters
    ----------
    seed
        Selects the anatomy (``0`` is the reference face ``demo-a``).
    intrinsics
        The camera.
    supersample
        Rendering supersampling factor.
    """

    def __init__(
        self,
        seed: int = 0,
        *,
        intrinsics: Intrinsics = DEMO_CAMERA,
        supersample: int = 2,
        look: str = "classic",
        noise_sigma: float = 1.5,
    ) -> None:
        self.seed = seed
        self.intrinsics = intrinsics
        photographic = look == "photographic"
        self.anatomy = face.FaceAnatomy.for_family(seed) if photographic else face.FaceAnatomy.from_seed(seed)
        self.skin = face.SkinLook.from_seed(seed) if photographic else None
        self.scene = Scene.for_family(seed, intrinsics) if photographic else Scene.classic(noise_sigma)
        self.model = face.model_points(self.anatomy)
        self.dense = face.dense_mesh(self.anatomy)
        self.supersample = supersample
        self._renderer: MeshRenderer | None = None
        self._textures: dict[str, NDArray[np.uint8]] = {}
        self._current_texture: str | None = None

    # -- ground truth --------------------------------------------------------------------------
    def model_shape(self, controls: FloatArray, *, deformation: FloatArray | None = None) -> FloatArray:
        """Head-frame model points ``(n_points, 3)`` for latent controls ``(6,)``."""
        return face.articulate(self.anatomy, self.model.points, controls, deformation=deformation)

    def corpus_points(self) -> list[CorpusPoint]:
        """Point annotations in corpus form."""
        fp_of = {i: label for label, i in self.model.feature_points.items()}
        groups_of: list[list[str]] = [[] for _ in self.model.names]
        for group, indices in sorted(self.model.groups.items()):
            for i in indices:
                groups_of[i].append(group)
        return [
            CorpusPoint(name=name, groups=tuple(groups_of[i]), feature_point=fp_of.get(i))
            for i, name in enumerate(self.model.names)
        ]

    def bead_points(self, *, few: int | None) -> NDArray[np.intp]:
        """Indices of fleshpoints carrying a bead: all of them, or ``few`` spread ones away from
        the lips (farthest-point sampling)."""
        flesh = np.array(self.model.groups["flesh"])
        if few is None:
            return flesh
        x, y = self.model.points.x[flesh], self.model.points.y[flesh]
        mouth_distance = np.hypot(x / (self.anatomy.mouth_half_width + 1.2), y / 1.6)
        candidates = flesh[mouth_distance > 1.0]
        xy = np.stack([self.model.points.x[candidates], self.model.points.y[candidates]], axis=1)
        chosen = [int(np.argmin(np.abs(xy[:, 0]) + np.abs(xy[:, 1] + 3.0)))]
        distance = np.linalg.norm(xy - xy[chosen[0]], axis=1)
        while len(chosen) < few:
            nxt = int(np.argmax(distance))
            chosen.append(nxt)
            distance = np.minimum(distance, np.linalg.norm(xy - xy[nxt], axis=1))
        return np.sort(candidates[chosen])

    # -- rendering -----------------------------------------------------------------------------
    def texture(self, beads: str, *, few: int = 14) -> NDArray[np.uint8]:
        """The albedo atlas with beads ``"all"``, ``"few"`` or ``"none"``."""
        if beads not in self._textures:
            if beads == "none":
                index = np.zeros(0, dtype=np.intp)
            else:
                index = self.bead_points(few=None if beads == "all" else few)
            xy = np.stack([self.model.points.x[index], self.model.points.y[index]], axis=1)
            self._textures[beads] = face.face_texture(
                self.anatomy, bead_xy=xy, seed=self.seed, look=self.skin
            )
        return self._textures[beads]

    def _get_renderer(self) -> MeshRenderer:
        if self._renderer is None:
            flat = BACKGROUND_RGB if self.scene.background is None else (0.0, 0.0, 0.0)
            self._renderer = MeshRenderer(self.intrinsics, supersample=self.supersample, background=flat)
            self._renderer.set_mesh(triangles=self.dense.triangles, uv=self.dense.uv)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> DemoSpeaker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def render(
        self,
        controls: FloatArray,
        pose: FloatArray,
        *,
        time_s: float,
        rng: np.random.Generator,
        beads: str = "all",
        deformation: FloatArray | None = None,
        noise: bool = True,
    ) -> NDArray[np.uint8]:
        """One camera image ``(height, width, 3)`` uint8 RGB before compression.

        Lambert shading with a light that drifts slowly with ``time_s`` around the scene's
        direction, the scene's background where the face does not cover, and Gaussian sensor
        noise of variance ``a I + b`` (the scene's; the classic speakers: a constant sigma);
        without ``noise`` the noise-free image (``rng`` unused: what ``make bench-quality``
        compares the delegate's sharpness with).
        """
        renderer = self._get_renderer()
        if self._current_texture != beads:
            renderer.set_texture(self.texture(beads))
            self._current_texture = beads
        head = face.articulate(self.anatomy, self.dense.points, controls, deformation=deformation)
        vertices = camera_from_head(head, translation=pose[:3], rotation=pose[3:])
        scene = self.scene
        lx, ly, lz = scene.light_direction
        direction = (
            lx + 0.08 * np.sin(2 * np.pi * time_s / 7.0),
            ly + 0.06 * np.cos(2 * np.pi * time_s / 11.0),
            lz,
        )
        gain = scene.light_gain * (1.0 + 0.03 * np.sin(2 * np.pi * time_s / 5.0))
        lighting = Lighting(direction=direction, ambient=0.38 * gain, diffuse=0.72 * gain)
        rendering = renderer.render(vertices=vertices, lighting=lighting)
        image = rendering.image
        if scene.background is not None:
            image = image + (1.0 - rendering.coverage)[..., None] * scene.background
        if noise:
            sigma = np.sqrt(scene.noise_b + scene.noise_a * np.clip(image, 0, 255))
            image = image + sigma.astype(np.float32) * rng.standard_normal(image.shape, dtype=np.float32)
        out: NDArray[np.uint8] = np.clip(np.rint(image), 0, 255).astype(np.uint8)
        return out


def _sequence_plan(cfg: DemoConfig) -> list[tuple[str, int, float, float]]:
    """``(name, frames, rotation amplitude rad, translation amplitude cm)`` of the sequences; the
    amplitudes are :func:`encoder.demo.speech.head_motion`'s (offsets reach about twice them)."""
    if cfg.look == "photographic":
        # A head-mounted camera: within 4 degrees and 0.5 cm of the rest pose.
        return [("conversation", cfg.n_conversation_frames, 0.5 * np.radians(4.0) * 0.95, 0.5 * 0.5 * 0.95)]
    return [
        ("headmotion", cfg.n_headmotion_frames, 0.09, 1.0),
        ("teleconference", cfg.n_teleconference_frames, 0.008, 0.1),
    ]


#: Lip closures a family ``conversation`` has at least (bilabial and labiodental targets).
MIN_CLOSURES = 10


def _trajectory(cfg: DemoConfig, rng: np.random.Generator, n_frames: int) -> speech.Trajectory:
    """Speech for a sequence; a family conversation is redrawn until it has ``MIN_CLOSURES``."""
    for _ in range(50):
        trajectory = speech.speech_trajectory(rng, n_frames=n_frames, fps=cfg.fps)
        if cfg.look == "classic" or n_frames < 100 or speech.count_closures(trajectory) >= MIN_CLOSURES:
            return trajectory
    raise RuntimeError("no conversation with enough lip closures in 50 draws")


def generate_demo_corpus(root: str | os.PathLike[str], config: DemoConfig | None = None) -> EnrolmentCorpus:
    """Generate a demo speaker's enrolment corpus into the new folder ``root``.

    Returns the corpus as read back (validated) from disk.
    """
    cfg = config or DemoConfig()
    rng = np.random.default_rng([cfg.seed, 2024])
    photographic = cfg.look == "photographic"
    with DemoSpeaker(
        cfg.seed, supersample=cfg.supersample, look=cfg.look, noise_sigma=cfg.noise_sigma
    ) as speaker:
        labels, viseme_controls = speech.viseme_controls(rng)
        few_beads = speaker.bead_points(few=cfg.n_teleconference_beads)
        rest = np.asarray(speaker.scene.rest_translation)
        jpeg_quality = (
            int(np.random.default_rng([cfg.seed, 2026, 17]).integers(75, 93))
            if photographic
            else cfg.jpeg_quality
        )
        writer = CorpusWriter(
            root,
            speaker_id=cfg.speaker_id,
            intrinsics=speaker.intrinsics,
            points=speaker.corpus_points(),
            triangles=speaker.model.triangles,
            uv=speaker.model.uv,
            fapu_cm=DEMO_FAPU_CM,
            generator={
                "name": "facecodec demo speaker",
                "version": GENERATOR_VERSION,
                "seed": cfg.seed,
                "look": cfg.look,
                "beads": cfg.beads,
                "deformation_cm": cfg.deformation_cm,
                "control_names": list(face.CONTROL_NAMES),
                "viseme_controls": np.round(viseme_controls, 6).tolist(),
                "teleconference_beads": [int(i) for i in few_beads],
                "jpeg_quality": jpeg_quality,
            },
            jpeg_quality=jpeg_quality,
        )
        try:
            _write_visemes(writer, speaker, cfg, rng, labels, viseme_controls, rest=rest)
            _write_sequences(writer, speaker, cfg, rng, few_beads, rest=rest)
            return writer.finish()
        except BaseException:
            writer.abort()
            raise


def _write_visemes(
    writer: CorpusWriter,
    speaker: DemoSpeaker,
    cfg: DemoConfig,
    rng: np.random.Generator,
    labels: Sequence[str],
    viseme_controls: NDArray[np.float64],
    *,
    rest: NDArray[np.float64],
) -> None:
    """The enrolment visemes, each at a pose near the rest pose (photographic: within 4 degrees
    and 0.5 cm), rendered and written in order (``rng`` drawn in a fixed order: the corpus is
    the seed's)."""
    photographic = cfg.look == "photographic"
    for k, (label, controls) in enumerate(zip(labels, viseme_controls, strict=True)):
        deformation = face.random_deformation(rng, amplitude_cm=cfg.deformation_cm)
        if photographic:  # enrolment poses perturbed within 4 degrees and 0.5 cm
            pose = np.concatenate(
                [
                    rest + rng.uniform(-0.5, 0.5, 3) / np.sqrt(3),
                    rng.uniform(-1.0, 1.0, 3) * np.radians(4.0) / np.sqrt(3),
                ]
            )
        else:
            pose = np.concatenate([rest + rng.normal(0.0, 0.25, 3), rng.normal(0.0, 0.025, 3)])
        points = speaker.model_shape(controls, deformation=deformation)
        image = speaker.render(
            controls, pose, time_s=3.0 * k, rng=rng, beads=cfg.viseme_beads, deformation=deformation
        )
        writer.add_viseme(label=label, points=points, pose=pose, image=image)


def _write_sequences(
    writer: CorpusWriter,
    speaker: DemoSpeaker,
    cfg: DemoConfig,
    rng: np.random.Generator,
    few_beads: NDArray[np.intp],
    *,
    rest: NDArray[np.float64],
) -> None:
    """The corpus sequences of ``cfg`` (``_sequence_plan``), frame by frame with their truth."""
    indices = speaker.model.feature_points
    for name, n_frames, rot_amp, trans_amp in _sequence_plan(cfg):
        if n_frames <= 0:
            continue
        beads = cfg.sequence_beads(name)
        marked = few_beads if beads == "few" else None
        trajectory = _trajectory(cfg, rng, n_frames)
        poses = speech.head_motion(
            rng,
            n_frames=n_frames,
            fps=cfg.fps,
            rest_translation=tuple(rest),
            rotation_amplitude_rad=rot_amp,
            translation_amplitude_cm=trans_amp,
        )
        for i in range(n_frames):
            deformation = face.random_deformation(rng, amplitude_cm=cfg.deformation_cm)
            controls = trajectory.controls[i]
            points = speaker.model_shape(controls, deformation=deformation)
            image = speaker.render(
                controls, poses[i], time_s=i / cfg.fps, rng=rng, beads=beads, deformation=deformation
            )
            width, _ = lip_measures(points, feature_points=indices)
            # GENERATOR_VERSION 3's extra, kept so that its corpora stay as they are: the
            # 3D distance 2.2-2.3 (the scored aperture is the signed vertical gap).
            aperture = float(np.linalg.norm(points[indices["2.3"]] - points[indices["2.2"]]))
            writer.add_frame(
                name,
                fps=cfg.fps,
                points=points,
                pose=poses[i],
                image=image,
                marked_points=None if marked is None else [int(j) for j in marked],
                extras={
                    "controls": controls,
                    "lip_width_cm": [width],
                    "lip_aperture_cm": [aperture],
                },
            )


#: The named demo speakers. ``demo-a`` and ``demo-b`` (``make demo``, the meeting benchmarks)
#: are bead-free with the family's photographic look (seeds 0 and 1, outside the dev/test
#: split), as people in a meeting are. ``paper-a`` is the classic beaded speaker of the paper's
#: experiments (``make bench-paper``, ``bench-tracker``, ``bench-geometry``, ``bench-bitrate``),
#: which keep their settings: ``headmotion`` and ``teleconference`` with the paper's beads.
DEMO_SPEAKERS: dict[str, DemoConfig] = {
    "demo-a": DemoConfig(seed=0, speaker_id="demo-a", look="photographic"),
    "demo-b": DemoConfig(seed=1, speaker_id="demo-b", look="photographic"),
    "paper-a": DemoConfig(seed=0, speaker_id="paper-a", beads="paper"),
}

#: The seeded family, split once and frozen with GENERATOR_VERSION 3. Development speakers may
#: be looked at and tuned on; test speakers are only measured (``make bench-speakers``). Any
#: change to the generator that changes their data must bump GENERATOR_VERSION and draw new
#: test seeds (replace FAMILY_TEST_SEEDS with seeds never used before). Used before, never to
#: be test seeds again: 5101-5106 (version 2).
FAMILY_DEV_SEEDS: tuple[int, ...] = (1001, 1002, 1003, 1004)
FAMILY_TEST_SEEDS: tuple[int, ...] = (5201, 5202, 5203, 5204, 5205, 5206)
#: More faces of the family for meetings of many different speakers (``meet-<seed>``; the
#: meeting benchmark's 16 speakers): neither tuned on nor a test set, since no tracker figure is
#: measured on them.
FAMILY_MEETING_SEEDS: tuple[int, ...] = (7001, 7002, 7003, 7004)


def family_config(seed: int, **overrides: object) -> DemoConfig:
    """The corpus of family speaker ``seed``: ``dev-<seed>``, ``test-<seed>`` or ``meet-<seed>``."""
    if seed in FAMILY_DEV_SEEDS:
        name = f"dev-{seed}"
    elif seed in FAMILY_TEST_SEEDS:
        name = f"test-{seed}"
    elif seed in FAMILY_MEETING_SEEDS:
        name = f"meet-{seed}"
    else:
        raise ValueError(
            f"seed {seed} is in none of FAMILY_DEV_SEEDS, FAMILY_TEST_SEEDS, FAMILY_MEETING_SEEDS"
        )
    return DemoConfig(seed=seed, speaker_id=name, beads="none", look="photographic", **overrides)  # type: ignore[arg-type]


def demo_config(speaker_id: str) -> DemoConfig:
    """The generator configuration of a demo speaker: ``demo-a``, ``demo-b``, ``dev-<seed>``,
    ``test-<seed>`` or ``meet-<seed>``."""
    if speaker_id in DEMO_SPEAKERS:
        return DEMO_SPEAKERS[speaker_id]
    kind, _, number = speaker_id.partition("-")
    sets = {"dev": FAMILY_DEV_SEEDS, "test": FAMILY_TEST_SEEDS, "meet": FAMILY_MEETING_SEEDS}
    if kind in sets and number.isdigit() and int(number) in sets[kind]:
        return family_config(int(number))
    family = [f"{kind}-{s}" for kind, seeds in sets.items() for s in seeds]
    raise ValueError(f"unknown demo speaker {speaker_id!r}; choose from {sorted(DEMO_SPEAKERS) + family}")


def ensure_demo_corpus(data_dir: str | os.PathLike[str], speaker_id: str = "demo-a") -> EnrolmentCorpus:
    """The demo corpus of ``speaker_id`` (see :func:`demo_config`) under ``data_dir``, generated
    unless an up-to-date one (same :data:`GENERATOR_VERSION`, seed, look and beads) is there."""
    config = demo_config(speaker_id)
    root = Path(data_dir) / speaker_id / "corpus"
    if root.exists():
        try:
            corpus = read_corpus(root, check_images=False)
            made = corpus.generator
            if (made.get("version"), made.get("seed"), made.get("look"), made.get("beads")) == (
                GENERATOR_VERSION,
                config.seed,
                config.look,
                config.beads,
            ):
                return corpus
        except CorpusError:
            pass
        shutil.rmtree(root)
    return generate_demo_corpus(root, config)
