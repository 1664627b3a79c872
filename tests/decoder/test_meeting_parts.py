"""The decoder's and encoder's parts that need no network: keys, layout, delegate texture,
model cache, live view HTTP, resilient sources."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from decoder.delegate import DelegateRenderer
from decoder.liveview import LiveView
from encoder.sources import ImageFolderSource, ResilientSource
from proto.artifact import artifact_to_bytes
from proto.keys import RoomKeys, model_key, parse_model_key
from proto.parameters import FaceParameters
from tests.helpers.factories import random_speaker_model
from transport.models import ModelCache


def test_room_keys_are_scoped_by_tenant_and_room_and_refuse_wildcards():
    keys = RoomKeys("acme", "standup")
    assert keys.params("alice") == "facecodec/acme/rooms/standup/alice/params"
    assert keys.all_presence == "facecodec/acme/rooms/standup/*/presence"
    assert keys.speaker_of("facecodec/acme/rooms/standup/alice/presence") == "alice"
    for bad in ("*", "a/b", "$x", "", "A"):
        with pytest.raises(ValueError):
            keys.params(bad)
    with pytest.raises(ValueError):
        keys.speaker_of("facecodec/other/rooms/standup/alice/presence")
    assert parse_model_key(model_key("acme", "alice", "current")) == ("acme", "alice", "current")
    with pytest.raises(ValueError):
        parse_model_key("facecodec/acme/models/alice/v1")


def test_delegate_texture_follows_alpha_and_renders_the_face(small_product_corpus):
    from decoder.delegate import BACKGROUND
    from encoder.corpus import load_image
    from encoder.modelling.speaker import build_speaker_model
    from proto.camera import camera_from_head, project_points

    corpus = small_product_corpus
    model, _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
    seq = corpus.sequences[0]
    with DelegateRenderer(model) as delegate:
        assert delegate.texture_kind == "skin"
        a0 = np.zeros(model.n_params)
        a1 = a0.copy()
        a1[0] = 2 * np.asarray(model.alpha_training)[:, 0].std()  # jaw open
        t0, t1 = delegate.texture(a0), delegate.texture(a1)
        assert t0.shape == (256, 256, 3) and np.abs(t0.astype(int) - t1).mean() > 0.5
        image = delegate.render(FaceParameters.from_pose(a0, seq.poses[0]))
    # The delegate covers the face of the camera image (the hull of the true points' projection)
    # with the speaker's colours.
    uv = project_points(
        camera_from_head(seq.points[0], translation=seq.poses[0, :3], rotation=seq.poses[0, 3:]),
        model.intrinsics,
    )
    face = np.zeros(image.shape[:2], np.uint8)
    cv2.fillConvexPoly(face, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    face = face.astype(bool)
    drawn = np.abs(image.astype(int) - np.array(BACKGROUND)).sum(axis=2) > 30
    assert (face & drawn).sum() / face.sum() > 0.8
    camera = load_image(seq.frame_paths[0])
    both = face & drawn
    assert np.abs(camera[both].astype(int) - image[both]).mean() < 25


def test_model_cache_verifies_drops_corrupt_files_and_binds_models_to_speakers(tmp_path):
    model = random_speaker_model()
    cache = ModelCache(tmp_path)
    alice = {"tenant": "acme", "speaker": "alice"}
    assert cache.get(model.version_id, **alice) is None
    path = cache.put(model, **alice)
    assert cache.get(model.version_id, **alice).version_id == model.version_id
    # Bound to the speaker it was fetched for: not another speaker's, not another tenant's.
    assert cache.get(model.version_id, tenant="acme", speaker="mallory") is None
    assert cache.get(model.version_id, tenant="globex", speaker="alice") is None
    data = bytearray(artifact_to_bytes(model))
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    assert cache.get(model.version_id, **alice) is None and not path.exists()
    with pytest.raises(ValueError):
        cache.path("../../etc/passwd", **alice)
    with pytest.raises(ValueError, match="speaker '../x'"):
        cache.path(model.version_id, tenant="acme", speaker="../x")


def test_live_view_serves_page_speakers_and_an_mjpeg_stream():
    threads_before = threading.active_count()
    view = LiveView(port=0, room="r1")
    try:
        page = urllib.request.urlopen(view.url, timeout=5).read().decode()
        assert "speakers.json" in page and "stream.mjpg" in page
        image = np.full((48, 64, 3), 128, np.uint8)
        view.update(image, [{"name": "alice", "frames": 3, "latency_ms": 12.0}])
        state = json.loads(urllib.request.urlopen(view.url + "speakers.json", timeout=5).read())
        assert state["speakers"][0]["name"] == "alice" and state["frame"] == 1
        jpeg = urllib.request.urlopen(view.url + "snapshot.jpg", timeout=5).read()
        assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)

        def feed():
            for _ in range(20):
                time.sleep(0.05)
                view.update(image, [])

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        with urllib.request.urlopen(view.url + "stream.mjpg", timeout=5) as stream:
            assert stream.headers["Content-Type"].startswith("multipart/x-mixed-replace")
            frames = 0
            while frames < 3:
                line = stream.readline()
                if line.startswith(b"Content-Length:"):
                    stream.readline()
                    assert stream.read(int(line.split(b":")[1]))[:2] == b"\xff\xd8"
                    frames += 1
        with pytest.raises(urllib.error.HTTPError) as missing:
            urllib.request.urlopen(view.url + "nothing", timeout=5)
        assert missing.value.code == 404
        missing.value.close()
        # Viewers are bounded, without a thread each: the ninth stream is refused.
        deadline = time.monotonic() + 5
        while view.streams and time.monotonic() < deadline:  # the first viewer has gone
            time.sleep(0.01)
        streams = [urllib.request.urlopen(view.url + "stream.mjpg", timeout=5) for _ in range(8)]
        with pytest.raises(urllib.error.HTTPError) as busy:
            urllib.request.urlopen(view.url + "stream.mjpg", timeout=5)
        assert busy.value.code == 503
        busy.value.close()
        assert view.streams == 8 and threading.active_count() < threads_before + 4
        for stream in streams:
            stream.close()
        feeder.join()
    finally:
        view.close()


@pytest.mark.slow
def test_a_failing_source_is_reported_and_retried_until_it_delivers(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    stop = threading.Event()
    reports: list[str] = []
    source = ResilientSource(
        ImageFolderSource(folder, fps=50, loop=True, stop=stop), stop=stop, report=reports.append
    )

    def appear():
        time.sleep(0.8)
        cv2.imwrite(str(folder / "000.png"), np.full((8, 8, 3), 200, np.uint8))

    threading.Thread(target=appear, daemon=True).start()
    frame = source.read()
    assert frame is not None and frame.image.shape == (8, 8, 3)
    assert reports and "cannot open" in reports[0] and "retrying in" in reports[0]
    gives_up = ResilientSource(
        ImageFolderSource(tmp_path / "missing", fps=50, loop=True, stop=stop),
        stop=stop,
        report=reports.append,
        max_failures=2,
    )
    assert gives_up.read() is None and gives_up.failures == 2


def test_live_demo_camera_renders_the_sequence_in_real_time(small_demo_corpus):
    from dataclasses import replace

    from encoder.demo.generate import DEMO_SPEAKERS
    from encoder.sources import LiveDemoCamera

    seq = small_demo_corpus.sequence("headmotion")
    stop = threading.Event()
    camera = LiveDemoCamera(seq, config=DEMO_SPEAKERS["paper-a"], fps=25, stop=stop)
    camera.open()
    try:
        frames = [camera.read() for _ in range(4)]
    finally:
        camera.close()
    assert all(f is not None and f.image.shape == (480, 640, 3) for f in frames)
    stamps = [f.capture_us for f in frames]
    assert stamps == sorted(stamps) and len(set(stamps)) == 4
    assert all(0 <= f.index < seq.n_frames for f in frames)
    # The live frame looks like the recorded one (same face, pose and articulation; no JPEG).
    recorded = load_image_of(seq, frames[0].index)
    assert np.abs(frames[0].image.astype(int) - recorded).mean() < 12
    with pytest.raises(ValueError, match="latent controls"):
        LiveDemoCamera(replace(seq, extras={}), config=DEMO_SPEAKERS["paper-a"], stop=stop)


def test_the_recorded_demo_camera_delivers_each_due_frame_decoded_at_its_stamp(small_demo_corpus):
    """Frames are decoded ahead while not due (like a camera handing over a ready frame): the
    image is the due frame's, the stamp is taken when it is due, even when frames were skipped."""
    import time

    from encoder.sources import DemoCamera, now_us

    seq = small_demo_corpus.sequence("headmotion")
    stop = threading.Event()
    camera = DemoCamera(seq, fps=25, stop=stop)
    camera.open()
    try:
        frames = []
        for k in range(6):
            if k == 3:
                time.sleep(0.1)  # late: frames are skipped, the next one is decoded after its stamp
            before = now_us()
            frame = camera.read()
            frames.append((frame, before, now_us()))
    finally:
        camera.close()
    for frame, before, after in frames:
        assert frame is not None
        np.testing.assert_array_equal(frame.image, load_image_of(seq, frame.index))
        assert before <= frame.capture_us <= after
    indices = [f.index for f, _, _ in frames]
    assert indices == sorted(indices) and len(set(indices)) == 6
    assert indices[3] - indices[2] > 1  # the late read skipped frames, as a camera would


