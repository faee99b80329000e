"""Load: mixed load from 32 concurrent clients over Zenoh and HTTP against
``flexinv serve`` with 2 workers.

The load is closed-loop: each of the 32 client threads has at most one request in flight
and thinks for a random 0 to ``THINK`` s between requests. At most 32 tasks can thus wait
for a worker, fewer than the queue depth (64), so ``busy`` is not an expected outcome here
and counts as an unexpected error, like every other error reply.

Half of the requests repeat a *stored* task (a small set solved once before the load
starts, then answered from the store) and half are *new* tasks (unique: the cart's line
with its own end point, rigid or exact method: 15 to 100 ms of solving each). Every reply is
matched with its expectation: the first reply to each stored task is schema-checked and
equal, apart from the timing diagnostics, to the document solved in this process, and every
later stored reply must be those very bytes; new replies are schema-checked, carry the id
of their task and end at its end point, and a deterministic sample of them is solved again
in this process after the load and compared the same way.

Before the load, large unique results fill the service's in-memory result cache past its
bound (``ServiceConfig.memory_cache_bytes``), so that the memory measured after the warm-up
is that of a full, bounded cache and its growth shows leaks, not the cache filling. The
load then runs a warm-up (5 s at scale ``ci``, 15 s at ``full``; not measured) and 15 s
(``ci``) or 60 s (``full``); throughput and latency are those of the requests sent in the
measured window, the memory growth is that of the RSS of the serve process and its workers
from the end of the warm-up to the end of the load.

``test_http_connection_burst``: 32 HTTP clients with no think time, a new connection per
request, on a stored 1 MB result: no connection may be reset or refused.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import random
import signal
import socket
import sqlite3
import threading
import time
from pathlib import Path

import pytest
from load_helpers import (
    Outcome,
    RssSampler,
    descendants,
    parse_metrics,
    percentile,
    read_answer,
    rss_bytes,
    samples_task,
)
from service_helpers import (
    CART,
    TOKEN,
    cart_rigid,
    comparable,
    example,
    free_port,
    http_request,
    start_serve,
    stop,
    wait_healthy,
)

from flexinv.client.remote import ZenohClient
from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.service.config import MiB, ServiceConfig
from flexinv.solvers.tasks import prepare, solve_task

#: (warm-up, measured) duration of the load [s] per scale
DURATIONS = {"ci": (5.0, 15.0), "full": (15.0, 60.0)}
#: concurrent client threads, half over Zenoh, half over HTTP
CLIENTS = 32
#: Zenoh sessions shared by the Zenoh client threads (a session is thread-safe)
ZENOH_SESSIONS = 4
#: longest think time of a client between two requests [s]
THINK = 0.05
#: share of requests that repeat a stored task
P_STORED = 0.5
#: every n-th new task is solved again locally and compared after the load, per scale
SAMPLE_EVERY = {"ci": 4, "full": 10}
#: time limit of one request [s]: a generous bound, since the machine may be loaded
REQUEST_TIMEOUT = 120.0
#: memory growth target after warm-up [%]
GROWTH_TARGET = 20.0


def _robot_line(method: str, end: list[float]) -> dict:
    task = example("line_exact")
    task["method"] = method
    task["trajectory"]["end"] = end
    return task


#: the stored set: submitted once before the load, then repeated (results of 0.13 to 1 MB)
STORED_TASKS: tuple[dict, ...] = (
    cart_rigid(end=0.05),
    cart_rigid(end=-0.04),
    cart_rigid(end=0.08, method="exact"),
    _robot_line("exact", [0.2, -0.35]),
    _robot_line("rigid", [0.15, -0.40]),
)


def fill_task(serial: int) -> dict:
    """A large result (about 3.9 MB: the robot's rigid line over 8 s), unique per serial,
    to fill the service's in-memory cache to its bound during the warm-up."""
    task = _robot_line("rigid", [0.1 + 1e-4 * serial, -0.4])
    task["horizon"] = [0.0, 8.0]
    return task


def new_task(serial: int) -> dict:
    """The new task number ``serial``: unique end point, rigid or exact method."""
    return cart_rigid(end=0.03 + 5e-6 * serial, method="rigid" if serial % 2 else "exact")


class LoadRun:
    """The shared state of the client threads: outcomes, kept replies, serial numbers."""

    def __init__(self, url: str, first_replies: list[bytes], t_end: float,
                 sample_every: int):
        self.url = url
        self.sample_every = sample_every
        self.first_replies = first_replies
        self.stored_bodies = [json_io.dumps(t) for t in STORED_TASKS]
        self.stored_models = [t["model"]["name"] for t in STORED_TASKS]
        self.t_end = t_end
        self.outcomes: list[Outcome] = []
        self.kept: dict[int, bytes] = {}  # serial -> reply of a sampled new task
        self._serials = itertools.count()
        self._lock = threading.Lock()

    def next_serial(self) -> int:
        with self._lock:
            return next(self._serials)

    # ------------------------------------------------------------------ one request
    def _send(self, transport: str, zc: ZenohClient | None, body: bytes, model: str
              ) -> tuple[bytes, str | None]:
        """(reply bytes, cache header or None); raises FlexinvError for an error reply."""
        if transport == "zenoh":
            return zc.submit(body, model=model, timeout=REQUEST_TIMEOUT), None
        status, data, headers = http_request(self.url + "/v1/inversions", "POST", body,
                                             timeout=REQUEST_TIMEOUT)
        if status != 200:
            err = json.loads(data)["error"]
            raise FlexinvError(err["code"], f"HTTP {status}: {err['message']}")
        return data, headers.get("X-Flexinv-Cache")

    def _check(self, kind: str, key: int, data: bytes, cache: str | None) -> str | None:
        """What is wrong with a reply (None: nothing)."""
        if cache is not None and cache != ("hit" if kind == "stored" else "miss"):
            return f"X-Flexinv-Cache: {cache} for a {kind} task"
        if kind == "stored":
            # the first reply was schema-checked and compared with the local solution
            # before the load; a stored answer is those very bytes (diagnostics included)
            if data != self.first_replies[key]:
                return f"stored task {key}: reply differs from the local solution"
            return None
        doc = json.loads(data)
        validation.validate(doc, "result")
        task = new_task(key)
        _, rid, _ = prepare(task)
        if doc["id"] != rid:
            return f"new task {key}: reply id {doc['id'][:12]} is not the task's {rid[:12]}"
        r_desired = json_io.decode_array(doc["signals"]["r_desired"])
        if abs(float(r_desired[-1, 0]) - task["trajectory"]["end"][0]) > 1e-9:
            return f"new task {key}: r_desired ends at {r_desired[-1, 0]}, not at the end point"
        if key % self.sample_every == 0:
            with self._lock:
                self.kept[key] = data
        return None

    def client(self, index: int, transport: str, zc: ZenohClient | None) -> None:
        rng = random.Random(index)
        while time.monotonic() < self.t_end:
            if rng.random() < P_STORED:
                kind, key = "stored", rng.randrange(len(STORED_TASKS))
                body, model = self.stored_bodies[key], self.stored_models[key]
            else:
                kind, key = "new", self.next_serial()
                body, model = json_io.dumps(new_task(key)), CART
            t0 = time.monotonic()
            error = None
            try:
                data, cache = self._send(transport, zc, body, model)
                latency = time.monotonic() - t0
                error = self._check(kind, key, data, cache)
            except FlexinvError as exc:
                latency = time.monotonic() - t0
                error = f"{exc.code}: {exc}"
            except Exception as exc:  # noqa: BLE001 (a test thread records, never dies)
                latency = time.monotonic() - t0
                error = f"{type(exc).__name__}: {exc}"
            with self._lock:
                self.outcomes.append(Outcome(transport, kind, t0, latency, error, key))
            time.sleep(rng.uniform(0.0, THINK))


def _metric(metrics: dict, name: str, **labels: str) -> float:
    return metrics.get((name, frozenset(labels.items())), 0.0)


class QueuePoller:
    """Polls the ``queue_depth`` gauge of ``/metrics`` every second on its own thread
    (context manager); ``depths`` holds what it read."""

    def __init__(self, url: str):
        self.url = url
        self.depths: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="queue-poller", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            status, text, _ = http_request(self.url + "/metrics", timeout=30.0)
            if status == 200:
                self.depths.append(_metric(parse_metrics(text.decode("utf-8")),
                                           "flexinv_queue_depth"))

    def __enter__(self) -> QueuePoller:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(40.0)


def fill_cache(url: str, threads: int = 2) -> int:
    """Fill the service's in-memory result cache past its bound with large unique results
    (so that the memory measured after the warm-up is that of a full, bounded cache);
    every reply is schema-checked and must carry its task's id. Returns the number sent."""
    target = 1.1 * ServiceConfig().memory_cache_bytes
    lock = threading.Lock()
    state = {"bytes": 0, "serial": 0, "failures": []}

    def filler() -> None:
        while True:
            with lock:
                if state["bytes"] >= target or state["failures"]:
                    return
                serial = state["serial"]
                state["serial"] += 1
            task = fill_task(serial)
            status, data, _ = http_request(url + "/v1/inversions", "POST", json_io.dumps(task),
                                           timeout=REQUEST_TIMEOUT)
            problem = None
            if status != 200:
                problem = f"fill task {serial}: HTTP {status} {data[:200]!r}"
            else:
                doc = json.loads(data)
                validation.validate(doc, "result")
                if doc["id"] != prepare(task)[1]:
                    problem = f"fill task {serial}: wrong id"
            with lock:
                state["bytes"] += len(data)
                if problem:
                    state["failures"].append(problem)

    workers = [threading.Thread(target=filler, name=f"fill-{i}", daemon=True)
               for i in range(threads)]
    for t in workers:
        t.start()
    for t in workers:
        t.join(600.0)
    assert not any(t.is_alive() for t in workers), "cache fill did not finish"
    assert not state["failures"], state["failures"]
    return state["serial"]


@pytest.fixture
def serve(tmp_path):
    """``flexinv serve``: 2 workers, its own store file, bearer token, loopback ports."""
    zport, hport = free_port(), free_port()
    store = tmp_path / "load.sqlite3"
    proc = start_serve(tmp_path, "load", zport, hport, workers=2, store=str(store),
                       extra=("--http-token", TOKEN, "--task-timeout", "60"))
    try:
        wait_healthy(proc, hport)
        yield proc, f"tcp/127.0.0.1:{zport}", f"http://127.0.0.1:{hport}", store
    finally:
        stop(proc)


@pytest.mark.slow  # over 15 s; `make reliability` runs it at full scale
def test_mixed_load(serve, figures, tmp_path, scale):
    """32 clients, Zenoh and HTTP, stored and new tasks: every reply right, no error,
    bounded memory, metrics consistent with the requests made, the service healthy."""
    proc, endpoint, url, store_path = serve
    warmup, measure = DURATIONS[scale]

    # the expected documents, solved in this process (and the model cache warmed for
    # the checks the client threads make)
    references = [comparable(solve_task(t).document()) for t in STORED_TASKS]
    prepare(new_task(0))

    # the stored set: solved once by the service, then the load repeats it
    first_replies = []
    for key, task in enumerate(STORED_TASKS):
        status, data, headers = http_request(url + "/v1/inversions", "POST",
                                             json_io.dumps(task), timeout=REQUEST_TIMEOUT)
        assert status == 200, data[:300]
        assert headers.get("X-Flexinv-Cache") == "miss"
        doc = json.loads(data)
        validation.validate(doc, "result")
        assert comparable(doc) == references[key], f"stored task {key} differs"
        first_replies.append(data)
    n_fill = fill_cache(url)

    with RssSampler(proc.pid, interval=1.0) as rss, QueuePoller(url) as queue:
        t_start = time.monotonic()
        t_warm = t_start + warmup
        run = LoadRun(url, first_replies, t_warm + measure, SAMPLE_EVERY[scale])
        zenoh_threads = CLIENTS // 2
        clients = [ZenohClient(connect=[endpoint], timeout=REQUEST_TIMEOUT)
                   for _ in range(ZENOH_SESSIONS)]
        for zc in clients:
            zc.open()
        try:
            threads = []
            for i in range(CLIENTS):
                transport = "zenoh" if i < zenoh_threads else "http"
                zc = clients[i % ZENOH_SESSIONS] if transport == "zenoh" else None
                threads.append(threading.Thread(target=run.client, args=(i, transport, zc),
                                                name=f"load-client-{i}", daemon=True))
            for t in threads:
                t.start()
            # bounded: the last request may start just before the end and take its timeout
            for t in threads:
                t.join(max(1.0, run.t_end + REQUEST_TIMEOUT + 30.0 - time.monotonic()))
            hung = [t.name for t in threads if t.is_alive()]
        finally:
            for zc in clients:
                zc.close()
        t_done = time.monotonic()
        time.sleep(1.5)  # one more RSS sample after the last reply
    assert not hung, f"client threads still waiting past every timeout: {hung}"

    outcomes = list(run.outcomes)
    measured = [o for o in outcomes if t_warm <= o.start < run.t_end]
    window = t_done - t_warm
    errors = [o for o in outcomes if o.error is not None]
    busy = [o for o in errors if o.error.startswith("busy")]

    # ----------------------------------------------------------------- throughput, latency
    figures.record("Load", "concurrent clients (half Zenoh, half HTTP)", CLIENTS, "clients")
    figures.record("Load", "service workers", 2, "processes")
    figures.record("Load", "load duration after warm-up", measure, "s")
    figures.record("Load", "requests, whole run (warm-up included)",
                   len(outcomes) + len(STORED_TASKS) + n_fill, "requests")
    figures.record("Load", "throughput, all requests", len(measured) / window, "req/s")
    for kind in ("stored", "new"):
        for transport in ("zenoh", "http"):
            sel = [o for o in measured if o.kind == kind and o.transport == transport]
            lat = [o.latency * 1e3 for o in sel if o.error is None]
            figures.record("Load", f"throughput, {kind} tasks over {transport}",
                           len(sel) / window, "req/s")
            figures.record("Load", f"p50 latency, {kind} tasks over {transport}",
                           percentile(lat, 50), "ms")
            figures.record("Load", f"p99 latency, {kind} tasks over {transport}",
                           percentile(lat, 99), "ms")
        lat = [o.latency * 1e3 for o in measured if o.kind == kind and o.error is None]
        figures.record("Load", f"p50 latency, {kind} tasks", percentile(lat, 50), "ms")
        figures.record("Load", f"p99 latency, {kind} tasks", percentile(lat, 99), "ms")
    figures.record("Load", "largest queue depth seen (queue bound 64)",
                   max(queue.depths, default=math.nan), "tasks")
    figures.record("Load", "unexpected errors", len(errors), "replies", target="0")
    figures.record("Load", "busy replies (closed-loop load below the queue depth)",
                   len(busy), "replies", target="0")

    # ----------------------------------------------------------------- sampled new tasks
    kept = dict(run.kept)
    mismatched = [serial for serial, data in sorted(kept.items())
                  if comparable(json.loads(data)) != comparable(
                      solve_task(new_task(serial)).document())]
    n_stored = sum(1 for o in outcomes if o.kind == "stored")
    n_new = sum(1 for o in outcomes if o.kind == "new")
    figures.record("Load", "replies checked against their expected result",
                   sum(1 for o in outcomes if o.error is None), "replies")
    figures.record("Load", "new-task replies solved again locally and compared", len(kept),
                   "replies")
    figures.record("Load", "replies differing from the expected result", len(mismatched) + sum(
        1 for o in errors if "differs" in o.error or "is not the task" in o.error), "replies",
                   target="0")

    # ----------------------------------------------------------------- memory
    base, base_per = rss.at(t_warm)
    end, end_per = rss.samples[-1][1], rss.samples[-1][2]
    peak = max(r for ts, r, _ in rss.samples if ts >= t_warm)
    growth = 100.0 * (end - base) / base
    assert math.isfinite(growth) and base > 0
    processes = len(end_per)
    figures.record("Load", "service RSS after warm-up (serve + workers)", base / 2**20, "MiB")
    figures.record("Load", "service RSS at the end of the load", end / 2**20, "MiB")
    figures.record("Load", "service memory growth after warm-up", growth, "%",
                   target=f"< {GROWTH_TARGET:g} %")
    figures.record("Load", "service memory peak growth after warm-up",
                   100.0 * (peak - base) / base, "%")
    # split: the serve process itself, and its children (workers, resource tracker)
    serve_pid = proc.pid
    kids_base = sum(v for p, v in base_per.items() if p != serve_pid)
    kids_end = sum(v for p, v in end_per.items() if p != serve_pid)
    figures.record("Load", "memory growth after warm-up, serve process", 100.0 * (
        end_per.get(serve_pid, 0) - base_per[serve_pid]) / base_per[serve_pid], "%")
    figures.record("Load", "memory growth after warm-up, worker processes",
                   100.0 * (kids_end - kids_base) / max(kids_base, 1), "%")
    figures.record("Load", "RSS of the serve process after warm-up / at the end",
                   f"{base_per[serve_pid] / 2**20:.0f} / {end_per.get(serve_pid, 0) / 2**20:.0f}",
                   "MiB")
    figures.record("Load", "RSS of its child processes after warm-up / at the end",
                   f"{kids_base / 2**20:.0f} / {kids_end / 2**20:.0f}", "MiB")

    # ----------------------------------------------------------------- the service after
    status, body, _ = http_request(url + "/healthz", timeout=30.0)
    health = json.loads(body)
    status_m, text, _ = http_request(url + "/metrics", timeout=30.0)
    assert status_m == 200
    metrics = parse_metrics(text.decode("utf-8"))
    n_zenoh = sum(1 for o in outcomes if o.transport == "zenoh")
    n_http = sum(1 for o in outcomes if o.transport == "http") + len(STORED_TASKS) + n_fill
    m_zenoh = _metric(metrics, "flexinv_requests_total", transport="zenoh", kind="task")
    m_http = _metric(metrics, "flexinv_requests_total", transport="http", kind="task")
    m_errors = sum(v for (name, _), v in metrics.items() if name == "flexinv_errors_total")
    hits = _metric(metrics, "flexinv_cache_hits_total")
    misses = _metric(metrics, "flexinv_cache_misses_total")
    restarts = _metric(metrics, "flexinv_worker_restarts_total")
    solves = _metric(metrics, "flexinv_solve_seconds_count")
    figures.record("Load", "mean worker solve time per task (all tasks of the run)",
                   1e3 * _metric(metrics, "flexinv_solve_seconds_sum") / max(solves, 1), "ms")

    # the store, once the service has shut down cleanly (its writer drains on close)
    stop(proc)
    assert proc.returncode == 0, f"flexinv serve exited with {proc.returncode}"
    with contextlib.closing(sqlite3.connect(f"file:{store_path}?mode=ro", uri=True)) as con:
        stored_rows = con.execute("SELECT COUNT(*) FROM results").fetchone()[0]
    log_text = Path(tmp_path / "load.log").read_text(encoding="utf-8", errors="replace")
    # the store is a cache: a result its writer could not keep up with is answered, logged
    # and not stored (solved again if asked again); every solved result is one or the other
    dropped = log_text.count("result store writer is behind")
    figures.record("Load", "results written to the store / results solved",
                   f"{stored_rows} / {int(misses)}", target="all")
    figures.record("Load", "results answered but not stored (store writer behind, logged)",
                   dropped, "results", target="0, at most 1 % of the results solved")

    # ----------------------------------------------------------------- assertions
    assert not errors, (f"{len(errors)} unexpected errors, e.g. "
                        f"{[o.error for o in errors[:5]]}")
    assert not mismatched, f"new tasks {mismatched[:10]} differ from the local solution"
    assert len(kept) >= 5, f"only {len(kept)} new-task replies kept for the comparison"
    assert n_stored > 0 and n_new > 0
    assert queue.depths and max(queue.depths) < 64, queue.depths
    assert growth < GROWTH_TARGET, f"service RSS grew {growth:.1f} % after warm-up " \
                                   f"({base / 2**20:.0f} -> {end / 2**20:.0f} MiB)"
    assert processes >= 3, f"RSS sampled over {processes} processes (serve + 2 workers)"
    assert status == 200 and health["status"] == "ok", health
    assert health["workers_alive"] == 2 and health["queue_depth"] == 0
    assert health["running"] == 0, health
    # every request this test made reached the core, and nothing else did
    assert m_zenoh == n_zenoh, (m_zenoh, n_zenoh)
    assert m_http == n_http, (m_http, n_http)
    assert m_errors == 0, {k: v for k, v in metrics.items() if k[0] == "flexinv_errors_total"}
    # new tasks are unique: each one solved once; the stored set answered from the store
    assert misses == len(STORED_TASKS) + n_fill + n_new, (misses, n_fill, n_new)
    assert hits == n_stored, (hits, n_stored)
    assert _metric(metrics, "flexinv_coalesced_total") == 0
    assert restarts == 0
    assert solves == misses
    assert stored_rows + dropped == misses, f"{stored_rows} results stored and {dropped} " \
                                            f"dropped of {int(misses)} solved"
    assert dropped <= 0.01 * misses, f"store writer dropped {dropped} of {int(misses)}"


#: requests per client of the HTTP connection burst, per scale
BURST_REQUESTS = {"ci": 30, "full": 100}


def test_http_connection_burst(serve, figures, scale):
    """32 HTTP clients at once, each opening a new connection per request (as urllib does)
    for a stored 1 MB result, without think time: every connection is accepted and
    answered with the stored document; none is reset."""
    _, _, url, _ = serve
    body = json_io.dumps(STORED_TASKS[3])
    status, first, _ = http_request(url + "/v1/inversions", "POST", body,
                                    timeout=REQUEST_TIMEOUT)
    assert status == 200, first[:300]
    assert comparable(json.loads(first)) == comparable(solve_task(STORED_TASKS[3]).document())
    n = BURST_REQUESTS[scale]
    lock = threading.Lock()
    latencies: list[float] = []
    failures: list[str] = []

    def client() -> None:
        for _ in range(n):
            t0 = time.monotonic()
            try:
                status, data, headers = http_request(url + "/v1/inversions", "POST", body,
                                                     timeout=REQUEST_TIMEOUT)
                problem = None
                if status != 200 or data != first or headers.get("X-Flexinv-Cache") != "hit":
                    problem = f"HTTP {status}, {len(data)} bytes, not the stored document"
            except OSError as exc:  # ConnectionResetError, refused, timeout
                problem = f"{type(exc).__name__}: {exc}"
            with lock:
                latencies.append(time.monotonic() - t0)
                if problem:
                    failures.append(problem)

    threads = [threading.Thread(target=client, name=f"burst-{i}", daemon=True)
               for i in range(CLIENTS)]
    t_start = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(1.0, t_start + n * REQUEST_TIMEOUT - time.monotonic()))
    elapsed = time.monotonic() - t_start
    assert not any(t.is_alive() for t in threads), "burst clients still waiting"
    resets = sum(1 for f in failures if f.startswith("ConnectionResetError"))
    figures.record("Load", "HTTP burst: concurrent clients, new connection per request",
                   CLIENTS, "clients")
    figures.record("Load", "HTTP burst: requests", len(latencies), "requests")
    figures.record("Load", "HTTP burst: throughput (1 MB stored result)",
                   len(latencies) / elapsed, "req/s")
    figures.record("Load", "HTTP burst: p99 latency",
                   percentile([x * 1e3 for x in latencies], 99), "ms")
    figures.record("Load", "HTTP burst: connections reset", resets, "connections",
                   target="0")
    figures.record("Load", "HTTP burst: failed requests", len(failures), "requests",
                   target="0")
    assert len(latencies) == CLIENTS * n
    assert not failures, f"{len(failures)} of {len(latencies)} requests failed: " \
                         f"{sorted(set(failures))[:5]}"


