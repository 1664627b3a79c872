"""Model distribution over zenoh: a queryable answering model keys with artifact bytes, and a
liveliness token while the service is up (key expressions: :mod:`proto.keys`).

Confining a tenant to ``facecodec/<tenant>/**`` is the router's access control
(:mod:`transport.access`, ``docs/meeting.md``). Whatever is missing (tenant, speaker or version)
gets the one reply :data:`NO_SUCH_MODEL`, so that error replies do not tell which speaker names
exist.
"""

from __future__ import annotations

import logging
from typing import Any

from proto.keys import MODELS_QUERYABLE, model_key, parse_model_key, service_liveliness_key
from service.metrics import Metrics
from service.store import NotFoundError, Store
from transport.options import ZenohOptions
from transport.session import open_zenoh_session

__all__ = ["MODEL_ENCODING", "NO_SUCH_MODEL", "ModelDistributor"]

MODEL_ENCODING = "application/vnd.facecodec.model+zip"
#: The error reply to a model key that names no stored model, whatever part of it is unknown.
NO_SUCH_MODEL = "no model at this key"
log = logging.getLogger("facecodec.service.zenoh")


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

    def start(self) -> None:
        """Open the session and declare the queryable and token; :class:`RouterUnreachableError`
        (one line) when the router cannot be reached."""
        self._session = open_zenoh_session(self.settings.config())
        try:
            self._queryable = self._session.declare_queryable(MODELS_QUERYABLE, self._on_query)
            self._token = self._session.liveliness().declare_token(service_liveliness_key(self.instance))
        except BaseException:
            self._session.close()
            self._session = None
            raise

    def close(self) -> None:
        for thing in (self._token, self._queryable):
            if thing is not None:
                thing.undeclare()
        if self._session is not None:
            self._session.close()
        self._session = self._queryable = self._token = None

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
