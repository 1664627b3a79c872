"""`make bench-bitrate`: bytes per frame of the parameter stream -> results/bitrate.json.

The demo ``headmotion`` and ``teleconference`` sequences are tracked (tex_lin trained on the
enrolment visemes: the product setting; tracks are cached under the data folder) and encoded at
25 fps with a key frame every second:

- ``params``: parameter frames (alpha and pose) only;
- ``params_faps``: the same frames with the 29 jaw, lip and head FAPs (3-18, 48-50, 51-60) in the FAP section;
- ``ground_truth``: the same two encodings of the ground-truth parameters (least squares of the
  true points, true pose), as an extra entry.

``kbit_per_s`` is the payload; ``kbit_per_s_with_transport`` counts the bytes zenoh actually sends
for those messages, measured by a byte-counting TCP relay between a publisher and a subscriber
on loopback (TCP/IP headers excluded, estimated separately). Each message is sent after the
previous one arrived, so zenoh does not batch them (as at 25 fps). ``quantisation_rms_cm`` is the
RMS 3D error that quantisation adds to the reconstructed points (camera frame).

For comparison, ``h264`` encodes the same camera frames with libx264 (PyAV, benchmark only).
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import track_sequence
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from encoder.appearance.training import known_parameters, train_on_visemes
from encoder.corpus import CorpusSequence, EnrolmentCorpus, load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import rms_3d_error
from encoder.modelling.build import build_geometric_model
from encoder.tracking.tracker import Tracker
from proto.artifact import SpeakerModel
from proto.bits import RiceState, zigzag
from proto.fap import TRACKED_FAPS, faps_from_parameters
from proto.geometry import posed_shape
from proto.parameters import FaceParameters
from proto.quantisation import fap_predictor, quantise
from proto.sframe import Sealer, derive_key
from proto.signing import SIGN_PERIOD_S, FrameSigner
from proto.speaker import model_fap_mapping, quantisation_steps
from proto.stream import StreamDecoder, StreamEncoder
from transport.config import free_loopback_port, zenoh_config

FPS = 25.0
KEY_INTERVAL = 25
TCP_IP_HEADER_BYTES = 52  # IPv4 20 + TCP 20 + timestamp option 12, per segment


def tracked_parameters(
    corpus: EnrolmentCorpus, model: SpeakerModel, data_dir: Path, kind: str
) -> dict[str, np.ndarray]:
    cache = data_dir / corpus.speaker_id / "tracks" / f"{kind}_{model.version_id[:16]}.npz"
    if cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    v = corpus.visemes
    app = train_on_visemes(
        kind,
        model=model,
        images=[load_image(p) for p in v.image_paths],
        points=v.points,
        poses=v.poses,
        labels=v.labels,
    )
    alpha = known_parameters(model, v.points)
    start = FaceParameters.from_pose(alpha[v.labels.index("neutral")], v.poses.mean(axis=0))
    out = {}
    for seq in corpus.sequences:
        out[seq.name] = track_sequence(model, Tracker(model, app), seq, start)["params"]
        print(f"tracked {seq.name} with {kind}", flush=True)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **out)
    return out


def product_tracks(corpus: EnrolmentCorpus, data_dir: Path) -> tuple[SpeakerModel, dict[str, np.ndarray]]:
    """The product tracker's parameters (the enrolment build as the service runs it, with the
    gate's thresholds relaxed for the beaded paper speaker, and ``encoder.tracking.product.product_tracker``):
    cached under the data folder."""
    from speakers import PERMISSIVE

    from encoder.modelling.speaker import build_speaker_model
    from encoder.tracking.product import product_tracker

    model, _ = build_speaker_model(
        corpus, [load_image(p) for p in corpus.visemes.image_paths], thresholds=PERMISSIVE
    )
    cache = data_dir / corpus.speaker_id / "tracks" / f"product_{model.version_id[:16]}.npz"
    if cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            return model, {k: z[k] for k in z.files}
    out = {}
    for seq in corpus.sequences:
        run = track_sequence(model, product_tracker(model), seq)
        out[seq.name] = np.asarray(run["params"])
        out[f"{seq.name}_lost"] = np.asarray(run["lost"])
        print(f"tracked {seq.name} with the product tracker", flush=True)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **out)
    return model, out


def encode_stream(
    model: SpeakerModel, params: np.ndarray, *, with_faps: bool, version: int, step_scale: float = 1.0
) -> tuple[list[bytes], float]:
    """Encode per-frame ``[alpha, t, r]`` with the product's stream encoder (wire ``version``,
    the model's steps times ``step_scale``); also return the RMS 3D error that quantisation adds
    (encoder input against decoder reconstruction, camera frame, cm)."""
    steps = tuple(s * step_scale for s in quantisation_steps(model))
    mapping = model_fap_mapping(model)
    predictor = fap_predictor(mapping, steps)
    k = model.n_params
    encoder = StreamEncoder(
        model_id=bytes.fromhex(model.version_id[:16]),
        steps=steps,
        fps=FPS,
        key_interval_s=KEY_INTERVAL / FPS,
        fap_numbers=TRACKED_FAPS if with_faps else (),
        version=version,
        fap_predictor=predictor,
    )
    decoder = StreamDecoder(steps=steps, fap_predictor=predictor)
    t0 = 1_765_000_000_000_000
    frames, errors = [], []
    for i, p in enumerate(params):
        alpha, t, r = p[:k], p[k : k + 3], p[k + 3 :]
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=r) if with_faps else None
        data = encoder.encode(FaceParameters.from_vector(p), timestamp_us=t0 + int(i * 1e6 / FPS), faps=faps)
        frames.append(data)
        frame = decoder.decode(data)
        if frame is None:
            raise RuntimeError("the stream decoder lost the stream")
        exact = posed_shape(X0=model.X0, M_X=model.M_X, alpha=alpha, translation=t, rotation=r)
        q = frame.parameters
        rebuilt = posed_shape(
            X0=model.X0, M_X=model.M_X, alpha=q.alpha, translation=q.translation, rotation=q.rotation
        )
        errors.append(float(rms_3d_error(rebuilt, exact)))
    return frames, float(np.sqrt(np.mean(np.square(errors))))


class CountingRelay:
    """A TCP relay on 127.0.0.1 that forwards one connection to ``target`` and counts bytes."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.forward = 0
        self.backward = 0
        self.forward_reads = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        self.server.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=5)
            for src, dst, forward in ((client, upstream, True), (upstream, client, False)):
                t = threading.Thread(target=self._pump, args=(src, dst, forward), daemon=True)
                t.start()
                self._threads.append(t)

    def _pump(self, src: socket.socket, dst: socket.socket, forward: bool) -> None:
        src.settimeout(0.2)
        while not self._stop.is_set():
            try:
                chunk = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            with self._lock:
                if forward:
                    self.forward += len(chunk)
                    self.forward_reads += 1
                else:
                    self.backward += len(chunk)
            try:
                dst.sendall(chunk)
            except OSError:
                return

    def snapshot(self) -> tuple[int, int, int]:
        with self._lock:
            return self.forward, self.backward, self.forward_reads

    def close(self) -> None:
        self._stop.set()
        self.server.close()


