"""The parameter-frame wire format, versions 1 and 2 (``proto/SPEC.md`` is the byte-by-byte spec).

A stream of frames carries, per video frame, the quantised articulatory parameters and head
pose of one speaker (and optionally MPEG-4 FAPs). Key frames carry absolute values, the
speaker-model version id and the stream's timing; predicted frames carry only the differences
from the previous *reconstructed* frame, adaptive-Rice coded, so encoder and decoder never drift.

Version 2 (SPEC section 6) has an 8-bit predicted-frame header (frames whose byte 0 is below
0x80, so that 0xF2 stays an unknown v1 version, as a released v1 vector says), a per-value
choice of first- or second-order prediction made at each key frame, and a FAP section predicted
from the frame's own values through the speaker model's integer :class:`FapPredictor`, of which
only the (sparse) residual is sent. A decoder tells the versions apart by byte 0.

Everything here is pure: bytes in, typed frames out, and back. Decoding any byte string either
succeeds or raises :class:`WireFormatError` (with an exact message): never another exception,
never a hang, never unbounded memory.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from proto.bits import BitReader, BitWriter, RiceState, TruncatedError
from proto.fap import FAP_BY_NUMBER

if TYPE_CHECKING:
    from proto.quantisation import FapPredictor

__all__ = [
    "MAGIC_NIBBLE",
    "VERSION",
    "DecoderState",
    "QuantisedFrame",
    "StreamGapError",
    "WireFormatError",
    "decode_frame",
    "encode_frame",
]

MAGIC_NIBBLE = 0xF
VERSION = 1
VERSION_2 = 2
SEQ_BITS_P2 = 4
MAX_ABS_VALUE = (1 << 23) - 1
MAX_N_ALPHA = 15
SEQ_BITS_P = 6
MAX_TIMESTAMP_US = (1 << 56) - 1
MAX_FRAME_BYTES = 4096


class WireFormatError(ValueError):
    """A byte string is not a valid v1 parameter frame (or does not follow its stream)."""


class StreamGapError(WireFormatError):
    """A predicted frame cannot be decoded: no key frame yet, or frames were lost. Ask for a key
    frame; the stream recovers at the next one. ``frames_lost`` counts the missing frames (mod 64)
    when a gap was seen, else 0."""

    def __init__(self, message: str, *, frames_lost: int = 0) -> None:
        super().__init__(message)
        self.frames_lost = frames_lost


@dataclass(frozen=True, slots=True)
class QuantisedFrame:
    """One frame in quantised units (what the wire carries, losslessly).

    Attributes
    ----------
    key
        Key frame (absolute values) or predicted frame.
    sequence
        Frame number (uint32, wraps).
    timestamp_us
        Capture time, microseconds since the Unix epoch (56 bits).
    period_100us
        Nominal frame period in units of 100 us (key frames; copied into predicted frames).
    confidence
        Tracking confidence, 0-255 (255 = certain).
    model_id
        First 8 bytes of the speaker-model version id (sha256).
    values
        Quantised ``alpha`` (``n_alpha`` values), then ``t`` (3) and ``r`` (3): integers in units
        of the stream's quantisation steps.
    n_alpha
        Number of articulatory parameters.
    fap_numbers
        FAPs carried (ascending, 3..68), empty when the frame has no FAP section.
    faps
        Quantised FAP values (``FAP / QP``), one per ``fap_numbers`` entry.
    """

    key: bool
    sequence: int
    timestamp_us: int
    period_100us: int
    confidence: int
    model_id: bytes
    values: tuple[int, ...]
    n_alpha: int
    fap_numbers: tuple[int, ...] = ()
    faps: tuple[int, ...] = ()
    version: int = VERSION
    second_order: tuple[bool, ...] = ()

    def __post_init__(self) -> None:
        if self.version not in (VERSION, VERSION_2):
            raise WireFormatError(f"unknown version {self.version}")
        if self.second_order and (self.version != VERSION_2 or len(self.second_order) != len(self.values)):
            raise WireFormatError("value out of range: predictor mask")
        if not 0 <= self.sequence < 1 << 32:
            raise WireFormatError("value out of range: sequence")
        if not 0 <= self.timestamp_us <= MAX_TIMESTAMP_US:
            raise WireFormatError("value out of range: timestamp")
        if not 1 <= self.period_100us < 1 << 16:
            raise WireFormatError("value out of range: period")
        if not 0 <= self.confidence <= 255:
            raise WireFormatError("value out of range: confidence")
        if len(self.model_id) != 8:
            raise WireFormatError("value out of range: model id must be 8 bytes")
        if not 1 <= self.n_alpha <= MAX_N_ALPHA or len(self.values) != self.n_alpha + 6:
            raise WireFormatError("value out of range: parameter count")
        if any(abs(v) > MAX_ABS_VALUE for v in self.values):
            raise WireFormatError("value out of range: parameter")
        if len(self.faps) != len(self.fap_numbers) or list(self.fap_numbers) != sorted(set(self.fap_numbers)):
            raise WireFormatError("value out of range: FAP numbers")
        for number, q in zip(self.fap_numbers, self.faps, strict=True):
            spec = FAP_BY_NUMBER.get(number)
            if spec is None or number < 3:
                raise WireFormatError(f"value out of range: FAP {number} cannot be carried")
            if abs(q) > spec.i_max:
                raise WireFormatError(f"value out of range: FAP {number}")


@dataclass(frozen=True, slots=True)
class DecoderState:
    """What both ends remember between frames: the last reconstructed frame and the adaptive
    code states (reset by every key frame). Immutable: each call returns a new state."""

    last: QuantisedFrame
    rice: tuple[tuple[int, int], ...]
    fap_rice: tuple[tuple[int, int], ...]
    #: Version 2: the frame before ``last`` since the key frame (second-order prediction).
    before: QuantisedFrame | None = None


def _states(pairs: Sequence[tuple[int, int]], *, tight: bool = False) -> list[RiceState]:
    out = []
    for a, n in pairs:
        s = RiceState(tight=tight)
        s.a, s.n = a, n
        out.append(s)
    return out


def _freeze(states: Sequence[RiceState]) -> tuple[tuple[int, int], ...]:
    return tuple((s.a, s.n) for s in states)


def _fresh(n: int) -> list[RiceState]:
    return [RiceState() for _ in range(n)]


def _check_follows(frame: QuantisedFrame, state: DecoderState | None, version: int) -> DecoderState:
    """The state a predicted ``frame`` of ``version`` is coded against, or the error why it
    cannot be."""
    if state is None or state.last.version != version:
        raise StreamGapError("predicted frame without a key frame")
    last = state.last
    if frame.sequence != (last.sequence + 1) % (1 << 32):
        raise StreamGapError(
            f"sequence gap: expected {(last.sequence + 1) % (1 << 32)}, got {frame.sequence}"
        )
    if (
        frame.model_id != last.model_id
        or frame.n_alpha != last.n_alpha
        or frame.fap_numbers != last.fap_numbers
    ):
        raise WireFormatError(
            "value out of range: a predicted frame cannot change model, parameters or FAP set"
        )
    return state


def _write_key_fields(w: BitWriter, frame: QuantisedFrame) -> None:
    """A key frame's fields from ``sequence`` to ``confidence`` (both versions)."""
    w.u(frame.sequence, 32)
    w.u(frame.timestamp_us, 56)
    w.u(frame.period_100us, 16)
    w.u(int.from_bytes(frame.model_id, "big"), 64)
    w.u(frame.n_alpha, 4)
    w.u(frame.confidence, 8)