# --------------------------------------------------------------------------- large tasks

#: size of a "maximum-size" task [bytes]: just under the service's default body limit
LARGE = {"ci": 15 * MiB, "full": 15 * MiB}
#: large tasks queued at once in the memory test
QUEUED_LARGE = 8
#: the serve process's RSS grows by at most the bytes it holds plus this many times
#: ``ServiceConfig.validate_max_bytes`` (its docstring)
SERVE_FACTOR = 24
#: a worker's RSS while it parses and validates a task grows by at most this many times
#: the task's size (``ServiceConfig.max_body_bytes``' docstring)
WORKER_FACTOR = 24


def _raw_post(port: int, body: bytes, timeout: float = REQUEST_TIMEOUT) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    sock.sendall(b"POST /v1/inversions HTTP/1.1\r\nHost: t\r\nAuthorization: Bearer "
                 + TOKEN.encode() + b"\r\nContent-Length: %d\r\nConnection: close\r\n\r\n"
                 % len(body) + body)
    return sock


def _gauge(url: str, name: str) -> float:
    status, text, _ = http_request(url + "/metrics", timeout=30.0)
    assert status == 200
    return _metric(parse_metrics(text.decode("utf-8")), name)


@pytest.mark.slow  # over 15 s; `make reliability` runs it at full scale
def test_queued_large_tasks_stay_within_the_memory_budget(tmp_path, figures, scale):
    """Eight maximum-size (15 MiB) sampled-trajectory tasks wait for the one worker (held
    by SIGSTOP on a cheap task): the serve process holds each as its bytes only, within
    the documented budget (its idle RSS plus the bytes it holds plus ``SERVE_FACTOR``
    times ``validate_max_bytes``), and gives most of it back once they are dropped (their client
    hung up). A worker handling one such task stays within its idle RSS plus
    ``WORKER_FACTOR`` times the task's size."""
    cfg = ServiceConfig()
    size = LARGE[scale]
    zport, hport = free_port(), free_port()
    proc = start_serve(tmp_path, "memory", zport, hport, workers=1,
                       extra=("--http-token", TOKEN, "--task-timeout", "1800"))
    url = f"http://127.0.0.1:{hport}"
    bodies = [samples_task(size, seed=k) for k in range(QUEUED_LARGE + 1)]
    socks: list[socket.socket] = []
    worker = None
    try:
        wait_healthy(proc, hport)
        (worker,) = [p for p in descendants(proc.pid)
                     if Path(f"/proc/{p}/comm").read_text().strip() == "flexinv-worker"]
        status, _, _ = http_request(url + "/v1/inversions", "POST",
                                    json_io.dumps(cart_rigid(0.071)))
        assert status == 200
        serve0, worker0 = rss_bytes(proc.pid), rss_bytes(worker)
        os.kill(worker, signal.SIGSTOP)  # the worker takes the next task and sits on it
        held = _raw_post(hport, json_io.dumps(cart_rigid(0.073)))
        wait_until_true(lambda: _gauge(url, "flexinv_tasks_running") == 1)
        with RssSampler(proc.pid, interval=0.1) as sampler:
            senders = [threading.Thread(target=lambda b=b: socks.append(_raw_post(hport, b)),
                                        daemon=True) for b in bodies[:QUEUED_LARGE]]
            for t in senders:
                t.start()
            wait_until_true(lambda: _gauge(url, "flexinv_queue_depth") == QUEUED_LARGE,
                            timeout=900.0)
            queued_bytes = _gauge(url, "flexinv_queued_bytes")
            time.sleep(1.0)  # the plateau is sampled a while
            plateau = rss_bytes(proc.pid)
        peak_serve = max(per.get(proc.pid, 0) for _, _, per in sampler.samples)
        for s in socks:  # the client hangs up: the queued tasks are dropped
            s.close()
        wait_until_true(lambda: _gauge(url, "flexinv_queue_depth") == 0)
        time.sleep(0.5)
        after = rss_bytes(proc.pid)
        os.kill(worker, signal.SIGCONT)
        assert read_answer(held)[0] == 200
        # one large task through the worker: its RSS while parsing and refusing it
        with RssSampler(proc.pid, interval=0.05) as wsampler:
            status, body = read_answer(_raw_post(hport, bodies[-1], timeout=900.0))
        peak_worker = max(per.get(worker, 0) for _, _, per in wsampler.samples)
    finally:
        for s in socks:
            s.close()
        if worker is not None:
            with contextlib.suppress(OSError):
                os.kill(worker, signal.SIGCONT)
        stop(proc)
    budget = queued_bytes + SERVE_FACTOR * cfg.validate_max_bytes
    after_budget = SERVE_FACTOR * cfg.validate_max_bytes
    f = "Load"
    figures.record(f, f"{QUEUED_LARGE} queued {size / MiB:.0f} MiB tasks: serve RSS idle / "
                      "plateau / peak", f"{serve0 / MiB:.0f} / {plateau / MiB:.0f} / "
                      f"{peak_serve / MiB:.0f}", "MiB")
    figures.record(f, f"{QUEUED_LARGE} queued large tasks: serve RSS growth (peak)",
                   (peak_serve - serve0) / MiB, "MiB",
                   f"<= queued bytes + {SERVE_FACTOR} x validate_max_bytes = "
                   f"{budget / MiB:.0f} MiB")
    figures.record(f, "large tasks dropped: serve RSS above idle", (after - serve0) / MiB,
                   "MiB", f"<= {SERVE_FACTOR} x validate_max_bytes = "
                          f"{after_budget / MiB:.0f} MiB")
    figures.record(f, f"worker handling one {size / MiB:.0f} MiB task: RSS idle / peak",
                   f"{worker0 / MiB:.0f} / {peak_worker / MiB:.0f}", "MiB",
                   f"growth <= {WORKER_FACTOR} x the task's size")
    assert status == 413 and json.loads(body)["error"]["details"]["limit"] == "horizon"
    assert queued_bytes >= QUEUED_LARGE * size * 0.99
    assert peak_serve - serve0 <= budget, (peak_serve - serve0) / MiB
    assert plateau - serve0 <= budget
    assert after - serve0 <= after_budget, (after - serve0) / MiB
    assert peak_worker - worker0 <= WORKER_FACTOR * size, (peak_worker - worker0) / MiB


