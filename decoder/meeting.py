"""A decoder's side of a meeting room over zenoh: who is there, their models, their frames.

- Presence: a liveliness subscriber on ``…/rooms/<room>/*/presence`` (with history, so speakers
  already there are seen at once). A ``PUT`` adds a speaker, a ``DELETE`` (encoder stopped, killed,
  or silent past the lease) removes its delegate.
- Models: the speaker's ``info`` queryable names its model version; the model comes from the
  local cache (by version id) or from the service over zenoh, and is verified. Nothing of a
  join blocks :meth:`Meeting.pump`: the ``info`` query is asynchronous (its replies and its end
  arrive through a callback that only enqueues, so a slow, silent or flooding queryable holds no
  thread), and a model the cache lacks is fetched by one of :data:`JOIN_WORKERS` worker threads
  with bounded retries (at most :data:`MAX_PENDING_FETCHES` waiting). A speaker whose join
  failed is tried again every 2 s while present.
- Frames: each speaker's ``params`` subscriber appends into a bounded ring (``deque(maxlen)``),
  with room keys only frames whose SFrame tag verifies (the rest go to a bounded ``suspect``
  queue judged after them, so a flood of forgeries cannot evict real frames):
  a decoder that falls behind drops the oldest frames, never queues without bound. Decoding
  happens on the caller's thread (:meth:`Meeting.pump`); a gap or a late join makes the stream
  decoder wait for a key frame, which is requested from the speaker's ``keyframe`` queryable
  (at most every 0.2 s per speaker).

Zenoh callbacks only append to rings and queues; model fetching happens on the join workers,
decoding and the ``on_join`` callback (which builds a renderer) in the caller's loop. Malformed
frames are counted per speaker and logged at most every :data:`MALFORMED_LOG_INTERVAL_S`.
"""

from __future__ import annotations

import bisect
import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from proto.artifact import SpeakerModel
from proto.keys import RoomKeys
from proto.sframe import RoomKeyBundle, RoomKeyring, SFrameError, epoch_of, parse_header
from proto.signing import PLAYOUT_DELAY_S, SIGN_ON_REQUEST_S, SenderVerifier, Verdict
from proto.speaker import model_fap_predictor, quantisation_steps
from proto.stream import ParameterFrame, StreamDecoder
from proto.wire import WireFormatError
from transport.access import subject_names
from transport.models import ModelCache, ModelUnavailableError, fetch_model
from transport.session import Reply, Sample, Session

__all__ = ["Meeting", "RemoteSpeaker", "received_now_us"]

