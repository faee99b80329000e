"""Worker processes that solve tasks, and the pool that feeds them.

Each worker is a ``spawn``-ed process (never a fork of a process holding a Zenoh session)
that imports :mod:`flexinv.solvers` once, warms its models and CasADi functions up, then
solves one task at a time. Parent and worker talk over a pipe with plain bytes (JSON in,
JSON out), never pickles of our own objects.

The pool has one *slot* thread per worker. A slot takes the next job from a bounded queue,
sends it to its worker and waits at most what is left of the job's time limit (counted from
its arrival, queueing included); past it the worker is killed and replaced and the job
answers ``timeout``. A worker that dies mid-task is replaced and the job retried once; a
second death answers ``internal``. An idle worker that dies is replaced at once (the slot
watches it while it waits), and its death counts against no task. A worker ends with its
parent: ``PR_SET_PDEATHSIG`` on Linux, and a parent-pid watchdog everywhere.

The queue holds one first-in first-out line per client (the HTTP peer address or the
Zenoh querier), served round-robin, so that one client's backlog does not starve another.
It is bounded three ways: the tasks waiting, the tasks waiting of one client and their
bytes; past any bound ``busy``. A job whose every requester has gone (an HTTP connection
closed, a Zenoh query past its timeout) is dropped from the queue unsolved. The worker is
handed the task's raw bytes and parses them itself, so a queued task costs the parent its
size, not its parsed form.
"""

from __future__ import annotations

import ctypes
import json
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from flexinv.schemas.errors import FlexinvError
from flexinv.service.store import summary_of

__all__ = ["Job", "Outcome", "WorkerPool", "release_memory", "worker_main"]

log = logging.getLogger(__name__)

_READY = b"READY"
_OK, _ERR = b"R", b"E"
#: a reply carrying the results page's summary line before the result document
_SUMMARY = b"S"
#: bytes a job's envelope adds to its task document (``{"summary":true,"task":`` and ``}``)
_ENVELOPE = 32
_BOM = b"\xef\xbb\xbf"
#: how often an idle slot looks at its worker [s]: the longest a dead idle worker goes
#: unnoticed
_WATCH_PERIOD = 0.1

#: short tasks solved by a fresh worker so that its first real request is warm
WARMUP_TASKS: tuple[dict[str, Any], ...] = tuple(
    {"schema": "flexinv.task/1", "model": {"name": name}, "method": method,
     "trajectory": {"kind": "line", "start": start, "end": end, "t_start": 0.1,
                    "duration": 0.2},
     "horizon": "auto", "sample_time": 0.002}
    for name, start, end in (("cart_flexible_beam", [0.0], [0.01]),
                             ("flexible_parallel_robot", [0.0, -0.55], [0.01, -0.54]))
    for method in ("rigid", "exact"))


# --------------------------------------------------------------------------- worker side

def _error_bytes(exc: FlexinvError) -> bytes:
    from flexinv.schemas import json_io

    return _ERR + json_io.dumps_error(exc.to_document())  # never fails (a NaN detail)


def _too_large(what: str, value: float, limit: float, path: str) -> FlexinvError:
    return FlexinvError("too_large", f"{what} {value:.6g} exceeds the service limit {limit:.6g}",
                        path, {"limit": what, "value": value, "max": limit})


def _solve(job: dict[str, Any], settings: dict[str, Any]) -> bytes:
    from flexinv.schemas import json_io
    from flexinv.solvers.tasks import solve_task

    if not isinstance(job.get("task"), dict):
        raise FlexinvError("invalid_task", "a worker job carries its task under \"task\"")
    # the parent validated the task already; the worker parses its own copy from the bytes.
    # The service's size caps are checked before any work (an auto horizon by the motion's
    # extent), by the same check as in-process solves
    solved = solve_task(job["task"], max_horizon=settings["max_horizon"],
                        max_samples=settings["max_samples"])
    res = solved.result
    if not res.success:
        raise FlexinvError("solver_failed", f"{res.method}: {res.message}", "",
                           {"status": int(res.status), "method": res.method})
    if len(res.t) > settings["max_samples"]:
        raise _too_large("samples", len(res.t), settings["max_samples"], "/horizon")
    doc = solved.document()
    data = json_io.dumps(doc)
    if not job.get("summary"):
        return _OK + data
    # the results page's summary is made here, where the document is at hand: in the
    # serve process it would mean parsing the document once more
    return _SUMMARY + json.dumps(summary_of(doc, len(data))).encode() + b"\n" + data


