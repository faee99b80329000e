"""The worker process: the side of a pool's worker that solves (``service/workers.py`` is
the side that feeds it).

A worker is a ``spawn``-ed process that imports :mod:`flexinv.solvers` once, says
``READY`` and then answers one request at a time over its pipe, plain bytes both ways,
never pickles: a request is the JSON object ``{"task": <task document>}``; the reply is
``R`` and the result document or ``E`` and the error document, after any number of ``P``
messages (a progress document of :mod:`flexinv.solvers.progress`, at most every
:data:`PROGRESS_PERIOD`) and ``C`` messages (its counters). While no request waits, it
warms its models and CasADi functions up, one short task at a time (:data:`WARMUP_TASKS`),
then the served model documents (:func:`warm_document`), saying so with a ``C`` message
for each document: a request that comes meanwhile waits for one warm-up task at most,
never for the whole warm-up. Its progress
sink checks a shared stop number at every report, so that a cancelled solve ends there
and is answered ``cancelled``. It ends with its parent (``PR_SET_PDEATHSIG`` on Linux, a
parent-pid watchdog everywhere) and names itself ``flexinv-worker``.
"""

from __future__ import annotations

import ctypes
import json
import logging
import math
import os
import select
import signal
import sys
import threading
from multiprocessing.connection import Connection
from typing import Any

from flexinv.schemas.errors import FlexinvError
from flexinv.service.store import summary_of
from flexinv.solvers import progress
from flexinv.solvers.progress import Cancelled, Progress, ProgressSink

__all__ = ["TRIM_BYTES", "WARMUP_TASKS", "cancelled_error", "name_process", "release_memory",
           "warm_document", "worker_main"]

log = logging.getLogger(__name__)

_READY = b"READY"
_OK, _ERR, _PROGRESS = b"R", b"E", b"P"
#: a worker's counters, a JSON object: ``document_builds`` (models its cache has built from
#: model documents, sent when it changed) and, once it has warmed a served document up,
#: ``warmed`` (its name), or once it has solved one of :data:`WARMUP_TASKS`,
#: ``warmup_task`` (``model/method``); once it has finished (or skipped) its warm-ups,
#: ``warm`` (true)
_COUNTERS = b"C"
#: a reply carrying the results page's summary line before the result document
_SUMMARY = b"S"
#: least time between two progress messages of a worker [s]
PROGRESS_PERIOD = 0.25
#: bytes a job's envelope adds to its task document (``{"summary":true,"task":`` and ``}``)
_ENVELOPE = 32
#: short tasks solved by a fresh worker so that its first real request is warm
WARMUP_TASKS: tuple[dict[str, Any], ...] = tuple(
    {"schema": "flexinv.task/1", "model": {"name": name}, "method": method,
     "trajectory": {"kind": "line", "start": start, "end": end, "t_start": 0.1,
                    "duration": 0.2},
     "horizon": "auto", "sample_time": 0.002}
    for name, start, end in (("cart_flexible_beam", [0.0], [0.01]),
                             ("flexible_parallel_robot", [0.0, -0.55], [0.01, -0.54]))
    for method in ("rigid", "exact"))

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
                        max_samples=settings["max_samples"],
                        documents=settings.get("documents"), files=False)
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


class _WorkerProgress(ProgressSink):
    """The sink of one job in a worker: progress to the parent, the cancel flag checked."""

    def __init__(self, conn: Connection, stop: Any, number: int):
        self.conn, self.stop, self.number = conn, stop, number
        self.last = -math.inf

    def check(self) -> None:
        if self.stop is not None and self.stop.value == self.number:
            raise Cancelled("the task was cancelled while it ran")

    def update(self, p: Progress) -> None:
        self.check()
        if p.time - self.last >= PROGRESS_PERIOD:
            self.last = p.time
            self.conn.send_bytes(_PROGRESS + json.dumps(p.to_document()).encode())


def cancelled_error(when: str) -> FlexinvError:
    """The answer of a cancelled task's requesters."""
    return FlexinvError("cancelled", f"the task was cancelled by its submitter {when}")


