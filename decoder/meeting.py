"""A decoder's side of a meeting room over zenoh: who is there, their models, their frames.

- Presence: a liveliness subscriber on ``…/rooms/<room>/*/presence`` (with history, so speakers
  already there are seen at once). A ``PUT`` adds a speaker, a ``DELETE`` (encoder stopped, killed,
  or silent past the lease) removes its delegate.
- Models: the speaker's ``info`` queryable names its model version; the model comes from the
  local cache (by version id) or from the service over zenoh, and is verified.
- Frames: each speaker's ``params`` subscriber appends into a bounded ring (``deque(maxlen)``):
  a decoder that falls behind drops the oldest frames, never queues without bound. Decoding
  happens on the caller's thread (:meth:`Meeting.pump`); a gap or a late join makes the stream
  decoder wait for a key frame, which is requested from the speaker's ``keyframe`` queryable
  (at most every 0.2 s per speaker).

Zenoh callbacks only append to rings and queues; all model fetching and rendering happen in the
caller's loop.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from decoder.models import ModelCache, ModelUnavailableError, fetch_model
from proto.artifact import SpeakerModel
from proto.keys import RoomKeys
from proto.quantisation import model_fap_predictor, quantisation_steps
from proto.stream import ParameterFrame, StreamDecoder
from proto.wire import WireFormatError

__all__ = ["Meeting", "RemoteSpeaker", "received_now_us"]

log = logging.getLogger("facecodec.decoder.meeting")
KEYFRAME_REQUEST_INTERVAL_S = 0.2


def received_now_us() -> int:
    return time.time_ns() // 1000


@dataclass(slots=True)
class RemoteSpeaker:
    """One speaker in the room as this decoder sees it."""

    name: str
    model: SpeakerModel
    decoder: StreamDecoder
    ring: deque[tuple[bytes, int]]
    subscriber: Any = None
    latest: ParameterFrame | None = None
    joined_us: int = 0
    first_frame_us: int | None = None
    frames_decoded: int = 0
    frames_dropped_by_ring: int = 0
    bytes_received: int = 0
    malformed: int = 0
    last_keyframe_request: float = 0.0
    received: int = 0


class Meeting:
    """Participation of one decoder in one room.

    Parameters
    ----------
    session
        An open zenoh session.
    keys
        The room.
    cache
        Verified models by version id.
    ring_size
        Frames kept per speaker between two :meth:`pump` calls.
    model_timeout_s
        How long to wait for a speaker's info and model.
    """

    def __init__(
        self,
        session: Any,
        keys: RoomKeys,
        *,
        cache: ModelCache,
        ring_size: int = 16,
        model_timeout_s: float = 5.0,
        on_join: Callable[[RemoteSpeaker], None] | None = None,
        on_leave: Callable[[RemoteSpeaker], None] | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.cache = cache
        self.ring_size = ring_size
        #: Set by the subscribers when a frame arrives (the render loop waits on it, not a timer).
        self.arrived = threading.Event()
        self.model_timeout_s = model_timeout_s
        self.speakers: dict[str, RemoteSpeaker] = {}
        self._events: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        self._on_join, self._on_leave = on_join, on_leave
        self._watch: Any = None
        self._failed: dict[str, float] = {}

    def start(self) -> None:
        import zenoh

        def on_presence(sample: Any) -> None:
            try:
                name = self.keys.speaker_of(str(sample.key_expr))
            except ValueError:
                return
            kind = "join" if sample.kind == zenoh.SampleKind.PUT else "leave"
            self._events.put((kind, name))

        self._watch = self.session.liveliness().declare_subscriber(
            self.keys.all_presence, on_presence, history=True
        )

    def close(self) -> None:
        for name in list(self.speakers):
            self._remove(name)
        if self._watch is not None:
            self._watch.undeclare()
            self._watch = None

    # -- presence -----------------------------------------------------------------------------
    def _model_for(self, name: str) -> SpeakerModel:
        replies = list(self.session.get(self.keys.info(name), timeout=self.model_timeout_s))
        info = None
        for reply in replies:
            if reply.ok is not None:
                try:
                    info = json.loads(reply.ok.payload.to_string())
                except (ValueError, UnicodeDecodeError):
                    continue
        if not isinstance(info, dict) or not isinstance(info.get("model_version"), str):
            raise ModelUnavailableError(f"speaker {name}: no valid info reply")
        version = info["model_version"]
        cached = self.cache.get(version)
        if cached is not None:
            return cached
        tenant = info.get("tenant", self.keys.tenant)
        if tenant != self.keys.tenant:
            raise ModelUnavailableError(f"speaker {name}: info names another tenant")
        model = fetch_model(
            self.session,
            tenant=tenant,
            speaker=name,
            version=version,
            timeout_s=self.model_timeout_s,
            attempts=3,
        )
        self.cache.put(model)
        return model

    def _add(self, name: str) -> None:
        if name in self.speakers:
            return
        try:
            model = self._model_for(name)
            decoder = StreamDecoder(steps=quantisation_steps(model), fap_predictor=model_fap_predictor(model))
        except (ModelUnavailableError, ValueError) as exc:
            log.warning("cannot show %s: %s", name, exc)
            self._failed[name] = time.monotonic()
            return
        spk = RemoteSpeaker(
            name=name,
            model=model,
            decoder=decoder,
            ring=deque(maxlen=self.ring_size),
            joined_us=received_now_us(),
        )

        def on_frame(sample: Any, ring: deque[tuple[bytes, int]] = spk.ring, s: RemoteSpeaker = spk) -> None:
            if len(ring) == ring.maxlen:
                s.frames_dropped_by_ring += 1
            ring.append((sample.payload.to_bytes(), received_now_us()))
            self.arrived.set()

        spk.subscriber = self.session.declare_subscriber(self.keys.params(name), on_frame)
        self.speakers[name] = spk
        self._failed.pop(name, None)
        self.request_key_frame(spk)
        if self._on_join is not None:
            self._on_join(spk)

    def _remove(self, name: str) -> None:
        spk = self.speakers.pop(name, None)
        if spk is None:
            return
        if spk.subscriber is not None:
            spk.subscriber.undeclare()
        if self._on_leave is not None:
            self._on_leave(spk)

    def request_key_frame(self, spk: RemoteSpeaker) -> None:
        now = time.monotonic()
        if now - spk.last_keyframe_request < KEYFRAME_REQUEST_INTERVAL_S:
            return
        spk.last_keyframe_request = now
        # Fire and forget: replies (an "ok") are not needed; the key frame arrives on params.
        self.session.get(self.keys.keyframe(spk.name), handler=lambda _reply: None, timeout=1.0)

    # -- the caller's loop --------------------------------------------------------------------
    def pump(self) -> dict[str, list[tuple[ParameterFrame, int]]]:
        """Handle joins and leaves, decode every frame received since the last call.

        Returns, per speaker, the decoded frames with their arrival times (microseconds).
        """
        self.arrived.clear()  # frames arriving from here on wake the next wait
        # Speakers whose model could not be had are tried again every 2 s while present.
        now = time.monotonic()
        for name, failed_at in list(self._failed.items()):
            if now - failed_at > 2.0:
                del self._failed[name]
                self._events.put(("join", name))
        # At most one join per call: a join fetches a model and builds a renderer (a few hundred
        # ms), and the other speakers' rings must be drained in between or they overflow.
        while True:
            try:
                kind, name = self._events.get_nowait()
            except queue.Empty:
                break
            if kind == "join":
                self._add(name)
                if name in self.speakers:
                    break
            else:
                self._failed.pop(name, None)
                self._remove(name)
        out: dict[str, list[tuple[ParameterFrame, int]]] = {}
        for spk in list(self.speakers.values()):
            frames: list[tuple[ParameterFrame, int]] = []
            while spk.ring:
                data, arrived = spk.ring.popleft()
                spk.received += 1
                spk.bytes_received += len(data)
                try:
                    frame = spk.decoder.decode(data)
                except WireFormatError as exc:
                    spk.malformed += 1
                    log.warning("%s: malformed frame (%s)", spk.name, exc)
                    continue
                if frame is None:
                    self.request_key_frame(spk)
                    continue
                spk.frames_decoded += 1
                spk.latest = frame
                if spk.first_frame_us is None:
                    spk.first_frame_us = arrived
                frames.append((frame, arrived))
            if spk.decoder.needs_key_frame:
                self.request_key_frame(spk)
            out[spk.name] = frames
        return out
