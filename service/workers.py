"""Worker processes that solve tasks, and the pool that feeds them.

Each worker is a ``spawn``-ed process (never a fork of a process holding a Zenoh session)
that imports :mod:`flexinv.solvers` once, warms its models and CasADi functions up, then
solves one task at a time. Parent and worker talk over a pipe with plain bytes (JSON in,
JSON out), never pickles of our own objects.

The pool has one *slot* thread per worker. A slot takes the next job from a bounded queue,
sends it to its worker and waits at most the job's timeout; past it the worker is killed
and replaced and the job answers ``timeout``. A worker that dies mid-task is replaced and
the job retried once; a second death answers ``internal``. A full queue answers ``busy``.
"""

from __future__ import annotations

import collections
import json
import logging
import multiprocessing
import signal
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

from flexinv.schemas.errors import FlexinvError

__all__ = ["Job", "Outcome", "WorkerPool", "worker_main"]

log = logging.getLogger(__name__)

_READY = b"READY"
_OK, _ERR = b"R", b"E"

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
    from flexinv.solvers.sample_grid import REST_MARGIN
    from flexinv.solvers.tasks import model_for, solve_task
    from flexinv.solvers.trajectories import trajectory_from_document

    task = job["task"]
    if task.get("horizon", "auto") == "auto":
        # the motion's extent plus the rest margins is a lower bound of the auto horizon
        traj = trajectory_from_document(task["trajectory"], model_for(task).n_r)
        t_a, t_b = traj.t_motion
        span = float(t_b - t_a) + 2 * REST_MARGIN
        if span > settings["max_horizon"]:
            raise _too_large("horizon", span, settings["max_horizon"], "/trajectory")
        # refuse a sample count that would not fit in memory before building its grid
        samples = span / float(task.get("sample_time", 5e-4)) + 1
        if samples > settings["max_samples"]:
            raise _too_large("samples", samples, settings["max_samples"], "/sample_time")
    solved = solve_task(task)
    res = solved.result
    if not res.success:
        raise FlexinvError("solver_failed", f"{res.method}: {res.message}", "",
                           {"status": int(res.status), "method": res.method})
    if len(res.t) > settings["max_samples"]:
        raise _too_large("samples", len(res.t), settings["max_samples"], "/horizon")
    return _OK + json_io.dumps(solved.document())


def _handle(message: bytes, settings: dict[str, Any]) -> bytes:
    try:
        return _solve(json.loads(message), settings)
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


