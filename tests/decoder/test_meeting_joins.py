"""Joins run beside the decoder's loop (issue 15, item 3): a speaker whose ``info`` queryable
hangs, or a crowd of presence tokens, never holds up :meth:`Meeting.pump` and the speakers that
are really there. Two zenoh sessions on loopback, one playing the speakers."""

import json
import threading
import time

import pytest

from decoder.meeting import Meeting
from proto.keys import RoomKeys
from proto.parameters import FaceParameters
from proto.speaker import quantisation_steps
from proto.stream import StreamEncoder
from tests.helpers.factories import random_speaker_model
from transport.config import free_loopback_port, zenoh_config
from transport.models import ModelCache
from transport.session import ZenohSession

zenoh = pytest.importorskip("zenoh")


@pytest.fixture
def sessions():
    port = free_loopback_port()
    with (
        zenoh.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])) as decoder_side,
        zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{port}"])) as speaker_side,
    ):
        yield ZenohSession(decoder_side), speaker_side


def test_a_hanging_info_queryable_and_fake_tokens_do_not_hold_up_a_real_speaker(sessions, tmp_path):
    decoder_side, speaker_side = sessions
    keys = RoomKeys("acme", "standup")
    model = random_speaker_model(5)
    cache = ModelCache(tmp_path / "cache")
    # No service here: the models are in the cache, bound to the names they were fetched for.
    cache.put(model, tenant="acme", speaker="real")
    cache.put(model, tenant="acme", speaker="slow")
    release = threading.Event()
    info = json.dumps({"tenant": "acme", "model_version": model.version_id})
    declared = []

    def hanging(query):
        with query:
            release.wait(20)  # a slow or stuck speaker (or an attacker's token)
            query.reply(query.key_expr, info)

    def answering(query):
        with query:
            query.reply(query.key_expr, info)

    key_frame_wanted = threading.Event()

    def on_keyframe(query):
        with query:
            key_frame_wanted.set()
            query.reply(query.key_expr, b"ok")

    for name in ("slow", "fake-1", "fake-2", "fake-3"):
        declared.append(speaker_side.declare_queryable(keys.info(name), hanging))
        declared.append(speaker_side.liveliness().declare_token(keys.presence(name)))
    declared.append(speaker_side.declare_queryable(keys.info("real"), answering))
    declared.append(speaker_side.declare_queryable(keys.keyframe("real"), on_keyframe))
    publisher = speaker_side.declare_publisher(keys.params("real"))
    declared.append(publisher)
    declared.append(speaker_side.liveliness().declare_token(keys.presence("real")))
    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
    )
    p = FaceParameters(alpha=[0.0] * model.n_params, translation=[0.0, 0.0, 30.0], rotation=[0.0, 0.0, 0.0])

    meeting = Meeting(decoder_side, keys, cache=cache, model_timeout_s=15.0)
    meeting.start()
    longest_pump_s, decoded = 0.0, 0
    try:
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and decoded < 10:
            if key_frame_wanted.is_set():
                key_frame_wanted.clear()
                stream.request_key_frame()
            publisher.put(stream.encode(p, timestamp_us=time.time_ns() // 1000))
            t0 = time.monotonic()
            updates = meeting.pump()
            longest_pump_s = max(longest_pump_s, time.monotonic() - t0)
            decoded += len(updates.get("real", []))
            time.sleep(0.04)
        assert not release.is_set()  # the four hanging queries are still pending ...
        assert set(meeting.speakers) == {"real"} and decoded >= 10  # ... and the real speaker plays
        assert longest_pump_s < 2.0  # the loop was never held (a join used to wait 15 s here)
        # Once the slow speaker answers, it joins too (the fakes have the same answer).
        release.set()
        deadline = time.monotonic() + 15
        while "slow" not in meeting.speakers and time.monotonic() < deadline:
            meeting.pump()
            time.sleep(0.05)
        assert "slow" in meeting.speakers
    finally:
        release.set()
        meeting.close()
        for thing in reversed(declared):
            thing.undeclare()


def test_malformed_frames_are_counted_and_logged_at_a_bounded_rate(sessions, tmp_path, caplog):
    decoder_side, speaker_side = sessions
    keys = RoomKeys("acme", "standup")
    model = random_speaker_model(6)
    cache = ModelCache(tmp_path / "cache")
    cache.put(model, tenant="acme", speaker="noisy")
    info = json.dumps({"tenant": "acme", "model_version": model.version_id})

    def answering(query):
        with query:
            query.reply(query.key_expr, info)

    declared = [
        speaker_side.declare_queryable(keys.info("noisy"), answering),
        speaker_side.liveliness().declare_token(keys.presence("noisy")),
    ]
    publisher = speaker_side.declare_publisher(keys.params("noisy"))
    declared.append(publisher)
    meeting = Meeting(decoder_side, keys, cache=cache)
    meeting.start()
    try:
        deadline = time.monotonic() + 10
        while "noisy" not in meeting.speakers and time.monotonic() < deadline:
            meeting.pump()
            time.sleep(0.02)
        assert "noisy" in meeting.speakers
        with caplog.at_level("WARNING", logger="facecodec.decoder.meeting"):
            spk = meeting.speakers["noisy"]
            for i in range(200):
                publisher.put(b"\xa5garbage")
                if i % 8 == 7:  # drained often enough for the bounded ring
                    time.sleep(0.02)
                    meeting.pump()
            deadline = time.monotonic() + 10
            while spk.malformed + spk.frames_dropped_by_ring < 200 and time.monotonic() < deadline:
                meeting.pump()
                time.sleep(0.01)
        assert spk.malformed + spk.frames_dropped_by_ring == 200 and spk.malformed >= 100
        warnings = [r for r in caplog.records if "rejected" in r.getMessage()]
        assert 1 <= len(warnings) <= 3, [r.getMessage() for r in warnings]
        assert "bad magic 0xa5" in warnings[0].getMessage()
    finally:
        meeting.close()
        for thing in reversed(declared):
            thing.undeclare()


def test_models_are_bound_to_their_speaker_and_key_frames_to_the_model(sessions, tmp_path):
    """A clone naming another speaker's cached model version is not shown with that face, and a
    key frame naming another model is rejected and counted (issue 15, item 2: model binding)."""
    decoder_side, speaker_side = sessions
    keys = RoomKeys("acme", "standup")
    model = random_speaker_model(7)
    cache = ModelCache(tmp_path / "cache")
    cache.put(model, tenant="acme", speaker="alice")  # fetched for alice in an earlier meeting
    info = json.dumps({"tenant": "acme", "model_version": model.version_id})

    def answering(query):
        with query:
            query.reply(query.key_expr, info)

    declared = []
    for name in ("alice", "mallory"):  # mallory claims alice's model version
        declared.append(speaker_side.declare_queryable(keys.info(name), answering))
        declared.append(speaker_side.liveliness().declare_token(keys.presence(name)))
    publisher = speaker_side.declare_publisher(keys.params("alice"))
    declared.append(publisher)
    steps = quantisation_steps(model)
    real = StreamEncoder(model_id=bytes.fromhex(model.version_id)[:8], steps=steps, fps=25)
    forged = StreamEncoder(model_id=b"\x00" * 8, steps=steps, fps=25)
    p = FaceParameters(alpha=[0.0] * model.n_params, translation=[0.0, 0.0, 30.0], rotation=[0.0, 0.0, 0.0])
    meeting = Meeting(decoder_side, keys, cache=cache, model_timeout_s=2.0)
    meeting.start()
    try:
        deadline = time.monotonic() + 10
        decoded = 0
        spk = None
        while time.monotonic() < deadline and (decoded < 5 or spk is None or spk.wrong_model < 5):
            spk = meeting.speakers.get("alice")
            forged.request_key_frame()
            publisher.put(forged.encode(p, timestamp_us=time.time_ns() // 1000))  # forged key frames
            real.request_key_frame()
            publisher.put(real.encode(p, timestamp_us=time.time_ns() // 1000))
            decoded += len(meeting.pump().get("alice", []))
            time.sleep(0.04)
        assert decoded >= 5  # the real speaker plays ...
        assert meeting.speakers["alice"].wrong_model >= 5  # ... its forged key frames do not
        assert "mallory" not in meeting.speakers  # no model was ever fetched for mallory
    finally:
        meeting.close()
        for thing in reversed(declared):
            thing.undeclare()


@pytest.mark.slow
def test_a_substituted_model_is_refused_and_the_vouched_one_taken(sessions, tmp_path):
    """Face substitution (issue 15): a rogue queryable answers alice's model query with another
    speaker's valid artifact. The decoder asks for the version the service vouches for and checks
    the artifact's hash: the substitute is refused, alice joins only with her own model."""
    from proto.artifact import artifact_to_bytes
    from proto.keys import model_key
    from proto.sframe import SUITES, RoomKeyBundle, RoomKeyring, SenderKey

    decoder_side, speaker_side = sessions
    keys = RoomKeys("acme", "standup")
    alice, bob = random_speaker_model(31), random_speaker_model(32)
    sender = SenderKey(speaker="alice", kid=0, base_key=b"\x01" * 32, model_version=alice.version_id)
    keyring = RoomKeyring(
        RoomKeyBundle(tenant="acme", room="standup", epoch=0, suite=SUITES[3], senders=(sender,))
    )
    # The info reply is honest; only the model's source is not.
    info = json.dumps({"tenant": "acme", "model_version": alice.version_id})
    rogue_bytes, real_bytes = artifact_to_bytes(bob), artifact_to_bytes(alice)
    declared = [
        speaker_side.declare_queryable(keys.info("alice"), lambda q: (q.reply(q.key_expr, info), q.drop())),
        speaker_side.liveliness().declare_token(keys.presence("alice")),
        speaker_side.declare_queryable(
            "facecodec/acme/models/alice/*", lambda q: (q.reply(q.key_expr, rogue_bytes), q.drop())
        ),
    ]
    meeting = Meeting(
        decoder_side, keys, cache=ModelCache(tmp_path / "cache"), model_timeout_s=1.0, keyring=keyring
    )
    meeting.start()
    try:
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            meeting.pump()
            time.sleep(0.05)
        assert "alice" not in meeting.speakers  # bob's face was offered, and refused
        # The service's answer arrives too: alice joins with her own model.
        declared.append(
            speaker_side.declare_queryable(
                model_key("acme", "alice", alice.version_id),
                lambda q: (q.reply(q.key_expr, real_bytes), q.drop()),
            )
        )
        deadline = time.monotonic() + 10
        while "alice" not in meeting.speakers and time.monotonic() < deadline:
            meeting.pump()
            time.sleep(0.05)
        assert meeting.speakers["alice"].model.version_id == alice.version_id
    finally:
        meeting.close()
        for thing in reversed(declared):
            thing.undeclare()
