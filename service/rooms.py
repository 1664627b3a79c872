"""Room keys: the service hands out the SFrame keys of each meeting room (``proto/sframe.py``).

A participant joins a room, and renews its lease, by asking for the room's keys
(``POST /v1/rooms/{room}/participants/{participant}``, the tenant's API key): a sender (an encoder,
naming its speaker) gets a sending key of its own; everyone gets every sender's current key and
the model version id the service holds for that speaker (what decoders bind the speaker's face
to). A participant that leaves (``DELETE``) or whose lease runs out (:data:`LEASE_S` without a
renewal) makes the room rotate: a new epoch, a new key for every sender, so that what it held
opens nothing sent from then on. A room rotates at most once every
:data:`MIN_ROTATION_INTERVAL_S`: leaves within that time are settled by one rotation at its end
(a join and leave flood of 39 a second collapsed a meeting), so a leaver's keys open what is
sent at most that long after it left. Lapsed participants are swept from every room, and rooms
left empty deleted, at most once a second and whenever a tenant is at its room limit (rooms
whose clients crashed no longer count against it). Keys live in this process only: a restarted
service starts its epochs again under a new ``session`` name (participants renew within 2 s and
carry on).

KIDs are ``epoch * 256 + slot`` (:func:`proto.sframe.kid_of`): at most 256 senders a room, and
a receiver tells from a KID alone that a newer epoch has begun.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from proto.keys import check_name
from proto.sframe import DEFAULT_SUITE, SENDERS_PER_EPOCH, RoomKeyBundle, SenderKey, kid_of

__all__ = [
    "LEASE_S",
    "MIN_ROTATION_INTERVAL_S",
    "LEAVES_PER_S",
    "LEAVE_BURST",
    "RoomFullError",
    "RoomKeyAuthority",
    "RotationsLimitedError",
    "SpeakerTakenError",
]

log = logging.getLogger("facecodec.service.rooms")

#: A participant not heard from for this long has left (clients renew every 2 s).
LEASE_S = 10.0
MAX_SENDERS = SENDERS_PER_EPOCH
MAX_PARTICIPANTS = 1024
MAX_ROOMS_PER_TENANT = 1024
BASE_KEY_BYTES = 32
#: The shortest time between two rotations of one room (receivers keep frames of a new epoch
#: until its keys arrive, so rotations lose nothing; a flood of them stalled every speaker).
MIN_ROTATION_INTERVAL_S = 2.0
#: How often a join sweeps lapsed participants and empty rooms (seconds).
SWEEP_EVERY_S = 1.0


class RoomFullError(RuntimeError):
    """The room (or the tenant's rooms) has no place for another participant."""


#: Leaves (each one a rotation of its room) one caller may make: a token bucket of LEAVE_BURST
#: refilled at LEAVES_PER_S, per API key, across every room of its tenant.
LEAVES_PER_S = 1.0
LEAVE_BURST = 10


class RotationsLimitedError(RuntimeError):
    """The caller left rooms faster than :data:`LEAVES_PER_S` (its participants stay until
    their lease ends)."""


class SpeakerTakenError(RuntimeError):
    """Another participant of the room already sends as this speaker."""


@dataclass(slots=True)
class _Participant:
    speaker: str | None
    seen: float
    #: The API key it joined with (its id), or ``None``.
    caller: str | None = None
    #: Its Ed25519 public key when it sends and signs (``proto/signing.py``).
    signing_key: bytes | None = None
    #: Whether ``caller`` is a speaker's own key (else a tenant key).
    speaker_key: bool = False


@dataclass(frozen=True, slots=True)
class _SenderSlot:
    slot: int
    key: bytes
    #: When this key was issued (the wall clock's unix seconds): receivers bound counters by it.
    issued_at: float
    signing_key: bytes | None


@dataclass(slots=True)
class _Room:
    #: ``tenant/room``, for the log.
    name: str = ""
    epoch: int = 0
    participants: dict[str, _Participant] = field(default_factory=dict)
    #: speaker -> its slot, key and signing key in the current epoch
    senders: dict[str, _SenderSlot] = field(default_factory=dict)
    #: When the room last rotated, and whether a leave still waits for its rotation.
    rotated_at: float = float("-inf")
    rotation_due: bool = False


class RoomKeyAuthority:
    """The keys of every room of every tenant, in memory, safe to call from several threads.

    Parameters
    ----------
    model_version_of
        ``(tenant, speaker) -> version id or None``: what the service vouches for.
    clock, random_bytes, wall_clock
        Seams for tests (monotonic seconds, ``os.urandom``, unix seconds).
    """

    def __init__(
        self,
        *,
        model_version_of: Callable[[str, str], str | None],
        lease_s: float = LEASE_S,
        clock: Callable[[], float] = time.monotonic,
        random_bytes: Callable[[int], bytes] = os.urandom,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self._version_of = model_version_of
        self._wall = wall_clock
        self.lease_s = lease_s
        self._clock = clock
        self._random = random_bytes
        self._rooms: dict[tuple[str, str], _Room] = {}
        self._lock = threading.Lock()
        #: Rotations so far (for metrics and tests).
        self.rotations = 0
        self._swept_at = float("-inf")
        #: caller -> (leave tokens left, when counted)
        self._leave_tokens: dict[str, tuple[float, float]] = {}
        #: This instance's name in every bundle: a restarted service starts epochs again.
        self.session = self._random(8).hex()

    def join(
        self,
        tenant: str,
        room: str,
        participant: str,
        *,
        speaker: str | None = None,
        caller: str | None = None,
        takeover: bool = False,
        signing_key: bytes | None = None,
    ) -> RoomKeyBundle:
        """Join or renew; the room's keys as this participant may have them. ``caller``: the id
        of the API key it calls with. ``takeover``: ``caller`` is the speaker's own key, so
        another participant that joined with that same key to send as ``speaker`` is this
        one's previous run (an encoder that crashed and restarted): it is replaced at once
        instead of refused until its lease runs out. ``signing_key``: a sender's Ed25519 public
        key (32 bytes), bound to its speaker in every bundle; renewing with another one is a
        leave and a new join."""
        check_name(tenant, what="tenant")
        check_name(room, what="room")
        check_name(participant, what="participant")
        if speaker is not None:
            check_name(speaker, what="speaker")
        if signing_key is not None and (speaker is None or len(signing_key) != 32):
            raise ValueError("a signing key is a sender's, 32 bytes (Ed25519)")
        with self._lock:
            now = self._clock()
            if now - self._swept_at >= SWEEP_EVERY_S:
                self._sweep(now)
            state = self._rooms.get((tenant, room))
            if state is None:
                if self._rooms_of(tenant) >= MAX_ROOMS_PER_TENANT:
                    self._sweep(now)
                    if self._rooms_of(tenant) >= MAX_ROOMS_PER_TENANT:
                        raise RoomFullError(f"tenant {tenant} has {MAX_ROOMS_PER_TENANT} rooms open")
                state = self._rooms[(tenant, room)] = _Room(name=f"{tenant}/{room}")
            self._expire(state, now)
            self._settle(state, now)
            known = state.participants.get(participant)
            if known is not None and (known.speaker, known.signing_key) != (speaker, signing_key):
                # Changing what one sends as, or its signing key, is a leave and a new join.
                self._leave(state, participant, now)
                known = None
            if speaker is not None and known is None:
                holder = next((p for p, v in state.participants.items() if v.speaker == speaker), None)
                if holder is not None and takeover and state.participants[holder].caller == caller:
                    self._leave(state, holder, now)  # its previous run: replaced, its keys rotated
                    holder = None
                if holder is not None:
                    raise SpeakerTakenError(f"speaker {speaker} is already sending in room {room}")
                if len(state.senders) >= MAX_SENDERS:
                    raise RoomFullError(f"room {room} has {MAX_SENDERS} senders")
            if known is None and len(state.participants) >= MAX_PARTICIPANTS:
                raise RoomFullError(f"room {room} has {MAX_PARTICIPANTS} participants")
            if known is None:
                log.info(
                    "room %s: %s joined%s (epoch %d, %d participants)",
                    state.name,
                    participant,
                    f" to send as {speaker}" if speaker else "",
                    state.epoch,
                    len(state.participants) + 1,
                )
            state.participants[participant] = _Participant(
                speaker=speaker, seen=now, caller=caller, signing_key=signing_key, speaker_key=takeover
            )
            if speaker is not None and speaker not in state.senders:
                used = {s.slot for s in state.senders.values()}
                slot = next(i for i in range(MAX_SENDERS) if i not in used)
                state.senders[speaker] = _SenderSlot(
                    slot=slot,
                    key=self._random(BASE_KEY_BYTES),
                    issued_at=self._wall(),
                    signing_key=signing_key,
                )
            return self._bundle(tenant, room, state, own=speaker)

    def leave(self, tenant: str, room: str, participant: str, *, caller: str | None = None) -> bool:
        """``True`` when ``participant`` was in the room (which then rotates its keys).

        Raises
        ------
        RotationsLimitedError
            ``caller`` left rooms faster than :data:`LEAVES_PER_S` (burst :data:`LEAVE_BURST`).
        """
        with self._lock:
            state = self._rooms.get((tenant, room))
            if state is None or participant not in state.participants:
                return False
            now = self._clock()
            if caller is not None:
                self._spend_leave(caller, now)
            self._leave(state, participant, now)
            if not state.participants:
                del self._rooms[(tenant, room)]
            return True

    def participant_caller(self, tenant: str, room: str, participant: str) -> str | None:
        """The key id ``participant`` joined with (``None``: unknown, or not in the room)."""
        with self._lock:
            state = self._rooms.get((tenant, room))
            known = None if state is None else state.participants.get(participant)
            return None if known is None else known.caller

    def expel(self, tenant: str, caller: str) -> int:
        """Remove every participant of ``tenant``'s rooms that joined with the key ``caller``
        (it was revoked); their rooms rotate. How many were removed."""
        with self._lock:
            now, removed = self._clock(), 0
            for (owner, room), state in list(self._rooms.items()):
                if owner != tenant:
                    continue
                for participant in [p for p, v in state.participants.items() if v.caller == caller]:
                    self._leave(state, participant, now)
                    removed += 1
                if not state.participants:
                    del self._rooms[(owner, room)]
            return removed

    def expel_unless(
        self, tenant: str, room: str, admitted: Callable[[str | None, str | None, bool], bool]
    ) -> int:
        """Remove the participants of ``room`` that ``admitted(speaker, caller, speaker_key)``
        refuses now (its invitations changed); the room rotates. How many were removed."""
        with self._lock:
            state = self._rooms.get((tenant, room))
            if state is None:
                return 0
            now = self._clock()
            gone = [
                p for p, v in state.participants.items() if not admitted(v.speaker, v.caller, v.speaker_key)
            ]
            for participant in gone:
                self._leave(state, participant, now)
            if not state.participants:
                del self._rooms[(tenant, room)]
            return len(gone)

    def sweep(self) -> int:
        """Remove lapsed participants from every room and the rooms left empty; how many rooms
        were removed."""
        with self._lock:
            return self._sweep(self._clock())

    def rooms(self, tenant: str) -> int:
        """Rooms of ``tenant`` open now."""
        with self._lock:
            return self._rooms_of(tenant)

    def epoch(self, tenant: str, room: str) -> int | None:
        with self._lock:
            state = self._rooms.get((tenant, room))
            return None if state is None else state.epoch

    # -- under the lock ---------------------------------------------------------------------
    def _spend_leave(self, caller: str, now: float) -> None:
        tokens, at = self._leave_tokens.get(caller, (float(LEAVE_BURST), now))
        tokens = min(float(LEAVE_BURST), tokens + (now - at) * LEAVES_PER_S)
        if tokens < 1.0:
            raise RotationsLimitedError(
                f"this key left rooms more than {LEAVES_PER_S:g} times a second: each leave rotates a room's "
                "keys; its participants stay until their lease ends"
            )
        self._leave_tokens[caller] = (tokens - 1.0, now)
        if len(self._leave_tokens) > 4 * MAX_PARTICIPANTS:  # forget full buckets
            self._leave_tokens = {
                c: (t, a)
                for c, (t, a) in self._leave_tokens.items()
                if t + (now - a) * LEAVES_PER_S < LEAVE_BURST
            }

    def _rooms_of(self, tenant: str) -> int:
        return sum(1 for t, _ in self._rooms if t == tenant)

    def _sweep(self, now: float) -> int:
        self._swept_at = now
        empty = []
        for key, state in self._rooms.items():
            self._expire(state, now)
            self._settle(state, now)
            if not state.participants:
                empty.append(key)
        for key in empty:
            del self._rooms[key]
        return len(empty)

    def _expire(self, state: _Room, now: float) -> None:
        gone = [p for p, v in state.participants.items() if now - v.seen > self.lease_s]
        for participant in gone:
            self._leave(state, participant, now)

    def _leave(self, state: _Room, participant: str, now: float) -> None:
        left = state.participants.pop(participant)
        lapsed = now - left.seen > self.lease_s
        log.info("room %s: %s %s", state.name, participant, "lapsed (no renewal)" if lapsed else "left")
        if left.speaker is not None:
            state.senders.pop(left.speaker, None)
        # Whoever left holds every key of this epoch: all of them are replaced, now or, within
        # MIN_ROTATION_INTERVAL_S of the last rotation, at the end of that interval.
        state.rotation_due = True
        self._settle(state, now)

    def _settle(self, state: _Room, now: float) -> None:
        if not state.rotation_due or now - state.rotated_at < MIN_ROTATION_INTERVAL_S:
            return
        state.epoch += 1
        self.rotations += 1
        log.info("room %s: keys rotated, epoch %d, %d senders", state.name, state.epoch, len(state.senders))
        state.rotated_at, state.rotation_due = now, False
        issued = self._wall()
        state.senders = {
            speaker: _SenderSlot(
                slot=s.slot, key=self._random(BASE_KEY_BYTES), issued_at=issued, signing_key=s.signing_key
            )
            for speaker, s in state.senders.items()
        }

    def _bundle(self, tenant: str, room: str, state: _Room, *, own: str | None) -> RoomKeyBundle:
        senders = tuple(
            SenderKey(
                speaker=speaker,
                kid=kid_of(state.epoch, s.slot),
                base_key=s.key,
                model_version=self._version_of(tenant, speaker),
                signing_key=s.signing_key,
                issued_at=s.issued_at,
            )
            for speaker, s in sorted(state.senders.items())
        )
        mine = next((s for s in senders if s.speaker == own), None) if own is not None else None
        return RoomKeyBundle(
            tenant=tenant,
            room=room,
            epoch=state.epoch,
            suite=DEFAULT_SUITE,
            senders=senders,
            own=mine,
            session=self.session,
        )
