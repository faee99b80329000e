"""The result store: round trip, compression, LRU eviction by size, concurrent writers in
several processes, and a store that cannot be used (the service solves on without it)."""

from __future__ import annotations

import logging
import multiprocessing
import os
import sqlite3
import threading

import pytest
from service_helpers import cart_rigid

from flexinv.schemas import json_io, validation
from flexinv.service.store import MemoryCache, ResultStore, compress, decompress


def _rid(k: int) -> str:
    return f"{k:064x}"


def test_round_trip_and_compression(tmp_path):
    doc = json_io.dumps({"schema": "x", "values": list(range(2000))})
    with ResultStore(tmp_path / "s.sqlite3", 1 << 20) as store:
        assert store.usable
        blob = compress(doc)
        assert len(blob) < len(doc)
        assert store.put(_rid(1), "m", blob)
        assert decompress(store.get(_rid(1))) == doc
        assert store.get(_rid(2)) is None
        assert store.stats() == {"results": 1, "bytes": len(blob)}
        journal = store._connection().execute("PRAGMA journal_mode").fetchone()[0]
        assert journal == "wal"


def test_lru_eviction_by_size(tmp_path):
    blobs = {k: os.urandom(1000) for k in range(6)}
    with ResultStore(tmp_path / "s.sqlite3", 3500, touch_interval=0.0) as store:
        for k in range(3):
            assert store.put(_rid(k), "m", blobs[k])
        assert store.get(_rid(0)) == blobs[0]  # 0 is now more recent than 1 and 2
        assert store.put(_rid(3), "m", blobs[3])  # 4000 > 3500: evict down to 90 %
        assert store.stats()["bytes"] <= 3500
        assert store.get(_rid(1)) is None
        assert store.get(_rid(0)) == blobs[0] and store.get(_rid(3)) == blobs[3]
        assert store.evictions >= 1
        assert not store.put(_rid(9), "m", os.urandom(4000))  # larger than the bound


def test_learning_records_by_learning_and_by_result_go_with_their_result(tmp_path):
    """A learning's records are found by the learning's id and by a run's result id (a
    result in two learnings has two records), replaced per (learning, result), listed by
    iteration, and deleted when their result is evicted; an older file without the table
    gets it on open."""
    import sqlite3

    path = tmp_path / "s.sqlite3"
    with sqlite3.connect(path) as con:  # a store file of a version without learnings
        con.execute("CREATE TABLE results (id TEXT PRIMARY KEY, model TEXT NOT NULL, "
                    "created REAL NOT NULL, accessed REAL NOT NULL, size INTEGER NOT NULL, "
                    "codec TEXT NOT NULL, data BLOB NOT NULL)")
    la, lb = "a" * 64, "b" * 64
    with ResultStore(path, 3500, touch_interval=0.0) as store:
        for k in range(3):
            assert store.put(_rid(k), "m", os.urandom(1000))
        assert store.put_learning(la, _rid(1), 1, b"a1")
        assert store.put_learning(la, _rid(0), 0, b"a0-old")
        assert store.put_learning(la, _rid(0), 0, b"a0")  # replaces
        assert store.put_learning(lb, _rid(1), 1, b"b1")
        assert store.learnings(la) == [b"a0", b"a1"]
        assert store.learnings(_rid(1)) == [b"a1", b"b1"]
        assert store.learnings("c" * 64) == []
        store.get(_rid(1))
        store.get(_rid(2))  # run 0's result is now the least recently used
        assert store.put(_rid(3), "m", os.urandom(1000))  # evicts it
        assert store.get(_rid(0)) is None
        assert store.learnings(la) == [b"a1"]


def _writer(path: str, base: int, n: int) -> None:
    with ResultStore(path, 1 << 30, busy_timeout=30.0) as store:
        for k in range(base, base + n):
            if not store.put(_rid(k), "m", compress(str(k).encode() * 100)):
                raise SystemExit(1)


def test_concurrent_writers_in_several_processes(tmp_path):
    path = str(tmp_path / "s.sqlite3")
    ResultStore(path, 1 << 30).close()
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(path, 1000 * i, 40)) for i in range(4)]
    for p in procs:
        p.start()
    threads = [threading.Thread(target=_writer, args=(path, 10_000 + 100 * i, 20))
               for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    with ResultStore(path, 1 << 30) as store:
        assert store.stats()["results"] == 4 * 40 + 3 * 20
        assert decompress(store.get(_rid(3005))) == b"3005" * 100


def test_corrupted_file_is_logged_and_ignored(tmp_path, caplog):
    path = tmp_path / "bad.sqlite3"
    path.write_bytes(b"this is not a database" * 100)
    with caplog.at_level(logging.ERROR, logger="flexinv.service.store"):
        store = ResultStore(path, 1 << 20)
    assert not store.usable
    assert "continuing without it" in caplog.text
    assert store.get(_rid(1)) is None and not store.put(_rid(1), "m", b"x")
    store.close()


def test_unusable_path_is_logged_and_ignored(tmp_path, caplog):
    with caplog.at_level(logging.ERROR, logger="flexinv.service.store"):
        store = ResultStore(tmp_path, 1 << 20)  # a directory
    assert not store.usable and store.errors == 1
    store.close()


def test_locked_store_skips_the_write_and_recovers(tmp_path, caplog):
    path = tmp_path / "s.sqlite3"
    with ResultStore(path, 1 << 20, busy_timeout=0.2) as store:
        other = sqlite3.connect(str(path), isolation_level=None)
        other.execute("BEGIN EXCLUSIVE")
        with caplog.at_level(logging.ERROR, logger="flexinv.service.store"):
            assert not store.put(_rid(1), "m", b"blob")
        assert "put failed" in caplog.text
        other.execute("ROLLBACK")
        other.close()
        assert store.put(_rid(1), "m", b"blob") and store.get(_rid(1)) == b"blob"


def test_memory_cache_is_bounded():
    cache = MemoryCache(100)
    for k in range(5):
        cache.put(str(k), bytes(30))
    assert len(cache) == 3 and cache.get("0") is None and cache.get("4") == bytes(30)
    cache.put("big", bytes(101))
    assert cache.get("big") is None


@pytest.mark.parametrize("kind", ["corrupted", "directory"])
def test_service_solves_without_a_usable_store(tmp_path, kind):
    from flexinv.service.app import Service
    from flexinv.service.config import ServiceConfig

    path = tmp_path / "store.sqlite3"
    if kind == "corrupted":
        path.write_bytes(b"\x00garbage" * 512)
    else:
        path.mkdir()
    cfg = ServiceConfig(zenoh=False, http=None, workers=1, warmup=False, store=str(path))
    with Service(cfg) as svc:
        assert not svc.store.usable
        for _ in range(2):
            answer = svc.submit(json_io.dumps(cart_rigid(0.061))).result(timeout=120)
            assert answer.ok
            validation.validate(json_io.loads(answer.body), "result")
        assert svc.health()["store"] is False
