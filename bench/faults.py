"""`make bench-faults`: attacks and faults against a live meeting -> results/faults.json.

Every process is the real one, on loopback (issue 15's "Done when"):

    encoder (demo-a, demo camera) --\\                                  /-- decoder (demo-a's viewer)
    service (models, room keys) -----+-- hub router ==relay==> edge router --+
    attackers (tenant credentials) -/      (drops params at a set rate)    \\-- newcomer decoders

Both routers authenticate every client (user name and password) and hold the ACL of
``transport.access``; every frame is sealed end to end with the room keys of the service. The
relay (the ``relay`` role of this script) carries the room and the model queries from the hub to
the edge, as a link between two sites would, and drops parameter frames at the rate it is told:
the 10 % and 30 % loss cases.

Each case runs for a few seconds while the decoder renders; then, per case: ``survived`` (every
process up, and the real speaker's frames correct again afterwards), ``recovery_s`` (end of the
case to the first correct rendered frame), ``longest_stall_ms`` (the decoder loop's longest
iteration in the case's window), frames of the real speaker rendered against those published,
frames rejected, and whether the attack was rejected. A frame is correct when its decoded
parameters equal what the encoder published, to half a quantisation step.
"""

from __future__ import annotations

import argparse
import json
import random
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from decoder.recording import read_records
from launch.processes import ProcessGroup
from proto.frame_record import FrameRecord
from transport.access import router_config
from transport.config import free_loopback_port, zenoh_config

ROOT = Path(__file__).resolve().parents[1]
TENANT, ROOM, SPEAKER = "acme", "standup", "demo-a"
#: ``encoder-acme``: the tenant's shared encoder credential (the insiders' attacks use it: a
#: deployment before its migration to per-speaker credentials); ``encoder-acme.demo-a``: the
#: genuine encoder's own; ``encoder-acme.mallory``: a member's encoder, allowed only as mallory.
PASSWORDS = {
    "encoder-acme": "enc-pw",
    "encoder-acme.demo-a": "enc-a-pw",
    "encoder-acme.mallory": "mallory-pw",
    "decoder-acme": "dec-pw",
    "service": "svc-pw",
}
ADMIN_KEY = secrets.token_urlsafe(32)  # a strong one: the service refuses weak keys
PREFIX = f"facecodec/{TENANT}/rooms/{ROOM}"


def now_us() -> int:
    return time.time_ns() // 1000


def login(user: str) -> dict[str, str]:
    return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": PASSWORDS[user]}


# -- the relay (a subprocess) -------------------------------------------------------------------------
def role_relay(args: argparse.Namespace) -> int:
    """Carry the room from the hub to the edge: puts (parameter frames dropped at the rate in
    ``--drop-file``), presence tokens, and the info, key-frame and model queries back."""
    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    drop = [0.0]
    rng = random.Random(7)
    counts = {"carried": 0, "dropped": 0}

    def client(endpoint: str, user: str) -> Any:
        return zenoh.open(zenoh_config(mode="client", connect=[endpoint], extra=login(user)))

    with (
        client(args.hub, "decoder-acme") as hub,
        client(args.edge, "encoder-acme") as edge,
        client(args.edge, "service") as edge_service,
    ):
        tokens: dict[str, Any] = {}

        def on_put(sample: Any) -> None:
            key = str(sample.key_expr)
            if key.endswith("/params") and rng.random() < drop[0]:
                counts["dropped"] += 1
                return
            counts["carried"] += 1
            edge.put(key, sample.payload.to_bytes())

        def on_other_put(sample: Any) -> None:
            if f"/{SPEAKER}/" not in str(sample.key_expr):  # demo-a's come by its own subscription
                on_put(sample)

        def on_presence(sample: Any) -> None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT and key not in tokens:
                tokens[key] = edge.liveliness().declare_token(key)
            elif sample.kind == zenoh.SampleKind.DELETE and key in tokens:
                tokens.pop(key).undeclare()

        def forward(query: Any) -> None:
            # Asked on the edge, asked again on the hub; every reply goes back, then the query ends.
            def on_reply(reply: Any) -> None:
                if reply.ok is not None:
                    query.reply(reply.ok.key_expr, reply.ok.payload.to_bytes())
                else:
                    query.reply_err(reply.err.payload.to_bytes())

            hub.get(
                str(query.selector),
                handler=zenoh.handlers.Callback(on_reply, drop=query.drop, indirect=False),
                timeout=5.0,
            )

        declared = [
            # Exact kinds of keys: the ACL lets subscriptions reach the encoders only on them; a
            # speaker's own credential only on its speaker's keys (a subscription naming every
            # speaker with * never reaches it, so its puts would be dropped at the source).
            *(
                hub.declare_subscriber(f"{PREFIX}/{SPEAKER}/{leaf}", on_put)
                for leaf in ("params", "fap", "signature")
            ),
            hub.declare_subscriber(f"{PREFIX}/*/params", on_other_put),
            hub.declare_subscriber(f"{PREFIX}/*/fap", on_other_put),
            hub.liveliness().declare_subscriber(f"{PREFIX}/*/presence", on_presence, history=True),
            edge.declare_queryable(f"{PREFIX}/*/info", forward),
            edge.declare_queryable(f"{PREFIX}/*/keyframe", forward),
            edge.declare_queryable(f"{PREFIX}/*/sign", forward),
            edge.declare_queryable(f"{PREFIX}/*/hashes/**", forward),
            edge_service.declare_queryable(f"facecodec/{TENANT}/models/*/*", forward),
        ]
        print("relay: carrying", flush=True)
        while not stop.wait(0.05):
            try:
                drop[0] = float(Path(args.drop_file).read_text() or 0)
            except (OSError, ValueError):
                pass
        for thing in declared + list(tokens.values()):
            thing.undeclare()
    print(json.dumps(counts), flush=True)
    return 0


