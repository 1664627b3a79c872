"""Render the demo speaker and write its enrolment corpus (``docs/enrolment-corpus.md``).

Everything is deterministic from the seed. The corpus holds

``visemes``
    55 labelled postures (:func:`encoder.demo.speech.viseme_labels`), each with its 3D points in
    the head frame, a near-frontal head pose and one image; beads on every fleshpoint.
``headmotion``
    8 s at 25 fps of continuous speech with head motion (up to about 5 degrees and 1 cm),
    beads on every fleshpoint (the paper's validation setting, Fig. 5).
``teleconference``
    75 frames from a head-mounted camera: very small head motion, a few beads and none on the
    lips (the paper's teleconference setting, Fig. 7).

Each sequence frame stores the true 3D points of *all* model points, the pose, and as extras
the latent controls, the lip width and the lip aperture (cm). Images are Lambert-shaded renders
of a dense surface (four times the model's point density, smooth normals, 2x supersampling)
under a slowly drifting light, with sensor noise and JPEG compression.
"""

from __future__ import annotations

import os
import shutil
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
    "GENERATOR_VERSION",
    "DemoSpeaker",
    "ensure_demo_corpus",
    "generate_demo_corpus",
]

# Bump whenever the generated data change, so cached corpora are regenerated.
GENERATOR_VERSION = 1

DEMO_CAMERA = Intrinsics(width=640, height=480, fx=800.0, fy=800.0, cx=319.5, cy=239.5)
REST_TRANSLATION = (0.0, -2.0, 28.0)
BACKGROUND_RGB = (46.0, 48.0, 54.0)
# Eye separation, eye-nose separation and iris diameter: the demo mesh has no eyes (cm).
DEMO_FAPU_CM = {"ES0": 6.4, "ENS0": 3.1, "IRISD0": 1.15}


