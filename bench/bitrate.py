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

from decoder.geometry import posed_shape
from decoder.transport import free_loopback_port, zenoh_config
from encoder.appearance.training import known_parameters, train_on_visemes
from encoder.corpus import CorpusSequence, EnrolmentCorpus, load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.metrics import rms_3d_error
from encoder.tracking.tracker import FaceParameters, Tracker
from proto.artifact import SpeakerModel
from proto.bits import RiceState, zigzag
from proto.fap import TRACKED_FAPS, fap_mapping, faps_from_parameters
from proto.quantisation import dequantise, quantisation_steps, quantise
from proto.stream import StreamEncoder
from service.modelling.build import build_geometric_model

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


def encode_stream(model: SpeakerModel, params: np.ndarray, *, with_faps: bool) -> tuple[list[bytes], float]:
    """Encode per-frame ``[alpha, t, r]`` with the product's stream encoder; also return the RMS
    3D error that quantisation adds (camera frame, cm)."""
    steps = quantisation_steps(model)
    mapping = fap_mapping(
        X0=model.X0,
        M_X=model.M_X,
        feature_points=model.feature_points,
        neutral_alpha=np.asarray(model.metadata["neutral_alpha"]),
        given_fapu_cm=model.fapu_cm,
    )
    k = model.n_params
    encoder = StreamEncoder(
        model_id=bytes.fromhex(model.version_id[:16]),
        steps=steps,
        fps=FPS,
        key_interval_s=KEY_INTERVAL / FPS,
        fap_numbers=TRACKED_FAPS if with_faps else (),
    )
    t0 = 1_765_000_000_000_000
    frames, errors = [], []
    for i, p in enumerate(params):
        alpha, t, r = p[:k], p[k : k + 3], p[k + 3 :]
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=r) if with_faps else None
        frames.append(
            encoder.encode(
                alpha=alpha, translation=t, rotation=r, timestamp_us=t0 + int(i * 1e6 / FPS), faps=faps
            )
        )
        a, tq, rq = dequantise(quantise(alpha=alpha, translation=t, rotation=r, steps=steps), steps)
        exact = posed_shape(X0=model.X0, M_X=model.M_X, alpha=alpha, translation=t, rotation=r)
        rebuilt = posed_shape(X0=model.X0, M_X=model.M_X, alpha=a, translation=tq, rotation=rq)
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


def breakdown(model: SpeakerModel, params: np.ndarray, *, with_faps: bool) -> dict[str, Any]:
    """Where the bits of the predicted frames go, against the entropy of the first-order residuals
    (the lower bound of any code of them without a better predictor)."""
    steps = quantisation_steps(model)
    k = model.n_params
    q = np.array(
        [quantise(alpha=p[:k], translation=p[k : k + 3], rotation=p[k + 3 :], steps=steps) for p in params]
    )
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

    names = [*model.parameter_names, "tx", "ty", "tz", "rx", "ry", "rz"]
    return {
        "predicted_header_bits_per_frame": 8 + 3 + 6 + 1,
        "coded_bits_per_frame": {n: round(float(c / n_p), 2) for n, c in zip(names, coded, strict=True)},
        "entropy_bits_per_frame": {
            n: round(entropy(residuals[predicted, j]), 2) for j, n in enumerate(names)
        },
        "alpha_bits_per_frame": round(float(coded[:k].sum() / n_p), 1),
        "pose_bits_per_frame": round(float(coded[k:].sum() / n_p), 1),
        "entropy_total_bits_per_frame": round(
            sum(entropy(residuals[predicted, j]) for j in range(len(names))), 1
        ),
        "residual_std_steps": {
            n: round(float(residuals[predicted, j].std()), 2) for j, n in enumerate(names)
        },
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


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/bitrate.json"))
    parser.add_argument("--speaker", default="paper-a")  # the paper's beaded setting
    parser.add_argument("--tracker-model", default="tex_lin")
    args = parser.parse_args()
    corpus = ensure_demo_corpus(args.data, args.speaker)
    model, _ = build_geometric_model(corpus)
    tracks = tracked_parameters(corpus, model, args.data, args.tracker_model)
    result: dict[str, Any] = {}
    for seq in corpus.sequences:
        truth = np.hstack([known_parameters(model, seq.points), seq.poses])
        entry: dict[str, Any] = {}
        for label, params in (("tracked", tracks[seq.name]), ("ground_truth", truth)):
            block = {}
            for name, with_faps in (("params", False), ("params_faps", True)):
                frames, quant = encode_stream(model, params, with_faps=with_faps)
                block[name] = summarise(frames, transport_bytes(frames), quant)
                block["quantisation_rms_cm"] = block[name]["quantisation_rms_cm"]
            block["breakdown"] = breakdown(model, params, with_faps=False)
            if label == "tracked":
                entry.update(block)
            else:
                entry["ground_truth"] = block
        entry["keyframe_interval_s"] = KEY_INTERVAL / FPS
        entry["tracker_model"] = args.tracker_model
        try:
            entry["h264_kbit_per_s"] = {f"crf{c}": h264_kbit_per_s(seq, c) for c in (23, 30, 36)}
        except ImportError:
            entry["h264_kbit_per_s"] = None
        result[seq.name] = entry
    result["mpeg4_fap_reference_kbit_per_s"] = 2.0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(
        "bitrate: "
        + ", ".join(
            f"{s} params {result[s]['params']['kbit_per_s']:.2f} kbit/s "
            f"(+zenoh {result[s]['params']['kbit_per_s_with_transport']:.2f}), "
            f"with FAPs {result[s]['params_faps']['kbit_per_s']:.2f}, "
            f"quantisation {result[s]['quantisation_rms_cm']:.4f} cm"
            for s in ("headmotion", "teleconference")
        )
        + f" -> {args.out}"
    )


if __name__ == "__main__":
    main()
