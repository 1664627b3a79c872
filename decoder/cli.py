"""``facecodec-decoder``: join a meeting room and re-synthesise every speaker's delegate.

Examples::

    facecodec-decoder --tenant acme --room standup --connect tcp/127.0.0.1:7447 --http-port 8760
    facecodec-decoder --tenant acme --room standup --connect tcp/127.0.0.1:7447 --video m.mp4 --duration 10
    facecodec-decoder play-fap --model-file alice.fcmodel --fap talk.fap --video talk.mp4

Outputs (any combination): ``--video`` the meeting layout (one tile per speaker), ``--record-dir``
one delegate video and one JSON line per rendered frame for each speaker, ``--snapshot-dir`` PNG
snapshots, ``--http-port`` the live view in a browser. Glass-to-glass latency per frame is the
time from the capture timestamp in the frame to the end of its rendering. Statistics once a second
on stderr; ``--summary`` writes the totals as JSON at the end. SIGINT/SIGTERM: clean exit 0.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from decoder.delegate import DelegateBuilder, DelegateRenderer
from decoder.geometry import neutral_posture
from decoder.layout import CANVAS, VideoFile, VideoWriteError, compose, render_downscale
from decoder.meeting import Meeting, RemoteSpeaker, received_now_us
from decoder.models import ModelCache
from decoder.transport import zenoh_config
from proto.keys import RoomKeys, check_name
from proto.parameters import FaceParameters
from proto.sframe import RoomKeyring
from transport.room_keys import (
    RoomKeysUnavailableError,
    RoomKeyWatcher,
    add_room_key_arguments,
    room_key_client,
)


def _percentile(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


#: A speaker's batch of frames longer than this means the decoder fell behind: only the newest is
#: rendered (the others are counted as skipped); shorter batches are rendered frame by frame.
MAX_BATCH_RENDERED = 2
#: A loop iteration longer than this is a render stall (recorded in the summary).
STALL_MS = 50.0


class SpeakerOutput:
    """Per-speaker state of the render loop: renderer, statistics, recordings."""

    def __init__(
        self,
        spk: RemoteSpeaker,
        record_dir: Path | None,
        fps: float,
        *,
        builder: DelegateBuilder,
        downscale: int = 1,
        record_video: bool = True,
    ) -> None:
        self.name = spk.name
        self.model = spk.model
        self._builder = builder
        #: None until the builder has made it (frames decoded meanwhile are not drawn).
        self.renderer: DelegateRenderer | None = None
        self.downscale = downscale
        builder.request(spk.name, spk.model, downscale=downscale)
        self.latency_ms: list[float] = []
        self.rendered = 0
        self.skipped = 0  # frames superseded in a late batch (the decoder fell behind)
        self.held = 0  # frames the encoder sent as held (confidence 0: it lost the face)
        self.first_us: int | None = None
        self.video: VideoFile | None = None
        self.log: TextIO | None = None
        if record_dir is not None:
            # A speaker who leaves and comes back gets a new video (name-1.mp4, ...); the
            # per-frame log is appended to, one JSON line per decoded frame.
            if record_video:
                path, n = record_dir / f"{spk.name}.mp4", 0
                while path.exists():
                    n += 1
                    path = record_dir / f"{spk.name}-{n}.mp4"
                self.video = VideoFile(path, fps=fps)
            self.log = open(record_dir / f"{spk.name}.jsonl", "a", encoding="utf-8", buffering=1)  # noqa: SIM115

    def rescale(self, downscale: int) -> None:
        """Render at another downscale once the builder has made that renderer (the layout's
        tiles changed size); the current one draws until then."""
        if downscale != self.downscale:
            self.downscale = downscale
            self._builder.request(self.name, self.model, downscale=downscale)

    def take(self, renderer: DelegateRenderer) -> None:
        """The renderer the builder made for this output."""
        if self.renderer is not None:
            self.renderer.close()
        self.renderer = renderer

    def close(self) -> None:
        self._builder.cancel(self.name)
        if self.renderer is not None:
            self.renderer.close()
        if self.video is not None:
            self.video.close()
        if self.log is not None:
            self.log.close()


def run_room(args: argparse.Namespace, stop: threading.Event) -> int:
    import zenoh

    keys = RoomKeys(args.tenant, args.room)
    try:
        conf = zenoh_config(
            mode=args.mode, connect=args.connect, listen=args.listen, config_file=args.zenoh_config
        )
        keys_client = room_key_client(args, tenant=args.tenant, room=args.room, role="dec", speaker=None)
    except ValueError as exc:
        print(f"facecodec-decoder: {exc}", file=sys.stderr)
        return 2
    keyring: RoomKeyring | None = None
    if keys_client is not None:
        try:
            keyring = RoomKeyring(keys_client.join())
        except RoomKeysUnavailableError as exc:
            # Nothing is shown until the keys come (the watcher asks every 2 s): a decoder started
            # while the service is away joins when it is back.
            print(f"facecodec-decoder: room keys: {exc}; trying again every 2 s", file=sys.stderr)
            keyring = RoomKeyring()
    watcher: RoomKeyWatcher | None = None
    record_dir: Path | None = args.record_dir
    if record_dir is not None:
        record_dir.mkdir(parents=True, exist_ok=True)
    outputs: dict[str, SpeakerOutput] = {}
    tiles: dict[str, NDArray[np.uint8]] = {}
    held: set[str] = set()  # speakers whose newest frame is held (shown marked)
    left: dict[str, dict[str, Any]] = {}
    summary_speakers: dict[str, dict[str, Any]] = {}

    def say(message: str) -> None:
        print(f"facecodec-decoder [{args.room}]: {message}", file=sys.stderr, flush=True)

    def speaker_summary(spk: RemoteSpeaker, out: SpeakerOutput) -> dict[str, Any]:
        seconds = max((received_now_us() - (out.first_us or received_now_us())) / 1e6, 1e-9)
        first = None if spk.first_frame_us is None else round((spk.first_frame_us - spk.joined_us) / 1000, 1)
        return {
            "frames_rendered": out.rendered,
            "frames_skipped": out.skipped,
            "frames_held": out.held,
            "latency_ms_p50": _percentile(out.latency_ms, 50),
            "latency_ms_p99": _percentile(out.latency_ms, 99),
            "frames_received": spk.received,
            "frames_decoded": spk.frames_decoded,
            "frames_lost": spk.decoder.frames_lost + spk.frames_dropped_by_ring,
            "frames_rejected": spk.malformed + spk.unsealed + spk.wrong_model,
            "kbit_per_s": round(8 * spk.bytes_received / seconds / 1000, 3),
            "first_frame_after_join_ms": first,
        }

    def downscale_for(model: Any, n: int) -> int:
        # Per-speaker videos are checked against renders at the model's resolution.
        if record_dir is not None and args.record_video:
            return 1
        size = (model.intrinsics.width, model.intrinsics.height)
        return render_downscale(n, source=size, canvas=args.video_size)

    def on_join(spk: RemoteSpeaker) -> None:
        say(f"{spk.name} joined (model {spk.model.version_id[:12]})")
        downscale = downscale_for(spk.model, len(outputs) + 1)
        outputs[spk.name] = SpeakerOutput(
            spk, record_dir, args.fps, builder=builder, downscale=downscale, record_video=args.record_video
        )

    def on_leave(spk: RemoteSpeaker) -> None:
        say(f"{spk.name} left")
        out = outputs.pop(spk.name, None)
        tiles.pop(spk.name, None)
        held.discard(spk.name)
        if out is not None:
            left[spk.name] = speaker_summary(spk, out)
            out.close()

    cache = ModelCache(args.cache_dir)
    builder = DelegateBuilder()
    meeting_video = VideoFile(args.video, fps=args.fps) if args.video else None
    view = None
    if args.http_port is not None:
        from decoder.liveview import LiveView

        view = LiveView(port=args.http_port, room=args.room)
        say(f"live view on {view.url}")
    if args.snapshot_dir is not None:
        args.snapshot_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    rendered_total = 0
    loop_ms_max = 0.0
    #: Loop iterations (the time between two waits for frames) longer than STALL_MS: (end, ms).
    stalls: list[tuple[int, float]] = []
    render_ms: list[float] = []
    latency_ms: list[float] = []  # every rendered frame of every speaker
    with zenoh.open(conf) as session:
        meeting = Meeting(
            session,
            keys,
            cache=cache,
            ring_size=args.ring,
            on_join=on_join,
            on_leave=on_leave,
            keyring=keyring,
        )
        if keys_client is not None:
            watcher = RoomKeyWatcher(
                keys_client, on_bundle=meeting.offer_keys, first=keyring.bundle if keyring else None
            )
            meeting.on_newer_epoch = watcher.refresh_now
            watcher.start()
            say(f"room keys: epoch {keyring.epoch if keyring else '?'}; only sealed frames are shown")
        meeting.start()
        # Long-lived objects (modules, session) out of the cyclic collector's full passes, which
        # otherwise stall the render loop now and then; delegates made later are few.
        gc.freeze()
        say("joined; waiting for speakers")
        period = 1.0 / args.fps
        next_video = time.monotonic()
        next_snapshot = time.monotonic()
        last_stats = time.monotonic()
        layout_dirty = True
        last_compose = 0.0
        composite = compose({}, canvas=args.video_size)
        try:
            while not stop.is_set():
                now = iteration_started = time.monotonic()
                if args.duration is not None and now - started >= args.duration:
                    break
                for name, renderer in builder.ready():
                    if name in outputs:
                        outputs[name].take(renderer)
                    else:
                        renderer.close()  # left meanwhile
                before = set(meeting.speakers)
                updates = meeting.pump()
                if set(meeting.speakers) != before:
                    layout_dirty = True
                    for out in outputs.values():  # tiles changed size: render at theirs
                        out.rescale(downscale_for(out.model, len(outputs)))
                # Every frame is rendered while the decoder keeps up; a longer batch means it fell
                # behind, and only the newest is (the others are superseded).
                work: dict[str, list[tuple[Any, int]]] = {}
                for name, frames in updates.items():
                    if frames and name in outputs and outputs[name].renderer is None:
                        outputs[name].skipped += len(frames)  # its delegate is still being built
                    elif frames and name in outputs:
                        work[name] = frames if len(frames) <= MAX_BATCH_RENDERED else frames[-1:]
                        outputs[name].skipped += len(frames) - len(work[name])
                rendered_us: dict[int, tuple[int, float]] = {}
                for round_ in range(max((len(w) for w in work.values()), default=0)):
                    # Draw every speaker's frame of this round, then read them back: each
                    # renderer's commands are flushed when its context is left, so the
                    # rasteriser draws one delegate while the next is prepared.
                    batch = [(name, w[round_][0]) for name, w in work.items() if round_ < len(w)]
                    t0 = time.perf_counter()
                    for name, frame in batch:
                        drawing = outputs[name].renderer
                        assert drawing is not None  # work holds only speakers with a renderer
                        drawing.draw(frame.parameters)
                    for name, frame in batch:
                        out = outputs[name]
                        assert out.renderer is not None
                        image = out.renderer.read()
                        done = received_now_us()
                        latency = (done - frame.timestamp_us) / 1000
                        rendered_us[id(frame)] = (done, latency)
                        out.latency_ms.append(latency)
                        latency_ms.append(latency)
                        out.rendered += 1
                        out.first_us = out.first_us or done
                        rendered_total += 1
                        tiles[name] = image
                        if out.video is not None:
                            out.video.write(image)
                    render_ms.append(1000 * (time.perf_counter() - t0) / len(batch))
                for name, drawn in work.items():
                    out = outputs[name]
                    frame = drawn[-1][0]
                    if frame.confidence == 0.0:  # held: the encoder lost the face
                        out.held += 1
                        held.add(name)
                    else:
                        held.discard(name)
                    layout_dirty = True
                    if out.log is not None:
                        for f, arrived in updates[name]:
                            drawn_at = rendered_us.get(id(f))
                            out.log.write(
                                json.dumps(
                                    {
                                        "sequence": f.sequence,
                                        "timestamp_us": f.timestamp_us,
                                        "arrived_us": arrived,
                                        "rendered": drawn_at is not None,
                                        "rendered_us": None if drawn_at is None else drawn_at[0],
                                        "latency_ms": None if drawn_at is None else round(drawn_at[1], 3),
                                        "key": f.key,
                                        "confidence": round(f.confidence, 4),
                                        "held": f.confidence == 0.0,
                                        "alpha": [round(float(x), 6) for x in f.parameters.alpha],
                                        "translation": [round(float(x), 6) for x in f.parameters.translation],
                                        "rotation": [round(float(x), 6) for x in f.parameters.rotation],
                                    }
                                )
                                + "\n"
                            )
                # The layout is composed only for an output that shows it, at most at --fps.
                wants_layout = view is not None or meeting_video is not None or args.snapshot_dir is not None
                if layout_dirty and wants_layout and time.monotonic() - last_compose >= period:
                    composite = compose(tiles, canvas=args.video_size, held=held)
                    layout_dirty = False
                    last_compose = time.monotonic()
                    if view is not None:
                        view.update(
                            composite,
                            [
                                {
                                    "name": n,
                                    "frames": outputs[n].rendered if n in outputs else 0,
                                    "latency_ms": _percentile(outputs[n].latency_ms[-50:], 50)
                                    if n in outputs
                                    else None,
                                }
                                for n in sorted(meeting.speakers)
                            ],
                        )
                now = time.monotonic()
                if meeting_video is not None and now >= next_video:
                    meeting_video.write(composite)
                    next_video = max(next_video + period, now - period)
                if args.snapshot_dir is not None and now >= next_snapshot:
                    cv2.imwrite(
                        str(args.snapshot_dir / f"meeting-{int(now - started):05d}.png"),
                        cv2.cvtColor(composite, cv2.COLOR_RGB2BGR),
                    )
                    next_snapshot = now + args.snapshot_every
                if now - last_stats >= 1.0 and args.stats_json:
                    print(
                        json.dumps(
                            {
                                "t_us": received_now_us(),
                                "joins_refused": meeting.joins_refused,
                                "loop_ms_max": round(loop_ms_max, 1),
                                "speakers": {
                                    n: {
                                        "received": spk.received,
                                        "decoded": spk.frames_decoded,
                                        "rejected": spk.malformed + spk.unsealed + spk.wrong_model,
                                        "model_version": spk.model.version_id,
                                        "rendered": outputs[n].rendered if n in outputs else 0,
                                    }
                                    for n, spk in sorted(meeting.speakers.items())
                                },
                            }
                        ),
                        flush=True,
                    )
                if now - last_stats >= 1.0:
                    parts = [
                        f"{n}: {o.rendered} frames, latency p50 {_percentile(o.latency_ms[-50:], 50)} ms"
                        for n, o in sorted(outputs.items())
                    ]
                    say(f"{len(outputs)} speakers; " + ("; ".join(parts) or "none"))
                    last_stats = now
                busy_ms = 1000 * (time.monotonic() - iteration_started)
                loop_ms_max = max(loop_ms_max, busy_ms)
                if busy_ms > STALL_MS and len(stalls) < 1000:
                    stalls.append((received_now_us(), round(busy_ms, 1)))
                if not any(updates.values()):
                    meeting.arrived.wait(0.02)  # woken by the next frame (a timer added up to 2 ms)
        finally:
            for name, spk in list(meeting.speakers.items()):
                if name in outputs:
                    summary_speakers[name] = speaker_summary(spk, outputs[name])
            meeting.close()
            if watcher is not None:
                watcher.close()
            for out in outputs.values():
                out.close()
            outputs.clear()
            builder.close()
            if meeting_video is not None:
                meeting_video.close()
            if view is not None:
                view.close()
    elapsed = time.monotonic() - started
    summary = {
        "room": args.room,
        "seconds": round(elapsed, 2),
        "decoder_fps": round(rendered_total / elapsed, 2) if elapsed > 0 else None,
        "render_ms_p50": _percentile(render_ms, 50),
        "latency_ms_p50": _percentile(latency_ms, 50),
        "latency_ms_p99": _percentile(latency_ms, 99),
        "joins_refused": meeting.joins_refused,
        "loop_ms_max": round(loop_ms_max, 1),
        "stalls": stalls,
        "speakers": {**left, **summary_speakers},
    }
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(summary, indent=2) + "\n")
    say(f"left the room after {elapsed:.1f} s, {rendered_total} delegate frames")
    return 0


def _fap_frames_from_stream(
    args: argparse.Namespace, stop: threading.Event, timing: dict[str, float], conf: Any
) -> Any:
    """FAP frames from a speaker's standard FAP stream (``…/<speaker>/fap``) for ``--duration`` s,
    over a session of ``conf``; ``timing["fps"]`` is set from the stream's timing comment."""
    import queue

    import zenoh

    from proto.fap_file import FapFileError, parse_stream_frame

    keys = RoomKeys(args.tenant, args.room)
    inbox: queue.Queue[str] = queue.Queue(maxsize=256)

    def on_sample(sample: Any) -> None:
        try:
            inbox.put_nowait(sample.payload.to_string())
        except queue.Full:
            pass  # bounded: a slow renderer drops FAP frames

    deadline = time.monotonic() + (args.duration or 10.0)
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(keys.fap(args.speaker), on_sample)
        try:
            while not stop.is_set() and time.monotonic() < deadline:
                try:
                    text = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    received = parse_stream_frame(text, default_fps=timing["fps"])
                except FapFileError as exc:
                    print(f"facecodec-decoder play-fap: bad FAP frame ({exc})", file=sys.stderr)
                    continue
                if received.fps is not None:
                    timing["fps"] = received.fps
                yield received.frame
        finally:
            sub.undeclare()


