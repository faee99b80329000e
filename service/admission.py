"""Admission of a task document: parse, validate, its result id, model and time limit.

Small documents are admitted in the transport's thread. Large ones (at least
``ServiceConfig.validate_process_bytes``) are admitted in a process of their own
(:class:`AdmissionProcess`): parsing a document of megabytes is a single C call that holds
the serve process's interpreter lock for hundreds of milliseconds, and every other
request (a stored answer, a health check) would wait for it. The process gets the raw
bytes and answers with the id, the model's name and the time limit, or an error document;
the parsed document never enters the serve process (the worker parses the bytes again).
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from flexinv.schemas import json_io, model_source
from flexinv.schemas.errors import FlexinvError

__all__ = ["AdmissionLimits", "AdmissionProcess", "admit", "warm_up"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AdmissionLimits:
    """The service limits a task is admitted against (from ``ServiceConfig``)."""

    max_body_bytes: int
    """Largest task document [bytes] (``too_large``)."""
    max_horizon: float
    """Longest horizon [s] (``too_large``)."""
    max_samples: int
    """Most output samples (``too_large``)."""
    task_timeout: float
    """Time limit of a task [s], unless its ``options.timeout`` is shorter."""
    documents: Mapping[str, Mapping[str, Any]] | None = None
    """The model documents served by name (``ServiceConfig.models_dir``)."""


def admit(body: bytes, expect_model: str | None, limits: AdmissionLimits
          ) -> tuple[str, str, float]:
    """Parse and validate a task document.

    Parameters
    ----------
    body : bytes
        The task document as received.
    expect_model : str, optional
        The model the transport's key names; a task for another is ``invalid_task``.
    limits : AdmissionLimits

    Returns
    -------
    (str, str, float)
        The result id, the model's name and the task's time limit [s].

    Raises
    ------
    FlexinvError
        ``invalid_task``, ``unknown_model`` or ``too_large`` naming the field.
    """
    from flexinv.solvers.tasks import identify  # the solvers load CasADi: only when admitting

    doc = json_io.loads(body, max_bytes=limits.max_body_bytes)
    try:
        # a model from a document is not built here but in the worker, under the task's
        # time limit, so that a new document never holds up another request
        task, rid, ref, model = identify(doc, limits.documents)
    except ArithmeticError as exc:  # overrides so large the model cannot be built (1e300)
        raise FlexinvError("invalid_task", f"model parameters out of numerical range: "
                                           f"{type(exc).__name__}: {exc}",
                           "/model/parameters") from exc
    name, key = ref.name, model_source.transport_key(task)
    if expect_model is not None and key != expect_model:
        raise FlexinvError("invalid_task", f"task for model {key!r} sent to the key of "
                                           f"model {expect_model!r}", "/model/name")
    if model is not None:  # a document's model: the worker checks the size
        _check_size(task, model, limits)
    timeout = limits.task_timeout
    opt = task.get("options", {}).get("timeout")
    if opt is not None:
        timeout = min(timeout, float(opt))
    return rid, name, timeout


def _check_size(task: dict[str, Any], model, limits: AdmissionLimits) -> None:
    """The service's caps on an explicit horizon, before the task is queued (an auto
    horizon needs the trajectory, which the worker builds: it checks it there)."""
    from flexinv.solvers.sample_grid import check_size, result_bytes_per_sample

    if task.get("horizon", "auto") == "auto":
        return
    check_size(task["horizon"], float(task["sample_time"]), (0.0, 0.0),
               result_bytes_per_sample(model.n_q, model.n_u, model.n_c, model.n_r),
               limits.max_horizon, limits.max_samples)


# ------------------------------------------------------------------ the admission process

def _watch_parent(parent: int) -> None:
    """Initializer of the admission process: name it, and end it with the serve process."""
    from flexinv.service.worker_process import exit_with_parent, name_process

    name_process("flexinv-admit")
    exit_with_parent(parent, "flexinv-admission-watchdog")


def _admit_in_process(body: bytes, expect_model: str | None, limits: AdmissionLimits
                      ) -> tuple:
    """:func:`admit` in the admission process; its answer is plain data (an error as its
    error document), never a pickled exception of ours."""
    try:
        return ("ok", *admit(body, expect_model, limits))
    except FlexinvError as exc:
        return ("error", exc.to_document())
    except Exception as exc:  # a bug must not end the admission process: report it
        log.exception("admission: unexpected error")
        return ("error", FlexinvError("internal", f"unexpected {type(exc).__name__} while "
                                                  f"admitting a task: {exc}").to_document())


def warm_up(limits: AdmissionLimits) -> bool:
    """Load the solvers and build the built-in models once by admitting the workers'
    warm-up tasks, so that the first task is admitted at once (in the serve process, and in
    the admission process for the first large one); a refused one is logged."""
    from flexinv.service.worker_process import WARMUP_TASKS

    for task in WARMUP_TASKS:
        try:
            admit(json_io.dumps(task), None, limits)
        except FlexinvError as exc:
            log.info("admission warm-up task %s/%s refused: %s", task["model"]["name"],
                     task["method"], exc)
    return True


def _ready(limits: AdmissionLimits) -> bool:
    return True


class AdmissionProcess:
    """One spawned process that admits large task documents (see the module docstring).

    Parameters
    ----------
    limits : AdmissionLimits
    """

    def __init__(self, limits: AdmissionLimits):
        self.limits = limits
        self._executor: cf.ProcessPoolExecutor | None = None
        self._closed = False
        self._lock = threading.Lock()

    def start(self, warm: bool = True) -> None:
        """Spawn the process and, with ``warm``, let it load the solvers in the background
        (a task that comes first waits for that). Does nothing if it runs already or
        :meth:`close` was called."""
        with self._lock:
            self._start(warm)

    def _start(self, warm: bool) -> cf.ProcessPoolExecutor | None:
        if self._executor is None and not self._closed:
            self._executor = self._spawn()
            self._executor.submit(warm_up if warm else _ready, self.limits)
        return self._executor

    def _spawn(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(max_workers=1,
                                      mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_watch_parent, initargs=(os.getpid(),))

    def admit(self, body: bytes, expect_model: str | None, timeout: float
              ) -> tuple[str, str, float]:
        """:func:`admit` in the admission process, waiting at most ``timeout`` [s].

        Raises
        ------
        FlexinvError
            As :func:`admit`; ``timeout`` past the wait; ``internal`` if the process died
            (it is replaced for the next task).
        """
        with self._lock:  # not started yet: this task starts it, and waits for its imports
            executor = self._start(warm=False)
        if executor is None:
            raise FlexinvError("busy", "the service is shutting down")
        try:
            answer = executor.submit(_admit_in_process, bytes(body), expect_model,
                                     self.limits).result(timeout=timeout)
        except cf.TimeoutError as exc:
            raise FlexinvError("timeout", f"admitting the task took more than {timeout:g} s",
                               "") from exc
        except cf.process.BrokenProcessPool as exc:
            log.error("admission process died; starting a new one")
            with self._lock:
                if self._executor is executor:
                    self._executor = self._spawn()
            raise FlexinvError("internal", "the admission process died while admitting "
                                           "the task", "") from exc
        if answer[0] == "ok":
            return answer[1], answer[2], float(answer[3])
        err = answer[1]["error"]
        raise FlexinvError(err["code"], err["message"], err.get("path", ""),
                           err.get("details"))

    def close(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
            self._closed = True
        if executor is not None:
            executor.shutdown(wait=False, cancel_futures=True)
