"""Sender signatures (issue 26, items 2 and 3): what a room member holding every room key still
cannot do to another member's frames, judged by :class:`proto.signing.SenderVerifier`."""

from __future__ import annotations

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from proto.sframe import Sealer, SFrameError, derive_key
from proto.signing import (
    MAX_COUNTERS_PER_S,
    SIGNATURE_DEADLINE_S,
    FrameSignature,
    FrameSigner,
    SenderVerifier,
    parse_hash_list,
    public_key_bytes,
)

KEY_EXPR = "facecodec/acme/rooms/standup/alice/params"
KID = 3
ISSUED = 1_000_000.0  # the service's unix seconds when alice's key was issued


def _sender(kid: int = KID) -> tuple[Sealer, FrameSigner, Ed25519PrivateKey]:
    signing = Ed25519PrivateKey.generate()
    return Sealer(derive_key(b"\x21" * 32, kid=kid)), FrameSigner(signing, key_expr=KEY_EXPR), signing


def _verifier(signing: Ed25519PrivateKey, kid: int = KID) -> SenderVerifier:
    verifier = SenderVerifier(key_expr=KEY_EXPR)
    verifier.set_kids({kid: (public_key_bytes(signing), ISSUED)})
    return verifier


def _send(sealer: Sealer, signer: FrameSigner, n: int, *, now: float) -> list[bytes]:
    frames = []
    for i in range(n):
        frame = sealer.seal(f"frame {i}".encode(), metadata=KEY_EXPR.encode())
        assert signer.add(frame, now=now) == []
        sealer.counter += 1  # the FAP stream's frame takes the next counter
        frames.append(frame)
    return frames


def test_a_genuine_stream_is_verified_and_moves_the_replay_floor() -> None:
    sealer, signer, signing = _sender()
    verifier = _verifier(signing)
    frames = _send(sealer, signer, 24, now=0.0)
    judged = [verifier.admit(f, now=0.1, wall=ISSUED + 5) for f in frames]
    assert signer.due(1.0)
    message = signer.sign()
    assert len(message) <= 72  # kid, last, span, count and the 64-byte signature
    verdict = verifier.take_signature(message, now=0.2, wall=ISSUED + 5)
    assert [j.ctr for j in verdict.verified] == [j.ctr for j in judged] and not verdict.forged
    assert all(j.state == "verified" for j in judged)
    with pytest.raises(SFrameError, match="replayed or too old"):
        verifier.admit(frames[-1], now=0.3, wall=ISSUED + 5)


def test_a_forged_counter_jump_is_refused_and_cannot_move_the_floor() -> None:
    # The outside test: one frame with counter 2^40 froze demo-a for everyone until a rotation.
    sealer, signer, signing = _sender()
    verifier = _verifier(signing)
    forger = Sealer(derive_key(b"\x21" * 32, kid=KID), first_counter=1 << 40)  # a member: same room key
    with pytest.raises(SFrameError, match="beyond what its sender can have sent"):
        verifier.admit(forger.seal(b"forged", metadata=KEY_EXPR.encode()), now=0.0, wall=ISSUED + 5)
    # A jump within the bound is held like any frame, judged forged by the next signature, and
    # the genuine frames after it are still taken.
    jump = Sealer(derive_key(b"\x21" * 32, kid=KID), first_counter=int(10 * MAX_COUNTERS_PER_S))
    forged = verifier.admit(jump.seal(b"forged", metadata=KEY_EXPR.encode()), now=0.0, wall=ISSUED + 5)
    frames = _send(sealer, signer, 10, now=0.0)
    for f in frames:
        verifier.admit(f, now=0.1, wall=ISSUED + 5)
    verdict = verifier.take_signature(signer.sign(), now=0.5, wall=ISSUED + 5)
    assert len(verdict.verified) == 10 and forged.state == "pending"
    verdict = verifier.expire(0.1 + SIGNATURE_DEADLINE_S + 0.1)
    assert verdict.unsigned == [forged] and verifier.strict(2.0)


