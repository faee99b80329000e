"""Progress of a running solve, and a cooperative stop, without I/O in the solvers.

The iterative solvers call :func:`report` once per iteration: Newton on the collocation
equations (``solvers/newton.py``), IPOPT through its iteration callback and the condensed
SQP (the optimal inversion, ``solvers/optimal_inversion.py``, ``solvers/ocp_sqp.py``) and
the duration search of ``solvers/time_scaling.py``; long steps inside an iteration call
:func:`checkpoint`. A front end that wants to see them installs a :class:`ProgressSink`
for the calls it makes (:func:`reporting`, a context variable, so other threads and the
callers that install none are unaffected): ``flexinv solve`` draws one progress line on
stderr, a service worker sends the progress to the service, which publishes it.

A sink may raise :class:`Cancelled` from :meth:`ProgressSink.update` or
:meth:`ProgressSink.check`: the solve ends there, with that exception (IPOPT is asked to
stop through its callback and the exception is raised once it has returned). A solve
without a sink runs exactly as before.

:func:`note` tells the user about a wait that is not an iteration (the first compile of
the solvers' functions): the sink shows it, and without a sink it is logged.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Cancelled", "Progress", "ProgressSink", "active", "checkpoint", "note", "report",
           "reporting"]

log = logging.getLogger(__name__)


class Cancelled(Exception):  # noqa: N818 (it is an event, not an error of the solve)
    """The front end asked the running solve to stop (its sink raised it)."""


@dataclass(frozen=True)
class Progress:
    """One iteration of a running solve.

    Attributes
    ----------
    stage : str
        Which loop: ``newton`` (the collocation equations of the exact inversion),
        ``ipopt`` or ``sqp`` (the optimal inversion's NLP), ``duration`` (the search of
        the minimal duration, one solve per iteration).
    iteration : int
        Iterations of that loop so far.
    infeasibility : float or None
        The largest residual the loop drives to zero: the inf-norm of the collocation
        residual (``newton``), the largest constraint violation (``ipopt``, ``sqp``), the
        largest relative limit excess of the last duration tried (``duration``); None if
        not known.
    objective : float or None
        The NLP objective, where there is one.
    time : float
        ``time.monotonic()`` of the report [s].
    """

    stage: str
    iteration: int
    infeasibility: float | None = None
    objective: float | None = None
    time: float = field(default_factory=time.monotonic)

    def to_document(self) -> dict[str, Any]:
        """A JSON-ready dict (a value that is not finite becomes None)."""
        def finite(v: float | None) -> float | None:
            return float(v) if v is not None and math.isfinite(v) else None

        return {"stage": self.stage, "iteration": int(self.iteration),
                "infeasibility": finite(self.infeasibility),
                "objective": finite(self.objective)}


class ProgressSink:
    """What a front end installs with :func:`reporting`; every method may be overridden.

    ``update`` and ``check`` may raise :class:`Cancelled` to stop the solve.
    """

    def update(self, progress: Progress) -> None:
        """A new iteration."""

    def check(self) -> None:
        """A point inside an iteration where the solve can stop."""

    def note(self, message: str) -> None:
        """A wait that is not an iteration, in words."""
        log.info("%s", message)


_sink: contextvars.ContextVar[ProgressSink | None] = contextvars.ContextVar(
    "flexinv_progress_sink", default=None)


@contextlib.contextmanager
def reporting(sink: ProgressSink) -> Iterator[ProgressSink]:
    """Send the progress of the solves run inside the block (this context) to ``sink``."""
    token = _sink.set(sink)
    try:
        yield sink
    finally:
        _sink.reset(token)


def report(stage: str, iteration: int, infeasibility: float | None = None,
           objective: float | None = None) -> None:
    """One iteration of ``stage`` (see :class:`Progress`); may raise :class:`Cancelled`."""
    sink = _sink.get()
    if sink is not None:
        sink.update(Progress(stage, int(iteration), infeasibility, objective))


def active() -> bool:
    """True inside :func:`reporting` (a solver may skip the work of a report otherwise)."""
    return _sink.get() is not None


def checkpoint() -> None:
    """A point where the running solve may stop; may raise :class:`Cancelled`."""
    sink = _sink.get()
    if sink is not None:
        sink.check()


def note(message: str) -> None:
    """Tell the user about a wait (the sink shows it; without one it is logged)."""
    sink = _sink.get()
    if sink is None:
        log.info("%s", message)
    else:
        sink.note(message)
