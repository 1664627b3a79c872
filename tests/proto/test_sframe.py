"""SFrame (RFC 9605) against the RFC's own test vectors (Appendix C), and what a receiver refuses."""

from __future__ import annotations

from pathlib import Path

import pytest

from proto.sframe import (
    SUITES,
    FrameSealer,
    Opener,
    RoomKeyBundle,
    RoomKeyring,
    Sealer,
    SenderKey,
    SFrameError,
    derive_key,
    encode_header,
    open_frame,
    parse_header,
    seal,
)

# RFC 9605, Appendix C.1 (a sample of the header vectors).
HEADERS = [
    (0, 0, "00"),
    (0, 7, "07"),
    (0, 255, "08ff"),
    (1, 256, "190100"),
    (0, 2**64 - 1, "0fffffffffffffffff"),
    (255, 0, "80ff"),
    (256, 65536, "9a0100010000"),
    (65535, 1, "91ffff"),
    (2**32 - 1, 2**32, "bcffffffff0100000000"),
]

# RFC 9605, Appendix C.4: the whole SFrame encryption of suites 0x0001-0x0003.
BASE_KEY = "000102030405060708090a0b0c0d0e0f"
METADATA = "4945544620534672616d65205747"
PLAINTEXT = "64726166742d696574662d736672616d652d656e63"
SFRAME = {
    1: (
        "3f7d9a7c83ae8e1c8a11ae695ab59314b367e359fadac7b9c46b2bc6f81f46e16b96f0811868d59402b7e870102720b3",
        "50b29329a04dc0f184ac3168",
        "9901234567449408b6f490086165b9d6f62b24ae1a59a56486b4ae8ed036b88912e24f11",
    ),
    2: (
        "e2ec5c797540310483b16bf6e7a570d2a27d192fe869c7ccd8584a8d9dab91549fbe553f5113461ec6aa83bf3865553e",
        "e68ac8dd3d02fbcd368c5577",
        "99012345673f31438db4d09434e43afa0f8a2f00867a2be085046a9f5cb4f101d607",
    ),
    3: (
        "2c5703089cbb8c583475e4fc461d97d18809df79b6d550f78eb6d50ffa80d89211d57909934f46f5405e38cd583c69fe",
        "38c16e4f5159700c00c7f350",
        "990123456717fc8af28a5a695afcfc6c8df6358a17e26b2fcb3bae32e443",
    ),
}


def test_the_primitives_are_the_libraries_and_aes_ctr_matches_sp_800_38a() -> None:
    # Issue 26: no hand-written cipher; the counter mode as the module uses it, against
    # SP 800-38A F.5.1 (CTR-AES128.Encrypt, the first two blocks).
    import proto.sframe as sframe

    assert not (Path(sframe.__file__).parent / "aes.py").exists()
    key = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
    pt = bytes.fromhex("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e51")
    ct = sframe._aes_ctr(key, bytes.fromhex("f0f1f2f3f4f5f6f7f8f9fafbfcfdfeff"), pt)
    assert ct.hex() == "874d6191b620e3261bef6864990db6ce9806f66b7970fdff8617187bb9fffdff"
    assert sframe._aes_ctr(key, bytes.fromhex("f0f1f2f3f4f5f6f7f8f9fafbfcfdfeff"), ct) == pt


