"""SFrame (RFC 9605): end-to-end encryption and authentication of media frames.

facecodec seals every parameter frame and FAP frame with a per-sender key before it reaches
zenoh, so that the router and anyone outside the room can neither read nor forge a face
(``docs/deploy.md``, "End-to-end protection"). This module is the pure part: the SFrame header
(RFC 9605, 4.3), the key schedule (4.4.2), the AES-CTR + HMAC-SHA256 AEAD (4.5.1) of the cipher
suites ``AES_128_CTR_HMAC_SHA256_{80,64,32}`` (0x0001-0x0003) and a receiver's replay check. Key
distribution is not here: the service hands out a :class:`RoomKeyBundle` per room
(``service/rooms.py``).

The primitives (AES-CTR, HMAC-SHA256, HKDF) are pyca/cryptography's (OpenSSL underneath,
constant-time AES where the CPU has AES-NI): the one dependency of the pure core that is not
numeric, because cryptography comes only from a well-kept library. This module composes them as
the RFC says and nothing more; only the tag comparison (``hmac.compare_digest``) is the standard
library's.

Frame layout: ``header (1-17 bytes) || ciphertext (len(plaintext)) || tag (Nt bytes)``. The
default suite is 0x0003 (32-bit tag): a forger succeeds with probability 2^-32 per attempt, and
the router ACL bounds the attempts. The overhead is ``1 + len(KID) + len(CTR) + 4`` bytes a frame
(KIDs are below 2^16 here: ``results/bitrate.json`` measures it).

The ``metadata`` authenticated with each frame is the zenoh key expression it is published on,
so that a sealed frame cannot be replayed on another speaker's key or on the other stream.
"""

from __future__ import annotations

import hmac
import json
from dataclasses import dataclass, field
from typing import Any

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives import hmac as crypto_hmac
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

__all__ = [
    "CipherSuite",
    "SUITES",
    "DEFAULT_SUITE",
    "SFrameError",
    "encode_header",
    "parse_header",
    "SFrameKey",
    "derive_key",
    "seal",
    "open_frame",
    "tag_matches",
    "Sealer",
    "Opener",
    "RoomKeyBundle",
    "SenderKey",
    "REPLAY_WINDOW",
    "FrameSealer",
    "RoomKeyring",
    "epoch_of",
    "kid_of",
    "SENDERS_PER_EPOCH",
]


class SFrameError(ValueError):
    """A sealed frame that cannot be opened: malformed, unknown key, bad tag or replayed."""


@dataclass(frozen=True, slots=True)
class CipherSuite:
    """An AES-128-CTR + HMAC-SHA256 SFrame cipher suite (RFC 9605, 4.5 and 8.1)."""

    id: int
    tag_bytes: int
    key_bytes: int = 16 + 32  # Nk = Nka (AES-128) + Nh (SHA-256)
    nonce_bytes: int = 12  # Nn

    @property
    def name(self) -> str:
        return f"AES_128_CTR_HMAC_SHA256_{8 * self.tag_bytes}"


SUITES = {s.id: s for s in (CipherSuite(0x0001, 10), CipherSuite(0x0002, 8), CipherSuite(0x0003, 4))}
DEFAULT_SUITE = SUITES[0x0003]
#: Counters accepted behind the highest seen per key (frames may be reordered across a mesh).
REPLAY_WINDOW = 64
_MAX_U64 = (1 << 64) - 1


