"""MPEG-4 ``.fap`` text files: a reader as tolerant as real players and a writer they accept.

Grammar (``../shared/fap-samples/README.md``, reference section 5.1): ``#`` comment lines; a
header ``version name... fps nframes`` (version = first token, frame count = last, frame rate =
the one before, the name may contain spaces or a Windows path); then per frame a mask line of 68
``0``/``1`` tokens (some writers add a 69th, ignored) and a value line: the frame number, then
one integer per masked FAP in FAP order, where a masked FAP 1 (viseme) takes 4 tokens (Xface:
select1 select2 blend def) or 1 (Greta), and a masked FAP 2 (expression) takes 6. Separators are
spaces or tabs, line endings CRLF or LF, trailing spaces allowed; values written as floats are
rounded.

The writer emits ``2.1 <name> <fps> <n>``, LF endings, single spaces, 68-token masks, FAPs 1 and
2 unmasked, integer values and frames numbered from 0: what Xface, Greta, VREng and the visage
tools read.

The FAP stream (one zenoh message per frame, ``docs/fap.md``) is the same grammar without the
header: a comment ``# facecodec fps=<fps> timestamp_us=<us>`` carries the frame rate and the
capture time, then the mask and value lines, the frame number counting nominal periods from the
stream's first frame so that skipped camera frames leave gaps, and never repeating
(:class:`StreamNumbering`).
:func:`frames_at_frame_rate` turns such numbered frames into the contiguous frames of a file.

Pure text in, text out: the caller reads and writes the files.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

__all__ = [
    "FapFile",
    "FapFileError",
    "FapFrame",
    "StreamNumbering",
    "format_fap",
    "format_fap_frame",
    "format_fap_header",
    "format_stream_frame",
    "frames_at_frame_rate",
    "parse_fap",
    "parse_stream_frame",
]

N_FAPS = 68
VERSIONS = ("2.0", "2.1", "2.2")


class FapFileError(ValueError):
    """A malformed ``.fap`` file; the message starts with ``line N:``."""


@dataclass(frozen=True, slots=True)
class FapFrame:
    """One frame: its number, the low-level FAPs 3-68 present, and FAP 1 / FAP 2 tokens if masked."""

    number: int
    values: Mapping[int, int]
    viseme: tuple[int, ...] | None = None
    expression: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(dict(sorted(self.values.items()))))


@dataclass(frozen=True, slots=True)
class FapFile:
    """A parsed ``.fap`` file."""

    version: str
    name: str
    fps: float
    n_frames_declared: int
    frames: tuple[FapFrame, ...] = field(default_factory=tuple)


#: A number as ``.fap`` writers write it: ASCII digits only (Python's ``float`` and ``int`` would
#: also take ``'٣.٣'``, ``'1_000'`` or ``'infinity'``).
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def _float(token: str) -> float:
    """``token`` as a number, or ``ValueError``."""
    if not _NUMBER.fullmatch(token):
        raise ValueError(token)
    return float(token)


def _int(token: str, line: int, what: str) -> int:
    try:
        value = _float(token)
    except ValueError:
        raise FapFileError(f"line {line}: {what} {token!r} is not a number") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise FapFileError(f"line {line}: {what} {token!r} is not a finite number")
    return int(token) if token.lstrip("+-").isdigit() else int(round(value))


def parse_fap(text: str) -> FapFile:
    """Parse the text of a ``.fap`` file.

    Raises
    ------
    FapFileError
        ``line N: <reason>`` for a missing or bad header, an unsupported version, a mask line that
        is not 68 (or 69) zeros and ones, a value line with the wrong number of values for its
        mask, or a token that is not a number.
    """
    lines = [
        (i + 1, raw.split())
        for i, raw in enumerate(text.splitlines())
        if raw.strip() and not raw.lstrip().startswith("#")
    ]
    if not lines:
        raise FapFileError("line 1: no header (version name fps nframes)")
    header_line, header = lines[0]
    if len(header) < 3:
        raise FapFileError(
            f"line {header_line}: header needs 'version name fps nframes', got {len(header)} tokens"
        )
    version = header[0]
    if version not in VERSIONS:
        raise FapFileError(f"line {header_line}: unsupported version {version} (expected 2.0, 2.1 or 2.2)")
    try:
        fps = _float(header[-2])
    except ValueError:
        raise FapFileError(f"line {header_line}: frame rate {header[-2]!r} is not a number") from None
    if not (fps > 0 and fps < 10_000):
        raise FapFileError(f"line {header_line}: frame rate must be positive, got {header[-2]}")
    declared = _int(header[-1], header_line, "frame count")
    if declared < 0:
        raise FapFileError(f"line {header_line}: frame count must not be negative")
    name = " ".join(header[1:-2])
    frames = []
    body = lines[1:]
    k = 0
    while k < len(body):
        mask_line, mask_tokens = body[k]
        if len(mask_tokens) not in (N_FAPS, N_FAPS + 1) or any(t not in ("0", "1") for t in mask_tokens):
            raise FapFileError(
                f"line {mask_line}: mask needs {N_FAPS} tokens of 0 or 1, got {len(mask_tokens)} tokens"
            )
        mask = [number for number, t in enumerate(mask_tokens[:N_FAPS], start=1) if t == "1"]
        if k + 1 >= len(body):
            break  # a mask with no values at the end of the file: players stop there too
        value_line, tokens = body[k + 1]
        frames.append(_parse_values(value_line, tokens, mask))
        k += 2
    return FapFile(version=version, name=name, fps=fps, n_frames_declared=declared, frames=tuple(frames))


def _parse_values(line: int, tokens: Sequence[str], mask: Sequence[int]) -> FapFrame:
    if not tokens:
        raise FapFileError(f"line {line}: value line is empty")
    number = _int(tokens[0], line, "frame number")
    values = list(tokens[1:])
    low_level = [n for n in mask if n >= 3]
    fixed = len(low_level) + (6 if 2 in mask else 0)
    viseme_tokens = 0
    if 1 in mask:
        if len(values) == fixed + 4:
            viseme_tokens = 4
        elif len(values) == fixed + 1:
            viseme_tokens = 1
        else:
            raise FapFileError(
                f"line {line}: expected {fixed + 4} (or {fixed + 1}) values for the masked FAPs, "
                f"got {len(values)}"
            )
    elif len(values) != fixed:
        raise FapFileError(f"line {line}: expected {fixed} values for the masked FAPs, got {len(values)}")
    pos = 0
    viseme = expression = None
    if viseme_tokens:
        viseme = tuple(_int(t, line, "FAP 1 value") for t in values[:viseme_tokens])
        pos = viseme_tokens
    if 2 in mask:
        expression = tuple(_int(t, line, "FAP 2 value") for t in values[pos : pos + 6])
        pos += 6
    parsed = {n: _int(t, line, f"FAP {n} value") for n, t in zip(low_level, values[pos:], strict=True)}
    return FapFrame(number=number, values=parsed, viseme=viseme, expression=expression)


def format_fap_frame(index: int, values: Mapping[int, int]) -> str:
    """One frame as a mask line and a value line (``\n``-terminated): the unit of the standard
    FAP stream for MPEG-4 players, and of :func:`format_fap`. FAPs outside 3-68 are left out."""
    numbers = [n for n in sorted(values) if 3 <= n <= N_FAPS]
    present = set(numbers)
    mask = " ".join("1" if n in present else "0" for n in range(1, N_FAPS + 1))
    return mask + "\n" + " ".join([str(int(index)), *(str(int(values[n])) for n in numbers)]) + "\n"


def format_fap_header(*, name: str, fps: float, n_frames: int, version: str = "2.1") -> str:
    """The header line ``version name fps nframes`` (spaces in the name become ``_``)."""
    clean = "_".join(name.split()) or "facecodec"
    rate = str(int(fps)) if float(fps).is_integer() else repr(float(fps))
    return f"{version if version in VERSIONS else '2.1'} {clean} {rate} {int(n_frames)}\n"


def format_fap(fap: FapFile) -> str:
    """The text of ``fap`` as real players read it (see the module docstring)."""
    header = format_fap_header(name=fap.name, fps=fap.fps, n_frames=len(fap.frames), version=fap.version)
    return header + "".join(format_fap_frame(i, frame.values) for i, frame in enumerate(fap.frames))


_STREAM_COMMENT = "# facecodec"
MAX_STREAM_FRAME_CHARS = 4096


def format_stream_frame(*, number: int, timestamp_us: int, fps: float, values: Mapping[int, int]) -> str:
    """One message of the FAP stream: the timing comment, then :func:`format_fap_frame`."""
    rate = str(int(fps)) if float(fps).is_integer() else repr(float(fps))
    return f"{_STREAM_COMMENT} fps={rate} timestamp_us={int(timestamp_us)}\n" + format_fap_frame(
        number, values
    )


@dataclass(frozen=True, slots=True)
class StreamFrame:
    """One received FAP stream message: the frame, the nominal frame rate and the capture time
    (``None`` when the sender gave none: a plain mask and value line)."""

    frame: FapFrame
    fps: float | None
    timestamp_us: int | None


def parse_stream_frame(text: str, *, default_fps: float = 25.0) -> StreamFrame:
    """Parse one FAP stream message (a timing comment is optional, for other senders).

    Raises
    ------
    FapFileError
        A message over 4096 characters, a bad timing comment, or a frame that is not exactly one
        mask line and one value line.
    """
    if len(text) > MAX_STREAM_FRAME_CHARS:
        raise FapFileError(f"line 1: a FAP stream message is at most {MAX_STREAM_FRAME_CHARS} characters")
    fps: float | None = None
    timestamp: int | None = None
    for i, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        if tokens[:2] != ["#", "facecodec"]:
            continue
        for token in tokens[2:]:
            key, _, value = token.partition("=")
            try:
                if key == "fps":
                    fps = _float(value)
                elif key == "timestamp_us":
                    if not value.lstrip("-").isascii() or not value.lstrip("-").isdigit():
                        raise ValueError(value)
                    timestamp = int(value)
            except ValueError:
                raise FapFileError(f"line {i}: {key} {value!r} is not a number") from None
        if fps is not None and not 0 < fps < 10_000:
            raise FapFileError(f"line {i}: frame rate must be positive, got {fps}")
        if timestamp is not None and not 0 <= timestamp < 1 << 56:
            raise FapFileError(f"line {i}: timestamp_us out of range")
    parsed = parse_fap(format_fap_header(name="stream", fps=fps or default_fps, n_frames=1) + text)
    if len(parsed.frames) != 1:
        raise FapFileError(f"line 2: a FAP stream message holds one frame, got {len(parsed.frames)}")
    return StreamFrame(frame=parsed.frames[0], fps=fps, timestamp_us=timestamp)


@dataclass(slots=True)
class StreamNumbering:
    """The frame numbers of a FAP stream: the nominal period nearest the capture time, counted
    from the stream's first frame, or the number after the previous one when that is not later.

    ``number = max(previous + 1, floor((t - t0) * fps / 10^6 + 1/2))`` (float64, ``t`` in us):
    numbers follow capture time (a skipped camera frame leaves a gap) and never repeat, so that a
    file written from the stream keeps every frame. A frame captured more than half a period
    late takes the next period's number; the one after it, on time, then takes the number after
    that, and the lead closes at the next
    gap (``proto/SPEC.md``, section 8.2).
    """

    fps: float
    first_us: int | None = None
    previous: int = -1

    def number(self, capture_us: int) -> int:
        """The number of the frame captured at ``capture_us`` (microseconds, non-decreasing)."""
        if self.first_us is None:
            self.first_us = capture_us
        nominal = math.floor((capture_us - self.first_us) * self.fps / 1e6 + 0.5)  # half up
        self.previous = max(self.previous + 1, nominal)
        return self.previous


def frames_at_frame_rate(frames: Sequence[FapFrame], *, max_gap: int = 250) -> tuple[FapFrame, ...]:
    """Contiguous frames numbered from 0 for a file played at the stream's frame rate: frames in
    order of their numbers (a repeated or older number is dropped), the previous frame held over
    every gap of up to ``max_gap`` frames (a longer gap, e.g. a restarted sender, is closed)."""
    out: list[FapFrame] = []
    last: int | None = None
    for frame in frames:
        if last is not None and frame.number <= last:
            continue
        if last is not None and out:
            gap = frame.number - last - 1
            held = out[-1]
            for _ in range(gap if gap <= max_gap else 0):
                out.append(FapFrame(number=len(out), values=held.values))
        out.append(FapFrame(number=len(out), values=frame.values))
        last = frame.number
    return tuple(out)
