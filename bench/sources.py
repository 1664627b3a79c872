"""`make bench-sources`: the rate at which the encoder's file sources deliver frames.

A 5 s, 25 fps video file and its frames as an image folder (demo-a's bead-free ``conversation``),
read through ``encoder.sources`` exactly as ``facecodec-encoder --source`` opens them:

- the video file at its own rate, by a consumer that takes no time and by one that takes 60 ms a
  frame (a tracker slower than the camera: frames are skipped, the file still plays in 5 s);
- the video file with ``--fps 12.5``; the image folder at 25 fps;
- ``--offline``: every frame once, unpaced.

Three runs each; the medians (delivered frames per second of wall time, wall time, frames
delivered and skipped) go to ``results/sources.json``. The target: a paced source delivers its
rate within 2 % and plays the file's frames in their duration at that rate (5 %); ``--offline``
delivers every frame.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2

from encoder.corpus import load_image
from encoder.demo.generate import ensure_demo_corpus
from encoder.sources import FrameSource, ImageFolderSource, OfflineSource, VideoFileSource

FPS, SECONDS, RUNS = 25.0, 5.0, 3


def write_inputs(data: Path, folder: Path) -> tuple[Path, Path, int]:
    """The video file and the image folder of the first ``SECONDS`` of the sequence."""
    corpus = ensure_demo_corpus(data, "demo-a")
    sequence = next(s for s in corpus.sequences if s.name == "conversation")
    n = int(FPS * SECONDS)
    paths = [sequence.frame_paths[i % len(sequence.frame_paths)] for i in range(n)]
    frames = folder / "frames"
    frames.mkdir()
    first = load_image(paths[0])
    video = folder / "conversation.mp4"
    writer = cv2.VideoWriter(
        str(video), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (first.shape[1], first.shape[0])
    )
    for i, path in enumerate(paths):
        bgr = cv2.cvtColor(load_image(path), cv2.COLOR_RGB2BGR)
        writer.write(bgr)
        cv2.imwrite(str(frames / f"{i:05d}.png"), bgr)
    writer.release()
    return video, frames, n


def measure(make: Callable[[threading.Event], FrameSource], *, work_s: float, ended: bool) -> dict[str, Any]:
    """Read the source to its end (``ended``: its ``ended`` flag, else ``read`` returning None)."""
    stop = threading.Event()
    source = make(stop)
    source.open()
    delivered, indices = 0, []
    started = time.monotonic()
    deadline = started + 4 * SECONDS
    while time.monotonic() < deadline:
        frame = source.read()
        if frame is None:
            if not ended or getattr(source, "ended", False):
                break
            continue
        delivered += 1
        indices.append(frame.index)
        if work_s:
            time.sleep(work_s)
    elapsed = time.monotonic() - started
    source.close()
    return {
        "delivered": delivered,
        "skipped": (max(indices) + 1 - delivered) if indices else 0,
        "wall_s": round(elapsed, 3),
        "fps": round(delivered / elapsed, 2),
    }


def median_of(runs: list[dict[str, Any]]) -> dict[str, Any]:
    return {key: statistics.median(r[key] for r in runs) for key in runs[0]} | {"runs": runs}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data"), help="corpora folder (default data)")
    parser.add_argument(
        "--out", type=Path, default=Path("results/sources.json"), help="default results/sources.json"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sources-") as name:
        video, frames, n = write_inputs(args.data, Path(name))
        cases: dict[str, tuple[Callable[[threading.Event], FrameSource], float, float | None]] = {
            "video_file_own_rate": (lambda s: VideoFileSource(video, fps=None, loop=False, stop=s), 0.0, FPS),
            "video_file_slow_consumer_60ms": (
                lambda s: VideoFileSource(video, fps=None, loop=False, stop=s),
                0.060,
                FPS,
            ),
            "video_file_fps_12.5": (
                lambda s: VideoFileSource(video, fps=12.5, loop=False, stop=s),
                0.0,
                12.5,
            ),
            "image_folder_25fps": (
                lambda s: ImageFolderSource(frames, fps=FPS, loop=False, stop=s),
                0.0,
                FPS,
            ),
            "offline_video_file": (lambda s: OfflineSource(str(video), fps=FPS), 0.0, None),
        }
        results: dict[str, Any] = {}
        for case, (make, work_s, rate) in cases.items():
            runs = [measure(make, work_s=work_s, ended=rate is not None) for _ in range(RUNS)]
            result = median_of(runs)
            if rate is not None:
                result["nominal_fps"] = rate
                result["duration_target_s"] = n / rate  # the file's frames at the rate played
                on_rate = work_s > 0 or abs(result["fps"] / rate - 1) <= 0.02
                result["met"] = bool(on_rate and abs(result["wall_s"] * rate / n - 1) <= 0.05)
            else:
                result["met"] = result["delivered"] == n
            results[case] = result
            print(
                f"{case}: {result['fps']} frames/s, {result['delivered']} delivered, "
                f"{result['skipped']} skipped, {result['wall_s']} s (met: {result['met']})",
                flush=True,
            )
    out = {"frames_in_file": n, "file_fps": FPS, "file_seconds": SECONDS, "runs": RUNS, "cases": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0 if all(r["met"] for r in results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
