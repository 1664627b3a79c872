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

from encoder.appearance.local import LocalAppearance
from encoder.appearance.training import PRODUCT_DESCRIPTOR
from encoder.sources import CapturedFrame, OfflineSource, ResilientSource, now_us
from encoder.tracking.product import product_tracker
from encoder.tracking.sequence import SequenceTracker
from proto.artifact import SpeakerModel
from proto.fap import ROTATION_FAPS, TRACKED_FAPS, faps_from_parameters, model_fap_mapping, quantise_faps
from proto.fap_file import format_stream_frame
from proto.keys import RoomKeys
from proto.quantisation import model_fap_predictor, quantisation_steps
from proto.sframe import FrameSealer, RoomKeyBundle
from proto.stream import StreamEncoder
from transport.session import Query, Session

__all__ = ["EncoderOptions", "EncoderStats", "KeyFrameRequests", "build_tracker", "run_encoder"]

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
    fine = model.appearance.get("la_lin")
    descriptor = LocalAppearance.from_slot(fine).descriptor if fine is not None else PRODUCT_DESCRIPTOR
    if descriptor != PRODUCT_DESCRIPTOR:
        log.warning(
            "speaker model %s was enrolled before the fast descriptor filter (%r, not %r): it tracks, "
            "at several times the cost per frame; enrol the speaker again to rebuild it",
            model.version_id,
            descriptor,
            PRODUCT_DESCRIPTOR,
        )
    return product_tracker(model, appearance=appearance)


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
) -> EncoderStats:
    """Track and publish until ``stop`` is set, the duration elapses or the source gives up.

    ``report`` receives the statistics once a second. Everything declared on ``session`` is
    undeclared before returning. With ``room_keys`` (the latest bundle the service handed out,
    ``transport/room_keys.py``), every frame is sealed end to end (``proto/sframe.py``) with this
    speaker's key of the room, following rotations from the next frame on.
    """
    keys = RoomKeys(options.tenant, options.room)
    speaker = options.speaker
    tracker = build_tracker(model, options.appearance)
    steps = quantisation_steps(model)
    # FAPUs are needed only for the FAP stream: a model without eye FAPUs still streams parameters.
    mapping = model_fap_mapping(model) if options.faps else None
    fap_numbers = (
        tuple(n for n in TRACKED_FAPS if n in mapping.numbers or n in ROTATION_FAPS)
        if mapping is not None
        else ()
    )
    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8],
        steps=steps,
        fps=options.fps,
        key_interval_s=options.key_interval_s,
        fap_numbers=fap_numbers,
        version=options.wire_version,
        fap_predictor=model_fap_predictor(model) if fap_numbers else None,
    )
    key_requests = KeyFrameRequests()
    stats = EncoderStats()
    info = json.dumps(
        {
            "tenant": options.tenant,
            "room": options.room,
            "speaker": speaker,
            "model_version": model.version_id,
            "fps": options.fps,
            "key_interval_s": options.key_interval_s,
            "faps": list(fap_numbers),
            "wire_version": options.wire_version,
            "appearance": options.appearance,
        }
    )

    def on_keyframe(query: Query) -> None:
        key_requests.ask()
        query.reply(keys.keyframe(speaker), b"ok")

    def on_info(query: Query) -> None:
        query.reply(keys.info(speaker), info, encoding="application/json")

    params_key, fap_key = keys.params(speaker), keys.fap(speaker)
    sealer: FrameSealer | None = None
    declared: list[Any] = []
    record: TextIO | None = (
        open(options.record, "w", encoding="utf-8", buffering=1) if options.record else None  # noqa: SIM115
    )
    try:
        params_pub = session.publisher(params_key, encoding=PARAMS_ENCODING)
        declared.append(params_pub)
        fap_pub = session.publisher(fap_key, encoding=FAP_ENCODING) if options.faps else None
        if fap_pub is not None:
            declared.append(fap_pub)
        declared.append(session.queryable(keys.keyframe(speaker), on_keyframe))
        declared.append(session.queryable(keys.info(speaker), on_info))
        declared.append(session.token(keys.presence(speaker)))
        if ready is not None:
            ready()
        # What exists now (modules, model, tracker) lives as long as the process: keep it out of
        # the cyclic collector's full passes, which otherwise stall a frame now and then.
        gc.freeze()
        started = last_report = time.monotonic()
        last_index: int | None = None
        first_capture_us: int | None = None
        while not stop.is_set():
            if options.duration_s is not None and time.monotonic() - started >= options.duration_s:
                break
            frame: CapturedFrame | None = source.read()
            if frame is None:
                break
            if last_index is not None and frame.index > last_index + 1:
                stats.skipped += frame.index - last_index - 1
            last_index = frame.index
            t0 = time.perf_counter()
            result = tracker.track(frame.image)
            # A lost frame goes out as the held last good posture with confidence 0 ("held",
            # proto/SPEC.md): never as if it were tracked.
            p = result.published
            confidence = 0.0 if result.lost else max(result.confidence, 1.0 / 255.0)
            if key_requests.grant(time.monotonic()):
                stats.key_frames_requested += 1
                stream.request_key_frame()
            faps = (
                faps_from_parameters(mapping, alpha=p.alpha, rotation=p.rotation)
                if mapping is not None and fap_numbers
                else None
            )
            sequence = stream.next_sequence
            data = stream.encode(
                p,
                timestamp_us=frame.capture_us,
                confidence=confidence,
                faps=faps,
            )
            if room_keys is not None:
                bundle = room_keys()
                if bundle is None:
                    raise ValueError("room keys: none handed out by the service")
                if sealer is None:
                    sealer = FrameSealer(bundle)
                elif sealer.use(bundle):
                    log.info("room keys rotated: sealing with KID %d", sealer.kid)
                data = sealer.seal(data, key_expr=params_key)
            params_pub.put(data)
            if fap_pub is not None and faps is not None:
                # Numbered in nominal periods from the first frame: skipped camera frames leave
                # gaps, so a file written from the stream plays at the captured speed.
                if first_capture_us is None:
                    first_capture_us = frame.capture_us
                number = max(0, round((frame.capture_us - first_capture_us) * options.fps / 1e6))
                text = format_stream_frame(
                    number=number,
                    timestamp_us=frame.capture_us,
                    fps=options.fps,
                    values=quantise_faps(faps),
                )
                fap_pub.put(text if sealer is None else sealer.seal(text.encode(), key_expr=fap_key))
            elapsed_ms = 1000 * (time.perf_counter() - t0)
            stats.frames += 1
            stats.total_frames += 1
            stats.bytes += len(data)
            stats.ms.append(elapsed_ms)
            stats.confidence.append(result.confidence)
            if record is not None:
                record.write(
                    json.dumps(
                        {
                            "sequence": sequence,
                            "capture_us": frame.capture_us,
                            "published_us": now_us(),
                            "source_index": frame.index,
                            "ms": round(elapsed_ms, 3),
                            "bytes": len(data),
                            "confidence": round(result.confidence, 4),
                            "lost": result.lost,
                            "reinitialised": result.reinitialised,
                            "alpha": [round(float(x), 6) for x in p.alpha],
                            "pose": [round(float(x), 6) for x in p.pose],
                        }
                    )
                    + "\n"
                )
            now = time.monotonic()
            if now - last_report >= 1.0:
                report(stats.line(now - last_report))
                last_report = now
        return stats
    finally:
        for thing in reversed(declared):
            thing.undeclare()
        if record is not None:
            record.close()