def _handle(message: bytes, settings: dict[str, Any]) -> bytes:
    from flexinv.schemas import json_io

    try:
        limit = int(settings.get("max_body_bytes", 16 * 1024 * 1024)) + _ENVELOPE
        return _solve(json_io.loads(message, max_bytes=limit, max_depth=json_io.MAX_DEPTH + 1),
                      settings)
    except FlexinvError as exc:
        return _error_bytes(exc)
    except Exception as exc:  # a solver bug must not end the worker: report it as internal
        log.exception("worker: unexpected error while solving")
        return _error_bytes(FlexinvError("internal", f"unexpected {type(exc).__name__} in "
                                         f"the solver: {exc}"))


def _warmup() -> None:
    from flexinv.solvers.tasks import solve_task

    for task in WARMUP_TASKS:
        try:
            solve_task(task)
        except FlexinvError as exc:
            log.warning("worker warm-up task %s/%s refused: %s", task["model"]["name"],
                        task["method"], exc)


#: a task document at least this large gives its parsed form back to the system once
#: handled (``malloc_trim``) [bytes]
TRIM_BYTES = 1 << 20


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.malloc_trim  # noqa: B018  (absent outside glibc, e.g. musl)
    except (OSError, AttributeError):
        return None
    return libc


_LIBC = _libc()


def release_memory() -> None:
    """Return freed heap pages to the system (glibc's ``malloc_trim``; elsewhere nothing):
    parsing a large document leaves many freed small blocks that glibc keeps otherwise."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)


#: ``prctl`` option: the signal a process receives when its parent thread ends (Linux)
_PR_SET_PDEATHSIG = 1
#: poll period of the parent-pid watchdog [s]
_WATCHDOG_PERIOD = 0.5


#: ``prctl`` option: set the calling thread's name, which is the process name (``comm``)
#: when called from the main thread (Linux)
_PR_SET_NAME = 15


def name_process(name: str) -> None:
    """Name this process (``/proc/PID/comm``, what ``ps -o comm`` and ``top`` show) so that
    an operator, and the tests, tell workers and the admission process apart: all of them
    are ``spawn``-ed Python processes with the same command line. Linux only; elsewhere a
    no-op."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(_PR_SET_NAME, name.encode()[:15], 0, 0, 0)
        except (OSError, AttributeError):
            pass  # not glibc/musl: unnamed, which only costs the operator a look


def _die_with_parent(parent: int) -> None:
    """End this process when ``parent`` does, so that no orphan keeps solving.

    On Linux the kernel sends SIGKILL when the parent's spawning thread ends
    (``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread also polls the parent pid
    (it runs between the solver's Python calls).
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
                log.warning("worker: prctl(PR_SET_PDEATHSIG) failed (errno %d)",
                            ctypes.get_errno())
        except (OSError, AttributeError) as exc:  # not glibc/musl: the watchdog only
            log.warning("worker: prctl unavailable (%s); parent-pid watchdog only", exc)
    if os.getppid() != parent:  # the parent ended before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_WATCHDOG_PERIOD)
        os._exit(1)

    threading.Thread(target=watch, name="flexinv-parent-watchdog", daemon=True).start()


def worker_main(conn: Connection, settings_json: str) -> None:
    """Entry point of a worker process: READY, then one reply per request until EOF.

    A request is the JSON object ``{"task": <task document>}``; a reply is ``R`` and the
    result document or ``E`` and the error document. With ``"summary": true`` in the
    request, a result's reply is ``S``, its summary (one line of JSON,
    :func:`flexinv.service.store.summary_of`), a newline and the result document.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when workers end
    settings = json.loads(settings_json)
    name_process("flexinv-worker")
    _die_with_parent(int(settings.get("parent_pid") or os.getppid()))
    logging.basicConfig(level=settings.get("log_level", logging.WARNING),
                        format="%(asctime)s %(levelname)s worker %(process)d %(name)s: "
                               "%(message)s")
    import flexinv.solvers.tasks  # noqa: F401  (models, CasADi: once per process)

    if settings.get("warmup", True):
        _warmup()
    try:
        conn.send_bytes(_READY)
        while True:
            try:
                message = conn.recv_bytes()
            except EOFError:
                return
            if not message:
                return
            reply = _handle(message, settings)
            large = len(message) >= TRIM_BYTES
            del message  # a large task's bytes are not kept while waiting for the next
            if large:
                release_memory()
            conn.send_bytes(reply)
    except (BrokenPipeError, ConnectionResetError, OSError) as exc:
        log.info("worker: parent went away (%s), exiting", exc)


