"""The in-memory session: zenoh's key-expression matching, publications, queries, liveliness."""

from __future__ import annotations

import pytest

from transport.session import MemoryBus, intersects


@pytest.mark.parametrize(
    ("a", "b", "meet"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/b/c", "a/*/c", True),
        ("a/*", "a/b/c", False),
        ("a/**", "a", True),
        ("a/**", "a/b/c", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/x/y/c", True),
        ("a/*/c", "a/**", True),
        ("a/b", "a/c", False),
        ("facecodec/t/rooms/r/*/presence", "facecodec/t/rooms/r/alice/presence", True),
        ("facecodec/t/rooms/r/*/presence", "facecodec/t/rooms/r/alice/params", False),
    ],
)
def test_key_expressions_meet_as_in_zenoh(a: str, b: str, meet: bool) -> None:
    assert intersects(a, b) is meet and intersects(b, a) is meet


def test_publications_queries_and_tokens_between_sessions() -> None:
    bus = MemoryBus()
    one, two = bus.session(), bus.session()
    got = []
    sub = two.subscribe("room/*/params", got.append)
    one.publisher("room/alice/params").put(b"frame")
    one.put("room/alice/fap", b"not for it")
    assert [(s.key, s.payload) for s in got] == [("room/alice/params", b"frame")]
    sub.undeclare()
    one.put("room/alice/params", b"after")
    assert len(got) == 1

    two.queryable("room/alice/info", lambda q: q.reply("room/alice/info", '{"v": 1}'))
    two.queryable("room/bob/info", lambda q: q.reply_err("no"))
    replies = one.query_all("room/*/info", timeout_s=1.0)
    assert sorted((r.key, r.ok, r.text()) for r in replies) == [
        ("room/*/info", False, "no"),
        ("room/alice/info", True, '{"v": 1}'),
    ]
    ended = []
    one.query("room/nobody/info", on_reply=ended.append, on_done=lambda: ended.append("done"), timeout_s=1.0)
    assert ended == ["done"]

    seen = []
    two.token("room/alice/presence")
    one.watch("room/*/presence", lambda s: seen.append((s.key, s.kind)), history=True)
    token = two.token("room/bob/presence")
    token.undeclare()
    two.close()  # alice's token goes with its session
    assert seen == [
        ("room/alice/presence", "put"),
        ("room/bob/presence", "put"),
        ("room/bob/presence", "delete"),
        ("room/alice/presence", "delete"),
    ]
