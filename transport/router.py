"""``facecodec-router``: a zenoh router in a Python process (the meeting's hub).

Encoders, decoders and the service connect to it as clients (``--zenoh-connect tcp/HOST:PORT``). It
routes between them and adds timestamps; it loads no plugins. To use the Rust ``zenohd`` instead
(``cargo install zenohd --locked``; about 6.5 min to build on 2 cores), run
``zenohd --no-multicast-scouting -l tcp/127.0.0.1:7447``: the clients do not change. SIGINT or
SIGTERM closes it (exit 0).

Secured: ``--users FILE`` (``user:password`` lines) makes every client authenticate,
and ``--tenant T`` (repeatable) loads the access control of :mod:`transport.access` for those
tenants (deny by default; the admin space closed). Its admission limits (handshakes in progress,
their time limit, sessions, links) are :data:`transport.access.ROUTER_ADMISSION` whatever the
config file says, and it raises its own limit of open files to the hard limit (each connection
in a handshake holds one). ``--zenoh-config FILE`` takes a zenoh JSON5
config, the same file ``zenohd -c FILE`` takes (``deploy/zenoh/``); ``--zenoh-listen`` and
``--zenoh-connect`` override its endpoints. The flags are every process's
(:mod:`transport.options`); the old ``-c``, ``--listen`` and ``--connect`` still work and warn.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from transport.options import add_version_argument, add_zenoh_arguments, plain, zenoh_options


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="facecodec-router", description=plain(__doc__.splitlines()[0]))
    add_version_argument(p)
    add_zenoh_arguments(
        p,
        modes=None,
        default_mode="router",
        listen_help="endpoint (repeatable; default tcp/127.0.0.1:7447, or the config file's)",
        connect_help="other routers to connect to (repeatable)",
    )
    p.add_argument("--users", help="user:password file: every client must authenticate")
    p.add_argument("--tenant", action="append", default=[], help="enforce access control for this tenant")
    p.add_argument(
        "--speaker",
        action="append",
        default=[],
        metavar="TENANT/SPEAKER",
        help="a speaker with an encoder credential of its own, encoder-TENANT.SPEAKER, allowed only under "
        "that speaker's keys (repeatable; transport/access.py)",
    )
    p.add_argument(
        "--no-tenant-encoders",
        action="store_true",
        help="no shared encoder-TENANT credential: every encoder signs in as its speaker",
    )
    args = p.parse_args(argv)
    from transport.access import ROUTER_ADMISSION
    from transport.process_limits import raise_open_files_limit

    raise_open_files_limit()
    extra: dict[str, object] = {f"transport/unicast/{key}": value for key, value in ROUTER_ADMISSION.items()}
    if args.users:
        extra["transport/auth/usrpwd/dictionary_file"] = args.users
    if args.tenant:
        from transport.access import access_control, router_downsampling

        try:
            extra["access_control"] = access_control(
                args.tenant, speakers=args.speaker, tenant_encoders=not args.no_tenant_encoders
            )
            if args.speaker:
                extra["downsampling"] = router_downsampling(args.speaker)
        except ValueError as exc:
            p.error(str(exc))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    import zenoh

    try:
        options = zenoh_options(args, default_listen=["tcp/127.0.0.1:7447"])
        conf = options.config(extra=extra)
    except ValueError as exc:
        print(f"facecodec-router: {exc}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(f"facecodec-router: cannot start: {exc}", file=sys.stderr)
        return 2
    with session:
        where = list(options.listen) or json.loads(conf.get_json("listen/endpoints"))
        if isinstance(where, dict):  # per mode
            where = where.get("router", [])
        print(f"facecodec-router: routing on {', '.join(map(str, where))}", file=sys.stderr, flush=True)
        stop.wait()
    print("facecodec-router: stopped", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
