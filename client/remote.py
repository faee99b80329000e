"""Client library of the trajectory service, over Zenoh or HTTP.

Both clients take a task (a dict or the JSON bytes) and return the JSON bytes of the
result document, or raise :class:`~flexinv.schemas.errors.FlexinvError` carrying the
service's error document. A service that cannot be reached, or does not answer in time,
raises :class:`ServiceUnavailable` (code ``timeout``, exit code 4).

A Zenoh client accepts a reply only from a live replica it has discovered (a
:class:`ReplicaDirectory`): replies from any other Zenoh session are discarded with a
warning, and the client waits for a genuine one until its timeout.

Every request has a timeout; sessions and connections are context managers::

    with ZenohClient(connect=["tcp/127.0.0.1:7447"]) as zc:
        result = zc.submit(task)                     # any replica
        result = zc.submit(task, replica="ab12cd")   # one replica
        result = zc.fetch(result_id, "flexible_parallel_robot")

    with HttpClient("http://127.0.0.1:8080") as hc:
        result = hc.submit(task)

Cancel and progress. Each client object makes a random key and sends it with every
request (Zenoh: the selector parameter ``client`` and the session's source info; HTTP: the
``X-Flexinv-Client`` header): the service lets only the submitter cancel a task, so
``cancel`` works from the client object that submitted it (another thread of it, while
``submit`` waits). ``progress`` asks for a task's progress document;
``ZenohClient.follow`` subscribes to it. The task's result id, which both take, is
:func:`result_id` of the task (the same as the service's for the same solver version).
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable
from typing import Any

from flexinv.schemas import json_io, model_source
from flexinv.schemas.errors import ERROR_CODES, FlexinvError

__all__ = ["DEFAULT_HTTP_URL", "DEFAULT_ZENOH_ENDPOINT", "HttpClient", "ReplicaDirectory",
           "ServiceUnavailable", "ZenohClient", "error_from_document", "result_id",
           "task_bytes"]

log = logging.getLogger(__name__)

DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_HTTP_URL = "http://127.0.0.1:8080"
#: default time limit of one request [s] (a solve plus its queueing)
DEFAULT_TIMEOUT = 300.0
#: longest wait for the replicas' liveliness tokens and info replies of one discovery [s]
DISCOVERY_TIMEOUT = 2.0
#: least time between two discoveries prompted by unknown repliers alone [s]: a replica
#: restarted under the same id within the lease shows no liveliness change
REDISCOVERY_INTERVAL = 1.0


class ServiceUnavailable(FlexinvError):
    """The service could not be reached or did not answer in time (code ``unavailable``,
    exit code 4)."""

    def __init__(self, message: str, details: dict | None = None):
        super().__init__("unavailable", message, "", details)


def task_bytes(task: dict[str, Any] | bytes | bytearray | str) -> bytes:
    """The JSON bytes of a task given as a dict, bytes or str."""
    if isinstance(task, bytes | bytearray):
        return bytes(task)
    if isinstance(task, str):
        return task.encode("utf-8")
    return json_io.dumps(task)


def result_id(task: dict[str, Any] | bytes | bytearray | str) -> str:
    """The result id the service gives ``task`` (loads its model: about a second).

    Raises
    ------
    FlexinvError
        ``invalid_task`` or ``unknown_model`` for a task the service would refuse too.
    """
    from flexinv.solvers.tasks import prepare

    doc = task if isinstance(task, dict) else json_io.loads(task_bytes(task))
    return prepare(doc)[1]


def _model_of(task: dict[str, Any] | bytes | bytearray | str) -> str:
    """The model segment of the key a task goes to (a model document inline: its own)."""
    doc = task if isinstance(task, dict) else json_io.loads(task_bytes(task))
    return model_source.transport_key(doc)


def error_from_document(data: bytes, fallback: str = "internal") -> FlexinvError:
    """The :class:`FlexinvError` of an error document (``internal`` if unreadable)."""
    try:
        err = json.loads(data)["error"]
        code = err["code"] if err["code"] in ERROR_CODES else fallback
        return FlexinvError(code, str(err["message"]), str(err.get("path", "")),
                            err.get("details") if isinstance(err.get("details"), dict) else None)
    except (ValueError, KeyError, TypeError):
        text = bytes(data[:200]).decode("utf-8", "replace")
        return FlexinvError(fallback, f"unreadable error answer: {text!r}")


# --------------------------------------------------------------------------- Zenoh

#: samples a :class:`SubscriberThread` keeps until its thread takes them
SUBSCRIBER_DEPTH = 256
#: longest wait for a :class:`SubscriberThread`'s thread to end at ``undeclare`` [s]
SUBSCRIBER_JOIN = 10.0


class SubscriberThread:
    """A Zenoh subscriber whose samples a thread of this process hands to ``on_sample``,
    in their order: the subscriber's channel (a FifoChannel) is read by that thread.
    :meth:`undeclare` closes the channel; the thread then ends and is joined.

    Every subscriber of the client is one of these, not a Python callback on Zenoh's own
    threads: Zenoh may still run or drop such a callback after the subscriber is
    undeclared, and one that does so while the interpreter exits aborts the process
    (``FATAL: exception not rethrown``: seen when ``flexinv submit`` was interrupted while
    the progress of its task streamed in).

    Parameters
    ----------
    declare : callable
        ``declare(handler)``: declares the subscriber on ``handler`` and returns it, e.g.
        ``lambda h: session.liveliness().declare_subscriber(key, h, history=False)``.
    on_sample : callable
        Called with each sample, from the thread (an exception is logged, not raised).
    name : str
        The thread's name.
    """

    def __init__(self, declare: Callable[[Any], Any], on_sample: Callable[[Any], None],
                 name: str):
        import zenoh

        self._sub = declare(zenoh.handlers.FifoChannel(SUBSCRIBER_DEPTH))
        self._thread = threading.Thread(target=self._run, args=(on_sample,), name=name,
                                        daemon=True)
        self._thread.start()

    def _run(self, on_sample: Callable[[Any], None]) -> None:
        for sample in self._sub:  # ends when the subscriber is undeclared
            try:
                on_sample(sample)
            except Exception:  # one bad sample must not stop the others
                log.exception("%s: a sample's handler failed", self._thread.name)

    def undeclare(self) -> None:
        self._sub.undeclare()
        if threading.current_thread() is not self._thread:
            self._thread.join(SUBSCRIBER_JOIN)


class ReplicaDirectory:
    """The live replicas of one client session, each bound to the Zenoh session serving it.

    A replica ``<id>`` is live while its liveliness token ``<prefix>/replicas/<id>`` exists
    (a liveliness subscriber follows them). Its Zenoh session is the replier of its info
    document (``<prefix>/replicas/<id>/info`` answered with ``"replica": "<id>"``): binding
    needs a session allowed both to hold the token and to answer on the info key, which the
    access rules of ``config/zenoh-acl.json5`` grant to replicas only. An id answered by two
    sessions is bound to neither. An unknown replier makes the bindings be made again
    (:meth:`lookup`) only if a replica appeared since the last binding, or that is older
    than :data:`REDISCOVERY_INTERVAL`, so that unknown repliers cannot make the client query
    over and over. ``config/README.md`` says what this check guarantees and what it
    does not (Zenoh ids are chosen by each session: the access rules and the authentication
    are what bind identities; this is defence in depth).

    Parameters
    ----------
    session : zenoh.Session
        The client's open session.
    prefix : str
        Key prefix of the service.
    """

    def __init__(self, session: Any, prefix: str):
        self.session = session
        self.prefix = prefix
        self.own = str(session.zid())
        self._lock = threading.Lock()
        self._refreshing = threading.Lock()
        self._live: set[str] = set()
        self._sessions: dict[str, str] = {}  # Zenoh id -> replica id
        self._stale = True  # a replica appeared since the last binding
        self._refreshed = -float("inf")  # time.monotonic() of the last binding
        self._gone: dict[str, float] = {}  # replica id -> time.monotonic() of its DELETE
        # Future tokens only, then the present ones by a query: with history=True, Zenoh
        # 1.10 in client mode answers a liveliness query made in the first milliseconds
        # after the declaration from the session's own token cache, still empty, so a
        # fresh client would see no replica at all (tests/service/test_router.py).
        self._subscriber = SubscriberThread(
            lambda handler: session.liveliness().declare_subscriber(
                f"{prefix}/replicas/*", handler, history=False),
            self._on_token, "flexinv-replica-tokens")
        asked_at = time.monotonic()
        self.merge(self.query_tokens(DISCOVERY_TIMEOUT), asked_at)

    def close(self) -> None:
        self._subscriber.undeclare()

    def _on_token(self, sample: Any) -> None:
        import zenoh

        rid = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if rid not in self._live or rid not in self._sessions.values():
                    self._stale = True
                self._live.add(rid)
            else:
                self._live.discard(rid)
                self._gone[rid] = time.monotonic()
                self._sessions = {z: r for z, r in self._sessions.items() if r != rid}

    def query_tokens(self, timeout: float) -> set[str]:
        """The replica ids whose tokens a liveliness query finds now."""
        live = set()
        for reply in self.session.liveliness().get(f"{self.prefix}/replicas/*",
                                                   timeout=timeout):
            if reply.ok is not None:
                live.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return live

    def gone_since(self, rid: str, asked_at: float) -> bool:
        """Whether the subscriber has seen ``rid``'s token deleted since ``asked_at``
        (``time.monotonic()``): a query begun then may have found it still."""
        return self._gone.get(rid, -float("inf")) >= asked_at

    def merge(self, found: set[str], asked_at: float) -> None:
        """Add the ids a query begun at ``asked_at`` found, except those gone since."""
        with self._lock:
            self._live |= {r for r in found if not self.gone_since(r, asked_at)}

    def stale(self) -> bool:
        """True if a replica appeared (or none was ever bound) since the last binding, or
        the last binding is older than :data:`REDISCOVERY_INTERVAL`."""
        return self._stale or time.monotonic() - self._refreshed >= REDISCOVERY_INTERVAL

    def replica_of(self, zid: str | None) -> str | None:
        """The live replica served by the Zenoh session ``zid``, or None."""
        if zid is None or zid == self.own:
            return None
        with self._lock:
            rid = self._sessions.get(zid)
            return rid if rid in self._live else None

    def lookup(self, zid: str | None, timeout: float | None = None) -> str | None:
        """The live replica served by the Zenoh session ``zid``, or None; with a ``timeout``
        [s], an unknown session makes the replicas be bound anew first if :meth:`stale`."""
        rid = self.replica_of(zid)
        if rid is not None or timeout is None or zid is None or zid == self.own:
            return rid
        with self._refreshing:  # another thread's discovery may have bound it meanwhile
            rid = self.replica_of(zid)
            if rid is None and self.stale():
                self._refresh(timeout)
                rid = self.replica_of(zid)
        return rid

    def refresh(self, timeout: float = DISCOVERY_TIMEOUT) -> None:
        """Bind the live replicas to their sessions anew (liveliness and info queries)."""
        with self._refreshing:
            self._refresh(timeout)

    def _refresh(self, timeout: float) -> None:
        import zenoh

        with self._lock:
            self._stale = False
            self._refreshed = time.monotonic()
        asked_at = time.monotonic()
        live = self.query_tokens(timeout)
        repliers: dict[str, set[str]] = {}
        for reply in self.session.get(f"{self.prefix}/replicas/*/info", timeout=timeout,
                                      consolidation=zenoh.ConsolidationMode.NONE,
                                      allowed_destination=zenoh.Locality.REMOTE):
            if reply.ok is None or reply.replier_id is None:
                continue
            rid = str(reply.ok.key_expr).rsplit("/", 2)[-2]
            try:
                claimed = json.loads(reply.ok.payload.to_bytes()).get("replica")
            except (ValueError, AttributeError):
                claimed = None
            if claimed == rid:
                repliers.setdefault(rid, set()).add(str(reply.replier_id.zid))
        self.merge(live, asked_at)
        with self._lock:
            sessions = {}
            for rid, zids in repliers.items():
                if rid not in self._live:
                    continue
                if len(zids) > 1:
                    log.warning("replica %s is answered by %d Zenoh sessions (%s): "
                                "trusting none of them", rid, len(zids),
                                ", ".join(sorted(zids)))
                    continue
                sessions[zids.pop()] = rid
            self._sessions = sessions
        log.debug("replicas bound to their Zenoh sessions: %s", sessions)


class ZenohClient:
    """A Zenoh session to the service.

    Parameters
    ----------
    connect : iterable of str
        Endpoints to connect to (default ``tcp/127.0.0.1:7447``); ignored keys of a config
        file are not overridden when empty.
    config_file : str, optional
        A Zenoh JSON5 configuration (client mode, TLS, credentials, ...).
    prefix : str
        Key prefix of the service.
    timeout : float
        Default time limit of one request [s].
    require_connection : bool
        Fail at open when no endpoint is reachable (``connect/exit_on_failure``).
    mode : str, optional
        Zenoh mode: ``peer`` (default without a file) or ``client``, behind one or more
        routers given in ``connect`` (failover: the session moves to the next router when
        it loses one).
    """

    def __init__(self, connect: Iterable[str] | None = None, config_file: str | None = None,
                 prefix: str = "flexinv", timeout: float = DEFAULT_TIMEOUT,
                 require_connection: bool = True, mode: str | None = None):
        self.connect = tuple(connect or (() if config_file else (DEFAULT_ZENOH_ENDPOINT,)))
        self.config_file = config_file
        self.prefix = prefix
        self.timeout = float(timeout)
        self.require_connection = require_connection
        self.mode = mode
        self.session = None
        self.directory: ReplicaDirectory | None = None
        #: this client's own key: only its requests can be cancelled by it
        self.key = secrets.token_hex(16)
        self._sn = 0

    def open(self) -> ZenohClient:
        import zenoh

        from flexinv.zenoh_config import RECONNECT, zenoh_config

        # the session reconnects by itself to a restarted service or router, at the pace of
        # RECONNECT (without a file: a file's own retry settings are kept)
        conf = zenoh_config(self.config_file, connect=self.connect, lease=2.0,
                            mode=self.mode, exit_on_failure=self.require_connection,
                            retry=RECONNECT if self.config_file is None else None)
        if self.connect and self.require_connection:
            conf.insert_json5("connect/timeout_ms", "3000")
        try:
            self.session = zenoh.open(conf)
            self.directory = ReplicaDirectory(self.session, self.prefix)
        except zenoh.ZError as exc:
            self.close()
            raise ServiceUnavailable(f"cannot reach the service over Zenoh at "
                                     f"{', '.join(self.connect) or self.config_file}: {exc}") \
                from exc
        return self

    def close(self) -> None:
        if self.directory is not None:
            import zenoh

            try:
                self.directory.close()
            except zenoh.ZError as exc:  # the session is closed below anyway
                log.debug("liveliness subscriber: %s", exc)
            self.directory = None
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> ZenohClient:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ requests
    def _key(self, model: str, replica: str | None) -> str:
        if replica is None:
            return f"{self.prefix}/inversion/{model}"
        return f"{self.prefix}/replicas/{replica}/inversion/{model}"

    def request(self, selector: str, payload: bytes | None, timeout: float | None = None,
                cancel: Any = None, replica: str | None = None) -> bytes:
        """One query expecting one reply from a live replica (``replica``, if given): its
        payload, or the error it carries.

        Replies from any other Zenoh session are discarded with a warning (see
        :class:`ReplicaDirectory`); the query goes on until a genuine reply or the timeout.

        Raises
        ------
        FlexinvError
            The service's error document.
        ServiceUnavailable
            No genuine reply (no replica serves the key, or it went away), or the timeout.
        """
        import zenoh

        if self.session is None or self.directory is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")
        timeout = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        key = selector.split("?")[0]
        # every reply is seen (no consolidation: a forged one must not hide the genuine
        # one), and none from this session's own queryables
        kwargs: dict[str, Any] = {"timeout": timeout,
                                  "consolidation": zenoh.ConsolidationMode.NONE,
                                  "allowed_destination": zenoh.Locality.REMOTE}
        kwargs["source_info"] = self._source_info()
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = zenoh.Encoding.APPLICATION_JSON
            # the service drops the task if it is still queued when this query gives up
            selector += f"{';' if '?' in selector else '?'}timeout={timeout:g};client={self.key}"
        if cancel is not None:
            kwargs["cancellation_token"] = cancel
        pending = []  # replies of sessions not (yet) known as live replicas
        local_error = None
        for reply in self.session.get(selector, **kwargs):
            if reply.replier_id is None:
                if reply.err is not None:  # Zenoh's own answer: the query timed out
                    local_error = reply.err.payload.to_bytes()
                continue
            if self._genuine(reply, replica, deadline):
                return self._answer(reply)
            log.warning("discarded a reply on %s from Zenoh session %s: not %s", key,
                        reply.replier_id.zid, f"replica {replica}" if replica
                        else "a live replica (see config/README.md, access control)")
            pending.append(reply)
        for reply in pending:  # a replica may have answered before its token was seen
            if self._genuine(reply, replica, deadline):
                log.info("reply on %s from Zenoh session %s accepted after all: a live "
                         "replica now", key, reply.replier_id.zid)
                return self._answer(reply)
        if local_error is not None or pending:
            why = local_error[:80].decode("utf-8", "replace") if local_error else "no more"
            raise ServiceUnavailable(
                f"no answer from {'replica ' + replica if replica else 'a live replica'} "
                f"on {key} within {timeout:g} s ({why}"
                f"{f'; {len(pending)} replies of other sessions discarded' if pending else ''})",
                {"timeout": timeout, "discarded": len(pending)})
        raise ServiceUnavailable(f"no replica answered on {key}", {"key": key})

    def _source_info(self) -> Any:
        """The source info of this session's next query (the querier's identity)."""
        import zenoh

        self._sn += 1
        return zenoh.SourceInfo(self.session.id, self._sn)

    def cancel(self, rid: str, timeout: float = 10.0) -> dict[str, Any]:
        """Cancel this client's request of the task ``rid`` (every replica is asked): the
        status document of the replica that had it (``"cancelled"``, ``"state"``).

        Raises
        ------
        FlexinvError
            ``forbidden`` if another client submitted it, ``not_found`` if no replica
            has it queued or running.
        ServiceUnavailable
            No replica answered.
        """
        import zenoh

        if self.session is None or self.directory is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")
        deadline = time.monotonic() + timeout
        errors: list[FlexinvError] = []
        for reply in self.session.get(f"{self.prefix}/cancel/{rid}?client={self.key}",
                                      timeout=timeout, source_info=self._source_info(),
                                      consolidation=zenoh.ConsolidationMode.NONE,
                                      allowed_destination=zenoh.Locality.REMOTE):
            if reply.replier_id is None or not self._genuine(reply, None, deadline):
                continue
            try:
                return json.loads(self._answer(reply))
            except FlexinvError as exc:
                errors.append(exc)
        for code in ("forbidden", "not_found"):
            for exc in errors:
                if exc.code == code:
                    raise exc
        if errors:
            raise errors[0]
        raise ServiceUnavailable(f"no replica answered the cancel of {rid[:12]}")

    def progress(self, rid: str, timeout: float = 5.0) -> dict[str, Any] | None:
        """The progress document of task ``rid`` (None if no replica knows it)."""
        if self.session is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")
        for reply in self.session.get(f"{self.prefix}/progress/{rid}", timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return None

    def follow(self, rid: str, on_progress: Callable[[dict[str, Any]], None]
               ) -> SubscriberThread:
        """Call ``on_progress(document)`` for each progress document the replicas publish
        for task ``rid`` (from the returned subscriber's thread; undeclare it to stop)."""
        if self.session is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")

        def on_sample(sample: Any) -> None:
            try:
                doc = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            if isinstance(doc, dict):
                on_progress(doc)

        session = self.session
        return SubscriberThread(lambda handler: session.declare_subscriber(
            f"{self.prefix}/progress/{rid}", handler), on_sample, "flexinv-progress")

    def _genuine(self, reply: Any, replica: str | None, deadline: float) -> bool:
        """True if ``reply`` comes from the session of a live replica (of ``replica``)."""
        wait = max(0.1, min(DISCOVERY_TIMEOUT, deadline - time.monotonic()))
        found = self.directory.lookup(str(reply.replier_id.zid), wait)
        return found is not None and (replica is None or found == replica)

    @staticmethod
    def _answer(reply: Any) -> bytes:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        data = reply.err.payload.to_bytes()
        if data[:1] == b"{":
            raise error_from_document(data)
        raise ServiceUnavailable(f"unreadable error answer from replica session "
                                 f"{reply.replier_id.zid}: "
                                 f"{data[:80].decode('utf-8', 'replace')!r}")

    def submit(self, task: dict[str, Any] | bytes | str, model: str | None = None,
               replica: str | None = None, timeout: float | None = None,
               cancel: Any = None) -> bytes:
        """Solve ``task`` on any replica (or one): the result document's JSON bytes."""
        model = model or _model_of(task)
        try:
            return self.request(self._key(model, replica), task_bytes(task), timeout, cancel,
                                replica)
        except ServiceUnavailable as exc:
            if replica is None and "key" in exc.details and self.replicas(timeout=2.0):
                raise FlexinvError("unknown_model", f"no replica serves model {model!r}",
                                   "/model/name") from exc
            raise

    def fetch(self, rid: str, model: str, replica: str | None = None,
              timeout: float | None = None) -> bytes:
        """A stored result by id (``not_found`` if no replica has it)."""
        return self.request(f"{self._key(model, replica)}?id={rid}", None, timeout,
                            replica=replica)

    def put_learning(self, record: dict[str, Any], timeout: float | None = None
                     ) -> dict[str, Any]:
        """Store a learning's record of one run on a replica (``record["learning"]`` is
        the learning's id; :meth:`flexinv.service.app.Service.put_learning`): the reply
        ``{"stored": true, ...}``."""
        return json.loads(self.request(f"{self.prefix}/learnings/{record['learning']}",
                                       json_io.dumps(record), timeout))

    def learnings(self, key: str, timeout: float = 5.0) -> list[dict[str, Any]]:
        """The learning records every replica holds whose learning id or result id is
        ``key``, by iteration (one per learning and result); [] for none."""
        import zenoh

        if self.session is None or self.directory is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")
        deadline = time.monotonic() + timeout
        found: dict[tuple[str, str], dict[str, Any]] = {}
        for reply in self.session.get(f"{self.prefix}/learnings/{key}", timeout=timeout,
                                      consolidation=zenoh.ConsolidationMode.NONE,
                                      allowed_destination=zenoh.Locality.REMOTE):
            if reply.replier_id is None or not self._genuine(reply, None, deadline):
                continue
            try:
                records = json.loads(self._answer(reply)).get("records", [])
            except FlexinvError as exc:
                log.info("learning records of %s: %s", key[:12], exc.message)
                continue
            for rec in records:
                found[(rec["learning"], rec["result"])] = rec
        return sorted(found.values(), key=lambda r: (r["iteration"], r["learning"]))

    def replicas(self, timeout: float = 2.0) -> list[str]:
        """Ids of the live replicas (liveliness tokens)."""
        if self.session is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")
        import zenoh

        try:
            return sorted(self.directory.query_tokens(timeout))
        except zenoh.ZError as exc:
            raise ServiceUnavailable(f"liveliness query failed: {exc}") from exc

    def replica_info(self, replica: str, timeout: float = 5.0) -> dict[str, Any]:
        """The info document of one replica (``workers``, ``models``, ``version``)."""
        return json.loads(self.request(f"{self.prefix}/replicas/{replica}/info", None,
                                       timeout, replica=replica))

    def watch_replicas(self, on_change: Callable[[str, bool], None]):
        """Call ``on_change(replica_id, alive)`` for each present and future replica.

        Returns the liveliness subscriber, a :class:`SubscriberThread` whose thread calls
        ``on_change`` (undeclare it to stop). A replica may be reported alive twice (by
        the query for the present ones and by the subscriber); ``on_change`` must take
        that.
        """
        import zenoh

        if self.session is None or self.directory is None:
            raise RuntimeError("ZenohClient is not open (use it in a with block)")

        def on_sample(sample: zenoh.Sample) -> None:
            rid = str(sample.key_expr).rsplit("/", 1)[-1]
            on_change(rid, sample.kind == zenoh.SampleKind.PUT)

        # future tokens, then the present ones by a query (not history=True: see
        # ReplicaDirectory)
        session = self.session
        sub = SubscriberThread(lambda handler: session.liveliness().declare_subscriber(
            f"{self.prefix}/replicas/*", handler, history=False), on_sample,
            "flexinv-replica-watch")
        asked_at = time.monotonic()
        # the directory follows the same tokens in this session: it has seen the DELETEs
        for rid in sorted(self.directory.query_tokens(DISCOVERY_TIMEOUT)):
            if not self.directory.gone_since(rid, asked_at):
                on_change(rid, True)
        return sub

    @staticmethod
    def cancellation_token():
        import zenoh

        return zenoh.CancellationToken()


# --------------------------------------------------------------------------- HTTP

class HttpClient:
    """The HTTP API of one service (``urllib``, a timeout on every request).

    Parameters
    ----------
    url : str
        Base URL, e.g. ``http://127.0.0.1:8080``.
    timeout : float
        Time limit of one request [s].
    token : str, optional
        Bearer token, when the service requires one.
    """

    def __init__(self, url: str = DEFAULT_HTTP_URL, timeout: float = DEFAULT_TIMEOUT,
                 token: str | None = None):
        self.url = url.rstrip("/")
        self.timeout = float(timeout)
        self.token = token
        #: this client's own key: only its requests can be cancelled by it
        self.key = secrets.token_hex(16)

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc) -> None:
        return None

    def _call(self, method: str, path: str, body: bytes | None = None,
              timeout: float | None = None) -> tuple[int, bytes, dict[str, str]]:
        headers = {"Accept": "application/json", "X-Flexinv-Client": self.key}
        if body is not None:
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.url + path, data=body, method=method,
                                     headers=headers)
        timeout = self.timeout if timeout is None else float(timeout)
        try:
            with urllib.request.urlopen(req, timeout=timeout) as resp:
                return resp.status, resp.read(), dict(resp.headers)
        except urllib.error.HTTPError as exc:
            with exc:
                data = exc.read()
            raise error_from_document(data) from None
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ServiceUnavailable(f"cannot reach the service at {self.url}: {reason}",
                                     {"url": self.url}) from exc

    def submit(self, task: dict[str, Any] | bytes | str, timeout: float | None = None) -> bytes:
        """Solve ``task``: the result document's JSON bytes."""
        return self._call("POST", "/v1/inversions", task_bytes(task), timeout)[1]

    def fetch(self, rid: str, timeout: float | None = None) -> bytes:
        return self._call("GET", f"/v1/inversions/{rid}", None, timeout)[1]

    def cancel(self, rid: str, timeout: float = 10.0) -> dict[str, Any]:
        """Cancel this client's request of task ``rid``: the status document (raises
        ``forbidden`` or ``not_found`` as :meth:`ZenohClient.cancel`)."""
        return json.loads(self._call("DELETE", f"/v1/inversions/{rid}", None, timeout)[1])

    def progress(self, rid: str, timeout: float = 10.0) -> dict[str, Any]:
        """The progress document of task ``rid`` (``not_found`` if the service has it
        neither in flight nor stored)."""
        return json.loads(self._call("GET", f"/v1/inversions/{rid}/progress", None,
                                     timeout)[1])

    def put_learning(self, record: dict[str, Any], timeout: float | None = None
                     ) -> dict[str, Any]:
        """Store a learning's record of one run (as :meth:`ZenohClient.put_learning`)."""
        return json.loads(self._call("POST", f"/v1/learnings/{record['learning']}",
                                     json_io.dumps(record), timeout)[1])

    def learnings(self, key: str, timeout: float | None = None) -> list[dict[str, Any]]:
        """The stored learning records whose learning id or result id is ``key``, by
        iteration; [] for none."""
        try:
            return json.loads(self._call("GET", f"/v1/learnings/{key}", None,
                                         timeout)[1])["records"]
        except FlexinvError as exc:
            if exc.code == "not_found":
                return []
            raise

    def models(self) -> dict[str, Any]:
        return json.loads(self._call("GET", "/v1/models")[1])

    def health(self, timeout: float | None = None) -> dict[str, Any]:
        return json.loads(self._call("GET", "/healthz", None, timeout)[1])

    def metrics(self) -> str:
        return self._call("GET", "/metrics")[1].decode("utf-8")
