"""uvicorn's h11 protocol with the bounds uvicorn lacks: a header timeout and a limit of
connections per client address.

uvicorn alone keeps a connection that never sends a byte for ever, and counts it against
``limit_concurrency``: an outside test's 1,000 idle connections made it answer 503 to every
request for as long as they were held. Here a connection whose request headers have not all
arrived within ``header_timeout_s`` of its start (or of the end of its previous response) is
closed, and one address may hold at most ``per_address`` connections at once (the next are
closed at once); ``trusted`` addresses (the reverse proxy in front, which enforces its own
per-address limits, ``deploy/nginx/``) are exempt.

Headers: h11 bounds what it buffers of headers that arrive in pieces
(``h11_max_incomplete_event_size``, :mod:`service.cli`), but not headers that arrive in one read
(an outside test's 100 KB header line and 5,000 headers were accepted): :class:`HeaderLimits`,
an ASGI middleware of the app whatever server runs it, answers those 431.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import Counter
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["MAX_HEADER_BYTES", "MAX_HEADERS", "HeaderLimits", "bounded_protocol"]

#: A request's headers, names and values: at most this many, of at most this many bytes in all.
MAX_HEADERS = 100
MAX_HEADER_BYTES = 16 * 1024

log = logging.getLogger("facecodec.service.http")


def bounded_protocol(
    *, header_timeout_s: float, per_address: int, trusted: frozenset[str] = frozenset()
) -> type[asyncio.Protocol]:
    """A protocol class for ``uvicorn.Config(http=...)`` with these bounds (one class per
    server: it counts that server's connections per address)."""
    if not header_timeout_s > 0 or per_address < 1:
        raise ValueError("header_timeout_s and per_address must be positive")
    open_per_address: Counter[str] = Counter()

    class BoundedH11Protocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None
        _address: str | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            address = self.client[0] if self.client else None
            if address is not None and address not in trusted:
                self._address = address
                open_per_address[address] += 1
                if open_per_address[address] > per_address:
                    if open_per_address[address] == per_address + 1:
                        log.warning(
                            "%s holds %d connections, the most one address may: closing more",
                            address,
                            per_address,
                        )
                    transport.close()
                    return
            self._arm_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_header_timer()
            if self._address is not None:
                open_per_address[self._address] -= 1
                if open_per_address[self._address] <= 0:
                    del open_per_address[self._address]
                self._address = None
            super().connection_lost(exc)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_header_timer()  # the next request's headers, on a kept-alive connection

        def _arm_header_timer(self) -> None:
            self._disarm_header_timer()
            self._header_timer = asyncio.get_running_loop().call_later(header_timeout_s, self._headers_late)

        def _disarm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_late(self) -> None:
            self._header_timer = None
            # IDLE: the request line and headers have not all arrived (the body, once they
            # have, is the route's to time: service.enrolment.receive_upload).
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                self.transport.close()

    return BoundedH11Protocol


class HeaderLimits:
    """ASGI middleware: a request with more than :data:`MAX_HEADERS` headers, or more than
    :data:`MAX_HEADER_BYTES` of them, is answered 431 before the app sees it."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            headers = scope["headers"]
            size = sum(len(name) + len(value) for name, value in headers)
            if len(headers) > MAX_HEADERS or size > MAX_HEADER_BYTES:
                body = json.dumps(
                    {
                        "detail": f"{len(headers)} request headers of {size} bytes: at most {MAX_HEADERS} "
                        f"headers of {MAX_HEADER_BYTES} bytes in all are accepted"
                    }
                ).encode()
                await send(
                    {
                        "type": "http.response.start",
                        "status": 431,
                        "headers": [(b"content-type", b"application/json"), (b"connection", b"close")],
                    }
                )
                await send({"type": "http.response.body", "body": body})
                return
        await self.app(scope, receive, send)
