"""The service: one core (validate, look up, hand over, store) behind two transports.

``Service`` owns the worker pool, the result store, the metrics and the transports
(:mod:`flexinv.service.zenoh_server`, :mod:`flexinv.service.http_server`). Both transports
call :meth:`Service.submit`, :meth:`Service.lookup`, :meth:`Service.cancel` and
:meth:`Service.progress`, which answer with an :class:`Answer` (an HTTP status and the
JSON bytes of a result, error or status document), so a task means the same on either.

Every request of a task in flight is a :class:`Requester` with its own answer: identical
tasks are solved once (coalesced), and a requester that cancels gets ``cancelled`` at once;
the task itself is cancelled (taken out of the queue, or its worker stopped) only when no
other requester still waits for it. Only a requester may cancel its task: its *owner*
string (the transport's client identity and the key the client sent, see the transports)
must be the one of a waiting requester, else ``forbidden``.

Usage::

    with Service(ServiceConfig(http="127.0.0.1:0", zenoh_listen=("tcp/127.0.0.1:7448",))) as svc:
        ...  # svc.http_url, svc.zenoh_endpoints
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import zlib
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass
from typing import Any

from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.schemas.model_source import INLINE_KEY
from flexinv.service.admission import AdmissionLimits, AdmissionProcess, admit, warm_up
from flexinv.service.config import ServiceConfig
from flexinv.service.fair_queue import Job
from flexinv.service.metrics import Metrics
from flexinv.service.store import (
    MemoryCache,
    ResultStore,
    StoreWriter,
    compress,
    decompress,
)
from flexinv.service.worker_process import TRIM_BYTES, release_memory
from flexinv.service.workers import Outcome, WorkerPool, pool_for
from flexinv.solvers import SOLVER_VERSION
from flexinv.solvers.model import (
    builtin_model_names,
    installed_model_names,
    load_model,
    model_documents,
)
from flexinv.solvers.result import RESULT_ID

__all__ = ["Answer", "Service", "error_answer"]

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class Answer:
    """A reply of either transport: HTTP status, JSON body, and what it was."""

    status: int
    body: bytes
    rid: str | None = None
    code: str | None = None
    cached: bool = False

    @property
    def ok(self) -> bool:
        return self.code is None


def error_answer(exc: FlexinvError, rid: str | None = None) -> Answer:
    """The answer carrying the error document of ``exc`` (always serialisable: a detail
    that is not finite becomes null, a string that is not UTF-8 is backslash-escaped)."""
    return Answer(exc.http_status, json_io.dumps_error(exc.to_document()), rid, exc.code)


def _stays() -> bool:
    return False


@dataclass(eq=False)
class Requester:
    """One request of a task in flight: who asked (``owner``), its answer (a future of an
    :class:`Answer`), whether it has gone (``gone``) or cancelled."""

    owner: str
    future: Future
    gone: Callable[[], bool] = _stays
    cancelled: bool = False

    def left(self) -> bool:
        """True once this requester waits no more (answered, cancelled or gone)."""
        return self.cancelled or self.future.done() or self.gone()


def _settle(fut: Future, answer: Answer) -> None:
    """Answer ``fut`` unless it is answered already (a cancel and a result may race)."""
    try:
        fut.set_result(answer)
    except InvalidStateError:
        pass


#: documents below this size are validated outside the validation byte budget [bytes]
_SMALL_BYTES = 1 << 20


class ByteBudget:
    """A counting semaphore of bytes: :meth:`hold` waits until ``size`` bytes are free.

    A request larger than the whole budget waits until nothing else is held. Sizes below
    ``small`` bytes pass without waiting.
    """

    def __init__(self, limit: int, small: int = _SMALL_BYTES):
        self.limit, self.small = int(limit), int(small)
        self.held = 0
        self._cond = threading.Condition()

    @contextlib.contextmanager
    def hold(self, size: int):
        if size < self.small:
            yield
            return
        with self._cond:
            while self.held and self.held + size > self.limit:
                self._cond.wait()
            self.held += size
        try:
            yield
        finally:
            with self._cond:
                self.held -= size
                self._cond.notify_all()


def progress_document(job: Job) -> dict[str, Any]:
    """What a client following task ``job`` sees (:meth:`Service.progress`)."""
    now = time.monotonic()
    doc: dict[str, Any] = {"id": job.rid, "state": "queued" if job.started is None
                           else "running", "queued": round((job.started or now)
                                                           - job.enqueued, 3)}
    if job.started is not None:
        doc["elapsed"] = round(now - job.started, 3)
        doc.update(job.progress or {})
    return doc


def _done(answer: Answer) -> Future:
    fut: Future = Future()
    fut.set_result(answer)
    return fut


class Service:
    """The trajectory service (context manager: ``start`` on enter, ``close`` on exit)."""

    def __init__(self, config: ServiceConfig | None = None, pool: WorkerPool | None = None):
        """``pool``: the workers, already started perhaps (``pool_for(config, {})``: no
        served documents); default: the pool of ``config``, started by :meth:`start`."""
        self.config = config or ServiceConfig()
        self.metrics = Metrics()
        cfg = self.config
        builtins = builtin_model_names() + installed_model_names()
        #: the model documents served by name (``--models DIR``)
        self.documents = model_documents(cfg.models_dir) if cfg.models_dir else {}
        self.models = tuple(builtins) + tuple(sorted(self.documents))
        # every served document is built once here, at start: a bad one stops the start
        self._models_doc = json_io.dumps({"models": [self._describe(n) for n in self.models]})
        self.store: ResultStore | None = None
        self.cache = MemoryCache(self.config.memory_cache_bytes)
        self.pool = pool if pool is not None else pool_for(cfg, self.documents)
        self._validating = ByteBudget(cfg.validate_max_bytes)
        self._limits = AdmissionLimits(cfg.max_body_bytes, cfg.max_horizon, cfg.max_samples,
                                       cfg.task_timeout, self.documents)
        self._admission = (AdmissionProcess(self._limits)
                           if cfg.validate_process_bytes else None)
        self._writer: StoreWriter | None = None
        self._inflight: dict[str, tuple[Job, list[Requester]]] = {}
        #: called with (result id, progress document) on each change of a task in flight
        self.progress_listeners: list[Callable[[str, dict[str, Any]], None]] = []
        self.pool.on_progress = self._on_progress
        self._lock = threading.Lock()
        self.zenoh = None
        self.http = None
        self.space = None
        self._started = False

    def _describe(self, name: str) -> dict[str, Any]:
        if name not in self.documents:
            return load_model(name).describe()
        try:
            return load_model(self.documents[name]).describe()
        except FlexinvError as exc:
            raise FlexinvError(exc.code, f"--models {self.config.models_dir}: document "
                               f"{name!r}: {exc}", exc.path, exc.details) from exc

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait: bool = True) -> Service:
        """Start the workers, open the store, load the solvers for the admission (waiting
        for the workers when ``wait``), then start the transports. Raises ``RuntimeError``
        if the workers do not start in time."""
        cfg = self.config
        # the workers first: they import the solvers while this process does the same
        self.pool.start()
        self._started = True
        path = cfg.store_path()
        try:
            if path is not None:
                self.store = ResultStore(path, cfg.store_max_bytes, cfg.store_busy_timeout)
                self._writer = StoreWriter(self.store, cfg.compress_level)
            self._register_gauges()
            if cfg.warmup:  # the admission's solvers and models, before the first task
                warm_up(self._limits)
            if cfg.http is not None:
                from flexinv.service.http_server import HttpFrontend
            if cfg.zenoh:  # the session opens while the workers start; no key is declared
                from flexinv.service.zenoh_server import ZenohFrontend

                self.zenoh = ZenohFrontend(self)
                self.zenoh.open()
            if wait and not self.pool.wait_ready(cfg.worker_start_timeout):
                raise RuntimeError(f"workers did not start within {cfg.worker_start_timeout} s")
            if self._admission is not None:
                threading.Thread(target=self._start_admission, name="flexinv-admission-start",
                                 daemon=True).start()
            # Zenoh first: once /healthz answers, the queryables and the liveliness token
            # are declared too, so a client that connects then finds the replica
            if self.zenoh is not None:
                self.zenoh.start()
                if cfg.peer_lookup_timeout > 0:
                    from flexinv.service.result_space import ResultSpace

                    self.space = ResultSpace(self.zenoh.session, cfg.prefix, cfg.replica_id,
                                             cfg.peer_lookup_timeout)
            if cfg.http is not None:
                self.http = HttpFrontend(self, cfg.http)
                self.http.start()
        except BaseException:
            self.close()
            raise
        log.info("flexinv service %s ready: %d workers, zenoh %s, http %s, store %s",
                 cfg.replica_id, cfg.workers, cfg.zenoh_summary(),
                 self.http_url or "off", path or "off")
        return self

    def _start_admission(self) -> None:
        """Start the admission process once the workers are warm (:attr:`WorkerPool.warm`):
        its own warm-up would compete with theirs, and with the first tasks, for the
        cores. A large task that comes earlier starts it itself."""
        self.pool.warm.wait()
        self._admission.start(self.config.warmup)

    def close(self) -> None:
        if self.space is not None:
            self.space.close()
            self.space = None
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
        if self.http is not None:
            self.http.close()
            self.http = None
        if self._started:
            if self._admission is not None:  # first: the pool's close wakes its starter
                self._admission.close()
            self.pool.close()
            self._started = False
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self.store is not None:
            self.store.close()
            self.store = None

    def __enter__(self) -> Service:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def flush(self, timeout: float = 30.0) -> None:
        """Wait until every answered result has been written to the store."""
        if self._writer is not None:
            self._writer.flush(timeout)

    @property
    def http_url(self) -> str | None:
        return self.http.url if self.http is not None else None

    def _register_gauges(self) -> None:
        g = self.metrics.gauges
        g["queue_depth"] = lambda: self.pool.depth
        g["tasks_running"] = lambda: self.pool.running
        g["workers_alive"] = self.pool.alive
        g["worker_restarts_total"] = lambda: self.pool.restarts
        g["queued_bytes"] = lambda: self.pool.queued_bytes
        g["tasks_abandoned_total"] = lambda: self.pool.abandoned
        g["tasks_cancelled_total"] = lambda: self.pool.cancelled
        g["document_builds_total"] = lambda: self.pool.document_builds
        g["models_warmed_total"] = lambda: self.pool.models_warmed
        if self.store is not None:
            store = self.store
            g["store_results"] = lambda: store.stats()["results"]
            g["store_bytes"] = lambda: store.stats()["bytes"]
            g["store_errors_total"] = lambda: store.errors

    # ------------------------------------------------------------------ core
    def submit(self, body: bytes, transport: str = "local",
               expect_model: str | None = None, client: str | None = None,
               gone: Callable[[], bool] | None = None, owner: str | None = None,
               peers: bool = True) -> Future:
        """Answer a task document (raw bytes): a future of an :class:`Answer`.

        Runs in the transport's thread: parse, validate, look up the store; a miss is handed
        to the worker pool and the future completes from a slot thread.

        Parameters
        ----------
        body : bytes
            The task document as received.
        transport : str
            ``"http"``, ``"zenoh"`` or ``"local"`` (metrics labels).
        expect_model : str, optional
            The model the transport's key names; a task for another is ``invalid_task``.
        client : str, optional
            Who asks (the HTTP peer address, the Zenoh querier): the queue is shared
            round-robin between clients. Default: the transport's name.
        gone : callable, optional
            True once the requester has gone; a queued task whose every requester has gone
            is dropped unsolved. None: the requester stays.
        owner : str, optional
            Who may cancel this request (:meth:`cancel`). Default: ``client``.
        peers : bool
            Resolve a miss with the other replicas first (:mod:`~flexinv.service.result_space`);
            False for a task another replica forwarded here.
        """
        self.metrics.request(transport, "task")
        try:
            rid, model_name, timeout = self._admit(body, expect_model)
        except FlexinvError as exc:
            self.metrics.error(transport, exc.code)
            return _done(error_answer(exc))
        data = self._stored(rid)
        if data is not None:
            self.metrics.hit()
            return _done(Answer(200, data, rid, cached=True))
        me = Requester(owner or client or transport, Future(),
                       gone if gone is not None else _stays)
        with self._lock:
            pending = self._inflight.get(rid)
            if pending is not None:
                job, requesters = pending
                requesters.append(me)
                job.waiters.append(me.left)
                self.metrics.coalesce()
                return self._count_errors(me.future, transport)
            data = self.cache.get(rid)
            if data is not None:
                self.metrics.hit()
                return _done(Answer(200, data, rid, cached=True))
            job = Job(rid=rid, model=model_name, body=bytes(body), timeout=timeout,
                      client=client or transport, waiters=[me.left])
            self._inflight[rid] = (job, [me])
        space = self.space
        if space is not None and peers:
            space.resolve(rid, model_name, job.body, timeout,
                          lambda data, how: self._found(job, data, how),
                          lambda: self._solve_here(job))
        else:
            self._solve_here(job)
        return self._count_errors(me.future, transport)

    def _solve_here(self, job: Job) -> None:
        """Hand a missed task to this replica's workers."""
        self.metrics.miss()
        self._on_progress(job)  # queued
        try:
            self.pool.submit(job)
        except FlexinvError as exc:
            with self._lock:
                requesters = self._pop(job)
            self._release(job.rid)
            answer = error_answer(exc, job.rid)
            for r in requesters:
                _settle(r.future, answer)
            return
        job.future.add_done_callback(lambda f: self._finish(job, f.result()))

    def _found(self, job: Job, data: bytes, how: str) -> None:
        """A missed task answered by another replica (``how``: ``store`` or
        ``forwarded``): stored here too, so that the next request is a local hit."""
        self.metrics.peer(how)
        self.cache.put(job.rid, data)
        if self._writer is not None:
            self._writer.put(job.rid, job.model, data)
        with self._lock:
            requesters = self._pop(job)
        answer = Answer(200, data, job.rid, cached=True)
        for r in requesters:
            _settle(r.future, answer)

    def _pop(self, job: Job) -> list[Requester]:
        """Under the lock: the requesters of ``job``, taken out of the tasks in flight (none
        when it was cancelled: then it is gone already)."""
        entry = self._inflight.get(job.rid)
        if entry is not None and entry[0] is job:
            return self._inflight.pop(job.rid)[1]
        return []

    def _release(self, rid: str) -> None:
        space = self.space
        if space is not None:
            space.release(rid)

    def _admit(self, body: bytes, expect_model: str | None) -> tuple[str, str, float]:
        """Validate a task within the validation byte budget: its result id, model name and
        time limit [s]. The parsed document is not kept (the worker parses the bytes); a
        large one is parsed in the admission process, never in this one."""
        size = len(body) if len(body) <= self.config.max_body_bytes else 0
        with self._validating.hold(size):
            if self._admission is not None and size >= self.config.validate_process_bytes:
                return self._admission.admit(body, expect_model, self.config.task_timeout)
            try:
                return admit(body, expect_model, self._limits)
            finally:
                if size >= TRIM_BYTES:
                    release_memory()  # the parsed form is gone: give its memory back

    def _count_errors(self, fut: Future, transport: str) -> Future:
        def count(f: Future) -> None:
            answer = f.result()
            if answer.code is not None:
                self.metrics.error(transport, answer.code)
        fut.add_done_callback(count)
        return fut

    def _stored(self, rid: str) -> bytes | None:
        data = self.cache.get(rid)
        if data is not None or self.store is None:
            return data
        blob = self.store.get(rid)
        if blob is None:
            return None
        try:
            data = decompress(blob)
        except zlib.error as exc:
            log.error("stored result %s is damaged (%s); solving again", rid[:12], exc)
            return None
        self.cache.put(rid, data)
        return data

    def _finish(self, job: Job, outcome: Outcome) -> None:
        """In a slot thread: store a result, resolve every waiter."""
        try:
            if outcome.error is not None:
                answer = error_answer(outcome.error, job.rid)
            else:
                self.metrics.solve_time(outcome.solve_time)
                data = outcome.data
                self.cache.put(job.rid, data)
                if self._writer is not None:
                    self._writer.put(job.rid, job.model, data, outcome.summary)
                answer = Answer(200, data, job.rid)
        except Exception as exc:  # never leave a waiter hanging
            log.exception("finishing task %s", job.rid[:12])
            answer = error_answer(FlexinvError("internal", f"{type(exc).__name__}: {exc}"))
        with self._lock:
            requesters = self._pop(job)
        self._release(job.rid)  # after the cache: a forwarded task now finds the result
        for listener in list(self.progress_listeners):
            self._tell(listener, job.rid, {"id": job.rid, "state": "done" if answer.ok
                                           else "failed", "code": answer.code})
        for r in requesters:
            _settle(r.future, answer)

    # ------------------------------------------------------------------ cancel, progress
    def cancel(self, rid: str, owner: str, transport: str = "local") -> Answer:
        """Cancel the requests of ``owner`` for the task ``rid`` in flight.

        Its waiting requests are answered ``cancelled`` at once. If no other requester
        waits, the task is cancelled: taken out of the queue, or its worker stopped
        (:meth:`WorkerPool.cancel`). The answer is a status document ``{"id",
        "cancelled": true, "state": "queued" | "running" | "done"}`` (the state the task
        was in), or with ``"cancelled": false`` and ``"waiters"`` when other requesters
        keep it going; ``not_found`` when no task ``rid`` is in flight, ``forbidden`` when
        it is, for other requesters only.
        """
        self.metrics.request(transport, "cancel")
        try:
            rid = self._checked_id(rid)
            with self._lock:
                job, requesters = self._inflight.get(rid, (None, []))
                # a requester that has gone (its connection closed as it gave up) but is
                # not answered yet may still cancel
                waiting = [r for r in requesters if not r.cancelled and not r.future.done()]
                mine = [r for r in waiting if r.owner == owner]
                if job is None or not waiting:
                    raise FlexinvError("not_found", f"no queued or running task has id {rid}",
                                       "/id")
                if not mine:
                    raise FlexinvError("forbidden", f"task {rid[:12]} was submitted by "
                                       "another client; only its submitter may cancel it",
                                       "/id")
                for r in mine:
                    r.cancelled = True
                others = sum(1 for r in waiting if r.owner != owner and not r.gone())
                if not others:  # a new identical task is a new job from here on
                    del self._inflight[rid]
                    mine = requesters
        except FlexinvError as exc:
            self.metrics.error(transport, exc.code)
            return error_answer(exc, rid if isinstance(rid, str) else None)
        gone = error_answer(FlexinvError("cancelled", "the task was cancelled by its "
                                         "submitter"), rid)
        for r in mine:
            _settle(r.future, gone)
        if others:
            doc = {"id": rid, "cancelled": False, "waiters": others,
                   "state": "running" if job.started is not None else "queued",
                   "message": f"{others} other requests wait for this task: it goes on for "
                              "them; this client's requests are answered cancelled"}
        else:
            doc = {"id": rid, "cancelled": True, "state": self.pool.cancel(job)}
        log.info("cancel %s by %s: %s", rid[:12], owner, doc)
        return Answer(200, json_io.dumps(doc), rid)

    def progress(self, rid: str, transport: str = "local") -> Answer:
        """The progress document of task ``rid``: ``{"id", "state": "queued" | "running",
        "elapsed" [s], "queued" [s], and the worker's latest "stage", "iteration",
        "infeasibility", "objective"}``, or ``{"state": "done"}`` for a stored result;
        ``not_found`` otherwise."""
        self.metrics.request(transport, "progress")
        try:
            rid = self._checked_id(rid)
            with self._lock:
                job = self._inflight.get(rid, (None, []))[0]
            if job is None:
                if self._stored(rid) is None:
                    raise FlexinvError("not_found", f"no queued, running or stored task has "
                                       f"id {rid}", "/id")
                return Answer(200, json_io.dumps({"id": rid, "state": "done"}), rid)
        except FlexinvError as exc:
            self.metrics.error(transport, exc.code)
            return error_answer(exc)
        return Answer(200, json_io.dumps(progress_document(job)), rid)

    def _on_progress(self, job: Job) -> None:
        """From the pool (or on queueing): tell the listeners of a task's progress."""
        listeners = list(self.progress_listeners)
        if listeners:
            doc = progress_document(job)
            for listener in listeners:
                self._tell(listener, job.rid, doc)

    @staticmethod
    def _tell(listener: Callable[[str, dict[str, Any]], None], rid: str,
              doc: dict[str, Any]) -> None:
        try:
            listener(rid, doc)
        except Exception:  # a transport's bug must not end a slot thread
            log.exception("progress listener")

    @staticmethod
    def _checked_id(rid: Any) -> str:
        if not isinstance(rid, str) or not RESULT_ID.match(rid):
            raise FlexinvError("invalid_task", f"result id {str(rid)[:80]!r} is not 64 "
                               "lowercase hex characters", "/id")
        return rid

    def peer_result(self, rid: str) -> bytes | None:
        """This replica's stored result ``rid`` for another replica, or None."""
        data = self._stored(rid) if RESULT_ID.match(rid) else None
        self.metrics.peer("served" if data is not None else "absent")
        return data

    def lookup(self, rid: str, transport: str = "local") -> Answer:
        """The stored result ``rid`` (``not_found`` if absent)."""
        self.metrics.request(transport, "lookup")
        try:
            rid = self._checked_id(rid)
        except FlexinvError as bad:
            exc = bad
        else:
            data = self._stored(rid)
            if data is not None:
                self.metrics.hit()
                return Answer(200, data, rid, cached=True)
            exc = FlexinvError("not_found", f"no stored result has id {rid}", "/id")
        self.metrics.error(transport, exc.code)
        return error_answer(exc, rid)

    # ------------------------------------------------------------------ learnings
    def put_learning(self, key: str, body: bytes, transport: str = "local") -> Answer:
        """Store a learning's record of one run (``flexinv.client.learning``): a JSON
        object with ``learning`` (the learning's id, equal to ``key``), ``result`` (the
        run's result id), ``iteration`` (k >= 0), ``e_rms`` and ``e_max`` [m] (finite,
        >= 0) and whatever else the learning records. Answers ``{"stored": true, ...}``;
        ``invalid_task`` for a bad record, ``too_large`` past ``max_body_bytes``,
        ``unavailable`` without a result store."""
        self.metrics.request(transport, "learning")
        try:
            if len(body) > self.config.max_body_bytes:
                raise FlexinvError("too_large", f"the learning record has {len(body)} bytes, "
                                   f"more than max_body_bytes {self.config.max_body_bytes}")
            doc = _learning_record(self._checked_id(key), body)
            if self.store is None or not self.store.usable:
                raise FlexinvError("unavailable", "this replica has no result store to keep "
                                   "learning records in")
            if not self.store.put_learning(key, doc["result"], doc["iteration"],
                                           compress(body, self.config.compress_level)):
                raise FlexinvError("unavailable", "the result store did not take the "
                                   "learning record")
        except FlexinvError as exc:
            self.metrics.error(transport, exc.code)
            return error_answer(exc)
        return Answer(200, json_io.dumps({"stored": True, "learning": key,
                                          "result": doc["result"],
                                          "iteration": doc["iteration"]}))

    def learnings(self, key: str, transport: str = "local") -> Answer:
        """The stored learning records whose learning id or result id is ``key``:
        ``{"records": [...]}`` by iteration; ``not_found`` for none."""
        self.metrics.request(transport, "learning")
        try:
            key = self._checked_id(key)
            blobs = self.store.learnings(key) if self.store is not None else []
            records = []
            for blob in blobs:
                try:
                    records.append(json_io.loads(decompress(blob)))
                except (zlib.error, FlexinvError) as exc:
                    log.error("a learning record of %s is damaged (%s)", key[:12], exc)
            if not records:
                raise FlexinvError("not_found", f"no learning record has the learning or "
                                   f"result id {key}", "/id")
        except FlexinvError as exc:
            self.metrics.error(transport, exc.code)
            return error_answer(exc)
        return Answer(200, json_io.dumps({"records": records}))

    # ------------------------------------------------------------------ documents
    @property
    def zenoh_models(self) -> tuple[str, ...]:
        """The model segments of this replica's Zenoh keys: every model served, and
        :data:`~flexinv.schemas.model_source.INLINE_KEY` for tasks with their model inline."""
        return self.models + (INLINE_KEY,)

    def models_document(self) -> bytes:
        """``GET /v1/models``: every model served (built-in, installed, ``--models DIR``)
        with its coordinates, inputs, outputs, parameters, limits and constants."""
        return self._models_doc

    def health(self) -> dict[str, Any]:
        """Whether this replica can answer: ``status`` ``"ok"`` while the pool has a worker
        slot (a worker, or one being started), ``"down"`` once it has none; ``busy`` says
        that a new task would wait or be refused (no idle worker, or the queue full)."""
        alive, pool = self.pool.alive(), self.pool
        busy = pool.idle == 0 or pool.depth >= pool.queue_depth
        return {"status": "ok" if self._started and pool.slots > 0 else "down",
                "busy": busy, "replica": self.config.replica_id,
                "version": SOLVER_VERSION, "workers": self.config.workers,
                "workers_alive": alive, "queue_depth": pool.depth,
                "queued_bytes": pool.queued_bytes,
                "running": pool.running, "models": list(self.models),
                "store": bool(self.store is not None and self.store.usable)}

    def info(self) -> dict[str, Any]:
        """What a batch client needs to know of this replica."""
        return {"replica": self.config.replica_id, "workers": self.config.workers,
                "queue_depth": self.config.queue_depth, "models": list(self.models),
                "keys": list(self.zenoh_models),
                "version": SOLVER_VERSION, "max_body_bytes": self.config.max_body_bytes}


