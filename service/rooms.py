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
whose clients crashed no longer count against it).

Rooms live in the service's database (:class:`service.stores.rooms.RoomRows`), one row a room
held by one call at a time, so that every instance on one PostgreSQL issues, renews and rotates
the same rooms (a participant may join on one and renew on another, and losing an instance loses
no room), and an SQLite service keeps its rooms over a restart. Sender keys are sealed in that
row (AES-256-GCM, :class:`KeySealer`) with the room-key secret, a file every instance is given.
Times are the wall clock's unix seconds (instances compare them). While the database does not
answer, joins fail (the service answers 503) and participants keep the keys they hold; once it
answers again, leases count from that moment, so an outage longer than a lease lapses nobody.
Each room has a ``session`` name, new when the room is created: a receiver seeing another one
starts afresh.

KIDs are ``epoch * 256 + slot`` (:func:`proto.sframe.kid_of`): at most 256 senders a room, and
a receiver tells from a KID alone that a newer epoch has begun.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from proto.keys import check_name
from proto.sframe import DEFAULT_SUITE, SENDERS_PER_EPOCH, RoomKeyBundle, SenderKey, kid_of
from service.stores.rooms import HeldRoom, RoomRows

__all__ = [
    "LEASE_S",
    "MIN_ROTATION_INTERVAL_S",
    "LEAVES_PER_S",
    "LEAVE_BURST",
    "KeySealer",
    "RoomFullError",
    "RoomKeyAuthority",
    "RotationsLimitedError",
    "SpeakerTakenError",
    "room_secret",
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
SECRET_BYTES = 32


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


class KeySealer:
    """Seals the sender keys a room row holds: AES-256-GCM under the room-key secret, with the
    room, speaker and epoch as associated data (a sealed key copied to another place opens
    nothing). ``secret``: :data:`SECRET_BYTES` bytes."""

    def __init__(self, secret: bytes) -> None:
        if len(secret) != SECRET_BYTES:
            raise ValueError(f"the room-key secret is {SECRET_BYTES} bytes, not {len(secret)}")
        self._aead = AESGCM(secret)

    def seal(self, key: bytes, *, context: str) -> str:
        nonce = os.urandom(12)
        return (nonce + self._aead.encrypt(nonce, key, context.encode())).hex()

    def open(self, sealed: str, *, context: str) -> bytes:
        raw = bytes.fromhex(sealed)
        try:
            return self._aead.decrypt(raw[:12], raw[12:], context.encode())
        except InvalidTag:
            raise ValueError(
                f"a room key ({context}) does not open with this room-key secret: every service "
                "instance on one database needs the same secret file"
            ) from None


def room_secret(path: Path) -> bytes:
    """The room-key secret in ``path`` (64 hex digits), made (owner-only) when missing.

    Raises
    ------
    ValueError
        The file is readable by others than its owner, or does not hold 64 hex digits.
    """
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except FileExistsError:
        pass
    else:
        with os.fdopen(fd, "w", encoding="ascii") as handle:
            handle.write(os.urandom(SECRET_BYTES).hex() + "\n")
            handle.flush()
            os.fsync(handle.fileno())
    if path.stat().st_mode & 0o077:
        raise ValueError(f"the room-key secret {path} is readable by others: chmod 600 it")
    text = path.read_text(encoding="ascii", errors="replace").strip()
    try:
        secret = bytes.fromhex(text)
    except ValueError:
        secret = b""
    if len(secret) != SECRET_BYTES:
        raise ValueError(f"the room-key secret {path} must hold {2 * SECRET_BYTES} hex digits")
    return secret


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
    session: str = ""
    epoch: int = 0
    participants: dict[str, _Participant] = field(default_factory=dict)
    #: speaker -> its slot, key and signing key in the current epoch
    senders: dict[str, _SenderSlot] = field(default_factory=dict)
    #: When the room last rotated, and whether a leave still waits for its rotation.
    rotated_at: float = float("-inf")
    rotation_due: bool = False

    def to_doc(self, sealer: KeySealer) -> dict[str, Any]:
        """The room's row (``service/stores/rooms.py``): JSON, its sender keys sealed."""

        def hexed(b: bytes | None) -> str | None:
            return None if b is None else b.hex()

        return {
            "session": self.session,
            "epoch": self.epoch,
            "rotated_at": None if math.isinf(self.rotated_at) else self.rotated_at,
            "rotation_due": self.rotation_due,
            "participants": {
                p: {
                    "speaker": v.speaker,
                    "seen": v.seen,
                    "caller": v.caller,
                    "signing_key": hexed(v.signing_key),
                    "speaker_key": v.speaker_key,
                }
                for p, v in self.participants.items()
            },
            "senders": {
                s: {
                    "slot": v.slot,
                    "key": sealer.seal(v.key, context=f"{self.name}/{s}/{self.epoch}"),
                    "issued_at": v.issued_at,
                    "signing_key": hexed(v.signing_key),
                }
                for s, v in self.senders.items()
            },
        }

    @classmethod
    def from_doc(cls, name: str, doc: dict[str, Any], sealer: KeySealer) -> _Room:
        def unhexed(h: str | None) -> bytes | None:
            return None if h is None else bytes.fromhex(h)

        epoch = int(doc["epoch"])
        return cls(
            name=name,
            session=str(doc["session"]),
            epoch=epoch,
            rotated_at=float("-inf") if doc["rotated_at"] is None else float(doc["rotated_at"]),
            rotation_due=bool(doc["rotation_due"]),
            participants={
                p: _Participant(
                    speaker=v["speaker"],
                    seen=float(v["seen"]),
                    caller=v["caller"],
                    signing_key=unhexed(v["signing_key"]),
                    speaker_key=bool(v["speaker_key"]),
                )
                for p, v in doc["participants"].items()
            },
            senders={
                s: _SenderSlot(
                    slot=int(v["slot"]),
                    key=sealer.open(v["key"], context=f"{name}/{s}/{epoch}"),
                    issued_at=float(v["issued_at"]),
                    signing_key=unhexed(v["signing_key"]),
                )
                for s, v in doc["senders"].items()
            },
        )


@dataclass(frozen=True, slots=True)
class _BundleView:
    """A room's keys as one participant may have them, taken while the room was held (the
    model versions are looked up after, outside the room's transaction)."""

    tenant: str
    room: str
    epoch: int
    session: str
    senders: tuple[tuple[str, int, _SenderSlot], ...]
    own: str | None


class RoomKeyAuthority:
    """The keys of every room of every tenant, in the service's database (``rows``), safe to
    call from several threads and several service instances.

    Parameters
    ----------
    model_version_of
        ``(tenant, speaker) -> version id or None``: what the service vouches for.
    rows
        Where rooms are kept; default an in-memory SQLite database of this authority's own
        (for tests: a service passes its database's, :class:`~service.stores.rooms.RoomRows`).
    secret
        The room-key secret (:data:`SECRET_BYTES` bytes) sealing the keys in ``rows``; default
        a random one (right only for the in-memory default).
    clock, random_bytes, wall_clock
        Seams for tests (lease seconds, ``os.urandom``, the keys' issue time); both clocks are
        unix seconds by default.
    """

    def __init__(
        self,
        *,
        model_version_of: Callable[[str, str], str | None],
        rows: RoomRows | None = None,
        secret: bytes | None = None,
        lease_s: float = LEASE_S,
        clock: Callable[[], float] = time.time,
        random_bytes: Callable[[int], bytes] = os.urandom,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self._version_of = model_version_of
        self._wall = wall_clock
        self.lease_s = lease_s
        self._clock = clock
        self._random = random_bytes
        if rows is None:
            rows = RoomRows.in_memory()
        self._rows = rows
        self._sealer = KeySealer(os.urandom(SECRET_BYTES) if secret is None else secret)
        check = self._sealer.seal(b"facecodec room keys", context="check")
        self._sealer.open(rows.secret_check(check), context="check")
        #: Rotations this instance made (for metrics and tests).
        self.rotations = 0
        self._swept_at = float("-inf")
        #: Since when the database has not answered this instance (None: it answers), and
        #: since when it answers again: a lease counts from the later of a renewal and that.
        self._unreachable_since: float | None = None
        self._answering_since = float("-inf")

    # -- one room held ----------------------------------------------------------------------
    @contextmanager
    def _held(self, tenant: str, room: str) -> Iterator[tuple[HeldRoom, _Room | None]]:
        with self._watching_store(), self._rows.hold(tenant, room) as held:
            self._store_answered()
            yield held, self._decoded(held)

    def _decoded(self, held: HeldRoom) -> _Room | None:
        """The held room's state (``None``: no such room), its keys unsealed."""
        name = f"{held.tenant}/{held.room}"
        return None if held.doc is None else _Room.from_doc(name, held.doc, self._sealer)

    @contextmanager
    def _watching_store(self) -> Iterator[None]:
        """Notes when the database stops answering (its error goes on to the caller: 503)."""
        try:
            yield
        except sa.exc.OperationalError:
            self.database_unreachable()
            raise

    def database_unreachable(self) -> None:
        """The database did not answer this instance (here, or in a request that failed before
        it reached the rooms: a renewal's key check): leases count again from its return."""
        if self._unreachable_since is None:
            self._unreachable_since = self._clock()
            log.warning("rooms: the database does not answer; participants keep their keys meanwhile")

    def _store_answered(self) -> None:
        """The database answered: if it had stopped, leases count again from now (nobody could
        renew meanwhile)."""
        if self._unreachable_since is not None:
            now = self._clock()
            log.warning("rooms: the database answers again after %.1f s", now - self._unreachable_since)
            self._unreachable_since, self._answering_since = None, now

    def _store(self, held: HeldRoom, state: _Room) -> None:
        if not state.participants:
            if held.doc is not None:
                held.delete()
            return
        settle = state.rotated_at + MIN_ROTATION_INTERVAL_S if state.rotation_due else None
        held.save(
            state.to_doc(self._sealer),
            oldest_seen=min(v.seen for v in state.participants.values()),
            settle_at=None if settle is None or math.isinf(settle) else settle,
        )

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
        now = self._clock()
        if now - self._swept_at >= SWEEP_EVERY_S:
            self.sweep()
        try:
            view = self._join(tenant, room, participant, speaker, caller, takeover, signing_key, now)
        except _TenantAtLimit:
            self.sweep()  # rooms whose clients crashed free their places
            view = self._join(tenant, room, participant, speaker, caller, takeover, signing_key, now)
        return self._bundle(view)

    def _join(
        self,
        tenant: str,
        room: str,
        participant: str,
        speaker: str | None,
        caller: str | None,
        takeover: bool,
        signing_key: bytes | None,
        now: float,
    ) -> _BundleView:
        with self._held(tenant, room) as (held, state):
            if state is None:
                if held.count_rooms() >= MAX_ROOMS_PER_TENANT:
                    raise _TenantAtLimit(tenant)
                state = _Room(name=f"{tenant}/{room}", session=self._random(8).hex())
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
            self._store(held, state)
            return _BundleView(
                tenant=tenant,
                room=room,
                epoch=state.epoch,
                session=state.session,
                senders=tuple(
                    (name, kid_of(state.epoch, s.slot), s) for name, s in sorted(state.senders.items())
                ),
                own=speaker,
            )

    def leave(self, tenant: str, room: str, participant: str, *, caller: str | None = None) -> bool:
        """``True`` when ``participant`` was in the room (which then rotates its keys).

        Raises
        ------
        RotationsLimitedError
            ``caller`` left rooms faster than :data:`LEAVES_PER_S` (burst :data:`LEAVE_BURST`).
        """
        with self._held(tenant, room) as (held, state):
            if state is None or participant not in state.participants:
                return False
            now = self._clock()
            if caller is not None and not self._rows.spend_token(
                caller, now=now, burst=float(LEAVE_BURST), per_s=LEAVES_PER_S
            ):
                raise RotationsLimitedError(
                    f"this key left rooms more than {LEAVES_PER_S:g} times a second: each leave rotates a "
                    "room's keys; its participants stay until their lease ends"
                )
            self._leave(state, participant, now)
            self._store(held, state)
            return True

    def participant_caller(self, tenant: str, room: str, participant: str) -> str | None:
        """The key id ``participant`` joined with (``None``: unknown, or not in the room)."""
        with self._held(tenant, room) as (_, state):
            known = None if state is None else state.participants.get(participant)
            return None if known is None else known.caller

    def expel(self, tenant: str, caller: str) -> int:
        """Remove every participant of ``tenant``'s rooms that joined with the key ``caller``
        (it was revoked); their rooms rotate. How many were removed."""
        return sum(
            self._expel(tenant, room, lambda _s, c, _k: c != caller) for room in self._rows.rooms_of(tenant)
        )

    def expel_unless(
        self, tenant: str, room: str, admitted: Callable[[str | None, str | None, bool], bool]
    ) -> int:
        """Remove the participants of ``room`` that ``admitted(speaker, caller, speaker_key)``
        refuses now (its invitations changed); the room rotates. How many were removed."""
        return self._expel(tenant, room, admitted)

    def _expel(self, tenant: str, room: str, admitted: Callable[[str | None, str | None, bool], bool]) -> int:
        with self._held(tenant, room) as (held, state):
            if state is None:
                return 0
            now = self._clock()
            gone = [
                p for p, v in state.participants.items() if not admitted(v.speaker, v.caller, v.speaker_key)
            ]
            for participant in gone:
                self._leave(state, participant, now)
            if gone:
                self._store(held, state)
            return len(gone)

    def sweep(self) -> int:
        """Remove lapsed participants from every room and the rooms left empty, and make the
        rotations that fell due; how many rooms were removed."""
        now = self._clock()
        self._swept_at = now
        removed = 0
        with self._watching_store():
            due = self._rows.due(lapsed_before=now - self.lease_s, now=now)
        self._store_answered()
        with self._watching_store(), self._rows.hold_each(due) as each:
            for held in each:
                state = self._decoded(held)
                if state is None:
                    continue
                self._expire(state, now)
                self._settle(state, now)
                self._store(held, state)
                removed += not state.participants
        return removed

    def rooms(self, tenant: str) -> int:
        """Rooms of ``tenant`` open now."""
        return self._rows.count(tenant)

    def epoch(self, tenant: str, room: str) -> int | None:
        with self._held(tenant, room) as (_, state):
            return None if state is None else state.epoch

    # -- on a held room ---------------------------------------------------------------------
    def _expire(self, state: _Room, now: float) -> None:
        since = self._answering_since
        gone = [p for p, v in state.participants.items() if now - max(v.seen, since) > self.lease_s]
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

    def _bundle(self, view: _BundleView) -> RoomKeyBundle:
        senders = tuple(
            SenderKey(
                speaker=speaker,
                kid=kid,
                base_key=s.key,
                model_version=self._version_of(view.tenant, speaker),
                signing_key=s.signing_key,
                issued_at=s.issued_at,
            )
            for speaker, kid, s in view.senders
        )
        mine = next((s for s in senders if s.speaker == view.own), None) if view.own is not None else None
        return RoomKeyBundle(
            tenant=view.tenant,
            room=view.room,
            epoch=view.epoch,
            suite=DEFAULT_SUITE,
            senders=senders,
            own=mine,
            session=view.session,
        )


class _TenantAtLimit(RoomFullError):
    """A new room found its tenant at :data:`MAX_ROOMS_PER_TENANT` (a sweep may free places)."""

    def __init__(self, tenant: str) -> None:
        super().__init__(f"tenant {tenant} has {MAX_ROOMS_PER_TENANT} rooms open")