def _min_bytes(value: int) -> int:
    return max(1, (value.bit_length() + 7) // 8)


def encode_header(kid: int, ctr: int) -> bytes:
    """The SFrame header of ``kid`` and ``ctr`` (RFC 9605, 4.3): a config byte ``X K(3) Y C(3)``,
    then the KID and the CTR in the fewest big-endian bytes when they do not fit 3 bits."""
    if not 0 <= kid <= _MAX_U64 or not 0 <= ctr <= _MAX_U64:
        raise ValueError(f"SFrame KID and CTR are 64-bit unsigned, got {kid} and {ctr}")
    config, tail = 0, b""
    if kid < 8:
        config |= kid << 4
    else:
        n = _min_bytes(kid)
        config |= 0x80 | ((n - 1) << 4)
        tail += kid.to_bytes(n, "big")
    if ctr < 8:
        config |= ctr
    else:
        n = _min_bytes(ctr)
        config |= 0x08 | (n - 1)
        tail += ctr.to_bytes(n, "big")
    return bytes([config]) + tail


def parse_header(data: bytes) -> tuple[int, int, int]:
    """``(kid, ctr, header_length)`` of a sealed frame; :class:`SFrameError` if it is cut short."""
    if not data:
        raise SFrameError("sealed frame: empty")
    config = data[0]
    pos = 1
    if config & 0x80:
        n = ((config >> 4) & 0x07) + 1
        if len(data) < pos + n:
            raise SFrameError(f"sealed frame: {len(data)} bytes, too short for a {n}-byte KID")
        kid = int.from_bytes(data[pos : pos + n], "big")
        pos += n
    else:
        kid = (config >> 4) & 0x07
    if config & 0x08:
        n = (config & 0x07) + 1
        if len(data) < pos + n:
            raise SFrameError(f"sealed frame: {len(data)} bytes, too short for a {n}-byte CTR")
        ctr = int.from_bytes(data[pos : pos + n], "big")
        pos += n
    else:
        ctr = config & 0x07
    return kid, ctr, pos


def _hkdf(base_key: bytes, info: bytes, length: int) -> bytes:
    # HKDF-SHA256 with no salt (RFC 9605, 4.4.2: Extract with an empty salt, then Expand).
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=None, info=info).derive(base_key)


def _hmac_sha256(key: bytes, data: bytes) -> bytes:
    mac = crypto_hmac.HMAC(key, hashes.SHA256())
    mac.update(data)
    return mac.finalize()


def _aes_ctr(key: bytes, initial_block: bytes, data: bytes) -> bytes:
    # Counter mode: encryption and decryption are the same operation.
    encryptor = Cipher(algorithms.AES(key), modes.CTR(initial_block)).encryptor()
    return encryptor.update(data) + encryptor.finalize()


@dataclass(frozen=True, slots=True)
class SFrameKey:
    """The keys of one KID: ``sframe_key`` split into AES and HMAC keys, and ``sframe_salt``."""

    kid: int
    suite: CipherSuite
    enc_key: bytes = field(repr=False)
    auth_key: bytes = field(repr=False)
    salt: bytes = field(repr=False)


def derive_key(base_key: bytes, *, kid: int, suite: CipherSuite = DEFAULT_SUITE) -> SFrameKey:
    """The SFrame key schedule (RFC 9605, 4.4.2) for ``base_key`` under ``kid``."""
    if len(base_key) < 16:
        raise ValueError(f"SFrame base key: at least 16 bytes, got {len(base_key)}")
    suffix = kid.to_bytes(8, "big") + suite.id.to_bytes(2, "big")
    key = _hkdf(base_key, b"SFrame 1.0 Secret key " + suffix, suite.key_bytes)
    salt = _hkdf(base_key, b"SFrame 1.0 Secret salt " + suffix, suite.nonce_bytes)
    return SFrameKey(kid=kid, suite=suite, enc_key=key[:16], auth_key=key[16:], salt=salt)


def _tag(key: SFrameKey, nonce: bytes, aad: bytes, ct: bytes) -> bytes:
    auth_data = (
        (len(aad).to_bytes(8, "big") + len(ct).to_bytes(8, "big") + key.suite.tag_bytes.to_bytes(8, "big"))
        + nonce
        + aad
        + ct
    )
    return _hmac_sha256(key.auth_key, auth_data)[: key.suite.tag_bytes]


def _nonce(key: SFrameKey, ctr: int) -> bytes:
    return bytes(a ^ b for a, b in zip(key.salt, ctr.to_bytes(key.suite.nonce_bytes, "big"), strict=True))


def seal(key: SFrameKey, ctr: int, plaintext: bytes, *, metadata: bytes = b"") -> bytes:
    """``header || ciphertext || tag`` of one frame (RFC 9605, 4.4.3 and 4.5.1)."""
    header = encode_header(key.kid, ctr)
    nonce = _nonce(key, ctr)
    ct = _aes_ctr(key.enc_key, nonce + bytes(4), plaintext)
    return header + ct + _tag(key, nonce, header + metadata, ct)