def worker_main(conn: Connection, settings_json: str) -> None:
    """Entry point of a worker process: READY, then one reply per request until EOF."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when workers end
    settings = json.loads(settings_json)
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
            conn.send_bytes(_handle(message, settings))
    except (BrokenPipeError, ConnectionResetError, OSError) as exc:
        log.info("worker: parent went away (%s), exiting", exc)


# --------------------------------------------------------------------------- parent side

@dataclass
class Outcome:
    """What a worker answered: the result document (JSON bytes), or an error."""

    data: bytes | None = None
    error: FlexinvError | None = None
    solve_time: float = 0.0


@dataclass
class Job:
    """One task for the pool. ``future`` receives the :class:`Outcome`."""

    rid: str
    model: str
    task: dict[str, Any]
    timeout: float
    future: Future = field(default_factory=Future)
    enqueued: float = field(default_factory=time.monotonic)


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


class WorkerPool:
    """``n`` worker processes behind a bounded queue.

    Parameters
    ----------
    workers : int
        Number of worker processes (and slot threads).
    queue_depth : int
        Jobs that may wait for a worker; past it :meth:`submit` raises ``busy``.
    settings : dict
        Passed to each worker as JSON: ``max_horizon``, ``max_samples``, ``warmup``,
        ``log_level``.
    start_timeout : float
        Longest a worker may take to start [s].
    """

    def __init__(self, workers: int, queue_depth: int, settings: dict[str, Any],
                 start_timeout: float = 120.0):
        self.n = int(workers)
        self.queue_depth = int(queue_depth)
        self._settings = json.dumps(settings)
        self._start_timeout = float(start_timeout)
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        self._waiting: collections.deque[Job] = collections.deque()
        self._idle = 0
        self._busy_slots = 0
        self._closed = False
        self._threads: list[threading.Thread] = []
        self._workers: list[_Worker | None] = [None] * self.n
        self._ready = threading.Event()
        self._started = 0
        self.restarts = 0
        self.timeouts = 0
        self.crashes = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for i in range(self.n):
            t = threading.Thread(target=self._slot, args=(i,), name=f"flexinv-slot-{i}",
                                 daemon=True)
            t.start()
            self._threads.append(t)

    def wait_ready(self, timeout: float) -> bool:
        """Wait until every worker has started once (True) or ``timeout`` passed."""
        return self._ready.wait(timeout)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            pending = list(self._waiting)
            self._waiting.clear()
            self._cond.notify_all()
        for job in pending:
            _resolve(job, Outcome(error=FlexinvError("busy", "the service is shutting down")))
        for w in list(self._workers):  # unblocks slots waiting on a running task
            if w is not None and w.proc.is_alive():
                w.proc.kill()
        for t in self._threads:
            t.join(10.0)
        for i, w in enumerate(self._workers):
            if w is not None:
                w.stop()
                self._workers[i] = None

    # ------------------------------------------------------------------ queue
    def submit(self, job: Job) -> Future:
        """Queue ``job``; raises ``busy`` when the queue is full or the pool is closed."""
        with self._cond:
            if self._closed:
                raise FlexinvError("busy", "the service is shutting down")
            if len(self._waiting) >= self.queue_depth + self._idle:
                raise FlexinvError("busy", f"the service queue is full ({self.queue_depth} "
                                           f"tasks waiting for {self.n} workers); retry later",
                                   "", {"queue_depth": self.queue_depth})
            self._waiting.append(job)
            self._cond.notify()
        return job.future

    @property
    def depth(self) -> int:
        """Jobs waiting for a worker."""
        return len(self._waiting)

    @property
    def running(self) -> int:
        """Jobs being solved."""
        return self._busy_slots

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

    def _slot(self, i: int) -> None:
        w = self._spawn(i)
        self._mark_started()
        while w is not None:
            with self._cond:
                self._idle += 1
                while not self._waiting and not self._closed:
                    self._cond.wait()
                self._idle -= 1
                if self._closed:
                    return
                job = self._waiting.popleft()
                self._busy_slots += 1
            try:
                outcome, w = self._execute(i, w, job)
            finally:
                with self._cond:
                    self._busy_slots -= 1
            _resolve(job, outcome)

    def _replace(self, i: int, w: _Worker) -> _Worker | None:
        w.kill()
        self._workers[i] = None
        self.restarts += 1
        return self._spawn(i, replacement=True)

    def _execute(self, i: int, w: _Worker, job: Job) -> tuple[Outcome, _Worker | None]:
        message = json.dumps({"task": job.task, "id": job.rid}).encode("utf-8")
        for attempt in (1, 2):
            t0 = time.monotonic()
            try:
                w.conn.send_bytes(message)
                answered = w.conn.poll(job.timeout)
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
                return Outcome(error=FlexinvError(
                    "timeout", f"the task exceeded its time limit of {job.timeout:.6g} s",
                    "", {"timeout": job.timeout})), w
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
        return Outcome(error=FlexinvError("internal", "the worker solving this task died "
                                                      "twice")), w


def _parse(data: bytes, elapsed: float) -> Outcome:
    tag, body = data[:1], data[1:]
    if tag == _OK:
        return Outcome(data=body, solve_time=elapsed)
    if tag == _ERR:
        try:
            err = json.loads(body)["error"]
            return Outcome(error=FlexinvError(err["code"], err["message"], err.get("path", ""),
                                              err.get("details")), solve_time=elapsed)
        except (ValueError, KeyError, TypeError) as exc:
            return Outcome(error=FlexinvError("internal", f"unreadable worker error ({exc})"))
    return Outcome(error=FlexinvError("internal", f"unknown worker reply tag {tag!r}"))


def _resolve(job: Job, outcome: Outcome) -> None:
    if not job.future.done():
        job.future.set_result(outcome)
