"""Free loopback ports and bounded waits for the tests."""

from __future__ import annotations

import time
from collections.abc import Callable

from transport.config import free_loopback_port

__all__ = ["free_port", "wait_for"]

free_port = free_loopback_port


def wait_for(predicate: Callable[[], object], *, timeout: float, interval: float = 0.2) -> object:
    """Poll ``predicate`` until it returns something truthy (bounded by ``timeout``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"condition not met within {timeout} s")
