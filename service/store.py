"""The result store: SQLite (WAL) keyed by result id, compressed, size-bounded LRU.

A result id is the sha256 of the canonical task, the model parameters and the solver
version (:func:`flexinv.schemas.codec.result_id`), so a stored result answers every
repetition of its task. Values are zlib-compressed result documents (JSON).

Several processes (replicas sharing a file) may write at once: every write is one
``BEGIN IMMEDIATE`` transaction under SQLite's own locking, with a busy timeout. A store
that cannot be used (corrupted file, locked past the timeout, read-only, missing
directory) logs the error and answers as if empty; the service keeps solving without
caching.
"""

from __future__ import annotations

import logging
import queue
import sqlite3
import threading
import time
import zlib
from collections import OrderedDict
from pathlib import Path

__all__ = ["MemoryCache", "ResultStore", "StoreWriter", "compress", "decompress"]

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
"""

#: a stored result's access time is refreshed at most this often [s] (fewer writes on hits)
TOUCH_INTERVAL = 1.0
#: eviction brings the store down to this fraction of its bound
EVICT_TO = 0.9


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
    "not stored". One connection per thread.
    """

    def __init__(self, path: str | Path, max_bytes: int, busy_timeout: float = 5.0,
                 touch_interval: float = TOUCH_INTERVAL):
        self.path = Path(path)
        self.touch_interval = float(touch_interval)
        self.max_bytes = int(max_bytes)
        self.busy_timeout = float(busy_timeout)
        self.errors = 0
        self.evictions = 0
        self._local = threading.local()
        self._lock = threading.Lock()
        self._connections: list[sqlite3.Connection] = []
        self.usable = self._initialise()

    # ------------------------------------------------------------------ connections
    def _initialise(self) -> bool:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            con = self._connection()
            con.execute("PRAGMA journal_mode=WAL")
            con.executescript(_SCHEMA)
            con.execute("SELECT COUNT(*) FROM results").fetchone()
        except (sqlite3.Error, OSError) as exc:
            self._failed("open", exc)
            return False
        return True

    def _connection(self) -> sqlite3.Connection:
        con = getattr(self._local, "con", None)
        if con is None:
            con = sqlite3.connect(str(self.path), timeout=self.busy_timeout,
                                  isolation_level=None, check_same_thread=False)
            con.execute("PRAGMA synchronous=NORMAL")
            self._local.con = con
            with self._lock:
                self._connections.append(con)
        return con

    def _failed(self, what: str, exc: BaseException) -> None:
        self.errors += 1
        log.error("result store %s: %s failed (%s: %s); continuing without it", self.path,
                  what, type(exc).__name__, exc)

    def close(self) -> None:
        with self._lock:
            for con in self._connections:
                try:
                    con.close()
                except sqlite3.Error as exc:
                    log.debug("closing a store connection: %s", exc)
            self._connections.clear()
        self._local = threading.local()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ operations
    def get(self, rid: str) -> bytes | None:
        """The compressed result ``rid``, or None (also when the store is unusable)."""
        if not self.usable:
            return None
        try:
            con = self._connection()
            row = con.execute("SELECT data, accessed FROM results WHERE id = ?",
                              (rid,)).fetchone()
            if row is None:
                return None
            now = time.time()
            if now - row[1] >= self.touch_interval:
                con.execute("UPDATE results SET accessed = ? WHERE id = ?", (now, rid))
            return bytes(row[0])
        except sqlite3.Error as exc:
            self._failed("get", exc)
            return None

    def contains(self, rid: str) -> bool:
        if not self.usable:
            return False
        try:
            row = self._connection().execute("SELECT 1 FROM results WHERE id = ?",
                                             (rid,)).fetchone()
        except sqlite3.Error as exc:
            self._failed("contains", exc)
            return False
        return row is not None

    def put(self, rid: str, model: str, blob: bytes) -> bool:
        """Store ``blob`` (compressed) under ``rid``, evicting LRU results past the bound.

        Returns True if stored. A result larger than the whole bound is not stored.
        """
        if not self.usable or len(blob) > self.max_bytes:
            return False
        now = time.time()
        try:
            con = self._connection()
            con.execute("BEGIN IMMEDIATE")
            try:
                con.execute("INSERT OR REPLACE INTO results VALUES (?, ?, ?, ?, ?, 'zlib', ?)",
                            (rid, model, now, now, len(blob), sqlite3.Binary(blob)))
                self._evict(con, rid)
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
        except sqlite3.Error as exc:
            self._failed("put", exc)
            return False
        return True

    def _evict(self, con: sqlite3.Connection, keep: str) -> None:
        total = con.execute("SELECT COALESCE(SUM(size), 0) FROM results").fetchone()[0]
        if total <= self.max_bytes:
            return
        target = EVICT_TO * self.max_bytes
        rows = con.execute("SELECT id, size FROM results WHERE id != ? ORDER BY accessed",
                           (keep,))
        victims = []
        for rid, size in rows:
            if total <= target:
                break
            victims.append((rid,))
            total -= size
        con.executemany("DELETE FROM results WHERE id = ?", victims)
        self.evictions += len(victims)
        log.info("result store: evicted %d least recently used results", len(victims))

    def stats(self) -> dict[str, int]:
        """Number of results and their total compressed size [bytes]."""
        if not self.usable:
            return {"results": 0, "bytes": 0}
        try:
            n, size = self._connection().execute(
                "SELECT COUNT(*), COALESCE(SUM(size), 0) FROM results").fetchone()
        except sqlite3.Error as exc:
            self._failed("stats", exc)
            return {"results": 0, "bytes": 0}
        return {"results": int(n), "bytes": int(size)}

    def ids(self) -> list[str]:
        if not self.usable:
            return []
        try:
            return [r[0] for r in self._connection().execute("SELECT id FROM results")]
        except sqlite3.Error as exc:
            self._failed("ids", exc)
            return []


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

    def put(self, rid: str, model: str, data: bytes) -> None:
        try:
            self._queue.put_nowait((rid, model, data))
        except queue.Full:
            self.dropped += 1
            log.warning("result store writer is behind; result %s not stored", rid[:12])

    def flush(self, timeout: float | None = None) -> None:
        """Wait until every queued result is stored."""
        done = threading.Event()
        self._queue.put(done, timeout=timeout)
        done.wait(timeout)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if isinstance(item, threading.Event):
                item.set()
                continue
            rid, model, data = item
            try:
                self.store.put(rid, model, compress(data, self.level))
            except (zlib.error, MemoryError) as exc:
                log.error("storing result %s: %s", rid[:12], exc)

    def close(self, timeout: float = 30.0) -> None:
        """Store what is queued, then stop."""
        self._queue.put(None, timeout=timeout)
        self._thread.join(timeout)
