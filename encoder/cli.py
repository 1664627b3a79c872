"""``facecodec-encoder``: track a speaker's camera feed and publish the parameter frames over zenoh.

Examples::

    facecodec-encoder --tenant acme --room standup --speaker demo-a --source demo \\
        --zenoh-connect tcp/127.0.0.1:7447            # model from the service over zenoh
    facecodec-encoder --tenant acme --room standup --speaker alice --source 0 --model-file alice.fcmodel

Statistics once a second on stderr (``--stats-json``: the same as JSON lines on stdout). SIGINT or
SIGTERM stops cleanly (everything undeclared, exit 0). Exit 2: bad arguments or no model; exit 1:
the source gave up.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from encoder.process import EncoderOptions, run_encoder
from encoder.sources import OfflineSource, ResilientSource, open_source
from encoder.tracking.product import APPEARANCE_SLOTS
from proto.artifact import ArtifactError, SpeakerModel
from proto.keys import check_name
from proto.signing import public_key_bytes
from transport.artifact_files import load_artifact
from transport.logs import add_log_arguments, configure_logging
from transport.models import ModelUnavailableError, fetch_model
from transport.options import add_version_argument, add_zenoh_arguments, zenoh_options
from transport.room_keys import (
    RoomKeysUnavailableError,
    RoomKeyWatcher,
    add_room_key_arguments,
    room_key_client,
)
from transport.session import RouterUnreachableError, open_zenoh


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="facecodec-encoder", description="facecodec encoder (camera -> zenoh)")
    add_version_argument(p)
    p.add_argument("--tenant", required=True, help="the speaker's tenant (its name at the service)")
    p.add_argument("--room", required=True, help="the meeting room to publish in")
    p.add_argument("--speaker", required=True, help="speaker name (as enrolled in the service)")
    p.add_argument(
        "--source",
        default="demo",
        help="'demo' (recorded demo camera), 'demo-live' (the demo speaker rendered live), "
        "a camera index, a video file, a stream URL or an image folder (default demo)",
    )
    p.add_argument("--demo-speaker", default=None, help="demo camera: demo-a or demo-b (default: --speaker)")
    p.add_argument(
        "--demo-sequence", help="demo camera: corpus sequence to play (default: the corpus's first)"
    )
    p.add_argument("--data", type=Path, default=Path("data"), help="demo corpora folder (default data)")
    p.add_argument("--model-file", type=Path, help="a local .fcmodel instead of the service")
    p.add_argument(
        "--appearance",
        default="la_lin",
        choices=APPEARANCE_SLOTS,
        help="tracking appearance (default la_lin; the texture models are about 1 s a frame)",
    )
    p.add_argument(
        "--fps",
        type=float,
        help="frames a second (default: a video file's own rate, the demo sequence's, 25 for an image "
        "folder, a camera or a stream)",
    )
    p.add_argument(
        "--loop",
        action="store_true",
        help="a video file or an image folder: play it again from the start at its end (default: stop there "
        "and exit 0)",
    )
    p.add_argument(
        "--key-interval", type=float, default=1.0, help="longest time between key frames, s (default 1)"
    )
    p.add_argument("--faps", action="store_true", help="also carry FAPs and publish the standard FAP stream")
    p.add_argument(
        "--wire-version",
        type=int,
        choices=(1, 2),
        default=2,
        help="parameter frame format (proto/SPEC.md; decoders read both, default 2)",
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    add_zenoh_arguments(p)
    add_room_key_arguments(p)
    p.add_argument(
        "--no-sign",
        action="store_true",
        help="with --service-url, send no sender signatures (receivers then judge this speaker's frames by "
        "their SFrame tags alone, which any room member can forge: for measuring what signatures cost)",
    )
    p.add_argument("--stats-json", action="store_true", help="statistics as JSON lines on stdout")
    add_log_arguments(p)
    p.add_argument("--record", type=Path, help="write one JSON line per frame to this file")
    p.add_argument(
        "--offline",
        action="store_true",
        help="image folder or video file: every frame exactly once, as fast as possible, then exit 0 "
        "(score the --record with facecodec-score)",
    )
    return p


class _Refused(Exception):
    """A start-up problem said in one line (exit code 2)."""


def _load_model(args: argparse.Namespace, session: Any) -> SpeakerModel:
    """The speaker's model: ``--model-file``, else fetched over zenoh from the service."""
    try:
        if args.model_file is not None:
            return load_artifact(args.model_file)
        return fetch_model(session, tenant=args.tenant, speaker=args.speaker, attempts=10)
    except ModelUnavailableError as exc:
        if exc.answered:
            raise _Refused(
                f"speaker {args.speaker} of tenant {args.tenant} has no model at the service ({exc}): enrol "
                f"it first (POST /v1/speakers/{args.speaker}/enrolments with its corpus, docs/service.md), "
                "or give --model-file"
            ) from None
        raise _Refused(
            f"no model: {exc}; the service answers model queries over zenoh: is it running and connected "
            "to this router?"
        ) from None
    except ArtifactError as exc:
        raise _Refused(f"no model: {exc}") from None