def open_frame(key: SFrameKey, data: bytes, *, metadata: bytes = b"") -> tuple[int, bytes]:
    """``(ctr, plaintext)`` of a frame sealed with ``key``; :class:`SFrameError` if it is not."""
    kid, ctr, n = parse_header(data)
    if kid != key.kid:
        raise SFrameError(f"sealed frame: KID {kid}, expected {key.kid}")
    t = key.suite.tag_bytes
    if len(data) < n + t:
        raise SFrameError(f"sealed frame: {len(data)} bytes, shorter than its header and tag")
    header, ct, tag = data[:n], data[n : len(data) - t], data[len(data) - t :]
    nonce = _nonce(key, ctr)
    if not hmac.compare_digest(tag, _tag(key, nonce, header + metadata, ct)):
        raise SFrameError("sealed frame: authentication tag does not match (forged, altered or another key)")
    return ctr, _aes_ctr(key.enc_key, nonce + bytes(4), ct)


def tag_matches(key: SFrameKey, data: bytes, *, metadata: bytes = b"") -> bool:
    """Whether ``data`` carries a valid tag under ``key`` (its KID and length checked): the
    authentication of :func:`open_frame` without the decryption or any replay state."""
    try:
        kid, ctr, n = parse_header(data)
    except SFrameError:
        return False
    t = key.suite.tag_bytes
    if kid != key.kid or len(data) < n + t:
        return False
    header, ct, tag = data[:n], data[n : len(data) - t], data[len(data) - t :]
    return hmac.compare_digest(tag, _tag(key, _nonce(key, ctr), header + metadata, ct))


class Sealer:
    """A sender's side: one key, a counter that never repeats under it (RFC 9605, 4.4.3)."""

    def __init__(self, key: SFrameKey, *, first_counter: int = 0) -> None:
        self.key = key
        self.counter = first_counter

    def seal(self, plaintext: bytes, *, metadata: bytes = b"") -> bytes:
        if self.counter > _MAX_U64:
            raise SFrameError("SFrame counter exhausted: the key must be rotated")
        out = seal(self.key, self.counter, plaintext, metadata=metadata)
        self.counter += 1
        return out


@dataclass(slots=True)
class _Window:
    highest: int = -1
    seen: int = 0  # bit i: highest - i was accepted


class Opener:
    """A receiver's side: the keys it accepts by KID, and a replay window per KID.

    A frame is accepted once: a counter at or below the highest accepted one by more than
    :data:`REPLAY_WINDOW`, or one already accepted, is a replay.
    """

    def __init__(self, keys: dict[int, SFrameKey] | None = None) -> None:
        self.keys: dict[int, SFrameKey] = dict(keys or {})
        self._windows: dict[int, _Window] = {}

    def forget(self, kid: int) -> None:
        """Start ``kid``'s replay window afresh (its key was issued again)."""
        self._windows.pop(kid, None)

    def set_keys(self, keys: dict[int, SFrameKey]) -> None:
        """Replace the accepted keys (windows of KIDs kept are kept)."""
        self.keys = dict(keys)
        self._windows = {k: w for k, w in self._windows.items() if k in self.keys}

    def open(self, data: bytes, *, metadata: bytes = b"") -> tuple[int, bytes]:
        """``(kid, plaintext)``; :class:`SFrameError` naming why the frame is refused."""
        kid, _, _ = parse_header(data)
        key = self.keys.get(kid)
        if key is None:
            raise SFrameError(f"sealed frame: KID {kid} is not a key of this room")
        ctr, plaintext = open_frame(key, data, metadata=metadata)
        window = self._windows.setdefault(kid, _Window())
        if ctr > window.highest:
            shift = ctr - window.highest
            window.seen = (
                ((window.seen << shift) | 1) & ((1 << REPLAY_WINDOW) - 1) if shift < REPLAY_WINDOW else 1
            )
            window.highest = ctr
        else:
            back = window.highest - ctr
            if back >= REPLAY_WINDOW or window.seen >> back & 1:
                raise SFrameError(f"sealed frame: counter {ctr} of KID {kid} replayed or too old")
            window.seen |= 1 << back
        return kid, plaintext