def _learning_record(key: str, body: bytes) -> dict[str, Any]:
    """The checked learning record of ``body`` for the learning ``key``
    (:meth:`Service.put_learning`)."""
    try:
        doc = json_io.loads(body)
    except FlexinvError as exc:
        raise FlexinvError("invalid_task", f"the learning record is not JSON: {exc.message}"
                           ) from None
    if not isinstance(doc, dict):
        raise FlexinvError("invalid_task", "the learning record must be a JSON object")
    if doc.get("learning") != key:
        raise FlexinvError("invalid_task", f"the record's learning id "
                           f"{str(doc.get('learning'))[:80]!r} is not the key's {key}",
                           "/learning")
    if not isinstance(doc.get("result"), str) or not RESULT_ID.match(doc["result"]):
        raise FlexinvError("invalid_task", "the record's result must be a result id (64 "
                           "lowercase hex characters)", "/result")
    k = doc.get("iteration")
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise FlexinvError("invalid_task", f"the record's iteration must be an integer >= 0, "
                           f"got {str(k)[:40]}", "/iteration")
    for name in ("e_rms", "e_max"):
        v = doc.get(name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not v >= 0 \
                or v == float("inf"):
            raise FlexinvError("invalid_task", f"the record's {name} must be a finite "
                               f"number >= 0 [m], got {str(v)[:40]}", f"/{name}")
    return doc
