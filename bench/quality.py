"""`make bench-quality`: how the delegate looks, measured as a codec is -> results/quality.json.

Speakers: the family's 6 test speakers, the outside generator's 100-105 (``../shared/outside``;
they have a real mouth interior) and demo-a, each enrolled as the service does
(``build_speaker_model``), then its 250-frame ``conversation``:

- **true** parameters: the oracle's ``alpha`` (least squares of the true points) and the true pose;
- **tracked** parameters: the encoder's stream tracker (``product_tracker``), as published.

The delegate is the product's decoder path (:class:`decoder.delegate.DelegateRenderer`) at the
camera's resolution, over a pure green tile background, compared with the camera frame:

- **face region**: the delegate's mesh at the true parameters, rendered, its holes (the open
  mouth) filled, eroded by 3 px; the same mask for the delegate and for the video codecs;
- **mouth region**: the bounding box of the true lip points;
- PSNR and SSIM on luma (BT.601), SSIM as scikit-image's ``structural_similarity(
  gaussian_weights=True, sigma=1.5, data_range=255)``, its map averaged over the region;
- **mouth error**: on frames with a true aperture of at least 0.4 cm, the mean CIEDE2000 between
  the camera and the delegate inside the true inner-lip polygon, and the mouth pixels within
  Delta E 10 of the tile's green (none is the target);
- **sharpness ratio**: the power in the 2-8 px band (spatial frequencies 1/8 to 1/2 cycle per
  pixel, Hann-windowed FFT) of a cheek patch, delegate at the true parameters over the family
  generator's noise-free, JPEG-free render of the same frame (family speakers and demo-a; the
  outside generator has no such render). The camera frame's ratio is given beside it.

``before`` is today's delegate as it was before issue 24 (the tracking texture ``tex_lin``, no
mouth interior), on the same frames; ``after`` is the shipped one.

Video codecs on the same camera frames (the first ``--codec-frames``), full 640x480 and cropped to
the face's bounding box: x264 (PyAV, preset medium, ``tune=zerolatency``, keyint 25, CRF sweep
18-51) and AV1 (PyAV's ``libsvtav1``, preset 8, keyint 25, CRF sweep), face-region SSIM at each
bitrate, key frames counted, and the bitrate each needs to reach the delegate's face-region SSIM
(at the tracked parameters, on the same frames), as a ratio to the delegate's wire bitrate: the
v2 parameter stream with its FAP section, sealed (SFrame), with the sender signatures; also with
the model download amortised over a 10-minute meeting.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from _common import OUTSIDE_TEST_SEEDS, ensure_outside_corpus, track_sequence
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from numpy.typing import NDArray
from skimage.color import deltaE_ciede2000, rgb2lab
from skimage.metrics import structural_similarity
from speakers import PERMISSIVE

from decoder.delegate import TEXTURE_SIZE, DelegateRenderer
from decoder.renderer import MeshRenderer
from encoder.appearance.texture import signed_areas
from encoder.appearance.training import known_parameters
from encoder.corpus import CorpusSequence, EnrolmentCorpus, load_image
from encoder.demo.generate import FAMILY_TEST_SEEDS, DemoSpeaker, demo_config, ensure_demo_corpus
from encoder.metrics import lip_measures, oracle_floor
from encoder.modelling.speaker import build_speaker_model
from encoder.tracking.product import product_tracker
from proto.artifact import SpeakerModel, artifact_from_bytes, artifact_to_bytes
from proto.camera import camera_from_head, project_points
from proto.contact import lip_contact_pairs
from proto.fap import ROTATION_FAPS, TRACKED_FAPS, faps_from_parameters
from proto.geometry import delegate_shape
from proto.mouth import inner_lip_ring
from proto.parameters import FaceParameters
from proto.sframe import Sealer, derive_key
from proto.signing import FrameSigner
from proto.speaker import model_fap_mapping, model_fap_predictor, quantisation_steps
from proto.stream import StreamEncoder
from proto.texture_slot import TEXTURE_KINDS, parse_texture_slot

# SVT-AV1 prints its configuration at every encoder's start unless told errors only.
os.environ.setdefault("SVT_LOG", "1")

GREEN = (0.0, 255.0, 0.0)
ERODE_PX = 3
OPEN_CM = 0.4
NEAR_GREEN_DE = 10.0
CHEEK_PATCH = 32
BAND_PX = (2.0, 8.0)
MEETING_S = 600.0
X264_CRF = (18, 23, 28, 33, 38, 43, 48, 51)
AV1_CRF = (24, 32, 40, 46, 52, 57, 61, 63)
#: The delegate of today's product (``after``) and before issue 24 (``before``).
VARIANTS = {
    "after": {},
    "before": {"texture_slots": TEXTURE_KINDS, "mouth_interior": False, "smooth_outline": False},
}
THRESHOLDS = {
    "face_ssim_true_min": 0.90,
    "face_ssim_tracked_gap_max": 0.03,
    "sharpness_ratio": (0.8, 1.2),
    "mouth_error_vs_before_max": 1 / 3,
    "x264_bitrate_ratio_min": 30.0,
}
FPS = 25.0
F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


# ---------------------------------------------------------------------------------------------
# Image measures


def luma(rgb: NDArray[Any]) -> F64:
    """BT.601 luma of an RGB image, float, 0-255."""
    x = np.asarray(rgb, dtype=np.float64)
    return 0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]


def box_of(mask: NDArray[np.bool_], *, margin: int) -> tuple[slice, slice]:
    """The bounding box of ``mask`` grown by ``margin`` px, clipped to the image."""
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    return (
        slice(max(int(ys.min()) - margin, 0), min(int(ys.max()) + margin + 1, h)),
        slice(max(int(xs.min()) - margin, 0), min(int(xs.max()) + margin + 1, w)),
    )


def region_scores(reference: F64, image: F64, mask: NDArray[np.bool_]) -> tuple[float, float]:
    """PSNR (dB) and mean SSIM of luma images inside ``mask``. SSIM's map is computed on the
    mask's box grown by 8 px (the Gaussian window reaches 5 px: inside the box the map is the
    whole image's)."""
    box = box_of(mask, margin=8)
    ssim_map = structural_similarity(
        reference[box], image[box], gaussian_weights=True, sigma=1.5, data_range=255, full=True
    )[1]
    inside = mask[box]
    mse = float(np.mean((reference[box][inside] - image[box][inside]) ** 2))
    psnr = 10.0 * np.log10(255.0**2 / max(mse, 1e-12))
    return psnr, float(ssim_map[inside].mean())


