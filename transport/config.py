"""zenoh session configuration: the one place where facecodec builds a zenoh config.

Explicit endpoints only: no multicast scouting, no gossip-learned links (so a session talks
exactly to the endpoints it is given), no 500 ms scouting delay (``../shared/reference/
zenoh-notes.md`` sections 0 and A.1). Sessions must be used as context managers (``with``) so
that processes never hang at exit.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["free_loopback_port", "zenoh_config"]


def zenoh_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    extra: Mapping[str, Any] | None = None,
    config_file: str | os.PathLike[str] | None = None,
) -> Any:
    """A ``zenoh.Config`` for ``mode`` (``peer``, ``client``, ``router``) with only these endpoints.

    ``config_file`` (a zenoh JSON5 config, e.g. a client's credentials and TLS settings:
    ``transport/auth/usrpwd``, ``transport/link/tls``, ``docs/meeting.md``) is the base; the mode,
    the scouting settings and the endpoints given here override it (endpoints only when given).

    Raises
    ------
    ValueError
        An unknown mode, or a config file zenoh cannot read (named).
    """
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    if config_file is None:
        conf = zenoh.Config()
    else:
        try:
            conf = zenoh.Config.from_file(str(config_file))
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise ValueError(f"zenoh config {config_file}: {exc}") from None
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    if config_file is None or listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if config_file is None or connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tests, benchmarks and ``make demo``, which start
    every server on a loopback port of its own)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