def _read_key_fields(r: BitReader) -> tuple[int, int, int, bytes, int, int]:
    """``sequence, timestamp, period, model_id, n_alpha, confidence`` of a key frame, the count
    and the period checked after ``n_alpha`` (SPEC section 3)."""
    sequence = r.u(32)
    timestamp = r.u(56)
    period = r.u(16)
    model_id = r.u(64).to_bytes(8, "big")
    n_alpha = r.u(4)
    if not 1 <= n_alpha <= MAX_N_ALPHA:
        raise WireFormatError("value out of range: parameter count")
    if period == 0:
        raise WireFormatError("value out of range: period")
    return sequence, timestamp, period, model_id, n_alpha, r.u(8)


def encode_frame(
    frame: QuantisedFrame, state: DecoderState | None, *, fap_predictor: FapPredictor | None = None
) -> tuple[bytes, DecoderState]:
    """Encode ``frame`` in its :attr:`~QuantisedFrame.version`; predicted frames are coded
    against ``state`` (the previous reconstruction).

    Returns the bytes and the state both ends hold after this frame. A predicted frame must
    follow the state's frame directly (``sequence + 1``), use the same model, parameter count
    and FAP set; its timestamp is reconstructed at 1 ms resolution (``state.last`` holds the
    reconstruction the next frame is predicted from). Version 2 frames with FAPs need the
    model's ``fap_predictor``.
    """
    if frame.version == VERSION_2:
        return _encode_v2(frame, state, fap_predictor)
    w = BitWriter()
    w.u(MAGIC_NIBBLE << 4 | VERSION, 8)
    w.u(int(frame.key), 1)
    w.u(int(bool(frame.fap_numbers)), 1)
    if frame.key:
        w.u(1, 1)
        _write_key_fields(w, frame)
        for v in frame.values:
            w.se(v)
        if frame.fap_numbers:
            present = set(frame.fap_numbers)
            for number in range(1, 69):
                w.u(int(number in present), 1)
            for q in frame.faps:
                w.se(q)
        reconstructed = frame
        rice, fap_rice = _fresh(len(frame.values)), _fresh(len(frame.faps))
    else:
        state = _check_follows(frame, state, VERSION)
        last = state.last
        confidence_changed = frame.confidence != last.confidence
        w.u(int(confidence_changed), 1)
        w.u(frame.sequence % (1 << SEQ_BITS_P), SEQ_BITS_P)
        expected_us = last.timestamp_us + 100 * last.period_100us
        deviation_ms = round((frame.timestamp_us - expected_us) / 1000)
        w.se(deviation_ms)
        if confidence_changed:
            w.u(frame.confidence, 8)
        rice, fap_rice = _states(state.rice), _states(state.fap_rice)
        for v, prev, s in zip(frame.values, last.values, rice, strict=True):
            w.ar(v - prev, s)
        for q, prev, s in zip(frame.faps, last.faps, fap_rice, strict=True):
            w.ar(q - prev, s)
        timestamp = min(max(expected_us + 1000 * deviation_ms, 0), MAX_TIMESTAMP_US)
        reconstructed = replace(frame, key=False, timestamp_us=timestamp, period_100us=last.period_100us)
    data = w.to_bytes()
    return data, DecoderState(last=reconstructed, rice=_freeze(rice), fap_rice=_freeze(fap_rice))