def transport_bytes(frames: list[bytes]) -> dict[str, float]:
    import zenoh

    sub_port = free_loopback_port()
    relay = CountingRelay(sub_port)
    received: list[int] = []
    arrived = threading.Event()

    def on_sample(sample: Any) -> None:
        received.append(len(sample.payload))
        arrived.set()

    try:
        with zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{sub_port}"])) as sub_session:
            sub = sub_session.declare_subscriber("facecodec/bench/params", on_sample)
            with zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{relay.port}"])) as pub_session:
                pub = pub_session.declare_publisher("facecodec/bench/params")
                deadline = time.monotonic() + 10
                while not pub.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.01)
                time.sleep(0.2)
                f0, b0, r0 = relay.snapshot()
                for data in frames:
                    arrived.clear()
                    pub.put(data)
                    if not arrived.wait(2.0):
                        raise RuntimeError("a frame did not arrive within 2 s")
                time.sleep(0.1)
                f1, b1, r1 = relay.snapshot()
                pub.undeclare()
            sub.undeclare()
    finally:
        relay.close()
    n = len(frames)
    if len(received) != n:
        raise RuntimeError(f"received {len(received)} of {n} frames")
    return {
        "zenoh_bytes_per_frame": (f1 - f0) / n,
        "reverse_bytes_per_frame": (b1 - b0) / n,
        "tcp_segments_per_frame": (r1 - r0) / n,
    }


def ue_bits(u: int) -> int:
    return 2 * (u + 1).bit_length() - 1


