"""One scenario, two transports: the in-memory bus the loops' tests use behaves as a real zenoh
session on loopback does (publications, key-expression matching, queries with ok and error
replies, a query nobody answers, liveliness tokens and their end with the session).

zenoh delivers on its own threads and a declaration takes a moment to reach the other session,
so each step waits (boundedly) for what it expects; the in-memory bus delivers at once.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

import pytest

from tests.helpers.waiting import free_port, wait_for
from transport.config import zenoh_config
from transport.session import MemoryBus, Reply, Sample, Session, open_zenoh

Pair = tuple[Session, Session, Callable[[], None]]


@contextmanager
def memory_pair() -> Iterator[Pair]:
    bus = MemoryBus()
    one, two = bus.session(), bus.session()
    yield one, two, two.close


@contextmanager
def zenoh_pair() -> Iterator[Pair]:
    pytest.importorskip("zenoh")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_zenoh(zenoh_config(mode="peer", listen=[endpoint])) as one, ExitStack() as second:
        two = second.enter_context(open_zenoh(zenoh_config(mode="peer", connect=[endpoint])))
        wait_for(lambda: list(one.zenoh.info.peers_zid()), timeout=10, interval=0.05)
        yield one, two, second.close


PAIRS = {"memory": memory_pair, "zenoh": zenoh_pair}


@pytest.fixture(params=sorted(PAIRS))
def pair(request) -> Iterator[Pair]:
    with PAIRS[request.param]() as sessions:
        yield sessions


def until(predicate: Callable[[], object]) -> object:
    return wait_for(predicate, timeout=10, interval=0.05)


def test_publications_reach_the_matching_subscribers_only(pair: Pair) -> None:
    one, two, _ = pair
    got: list[Sample] = []
    lock = threading.Lock()

    def keep(sample: Sample) -> None:
        with lock:
            got.append(sample)

    subscription = two.subscribe("room/*/params", keep)
    params, fap = one.publisher("room/alice/params"), one.publisher("room/alice/fap")

    def delivered() -> bool:
        fap.put(b"not for it")
        params.put(b"frame")
        return bool(got)

    until(delivered)
    assert {(s.key, s.payload, s.kind) for s in got} == {("room/alice/params", b"frame", "put")}
    subscription.undeclare()
    time.sleep(0.1)  # anything in flight has arrived
    with lock:
        seen = len(got)
    params.put(b"after")
    time.sleep(0.2)
    assert len(got) == seen  # nothing after the undeclaration


def test_queries_collect_ok_and_error_replies_and_end_when_nobody_answers(pair: Pair) -> None:
    one, two, _ = pair
    two.queryable("room/alice/info", lambda q: q.reply("room/alice/info", '{"v": 1}'))
    two.queryable("room/bob/info", lambda q: q.reply_err("no"))
    expected = [("room/*/info", False, "no"), ("room/alice/info", True, '{"v": 1}')]

    def answered() -> list[Reply] | None:
        replies = one.query_all("room/*/info", timeout_s=1.0)
        return replies if len(replies) == 2 else None

    replies = until(answered)
    assert isinstance(replies, list)
    assert sorted((r.key, r.ok, r.text()) for r in replies) == expected
    ended: list[object] = []
    done = threading.Event()
    one.query(
        "room/nobody/info",
        on_reply=ended.append,
        on_done=lambda: (ended.append("done"), done.set()),
        timeout_s=1.0,
    )
    assert done.wait(5.0) and ended == ["done"]


def test_tokens_are_seen_with_their_history_and_end_with_their_session(pair: Pair) -> None:
    one, two, close_two = pair
    events: list[tuple[str, str]] = []
    lock = threading.Lock()

    def keep(sample: Sample) -> None:
        with lock:
            events.append((sample.key, sample.kind))

    def of(key: str) -> list[str]:
        with lock:
            return [kind for k, kind in events if k == key]

    alice = two.token("room/alice/presence")  # kept: a zenoh token not referenced is undeclared
    time.sleep(0.2)  # the token has reached the other session before it watches
    one.watch("room/*/presence", keep, history=True)
    until(lambda: of("room/alice/presence") == ["put"])  # declared before the watch: history
    bob = two.token("room/bob/presence")
    until(lambda: of("room/bob/presence") == ["put"])
    bob.undeclare()
    until(lambda: of("room/bob/presence") == ["put", "delete"])
    close_two()  # alice's token goes with its session
    until(lambda: of("room/alice/presence") == ["put", "delete"])
    del alice
    assert {k for k, _ in events} == {"room/alice/presence", "room/bob/presence"}
