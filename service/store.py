"""The result store: SQLite (WAL) keyed by result id, compressed, size-bounded LRU.

A result id is the sha256 of the canonical task, the model parameters and the solver
version (:func:`flexinv.schemas.ids.result_id`), so a stored result answers every
repetition of its task. Values are zlib-compressed result documents (JSON).

Several processes (replicas sharing a file) may write at once: every write is one
``BEGIN IMMEDIATE`` transaction under SQLite's own locking, with a busy timeout. A store
that cannot be used (corrupted file, locked past the timeout, read-only, missing
directory) logs the error and answers as if empty; the service keeps solving without
caching. A lock is transient: an operation that met it fails alone, and a store that was
locked when it opened is opened again later. A damaged file (not a database, malformed)
is not: the store stops using it, with one error in the log, until the service restarts.

Connections are pooled, not kept per thread: the HTTP server runs each request on a new
thread, and a connection per thread would leak two file descriptors per request.
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import sqlite3
import threading
import time
import zlib
from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = ["MemoryCache", "ResultStore", "StoreWriter", "compress", "decompress",
           "summary_of"]

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS results (
    id       TEXT PRIMARY KEY,
    model    TEXT NOT NULL,
    created  REAL NOT NULL,
    accessed REAL NOT NULL,
    size     INTEGER NOT NULL,
    codec    TEXT NOT NULL,
    data     BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS results_accessed ON results (accessed);
-- SUM(size) on every write scans this small index, not one data page per stored result
CREATE INDEX IF NOT EXISTS results_size ON results (size);
-- what the results page lists and filters by, beside each result (a table of its own, so
-- that a replica of an older version sharing the file writes its results as before)
CREATE TABLE IF NOT EXISTS summaries (
    id      TEXT PRIMARY KEY,
    method  TEXT,
    kind    TEXT,
    status  INTEGER,
    info    TEXT NOT NULL
);
-- a learning's record of each run (its measured error), keyed by the learning and the
-- run's result id (a table of its own: the results table is as before)
CREATE TABLE IF NOT EXISTS learnings (
    learning  TEXT NOT NULL,
    result    TEXT NOT NULL,
    iteration INTEGER NOT NULL,
    created   REAL NOT NULL,
    data      BLOB NOT NULL,
    PRIMARY KEY (learning, result)
);
CREATE INDEX IF NOT EXISTS learnings_result ON learnings (result);
"""

#: the listing's filters: query parameter -> column
LIST_FILTERS = {"model": "r.model", "method": "s.method", "kind": "s.kind",
                "status": "s.status"}
#: the longest message a summary keeps [characters]
SUMMARY_MESSAGE = 200

#: a stored result's access time is refreshed at most this often [s] (fewer writes on hits)
TOUCH_INTERVAL = 1.0
#: eviction brings the store down to this fraction of its bound
EVICT_TO = 0.9
#: idle connections kept open for the next operations (more are closed when returned)
POOL_IDLE = 4
#: a store locked when it was opened is opened again at most this often [s]
REOPEN_INTERVAL = 5.0
#: SQLite primary result codes of a damaged file, and of a lock held by someone else
_DAMAGED = frozenset({11, 26})  # SQLITE_CORRUPT, SQLITE_NOTADB
_LOCKED = frozenset({5, 6})  # SQLITE_BUSY, SQLITE_LOCKED
#: what an operator should check, by SQLite result code (SQLite's own words are terse)
_HINTS = {8: "; the file is read-only",  # SQLITE_READONLY
          14: "; is the file or its directory read-only, or the directory missing? SQLite "
              "needs to write the file and its -wal and -shm files next to it"}  # CANTOPEN


def summary_of(doc: dict[str, Any], size: int) -> dict[str, Any]:
    """What the results page shows of a result document without reading it again.

    Parameters
    ----------
    doc : dict
        A result document (``flexinv.result/1``).
    size : int
        Its size as JSON [bytes].

    Returns
    -------
    dict
        ``method``, ``kind`` (the trajectory's), ``status``, ``success``, ``message`` (at
        most :data:`SUMMARY_MESSAGE` characters), ``name`` (the task's label or None),
        ``samples``, ``horizon`` ([t0, t1] s or None) and ``bytes``.
    """
    task = doc.get("task") or {}
    diag = doc.get("diagnostics") or {}
    horizon = diag.get("horizon", task.get("horizon"))
    shape = ((doc.get("signals") or {}).get("t") or {}).get("shape") or [0]
    return {"method": str(doc.get("method", "")),
            "kind": str((task.get("trajectory") or {}).get("kind", "")),
            "status": int(doc.get("status", -1)), "success": bool(doc.get("success")),
            "message": str(doc.get("message", ""))[:SUMMARY_MESSAGE],
            "name": task.get("name"), "samples": int(shape[0]),
            "horizon": horizon if isinstance(horizon, list) else None, "bytes": int(size)}