def decode_frame(
    data: bytes, state: DecoderState | None, *, fap_predictor: FapPredictor | None = None
) -> tuple[QuantisedFrame, DecoderState]:
    """Decode one frame of either version (byte 0 tells); predicted frames need the ``state``
    returned by the previous call, version 2 FAP sections the model's ``fap_predictor``.

    Raises
    ------
    StreamGapError
        A predicted frame with no key frame before it, or after lost frames.
    WireFormatError
        ``truncated frame``, ``bad magic 0x..``, ``unknown version N``, ``length mismatch: ...``
        or ``value out of range: ...``.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireFormatError("frame must be bytes")
    data = bytes(data)
    if len(data) == 0:
        raise WireFormatError("truncated frame")
    if len(data) > MAX_FRAME_BYTES:
        raise WireFormatError(f"length mismatch: {len(data)} bytes exceeds the {MAX_FRAME_BYTES}-byte limit")
    version_2 = data[0] >> 7 == 0  # a v2 frame: its first bit is 0, byte 0 is bitstream
    if not version_2:
        if data[0] >> 4 != MAGIC_NIBBLE:
            raise WireFormatError(f"bad magic 0x{data[0]:02x}")
        if data[0] & 0x0F != VERSION:
            raise WireFormatError(f"unknown version {data[0] & 0x0F}")
    r = BitReader(data if version_2 else data[1:])
    try:
        if version_2:
            r.u(1)
            frame, new_state = _decode_v2(r, bool(r.u(1)), state, fap_predictor)
        else:
            frame, new_state = _decode_body(r, state)
    except TruncatedError:
        raise WireFormatError("truncated frame") from None
    except WireFormatError:
        raise
    except ValueError as exc:  # exp-golomb overflow and similar
        raise WireFormatError(f"value out of range: {exc}") from None
    if r.remaining >= 8 or not r.padding_is_zero():
        raise WireFormatError(f"length mismatch: {len(data)} bytes, frame ends earlier")
    return frame, new_state


def _decode_body(r: BitReader, state: DecoderState | None) -> tuple[QuantisedFrame, DecoderState]:
    key = bool(r.u(1))
    has_faps = bool(r.u(1))
    confidence_flag = bool(r.u(1))
    if key:
        if not confidence_flag:
            raise WireFormatError("value out of range: key frames carry the confidence")
        sequence, timestamp, period, model_id, n_alpha, confidence = _read_key_fields(r)
        values = tuple(r.se() for _ in range(n_alpha + 6))
        fap_numbers: tuple[int, ...] = ()
        faps: tuple[int, ...] = ()
        if has_faps:
            fap_numbers = tuple(n for n in range(1, 69) if r.u(1))
            if not fap_numbers:
                raise WireFormatError("value out of range: empty FAP mask")
            faps = tuple(r.se() for _ in fap_numbers)
        frame = QuantisedFrame(
            key=True,
            sequence=sequence,
            timestamp_us=timestamp,
            period_100us=period,
            confidence=confidence,
            model_id=model_id,
            values=values,
            n_alpha=n_alpha,
            fap_numbers=fap_numbers,
            faps=faps,
        )
        return frame, DecoderState(
            last=frame, rice=_freeze(_fresh(len(values))), fap_rice=_freeze(_fresh(len(faps)))
        )
    if state is None or state.last.version != VERSION:
        raise StreamGapError("predicted frame without a key frame")
    last = state.last
    if has_faps != bool(last.fap_numbers):
        raise StreamGapError("predicted frame does not match the key frame's FAP set")
    seq_low = r.u(SEQ_BITS_P)
    expected = (last.sequence + 1) % (1 << 32)
    if seq_low != expected % (1 << SEQ_BITS_P):
        step = (seq_low - expected) % (1 << SEQ_BITS_P)
        want = expected % (1 << SEQ_BITS_P)
        raise StreamGapError(
            f"sequence gap: expected {want} (mod 64), got {seq_low}, {step} frames lost", frames_lost=step
        )
    deviation_ms = r.se()
    expected_us = last.timestamp_us + 100 * last.period_100us
    timestamp = expected_us + 1000 * deviation_ms
    if not 0 <= timestamp <= MAX_TIMESTAMP_US:
        raise WireFormatError("value out of range: timestamp")
    confidence = r.u(8) if confidence_flag else last.confidence
    rice, fap_rice = _states(state.rice), _states(state.fap_rice)
    values = tuple(prev + r.ar(s) for prev, s in zip(last.values, rice, strict=True))
    faps = tuple(prev + r.ar(s) for prev, s in zip(last.faps, fap_rice, strict=True))
    frame = QuantisedFrame(
        key=False,
        sequence=expected,
        timestamp_us=timestamp,
        period_100us=last.period_100us,
        confidence=confidence,
        model_id=last.model_id,
        values=values,
        n_alpha=last.n_alpha,
        fap_numbers=last.fap_numbers,
        faps=faps,
    )
    return frame, DecoderState(last=frame, rice=_freeze(rice), fap_rice=_freeze(fap_rice))


# ---------------------------------------------------------------------------------------------
# Version 2 (SPEC.md section 6)


def _predictions(state: DecoderState) -> tuple[int, ...]:
    """What a v2 predicted frame's values are coded against: the last value, or ``2 last -
    before`` for the key frame's second-order values once two frames follow the key frame."""
    last, before = state.last, state.before
    if before is None:
        return last.values
    return tuple(
        2 * a - b if second else a
        for a, b, second in zip(last.values, before.values, last.second_order, strict=True)
    )


