"""Wire format version 2 (proto/SPEC.md section 6): released vectors, the version dispatch, the
predictors, and streams of both versions."""

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto.parameters import FaceParameters
from proto.quantisation import FapPredictor, dequantise
from proto.stream import StreamDecoder, StreamEncoder
from proto.wire import QuantisedFrame, StreamGapError, WireFormatError, decode_frame, encode_frame

VECTORS = json.loads((Path(__file__).parents[1] / "vectors" / "v2" / "vectors.json").read_text())
EXTENDED = json.loads((Path(__file__).parents[1] / "vectors" / "v2" / "extended.json").read_text())
PREDICTOR = FapPredictor.from_json(VECTORS["fap_predictor"])
assert FapPredictor.from_json(EXTENDED["fap_predictor"]) == PREDICTOR
FRAME_CASES = VECTORS["frames"] + EXTENDED["frames"]
ERROR_CASES = VECTORS["errors"] + EXTENDED["errors"]
STEPS = (0.05, 0.05, 0.04, 0.04, 0.03, 0.03, 0.004, 0.004, 0.004, 0.0008, 0.0008, 0.0008)


def frame_from(d: dict) -> QuantisedFrame:
    return QuantisedFrame(
        **{**d, "model_id": bytes.fromhex(d["model_id"])}
        | {k: tuple(d[k]) for k in ("values", "fap_numbers", "faps", "second_order")}
    )


@pytest.mark.parametrize("case", FRAME_CASES, ids=lambda c: c["name"])
def test_released_v2_vectors_decode_and_reencode_exactly(case):
    state_d = state_e = None
    for hex_frame, expected in zip(case["frames"], case["decoded"], strict=True):
        frame, state_d = decode_frame(bytes.fromhex(hex_frame), state_d, fap_predictor=PREDICTOR)
        assert frame == frame_from(expected)
        data, state_e = encode_frame(frame, state_e, fap_predictor=PREDICTOR)
        assert data.hex() == hex_frame
        assert state_e == state_d


@pytest.mark.parametrize("case", ERROR_CASES, ids=lambda c: c["name"])
def test_released_broken_v2_vectors_give_their_exact_error(case):
    state = None
    given = case["predictor"]
    predictor = PREDICTOR if given is True else None if given is False else FapPredictor.from_json(given)
    with pytest.raises(WireFormatError) as info:
        for hex_frame in case["frames"]:
            _, state = decode_frame(bytes.fromhex(hex_frame), state, fap_predictor=predictor)
    assert f"{type(info.value).__name__}: {info.value}" == case["error"]


def test_byte_0_tells_the_versions_apart():
    spec = VECTORS["frames"][0]["frames"]
    assert all(int(h[:2], 16) < 0x80 for h in spec)  # v2: first bit 0
    assert int(spec[0][:2], 16) >> 6 == 0b01 and int(spec[1][:2], 16) >> 6 == 0b00  # key, predicted
    # 0xF2 is not version 2: it stays what the released v1 vectors say.
    with pytest.raises(WireFormatError, match="unknown version 2"):
        decode_frame(bytes.fromhex("f2" + spec[0][2:]), None)
    # A v1 key frame, then a v2 key frame: each decodes in its version.
    v1_key = "f1a000007d00c8a842c0ea000032017c43e1655cfeb4cd90725e15007d0000dac459a0"
    first, state = decode_frame(bytes.fromhex(v1_key), None)
    second, state = decode_frame(bytes.fromhex(spec[0]), state)
    assert (first.version, second.version) == (1, 2)


def test_second_order_prediction_makes_a_steady_turn_free():
    """The 6.5 example encoded afresh (not read from the vectors): with the pose predicted to
    second order, the third frame of a steady turn is the header and 12 zero residuals."""
    k = VECTORS["frames"][0]["decoded"]
    assert k[0]["second_order"] == [False] * 6 + [True] * 6
    state, sizes = None, []
    for d in k:
        data, state = encode_frame(frame_from(d), state if not d["key"] else None)
        sizes.append(len(data))
    assert sizes[2] == 5  # 8 + 12 zero residuals