def band_power(patch: F64) -> float:
    """Power of a luma patch in the 2-8 px band (Hann window, mean removed), per pixel."""
    n = patch.shape[0]
    window = np.outer(np.hanning(n), np.hanning(n))
    spectrum = np.abs(np.fft.fft2((patch - patch.mean()) * window)) ** 2
    f = np.fft.fftfreq(n)
    radius = np.hypot(*np.meshgrid(f, f, indexing="ij"))
    band = (radius >= 1.0 / BAND_PX[1]) & (radius <= 1.0 / BAND_PX[0])
    return float(spectrum[band].sum() / n**2)


def green_distance(rgb: U8) -> F64:
    """CIEDE2000 of each pixel from the tile's pure green."""
    green = rgb2lab(np.array([[GREEN]], dtype=np.float64) / 255.0)
    lab = rgb2lab(np.asarray(rgb, dtype=np.float64) / 255.0)
    return np.asarray(deltaE_ciede2000(lab, np.broadcast_to(green, lab.shape)), dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# The regions of one frame, from the true parameters and the true points


@dataclass(frozen=True)
class Regions:
    face: NDArray[np.bool_]  # the true mesh's mask, holes filled, eroded
    mouth: NDArray[np.bool_]  # the lips' bounding box
    inner: NDArray[np.bool_]  # the true inner-lip polygon
    cheek: tuple[slice, slice] | None  # a cheek patch inside the face region


class RegionMaker:
    """The regions of :class:`Regions`, rendered with the one renderer (coverage of the
    delegate's mesh at the true parameters)."""

    def __init__(self, model: SpeakerModel) -> None:
        self.model = model
        self.contact = lip_contact_pairs(X0=model.X0, point_groups=model.point_groups)
        self.renderer = MeshRenderer(model.intrinsics)
        self.renderer.set_mesh(triangles=model.triangles, uv=model.uv)
        self.renderer.set_texture(np.full((4, 4, 3), 255, dtype=np.uint8))
        groups = model.point_groups
        self.lips = np.array(
            sorted({i for g, ids in groups.items() if "lip" in g for i in ids}), dtype=np.intp
        )
        self.ring = inner_lip_ring(model.X0, groups)
        cheeks = np.array(sorted(groups.get("cheeks", groups.get("cheek", ()))), dtype=np.intp)
        x0 = np.asarray(model.X0)
        self.cheek_sides = [cheeks[x0[cheeks, 0] < 0], cheeks[x0[cheeks, 0] >= 0]] if cheeks.size else []
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ERODE_PX + 1, 2 * ERODE_PX + 1))

    def close(self) -> None:
        self.renderer.close()

    def __call__(self, true: FaceParameters, points_head: F64, pose: F64) -> Regions:
        model, intr = self.model, self.model.intrinsics
        shape = delegate_shape(model, true.alpha, contact=self.contact)
        vertices = camera_from_head(shape, translation=true.translation, rotation=true.rotation)
        covered = (self.renderer.render(vertices=vertices).coverage > 0.5).astype(np.uint8)
        # Fill the holes (the open mouth): what the border's flood fill does not reach.
        outside = np.pad(1 - covered, 1, constant_values=1)
        cv2.floodFill(outside, None, (0, 0), 2)
        filled = (outside[1:-1, 1:-1] != 2).astype(np.uint8)
        face = cv2.erode(filled, self.kernel).astype(bool)
        truth = project_points(camera_from_head(points_head, translation=pose[:3], rotation=pose[3:]), intr)
        mouth = np.zeros_like(face)
        x0, y0 = np.floor(truth[self.lips].min(axis=0)).astype(int)
        x1, y1 = np.ceil(truth[self.lips].max(axis=0)).astype(int)
        mouth[max(y0, 0) : max(y1 + 1, 0), max(x0, 0) : max(x1 + 1, 0)] = True
        inner = np.zeros(face.shape, dtype=np.uint8)
        if self.ring.size >= 3:
            cv2.fillPoly(inner, [np.round(truth[self.ring]).astype(np.int32)], 1)
        return Regions(
            face=face, mouth=mouth & face, inner=inner.astype(bool), cheek=self._cheek(truth, face)
        )

    def _cheek(self, truth: F64, face: NDArray[np.bool_]) -> tuple[slice, slice] | None:
        """A CHEEK_PATCH square centred on a cheek's projected centroid, wholly in the face
        region (the side that fits; ``None`` when neither does)."""
        half = CHEEK_PATCH // 2
        for side in self.cheek_sides:
            cx, cy = np.round(truth[side].mean(axis=0)).astype(int)
            box = (slice(cy - half, cy + half), slice(cx - half, cx + half))
            if (
                cy - half >= 0
                and cx - half >= 0
                and face[box].shape == (CHEEK_PATCH, CHEEK_PATCH)
                and face[box].all()
            ):
                return box
        return None


