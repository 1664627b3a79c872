"""A meeting joined from a browser (issue 28): a real router (mutual TLS, the tenant's ACL), the
real service behind nginx, the tenant's zenoh bridge, two real encoders on the demo camera, and
the page in Debian's headless Chromium, all started by the deployment launcher
(``[browser] enabled``). The page's tiles are compared with the Python renderer at the same
parameters, its frames with what the encoders published, its refusals with the Python
receiver's, the router's access matrix is run through it, and its link is cut."""

from __future__ import annotations

import base64
import http.client
import json
import os
import signal
import ssl
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from launch.browser import BrowserPage, find_chromium
from launch.certificates import write_private
from launch.deployment import load_deployment, prepare
from launch.processes import find_nginx
from launch.supervisor import Supervisor, running_deployment
from proto.artifact import artifact_from_bytes
from proto.frame_record import parse_frame_records
from proto.parameters import FaceParameters
from proto.sframe import RoomKeyBundle, RoomKeyring, SFrameError, derive_key, parse_header, seal
from proto.wire import WireFormatError, decode_frame
from tests.helpers.files import zip_folder
from tests.helpers.processes import demo_data_dir
from tests.helpers.service import ADMIN_KEY
from tests.helpers.waiting import wait_for
from transport.bridge import find_bridge

pytestmark = pytest.mark.slow

TENANT, ROOM = "acme", "r1"
SPEAKERS = ("demo-a", "demo-b")
#: How long the encoders run: the tests below read the page while they do.
ENCODER_SECONDS = 90


class Meeting:
    """The running deployment, its page and what the tests need to talk to them."""

    def __init__(self, run: Path, supervisor: Supervisor, files, key: str, page: BrowserPage) -> None:
        self.run, self.supervisor, self.files, self.key, self.page = run, supervisor, files, key, page
        self.local = files.local_service_url
        self.https = files.service_url

    def call(self, method: str, path: str, body=None, *, key=None, ctype="application/json"):
        data = json.dumps(body).encode() if isinstance(body, dict) else body
        request = urllib.request.Request(
            self.local + path,
            data=data,
            method=method,
            headers={
                "Authorization": f"Bearer {key or self.key}",
                **({"Content-Type": ctype} if data else {}),
            },
        )
        with urllib.request.urlopen(request, timeout=60) as r:
            raw = r.read()
        return raw if ctype == "raw" else (json.loads(raw) if raw else None)

    def stats(self) -> dict:
        return self.page.eval("window.facecodec && window.facecodec.stats()") or {}

    def bundle(self) -> RoomKeyBundle:
        return RoomKeyBundle.from_json(self.call("POST", f"/v1/rooms/{ROOM}/participants/test-receiver", {}))

    def model(self, speaker: str):
        return artifact_from_bytes(self.call("GET", f"/v1/speakers/{speaker}/models/current", ctype="raw"))


