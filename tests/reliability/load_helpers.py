"""Helpers of the load test: memory of a process tree from /proc, percentiles, the
Prometheus text of ``/metrics``, and the recorded outcome of every request."""

from __future__ import annotations

import math
import os
import re
import socket
import threading
import time
from dataclasses import dataclass, field

__all__ = ["Outcome", "RssSampler", "descendants", "parse_metrics", "percentile",
           "rss_bytes", "samples_task", "tree_rss_bytes"]


def descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (children of all its threads, recursively)."""
    out: list[int] = []
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except OSError:  # the process ended meanwhile
            continue
        for tid in tasks:
            try:
                with open(f"/proc/{p}/task/{tid}/children", encoding="ascii") as fh:
                    kids = [int(c) for c in fh.read().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return sorted(set(out))


def rss_bytes(pid: int) -> int:
    """Resident set size of one process [bytes] (VmRSS of /proc/<pid>/status; 0 if gone)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def tree_rss_bytes(pid: int) -> dict[int, int]:
    """VmRSS [bytes] of ``pid`` and of each of its live descendants, by process id."""
    return {p: rss_bytes(p) for p in [pid, *descendants(pid)]}


@dataclass
class RssSampler:
    """Samples the RSS of a process tree on its own thread (context manager).

    Attributes
    ----------
    samples : list of (float, int, dict)
        (``time.monotonic()`` [s], RSS of the whole tree [bytes], RSS of each process of
        the tree by process id [bytes]).
    """

    pid: int
    interval: float = 1.0
    samples: list[tuple[float, int, dict[int, int]]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def _run(self) -> None:
        while True:
            per_process = tree_rss_bytes(self.pid)
            self.samples.append((time.monotonic(), sum(per_process.values()), per_process))
            if self._stop.wait(self.interval):
                return

    def __enter__(self) -> RssSampler:
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10.0)

    def at(self, t: float) -> tuple[int, dict[int, int]]:
        """(RSS of the tree, RSS by process) [bytes] of the last sample taken at or before
        ``t`` (monotonic [s])."""
        before = [(rss, per) for ts, rss, per in self.samples if ts <= t]
        if not before:
            raise ValueError("no RSS sample before the given time")
        return before[-1]


def percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile (0..100) by the nearest-rank method (NaN when empty)."""
    if not values:
        return math.nan
    ordered = sorted(values)
    rank = max(1, math.ceil(q / 100.0 * len(ordered)))
    return ordered[rank - 1]


_SAMPLE = re.compile(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})?\s+(\S+)$")
_LABEL = re.compile(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\]|\\.)*)"')


def parse_metrics(text: str) -> dict[tuple[str, frozenset], float]:
    """The samples of a Prometheus text exposition: (name, frozenset of label pairs) ->
    value. Raises ``ValueError`` on a line that is neither a comment nor a sample."""
    out: dict[tuple[str, frozenset], float] = {}
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        m = _SAMPLE.match(line)
        if m is None:
            raise ValueError(f"not a Prometheus sample line: {line!r}")
        labels = frozenset(_LABEL.findall(m.group(2) or ""))
        out[(m.group(1), labels)] = float(m.group(3))
    return out


@dataclass
class Outcome:
    """One request of the load: what was asked, how it went.

    Attributes
    ----------
    transport : str
        "zenoh" or "http".
    kind : str
        "stored" (a task of the warm-up set, answered from the store) or "new" (unique).
    start : float
        ``time.monotonic()`` when the request was sent [s].
    latency : float
        Send to reply received [s] (client-side checks excluded).
    error : str or None
        What went wrong (None: the reply was valid and matched its expectation).
    key : int
        Index of the stored task, or serial number of the new task.
    """

    transport: str
    kind: str
    start: float
    latency: float
    error: str | None
    key: int


def samples_task(size: int, seed: int = 0, increasing: bool = True) -> bytes:
    """A robot task on a sampled trajectory whose document has about ``size`` bytes (within
    a few hundred), distinct per ``seed``; ``increasing=False`` makes the last sample time
    repeat the one before, so that the task is refused only at the end of its validation.
    The samples span far more than the service's longest horizon: a worker refuses it
    (``too_large``) right after parsing it."""
    import numpy as np

    from flexinv.schemas import json_io

    def document(n: int) -> bytes:
        t = np.round(np.arange(n) * 5e-4, 4)
        if not increasing:
            t[-1] = t[-2]
        phase = 2 * np.pi * t / 7.0 + 0.001 * seed
        r = np.column_stack([np.round(0.1 + 0.05 * np.sin(phase), 6),
                             np.round(-0.5 + 0.05 * np.cos(phase), 6)])
        return json_io.dumps({"schema": "flexinv.task/1",
                            "model": {"name": "flexible_parallel_robot"}, "method": "rigid",
                            "trajectory": {"kind": "samples", "t": t.tolist(),
                                           "r": r.tolist()},
                            "horizon": "auto"})

    probe = document(1000)
    n = max(6, int(1000 * size / len(probe)))
    body = document(n)
    return document(max(6, int(n * size / len(body))))


def read_answer(sock: socket.socket) -> tuple[int, bytes]:
    """(status, body) of the one answer on ``sock`` (read to its close), then closed."""
    with sock:
        data = b""
        while chunk := sock.recv(1 << 16):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), body
