"""Per-stage work of the OCP solvers split over threads.

The stages of the stage-wise OCP are independent in most of an interior-point iteration:
the compiled stage functions, the batched inverses and products of the condensing, the
per-stage parts of each Newton solve. Each of those runs over contiguous chunks of the
stages, one chunk per thread: the compiled loops (ctypes) and numpy's batched linear
algebra release the GIL, and each stage's values are computed by the same code as in one
chunk, so the results do not depend on the number of threads.

It imports no numpy: the serve process imports it (for ``threads_per_worker``) before it
spawns its workers, which must come first.

The number of threads is a property of the process, not of a task: ``FLEXINV_THREADS``
when it is set (the service sets it for its workers, which share the machine's CPUs),
else one per CPU available to the process, at most :data:`MAX_THREADS`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

__all__ = ["MAX_THREADS", "StageThreads", "default_threads", "threads_per_worker"]

#: the default's cap: the chunks' work is a few ms per iteration, and more threads than
#: this gain nothing measurable on it
MAX_THREADS = 4
#: fewer stages per chunk than this are not split (the threads' hand-off costs more)
MIN_CHUNK = 32


def _cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def threads_per_worker(workers: int) -> int:
    """The threads of each of ``workers`` processes that share the CPUs available to this
    one: an equal share, at least 1, at most :data:`MAX_THREADS`."""
    return max(1, min(MAX_THREADS, _cpus() // max(1, int(workers))))


def default_threads() -> int:
    """``FLEXINV_THREADS`` (a positive integer) or the CPUs available to the process, at
    most :data:`MAX_THREADS`.

    Raises
    ------
    ValueError
        When ``FLEXINV_THREADS`` is set and is not a positive integer.
    """
    given = os.environ.get("FLEXINV_THREADS")
    if given is not None:
        try:
            n = int(given)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"FLEXINV_THREADS must be a positive integer, got {given!r}")
        return n
    return threads_per_worker(1)


class StageThreads:
    """Threads for per-stage work: ``run(fn, n)`` calls ``fn(a, b)`` on contiguous chunks
    [a, b) of the n stages, the first chunk on the calling thread, and returns when all
    are done (an exception in a chunk is raised here). Use it in a ``with`` block.

    Parameters
    ----------
    threads : int or None
        Threads in all, the calling one included; None: :func:`default_threads`.
    """

    def __init__(self, threads: int | None = None):
        n = default_threads() if threads is None else int(threads)
        if n < 1:
            raise ValueError(f"threads must be at least 1, got {threads!r}")
        #: threads in all, the calling one included
        self.threads = n
        self._pool = ThreadPoolExecutor(n - 1, thread_name_prefix="flexinv-stages") \
            if n > 1 else None

    def __enter__(self) -> StageThreads:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """End the threads (waiting for running chunks)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def chunks(self, n: int) -> list[tuple[int, int]]:
        """The chunks [a, b) of n stages: one per thread, none under :data:`MIN_CHUNK`
        stages (one chunk for a small n)."""
        k = max(1, min(self.threads, n // MIN_CHUNK)) if self._pool is not None else 1
        cuts = [(i * n) // k for i in range(k + 1)]
        return list(zip(cuts[:-1], cuts[1:], strict=True))

    def run(self, fn: Callable[[int, int], object], n: int) -> None:
        """``fn(a, b)`` on each chunk of n stages (:meth:`chunks`)."""
        parts = self.chunks(n)
        if len(parts) == 1:
            fn(0, n)
            return
        futures = [self._pool.submit(fn, a, b) for a, b in parts[1:]]
        try:
            fn(*parts[0])
        finally:
            for f in futures:
                f.result()
