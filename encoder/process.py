"""The encoder process's core loop: frames in, tracked parameters out over zenoh.

Per frame: track (the stream tracker by default), encode a v1 parameter frame (key frames on the
stream's timer and whenever a decoder asks), publish it on ``…/rooms/<room>/<speaker>/params``
and, with FAPs, the standard FAP stream frame on ``…/fap``. While it runs the encoder holds a
liveliness token ``…/<speaker>/presence`` and answers ``…/<speaker>/info`` (model version,
stream settings) and ``…/<speaker>/keyframe`` (a query makes the next frame a key frame). Keys
come from :class:`proto.keys.RoomKeys`.
"""

from __future__ import annotations

import gc
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from encoder.appearance.training import PRODUCT_DESCRIPTOR
from encoder.sources import CapturedFrame, OfflineSource, ResilientSource, now_us
from encoder.tracking.product import product_tracker, tracking_ladder
from encoder.tracking.sequence import SequenceTracker
from proto.artifact import SpeakerModel
from proto.fap import ROTATION_FAPS, TRACKED_FAPS, faps_from_parameters, quantise_faps
from proto.fap_file import StreamNumbering, format_stream_frame
from proto.frame_record import FrameRecord
from proto.keys import RoomKeys
from proto.sframe import FrameSealer, RoomKeyBundle
from proto.signing import FrameSigner
from proto.speaker import model_fap_mapping, model_fap_predictor, quantisation_steps
from proto.stream import StreamEncoder
from transport.session import Query, Session

__all__ = [
    "EncoderLoop",
    "EncoderOptions",
    "EncoderStats",
    "KeyFrameRequests",
    "build_tracker",
    "run_encoder",
]

log = logging.getLogger("facecodec.encoder")
PARAMS_ENCODING = "application/vnd.facecodec.params"
FAP_ENCODING = "text/x-mpeg4-fap"

#: Shortest time between two key frames made on request (queries on ``…/keyframe``).
KEY_FRAME_REQUEST_MIN_S = 0.25


class KeyFrameRequests:
    """Key-frame requests from receivers (late joiners, lost frames), granted at most every
    ``min_interval_s`` whoever asks and however often: a flood of requests would otherwise make
    every frame a key frame. A request that must wait is kept, so a late joiner still gets its key
    frame. :meth:`ask` is called from zenoh's thread, :meth:`grant` from the encoding loop."""

    def __init__(self, *, min_interval_s: float = KEY_FRAME_REQUEST_MIN_S) -> None:
        self.min_interval_s = min_interval_s
        self._wanted = threading.Event()
        self._granted_at = -float("inf")
        #: Requests received and key frames granted for them.
        self.asked = 0
        self.granted = 0

    def ask(self) -> None:
        self.asked += 1
        self._wanted.set()

    def grant(self, now: float) -> bool:
        """Whether the frame encoded at ``now`` (monotonic seconds) is to be a key frame."""
        if not self._wanted.is_set() or now - self._granted_at < self.min_interval_s:
            return False
        self._wanted.clear()
        self._granted_at = now
        self.granted += 1
        return True


#: The appearance slots the encoder tracks with (``--appearance``): the ones the service builds,
#: and ``tex_cst``, which is ``tex_lin``'s constant part.
def build_tracker(model: SpeakerModel, appearance: str = "la_lin") -> SequenceTracker:
    """The product's stream tracker (:func:`encoder.tracking.product.product_tracker`), with a
    warning for a model enrolled before the fast descriptor filter."""
    ladder = tracking_ladder(model)
    descriptor = ladder["la_lin"].descriptor
    if descriptor != PRODUCT_DESCRIPTOR:
        log.warning(
            "speaker model %s was enrolled before the fast descriptor filter (%r, not %r): it tracks, "
            "at several times the cost per frame; enrol the speaker again to rebuild it",
            model.version_id,
            descriptor,
            PRODUCT_DESCRIPTOR,
        )
    return product_tracker(model, appearance=appearance, ladder=ladder)


