"""Sender signatures: frames that no other room member can forge (``docs/deploy.md``, threat model).

A room's SFrame keys (``proto/sframe.py``) are shared by its members: any member could seal a
frame as any other. So every sender also holds an Ed25519 signing key of its own; the service
binds its public half to the sender (speaker, room, model version) in the room's key bundle,
and the sender signs what it published, once every :data:`SIGN_PERIOD_S`:

- **What is signed.** The SHA-256 of each parameter frame's full sealed bytes, in counter order,
  hashed again into one digest (:func:`chain_digest`), with the frames' key expression, the KID,
  the counter range and the number of frames (:func:`signed_message`). Never the 32-bit SFrame
  tags: a key holder can collide one in about 2^32 HMACs.
- **The message** (:class:`FrameSignature`, on ``…/<speaker>/signature``): the KID, the last
  counter, the span back to the first, the count (LEB128 varints) and the 64-byte signature:
  about 70 bytes a period, 0.58 kbit/s at 0.96 s.
- **Contested counters.** When a receiver holds another frame than the signed ones under a
  counter of the range (a forgery), the digest cannot tell which; the receiver then asks the
  sender's ``…/<speaker>/hashes/<kid>/<last>`` queryable for the frame hashes of that range
  (:func:`encode_hash_list`), which it checks against the signed digest: whoever answers, only
  the signed hashes pass.

A receiver shows a frame before its signature arrives (the signature comes within about a
second; waiting for it would add that much latency); :class:`SenderVerifier` keeps what was
shown and judges it when the signature comes: a frame that is not signed within
:data:`SIGNATURE_DEADLINE_S`, or that the signature proves forged, is withdrawn, and from then
on, for :data:`STRICT_FOR_S`, that speaker's frames are shown only once verified: the receiver
then asks the sender to sign at once (``…/<speaker>/sign``, which the sender grants at most
every :data:`SIGN_ON_REQUEST_S`), and plays the verified frames :data:`PLAYOUT_DELAY_S` late.
The replay floor moves only with a valid signature (a forged counter can never push it), and a
counter is refused beyond what the sender can have sent since
its key was issued (:data:`MAX_COUNTERS_PER_S`).

Pure: the primitives are pyca/cryptography's (Ed25519, SHA-256).
"""

from __future__ import annotations

import hashlib
from collections import deque
from dataclasses import dataclass, field

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from proto.sframe import SFrameError, parse_header

__all__ = [
    "SIGN_PERIOD_S",
    "SIGN_ON_REQUEST_S",
    "SIGNATURE_DEADLINE_S",
    "STRICT_FOR_S",
    "PLAYOUT_DELAY_S",
    "MAX_COUNTERS_PER_S",
    "CLOCK_SLACK_S",
    "SIGNATURE_BYTES",
    "FrameSignature",
    "FrameSigner",
    "SenderVerifier",
    "Judged",
    "Verdict",
    "chain_digest",
    "encode_hash_list",
    "frame_hash",
    "parse_hash_list",
    "public_key_bytes",
    "signed_message",
]

#: How often a sender signs what it sent (seconds): 70 bytes a period (0.58 kbit/s at 0.96 s).
SIGN_PERIOD_S = 0.96
#: A frame not verified this long after it arrived is withdrawn (seconds).
SIGNATURE_DEADLINE_S = 1.5
#: How long a speaker whose frames were forged is shown only from verified frames (seconds).
STRICT_FOR_S = 10.0
#: The shortest time between two signatures a sender makes on request (seconds): what receivers
#: showing it only from verified frames wait at most, besides transit.
SIGN_ON_REQUEST_S = 0.1
#: The delay of a speaker shown only from verified frames (seconds): a signature on request, the
#: next frame (it is signed when one is sent) and transit.
PLAYOUT_DELAY_S = 0.2
#: The most SFrame counters a sender can use a second (two streams at up to 128 fps): a frame
#: with a counter beyond ``rate * (time since the key was issued + CLOCK_SLACK_S)`` is refused.
MAX_COUNTERS_PER_S = 256
#: Allowance for the clocks of the service and the receiver, and for transit (seconds).
CLOCK_SLACK_S = 30.0
SIGNATURE_BYTES = 64
#: Frames awaiting their signature per KID, and candidates per counter: a flood beyond is refused.
MAX_PENDING = 512
MAX_CANDIDATES = 4
#: Periods of frame hashes a sender keeps to answer ``hashes`` queries.
KEPT_PERIODS = 8
_DOMAIN = b"facecodec frame signature v1\x00"
_HASH_LIST_MAGIC = b"FCH1"


