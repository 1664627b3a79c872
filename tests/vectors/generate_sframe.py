"""Writes ``tests/vectors/sframe/vectors.json`` (run once, at its release; never regenerated).

The end-to-end envelope of proto/SPEC.md section 7: a room's key bundles as the service hands
them out, the keys each sender's base key derives, streams of sealed frames with what a receiver
does with each (the plaintext, or the exact refusal), and the signed profile: signature messages,
the bytes they sign, and the verdicts a receiver reaches. Every secret here is a test secret.
Ed25519 signatures are deterministic (RFC 8032), so the file is the same on every run.

    .venv/bin/python tests/vectors/generate_sframe.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey  # noqa: E402

from proto.sframe import (  # noqa: E402
    DEFAULT_SUITE,
    RoomKeyBundle,
    RoomKeyring,
    SenderKey,
    SFrameError,
    derive_key,
    seal,
)
from proto.signing import (  # noqa: E402
    FrameSignature,
    SenderVerifier,
    chain_digest,
    encode_hash_list,
    frame_hash,
    public_key_bytes,
    signed_message,
)

OUT = Path(__file__).parent / "sframe" / "vectors.json"
V1 = Path(__file__).parent / "v1" / "vectors.json"
V2 = Path(__file__).parent / "v2" / "vectors.json"
PREFIX = "facecodec/acme/standup"
SIGNING_SEED = bytes(range(32))  # demo-a's Ed25519 private key (a test secret)
ISSUED_AT = 1_765_000_000.0


def bundle(epoch: int, *, keys: dict[str, str]) -> RoomKeyBundle:
    signer = Ed25519PrivateKey.from_private_bytes(SIGNING_SEED)
    return RoomKeyBundle(
        tenant="acme",
        room="standup",
        epoch=epoch,
        suite=DEFAULT_SUITE,
        senders=(
            SenderKey(
                speaker="demo-a",
                kid=epoch * 256 + 0,
                base_key=bytes.fromhex(keys["demo-a"]),
                model_version="a" * 64,
                signing_key=public_key_bytes(signer),
                issued_at=ISSUED_AT,
            ),
            SenderKey(
                speaker="demo-b",
                kid=epoch * 256 + 1,
                base_key=bytes.fromhex(keys["demo-b"]),
                model_version="b" * 64,
                issued_at=ISSUED_AT,
            ),
        ),
        session="vectors",
    )


BUNDLES = [
    bundle(
        3, keys={"demo-a": "00112233445566778899aabbccddeeff", "demo-b": "0f1e2d3c4b5a69788796a5b4c3d2e1f0"}
    ),
    bundle(
        4, keys={"demo-a": "ffeeddccbbaa99887766554433221100", "demo-b": "f0e1d2c3b4a5968778695a4b3c2d1e0f"}
    ),
]


def wire_frames() -> list[bytes]:
    """Plaintexts: released wire frames (v1 4.1 and 4.2, v2 6.5), so the inside decodes too."""
    v1 = json.loads(V1.read_text())["frames"]
    v2 = json.loads(V2.read_text())["frames"]
    assert v1[1]["name"] == "spec-4.2-predicted" and v2[0]["name"] == "spec-6.5"
    return [bytes.fromhex(h) for h in v1[1]["frames"] + v2[0]["frames"]]


def sealed(
    epoch_index: int, speaker: str, ctr: int, plaintext: bytes, stream: str = "params"
) -> dict[str, Any]:
    sender = BUNDLES[epoch_index].sender(speaker)
    assert sender is not None
    key = derive_key(sender.base_key, kid=sender.kid, suite=DEFAULT_SUITE)
    key_expr = f"{PREFIX}/{speaker}/{stream}"
    data = seal(key, ctr, plaintext, metadata=key_expr.encode())
    return {"speaker": speaker, "key_expr": key_expr, "data": data.hex()}


def altered(item: dict[str, Any], **changes: Any) -> dict[str, Any]:
    return {**item, **changes}


def streams() -> list[dict[str, Any]]:
    frames = wire_frames()
    b = [sealed(0, "demo-b", ctr, frames[ctr % len(frames)]) for ctr in range(80)]
    a = [sealed(0, "demo-a", ctr, frames[ctr % len(frames)]) for ctr in range(4)]
    flipped_tag = bytearray.fromhex(b[1]["data"])
    flipped_tag[-1] ^= 0x01
    flipped_body = bytearray.fromhex(b[2]["data"])
    flipped_body[4] ^= 0x80
    cases: list[tuple[str, str, list[dict[str, Any]]]] = [
        (
            "in-order-and-reordered",
            "demo-b, counters 0, 1, 2, then 5, 3, 4: reordered within the window is accepted",
            [b[0], b[1], b[2], b[5], b[3], b[4]],
        ),
        (
            "replay-window",
            "demo-b: a counter twice; 70 moves the window; 6 is then 64 behind (refused), 7 is 63",
            [b[0], b[3], b[3], b[70], b[6], b[7], b[7]],
        ),
        (
            "altered",
            "demo-b: the last tag bit flipped, a ciphertext bit flipped, then the genuine frame",
            [altered(b[1], data=flipped_tag.hex()), altered(b[2], data=flipped_body.hex()), b[2]],
        ),
        (
            "bound-to-key-expression",
            "demo-b's params frame published on its fap key, then on demo-a's key",
            [
                altered(b[0], key_expr=f"{PREFIX}/demo-b/fap"),
                altered(b[0], speaker="demo-a", key_expr=f"{PREFIX}/demo-a/params"),
            ],
        ),
        (
            "malformed",
            "empty; a header announcing a 2-byte KID cut short; a header and 3 bytes (tag is 4)",
            [
                altered(b[0], data=""),
                altered(b[0], data="90"),
                altered(b[0], data=b[0]["data"][:6] + "000000"),
            ],
        ),
        (
            "unknown-kid",
            "a frame under epoch 5 (KID 1281) with the epoch 3 bundle held",
            [altered(b[0], data="9005010000000000")],
        ),
        (
            "rotation",
            "epoch 3, then the epoch 4 bundle: epoch 3 frames still open (in flight), epoch 4 ones too",
            [
                b[0],
                {"bundle": 1},
                b[1],
                sealed(1, "demo-b", 0, frames[0]),
                sealed(1, "demo-b", 1, frames[1]),
            ],
        ),
        (
            "signing-sender-not-windowed",
            "demo-a signs its frames: the tag opens it twice (its replay floor moves with signatures)",
            [a[0], a[1], a[1]],
        ),
    ]
    out = []
    for name, note, items in cases:
        keyring = RoomKeyring(BUNDLES[0])
        steps: list[dict[str, Any]] = []
        for item in items:
            if "bundle" in item:
                keyring.update(BUNDLES[item["bundle"]])
                steps.append(item)
                continue
            step = dict(item)
            try:
                step["plaintext"] = keyring.open(
                    bytes.fromhex(item["data"]), speaker=item["speaker"], key_expr=item["key_expr"]
                ).hex()
            except SFrameError as exc:
                step["error"] = f"SFrameError: {exc}"
            steps.append(step)
        out.append({"name": name, "note": note, "bundle": 0, "steps": steps})
    return out


def signature_cases() -> list[dict[str, Any]]:
    """demo-a's frames 0-4 under epoch 3 and the signature of them, as the receiver judges it."""
    signer = Ed25519PrivateKey.from_private_bytes(SIGNING_SEED)
    sender = BUNDLES[0].sender("demo-a")
    assert sender is not None and sender.signing_key is not None
    key = derive_key(sender.base_key, kid=sender.kid, suite=DEFAULT_SUITE)
    key_expr = f"{PREFIX}/demo-a/params"
    frames = wire_frames()
    genuine = [seal(key, ctr, frames[ctr], metadata=key_expr.encode()) for ctr in range(5)]
    # A member of the room holding the room key seals another frame under counter 2.
    forged = seal(key, 2, frames[0], metadata=key_expr.encode())
    hashes = [frame_hash(f) for f in genuine]
    message = signed_message(
        key_expr=key_expr, kid=sender.kid, first=0, last=4, count=5, digest=chain_digest(hashes)
    )
    signature = FrameSignature(
        kid=sender.kid, last=4, span=4, count=5, signature=signer.sign(message)
    ).to_bytes()
    garbled = bytearray(signature)
    garbled[-1] ^= 0x01
    hash_list = encode_hash_list(kid=sender.kid, last=4, hashes=hashes)
    cases = [
        ("verified", "the five frames, then their signature", genuine, [signature], []),
        (
            "forged-frame",
            "counter 2 replaced by a member's forgery: the signature does not cover what is held, "
            "the sender's hash list then tells the frames apart",
            [*genuine[:2], forged, *genuine[3:]],
            [signature],
            [hash_list],
        ),
        (
            "lost-frame",
            "counter 3 never arrived: the hash list settles the others",
            [*genuine[:3], genuine[4]],
            [signature],
            [hash_list],
        ),
        (
            "garbled-signature",
            "the signature's last bit flipped: nothing is verified",
            genuine,
            [bytes(garbled)],
            [],
        ),
    ]
    out = []
    for name, note, held, signatures, hash_lists in cases:
        verifier = SenderVerifier(key_expr=key_expr)
        verifier.set_kids({sender.kid: (sender.signing_key, ISSUED_AT)})
        now, wall = 100.0, ISSUED_AT + 10
        judged = [verifier.admit(f, now=now, wall=wall) for f in held]
        asked = []
        for s in signatures:
            verdict = verifier.take_signature(s, now=now, wall=wall)
            asked.append(verdict.ask_hashes)
        for h in hash_lists:
            verifier.take_hashes(h, now=now)
        out.append(
            {
                "name": name,
                "note": note,
                "frames": [f.hex() for f in held],
                "signatures": [s.hex() for s in signatures],
                "asks_for_hashes": [None if a is None else list(a) for a in asked],
                "hash_lists": [h.hex() for h in hash_lists],
                "states": [j.state for j in judged],
                "bad_signatures": verifier.bad_signatures,
            }
        )
    return [
        {
            "speaker": "demo-a",
            "key_expr": key_expr,
            "kid": sender.kid,
            "public_key": sender.signing_key.hex(),
            "signed_message": message.hex(),
            "chain_digest": chain_digest(hashes).hex(),
            "frame_hashes": [h.hex() for h in hashes],
            "cases": out,
        }
    ]


def derived() -> list[dict[str, Any]]:
    out = []
    for b in BUNDLES:
        for s in b.senders:
            k = derive_key(s.base_key, kid=s.kid, suite=b.suite)
            out.append(
                {
                    "kid": s.kid,
                    "base_key": s.base_key.hex(),
                    "enc_key": k.enc_key.hex(),
                    "auth_key": k.auth_key.hex(),
                    "salt": k.salt.hex(),
                }
            )
    return out


def main() -> None:
    if OUT.exists():
        raise SystemExit(f"{OUT} is released: never regenerated")
    OUT.parent.mkdir(exist_ok=True)
    document = {
        "version": 1,
        "suite": DEFAULT_SUITE.id,
        "bundles": [b.to_json() for b in BUNDLES],
        "derived_keys": derived(),
        "streams": streams(),
        "signatures": signature_cases(),
    }
    OUT.write_text(json.dumps(document, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
