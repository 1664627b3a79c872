"""The decoder's loop in a meeting room: join speakers (:class:`decoder.meeting.Meeting`), decode
and render their delegates, compose the layout, record, serve the live view. It talks through a
:class:`transport.session.Session`, so that it runs on zenoh (``facecodec-decoder``,
``decoder/cli.py``) and on an in-memory bus in unit tests (``tests/decoder/test_room_loop.py``).
"""

from __future__ import annotations

import gc
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from decoder.delegate import DelegateBuilder, DelegateRenderer
from decoder.layout import CANVAS, VideoFile, compose, render_downscale
from decoder.meeting import Meeting, RemoteSpeaker, received_now_us
from proto.frame_record import FrameRecord
from proto.keys import RoomKeys
from proto.sframe import RoomKeyring
from transport.models import ModelCache
from transport.room_keys import RoomKeyClient, RoomKeysUnavailableError, RoomKeyWatcher
from transport.session import Session

log = logging.getLogger("facecodec.decoder")

__all__ = ["LayoutOutput", "RoomLoop", "RoomOptions", "SpeakerOutput", "run_room"]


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


class LayoutOutput(Protocol):
    """Where the composed meeting layout goes (a video, snapshots, the live view)."""

    def offer(
        self,
        composite: NDArray[np.uint8],
        *,
        now: float,
        fresh: bool,
        speakers: Callable[[], list[dict[str, Any]]],
    ) -> None:
        """The layout at monotonic time ``now`` (``fresh``: composed anew since the last offer;
        ``speakers``: the speaker list the live view shows)."""
        ...

    def close(self) -> None: ...


#: The meeting video waits at most this long (s, from the decoder's start) for every speaker in
#: the room to be shown before it starts.
MEETING_VIDEO_WAIT_S = 30.0


class MeetingVideo:
    """The layout as a video at ``fps`` (the last composed layout at every period).

    It starts when every speaker in the room (``presence()``: those present, those shown) is
    shown, or ``wait_s`` after ``started``, saying who is missing (``say``): a meeting video
    does not open on "waiting for speakers" while the speakers' models are on their way."""

    def __init__(
        self,
        path: Path,
        *,
        fps: float,
        started: float,
        presence: Callable[[], tuple[set[str], set[str]]],
        say: Callable[[str], None],
        wait_s: float = MEETING_VIDEO_WAIT_S,
    ) -> None:
        self._video = VideoFile(path, fps=fps)
        self._period = 1.0 / fps
        self._next = 0.0
        self._started, self._wait_s = started, wait_s
        self._presence, self._say = presence, say
        self.recording = False

    def offer(
        self,
        composite: NDArray[np.uint8],
        *,
        now: float,
        fresh: bool,
        speakers: Callable[[], list[dict[str, Any]]],
    ) -> None:
        if not self.recording and not self._ready(now):
            return
        if now >= self._next:
            self._video.write(composite)
            self._next = max(self._next + self._period, now - self._period)

    def _ready(self, now: float) -> bool:
        present, shown = self._presence()
        missing = sorted(present - shown)
        if present and not missing:
            self._say(f"meeting video: starts, every speaker shown ({', '.join(sorted(shown))})")
        elif now - self._started >= self._wait_s:
            absent = ", ".join(missing) if missing else "no speaker is in the room"
            self._say(f"meeting video: starts after {self._wait_s:g} s; not shown yet: {absent}")
        else:
            return False
        self.recording, self._next = True, now
        return True

    def close(self) -> None:
        self._video.close()


class Snapshots:
    """A PNG of the layout every ``every`` seconds, named by the seconds since ``started``."""

    def __init__(self, folder: Path, *, every: float, started: float) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self._folder, self._every, self._started = folder, every, started
        self._next = time.monotonic()

    def offer(
        self,
        composite: NDArray[np.uint8],
        *,
        now: float,
        fresh: bool,
        speakers: Callable[[], list[dict[str, Any]]],
    ) -> None:
        if now >= self._next:
            cv2.imwrite(
                str(self._folder / f"meeting-{int(now - self._started):05d}.png"),
                cv2.cvtColor(composite, cv2.COLOR_RGB2BGR),
            )
            self._next = now + self._every

    def close(self) -> None:
        pass


