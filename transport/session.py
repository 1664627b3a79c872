"""The session interface the encoder's and decoder's loops talk through, and two implementations:
:class:`ZenohSession` (a ``zenoh.Session``) and :class:`MemorySession` (an in-process bus, for
unit tests of those loops without a network).

The interface is the part of zenoh facecodec uses: publish, subscribe, answer queries, ask
(asynchronously, or waiting for every reply), liveliness tokens and watching them. Callbacks run
on the transport's threads (zenoh's, or the caller's for the memory bus) and must only hand work
on; they get plain values (:class:`Sample`, :class:`Reply`, :class:`Query`), never zenoh objects.

Key expressions are zenoh's: chunks separated by ``/``, ``*`` one chunk, ``**`` any number of
chunks (:func:`intersects` is the memory bus's matcher; ``proto/keys.py`` names every key).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

__all__ = [
    "Sample",
    "Reply",
    "Query",
    "Declared",
    "Publisher",
    "Session",
    "ZenohSession",
    "MemoryBus",
    "MemorySession",
    "intersects",
    "open_zenoh",
    "open_zenoh_session",
    "RouterUnreachableError",
]


@dataclass(frozen=True, slots=True)
class Sample:
    """A publication or a liveliness change: ``kind`` is ``"put"`` or ``"delete"``."""

    key: str
    payload: bytes = b""
    kind: str = "put"

    def text(self) -> str:
        return self.payload.decode("utf-8", "replace")


@dataclass(frozen=True, slots=True)
class Reply:
    """One answer to a query: ``ok`` False is an error reply (its payload says why)."""

    key: str
    payload: bytes
    ok: bool = True

    def text(self) -> str:
        return self.payload.decode("utf-8", "replace")


class Query:
    """A query as a queryable sees it; answer with :meth:`reply` (or :meth:`reply_err`) before
    the callback returns."""

    def __init__(self, key: str, answer: Callable[[Reply], None]) -> None:
        self.key = key
        self._answer = answer

    def reply(self, key: str, payload: bytes | str, *, encoding: str | None = None) -> None:
        del encoding  # carried by zenoh, not needed by any reader here
        self._answer(Reply(key, payload.encode() if isinstance(payload, str) else bytes(payload)))

    def reply_err(self, payload: bytes | str) -> None:
        self._answer(
            Reply(self.key, payload.encode() if isinstance(payload, str) else bytes(payload), ok=False)
        )


class Declared(Protocol):
    def undeclare(self) -> None: ...


class Publisher(Protocol):
    def put(self, payload: bytes | str) -> None: ...

    def undeclare(self) -> None: ...


class Session(Protocol):
    """What the loops use of a zenoh session."""

    def publisher(self, key: str, *, encoding: str | None = None) -> Publisher: ...

    def subscribe(self, key_expr: str, on_sample: Callable[[Sample], None]) -> Declared: ...

    def queryable(self, key_expr: str, on_query: Callable[[Query], None]) -> Declared: ...

    def query(
        self,
        selector: str,
        *,
        on_reply: Callable[[Reply], None],
        on_done: Callable[[], None] | None = None,
        timeout_s: float,
    ) -> None: ...

    def query_all(self, selector: str, *, timeout_s: float) -> list[Reply]: ...

    def token(self, key: str) -> Declared: ...

    def watch(
        self, key_expr: str, on_sample: Callable[[Sample], None], *, history: bool = True
    ) -> Declared: ...


# -- zenoh ------------------------------------------------------------------------------------------
class ZenohSession:
    """:class:`Session` over an open ``zenoh.Session`` (which the caller opens and closes)."""

    def __init__(self, session: Any) -> None:
        self.zenoh = session

    def publisher(self, key: str, *, encoding: str | None = None) -> Publisher:
        if encoding is None:
            return self.zenoh.declare_publisher(key)  # type: ignore[no-any-return]
        return self.zenoh.declare_publisher(key, encoding=encoding)  # type: ignore[no-any-return]

    def subscribe(self, key_expr: str, on_sample: Callable[[Sample], None]) -> Declared:
        return self.zenoh.declare_subscriber(  # type: ignore[no-any-return]
            key_expr, lambda s: on_sample(Sample(str(s.key_expr), s.payload.to_bytes(), _kind(s)))
        )

    def queryable(self, key_expr: str, on_query: Callable[[Query], None]) -> Declared:
        def handle(query: Any) -> None:
            with query:

                def answer(reply: Reply) -> None:
                    if reply.ok:
                        query.reply(reply.key, reply.payload)
                    else:
                        query.reply_err(reply.payload)

                on_query(Query(str(query.key_expr), answer))

        return self.zenoh.declare_queryable(key_expr, handle)  # type: ignore[no-any-return]

    def query(
        self,
        selector: str,
        *,
        on_reply: Callable[[Reply], None],
        on_done: Callable[[], None] | None = None,
        timeout_s: float,
    ) -> None:
        import zenoh

        def handle(reply: Any) -> None:
            if reply.ok is not None:
                on_reply(Reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                on_reply(Reply(selector, reply.err.payload.to_bytes(), ok=False))

        # indirect=False: on zenoh's own thread (callbacks only hand work on), not on a Python
        # thread of each query's own, so that a crowd of queries costs no threads.
        self.zenoh.get(
            selector,
            handler=zenoh.handlers.Callback(handle, drop=on_done or (lambda: None), indirect=False),
            timeout=timeout_s,
            **_every_reply(),
        )

    def query_all(self, selector: str, *, timeout_s: float) -> list[Reply]:
        out = []
        for reply in self.zenoh.get(selector, timeout=timeout_s, **_every_reply()):
            if reply.ok is not None:
                out.append(Reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                out.append(Reply(selector, reply.err.payload.to_bytes(), ok=False))
        return out

    def token(self, key: str) -> Declared:
        return self.zenoh.liveliness().declare_token(key)  # type: ignore[no-any-return]

    def watch(self, key_expr: str, on_sample: Callable[[Sample], None], *, history: bool = True) -> Declared:
        return self.zenoh.liveliness().declare_subscriber(  # type: ignore[no-any-return]
            key_expr, lambda s: on_sample(Sample(str(s.key_expr), b"", _kind(s))), history=history
        )


def _every_reply() -> dict[str, Any]:
    import zenoh

    # Every queryable is asked and every reply handed over, for the caller to judge: with zenoh's
    # defaults (the best-matching queryable, replies for one key consolidated) a rogue queryable
    # could answer in the genuine one's place and suppress it.
    return {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}


def _kind(sample: Any) -> str:
    import zenoh

    return "put" if sample.kind == zenoh.SampleKind.PUT else "delete"


class RouterUnreachableError(RuntimeError):
    """No zenoh session could be opened: the message is one line naming the endpoints and what
    to check."""


def open_zenoh_session(config: Any) -> Any:
    """``zenoh.open(config)``; :class:`RouterUnreachableError` (one line: the mode, the endpoints,
    zenoh's reason, what to check) instead of zenoh's error."""
    import zenoh

    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        try:
            mode = json.loads(config.get_json("mode"))
            endpoints = json.loads(config.get_json("connect/endpoints"))
        except (zenoh.ZError, ValueError, AttributeError):
            mode, endpoints = "?", []
        if isinstance(endpoints, dict):  # zenoh's per-mode form
            endpoints = endpoints.get(mode, [])
        reason = str(exc).split(" at /", 1)[0].strip()
        where = ", ".join(map(str, endpoints)) or "no endpoint (--zenoh-connect)"
        raise RouterUnreachableError(
            f"cannot open a zenoh session ({mode}) to {where}: {reason}; check that the router runs there "
            "(facecodec-router or zenohd), the address and port, and the user name and password in "
            "--zenoh-config (the router refuses a wrong one the same way)"
        ) from None


@contextmanager
def open_zenoh(config: Any) -> Iterator[ZenohSession]:
    """A zenoh session of ``config`` (``transport.config.zenoh_config``), closed at the end;
    :class:`RouterUnreachableError` when it cannot be opened."""
    session = open_zenoh_session(config)
    try:
        yield ZenohSession(session)
    finally:
        session.close()


# -- in memory --------------------------------------------------------------------------------------
def intersects(a: str, b: str) -> bool:
    """Whether key expressions ``a`` and ``b`` have a key in common (``*``: one chunk, ``**``:
    any number of chunks, on either side)."""
    return _meet(tuple(a.split("/")), tuple(b.split("/")))


def _meet(a: tuple[str, ...], b: tuple[str, ...]) -> bool:
    if not a or not b:
        return all(c == "**" for c in a + b)
    if a[0] == "**":
        return _meet(a[1:], b) or _meet(a, b[1:])
    if b[0] == "**":
        return _meet(a, b[1:]) or _meet(a[1:], b)
    return (a[0] == b[0] or "*" in (a[0], b[0])) and _meet(a[1:], b[1:])


@dataclass(slots=True)
class _Entry:
    owner: MemorySession
    key_expr: str
    callback: Callable[[Any], None]
    kind: str  # "subscriber", "queryable", "token", "watch"
    live: bool = True

    def undeclare(self) -> None:
        self.owner.bus._undeclare(self)


@dataclass
class MemoryBus:
    """An in-process zenoh: sessions on one bus see each other's publications, queryables and
    tokens, delivered synchronously on the caller's thread."""

    entries: list[_Entry] = field(default_factory=list)
    lock: threading.RLock = field(default_factory=threading.RLock)

    def session(self) -> MemorySession:
        return MemorySession(self)

    def _declare(self, entry: _Entry) -> _Entry:
        with self.lock:
            self.entries.append(entry)
            watchers = (
                [e for e in self.entries if e.kind == "watch" and e.live] if entry.kind == "token" else []
            )
        for w in watchers:
            if intersects(w.key_expr, entry.key_expr):
                w.callback(Sample(entry.key_expr, b"", "put"))
        return entry

    def _undeclare(self, entry: _Entry) -> None:
        with self.lock:
            if not entry.live:
                return
            entry.live = False
            self.entries.remove(entry)
            watchers = [e for e in self.entries if e.kind == "watch"] if entry.kind == "token" else []
        for w in watchers:
            if intersects(w.key_expr, entry.key_expr):
                w.callback(Sample(entry.key_expr, b"", "delete"))

    def _matching(self, kind: str, key_expr: str) -> list[_Entry]:
        with self.lock:
            return [e for e in self.entries if e.kind == kind and e.live and intersects(e.key_expr, key_expr)]


class _MemoryPublisher:
    def __init__(self, session: MemorySession, key: str) -> None:
        self._session, self._key = session, key

    def put(self, payload: bytes | str) -> None:
        self._session.put(self._key, payload)

    def undeclare(self) -> None:
        return None


class MemorySession:
    """:class:`Session` on a :class:`MemoryBus`; :meth:`close` undeclares what it declared
    (its tokens disappear, as when a zenoh session ends)."""

    def __init__(self, bus: MemoryBus) -> None:
        self.bus = bus

    def put(self, key: str, payload: bytes | str) -> None:
        data = payload.encode() if isinstance(payload, str) else bytes(payload)
        for entry in self.bus._matching("subscriber", key):
            entry.callback(Sample(key, data, "put"))

    def publisher(self, key: str, *, encoding: str | None = None) -> Publisher:
        return _MemoryPublisher(self, key)

    def subscribe(self, key_expr: str, on_sample: Callable[[Sample], None]) -> Declared:
        return self.bus._declare(_Entry(self, key_expr, on_sample, "subscriber"))

    def queryable(self, key_expr: str, on_query: Callable[[Query], None]) -> Declared:
        return self.bus._declare(_Entry(self, key_expr, on_query, "queryable"))

    def query(
        self,
        selector: str,
        *,
        on_reply: Callable[[Reply], None],
        on_done: Callable[[], None] | None = None,
        timeout_s: float,
    ) -> None:
        for entry in self.bus._matching("queryable", selector):
            entry.callback(Query(selector, on_reply))
        if on_done is not None:
            on_done()

    def query_all(self, selector: str, *, timeout_s: float) -> list[Reply]:
        out: list[Reply] = []
        self.query(selector, on_reply=out.append, timeout_s=timeout_s)
        return out

    def token(self, key: str) -> Declared:
        return self.bus._declare(_Entry(self, key, lambda _s: None, "token"))

    def watch(self, key_expr: str, on_sample: Callable[[Sample], None], *, history: bool = True) -> Declared:
        entry = self.bus._declare(_Entry(self, key_expr, on_sample, "watch"))
        if history:
            for token in self.bus._matching("token", key_expr):
                on_sample(Sample(token.key_expr, b"", "put"))
        return entry

    def close(self) -> None:
        with self.bus.lock:
            mine = [e for e in self.bus.entries if e.owner is self]
        for entry in mine:
            self.bus._undeclare(entry)