def breakdown(model: SpeakerModel, params: np.ndarray) -> dict[str, Any]:
    """Where the bits of the predicted frames go, against the entropy of the first-order residuals
    (the lower bound of any code of them without a better predictor)."""
    steps = quantisation_steps(model)
    k = model.n_params
    q = np.array([quantise(FaceParameters.from_vector(p), steps=steps) for p in params])
    residuals = np.diff(q, axis=0)
    predicted = np.array([i % KEY_INTERVAL != 0 for i in range(1, len(q))])
    coded = np.zeros(residuals.shape[1])
    states = [RiceState() for _ in range(residuals.shape[1])]
    for i, row in enumerate(residuals):
        if not predicted[i]:
            states = [RiceState() for _ in range(residuals.shape[1])]
            continue
        for j, r in enumerate(row):
            u = zigzag(int(r))
            kk = states[j].k
            coded[j] += (u >> kk) + 1 + kk if (u >> kk) < 12 else 12 + ue_bits(u)
            states[j].update(u)
    n_p = int(predicted.sum())

    def entropy(x: np.ndarray) -> float:
        _, counts = np.unique(x, return_counts=True)
        prob = counts / counts.sum()
        return float(-(prob * np.log2(prob)).sum())

    second = q[2:] - 2 * q[1:-1] + q[:-2]

    names = [*model.parameter_names, "tx", "ty", "tz", "rx", "ry", "rz"]
    return {
        "predicted_header_bits_per_frame": {"v1": 8 + 3 + 6 + 1, "v2": 2 + 4 + 1 + 1},
        "coded_bits_per_frame": {n: round(float(c / n_p), 2) for n, c in zip(names, coded, strict=True)},
        "entropy_bits_per_frame": {
            n: round(entropy(residuals[predicted, j]), 2) for j, n in enumerate(names)
        },
        "alpha_bits_per_frame": round(float(coded[:k].sum() / n_p), 1),
        "pose_bits_per_frame": round(float(coded[k:].sum() / n_p), 1),
        "entropy_total_bits_per_frame": round(
            sum(entropy(residuals[predicted, j]) for j in range(len(names))), 1
        ),
        "entropy_second_order_total_bits_per_frame": round(
            sum(entropy(second[:, j]) for j in range(len(names))), 1
        ),
        "entropy_best_order_total_bits_per_frame": round(
            sum(min(entropy(residuals[predicted, j]), entropy(second[:, j])) for j in range(len(names))), 1
        ),
        "residual_std_steps": {
            n: round(float(residuals[predicted, j].std()), 2) for j, n in enumerate(names)
        },
    }


def sframe_overhead(frames: list[bytes]) -> dict[str, Any]:
    """What sealing end to end (SFrame, suite AES_128_CTR_HMAC_SHA256_32, ``proto/sframe.py``)
    adds per frame: header (config byte, KID, counter) and the 4-byte tag. Two points of a
    meeting: its start (epoch 0, slot 1: KID inline; counter from 0) and ten minutes in after
    three rotations (KID 3 * 256 + 1: 2 bytes; counter from 15,000: 2 bytes)."""
    key_expr = "facecodec/acme/rooms/standup/demo-a/params"
    out: dict[str, Any] = {}
    for label, kid, first in (("meeting_start", 1, 0), ("ten_minutes_three_rotations", 3 * 256 + 1, 15_000)):
        sealer = Sealer(derive_key(bytes(32), kid=kid), first_counter=first)
        sealed = [sealer.seal(f, metadata=key_expr.encode()) for f in frames]
        extra = (sum(map(len, sealed)) - sum(map(len, frames))) / len(frames)
        out[label] = {
            "overhead_bytes_per_frame": round(extra, 3),
            "overhead_bits_per_frame": round(8 * extra, 2),
            "overhead_kbit_per_s": round(8 * extra * FPS / 1000, 3),
            "sealed_kbit_per_s": round(8 * sum(map(len, sealed)) / (len(frames) / FPS) / 1000, 4),
        }
    out["suite"] = "AES_128_CTR_HMAC_SHA256_32 (RFC 9605, 0x0003)"
    out["signatures"] = signature_overhead(frames, key_expr=key_expr)
    return out