@pytest.mark.parametrize(("kid", "ctr", "encoded"), HEADERS)
def test_header_matches_rfc_9605(kid: int, ctr: int, encoded: str) -> None:
    assert encode_header(kid, ctr).hex() == encoded
    assert parse_header(bytes.fromhex(encoded)) == (kid, ctr, len(encoded) // 2)


@pytest.mark.parametrize("suite", sorted(SFRAME))
def test_sframe_encryption_matches_rfc_9605(suite: int) -> None:
    key_hex, salt_hex, ct_hex = SFRAME[suite]
    key = derive_key(bytes.fromhex(BASE_KEY), kid=291, suite=SUITES[suite])
    assert (key.enc_key + key.auth_key).hex() == key_hex
    assert key.salt.hex() == salt_hex
    sealed = seal(key, 17767, bytes.fromhex(PLAINTEXT), metadata=bytes.fromhex(METADATA))
    assert sealed.hex() == ct_hex
    assert open_frame(key, sealed, metadata=bytes.fromhex(METADATA)) == (17767, bytes.fromhex(PLAINTEXT))


def test_every_altered_byte_and_other_metadata_are_refused() -> None:
    key = derive_key(bytes(32), kid=5)
    sealed = seal(key, 9, b"\x01\x02\x03\x04\x05\x06", metadata=b"facecodec/t/rooms/r/a/params")
    for i in range(len(sealed)):
        altered = bytearray(sealed)
        altered[i] ^= 0x01
        with pytest.raises(SFrameError):
            open_frame(key, bytes(altered), metadata=b"facecodec/t/rooms/r/a/params")
    with pytest.raises(SFrameError, match="authentication tag"):
        open_frame(key, sealed, metadata=b"facecodec/t/rooms/r/b/params")  # replayed on another key
    with pytest.raises(SFrameError, match="authentication tag"):
        open_frame(derive_key(bytes([1]) * 32, kid=5), sealed, metadata=b"facecodec/t/rooms/r/a/params")
    for cut in range(len(sealed) - 4):
        with pytest.raises(SFrameError):
            open_frame(key, sealed[:cut], metadata=b"facecodec/t/rooms/r/a/params")


def test_the_opener_refuses_replays_and_unknown_keys_and_tolerates_reordering() -> None:
    key = derive_key(bytes(32), kid=300)
    sealer = Sealer(key)
    frames = [sealer.seal(bytes([i])) for i in range(100)]
    opener = Opener({300: key})
    assert opener.open(frames[1]) == (300, b"\x01")
    assert opener.open(frames[0]) == (300, b"\x00")  # late, inside the window
    with pytest.raises(SFrameError, match="replayed"):
        opener.open(frames[1])
    assert opener.open(frames[99]) == (300, bytes([99]))
    with pytest.raises(SFrameError, match="replayed or too old"):
        opener.open(frames[2])  # 97 behind: outside the 64-frame window
    assert opener.open(frames[50]) == (300, bytes([50]))  # 49 behind, never seen
    with pytest.raises(SFrameError, match="not a key of this room"):
        Opener({301: derive_key(bytes(32), kid=301)}).open(frames[3])


def _bundle(epoch: int, keys: dict[str, int], *, own: str | None = None) -> RoomKeyBundle:
    senders = tuple(
        SenderKey(
            speaker=s, kid=epoch * 256 + slot, base_key=bytes([epoch, slot]) * 16, model_version="ab" * 32
        )
        for s, slot in keys.items()
    )
    return RoomKeyBundle(
        tenant="acme",
        room="standup",
        epoch=epoch,
        suite=SUITES[3],
        senders=senders,
        own=next((x for x in senders if x.speaker == own), None),
    )


def test_the_keyring_binds_keys_to_speakers_and_follows_a_rotation() -> None:
    key_a, key_b = "facecodec/acme/rooms/standup/demo-a/params", "facecodec/acme/rooms/standup/demo-b/params"
    sealer_a = FrameSealer(_bundle(0, {"demo-a": 0, "demo-b": 1}, own="demo-a"))
    sealer_b = FrameSealer(_bundle(0, {"demo-a": 0, "demo-b": 1}, own="demo-b"))
    ring = RoomKeyring(_bundle(0, {"demo-a": 0, "demo-b": 1}))
    assert ring.open(sealer_a.seal(b"frame", key_expr=key_a), speaker="demo-a", key_expr=key_a) == b"frame"
    # demo-b's key on demo-a's stream: refused, though the frame itself is authentic.
    with pytest.raises(SFrameError, match="demo-b's key, not demo-a's"):
        ring.open(sealer_b.seal(b"forged", key_expr=key_a), speaker="demo-a", key_expr=key_a)
    # demo-b leaves: epoch 1, demo-a's new key. The old epoch still opens (frames in flight).
    in_flight = sealer_a.seal(b"old", key_expr=key_a)
    rotated = _bundle(1, {"demo-a": 0}, own="demo-a")
    assert sealer_a.use(rotated) and not sealer_a.use(rotated)
    new = sealer_a.seal(b"new", key_expr=key_a)
    assert ring.is_newer_kid(new) and not ring.is_newer_kid(in_flight)
    assert ring.update(rotated) and not ring.update(rotated)
    assert not ring.is_newer_kid(new)
    assert ring.open(new, speaker="demo-a", key_expr=key_a) == b"new"
    assert ring.open(in_flight, speaker="demo-a", key_expr=key_a) == b"old"
    assert ring.vouched_version("demo-a") == "ab" * 32 and ring.vouched_version("demo-b") is None
    # Two rotations later the first epoch's keys are gone.
    ring.update(_bundle(2, {"demo-a": 0}))
    with pytest.raises(SFrameError, match="not a key of this room"):
        ring.open(sealer_b.seal(b"x", key_expr=key_b), speaker="demo-b", key_expr=key_b)
    assert not ring.update(_bundle(1, {"demo-a": 0}))  # an older bundle is ignored


def test_bundles_round_trip_and_bad_ones_are_named() -> None:
    bundle = _bundle(3, {"demo-a": 0, "demo-b": 7}, own="demo-b")
    assert RoomKeyBundle.from_json(bundle.to_json()) == bundle
    good = bundle.to_json()
    cases = [
        ({**good, "suite": 9}, "unknown cipher suite"),
        ({**good, "epoch": -1}, "epoch"),
        ({**good, "senders": [{**good["senders"][0], "key": "zz" * 16}]}, "not hex"),
        ({**good, "senders": [{**good["senders"][0], "kid": True}]}, "kid"),
        ({**good, "senders": [good["senders"][0], good["senders"][0]]}, "share"),
        ({**good, "senders": [{**good["senders"][0], "speaker": "a/b"}]}, "speaker"),
        ({**good, "tenant": "*"}, "tenant"),
    ]
    for doc, problem in cases:
        with pytest.raises(ValueError, match=problem):
            RoomKeyBundle.from_json(doc)
    with pytest.raises(ValueError):
        RoomKeyBundle.from_json(b"[1, 2]")


def test_a_restarted_service_s_keys_replace_everything_though_kids_repeat() -> None:
    key_a = "facecodec/acme/rooms/standup/demo-a/params"

    def issued(session: str, key: bytes) -> RoomKeyBundle:
        sender = SenderKey(speaker="demo-a", kid=0, base_key=key, model_version=None)
        return RoomKeyBundle(
            tenant="acme",
            room="standup",
            epoch=0,
            suite=SUITES[3],
            senders=(sender,),
            own=sender,
            session=session,
        )

    first = issued("one", b"\x01" * 32)
    sealer, ring = FrameSealer(first), RoomKeyring(first)
    for _ in range(5):
        ring.open(sealer.seal(b"x", key_expr=key_a), speaker="demo-a", key_expr=key_a)
    # The new instance starts at epoch 0 again: the same KID, another key, counters from 0.
    restarted = issued("two", b"\x02" * 32)
    assert sealer.use(restarted) and not sealer.use(restarted)
    frame = sealer.seal(b"after", key_expr=key_a)
    with pytest.raises(SFrameError, match="authentication tag"):
        ring.open(frame, speaker="demo-a", key_expr=key_a)  # before the new keys arrive
    assert ring.update(restarted)
    assert ring.open(frame, speaker="demo-a", key_expr=key_a) == b"after"  # no stale replay window


def test_after_a_service_restart_senders_not_yet_renewed_still_play() -> None:
    """The restarted service lists demo-b before demo-a renews: demo-a's frames under the old
    instance's key (epoch 3) still open, and are not taken for a newer epoch's."""
    key_a = "facecodec/acme/rooms/standup/demo-a/params"
    old = RoomKeyBundle(**{**_fields(_bundle(3, {"demo-a": 0, "demo-b": 1})), "session": "one"})
    ring = RoomKeyring(old)
    sealer = FrameSealer(
        RoomKeyBundle(**{**_fields(_bundle(3, {"demo-a": 0}, own="demo-a")), "session": "one"})
    )
    assert ring.open(sealer.seal(b"before", key_expr=key_a), speaker="demo-a", key_expr=key_a) == b"before"
    restarted = RoomKeyBundle(**{**_fields(_bundle(0, {"demo-b": 0})), "session": "two"})
    assert ring.update(restarted) and ring.epoch == 0
    frame = sealer.seal(b"still", key_expr=key_a)
    assert not ring.is_newer_kid(frame)
    assert ring.open(frame, speaker="demo-a", key_expr=key_a) == b"still"
    assert ring.vouched_version("demo-a") is None  # not listed yet: no new joins under that name


def _fields(bundle: RoomKeyBundle) -> dict[str, object]:
    return {f: getattr(bundle, f) for f in bundle.__dataclass_fields__}


def test_the_keyring_authenticates_without_opening_or_moving_a_window() -> None:
    # What the decoder's subscriber asks before a frame may enter a speaker's ring (issue 26).
    ring = RoomKeyring(_bundle(1, {"demo-a": 0, "demo-b": 1}))
    key_a = "facecodec/acme/rooms/standup/demo-a/params"
    sealer = FrameSealer(_bundle(1, {"demo-a": 0}, own="demo-a"))
    frame = sealer.seal(b"frame", key_expr=key_a)
    assert ring.authenticates(frame, speaker="demo-a", key_expr=key_a)
    assert not ring.authenticates(frame, speaker="demo-b", key_expr=key_a)  # another's key
    assert not ring.authenticates(frame, speaker="demo-a", key_expr=key_a + "x")  # another key expr
    assert not ring.authenticates(frame[:-1] + bytes([frame[-1] ^ 1]), speaker="demo-a", key_expr=key_a)
    assert not ring.authenticates(b"\xa5 not a frame", speaker="demo-a", key_expr=key_a)
    newer = FrameSealer(_bundle(2, {"demo-a": 0}, own="demo-a")).seal(b"later", key_expr=key_a)
    assert ring.authenticates(newer, speaker="demo-a", key_expr=key_a)  # kept for its keys
    # Authenticating twice moves nothing: the frame still opens once, then is a replay.
    assert ring.authenticates(frame, speaker="demo-a", key_expr=key_a)
    assert ring.open(frame, speaker="demo-a", key_expr=key_a) == b"frame"
    with pytest.raises(SFrameError, match="replay"):
        ring.open(frame, speaker="demo-a", key_expr=key_a)