# ---------------------------------------------------------------------------------------------
# One speaker


def source_digest() -> str:
    """A digest of the product's sources that a model or a track depends on (the cache key)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for package in ("encoder", "proto"):
        for path in sorted((root / package).rglob("*.py")):
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def enrol_and_track(
    corpus: EnrolmentCorpus, seq: CorpusSequence, cache: Path
) -> tuple[SpeakerModel, F64, float]:
    """The speaker model, the tracked ``[alpha, t, r]`` ``(n_frames, k + 6)`` and the build's
    seconds, cached under ``cache`` by the product's source digest."""
    key = cache / f"{corpus.speaker_id}-{source_digest()}"
    if (key / "model.zip").is_file() and (key / "tracked.npy").is_file():
        model = artifact_from_bytes((key / "model.zip").read_bytes())
        meta = json.loads((key / "meta.json").read_text())
        return model, np.load(key / "tracked.npy", allow_pickle=False), float(meta["build_s"])
    images = [load_image(p) for p in corpus.visemes.image_paths]
    t0 = time.perf_counter()
    model, _ = build_speaker_model(corpus, images, thresholds=PERMISSIVE)
    build_s = time.perf_counter() - t0
    tracked = track_sequence(model, product_tracker(model), seq)["params"]
    key.mkdir(parents=True, exist_ok=True)
    (key / "model.zip").write_bytes(artifact_to_bytes(model))
    np.save(key / "tracked.npy", tracked, allow_pickle=False)
    (key / "meta.json").write_text(json.dumps({"build_s": build_s}))
    return model, tracked, build_s


def clean_renders(corpus: EnrolmentCorpus, seq: CorpusSequence, frames: list[int]) -> dict[int, U8] | None:
    """The family generator's noise-free, JPEG-free renders of ``frames`` (its controls, pose
    and light at the frame's time; the per-frame 0.02 cm deformation is not replayed), or
    ``None`` for a speaker of another generator."""
    made = corpus.generator
    if made.get("name") != "facecodec demo speaker" or "controls" not in seq.extras:
        return None
    cfg = demo_config(corpus.speaker_id)
    rng = np.random.default_rng(0)
    out = {}
    with DemoSpeaker(
        cfg.seed, supersample=cfg.supersample, look=cfg.look, noise_sigma=cfg.noise_sigma
    ) as speaker:
        for f in frames:
            controls = np.asarray(seq.extras["controls"][f], dtype=np.float64)
            out[f] = speaker.render(
                controls,
                np.asarray(seq.poses[f]),
                time_s=f / cfg.fps,
                rng=rng,
                beads=cfg.sequence_beads(seq.name),
                noise=False,
            )
    return out


def wire_kbit_per_s(model: SpeakerModel, params: F64) -> dict[str, float]:
    """The delegate's wire bitrate as the encoder publishes it (``encoder.process``: v2 frames
    with the FAP section, a key frame a second), sealed (SFrame, ten minutes into a meeting: 2-byte
    KID and counter), with the sender signature messages; payload bytes, kbit/s at 25 fps."""
    mapping = model_fap_mapping(model)
    numbers = tuple(n for n in TRACKED_FAPS if n in mapping.numbers or n in ROTATION_FAPS)
    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8],
        steps=quantisation_steps(model),
        fps=FPS,
        key_interval_s=1.0,
        fap_numbers=numbers,
        version=2,
        fap_predictor=model_fap_predictor(model),
    )
    frames = []
    for i, vector in enumerate(params):
        p = FaceParameters.from_vector(vector)
        faps = faps_from_parameters(mapping, alpha=p.alpha, rotation=p.rotation)
        frames.append(stream.encode(p, timestamp_us=1_765_000_000_000_000 + round(i * 1e6 / FPS), faps=faps))
    key_expr = f"facecodec/acme/rooms/standup/{model.speaker_id}/params"
    sealer = Sealer(derive_key(bytes(32), kid=3 * 256 + 1), first_counter=15_000)
    signer = FrameSigner(Ed25519PrivateKey.generate(), key_expr=key_expr)
    sealed_bytes, signature_bytes = 0, 0
    for i, frame in enumerate(frames):
        now = i / FPS
        sealed = sealer.seal(frame, metadata=key_expr.encode())
        sealed_bytes += len(sealed)
        signature_bytes += sum(map(len, signer.add(sealed, now=now)))
        if signer.due(now):
            signature_bytes += len(signer.sign(now))
    duration = len(frames) / FPS
    return {
        "frames_kbit_per_s": round(8 * sum(map(len, frames)) / duration / 1000, 3),
        "sealed_kbit_per_s": round(8 * sealed_bytes / duration / 1000, 3),
        "sealed_signed_kbit_per_s": round(8 * (sealed_bytes + signature_bytes) / duration / 1000, 3),
    }