def signature_overhead(frames: list[bytes], *, key_expr: str) -> dict[str, Any]:
    """What sender signatures add (``proto/signing.py``): one Ed25519 signature message every
    SIGN_PERIOD_S over the sealed frames, at 25 fps with the FAP stream taking every other
    counter (as the encoder seals them), ten minutes in after three rotations (2-byte KID and
    counter). Payload, and zenoh's bytes for those messages through the counting relay."""
    signer = FrameSigner(Ed25519PrivateKey.generate(), key_expr=key_expr)
    sealer = Sealer(derive_key(bytes(32), kid=3 * 256 + 1), first_counter=15_000)
    messages: list[bytes] = []
    for i, frame in enumerate(frames):
        now = i / FPS
        sealed = sealer.seal(frame, metadata=key_expr.encode())
        sealer.counter += 1  # the FAP frame's counter
        messages += signer.add(sealed, now=now)
        if signer.due(now):
            messages.append(signer.sign(now))
    duration = len(frames) / FPS
    payload = sum(map(len, messages))
    zenoh = transport_bytes(messages)["zenoh_bytes_per_frame"] * len(messages)
    return {
        "period_s": SIGN_PERIOD_S,
        "messages_per_s": round(len(messages) / duration, 3),
        "bytes_per_message_mean": round(payload / len(messages), 2),
        "kbit_per_s": round(8 * payload / duration / 1000, 4),
        "kbit_per_s_with_transport": round(8 * zenoh / duration / 1000, 4),
        "target_kbit_per_s": 0.6,
    }


def summarise(frames: list[bytes], transport: dict[str, float], quant_rms: float) -> dict[str, Any]:
    n = len(frames)
    duration = n / FPS
    payload = sum(len(f) for f in frames)
    key = [len(f) for i, f in enumerate(frames) if i % KEY_INTERVAL == 0]
    predicted = [len(f) for i, f in enumerate(frames) if i % KEY_INTERVAL != 0]
    zenoh_bytes = transport["zenoh_bytes_per_frame"] * n
    return {
        "bytes_per_frame_mean": round(payload / n, 3),
        "key_frame_bytes_mean": round(float(np.mean(key)), 2),
        "predicted_frame_bytes_mean": round(float(np.mean(predicted)), 3) if predicted else None,
        "kbit_per_s": round(8 * payload / duration / 1000, 4),
        "kbit_per_s_with_transport": round(8 * zenoh_bytes / duration / 1000, 4),
        "zenoh_overhead_bytes_per_frame": round(transport["zenoh_bytes_per_frame"] - payload / n, 2),
        "tcp_ip_header_bytes_per_frame_estimate": round(
            TCP_IP_HEADER_BYTES * transport["tcp_segments_per_frame"], 1
        ),
        "kbit_per_s_with_transport_and_tcp_ip": round(
            8
            * (zenoh_bytes + TCP_IP_HEADER_BYTES * transport["tcp_segments_per_frame"] * n)
            / duration
            / 1000,
            3,
        ),
        "reverse_bytes_per_frame": round(transport["reverse_bytes_per_frame"], 2),
        "quantisation_rms_cm": round(quant_rms, 5),
        "frames": n,
        "sframe": sframe_overhead(frames),
    }


def h264_kbit_per_s(seq: CorpusSequence, crf: int) -> float:
    import io

    import av

    buffer = io.BytesIO()
    container = av.open(buffer, "w", format="mp4")
    stream = container.add_stream(
        "libx264", rate=int(FPS), options={"crf": str(crf), "preset": "veryfast", "tune": "zerolatency"}
    )
    first = load_image(seq.frame_paths[0])
    stream.width, stream.height, stream.pix_fmt = first.shape[1], first.shape[0], "yuv420p"
    total = 0
    for path in seq.frame_paths:
        for packet in stream.encode(av.VideoFrame.from_ndarray(load_image(path), format="rgb24")):
            total += packet.size
            container.mux(packet)
    for packet in stream.encode():
        total += packet.size
        container.mux(packet)
    container.close()
    return round(8 * total / (seq.n_frames / FPS) / 1000, 1)


STEP_SCALES = (0.5, 0.71, 1.0, 1.41, 2.0, 2.83, 4.0)


def rate_distortion(model: SpeakerModel, params: np.ndarray) -> dict[str, list[dict[str, float]]]:
    out: dict[str, list[dict[str, float]]] = {}
    for version in (1, 2):
        points = []
        for scale in STEP_SCALES:
            frames, quant = encode_stream(model, params, with_faps=False, version=version, step_scale=scale)
            kbit = 8 * sum(len(f) for f in frames) / (len(frames) / FPS) / 1000
            points.append(
                {"step_scale": scale, "kbit_per_s": round(kbit, 4), "quantisation_rms_cm": round(quant, 5)}
            )
        out[f"v{version}"] = points
    return out


