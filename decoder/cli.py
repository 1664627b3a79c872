"""``facecodec-decoder``: join a meeting room and re-synthesise every speaker's delegate.

Examples::

    facecodec-decoder --tenant acme --room standup --zenoh-connect tcp/127.0.0.1:7447 --http-port 8760
    facecodec-decoder --tenant acme --room standup --zenoh-connect tcp/HOST:7447 --video m.mp4 --duration 10
    facecodec-decoder play-fap --model-file alice.fcmodel --fap talk.fap --video talk.mp4

Outputs (any combination): ``--video`` the meeting layout (one tile per speaker), ``--record-dir``
one delegate video and one JSON line per rendered frame for each speaker, ``--snapshot-dir`` PNG
snapshots, ``--http-port`` the live view in a browser. Glass-to-glass latency per frame is the
time from the capture timestamp in the frame to the end of its rendering. Statistics once a second
on stderr; ``--summary`` writes the totals as JSON at the end. SIGINT/SIGTERM: clean exit 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2

from decoder import room
from decoder.delegate import DelegateRenderer
from decoder.layout import CANVAS, VideoFile, VideoWriteError
from decoder.room import RoomOptions
from proto.keys import RoomKeys, check_name
from proto.parameters import FaceParameters
from proto.sframe import RoomKeyring
from proto.speaker import neutral_posture
from transport.logs import add_log_arguments, configure_logging
from transport.options import add_version_argument, add_zenoh_arguments, zenoh_options
from transport.room_keys import RoomKeysUnavailableError, add_room_key_arguments, room_key_client
from transport.session import RouterUnreachableError, Sample, open_zenoh


def run_room(args: argparse.Namespace, stop: threading.Event) -> int:
    """``facecodec-decoder room``: the options, the zenoh session, then :func:`decoder.room.run_room`."""
    try:
        conf = zenoh_options(args).config()
        keys_client = room_key_client(args, tenant=args.tenant, room=args.room, role="dec", speaker=None)
    except ValueError as exc:
        print(f"facecodec-decoder: {exc}", file=sys.stderr)
        return 2
    options = RoomOptions(**{f: getattr(args, f) for f in RoomOptions.__dataclass_fields__})
    with open_zenoh(conf) as session:
        room.run_room(session, options, stop=stop, keys_client=keys_client)
    return 0


def _fap_frames_from_stream(
    args: argparse.Namespace,
    stop: threading.Event,
    timing: dict[str, float],
    conf: Any,
    keyring: RoomKeyring | None = None,
) -> Any:
    """FAP frames from a speaker's standard FAP stream (``…/<speaker>/fap``) for ``--duration`` s,
    over a session of ``conf``; ``timing["fps"]`` is set from the stream's timing comment. With
    ``keyring`` (``--service-url``), the frames are opened with the speaker's room key first."""
    import queue

    from proto.fap_file import FapFileError, parse_stream_frame
    from proto.sframe import SFrameError

    keys = RoomKeys(args.tenant, args.room)
    key_expr = keys.fap(args.speaker)
    inbox: queue.Queue[bytes] = queue.Queue(maxsize=256)

    def on_sample(sample: Sample) -> None:
        try:
            inbox.put_nowait(sample.payload)
        except queue.Full:
            pass  # bounded: a slow renderer drops FAP frames

    deadline = time.monotonic() + (args.duration or 10.0)
    with open_zenoh(conf) as session:
        sub = session.subscribe(key_expr, on_sample)
        try:
            while not stop.is_set() and time.monotonic() < deadline:
                try:
                    data = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                try:
                    if keyring is not None:
                        data = keyring.open(data, speaker=args.speaker, key_expr=key_expr)
                    text = data.decode("utf-8")
                except (SFrameError, UnicodeDecodeError) as exc:
                    print(f"facecodec-decoder play-fap: frame refused ({exc})", file=sys.stderr)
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
    from proto.artifact import ArtifactError
    from proto.fap import parameters_from_faps
    from proto.fap_file import FapFile, FapFileError, format_fap, frames_at_frame_rate, parse_fap
    from proto.speaker import model_fap_mapping
    from transport.artifact_files import load_artifact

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
            conf = zenoh_options(args).config()
            keys_client = room_key_client(args, tenant=args.tenant, room=args.room, role="fap", speaker=None)
            keyring = None if keys_client is None else RoomKeyring(keys_client.join())
            frames = _fap_frames_from_stream(args, stop, timing, conf, keyring)
        mapping = model_fap_mapping(model)
    except (ArtifactError, FapFileError, OSError, ValueError, RoomKeysUnavailableError) as exc:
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
    add_version_argument(p)
    sub = p.add_subparsers(dest="command")
    room = sub.add_parser("room", help="join a meeting room (the default command)")
    for q in (p, room):
        q.add_argument("--tenant", help="the tenant whose room to join (required)")
        q.add_argument("--room", help="the meeting room to join (required)")
        add_zenoh_arguments(q)
        q.add_argument("--fps", type=float, default=25.0, help="output video frame rate (default 25)")
        q.add_argument("--ring", type=int, default=16, help="frames buffered per speaker (default 16)")
        q.add_argument(
            "--cache-dir",
            type=Path,
            default=Path("data/decoder-cache"),
            help="verified models by version (default data/decoder-cache)",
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
            "--no-record-video keeps the per-frame .jsonl only (default: with the .mp4)",
        )
        q.add_argument("--snapshot-dir", type=Path, help="PNG snapshots of the meeting")
        q.add_argument(
            "--snapshot-every", type=float, default=1.0, help="seconds between snapshots (default 1)"
        )
        q.add_argument("--http-port", type=int, help="serve the live view on 127.0.0.1:PORT (0: any)")
        q.add_argument("--duration", type=float, help="leave after this many seconds")
        q.add_argument("--summary", type=Path, help="write the totals as JSON here at the end")
        q.add_argument("--stats-json", action="store_true", help="once a second, the counters as a JSON line")
        add_room_key_arguments(q)
    fap = sub.add_parser("play-fap", help="render a .fap file or a speaker's FAP stream onto a delegate")
    for q in (p, room, fap):
        add_log_arguments(q)
    fap.add_argument("--model-file", type=Path, required=True, help="the speaker model to animate")
    fap.add_argument("--fap", type=Path, help="a .fap file (else: the FAP stream of --speaker)")
    fap.add_argument("--tenant", help="stream: the tenant of the room (required with --speaker)")
    fap.add_argument("--room", help="stream: the room the speaker is in (required with --speaker)")
    fap.add_argument("--speaker", help="whose FAP stream (…/rooms/<room>/<speaker>/fap) to play")
    add_zenoh_arguments(fap)
    fap.add_argument("--duration", type=float, help="stream: stop after this many seconds (default 10)")
    fap.add_argument(
        "--save-fap",
        type=Path,
        help="also write the frames played as a .fap file (a stream's gaps held: it plays at its speed)",
    )
    fap.add_argument("--video", type=Path, help="write the animated delegate to this .mp4")
    add_room_key_arguments(fap)
    fap.add_argument(
        "--snapshot-dir", type=Path, help="a PNG of the animated delegate once a second of the FAP frames"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    where = getattr(args, "speaker", None) if args.command == "play-fap" else args.room
    configure_logging(args.log_level, json_lines=args.log_json, prefix=f"facecodec-decoder [{where}]")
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
    except RouterUnreachableError as exc:
        print(f"facecodec-decoder: {exc}", file=sys.stderr)
        return 2
    except RoomKeysUnavailableError as exc:  # the service refused the API key
        print(
            f"facecodec-decoder: room keys: {exc} (check --api-key-file or FACECODEC_API_KEY)",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
