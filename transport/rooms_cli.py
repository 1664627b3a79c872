"""``facecodec-rooms``: a room's invitations at the service, from the command line.

``facecodec-rooms invite ROOM --speaker S`` (or ``--key-id K``), ``facecodec-rooms invitations
ROOM``, ``facecodec-rooms uninvite ROOM ID``, with ``--service-url`` and the manager's tenant key
(``--api-key-file`` or ``FACECODEC_API_KEY``). A room with invitations admits only those invited
and managers' keys (``docs/deploy.md``); the REST calls are ``/v1/rooms/{room}/invitations``.
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.parse
from pathlib import Path

from proto.keys import check_name
from transport.options import add_version_argument, plain
from transport.room_keys import RoomKeysUnavailableError, check_plain_http, read_api_key, service_request

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="facecodec-rooms", description=plain(__doc__.splitlines()[0]))
    add_version_argument(p)
    p.add_argument(
        "--service-url", required=True, help="the enrolment service's URL (https://, or http:// to loopback)"
    )
    p.add_argument(
        "--api-key-file", type=Path, help="a manager's tenant key (default: the FACECODEC_API_KEY variable)"
    )
    p.add_argument(
        "--insecure-http-network",
        metavar="CIDR",
        help="allow an http:// --service-url whose host is an IP address in this network",
    )
    commands = p.add_subparsers(dest="command", required=True)
    invite = commands.add_parser("invite", help="invite a speaker (to send) or a tenant key (to receive)")
    invite.add_argument("room", help="the room to invite to")
    who = invite.add_mutually_exclusive_group(required=True)
    who.add_argument("--speaker", help="the speaker whose own keys may join to send")
    who.add_argument("--key-id", help="the id of the tenant key that may join to receive")
    listing = commands.add_parser("invitations", help="list a room's invitations (none: open to the tenant)")
    listing.add_argument("room", help="the room whose invitations to list")
    uninvite = commands.add_parser("uninvite", help="withdraw an invitation: who it admitted leaves at once")
    uninvite.add_argument("room", help="the room of the invitation")
    uninvite.add_argument("invitation", help="the invitation's id (from invitations)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        check_name(args.room, what="room")
        if args.service_url.startswith("http://"):
            check_plain_http(args.service_url, network=args.insecure_http_network)
        elif not args.service_url.startswith("https://"):
            raise ValueError(f"service URL {args.service_url!r}: expected http:// or https://")
        api_key = read_api_key(args)
    except ValueError as exc:
        print(f"facecodec-rooms: {exc}", file=sys.stderr)
        return 2
    base = f"{args.service_url.rstrip('/')}/v1/rooms/{args.room}/invitations"
    if args.command == "invite":
        body = {"speaker": args.speaker} if args.speaker else {"key_id": args.key_id}
        method, url, data = "POST", base, json.dumps(body).encode()
    elif args.command == "invitations":
        method, url, data = "GET", base, None
    else:
        method, url, data = "DELETE", f"{base}/{urllib.parse.quote(args.invitation, safe='')}", None
    try:
        answer = service_request(url, method, data, api_key=api_key, timeout_s=10.0)
    except RoomKeysUnavailableError as exc:
        print(f"facecodec-rooms: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(json.loads(answer), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