def plot_rate_distortion(curves: dict[str, dict[str, list[dict[str, float]]]], path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=100)
    styles = {"v1": "--", "v2": "-"}
    for label, by_version in curves.items():
        for version, points in by_version.items():
            ax.plot(
                [p["quantisation_rms_cm"] * 10 for p in points],
                [p["kbit_per_s"] for p in points],
                styles[version],
                marker="o",
                markersize=3,
                label=f"{label}, {version}",
            )
    ax.axvline(0.05, color="grey", lw=0.8)
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.text(0.052, ax.get_ylim()[1] * 0.95, "0.005 cm budget", fontsize=7, va="top")
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%.2f"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xticks([0.025, 0.05, 0.1, 0.2])
    ax.set_xlabel("quantisation RMS over all model points (mm)")
    ax.set_ylabel("payload (kbit/s, 25 fps, key frame every 1 s)")
    ax.set_title("headmotion: rate against quantisation error (model steps x 0.5 to 4)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/bitrate.json"))
    parser.add_argument("--plot", type=Path, default=Path("results/bitrate_rd.png"))
    parser.add_argument("--speaker", default="paper-a")  # the demo speaker of headmotion and teleconference
    parser.add_argument("--tracker-model", default="tex_lin")
    args = parser.parse_args()
    corpus = ensure_demo_corpus(args.data, args.speaker)
    model, _ = build_geometric_model(corpus)
    tex_tracks = tracked_parameters(corpus, model, args.data, args.tracker_model)
    product_model, product = product_tracks(corpus, args.data)
    result: dict[str, Any] = {}
    curves: dict[str, dict[str, list[dict[str, float]]]] = {}
    for seq in corpus.sequences:
        truth = np.hstack([known_parameters(model, seq.points), seq.poses])
        # The product model is the same geometry (build_geometric_model inside the enrolment
        # build), so every stream is coded with one model's steps.
        assert np.allclose(product_model.M_X, model.M_X)
        entry: dict[str, Any] = {}
        inputs = {
            "product_tracker": product[seq.name],
            "tex_lin": tex_tracks[seq.name],
            "ground_truth": truth,
        }
        for label, params in inputs.items():
            block: dict[str, Any] = {}
            for version in (1, 2):
                for name, with_faps in (("params", False), ("params_faps", True)):
                    frames, quant = encode_stream(model, params, with_faps=with_faps, version=version)
                    block[f"v{version}_{name}"] = summarise(frames, transport_bytes(frames), quant)
            block["breakdown"] = breakdown(model, params)
            entry[label] = block
        lost = product[f"{seq.name}_lost"]
        entry["product_tracker"]["lost_frames"] = int(np.sum(lost))
        entry["keyframe_interval_s"] = KEY_INTERVAL / FPS
        try:
            entry["h264_kbit_per_s"] = {f"crf{c}": h264_kbit_per_s(seq, c) for c in (23, 30, 36)}
        except ImportError:
            entry["h264_kbit_per_s"] = None
        result[seq.name] = entry
        if seq.name == "headmotion":
            curves = {
                "product tracker": rate_distortion(model, product[seq.name]),
                "ground truth": rate_distortion(model, truth),
            }
    result["rate_distortion_headmotion"] = curves
    result["targets"] = {
        "v2_params_kbit_per_s": 1.0,
        "v2_params_faps_kbit_per_s": 2.0,
        "quantisation_rms_cm": 0.005,
    }
    result["mpeg4_fap_reference_kbit_per_s"] = 2.0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    plot_rate_distortion(curves, args.plot)
    lines = []
    for s in ("headmotion", "teleconference"):
        for label in ("product_tracker", "tex_lin", "ground_truth"):
            b = result[s][label]
            rate = {
                k: b[k]["kbit_per_s"] for k in ("v1_params", "v2_params", "v1_params_faps", "v2_params_faps")
            }
            lines.append(
                f"{s}/{label}: v1 {rate['v1_params']:.2f} v2 {rate['v2_params']:.2f} kbit/s "
                f"(FAPs v1 {rate['v1_params_faps']:.2f} v2 {rate['v2_params_faps']:.2f}), "
                f"quantisation {b['v2_params']['quantisation_rms_cm']:.4f} cm; sealed (SFrame) v2 "
                f"{b['v2_params']['sframe']['meeting_start']['sealed_kbit_per_s']:.2f} kbit/s, +"
                f"{b['v2_params']['sframe']['meeting_start']['overhead_bits_per_frame']:.0f} bits/frame; "
                f"signatures +{b['v2_params']['sframe']['signatures']['kbit_per_s']:.3f} kbit/s"
            )
    print("bitrate:\n  " + "\n  ".join(lines) + f"\n-> {args.out}, {args.plot}")


if __name__ == "__main__":
    main()
