"""The per-stage threads (``solvers/stage_threads.py``): chunks, errors, the process's
default and the workers' shares."""

from __future__ import annotations

import os
import threading

import pytest

from flexinv.solvers import stage_threads
from flexinv.solvers.stage_threads import (
    MIN_CHUNK,
    StageThreads,
    default_threads,
    threads_per_worker,
)


@pytest.mark.parametrize("threads", [1, 2, 3, 4])
@pytest.mark.parametrize("n", [1, MIN_CHUNK - 1, 2 * MIN_CHUNK, 401, 1000])
def test_chunks_cover_the_stages_once_in_order(threads, n):
    seen = []
    lock = threading.Lock()

    def record(a, b):
        with lock:
            seen.append((a, b, threading.get_ident()))

    with StageThreads(threads) as pool:
        parts = pool.chunks(n)
        pool.run(record, n)
    assert parts[0][0] == 0 and parts[-1][1] == n
    assert all(b == a2 for (_, b), (a2, _) in zip(parts[:-1], parts[1:], strict=True))
    assert all(b - a >= min(n, MIN_CHUNK) for a, b in parts)
    assert len(parts) == max(1, min(threads, n // MIN_CHUNK))
    assert sorted((a, b) for a, b, _ in seen) == parts
    # the first chunk runs on the calling thread, the others on the pool's
    assert [t == threading.get_ident() for a, _, t in sorted(seen)] == \
        [True] + [False] * (len(parts) - 1)


def test_an_error_in_any_chunk_is_raised():
    def fail_late(a, b):
        if a > 0:
            raise ArithmeticError(f"chunk {a}")

    with StageThreads(2) as pool, pytest.raises(ArithmeticError, match="chunk"):
        pool.run(fail_late, 400)


def test_the_default_is_the_environments_or_the_cpus(monkeypatch):
    monkeypatch.setenv("FLEXINV_THREADS", "3")
    assert default_threads() == 3
    assert StageThreads().threads == 3
    for bad in ("0", "-1", "two", ""):
        monkeypatch.setenv("FLEXINV_THREADS", bad)
        with pytest.raises(ValueError, match="FLEXINV_THREADS"):
            default_threads()
    monkeypatch.delenv("FLEXINV_THREADS")
    cpus = len(os.sched_getaffinity(0))
    assert default_threads() == max(1, min(stage_threads.MAX_THREADS, cpus))
    with pytest.raises(ValueError, match="threads"):
        StageThreads(0)


def test_workers_share_the_cpus(monkeypatch):
    monkeypatch.setattr(stage_threads, "_cpus", lambda: 8)
    assert [threads_per_worker(w) for w in (1, 2, 3, 4, 8, 16)] == [4, 4, 2, 2, 1, 1]
    monkeypatch.setattr(stage_threads, "_cpus", lambda: 2)
    assert [threads_per_worker(w) for w in (1, 2, 3)] == [2, 1, 1]