def load_image_of(seq, index):
    from encoder.corpus import load_image

    return load_image(seq.frame_paths[index]).astype(int)


def test_a_video_file_source_reads_frames_and_reopens_at_the_end(tmp_path):
    from encoder.sources import VideoCaptureSource

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    stop = threading.Event()
    reports: list[str] = []
    source = ResilientSource(VideoCaptureSource(str(path)), stop=stop, report=reports.append)
    frames = [source.read() for _ in range(7)]
    source.close()
    assert all(f is not None and f.image.shape == (48, 64, 3) for f in frames)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4, 0, 1]  # reopened after the end
    assert abs(int(frames[2].image.mean()) - 80) <= 3
    assert any("stopped delivering" in r for r in reports)
    missing = ResilientSource(
        VideoCaptureSource(str(tmp_path / "none.mp4")), stop=stop, report=reports.append, max_failures=1
    )
    assert missing.read() is None and "cannot open" in reports[-1]


def _meeting_video(tmp_path, presence, said, wait_s=30.0):
    from decoder.room import MeetingVideo

    return MeetingVideo(
        tmp_path / "m.mp4", fps=10, started=100.0, presence=presence, say=said.append, wait_s=wait_s
    )


def test_the_meeting_video_starts_when_every_speaker_in_the_room_is_shown(tmp_path):
    import numpy as np

    room = {"present": {"ann", "bob"}, "shown": set()}
    said: list[str] = []
    video = _meeting_video(tmp_path, lambda: (room["present"], room["shown"]), said)
    frame = np.zeros((48, 64, 3), np.uint8)
    for i in range(20):  # 2 s: nobody shown yet
        video.offer(frame, now=100.0 + i / 10, fresh=True, speakers=list)
    room["shown"] = {"ann"}
    for i in range(20, 40):  # ann shown, bob's model still on its way
        video.offer(frame, now=100.0 + i / 10, fresh=True, speakers=list)
    assert not video.recording and video._video.frames == 0 and said == []
    room["shown"] = {"ann", "bob"}
    for i in range(40, 60):
        video.offer(frame, now=100.0 + i / 10, fresh=True, speakers=list)
    video.close()
    assert video.recording and video._video.frames == 20
    assert said == ["meeting video: starts, every speaker shown (ann, bob)"]


def test_the_meeting_video_starts_after_its_wait_naming_who_is_missing(tmp_path):
    import numpy as np

    said: list[str] = []
    video = _meeting_video(tmp_path, lambda: ({"ann", "bob"}, {"ann"}), said, wait_s=3.0)
    frame = np.zeros((48, 64, 3), np.uint8)
    for i in range(50):
        video.offer(frame, now=100.0 + i / 10, fresh=True, speakers=list)
    video.close()
    assert video._video.frames == 20  # from 3.0 s to 4.9 s at 10 fps
    assert said == ["meeting video: starts after 3 s; not shown yet: bob"]
    nobody: list[str] = []
    empty = _meeting_video(tmp_path, lambda: (set(), set()), nobody, wait_s=1.0)
    empty.offer(frame, now=100.5, fresh=True, speakers=list)
    empty.offer(frame, now=101.0, fresh=True, speakers=list)
    empty.close()
    assert nobody == ["meeting video: starts after 1 s; not shown yet: no speaker is in the room"]