def texels_per_pixel(model: SpeakerModel, texture_kind: str | None, true: FaceParameters) -> dict[str, float]:
    """Texture sampling against the camera's on the visible face, for a full-size delegate
    painted with ``texture_kind``: per front-facing triangle, its area in texels of the base
    texture (and of the detail image) over its area in camera pixels (median and p10 over
    triangles, weighted by pixel area); and the appearance samples per camera pixel."""
    slot = (
        None
        if texture_kind is None
        else parse_texture_slot(
            model.appearance[texture_kind], n_triangles=len(model.triangles), n_params=model.n_params
        )
    )
    size = 0 if slot is None else TEXTURE_SIZE
    detail = 0 if slot is None or slot.detail is None else slot.detail.shape[0]
    shape = delegate_shape(model, true.alpha)
    xy = project_points(
        camera_from_head(shape, translation=true.translation, rotation=true.rotation), model.intrinsics
    )
    tri = np.asarray(model.triangles)
    pixels = np.abs(signed_areas(xy, tri))
    front = pixels > 0.5
    texels = np.abs(signed_areas(np.asarray(model.uv, dtype=np.float64), tri)) * size**2
    ratio = texels[front] / pixels[front]
    order = np.argsort(ratio)
    cumulative = np.cumsum(pixels[front][order]) / pixels[front].sum()

    def quantile(q: float, scale: float = 1.0) -> float:
        return round(float(ratio[order][np.searchsorted(cumulative, q)] * scale), 3)

    detail_scale = (detail / size) ** 2 if size else 0.0
    samples = 0 if slot is None else slot.I0.shape[0]
    return {
        "detail_size": detail,
        "detail_texels_per_pixel_median": quantile(0.5, detail_scale),
        "detail_texels_per_pixel_p10": quantile(0.1, detail_scale),
        "texture_size": size,
        "texels_per_pixel_median": quantile(0.5),
        "texels_per_pixel_p10": quantile(0.1),
        "samples_per_pixel": round(samples / float(pixels[front].sum()), 3),
    }


def measure_delegate(
    model: SpeakerModel,
    seq: CorpusSequence,
    images: list[U8],
    regions: list[Regions],
    params: dict[str, list[FaceParameters]],
    clean: dict[int, U8] | None,
) -> dict[str, Any]:
    """Per variant and parameter set, the per-frame measures (lists over frames)."""
    apertures = [lip_measures(p, feature_points=model.feature_points)[1] for p in seq.points]
    out: dict[str, Any] = {}
    for variant, options in VARIANTS.items():
        with DelegateRenderer(model, background=GREEN, **options) as renderer:
            for which, plist in params.items():
                rows: dict[str, list[float]] = {
                    k: [] for k in ("face_psnr", "face_ssim", "mouth_psnr", "mouth_ssim")
                }
                rows |= {
                    "luma_offset": [],
                    "mouth_de": [],
                    "near_green": [],
                    "mouth_pixels": [],
                    "sharpness": [],
                    "camera_sharpness": [],
                }
                for f, (image, reg, p) in enumerate(zip(images, regions, plist, strict=True)):
                    shown = renderer.render(p)
                    cam_y, del_y = luma(image), luma(shown)
                    rows["luma_offset"].append(float(np.mean(cam_y[reg.face]) - np.mean(del_y[reg.face])))
                    for region, mask in (("face", reg.face), ("mouth", reg.mouth)):
                        psnr, ssim = region_scores(cam_y, del_y, mask)
                        rows[f"{region}_psnr"].append(psnr)
                        rows[f"{region}_ssim"].append(ssim)
                    if apertures[f] >= OPEN_CM and reg.inner.any():
                        box = box_of(reg.inner, margin=0)
                        inside = reg.inner[box]
                        lab_cam = rgb2lab(image[box].astype(np.float64) / 255.0)
                        lab_del = rgb2lab(shown[box].astype(np.float64) / 255.0)
                        rows["mouth_de"].append(float(deltaE_ciede2000(lab_cam, lab_del)[inside].mean()))
                        rows["near_green"].append(
                            int((green_distance(shown[box])[inside] < NEAR_GREEN_DE).sum())
                        )
                        rows["mouth_pixels"].append(int(inside.sum()))
                    if clean is not None and f in clean and reg.cheek is not None:
                        reference = band_power(luma(clean[f])[reg.cheek])
                        rows["sharpness"].append(band_power(del_y[reg.cheek]) / reference)
                        rows["camera_sharpness"].append(band_power(cam_y[reg.cheek]) / reference)
                out.setdefault(variant, {})[which] = rows
            if variant == "after":
                out["texture"] = texels_per_pixel(model, renderer.texture_kind, params["true"][0])
    return out


# ---------------------------------------------------------------------------------------------
# Video codecs


