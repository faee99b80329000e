"""The service: one core (validate, look up, hand over, store) behind two transports.

``Service`` owns the worker pool, the result store, the metrics and the transports
(:mod:`flexinv.service.zenoh_server`, :mod:`flexinv.service.http_server`). Both transports
call :meth:`Service.submit` and :meth:`Service.lookup`, which answer with an
:class:`Answer` (an HTTP status and the JSON bytes of a result or error document), so a
task means the same on either.

Usage::

    with Service(ServiceConfig(http="127.0.0.1:0", zenoh_listen=("tcp/127.0.0.1:7448",))) as svc:
        ...  # svc.http_url, svc.zenoh_endpoints
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import zlib
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.service.admission import AdmissionLimits, AdmissionProcess, admit
from flexinv.service.config import ServiceConfig
from flexinv.service.metrics import Metrics
from flexinv.service.store import MemoryCache, ResultStore, StoreWriter, decompress
from flexinv.service.workers import TRIM_BYTES, Job, Outcome, WorkerPool, release_memory
from flexinv.solvers import SOLVER_VERSION
from flexinv.solvers.model import builtin_model_names, load_model

__all__ = ["Answer", "Service", "error_answer"]

log = logging.getLogger(__name__)

_HEX64 = re.compile(r"^[0-9a-f]{64}$")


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


def _done(answer: Answer) -> Future:
    fut: Future = Future()
    fut.set_result(answer)
    return fut


class Service:
    """The trajectory service (context manager: ``start`` on enter, ``close`` on exit)."""

    def __init__(self, config: ServiceConfig | None = None):
        self.config = config or ServiceConfig()
        self.metrics = Metrics()
        self.models = tuple(builtin_model_names())
        self._models_doc = json_io.dumps({"models": [load_model(n).describe()
                                                   for n in self.models]})
        self.store: ResultStore | None = None
        self.cache = MemoryCache(self.config.memory_cache_bytes)
        cfg = self.config
        self.pool = WorkerPool(
            cfg.workers, cfg.queue_depth,
            {"max_horizon": cfg.max_horizon, "max_samples": cfg.max_samples,
             "max_body_bytes": cfg.max_body_bytes, "warmup": cfg.warmup,
             "log_level": logging.getLogger("flexinv").getEffectiveLevel()},
            cfg.worker_start_timeout, client_queue_depth=cfg.client_queue_limit(),
            queue_max_bytes=cfg.queue_max_bytes)
        self._validating = ByteBudget(cfg.validate_max_bytes)
        self._limits = AdmissionLimits(cfg.max_body_bytes, cfg.max_horizon, cfg.max_samples,
                                       cfg.task_timeout)
        self._admission = (AdmissionProcess(self._limits)
                           if cfg.validate_process_bytes else None)
        self._writer: StoreWriter | None = None
        self._inflight: dict[str, tuple[Future, Job]] = {}
        self._lock = threading.Lock()
        self.zenoh = None
        self.http = None
        self._started = False

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait: bool = True) -> Service:
        """Open the store, start the workers (waiting for them when ``wait``), then the
        transports. Raises ``RuntimeError`` if the workers do not start in time."""
        cfg = self.config
        path = cfg.store_path()
        if path is not None:
            self.store = ResultStore(path, cfg.store_max_bytes, cfg.store_busy_timeout)
            self._writer = StoreWriter(self.store, cfg.compress_level)
        self._register_gauges()
        self.pool.start()
        self._started = True
        try:
            if self._admission is not None:
                self._admission.start(cfg.warmup)  # from this thread, before any transport
            if wait and not self.pool.wait_ready(cfg.worker_start_timeout):
                raise RuntimeError(f"workers did not start within {cfg.worker_start_timeout} s")
            if cfg.http is not None:
                from flexinv.service.http_server import HttpFrontend

                self.http = HttpFrontend(self, cfg.http)
                self.http.start()
            if cfg.zenoh:
                from flexinv.service.zenoh_server import ZenohFrontend

                self.zenoh = ZenohFrontend(self)
                self.zenoh.start()
        except BaseException:
            self.close()
            raise
        log.info("flexinv service %s ready: %d workers, zenoh %s, http %s, store %s",
                 cfg.replica_id, cfg.workers,
                 ",".join(cfg.zenoh_listen) if cfg.zenoh else "off",
                 self.http_url or "off", path or "off")
        return self

    def close(self) -> None:
        if self.zenoh is not None:
            self.zenoh.close()
            self.zenoh = None
        if self.http is not None:
            self.http.close()
            self.http = None
        if self._started:
            self.pool.close()
            if self._admission is not None:
                self._admission.close()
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
        if self.store is not None:
            store = self.store
            g["store_results"] = lambda: store.stats()["results"]
            g["store_bytes"] = lambda: store.stats()["bytes"]
            g["store_errors_total"] = lambda: store.errors

    # ------------------------------------------------------------------ core
    def submit(self, body: bytes, transport: str = "local",
               expect_model: str | None = None, client: str | None = None,
               gone: Callable[[], bool] | None = None) -> Future:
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
        waiter = gone if gone is not None else _stays
        with self._lock:
            pending = self._inflight.get(rid)
            if pending is not None:
                fut, job = pending
                job.waiters.append(waiter)
                self.metrics.coalesce()
                return self._count_errors(fut, transport)
            data = self.cache.get(rid)
            if data is not None:
                self.metrics.hit()
                return _done(Answer(200, data, rid, cached=True))
            fut = Future()
            job = Job(rid=rid, model=model_name, body=bytes(body), timeout=timeout,
                      client=client or transport, waiters=[waiter])
            self._inflight[rid] = (fut, job)
        self.metrics.miss()
        try:
            self.pool.submit(job)
        except FlexinvError as exc:
            with self._lock:
                self._inflight.pop(rid, None)
            fut.set_result(error_answer(exc, rid))
            return self._count_errors(fut, transport)
        job.future.add_done_callback(lambda f: self._finish(job, f.result(), fut))
        return self._count_errors(fut, transport)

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

    def _finish(self, job: Job, outcome: Outcome, fut: Future) -> None:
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
            self._inflight.pop(job.rid, None)
        fut.set_result(answer)

    def lookup(self, rid: str, transport: str = "local") -> Answer:
        """The stored result ``rid`` (``not_found`` if absent)."""
        self.metrics.request(transport, "lookup")
        if not isinstance(rid, str) or not _HEX64.match(rid):
            exc = FlexinvError("invalid_task", f"result id {rid[:80]!r} is not 64 lowercase "
                                               "hex characters", "/id")
        else:
            data = self._stored(rid)
            if data is not None:
                self.metrics.hit()
                return Answer(200, data, rid, cached=True)
            exc = FlexinvError("not_found", f"no stored result has id {rid}", "/id")
        self.metrics.error(transport, exc.code)
        return error_answer(exc, rid)

    # ------------------------------------------------------------------ documents
    def models_document(self) -> bytes:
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
                "version": SOLVER_VERSION, "max_body_bytes": self.config.max_body_bytes}
