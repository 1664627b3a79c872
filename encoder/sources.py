"""Camera-side frame sources for the encoder: anything OpenCV's VideoCapture opens (a device
index, a video file, a stream URL), a folder of images, and the built-in demo camera.

Every source yields :class:`CapturedFrame` values (RGB uint8, the capture time in microseconds
since the Unix epoch, and the frame's index in the source) and returns ``None`` when it fails or
stops delivering. :class:`ResilientSource` reports that and reopens with back-off; the encoder
never stops silently.

The demo camera plays the demo speaker's rendered sequence (``headmotion`` by default) in real
time: at time ``t`` after it opens it delivers frame ``floor(t * fps)``, so a slow consumer skips
frames exactly as with a live camera. ``demo`` plays the frames the generator rendered once
(with 2x supersampling and JPEG, as in the corpus); ``demo-live`` renders the demo speaker live
from the sequence's latent controls and poses (no supersampling, no JPEG) in a camera thread of
its own and delivers the newest frame: about 41 ms a frame on these 2-core CPU machines.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from encoder.corpus import IMAGE_SUFFIXES, CorpusSequence, load_image

if TYPE_CHECKING:
    from encoder.demo.generate import DemoConfig

__all__ = [
    "CapturedFrame",
    "DemoCamera",
    "LiveDemoCamera",
    "FrameSource",
    "ImageFolderSource",
    "OfflineSource",
    "ResilientSource",
    "VideoCaptureSource",
    "VideoFileSource",
    "file_frame_rate",
    "now_us",
    "open_source",
]

log = logging.getLogger("facecodec.encoder.source")


def now_us() -> int:
    """Wall-clock time in microseconds since the Unix epoch (the wire's capture timestamps)."""
    return time.time_ns() // 1000


@dataclass(frozen=True, slots=True)
class CapturedFrame:
    image: NDArray[np.uint8]
    capture_us: int
    index: int


class FrameSource(Protocol):
    description: str

    def open(self) -> None: ...

    def read(self) -> CapturedFrame | None: ...

    def close(self) -> None: ...


#: A clock (monotonic seconds) and a wait (seconds; ``True`` when stopped): real ones by default,
#: injected in tests.
Clock = Callable[[], float]
Wait = Callable[[float], bool]


class _Pacer:
    """Real-time frame clock: which frame index is due now, and waiting for the next one."""

    def __init__(
        self, fps: float, stop: threading.Event, *, clock: Clock = time.monotonic, wait: Wait | None = None
    ) -> None:
        if not 0 < fps <= 240:
            raise ValueError(f"fps must be in (0, 240], got {fps}")
        self.period = 1.0 / fps
        self.stop = stop
        self.clock = clock
        self.wait = wait or stop.wait
        self.start = clock()
        self.last = -1

    def next_index(self) -> int | None:
        """Block until a frame after the last one is due; its index (None when stopped)."""
        while True:
            if self.stop.is_set():
                return None
            # (1e-9 of a period: a wait that ends exactly on a frame's time is that frame's, when the
            # clock's subtraction rounds just below it)
            due = int((self.clock() - self.start) / self.period + 1e-9)
            if due > self.last:
                self.last = due
                return due
            wait = self.start + (self.last + 1) * self.period - self.clock()
            if self.wait(max(wait, 0.0)):
                return None


class DemoCamera:
    """The demo speaker's sequence played in real time (looping)."""

    def __init__(self, sequence: CorpusSequence, *, fps: float | None = None, stop: threading.Event) -> None:
        self.sequence = sequence
        self.fps = float(fps or sequence.fps)
        self.stop = stop
        self.description = (
            f"demo camera ({sequence.name}, {len(sequence.frame_paths)} frames at {self.fps:g} fps)"
        )
        self._pacer: _Pacer | None = None
        self._ahead: tuple[int, NDArray[np.uint8] | None] = (-1, None)  # (frame index, decoded)

    def open(self) -> None:
        self._pacer = _Pacer(self.fps, self.stop)
        self._ahead = (-1, None)

    def read(self) -> CapturedFrame | None:
        """The next due frame, stamped when it is due. Like a camera, the source delivers a frame
        ready to use at its capture time: the recording's PNG of the next frame is decoded ahead,
        while it is not due yet; a frame that is already late is decoded after its stamp (so
        the decoding then counts in its latency)."""
        pacer = self._pacer
        if pacer is None:
            raise RuntimeError("open() the source first")
        n = len(self.sequence.frame_paths)
        expected = pacer.last + 1
        if time.monotonic() < pacer.start + expected * pacer.period and self._ahead[0] != expected:
            self._ahead = (expected, load_image(self.sequence.frame_paths[expected % n]))
        due = pacer.next_index()
        if due is None:
            return None
        captured = now_us()
        index = due % n
        image = self._ahead[1] if self._ahead[0] == due else None
        self._ahead = (-1, None)
        if image is None:
            image = load_image(self.sequence.frame_paths[index])
        return CapturedFrame(image, captured, index)

    def close(self) -> None:
        self._pacer = None


class LiveDemoCamera:
    """The demo speaker rendered live in a thread of its own (see the module docstring)."""

    def __init__(
        self, sequence: CorpusSequence, *, config: DemoConfig, fps: float | None = None, stop: threading.Event
    ) -> None:
        if "controls" not in sequence.extras:
            raise ValueError(f"sequence {sequence.name!r} has no latent controls: not a demo-corpus sequence")
        self.sequence, self.config, self.stop = sequence, config, stop
        self.fps = float(fps or sequence.fps)
        self.beads = config.sequence_beads(sequence.name)
        self.description = f"live demo camera ({sequence.name}, rendered at up to {self.fps:g} fps)"
        self._cond = threading.Condition()
        self._latest: CapturedFrame | None = None
        self._delivered = -1
        self._error: BaseException | None = None
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        self._halt.clear()
        self._error = None
        self._thread = threading.Thread(target=self._run, name="demo-camera", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from encoder.demo.generate import DemoSpeaker  # the renderer's GL context lives in this thread

        try:
            controls, poses = self.sequence.extras["controls"], self.sequence.poses
            cfg = self.config
            rng = np.random.default_rng(cfg.seed)
            pacer = _Pacer(self.fps, self._halt)
            with DemoSpeaker(cfg.seed, supersample=1, look=cfg.look, noise_sigma=cfg.noise_sigma) as speaker:
                while not (self._halt.is_set() or self.stop.is_set()):
                    due = pacer.next_index()
                    if due is None:
                        break
                    index = due % len(poses)
                    captured = now_us()
                    image = speaker.render(
                        controls[index], poses[index], time_s=index / self.fps, rng=rng, beads=self.beads
                    )
                    with self._cond:
                        self._latest = CapturedFrame(image, captured, due)
                        self._cond.notify_all()
        except Exception as exc:  # reported through read() returning None, then retried
            log.warning("live demo camera failed: %s", exc)
            self._error = exc
        finally:
            with self._cond:
                self._cond.notify_all()

    def read(self) -> CapturedFrame | None:
        """The newest rendered frame not delivered yet (its index is the sequence frame)."""
        with self._cond:
            while True:
                latest = self._latest
                if latest is not None and latest.index > self._delivered:
                    self._delivered = latest.index
                    return CapturedFrame(
                        latest.image, latest.capture_us, latest.index % len(self.sequence.poses)
                    )
                alive = self._thread is not None and self._thread.is_alive()
                if self._error is not None or self.stop.is_set() or not alive:
                    return None
                self._cond.wait(timeout=0.5)

    def close(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None
        self._latest, self._delivered = None, -1


class ImageFolderSource:
    """The images of a folder (sorted by name) at ``fps``: at its end, again from the first when
    ``loop``, else :attr:`ended` (the input is over; not a failure)."""

    def __init__(
        self,
        folder: Path,
        *,
        fps: float,
        loop: bool,
        stop: threading.Event,
        clock: Clock = time.monotonic,
        wait: Wait | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.fps, self.loop, self.stop = fps, loop, stop
        self._clock, self._wait = clock, wait
        self.description = f"image folder {self.folder} at {fps:g} fps{', looping' if loop else ''}"
        self._paths: list[Path] = []
        self._pacer: _Pacer | None = None
        self.ended = False

    def open(self) -> None:
        if not self.folder.is_dir():
            raise OSError(f"{self.folder}: not a folder")
        self._paths = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self._paths:
            raise OSError(f"{self.folder}: no {', '.join(IMAGE_SUFFIXES)} images")
        self._pacer = _Pacer(self.fps, self.stop, clock=self._clock, wait=self._wait)

    def read(self) -> CapturedFrame | None:
        if self._pacer is None:
            return None
        due = self._pacer.next_index()
        if due is None:
            return None
        if not self.loop and due >= len(self._paths):
            self.ended = True
            return None
        index = due % len(self._paths)
        try:
            image = load_image(self._paths[index])
        except Exception as exc:  # a bad image is a failed read, reported by ResilientSource
            log.warning("%s: %s", self._paths[index], exc)
            return None
        return CapturedFrame(image, now_us(), index)

    def close(self) -> None:
        self._pacer = None


class VideoFileSource:
    """A video file played in real time at its own frame rate (or ``fps``): at time ``t`` after
    it opens it delivers frame ``floor(t * fps)``, so a slow consumer skips frames (grabbed, not
    decoded) as with a camera. At the end, again from the start when ``loop``, else
    :attr:`ended` (the input is over; not a failure). ``--offline`` is :class:`OfflineSource`."""

    def __init__(
        self,
        path: Path,
        *,
        fps: float | None,
        loop: bool,
        stop: threading.Event,
        clock: Clock = time.monotonic,
        wait: Wait | None = None,
    ) -> None:
        self.path = Path(path)
        self.loop, self.stop = loop, stop
        self._clock, self._wait = clock, wait
        self.fps = fps or file_frame_rate(self.path)
        self.description = f"video file {self.path} at {self.fps:g} fps{', looping' if loop else ''}"
        self._capture: cv2.VideoCapture | None = None
        self._pacer: _Pacer | None = None
        self._position = 0  # the frame of the file the capture returns next
        self._pass_start = 0  # the delivered index at which the current pass began
        self.ended = False

    def open(self) -> None:
        self._capture = _open_video(self.path)
        self._position = self._pass_start = 0
        self._pacer = _Pacer(self.fps, self.stop, clock=self._clock, wait=self._wait)

    def read(self) -> CapturedFrame | None:
        if self._pacer is None or self._capture is None:
            return None
        due = self._pacer.next_index()
        if due is None:
            return None
        while self._position < due - self._pass_start:  # frames the consumer was too slow for
            if not self._capture.grab():
                break
            self._position += 1
        ok, bgr = self._capture.read()
        if not ok or bgr is None:
            if not self.loop:
                self.ended = True
                return None
            self._capture.release()
            self._capture = _open_video(self.path)
            self._position, self._pass_start = 0, due
            ok, bgr = self._capture.read()
            if not ok or bgr is None:
                return None
        self._position += 1
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        return CapturedFrame(rgb, now_us(), due)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
        self._pacer = None


def _open_video(path: Path) -> cv2.VideoCapture:
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise OSError(f"OpenCV cannot open the video {path}")
    return capture


def file_frame_rate(path: Path, *, default: float = 25.0) -> float:
    """The frame rate a video file declares (``default`` when it declares none or a wrong one)."""
    capture = cv2.VideoCapture(str(path))
    try:
        fps = float(capture.get(cv2.CAP_PROP_FPS)) if capture.isOpened() else 0.0
    finally:
        capture.release()
    return fps if 0 < fps <= 240 else default


class VideoCaptureSource:
    """A camera device index, a video file or a stream URL, through ``cv2.VideoCapture``."""

    def __init__(self, spec: str) -> None:
        self.spec = spec
        self.description = f"camera {spec}" if re.fullmatch(r"\d+", spec) else f"stream {spec!r}"
        self._capture: cv2.VideoCapture | None = None
        self._index = 0

    def open(self) -> None:
        device = re.fullmatch(r"\d+", self.spec) is not None
        capture = cv2.VideoCapture(int(self.spec) if device else self.spec)
        if not capture.isOpened():
            capture.release()
            if device:
                raise OSError(
                    f"camera {self.spec} cannot be opened: is a camera connected at /dev/video{self.spec}, "
                    "and may this user read it?"
                )
            raise OSError(f"OpenCV cannot open {self.spec!r}")
        self._capture = capture
        self._index = 0

    def read(self) -> CapturedFrame | None:
        if self._capture is None:
            return None
        ok, bgr = self._capture.read()
        captured = now_us()
        if not ok or bgr is None:
            return None
        self._index += 1
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        return CapturedFrame(rgb, captured, self._index - 1)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


class OfflineSource:
    """Every frame of an image folder (sorted by name) or of a video file exactly once, as fast as
    the consumer takes them: no pacing, no loop, no frame skipped (``--offline``, for scoring a
    capture against its ground truth). ``read`` returns ``None`` at the end. Capture timestamps
    are on the nominal timeline ``start + index / fps``, so a stream recorded offline plays at its
    real speed."""

    def __init__(self, spec: str, *, fps: float) -> None:
        if not 0 < fps <= 240:
            raise ValueError(f"fps must be in (0, 240], got {fps}")
        if re.fullmatch(r"\d+", spec) or "://" in spec:
            raise ValueError(f"--offline reads an image folder or a video file, not {spec!r}")
        self.spec, self.fps = spec, fps
        self.description = f"offline {spec} (every frame once)"
        self._paths: list[Path] | None = None
        self._capture: cv2.VideoCapture | None = None
        self._index = 0
        self._start_us = 0

    def open(self) -> None:
        path = Path(self.spec)
        if path.is_dir():
            self._paths = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._paths:
                raise OSError(f"{path}: no {', '.join(IMAGE_SUFFIXES)} images")
        elif path.is_file():
            self._capture = _open_video(path)
        else:
            raise OSError(f"{path}: no such folder or file")
        self._index = 0
        self._start_us = now_us()

    def read(self) -> CapturedFrame | None:
        index = self._index
        if self._paths is not None:
            if index >= len(self._paths):
                return None
            image = load_image(self._paths[index])
        elif self._capture is not None:
            ok, bgr = self._capture.read()
            if not ok or bgr is None:
                return None
            image = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        else:
            raise RuntimeError("open() the source first")
        self._index += 1
        return CapturedFrame(image, self._start_us + round(index * 1e6 / self.fps), index)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
        self._paths = None


class ResilientSource:
    """Reopens a source that fails or stops delivering, with back-off (0.5 s doubling to 5 s),
    reporting each failure through ``report``; gives up only when ``stop`` is set or after
    ``max_failures`` consecutive failures (0: never)."""

    def __init__(
        self,
        source: FrameSource,
        *,
        stop: threading.Event,
        report: Callable[[str], None],
        max_failures: int = 0,
    ) -> None:
        self.source, self.stop, self.report, self.max_failures = source, stop, report, max_failures
        self._open = False
        self.failures = 0

    @property
    def description(self) -> str:
        return self.source.description

    @property
    def ended(self) -> bool:
        """The input is over (a file or folder played to its end without ``loop``)."""
        return bool(getattr(self.source, "ended", False))

    def open_first(self) -> None:
        """Open the source now: its error (``OSError``, named) when it cannot be, before anything
        is published; later failures are retried."""
        self.source.open()
        self._open = True

    def read(self) -> CapturedFrame | None:
        """The next frame; None only when stopped or out of retries."""
        wait = 0.5
        while not self.stop.is_set():
            if not self._open:
                try:
                    self.source.open()
                    self._open = True
                except Exception as exc:  # any failure to open is reported and retried
                    self._fail(f"{self.source.description}: cannot open ({exc})", wait)
                    wait = min(2 * wait, 5.0)
                    if self._gave_up():
                        return None
                    continue
            frame = self.source.read()
            if frame is not None:
                self.failures = 0
                return frame
            if self.stop.is_set() or self.ended:
                return None
            self.source.close()
            self._open = False
            self._fail(f"{self.source.description}: stopped delivering frames", wait)
            wait = min(2 * wait, 5.0)
            if self._gave_up():
                return None
        return None

    def _fail(self, message: str, wait: float) -> None:
        self.failures += 1
        self.report(f"{message}; retrying in {wait:g} s (failure {self.failures})")
        self.stop.wait(wait)

    def _gave_up(self) -> bool:
        return bool(self.max_failures) and self.failures >= self.max_failures

    def close(self) -> None:
        if self._open:
            self.source.close()
            self._open = False


def open_source(
    spec: str,
    *,
    fps: float | None,
    stop: threading.Event,
    loop: bool = False,
    demo_sequence: CorpusSequence | None = None,
    demo_config: DemoConfig | None = None,
) -> FrameSource:
    """The source a ``--source`` argument names: ``demo`` or ``demo-live`` (need
    ``demo_sequence``), a folder of images or a video file (played at ``fps``, or the file's own
    rate; once, or again and again with ``loop``), or a camera index or stream URL."""
    if spec in ("demo", "demo-live"):
        if demo_sequence is None:
            raise ValueError("the demo camera needs the demo corpus sequence")
        if spec == "demo-live":
            if demo_config is None:
                raise ValueError("the live demo camera needs the demo speaker's generator configuration")
            return LiveDemoCamera(demo_sequence, config=demo_config, fps=fps, stop=stop)
        return DemoCamera(demo_sequence, fps=fps, stop=stop)
    if Path(spec).is_dir():
        return ImageFolderSource(Path(spec), fps=fps or 25.0, loop=loop, stop=stop)
    if Path(spec).is_file():
        return VideoFileSource(Path(spec), fps=fps, loop=loop, stop=stop)
    return VideoCaptureSource(spec)