def compress(data: bytes, level: int = 6) -> bytes:
    """zlib-compress a result document."""
    return zlib.compress(data, level)


def decompress(blob: bytes) -> bytes:
    """Inverse of :func:`compress`; raises ``zlib.error`` for damaged data."""
    return zlib.decompress(blob)


class ResultStore:
    """Compressed result documents in one SQLite file.

    Parameters
    ----------
    path : str or Path
        The database file (created with its directory if missing).
    max_bytes : int
        Bound of the sum of the stored (compressed) sizes [bytes].
    busy_timeout : float
        Wait for another writer's lock [s] before giving up on one operation.
    touch_interval : float
        A hit refreshes the result's access time (its LRU rank) at most this often [s].

    Notes
    -----
    Methods never raise for database trouble: they log, count ``errors`` and answer
    "not stored". Thread-safe: each operation borrows a connection from a small pool.
    ``usable`` is False while the store is not used (it failed to open, or is damaged).
    """

    def __init__(self, path: str | Path, max_bytes: int, busy_timeout: float = 5.0,
                 touch_interval: float = TOUCH_INTERVAL):
        self.path = Path(path)
        self.touch_interval = float(touch_interval)
        self.max_bytes = int(max_bytes)
        self.busy_timeout = float(busy_timeout)
        self.errors = 0
        self.evictions = 0
        self._lock = threading.Lock()
        self._idle: list[sqlite3.Connection] = []
        self._open: list[sqlite3.Connection] = []
        self._closed = False
        self._damaged = False
        self._retry_at: float | None = None  # when to try opening again (locked at open)
        self.usable = self._initialise()

    # ------------------------------------------------------------------ connections
    def _initialise(self) -> bool:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self._borrow() as con:
                con.execute("PRAGMA journal_mode=WAL")
                con.executescript(_SCHEMA)
                con.execute("SELECT COUNT(*) FROM results").fetchone()
        except (sqlite3.Error, OSError) as exc:
            self._failed("open", exc)
            if _code(exc) in _LOCKED and not self._damaged:
                self._retry_at = time.monotonic() + REOPEN_INTERVAL
            return False
        self._retry_at = None
        return True

    def _ready(self) -> bool:
        """Whether to use the store now (a store locked at open is opened again later)."""
        if self.usable:
            return True
        if self._retry_at is None or time.monotonic() < self._retry_at or self._closed:
            return False
        with self._lock:
            if self._retry_at is None or time.monotonic() < self._retry_at:
                return self.usable
            self._retry_at = time.monotonic() + REOPEN_INTERVAL  # one thread tries
        self.usable = self._initialise()
        if self.usable:
            log.info("result store %s: opened after an earlier failure", self.path)
        return self.usable

    def _connection(self) -> sqlite3.Connection:
        """A connection of the pool (an idle one, or a new one); give it back with
        :meth:`_release`."""
        with self._lock:
            if self._idle:
                return self._idle.pop()
        con = sqlite3.connect(str(self.path), timeout=self.busy_timeout,
                              isolation_level=None, check_same_thread=False)
        try:
            con.execute("PRAGMA synchronous=NORMAL")
        except sqlite3.Error:
            con.close()
            raise
        with self._lock:
            self._open.append(con)
        return con

    def _release(self, con: sqlite3.Connection) -> None:
        with self._lock:
            if not self._closed and len(self._idle) < POOL_IDLE and con in self._open:
                self._idle.append(con)
                return
            if con in self._open:
                self._open.remove(con)
        _close_quietly(con)

    @contextlib.contextmanager
    def _borrow(self) -> Iterator[sqlite3.Connection]:
        con = self._connection()
        try:
            yield con
        finally:
            self._release(con)

    def _failed(self, what: str, exc: BaseException) -> None:
        self.errors += 1
        if _code(exc) in _DAMAGED:
            # every later operation would fail alike: stop using the file, say it once
            first = not self._damaged
            self._damaged, self.usable, self._retry_at = True, False, None
            if first:
                log.error("result store %s is damaged (%s failed: %s: %s); continuing "
                          "without it until the service restarts with a sound file",
                          self.path, what, type(exc).__name__, exc)
            return
        hint = _HINTS.get(_code(exc), "")
        log.error("result store %s: %s failed (%s: %s%s); continuing without it", self.path,
                  what, type(exc).__name__, exc, hint)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            connections, self._open, self._idle = self._open, [], []
        for con in connections:
            _close_quietly(con)

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ operations
    def get(self, rid: str, touch: bool = True) -> bytes | None:
        """The compressed result ``rid``, or None (also when the store is unusable).
        ``touch``: refresh its access time (its LRU rank); False for housekeeping reads."""
        if not self._ready():
            return None
        try:
            with self._borrow() as con:
                row = con.execute("SELECT data, accessed FROM results WHERE id = ?",
                                  (rid,)).fetchone()
                if row is None:
                    return None
                now = time.time()
                if touch and now - row[1] >= self.touch_interval:
                    con.execute("UPDATE results SET accessed = ? WHERE id = ?", (now, rid))
                return bytes(row[0])
        except sqlite3.Error as exc:
            self._failed("get", exc)
            return None

    def contains(self, rid: str) -> bool:
        if not self._ready():
            return False
        try:
            with self._borrow() as con:
                row = con.execute("SELECT 1 FROM results WHERE id = ?", (rid,)).fetchone()
        except sqlite3.Error as exc:
            self._failed("contains", exc)
            return False
        return row is not None

    def put(self, rid: str, model: str, blob: bytes,
            summary: dict[str, Any] | None = None) -> bool:
        """Store ``blob`` (compressed) under ``rid``, evicting LRU results past the bound.

        Returns True if stored. A result larger than the whole bound is not stored.
        ``summary`` (:func:`summary_of`) is what the results page lists of it.
        """
        return self.put_many([(rid, model, blob, summary)]) == 1

    def put_many(self, items: list[tuple]) -> int:
        """Store several (id, model, compressed blob[, summary]) in one transaction (one
        commit and one eviction pass for all of them); returns how many were stored."""
        items = [(*it, None)[:4] for it in items if len(it[2]) <= self.max_bytes]
        if not items or not self._ready():
            return 0
        now = time.time()
        try:
            with self._borrow() as con, _immediate(con):
                con.executemany("INSERT OR REPLACE INTO results VALUES "
                                "(?, ?, ?, ?, ?, 'zlib', ?)",
                                [(rid, model, now, now, len(blob), sqlite3.Binary(blob))
                                 for rid, model, blob, _ in items])
                _put_summaries(con, [(rid, s) for rid, _, _, s in items if s is not None])
                self._evict(con, {it[0] for it in items})
        except sqlite3.Error as exc:
            self._failed("put", exc)
            return 0
        return len(items)

    def _evict(self, con: sqlite3.Connection, keep: set[str]) -> None:
        total = con.execute("SELECT COALESCE(SUM(size), 0) FROM results").fetchone()[0]
        if total <= self.max_bytes:
            return
        target = EVICT_TO * self.max_bytes
        rows = con.execute("SELECT id, size FROM results ORDER BY accessed")
        victims = []
        for rid, size in rows:
            if total <= target:
                break
            if rid in keep:
                continue
            victims.append((rid,))
            total -= size
        con.executemany("DELETE FROM results WHERE id = ?", victims)
        con.executemany("DELETE FROM summaries WHERE id = ?", victims)
        con.executemany("DELETE FROM learnings WHERE result = ?", victims)
        self.evictions += len(victims)
        log.info("result store: evicted %d least recently used results", len(victims))

    def stats(self) -> dict[str, int]:
        """Number of results and their total compressed size [bytes]."""
        if not self._ready():
            return {"results": 0, "bytes": 0}
        try:
            with self._borrow() as con:
                n, size = con.execute(
                    "SELECT COUNT(*), COALESCE(SUM(size), 0) FROM results").fetchone()
        except sqlite3.Error as exc:
            self._failed("stats", exc)
            return {"results": 0, "bytes": 0}
        return {"results": int(n), "bytes": int(size)}

    def ids(self) -> list[str]:
        if not self._ready():
            return []
        try:
            with self._borrow() as con:
                return [r[0] for r in con.execute("SELECT id FROM results")]
        except sqlite3.Error as exc:
            self._failed("ids", exc)
            return []


    def listing(self, filters: dict[str, str | int] | None = None, offset: int = 0,
                limit: int = 25) -> tuple[list[dict[str, Any]], int]:
        """One page of the stored results, newest first, and how many match in all.

        Parameters
        ----------
        filters : dict, optional
            Exact matches by ``model``, ``method``, ``kind`` or ``status``
            (:data:`LIST_FILTERS`); a result not yet summarised matches none but ``model``.
        offset, limit : int
            The page: rows ``offset`` to ``offset + limit - 1`` of the matches.

        Returns
        -------
        rows : list of dict
            ``id``, ``model``, ``created`` (Unix time [s]), ``stored_bytes`` (compressed)
            and the keys of :func:`summary_of` (absent when not summarised).
        total : int
            The number of matches (0 when the store is unusable).
        """
        if not self._ready():
            return [], 0
        where, args = [], []
        for key, value in (filters or {}).items():
            where.append(f"{LIST_FILTERS[key]} = ?")  # KeyError: not a filter
            args.append(value)
        cond = (" WHERE " + " AND ".join(where)) if where else ""
        join = "FROM results r LEFT JOIN summaries s ON s.id = r.id"
        try:
            with self._borrow() as con:
                total = con.execute(f"SELECT COUNT(*) {join}{cond}", args).fetchone()[0]
                rows = con.execute(
                    f"SELECT r.id, r.model, r.created, r.size, s.info {join}{cond} "
                    "ORDER BY r.created DESC, r.id LIMIT ? OFFSET ?",
                    [*args, int(limit), int(offset)]).fetchall()
        except sqlite3.Error as exc:
            self._failed("listing", exc)
            return [], 0
        out = []
        for rid, model, created, size, info in rows:
            row = {"id": rid, "model": model, "created": created, "stored_bytes": size}
            if info is not None:
                row.update(json.loads(info))
            out.append(row)
        return out, int(total)

    def facets(self) -> dict[str, list]:
        """The distinct models, methods, trajectory kinds and statuses stored (sorted)."""
        out: dict[str, list] = {key: [] for key in LIST_FILTERS}
        if not self._ready():
            return out
        try:
            with self._borrow() as con:
                for key, column in LIST_FILTERS.items():
                    table = "results r" if column.startswith("r.") else "summaries s"
                    out[key] = [v for (v,) in con.execute(
                        f"SELECT DISTINCT {column} FROM {table} WHERE {column} IS NOT NULL "
                        f"ORDER BY {column}")]
        except sqlite3.Error as exc:
            self._failed("facets", exc)
        return out

    def unsummarised(self, limit: int = 16) -> list[str]:
        """Ids of stored results without a summary (written by an older version)."""
        if not self._ready():
            return []
        try:
            with self._borrow() as con:
                return [r[0] for r in con.execute(
                    "SELECT r.id FROM results r LEFT JOIN summaries s ON s.id = r.id "
                    "WHERE s.id IS NULL LIMIT ?", (int(limit),))]
        except sqlite3.Error as exc:
            self._failed("unsummarised", exc)
            return []

    def put_learning(self, learning: str, result: str, iteration: int, blob: bytes) -> bool:
        """Store a learning's record of one run (compressed JSON), replacing an earlier
        record of the same learning and result; True if stored. The record goes when its
        result is evicted."""
        if not self._ready():
            return False
        try:
            with self._borrow() as con, _immediate(con):
                con.execute("INSERT OR REPLACE INTO learnings VALUES (?, ?, ?, ?, ?)",
                            (learning, result, int(iteration), time.time(),
                             sqlite3.Binary(blob)))
        except sqlite3.Error as exc:
            self._failed("put_learning", exc)
            return False
        return True

    def learnings(self, key: str) -> list[bytes]:
        """The compressed records whose learning id or result id is ``key``, by iteration
        (and learning id); [] when none (or the store is unusable)."""
        if not self._ready():
            return []
        try:
            with self._borrow() as con:
                return [bytes(r[0]) for r in con.execute(
                    "SELECT data FROM learnings WHERE learning = ? OR result = ? "
                    "ORDER BY iteration, learning", (key, key))]
        except sqlite3.Error as exc:
            self._failed("learnings", exc)
            return []

    def put_summaries(self, items: list[tuple[str, dict[str, Any]]]) -> None:
        """Add the summaries of results already stored (:meth:`unsummarised`)."""
        if not items or not self._ready():
            return
        try:
            with self._borrow() as con, _immediate(con):
                _put_summaries(con, items)
        except sqlite3.Error as exc:
            self._failed("put_summaries", exc)


