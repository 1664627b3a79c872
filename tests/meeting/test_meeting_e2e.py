"""The product as its users meet it: router, service, encoder on the demo camera and decoders,
each a real process on loopback ports."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from proto.frame_record import FrameRecord, parse_frame_records
from tests.helpers.browser import HeadlessChromium, find_chromium
from tests.helpers.files import zip_folder
from tests.helpers.processes import demo_data_dir, get_json, wait_speakers
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import free_port, wait_for

pytestmark = pytest.mark.slow


def _rest(base, method, path, *, token, body=None, ctype=None):
    headers = {"Authorization": f"Bearer {token}"}
    if ctype:
        headers["Content-Type"] = ctype
    req = urllib.request.Request(base + path, data=body, method=method, headers=headers)
    with urllib.request.urlopen(req, timeout=60) as r:
        data = r.read()
    return json.loads(data) if data else None


def _records(path: Path) -> list[FrameRecord]:
    """Either end's record file, through the one reader."""
    return parse_frame_records(path.read_text().splitlines(), source=str(path))


def test_meeting_end_to_end(procs, tmp_path, small_product_corpus, small_product_corpus_b):
    """Two different speakers (demo-a, demo-b: other meshes and textures) enrolled over REST, their
    encoders on the demo camera, decoders joining early and late."""
    data = demo_data_dir(tmp_path, small_product_corpus, small_product_corpus_b)
    router = f"tcp/127.0.0.1:{free_port()}"
    http_port = free_port()
    base = f"http://127.0.0.1:{http_port}"
    r = procs.start_module("router", "transport.router", "--zenoh-listen", router)
    service = procs.start_module(
        "service",
        "service",
        "--data-dir",
        str(tmp_path / "service"),
        "--port",
        str(http_port),
        "--zenoh-mode",
        "client",
        "--zenoh-connect",
        router,
        env={"FACECODEC_ADMIN_KEY": ADMIN_KEY},
    )

    def healthy():
        try:
            return get_json(base + "/healthz")
        except OSError:
            assert service.poll() is None, procs.log("service")
            return None

    wait_for(healthy, timeout=60)
    _rest(
        base,
        "POST",
        "/v1/tenants",
        token=ADMIN_KEY,
        body=json.dumps({"name": "acme"}).encode(),
        ctype="application/json",
    )
    key = _rest(base, "POST", "/v1/tenants/acme/keys", token=ADMIN_KEY)["key"]
    for corpus in (small_product_corpus, small_product_corpus_b):
        name = corpus.speaker_id
        _rest(
            base,
            "POST",
            "/v1/speakers",
            token=key,
            body=json.dumps({"name": name}).encode(),
            ctype="application/json",
        )
        job = _rest(
            base,
            "POST",
            f"/v1/speakers/{name}/enrolments",
            token=key,
            body=zip_folder(Path(corpus.root)),
            ctype="application/zip",
        )
        wait_for(
            lambda job=job: _rest(base, "GET", f"/v1/jobs/{job['id']}", token=key)["state"] == "succeeded",
            timeout=180,
        )

    # Decoder A: joins first, live view, records every decoded frame.
    view_port = free_port()
    view = f"http://127.0.0.1:{view_port}/"
    common = ["--tenant", "acme", "--room", "r1", "--zenoh-connect", router]
    decoder_a = procs.start_module(
        "decoder-a",
        "decoder.cli",
        *common,
        "--http-port",
        str(view_port),
        "--record-dir",
        str(tmp_path / "rec-a"),
        "--cache-dir",
        str(tmp_path / "cache-a"),
        "--summary",
        str(tmp_path / "summary-a.json"),
    )
    wait_for(lambda: decoder_a.poll() is None and _up(view), timeout=30)
    encoder_args = [*common, "--speaker", "demo-a", "--source", "demo", "--data", str(data)]
    encoder = procs.start_module(
        "encoder-1", "encoder.cli", *encoder_args, "--record", str(tmp_path / "enc-1.jsonl")
    )
    encoder_b = procs.start_module(
        "encoder-b",
        "encoder.cli",
        *common,
        "--speaker",
        "demo-b",
        "--source",
        "demo",
        "--data",
        str(data),
    )
    wait_speakers(
        view,
        lambda s: {p["name"] for p in s["speakers"] if p["frames"] >= 25} == {"demo-a", "demo-b"},
        timeout=90,
    )

    # A late joiner shows the speaker within one key-frame interval (1 s).
    decoder_b = procs.start_module(
        "decoder-b",
        "decoder.cli",
        *common,
        "--cache-dir",
        str(tmp_path / "cache-b"),
        "--summary",
        str(tmp_path / "summary-b.json"),
        "--duration",
        "30",
    )
    wait_for(lambda: "demo-a joined" in procs.log("decoder-b"), timeout=30)
    time.sleep(2.0)
    assert procs.stop(decoder_b) == 0, procs.log("decoder-b")
    late = json.loads((tmp_path / "summary-b.json").read_text())["speakers"]["demo-a"]
    assert late["frames_decoded"] >= 5, late
    assert late["first_frame_after_join_ms"] <= 1000, late

    # A clean stop undeclares everything: the delegate goes at once.
    assert procs.stop(encoder_b) == 0, procs.log("encoder-b")
    wait_speakers(view, lambda s: [p["name"] for p in s["speakers"]] == ["demo-a"], timeout=5)
    assert procs.stop(encoder) == 0, procs.log("encoder-1")
    wait_speakers(view, lambda s: not s["speakers"], timeout=5)

    # A killed encoder disappears within the liveliness lease (10 s).
    killed = procs.start_module("encoder-2", "encoder.cli", *encoder_args)
    wait_speakers(
        view, lambda s: any(p["name"] == "demo-a" and p["frames"] > 0 for p in s["speakers"]), timeout=60
    )
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=10)
    t0 = time.monotonic()
    wait_speakers(view, lambda s: not s["speakers"], timeout=12)
    assert time.monotonic() - t0 < 10.0

    assert procs.stop(decoder_a) == 0, procs.log("decoder-a")
    assert procs.stop(service) == 0, procs.log("service")
    assert procs.stop(r) == 0, procs.log("router")
    for name in ("decoder-a", "decoder-b", "encoder-1", "encoder-b", "service", "router"):
        assert "Traceback" not in procs.log(name), procs.log(name)

    from decoder.recording import check_delegates, recorded_delegate_frames
    from transport.models import ModelCache

    cache = ModelCache(tmp_path / "cache-a")
    cached = (tmp_path / "cache-a").rglob("*.fcmodel")
    models = {
        m.speaker_id: m
        for m in (cache.get(p.stem, tenant=p.parent.parent.name, speaker=p.parent.name) for p in cached)
    }
    assert set(models) == {"demo-a", "demo-b"}
    # Both delegates were drawn right in the one decoder: each recorded frame is a fresh render
    # of its own speaker at its parameters, shows a face and is not the other speaker's.
    frames = {n: list(recorded_delegate_frames(tmp_path / "rec-a", n)) for n in models}
    checks = check_delegates(models, frames)
    for name, check in checks.items():
        assert check.frames >= 25 and not check.problems, (name, check)

    # The decoded parameters are the encoder's within quantisation.
    model = models["demo-a"]
    from proto.speaker import quantisation_steps

    steps = np.asarray(quantisation_steps(model))
    k = model.n_params
    sent = _records(tmp_path / "enc-1.jsonl")
    assert {e.end for e in sent} == {"encoder"} and "pose" in json.loads(
        (tmp_path / "enc-1.jsonl").read_text().splitlines()[0]
    )  # today's fields kept
    by_sequence = {e.sequence: e for e in sent}
    decoded = _records(tmp_path / "rec-a" / "demo-a.jsonl")
    matched = []
    for d in decoded:
        e = by_sequence.get(d.sequence)
        # Predicted frames carry their timestamp to the millisecond (proto/SPEC.md).
        if e is None or abs((d.timestamp_us or 0) - (e.capture_us or 0)) > 1000:
            continue  # a frame of the second encoder run
        matched.append(d.sequence)
        np.testing.assert_array_less(np.abs(d.parameters.alpha - e.parameters.alpha), steps[:k] / 2 + 1e-6)
        np.testing.assert_array_less(np.abs(d.parameters.pose - e.parameters.pose), steps[k:] / 2 + 1e-6)
    # Once the decoder has the speaker (its model fetched and its delegate built: about a second
    # of the encoder's frames, which varied from 14 to 21 % of this run), it decodes every frame
    # sent; the first second is the joining test's business (first_frame_after_join_ms above).
    assert len(matched) > 20, (len(matched), len(sent))
    assert matched[0] - sent[0].sequence <= 50, (matched[0], sent[0].sequence)  # within 2 s
    since_joined = [e.sequence for e in sent if e.sequence >= matched[0]]
    assert len(matched) >= 0.95 * len(since_joined), (len(matched), len(since_joined), len(sent))