log = logging.getLogger("facecodec.decoder.meeting")
KEYFRAME_REQUEST_INTERVAL_S = 0.2
#: Threads that fetch models missing from the cache beside the render loop.
JOIN_WORKERS = 2
#: Model fetches waiting for a worker; a join beyond that is retried later.
MAX_PENDING_FETCHES = 16
RETRY_AFTER_S = 2.0
MALFORMED_LOG_INTERVAL_S = 5.0
#: Frames the room keys do not open make the meeting ask for the keys again, at most this often.
KEY_REFRESH_ON_REJECT_S = 1.0
#: Presence changes handled per :meth:`Meeting.pump`, and info queries under way at once: a
#: flood of presence tokens (3,000 made one render-loop iteration take 13 s) waits its turn
#: instead of filling an iteration.
MAX_PRESENCE_EVENTS_PER_PUMP = 64
MAX_JOINS_IN_FLIGHT = 8
#: Info replies and fetch results handled per :meth:`Meeting.pump`: a queryable answering with
#: a flood of replies waits its turn too.
MAX_JOIN_EVENTS_PER_PUMP = 256
#: Signature messages judged per speaker and :meth:`Meeting.pump` (each an Ed25519 check of
#: about 0.1 ms), and the shortest time between two asks for a period's frame hashes.
SIGNATURES_PER_PUMP = 4
HASH_ASK_INTERVAL_S = 0.05
#: A shown frame not verified this long after it arrived is withdrawn (``proto/signing.py``).
SHOW_UNVERIFIED_S = 1.0
#: Verified frames waiting for their time per speaker shown only once verified (a second's worth
#: at 128 fps; more are dropped).
MAX_PLAYOUT = 128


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
    malformed_logged_at: float = 0.0
    malformed_unlogged: int = 0
    #: Key frames naming another model than the one this speaker joined with.
    wrong_model: int = 0
    #: The first 8 bytes of the model version id, what its key frames must name (kept: the
    #: version id is a hash over the whole artifact, milliseconds to compute).
    model_id: bytes = b""
    #: Frames refused by the room keys (not sealed, forged, replayed, another sender's key).
    unsealed: int = 0
    #: Frames sealed under an epoch newer than the keys held, kept until the keys arrive.
    held: deque[tuple[bytes, int]] = field(default_factory=lambda: deque(maxlen=32))
    #: Frames whose tag did not verify when they arrived (garbage, forgeries, or sealed with keys
    #: not held yet): kept apart from ``ring``, which they can no longer evict, and judged at
    #: the next pump like any frame; a flood of them only overflows this queue.
    suspect: deque[tuple[bytes, int]] = field(default_factory=lambda: deque(maxlen=16))
    frames_dropped_as_suspect: int = 0
    #: The key expression its frames arrive on (what their SFrame envelope authenticates).
    params_key: str = ""
    #: Its sender signatures (``proto/signing.py``), when the service bound a signing key to it:
    #: the judge, the signature messages and hash lists received, the last verified frame, the
    #: judged entry of the frame shown last, and (shown only once verified) the playout queue.
    verifier: SenderVerifier | None = None
    signatures: deque[bytes] = field(default_factory=lambda: deque(maxlen=32))
    hash_lists: deque[bytes] = field(default_factory=lambda: deque(maxlen=8))
    signature_subscriber: Any = None
    last_verified: ParameterFrame | None = None
    shown: Any = None
    strict: bool = False
    #: (KID, counter, release time, plaintext, arrival) in that order (KIDs grow with the epoch);
    #: the KID and counter played last.
    playout: list[tuple[int, int, float, bytes, int]] = field(default_factory=list)
    played: tuple[int, int] = (-1, -1)
    last_hash_ask: float = 0.0
    last_sign_ask: float = 0.0
    #: Frames shown and then withdrawn: proved forged by a signature, or never signed in time.
    withdrawn_forged: int = 0
    withdrawn_unsigned: int = 0

    def __post_init__(self) -> None:
        if not self.model_id:
            self.model_id = bytes.fromhex(self.model.version_id)[:8]