def play_fap(args: argparse.Namespace, stop: threading.Event) -> int:
    """Render a ``.fap`` file, or a speaker's FAP stream, onto a speaker model's delegate; with
    ``--save-fap``, also write the frames played as a ``.fap`` file (gaps held, docs/fap.md)."""
    from decoder.artifact_files import load_artifact
    from proto.artifact import ArtifactError
    from proto.fap import model_fap_mapping, parameters_from_faps
    from proto.fap_file import FapFile, FapFileError, format_fap, frames_at_frame_rate, parse_fap

    timing = {"fps": 25.0}
    try:
        model = load_artifact(args.model_file)
        if args.fap is not None:
            fap = parse_fap(Path(args.fap).read_text(encoding="latin-1"))
            frames: Any = fap.frames
            timing["fps"] = fap.fps or 25.0
        else:
            if not (args.tenant and args.room and args.speaker):
                raise ValueError("give --fap FILE, or --tenant, --room and --speaker for a FAP stream")
            for value, what in ((args.tenant, "tenant"), (args.room, "room"), (args.speaker, "speaker")):
                check_name(value, what=what)
            conf = zenoh_config(
                mode=args.mode, connect=args.connect, listen=args.listen, config_file=args.zenoh_config
            )
            frames = _fap_frames_from_stream(args, stop, timing, conf)
        mapping = model_fap_mapping(model)
    except (ArtifactError, FapFileError, OSError, ValueError) as exc:
        print(f"facecodec-decoder play-fap: {exc}", file=sys.stderr)
        return 2
    _, pose = neutral_posture(model)
    video: VideoFile | None = None
    if args.snapshot_dir is not None:
        args.snapshot_dir.mkdir(parents=True, exist_ok=True)
    rendered = 0
    played = []
    with DelegateRenderer(model) as renderer:
        for frame in frames:
            if stop.is_set():
                break
            played.append(frame)
            alpha, rotation = parameters_from_faps(mapping, frame.values)
            image = renderer.render(FaceParameters(alpha=alpha, translation=pose[:3], rotation=rotation))
            if args.video and video is None:
                video = VideoFile(args.video, fps=timing["fps"])
            if video is not None:
                video.write(image)
            if args.snapshot_dir is not None and rendered % max(1, int(timing["fps"])) == 0:
                cv2.imwrite(
                    str(args.snapshot_dir / f"fap-{rendered:05d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
                )
            rendered += 1
    if video is not None:
        video.close()
    if args.save_fap is not None:
        contiguous = frames_at_frame_rate(played)
        text = format_fap(
            FapFile(
                version="2.1",
                name=args.speaker or model.speaker_id,
                fps=timing["fps"],
                n_frames_declared=len(contiguous),
                frames=contiguous,
            )
        )
        partial = args.save_fap.with_name(args.save_fap.name + ".part")
        partial.write_text(text, encoding="ascii")
        partial.replace(args.save_fap)
    print(f"facecodec-decoder play-fap: rendered {rendered} frames", file=sys.stderr)
    return 0


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT, e.g. 1280x720") from None
    if not (64 <= w <= 7680 and 64 <= h <= 4320) or w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"{text!r}: width and height must be even, 64-7680 x 64-4320")
    return w, h


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="facecodec-decoder", description="facecodec decoder (zenoh -> delegates)"
    )
    sub = p.add_subparsers(dest="command")
    room = sub.add_parser("room", help="join a meeting room (the default command)")
    for q in (p, room):
        q.add_argument("--tenant")
        q.add_argument("--room")
        q.add_argument(
            "--mode", choices=("client", "peer"), default="client", help="zenoh mode (default client)"
        )
        q.add_argument("--connect", action="append", default=[], help="zenoh endpoint (repeatable)")
        q.add_argument(
            "--zenoh-config",
            type=Path,
            help="a zenoh JSON5 config as the base (credentials, TLS: docs/meeting.md)",
        )
        q.add_argument(
            "--listen", action="append", default=[], help="zenoh endpoint to listen on (peer mode)"
        )
        q.add_argument("--fps", type=float, default=25.0, help="output video frame rate")
        q.add_argument("--ring", type=int, default=16, help="frames buffered per speaker")
        q.add_argument(
            "--cache-dir", type=Path, default=Path("data/decoder-cache"), help="verified models by version"
        )
        q.add_argument("--video", type=Path, help="write the meeting layout to this .mp4")
        q.add_argument(
            "--video-size",
            type=_size,
            default=CANVAS,
            metavar="WxH",
            help="size of the meeting layout, whoever joins (default 1280x720)",
        )
        q.add_argument("--record-dir", type=Path, help="per speaker: delegate .mp4 and per-frame .jsonl")
        q.add_argument(
            "--record-video",
            action=argparse.BooleanOptionalAction,
            default=True,
            help="with --record-dir, also the delegate .mp4 (rendered at the model's resolution); "
            "--no-record-video keeps the per-frame .jsonl only",
        )
        q.add_argument("--snapshot-dir", type=Path, help="PNG snapshots of the meeting")
        q.add_argument("--snapshot-every", type=float, default=1.0, help="seconds between snapshots")
        q.add_argument("--http-port", type=int, help="serve the live view on 127.0.0.1:PORT (0: any)")
        q.add_argument("--duration", type=float, help="leave after this many seconds")
        q.add_argument("--summary", type=Path, help="write the totals as JSON here at the end")
        q.add_argument("--stats-json", action="store_true", help="once a second, the counters as a JSON line")
        add_room_key_arguments(q)
    fap = sub.add_parser("play-fap", help="render a .fap file or a speaker's FAP stream onto a delegate")
    fap.add_argument("--model-file", type=Path, required=True, help="the speaker model to animate")
    fap.add_argument("--fap", type=Path, help="a .fap file (else: the FAP stream of --speaker)")
    fap.add_argument("--tenant")
    fap.add_argument("--room")
    fap.add_argument("--speaker", help="whose FAP stream (…/rooms/<room>/<speaker>/fap) to play")
    fap.add_argument("--mode", choices=("client", "peer"), default="client")
    fap.add_argument("--connect", action="append", default=[])
    fap.add_argument(
        "--zenoh-config",
        type=Path,
        help="a zenoh JSON5 config as the base (credentials, TLS: docs/meeting.md)",
    )
    fap.add_argument("--listen", action="append", default=[])
    fap.add_argument("--duration", type=float, help="stream: stop after this many seconds (default 10)")
    fap.add_argument(
        "--save-fap",
        type=Path,
        help="also write the frames played as a .fap file (a stream's gaps held: it plays at its speed)",
    )
    fap.add_argument("--video", type=Path)
    fap.add_argument("--snapshot-dir", type=Path)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.command != "play-fap":
        try:
            if args.tenant is None or args.room is None:
                raise ValueError("--tenant and --room are required")
            check_name(args.tenant, what="tenant")
            check_name(args.room, what="room")
        except ValueError as exc:
            print(f"facecodec-decoder: {exc}", file=sys.stderr)
            return 2
    try:
        return play_fap(args, stop) if args.command == "play-fap" else run_room(args, stop)
    except VideoWriteError as exc:  # a video that cannot be written is an error, not a warning per frame
        print(f"facecodec-decoder: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
