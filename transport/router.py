"""``facecodec-router``: a zenoh router in a Python process (the meeting's hub).

Encoders, decoders and the service connect to it as clients (``--connect tcp/HOST:PORT``). It
routes between them and adds timestamps; it loads no plugins. To use the Rust ``zenohd`` instead
(``cargo install zenohd --locked``; about 6.5 min to build on 2 cores), run
``zenohd --no-multicast-scouting -l tcp/127.0.0.1:7447``: the clients do not change. SIGINT or
SIGTERM closes it (exit 0).

Secured: ``--users FILE`` (``user:password`` lines) makes every client authenticate,
and ``--tenant T`` (repeatable) loads the access control of :mod:`transport.access` for those
tenants (deny by default; the admin space closed). ``-c FILE`` takes a zenoh JSON5 config, the
same file ``zenohd -c FILE`` takes (``deploy/zenoh/``); ``--listen``/``--connect`` override its
endpoints.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from transport.config import zenoh_config


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="facecodec-router", description=__doc__.splitlines()[0])
    p.add_argument("-c", "--config", help="a zenoh JSON5 config file (as zenohd -c)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        help="endpoint (repeatable; default tcp/127.0.0.1:7447, or the config file's)",
    )
    p.add_argument("--connect", action="append", default=[], help="other routers to connect to")
    p.add_argument("--users", help="user:password file: every client must authenticate")
    p.add_argument("--tenant", action="append", default=[], help="enforce access control for this tenant")
    args = p.parse_args(argv)
    extra: dict[str, object] = {}
    if args.users:
        extra["transport/auth/usrpwd/dictionary_file"] = args.users
    if args.tenant:
        from transport.access import access_control

        try:
            extra["access_control"] = access_control(args.tenant)
        except ValueError as exc:
            p.error(str(exc))
    listen = args.listen or ([] if args.config else ["tcp/127.0.0.1:7447"])
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    import zenoh

    try:
        conf = zenoh_config(
            mode="router", listen=listen, connect=args.connect, extra=extra, config_file=args.config
        )
    except ValueError as exc:
        print(f"facecodec-router: {exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"facecodec-router: cannot start: {exc}", file=sys.stderr)
        return 2
    with session:
        where = listen or json.loads(conf.get_json("listen/endpoints"))
        if isinstance(where, dict):  # per mode
            where = where.get("router", [])
        print(f"facecodec-router: routing on {', '.join(map(str, where))}", file=sys.stderr, flush=True)
        stop.wait()
    print("facecodec-router: stopped", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
