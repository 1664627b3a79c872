"""Model distribution over zenoh: a queryable answering model keys with artifact bytes, and a
liveliness token while the service is up (key expressions: :mod:`proto.keys`).

Confining a tenant to ``facecodec/<tenant>/**`` is the router's access control
(:mod:`transport.access`, ``docs/meeting.md``). Whatever is missing (tenant, speaker or version)
gets the one reply :data:`NO_SUCH_MODEL`, so that error replies do not tell which speaker names
exist.

Several instances on one PostgreSQL (whose blobs one object store holds) would each answer every
query, and decoders ask every queryable: so only one of them declares the queryable, the holder
of a PostgreSQL session advisory lock (:class:`QueryableLease`); the others try for it every
:data:`LEASE_POLL_S`, and take over within about that long after the holder is gone (its
connection closes with it). On SQLite the one instance always answers.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from proto.keys import MODELS_QUERYABLE, model_key, parse_model_key, service_liveliness_key
from service.metrics import Metrics
from service.store import NotFoundError, Store
from transport.options import ZenohOptions
from transport.session import open_zenoh_session

__all__ = ["MODEL_ENCODING", "NO_SUCH_MODEL", "ModelDistributor", "QueryableLease"]

MODEL_ENCODING = "application/vnd.facecodec.model+zip"
#: The error reply to a model key that names no stored model, whatever part of it is unknown.
NO_SUCH_MODEL = "no model at this key"
log = logging.getLogger("facecodec.service.zenoh")
#: How often an instance that does not answer model queries tries to take over (seconds).
LEASE_POLL_S = 1.0
#: The session advisory lock of the instance that answers model queries.
QUERYABLE_LOCK_KEY = 0x66636F64_65630002


class QueryableLease:
    """Whether this instance is the one that answers model queries: on PostgreSQL, while it holds
    the session advisory lock :data:`QUERYABLE_LOCK_KEY` on a connection of its own; on SQLite,
    always."""

    def __init__(self, engine: Engine) -> None:
        self._engine = engine
        #: Whether other instances may share the database (PostgreSQL).
        self.shared = engine.dialect.name != "sqlite"
        self._conn: Connection | None = None

    def held(self) -> bool:
        """Take the lock if free, check it is still held; ``False`` when another instance has it
        or the database does not answer."""
        if not self.shared:
            return True
        try:
            if self._conn is None:
                conn = self._engine.connect()
                got = conn.execute(sa.text("SELECT pg_try_advisory_lock(:k)"), {"k": QUERYABLE_LOCK_KEY})
                if not got.scalar_one():
                    conn.close()
                    return False
                conn.commit()
                self._conn = conn
            else:
                self._conn.execute(sa.text("SELECT 1"))  # the lock lives as long as this connection
                self._conn.commit()
            return True
        except sa.exc.DBAPIError:
            self.release()
            return False

    def release(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                # Closed for good, not handed back to the pool: the server's session ends, and
                # its advisory lock with it.
                conn.invalidate()
                conn.close()
            except sa.exc.DBAPIError:
                pass


class ModelDistributor:
    """Serves ``facecodec/<tenant>/models/<speaker>/<version|current>`` from ``store``."""

    def __init__(
        self, store: Store, settings: ZenohOptions, *, instance: str, metrics: Metrics | None = None
    ) -> None:
        self.store = store
        self.settings = settings
        self.instance = instance
        self.metrics = metrics
        self._session: Any = None
        self._queryable: Any = None
        self._token: Any = None
        self._lease = QueryableLease(store.db.engine)
        self._stop = threading.Event()
        self._watcher: threading.Thread | None = None
        self._lock = threading.Lock()

    @property
    def answering(self) -> bool:
        """Whether this instance's queryable is declared now."""
        return self._queryable is not None

    def start(self) -> None:
        """Open the session and declare the token, and the queryable while this instance holds
        the lease; :class:`RouterUnreachableError` (one line) when the router cannot be reached."""
        self._session = open_zenoh_session(self.settings.config())
        try:
            self._token = self._session.liveliness().declare_token(service_liveliness_key(self.instance))
            self._follow_lease()
        except BaseException:
            self._session.close()
            self._session = None
            raise
        if self._lease.shared:
            self._watcher = threading.Thread(target=self._watch, name="model-queryable-lease", daemon=True)
            self._watcher.start()

    def _watch(self) -> None:
        while not self._stop.wait(LEASE_POLL_S):
            try:
                self._follow_lease()
            except Exception:  # the watcher never dies; it tries again
                log.exception("model queryable lease")

    def _follow_lease(self) -> None:
        """Declare the queryable when the lease is ours, undeclare it when it is not any more."""
        with self._lock:
            held = self._lease.held()
            if held and self._queryable is None and self._session is not None:
                self._queryable = self._session.declare_queryable(MODELS_QUERYABLE, self._on_query)
                log.info("this instance (%s) answers model queries", self.instance)
            elif not held and self._queryable is not None:
                self._queryable.undeclare()
                self._queryable = None
                log.warning("this instance (%s) no longer answers model queries", self.instance)

    def close(self) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=10)
        with self._lock:
            for thing in (self._token, self._queryable):
                if thing is not None:
                    thing.undeclare()
            if self._session is not None:
                self._session.close()
            self._session = self._queryable = self._token = None
            self._lease.release()

    def _count(self, outcome: str, key: str) -> None:
        log.info("zenoh model query %s: %s", key, outcome)
        if self.metrics is not None:
            self.metrics.zenoh_query(outcome)

    def _on_query(self, query: Any) -> None:
        with query:
            key = str(query.key_expr)
            try:
                tenant, speaker, version = parse_model_key(key)
            except ValueError as exc:
                self._count("bad_key", key)
                query.reply_err(
                    f"{exc}; ask for a concrete key facecodec/<tenant>/models/<speaker>/<version|current>"
                )
                return
            try:
                record, data = self.store.models.read(tenant, speaker, version)
            except NotFoundError:
                self._count("not_found", key)
                query.reply_err(NO_SUCH_MODEL)
                return
            except Exception:
                log.exception("zenoh model query %s failed", key)
                self._count("error", key)
                query.reply_err("the service could not read this model")
                return
            self._count("ok", key)
            query.reply(
                model_key(tenant, speaker, version),
                data,
                encoding=MODEL_ENCODING,
                attachment=record.version_id.encode("ascii"),
            )
