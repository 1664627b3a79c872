"""End-to-end protected frames (issue 15, items 2 and 6): the room's keys come from the real
service process over HTTP; frames cross a real router process that authenticates every client
and holds the tenant's ACL; only frames sealed with the key of the speaker they claim decode; a
clone token is refused; a rotation (a participant leaves) loses no frame of the real speaker.
The forger holds an encoder's credentials of the tenant: the router lets it publish, the room
keys do not."""

from __future__ import annotations

import json
import time

import pytest

from decoder.meeting import Meeting
from launch.processes import ProcessGroup
from proto.artifact import artifact_to_bytes
from proto.keys import RoomKeys
from proto.parameters import FaceParameters
from proto.sframe import FrameSealer, RoomKeyBundle, RoomKeyring, SenderKey
from proto.speaker import quantisation_steps
from proto.stream import StreamEncoder
from service.store import Store
from tests.helpers.factories import random_speaker_model
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port
from transport.access import router_config
from transport.config import free_loopback_port, zenoh_config
from transport.models import ModelCache
from transport.room_keys import RoomKeyClient, RoomKeysUnavailableError, RoomKeyWatcher
from transport.session import ZenohSession

zenoh = pytest.importorskip("zenoh")


@pytest.fixture
def service(tmp_path):
    """The service (no zenoh) with tenant acme, speaker alice and alice's model enrolled."""
    model = random_speaker_model(11)
    store = Store(tmp_path / "service")
    store.tenants.create("acme")
    _, api_key = store.tenants.issue_key("acme")
    store.speakers.create("acme", "alice")
    _, alice_key = store.tenants.issue_key("acme", speaker="alice")  # alice's encoder sends with it
    store.models.add(
        "acme",
        "alice",
        artifact=artifact_to_bytes(model),
        version_id=model.version_id,
        report={},
        job_id=None,
    )
    store.close()
    (tmp_path / "admin.key").write_text(ADMIN_KEY)
    port = free_port()
    with ProcessGroup(tmp_path / "logs", drop_env_prefix="FACECODEC_") as group:
        proc = group.start_module(
            "service",
            "service",
            "--data-dir",
            str(tmp_path / "service"),
            "--port",
            str(port),
            "--admin-key-file",
            str(tmp_path / "admin.key"),
            "--no-zenoh",
            "--log-level",
            "warning",
        )
        group.wait_http(proc, f"http://127.0.0.1:{port}/healthz")
        yield f"http://127.0.0.1:{port}", (api_key, alice_key), model


@pytest.mark.slow
def test_only_sealed_frames_of_the_vouched_speaker_play_through_attacks_and_a_rotation(service, tmp_path):
    url, (api_key, alice_key), model = service
    keys = RoomKeys("acme", "standup")

    def client(participant: str, speaker: str | None = None) -> RoomKeyClient:
        key = api_key if speaker is None else alice_key  # only a speaker's own key sends as it
        return RoomKeyClient(
            url, api_key=key, tenant="acme", room="standup", participant=participant, speaker=speaker
        )

    with pytest.raises(RoomKeysUnavailableError, match="401"):
        RoomKeyClient(url, api_key="wrong", tenant="acme", room="standup", participant="x").join()
    alice_keys = client("enc-alice", "alice")
    sealer = FrameSealer(alice_keys.join())
    decoder_keys = client("dec-1")
    keyring = RoomKeyring(decoder_keys.join())
    assert keyring.vouched_version("alice") == model.version_id

    port = free_loopback_port()
    cache = ModelCache(tmp_path / "cache")
    cache.put(model, tenant="acme", speaker="alice")
    cache.put(model, tenant="acme", speaker="mallory")  # even a cached clone is not shown
    info = json.dumps({"tenant": "acme", "model_version": model.version_id})

    def answering(query):
        with query:
            query.reply(query.key_expr, info)

    users = tmp_path / "users.txt"
    users.write_text("encoder-acme:e-pw\ndecoder-acme:d-pw\n")
    router = router_config(["acme"], listen=[f"tcp/127.0.0.1:{port}"], users=str(users), tls=False)

    def login(user: str, password: str) -> object:
        extra = {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}
        return zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], extra=extra))

    with ProcessGroup(tmp_path / "router-logs") as routers:
        routers.start_router("router", router, port=port)
        with login("decoder-acme", "d-pw") as decoder_side, login("encoder-acme", "e-pw") as speaker_side:
            declared = []
            for name in ("alice", "mallory"):
                declared.append(speaker_side.declare_queryable(keys.info(name), answering))
                declared.append(speaker_side.liveliness().declare_token(keys.presence(name)))
            publisher = speaker_side.declare_publisher(keys.params("alice"))
            declared.append(publisher)
            stream = StreamEncoder(
                model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
            )
            plain = StreamEncoder(
                model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
            )
            # An outsider's key under alice's KID: well-formed, wrong key.
            outsider = FrameSealer(
                RoomKeyBundle(
                    tenant="acme",
                    room="standup",
                    epoch=0,
                    suite=keyring.bundle.suite,
                    senders=(),
                    own=SenderKey(speaker="alice", kid=sealer.kid, base_key=b"\x07" * 32, model_version=None),
                )
            )
            p = FaceParameters(
                alpha=[0.0] * model.n_params, translation=[0.0, 0.0, 30.0], rotation=[0.0, 0.0, 0.0]
            )
            meeting = Meeting(
                ZenohSession(decoder_side), keys, cache=cache, model_timeout_s=2.0, keyring=keyring
            )
            watcher = RoomKeyWatcher(decoder_keys, on_bundle=meeting.offer_keys, first=keyring.bundle)
            meeting.on_newer_epoch = watcher.refresh_now
            watcher.start()
            meeting.start()
            key_expr = keys.params("alice")
            try:
                deadline = time.monotonic() + 10
                while "alice" not in meeting.speakers and time.monotonic() < deadline:
                    meeting.pump()
                    time.sleep(0.02)
                spk = meeting.speakers["alice"]
                sent_real, forged, decoded, last_real = 0, 0, 0, None
                for i in range(60):
                    if i % 25 == 0:
                        stream.request_key_frame()
                    last_real = sealer.seal(
                        stream.encode(p, timestamp_us=time.time_ns() // 1000), key_expr=key_expr
                    )
                    publisher.put(last_real)
                    sent_real += 1
                    plain.request_key_frame()
                    publisher.put(plain.encode(p, timestamp_us=time.time_ns() // 1000))  # not sealed
                    publisher.put(
                        outsider.seal(plain.encode(p, timestamp_us=time.time_ns() // 1000), key_expr=key_expr)
                    )
                    publisher.put(last_real)  # a replay
                    forged += 3
                    time.sleep(0.03)
                    decoded += len(meeting.pump().get("alice", []))
                    if i == 29:
                        # Another participant leaves: every key rotates; alice takes hers on renewal.
                        leaving = client("dec-2")
                        leaving.join()
                        leaving.leave()
                        assert sealer.use(alice_keys.join())
                deadline = time.monotonic() + 3
                while spk.unsealed < forged and time.monotonic() < deadline:
                    decoded += len(meeting.pump().get("alice", []))
                    time.sleep(0.02)
                assert keyring.epoch == 1  # the decoder followed the rotation
                assert spk.unsealed == forged  # every forged, unsealed and replayed frame refused
                assert decoded == sent_real  # and not one real frame lost, across the rotation
                assert spk.frames_decoded == sent_real
                assert "mallory" not in meeting.speakers and meeting.joins_refused >= 1
            finally:
                meeting.close()
                watcher.close()
                for thing in reversed(declared):
                    thing.undeclare()
