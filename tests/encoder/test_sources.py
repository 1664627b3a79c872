"""Sources that behave as users expect (issue 27, Required 4), scheduled under an injected clock:
a video file plays at its own frame rate (or ``--fps``), skips what a slow consumer missed, and
ends or loops as asked; an image folder the same; an ended input is not retried."""

from __future__ import annotations

import threading

import cv2
import numpy as np
import pytest

from encoder.sources import (
    ImageFolderSource,
    ResilientSource,
    VideoFileSource,
    file_frame_rate,
    open_source,
)


class FakeClock:
    """Monotonic seconds that move only when the source waits (or the test says so)."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def wait(self, seconds: float) -> bool:
        self.now += seconds
        return False


def _video(path, n: int, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    for i in range(n):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))
    writer.release()


def _which(frame) -> int:
    """The file's frame index, from its grey level (20 per frame)."""
    return round(float(frame.image.mean()) / 20)


def test_a_video_file_plays_at_its_own_rate_and_ends(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    _video(path, 10, 12.5)
    assert file_frame_rate(path) == pytest.approx(12.5)
    clock = FakeClock()
    source = VideoFileSource(path, fps=None, loop=False, stop=threading.Event(), clock=clock, wait=clock.wait)
    source.open()
    started = clock.now
    delivered = []
    while (frame := source.read()) is not None:
        delivered.append((round(clock.now - started, 4), frame.index, _which(frame)))
    assert [d[0] for d in delivered] == [round(i / 12.5, 4) for i in range(10)]  # each frame on time
    assert [d[2] for d in delivered] == list(range(10)) and source.ended
    # --fps overrides the file's rate.
    fast = VideoFileSource(path, fps=25.0, loop=False, stop=threading.Event(), clock=clock, wait=clock.wait)
    fast.open()
    started = clock.now
    fast.read(), fast.read()
    assert clock.now - started == pytest.approx(1 / 25)


def test_a_slow_consumer_skips_frames_and_a_loop_starts_again(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    _video(path, 10, 25.0)
    clock = FakeClock()
    source = VideoFileSource(path, fps=None, loop=True, stop=threading.Event(), clock=clock, wait=clock.wait)
    source.open()
    seen = []
    for _ in range(8):
        frame = source.read()
        assert frame is not None
        seen.append((frame.index, _which(frame)))
        clock.now += 0.1  # the consumer takes 2.5 frame periods
    indices = [s[0] for s in seen]
    assert indices[:4] == [0, 2, 5, 7]  # what fell due meanwhile was skipped
    assert all(which == index % 10 for index, which in seen[:4])
    assert any(index >= 10 for index in indices) and not source.ended  # the file started again
    looped = [s for s in seen if s[0] >= 10]
    assert looped[0][1] == 0  # a pass begins at the file's first frame


def test_an_image_folder_ends_or_loops_and_an_ended_input_is_not_retried(tmp_path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((8, 8, 3), 20 * i, np.uint8))
    clock = FakeClock()
    once = ImageFolderSource(folder, fps=25, loop=False, stop=threading.Event(), clock=clock, wait=clock.wait)
    reports: list[str] = []
    resilient = ResilientSource(once, stop=threading.Event(), report=reports.append)
    frames = [resilient.read() for _ in range(4)]
    assert [f.index for f in frames[:3]] == [0, 1, 2] and frames[3] is None
    assert resilient.ended and reports == []  # the end of the input, not a failure retried
    looping = ImageFolderSource(
        folder, fps=25, loop=True, stop=threading.Event(), clock=clock, wait=clock.wait
    )
    looping.open()
    assert [looping.read().index for _ in range(5)] == [0, 1, 2, 0, 1]


def test_open_source_picks_the_paced_file_source_and_names_a_missing_camera(tmp_path) -> None:
    path = tmp_path / "clip.avi"
    _video(path, 3, 10.0)
    source = open_source(str(path), fps=None, stop=threading.Event())
    assert isinstance(source, VideoFileSource) and source.fps == pytest.approx(10.0)
    camera = ResilientSource(
        open_source("9", fps=None, stop=threading.Event()), stop=threading.Event(), report=print
    )
    with pytest.raises(OSError, match="camera 9 cannot be opened: is a camera connected at /dev/video9"):
        camera.open_first()
