"""The one frame-record type: both ends' lines round-trip, lines from before ``format`` are read,
bad lines are refused with the line and the field."""

import json

import numpy as np
import pytest

from proto.frame_record import DECODER_FORMAT, ENCODER_FORMAT, FrameRecord, parse_frame_records
from proto.parameters import FaceParameters

P = FaceParameters(
    alpha=np.array([0.5, -1.25]), translation=np.array([0.1, -2.0, 28.0]), rotation=np.zeros(3)
)

#: Lines as the encoder and the decoder wrote them before the format field.
OLD_ENCODER = (
    '{"sequence": 7, "capture_us": 1000, "published_us": 1500, "source_index": 3, "ms": 2.5, "bytes": 21, '
    '"confidence": 0.9, "lost": false, "reinitialised": true, "alpha": [0.5, -1.25], '
    '"pose": [0.1, -2.0, 28.0, 0.0, 0.0, 0.0]}'
)
OLD_DECODER = (
    '{"sequence": 7, "timestamp_us": 1000, "arrived_us": 1600, "rendered": true, "rendered_us": 1700, '
    '"latency_ms": 0.7, "key": false, "confidence": 0.9, "held": false, "alpha": [0.5, -1.25], '
    '"translation": [0.1, -2.0, 28.0], "rotation": [0.0, 0.0, 0.0]}'
)


def test_both_ends_lines_keep_their_fields_and_add_the_format() -> None:
    (enc,) = parse_frame_records([OLD_ENCODER], source="enc.jsonl")
    (dec,) = parse_frame_records([OLD_DECODER], source="dec.jsonl")
    assert (enc.end, enc.source_index, enc.reinitialised) == ("encoder", 3, True)
    assert (dec.end, dec.arrived_us, dec.rendered) == ("decoder", 1600, True)
    assert np.array_equal(enc.parameters.vector, dec.parameters.vector)  # one type bridges both
    for record, old, fmt in ((enc, OLD_ENCODER, ENCODER_FORMAT), (dec, OLD_DECODER, DECODER_FORMAT)):
        written = record.to_json()
        assert written == {"format": fmt, **json.loads(old)}  # today's fields, same order
        assert list(written)[1:] == list(json.loads(old))
        (again,) = parse_frame_records([record.to_line()], source="x")
        assert again.to_json() == written


def test_a_new_encoder_line_round_trips() -> None:
    record = FrameRecord(
        end="encoder", sequence=1, parameters=P, confidence=0.123456, source_index=0, ms=1.23456
    )
    (back,) = parse_frame_records(["", record.to_line(), "  "], source="enc.jsonl")
    assert back.confidence == 0.1235 and back.ms == 1.235 and back.lost is False


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("[]", "must be a JSON object"),
        ('{"format": "other/1"}', "unknown format 'other/1'"),
        ('{"sequence": 1, "source_index": 0, "pose": [0, 0, 0, 0, 0, 0]}', "missing field 'alpha'"),
        ('{"source_index": 0}', "missing field 'sequence'"),
        (OLD_ENCODER.replace('"source_index": 3', '"source_index": "x"'), "malformed field"),
        ("{not json", "not a frame record"),
    ],
)
def test_a_bad_line_is_refused_with_its_number(line: str, message: str) -> None:
    with pytest.raises(ValueError, match=r"rec.jsonl:2: not a frame record") as info:
        parse_frame_records([OLD_ENCODER, line], source="rec.jsonl")
    assert message in str(info.value)


def test_a_reader_of_one_end_refuses_the_others_lines() -> None:
    with pytest.raises(ValueError, match=r"dec.jsonl:1: a decoder's frame record, expected the encoder's"):
        parse_frame_records([OLD_DECODER], source="dec.jsonl", end="encoder")