def _fap_prediction(
    values: tuple[int, ...], numbers: tuple[int, ...], predictor: FapPredictor | None
) -> tuple[int, ...]:
    if predictor is None:
        raise WireFormatError("value out of range: a v2 FAP section needs the speaker model's FAP predictor")
    unknown = [n for n in numbers if n not in predictor.numbers]
    if unknown:
        raise WireFormatError(f"value out of range: FAP {unknown[0]} cannot be predicted")
    if len(predictor.weights[0]) != len(values):
        raise WireFormatError("value out of range: the FAP predictor is of another model")
    return predictor.predict(values, numbers)


def _fap_residuals_of(frame: QuantisedFrame, predictor: FapPredictor | None) -> list[int]:
    """A frame's FAPs minus their prediction from its own values: what a predicted frame's FAP
    section is coded against (the head FAPs' small-angle error changes slowly)."""
    predicted = _fap_prediction(frame.values, frame.fap_numbers, predictor)
    return [q - p for q, p in zip(frame.faps, predicted, strict=True)]


def _write_fap_residuals(w: BitWriter, residuals: Sequence[int]) -> None:
    nonzero = [(i, e) for i, e in enumerate(residuals) if e]
    w.ue(len(nonzero))
    previous = -1
    for i, e in nonzero:
        w.ue(i - previous - 1)
        w.se(e)
        previous = i


