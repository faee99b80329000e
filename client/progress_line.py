"""One progress line on stderr for long solves, in this process or on the service.

``flexinv solve`` installs a :class:`ProgressLine` as the solvers' progress sink
(:mod:`flexinv.solvers.progress`); ``flexinv submit`` feeds it the progress documents the
service publishes (:meth:`ProgressLine.show`). Nothing is drawn during the first
``delay`` seconds, so quick solves print nothing. On a terminal the line is redrawn in
place (at most every ``redraw`` seconds); elsewhere (a log file, a pipe) one line is
written every ``period`` seconds, so that a long solve does not flood the log. Notes (the
first compile of the solvers' functions) are written once each, on a line of their own.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Any, TextIO

from flexinv.solvers.progress import Progress, ProgressSink

__all__ = ["ProgressLine", "describe"]


def describe(doc: dict[str, Any]) -> str:
    """The words of a progress document (``Progress.to_document`` or the service's)."""
    state = doc.get("state")
    if state == "queued":
        return f"queued on the service ({doc.get('queued', 0):.1f} s)"
    parts = []
    if doc.get("stage"):
        parts.append(f"{doc['stage']} iteration {doc.get('iteration', 0)}")
    if doc.get("infeasibility") is not None:
        parts.append(f"infeasibility {doc['infeasibility']:.2e}")
    if doc.get("objective") is not None:
        parts.append(f"objective {doc['objective']:.6g}")
    text = ", ".join(parts) or "solving"
    return f"{'running on the service: ' if state == 'running' else ''}{text}"


class ProgressLine(ProgressSink):
    """The progress line (see the module docstring).

    Parameters
    ----------
    stream : file, optional
        Where to write (default ``sys.stderr``).
    delay : float
        Seconds of a solve before anything is drawn [s].
    period : float
        Seconds between two lines when ``stream`` is not a terminal [s].
    redraw : float
        Seconds between two redraws on a terminal [s].
    label : str
        What the line starts with.
    quiet : bool
        Draw nothing at all (``-q``).
    """

    def __init__(self, stream: TextIO | None = None, delay: float = 1.0, period: float = 5.0,
                 redraw: float = 0.1, label: str = "flexinv", quiet: bool = False):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.delay, self.period, self.redraw, self.label = delay, period, redraw, label
        self.start = time.monotonic()
        self._last = -float("inf")
        self._drawn = False
        self._notes: set[str] = set()
        self._lock = threading.Lock()
        #: lines written (for tests and summaries)
        self.lines = 0

    def update(self, progress: Progress) -> None:
        self.show(progress.to_document())

    def show(self, doc: dict[str, Any]) -> None:
        """Draw the state ``doc`` (if the delay and the period allow)."""
        now = time.monotonic()
        if self.quiet or now - self.start < self.delay:
            return
        with self._lock:
            if now - self._last < (self.redraw if self.tty else self.period):
                return
            self._last = now
            text = f"{self.label}: {describe(doc)} ({now - self.start:.1f} s)"
            if self.tty:
                self.stream.write("\r" + text + "\x1b[K")
                self._drawn = True
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
            self.lines += 1

    def note(self, message: str) -> None:
        with self._lock:
            if self.quiet or message in self._notes:
                return
            self._notes.add(message)
            self._clear()
            self.stream.write(f"{self.label}: {message}\n")
            self.stream.flush()

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self._drawn = False

    def close(self) -> None:
        """End the line on a terminal (the last state stays visible)."""
        with self._lock:
            if self._drawn:
                self.stream.write("\n")
                self.stream.flush()
                self._drawn = False

    def __enter__(self) -> ProgressLine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
