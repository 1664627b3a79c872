"""How many progress-event streams (``GET /v1/jobs/{id}/events``) are open, per tenant and in
all, and the bound on them: an outside test's 1,000 streams on one job slowed every request to
3.5-7.8 s (each stream polls the database), so every meeting's key renewals timed out."""

from __future__ import annotations

import threading
from collections import Counter

__all__ = ["EventStreamLimiter", "StreamSlot", "TooManyStreamsError"]


class TooManyStreamsError(Exception):
    """The tenant (or the service) has as many event streams open as it may."""


class StreamSlot:
    """One open stream's place; :meth:`release` (idempotent) gives it back."""

    def __init__(self, limiter: EventStreamLimiter, tenant: str) -> None:
        self._limiter, self._tenant, self._held = limiter, tenant, True

    def release(self) -> None:
        if self._held:
            self._held = False
            self._limiter._release(self._tenant)


class EventStreamLimiter:
    """At most ``per_tenant`` streams of one tenant and ``total`` in all, open at once."""

    def __init__(self, *, per_tenant: int, total: int) -> None:
        if per_tenant < 1 or total < per_tenant:
            raise ValueError("per_tenant must be positive and total at least per_tenant")
        self.per_tenant, self.total = per_tenant, total
        self._open: Counter[str] = Counter()
        self._lock = threading.Lock()

    def acquire(self, tenant: str) -> StreamSlot:
        """A slot for a new stream of ``tenant``; :class:`TooManyStreamsError` saying which bound."""
        with self._lock:
            if self._open[tenant] >= self.per_tenant:
                raise TooManyStreamsError(
                    f"the tenant has {self.per_tenant} progress-event streams open, the most it may: "
                    "close one, or poll GET /v1/jobs/{id}"
                )
            if sum(self._open.values()) >= self.total:
                raise TooManyStreamsError(
                    f"the service has {self.total} progress-event streams open, the most it serves: "
                    "retry later, or poll GET /v1/jobs/{id}"
                )
            self._open[tenant] += 1
        return StreamSlot(self, tenant)

    def open(self, tenant: str | None = None) -> int:
        """Streams open (of ``tenant``, or in all)."""
        with self._lock:
            return self._open[tenant] if tenant is not None else sum(self._open.values())

    def _release(self, tenant: str) -> None:
        with self._lock:
            self._open[tenant] -= 1
            if self._open[tenant] <= 0:
                del self._open[tenant]