def _put_summaries(con: sqlite3.Connection, items: list[tuple[str, dict[str, Any]]]) -> None:
    con.executemany("INSERT OR REPLACE INTO summaries VALUES (?, ?, ?, ?, ?)",
                    [(rid, s["method"], s["kind"], s["status"], json.dumps(s))
                     for rid, s in items])


def _code(exc: BaseException) -> int | None:
    """The primary SQLite result code of an error (None if it carries none)."""
    code = getattr(exc, "sqlite_errorcode", None)
    return None if code is None else int(code) & 0xFF


@contextlib.contextmanager
def _immediate(con: sqlite3.Connection) -> Iterator[None]:
    """One write transaction (``BEGIN IMMEDIATE``): committed, or rolled back on error."""
    con.execute("BEGIN IMMEDIATE")
    try:
        yield
        con.execute("COMMIT")
    except BaseException:
        _rollback(con)
        raise


def _rollback(con: sqlite3.Connection) -> None:
    # a failed statement may have ended the transaction already; keep the first error
    try:
        con.execute("ROLLBACK")
    except sqlite3.Error as exc:
        log.debug("rollback: %s", exc)


def _close_quietly(con: sqlite3.Connection) -> None:
    try:
        con.close()
    except sqlite3.Error as exc:
        log.debug("closing a store connection: %s", exc)


