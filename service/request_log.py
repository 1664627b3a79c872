"""One log line per HTTP request (logger ``facecodec.service.http``): method, path, status,
duration and the tenant whose key called (set by :func:`service.routes.common.principal_of`);
never the key. A pure ASGI middleware, so streamed responses (progress events) pass untouched;
their line comes when the stream ends."""

from __future__ import annotations

import logging
import time
from typing import Any

__all__ = ["RequestLog"]

log = logging.getLogger("facecodec.service.http")


class RequestLog:
    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope.get("type") != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = [0]

        async def sending(message: dict[str, Any]) -> None:
            if message.get("type") == "http.response.start":
                status[0] = int(message.get("status", 0))
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            state = scope.get("state") or {}
            log.info(
                "%s %s %s %.1f ms",
                scope.get("method", "?"),
                scope.get("path", "?"),
                status[0] or "-",
                1000 * (time.perf_counter() - started),
                extra={"tenant": state.get("tenant") or "-"},
            )
