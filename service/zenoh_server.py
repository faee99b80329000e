"""The Zenoh transport: queryables, the liveliness token, replies.

Keys (``<p>`` is the configured prefix, ``<id>`` the replica id):

* ``<p>/inversion/<model>``: every replica, one queryable per model (built-in, installed,
  or a document of ``--models DIR``), and ``<p>/inversion/_document`` for tasks that carry
  their model document inline. Payload: a task; reply: the result document, or an error
  reply carrying the error document.
  The selector parameter ``?id=<result id>`` returns a stored result instead.
* ``<p>/replicas/<id>/inversion/<model>``: the same, addressed to this replica only (the
  batch client spreads tasks this way, since Zenoh itself never load-balances).
* ``<p>/replicas/<id>``: liveliness token, present while the replica runs.
* ``<p>/replicas/<id>/info``: a JSON document with ``workers`` (slots), ``models``,
  ``keys`` (the model segments of its queryables), ...
* ``<p>/cancel/<result id>``: every replica (queryable): cancel the querier's request of
  that task; reply: a status document, or an error reply (``not_found`` from a replica
  that does not have it in flight, ``forbidden``). A client asks every replica and takes
  the best reply.
* ``<p>/progress/<result id>``: the replica solving a task publishes its progress document
  there on each change (queued, running with iterations and infeasibility, done or
  failed); a query there answers the latest (every replica that knows the task).

Who a query comes from (its owner, for a cancel): the querier's Zenoh session id (the
source info the querier sends; :class:`~flexinv.client.remote.ZenohClient` does) and the
selector parameter ``client=<key>`` if given (a random key the client makes per session,
at most 128 characters), so that another session cannot cancel a task by naming its id.
* ``<p>/results/<result id>``: every replica; replies with the stored result when this
  replica has it, else not at all (the one result space,
  :mod:`~flexinv.service.result_space`). A task query with the selector parameter ``hop``
  (forwarded by another replica) is answered here, never forwarded again.
* ``<p>/learnings/<learning id>``: every replica (queryable). With a payload (a learning
  record, :meth:`~flexinv.service.app.Service.put_learning`): stored, the reply says so.
  Without: the stored records whose learning id or result id is the key segment,
  ``{"records": [...]}``; a replica that has none does not answer (another may).
* ``<p>/claims/<result id>/<id>``: liveliness token, present while this replica solves a
  task that it resolved with the other replicas first.

A Zenoh callback only hands the query over to a bounded pool of handler threads
(``zenoh_handler_threads``; past ``zenoh_pending`` waiting queries ``busy``), which
validate, look up and hand over to the workers (:meth:`Service.submit`), so that parsing
one large task never holds up another client's stored answer. The query object is kept
until it is replied to; the reply to a solved task is sent from the pool's slot thread
when the worker answers. A query may say how long its querier waits (selector parameter
``timeout=<s>``, else ``zenoh_query_timeout``): past it, its task, if still queued and
asked by nobody else, is dropped unsolved.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING

import zenoh

from flexinv.schemas.errors import FlexinvError
from flexinv.zenoh_config import RECONNECT, zenoh_config

if TYPE_CHECKING:
    from flexinv.service.app import Answer, Service
    from flexinv.service.config import ServiceConfig

__all__ = ["ZenohFrontend", "session_config"]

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
        self._executor = ThreadPoolExecutor(cfg.zenoh_handler_threads,
                                            thread_name_prefix="flexinv-zenoh")
        self._pending = 0
        self._pending_lock = threading.Lock()

    def open(self) -> None:
        """Open the session, declaring nothing yet (the service does it while its workers
        start); :meth:`start` opens it if this has not."""
        if self.session is not None:
            return
        try:
            self.session = zenoh.open(session_config(self.service.config))
        except zenoh.ZError as exc:
            raise RuntimeError(f"cannot open the Zenoh session: {exc}") from exc

    def start(self) -> None:
        """Declare the queryables and the liveliness token (on the session :meth:`open`
        opened, or a new one)."""
        cfg = self.service.config
        self.open()
        s = self.session
        for model in self.service.zenoh_models:
            for key in (f"{self.prefix}/inversion/{model}",
                        f"{self.replica_key}/inversion/{model}"):
                self._declared.append(s.declare_queryable(
                    key, self._handler(key, model)))
        self._declared.append(s.declare_queryable(f"{self.replica_key}/info", self._on_info))
        self._declared.append(s.declare_queryable(f"{self.prefix}/cancel/*",
                                                  self._off_thread(self._on_cancel)))
        self._declared.append(s.declare_queryable(f"{self.prefix}/progress/*",
                                                  self._off_thread(self._on_progress_query)))
        self._declared.append(s.declare_queryable(f"{self.prefix}/results/*",
                                                  self._off_thread(self._answer_result)))
        self._declared.append(s.declare_queryable(f"{self.prefix}/learnings/*",
                                                  self._off_thread(self._on_learning)))
        self.service.progress_listeners.append(self._publish_progress)
        self._declared.append(s.liveliness().declare_token(self.replica_key))
        log.info("zenoh: replica %s serving %s/inversion/{%s}", cfg.replica_id, self.prefix,
                 ",".join(self.service.zenoh_models))

    def close(self) -> None:
        if self._publish_progress in self.service.progress_listeners:
            self.service.progress_listeners.remove(self._publish_progress)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)
        self._declared.clear()
        self._executor.shutdown(wait=True, cancel_futures=True)
        if self.session is not None:
            self.session.close()
            self.session = None

    # ------------------------------------------------------------------ callbacks
    def _handler(self, key: str, model: str):
        def on_query(query: zenoh.Query) -> None:
            self._hand_over(key, model, query)
        return on_query

    def _hand_over(self, key: str, model: str, query: zenoh.Query) -> None:
        """In the Zenoh callback: queue the query for a handler thread, or refuse it."""
        arrived = time.monotonic()
        with self._pending_lock:
            full = self._pending >= self.service.config.zenoh_pending
            if not full:
                self._pending += 1
        if full:
            from flexinv.service.app import error_answer

            self.service.metrics.request("zenoh", "task")
            self.service.metrics.error("zenoh", "busy")
            self._reply(key, query, error_answer(FlexinvError(
                "busy", f"{self.service.config.zenoh_pending} Zenoh queries are waiting "
                        "to be handled; retry later", "",
                {"zenoh_pending": self.service.config.zenoh_pending})))
            return
        try:
            self._executor.submit(self._handle, key, model, query, arrived)
        except RuntimeError:  # shutting down
            with self._pending_lock:
                self._pending -= 1
            query.drop()

    def _handle(self, key: str, model: str, query: zenoh.Query, arrived: float) -> None:
        with self._pending_lock:
            self._pending -= 1
        self._on_query(key, model, query, arrived)

    def _on_query(self, key: str, model: str, query: zenoh.Query,
                  arrived: float | None = None) -> None:
        arrived = time.monotonic() if arrived is None else arrived
        try:
            params = query.selector.parameters
            rid = params.get("id")
            if rid is not None:
                self._reply(key, query, self.service.lookup(rid, "zenoh"))
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
            waits = _query_timeout(params.get("timeout"),
                                   self.service.config.zenoh_query_timeout)
            fut = self.service.submit(payload, "zenoh", expect_model=model,
                                      client=_querier(query),
                                      gone=lambda: time.monotonic() > arrived + waits,
                                      owner=_owner(query),
                                      peers=params.get("hop") is None)
            del payload
        except Exception as exc:  # a bad query must never take the handler thread down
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

    def _off_thread(self, handle):
        """A Zenoh callback that hands the query to a handler thread (a progress or result
        query may read the store), or drops it while shutting down."""
        def on_query(query: zenoh.Query) -> None:
            try:
                self._executor.submit(handle, query)
            except RuntimeError:  # shutting down
                query.drop()
        return on_query

    def _on_cancel(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        rid = key.rsplit("/", 1)[-1]
        try:
            answer = self.service.cancel(rid, _owner(query), "zenoh")
        except Exception as exc:  # a bad query must never take Zenoh's thread down
            log.exception("zenoh cancel on %s", key)
            from flexinv.service.app import error_answer

            answer = error_answer(FlexinvError("internal", f"{type(exc).__name__}: {exc}"))
        self._reply(key, query, answer)

    def _on_progress_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        answer = self.service.progress(key.rsplit("/", 1)[-1], "zenoh")
        if answer.ok:
            self._reply(key, query, answer)
        else:  # not known here: another replica may know it
            query.drop()

    def _on_learning(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        lid = key.rsplit("/", 1)[-1]
        payload = query.payload
        if payload is not None:
            self._reply(key, query, self.service.put_learning(lid, payload.to_bytes(),
                                                              "zenoh"))
            return
        answer = self.service.learnings(lid, "zenoh")
        if answer.ok:
            self._reply(key, query, answer)
        else:  # none here: another replica may have them
            query.drop()

    def _publish_progress(self, rid: str, doc: dict) -> None:
        """A service progress listener: the document on ``<p>/progress/<rid>``."""
        from flexinv.schemas import json_io

        session = self.session
        if session is None:
            return
        try:
            session.put(f"{self.prefix}/progress/{rid}", json_io.dumps(doc),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:
            log.debug("progress of %s not published: %s", rid[:12], exc)

    def _answer_result(self, query: zenoh.Query) -> None:
        """Another replica's lookup ``<p>/results/<id>`` (off the Zenoh callback): answered
        only when this replica has the result (else just finalised)."""
        key = str(query.key_expr)
        try:
            data = self.service.peer_result(key.rsplit("/", 1)[-1])
            if data is not None:
                query.reply(key, data, encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:
            log.info("zenoh result reply on %s not delivered: %s", key, exc)
        finally:
            query.drop()

    def _on_info(self, query: zenoh.Query) -> None:
        from flexinv.schemas import json_io  # (numpy: not for session_config's check)

        try:
            query.reply(f"{self.replica_key}/info", json_io.dumps(self.service.info()),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except zenoh.ZError as exc:
            log.info("zenoh info reply not delivered: %s", exc)
        finally:
            query.drop()


def session_config(cfg: ServiceConfig) -> zenoh.Config:
    """The Zenoh configuration of a replica's session: the file (or the loopback peer
    defaults), its mode, listeners and connections. A client-mode replica listens on
    nothing and keeps trying its routers (:data:`RECONNECT`), so that it outlives the loss
    and the restart of every router it knows."""
    client = cfg.zenoh_mode == "client"
    if client:
        listen: tuple[str, ...] | None = ()
    else:
        listen = cfg.zenoh_listen if (cfg.zenoh_config is None or cfg.zenoh_listen) else None
    return zenoh_config(cfg.zenoh_config, listen=listen, connect=cfg.zenoh_connect,
                        mode=cfg.zenoh_mode, lease=cfg.zenoh_lease,
                        retry=RECONNECT if client else None)


def _query_timeout(value: str | None, default: float) -> float:
    """How long a querier waits [s]: its ``timeout`` parameter if a positive number."""
    try:
        t = float(value) if value is not None else default
    except ValueError:
        return default
    return t if math.isfinite(t) and t > 0 else default


#: the selector parameter that carries a client's own key (part of its identity)
CLIENT_PARAMETER = "client"


def _owner(query: zenoh.Query) -> str:
    """The owner of a query (module docstring): its querier and its client key, if any."""
    owner = _querier(query)
    try:
        key = query.selector.parameters.get(CLIENT_PARAMETER)
    except (AttributeError, zenoh.ZError):
        key = None
    if key and len(key) <= 128 and key.isprintable():
        owner += f"#{key}"
    return owner


def _querier(query: zenoh.Query) -> str:
    """The client a query comes from: its source's Zenoh id when the querier sent one."""
    try:
        info = query.source_info
        source = info.source_id if info is not None else None
        if source is not None:
            return f"zenoh:{source.zid}"
    except (AttributeError, zenoh.ZError):
        pass
    return "zenoh"