def _handle(message: bytes, settings: dict[str, Any], sink: ProgressSink | None = None
            ) -> bytes:
    from flexinv.schemas import json_io

    try:
        limit = int(settings.get("max_body_bytes", 16 * 1024 * 1024)) + _ENVELOPE
        job = json_io.loads(message, max_bytes=limit, max_depth=json_io.MAX_DEPTH + 1)
        with progress.reporting(sink or ProgressSink()):
            return _solve(job, settings)
    except Cancelled:
        return _error_bytes(cancelled_error("while it ran"))
    except FlexinvError as exc:
        return _error_bytes(exc)
    except Exception as exc:  # a solver bug must not end the worker: report it as internal
        log.exception("worker: unexpected error while solving")
        return _error_bytes(FlexinvError("internal", f"unexpected {type(exc).__name__} in "
                                         f"the solver: {exc}"))


def _warm_task(task: dict[str, Any]) -> None:
    from flexinv.solvers.tasks import solve_task

    try:
        solve_task(task)
    except FlexinvError as exc:
        log.warning("worker warm-up task %s/%s refused: %s", task["model"]["name"],
                    task["method"], exc)


def _warm_positions(model) -> list[list[float]]:
    """End-effector positions [m] to warm a model up at: the output of its mechanism's home
    pose (elastic coordinates zero), then the built-ins' warm-up starts of its output
    size."""
    import numpy as np

    out = []
    home = ((model.document or {}).get("mechanism") or {}).get("home")
    if isinstance(home, dict):
        try:
            q = np.array([float(model.parameters[v]) if isinstance(v, str) else float(v)
                          for v in (home.get(name, 0.0) for name in model.q_names)])
            out.append(np.array(model.r(q, 1.0), dtype=float).ravel().tolist())
        except (KeyError, TypeError, ValueError):
            pass  # a home value this does not read: the built-ins' positions only
    out += [task["trajectory"]["start"] for task in WARMUP_TASKS
            if len(task["trajectory"]["start"]) == model.n_r]
    return out


def warm_document(name: str, documents: dict[str, Any]) -> bool:
    """Warm the served model document ``name`` up: build its model (into the cache
    :data:`flexinv.solvers.tasks.MODELS`, under the key of a task that names it without
    overrides) and solve a short rest task by ``rigid`` and by ``exact`` at the first of
    its warm-up positions where the rest pose is solved, so that the solvers' functions of
    the model are built and their compilation begun before a request needs them.

    Returns
    -------
    bool
        True when the warm-up tasks were solved; False when no position served (logged; the
        model is built all the same) or the document is refused (logged).
    """
    from flexinv.solvers.tasks import model_for, solve_task

    try:
        model = model_for({"model": {"name": name}}, documents)
    except FlexinvError as exc:
        log.warning("worker: served model %s not warmed up: %s", name, exc)
        return False
    for position in _warm_positions(model):
        tasks = [{"schema": "flexinv.task/1", "model": {"name": name}, "method": method,
                  "trajectory": {"kind": "rest", "position": position},
                  "horizon": [0.0, 0.1], "sample_time": 0.002} for method in ("rigid", "exact")]
        try:
            for task in tasks:
                solve_task(task, documents=documents, files=False)
        except FlexinvError as exc:
            log.info("worker: warm-up of %s at %s refused: %s", name, position, exc)
            continue
        return True
    log.warning("worker: served model %s built, but no warm-up position of it solved", name)
    return False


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
#: poll period of the parent-pid watchdog where a pidfd is unavailable [s]
_WATCHDOG_PERIOD = 0.5
#: whether this process has logged that its watchdog polls (once)
_polling_logged = False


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


def exit_with_parent(parent: int, name: str) -> threading.Thread:
    """End this process (``os._exit(1)``) as soon as ``parent``, its parent, exits: a daemon
    thread named ``name`` waits for that; the thread is returned.

    On Linux (5.3 on) the thread blocks in ``poll`` on a pidfd of the parent
    (``os.pidfd_open``), which becomes readable when the parent exits: it wakes then and
    only then. Where that is unavailable (another system, an older kernel, a seccomp
    filter that refuses the call) it falls back to comparing ``os.getppid()`` with
    ``parent`` every ``_WATCHDOG_PERIOD`` seconds, which is logged once. A parent already
    gone when this is called ends the process at once.
    """
    global _polling_logged
    pidfd = None
    try:
        pidfd = os.pidfd_open(parent)
    except ProcessLookupError:
        os._exit(1)
    except (OSError, AttributeError) as exc:
        if not _polling_logged:
            _polling_logged = True
            log.warning("no pidfd of the parent process (%s): its watchdog polls every "
                        "%g s", exc, _WATCHDOG_PERIOD)
    # checked after the pidfd is open: a parent alive now was alive when it was opened, so
    # the pidfd is the parent's, not a later process's under a reused pid
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        if pidfd is not None:
            waiter = select.poll()
            waiter.register(pidfd, select.POLLIN)
            waiter.poll()  # no timeout: until the parent has exited
        else:
            tick = threading.Event()  # never set: each wait is one poll period
            while os.getppid() == parent:
                tick.wait(_WATCHDOG_PERIOD)
        os._exit(1)

    thread = threading.Thread(target=watch, name=name, daemon=True)
    thread.start()
    return thread