def _deployment(tmp: Path, data: Path) -> Path:
    lines = [
        f'[meeting]\ntenant = "{TENANT}"\nroom = "{ROOM}"\nrun_dir = "run"',
        '[restart]\npolicy = "on-failure"\nbackoff_s = 0.2\nmax_restarts = 5',
        '[router]\nkind = "python"\nport = 0',
        f"[service]\nport = 0\nhttps = true\nhttps_port = 0\ndata_dir = {json.dumps(str(tmp / 'service'))}",
        "[browser]\nenabled = true",
    ]
    for name in SPEAKERS:
        lines.append(
            f'[[encoder]]\nspeaker = "{name}"\nsource = "demo"\nkey_file = "{name}.key"\n'
            f'options = ["--data", {json.dumps(str(data))}, "--duration", "{ENCODER_SECONDS}", '
            f'"--record", {json.dumps(str(tmp / f"encoder-{name}.jsonl"))}]'
        )
    path = tmp / "meeting.toml"
    path.write_text("\n\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def meeting(tmp_path_factory, small_product_corpus, small_product_corpus_b):
    missing = [
        what
        for what, found in (
            ("nginx", find_nginx()),
            ("zenoh-bridge-remote-api (make bridge)", find_bridge()),
            ("chromium", find_chromium()),
            ("the built page (make web)", (Path(__file__).parents[2] / "web" / "dist" / "main.js").is_file()),
        )
        if not found
    ]
    if missing:
        pytest.skip("the browser meeting needs " + ", ".join(missing))
    tmp = tmp_path_factory.mktemp("browser-meeting")
    data = demo_data_dir(tmp, small_product_corpus, small_product_corpus_b)
    deployment = load_deployment(_deployment(tmp, data))
    files = prepare(deployment, admin_key=ADMIN_KEY)
    env_before = dict(os.environ)
    os.environ.pop("FACECODEC_ADMIN_KEY", None)
    try:
        with running_deployment(deployment, files) as supervisor:
            yield from _joined(
                deployment, files, supervisor, tmp, (small_product_corpus, small_product_corpus_b)
            )
    finally:
        os.environ.clear()
        os.environ.update(env_before)


def _joined(deployment, files, supervisor, tmp: Path, corpora):
    """Enrol the speakers, open the page, then let the encoders start: the meeting the tests see."""
    admin = Meeting(deployment.run_dir, supervisor, files, ADMIN_KEY, None)  # type: ignore[arg-type]
    admin.call("POST", "/v1/tenants", {"name": TENANT})
    admin.call("POST", "/v1/tenants", {"name": "globex"})
    key = admin.call("POST", f"/v1/tenants/{TENANT}/keys")["key"]
    tenant = Meeting(deployment.run_dir, supervisor, files, key, None)  # type: ignore[arg-type]
    for corpus in corpora:
        tenant.call("POST", "/v1/speakers", {"name": corpus.speaker_id})
        job = tenant.call(
            "POST",
            f"/v1/speakers/{corpus.speaker_id}/enrolments",
            zip_folder(Path(corpus.root)),
            ctype="application/zip",
        )
        wait_for(
            lambda job=job: tenant.call("GET", f"/v1/jobs/{job['id']}")["state"] == "succeeded",
            timeout=240,
        )
    # The page joins first: it sees every frame from each encoder's first key frame on.
    with BrowserPage(f"{files.page_url}#key={key}", console_log=tmp / "page-console.log") as page:
        tenant.page = page
        wait_for(lambda: (tenant.stats().get("status") == "connected") or None, timeout=60)
        for encoder in deployment.encoders:
            speaker_key = tenant.call("POST", f"/v1/speakers/{encoder.speaker}/keys")["key"]
            write_private(encoder.key_file, speaker_key.encode())
        yield tenant


def _shown(meeting: Meeting, frames: int) -> dict:
    def enough():
        speakers = meeting.stats().get("speakers", {})
        ok = set(SPEAKERS) <= set(speakers) and all(speakers[n]["shown"] >= frames for n in SPEAKERS)
        return speakers if ok else None

    return wait_for(enough, timeout=120, interval=0.5)


def _tile(meeting: Meeting, name: str) -> tuple[np.ndarray, dict]:
    tile = meeting.page.eval(f"window.facecodec.readTile({json.dumps(name)})")
    cell = tile["cell"]
    image = np.frombuffer(base64.b64decode(tile["rgb"]), np.uint8).reshape(cell["height"], cell["width"], 3)
    return image, tile


def _difference(image: np.ndarray, model, tile: dict) -> float:
    """Mean absolute difference (grey levels) with the Python renderer's delegate of ``model``
    at the tile's parameters, over the face (the delegate's pixels, eroded by 3 px)."""
    from decoder.delegate import BACKGROUND, DelegateRenderer

    parameters = FaceParameters(
        alpha=np.array(tile["alpha"]),
        translation=np.array(tile["translation"]),
        rotation=np.array(tile["rotation"]),
    )
    with DelegateRenderer(model, downscale=tile["downscale"]) as renderer:
        reference = renderer.render(parameters)
    if reference.shape != image.shape:
        reference = cv2.resize(reference, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    face = np.any(reference != np.array(BACKGROUND, np.uint8), axis=2).astype(np.uint8)
    face = cv2.erode(face, np.ones((7, 7), np.uint8)) > 0
    assert face.sum() > 10_000
    return float(np.abs(image.astype(int) - reference.astype(int)).mean(axis=2)[face].mean())


def test_frames_shown_are_the_frames_published(meeting):
    """Every frame an encoder published from the first the page could decode (its first key
    frame after joining) is shown, once, in order, over 10 s of the meeting (first, before the
    other tests load the machine): the page itself drops none. zenoh drops a frame under
    congestion (CI's loaded machine lost 1 in 330 on the way once); the page then waits for the
    next key frame, so a loss on the way costs the frames up to it, and no more than 3 % may."""
    _shown(meeting, 250)
    for name in SPEAKERS:
        shown = meeting.page.eval(f"window.facecodec.shownSequences({json.dumps(name)})")
        records = parse_frame_records(
            (meeting.run.parent / f"encoder-{name}.jsonl").read_text().splitlines(), source=name
        )
        last = min(shown[-1], records[-1].sequence)
        published = [r.sequence for r in records if shown[0] <= r.sequence <= last]
        shown = [q for q in shown if q <= last]
        stats = meeting.stats()["speakers"][name]
        assert len(published) > 200
        assert shown == sorted(set(shown)) and set(shown) <= set(published), name
        # (A frame may be withdrawn on a loaded machine, its signature judged late: CI once.)
        assert stats["dropped"] == 0, (name, stats)
        missing = sorted(set(published) - set(shown))
        assert len(missing) <= 0.03 * len(published), (name, missing, stats)


def test_each_tile_is_the_python_renderers_delegate_at_the_same_parameters(meeting, tmp_path):
    _shown(meeting, 25)
    models = {name: meeting.model(name) for name in SPEAKERS}
    tiles = {name: _tile(meeting, name) for name in SPEAKERS}
    meeting.page.screenshot(tmp_path / "page.png")
    for name, (image, tile) in tiles.items():
        other = next(n for n in SPEAKERS if n != name)
        assert _difference(image, models[name], tile) <= 3.0
        # It must fail when the speaker's texture, or its parameters, are another's.
        assert _difference(image, models[other], tile) > 3.0
        assert _difference(image, models[name], tiles[other][1]) > 3.0


def _raw_frame() -> bytes:
    spec = json.loads((Path(__file__).parents[1] / "vectors" / "v1" / "vectors.json").read_text())
    return bytes.fromhex(spec["frames"][0]["frames"][0])


def _session(meeting: Meeting, device: str):
    """A zenoh session with one of the deployment's device certificates: ``encoder-<speaker>``
    (publishes as that speaker) or ``bridge`` (the tenant's decoder)."""
    import zenoh

    from transport.config import zenoh_config

    config = zenoh_config(
        mode="client",
        connect=[meeting.files.router_endpoint],
        config_file=meeting.files.client_configs[device],
    )
    return zenoh.open(config)


def _python_refusal(bundle: RoomKeyBundle, data: bytes, key_expr: str) -> str:
    """What the Python receiver says of a frame demo-a published on ``key_expr``."""
    try:
        decode_frame(RoomKeyring(bundle).open(data, speaker="demo-a", key_expr=key_expr), None)
    except (SFrameError, WireFormatError) as exc:
        return f"{type(exc).__name__}: {exc}"
    raise AssertionError("the Python receiver took it")


def test_unsealed_and_forged_frames_are_refused_in_the_page_as_by_the_python_receiver(meeting):
    _shown(meeting, 10)
    bundle = meeting.bundle()
    key_expr = f"facecodec/{TENANT}/rooms/{ROOM}/demo-a/params"
    sender = bundle.sender("demo-a")
    assert sender is not None
    key = derive_key(sender.base_key, kid=sender.kid, suite=bundle.suite)
    before = meeting.stats()["speakers"]["demo-a"]["rejected"]

    def refused(error: str) -> bool:
        return error in meeting.page.eval('window.facecodec.errors("demo-a")')

    with _session(meeting, "bridge") as watcher, _session(meeting, "encoder-demo-a") as publisher:
        latest: list[bytes] = []
        sub = watcher.declare_subscriber(key_expr, lambda s: latest.append(s.payload.to_bytes()))
        # A frame not sealed; then garbage that a member holding the room key sealed under demo-a's
        # key, just ahead of the encoder's counter (a receiver can judge it only once signed; its
        # plaintext is no frame, so no decoder's state changes). The router's rate limit of the
        # speaker's key may drop one sent between two of the encoder's frames: each is sent again
        # (afresh) until the page has it, a few times at most.
        for forge in (
            lambda: _raw_frame(),
            lambda: seal(key, parse_header(latest[-1])[1] + 2, b"\xf1", metadata=key_expr.encode()),
        ):
            wait_for(lambda: len(latest) > 2 or None, timeout=10)
            for _ in range(8):
                data = forge()
                error = _python_refusal(bundle, data, key_expr)
                publisher.put(key_expr, data)
                deadline = time.monotonic() + 1.0
                while time.monotonic() < deadline and not refused(error):
                    time.sleep(0.05)
                if refused(error):
                    break
            assert refused(error), (error, meeting.page.eval('window.facecodec.errors("demo-a")'))
        sub.undeclare()
    assert meeting.stats()["speakers"]["demo-a"]["rejected"] >= before + 2


def _handshake(meeting: Meeting, path: str) -> int:
    """The status nginx answers a WebSocket upgrade on ``path`` with."""
    port = meeting.files.https_port
    connection = http.client.HTTPSConnection(
        "localhost", port, context=ssl._create_unverified_context(), timeout=10
    )
    connection.request(
        "GET",
        path,
        headers={
            "Upgrade": "websocket",
            "Connection": "Upgrade",
            "Sec-WebSocket-Key": base64.b64encode(os.urandom(16)).decode(),
            "Sec-WebSocket-Version": "13",
        },
    )
    status = connection.getresponse().status
    connection.close()
    return status


def test_the_bridge_is_reached_only_with_a_ticket_of_its_tenant(meeting):
    own = meeting.call("POST", "/v1/zenoh/tickets")
    globex = meeting.call(
        "POST", "/v1/zenoh/tickets", key=meeting.call("POST", "/v1/tenants/globex/keys", key=ADMIN_KEY)["key"]
    )
    assert own["path"] == f"/zenoh/{TENANT}/"
    assert _handshake(meeting, f"/zenoh/{TENANT}/?ticket={own['ticket']}") == 101
    assert _handshake(meeting, f"/zenoh/{TENANT}/") == 401
    assert _handshake(meeting, f"/zenoh/{TENANT}/?ticket={own['ticket'][:-2]}00") == 401
    assert _handshake(meeting, f"/zenoh/{TENANT}/?ticket={globex['ticket']}") == 403
    assert (
        _handshake(meeting, f"/zenoh/globex/?ticket={globex['ticket']}") == 404
    )  # no bridge of its own here


def test_the_routers_access_matrix_holds_for_the_page(meeting):
    """What the page's zenoh session may do is what a decoder of its tenant may: receive its
    room, query its models; not publish frames, not announce presence, not reach the admin space."""
    import zenoh

    from transport.config import zenoh_config

    prefix = f"facecodec/{TENANT}/rooms/{ROOM}"
    config = zenoh_config(
        mode="client",
        connect=[meeting.files.router_endpoint],
        config_file=meeting.files.client_configs["service"],
    )
    got: list[bytes] = []
    with zenoh.open(config) as watcher:
        sub = watcher.declare_subscriber(f"{prefix}/probe/params", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.5)
        script = (
            (
                """(async () => {
              const s = window.facecodec.meeting.session;
              const out = {};
              await s.put("PREFIX/probe/params", new Uint8Array([1, 2, 3]));
              const token = await s.liveliness().declareToken("PREFIX/probe/presence").catch((e) => null);
              const replies = async (key, live) => {
                const got = [];
                const rx = live ? await s.liveliness().get(key) : await s.get(key);
                for await (const r of rx) {
                  got.push(String(r.result().keyexpr ? r.result().keyexpr() : "error"));
                }
                return got;
              };
              out.presence = await replies("PREFIX/*/presence", true);
              out.admin = await replies("@/**", false);
              out.bridge = (await s.info()).zid().toString();
              out.model = await replies("facecodec/TENANT/models/demo-a/current", false);
              out.otherTenant = await replies("facecodec/globex/models/demo-a/current", false);
              return out;
            })()"""
            )
            .replace("PREFIX", prefix)
            .replace("TENANT", TENANT)
        )
        result = meeting.page.eval(script)
        time.sleep(0.5)
        seen = [
            str(r.ok.key_expr) for r in watcher.liveliness().get(f"{prefix}/*/presence", timeout=3) if r.ok
        ]
        sub.undeclare()
    assert got == []  # the page cannot publish frames
    assert f"{prefix}/probe/presence" not in seen  # nor announce a speaker (its own session sees it)
    assert result["model"] == [f"facecodec/{TENANT}/models/demo-a/current"]  # it may fetch its models
    assert result["otherTenant"] == []
    # Only the bridge's own session answers its admin space (as a decoder's own session does):
    # nothing of the router's or of any other session. (The admin space writes a zenoh id
    # without its leading zeros, the bridge with them: one id in 16 starts with a zero.)
    answering = {key.split("/")[1].lstrip("0") for key in result["admin"]}
    assert result["admin"] and answering == {result["bridge"].lstrip("0")}, result


def test_the_page_reconnects_after_its_link_drops_and_keeps_its_models(meeting):
    stats = meeting.stats()
    bridge = meeting.supervisor.processes["bridge"]
    assert bridge.proc is not None
    os.kill(bridge.proc.pid, signal.SIGKILL)
    wait_for(
        lambda: meeting.stats().get("reconnects", 0) >= stats.get("reconnects", 0) + 1 or None,
        timeout=60,
        interval=0.5,
    )
    assert meeting.stats()["status"] == "connected"
    # The models are kept by the page: asked again, they come from its cache.
    versions = {s.speaker: s.model_version for s in meeting.bundle().senders}
    pairs = json.dumps(sorted(versions.items()))
    service = "window.facecodec.meeting.service"
    cached = meeting.page.eval(
        f"Promise.all({pairs}.map(([s, v]) => {service}.model(s, v).then((m) => m.cached)))"
    )
    assert cached == [True] * len(versions)