def codec_frames(
    images: list[U8], *, codec: str, crf: int, crop: tuple[slice, slice] | None
) -> tuple[list[U8], int, int]:
    """Encode and decode ``images`` (cropped to ``crop``) at 25 fps with key frames every 25:
    the decoded frames, the total bytes and the key frames."""
    import av

    frames = [np.ascontiguousarray(im[crop] if crop is not None else im) for im in images]
    h, w = frames[0].shape[:2]
    buffer = io.BytesIO()
    container = av.open(buffer, "w", format="matroska")
    if codec == "x264":
        options = {
            "crf": str(crf),
            "preset": "medium",
            "tune": "zerolatency",
            "x264-params": "keyint=25:min-keyint=25",
        }
        stream = container.add_stream("libx264", rate=int(FPS), options=options)
    else:
        stream = container.add_stream("libsvtav1", rate=int(FPS), options={"crf": str(crf), "preset": "8"})
        stream.codec_context.gop_size = 25
    stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
    stream.codec_context.thread_count = 1
    packets: list[Any] = []
    for image in frames:
        packets += stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24"))
    packets += stream.encode()
    total = sum(p.size for p in packets)
    keys = sum(1 for p in packets if p.is_keyframe)
    for p in packets:
        container.mux(p)
    container.close()
    decoded = []
    with av.open(io.BytesIO(buffer.getvalue()), "r") as reader:
        for frame in reader.decode(video=0):
            decoded.append(frame.to_ndarray(format="rgb24"))
    if len(decoded) != len(frames):
        raise RuntimeError(f"{codec} crf {crf}: {len(decoded)} frames decoded of {len(frames)}")
    return decoded, total, keys


def codec_sweep(
    images: list[U8], regions: list[Regions], *, crop: tuple[slice, slice] | None
) -> dict[str, Any]:
    """Face-region SSIM and bitrate of x264 and AV1 at each CRF on these frames."""
    out: dict[str, Any] = {}
    refs = [luma(im) for im in images]
    for codec, crfs in (("x264", X264_CRF), ("av1", AV1_CRF)):
        points = []
        for crf in crfs:
            decoded, total, keys = codec_frames(images, codec=codec, crf=crf, crop=crop)
            ssims = []
            for ref, dec, reg in zip(refs, decoded, regions, strict=True):
                face = reg.face[crop] if crop is not None else reg.face
                ssims.append(region_scores(ref[crop] if crop is not None else ref, luma(dec), face)[1])
            kbit = 8 * total / (len(images) / FPS) / 1000
            points.append(
                {
                    "crf": crf,
                    "kbit_per_s": round(kbit, 2),
                    "face_ssim": round(float(np.mean(ssims)), 4),
                    "key_frames": keys,
                }
            )
        out[codec] = points
    return out


def bitrate_for(points: list[dict[str, Any]], target: float) -> dict[str, Any]:
    """The bitrate a codec needs for face SSIM ``target``: linear in log bitrate between the two
    sweep points around it; a bound when the sweep does not reach it."""
    ordered = sorted(points, key=lambda p: p["kbit_per_s"])
    rates = [p["kbit_per_s"] for p in ordered]
    ssims = [p["face_ssim"] for p in ordered]
    if ssims[0] >= target:
        return {
            "kbit_per_s": rates[0],
            "bound": "at most (the lowest bitrate of the sweep already reaches it)",
        }
    for k in range(len(rates) - 1):
        (r0, s0), (r1, s1) = (rates[k], ssims[k]), (rates[k + 1], ssims[k + 1])
        if s0 < target <= s1:
            w = (target - s0) / (s1 - s0)
            return {
                "kbit_per_s": round(float(np.exp((1 - w) * np.log(r0) + w * np.log(r1))), 2),
                "bound": None,
            }
    return {"kbit_per_s": rates[-1], "bound": "more than (the sweep does not reach it)"}


# ---------------------------------------------------------------------------------------------


def speakers(args: argparse.Namespace) -> Iterator[tuple[str, EnrolmentCorpus]]:
    chosen = [("family", f"test-{s}") for s in FAMILY_TEST_SEEDS]
    chosen += [("outside", f"outside-{s}") for s in OUTSIDE_TEST_SEEDS] + [("demo", "demo-a")]
    if args.speakers:
        chosen = [c for c in chosen if c[1] in args.speakers]
    for source, name in chosen:
        if source == "outside":
            yield source, ensure_outside_corpus(args.data, int(name.split("-")[1]))
        else:
            yield source, ensure_demo_corpus(args.data, name)


def summarise(rows: dict[str, list[float]]) -> dict[str, Any]:
    def mean(key: str, digits: int = 4) -> float | None:
        return round(float(np.mean(rows[key])), digits) if rows[key] else None

    return {
        "face_psnr_db": mean("face_psnr", 2),
        "face_ssim": mean("face_ssim"),
        "mouth_psnr_db": mean("mouth_psnr", 2),
        "mouth_ssim": mean("mouth_ssim"),
        "mouth_ciede2000": mean("mouth_de", 2),
        "open_frames": len(rows["mouth_de"]),
        "mouth_pixels_near_green": int(np.sum(rows["near_green"])) if rows["near_green"] else 0,
        "mouth_pixels_measured": int(np.sum(rows["mouth_pixels"])) if rows["mouth_pixels"] else 0,
        "sharpness_ratio": mean("sharpness", 3),
        "camera_sharpness_ratio": mean("camera_sharpness", 3),
        "face_ssim_p10": round(float(np.percentile(rows["face_ssim"], 10)), 4),
        "face_luma_offset_mean": mean("luma_offset", 2),
    }


def jpeg_profile(clean: dict[int, U8], regions: list[Regions], quality: int) -> dict[str, Any]:
    """What the corpus's JPEG leaves of the noise-free render's cheek grain: the 2-8 px band's
    power after a round trip at the corpus's quality, over the noise-free power, and the part of
    it that is still the render's (1 - power of the difference / power of the render)."""
    kept, power = [], []
    for f, image in clean.items():
        box = regions[f].cheek
        if box is None:
            continue
        ok, buffer = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        round_trip = cv2.imdecode(buffer, cv2.IMREAD_COLOR)[..., ::-1]
        reference, after = luma(image)[box], luma(round_trip)[box]
        power.append(band_power(after) / band_power(reference))
        kept.append(1.0 - band_power(after - reference) / band_power(reference))
    return {
        "jpeg_quality": quality,
        "band_power_ratio": round(float(np.mean(power)), 3) if power else None,
        "band_power_still_the_render": round(float(np.mean(kept)), 3) if kept else None,
    }


