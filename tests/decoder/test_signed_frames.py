"""A room member holding every room key cannot make a decoder show a frame another member did
not send for more than 1 s (issue 26, Done when): the decoder's :class:`Meeting` on the in-memory
bus, a genuine sender that signs (``proto/signing.py``) and a forger sealing with its room key."""

from __future__ import annotations

import dataclasses
import json
import logging
import time

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from decoder.meeting import SHOW_UNVERIFIED_S, Meeting
from proto.keys import RoomKeys
from proto.parameters import FaceParameters
from proto.sframe import SUITES, FrameSealer, RoomKeyBundle, RoomKeyring, Sealer, SenderKey, derive_key
from proto.signing import FrameSigner, public_key_bytes
from proto.speaker import quantisation_steps
from proto.stream import StreamEncoder
from tests.helpers.factories import random_speaker_model
from transport.models import ModelCache
from transport.session import MemoryBus

GENUINE_Z, FORGED_Z = 30.0, 45.0


def test_forged_frames_are_withdrawn_within_a_second_and_the_genuine_speaker_plays_on(
    tmp_path, caplog, monkeypatch
) -> None:
    # Shown only from verified frames for 1 s after each forgery (10 s in the product), so that
    # the run goes into that twice and out of it twice, once across a rotation.
    monkeypatch.setattr("proto.signing.STRICT_FOR_S", 1.0)
    bus, keys = MemoryBus(), RoomKeys("acme", "standup")
    model = random_speaker_model(31)
    cache = ModelCache(tmp_path / "cache")
    cache.put(model, tenant="acme", speaker="alice")
    signing = Ed25519PrivateKey.generate()
    alice_key = SenderKey(
        speaker="alice",
        kid=0,
        base_key=b"\x21" * 32,
        model_version=model.version_id,
        signing_key=public_key_bytes(signing),
        issued_at=time.time(),
    )
    bundle = RoomKeyBundle(
        tenant="acme", room="standup", epoch=0, suite=SUITES[3], senders=(alice_key,), own=alice_key
    )
    alice = bus.session()
    params = keys.params("alice")
    signer = FrameSigner(signing, key_expr=params)
    asked = []
    alice.queryable(
        keys.keyframe("alice"), lambda q: (asked.append(1), q.reply(keys.keyframe("alice"), "ok"))
    )
    info = json.dumps({"tenant": "acme", "model_version": model.version_id})
    alice.queryable(keys.info("alice"), lambda q: q.reply(keys.info("alice"), info))

    def hashes(query) -> None:
        listed = signer.hash_list(*keys.parse_hashes(query.key))
        if listed is not None:
            query.reply(query.key, listed)

    alice.queryable(keys.hashes("alice"), hashes)
    alice.queryable(keys.sign("alice"), lambda q: (signer.ask(), q.reply(keys.sign("alice"), "ok")))
    token = alice.token(keys.presence("alice"))
    publisher, signatures = alice.publisher(params), alice.publisher(keys.signature("alice"))
    sealer = FrameSealer(bundle)
    steps = quantisation_steps(model)
    genuine = StreamEncoder(model_id=bytes.fromhex(model.version_id)[:8], steps=steps, fps=25)
    # The forger: a member with alice's room key (every member holds it) and her model id.
    forger_stream = StreamEncoder(model_id=bytes.fromhex(model.version_id)[:8], steps=steps, fps=25)
    forger = Sealer(derive_key(b"\x21" * 32, kid=0))
    jump = Sealer(derive_key(b"\x21" * 32, kid=0), first_counter=1 << 40)

    def face(z: float) -> FaceParameters:
        return FaceParameters(alpha=np.zeros(model.n_params), translation=[0.0, 0.0, z], rotation=[0, 0, 0])

    meeting = Meeting(bus.session(), keys, cache=cache, keyring=RoomKeyring(bundle))
    meeting.start()
    shown: list[tuple[float, float]] = []  # (when, z) of every frame the decoder hands out
    caplog.set_level(logging.WARNING, logger="facecodec.decoder.meeting")
    try:
        deadline = time.monotonic() + 10
        while "alice" not in meeting.speakers and time.monotonic() < deadline:
            meeting.pump()
            time.sleep(0.01)
        spk = meeting.speakers["alice"]
        started = time.monotonic()
        for i in range(150):  # 6 s at 25 fps
            if i % 25 == 0 or asked:
                asked.clear()
                genuine.request_key_frame()
            frame = sealer.seal(
                genuine.encode(face(GENUINE_Z), timestamp_us=time.time_ns() // 1000), key_expr=params
            )
            for message in signer.add(frame, now=time.monotonic()):
                signatures.put(message)
            publisher.put(frame)
            if signer.due(time.monotonic()):
                signatures.put(signer.sign(time.monotonic()))
            if i == 110:
                # A rotation while alice is shown only from verified frames: her counters start
                # again under a new KID, and she plays on.
                rotated = dataclasses.replace(
                    alice_key, kid=256, base_key=b"\x22" * 32, issued_at=time.time()
                )
                bundle = dataclasses.replace(bundle, epoch=1, senders=(rotated,), own=rotated)
                meeting.offer_keys(bundle)
                sealer.use(bundle)
            if i in (20, 60, 100):
                publisher.put(jump.seal(b"\x00" * 16, metadata=params.encode()))  # counter 2^40
            if 30 <= i < 40 or 80 <= i < 90:
                # Forged key frames under alice's next counter, ahead of her own.
                forger_stream.request_key_frame()
                forger.counter = sealer._sealer.counter  # type: ignore[union-attr]
                publisher.put(
                    forger.seal(
                        forger_stream.encode(face(FORGED_Z), timestamp_us=time.time_ns() // 1000),
                        metadata=params.encode(),
                    )
                )
            for f, _ in meeting.pump().get("alice", []):
                shown.append((time.monotonic(), float(f.parameters.translation[2])))
            time.sleep(max(0.0, started + (i + 1) * 0.04 - time.monotonic()))
        signatures.put(signer.sign(time.monotonic()))  # as the encoder does when it stops
        for _ in range(100):  # the last period's signature and the playout's tail
            for f, _ in meeting.pump().get("alice", []):
                shown.append((time.monotonic(), float(f.parameters.translation[2])))
            time.sleep(0.02)
    finally:
        meeting.close()
        token.undeclare()
    # Each forged frame handed out stays on screen until the next frame: at most 1 s.
    for (when, z), (after, _) in zip(shown, shown[1:], strict=False):
        if abs(z - FORGED_Z) < 1:
            assert after - when <= SHOW_UNVERIFIED_S, f"a forged frame shown for {after - when:.2f} s"
    forged_shown = [when for when, z in shown if abs(z - FORGED_Z) < 1]
    # At most the first forged frame of each burst (before the second frame under its counter
    # shows the forgery): then the speaker is shown only from verified frames.
    assert 1 <= len(forged_shown) <= 2, [round(w - started, 2) for w in forged_shown]
    assert spk.withdrawn_forged >= 1
    named = [r.getMessage() for r in caplog.records if "not signed by alice's sender" in r.getMessage()]
    assert named and "signed in as encoder-acme.alice or encoder-acme" in named[0]
    # The genuine speaker plays on: 24 fps or more over the run (live, then from verified
    # frames 0.2 s late, then live again without losing any), never 0.5 s without a frame.
    genuine_shown = [when for when, z in shown if abs(z - GENUINE_Z) < 1]
    assert len(genuine_shown) >= 24 * 6.0, f"{len(genuine_shown)} of 150 genuine frames shown in 6 s"
    gaps = np.diff(genuine_shown)
    assert gaps.max() <= 0.5, f"longest stall {gaps.max():.2f} s"
    assert spk.verifier is not None and spk.verifier.refused >= 3  # the three counter jumps