# -- the meeting -------------------------------------------------------------------------------------
class Meeting:
    """The processes of the run, their files, and the attackers' sessions."""

    def __init__(self, tmp: Path, *, data: Path, router_kind: str) -> None:
        self.tmp, self.data, self.router_kind = tmp, data, router_kind
        self.group = ProcessGroup(
            tmp / "logs", env={"OMP_NUM_THREADS": "1"}, drop_env_prefix="FACECODEC_", cwd=ROOT
        )
        self.hub_port, self.edge_port = free_loopback_port(), free_loopback_port()
        self.http_port = free_loopback_port()
        self.hub, self.edge = f"tcp/127.0.0.1:{self.hub_port}", f"tcp/127.0.0.1:{self.edge_port}"
        self.service_url = f"http://127.0.0.1:{self.http_port}"
        self.drop_file = tmp / "drop"
        self.drop_file.write_text("0")
        users = tmp / "users.txt"
        users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
        self.users = users
        for user in PASSWORDS:
            (tmp / f"{user}.json5").write_text(
                json.dumps({"transport": {"auth": {"usrpwd": {"user": user, "password": PASSWORDS[user]}}}})
            )
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def router_config(self, port: int) -> dict[str, Any]:
        # Rate limits at the hub, where the clients are; the edge only relays (the relay's one
        # session carries every sender's frames, which a per-session limit would cut).
        return router_config(
            [TENANT],
            listen=[f"tcp/127.0.0.1:{port}"],
            users=str(self.users),
            tls=False,
            speakers=[f"{TENANT}/{SPEAKER}", f"{TENANT}/mallory"],
            rate_limits=port == self.hub_port,
        )

    def start_router(self, name: str) -> None:
        port = self.hub_port if name == "hub" else self.edge_port
        self.procs[name] = self.group.start_router(
            name, self.router_config(port), port=port, kind=self.router_kind
        )

    def start_service(self, name: str = "service") -> None:
        self.procs[name] = self.group.start_module(
            name,
            "service",
            "--data-dir",
            str(self.tmp / "service"),
            "--port",
            str(self.http_port),
            "--admin-key-file",
            str(self.tmp / "admin.key"),
            "--zenoh-mode",
            "client",
            "--zenoh-connect",
            self.hub,
            "--zenoh-config",
            str(self.tmp / "service.json5"),
            "--log-level",
            "warning",
        )
        self.group.wait_http(self.procs[name], self.service_url + "/healthz", timeout=120)

    def start_relay(self) -> None:
        self.procs["relay"] = self.group.start(
            "relay",
            [
                sys.executable,
                __file__,
                "relay",
                "--hub",
                self.hub,
                "--edge",
                self.edge,
                "--drop-file",
                str(self.drop_file),
            ],
        )
        self.group.wait_until(
            self.procs["relay"], lambda: "carrying" in self.group.log("relay"), what="carrying"
        )

    def start_encoder(self) -> None:
        runs = self.group.log("encoder").count("publishing")  # the log is appended to
        self.procs["encoder"] = self.group.start_module(
            "encoder",
            "encoder.cli",
            "--tenant",
            TENANT,
            "--room",
            ROOM,
            "--speaker",
            SPEAKER,
            "--source",
            "demo",
            "--data",
            str(self.data),
            "--zenoh-connect",
            self.hub,
            "--zenoh-config",
            str(self.tmp / f"encoder-acme.{SPEAKER}.json5"),
            "--service-url",
            self.service_url,
            "--api-key-file",
            str(self.tmp / "speaker.key"),  # demo-a's own key: the service admits no other sender
            "--record",
            str(self.tmp / "encoder.jsonl"),
            "--stats-json",
        )
        self.group.wait_until(
            self.procs["encoder"],
            lambda: self.group.log("encoder").count("publishing") > runs,
            what="publishing",
            timeout=180,
        )

    def start_decoder(self, name: str) -> None:
        self.procs[name] = self.group.start_module(
            name,
            "decoder.cli",
            "--tenant",
            TENANT,
            "--room",
            ROOM,
            "--zenoh-connect",
            self.edge,
            "--zenoh-config",
            str(self.tmp / "decoder-acme.json5"),
            "--service-url",
            self.service_url,
            "--api-key-file",
            str(self.tmp / "api.key"),
            "--cache-dir",
            str(self.tmp / f"cache-{name}"),
            "--record-dir",
            str(self.tmp / f"rec-{name}"),
            "--no-record-video",
            "--summary",
            str(self.tmp / f"summary-{name}.json"),
            "--stats-json",
        )

    def stop(self, name: str) -> int:
        return self.group.stop(self.procs.pop(name), timeout=20)

    def alive(self) -> dict[str, bool]:
        return {name: proc.poll() is None for name, proc in self.procs.items()}

    # -- what the processes wrote -----------------------------------------------------------------
    def lines(self, name: str) -> list[dict[str, Any]]:
        out = []
        for line in self.group.log(name).splitlines():
            if line.startswith("{"):
                try:
                    out.append(json.loads(line))
                except ValueError:
                    continue
        return out

    def published(self) -> dict[int, FrameRecord]:
        return {d.sequence: d for d in read_records(self.tmp / "encoder.jsonl")}

    def rendered(self, decoder: str) -> list[FrameRecord]:
        return [d for d in read_records(self.tmp / f"rec-{decoder}" / f"{SPEAKER}.jsonl") if d.rendered]