@dataclass(frozen=True, slots=True)
class SenderKey:
    """One sender of a room as the service vouches for it: its SFrame key, its speaker and the
    model version id the service holds for that speaker (what its key frames must name)."""

    speaker: str
    kid: int
    base_key: bytes = field(repr=False)
    model_version: str | None
    #: The sender's Ed25519 public key the service bound to it (``proto/signing.py``): its
    #: frames are then judged by their signatures; ``None`` for a sender that signs nothing.
    signing_key: bytes | None = None
    #: When the service issued this key (its unix seconds): bounds the counters it can have used.
    issued_at: float = 0.0


@dataclass(frozen=True, slots=True)
class RoomKeyBundle:
    """What the service hands a participant of a room (``docs/deploy.md``).

    ``epoch`` grows by one at every rotation; ``senders`` holds every sender's current key (a
    decoder needs them all); ``own`` is the caller's sending key when it sends. ``session`` names
    the service instance that issued the keys: a restarted service starts its epochs again, under
    a new session (receivers then start afresh).
    """

    tenant: str
    room: str
    epoch: int
    suite: CipherSuite
    senders: tuple[SenderKey, ...]
    own: SenderKey | None = None
    session: str = ""

    def sender(self, speaker: str) -> SenderKey | None:
        return next((s for s in self.senders if s.speaker == speaker), None)

    def to_json(self) -> dict[str, Any]:
        def one(s: SenderKey) -> dict[str, Any]:
            return {
                "speaker": s.speaker,
                "kid": s.kid,
                "key": s.base_key.hex(),
                "model_version": s.model_version,
                "signing_key": None if s.signing_key is None else s.signing_key.hex(),
                "issued_at": s.issued_at,
            }

        return {
            "tenant": self.tenant,
            "room": self.room,
            "epoch": self.epoch,
            "suite": self.suite.id,
            "senders": [one(s) for s in self.senders],
            "own": None if self.own is None else one(self.own),
            "session": self.session,
        }

    @classmethod
    def from_json(cls, data: bytes | str | dict[str, Any]) -> RoomKeyBundle:
        """Parse untrusted JSON; ``ValueError`` naming the first thing wrong."""
        from proto.keys import check_name

        doc = json.loads(data) if isinstance(data, (bytes, str)) else data
        if not isinstance(doc, dict):
            raise ValueError("room key bundle: expected a JSON object")

        def sender(item: Any, where: str) -> SenderKey:
            if not isinstance(item, dict):
                raise ValueError(f"room key bundle: {where} is not an object")
            kid, key, version = item.get("kid"), item.get("key"), item.get("model_version")
            if not isinstance(kid, int) or isinstance(kid, bool) or not 0 <= kid <= _MAX_U64:
                raise ValueError(f"room key bundle: {where}.kid must be a 64-bit unsigned integer")
            if not isinstance(key, str) or len(key) < 32 or len(key) > 128:
                raise ValueError(f"room key bundle: {where}.key must be 32-128 hex digits")
            try:
                base = bytes.fromhex(key)
            except ValueError:
                raise ValueError(f"room key bundle: {where}.key is not hex") from None
            if version is not None and (not isinstance(version, str) or len(version) != 64):
                raise ValueError(f"room key bundle: {where}.model_version must be a 64-hex-digit version id")
            signing, issued = item.get("signing_key"), item.get("issued_at", 0.0)
            if signing is not None and (not isinstance(signing, str) or len(signing) != 64):
                raise ValueError(f"room key bundle: {where}.signing_key must be 64 hex digits")
            try:
                signing_key = None if signing is None else bytes.fromhex(signing)
            except ValueError:
                raise ValueError(f"room key bundle: {where}.signing_key is not hex") from None
            if not isinstance(issued, (int, float)) or isinstance(issued, bool) or not 0 <= issued < 1e11:
                raise ValueError(f"room key bundle: {where}.issued_at must be unix seconds")
            return SenderKey(
                speaker=check_name(item.get("speaker", ""), what=f"{where}.speaker"),
                kid=kid,
                base_key=base,
                model_version=version,
                signing_key=signing_key,
                issued_at=float(issued),
            )

        suite = SUITES.get(doc.get("suite", -1))
        if suite is None:
            raise ValueError(f"room key bundle: unknown cipher suite {doc.get('suite')!r}")
        epoch = doc.get("epoch")
        if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0:
            raise ValueError("room key bundle: epoch must be a non-negative integer")
        senders = doc.get("senders")
        if not isinstance(senders, list) or len(senders) > 256:
            raise ValueError("room key bundle: senders must be a list of at most 256")
        parsed = tuple(sender(s, f"senders[{i}]") for i, s in enumerate(senders))
        if len({s.kid for s in parsed}) != len(parsed) or len({s.speaker for s in parsed}) != len(parsed):
            raise ValueError("room key bundle: two senders share a KID or a speaker")
        own = doc.get("own")
        session = doc.get("session", "")
        if not isinstance(session, str) or len(session) > 64:
            raise ValueError("room key bundle: session must be a string of at most 64 characters")
        return cls(
            session=session,
            tenant=check_name(doc.get("tenant", ""), what="tenant"),
            room=check_name(doc.get("room", ""), what="room"),
            epoch=epoch,
            suite=suite,
            senders=parsed,
            own=None if own is None else sender(own, "own"),
        )