def _up(url: str) -> bool:
    try:
        get_json(url + "speakers.json")
        return True
    except OSError:
        return False


def test_live_view_in_headless_chromium_and_the_fap_stream(
    procs, tmp_path, small_product_corpus, built_model_file
):
    """Peer-to-peer (no router, no service): an encoder with a local model and FAPs, a decoder whose
    cache holds the model; the live view is opened in a real headless Chromium, and the FAP stream
    is played onto a delegate."""
    browser = find_chromium()
    if browser is None:
        pytest.skip("Chromium is not installed (.ci/run installs Debian's chromium)")
    from transport.artifact_files import load_artifact
    from transport.models import ModelCache

    model = load_artifact(built_model_file)
    shutil.copyfile(built_model_file, tmp_path / "demo-a.fcmodel")
    ModelCache(tmp_path / "cache").put(model, tenant="acme", speaker="demo-a")
    data = demo_data_dir(tmp_path, small_product_corpus)
    peer = f"tcp/127.0.0.1:{free_port()}"
    view_port = free_port()
    view = f"http://127.0.0.1:{view_port}/"
    room = ["--tenant", "acme", "--room", "r2", "--zenoh-mode", "peer"]
    procs.start_module(
        "encoder",
        "encoder.cli",
        *room,
        "--zenoh-listen",
        peer,
        "--speaker",
        "demo-a",
        "--source",
        "demo",
        "--data",
        str(data),
        "--model-file",
        str(tmp_path / "demo-a.fcmodel"),
        "--faps",
        "--stats-json",
    )
    decoder = procs.start_module(
        "decoder",
        "decoder.cli",
        *room,
        "--zenoh-connect",
        peer,
        "--http-port",
        str(view_port),
        "--cache-dir",
        str(tmp_path / "cache"),
    )
    wait_speakers(view, lambda s: any(p["frames"] > 5 for p in s["speakers"]), timeout=60)

    chromium = HeadlessChromium(browser, tmp_path)

    def dom() -> str:
        return chromium.dom(view)

    first = dom()
    assert 'class="speaker"' in first and "demo-a" in first, first[-2000:]
    frame_1 = int(first.split('data-frame="', 1)[1].split('"', 1)[0])
    time.sleep(1.0)
    second = dom()
    frame_2 = int(second.split('data-frame="', 1)[1].split('"', 1)[0])
    assert frame_2 > frame_1, (frame_1, frame_2)  # frames keep arriving
    shot = tmp_path / "liveview.png"
    chromium.screenshot(view, shot)
    assert shot.exists() and shot.stat().st_size > 5000  # kept in the test's tmp_path
    # The MJPEG stream itself delivers successive JPEG frames.
    with urllib.request.urlopen(view + "stream.mjpg", timeout=10) as stream:
        seen = 0
        while seen < 3:
            line = stream.readline()
            if line.startswith(b"Content-Length:"):
                size = int(line.split(b":")[1])
                stream.readline()
                assert stream.read(size)[:2] == b"\xff\xd8"
                seen += 1
    assert procs.stop(decoder) == 0

    # Live statistics once a second, as JSON lines with --stats-json.
    stats = [json.loads(line) for line in procs.log("encoder").splitlines() if line.startswith("{")]
    assert stats and stats[-1]["speaker"] == "demo-a" and stats[-1]["fps"] > 0, procs.log("encoder")
    assert {"ms_per_frame_p50", "confidence", "kbit_per_s", "frames_skipped"} <= set(stats[-1])

    # The standard FAP stream, played onto the delegate by another peer.
    player = procs.start_module(
        "play-fap",
        "decoder.cli",
        "play-fap",
        "--model-file",
        str(tmp_path / "demo-a.fcmodel"),
        *room,
        "--speaker",
        "demo-a",
        "--zenoh-connect",
        peer,
        "--duration",
        "3",
        "--video",
        str(tmp_path / "fap-stream.mp4"),
        "--save-fap",
        str(tmp_path / "fap-stream.fap"),
    )
    assert player.wait(timeout=60) == 0, procs.log("play-fap")
    rendered = int(procs.log("play-fap").rsplit("rendered ", 1)[1].split()[0])
    # Behaviour, not speed: frames of the stream arrive and are drawn (how many depends on the load).
    assert rendered >= 5, procs.log("play-fap")
    import cv2

    capture = cv2.VideoCapture(str(tmp_path / "fap-stream.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == rendered
    capture.release()
    # The stream's frame rate and its numbering in nominal periods make the saved file: every
    # frame received, gaps held, numbered from 0 at the stream's rate.
    from proto.fap_file import parse_fap

    saved = parse_fap((tmp_path / "fap-stream.fap").read_text())
    assert saved.fps == 25.0 and len(saved.frames) >= rendered
    assert [f.number for f in saved.frames] == list(range(len(saved.frames)))


def test_play_a_fap_file_onto_a_delegate(procs, tmp_path, shared_dir, built_model_file):
    from proto.fap_file import parse_fap

    sample = shared_dir / "fap-samples" / "xface_anger.fap"
    n_frames = len(parse_fap(sample.read_bytes().decode("latin-1")).frames)
    video = tmp_path / "anger.mp4"
    player = procs.start_module(
        "play-fap",
        "decoder.cli",
        "play-fap",
        "--model-file",
        str(built_model_file),
        "--fap",
        str(sample),
        "--video",
        str(video),
    )
    assert player.wait(timeout=120) == 0, procs.log("play-fap")
    import cv2

    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == n_frames
    capture.release()
    bad = procs.start_module(
        "play-bad",
        "decoder.cli",
        "play-fap",
        "--model-file",
        str(built_model_file),
        "--fap",
        str(tmp_path / "none.fap"),
    )
    assert bad.wait(timeout=60) == 2 and "none.fap" in procs.log("play-bad")


def test_offline_encoding_of_an_image_folder_scored_against_its_ground_truth(
    procs, tmp_path, small_product_corpus, built_model_file
):
    """What people with capture rigs do: every frame of a folder once (``--offline``), the record
    scored by ``facecodec-score`` against the corpus sequence's 3D truth."""
    seq = small_product_corpus.sequence("conversation")
    frames = tmp_path / "frames"
    frames.mkdir()
    for path in seq.frame_paths:
        shutil.copyfile(path, frames / Path(path).name)
    record = tmp_path / "enc.jsonl"
    encoder = procs.start_module(
        "encoder",
        "encoder.cli",
        "--tenant",
        "acme",
        "--room",
        "offline",
        "--speaker",
        "demo-a",
        "--zenoh-mode",
        "peer",
        "--zenoh-listen",
        f"tcp/127.0.0.1:{free_port()}",
        "--model-file",
        str(built_model_file),
        "--source",
        str(frames),
        "--offline",
        "--record",
        str(record),
    )
    assert encoder.wait(timeout=120) == 0, procs.log("encoder")
    lines = _records(record)
    assert [e.source_index for e in lines] == list(range(len(seq.frame_paths)))  # each frame once
    out = tmp_path / "score"
    command = [sys.executable, "-m", "encoder.score", "--record", str(record), "--corpus"]
    command += [str(small_product_corpus.root), "--sequence", "conversation"]
    command += ["--model", str(built_model_file), "--out", str(out)]
    scorer = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert scorer.returncode == 0, scorer.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_scored"] == len(seq.frame_paths) and summary["frames_missing"] == 0
    assert summary["ground_truth"] == "all points" and summary["oracle_floor_cm"] < summary["rms_mean_cm"]
    assert summary["rms_mean_cm"] < 0.15 and summary["rms_mean_cm"] < 0.5 * summary["neutral_baseline_cm"]
    rows = (out / "frames.csv").read_text().splitlines()
    assert rows[0].startswith("frame,rms_cm,") and len(rows) == len(seq.frame_paths) + 1
    assert (out / "plot.png").stat().st_size > 2000
    # A bad record is refused with the line that is wrong.
    record.write_text('{"source_index": 0}\n')
    bad = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "enc.jsonl:1: not a frame record (missing field 'sequence')" in bad.stderr


def test_the_encoder_starts_without_eye_fapus_unless_faps_are_asked_for(
    procs, tmp_path, small_product_corpus, built_model_file
):
    """A model whose corpus gave no eye FAPUs streams parameters; with --faps the encoder names
    every missing FAPU and how to provide it."""
    from dataclasses import replace

    from transport.artifact_files import load_artifact, save_artifact

    model = load_artifact(built_model_file)
    bare = save_artifact(tmp_path / "no-fapu.fcmodel", replace(model, fapu_cm={}))
    seq = small_product_corpus.sequence("conversation")
    frames = tmp_path / "frames"
    frames.mkdir()
    for path in seq.frame_paths[:3]:
        shutil.copyfile(path, frames / Path(path).name)
    common = ["--tenant", "acme", "--room", "fapu", "--speaker", "demo-a", "--zenoh-mode", "peer"]
    common += ["--model-file", str(bare), "--source", str(frames), "--offline"]
    listen = ["--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    plain = procs.start_module("plain", "encoder.cli", *common, *listen)
    assert plain.wait(timeout=120) == 0, procs.log("plain")
    faps = procs.start_module(
        "faps", "encoder.cli", *common, "--faps", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"
    )
    assert faps.wait(timeout=120) == 2, procs.log("faps")
    log = procs.log("faps")
    for name in ("ES0", "ENS0", "IRISD0"):
        assert f"fapu_cm.{name}" in log, log
    assert "enrol again" in log