def wait_until_true(predicate, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.05)


def test_large_zenoh_task_does_not_delay_stored_answers(tmp_path, figures, scale):
    """A maximum-size task sent over Zenoh by one client is parsed and validated off the
    Zenoh callback: another client's stored answers on the same key (Zenoh runs the
    callbacks of one queryable one at a time) keep coming while it is validated
    (the first one arrives before the large task's own answer, which is sent the moment
    its validation ends: its last sample time repeats, so it is refused at the end)."""
    size = LARGE[scale]
    zport, hport = free_port(), free_port()
    proc = start_serve(tmp_path, "hol", zport, hport, workers=1,
                       extra=("--http-token", TOKEN))
    url, endpoint = f"http://127.0.0.1:{hport}", f"tcp/127.0.0.1:{zport}"
    big = samples_task(size, seed=99, increasing=False)
    # a stored task of the same model: its queries reach the same queryable
    small = {"schema": "flexinv.task/1", "model": {"name": "flexible_parallel_robot"},
             "method": "rigid", "trajectory": {"kind": "rest", "position": [0.1, -0.5]},
             "horizon": [0.0, 0.05]}
    try:
        wait_healthy(proc, hport)
        with ZenohClient([endpoint], timeout=REQUEST_TIMEOUT) as za, \
                ZenohClient([endpoint], timeout=REQUEST_TIMEOUT) as zb:
            stored = zb.submit(small)
            quiet = []
            for _ in range(20):
                t0 = time.monotonic()
                assert zb.submit(small) == stored
                quiet.append(time.monotonic() - t0)
            tasks0 = _metric(parse_metrics(http_request(url + "/metrics")[1].decode()),
                             "flexinv_requests_total", transport="zenoh", kind="task")
            big_done: list[float] = []

            def send_big() -> None:
                try:
                    za.submit(big)
                except FlexinvError as exc:
                    assert exc.code == "invalid_task", exc
                big_done.append(time.monotonic())
            t = threading.Thread(target=send_big, daemon=True)
            t.start()
            # the large task has reached the service (it counts a task request first)
            wait_until_true(lambda: _metric(parse_metrics(
                http_request(url + "/metrics")[1].decode()), "flexinv_requests_total",
                transport="zenoh", kind="task") > tasks0)
            beside, first = [], None
            while not big_done:
                t0 = time.monotonic()
                assert zb.submit(small) == stored
                t1 = time.monotonic()
                beside.append(t1 - t0)
                first = t1 if first is None else first
            t.join(REQUEST_TIMEOUT)
    finally:
        stop(proc)
    assert first is not None and first < big_done[0]
    assert len(beside) >= 2
    f = "Load"
    figures.record(f, "stored answer over Zenoh, alone: p50 / max latency",
                   f"{percentile(quiet, 50) * 1e3:.1f} / {max(quiet) * 1e3:.1f}", "ms")
    figures.record(f, f"stored answer over Zenoh beside a {size / MiB:.0f} MiB task being "
                      "validated: p50 / p99 / max latency",
                   f"{percentile(beside, 50) * 1e3:.1f} / {percentile(beside, 99) * 1e3:.1f}"
                   f" / {max(beside) * 1e3:.1f}", "ms", "max < 50 ms (benchmark figure)")
    figures.record(f, "stored answers received while the large task was validated",
                   len(beside), "answers", ">= 2, the first before its validation ended")
