"""The FAP stream's timing (docs/fap.md): each message carries the frame rate and capture time,
frame numbers count nominal periods, and a file written from a stream with gaps plays at the
captured speed."""

import numpy as np
import pytest

from proto.fap_file import (
    FapFileError,
    FapFrame,
    StreamNumbering,
    format_stream_frame,
    frames_at_frame_rate,
    parse_fap,
    parse_stream_frame,
)


def test_a_stream_message_round_trips_and_stays_a_standard_frame():
    text = format_stream_frame(
        number=7, timestamp_us=1_765_000_000_280_000, fps=25, values={3: 120, 48: -900}
    )
    assert text.startswith("# facecodec fps=25 timestamp_us=1765000000280000\n")
    received = parse_stream_frame(text)
    assert received.fps == 25.0 and received.timestamp_us == 1_765_000_000_280_000
    assert received.frame.number == 7 and dict(received.frame.values) == {3: 120, 48: -900}
    # A standard player skips the comment: the message is a frame of a .fap file as it is.
    standard = parse_fap("2.1 x 25 1\n" + text)
    assert standard.frames[0].values == received.frame.values


def test_messages_of_other_senders_and_bad_ones():
    plain = format_stream_frame(number=0, timestamp_us=0, fps=25, values={3: 1}).split("\n", 1)[1]
    received = parse_stream_frame(plain, default_fps=30)
    assert received.fps is None and received.timestamp_us is None and received.frame.values == {3: 1}
    with pytest.raises(FapFileError, match="fps 'x' is not a number"):
        parse_stream_frame("# facecodec fps=x\n" + plain)
    with pytest.raises(FapFileError, match="frame rate must be positive"):
        parse_stream_frame("# facecodec fps=0\n" + plain)
    with pytest.raises(FapFileError, match="one frame, got 2"):
        parse_stream_frame(plain + plain)
    with pytest.raises(FapFileError, match="at most 4096 characters"):
        parse_stream_frame("#" * 5000)


def test_a_file_from_a_stream_with_skipped_frames_plays_at_the_captured_speed():
    # 25 fps capture, 2 s, the camera skipped frames 10-14 and 30: numbers in nominal periods.
    captured = [n for n in range(50) if not 10 <= n <= 14 and n != 30]
    frames = [FapFrame(number=n, values={3: n}) for n in captured]
    contiguous = frames_at_frame_rate(frames)
    assert len(contiguous) == 50  # 2.0 s at 25 fps, not 1.76 s
    assert [f.number for f in contiguous] == list(range(50))
    assert contiguous[12].values == {3: 9} and contiguous[30].values == {3: 29}  # held over gaps
    # A repeated or late frame is dropped; a restart (a gap over max_gap) is closed up.
    again = frames_at_frame_rate([*frames[:3], frames[1], FapFrame(number=10_000, values={3: 1})])
    assert [dict(f.values) for f in again] == [{3: 0}, {3: 1}, {3: 2}, {3: 1}]


def test_stream_numbers_follow_capture_time_and_never_repeat():
    # 25 fps, the encoder skipping about 1 frame in 6, captures read up to 45 ms late (more than
    # a period): round((t - t0) * fps) alone repeats numbers here, and a file drops those frames.
    rng = np.random.default_rng(3)
    index = np.array([i for i in range(450) if rng.random() > 0.18])
    capture = 1_765_000_000_000_000 + index * 40_000 + rng.uniform(0, 45_000, len(index)).astype(np.int64)
    capture = np.maximum.accumulate(capture)
    nominal = [round((t - capture[0]) * 25 / 1e6) for t in capture]
    assert int(np.sum(np.diff(nominal) == 0)) > 20  # the case the numbering fixes
    numbering = StreamNumbering(fps=25)
    numbers = np.array([numbering.number(int(t)) for t in capture])
    assert np.all(np.diff(numbers) >= 1)
    # Within one period of the camera's own frame index: every skipped frame leaves its gap.
    assert np.abs(numbers - (index - index[0])).max() <= 1
    frames = [FapFrame(number=int(n), values={3: k}) for k, n in enumerate(numbers)]
    assert {f.values[3] for f in frames_at_frame_rate(frames)} == set(range(len(frames)))