# --------------------------------------------------------------------------- parent side

@dataclass
class Outcome:
    """What a worker answered: the result document (JSON bytes), or an error."""

    data: bytes | None = None
    error: FlexinvError | None = None
    solve_time: float = 0.0
    #: what the results page lists of it (:func:`flexinv.service.store.summary_of`)
    summary: dict[str, Any] | None = None


@dataclass(eq=False)
class Job:
    """One task for the pool. ``future`` receives the :class:`Outcome`.

    ``body`` is the task document as received (validated by the caller); the worker parses
    it again, so the pool keeps only these bytes. ``timeout`` counts from ``enqueued``.
    ``waiters`` holds one predicate per requester, true once that requester has gone; a
    job whose every requester has gone leaves the queue unsolved (an empty list: never).
    """

    rid: str
    model: str
    body: bytes
    timeout: float
    client: str = "local"
    future: Future = field(default_factory=Future)
    enqueued: float = field(default_factory=time.monotonic)
    waiters: list[Callable[[], bool]] = field(default_factory=list)
    #: an idle worker was waiting for it when it was queued: it starts at once and is
    #: not dropped (an HTTP client that half-closes after its request keeps its answer)
    reserved: bool = False

    @property
    def size(self) -> int:
        return len(self.body)

    @property
    def deadline(self) -> float:
        """``time.monotonic()`` past which the job answers ``timeout``."""
        return self.enqueued + self.timeout

    def abandoned(self) -> bool:
        """True once every requester of the job has gone (never for a reserved job)."""
        if self.reserved:
            return False
        waiters = list(self.waiters)
        return bool(waiters) and all(gone() for gone in waiters)

    def message(self) -> bytes:
        body = self.body[len(_BOM):] if self.body.startswith(_BOM) else self.body
        return b'{"summary":true,"task":' + body + b"}"