@dataclass(frozen=True, slots=True)
class DemoConfig:
    """What :func:`generate_demo_corpus` produces."""

    seed: int = 0
    speaker_id: str = "demo-a"
    fps: float = 25.0
    n_headmotion_frames: int = 200
    n_teleconference_frames: int = 75
    deformation_cm: float = 0.02
    noise_sigma: float = 1.5
    jpeg_quality: int = 90
    supersample: int = 2
    n_teleconference_beads: int = 14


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

    def __init__(self, seed: int = 0, *, intrinsics: Intrinsics = DEMO_CAMERA, supersample: int = 2) -> None:
        self.seed = seed
        self.intrinsics = intrinsics
        self.anatomy = face.FaceAnatomy.from_seed(seed)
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
            self._textures[beads] = face.face_texture(self.anatomy, bead_xy=xy, seed=self.seed)
        return self._textures[beads]

    def _get_renderer(self) -> MeshRenderer:
        if self._renderer is None:
            self._renderer = MeshRenderer(
                self.intrinsics, supersample=self.supersample, background=BACKGROUND_RGB
            )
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
        noise_sigma: float = 1.5,
    ) -> NDArray[np.uint8]:
        """One camera image ``(height, width, 3)`` uint8 RGB before compression.

        Lambert shading with a light that drifts slowly with ``time_s``, and Gaussian sensor
        noise of ``noise_sigma`` grey levels.
        """
        renderer = self._get_renderer()
        if self._current_texture != beads:
            renderer.set_texture(self.texture(beads))
            self._current_texture = beads
        head = face.articulate(self.anatomy, self.dense.points, controls, deformation=deformation)
        vertices = camera_from_head(head, translation=pose[:3], rotation=pose[3:])
        direction = (
            -0.35 + 0.08 * np.sin(2 * np.pi * time_s / 7.0),
            -0.45 + 0.06 * np.cos(2 * np.pi * time_s / 11.0),
            -0.82,
        )
        gain = 1.0 + 0.03 * np.sin(2 * np.pi * time_s / 5.0)
        lighting = Lighting(direction=direction, ambient=0.38 * gain, diffuse=0.72 * gain)
        image = renderer.render(vertices=vertices, lighting=lighting).image
        image = image + np.float32(noise_sigma) * rng.standard_normal(image.shape, dtype=np.float32)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def generate_demo_corpus(root: str | os.PathLike[str], config: DemoConfig | None = None) -> EnrolmentCorpus:
    """Generate the demo speaker's enrolment corpus into the new folder ``root``.

    Returns the corpus as read back (validated) from disk.
    """
    cfg = config or DemoConfig()
    rng = np.random.default_rng([cfg.seed, 2024])
    with DemoSpeaker(cfg.seed, supersample=cfg.supersample) as speaker:
        labels, viseme_controls = speech.viseme_controls(rng)
        few_beads = speaker.bead_points(few=cfg.n_teleconference_beads)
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
                "deformation_cm": cfg.deformation_cm,
                "control_names": list(face.CONTROL_NAMES),
                "viseme_controls": np.round(viseme_controls, 6).tolist(),
                "teleconference_beads": [int(i) for i in few_beads],
            },
            jpeg_quality=cfg.jpeg_quality,
        )
        try:
            indices = speaker.model.feature_points
            for k, (label, controls) in enumerate(zip(labels, viseme_controls, strict=True)):
                deformation = face.random_deformation(rng, amplitude_cm=cfg.deformation_cm)
                pose = np.concatenate(
                    [REST_TRANSLATION + rng.normal(0.0, 0.25, 3), rng.normal(0.0, 0.025, 3)]
                )
                points = speaker.model_shape(controls, deformation=deformation)
                image = speaker.render(
                    controls,
                    pose,
                    time_s=3.0 * k,
                    rng=rng,
                    deformation=deformation,
                    noise_sigma=cfg.noise_sigma,
                )
                writer.add_viseme(label=label, points=points, pose=pose, image=image)
            sequences = [
                ("headmotion", cfg.n_headmotion_frames, 0.09, 1.0, "all", None),
                ("teleconference", cfg.n_teleconference_frames, 0.008, 0.1, "few", few_beads),
            ]
            for name, n_frames, rot_amp, trans_amp, beads, marked in sequences:
                trajectory = speech.speech_trajectory(rng, n_frames=n_frames, fps=cfg.fps)
                poses = speech.head_motion(
                    rng,
                    n_frames=n_frames,
                    fps=cfg.fps,
                    rest_translation=REST_TRANSLATION,
                    rotation_amplitude_rad=rot_amp,
                    translation_amplitude_cm=trans_amp,
                )
                for i in range(n_frames):
                    deformation = face.random_deformation(rng, amplitude_cm=cfg.deformation_cm)
                    controls = trajectory.controls[i]
                    points = speaker.model_shape(controls, deformation=deformation)
                    image = speaker.render(
                        controls,
                        poses[i],
                        time_s=i / cfg.fps,
                        rng=rng,
                        beads=beads,
                        deformation=deformation,
                        noise_sigma=cfg.noise_sigma,
                    )
                    width, aperture = lip_measures(points, feature_points=indices)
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
            return writer.finish()
        except BaseException:
            writer.abort()
            raise


DEMO_SPEAKERS = {"demo-a": 0, "demo-b": 1}


def ensure_demo_corpus(data_dir: str | os.PathLike[str], speaker_id: str = "demo-a") -> EnrolmentCorpus:
    """The demo corpus of ``speaker_id`` under ``data_dir``, generated unless an up-to-date one
    (same :data:`GENERATOR_VERSION`) is already there."""
    if speaker_id not in DEMO_SPEAKERS:
        raise ValueError(f"unknown demo speaker {speaker_id!r}; choose from {sorted(DEMO_SPEAKERS)}")
    root = Path(data_dir) / speaker_id / "corpus"
    if root.exists():
        try:
            corpus = read_corpus(root, check_images=False)
            if corpus.generator.get("version") == GENERATOR_VERSION:
                return corpus
        except CorpusError:
            pass
        shutil.rmtree(root)
    return generate_demo_corpus(root, DemoConfig(seed=DEMO_SPEAKERS[speaker_id], speaker_id=speaker_id))
