"""The Zenoh transport: queryables, the liveliness token, replies.

Keys (``<p>`` is the configured prefix, ``<id>`` the replica id):

* ``<p>/inversion/<model>``: every replica, one queryable per model. Payload: a task;
  reply: the result document, or an error reply carrying the error document.
  The selector parameter ``?id=<result id>`` returns a stored result instead.
* ``<p>/replicas/<id>/inversion/<model>``: the same, addressed to this replica only (the
  batch client spreads tasks this way, since Zenoh itself never load-balances).
* ``<p>/replicas/<id>``: liveliness token, present while the replica runs.
* ``<p>/replicas/<id>/info``: a JSON document with ``workers`` (slots), ``models``, ...

Zenoh callbacks only validate, look up and hand over (:meth:`Service.submit`); the reply
to a solved task is sent from the pool's slot thread when the worker answers.
"""

from __future__ import annotations

import logging
from concurrent.futures import Future
from typing import TYPE_CHECKING

import zenoh

from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.zenoh_config import zenoh_config

if TYPE_CHECKING:
    from flexinv.service.app import Answer, Service

__all__ = ["ZenohFrontend"]

log = logging.getLogger(__name__)


class ZenohFrontend:
    """The queryables of one replica on one Zenoh session."""

    def __init__(self, service: Service):
        self.service = service
        cfg = service.config
        self.prefix = cfg.prefix
        self.replica_key = f"{cfg.prefix}/replicas/{cfg.replica_id}"
        self.session: zenoh.Session | None = None
        self._declared: list = []

    def start(self) -> None:
        cfg = self.service.config
        listen = cfg.zenoh_listen if (cfg.zenoh_config is None or cfg.zenoh_listen) else None
        conf = zenoh_config(cfg.zenoh_config, listen=listen, connect=cfg.zenoh_connect,
                            lease=cfg.zenoh_lease)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as exc:
            raise RuntimeError(f"cannot open the Zenoh session: {exc}") from exc
        s = self.session
        for model in self.service.models:
            for key in (f"{self.prefix}/inversion/{model}",
                        f"{self.replica_key}/inversion/{model}"):
                self._declared.append(s.declare_queryable(
                    key, self._handler(key, model)))
        self._declared.append(s.declare_queryable(f"{self.replica_key}/info", self._on_info))
        self._declared.append(s.liveliness().declare_token(self.replica_key))
        log.info("zenoh: replica %s serving %s/inversion/{%s}", cfg.replica_id, self.prefix,
                 ",".join(self.service.models))

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    # ------------------------------------------------------------------ callbacks
    def _handler(self, key: str, model: str):
        def on_query(query: zenoh.Query) -> None:
            self._on_query(key, model, query)
        return on_query

    def _on_query(self, key: str, model: str, query: zenoh.Query) -> None:
        try:
            rid = query.selector.parameters.get("id")
            if rid is not None:
                self._reply(key, query, self.service.lookup(rid, "zenoh"))
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            fut = self.service.submit(payload, "zenoh", expect_model=model)
        except Exception as exc:  # a bad query must never take the callback thread down
            log.exception("zenoh query on %s", key)
            from flexinv.service.app import error_answer

            self._reply(key, query, error_answer(FlexinvError(
                "internal", f"{type(exc).__name__}: {exc}")))
            return
        fut.add_done_callback(lambda f: self._reply_future(key, query, f))

    def _reply_future(self, key: str, query: zenoh.Query, fut: Future) -> None:
        self._reply(key, query, fut.result())

    @staticmethod
    def _reply(key: str, query: zenoh.Query, answer: Answer) -> None:
        try:
            if answer.ok:
                query.reply(key, answer.body, encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply_err(answer.body, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:  # e.g. the querier timed out and went away
            log.info("zenoh reply on %s not delivered: %s", key, exc)
        finally:
            try:
                query.drop()
            except zenoh.ZError as exc:
                log.debug("query drop: %s", exc)

    def _on_info(self, query: zenoh.Query) -> None:
        try:
            query.reply(f"{self.replica_key}/info", json_io.dumps(self.service.info()),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:
            log.info("zenoh info reply not delivered: %s", exc)
        finally:
            query.drop()