def test_a_forgery_under_a_genuine_counter_is_told_apart_by_the_senders_hash_list() -> None:
    sealer, signer, signing = _sender()
    verifier = _verifier(signing)
    forger = Sealer(derive_key(b"\x21" * 32, kid=KID), first_counter=4)
    fake = forger.seal(b"a face alice never made", metadata=KEY_EXPR.encode())
    held_fake = verifier.admit(fake, now=0.0, wall=ISSUED + 5)  # arrives first, same counter
    frames = _send(sealer, signer, 8, now=0.0)
    held = [verifier.admit(f, now=0.05, wall=ISSUED + 5) for f in frames]
    message = signer.sign()
    verdict = verifier.take_signature(message, now=0.3, wall=ISSUED + 5)
    sig = FrameSignature.from_bytes(message)
    assert verdict.ask_hashes == (KID, sig.last) and not verdict.verified
    # A hash list from anyone else (the forger answers the query too) does not pass.
    forged_list = b"FCH1" + bytes([KID, sig.last]) + b"\x00" * 32 * sig.count
    assert not verifier.take_hashes(forged_list, now=0.31)
    listed = signer.hash_list(KID, sig.last)
    assert listed is not None and len(parse_hash_list(listed)[2]) == 8
    verdict = verifier.take_hashes(listed, now=0.32)
    assert verdict.verified == held and verdict.forged == [held_fake]
    assert verifier.strict(1.0)


def test_a_signature_by_another_key_verifies_nothing() -> None:
    sealer, signer, signing = _sender()
    verifier = _verifier(signing)
    _, impostor, _ = _sender()
    frames = _send(sealer, impostor, 5, now=0.0)
    for f in frames:
        verifier.admit(f, now=0.0, wall=ISSUED + 5)
    verdict = verifier.take_signature(impostor.sign(), now=0.1, wall=ISSUED + 5)
    assert not verdict.verified and verifier.bad_signatures == 1
    verifier.admit(frames[0][:-1] + bytes([frames[0][-1] ^ 1]), now=0.2, wall=ISSUED + 5)  # floor unmoved


def test_replays_floods_and_garbled_signatures_are_refused() -> None:
    sealer, signer, signing = _sender()
    verifier = _verifier(signing)
    (frame,) = _send(sealer, signer, 1, now=0.0)
    verifier.admit(frame, now=0.0, wall=ISSUED + 5)
    with pytest.raises(SFrameError, match="replayed"):
        verifier.admit(frame, now=0.0, wall=ISSUED + 5)
    other = Sealer(derive_key(b"\x21" * 32, kid=KID), first_counter=0)
    for i in range(3):
        verifier.admit(other.seal(b"x%d" % i, metadata=KEY_EXPR.encode()), now=0.0, wall=ISSUED + 5)
        other.counter = 0
    with pytest.raises(SFrameError, match="too many frames"):
        verifier.admit(other.seal(b"x9", metadata=KEY_EXPR.encode()), now=0.0, wall=ISSUED + 5)
    for garbage in (b"", b"\xff" * 12, b"\x01\x02\x03\x04" + b"\x00" * 10, b"\x80" * 200):
        assert not verifier.take_signature(garbage, now=0.1, wall=ISSUED + 5)
    with pytest.raises(ValueError, match="not one"):
        parse_hash_list(b"nope")


def test_a_rotation_signs_the_previous_keys_frames_first() -> None:
    sealer, signer, signing = _sender(kid=3)
    _send(sealer, signer, 3, now=0.0)
    rotated = Sealer(derive_key(b"\x22" * 32, kid=259))
    messages = signer.add(rotated.seal(b"new epoch", metadata=KEY_EXPR.encode()), now=0.1)
    assert [FrameSignature.from_bytes(m).kid for m in messages] == [3]
    assert FrameSignature.from_bytes(signer.sign()).kid == 259
