import json
import re
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto.wire import (
    DecoderState,
    QuantisedFrame,
    StreamGapError,
    WireFormatError,
    decode_frame,
    encode_frame,
)

VECTORS = json.loads((Path(__file__).parents[1] / "vectors" / "v1" / "vectors.json").read_text())
# The second release of v1 vectors (SPEC.md section 5): long codes, the k cap, halving, a run of
# 70 frames, one broken frame per error text and the order of checks.
EXTENDED = json.loads((Path(__file__).parents[1] / "vectors" / "v1" / "extended.json").read_text())
ALL_FRAMES = VECTORS["frames"] + EXTENDED["frames"]
ALL_ERRORS = VECTORS["errors"] + EXTENDED["errors"]
SPEC = (Path(__file__).parents[2] / "proto" / "SPEC.md").read_text()


def frame_from(d: dict) -> QuantisedFrame:
    return QuantisedFrame(
        key=d["key"],
        sequence=d["sequence"],
        timestamp_us=d["timestamp_us"],
        period_100us=d["period_100us"],
        confidence=d["confidence"],
        model_id=bytes.fromhex(d["model_id"]),
        values=tuple(d["values"]),
        n_alpha=d["n_alpha"],
        fap_numbers=tuple(d["fap_numbers"]),
        faps=tuple(d["faps"]),
    )


@pytest.mark.parametrize("case", ALL_FRAMES, ids=lambda c: c["name"])
def test_released_vectors_decode_and_reencode_exactly(case):
    state_d: DecoderState | None = None
    state_e: DecoderState | None = None
    for hex_frame, expected in zip(case["frames"], case["decoded"], strict=True):
        frame, state_d = decode_frame(bytes.fromhex(hex_frame), state_d)
        assert frame == frame_from(expected)
        data, state_e = encode_frame(frame, state_e)
        assert data.hex() == hex_frame
        assert state_e == state_d


@pytest.mark.parametrize("case", ALL_ERRORS, ids=lambda c: c["name"])
def test_released_broken_vectors_give_their_exact_error(case):
    state = None
    with pytest.raises(WireFormatError) as info:
        for hex_frame in case["frames"]:
            _, state = decode_frame(bytes.fromhex(hex_frame), state)
    assert f"{type(info.value).__name__}: {info.value}" == case["error"]


def spec_hex(section: str) -> str:
    block = SPEC.split(section, 1)[1]
    if "```" in block.split("###", 1)[0]:
        return "".join(re.findall(r"[0-9a-f]{2}", block.split("```", 2)[1]))
    return "".join(re.findall(r"`((?:[0-9a-f]{2} ?)+)`\.", block)[0].split())


def test_every_error_text_of_the_spec_has_a_released_vector():
    table = SPEC.split("## 3. Errors", 1)[1].split("## 4.", 1)[0]
    texts = re.findall(r"^\| `([^`]+)`(?: \(`StreamGapError`\))? \|", table, flags=re.MULTILINE)
    assert len(texts) >= 15
    released = [c["error"].split(": ", 1)[1] for c in ALL_ERRORS]
    for text in texts:
        pattern = re.escape(text)
        for placeholder, value in (
            ("<n>", r"\d+"),
            ("<a>", r"\d+"),
            ("<b>", r"\d+"),
            ("<hh>", "[0-9a-f]{2}"),
        ):
            pattern = pattern.replace(re.escape(placeholder), value)
        assert any(re.fullmatch(pattern, r) for r in released), f"no vector for {text!r}"


def test_the_extended_vectors_exercise_what_the_first_ones_did_not():
    by_name = {c["name"]: c for c in EXTENDED["frames"]}
    assert len(by_name["run-of-70"]["frames"]) >= 65
    sequences = [d["sequence"] for d in by_name["run-of-70"]["decoded"]]
    assert sequences[0] > sequences[-1]  # wrapped at 2^32
    from proto.bits import RICE_MAX_K, RiceState

    state = RiceState()
    state.update(16_000_000)
    assert state.k == RICE_MAX_K and (state.n << RICE_MAX_K) < state.a  # the capped case


def test_spec_examples_are_the_released_vectors():
    by_name = {c["name"]: c for c in VECTORS["frames"]}
    assert spec_hex("### 4.1 Key frame") == by_name["spec-4.1-key"]["frames"][0]
    assert spec_hex("### 4.2 Predicted frame") == by_name["spec-4.2-predicted"]["frames"][1]


def test_gaps_and_missing_key_frames_are_stream_errors():
    case = next(c for c in VECTORS["frames"] if c["name"] == "run-with-faps-and-wrap")
    frames = [bytes.fromhex(h) for h in case["frames"]]
    _, state = decode_frame(frames[0], None)
    _, state = decode_frame(frames[1], state)
    with pytest.raises(StreamGapError, match=r"sequence gap: expected 60 \(mod 64\), got 61, 1 frames lost"):
        decode_frame(frames[3], state)
    with pytest.raises(StreamGapError, match="predicted frame without a key frame"):
        decode_frame(frames[2], None)
    # the receiver recovers at the next key frame
    frame, _ = decode_frame(frames[0], state)
    assert frame.key