class LiveViewOutput:
    """The live view (``decoder.liveview``): every freshly composed layout and the speakers."""

    def __init__(self, *, port: int, room: str) -> None:
        from decoder.liveview import LiveView

        self.view = LiveView(port=port, room=room)

    def offer(
        self,
        composite: NDArray[np.uint8],
        *,
        now: float,
        fresh: bool,
        speakers: Callable[[], list[dict[str, Any]]],
    ) -> None:
        if fresh:
            self.view.update(composite, speakers())

    def close(self) -> None:
        self.view.close()


@dataclass(slots=True)
class LoopTimes:
    """The room loop's timing figures (monotonic seconds and milliseconds)."""

    started: float
    rendered_total: int = 0
    loop_ms_max: float = 0.0
    loop_ms_last_s: float = 0.0
    #: Loop iterations (the time between two waits for frames) longer than STALL_MS: (end, ms).
    stalls: list[tuple[int, float]] = field(default_factory=list)
    render_ms: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)  # every rendered frame of every speaker


class RoomLoop:
    """The decoder in a room, one iteration at a time.

    Joins speakers (:class:`decoder.meeting.Meeting`), decodes and renders their delegates,
    composes the layout and hands it to the outputs ``args`` asks for, records per speaker.
    :meth:`step` runs one iteration (a test steps it frame by frame); :func:`run_room` steps it
    until stopped. A context manager: leaving it closes everything and writes the summary.

    Parameters
    ----------
    session
        The transport (zenoh, or the in-memory bus in tests).
    args
        What to do besides rendering.
    keys_client
        With it, only frames sealed with the room's keys are shown.
    """

    def __init__(
        self, session: Session, args: RoomOptions, *, keys_client: RoomKeyClient | None = None
    ) -> None:
        self.args = args
        self.keys = RoomKeys(args.tenant, args.room)
        keyring = self._first_keyring(keys_client)
        self.record_dir: Path | None = args.record_dir
        if self.record_dir is not None:
            self.record_dir.mkdir(parents=True, exist_ok=True)
        self.outputs: dict[str, SpeakerOutput] = {}
        self.tiles: dict[str, NDArray[np.uint8]] = {}
        self.held: set[str] = set()  # speakers whose newest frame is held (shown marked)
        self.left: dict[str, dict[str, Any]] = {}
        self.summary: dict[str, Any] | None = None
        self._summary_speakers: dict[str, dict[str, Any]] = {}
        self.builder = DelegateBuilder()
        self.layout_outputs: list[LayoutOutput] = []
        if args.video:
            self.layout_outputs.append(
                MeetingVideo(
                    args.video,
                    fps=args.fps,
                    started=time.monotonic(),
                    presence=lambda: (self.meeting.present(), set(self.tiles)),
                    say=self.say,
                )
            )
        if args.http_port is not None:
            view = LiveViewOutput(port=args.http_port, room=args.room)
            self.layout_outputs.insert(0, view)
            self.say(f"live view on {view.view.url}")
        self.times = LoopTimes(started=time.monotonic())
        if args.snapshot_dir is not None:
            self.layout_outputs.append(
                Snapshots(args.snapshot_dir, every=args.snapshot_every, started=self.times.started)
            )
        self.meeting = Meeting(
            session,
            self.keys,
            cache=ModelCache(args.cache_dir),
            ring_size=args.ring,
            on_join=self._on_join,
            on_leave=self._on_leave,
            keyring=keyring,
        )
        self.watcher: RoomKeyWatcher | None = None
        if keys_client is not None:
            self.watcher = RoomKeyWatcher(
                keys_client, on_bundle=self.meeting.offer_keys, first=keyring.bundle if keyring else None
            )
            self.meeting.on_newer_epoch = self.watcher.refresh_now
            self.watcher.start()
            self.say(f"room keys: epoch {keyring.epoch if keyring else '?'}; only sealed frames are shown")
        self.meeting.start()
        # Long-lived objects (modules, session) out of the cyclic collector's full passes, which
        # otherwise stall the render loop now and then; delegates made later are few.
        gc.freeze()
        self.say("joined; waiting for speakers")
        self._period = 1.0 / args.fps
        self._last_stats = time.monotonic()
        self._layout_dirty = True
        self._last_compose = 0.0
        self.composite = compose({}, canvas=args.video_size)

    # -- set-up and speakers --------------------------------------------------------------------
    def say(self, message: str) -> None:
        log.info(message)

    def _first_keyring(self, keys_client: RoomKeyClient | None) -> RoomKeyring | None:
        if keys_client is None:
            return None
        try:
            return RoomKeyring(keys_client.join())
        except RoomKeysUnavailableError as exc:
            if exc.refused:
                raise  # wrong credentials: asking again will not help (decoder/cli.py says so)
            # Nothing is shown until the keys come (the watcher asks every 2 s): a decoder started
            # while the service is away joins when it is back.
            self.say(f"room keys: {exc}; trying again every 2 s")
            return RoomKeyring()

    def _downscale_for(self, model: Any, n: int) -> int:
        # Per-speaker videos are checked against renders at the model's resolution.
        if self.record_dir is not None and self.args.record_video:
            return 1
        size = (model.intrinsics.width, model.intrinsics.height)
        return render_downscale(n, source=size, canvas=self.args.video_size)

    def _on_join(self, spk: RemoteSpeaker) -> None:
        self.say(f"{spk.name} joined (model {spk.model.version_id[:12]})")
        downscale = self._downscale_for(spk.model, len(self.outputs) + 1)
        self.outputs[spk.name] = SpeakerOutput(
            spk,
            self.record_dir,
            self.args.fps,
            builder=self.builder,
            downscale=downscale,
            record_video=self.args.record_video,
        )

    def _on_leave(self, spk: RemoteSpeaker) -> None:
        self.say(f"{spk.name} left")
        out = self.outputs.pop(spk.name, None)
        self.tiles.pop(spk.name, None)
        self.held.discard(spk.name)
        if out is not None:
            self.left[spk.name] = _speaker_summary(spk, out)
            out.close()

    # -- one iteration --------------------------------------------------------------------------
    def expired(self, now: float | None = None) -> bool:
        """``args.duration`` has passed."""
        now = time.monotonic() if now is None else now
        return self.args.duration is not None and now - self.times.started >= self.args.duration

    def step(self, now: float | None = None) -> bool:
        """One iteration at monotonic time ``now``: take the delegates built meanwhile, decode
        what arrived, render, log, compose and hand the layout out, report once a second.
        Returns whether any frame arrived (the caller waits for the next one otherwise)."""
        iteration_started = time.monotonic() if now is None else now
        for name, renderer in self.builder.ready():
            if name in self.outputs:
                self.outputs[name].take(renderer)
            else:
                renderer.close()  # left meanwhile
        before = set(self.meeting.speakers)
        updates = self.meeting.pump()
        if set(self.meeting.speakers) != before:
            self._layout_dirty = True
            for out in self.outputs.values():  # tiles changed size: render at theirs
                out.rescale(self._downscale_for(out.model, len(self.outputs)))
        work = self._work(updates)
        rendered_us = self._render(work)
        self._mark_and_log(work, updates, rendered_us)
        self._compose_and_offer()
        now = time.monotonic()
        if now - self._last_stats >= 1.0:
            self._report()
            self._last_stats, self.times.loop_ms_last_s = now, 0.0
        busy_ms = 1000 * (time.monotonic() - iteration_started)
        t = self.times
        t.loop_ms_max = max(t.loop_ms_max, busy_ms)
        t.loop_ms_last_s = max(t.loop_ms_last_s, busy_ms)
        if busy_ms > STALL_MS and len(t.stalls) < 1000:
            t.stalls.append((received_now_us(), round(busy_ms, 1)))
        return any(updates.values())

    def wait(self, timeout_s: float = 0.02) -> None:
        """Until the next frame arrives (a timer added up to 2 ms) or ``timeout_s``."""
        self.meeting.arrived.wait(timeout_s)

    def _work(self, updates: dict[str, list[tuple[Any, int]]]) -> dict[str, list[tuple[Any, int]]]:
        """Every frame is rendered while the decoder keeps up; a longer batch means it fell
        behind, and only the newest is (the others are superseded)."""
        work: dict[str, list[tuple[Any, int]]] = {}
        for name, frames in updates.items():
            if frames and name in self.outputs and self.outputs[name].renderer is None:
                self.outputs[name].skipped += len(frames)  # its delegate is still being built
            elif frames and name in self.outputs:
                work[name] = frames if len(frames) <= MAX_BATCH_RENDERED else frames[-1:]
                self.outputs[name].skipped += len(frames) - len(work[name])
        return work

    def _render(self, work: dict[str, list[tuple[Any, int]]]) -> dict[int, tuple[int, float]]:
        """Render the frames of ``work``; when each was drawn and its latency, by frame id."""
        rendered_us: dict[int, tuple[int, float]] = {}
        for round_ in range(max((len(w) for w in work.values()), default=0)):
            # Draw every speaker's frame of this round, then read them back: each renderer's
            # commands are flushed when its context is left, so the rasteriser draws one
            # delegate while the next is prepared.
            batch = [(name, w[round_][0]) for name, w in work.items() if round_ < len(w)]
            t0 = time.perf_counter()
            for name, frame in batch:
                drawing = self.outputs[name].renderer
                assert drawing is not None  # work holds only speakers with a renderer
                drawing.draw(frame.parameters)
            for name, frame in batch:
                out = self.outputs[name]
                assert out.renderer is not None
                image = out.renderer.read()
                done = received_now_us()
                latency = (done - frame.timestamp_us) / 1000
                rendered_us[id(frame)] = (done, latency)
                out.latency_ms.append(latency)
                self.times.latency_ms.append(latency)
                out.rendered += 1
                out.first_us = out.first_us or done
                self.times.rendered_total += 1
                self.tiles[name] = image
                if out.video is not None:
                    out.video.write(image)
            self.times.render_ms.append(1000 * (time.perf_counter() - t0) / len(batch))
        return rendered_us

    def _mark_and_log(
        self,
        work: dict[str, list[tuple[Any, int]]],
        updates: dict[str, list[tuple[Any, int]]],
        rendered_us: dict[int, tuple[int, float]],
    ) -> None:
        """Mark speakers whose newest frame is held; one JSON line per decoded frame."""
        for name, drawn in work.items():
            out = self.outputs[name]
            frame = drawn[-1][0]
            if frame.confidence == 0.0:  # held: the encoder lost the face
                out.held += 1
                self.held.add(name)
            else:
                self.held.discard(name)
            self._layout_dirty = True
            if out.log is not None:
                for f, arrived in updates[name]:
                    out.log.write(_frame_record(f, arrived, rendered_us.get(id(f))).to_line() + "\n")

    def _compose_and_offer(self) -> None:
        """The layout is composed only for an output that shows it, at most at ``args.fps``."""
        fresh = False
        if (
            self._layout_dirty
            and self.layout_outputs
            and time.monotonic() - self._last_compose >= self._period
        ):
            self.composite = compose(self.tiles, canvas=self.args.video_size, held=self.held)
            self._layout_dirty = False
            self._last_compose = time.monotonic()
            fresh = True
        now = time.monotonic()
        for output in self.layout_outputs:
            output.offer(self.composite, now=now, fresh=fresh, speakers=self._speaker_list)

    def _speaker_list(self) -> list[dict[str, Any]]:
        return [
            {
                "name": n,
                "frames": self.outputs[n].rendered if n in self.outputs else 0,
                "latency_ms": _percentile(self.outputs[n].latency_ms[-50:], 50)
                if n in self.outputs
                else None,
            }
            for n in sorted(self.meeting.speakers)
        ]

    def _report(self) -> None:
        """Once a second: the statistics line (``args.stats_json``) and the log line."""
        if self.args.stats_json:
            print(json.dumps(self._stats_line()), flush=True)
        parts = [
            f"{n}: {o.rendered} frames, latency p50 {_percentile(o.latency_ms[-50:], 50)} ms"
            for n, o in sorted(self.outputs.items())
        ]
        self.say(f"{len(self.outputs)} speakers; " + ("; ".join(parts) or "none"))

    def _stats_line(self) -> dict[str, Any]:
        return {
            "t_us": received_now_us(),
            "joins_refused": self.meeting.joins_refused,
            "loop_ms_max": round(self.times.loop_ms_max, 1),
            "loop_ms_max_last_s": round(self.times.loop_ms_last_s, 1),
            # Requests for room keys so far (lease renewals and asks): frames under forged KIDs
            # must not make it grow faster than the renewals.
            "key_requests": None if self.watcher is None else self.watcher.requests,
            "speakers": {
                n: {
                    "received": spk.received,
                    "decoded": spk.frames_decoded,
                    "rejected": spk.malformed + spk.unsealed + spk.wrong_model,
                    "model_version": spk.model.version_id,
                    "rendered": self.outputs[n].rendered if n in self.outputs else 0,
                    "withdrawn": spk.withdrawn_forged + spk.withdrawn_unsigned,
                    "strict": spk.strict,
                }
                for n, spk in sorted(self.meeting.speakers.items())
            },
        }

    # -- leaving --------------------------------------------------------------------------------
    def close(self) -> dict[str, Any]:
        """Leave the room: close everything, write the summary (``args.summary``), return it."""
        if self.summary is not None:
            return self.summary
        try:
            for name, spk in list(self.meeting.speakers.items()):
                if name in self.outputs:
                    self._summary_speakers[name] = _speaker_summary(spk, self.outputs[name])
            self.meeting.close()
            if self.watcher is not None:
                self.watcher.close()
            for out in self.outputs.values():
                out.close()
            self.outputs.clear()
            self.builder.close()
        finally:
            for output in self.layout_outputs:
                output.close()
        self.summary = self._summary()
        if self.args.summary is not None:
            self.args.summary.parent.mkdir(parents=True, exist_ok=True)
            self.args.summary.write_text(json.dumps(self.summary, indent=2) + "\n")
        seconds, frames = self.summary["seconds"], self.times.rendered_total
        self.say(f"left the room after {seconds:.1f} s, {frames} delegate frames")
        return self.summary

    def _summary(self) -> dict[str, Any]:
        t = self.times
        elapsed = time.monotonic() - t.started
        return {
            "room": self.args.room,
            "seconds": round(elapsed, 2),
            "decoder_fps": round(t.rendered_total / elapsed, 2) if elapsed > 0 else None,
            "render_ms_p50": _percentile(t.render_ms, 50),
            "latency_ms_p50": _percentile(t.latency_ms, 50),
            "latency_ms_p99": _percentile(t.latency_ms, 99),
            "joins_refused": self.meeting.joins_refused,
            "loop_ms_max": round(t.loop_ms_max, 1),
            "stalls": t.stalls,
            "speakers": {**self.left, **self._summary_speakers},
        }

    def __enter__(self) -> RoomLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _speaker_summary(spk: RemoteSpeaker, out: SpeakerOutput) -> dict[str, Any]:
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
        # Sender signatures (proto/signing.py): whether its frames were judged by them, and the
        # frames shown then withdrawn (proved forged, or not signed in time).
        "signed": spk.verifier is not None,
        "frames_withdrawn": spk.withdrawn_forged + spk.withdrawn_unsigned,
        "kbit_per_s": round(8 * spk.bytes_received / seconds / 1000, 3),
        "first_frame_after_join_ms": first,
    }


def _frame_record(frame: Any, arrived_us: int, drawn: tuple[int, float] | None) -> FrameRecord:
    """The per-speaker record of one decoded frame."""
    return FrameRecord(
        end="decoder",
        sequence=frame.sequence,
        parameters=frame.parameters,
        confidence=frame.confidence,
        timestamp_us=frame.timestamp_us,
        arrived_us=arrived_us,
        rendered=drawn is not None,
        rendered_us=None if drawn is None else drawn[0],
        latency_ms=None if drawn is None else drawn[1],
        key=frame.key,
        held=frame.confidence == 0.0,
    )


def run_room(
    session: Session,
    args: RoomOptions,
    *,
    stop: threading.Event,
    keys_client: RoomKeyClient | None = None,
) -> dict[str, Any]:
    """Be in the room until ``stop`` is set or ``args.duration`` has passed (:class:`RoomLoop`
    stepped); the summary (also written to ``args.summary``)."""
    with RoomLoop(session, args, keys_client=keys_client) as loop:
        while not stop.is_set() and not loop.expired():
            if not loop.step():
                loop.wait()
    assert loop.summary is not None
    return loop.summary
