"""Parameter streams: the sender's and the receiver's side of the v1 wire format.

:class:`StreamEncoder` quantises each frame's ``alpha``, pose and FAPs, decides key frames (the
first frame, at least every ``key_interval_s``, and whenever one is requested, e.g. by a late
joiner), and predicts from what the decoder reconstructs. :class:`StreamDecoder` turns bytes
back into :class:`ParameterFrame` values; after a lost frame it reports the gap and waits for
the next key frame (``needs_key_frame``), so it never drifts and never shows a wrong face.

Pure: no clocks (timestamps are passed in), no I/O.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from proto.fap import FAP_BY_NUMBER, ROTATION_FAPS, fap_limits, head_angles_au, quantise_faps
from proto.parameters import FaceParameters
from proto.quantisation import FapPredictor, dequantise, quantise
from proto.wire import (
    VERSION,
    VERSION_2,
    DecoderState,
    QuantisedFrame,
    StreamGapError,
    WireFormatError,
    decode_frame,
    encode_frame,
)

F64 = NDArray[np.float64]

__all__ = ["ParameterFrame", "StreamDecoder", "StreamEncoder"]


@dataclass(frozen=True, slots=True)
class ParameterFrame:
    """A decoded frame in physical units.

    Attributes
    ----------
    sequence, timestamp_us, key, confidence, model_id
        As on the wire (confidence scaled to ``[0, 1]``).
    parameters
        The dequantised ``p = [alpha, t, r]``.
    faps
        FAP number -> value in FAP units (FAPU or 1e-5 rad), empty without a FAP section.
    """

    sequence: int
    timestamp_us: int
    key: bool
    confidence: float
    model_id: bytes
    parameters: FaceParameters
    faps: Mapping[int, float] = field(default_factory=dict)


class StreamEncoder:
    """Encode one speaker's frames.

    Parameters
    ----------
    model_id
        First 8 bytes of the speaker-model version id.
    steps
        The model's quantisation steps (``K + 6``).
    fps
        Nominal frame rate.
    key_interval_s
        Longest time between key frames.
    fap_numbers
        FAPs to carry in every frame (empty: no FAP section).
    version
        Wire format version, 1 or 2 (``SPEC.md`` section 6).
    fap_predictor
        Version 2 with FAPs: the model's integer FAP predictor. The v2 FAP section then carries
        the model's FAPs of the frame's own transmitted parameters (so the jaw and lip FAPs cost
        nothing) and the head FAPs' exact values, as residuals against the predictor.
    """

    def __init__(
        self,
        *,
        model_id: bytes,
        steps: Sequence[float],
        fps: float,
        key_interval_s: float = 1.0,
        fap_numbers: Sequence[int] = (),
        first_sequence: int = 0,
        version: int = VERSION,
        fap_predictor: FapPredictor | None = None,
    ) -> None:
        if len(model_id) != 8:
            raise ValueError("model_id must be 8 bytes")
        if not 0 < fps <= 1000:
            raise ValueError(f"fps must be in (0, 1000], got {fps}")
        self.model_id = bytes(model_id)
        self.steps = tuple(float(s) for s in steps)
        self.n_alpha = len(self.steps) - 6
        self.period_100us = max(1, round(1e4 / fps))
        self.key_every = max(1, int(round(key_interval_s * fps)))
        self.fap_numbers = tuple(sorted(fap_numbers))
        self._state: DecoderState | None = None
        self._sequence = first_sequence % (1 << 32)
        self._since_key = 0
        self._key_requested = True
        if version not in (VERSION, VERSION_2):
            raise ValueError(f"wire version must be 1 or 2, got {version}")
        if version == VERSION_2 and self.fap_numbers and fap_predictor is None:
            raise ValueError("a version 2 stream with FAPs needs the model's fap_predictor")
        self.version = version
        self.fap_predictor = fap_predictor
        # Version 2: |first-order| and |second-order| residuals per value since the key frame,
        # from which the next key frame picks each value's predictor.
        n = len(self.steps)
        self._cost = [[0, 0] for _ in range(n)]
        self._second_order: tuple[bool, ...] = (False,) * n
        self._history: list[tuple[int, ...]] = []
        self._head_residual: dict[int, int] = {}

    def request_key_frame(self) -> None:
        """Make the next frame a key frame (a receiver joined late or lost frames)."""
        self._key_requested = True

    @property
    def next_sequence(self) -> int:
        """The sequence number the next encoded frame will carry."""
        return self._sequence

    def encode(
        self,
        parameters: FaceParameters,
        *,
        timestamp_us: int,
        confidence: float = 1.0,
        faps: Mapping[int, float] | None = None,
    ) -> bytes:
        """The next frame's bytes for ``parameters`` captured at ``timestamp_us`` (us since the
        Unix epoch), with the tracking ``confidence`` (0 = held) and, when the stream carries
        them, the ``faps`` (FAP units)."""
        values = quantise(parameters, steps=self.steps)
        q_faps: tuple[int, ...] = ()
        if self.fap_numbers:
            if faps is None:
                raise ValueError("this stream carries FAPs: pass faps")
            if self.version == VERSION_2:  # the model's FAPs of the values (_v2_faps)
                q_faps = self._v2_faps(values)
            else:
                carried = quantise_faps({n: faps[n] for n in self.fap_numbers}, in_steps=True)
                q_faps = tuple(carried[n] for n in self.fap_numbers)
        key = self._key_requested or self._state is None or self._since_key >= self.key_every
        second_order: tuple[bool, ...] = ()
        if self.version == VERSION_2:
            if key:
                self._second_order = tuple(c[1] * 10 < c[0] * 9 for c in self._cost)
                self._cost = [[0, 0] for _ in values]
            self._history = [*self._history[-2:], values]
            if len(self._history) == 3:
                a, b, c = self._history
                for j, cost in enumerate(self._cost):
                    cost[0] += abs(c[j] - b[j])
                    cost[1] += abs(c[j] - 2 * b[j] + a[j])
            second_order = self._second_order
        frame = QuantisedFrame(
            key=key,
            sequence=self._sequence,
            timestamp_us=int(timestamp_us),
            period_100us=self.period_100us,
            confidence=int(round(float(np.clip(confidence, 0.0, 1.0)) * 255)),
            model_id=self.model_id,
            values=values,
            n_alpha=self.n_alpha,
            fap_numbers=self.fap_numbers,
            faps=q_faps,
            version=self.version,
            second_order=second_order,
        )
        data, self._state = encode_frame(
            frame, None if key else self._state, fap_predictor=self.fap_predictor
        )
        self._sequence = (self._sequence + 1) % (1 << 32)
        self._since_key = 1 if key else self._since_key + 1
        self._key_requested = False
        return data

    def _v2_faps(self, values: tuple[int, ...]) -> tuple[int, ...]:
        """Jaw and lip FAPs: the predictor's (the model's FAPs of the transmitted values). Head
        FAPs: the angles of the transmitted rotation within one QP step (0.1 degree): the
        previous frame's residual against the predictor is kept while that holds, so that the
        residual changes only when the angle has moved (rounding alone would flip it with every
        step of jitter)."""
        assert self.fap_predictor is not None
        predicted = self.fap_predictor.predict(values, self.fap_numbers)
        angles = dict(
            zip(ROTATION_FAPS, head_angles_au(dequantise(values, self.steps).rotation), strict=True)
        )
        out = []
        for n, p in zip(self.fap_numbers, predicted, strict=True):
            if n in ROTATION_FAPS:
                qp = FAP_BY_NUMBER[n].qp
                low, high = fap_limits(n)
                exact = angles[n] / qp
                held = p + self._head_residual.get(n, 0)
                q = held if abs(held - exact) <= 1.0 else round(exact)
                carried = int(np.clip(q, low // qp, high // qp))
                self._head_residual[n] = carried - p
                p = carried
            out.append(p)
        return tuple(out)


class StreamDecoder:
    """Decode one speaker's frames (either wire version); ``steps`` are the model's quantisation
    steps, ``fap_predictor`` its FAP predictor (needed for version 2 FAP sections)."""

    def __init__(self, *, steps: Sequence[float], fap_predictor: FapPredictor | None = None) -> None:
        self.fap_predictor = fap_predictor
        self.steps = tuple(float(s) for s in steps)
        self._state: DecoderState | None = None
        self.frames_lost = 0

    def reset(self) -> None:
        """Forget the stream (the next frame must be a key frame)."""
        self._state = None

    @property
    def needs_key_frame(self) -> bool:
        """True until a key frame has been decoded (and again after a gap)."""
        return self._state is None

    def decode(self, data: bytes) -> ParameterFrame | None:
        """The frame, or ``None`` when it cannot be shown (predicted frame before a key frame or
        after a gap: ask the sender for a key frame).

        Raises
        ------
        WireFormatError
            Malformed bytes (the stream state is kept: the next valid frame may still decode).
        """
        try:
            frame, state = decode_frame(data, self._state, fap_predictor=self.fap_predictor)
        except StreamGapError as exc:
            self.frames_lost += exc.frames_lost
            self._state = None
            return None
        if len(frame.values) != len(self.steps):
            self._state = None
            raise WireFormatError(
                f"value out of range: {frame.n_alpha} parameters, the model has {len(self.steps) - 6}"
            )
        self._state = state
        return ParameterFrame(
            sequence=frame.sequence,
            timestamp_us=frame.timestamp_us,
            key=frame.key,
            confidence=frame.confidence / 255.0,
            model_id=frame.model_id,
            parameters=dequantise(frame.values, self.steps),
            faps={
                n: float(q * FAP_BY_NUMBER[n].qp) for n, q in zip(frame.fap_numbers, frame.faps, strict=True)
            },
        )