@dataclass(frozen=True, slots=True)
class EncoderOptions:
    tenant: str
    room: str
    speaker: str
    fps: float = 25.0
    key_interval_s: float = 1.0
    faps: bool = False
    wire_version: int = 2
    appearance: str = "la_lin"
    duration_s: float | None = None
    record: Path | None = None


@dataclass(slots=True)
class EncoderStats:
    """Counters of the last reporting second and of the whole run."""

    frames: int = 0
    bytes: int = 0
    ms: list[float] = field(default_factory=list)
    confidence: list[float] = field(default_factory=list)
    skipped: int = 0
    total_frames: int = 0
    key_frames_requested: int = 0

    def line(self, seconds: float) -> dict[str, Any]:
        out = {
            "fps": round(self.frames / seconds, 2),
            "ms_per_frame_p50": round(float(np.median(self.ms)), 2) if self.ms else None,
            "confidence": round(float(np.mean(self.confidence)), 3) if self.confidence else None,
            "kbit_per_s": round(8 * self.bytes / seconds / 1000, 3),
            "frames_skipped": self.skipped,
            "frames_total": self.total_frames,
            "key_frames_requested": self.key_frames_requested,
        }
        self.frames = self.bytes = self.skipped = 0
        self.ms, self.confidence = [], []
        return out


