"""The per-client fair queue in front of the worker pool, and the job it holds.

The queue holds one first-in first-out line per client (the HTTP peer address or the
Zenoh querier), served round-robin, so that one client's backlog does not starve another.
It is bounded three ways: the tasks waiting, the tasks waiting of one client and their
bytes; past any bound ``busy``. A job whose every requester has gone (an HTTP connection
closed, a Zenoh query past its timeout, or cancelled) can be taken out of it unsolved.

:class:`FairQueue` has no lock of its own: its owner (``service/workers.py``) calls it
with its own lock held, the lock under which it also counts its idle workers.
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from flexinv.schemas.errors import FlexinvError

__all__ = ["BOM", "FairQueue", "Job"]

#: the UTF-8 byte order mark a task document may start with
BOM = b"\xef\xbb\xbf"


@dataclass(eq=False)
class Job:
    """One task for the pool. ``future`` receives the pool's outcome.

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
    #: ``time.monotonic()`` at which its worker was asked to stop it, else None
    cancelled_at: float | None = None
    #: the latest progress its worker reported (``Progress.to_document``), else None
    progress: dict[str, Any] | None = None
    #: ``time.monotonic()`` at which a worker started it, else None (queued)
    started: float | None = None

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
        body = self.body[len(BOM):] if self.body.startswith(BOM) else self.body
        return b'{"summary":true,"task":' + body + b"}"


class FairQueue:
    """Waiting jobs, one line per client, served round-robin, bounded (see the module).

    Parameters
    ----------
    workers : int
        Worker slots behind the queue (named in the ``busy`` message).
    depth : int
        Jobs that may wait; ``idle`` more are let in while that many workers are idle.
    client_depth : int
        Jobs one client may have waiting (plus ``idle``).
    max_bytes : int or None
        Bytes of the task documents that may wait (None: no bound).
    """

    def __init__(self, workers: int, depth: int, client_depth: int, max_bytes: int | None):
        self.workers = int(workers)
        self.depth = int(depth)
        self.client_depth = int(client_depth)
        self.max_bytes = max_bytes
        # client -> its waiting jobs; the first key is served next (round-robin)
        self._lines: OrderedDict[str, deque[Job]] = OrderedDict()
        self.count = 0
        self.bytes = 0

    def __len__(self) -> int:
        return self.count

    def __contains__(self, job: Job) -> bool:
        return job in self._lines.get(job.client, ())

    def refusal(self, job: Job, idle: int) -> FlexinvError | None:
        """The ``busy`` error that queueing ``job`` would earn, or None if it fits."""
        if self.count >= self.depth + idle:
            return FlexinvError("busy", f"the service queue is full ({self.depth} "
                                        f"tasks waiting for {self.workers} workers); retry "
                                        "later", "", {"queue_depth": self.depth})
        mine = len(self._lines.get(job.client, ()))
        if mine >= self.client_depth + idle:
            return FlexinvError("busy", f"this client has {mine} tasks waiting, the most "
                                        "one client may queue; retry later", "",
                                {"client_queue_depth": self.client_depth})
        if (self.max_bytes is not None and self.count > 0
                and self.bytes + job.size > self.max_bytes):
            return FlexinvError("busy", f"the queued tasks hold {self.bytes} bytes; this "
                                        f"one's {job.size} would pass the bound of "
                                        f"{self.max_bytes}; retry later", "",
                                {"queue_max_bytes": self.max_bytes})
        return None

    def put(self, job: Job) -> None:
        """Append ``job`` to its client's line (the caller checked :meth:`refusal`)."""
        self._lines.setdefault(job.client, deque()).append(job)
        self.count += 1
        self.bytes += job.size

    def take(self, which: Callable[[Job], bool]) -> list[Job]:
        """Take the waiting jobs for which ``which`` is true out of the queue."""
        taken = []
        for client in list(self._lines):
            q = self._lines[client]
            out = [job for job in q if which(job)]
            if not out:
                continue
            keep = deque(job for job in q if job not in out)
            if keep:
                self._lines[client] = keep
            else:
                del self._lines[client]
            taken += out
        for job in taken:
            self.count -= 1
            self.bytes -= job.size
        return taken

    def pop(self) -> Job:
        """The next job, round-robin over the clients (the queue is not empty)."""
        client, q = next(iter(self._lines.items()))
        job = q.popleft()
        del self._lines[client]
        if q:
            self._lines[client] = q  # to the back of the line of clients
        self.count -= 1
        self.bytes -= job.size
        return job

    def clear(self) -> list[Job]:
        """Take every waiting job out."""
        jobs = [job for q in self._lines.values() for job in q]
        self._lines.clear()
        self.count = self.bytes = 0
        return jobs
