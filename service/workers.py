"""The pool of worker processes that solve tasks, and its slots that feed them.

Each worker is a ``spawn``-ed process (never a fork of a process holding a Zenoh session)
running :func:`flexinv.service.worker_process.worker_main`: it imports
:mod:`flexinv.solvers` once, warms its models and CasADi functions up, then solves one
task at a time. Parent and worker talk over a pipe with plain bytes (JSON in, JSON out),
never pickles of our own objects.

The pool has one *slot* thread per worker. A slot takes the next job from a bounded queue,
sends it to its worker and waits at most what is left of the job's time limit (counted from
its arrival, queueing included); past it the worker is killed and replaced and the job
answers ``timeout``. A worker that dies mid-task is replaced and the job retried once; a
second death answers ``internal``. An idle worker that dies is replaced at once (the slot
watches it while it waits), and its death counts against no task. A worker ends with its
parent: ``PR_SET_PDEATHSIG`` on Linux, and a parent-pid watchdog everywhere.

Progress and cancel. While it solves, a worker sends the solver's progress
(:mod:`flexinv.solvers.progress`: iterations, infeasibility) as ``P`` messages; the slot
keeps the latest on the job and hands it to the pool's ``on_progress``.
:meth:`WorkerPool.cancel` takes a queued job out of the queue, or asks the worker solving
it to stop: through a shared integer (the number of the job to stop) that the worker's
progress sink checks at every iteration, so that it answers ``cancelled`` and stays; a
worker that has not answered :data:`CANCEL_GRACE` after the request (inside a long step of
a C solver) is killed and replaced.

The queue in front of the slots is the per-client fair queue of
:mod:`flexinv.service.fair_queue`. A job whose every requester has gone (an HTTP
connection closed, a Zenoh query past its timeout) is dropped from it unsolved. The worker
is handed the task's raw bytes and parses them itself, so a queued task costs the parent
its size, not its parsed form.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from flexinv.schemas.errors import FlexinvError
from flexinv.service.fair_queue import FairQueue, Job
from flexinv.service.worker_process import (
    _COUNTERS,
    _ERR,
    _OK,
    _PROGRESS,
    _READY,
    _SUMMARY,
    TRIM_BYTES,
    WARMUP_TASKS,
    cancelled_error,
    name_process,
    release_memory,
    worker_main,
)
from flexinv.solvers.stage_threads import threads_per_worker

if TYPE_CHECKING:
    from collections.abc import Mapping

    from flexinv.service.config import ServiceConfig

__all__ = ["TRIM_BYTES", "WARMUP_TASKS", "Job", "Outcome", "WorkerPool", "name_process",
           "pool_for", "release_memory", "worker_main"]

log = logging.getLogger(__name__)

#: longest a cancelled task's worker may take to stop by itself before it is killed [s]
CANCEL_GRACE = 0.8
#: how often an idle slot looks at its worker [s]: the longest a dead idle worker goes
#: unnoticed
_WATCH_PERIOD = 0.1

@dataclass
class Outcome:
    """What a worker answered: the result document (JSON bytes), or an error."""

    data: bytes | None = None
    error: FlexinvError | None = None
    solve_time: float = 0.0
    #: what the results page lists of it (:func:`flexinv.service.store.summary_of`)
    summary: dict[str, Any] | None = None


class _Worker:
    """One worker process, spawned at construction; :meth:`handshake` waits for its
    READY."""

    def __init__(self, ctx, settings_json: str):
        self.conn, child = ctx.Pipe(duplex=True)
        #: the number of the request the worker is to stop; ``sent`` counts the requests
        self.stop_number = ctx.RawValue("q", 0)
        self.sent = 0
        #: the models the worker's cache has built from documents, as it last said (a ``C``
        #: message)
        self.document_builds = 0
        self.proc = ctx.Process(target=worker_main,
                                args=(child, settings_json, self.stop_number),
                                name="flexinv-worker", daemon=True)
        try:
            self.proc.start()
        finally:
            child.close()

    def handshake(self, start_timeout: float) -> None:
        """Wait at most ``start_timeout`` [s] for the worker's READY; else kill it and raise
        ``RuntimeError``."""
        if not self.conn.poll(start_timeout):
            self.kill()
            raise RuntimeError(f"worker did not start within {start_timeout} s")
        try:
            hello = self.conn.recv_bytes()
        except (EOFError, OSError) as exc:
            self.kill()
            raise RuntimeError(f"worker died while starting ({exc})") from exc
        if hello != _READY:
            self.kill()
            raise RuntimeError(f"worker sent {hello[:40]!r} instead of READY")

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5.0)
        self.conn.close()

    def stop(self) -> None:
        if not self.proc.is_alive():
            self.proc.join(5.0)
            self.conn.close()
            return
        try:
            self.conn.send_bytes(b"")
        except OSError:
            pass
        self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5.0)
        self.conn.close()


def _abandoned_error() -> FlexinvError:
    return FlexinvError("timeout", "every requester of this task went away before it "
                                   "started; it was not solved")


class WorkerPool:
    """``n`` worker processes behind a bounded, per-client round-robin queue.

    Parameters
    ----------
    workers : int
        Number of worker processes (and slot threads).
    queue_depth : int
        Jobs that may wait for a worker; past it :meth:`submit` raises ``busy``.
    settings : dict
        Passed to each worker as JSON: ``max_horizon``, ``max_samples``, ``max_body_bytes``,
        ``warmup``, ``log_level`` (the parent pid is added).
    start_timeout : float
        Longest a worker may take to start [s].
    client_queue_depth : int, optional
        Jobs one client may have waiting (default: ``queue_depth``).
    queue_max_bytes : int, optional
        Bytes of the task documents that may wait; past it ``busy`` (default: no bound).

    Attributes
    ----------
    on_progress : callable or None
        Called as ``on_progress(job)`` from a slot thread when a worker starts a job and
        when it reports progress (``job.progress``); it must not block.
    """

    def __init__(self, workers: int, queue_depth: int, settings: dict[str, Any],
                 start_timeout: float = 120.0, client_queue_depth: int | None = None,
                 queue_max_bytes: int | None = None):
        self.n = int(workers)
        self.queue_depth = int(queue_depth)
        self.client_queue_depth = (self.queue_depth if client_queue_depth is None
                                   else int(client_queue_depth))
        self.queue_max_bytes = queue_max_bytes
        # the workers share the CPUs: each solver's per-stage threads get an equal share,
        # unless the operator set FLEXINV_THREADS (which the workers inherit)
        threads = ({} if "FLEXINV_THREADS" in os.environ
                   else {"stage_threads": threads_per_worker(self.n)})
        self._settings = json.dumps({**settings, **threads, "parent_pid": os.getpid()})
        self._start_timeout = float(start_timeout)
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        self._queue = FairQueue(self.n, self.queue_depth, self.client_queue_depth,
                                queue_max_bytes)
        self._idle = 0
        self._busy_slots = 0
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._sweeper: threading.Thread | None = None
        self._workers: list[_Worker | None] = [None] * self.n
        #: spawned workers whose READY a slot waits for (killed by :meth:`close`)
        self._starting: set[_Worker] = set()
        # slot -> (the job it solves, its worker, the job's request number there)
        self._running: dict[int, tuple[Job, _Worker, int]] = {}
        self.on_progress: Callable[[Job], None] | None = None
        self.cancelled = 0
        self._ready = threading.Event()
        self._started = 0
        self.restarts = 0
        self.timeouts = 0
        self.crashes = 0
        self.abandoned = 0
        self.idle_deaths = 0
        #: models built from documents by the workers' caches, summed over every worker
        #: (counter)
        self.document_builds = 0
        #: served model documents warmed up, summed over every worker (counter)
        self.models_warmed = 0
        #: set once as many workers as the pool has have finished their warm-ups (or
        #: skipped them), and by :meth:`close`
        self.warm = threading.Event()
        self._warm_reports = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Spawn the workers (one slot thread each) and return at once; a second call does
        nothing (``flexinv serve`` starts the pool before the service is built)."""
        if self._threads:
            return
        for i in range(self.n):
            # spawned here, in the caller's thread, so that the workers exist (and import
            # the solvers) before the caller goes on; each slot waits for its READY
            try:
                first: _Worker | None = self._new_worker()
            except OSError as exc:
                log.error("worker slot %d: %s; retrying", i, exc)
                first = None
            t = threading.Thread(target=self._slot, args=(i, first), name=f"flexinv-slot-{i}",
                                 daemon=True)
            t.start()
            self._threads.append(t)
        self._sweeper = threading.Thread(target=self._sweep, name="flexinv-queue-sweeper",
                                         daemon=True)
        self._sweeper.start()

    def _sweep(self) -> None:
        """Answer the queued jobs whose time is up (``timeout``) and drop those whose
        requesters have gone, while every worker may be busy."""
        while True:
            with self._cond:
                if self._closed:
                    return
                dropped = self._drop_abandoned()
                expired = self._take(lambda job: time.monotonic() >= job.deadline)
                if not dropped and not expired:
                    self._cond.wait(_WATCH_PERIOD)
            _resolve_abandoned(dropped)
            self.timeouts += len(expired)
            for job in expired:
                _resolve(job, Outcome(error=_timeout_error(job, queued=True)))
            _forget(expired)

    def wait_ready(self, timeout: float) -> bool:
        """Wait until every worker has started once (True) or ``timeout`` passed."""
        return self._ready.wait(timeout)

    def close(self) -> None:
        self.warm.set()  # nothing will warm any more: wake its waiters
        with self._cond:
            self._closed = True
            pending = self._queue.clear()
            self._cond.notify_all()
        for job in pending:
            _resolve(job, Outcome(error=FlexinvError("busy", "the service is shutting down")))
        with self._cond:
            starting = list(self._starting)
        for w in list(self._workers) + starting:  # unblocks slots waiting on a worker
            if w is not None and w.proc.is_alive():
                w.proc.kill()
        for t in self._threads:
            t.join(10.0)
        if self._sweeper is not None:
            self._sweeper.join(10.0)
        for i, w in enumerate(self._workers):
            if w is not None:
                w.stop()
                self._workers[i] = None

    # ------------------------------------------------------------------ queue
    def submit(self, job: Job) -> Future:
        """Queue ``job``; raises ``busy`` when a bound of the queue would be passed or the
        pool is closed."""
        with self._cond:
            if self._closed:
                raise FlexinvError("busy", "the service is shutting down")
            dropped = self._drop_abandoned()  # gone requesters must not hold places
            refusal = self._queue.refusal(job, self._idle)
            if refusal is None:
                job.reserved = self._queue.count < self._idle
                self._queue.put(job)
                self._cond.notify()
        _resolve_abandoned(dropped)
        if refusal is not None:
            raise refusal
        return job.future

    def cancel(self, job: Job) -> str:
        """Cancel ``job``: ``"queued"`` (taken out of the queue and answered ``cancelled``),
        ``"running"`` (its worker is asked to stop; the slot answers ``cancelled`` once it
        has, within :data:`CANCEL_GRACE` or by killing it) or ``"done"`` (no longer here)."""
        with self._cond:
            taken = self._queue.take(lambda j: j is job) if job in self._queue else []
            running = next((r for r in self._running.values() if r[0] is job), None)
            if taken:
                state = "queued"
            elif running is not None and job.cancelled_at is None:
                job.cancelled_at = time.monotonic()
                running[1].stop_number.value = running[2]
                state = "running"
            elif running is None and job.started is None and not job.future.done():
                # a slot has taken it from the queue and not begun it yet: the slot
                # answers it cancelled (_start), or stops its worker at once (_begin)
                job.cancelled_at = job.cancelled_at or time.monotonic()
                state = "queued"
            else:
                state = "running" if running is not None else "done"
        if taken:
            self.cancelled += 1
            _resolve(job, Outcome(error=cancelled_error("while it was queued")))
            _forget(taken)
        return state

    def _drop_abandoned(self) -> list[Job]:
        """Take every waiting job whose requesters have all gone out of the queue (lock
        held); the caller resolves them with :func:`_resolve_abandoned`, lock released."""
        dropped = self._take(Job.abandoned)
        self.abandoned += len(dropped)
        return dropped

    def _take(self, which: Callable[[Job], bool]) -> list[Job]:
        """Take the waiting jobs for which ``which`` is true out of the queue (lock held)."""
        return self._queue.take(which)

    @property
    def depth(self) -> int:
        """Jobs waiting for a worker."""
        return self._queue.count

    @property
    def queued_bytes(self) -> int:
        """Bytes of the task documents waiting for a worker."""
        return self._queue.bytes

    @property
    def running(self) -> int:
        """Jobs being solved."""
        return self._busy_slots

    @property
    def slots(self) -> int:
        """Slot threads still serving (each has a worker or is starting one)."""
        return sum(1 for t in self._threads if t.is_alive())

    @property
    def idle(self) -> int:
        """Slots whose worker is alive and waiting for a job."""
        return self._idle

    def pids(self) -> list[int]:
        """Process ids of the current workers (for operators and tests)."""
        return [w.pid for w in self._workers if w is not None and w.pid is not None]

    def alive(self) -> int:
        return sum(1 for w in self._workers if w is not None and w.proc.is_alive())

    # ------------------------------------------------------------------ slots
    def _new_worker(self) -> _Worker:
        w = _Worker(self._ctx, self._settings)
        with self._cond:
            self._starting.add(w)
        return w

    def _spawn(self, i: int, replacement: bool = False, spawned: _Worker | None = None
               ) -> _Worker | None:
        """A ready worker for slot ``i``: ``spawned`` (already started) once READY, else a
        new one, retried until one starts; None once the pool is closed."""
        w = spawned
        while True:
            with self._cond:
                if self._closed:
                    break
            try:
                if w is None:
                    w = self._new_worker()
                w.handshake(self._start_timeout)
            except (RuntimeError, OSError) as exc:
                with self._cond:
                    self._starting.discard(w)
                    if self._closed:  # close() killed it while it started
                        return None
                    log.error("worker slot %d: %s; retrying", i, exc)
                    w = None
                    self._cond.wait(1.0)
                continue
            with self._cond:
                self._starting.discard(w)
            self._workers[i] = w
            # a replacement is an event operators (and the fault tests) want to see
            log.log(logging.INFO if replacement else logging.DEBUG,
                    "worker slot %d: %sprocess %s ready", i,
                    "replacement " if replacement else "", w.pid)
            return w
        if w is not None:  # spawned, and the pool closed before it was waited for
            with self._cond:
                self._starting.discard(w)
            w.kill()
        return None

    def _mark_started(self) -> None:
        with self._cond:
            self._started += 1
            if self._started == self.n:
                self._ready.set()

    def _next_job(self, w: _Worker) -> Job | None:
        """Wait for a job while watching the worker: None if the pool closed or the worker
        died idle (the caller replaces it)."""
        with self._cond:
            self._idle += 1
            try:
                while True:
                    if self._closed:
                        return None
                    if self._queue.count:
                        job = self._queue.pop()
                        self._busy_slots += 1
                        return job
                    if not w.proc.is_alive() or not self._read_counters(w):
                        return None
                    self._cond.wait(_WATCH_PERIOD)
            finally:
                self._idle -= 1

    def _take_counters(self, w: _Worker, data: bytes) -> None:
        """Count a worker's ``C`` message (:attr:`document_builds`, :attr:`models_warmed`)."""
        try:
            doc = json.loads(data[1:])
            builds = int(doc["document_builds"])
        except (ValueError, KeyError, TypeError):
            log.warning("worker %s: unreadable counters %r", w.pid, data[:80])
            return
        self.document_builds += max(0, builds - w.document_builds)
        w.document_builds = builds
        if "warmed" in doc:
            self.models_warmed += 1
        if doc.get("warm"):
            self._warm_reports += 1
            if self._warm_reports >= self.n:
                self.warm.set()

    def _read_counters(self, w: _Worker) -> bool:
        """Take the ``C`` messages of an idle worker (its warm-ups); False if its pipe
        failed (it died)."""
        try:
            while w.conn.poll(0):
                data = w.conn.recv_bytes()
                if data[:1] == _COUNTERS:
                    self._take_counters(w, data)
                else:
                    log.warning("idle worker %s sent %r", w.pid, data[:40])
        except (EOFError, OSError):
            return False
        return True

    def _slot(self, i: int, spawned: _Worker | None) -> None:
        w = self._spawn(i, spawned=spawned)
        self._mark_started()
        while w is not None:
            job = self._next_job(w)
            if job is None:
                if self._is_closed():
                    return
                w = self._replace_idle(i, w)
                continue
            try:
                outcome, w = self._start(i, w, job)
            finally:
                with self._cond:
                    self._busy_slots -= 1
            _resolve(job, outcome)
            _forget([job])

    def _is_closed(self) -> bool:
        with self._cond:
            return self._closed

    def _replace_idle(self, i: int, w: _Worker) -> _Worker | None:
        self.idle_deaths += 1
        log.warning("idle worker %s died (exit code %s); replacing it", w.pid, w.proc.exitcode)
        return self._replace(i, w)

    def _start(self, i: int, w: _Worker | None, job: Job) -> tuple[Outcome, _Worker | None]:
        """Run ``job`` unless it was cancelled, its requesters have gone or its time is
        up."""
        if job.cancelled_at is not None:  # between the queue and the worker (cancel)
            self.cancelled += 1
            return Outcome(error=cancelled_error("while it was queued")), w
        if job.abandoned():
            self.abandoned += 1
            return Outcome(error=_abandoned_error()), w
        if time.monotonic() >= job.deadline:
            self.timeouts += 1
            return Outcome(error=_timeout_error(job, queued=True)), w
        while w is not None and not w.proc.is_alive():  # died between the watch and now
            w = self._replace_idle(i, w)
        if w is None:
            return Outcome(error=FlexinvError("busy", "the service is shutting down")), w
        return self._execute(i, w, job)

    def _replace(self, i: int, w: _Worker) -> _Worker | None:
        w.kill()
        self._workers[i] = None
        self.restarts += 1
        return self._spawn(i, replacement=True)

    def _begin(self, i: int, w: _Worker, job: Job) -> None:
        """Note that slot ``i``'s worker ``w`` begins ``job`` (its next request number)."""
        w.sent += 1
        with self._cond:
            self._running[i] = (job, w, w.sent)
            if job.started is None:
                job.started = time.monotonic()
            if job.cancelled_at is not None:  # cancelled since _start looked
                w.stop_number.value = w.sent
        self._notify(job)

    def _notify(self, job: Job) -> None:
        callback = self.on_progress
        if callback is not None:
            try:
                callback(job)
            except Exception:  # a listener's bug must not end the slot
                log.exception("progress listener")

    def _wait_reply(self, i: int, w: _Worker, job: Job) -> bytes | None | str:
        """The worker's reply (bytes; None if it died), taking in its progress messages;
        ``"timeout"`` past the job's deadline, ``"cancelled"`` past its cancel grace."""
        while True:
            now = time.monotonic()
            cancel = job.cancelled_at
            until = job.deadline if cancel is None else min(job.deadline, cancel + CANCEL_GRACE)
            if now >= until:
                return "timeout" if cancel is None or now >= job.deadline else "cancelled"
            try:
                if not w.conn.poll(min(until - now, _WATCH_PERIOD)):
                    continue
                data = w.conn.recv_bytes()
            except (EOFError, OSError) as exc:
                log.warning("worker %s: pipe failed (%s)", w.pid, exc)
                return None
            if data[:1] == _COUNTERS:
                self._take_counters(w, data)
                continue
            if data[:1] != _PROGRESS:
                return data
            try:
                doc = json.loads(data[1:])
            except ValueError:
                continue
            if isinstance(doc, dict):
                job.progress = doc
                self._notify(job)

    def _execute(self, i: int, w: _Worker, job: Job) -> tuple[Outcome, _Worker | None]:
        try:
            return self._run(i, w, job)
        finally:
            with self._cond:
                self._running.pop(i, None)

    def _run(self, i: int, w: _Worker, job: Job) -> tuple[Outcome, _Worker | None]:
        message = job.message()
        for attempt in (1, 2):
            t0 = time.monotonic()
            self._begin(i, w, job)
            try:
                w.conn.send_bytes(message)
            except OSError as exc:
                log.warning("worker %s: pipe failed (%s)", w.pid, exc)
                data = None
            else:
                data = self._wait_reply(i, w, job)
            if data == "timeout":
                self.timeouts += 1
                log.warning("task %s exceeded its %.3g s limit; replacing worker %s",
                            job.rid[:12], job.timeout, w.pid)
                w = self._replace(i, w)
                return Outcome(error=_timeout_error(job)), w
            if data == "cancelled":
                self.cancelled += 1
                log.warning("task %s: worker %s did not stop within %.3g s of the cancel; "
                            "replacing it", job.rid[:12], w.pid, CANCEL_GRACE)
                w = self._replace(i, w)
                return Outcome(error=cancelled_error("while it ran")), w
            elapsed = time.monotonic() - t0
            if data:
                outcome = _parse(data, elapsed)
                if outcome.error is not None and outcome.error.code == "cancelled":
                    self.cancelled += 1
                return outcome, w
            with self._cond:
                closing = self._closed
            if closing:
                return Outcome(error=FlexinvError("busy", "the service is shutting down")), w
            self.crashes += 1
            log.error("worker %s died while solving task %s (attempt %d, exit code %s)",
                      w.pid, job.rid[:12], attempt, w.proc.exitcode)
            w = self._replace(i, w)
            if w is None:
                break
            if job.cancelled_at is not None:
                self.cancelled += 1
                return Outcome(error=cancelled_error("while it ran")), w
            if time.monotonic() >= job.deadline:
                self.timeouts += 1
                return Outcome(error=_timeout_error(job)), w
        return Outcome(error=FlexinvError("internal", "the worker solving this task died "
                                                      "twice")), w