def _open_source(
    args: argparse.Namespace, stop: threading.Event, say: Callable[[str], None]
) -> ResilientSource | OfflineSource:
    """The frames to track: ``--offline`` every frame of a folder or file once, else a live
    source (a camera, a stream, a video or the demo camera) that retries when it fails."""
    demo_sequence, generator = None, None
    if args.source in ("demo", "demo-live"):
        from encoder.demo.generate import demo_config, ensure_demo_corpus

        demo = args.demo_speaker or args.speaker
        try:
            generator = demo_config(demo)
            demo_corpus = ensure_demo_corpus(args.data, demo)
            demo_sequence = demo_corpus.sequence(args.demo_sequence or demo_corpus.sequences[0].name)
        except (ValueError, KeyError) as exc:
            raise _Refused(f"demo camera: {exc}") from None
    try:
        if args.offline:
            source = OfflineSource(args.source, fps=args.fps or 25.0)
            source.open()
            args.fps = source.fps
            return source
        raw_source = open_source(
            args.source,
            fps=args.fps,
            stop=stop,
            loop=args.loop,
            demo_sequence=demo_sequence,
            demo_config=generator,
        )
        args.fps = float(getattr(raw_source, "fps", None) or args.fps or 25.0)  # what the stream is timed by
        resilient = ResilientSource(raw_source, stop=stop, report=say)
        if args.source not in ("demo", "demo-live"):
            resilient.open_first()  # a camera or file that cannot be opened: one error, before "publishing"
        return resilient
    except (ValueError, OSError) as exc:
        raise _Refused(f"source: {exc}") from None


def _options(args: argparse.Namespace) -> EncoderOptions:
    return EncoderOptions(
        tenant=args.tenant,
        room=args.room,
        speaker=args.speaker,
        fps=args.fps,
        key_interval_s=args.key_interval,
        faps=args.faps,
        wire_version=args.wire_version,
        appearance=args.appearance,
        duration_s=args.duration,
        record=args.record,
    )


def _reporter(args: argparse.Namespace, say: Callable[[str], None]) -> Callable[[dict[str, Any]], None]:
    """Once a second: the statistics as a JSON line (``--stats-json``) or a log line."""

    def report(stats: dict[str, Any]) -> None:
        if args.stats_json:
            print(json.dumps({"speaker": args.speaker, **stats}), flush=True)
        else:
            say(
                f"{stats['fps']:.1f} fps, {stats['ms_per_frame_p50'] or 0:.1f} ms/frame, confidence "
                f"{stats['confidence'] or 0:.2f}, {stats['kbit_per_s']:.2f} kbit/s, "
                f"{stats['frames_skipped']} skipped"
            )

    return report


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        for value, what in ((args.tenant, "tenant"), (args.room, "room"), (args.speaker, "speaker")):
            check_name(value, what=what)
        conf = zenoh_options(args).config()
        # A signing key of this run's own, never written anywhere: the service binds its public
        # half to this sender, and receivers accept only the frames it signs (proto/signing.py).
        signing_key = Ed25519PrivateKey.generate()
        keys_client = room_key_client(
            args,
            tenant=args.tenant,
            room=args.room,
            role="enc",
            speaker=args.speaker,
            signing_key=None if args.no_sign else public_key_bytes(signing_key),
        )
    except ValueError as exc:
        print(f"facecodec-encoder: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # One OpenCV thread: the tracker filters a small face region, where OpenCV's thread pool
    # costs more than it gives and competes with the other processes (measured glass to glass
    # with the decoder on the same 2 cores: docs/meeting.md).
    cv2.setNumThreads(1)
    # OpenCV's own warnings (a camera index it cannot open is tried by several back-ends, each
    # warning) are not the operator's: the source's error says what failed, in one line.
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)

    configure_logging(args.log_level, json_lines=args.log_json, prefix=f"facecodec-encoder [{args.speaker}]")
    say = logging.getLogger("facecodec.encoder").info

    watcher: RoomKeyWatcher | None = None
    if keys_client is not None:
        try:
            first = keys_client.join()
        except RoomKeysUnavailableError as exc:
            say(f"room keys: {exc}")
            return 2
        watcher = RoomKeyWatcher(keys_client, first=first).start()
        say(f"room keys: epoch {first.epoch}, sealing with KID {first.own.kid if first.own else '?'}")
    try:
        return _publish(args, conf, stop, say, watcher=watcher, signing_key=signing_key)
    except RouterUnreachableError as exc:
        say(str(exc))
        return 2
    finally:
        if watcher is not None:
            watcher.close()


def _publish(
    args: argparse.Namespace,
    conf: Any,
    stop: threading.Event,
    say: Callable[[str], None],
    *,
    watcher: RoomKeyWatcher | None,
    signing_key: Ed25519PrivateKey,
) -> int:
    """Open the session, load the model and the source, publish until the end; the exit code."""
    with open_zenoh(conf) as session:
        try:
            model = _load_model(args, session)
            source = _open_source(args, stop, say)
        except _Refused as exc:
            say(str(exc))
            return 2
        say(f"model {model.version_id[:12]}, source {source.description}, room {args.room}")
        try:
            stats = run_encoder(
                session,
                model=model,
                source=source,
                options=_options(args),
                stop=stop,
                report=_reporter(args, say),
                ready=lambda: say("publishing"),
                room_keys=None if watcher is None else (lambda: watcher.latest),
                signing_key=None if watcher is None or args.no_sign else signing_key,
            )
        except ValueError as exc:
            say(str(exc))
            return 2
        finally:
            source.close()
    say(f"stopped after {stats.total_frames} frames")
    # Offline, or a file or folder played to its end, the end of the input is the normal end;
    # live, a source that stops has given up.
    ended = args.offline or (isinstance(source, ResilientSource) and source.ended)
    if ended:
        say(f"{source.description}: the end of the input")
    gave_up = not stop.is_set() and args.duration is None and not ended
    return 1 if gave_up else 0


if __name__ == "__main__":
    sys.exit(main())
