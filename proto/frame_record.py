"""The per-frame record both ends write: one JSON line per frame (``docs/evaluation.md``).

``facecodec-encoder --record`` writes one line per published frame, ``facecodec-decoder
--record-dir`` one per decoded frame and speaker; both are :class:`FrameRecord`, written with
:meth:`FrameRecord.to_json` and read with :func:`parse_frame_records`, which every reader
(``facecodec-score``, the recording check, the demo, the benchmarks) uses. The two ends' lines
keep the fields they always had, plus ``format``:

encoder (``"format": "facecodec-encoder-record/1"``)
    ``sequence``, ``capture_us``, ``published_us``, ``source_index`` (the frame's index in its
    source), ``ms`` (tracking and publishing), ``bytes`` (the wire message), ``confidence``,
    ``lost``, ``reinitialised``, ``alpha``, ``pose`` (``[t (cm), r (rad)]``).
decoder (``"format": "facecodec-decoder-record/1"``)
    ``sequence``, ``timestamp_us`` (the sender's capture time), ``arrived_us``, ``rendered``,
    ``rendered_us``, ``latency_ms`` (capture to render), ``key`` (a key frame), ``confidence``,
    ``held``, ``alpha``, ``translation``, ``rotation``.

Lines written before ``format`` existed are read too (the end is told by ``pose`` against
``translation``). Times are microseconds of the writer's wall clock.

Pure: numpy and the standard library.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from proto.parameters import FaceParameters

__all__ = ["DECODER_FORMAT", "ENCODER_FORMAT", "FrameRecord", "parse_frame_records"]

ENCODER_FORMAT = "facecodec-encoder-record/1"
DECODER_FORMAT = "facecodec-decoder-record/1"

End = Literal["encoder", "decoder"]
_END_OF_FORMAT: dict[str, End] = {ENCODER_FORMAT: "encoder", DECODER_FORMAT: "decoder"}


@dataclass(frozen=True, slots=True)
class FrameRecord:
    """One frame as an end recorded it.

    Attributes
    ----------
    end
        ``"encoder"`` or ``"decoder"``: which end wrote it, and so which of the optional fields
        below it has (the others are ``None``).
    sequence
        The frame's 32-bit wire sequence number.
    parameters
        ``p = [alpha, t, r]`` as published (encoder) or decoded (decoder).
    confidence
        The tracker's confidence in ``[0, 1]``; 0 for a held frame.
    source_index, capture_us, published_us, ms, bytes, lost, reinitialised
        The encoder's: index in the source, capture and publication times (us), tracking and
        publishing time (ms), wire message size, tracker lost / re-initialised.
    timestamp_us, arrived_us, rendered, rendered_us, latency_ms, key, held
        The decoder's: the sender's capture time, arrival (us), whether the frame was drawn and
        when (us), capture-to-render latency (ms), key frame, held (confidence 0).
    """

    end: End
    sequence: int
    parameters: FaceParameters
    confidence: float
    source_index: int | None = None
    capture_us: int | None = None
    published_us: int | None = None
    ms: float | None = None
    bytes: int | None = None
    lost: bool | None = None
    reinitialised: bool | None = None
    timestamp_us: int | None = None
    arrived_us: int | None = None
    rendered: bool | None = None
    rendered_us: int | None = None
    latency_ms: float | None = None
    key: bool | None = None
    held: bool | None = None

    def __post_init__(self) -> None:
        if self.end not in ("encoder", "decoder"):
            raise ValueError(f"frame record: end must be 'encoder' or 'decoder', got {self.end!r}")

    def to_json(self) -> dict[str, Any]:
        """The record's JSON line (as an object): the fields of its end, rounded as written."""
        p = self.parameters
        alpha = [round(float(x), 6) for x in p.alpha]
        if self.end == "encoder":
            return {
                "format": ENCODER_FORMAT,
                "sequence": self.sequence,
                "capture_us": self.capture_us,
                "published_us": self.published_us,
                "source_index": self.source_index,
                "ms": None if self.ms is None else round(self.ms, 3),
                "bytes": self.bytes,
                "confidence": round(self.confidence, 4),
                "lost": self.lost,
                "reinitialised": self.reinitialised,
                "alpha": alpha,
                "pose": [round(float(x), 6) for x in p.pose],
            }
        return {
            "format": DECODER_FORMAT,
            "sequence": self.sequence,
            "timestamp_us": self.timestamp_us,
            "arrived_us": self.arrived_us,
            "rendered": self.rendered,
            "rendered_us": self.rendered_us,
            "latency_ms": None if self.latency_ms is None else round(self.latency_ms, 3),
            "key": self.key,
            "confidence": round(self.confidence, 4),
            "held": self.held,
            "alpha": alpha,
            "translation": [round(float(x), 6) for x in p.translation],
            "rotation": [round(float(x), 6) for x in p.rotation],
        }

    def to_line(self) -> str:
        """:meth:`to_json` as one line of text, without the newline."""
        return json.dumps(self.to_json())

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> FrameRecord:
        """Parse one line's object (either end's, with or without ``format``).

        Raises
        ------
        ValueError
            Not an object, an unknown ``format``, or a missing or malformed field (named).
        """
        if not isinstance(data, Mapping):
            raise ValueError("a frame record must be a JSON object")
        end = _end_of(data)
        try:
            sequence, confidence = int(data["sequence"]), float(data.get("confidence", 1.0))
            if end == "encoder":
                parameters = FaceParameters.from_pose(data["alpha"], data["pose"])
            else:
                parameters = FaceParameters(
                    alpha=np.asarray(data["alpha"], dtype=np.float64),
                    translation=np.asarray(data["translation"], dtype=np.float64),
                    rotation=np.asarray(data["rotation"], dtype=np.float64),
                )
            if end == "encoder":
                return cls(
                    end=end,
                    sequence=sequence,
                    parameters=parameters,
                    confidence=confidence,
                    source_index=int(data["source_index"]),
                    capture_us=_optional(int, data.get("capture_us")),
                    published_us=_optional(int, data.get("published_us")),
                    ms=_optional(float, data.get("ms")),
                    bytes=_optional(int, data.get("bytes")),
                    lost=bool(data.get("lost", False)),
                    reinitialised=bool(data.get("reinitialised", False)),
                )
            return cls(
                end=end,
                sequence=sequence,
                parameters=parameters,
                confidence=confidence,
                timestamp_us=int(data["timestamp_us"]),
                arrived_us=_optional(int, data.get("arrived_us")),
                rendered=bool(data.get("rendered", False)),
                rendered_us=_optional(int, data.get("rendered_us")),
                latency_ms=_optional(float, data.get("latency_ms")),
                key=bool(data.get("key", False)),
                held=bool(data.get("held", False)),
            )
        except KeyError as exc:
            raise ValueError(f"missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"malformed field ({exc})") from None


def _end_of(data: Mapping[str, Any]) -> End:
    if "format" in data:
        end = _END_OF_FORMAT.get(data["format"]) if isinstance(data["format"], str) else None
        if end is None:
            raise ValueError(f"unknown format {data['format']!r} (known: {sorted(_END_OF_FORMAT)})")
        return end
    return "encoder" if "pose" in data or "source_index" in data else "decoder"


def _optional(kind: type[int] | type[float], value: Any) -> Any:
    return None if value is None else kind(value)


def parse_frame_records(lines: Iterable[str], *, source: str, end: End | None = None) -> list[FrameRecord]:
    """The records of a record file's lines (blank lines skipped).

    Parameters
    ----------
    lines
        The file's lines.
    source
        The file's name, for errors.
    end
        When given, a line of the other end is refused.

    Raises
    ------
    ValueError
        ``"<source>:<line>: not a frame record (...)"`` naming the first bad line.
    """
    records = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = FrameRecord.from_json(json.loads(line))
        except ValueError as exc:
            raise ValueError(f"{source}:{number}: not a frame record ({exc})") from None
        if end is not None and record.end != end:
            raise ValueError(f"{source}:{number}: a {record.end}'s frame record, expected the {end}'s")
        records.append(record)
    return records