def test_encoder_refuses_what_the_format_cannot_carry():
    case = VECTORS["frames"][0]
    key = frame_from(case["decoded"][0])
    _, state = encode_frame(key, None)
    with pytest.raises(StreamGapError, match="sequence gap"):
        encode_frame(replace(key, key=False, sequence=key.sequence + 2), state)
    with pytest.raises(WireFormatError, match="cannot change model"):
        encode_frame(replace(key, key=False, sequence=key.sequence + 1, model_id=b"\0" * 8), state)
    with pytest.raises(WireFormatError, match="value out of range: confidence"):
        replace(key, confidence=256)
    with pytest.raises(WireFormatError, match="FAP 1 cannot be carried"):
        replace(key, fap_numbers=(1,), faps=(0,))


values = st.integers(-(1 << 20), 1 << 20)


@st.composite
def streams(draw):
    n_alpha = draw(st.integers(1, 15))
    faps = draw(st.sampled_from([(), (3, 5, 48), (4, 51, 52, 60)]))
    n = draw(st.integers(1, 30))
    t = draw(st.integers(0, 1 << 50))
    seq = draw(st.integers(0, (1 << 32) - 1))
    vals = [draw(values) for _ in range(n_alpha + 6)]
    fvals = [draw(st.integers(0, 200)) for _ in faps]
    out = []
    for i in range(n):
        key = i == 0 or draw(st.integers(0, 9)) == 0
        vals = [v + draw(st.integers(-50, 50)) if draw(st.booleans()) else v for v in vals]
        fvals = [max(0, min(v + draw(st.integers(-5, 5)), 500)) for v in fvals]
        t += 40_000 + draw(st.integers(-3000, 3000))
        out.append(
            QuantisedFrame(
                key=key,
                sequence=(seq + i) % (1 << 32),
                timestamp_us=t,
                period_100us=400,
                confidence=draw(st.integers(0, 255)),
                model_id=bytes(range(8)),
                values=tuple(vals),
                n_alpha=n_alpha,
                fap_numbers=faps,
                faps=tuple(fvals),
            )
        )
    return out


@given(streams())
@settings(max_examples=150, deadline=None)
def test_round_trip_streams(frames):
    enc_state = dec_state = None
    for frame in frames:
        data, enc_state = encode_frame(frame, enc_state)
        decoded, dec_state = decode_frame(data, dec_state)
        assert decoded == enc_state.last  # the decoder holds exactly the encoder's reconstruction
        assert (
            decoded.values == frame.values
            and decoded.faps == frame.faps
            and decoded.confidence == frame.confidence
        )
        assert abs(decoded.timestamp_us - frame.timestamp_us) <= 500 + (0 if frame.key else 1000)


@given(st.binary(max_size=200))
@settings(max_examples=500, deadline=None)
def test_random_bytes_raise_only_wire_format_error(data):
    try:
        decode_frame(b"\xf1" + data, None)
    except WireFormatError:
        pass


@given(st.data())
@settings(max_examples=300, deadline=None)
def test_mutated_frames_raise_only_wire_format_error(data):
    case = next(c for c in VECTORS["frames"] if c["name"] == "run-with-faps-and-wrap")
    frames = [bytearray.fromhex(h) for h in case["frames"]]
    i = data.draw(st.integers(0, len(frames) - 1))
    target = frames[i]
    for _ in range(data.draw(st.integers(1, 4))):
        target[data.draw(st.integers(0, len(target) - 1))] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        target = target[: data.draw(st.integers(0, len(target)))]
    frames[i] = target
    state = None
    for frame in frames:
        try:
            _, state = decode_frame(bytes(frame), state)
        except WireFormatError:
            state = None


def test_non_bytes_input_is_a_wire_format_error():
    with pytest.raises(WireFormatError, match="frame must be bytes"):
        decode_frame("f1", None)  # type: ignore[arg-type]


def test_the_spec_fap_table_is_the_code_table():
    from proto.fap import FAP_TABLE

    table = SPEC.split("### 2.1 FAP table", 1)[1].split("## 3.", 1)[0]
    rows = re.findall(
        r"^\| (\d+) \| (\w+) \| ([\w-]+) \| (yes|no) \| (\d+) \| (\d+) \|$", table, re.MULTILINE
    )
    assert [
        (int(n), name, unit if unit != "-" else None, uni == "yes", int(qp), int(i_max))
        for n, name, unit, uni, qp, i_max in rows
    ] == [(s.number, s.name, s.fapu, s.unidirectional, s.qp, s.i_max) for s in FAP_TABLE]