def floor_profile(model: SpeakerModel, seq: CorpusSequence, ssim: list[float]) -> dict[str, Any]:
    """The oracle floor on the measured frames, and how the face SSIM at the true parameters
    follows it (Spearman's rank correlation over frames)."""
    from scipy.stats import spearmanr

    n = len(ssim)
    floor, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points[:n], poses=seq.poses[:n])
    rho = spearmanr(floor, ssim).statistic
    return {
        "oracle_floor_cm_mean": round(float(np.mean(floor)), 4),
        "ssim_vs_floor_spearman": round(float(rho), 3),
    }


def comparison_row(
    model: SpeakerModel, image: U8, regions: Regions, parameters: FaceParameters, *, label: str
) -> U8:
    """Camera | before issue 24 | today's delegate at the true parameters, cropped to the face,
    half size, with the speaker's name: one row of ``results/quality-frames.png``."""
    shown = [image]
    for options in (VARIANTS["before"], VARIANTS["after"]):
        with DelegateRenderer(model, background=GREEN, **options) as renderer:
            shown.append(renderer.render(parameters))
    ys, xs = box_of(regions.face, margin=24)
    row = np.hstack(
        [cv2.resize(x[ys, xs], None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA) for x in shown]
    )
    cv2.putText(row, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    out: U8 = np.ascontiguousarray(row)
    return out


def measure_speaker(source: str, corpus: EnrolmentCorpus, args: argparse.Namespace) -> dict[str, Any]:
    seq = corpus.sequence("conversation")
    model, tracked, build_s = enrol_and_track(corpus, seq, args.data / "quality-cache")
    alpha_true = known_parameters(model, seq.points)
    n = min(len(seq.frame_paths), args.frames or len(seq.frame_paths))
    params = {
        "true": [FaceParameters.from_pose(alpha_true[f], seq.poses[f]) for f in range(n)],
        "tracked": [FaceParameters.from_vector(tracked[f]) for f in range(n)],
    }
    images = [load_image(p) for p in seq.frame_paths[:n]]
    maker = RegionMaker(model)
    try:
        regions = [maker(params["true"][f], seq.points[f], seq.poses[f]) for f in range(n)]
    finally:
        maker.close()
    clean = clean_renders(corpus, seq, list(range(0, n, args.sharpness_every)))
    if args.figure is not None and source not in args.drawn:  # one row per source
        args.drawn.add(source)
        apertures = [lip_measures(p, feature_points=model.feature_points)[1] for p in seq.points[:n]]
        f = int(np.argmax(apertures))
        args.rows.append(
            comparison_row(model, images[f], regions[f], params["true"][f], label=f"{corpus.speaker_id} {f}")
        )
    t0 = time.perf_counter()
    measured = measure_delegate(model, seq, images, regions, params, clean)
    render_s = time.perf_counter() - t0
    m = min(args.codec_frames, n)
    union = np.logical_or.reduce([r.face for r in regions[:m]])
    ys, xs = box_of(union, margin=8)
    # Even sides for 4:2:0.
    crop = (
        slice(ys.start, ys.start + 2 * ((ys.stop - ys.start) // 2)),
        slice(xs.start, xs.start + 2 * ((xs.stop - xs.start) // 2)),
    )
    wire = wire_kbit_per_s(model, tracked[:n])
    artifact_bytes = len(artifact_to_bytes(model))
    amortised = wire["sealed_signed_kbit_per_s"] + 8 * artifact_bytes / MEETING_S / 1000
    entry: dict[str, Any] = {
        "source": source,
        "frames": n,
        "build_s": round(build_s, 1),
        "render_and_measure_s": round(render_s, 1),
        "artifact_bytes": artifact_bytes,
        "wire": wire | {"with_model_over_10_min_kbit_per_s": round(amortised, 3)},
        "texture": measured.pop("texture"),
        "floor": floor_profile(model, seq, measured["after"]["true"]["face_ssim"]),
        "jpeg": None
        if clean is None
        else jpeg_profile(clean, regions, int(corpus.generator.get("jpeg_quality", 90))),
        "delegate": {v: {w: summarise(rows) for w, rows in by.items()} for v, by in measured.items()},
    }
    # The codecs on the first m frames, against the shipped delegate on the same frames.
    tracked_ssim = float(np.mean(measured["after"]["tracked"]["face_ssim"][:m]))
    true_ssim = float(np.mean(measured["after"]["true"]["face_ssim"][:m]))
    codecs: dict[str, Any] = {
        "frames": m,
        "delegate_face_ssim_tracked": round(tracked_ssim, 4),
        "crop": [crop[1].start, crop[0].start, crop[1].stop - crop[1].start, crop[0].stop - crop[0].start],
    }
    for label, where in (("full", None), ("face_crop", crop)):
        sweep = codec_sweep(images[:m], regions[:m], crop=where)
        for codec, points in sweep.items():
            need = bitrate_for(points, tracked_ssim)
            codecs.setdefault(label, {})[codec] = {
                "sweep": points,
                "needed_for_delegate_ssim": need,
                "ratio_to_delegate": round(need["kbit_per_s"] / wire["sealed_signed_kbit_per_s"], 1),
                "ratio_with_model_download": round(need["kbit_per_s"] / amortised, 1),
                "needed_for_true_ssim": bitrate_for(points, true_ssim),
            }
    entry["codecs"] = codecs
    return entry


def aggregate(per_speaker: dict[str, Any]) -> dict[str, Any]:
    """Per source, the medians and worst cases the README's table shows, and the targets."""
    out: dict[str, Any] = {}
    by_source: dict[str, list[dict[str, Any]]] = {}
    for entry in per_speaker.values():
        by_source.setdefault(entry["source"], []).append(entry)
    for source, entries in by_source.items():
        row: dict[str, Any] = {"speakers": len(entries)}
        for variant in VARIANTS:
            for which in ("true", "tracked"):
                vals = [e["delegate"][variant][which] for e in entries]
                for key in ("face_ssim", "face_psnr_db", "mouth_ssim", "mouth_ciede2000", "sharpness_ratio"):
                    got = [v[key] for v in vals if v[key] is not None]
                    if got:
                        row[f"{variant}_{which}_{key}_median"] = round(float(np.median(got)), 4)
                        row[f"{variant}_{which}_{key}_min"] = round(float(np.min(got)), 4)
                        row[f"{variant}_{which}_{key}_max"] = round(float(np.max(got)), 4)
                row[f"{variant}_{which}_mouth_pixels_near_green"] = int(
                    sum(v["mouth_pixels_near_green"] for v in vals)
                )
        for label in ("full", "face_crop"):
            for codec in ("x264", "av1"):
                ratios = [e["codecs"][label][codec]["ratio_to_delegate"] for e in entries]
                row[f"{codec}_{label}_ratio_median"] = round(float(np.median(ratios)), 1)
                row[f"{codec}_{label}_ratio_min"] = round(float(np.min(ratios)), 1)
        out[source] = row
    return out


def targets(per_speaker: dict[str, Any]) -> dict[str, Any]:
    """Issue 24's "Done when" figures, each with its worst speaker and whether it is met."""
    after = {n: e["delegate"]["after"] for n, e in per_speaker.items()}
    before = {n: e["delegate"]["before"] for n, e in per_speaker.items()}
    ssim_true = {n: a["true"]["face_ssim"] for n, a in after.items()}
    gap = {n: round(a["true"]["face_ssim"] - a["tracked"]["face_ssim"], 4) for n, a in after.items()}
    sharp = {
        n: a["true"]["sharpness_ratio"] for n, a in after.items() if a["true"]["sharpness_ratio"] is not None
    }
    mouth = {
        n: round(a["true"]["mouth_ciede2000"] / before[n]["true"]["mouth_ciede2000"], 3)
        for n, a in after.items()
        if a["true"]["mouth_ciede2000"] is not None and before[n]["true"]["mouth_ciede2000"]
    }
    green = {n: a["true"]["mouth_pixels_near_green"] for n, a in after.items()}
    x264 = {n: e["codecs"]["full"]["x264"]["ratio_to_delegate"] for n, e in per_speaker.items()}
    low, high = THRESHOLDS["sharpness_ratio"]

    def worst(values: dict[str, Any], *, low_is_bad: bool) -> dict[str, Any]:
        if not values:
            return {"speaker": None, "value": None}
        name = (min if low_is_bad else max)(values, key=lambda k: values[k])
        return {"speaker": name, "value": values[name]}

    return {
        "face_ssim_true_at_least_0.90": worst(ssim_true, low_is_bad=True)
        | {"met": min(ssim_true.values()) >= THRESHOLDS["face_ssim_true_min"]},
        "tracked_within_0.03_of_true": worst(gap, low_is_bad=False)
        | {"met": max(gap.values()) <= THRESHOLDS["face_ssim_tracked_gap_max"]},
        "sharpness_ratio_0.8_to_1.2": {
            "min": min(sharp.values(), default=None),
            "max": max(sharp.values(), default=None),
            "met": bool(sharp) and all(low <= v <= high for v in sharp.values()),
        },
        "mouth_error_at_most_a_third_of_before": worst(mouth, low_is_bad=False)
        | {"met": bool(mouth) and max(mouth.values()) <= THRESHOLDS["mouth_error_vs_before_max"]},
        "no_mouth_pixel_near_green": {"pixels": int(sum(green.values())), "met": sum(green.values()) == 0},
        "x264_at_least_30x_the_delegate": worst(x264, low_is_bad=True)
        | {"met": min(x264.values()) >= THRESHOLDS["x264_bitrate_ratio_min"]},
    }


def table(per_speaker: dict[str, Any]) -> str:
    """The README's table: one row per speaker."""
    columns = [
        "speaker",
        "face SSIM true: before / after",
        "tracked",
        "face PSNR true (dB)",
        "mouth SSIM true",
        "mouth CIEDE2000 before / after (px near green)",
        "sharpness (camera)",
        "oracle floor (cm), SSIM-floor rank corr.",
        "x264 / AV1 for the delegate's SSIM, x its bitrate: 640x480",
        "face crop",
        "x264 with the model download",
    ]
    head = "| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|\n"
    rows = []
    for name, e in per_speaker.items():
        b, a = e["delegate"]["before"]["true"], e["delegate"]["after"]["true"]
        c = e["codecs"]

        def ratio(label: str, codec: str, c: dict[str, Any] = c) -> str:
            entry = c[label][codec]
            bound = entry["needed_for_delegate_ssim"]["bound"]
            mark = "<=" if bound and bound.startswith("at most") else ">" if bound else ""
            return f"{mark}{entry['ratio_to_delegate']}"

        green = f"{b['mouth_pixels_near_green']} / {a['mouth_pixels_near_green']}"
        mouth = (
            "-"
            if a["mouth_ciede2000"] is None
            else f"{b['mouth_ciede2000']} / {a['mouth_ciede2000']} ({green})"
        )
        sharp = (
            "-" if a["sharpness_ratio"] is None else f"{a['sharpness_ratio']} ({a['camera_sharpness_ratio']})"
        )
        cells = [
            name,
            f"{b['face_ssim']:.3f} / {a['face_ssim']:.3f}",
            f"{e['delegate']['after']['tracked']['face_ssim']:.3f}",
            f"{a['face_psnr_db']}",
            f"{a['mouth_ssim']:.3f}",
            mouth,
            sharp,
            f"{e['floor']['oracle_floor_cm_mean']}, {e['floor']['ssim_vs_floor_spearman']}",
            f"{ratio('full', 'x264')} / {ratio('full', 'av1')}",
            f"{ratio('face_crop', 'x264')} / {ratio('face_crop', 'av1')}",
            f"{c['full']['x264']['ratio_with_model_download']}",
        ]
        rows.append("| " + " | ".join(cells) + " |")
    return head + "\n".join(rows) + "\n"


def plot(per_speaker: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sources = sorted({e["source"] for e in per_speaker.values()})
    fig, axes = plt.subplots(1, len(sources), figsize=(5 * len(sources), 4), squeeze=False, sharey=True)
    styles = {
        ("x264", "full"): "C0-",
        ("x264", "face_crop"): "C0--",
        ("av1", "full"): "C1-",
        ("av1", "face_crop"): "C1--",
    }
    for ax, source in zip(axes[0], sources, strict=True):
        for e in per_speaker.values():
            if e["source"] != source:
                continue
            for (codec, label), style in styles.items():
                pts = e["codecs"][label][codec]["sweep"]
                ax.plot(
                    [p["kbit_per_s"] for p in pts], [p["face_ssim"] for p in pts], style, lw=0.8, alpha=0.6
                )
            ax.plot(
                [e["wire"]["sealed_signed_kbit_per_s"]],
                [e["codecs"]["delegate_face_ssim_tracked"]],
                "k*",
                ms=9,
            )
        ax.set_xscale("log")
        ax.set_title(f"{source}: face-region SSIM against bitrate")
        ax.set_xlabel("kbit/s (log)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("face-region SSIM (luma)")
    handles = [plt.Line2D([], [], color=s[:2], ls=s[2:]) for s in styles.values()]
    handles.append(plt.Line2D([], [], color="k", marker="*", ls=""))
    labels = [
        "x264 640x480",
        "x264 face crop",
        "AV1 640x480",
        "AV1 face crop",
        "delegate (tracked), sealed+signed",
    ]
    axes[0][-1].legend(handles, labels, fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/quality.json"))
    parser.add_argument("--plot", type=Path, default=Path("results/quality.png"))
    parser.add_argument("--speakers", nargs="*", help="only these (e.g. test-5201 outside-100 demo-a)")
    parser.add_argument("--frames", type=int, help="only the first N frames of each conversation")
    parser.add_argument("--codec-frames", type=int, default=100, help="frames the video codecs encode")
    parser.add_argument("--sharpness-every", type=int, default=10, help="a clean render every N frames")
    parser.add_argument("--table", type=Path, default=Path("results/quality.md"))
    parser.add_argument("--from-json", action="store_true", help="only the table and plot of --out")
    parser.add_argument(
        "--figure",
        type=Path,
        help="camera | before | after at the widest-open frame of each source's first speaker",
    )
    args = parser.parse_args()
    args.rows, args.drawn = [], set()
    if args.from_json:
        result = json.loads(args.out.read_text())
        result["targets"] = targets(result["speakers"])
        args.out.write_text(json.dumps(result, indent=1))
        write_outputs(result, args)
        return 0
    cv2.setNumThreads(1)
    started = time.monotonic()
    per_speaker: dict[str, Any] = {}
    for source, corpus in speakers(args):
        per_speaker[corpus.speaker_id] = measure_speaker(source, corpus, args)
        print(
            f"{corpus.speaker_id}: {json.dumps(per_speaker[corpus.speaker_id]['delegate']['after'])}",
            flush=True,
        )
    result = {
        "method": __doc__,
        "thresholds": THRESHOLDS,
        "targets": targets(per_speaker),
        "summary": aggregate(per_speaker),
        "speakers": per_speaker,
        "seconds": round(time.monotonic() - started, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    write_outputs(result, args)
    if args.figure is not None and args.rows:
        width = max(r.shape[1] for r in args.rows)
        rows = [
            cv2.copyMakeBorder(r, 0, 4, 0, width - r.shape[1], cv2.BORDER_CONSTANT, value=0)
            for r in args.rows
        ]
        cv2.imwrite(str(args.figure), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
    return 0


def write_outputs(result: dict[str, Any], args: argparse.Namespace) -> None:
    """The plot, the markdown table, and the targets on stdout."""
    plot(result["speakers"], args.plot)
    args.table.write_text(table(result["speakers"]))
    print(json.dumps(result["targets"], indent=1))


if __name__ == "__main__":
    sys.exit(main())