class _Worker:
    def __init__(self, ctx, settings_json: str, start_timeout: float):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=worker_main, args=(child, settings_json),
                                name="flexinv-worker", daemon=True)
        self.proc.start()
        child.close()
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
    """

    def __init__(self, workers: int, queue_depth: int, settings: dict[str, Any],
                 start_timeout: float = 120.0, client_queue_depth: int | None = None,
                 queue_max_bytes: int | None = None):
        self.n = int(workers)
        self.queue_depth = int(queue_depth)
        self.client_queue_depth = (self.queue_depth if client_queue_depth is None
                                   else int(client_queue_depth))
        self.queue_max_bytes = queue_max_bytes
        self._settings = json.dumps({**settings, "parent_pid": os.getpid()})
        self._start_timeout = float(start_timeout)
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        # client -> its waiting jobs; the first key is served next (round-robin)
        self._queues: OrderedDict[str, deque[Job]] = OrderedDict()
        self._count = 0
        self._bytes = 0
        self._idle = 0
        self._busy_slots = 0
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._sweeper: threading.Thread | None = None
        self._workers: list[_Worker | None] = [None] * self.n
        self._ready = threading.Event()
        self._started = 0
        self.restarts = 0
        self.timeouts = 0
        self.crashes = 0
        self.abandoned = 0
        self.idle_deaths = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for i in range(self.n):
            t = threading.Thread(target=self._slot, args=(i,), name=f"flexinv-slot-{i}",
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
        with self._cond:
            self._closed = True
            pending = [job for q in self._queues.values() for job in q]
            self._queues.clear()
            self._count = self._bytes = 0
            self._cond.notify_all()
        for job in pending:
            _resolve(job, Outcome(error=FlexinvError("busy", "the service is shutting down")))
        for w in list(self._workers):  # unblocks slots waiting on a running task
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
            refusal = self._refusal(job)
            if refusal is None:
                job.reserved = self._count < self._idle
                self._queues.setdefault(job.client, deque()).append(job)
                self._count += 1
                self._bytes += job.size
                self._cond.notify()
        _resolve_abandoned(dropped)
        if refusal is not None:
            raise refusal
        return job.future

    def _refusal(self, job: Job) -> FlexinvError | None:
        if self._count >= self.queue_depth + self._idle:
            return FlexinvError("busy", f"the service queue is full ({self.queue_depth} "
                                        f"tasks waiting for {self.n} workers); retry later",
                                "", {"queue_depth": self.queue_depth})
        mine = len(self._queues.get(job.client, ()))
        if mine >= self.client_queue_depth + self._idle:
            return FlexinvError("busy", f"this client has {mine} tasks waiting, the most "
                                        "one client may queue; retry later", "",
                                {"client_queue_depth": self.client_queue_depth})
        if (self.queue_max_bytes is not None and self._count > 0
                and self._bytes + job.size > self.queue_max_bytes):
            return FlexinvError("busy", f"the queued tasks hold {self._bytes} bytes; this "
                                        f"one's {job.size} would pass the bound of "
                                        f"{self.queue_max_bytes}; retry later", "",
                                {"queue_max_bytes": self.queue_max_bytes})
        return None

    def _drop_abandoned(self) -> list[Job]:
        """Take every waiting job whose requesters have all gone out of the queue (lock
        held); the caller resolves them with :func:`_resolve_abandoned`, lock released."""
        dropped = self._take(Job.abandoned)
        self.abandoned += len(dropped)
        return dropped

    def _take(self, which: Callable[[Job], bool]) -> list[Job]:
        """Take the waiting jobs for which ``which`` is true out of the queue (lock held)."""
        taken = []
        for client in list(self._queues):
            q = self._queues[client]
            out = [job for job in q if which(job)]
            if not out:
                continue
            keep = deque(job for job in q if job not in out)
            if keep:
                self._queues[client] = keep
            else:
                del self._queues[client]
            taken += out
        for job in taken:
            self._count -= 1
            self._bytes -= job.size
        return taken

    def _pop(self) -> Job:
        """The next job, round-robin over the clients (lock held, queue not empty)."""
        client, q = next(iter(self._queues.items()))
        job = q.popleft()
        del self._queues[client]
        if q:
            self._queues[client] = q  # to the back of the line of clients
        self._count -= 1
        self._bytes -= job.size
        return job

    @property
    def depth(self) -> int:
        """Jobs waiting for a worker."""
        return self._count

    @property
    def queued_bytes(self) -> int:
        """Bytes of the task documents waiting for a worker."""
        return self._bytes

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
    def _spawn(self, i: int, replacement: bool = False) -> _Worker | None:
        while True:
            with self._cond:
                if self._closed:
                    return None
            try:
                w = _Worker(self._ctx, self._settings, self._start_timeout)
            except (RuntimeError, OSError) as exc:
                log.error("worker slot %d: %s; retrying", i, exc)
                with self._cond:
                    self._cond.wait(1.0)
                continue
            self._workers[i] = w
            # a replacement is an event operators (and the fault tests) want to see
            log.log(logging.INFO if replacement else logging.DEBUG,
                    "worker slot %d: %sprocess %s ready", i,
                    "replacement " if replacement else "", w.pid)
            return w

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
                    if self._count:
                        job = self._pop()
                        self._busy_slots += 1
                        return job
                    if not w.proc.is_alive():
                        return None
                    self._cond.wait(_WATCH_PERIOD)
            finally:
                self._idle -= 1

    def _slot(self, i: int) -> None:
        w = self._spawn(i)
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
        """Run ``job`` unless its requesters have gone or its time is up."""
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

    def _execute(self, i: int, w: _Worker, job: Job) -> tuple[Outcome, _Worker | None]:
        message = job.message()
        for attempt in (1, 2):
            t0 = time.monotonic()
            left = max(0.0, job.deadline - t0)
            try:
                w.conn.send_bytes(message)
                answered = w.conn.poll(left)
            except OSError as exc:
                log.warning("worker %s: pipe failed (%s)", w.pid, exc)
                answered, data = True, None
            else:
                data = None
            if not answered:
                self.timeouts += 1
                log.warning("task %s exceeded its %.3g s limit; replacing worker %s",
                            job.rid[:12], job.timeout, w.pid)
                w = self._replace(i, w)
                return Outcome(error=_timeout_error(job)), w
            try:
                data = w.conn.recv_bytes()
            except (EOFError, OSError):
                data = None
            elapsed = time.monotonic() - t0
            if data:
                return _parse(data, elapsed), w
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
            if time.monotonic() >= job.deadline:
                self.timeouts += 1
                return Outcome(error=_timeout_error(job)), w
        return Outcome(error=FlexinvError("internal", "the worker solving this task died "
                                                      "twice")), w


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