def walk(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = np.asarray(STEPS)
    drift = np.cumsum(rng.normal(0, 3, (n, 12)), axis=0) + np.cumsum(
        np.cumsum(rng.normal(0, 0.2, (n, 12)), 0), 0
    )
    return drift * steps


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 80), st.sampled_from([1, 2]), st.booleans())
def test_streams_of_either_version_reconstruct_the_quantised_values(seed, n, version, with_faps):
    params = walk(seed, n)
    numbers = PREDICTOR.numbers if with_faps else ()
    encoder = StreamEncoder(
        model_id=bytes(8),
        steps=STEPS,
        fps=25,
        key_interval_s=0.4,
        fap_numbers=numbers,
        version=version,
        fap_predictor=PREDICTOR,
    )
    decoder = StreamDecoder(steps=STEPS, fap_predictor=PREDICTOR)
    for i, p in enumerate(params):
        faps = {3: 100.0, 6: -40.0, 48: 1000.0 * p[9], 49: -500.0} if with_faps else None
        data = encoder.encode(
            FaceParameters.from_vector(p),
            timestamp_us=10**15 + 40_000 * i + (i % 3) * 900,
            confidence=(i % 5) / 4,
            faps=faps,
        )
        frame = decoder.decode(data)
        assert frame is not None
        expected = dequantise(tuple(int(v) for v in np.rint(p / np.asarray(STEPS))), STEPS)
        np.testing.assert_allclose(frame.parameters.vector, expected.vector)
        assert abs(frame.timestamp_us - (10**15 + 40_000 * i + (i % 3) * 900)) <= 500
        assert sorted(frame.faps) == sorted(numbers)


def test_v2_fap_section_is_the_models_faps_of_the_transmitted_values():
    encoder = StreamEncoder(
        model_id=bytes(8),
        steps=STEPS,
        fps=25,
        fap_numbers=PREDICTOR.numbers,
        version=2,
        fap_predictor=PREDICTOR,
    )
    decoder = StreamDecoder(steps=STEPS, fap_predictor=PREDICTOR)
    sizes = []
    for i in range(30):
        alpha = np.full(6, 0.01 * i)
        data = encoder.encode(
            FaceParameters(alpha=alpha, translation=[0, 0, 40], rotation=[0.002 * i, -0.001 * i, 0]),
            timestamp_us=40_000 * i,
            faps={3: 1.0, 6: 2.0, 48: 200.0 * i, 49: 100.0 * i},
        )
        frame = decoder.decode(data)
        values = tuple(
            int(v) for v in np.rint(np.r_[alpha, 0, 0, 40, 0.002 * i, -0.001 * i, 0] / np.asarray(STEPS))
        )
        jaw, stretch, *_ = PREDICTOR.predict(values, PREDICTOR.numbers)
        assert frame.faps[3] == jaw * 4 and frame.faps[6] == stretch * 2  # FAP units: q * QP
        # head FAPs within one QP step (170 AU) of the transmitted rotation's angles
        assert abs(frame.faps[48] - 1e5 * frame.parameters.rotation[0]) <= 170 + 5
        sizes.append(len(data))
    assert np.median(sizes[1:]) <= 8
    with pytest.raises(ValueError, match="needs the model's fap_predictor"):
        StreamEncoder(model_id=bytes(8), steps=STEPS, fps=25, fap_numbers=(3,), version=2)


def test_a_v1_predicted_frame_cannot_follow_a_v2_key_frame():
    spec = VECTORS["frames"][0]["frames"]
    _, state = decode_frame(bytes.fromhex(spec[0]), None)
    with pytest.raises(StreamGapError, match="predicted frame without a key frame"):
        decode_frame(bytes.fromhex("f114d000008008"), state)


def test_the_spec_example_is_the_released_vector():
    import re

    spec = (Path(__file__).parents[2] / "proto" / "SPEC.md").read_text().split("### 6.5 Worked example", 1)[1]
    spec = spec.split("### 6.6", 1)[0]
    key_hex = "".join(re.findall(r"[0-9a-f]{2}", spec.split("```", 2)[1]))
    predicted = ["".join(m.split()) for m in re.findall(r"bytes `((?:[0-9a-f]{2} ?)+)`", spec)]
    assert [key_hex, *predicted] == VECTORS["frames"][0]["frames"]
