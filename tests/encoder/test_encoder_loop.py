"""The encoder's loop on the in-memory bus (issue 15, item 5): a capture folder tracked frame by
frame, published sealed with the room's key; its info and key-frame queryables answered."""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from encoder.process import EncoderOptions, run_encoder
from encoder.score import read_record
from encoder.sources import OfflineSource
from proto.keys import RoomKeys
from proto.sframe import SUITES, RoomKeyBundle, RoomKeyring, SenderKey
from proto.signing import SenderVerifier, public_key_bytes
from proto.speaker import model_fap_predictor, quantisation_steps
from proto.stream import StreamDecoder
from transport.artifact_files import load_artifact
from transport.session import MemoryBus


def test_the_encoder_loop_publishes_sealed_frames_and_answers_its_queries(
    tmp_path, small_product_corpus, built_model_file
) -> None:
    model = load_artifact(built_model_file)
    seq = small_product_corpus.sequence("conversation")
    frames = tmp_path / "frames"
    frames.mkdir()
    for path in seq.frame_paths:
        shutil.copyfile(path, frames / Path(path).name)
    n = len(seq.frame_paths)
    keys = RoomKeys("acme", "standup")
    signing = Ed25519PrivateKey.generate()
    alice = SenderKey(
        speaker="demo-a",
        kid=1,
        base_key=b"\x11" * 32,
        model_version=model.version_id,
        signing_key=public_key_bytes(signing),
        issued_at=time.time(),
    )
    bundle = RoomKeyBundle(
        tenant="acme", room="standup", epoch=0, suite=SUITES[3], senders=(alice,), own=alice
    )
    bus = MemoryBus()
    viewer = bus.session()
    published: list[bytes] = []
    viewer.subscribe(keys.params("demo-a"), lambda s: published.append(s.payload))
    signatures: list[bytes] = []
    viewer.subscribe(keys.signature("demo-a"), lambda s: signatures.append(s.payload))
    answers: dict[str, list] = {"info": []}
    ready = threading.Event()

    def on_ready() -> None:  # before the first frame: ask what a decoder asks at a join
        answers["info"] = viewer.query_all(keys.info("demo-a"), timeout_s=1.0)
        ready.set()

    source = OfflineSource(str(frames), fps=25.0)
    source.open()
    reports: list[dict] = []
    stats = run_encoder(
        bus.session(),
        model=model,
        source=source,
        options=EncoderOptions(tenant="acme", room="standup", speaker="demo-a"),
        stop=threading.Event(),
        report=reports.append,
        ready=on_ready,
        room_keys=lambda: bundle,
        signing_key=signing,
    )
    assert ready.is_set() and stats.total_frames == n and len(published) == n
    (info,) = answers["info"]
    assert json.loads(info.text())["model_version"] == model.version_id
    # Only the room's key opens the frames; opened, they decode into a stream from a key frame.
    ring = RoomKeyring(bundle)
    decoder = StreamDecoder(steps=quantisation_steps(model), fap_predictor=model_fap_predictor(model))
    decoded = [
        decoder.decode(ring.open(data, speaker="demo-a", key_expr=keys.params("demo-a")))
        for data in published
    ]
    assert all(f is not None for f in decoded) and decoded[0].key
    assert [f.sequence for f in decoded] == list(range(decoded[0].sequence, decoded[0].sequence + n))
    assert all(f.model_id == bytes.fromhex(model.version_id)[:8] for f in decoded)
    # Every frame is signed by the key bound to demo-a (the last ones when the loop ends).
    verifier = SenderVerifier(key_expr=keys.params("demo-a"))
    verifier.set_kids({1: (public_key_bytes(signing), alice.issued_at)})
    now = time.monotonic()
    judged = [verifier.admit(data, now=now, wall=time.time()) for data in published]
    verified = [j for m in signatures for j in verifier.take_signature(m, now=now, wall=time.time()).verified]
    assert verified == judged and signatures


def test_a_test_steps_the_encoder_frame_by_frame(tmp_path, small_product_corpus, built_model_file) -> None:
    """:class:`EncoderLoop` publishes exactly one message per :meth:`~EncoderLoop.step`, records
    it, counts a gap in the capture indices as skipped, and undeclares everything when left."""
    from encoder.corpus import load_image
    from encoder.process import EncoderLoop
    from encoder.sources import CapturedFrame

    model = load_artifact(built_model_file)
    seq = small_product_corpus.sequence("conversation")
    keys = RoomKeys("acme", "standup")
    bus = MemoryBus()
    viewer = bus.session()
    published: list[bytes] = []
    viewer.subscribe(keys.params("demo-a"), lambda s: published.append(s.payload))
    options = EncoderOptions(tenant="acme", room="standup", speaker="demo-a", record=tmp_path / "rec.jsonl")
    decoder = StreamDecoder(steps=quantisation_steps(model), fap_predictor=model_fap_predictor(model))
    with EncoderLoop(bus.session(), model=model, options=options) as loop:
        assert len(viewer.query_all(keys.info("demo-a"), timeout_s=1.0)) == 1
        for n, index in enumerate((0, 1, 3)):  # frame 2 was never captured
            frame = CapturedFrame(
                image=load_image(seq.frame_paths[index]), capture_us=40_000 * index, index=index
            )
            data = loop.step(frame)
            assert published[-1] == data and len(published) == n + 1
            decoded = decoder.decode(data)
            assert decoded is not None and decoded.timestamp_us == 40_000 * index
        assert loop.stats.total_frames == 3 and loop.stats.skipped == 1
    lines = [json.loads(line) for line in (tmp_path / "rec.jsonl").read_text().splitlines()]
    assert [line["source_index"] for line in lines] == [0, 1, 3]
    # Today's fields, plus the format; read back through the one reader.
    assert set(lines[0]) == {
        "format", "sequence", "capture_us", "published_us", "source_index", "ms", "bytes",
        "confidence", "lost", "reinitialised", "alpha", "pose",
    }  # fmt: skip
    records = read_record(tmp_path / "rec.jsonl")
    assert [r.capture_us for r in records] == [0, 40_000, 120_000] and records[0].end == "encoder"
    assert viewer.query_all(keys.info("demo-a"), timeout_s=0.2) == []  # undeclared when left
