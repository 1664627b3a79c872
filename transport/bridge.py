"""The zenoh remote-api bridge that carries meeting pages into zenoh (``docs/meeting.md``).

A browser cannot speak zenoh's transports; ``@eclipse-zenoh/zenoh-ts`` talks over a WebSocket to
``zenoh-bridge-remote-api``, the standalone bridge of the same project, which holds a real zenoh
session. facecodec runs one bridge per tenant as a zenoh **client of the router with that
tenant's decoder credentials** (``decoder-<tenant>``), so the router's access control applies to
every page as to any decoder. The bridge's WebSocket is anonymous upstream: it listens on
loopback only, behind nginx, which lets a page through only with a ticket of that tenant
(``service/routes/browser.py``, ``deploy/nginx/facecodec-service.conf``).

``make bridge`` builds :data:`BRIDGE_VERSION` with cargo (like ``make zenohd``); its version must
be the router's (:data:`transport.zenohd.ZENOHD_VERSION`): ``python -m transport.bridge --check``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from transport.access import subject_names
from transport.zenohd import ZENOHD_VERSION

__all__ = ["BRIDGE_VERSION", "bridge_command", "bridge_config", "bridge_version", "find_bridge"]

#: The bridge release ``make bridge`` builds: the router's (a test keeps them equal).
BRIDGE_VERSION = "1.10.2"
EXECUTABLE = "zenoh-bridge-remote-api"
LOCAL_BUILD = Path(__file__).resolve().parents[1] / ".zenohd" / "bin" / EXECUTABLE


def find_bridge() -> Path | None:
    """``$FACECODEC_BRIDGE``, else ``make bridge``'s build, else the bridge on the PATH."""
    given = os.environ.get("FACECODEC_BRIDGE")
    if given:
        return Path(given)
    if LOCAL_BUILD.is_file():
        return LOCAL_BUILD
    found = shutil.which(EXECUTABLE)
    return None if found is None else Path(found)


def bridge_version(path: Path) -> str:
    """The version ``path --version`` prints; ``ValueError`` when it prints none."""
    try:
        done = subprocess.run([str(path), "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ValueError(f"{path}: cannot run it ({exc})") from None
    match = re.search(rf"{EXECUTABLE} v(\d+\.\d+\.\d+)", done.stdout + done.stderr)
    if match is None:
        raise ValueError(f"{path} --version printed no {EXECUTABLE} version: {done.stdout[-200:]!r}")
    return match.group(1)


def bridge_config(
    *, tenant: str, connect: str, password: str | None = None, tls: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The bridge's zenoh config: a client of the router at ``connect`` (``tcp/...`` or
    ``tls/...``) as ``tenant``'s decoder, by user name and ``password`` or by the mutual-TLS
    client certificate of ``tls`` (a ``transport.link.tls`` table whose certificate's common name
    is ``decoder.<tenant>``); no scouting, listening on nothing, no admin space."""
    user, _ = subject_names("decoder", tenant)
    if (password is None) == (tls is None):
        raise ValueError("the bridge authenticates by a password or by a TLS certificate, one of them")
    transport: dict[str, Any] = (
        {"auth": {"usrpwd": {"user": user, "password": password}}} if tls is None else {"link": {"tls": tls}}
    )
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
    }


def bridge_command(config_file: str | os.PathLike[str], *, ws_port: int) -> list[str]:
    """The bridge's command line: its zenoh config, the WebSocket on 127.0.0.1:``ws_port``."""
    path = find_bridge()
    if path is None:
        raise FileNotFoundError(f"{EXECUTABLE} is not installed (make bridge)")
    # The admin space closed: a page must not read the bridge's config (its credentials' paths,
    # a password in user-name mode) or sessions.
    return [
        str(path),
        "-c",
        str(config_file),
        "--ws-port",
        f"127.0.0.1:{int(ws_port)}",
        "--adminspace-permissions",
        "none",
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m transport.bridge", description=__doc__.splitlines()[0])
    p.add_argument("--check", nargs="?", const="", metavar="PATH", help="check a bridge (default: found one)")
    args = p.parse_args(argv)
    path = Path(args.check) if args.check else find_bridge()
    if path is None:
        print(f"{EXECUTABLE}: not installed (make bridge)", file=sys.stderr)
        return 1
    try:
        found = bridge_version(path)
    except ValueError as exc:
        print(f"{EXECUTABLE}: {exc}", file=sys.stderr)
        return 1
    if found != ZENOHD_VERSION:
        print(
            f"{EXECUTABLE}: {found} at {path} is not the router's {ZENOHD_VERSION} (make bridge)",
            file=sys.stderr,
        )
        return 1
    print(f"{EXECUTABLE} {found} at {path} is the router's version")
    return 0


if __name__ == "__main__":
    sys.exit(main())