#: Senders a room's epoch has KIDs for: the service issues ``kid = epoch * SENDERS_PER_EPOCH + slot``.
SENDERS_PER_EPOCH = 256


def kid_of(epoch: int, slot: int) -> int:
    """The KID of sender ``slot`` (``0 <= slot < SENDERS_PER_EPOCH``) in ``epoch``."""
    if not 0 <= slot < SENDERS_PER_EPOCH:
        raise ValueError(f"sender slot must be in [0, {SENDERS_PER_EPOCH}), got {slot}")
    return epoch * SENDERS_PER_EPOCH + slot


def epoch_of(kid: int) -> int:
    """The key epoch a KID was issued in (:func:`kid_of`)."""
    return kid // SENDERS_PER_EPOCH


class FrameSealer:
    """A sender's sealing of its streams with the key the service gave it (RFC 9605, 4.4.3).

    :meth:`use` takes a new bundle's ``own`` key (after a rotation); the counter starts again
    at 0 under every new key, never repeating under one.
    """

    def __init__(self, bundle: RoomKeyBundle) -> None:
        self._sealer: Sealer | None = None
        self.kid: int | None = None
        self._base_key = b""
        self.use(bundle)

    def use(self, bundle: RoomKeyBundle) -> bool:
        """Seal with ``bundle.own`` from now on; ``True`` when that is a new key."""
        if bundle.own is None:
            raise ValueError("room key bundle has no sending key (join the room as a sender)")
        if (bundle.own.kid, bundle.own.base_key) == (self.kid, self._base_key):
            return False
        self._sealer = Sealer(derive_key(bundle.own.base_key, kid=bundle.own.kid, suite=bundle.suite))
        self.kid, self._base_key = bundle.own.kid, bundle.own.base_key
        return True

    def seal(self, plaintext: bytes, *, key_expr: str) -> bytes:
        assert self._sealer is not None
        return self._sealer.seal(plaintext, metadata=key_expr.encode())