def frame_hash(sealed: bytes) -> bytes:
    """The SHA-256 of a frame's full sealed bytes (header, ciphertext and tag)."""
    return hashlib.sha256(sealed).digest()


def chain_digest(hashes: list[bytes]) -> bytes:
    """SHA-256 over the frame hashes in counter order."""
    h = hashlib.sha256()
    for item in hashes:
        h.update(item)
    return h.digest()


def signed_message(*, key_expr: str, kid: int, first: int, last: int, count: int, digest: bytes) -> bytes:
    """The bytes an Ed25519 signature covers: a domain tag, the frames' key expression, the KID,
    the counter range ``[first, last]``, the number of frames in it and their chain digest."""
    return (
        _DOMAIN
        + key_expr.encode()
        + b"\x00"
        + kid.to_bytes(8, "big")
        + first.to_bytes(8, "big")
        + last.to_bytes(8, "big")
        + count.to_bytes(4, "big")
        + digest
    )


def public_key_bytes(key: Ed25519PrivateKey) -> bytes:
    """The 32 raw bytes of ``key``'s public half (what the service binds to a sender)."""
    return key.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw)


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _read_varint(data: bytes, pos: int, what: str) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(data):
            raise ValueError(f"frame signature: cut short in its {what}")
        byte = data[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError(f"frame signature: {what} longer than 64 bits")


@dataclass(frozen=True, slots=True)
class FrameSignature:
    """One signature message: frames ``[last - span, last]`` under ``kid``, ``count`` of them."""

    kid: int
    last: int
    span: int
    count: int
    signature: bytes

    @property
    def first(self) -> int:
        return self.last - self.span

    def to_bytes(self) -> bytes:
        head = _varint(self.kid) + _varint(self.last) + _varint(self.span) + _varint(self.count)
        return head + self.signature

    @classmethod
    def from_bytes(cls, data: bytes) -> FrameSignature:
        """Parse untrusted bytes; ``ValueError`` naming what is wrong."""
        if len(data) > 128:
            raise ValueError(f"frame signature: {len(data)} bytes, at most 128")
        pos = 0
        kid, pos = _read_varint(data, pos, "KID")
        last, pos = _read_varint(data, pos, "last counter")
        span, pos = _read_varint(data, pos, "span")
        count, pos = _read_varint(data, pos, "count")
        if span > last or count > span + 1 or count == 0:
            raise ValueError(f"frame signature: {count} frames in counters {last - span}..{last}")
        if len(data) - pos != SIGNATURE_BYTES:
            raise ValueError(
                f"frame signature: {len(data) - pos} signature bytes, expected {SIGNATURE_BYTES}"
            )
        return cls(kid=kid, last=last, span=span, count=count, signature=bytes(data[pos:]))


def encode_hash_list(*, kid: int, last: int, hashes: list[bytes]) -> bytes:
    """A ``hashes`` reply: the frame hashes of the period signed up to ``last`` under ``kid``."""
    return _HASH_LIST_MAGIC + _varint(kid) + _varint(last) + b"".join(hashes)


def parse_hash_list(data: bytes) -> tuple[int, int, list[bytes]]:
    """``(kid, last, hashes)`` of a ``hashes`` reply; ``ValueError`` when it is not one."""
    if not data.startswith(_HASH_LIST_MAGIC) or len(data) > 64 * 1024:
        raise ValueError("frame hash list: not one (magic or size)")
    kid, pos = _read_varint(data, len(_HASH_LIST_MAGIC), "KID")
    last, pos = _read_varint(data, pos, "last counter")
    body = data[pos:]
    if not body or len(body) % 32:
        raise ValueError(f"frame hash list: {len(body)} bytes of hashes, not a multiple of 32")
    return kid, last, [body[i : i + 32] for i in range(0, len(body), 32)]


class FrameSigner:
    """A sender's side: the hashes of the frames sealed since the last signature, signed every
    :data:`SIGN_PERIOD_S` (and whenever the KID changes: a rotation).

    Parameters
    ----------
    key
        The sender's Ed25519 key (made by the encoder; its public half goes to the service).
    key_expr
        The key expression of the signed frames (the speaker's ``params``).
    """

    def __init__(self, key: Ed25519PrivateKey, *, key_expr: str, period_s: float = SIGN_PERIOD_S) -> None:
        self._key = key
        self.key_expr = key_expr
        self.period_s = period_s
        self._kid: int | None = None
        self._first = 0
        self._last = 0
        self._hashes: list[bytes] = []
        self._started = 0.0
        self._asked = False
        self._signed_at = float("-inf")
        #: (kid, last) -> hashes of the periods signed lately, for ``hashes`` queries.
        self._kept: deque[tuple[int, int, list[bytes]]] = deque(maxlen=KEPT_PERIODS)

    @property
    def public_key(self) -> bytes:
        return public_key_bytes(self._key)

    def add(self, sealed: bytes, *, now: float) -> list[bytes]:
        """Note a sealed frame about to be published; the signature messages due first (one
        when ``sealed`` is under a new KID and frames of the previous one are unsigned)."""
        kid, ctr, _ = parse_header(sealed)
        out = []
        if self._hashes and kid != self._kid:
            out.append(self.sign(now))
        if not self._hashes:
            self._kid, self._first, self._started = kid, ctr, now
        self._hashes.append(frame_hash(sealed))
        self._last = ctr
        return out

    def due(self, now: float) -> bool:
        """Whether a signature is due: a period since the first unsigned frame, or a receiver
        asked (:meth:`ask`) at least :data:`SIGN_ON_REQUEST_S` after the last signature."""
        if not self._hashes:
            return False
        if self._asked and now - self._signed_at >= SIGN_ON_REQUEST_S:
            return True
        return now - self._started >= self.period_s

    def ask(self) -> None:
        """A receiver asks for a signature now (from any thread)."""
        self._asked = True

    def sign(self, now: float = float("-inf")) -> bytes:
        """The signature message of the frames noted since the last one (``b""`` if none)."""
        if not self._hashes or self._kid is None:
            return b""
        hashes, self._hashes = self._hashes, []
        self._asked, self._signed_at = False, now
        message = signed_message(
            key_expr=self.key_expr,
            kid=self._kid,
            first=self._first,
            last=self._last,
            count=len(hashes),
            digest=chain_digest(hashes),
        )
        self._kept.append((self._kid, self._last, hashes))
        return FrameSignature(
            kid=self._kid,
            last=self._last,
            span=self._last - self._first,
            count=len(hashes),
            signature=self._key.sign(message),
        ).to_bytes()

    def hash_list(self, kid: int, last: int) -> bytes | None:
        """The ``hashes`` reply of a period signed lately (``None``: not kept)."""
        for k, end, hashes in self._kept:
            if (k, end) == (kid, last):
                return encode_hash_list(kid=kid, last=last, hashes=hashes)
        return None


@dataclass(slots=True, eq=False)
class Judged:
    """A frame awaiting its signature: its counter, hash, arrival (monotonic seconds), and what
    the receiver keeps of it (a decoded frame when shown, its plaintext when held)."""

    kid: int
    ctr: int
    digest: bytes
    arrived: float
    item: object = None
    #: "pending", "verified", "forged" or "unsigned".
    state: str = "pending"


@dataclass(slots=True)
class Verdict:
    """What a signature, a hash list or the passing of time decided."""

    verified: list[Judged] = field(default_factory=list)
    #: Frames a valid signature proves the sender did not send.
    forged: list[Judged] = field(default_factory=list)
    #: Frames no signature covered in time.
    unsigned: list[Judged] = field(default_factory=list)
    #: ``(kid, last)`` of a signed period whose frames are contested: ask for its hash list.
    ask_hashes: tuple[int, int] | None = None

    def __bool__(self) -> bool:
        return bool(self.verified or self.forged or self.unsigned or self.ask_hashes)


@dataclass(slots=True)
class _KidState:
    public: Ed25519PublicKey  # the sender's key the service bound to this KID
    issued_at: float  # the service's wall clock when it issued the key (unix seconds)
    floor: int = -1  # the last counter a valid signature covered
    signed_at: float | None = None  # when (monotonic) the floor last moved
    pending: dict[int, list[Judged]] = field(default_factory=dict)
    size: int = 0
    #: Signed periods whose frames are contested: last -> (first, count, digest, since).
    contested: dict[int, tuple[int, int, bytes, float]] = field(default_factory=dict)


class SenderVerifier:
    """A receiver's judgement of one sender's frames (module docstring).

    Parameters
    ----------
    key_expr
        The key expression of its signed frames.
    """

    def __init__(self, *, key_expr: str) -> None:
        self.key_expr = key_expr
        self._kids: dict[int, _KidState] = {}
        self._strict_until = float("-inf")
        #: Signature messages that did not verify (forged or garbled), and frames refused.
        self.bad_signatures = 0
        self.refused = 0

    def set_kids(self, kids: dict[int, tuple[bytes, float]]) -> None:
        """The KIDs this sender holds now: ``kid -> (its Ed25519 public key as the service bound
        it, 32 bytes; when the key was issued, the service's unix seconds)``. The state of a KID
        kept is kept (a KID bound to another public key starts afresh); of one no longer held,
        dropped."""
        states = {}
        for kid, (public, issued_at) in kids.items():
            state = self._kids.get(kid)
            if state is None or state.public.public_bytes_raw() != public or state.issued_at != issued_at:
                state = _KidState(public=Ed25519PublicKey.from_public_bytes(public), issued_at=issued_at)
            states[kid] = state
        self._kids = states

    def holds(self, kid: int) -> bool:
        """Whether frames under ``kid`` are this verifier's to judge."""
        return kid in self._kids

    def strict(self, now: float) -> bool:
        """Whether this sender is shown only from verified frames now."""
        return now < self._strict_until

    def _bound(self, state: _KidState, *, now: float, wall: float) -> float:
        bound = (max(0.0, wall - state.issued_at) + CLOCK_SLACK_S) * MAX_COUNTERS_PER_S
        if state.signed_at is not None:
            bound = min(bound, state.floor + (now - state.signed_at + 2.0) * MAX_COUNTERS_PER_S)
        return bound

    def admit(self, sealed: bytes, *, now: float, wall: float) -> Judged:
        """Take a frame whose SFrame tag verified; :class:`SFrameError` naming why it is refused
        (a replay, a counter the sender cannot have reached, a flood)."""
        kid, ctr, _ = parse_header(sealed)
        state = self._kids.get(kid)
        if state is None:
            raise SFrameError(f"sealed frame: KID {kid} is not this sender's")
        if ctr <= state.floor:
            self.refused += 1
            raise SFrameError(
                f"sealed frame: counter {ctr} of KID {kid} replayed or too old (signed up to {state.floor})"
            )
        if ctr > self._bound(state, now=now, wall=wall):
            self.refused += 1
            raise SFrameError(
                f"sealed frame: counter {ctr} of KID {kid} is beyond what its sender can have sent"
            )
        digest = frame_hash(sealed)
        same = state.pending.setdefault(ctr, [])
        if any(j.digest == digest for j in same):
            self.refused += 1
            raise SFrameError(f"sealed frame: counter {ctr} of KID {kid} replayed")
        if len(same) >= MAX_CANDIDATES or state.size >= MAX_PENDING:
            self.refused += 1
            raise SFrameError(f"sealed frame: too many frames of KID {kid} await their signature")
        if same:
            # Two frames under one counter of one key: a sender never does that, so one of them
            # is forged. Shown only once verified from now on, without waiting for the signature.
            self._strict_until = now + STRICT_FOR_S
        judged = Judged(kid=kid, ctr=ctr, digest=digest, arrived=now)
        same.append(judged)
        state.size += 1
        return judged

    def take_signature(self, data: bytes, *, now: float, wall: float) -> Verdict:
        """Judge the frames a signature message covers (an empty verdict when it is not valid,
        stale, or for a KID not held; counted in :attr:`bad_signatures` when it does not verify)."""
        try:
            sig = FrameSignature.from_bytes(data)
        except ValueError:
            self.bad_signatures += 1
            return Verdict()
        state = self._kids.get(sig.kid)
        if state is None or sig.last <= state.floor or sig.last > self._bound(state, now=now, wall=wall):
            return Verdict()
        candidates = [
            j
            for ctr in range(max(sig.first, state.floor + 1), sig.last + 1)
            for j in state.pending.get(ctr, ())
        ]
        # Verify over what this receiver holds when it is the whole range; otherwise over the
        # signature alone first (the floor moves only on a valid signature), then ask for hashes.
        hashes = [j.digest for j in candidates]
        clean = len(candidates) == sig.count and len({j.ctr for j in candidates}) == len(candidates)
        digest = chain_digest(hashes) if clean else None
        if digest is not None and self._valid(state, sig, digest):
            self._move_floor(state, sig.last, now)
            return self._settle(state, set(hashes), first=sig.first, last=sig.last, now=now)
        # Not the frames held: either they are contested (a forgery among them, or some lost),
        # or the signature is not the sender's. Only the sender's hash list can tell; keep the
        # period until it comes (it is checked against this signature's digest).
        if len(state.contested) >= KEPT_PERIODS:
            del state.contested[min(state.contested, key=lambda k: state.contested[k][3])]
        state.contested[sig.last] = (sig.first, sig.count, sig.signature, now)
        return Verdict(ask_hashes=(sig.kid, sig.last))

    def take_hashes(self, data: bytes, *, now: float) -> Verdict:
        """Judge a contested period by its sender's hash list (checked against its signature)."""
        try:
            kid, last, hashes = parse_hash_list(data)
        except ValueError:
            return Verdict()
        state = self._kids.get(kid)
        if state is None or last not in state.contested:
            return Verdict()
        first, count, signature, _ = state.contested[last]
        if len(hashes) != count:
            return Verdict()
        sig = FrameSignature(kid=kid, last=last, span=last - first, count=count, signature=signature)
        if not self._valid(state, sig, chain_digest(hashes)):
            return Verdict()
        del state.contested[last]
        self._move_floor(state, last, now)
        return self._settle(state, set(hashes), first=first, last=last, now=now)

    def expire(self, now: float) -> Verdict:
        """Frames not verified within :data:`SIGNATURE_DEADLINE_S`: unsigned (the sender is then
        shown strictly); contested periods whose hash list did not come likewise."""
        out = Verdict()
        for state in self._kids.values():
            for last, (_, _, _, since) in list(state.contested.items()):
                if now - since > SIGNATURE_DEADLINE_S:
                    del state.contested[last]
            for ctr in list(state.pending):
                kept = []
                for j in state.pending[ctr]:
                    if now - j.arrived > SIGNATURE_DEADLINE_S:
                        j.state = "unsigned"
                        out.unsigned.append(j)
                        state.size -= 1
                    else:
                        kept.append(j)
                if kept:
                    state.pending[ctr] = kept
                else:
                    del state.pending[ctr]
        if out.unsigned:
            self._strict_until = now + STRICT_FOR_S
        return out

    def _valid(self, state: _KidState, sig: FrameSignature, digest: bytes) -> bool:
        message = signed_message(
            key_expr=self.key_expr,
            kid=sig.kid,
            first=sig.first,
            last=sig.last,
            count=sig.count,
            digest=digest,
        )
        try:
            state.public.verify(sig.signature, message)
        except InvalidSignature:
            self.bad_signatures += 1
            return False
        return True

    def _move_floor(self, state: _KidState, last: int, now: float) -> None:
        state.floor = max(state.floor, last)
        state.signed_at = now

    def _settle(self, state: _KidState, genuine: set[bytes], *, first: int, last: int, now: float) -> Verdict:
        """Judge every frame held in ``[first, last]``: verified when its hash is signed (the
        first frame of each hash), forged otherwise. Frames below ``first`` wait for their own
        period (a contested one) or their deadline."""
        out = Verdict()
        for ctr in [c for c in state.pending if first <= c <= last]:
            for j in state.pending.pop(ctr):
                state.size -= 1
                if j.digest in genuine:
                    genuine.discard(j.digest)
                    j.state = "verified"
                    out.verified.append(j)
                else:
                    j.state = "forged"
                    out.forged.append(j)
        if out.forged:
            self._strict_until = now + STRICT_FOR_S
        out.verified.sort(key=lambda j: j.ctr)
        return out
