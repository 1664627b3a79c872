"""The decoder's room loop on the in-memory bus (issue 15, item 5): no network, no subprocess.
A speaker played by the test joins, streams, is forged against, and leaves."""

from __future__ import annotations

import dataclasses
import json
import threading
import time

import numpy as np
import pytest

from decoder.recording import read_records
from decoder.room import RoomLoop, RoomOptions, run_room
from proto.keys import RoomKeys
from proto.parameters import FaceParameters
from proto.speaker import quantisation_steps
from proto.stream import StreamEncoder
from tests.helpers.factories import random_speaker_model
from transport.models import ModelCache
from transport.session import MemoryBus


@pytest.mark.slow
def test_the_room_loop_joins_renders_records_and_refuses_garbage(tmp_path) -> None:
    bus = MemoryBus()
    keys = RoomKeys("acme", "standup")
    model = random_speaker_model(21)
    ModelCache(tmp_path / "cache").put(model, tenant="acme", speaker="alice")
    speaker = bus.session()
    key_frame = threading.Event()
    speaker.queryable(
        keys.keyframe("alice"), lambda q: (key_frame.set(), q.reply(keys.keyframe("alice"), "ok"))
    )
    speaker.queryable(
        keys.info("alice"),
        lambda q: q.reply(
            keys.info("alice"), json.dumps({"tenant": "acme", "model_version": model.version_id})
        ),
    )
    options = RoomOptions(
        tenant="acme",
        room="standup",
        cache_dir=tmp_path / "cache",
        record_dir=tmp_path / "rec",
        record_video=False,
        summary=tmp_path / "summary.json",
        duration=6.0,
    )
    stop = threading.Event()
    result: dict = {}
    loop = threading.Thread(target=lambda: result.update(run_room(bus.session(), options, stop=stop)))
    loop.start()
    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
    )
    spread = np.asarray(model.alpha_training).std(axis=0)
    sent = {}
    try:
        token = speaker.token(keys.presence("alice"))
        publisher = speaker.publisher(keys.params("alice"))
        deadline = time.monotonic() + 5
        while not key_frame.is_set() and time.monotonic() < deadline:  # asked at the join
            time.sleep(0.01)
        for i in range(50):
            if key_frame.is_set():
                key_frame.clear()
                stream.request_key_frame()
            p = FaceParameters(
                alpha=spread * np.sin(0.2 * i), translation=[0.0, 0.0, 30.0], rotation=[0.0, 0.01 * i, 0.0]
            )
            sent[stream.next_sequence] = p
            publisher.put(stream.encode(p, timestamp_us=time.time_ns() // 1000))
            if i == 25:
                publisher.put(b"\xa5 not a frame")
            time.sleep(0.04)
        time.sleep(0.3)
        token.undeclare()  # alice leaves
        time.sleep(0.3)
    finally:
        stop.set()
        loop.join(timeout=30)
    assert not loop.is_alive()
    alice = result["speakers"]["alice"]
    assert alice["frames_rejected"] == 1  # the garbage, counted
    assert alice["frames_decoded"] >= 45 and alice["frames_rendered"] >= 40  # the delegate is built off-loop
    assert json.loads((tmp_path / "summary.json").read_text())["speakers"]["alice"] == alice
    steps = np.asarray(quantisation_steps(model))
    records = read_records(tmp_path / "rec" / "alice.jsonl")
    assert alice["frames_rendered"] <= len(records) <= alice["frames_decoded"]  # logged once drawn
    for r in records:  # every decoded frame is what was sent, to half a step
        assert r.end == "decoder"
        assert np.all(np.abs(r.parameters.vector - sent[r.sequence].vector) <= steps / 2 + 1e-6)


def speaker_in_a_room(tmp_path, *, seed: int, name: str = "bob"):
    """An in-memory bus with speaker ``name``'s session answering its info and key-frame
    queries, its model in the cache, and the room loop's options: (bus, keys, model, session,
    options)."""
    bus = MemoryBus()
    keys = RoomKeys("acme", "standup")
    model = random_speaker_model(seed)
    ModelCache(tmp_path / "cache").put(model, tenant="acme", speaker=name)
    speaker = bus.session()
    speaker.queryable(keys.keyframe(name), lambda q: q.reply(keys.keyframe(name), "ok"))
    speaker.queryable(
        keys.info(name),
        lambda q: q.reply(keys.info(name), json.dumps({"tenant": "acme", "model_version": model.version_id})),
    )
    options = RoomOptions(
        tenant="acme", room="standup", cache_dir=tmp_path / "cache", summary=tmp_path / "summary.json"
    )
    return bus, keys, model, speaker, options


def test_a_test_steps_the_room_loop_frame_by_frame(tmp_path) -> None:
    """:class:`RoomLoop` runs one iteration per :meth:`~RoomLoop.step`: a frame published before a
    step is decoded by it, and drawn once the speaker's delegate is built; leaving the loop writes
    the summary."""
    bus, keys, model, speaker, options = speaker_in_a_room(tmp_path, seed=22)
    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
    )
    with RoomLoop(bus.session(), options) as loop:
        assert not loop.step()  # nobody there: nothing arrived
        token = speaker.token(keys.presence("bob"))
        publisher = speaker.publisher(keys.params("bob"))
        deadline = time.monotonic() + 10
        while "bob" not in loop.outputs and time.monotonic() < deadline:
            loop.step()
            time.sleep(0.01)
        assert "bob" in loop.outputs
        while loop.outputs["bob"].renderer is None and time.monotonic() < deadline:
            loop.step()  # the delegate is built off the loop
            time.sleep(0.01)
        assert loop.outputs["bob"].renderer is not None
        rendered = loop.outputs["bob"].rendered
        for i in range(3):
            p = FaceParameters(
                alpha=np.zeros(model.n_params), translation=[0.0, 0.0, 30.0], rotation=[0, 0.01 * i, 0]
            )
            publisher.put(stream.encode(p, timestamp_us=time.time_ns() // 1000))
            assert loop.step()  # this step decoded and drew it
            assert loop.outputs["bob"].rendered == rendered + i + 1
        token.undeclare()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == loop.summary and summary["speakers"]["bob"]["frames_rendered"] == rendered + 3


@pytest.mark.slow
def test_3000_presence_tokens_neither_stall_the_loop_nor_keep_a_speaker_out(tmp_path) -> None:
    # The outside test's flood: with a tenant's encoder credentials, 3,000 presence tokens made
    # one render-loop iteration take 13.0 s (21 s without a frame).
    bus, keys, model, speaker, options = speaker_in_a_room(tmp_path, seed=23)
    attacker = bus.session()
    with RoomLoop(bus.session(), options) as loop:
        loop.step()
        flood = [attacker.token(keys.presence(f"ghost-{k}")) for k in range(3000)]
        token = speaker.token(keys.presence("bob"))
        slowest, deadline = 0.0, time.monotonic() + 20
        while (
            "bob" not in loop.outputs or loop.outputs["bob"].renderer is None
        ) and time.monotonic() < deadline:
            t = time.perf_counter()
            loop.step()
            slowest = max(slowest, time.perf_counter() - t)
            time.sleep(0.005)
        assert "bob" in loop.outputs and loop.outputs["bob"].renderer is not None
        assert slowest < 0.05, f"slowest loop iteration {slowest * 1000:.1f} ms"
        for t in flood:
            t.undeclare()
        token.undeclare()


def test_a_flood_of_forged_frames_cannot_evict_a_speakers_real_frames(tmp_path) -> None:
    # The outside test's garbage flood on a speaker's key (a tenant's encoder credentials let
    # anyone publish there) evicted its real frames from the ring: 20 -> 2.3-4.1 fps. Here 500
    # frames under alice's KID with a wrong tag follow every real frame before the loop drains.
    from decoder.meeting import Meeting
    from proto.sframe import SUITES, FrameSealer, RoomKeyBundle, RoomKeyring, SenderKey

    bus, keys, model, speaker, _ = speaker_in_a_room(tmp_path, seed=24, name="alice")
    cache = ModelCache(tmp_path / "cache")
    alice_key = SenderKey(speaker="alice", kid=0, base_key=b"\x21" * 32, model_version=model.version_id)
    bundle = RoomKeyBundle(
        tenant="acme", room="standup", epoch=0, suite=SUITES[3], senders=(alice_key,), own=alice_key
    )
    forger_key = SenderKey(speaker="alice", kid=0, base_key=b"\x66" * 32, model_version=None)
    forger = FrameSealer(dataclasses.replace(bundle, senders=(), own=forger_key))
    token = speaker.token(keys.presence("alice"))
    publisher = speaker.publisher(keys.params("alice"))
    sealer = FrameSealer(bundle)
    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
    )
    meeting = Meeting(bus.session(), keys, cache=cache, keyring=RoomKeyring(bundle))
    meeting.start()
    try:
        deadline = time.monotonic() + 10
        while "alice" not in meeting.speakers and time.monotonic() < deadline:
            meeting.pump()
            time.sleep(0.01)
        p = FaceParameters(alpha=np.zeros(model.n_params), translation=[0.0, 0.0, 30.0], rotation=[0, 0, 0])
        key_expr = keys.params("alice")
        decoded = 0
        for i in range(20):
            if i == 0:
                stream.request_key_frame()
            publisher.put(
                sealer.seal(stream.encode(p, timestamp_us=time.time_ns() // 1000), key_expr=key_expr)
            )
            forged = forger.seal(b"\x00" * 24, key_expr=key_expr)
            for _ in range(500):
                publisher.put(forged)
            decoded += len(meeting.pump().get("alice", []))
        alice = meeting.speakers["alice"]
        assert decoded == 20, f"{decoded} of 20 real frames decoded"
        assert alice.frames_dropped_by_ring == 0 and alice.frames_dropped_as_suspect > 9000
    finally:
        meeting.close()
        token.undeclare()