def _die_with_parent(parent: int) -> None:
    """End this process when ``parent`` does, so that no orphan keeps solving.

    On Linux the kernel sends SIGKILL when the parent's spawning thread ends
    (``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread also waits for the parent to
    exit (:func:`exit_with_parent`: a pidfd, or a poll of the parent pid; it runs between
    the solver's Python calls).
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
                log.warning("worker: prctl(PR_SET_PDEATHSIG) failed (errno %d)",
                            ctypes.get_errno())
        except (OSError, AttributeError) as exc:  # not glibc/musl: the watchdog only
            log.warning("worker: prctl unavailable (%s); parent watchdog only", exc)
    exit_with_parent(parent, "flexinv-parent-watchdog")


def worker_main(conn: Connection, settings_json: str, stop: Any = None) -> None:
    """Entry point of a worker process: READY, then one reply per request until EOF.

    A request is the JSON object ``{"task": <task document>}``; a reply is ``R`` and the
    result document or ``E`` and the error document, after any number of ``P`` messages
    (a progress document). ``stop`` is a shared integer: the number (from 1) of the
    request to stop (None: no cancel).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when workers end
    settings = json.loads(settings_json)
    if "stage_threads" in settings:  # this worker's share of the CPUs (WorkerPool)
        os.environ["FLEXINV_THREADS"] = str(int(settings["stage_threads"]))
    name_process("flexinv-worker")
    _die_with_parent(int(settings.get("parent_pid") or os.getppid()))
    logging.basicConfig(level=settings.get("log_level", logging.WARNING),
                        format="%(asctime)s %(levelname)s worker %(process)d %(name)s: "
                               "%(message)s")
    import flexinv.solvers.inversion  # the solvers (CasADi, SciPy): once per process
    import flexinv.solvers.tasks

    flexinv.solvers.tasks.MODELS.resize(int(settings.get("model_cache_size", 32)))

    documents = settings.get("documents") or {}
    # the built-in warm-up tasks, then the served documents by name
    to_warm: list[dict[str, Any] | str] = (
        [*WARMUP_TASKS, *sorted(documents)] if settings.get("warmup", True) else [])
    models = flexinv.solvers.tasks.MODELS
    said = models.document_builds  # the count the parent knows
    warm_said = False
    try:
        conn.send_bytes(_READY)
        number = 0
        while True:
            while to_warm and not conn.poll(0):  # warm-ups, while no request waits
                name = to_warm.pop(0)
                if isinstance(name, dict):
                    _warm_task(name)
                    said = models.document_builds
                    conn.send_bytes(_COUNTERS + json.dumps({
                        "document_builds": said,
                        "warmup_task": f"{name['model']['name']}/{name['method']}"}).encode())
                    continue
                warm_document(name, documents)
                said = models.document_builds
                conn.send_bytes(_COUNTERS + json.dumps({"document_builds": said,
                                                        "warmed": name}).encode())
            if not to_warm and not warm_said:  # once: the parent may start what waited
                warm_said = True
                conn.send_bytes(_COUNTERS + json.dumps({"document_builds": said,
                                                        "warm": True}).encode())
            try:
                message = conn.recv_bytes()
            except EOFError:
                return
            if not message:
                return
            number += 1
            reply = _handle(message, settings, _WorkerProgress(conn, stop, number))
            large = len(message) >= TRIM_BYTES
            del message  # a large task's bytes are not kept while waiting for the next
            if large:
                release_memory()
            if models.document_builds != said:  # before the reply: known when it is out
                said = models.document_builds
                conn.send_bytes(_COUNTERS + json.dumps({"document_builds": said}).encode())
            conn.send_bytes(reply)
    except (BrokenPipeError, ConnectionResetError, OSError) as exc:
        log.info("worker: parent went away (%s), exiting", exc)