class RoomKeyring:
    """A receiver's keys of one room: every sender's key of the current epoch and of the one
    before (frames sealed before a rotation are still in flight), each bound to its speaker.

    :meth:`open` refuses a frame sealed with another speaker's key, so that a frame published on
    ``demo-a``'s key must carry ``demo-a``'s key (a room member still could forge it: a symmetric
    key, ``docs/deploy.md``).
    """

    def __init__(self, bundle: RoomKeyBundle | None = None) -> None:
        self.bundle: RoomKeyBundle | None = None
        self._opener = Opener()
        self._speaker_of: dict[int, str] = {}
        self._previous: RoomKeyBundle | None = None
        self._signers: dict[int, SenderKey] = {}
        if bundle is not None:
            self.update(bundle)

    @property
    def epoch(self) -> int:
        return -1 if self.bundle is None else self.bundle.epoch

    def update(self, bundle: RoomKeyBundle) -> bool:
        """Take a newer bundle (``False``, ignored, when it is not newer than the one held)."""
        if self.bundle is not None and bundle.session != self.bundle.session:
            # Another service instance (a restart): its keys come first, the old instance's stay
            # as the previous epoch (senders renew within seconds); a KID the new instance issues
            # again starts a new replay window under its new key.
            self._previous = self.bundle
            for sender in bundle.senders:
                self._opener.forget(sender.kid)
            self.bundle = bundle
            self._install()
            return True
        if self.bundle is not None:
            if bundle.epoch < self.bundle.epoch:
                return False
            if bundle.epoch == self.bundle.epoch and bundle.senders == self.bundle.senders:
                return False
            if bundle.epoch > self.bundle.epoch:
                self._previous = self.bundle
        self.bundle = bundle
        self._install()
        return True

    def _install(self) -> None:
        """The opener's keys: the previous bundle's, then the current one's over them."""
        keep = [b for b in (self._previous, self.bundle) if b is not None]
        keys: dict[int, SFrameKey] = {}
        speaker_of: dict[int, str] = {}
        signers: dict[int, SenderKey] = {}
        for b in keep:  # the current bundle last: a KID issued again takes its new key
            for s in b.senders:
                keys[s.kid] = derive_key(s.base_key, kid=s.kid, suite=b.suite)
                speaker_of[s.kid] = s.speaker
                if s.signing_key is not None:
                    signers[s.kid] = s
                else:
                    signers.pop(s.kid, None)
        self._opener.set_keys(keys)
        self._speaker_of = speaker_of
        self._signers = signers

    def signed_kids(self, speaker: str) -> dict[int, SenderKey]:
        """``speaker``'s KIDs held whose sender signs its frames (``proto/signing.py``): their
        replay window is the signatures' to move, not the tags'."""
        return {kid: s for kid, s in self._signers.items() if s.speaker == speaker}

    def vouched_version(self, speaker: str) -> str | None:
        """The model version id the service vouches for ``speaker`` (``None``: not a sender here)."""
        sender = None if self.bundle is None else self.bundle.sender(speaker)
        return None if sender is None else sender.model_version

    def is_newer_kid(self, data: bytes) -> bool:
        """Whether ``data`` is sealed under one of the next 16 epochs after the one held (time
        to fetch keys; a KID further ahead is not one the service can have issued yet)."""
        try:
            kid, _, _ = parse_header(data)
        except SFrameError:
            return False
        if kid in self._speaker_of:  # a key held (a restarted service's previous epochs too)
            return False
        return self.epoch < epoch_of(kid) <= self.epoch + 16

    def authenticates(self, data: bytes, *, speaker: str, key_expr: str) -> bool:
        """Whether ``data`` may be ``speaker``'s frame on ``key_expr``: its tag verifies under
        ``speaker``'s key held (replay not judged here), or it is sealed under a newer epoch
        (kept until those keys arrive). Safe to call from another thread than :meth:`update`'s
        (it reads the keys only)."""
        try:
            kid, _, _ = parse_header(data)
        except SFrameError:
            return False
        speaker_of = self._speaker_of
        if kid not in speaker_of:
            return self.is_newer_kid(data)
        key = self._opener.keys.get(kid)
        return (
            speaker_of[kid] == speaker
            and key is not None
            and tag_matches(key, data, metadata=key_expr.encode())
        )

    def open(self, data: bytes, *, speaker: str, key_expr: str) -> bytes:
        """The plaintext of a frame ``speaker`` published on ``key_expr``; :class:`SFrameError`."""
        kid, _, _ = parse_header(data)
        owner = self._speaker_of.get(kid)
        if owner is None:
            raise SFrameError(f"sealed frame: KID {kid} is not a key of this room (epoch {self.epoch})")
        if owner != speaker:
            raise SFrameError(f"sealed frame: KID {kid} is {owner}'s key, not {speaker}'s")
        if kid in self._signers:
            # A signing sender's replay window moves with its signatures (proto/signing.py):
            # a member holding the room key could push a tag-moved window past every real frame.
            return open_frame(self._opener.keys[kid], data, metadata=key_expr.encode())[1]
        _, plaintext = self._opener.open(data, metadata=key_expr.encode())
        return plaintext
