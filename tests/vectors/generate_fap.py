"""Writes ``tests/vectors/fap/vectors.json`` (run once, at its release; never regenerated).

The text formats of proto/SPEC.md section 8: ``.fap`` files as other tools write them and as
facecodec writes them, FAP stream messages, the stream's frame numbering and the contiguous
frames a file written from a stream holds. Each case gives the text and what a reader makes of
it, or its exact error.

    .venv/bin/python tests/vectors/generate_fap.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from proto.fap_file import (  # noqa: E402
    FapFile,
    FapFileError,
    FapFrame,
    StreamNumbering,
    format_fap,
    format_stream_frame,
    frames_at_frame_rate,
    parse_fap,
    parse_stream_frame,
)

OUT = Path(__file__).parent / "fap" / "vectors.json"


def mask(*numbers: int, extra: str = "") -> str:
    return " ".join("1" if n in numbers else "0" for n in range(1, 69)) + extra


def frame_json(frame: FapFrame) -> dict[str, Any]:
    return {
        "number": frame.number,
        "values": {str(k): v for k, v in frame.values.items()},
        "viseme": None if frame.viseme is None else list(frame.viseme),
        "expression": None if frame.expression is None else list(frame.expression),
    }


FILES: list[tuple[str, str, str]] = [
    (
        "facecodec-written",
        "what facecodec writes: 2.1, LF, one space, FAPs 1-2 unmasked, frames from 0",
        format_fap(
            FapFile(
                version="2.1",
                name="demo-a",
                fps=25,
                n_frames_declared=2,
                frames=(
                    FapFrame(number=0, values={3: 120, 48: -900}),
                    FapFrame(number=1, values={3: 96, 48: -880}),
                ),
            )
        ),
    ),
    (
        "crlf-tabs-path-name",
        "CRLF, tabs, a name with spaces and a Windows path, a 69th mask token, float values rounded",
        "2.1\tC:\\faces\\my speaker.fap 30 1\r\n" + mask(3, 4, extra=" 0") + "\r\n0\t12.6  -3.4 \r\n",
    ),
    (
        "viseme-xface",
        "FAP 1 masked with 4 tokens (Xface: select1 select2 blend def)",
        "2.0 xface 25 1\n" + mask(1, 3) + "\n0 3 7 40 0 55\n",
    ),
    (
        "viseme-greta-expression",
        "FAP 1 with 1 token (Greta) and FAP 2 with 6",
        "2.1 greta 25 1\n" + mask(1, 2, 5) + "\n0 9 1 2 3 4 5 6 -11\n",
    ),
    (
        "comment-lines",
        "comment lines between frames are skipped by this reader (not by every player: section 8.1)",
        "2.1 x 25 2\n" + mask(3) + "\n0 1\n# a comment\n" + mask(3) + "\n1 2\n",
    ),
    (
        "trailing-mask",
        "a mask with no value line at the end: reading stops there",
        "2.1 x 25 2\n" + mask(3) + "\n0 1\n" + mask(3) + "\n",
    ),
    ("no-header", "comments only", "# nothing\n"),
    ("bad-version", "version 3.0", "3.0 x 25 0\n"),
    ("bad-fps", "a frame rate that is not a number", "2.1 x fast 0\n"),
    ("zero-fps", "frame rate 0", "2.1 x 0 0\n"),
    ("short-mask", "a mask of 67 tokens", "2.1 x 25 1\n" + mask(3)[:-2] + "\n0 1\n"),
    ("value-count", "two values for one masked FAP", "2.1 x 25 1\n" + mask(3) + "\n0 1 2\n"),
    ("not-a-number", "a value that is not a number", "2.1 x 25 1\n" + mask(3) + "\n0 x\n"),
    (
        "not-ascii-digits",
        "Arabic-Indic digits are not numbers here",
        "2.1 x 25 1\n" + mask(3) + "\n0 \u0663\n",
    ),
]

STREAM: list[tuple[str, str, str]] = [
    (
        "facecodec-message",
        "a message as the encoder publishes it",
        format_stream_frame(number=7, timestamp_us=1_765_000_000_280_000, fps=25, values={3: 120, 48: -900}),
    ),
    ("other-sender", "a plain mask and value line: no timing (fps defaults to 25)", mask(3) + "\n0 1\n"),
    ("fractional-fps", "fps=29.97", "# facecodec fps=29.97 timestamp_us=0\n" + mask(3) + "\n0 1\n"),
    ("bad-fps", "fps=x", "# facecodec fps=x\n" + mask(3) + "\n0 1\n"),
    ("zero-fps", "fps=0", "# facecodec fps=0\n" + mask(3) + "\n0 1\n"),
    ("bad-timestamp", "timestamp_us=-5", "# facecodec timestamp_us=-5\n" + mask(3) + "\n0 1\n"),
    ("two-frames", "two frames in one message", mask(3) + "\n0 1\n" + mask(3) + "\n1 1\n"),
    ("too-long", "4097 characters", "#" * 4097),
]


def file_cases() -> list[dict[str, Any]]:
    out = []
    for name, note, text in FILES:
        case: dict[str, Any] = {"name": name, "note": note, "text": text}
        try:
            parsed = parse_fap(text)
        except FapFileError as exc:
            case["error"] = f"FapFileError: {exc}"
        else:
            case["parsed"] = {
                "version": parsed.version,
                "name": parsed.name,
                "fps": parsed.fps,
                "n_frames_declared": parsed.n_frames_declared,
                "frames": [frame_json(f) for f in parsed.frames],
            }
        out.append(case)
    return out


def stream_cases() -> list[dict[str, Any]]:
    out = []
    for name, note, text in STREAM:
        case: dict[str, Any] = {"name": name, "note": note, "text": text}
        try:
            parsed = parse_stream_frame(text)
        except FapFileError as exc:
            case["error"] = f"FapFileError: {exc}"
        else:
            case["parsed"] = {
                "fps": parsed.fps,
                "timestamp_us": parsed.timestamp_us,
                "frame": frame_json(parsed.frame),
            }
        out.append(case)
    return out


def numbering_cases() -> list[dict[str, Any]]:
    t0 = 1_765_000_000_000_000
    captures = {
        "on-time-with-skips": [t0 + 40_000 * i for i in (0, 1, 2, 5, 6, 7, 9)],
        "read-late": [t0, t0 + 40_000, t0 + 100_000, t0 + 120_000, t0 + 160_000, t0 + 241_000, t0 + 250_000],
        "30-fps-jitter": [
            t0 + round(1e6 * i / 30) + d for i, d in enumerate((0, 9_000, -9_000, 16_000, 17_000, 0))
        ],
    }
    out = []
    for name, times in captures.items():
        fps = 30 if name.startswith("30") else 25
        numbering = StreamNumbering(fps=fps)
        out.append(
            {"name": name, "fps": fps, "capture_us": times, "numbers": [numbering.number(t) for t in times]}
        )
    return out


def contiguous_cases() -> list[dict[str, Any]]:
    numbered = {
        "gaps-held": [0, 1, 2, 5, 6, 9],
        "repeat-and-late-dropped": [0, 1, 2, 2, 1, 3],
        "restart-closed": [0, 1, 2, 400, 401],
    }
    out = []
    for name, numbers in numbered.items():
        frames = [FapFrame(number=n, values={3: 10 * k}) for k, n in enumerate(numbers)]
        contiguous = frames_at_frame_rate(frames)
        out.append(
            {
                "name": name,
                "max_gap": 250,
                "numbers": numbers,
                "values": [10 * k for k in range(len(numbers))],
                "file_values": [f.values[3] for f in contiguous],
            }
        )
    return out


def main() -> None:
    if OUT.exists():
        raise SystemExit(f"{OUT} is released: never regenerated")
    OUT.parent.mkdir(exist_ok=True)
    document = {
        "version": 1,
        "files": file_cases(),
        "stream": stream_cases(),
        "numbering": numbering_cases(),
        "contiguous": contiguous_cases(),
    }
    OUT.write_text(json.dumps(document, indent=1, ensure_ascii=True) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