class MemoryCache:
    """A byte-bounded LRU of uncompressed result documents (thread-safe)."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[str, bytes] = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()

    def get(self, rid: str) -> bytes | None:
        with self._lock:
            data = self._items.get(rid)
            if data is not None:
                self._items.move_to_end(rid)
            return data

    def put(self, rid: str, data: bytes) -> None:
        if len(data) > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(rid, None)
            if old is not None:
                self._size -= len(old)
            self._items[rid] = data
            self._size += len(data)
            while self._size > self.max_bytes:
                _, dropped = self._items.popitem(last=False)
                self._size -= len(dropped)

    def __len__(self) -> int:
        return len(self._items)


class StoreWriter:
    """Compresses and stores results on a thread of its own, off the answer's path.

    zlib releases the GIL, so compressing a 1 MB result (tens of ms) delays no reply. The
    queue is bounded: past ``depth`` waiting results, a result is answered but not stored
    (logged).
    """

    def __init__(self, store: ResultStore, level: int = 1, depth: int = 64):
        self.store = store
        self.level = int(level)
        self.dropped = 0
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._thread = threading.Thread(target=self._run, name="flexinv-store", daemon=True)
        self._thread.start()
        # results stored by an older version have no summary: added once, off the
        # writer's thread, so that new results are not kept waiting meanwhile
        self._summaries = threading.Thread(target=self._summarise_old,
                                           name="flexinv-store-summaries", daemon=True)
        self._summaries.start()

    def put(self, rid: str, model: str, data: bytes,
            summary: dict[str, Any] | None = None) -> None:
        """Queue a result document (JSON bytes) and its :func:`summary_of` for storing."""
        try:
            self._queue.put_nowait((rid, model, data, summary))
        except queue.Full:
            self.dropped += 1
            log.warning("result store writer is behind; result %s not stored", rid[:12])

    def flush(self, timeout: float | None = None) -> None:
        """Wait until every queued result is stored."""
        done = threading.Event()
        self._queue.put(done, timeout=timeout)
        done.wait(timeout)

    #: most results written in one transaction
    BATCH = 16

    def _run(self) -> None:
        while True:
            items = [self._queue.get()]
            # results that queued up meanwhile go into the same transaction: under load one
            # commit per result let the queue overflow (measured: 9 % dropped at 40 req/s)
            while len(items) < self.BATCH:
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            batch = []
            for item in items:
                if isinstance(item, tuple):
                    rid, model, data, summary = item
                    try:
                        batch.append((rid, model, compress(data, self.level), summary))
                    except (zlib.error, MemoryError) as exc:
                        log.error("storing result %s: %s", rid[:12], exc)
            if batch:
                self.store.put_many(batch)
            for item in items:  # flush markers and the end, after what came before them
                if isinstance(item, threading.Event):
                    item.set()
            if any(item is None for item in items):
                return

    def _summarise_old(self) -> None:
        seen: set[str] = set()
        while True:
            ids = [rid for rid in self.store.unsummarised() if rid not in seen]
            if not ids:
                return
            seen.update(ids)
            found = []
            for rid in ids:
                blob = self.store.get(rid, touch=False)
                try:
                    data = decompress(blob) if blob is not None else None
                    if data is not None:
                        found.append((rid, summary_of(json.loads(data), len(data))))
                except (zlib.error, ValueError, TypeError, AttributeError) as exc:
                    log.warning("stored result %s has no readable summary: %s", rid[:12], exc)
            self.store.put_summaries(found)

    def close(self, timeout: float = 30.0) -> None:
        """Store what is queued, then stop."""
        self._queue.put(None, timeout=timeout)
        self._thread.join(timeout)
