"""The released envelope vectors (``tests/vectors/sframe/vectors.json``, proto/SPEC.md section 7)
replayed through the reference receiver: bundles parsed from their JSON, the derived keys, every
stream's plaintexts and refusals, and the signed profile's verdicts."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from proto.sframe import RoomKeyBundle, RoomKeyring, SFrameError, derive_key
from proto.signing import (
    FrameSignature,
    SenderVerifier,
    chain_digest,
    frame_hash,
    parse_hash_list,
    signed_message,
)
from proto.wire import decode_frame

VECTORS = json.loads((Path(__file__).parents[1] / "vectors" / "sframe" / "vectors.json").read_text())
BUNDLES = [RoomKeyBundle.from_json(b) for b in VECTORS["bundles"]]


def test_bundles_round_trip_and_derive_the_released_keys() -> None:
    assert [b.to_json() for b in BUNDLES] == VECTORS["bundles"]
    derived = {d["kid"]: d for d in VECTORS["derived_keys"]}
    for bundle in BUNDLES:
        for sender in bundle.senders:
            key = derive_key(sender.base_key, kid=sender.kid, suite=bundle.suite)
            expected = derived[sender.kid]
            assert (key.enc_key.hex(), key.auth_key.hex(), key.salt.hex()) == (
                expected["enc_key"],
                expected["auth_key"],
                expected["salt"],
            )


@pytest.mark.parametrize("case", VECTORS["streams"], ids=lambda c: c["name"])
def test_released_sealed_streams_open_or_are_refused_exactly(case: dict[str, Any]) -> None:
    keyring = RoomKeyring(BUNDLES[case["bundle"]])
    for step in case["steps"]:
        if "bundle" in step:
            keyring.update(BUNDLES[step["bundle"]])
            continue
        data = bytes.fromhex(step["data"])
        if "error" in step:
            with pytest.raises(SFrameError) as info:
                keyring.open(data, speaker=step["speaker"], key_expr=step["key_expr"])
            assert f"SFrameError: {info.value}" == step["error"]
        else:
            plaintext = keyring.open(data, speaker=step["speaker"], key_expr=step["key_expr"])
            assert plaintext.hex() == step["plaintext"]


def test_every_released_plaintext_is_a_released_wire_frame() -> None:
    root = Path(__file__).parents[1] / "vectors"
    released = {
        h
        for name in ("v1/vectors.json", "v2/vectors.json")
        for case in json.loads((root / name).read_text())["frames"]
        for h in case["frames"]
    }
    opened = [
        step["plaintext"] for case in VECTORS["streams"] for step in case["steps"] if "plaintext" in step
    ]
    assert len(opened) > 15 and set(opened) <= released
    first = next(h for h in opened if h.startswith("f1a0"))
    assert decode_frame(bytes.fromhex(first), None)[0].sequence == 1000  # SPEC 4.1 inside


@pytest.mark.parametrize("case", VECTORS["signatures"][0]["cases"], ids=lambda c: c["name"])
def test_released_signatures_give_their_verdicts(case: dict[str, Any]) -> None:
    profile = VECTORS["signatures"][0]
    sender = BUNDLES[0].sender(profile["speaker"])
    assert sender is not None and sender.signing_key is not None
    assert sender.signing_key.hex() == profile["public_key"] and sender.kid == profile["kid"]
    verifier = SenderVerifier(key_expr=profile["key_expr"])
    verifier.set_kids({sender.kid: (sender.signing_key, sender.issued_at)})
    now, wall = 100.0, sender.issued_at + 10
    judged = [verifier.admit(bytes.fromhex(f), now=now, wall=wall) for f in case["frames"]]
    asked = [
        verifier.take_signature(bytes.fromhex(s), now=now, wall=wall).ask_hashes for s in case["signatures"]
    ]
    assert [None if a is None else list(a) for a in asked] == case["asks_for_hashes"]
    for hash_list in case["hash_lists"]:
        verifier.take_hashes(bytes.fromhex(hash_list), now=now)
    assert [j.state for j in judged] == case["states"]
    assert verifier.bad_signatures == case["bad_signatures"]


def test_the_signed_bytes_are_those_the_spec_gives() -> None:
    profile = VECTORS["signatures"][0]
    verified = profile["cases"][0]
    hashes = [frame_hash(bytes.fromhex(f)) for f in verified["frames"]]
    assert [h.hex() for h in hashes] == profile["frame_hashes"]
    assert chain_digest(hashes).hex() == profile["chain_digest"]
    signature = FrameSignature.from_bytes(bytes.fromhex(verified["signatures"][0]))
    message = signed_message(
        key_expr=profile["key_expr"],
        kid=signature.kid,
        first=signature.first,
        last=signature.last,
        count=signature.count,
        digest=chain_digest(hashes),
    )
    assert message.hex() == profile["signed_message"]
    kid, last, listed = parse_hash_list(bytes.fromhex(profile["cases"][1]["hash_lists"][0]))
    assert (kid, last, listed) == (signature.kid, signature.last, hashes)
