"""The released text-format vectors (``tests/vectors/fap/vectors.json``, proto/SPEC.md section 8):
``.fap`` files and FAP stream messages read as the file says, or refused with its exact error;
the stream's numbering; the frames a file written from a stream holds."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from proto.fap_file import (
    FapFile,
    FapFileError,
    FapFrame,
    StreamNumbering,
    format_fap,
    frames_at_frame_rate,
    parse_fap,
    parse_stream_frame,
)

VECTORS = json.loads((Path(__file__).parents[1] / "vectors" / "fap" / "vectors.json").read_text())


def frame_json(frame: FapFrame) -> dict[str, Any]:
    return {
        "number": frame.number,
        "values": {str(k): v for k, v in frame.values.items()},
        "viseme": None if frame.viseme is None else list(frame.viseme),
        "expression": None if frame.expression is None else list(frame.expression),
    }


@pytest.mark.parametrize("case", VECTORS["files"], ids=lambda c: c["name"])
def test_released_fap_files_read_as_released(case: dict[str, Any]) -> None:
    if "error" in case:
        with pytest.raises(FapFileError) as info:
            parse_fap(case["text"])
        assert f"FapFileError: {info.value}" == case["error"]
        return
    parsed = parse_fap(case["text"])
    expected = case["parsed"]
    assert (parsed.version, parsed.name, parsed.fps, parsed.n_frames_declared) == (
        expected["version"],
        expected["name"],
        expected["fps"],
        expected["n_frames_declared"],
    )
    assert [frame_json(f) for f in parsed.frames] == expected["frames"]


def test_the_writer_writes_the_released_file_byte_for_byte() -> None:
    case = next(c for c in VECTORS["files"] if c["name"] == "facecodec-written")
    parsed = parse_fap(case["text"])
    assert format_fap(parsed) == case["text"]
    assert not case["text"].startswith("#")  # Greta reads a file that starts with a comment as empty
    assert format_fap(FapFile(version="2.1", name="x", fps=25, n_frames_declared=0)) == "2.1 x 25 0\n"


@pytest.mark.parametrize("case", VECTORS["stream"], ids=lambda c: c["name"])
def test_released_stream_messages_read_as_released(case: dict[str, Any]) -> None:
    if "error" in case:
        with pytest.raises(FapFileError) as info:
            parse_stream_frame(case["text"])
        assert f"FapFileError: {info.value}" == case["error"]
        return
    parsed = parse_stream_frame(case["text"])
    assert parsed.fps == case["parsed"]["fps"] and parsed.timestamp_us == case["parsed"]["timestamp_us"]
    assert frame_json(parsed.frame) == case["parsed"]["frame"]


@pytest.mark.parametrize("case", VECTORS["numbering"], ids=lambda c: c["name"])
def test_released_stream_numbers(case: dict[str, Any]) -> None:
    numbering = StreamNumbering(fps=case["fps"])
    assert [numbering.number(t) for t in case["capture_us"]] == case["numbers"]


@pytest.mark.parametrize("case", VECTORS["contiguous"], ids=lambda c: c["name"])
def test_released_files_from_streams(case: dict[str, Any]) -> None:
    frames = [FapFrame(number=n, values={3: v}) for n, v in zip(case["numbers"], case["values"], strict=True)]
    contiguous = frames_at_frame_rate(frames, max_gap=case["max_gap"])
    assert [f.values[3] for f in contiguous] == case["file_values"]
    assert [f.number for f in contiguous] == list(range(len(contiguous)))