def pool_for(cfg: ServiceConfig, documents: Mapping[str, Any]) -> WorkerPool:
    """The (not started) worker pool of a service configuration, serving the model
    ``documents`` by name (``ServiceConfig.models_dir``'s); it imports none of the solvers,
    so that the workers can be started before the serve process imports them."""
    return WorkerPool(
        cfg.workers, cfg.queue_depth,
        {"max_horizon": cfg.max_horizon, "max_samples": cfg.max_samples,
         "max_body_bytes": cfg.max_body_bytes, "warmup": cfg.warmup,
         "documents": dict(documents), "model_cache_size": cfg.model_cache_size,
         "log_level": logging.getLogger("flexinv").getEffectiveLevel()},
        cfg.worker_start_timeout, client_queue_depth=cfg.client_queue_limit(),
        queue_max_bytes=cfg.queue_max_bytes)


def _timeout_error(job: Job, queued: bool = False) -> FlexinvError:
    where = " while it waited in the queue" if queued else ""
    return FlexinvError("timeout", f"the task exceeded its time limit of {job.timeout:.6g} s "
                                   f"(counted from its arrival, queueing included){where}",
                        "", {"timeout": job.timeout})


def _parse(data: bytes, elapsed: float) -> Outcome:
    tag, body = data[:1], data[1:]
    if tag == _OK:
        return Outcome(data=body, solve_time=elapsed)
    if tag == _SUMMARY:
        head, _, doc = body.partition(b"\n")  # a JSON summary has no raw newline
        try:
            summary = json.loads(head)
        except ValueError as exc:
            return Outcome(error=FlexinvError("internal", f"unreadable worker summary ({exc})"))
        return Outcome(data=doc, solve_time=elapsed, summary=summary)
    if tag == _ERR:
        try:
            err = json.loads(body)["error"]
            return Outcome(error=FlexinvError(err["code"], err["message"], err.get("path", ""),
                                              err.get("details")), solve_time=elapsed)
        except (ValueError, KeyError, TypeError) as exc:
            return Outcome(error=FlexinvError("internal", f"unreadable worker error ({exc})"))
    return Outcome(error=FlexinvError("internal", f"unknown worker reply tag {tag!r}"))


def _resolve_abandoned(jobs: list[Job]) -> None:
    if jobs:
        log.info("dropped %d queued tasks whose requesters went away", len(jobs))
    for job in jobs:
        _resolve(job, Outcome(error=_abandoned_error()))
    _forget(jobs)


def _forget(jobs: list[Job]) -> None:
    """Let go of the bytes of answered jobs, giving large ones back to the system."""
    large = False
    for job in jobs:
        large = large or len(job.body) >= TRIM_BYTES
        job.body = b""
    if large:
        release_memory()


def _resolve(job: Job, outcome: Outcome) -> None:
    if not job.future.done():
        job.future.set_result(outcome)