def _read_fap_residuals(r: BitReader, n: int) -> list[int]:
    count = r.ue()
    if count > n:
        raise WireFormatError("value out of range: FAP residual count")
    out = [0] * n
    index = -1
    for _ in range(count):
        index += r.ue() + 1
        if index >= n:
            raise WireFormatError("value out of range: FAP residual index")
        out[index] = r.se()
        if out[index] == 0:
            raise WireFormatError("value out of range: zero FAP residual")
    return out


def _encode_v2(
    frame: QuantisedFrame, state: DecoderState | None, predictor: FapPredictor | None
) -> tuple[bytes, DecoderState]:
    w = BitWriter()
    n = len(frame.values)
    if frame.key:
        w.u(0b01, 2)
        w.u(int(bool(frame.fap_numbers)), 1)
        _write_key_fields(w, frame)
        second = frame.second_order or (False,) * n
        for flag in second:
            w.u(int(flag), 1)
        for v in frame.values:
            w.se(v)
        if frame.fap_numbers:
            all_predicted = predictor is not None and frame.fap_numbers == predictor.numbers
            w.u(int(all_predicted), 1)
            if not all_predicted:
                present = set(frame.fap_numbers)
                for number in range(1, 69):
                    w.u(int(number in present), 1)
            predicted = _fap_prediction(frame.values, frame.fap_numbers, predictor)
            _write_fap_residuals(w, [q - p for q, p in zip(frame.faps, predicted, strict=True)])
        reconstructed = replace(frame, second_order=second)
        return w.to_bytes(), DecoderState(last=reconstructed, rice=_freeze(_fresh(n)), fap_rice=())
    state = _check_follows(frame, state, VERSION_2)
    last = state.last
    w.u(0b00, 2)
    w.u(frame.sequence % (1 << SEQ_BITS_P2), SEQ_BITS_P2)
    expected_us = last.timestamp_us + 100 * last.period_100us
    deviation_ms = round((frame.timestamp_us - expected_us) / 1000)
    w.u(int(deviation_ms != 0), 1)
    if deviation_ms:
        w.se(deviation_ms)
    confidence_changed = frame.confidence != last.confidence
    w.u(int(confidence_changed), 1)
    if confidence_changed:
        w.u(frame.confidence, 8)
    rice = _states(state.rice, tight=True)
    for v, p, s in zip(frame.values, _predictions(state), rice, strict=True):
        w.ar(v - p, s)
    if frame.fap_numbers:
        predicted = _fap_prediction(frame.values, frame.fap_numbers, predictor)
        before = _fap_residuals_of(last, predictor)
        _write_fap_residuals(w, [q - p - b for q, p, b in zip(frame.faps, predicted, before, strict=True)])
    timestamp = min(max(expected_us + 1000 * deviation_ms, 0), MAX_TIMESTAMP_US)
    reconstructed = replace(
        frame,
        key=False,
        timestamp_us=timestamp,
        period_100us=last.period_100us,
        second_order=last.second_order,
    )
    return w.to_bytes(), DecoderState(last=reconstructed, rice=_freeze(rice), fap_rice=(), before=last)


