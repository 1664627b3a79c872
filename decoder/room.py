"""The decoder's loop in a meeting room: join speakers (:class:`decoder.meeting.Meeting`), decode
and render their delegates, compose the layout, record, serve the live view. It talks through a
:class:`transport.session.Session`, so that it runs on zenoh (``facecodec-decoder``,
``decoder/cli.py``) and on an in-memory bus in unit tests (``tests/decoder/test_room_loop.py``).
"""

from __future__ import annotations

import gc
import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from decoder.delegate import DelegateBuilder, DelegateRenderer
from decoder.layout import CANVAS, VideoFile, compose, render_downscale
from decoder.meeting import Meeting, RemoteSpeaker, received_now_us
from proto.keys import RoomKeys
from proto.sframe import RoomKeyring
from transport.models import ModelCache
from transport.room_keys import RoomKeyClient, RoomKeysUnavailableError, RoomKeyWatcher
from transport.session import Session

__all__ = ["RoomOptions", "SpeakerOutput", "run_room"]


@dataclass(frozen=True, slots=True)
class RoomOptions:
    """What the room loop does besides rendering (the decoder's command-line options)."""

    tenant: str
    room: str
    fps: float = 25.0
    ring: int = 16
    cache_dir: Path = Path("data/decoder-cache")
    video: Path | None = None
    video_size: tuple[int, int] = CANVAS
    record_dir: Path | None = None
    record_video: bool = True
    snapshot_dir: Path | None = None
    snapshot_every: float = 1.0
    http_port: int | None = None
    duration: float | None = None
    summary: Path | None = None
    stats_json: bool = False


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


def run_room(
    session: Session,
    args: RoomOptions,
    *,
    stop: threading.Event,
    keys_client: RoomKeyClient | None = None,
) -> dict[str, Any]:
    """Be in the room until ``stop`` is set or ``args.duration`` has passed: join speakers,
    decode and render their frames, write what ``args`` asks for; the summary (also written to
    ``args.summary``). With ``keys_client``, only frames sealed with the room's keys are shown."""
    keys = RoomKeys(args.tenant, args.room)
    keyring: RoomKeyring | None = None
    if keys_client is not None:
        try:
            keyring = RoomKeyring(keys_client.join())
        except RoomKeysUnavailableError as exc:
            # Nothing is shown until the keys come (the watcher asks every 2 s): a decoder started
            # while the service is away joins when it is back.
            print(
                f"facecodec-decoder [{args.room}]: room keys: {exc}; trying again every 2 s", file=sys.stderr
            )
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
    loop_ms_max = loop_ms_last_s = 0.0
    #: Loop iterations (the time between two waits for frames) longer than STALL_MS: (end, ms).
    stalls: list[tuple[int, float]] = []
    render_ms: list[float] = []
    latency_ms: list[float] = []  # every rendered frame of every speaker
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
                            "loop_ms_max_last_s": round(loop_ms_last_s, 1),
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
                last_stats, loop_ms_last_s = now, 0.0
            busy_ms = 1000 * (time.monotonic() - iteration_started)
            loop_ms_max = max(loop_ms_max, busy_ms)
            loop_ms_last_s = max(loop_ms_last_s, busy_ms)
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
    return summary