class EncoderLoop:
    """The encoder's publisher, one frame at a time: track it, encode it, seal it, publish it.

    Declares on ``session`` the speaker's parameter (and FAP) publishers, its key-frame and info
    queryables and its presence token; :meth:`step` handles one captured frame (a test feeds
    frames one by one); :func:`run_encoder` steps it over a source. A context manager: leaving
    it undeclares everything and closes the record.

    Parameters
    ----------
    session
        The transport (zenoh, or the in-memory bus in tests).
    model
        The speaker's model.
    options
        What to publish and how.
    room_keys
        The latest bundle the service handed out (``transport/room_keys.py``): every frame is
        then sealed end to end (``proto/sframe.py``) with this speaker's key of the room,
        following rotations from the next frame on.
    signing_key
        The sender's Ed25519 key whose public half the service bound to it (with ``room_keys``):
        its parameter frames are then signed every :data:`proto.signing.SIGN_PERIOD_S` on
        ``…/signature``, and their hashes served on ``…/hashes/**`` (``proto/signing.py``).
    """

    def __init__(
        self,
        session: Session,
        *,
        model: SpeakerModel,
        options: EncoderOptions,
        room_keys: Callable[[], RoomKeyBundle | None] | None = None,
        signing_key: Ed25519PrivateKey | None = None,
    ) -> None:
        self.options = options
        self.keys = RoomKeys(options.tenant, options.room)
        self.tracker = build_tracker(model, options.appearance)
        # FAPUs are needed only for the FAP stream: a model without eye FAPUs still streams parameters.
        self.mapping = model_fap_mapping(model) if options.faps else None
        self.fap_numbers = (
            tuple(n for n in TRACKED_FAPS if n in self.mapping.numbers or n in ROTATION_FAPS)
            if self.mapping is not None
            else ()
        )
        self.stream = StreamEncoder(
            model_id=bytes.fromhex(model.version_id)[:8],
            steps=quantisation_steps(model),
            fps=options.fps,
            key_interval_s=options.key_interval_s,
            fap_numbers=self.fap_numbers,
            version=options.wire_version,
            fap_predictor=model_fap_predictor(model) if self.fap_numbers else None,
        )
        self.key_requests = KeyFrameRequests()
        self.stats = EncoderStats()
        self._room_keys = room_keys
        self._sealer: FrameSealer | None = None
        self._fap_numbering = StreamNumbering(fps=options.fps)
        self._last_index: int | None = None
        self._info = json.dumps(
            {
                "tenant": options.tenant,
                "room": options.room,
                "speaker": options.speaker,
                "model_version": model.version_id,
                "fps": options.fps,
                "key_interval_s": options.key_interval_s,
                "faps": list(self.fap_numbers),
                "wire_version": options.wire_version,
                "appearance": options.appearance,
            }
        )
        speaker = options.speaker
        self.params_key, self.fap_key = self.keys.params(speaker), self.keys.fap(speaker)
        self._declared: list[Any] = []
        self._record: TextIO | None = None
        self._signer: FrameSigner | None = None
        try:
            self._params_pub = session.publisher(self.params_key, encoding=PARAMS_ENCODING)
            self._declared.append(self._params_pub)
            self._fap_pub = session.publisher(self.fap_key, encoding=FAP_ENCODING) if options.faps else None
            if self._fap_pub is not None:
                self._declared.append(self._fap_pub)
            self._declared.append(session.queryable(self.keys.keyframe(speaker), self._on_keyframe))
            self._declared.append(session.queryable(self.keys.info(speaker), self._on_info))
            self._declared.append(session.token(self.keys.presence(speaker)))
            if signing_key is not None and room_keys is not None:
                self._signer = FrameSigner(signing_key, key_expr=self.params_key)
                self._signature_pub = session.publisher(self.keys.signature(speaker))
                self._declared.append(self._signature_pub)
                self._declared.append(session.queryable(self.keys.hashes(speaker), self._on_hashes))
                self._declared.append(session.queryable(self.keys.sign(speaker), self._on_sign))
            if options.record:
                self._record = open(options.record, "w", encoding="utf-8", buffering=1)  # noqa: SIM115
        except BaseException:
            self.close()
            raise

    def _on_keyframe(self, query: Query) -> None:
        self.key_requests.ask()
        query.reply(self.keys.keyframe(self.options.speaker), b"ok")

    def _on_hashes(self, query: Query) -> None:
        try:
            kid, last = RoomKeys.parse_hashes(query.key)
        except ValueError:
            return
        listed = None if self._signer is None else self._signer.hash_list(kid, last)
        if listed is not None:
            query.reply(self.keys.hashes(self.options.speaker, kid, last), listed)

    def _on_sign(self, query: Query) -> None:
        # A receiver showing this speaker only from verified frames: sign at the next frame
        # (at most every SIGN_ON_REQUEST_S, however many ask).
        if self._signer is not None:
            self._signer.ask()
        query.reply(self.keys.sign(self.options.speaker), b"ok")

    def _publish_signed(self, data: bytes) -> None:
        """Publish a sealed parameter frame, with the signatures due before and after it."""
        signer = self._signer
        if signer is None:
            self._params_pub.put(data)
            return
        now = time.monotonic()
        for message in signer.add(data, now=now):  # the previous KID's last frames (a rotation)
            self._signature_pub.put(message)
        self._params_pub.put(data)
        if signer.due(now):
            self._signature_pub.put(signer.sign(now))

    def _on_info(self, query: Query) -> None:
        query.reply(self.keys.info(self.options.speaker), self._info, encoding="application/json")

    def step(self, frame: CapturedFrame) -> bytes:
        """Track, encode and publish one captured frame; the parameter message as published."""
        stats = self.stats
        if self._last_index is not None and frame.index > self._last_index + 1:
            stats.skipped += frame.index - self._last_index - 1
        self._last_index = frame.index
        t0 = time.perf_counter()
        result = self.tracker.track(frame.image)
        # A lost frame goes out as the held last good posture with confidence 0 ("held",
        # proto/SPEC.md): never as if it were tracked.
        p = result.published
        confidence = 0.0 if result.lost else max(result.confidence, 1.0 / 255.0)
        if self.key_requests.grant(time.monotonic()):
            stats.key_frames_requested += 1
            self.stream.request_key_frame()
        faps = (
            faps_from_parameters(self.mapping, alpha=p.alpha, rotation=p.rotation)
            if self.mapping is not None and self.fap_numbers
            else None
        )
        sequence = self.stream.next_sequence
        data = self._sealed(
            self.stream.encode(p, timestamp_us=frame.capture_us, confidence=confidence, faps=faps),
            key_expr=self.params_key,
        )
        self._publish_signed(data)
        if self._fap_pub is not None and faps is not None:
            self._fap_pub.put(self._fap_message(frame, faps))
        elapsed_ms = 1000 * (time.perf_counter() - t0)
        stats.frames += 1
        stats.total_frames += 1
        stats.bytes += len(data)
        stats.ms.append(elapsed_ms)
        stats.confidence.append(result.confidence)
        if self._record is not None:
            line = FrameRecord(
                end="encoder",
                sequence=sequence,
                parameters=p,
                confidence=result.confidence,
                source_index=frame.index,
                capture_us=frame.capture_us,
                published_us=now_us(),
                ms=elapsed_ms,
                bytes=len(data),
                lost=result.lost,
                reinitialised=result.reinitialised,
            )
            self._record.write(line.to_line() + "\n")
        return data

    def _sealed(self, data: bytes, *, key_expr: str) -> bytes:
        """``data`` sealed with the room's current key of this speaker (as it is without keys)."""
        if self._room_keys is None:
            return data
        bundle = self._room_keys()
        if bundle is None:
            raise ValueError("room keys: none handed out by the service")
        if self._sealer is None:
            self._sealer = FrameSealer(bundle)
        elif self._sealer.use(bundle):
            log.info("room keys rotated: sealing with KID %d", self._sealer.kid)
        return self._sealer.seal(data, key_expr=key_expr)

    def _fap_message(self, frame: CapturedFrame, faps: Any) -> str | bytes:
        # Numbered in nominal periods from the first frame, never repeating: skipped camera
        # frames leave gaps, so a file written from the stream plays at the captured speed.
        text = format_stream_frame(
            number=self._fap_numbering.number(frame.capture_us),
            timestamp_us=frame.capture_us,
            fps=self.options.fps,
            values=quantise_faps(faps),
        )
        return text if self._sealer is None else self._sealer.seal(text.encode(), key_expr=self.fap_key)

    def close(self) -> None:
        """Sign what is unsigned, undeclare everything declared, close the record."""
        signer = self._signer
        if signer is not None and self._declared:
            last = signer.sign()
            if last:
                self._signature_pub.put(last)
        for thing in reversed(self._declared):
            thing.undeclare()
        self._declared.clear()
        if self._record is not None:
            self._record.close()
            self._record = None

    def __enter__(self) -> EncoderLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_encoder(
    session: Session,
    *,
    model: SpeakerModel,
    source: ResilientSource | OfflineSource,
    options: EncoderOptions,
    stop: threading.Event,
    report: Callable[[dict[str, Any]], None],
    ready: Callable[[], None] | None = None,
    room_keys: Callable[[], RoomKeyBundle | None] | None = None,
    signing_key: Ed25519PrivateKey | None = None,
) -> EncoderStats:
    """Track and publish until ``stop`` is set, the duration elapses or the source gives up
    (:class:`EncoderLoop` stepped over ``source``).

    ``report`` receives the statistics once a second; ``ready`` is called once everything is
    declared, before the first frame. Everything declared on ``session`` is undeclared before
    returning.
    """
    with EncoderLoop(
        session, model=model, options=options, room_keys=room_keys, signing_key=signing_key
    ) as loop:
        if ready is not None:
            ready()
        # What exists now (modules, model, tracker) lives as long as the process: keep it out of
        # the cyclic collector's full passes, which otherwise stall a frame now and then.
        gc.freeze()
        started = last_report = time.monotonic()
        while not stop.is_set():
            if options.duration_s is not None and time.monotonic() - started >= options.duration_s:
                break
            frame: CapturedFrame | None = source.read()
            if frame is None:
                break
            loop.step(frame)
            now = time.monotonic()
            if now - last_report >= 1.0:
                report(loop.stats.line(now - last_report))
                last_report = now
        return loop.stats