def _decode_v2(
    r: BitReader, key: bool, state: DecoderState | None, predictor: FapPredictor | None
) -> tuple[QuantisedFrame, DecoderState]:
    if key:
        has_faps = bool(r.u(1))
        sequence, timestamp, period, model_id, n_alpha, confidence = _read_key_fields(r)
        n = n_alpha + 6
        second = tuple(bool(r.u(1)) for _ in range(n))
        values = tuple(r.se() for _ in range(n))
        fap_numbers: tuple[int, ...] = ()
        faps: tuple[int, ...] = ()
        if has_faps:
            if r.u(1):  # the predictor's whole FAP set
                if predictor is None:
                    raise WireFormatError(
                        "value out of range: a v2 FAP section needs the speaker model's FAP predictor"
                    )
                fap_numbers = predictor.numbers
            else:
                fap_numbers = tuple(number for number in range(1, 69) if r.u(1))
            if not fap_numbers:
                raise WireFormatError("value out of range: empty FAP mask")
            if fap_numbers[0] < 3:
                raise WireFormatError(f"value out of range: FAP {fap_numbers[0]} cannot be carried")
            predicted = _fap_prediction(values, fap_numbers, predictor)
            residuals = _read_fap_residuals(r, len(fap_numbers))
            faps = tuple(p + e for p, e in zip(predicted, residuals, strict=True))
        frame = QuantisedFrame(
            key=True,
            sequence=sequence,
            timestamp_us=timestamp,
            period_100us=period,
            confidence=confidence,
            model_id=model_id,
            values=values,
            n_alpha=n_alpha,
            fap_numbers=fap_numbers,
            faps=faps,
            version=VERSION_2,
            second_order=second,
        )
        return frame, DecoderState(last=frame, rice=_freeze(_fresh(n)), fap_rice=())
    if state is None or state.last.version != VERSION_2:
        raise StreamGapError("predicted frame without a key frame")
    last = state.last
    seq_low = r.u(SEQ_BITS_P2)
    expected = (last.sequence + 1) % (1 << 32)
    want = expected % (1 << SEQ_BITS_P2)
    if seq_low != want:
        step = (seq_low - want) % (1 << SEQ_BITS_P2)
        raise StreamGapError(
            f"sequence gap: expected {want} (mod 16), got {seq_low}, {step} frames lost", frames_lost=step
        )
    deviation_ms = r.se() if r.u(1) else 0
    timestamp = last.timestamp_us + 100 * last.period_100us + 1000 * deviation_ms
    if not 0 <= timestamp <= MAX_TIMESTAMP_US:
        raise WireFormatError("value out of range: timestamp")
    confidence = r.u(8) if r.u(1) else last.confidence
    rice = _states(state.rice, tight=True)
    values = tuple(p + r.ar(s) for p, s in zip(_predictions(state), rice, strict=True))
    faps = ()
    if last.fap_numbers:
        predicted = _fap_prediction(values, last.fap_numbers, predictor)
        before = _fap_residuals_of(last, predictor)
        changes = _read_fap_residuals(r, len(last.fap_numbers))
        faps = tuple(p + b + d for p, b, d in zip(predicted, before, changes, strict=True))
    frame = QuantisedFrame(
        key=False,
        sequence=expected,
        timestamp_us=timestamp,
        period_100us=last.period_100us,
        confidence=confidence,
        model_id=last.model_id,
        values=values,
        n_alpha=last.n_alpha,
        fap_numbers=last.fap_numbers,
        faps=faps,
        version=VERSION_2,
        second_order=last.second_order,
    )
    return frame, DecoderState(last=frame, rice=_freeze(rice), fap_rice=(), before=last)
