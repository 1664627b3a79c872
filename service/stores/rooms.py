"""Where the room-key authority (``service/rooms.py``) keeps every room: one row a room in the
service's database, so that every service instance on one PostgreSQL shares them, and one
SQLite service keeps them over a restart.

A room is held by one caller at a time, for one transaction: on PostgreSQL with a transaction
advisory lock on the room's name (so two instances creating the same room queue up rather than
collide), on SQLite with this process's lock (one process owns an SQLite database). The row
holds the room as JSON (its sender keys sealed by the authority) beside the two times a sweep
looks for: the oldest participant's last renewal and when a waiting rotation falls due.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

__all__ = ["HeldRoom", "RoomRows"]


class HeldRoom:
    """One room held for the length of a ``with`` block: ``doc`` its JSON document (``None``:
    no such room); :meth:`save` or :meth:`delete` what the block made of it."""

    def __init__(self, rows: RoomRows, conn: Connection, tenant: str, room: str, doc: Any) -> None:
        self._rows, self._conn = rows, conn
        self.tenant, self.room = tenant, room
        self.doc: dict[str, Any] | None = doc

    def save(self, doc: dict[str, Any], *, oldest_seen: float | None, settle_at: float | None) -> None:
        """Write the room (created if it was not there)."""
        values = {
            "t": self.tenant,
            "r": self.room,
            "doc": json.dumps(doc, separators=(",", ":")),
            "seen": oldest_seen,
            "settle": settle_at,
        }
        if self.doc is None:
            self._conn.execute(
                sa.text(
                    "INSERT INTO rooms (tenant, room, state, oldest_seen, settle_at) "
                    "VALUES (:t, :r, :doc, :seen, :settle)"
                ),
                values,
            )
        else:
            self._conn.execute(
                sa.text(
                    "UPDATE rooms SET state = :doc, oldest_seen = :seen, settle_at = :settle "
                    "WHERE tenant = :t AND room = :r"
                ),
                values,
            )
        self.doc = doc

    def delete(self) -> None:
        self._conn.execute(
            sa.text("DELETE FROM rooms WHERE tenant = :t AND room = :r"), {"t": self.tenant, "r": self.room}
        )
        self.doc = None

    def count_rooms(self) -> int:
        """Rooms the tenant has now; on PostgreSQL the tenant is held too, until the block ends
        (so that two instances opening rooms at once cannot pass its limit together)."""
        if not self._rows.is_sqlite:
            self._conn.execute(
                sa.text("SELECT pg_advisory_xact_lock(hashtextextended(:k, 0))"), {"k": self.tenant}
            )
        return self._rows.count(self.tenant, conn=self._conn)


class RoomRows:
    """The ``rooms`` and ``room_leave_tokens`` tables (migration 0008) of one engine."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.is_sqlite = engine.dialect.name == "sqlite"
        #: On SQLite, one room operation of this process at a time.
        self._lock = threading.RLock()

    @classmethod
    def in_memory(cls) -> RoomRows:
        """Rows of an in-memory SQLite database of their own (the schema's migrations applied)."""
        from service.migrations import migrate_to_head

        engine = sa.create_engine(
            "sqlite://", connect_args={"check_same_thread": False}, poolclass=sa.pool.StaticPool
        )
        migrate_to_head(engine)
        return cls(engine)

    @contextmanager
    def _tx(self) -> Iterator[Connection]:
        with self._lock if self.is_sqlite else _nothing(), self.engine.begin() as conn:
            yield conn

    @contextmanager
    def hold(self, tenant: str, room: str) -> Iterator[HeldRoom]:
        """The room, held until the block ends; the block's writes commit together at its end
        (and none of them when it raises)."""
        with self._tx() as conn:
            yield self._held_in(conn, tenant, room)

    @contextmanager
    def hold_each(self, rooms: list[tuple[str, str]]) -> Iterator[Iterator[HeldRoom]]:
        """Each of ``rooms`` (``(tenant, room)`` in that order) held in turn within one
        transaction, every one until it commits (a sweep: one commit, not one a room)."""
        with self._tx() as conn:
            yield (self._held_in(conn, tenant, room) for tenant, room in sorted(rooms))

    def _held_in(self, conn: Connection, tenant: str, room: str) -> HeldRoom:
        if not self.is_sqlite:
            key = f"{tenant}/{room}"
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(hashtextextended(:k, 1))"), {"k": key})
        row = conn.execute(
            sa.text("SELECT state FROM rooms WHERE tenant = :t AND room = :r"), {"t": tenant, "r": room}
        ).first()
        return HeldRoom(self, conn, tenant, room, None if row is None else json.loads(row[0]))

    def count(self, tenant: str, *, conn: Connection | None = None) -> int:
        """How many rooms ``tenant`` has open."""
        if conn is None:
            with self._tx() as own:
                return self.count(tenant, conn=own)
        return int(
            conn.execute(sa.text("SELECT COUNT(*) FROM rooms WHERE tenant = :t"), {"t": tenant}).scalar_one()
        )

    def rooms_of(self, tenant: str) -> list[str]:
        with self._tx() as conn:
            rows = conn.execute(
                sa.text("SELECT room FROM rooms WHERE tenant = :t ORDER BY room"), {"t": tenant}
            )
            return [r[0] for r in rows]

    def due(self, *, lapsed_before: float, now: float) -> list[tuple[str, str]]:
        """Rooms with a participant last heard from before ``lapsed_before`` or a rotation due
        by ``now`` (what a sweep settles)."""
        with self._tx() as conn:
            rows = conn.execute(
                sa.text(
                    "SELECT tenant, room FROM rooms WHERE oldest_seen < :lapsed OR settle_at <= :now "
                    "ORDER BY tenant, room"
                ),
                {"lapsed": lapsed_before, "now": now},
            )
            return [(r[0], r[1]) for r in rows]

    def spend_token(self, caller: str, *, now: float, burst: float, per_s: float) -> bool:
        """Take one token of ``caller``'s bucket (``burst`` tokens, refilled at ``per_s``);
        ``False`` when it is empty. Buckets full again are forgotten."""
        with self._tx() as conn:
            conn.execute(
                sa.text(
                    "INSERT INTO room_leave_tokens (caller, tokens, counted_at) VALUES (:c, :b, :now) "
                    "ON CONFLICT (caller) DO NOTHING"
                ),
                {"c": caller, "b": burst, "now": now},
            )
            lock = "" if self.is_sqlite else " FOR UPDATE"
            tokens, at = conn.execute(
                sa.text(f"SELECT tokens, counted_at FROM room_leave_tokens WHERE caller = :c{lock}"),
                {"c": caller},
            ).one()
            tokens = min(burst, float(tokens) + max(now - float(at), 0.0) * per_s)
            if tokens < 1.0:
                return False
            conn.execute(
                sa.text("UPDATE room_leave_tokens SET tokens = :t, counted_at = :now WHERE caller = :c"),
                {"c": caller, "t": tokens - 1.0, "now": now},
            )
            conn.execute(
                sa.text("DELETE FROM room_leave_tokens WHERE tokens + (:now - counted_at) * :per >= :b"),
                {"now": now, "per": per_s, "b": burst},
            )
            return True

    def secret_check(self, sealed: str) -> str:
        """The check value the room-key secret sealed first (``sealed`` is stored if none is)."""
        with self._tx() as conn:
            conn.execute(
                sa.text(
                    "INSERT INTO room_secret_check (id, sealed) VALUES (1, :s) ON CONFLICT (id) DO NOTHING"
                ),
                {"s": sealed},
            )
            return str(
                conn.execute(sa.text("SELECT sealed FROM room_secret_check WHERE id = 1")).scalar_one()
            )


@contextmanager
def _nothing() -> Iterator[None]:
    yield
