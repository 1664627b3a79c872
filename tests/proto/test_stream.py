import numpy as np
import pytest

from proto.fap_file import format_fap_frame, format_fap_header, parse_fap
from proto.parameters import FaceParameters
from proto.stream import StreamDecoder, StreamEncoder
from proto.wire import WireFormatError

STEPS = (0.03, 0.05, 0.1, 0.17, 0.2, 0.1, 0.004, 0.004, 0.004, 0.00084, 0.00084, 0.00084)


def make_frames(n, seed=0):
    rng = np.random.default_rng(seed)
    alpha = np.cumsum(rng.normal(0, 0.1, (n, 6)), axis=0)
    t = np.array([0.0, -2.0, 28.0]) + np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    r = np.cumsum(rng.normal(0, 0.002, (n, 3)), axis=0)
    return alpha, t, r


def test_round_trip_with_key_frames_every_second():
    enc = StreamEncoder(model_id=b"abcdefgh", steps=STEPS, fps=25.0, fap_numbers=(3, 48))
    dec = StreamDecoder(steps=STEPS)
    alpha, t, r = make_frames(60)
    keys = []
    for i in range(60):
        data = enc.encode(
            FaceParameters(alpha=alpha[i], translation=t[i], rotation=r[i]),
            timestamp_us=1_000_000 + 40_000 * i,
            confidence=0.8,
            faps={3: 400.0 + i, 48: -1700.0},
        )
        frame = dec.decode(data)
        assert frame is not None
        keys.append(frame.key)
        assert np.all(np.abs(frame.parameters.alpha - alpha[i]) <= np.array(STEPS[:6]) / 2 + 1e-12)
        np.testing.assert_allclose(frame.parameters.translation, t[i], atol=0.002 + 1e-12)
        assert frame.timestamp_us == 1_000_000 + 40_000 * i
        assert frame.confidence == pytest.approx(204 / 255)
        assert frame.faps[3] == 4 * round((400 + i) / 4) and frame.faps[48] == -1700
    assert [i for i, k in enumerate(keys) if k] == [0, 25, 50]


def test_late_joiner_and_lost_frames_recover_at_the_next_key_frame():
    enc = StreamEncoder(model_id=b"abcdefgh", steps=STEPS, fps=25.0)
    alpha, t, r = make_frames(40, seed=1)
    frames = [
        enc.encode(FaceParameters(alpha=alpha[i], translation=t[i], rotation=r[i]), timestamp_us=40_000 * i)
        for i in range(30)
    ]
    late = StreamDecoder(steps=STEPS)
    assert late.decode(frames[5]) is None and late.needs_key_frame  # joined mid-stream
    enc.request_key_frame()  # ... and asked for a key frame
    data = enc.encode(
        FaceParameters(alpha=alpha[30], translation=t[30], rotation=r[30]), timestamp_us=40_000 * 30
    )
    frame = late.decode(data)
    assert frame is not None and frame.key and not late.needs_key_frame
    lossy = StreamDecoder(steps=STEPS)
    assert lossy.decode(frames[0]) is not None
    assert lossy.decode(frames[3]) is None  # frames 1 and 2 lost
    assert lossy.frames_lost == 2 and lossy.needs_key_frame
    assert lossy.decode(frames[4]) is None  # still no key frame: nothing wrong is shown
    assert lossy.decode(frames[25]).key  # recovered


def test_decoder_refuses_a_stream_of_another_parameter_count():
    enc = StreamEncoder(model_id=b"abcdefgh", steps=STEPS[3:], fps=25.0)
    data = enc.encode(
        FaceParameters(alpha=[0.0, 0.0, 0.0], translation=[0, 0, 28], rotation=[0, 0, 0]), timestamp_us=0
    )
    with pytest.raises(WireFormatError, match="3 parameters, the model has 6"):
        StreamDecoder(steps=STEPS).decode(data)


def test_fap_stream_frames_read_as_a_fap_file():
    text = format_fap_header(name="demo a", fps=25, n_frames=2)
    text += format_fap_frame(0, {3: 100, 5: -200, 48: 1000})
    text += format_fap_frame(1, {3: 120, 5: -240, 48: 900})
    fap = parse_fap(text)
    assert fap.name == "demo_a" and [dict(f.values) for f in fap.frames][1] == {3: 120, 5: -240, 48: 900}