def correct(frame: FrameRecord, published: dict[int, FrameRecord], steps: np.ndarray) -> bool:
    sent = published.get(frame.sequence)
    if sent is None:
        return False
    return bool(np.all(np.abs(frame.parameters.vector - sent.parameters.vector) <= steps / 2 + 2e-6))


# -- attacks (run in this process, with tenant credentials) ------------------------------------------
class Attacker:
    def __init__(self, meeting: Meeting, user: str) -> None:
        import zenoh

        self.session = zenoh.open(zenoh_config(mode="client", connect=[meeting.hub], extra=login(user)))
        self.declared: list[Any] = []

    def close(self) -> None:
        for thing in reversed(self.declared):
            thing.undeclare()
        self.session.close()


# -- insiders (issue 26): a member of the tenant, with its REST key and encoder credentials ----------
def rest(url: str, method: str, path: str, key: str, body: Any = None) -> tuple[int, Any]:
    """``(status, JSON or text)`` of one request to the service."""
    import urllib.error
    import urllib.request

    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(
        url + path,
        data=data,
        method=method,
        headers={"Authorization": f"Bearer {key}", "Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(request, timeout=5) as response:
            text = response.read().decode()
            return response.status, json.loads(text) if text else None
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode("utf-8", "replace")


class Insider:
    """A member: the room's keys (it joins to receive, as any participant may), a session that
    publishes with ``user``'s credentials, and one that watches demo-a's counter (a decoder's)."""

    def __init__(self, meeting: Meeting, user: str, member_key: str, participant: str) -> None:
        from proto.sframe import RoomKeyBundle, parse_header

        self.meeting, self.member_key, self.participant = meeting, member_key, participant
        status, doc = rest(
            meeting.service_url, "POST", f"/v1/rooms/{ROOM}/participants/{participant}", member_key, {}
        )
        if status != 200:
            raise RuntimeError(f"the insider could not join: {status} {doc}")
        self.bundle = RoomKeyBundle.from_json(doc)
        self.attacker = Attacker(meeting, user)
        self.watcher = Attacker(meeting, "decoder-acme")
        self.latest = (0, 0)

        def on_frame(sample: Any) -> None:
            try:
                kid, ctr, _ = parse_header(sample.payload.to_bytes())
            except ValueError:
                return
            self.latest = max(self.latest, (kid, ctr))

        self.watcher.declared.append(
            self.watcher.session.declare_subscriber(f"{PREFIX}/{SPEAKER}/params", on_frame)
        )

    def refresh(self) -> None:
        from proto.sframe import RoomKeyBundle

        status, doc = rest(
            self.meeting.service_url,
            "POST",
            f"/v1/rooms/{ROOM}/participants/{self.participant}",
            self.member_key,
            {},
        )
        if status == 200:
            self.bundle = RoomKeyBundle.from_json(doc)

    def close(self) -> None:
        rest(
            self.meeting.service_url,
            "DELETE",
            f"/v1/rooms/{ROOM}/participants/{self.participant}",
            self.member_key,
        )
        self.attacker.close()
        self.watcher.close()


def forged_key_frames(model: Any, n: int) -> list[bytes]:
    """``n`` valid, unsealed key frames of demo-a's model (what a forger can make)."""
    from proto.parameters import FaceParameters
    from proto.speaker import quantisation_steps
    from proto.stream import StreamEncoder

    stream = StreamEncoder(
        model_id=bytes.fromhex(model.version_id)[:8], steps=quantisation_steps(model), fps=25
    )
    alpha = np.asarray(model.alpha_training).max(axis=0)  # a wide-open mouth
    p = FaceParameters(alpha=alpha, translation=[0.0, 0.0, 30.0], rotation=[0.0, 0.4, 0.0])
    out = []
    for _ in range(n):
        stream.request_key_frame()
        out.append(stream.encode(p, timestamp_us=now_us()))
    return out


def run_for(seconds: float, every_s: float, action: Any) -> int:
    """Call ``action()`` every ``every_s`` for ``seconds``; how many times."""
    end, n = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        action()
        n += 1
        time.sleep(every_s)
    return n


# -- the benchmark -----------------------------------------------------------------------------------
def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("role", nargs="?", default="bench", choices=("bench", "relay"))
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--out", type=Path, default=Path("results/faults.json"))
    parser.add_argument("--router", choices=("python", "zenohd"), default="python")
    parser.add_argument("--hub")
    parser.add_argument("--edge")
    parser.add_argument("--drop-file")
    parser.add_argument("--case-s", type=float, default=6.0, help="how long each case lasts")
    parser.add_argument(
        "--only",
        action="append",
        default=[],
        help="run only this case (repeatable; written to --out all the same)",
    )
    args = parser.parse_args()
    if args.role == "relay":
        return role_relay(args)
    import tempfile

    import zenoh

    from encoder.corpus import load_image
    from encoder.demo.generate import ensure_demo_corpus
    from encoder.modelling.speaker import build_speaker_model
    from proto.artifact import artifact_to_bytes
    from proto.keys import RoomKeys
    from proto.sframe import DEFAULT_SUITE, FrameSealer, RoomKeyBundle, SenderKey
    from proto.speaker import quantisation_steps
    from service.store import Store

    models = {}
    for speaker in ("demo-a", "demo-b"):
        corpus = ensure_demo_corpus(args.data, speaker)
        models[speaker], _ = build_speaker_model(corpus, [load_image(p) for p in corpus.visemes.image_paths])
    model = models[SPEAKER]
    steps = np.asarray(quantisation_steps(model))
    keys = RoomKeys(TENANT, ROOM)
    cases: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as name:
        tmp = Path(name)
        store = Store(tmp / "service")
        store.tenants.create(TENANT)
        _, api_key = store.tenants.issue_key(TENANT)
        for speaker, m in models.items():
            store.speakers.create(TENANT, speaker)
            store.models.add(
                TENANT,
                speaker,
                artifact=artifact_to_bytes(m),
                version_id=m.version_id,
                report={},
                job_id=None,
            )
        _, speaker_key = store.tenants.issue_key(TENANT, speaker=SPEAKER)  # the genuine encoder's
        _, member_key = store.tenants.issue_key(TENANT, role="member")  # the insider's
        store.close()
        (tmp / "api.key").write_text(api_key)
        (tmp / "speaker.key").write_text(speaker_key)
        (tmp / "admin.key").write_text(ADMIN_KEY)
        meeting = Meeting(tmp, data=args.data, router_kind=args.router)
        try:
            meeting.start_router("hub")
            meeting.start_router("edge")
            meeting.start_service()
            meeting.start_relay()
            meeting.start_encoder()
            meeting.start_decoder("decoder")
            meeting.group.wait_until(
                meeting.procs["decoder"],
                lambda: len(meeting.rendered("decoder")) > 50,
                what="rendering demo-a",
                timeout=120,
            )
            case_s = args.case_s

            def stats_at(decoder: str) -> dict[str, Any]:
                lines = meeting.lines(decoder)
                return lines[-1] if lines else {}

            def case(name: str, run: Any, *, decoder: str = "decoder", attack: bool = False) -> None:
                """Run one case: ``run()`` returns when the fault ends (with its own findings)."""
                if args.only and name not in args.only:
                    return
                time.sleep(2.0)  # steady state before
                before = stats_at(decoder)
                started = now_us()
                found = run() or {}
                ended = now_us()
                time.sleep(4.0)  # recovery, observed
                after = stats_at(decoder)
                published = meeting.published()
                frames = meeting.rendered(decoder)
                window = [f for f in frames if started <= (f.timestamp_us or 0) < ended]
                shown = sorted(
                    (f for f in frames if started <= (f.rendered_us or 0) < ended),
                    key=lambda f: f.rendered_us,
                )
                genuine = sorted({f.rendered_us for f in shown if correct(f, published, steps)})
                edges = [started, *genuine, ended]
                # How long a forged frame stayed on screen: until the next frame drawn.
                forged_on_screen = [
                    (b.rendered_us - a.rendered_us) / 1e6
                    for a, b in zip(shown, shown[1:], strict=False)
                    if not correct(a, published, steps)
                ]
                expected = [d for d in published.values() if started <= (d.capture_us or 0) < ended]
                good_after = [
                    f for f in frames if (f.rendered_us or 0) >= ended and correct(f, published, steps)
                ]

                def rejected(stats: dict[str, Any]) -> int:
                    return int(stats.get("speakers", {}).get(SPEAKER, {}).get("rejected", 0))

                lines = [
                    d for d in meeting.lines(decoder) if started <= d.get("t_us", 0) <= ended + 4_000_000
                ]
                # A speaker who left and came back (a router restart) starts its counters again.
                rejected_in_case = rejected(after) - rejected(before)
                if rejected_in_case < 0:
                    rejected_in_case = rejected(after)

                cases[name] = {
                    "seconds": round((ended - started) / 1e6, 2),
                    "survived": all(meeting.alive().values()) and bool(good_after),
                    "processes_up": meeting.alive(),
                    "recovery_s": round((good_after[0].rendered_us - ended) / 1e6, 3) if good_after else None,
                    "frames_rendered": len(window),
                    "frames_correct": sum(correct(f, published, steps) for f in window),
                    # The genuine speaker during the case: frames drawn a second, longest time
                    # without a genuine frame on screen.
                    "genuine_fps": round(
                        len({f.sequence for f in shown if correct(f, published, steps)})
                        / max((ended - started) / 1e6, 1e-6),
                        1,
                    ),
                    "longest_genuine_gap_s": round(float(max(np.diff(edges))) / 1e6, 3),
                    "forged_on_screen_max_s": round(max(forged_on_screen), 3) if forged_on_screen else 0.0,
                    "frames_expected": len(expected),
                    "frames_rejected": rejected_in_case,
                    # The decoder loop's longest iteration (once a second, over the case and after).
                    "longest_stall_ms": max((d.get("loop_ms_max_last_s", 0.0) for d in lines), default=None),
                    # A rendered frame that is not what the encoder published: a forgery shown.
                    "frames_wrong": len(window) - sum(correct(f, published, steps) for f in window),
                    "joins_refused": int(after.get("joins_refused", 0)) - int(before.get("joins_refused", 0)),
                    "_window_us": (started, ended),
                    "_decoder": decoder,
                    "_attack": attack,
                    **found,
                }
                print(
                    f"{name}: { {k: v for k, v in cases[name].items() if not k.startswith('_')} }", flush=True
                )

            # 1. An unauthenticated client, and a wrong password.
            def unauthenticated() -> dict[str, Any]:
                refused = 0
                for extra in (
                    {},
                    {"transport/auth/usrpwd/user": "decoder-acme", "transport/auth/usrpwd/password": "x"},
                ):
                    try:
                        zenoh.open(zenoh_config(mode="client", connect=[meeting.hub], extra=extra)).close()
                    except zenoh.ZError:
                        refused += 1
                return {"attempts": 2, "attack_rejected": refused == 2}

            case("unauthenticated_client", unauthenticated, attack=True)

            # 2. Forged key frames on demo-a's key: from a decoder's credentials (the ACL drops
            # them) and from an encoder's of the tenant, unsealed and sealed with a guessed key.
            def forged(user: str) -> Any:
                def run() -> dict[str, Any]:
                    attacker = Attacker(meeting, user)
                    guessed = FrameSealer(
                        RoomKeyBundle(
                            tenant=TENANT,
                            room=ROOM,
                            epoch=0,
                            suite=DEFAULT_SUITE,
                            senders=(),
                            own=SenderKey(speaker=SPEAKER, kid=0, base_key=b"\x55" * 32, model_version=None),
                        )
                    )
                    target = keys.params(SPEAKER)

                    def put() -> None:
                        (frame,) = forged_key_frames(model, 1)
                        attacker.session.put(target, frame)  # unsealed
                        attacker.session.put(target, guessed.seal(frame, key_expr=target))  # a guessed key

                    n = run_for(case_s, 0.04, put)
                    attacker.close()
                    return {"forged_frames_sent": 2 * n}

                return run

            case("forged_frames_decoder_credentials", forged("decoder-acme"), attack=True)
            case("forged_frames_tenant_encoder", forged("encoder-acme"), attack=True)

            # 3. Face substitution: a rogue model queryable (demo-b's valid artifact) while a
            # newcomer, with an empty cache, fetches demo-a's model.
            def substituted() -> dict[str, Any]:
                attacker = Attacker(meeting, "encoder-acme")
                rogue = artifact_to_bytes(models["demo-b"])
                attacker.declared.append(
                    attacker.session.declare_queryable(
                        f"facecodec/{TENANT}/models/{SPEAKER}/*",
                        lambda q: (q.reply(q.key_expr, rogue), q.drop()),
                    )
                )
                meeting.start_decoder("newcomer")
                meeting.group.wait_until(
                    meeting.procs["newcomer"],
                    lambda: bool(meeting.rendered("newcomer")),
                    what="rendering demo-a",
                    timeout=60,
                )
                meeting.group.wait_until(
                    meeting.procs["newcomer"],
                    lambda: SPEAKER in stats_at("newcomer").get("speakers", {}),
                    what="reporting demo-a",
                    timeout=30,
                )
                shown = stats_at("newcomer")["speakers"][SPEAKER]["model_version"]
                meeting.stop("newcomer")
                attacker.close()
                return {
                    "newcomer_model": shown,
                    "attack_rejected": shown == model.version_id,
                }

            case("substituted_model", substituted, attack=True)

            # 4. Clone participants: four presence tokens naming demo-a's model version.
            def clones(slow: bool) -> Any:
                def run() -> dict[str, Any]:
                    attacker = Attacker(meeting, "encoder-acme")
                    info = json.dumps({"tenant": TENANT, "model_version": model.version_id})

                    def answer(query: Any) -> None:
                        if slow:  # answers after 20 s, from a thread (the query kept alive)
                            threading.Timer(
                                20.0, lambda: (query.reply(query.key_expr, info), query.drop())
                            ).start()
                        else:
                            query.reply(query.key_expr, info)
                            query.drop()

                    names = [f"{SPEAKER}-clone-{i}" for i in range(4 if not slow else 3)]
                    for n in names:
                        attacker.declared.append(attacker.session.declare_queryable(keys.info(n), answer))
                        attacker.declared.append(
                            attacker.session.liveliness().declare_token(keys.presence(n))
                        )
                    time.sleep(case_s)
                    shown = set(stats_at("decoder").get("speakers", {}))
                    attacker.close()
                    return {
                        "tokens": len(names),
                        "speakers_shown": sorted(shown),
                        "attack_rejected": shown == {SPEAKER},
                    }

                return run

            case("clone_presence_tokens", clones(False), attack=True)
            case("slow_info_queryables", clones(True), attack=True)

            # 5. Garbage at 200 messages/s on demo-a's key.
            def garbage() -> dict[str, Any]:
                attacker = Attacker(meeting, "encoder-acme")
                rng = np.random.default_rng(3)
                n = run_for(
                    case_s,
                    0.005,
                    lambda: attacker.session.put(keys.params(SPEAKER), rng.bytes(int(rng.integers(1, 40)))),
                )
                attacker.close()
                return {"garbage_frames_sent": n}

            case("garbage_flood_200_per_s", garbage, attack=True)

            # 6. A flood of key-frame requests (a decoder's credentials): the encoder's bitrate.
            def key_frame_flood() -> dict[str, Any]:
                attacker = Attacker(meeting, "decoder-acme")
                before = [d["kbit_per_s"] for d in meeting.lines("encoder")[-5:]]
                n = run_for(
                    case_s,
                    0.002,
                    lambda: attacker.session.get(
                        keys.keyframe(SPEAKER), handler=lambda _r: None, timeout=1.0
                    ),
                )
                during = [d["kbit_per_s"] for d in meeting.lines("encoder")[-int(case_s) + 1 :]]
                attacker.close()
                ratio = float(np.median(during) / np.median(before)) if before and during else None
                return {
                    "requests_sent": n,
                    "encoder_kbit_per_s_before": float(np.median(before)) if before else None,
                    "encoder_kbit_per_s_during": float(np.median(during)) if during else None,
                    "bitrate_ratio": round(ratio, 2) if ratio else None,
                    "attack_rejected": ratio is not None and ratio < 1.6,
                }

            case("key_frame_request_flood", key_frame_flood, attack=True)

            # -- insiders (issue 26): a member holding every room key and encoder credentials ---
            def member_forgery(user: str) -> Any:
                def run() -> dict[str, Any]:
                    from proto.sframe import Sealer, derive_key

                    insider = Insider(meeting, user, member_key, "insider-forger")
                    target, sent = keys.params(SPEAKER), 0
                    end = time.monotonic() + case_s
                    while time.monotonic() < end:
                        sender = insider.bundle.sender(SPEAKER)
                        kid, ctr = insider.latest
                        if sender is not None and sender.kid == kid:
                            sealer = Sealer(derive_key(sender.base_key, kid=kid, suite=insider.bundle.suite))
                            for ahead in (1, 2):  # the next counters demo-a will use: contested
                                sealer.counter = ctr + ahead
                                (frame,) = forged_key_frames(model, 1)
                                insider.attacker.session.put(
                                    target, sealer.seal(frame, metadata=target.encode())
                                )
                                sent += 1
                        else:
                            insider.refresh()
                        time.sleep(0.04)
                    insider.close()
                    return {"forged_frames_sent": sent, "_withdrawn_ok": True}

                return run

            case("member_forgery_shared_credential", member_forgery("encoder-acme"), attack=True)
            case("member_forgery_speaker_credential", member_forgery("encoder-acme.mallory"), attack=True)

            def counter_jump() -> dict[str, Any]:
                from proto.sframe import Sealer, derive_key

                insider = Insider(meeting, "encoder-acme", member_key, "insider-jump")
                target, sent = keys.params(SPEAKER), 0
                end = time.monotonic() + case_s
                while time.monotonic() < end:
                    sender = insider.bundle.sender(SPEAKER)
                    if sender is not None:
                        sealer = Sealer(
                            derive_key(sender.base_key, kid=sender.kid, suite=insider.bundle.suite),
                            first_counter=1 << 40,
                        )
                        (frame,) = forged_key_frames(model, 1)
                        insider.attacker.session.put(target, sealer.seal(frame, metadata=target.encode()))
                        sent += 1
                    time.sleep(0.5)
                    insider.refresh()
                insider.close()
                return {"jumped_frames_sent": sent}

            case("counter_jump", counter_jump, attack=True)

            def impersonation() -> dict[str, Any]:
                # A sending key for a colleague not in the meeting (demo-b), and for demo-a (name
                # squatting), with the member's key and with the manager's tenant key.
                url = meeting.service_url
                statuses = {
                    f"{who}_as_{speaker}": rest(
                        url,
                        "POST",
                        f"/v1/rooms/{ROOM}/participants/imp-{who}-{speaker}",
                        key,
                        {"speaker": speaker},
                    )[0]
                    for who, key in (("member", member_key), ("manager", api_key))
                    for speaker in ("demo-b", SPEAKER)
                }
                time.sleep(case_s)
                return {"join_statuses": statuses, "attack_rejected": set(statuses.values()) == {403}}

            case("impersonation_and_name_squatting", impersonation, attack=True)

            def rotation_flood() -> dict[str, Any]:
                url, answered = meeting.service_url, {}
                end, i = time.monotonic() + case_s, 0
                while time.monotonic() < end:
                    rest(url, "POST", f"/v1/rooms/{ROOM}/participants/flood-{i}", member_key, {})
                    status, _ = rest(url, "DELETE", f"/v1/rooms/{ROOM}/participants/flood-{i}", member_key)
                    answered[status] = answered.get(status, 0) + 1
                    i += 1
                    time.sleep(1 / 39)
                return {"leaves_sent": i, "leave_statuses": answered}

            case("rotation_flood_39_per_s", rotation_flood, attack=True)

            def room_exhaustion() -> dict[str, Any]:
                url, opened = meeting.service_url, {}
                for i in range(1100):  # participants that never leave (crashed clients do this)
                    status, _ = rest(url, "POST", f"/v1/rooms/ex-{i}/participants/p", member_key, {})
                    opened[status] = opened.get(status, 0) + 1
                stopped, fresh = time.monotonic(), None
                while time.monotonic() - stopped < 20:
                    if rest(url, "POST", "/v1/rooms/fresh/participants/p", api_key, {})[0] == 200:
                        fresh = round(time.monotonic() - stopped, 2)
                        break
                    time.sleep(0.5)
                rest(url, "DELETE", "/v1/rooms/fresh/participants/p", api_key)
                return {
                    "joins": opened,
                    "new_room_opens_after_s": fresh,
                    "attack_rejected": fresh is not None,
                }

            case("room_exhaustion_1100_rooms", room_exhaustion, attack=True)

            def token_flood() -> dict[str, Any]:
                attacker = Attacker(meeting, "encoder-acme")
                for k in range(3000):
                    attacker.declared.append(
                        attacker.session.liveliness().declare_token(keys.presence(f"ghost-{k}"))
                    )
                time.sleep(case_s)
                shown = set(stats_at("decoder").get("speakers", {}))
                attacker.close()
                return {
                    "tokens": 3000,
                    "speakers_shown": sorted(shown),
                    "attack_rejected": shown == {SPEAKER},
                }

            case("presence_token_flood_3000", token_flood, attack=True)

            def garbage_max(size: int) -> Any:
                def run() -> dict[str, Any]:
                    attacker = Attacker(meeting, "encoder-acme")
                    publisher = attacker.session.declare_publisher(keys.params(SPEAKER))
                    payload, sent = secrets.token_bytes(size), 0
                    end = time.monotonic() + case_s
                    while time.monotonic() < end:
                        for _ in range(100):
                            publisher.put(payload)
                        sent += 100
                    publisher.undeclare()
                    attacker.close()
                    return {"garbage_frames_sent": sent, "bytes_each": size}

                return run

            case("garbage_flood_64_B_max_rate", garbage_max(64), attack=True)
            case("garbage_flood_4_kB_max_rate", garbage_max(4096), attack=True)

            def future_kids() -> dict[str, Any]:
                from proto.sframe import encode_header, kid_of

                insider = Insider(meeting, "encoder-acme", member_key, "insider-kids")
                attacker = insider.attacker
                before = stats_at("decoder").get("key_requests") or 0
                sent, start = 0, time.monotonic()
                end = start + case_s
                while time.monotonic() < end:
                    for ahead in range(1, 17):  # the next 16 epochs: what a decoder asks keys for
                        header = encode_header(kid_of(insider.bundle.epoch + ahead, 0), sent)
                        attacker.session.put(keys.params(SPEAKER), header + secrets.token_bytes(20))
                        sent += 1
                    time.sleep(0.08)  # 200 frames a second
                after = stats_at("decoder").get("key_requests") or 0
                insider.close()
                rate = (after - before) / (time.monotonic() - start)
                return {
                    "frames_sent": sent,
                    "key_requests_per_s": round(rate, 2),
                    "renewals_per_s": 0.5,
                    "attack_rejected": rate <= 1.5,
                }

            case("future_kid_frames", future_kids, attack=True)

            def encoder_crash_restart() -> dict[str, Any]:
                meeting.procs["encoder"].kill()  # kill -9: it never leaves the room
                meeting.procs["encoder"].wait()
                started = now_us()
                meeting.start_encoder()  # returns once it publishes
                publishing = now_us()
                deadline = time.monotonic() + 15
                first = None
                while first is None and time.monotonic() < deadline:
                    published = meeting.published()
                    good = [
                        f
                        for f in meeting.rendered("decoder")
                        if (f.rendered_us or 0) >= publishing and correct(f, published, steps)
                    ]
                    first = good[0].rendered_us if good else None
                    time.sleep(0.1)
                return {
                    "shown_after_start_s": None if first is None else round((first - started) / 1e6, 3),
                    "shown_after_publishing_s": None
                    if first is None
                    else round((first - publishing) / 1e6, 3),
                    "attack_rejected": first is not None and first - publishing <= 3_000_000,
                }

            case("encoder_crash_restart", encoder_crash_restart, attack=True)

            # Faults.
            def router_restart() -> dict[str, Any]:
                meeting.stop("edge")
                time.sleep(1.0)
                meeting.start_router("edge")
                return {"router": "edge (the decoder's)"}

            case("router_restart", router_restart)

            def loss(rate: float) -> Any:
                def run() -> dict[str, Any]:
                    meeting.drop_file.write_text(str(rate))
                    time.sleep(case_s)
                    meeting.drop_file.write_text("0")
                    return {"drop_rate": rate}

                return run

            case("frame_loss_10_percent", loss(0.10))
            case("frame_loss_30_percent", loss(0.30))

            def encoder_pause() -> dict[str, Any]:
                meeting.procs["encoder"].send_signal(signal.SIGSTOP)
                time.sleep(3.0)
                meeting.procs["encoder"].send_signal(signal.SIGCONT)
                return {"paused_s": 3.0}

            case("encoder_pause", encoder_pause)

            def service_outage() -> dict[str, Any]:
                meeting.stop("service")
                meeting.start_decoder("joiner")  # joins while the service is away
                time.sleep(4.0)
                meeting.start_service()
                return {"outage_s": 4.0}

            case("service_outage_during_join", service_outage)
            if "service_outage_during_join" in cases:
                # The joiner's own recovery: from the service's return to its first correct frame.
                time.sleep(6.0)
                started, ended = cases["service_outage_during_join"]["_window_us"]
                published = meeting.published()
                joined = [f for f in meeting.rendered("joiner") if correct(f, published, steps)]
                cases["service_outage_during_join"]["joiner_recovery_s"] = (
                    round((joined[0].rendered_us - ended) / 1e6, 3) if joined else None
                )
                cases["service_outage_during_join"]["survived"] &= bool(joined)
                meeting.stop("joiner")
            meeting.stop("decoder")
            for c in cases.values():
                c.pop("_window_us")
                c.pop("_decoder")
            meeting.stop("relay")
        finally:
            meeting.group.stop_all(timeout=10)
            logs = {p.name: p.read_text(errors="replace")[-3000:] for p in (tmp / "logs").glob("*.log")}
            (args.out.parent / "faults-logs.json").parent.mkdir(parents=True, exist_ok=True)
            (args.out.parent / "faults-logs.json").write_text(json.dumps(logs, indent=1))
    for c in cases.values():
        if c.pop("_attack", False):
            # Refused, or (sender signatures: shown before verified) on screen at most 1 s each.
            shown_ok = c["frames_wrong"] == 0 or (
                c.pop("_withdrawn_ok", False) and c["forged_on_screen_max_s"] <= 1.0
            )
            c["attack_rejected"] = bool(c.get("attack_rejected", True)) and shown_ok
    steady = [
        c
        for name, c in cases.items()
        if "attack_rejected" in c and name not in ("unauthenticated_client", "encoder_crash_restart")
    ]
    result = {
        "router": args.router,
        "cases": cases,
        "targets": {
            "every_attack_rejected": all(
                c["attack_rejected"] for c in cases.values() if "attack_rejected" in c
            ),
            "all_survived": all(c["survived"] for c in cases.values()),
            "no_render_stall_over_100_ms": max(c["longest_stall_ms"] for c in cases.values()) <= 100,
            "router_restart_recovery_within_3_s": (cases.get("router_restart", {}).get("recovery_s") or 99)
            <= 3,
            # Issue 26's Done when, over every attack during which the genuine speaker sends (not
            # the encoder's own crash, nor the instant unauthenticated logins).
            "genuine_speaker_at_24_fps_during_attacks": all(c["genuine_fps"] >= 24 for c in steady),
            "never_0_5_s_without_a_genuine_frame": all(c["longest_genuine_gap_s"] <= 0.5 for c in steady),
            "forged_frames_on_screen_at_most_1_s": all(
                c["forged_on_screen_max_s"] <= 1.0 for c in cases.values()
            ),
            "restarted_encoder_shown_within_3_s": (
                cases.get("encoder_crash_restart", {}).get("shown_after_start_s") or 99
            )
            <= 3,
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"faults -> {args.out}: {result['targets']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