class Meeting:
    """Participation of one decoder in one room.

    Parameters
    ----------
    session
        An open session (:class:`transport.session.ZenohSession`, or a memory one in tests).
    keys
        The room.
    cache
        Verified models by version id.
    ring_size
        Frames kept per speaker between two :meth:`pump` calls.
    model_timeout_s
        How long to wait for a speaker's info and model.
    keyring
        The room's end-to-end keys (``proto/sframe.py``): with it, only frames sealed with the
        key of the speaker they claim to be are decoded, and a speaker joins only with the model
        version the service vouches for; updates arrive through :meth:`offer_keys`.
    on_newer_epoch
        Called (on the caller's thread) when the keys held look out of date: with the epoch of
        a frame sealed under a newer epoch (the room rotated, or a forged KID), or with ``None``
        for one they do not open (at most every :data:`KEY_REFRESH_ON_REJECT_S`: a restarted
        service's keys, or a forgery). Fetch the keys now
        (:meth:`transport.room_keys.RoomKeyWatcher.refresh_now`).
    """

    def __init__(
        self,
        session: Session,
        keys: RoomKeys,
        *,
        cache: ModelCache,
        ring_size: int = 16,
        model_timeout_s: float = 5.0,
        on_join: Callable[[RemoteSpeaker], None] | None = None,
        on_leave: Callable[[RemoteSpeaker], None] | None = None,
        keyring: RoomKeyring | None = None,
        on_newer_epoch: Callable[[int | None], None] | None = None,
    ) -> None:
        self.session = session
        self.keyring = keyring
        self.on_newer_epoch = on_newer_epoch
        self._offered: queue.SimpleQueue[RoomKeyBundle] = queue.SimpleQueue()
        #: Joins refused because the service vouches for no such sender, or for another model.
        self.joins_refused = 0
        self._asked_keys_at = 0.0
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
        self._present: set[str] = set()
        #: Present speakers whose join waits for a place among MAX_JOINS_IN_FLIGHT (in order).
        self._waiting: dict[str, None] = {}
        #: Joins under way: name -> "query" (info asked) or "fetch" (model asked of a worker).
        self._joining: dict[str, str] = {}
        self._jobs: queue.Queue[tuple[str, str, str]] = queue.Queue(maxsize=MAX_PENDING_FETCHES)
        #: What queries and workers report: (event, name, payload) with event "info" (a reply's
        #: JSON), "ended" (the info query is over), "model" (a SpeakerModel) or "failed" (why).
        self._done: queue.SimpleQueue[tuple[str, str, Any]] = queue.SimpleQueue()
        self._closing = threading.Event()
        self._workers: list[threading.Thread] = []
        #: Joins that found the queue full (tried again later).
        self.joins_deferred = 0

    def offer_keys(self, bundle: RoomKeyBundle) -> None:
        """A new bundle of room keys (from any thread): taken at the next :meth:`pump`."""
        self._offered.put(bundle)

    def _take_keys(self) -> None:
        if self.keyring is None:
            return
        changed = False
        while True:
            try:
                bundle = self._offered.get_nowait()
            except queue.Empty:
                break
            changed = self.keyring.update(bundle) or changed
        if not changed:
            return
        for spk in self.speakers.values():
            self._update_verifier(spk)
        # A speaker re-enrolled: join again with what is vouched for now. (One missing from the
        # bundle is kept: a restarted service lists senders as they renew, within seconds.)
        for name, spk in list(self.speakers.items()):
            vouched = self.keyring.vouched_version(name)
            if vouched is not None and vouched != spk.model.version_id:
                log.info("%s: the service now vouches for another model; joining again", name)
                self._remove(name)
                if name in self._present:
                    self._schedule(name)

    def start(self) -> None:
        def on_presence(sample: Sample) -> None:
            try:
                name = self.keys.speaker_of(sample.key)
            except ValueError:
                return
            self._events.put(("join" if sample.kind == "put" else "leave", name))

        for i in range(JOIN_WORKERS):
            worker = threading.Thread(target=self._join_worker, name=f"meeting-join-{i}", daemon=True)
            worker.start()
            self._workers.append(worker)
        self._watch = self.session.watch(self.keys.all_presence, on_presence, history=True)

    def close(self) -> None:
        self._closing.set()
        for name in list(self.speakers):
            self._remove(name)
        if self._watch is not None:
            self._watch.undeclare()
            self._watch = None
        # A worker inside a fetch returns by the query's timeout; wait for it, so that no thread
        # is inside zenoh when the session closes (a daemon thread killed there at exit aborts).
        for worker in self._workers:
            worker.join(timeout=self.model_timeout_s + 1.0)
        self._workers.clear()

    def _join_worker(self) -> None:
        """Fetch models the cache lacks, one at a time (bounded by the fetch's timeout and retries)."""
        while not self._closing.is_set():
            try:
                name, tenant, version = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                model = fetch_model(
                    self.session,
                    tenant=tenant,
                    speaker=name,
                    version=version,
                    timeout_s=self.model_timeout_s,
                    attempts=1,  # no back-off sleeps here: pump() retries every 2 s
                )
                self.cache.put(model, tenant=tenant, speaker=name)
            except (ModelUnavailableError, ValueError, OSError) as exc:
                self._done.put(("failed", name, str(exc)))
            except Exception as exc:  # a worker never dies: the speaker is retried
                log.exception("model fetch for %s failed", name)
                self._done.put(("failed", name, f"unexpected error: {exc}"))
            else:
                self._done.put(("model", name, model))

    # -- presence -----------------------------------------------------------------------------
    def present(self) -> set[str]:
        """Every speaker seen in the room: joined, or whose info or model is still on its way."""
        return set(self.speakers) | set(self._joining) | set(self._waiting)

    def _schedule(self, name: str) -> None:
        """Ask for ``name``'s info without waiting: replies come back through ``_done``; with
        :data:`MAX_JOINS_IN_FLIGHT` under way, ``name`` waits its turn."""
        if name in self.speakers or name in self._joining:
            return
        if len(self._joining) >= MAX_JOINS_IN_FLIGHT:
            self._waiting[name] = None
            return
        self._waiting.pop(name, None)
        self._joining[name] = "query"

        def on_reply(reply: Reply) -> None:
            if not reply.ok:
                return
            try:
                self._done.put(("info", name, json.loads(reply.text())))
            except ValueError:
                return

        # The callbacks only enqueue: a slow, silent or flooding queryable holds no thread.
        self.session.query(
            self.keys.info(name),
            on_reply=on_reply,
            on_done=lambda: self._done.put(("ended", name, None)),
            timeout_s=self.model_timeout_s,
        )

    def _joined_with(self, name: str, model: SpeakerModel) -> bool:
        """Add ``name`` with ``model``; ``False`` (the reason logged) when it cannot be shown."""
        try:
            decoder = StreamDecoder(steps=quantisation_steps(model), fap_predictor=model_fap_predictor(model))
        except ValueError as exc:
            self._fail(name, str(exc))
            return False
        del self._joining[name]
        self._add(name, model, decoder)
        return True

    def _fail(self, name: str, problem: str) -> None:
        self._joining.pop(name, None)
        log.warning("cannot show %s: %s", name, problem)
        self._failed[name] = time.monotonic()

    def _on_info(self, name: str, info: Any) -> bool:
        """The first valid info reply of a join: a cached model joins at once (``True``), a
        missing one goes to a worker."""
        if not isinstance(info, dict) or not isinstance(info.get("model_version"), str):
            return False
        tenant = info.get("tenant", self.keys.tenant)
        if tenant != self.keys.tenant:
            self._fail(name, "info names another tenant")
            return False
        version = info["model_version"]
        if self.keyring is not None:
            # The speaker's face is the one the service vouches for, whatever a presence token
            # or an info reply claims (a clone token, a rogue queryable).
            vouched = self.keyring.vouched_version(name)
            if vouched is None:
                self.joins_refused += 1
                self._fail(name, "not a sender of this room (the service hands out no key for it)")
                return False
            if vouched != version:
                self.joins_refused += 1
                log.warning(
                    "%s: info names model %s, the service vouches for %s", name, version[:12], vouched[:12]
                )
                version = vouched
        cached = self.cache.get(version, tenant=tenant, speaker=name)
        if cached is not None:
            return self._joined_with(name, cached)
        try:
            self._jobs.put_nowait((name, tenant, version))
        except queue.Full:
            self.joins_deferred += 1
            self._fail(name, "too many models being fetched; trying again")
            return False
        self._joining[name] = "fetch"
        return False

    def _add(self, name: str, model: SpeakerModel, decoder: StreamDecoder) -> None:
        if name in self.speakers:
            return
        spk = RemoteSpeaker(
            name=name,
            model=model,
            decoder=decoder,
            ring=deque(maxlen=self.ring_size),
            joined_us=received_now_us(),
            params_key=self.keys.params(name),
        )

        def on_frame(
            sample: Sample, ring: deque[tuple[bytes, int]] = spk.ring, s: RemoteSpeaker = spk
        ) -> None:
            payload = sample.payload
            # Only a frame whose tag verifies (or one of a newer epoch) enters the ring: a
            # garbage flood on the speaker's key evicted its real frames (20 -> 2.3-4.1 fps).
            keyring = self.keyring
            if keyring is not None and not keyring.authenticates(
                payload, speaker=s.name, key_expr=s.params_key
            ):
                if len(s.suspect) == s.suspect.maxlen:
                    s.frames_dropped_as_suspect += 1
                s.suspect.append((payload, received_now_us()))
                return
            if len(ring) == ring.maxlen:
                s.frames_dropped_by_ring += 1
            ring.append((payload, received_now_us()))
            self.arrived.set()

        spk.subscriber = self.session.subscribe(spk.params_key, on_frame)
        if self.keyring is not None:

            def on_signature(sample: Sample, s: RemoteSpeaker = spk) -> None:
                s.signatures.append(sample.payload)

            spk.signature_subscriber = self.session.subscribe(self.keys.signature(name), on_signature)
            self._update_verifier(spk)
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
        if spk.signature_subscriber is not None:
            spk.signature_subscriber.undeclare()
        if self._on_leave is not None:
            self._on_leave(spk)

    def _keys_may_be_stale(self) -> None:
        """A frame the keys held do not open: forged, or sealed with keys a restarted service
        issued since. Ask for the keys again, at most every KEY_REFRESH_ON_REJECT_S."""
        now = time.monotonic()
        if self.on_newer_epoch is not None and now - self._asked_keys_at >= KEY_REFRESH_ON_REJECT_S:
            self._asked_keys_at = now
            self.on_newer_epoch(None)

    def _rejected(self, spk: RemoteSpeaker, why: str) -> None:
        """Log rejected frames at most every MALFORMED_LOG_INTERVAL_S per speaker, with the count."""
        spk.malformed_unlogged += 1
        seen = time.monotonic()
        if seen - spk.malformed_logged_at >= MALFORMED_LOG_INTERVAL_S:
            log.warning("%s: %d frame(s) rejected, the last: %s", spk.name, spk.malformed_unlogged, why)
            spk.malformed_logged_at, spk.malformed_unlogged = seen, 0

    def request_key_frame(self, spk: RemoteSpeaker) -> None:
        now = time.monotonic()
        if now - spk.last_keyframe_request < KEYFRAME_REQUEST_INTERVAL_S:
            return
        spk.last_keyframe_request = now
        # Fire and forget: replies (an "ok") are not needed; the key frame arrives on params.
        self.session.query(self.keys.keyframe(spk.name), on_reply=lambda _reply: None, timeout_s=1.0)

    # -- the caller's loop --------------------------------------------------------------------
    def pump(self) -> dict[str, list[tuple[ParameterFrame, int]]]:
        """Handle joins and leaves, decode every frame received since the last call.

        Returns, per speaker, the decoded frames with their arrival times (microseconds).
        """
        self.arrived.clear()  # frames arriving from here on wake the next wait
        self._take_keys()
        for _ in range(MAX_PRESENCE_EVENTS_PER_PUMP):
            try:
                kind, name = self._events.get_nowait()
            except queue.Empty:
                break
            if kind == "join":
                self._present.add(name)
                self._schedule(name)
            else:
                self._present.discard(name)
                self._failed.pop(name, None)
                self._waiting.pop(name, None)
                self._remove(name)
        while self._waiting and len(self._joining) < MAX_JOINS_IN_FLIGHT:
            name = next(iter(self._waiting))
            del self._waiting[name]
            if name in self._present:
                self._schedule(name)
        # Speakers whose model could not be had are tried again every 2 s while present.
        now = time.monotonic()
        for name, failed_at in list(self._failed.items()):
            if now - failed_at > RETRY_AFTER_S:
                del self._failed[name]
                if name in self._present:
                    self._schedule(name)
        # What the joins under way report; at most one speaker added per call: its on_join builds
        # a renderer, and the other speakers' rings must be drained in between.
        added = False
        for _ in range(MAX_JOIN_EVENTS_PER_PUMP):
            if added:
                break
            try:
                event, name, payload = self._done.get_nowait()
            except queue.Empty:
                break
            stage = self._joining.get(name)
            if stage is None:
                continue  # left, joined or failed already: a late reply
            if name not in self._present:
                self._joining.pop(name, None)
                continue
            if event == "info" and stage == "query":
                added = self._on_info(name, payload)
            elif event == "ended" and stage == "query":
                self._fail(name, "no valid info reply")
            elif event == "model" and stage == "fetch":
                added = self._joined_with(name, payload)
            elif event == "failed" and stage == "fetch":
                self._fail(name, str(payload))
        out: dict[str, list[tuple[ParameterFrame, int]]] = {}
        for spk in list(self.speakers.values()):
            frames: list[tuple[ParameterFrame, int]] = []
            # Frames kept for a newer epoch's keys go first once those keys are here (a snapshot:
            # one still ahead goes back to ``held``); then the ring, which the subscriber fills.
            kept: deque[tuple[bytes, int]] = deque()
            if spk.held and self.keyring is not None and not self.keyring.is_newer_kid(spk.held[0][0]):
                kept, spk.held = spk.held, deque(maxlen=spk.held.maxlen)
            for pending in (kept, spk.ring, spk.suspect):
                while pending:
                    data, arrived = pending.popleft()
                    frame = self._open_and_decode(spk, data, arrived)
                    if frame is not None:
                        frames.append((frame, arrived))
            if spk.verifier is not None:
                self._judge(spk, frames)
            if spk.decoder.needs_key_frame:
                self.request_key_frame(spk)
            out[spk.name] = frames
        return out

    def _open_and_decode(self, spk: RemoteSpeaker, data: bytes, arrived: int) -> ParameterFrame | None:
        """One received frame: opened with the room keys, decoded, checked; ``None`` when it is
        held for keys still to come, refused (counted, logged at a bounded rate) or not shown."""
        if self.keyring is not None and self.keyring.is_newer_kid(data):
            spk.held.append((data, arrived))
            if self.on_newer_epoch is not None:
                self.on_newer_epoch(epoch_of(parse_header(data)[0]))
            return None
        spk.received += 1
        spk.bytes_received += len(data)
        judged = None
        if self.keyring is not None:
            sealed = data
            try:
                data = self.keyring.open(data, speaker=spk.name, key_expr=spk.params_key)
                if spk.verifier is not None and spk.verifier.holds(parse_header(sealed)[0]):
                    judged = spk.verifier.admit(sealed, now=time.monotonic(), wall=time.time())
            except SFrameError as exc:
                spk.unsealed += 1
                self._rejected(spk, str(exc))
                self._keys_may_be_stale()
                return None
            if judged is not None and (spk.strict or self._strict_now(spk)):
                judged.item = (data, arrived)  # shown once its signature verifies
                return None
        frame = self._decode(spk, data, arrived)
        if judged is not None and frame is not None:
            judged.item = frame
            spk.shown = judged
        return frame

    def _decode(self, spk: RemoteSpeaker, data: bytes, arrived: int) -> ParameterFrame | None:
        """Decode an opened frame, checked against the speaker's model; ``None`` when not shown."""
        try:
            frame = spk.decoder.decode(data)
        except WireFormatError as exc:
            spk.malformed += 1
            self._rejected(spk, str(exc))
            return None
        if frame is None:
            self.request_key_frame(spk)
            return None
        if frame.model_id != spk.model_id:
            # A key frame naming another model (forged, or a speaker re-enrolled since the
            # join): not shown, and nothing predicted from it either.
            spk.wrong_model += 1
            spk.decoder.reset()
            self._rejected(spk, f"key frame names model {frame.model_id.hex()}")
            return None
        spk.frames_decoded += 1
        spk.latest = frame
        if spk.first_frame_us is None:
            spk.first_frame_us = arrived
        return frame

    # -- sender signatures (proto/signing.py) -------------------------------------------------
    def _update_verifier(self, spk: RemoteSpeaker) -> None:
        """Follow the speaker's KIDs whose sender signs (a verifier from the first of them)."""
        assert self.keyring is not None
        kids = {
            kid: (s.signing_key, s.issued_at)
            for kid, s in self.keyring.signed_kids(spk.name).items()
            if s.signing_key is not None
        }
        if kids and spk.verifier is None:
            spk.verifier = SenderVerifier(key_expr=spk.params_key)
        if spk.verifier is not None:
            spk.verifier.set_kids(kids)

    @staticmethod
    def _strict_now(spk: RemoteSpeaker) -> bool:
        return spk.verifier is not None and spk.verifier.strict(time.monotonic())

    def _judge(self, spk: RemoteSpeaker, frames: list[tuple[ParameterFrame, int]]) -> None:
        """Judge the speaker's frames by the signatures and hash lists that came (at most
        SIGNATURES_PER_PUMP signatures a call), withdraw what failed, release verified frames
        of a speaker shown only once verified."""
        verifier = spk.verifier
        assert verifier is not None
        now, wall = time.monotonic(), time.time()
        verdicts = [
            verifier.take_hashes(spk.hash_lists.popleft(), now=now) for _ in range(len(spk.hash_lists))
        ]
        for _ in range(min(SIGNATURES_PER_PUMP, len(spk.signatures))):
            verdicts.append(verifier.take_signature(spk.signatures.popleft(), now=now, wall=wall))
        verdicts.append(verifier.expire(now))
        for verdict in verdicts:
            if verdict:
                self._apply(spk, verdict, frames, now)
        shown = spk.shown
        if shown is not None and shown.state == "pending" and now - shown.arrived > SHOW_UNVERIFIED_S:
            spk.shown = None  # not verified in time: what was verified last is shown instead
            if spk.last_verified is not None:
                frames.append((spk.last_verified, received_now_us()))
        strict = verifier.strict(now)
        if strict != spk.strict:
            # Into strict showing: the stream decoder starts again from a key frame of verified
            # frames (what it decoded live may include the forgery). Out of it: what waits to be
            # played is played now, in order, and the live stream follows it without a gap.
            spk.strict = strict
            if strict:
                spk.decoder.reset()
                spk.last_keyframe_request = 0.0
                self.request_key_frame(spk)
            else:
                self._play(spk, frames, until=float("inf"))
                spk.played = (-1, -1)
            log.warning("%s: %s", spk.name, "shown only once verified" if strict else "shown live again")
        if strict and now - spk.last_sign_ask >= SIGN_ON_REQUEST_S:
            # Shown only once verified: ask the sender to sign what it sent at once.
            spk.last_sign_ask = now
            self.session.query(self.keys.sign(spk.name), on_reply=lambda _reply: None, timeout_s=1.0)
        self._play(spk, frames, until=now)

    def _play(self, spk: RemoteSpeaker, frames: list[tuple[ParameterFrame, int]], *, until: float) -> None:
        """Decode the verified frames due by ``until`` (monotonic seconds), in order."""
        while spk.playout and spk.playout[0][2] <= until:
            kid, ctr, _, data, arrived = spk.playout.pop(0)
            spk.played = (kid, ctr)
            frame = self._decode(spk, data, arrived)
            if frame is not None:
                spk.last_verified = frame
                frames.append((frame, arrived))

    def _apply(
        self, spk: RemoteSpeaker, verdict: Verdict, frames: list[tuple[ParameterFrame, int]], now: float
    ) -> None:
        for judged in verdict.verified:
            if isinstance(judged.item, ParameterFrame):
                spk.last_verified = judged.item
            elif isinstance(judged.item, tuple) and (spk.strict or self._strict_now(spk)):
                # Held while shown only once verified (one verified after that ended is behind
                # the live stream: dropped).
                data, arrived = judged.item
                # In counter order (periods may be verified out of order); one older than what
                # was played already under its KID comes too late for the stream decoder. A new
                # KID (a rotation) starts its counters again.
                late = judged.kid == spk.played[0] and judged.ctr <= spk.played[1]
                if not late and len(spk.playout) < MAX_PLAYOUT:
                    entry = (judged.kid, judged.ctr, judged.arrived + PLAYOUT_DELAY_S, data, arrived)
                    bisect.insort(spk.playout, entry)
        failed = verdict.forged + verdict.unsigned
        withdrawn = [j for j in failed if isinstance(j.item, ParameterFrame)]
        if withdrawn:
            spk.withdrawn_forged += sum(1 for j in withdrawn if j.state == "forged")
            spk.withdrawn_unsigned += sum(1 for j in withdrawn if j.state == "unsigned")
            # What the stream decoder took from them is gone too: start again from a key frame.
            spk.decoder.reset()
            spk.last_keyframe_request = 0.0
            self.request_key_frame(spk)
            if spk.shown in withdrawn:
                spk.shown = None
                if spk.last_verified is not None:
                    frames.append((spk.last_verified, received_now_us()))
        if verdict.forged:
            # The credentials the router's ACL lets publish on the speaker's keys
            # (transport/access.py): the speaker's own, or the tenant's shared encoder one.
            own, _ = subject_names("encoder", self.keys.tenant, spk.name)
            shared, _ = subject_names("encoder", self.keys.tenant)
            log.warning(
                "%s: %d frame(s) on %s not signed by %s's sender (KID %d, counters %d-%d): withdrawn; "
                "sealed with a room member's key and published by a session signed in as %s or %s "
                "(the credentials the router lets publish there)",
                spk.name,
                len(verdict.forged),
                spk.params_key,
                spk.name,
                verdict.forged[0].kid,
                min(j.ctr for j in verdict.forged),
                max(j.ctr for j in verdict.forged),
                own,
                shared,
            )
        if verdict.ask_hashes is not None and now - spk.last_hash_ask >= HASH_ASK_INTERVAL_S:
            spk.last_hash_ask = now
            kid, last = verdict.ask_hashes

            def on_reply(reply: Reply, s: RemoteSpeaker = spk) -> None:
                if reply.ok:
                    s.hash_lists.append(reply.payload)

            self.session.query(
                self.keys.hashes(spk.name, kid, last), on_reply=on_reply, timeout_s=self.model_timeout_s
            )
