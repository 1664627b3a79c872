"""zenoh session configuration: the one place where facecodec builds a zenoh config.

Explicit endpoints only: no multicast scouting, no gossip-learned links (so a session talks
exactly to the endpoints it is given), no 500 ms scouting delay (``../shared/reference/
zenoh-notes.md`` sections 0 and A.1). Sessions must be used as context managers (``with``) so
that processes never hang at exit.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["zenoh_config"]


def zenoh_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    extra: Mapping[str, Any] | None = None,
) -> Any:
    """A ``zenoh.Config`` for ``mode`` (``peer``, ``client``, ``router``) with only these endpoints."""
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("scouting/delay", "0")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, json.dumps(value))
    return conf
