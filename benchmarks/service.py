"""The trajectory service: round trips, overhead, batch throughput, result size.

    python benchmarks/service.py [--requests 200] [--batch 24]

* Stored-result round trip of the reference line task (robot, exact, 4001 samples) over
  Zenoh and over HTTP: the task is sent again and answered from the store (p50/p99).
  Target: Zenoh p50 under 10 ms.
* Service overhead over an in-process solve: the same task solved on every request (no
  store, no cache) against ``solve_task`` + encoding in this process. Target under 20 %.
* Batch throughput with one and with two replicas (``flexinv serve`` subprocesses, one
  worker each, no store) for distinct line tasks. Target: two at least 1.6x one on 2 cores.
* Result size of the line task: JSON and compressed as stored.

Prints a Markdown section on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from importlib import resources
from pathlib import Path

from _common import cpu_seconds, free_port, progress, table

from flexinv.client.commands.batch import BatchRunner, Item, Progress, prepare_items
from flexinv.client.remote import HttpClient, ZenohClient
from flexinv.schemas import json_io
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig
from flexinv.service.store import compress
from flexinv.solvers.tasks import solve_task


def line_task() -> dict:
    path = resources.files("flexinv.client.examples").joinpath("line_exact.json")
    return json.loads(path.read_text(encoding="utf-8"))


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def times_of(fn, n: int, warmup: int = 5) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def round_trips(n: int, tmp: Path) -> tuple[list[list], int, int]:
    proc, zport, hport = start_replica(tmp, "rt", workers=2, store=tmp / "rt.sqlite3")
    task = json_io.dumps(line_task())
    try:
        with ZenohClient([f"tcp/127.0.0.1:{zport}"], timeout=60) as zc, \
                HttpClient(f"http://127.0.0.1:{hport}", timeout=60) as hc:
            result = zc.submit(task)  # solved and stored
            rid = json.loads(result)["id"]
            progress(f"round trips: {n} per transport")
            rows = []
            for name, fn in (
                    ("Zenoh, task -> stored result", lambda: zc.submit(task)),
                    ("Zenoh, ?id= lookup", lambda: zc.fetch(rid, "flexible_parallel_robot")),
                    ("HTTP, POST task -> stored result", lambda: hc.submit(task)),
                    ("HTTP, GET /v1/inversions/<id>", lambda: hc.fetch(rid))):
                ts = times_of(fn, n)
                rows.append([name, percentile(ts, 50) * 1e3, percentile(ts, 99) * 1e3])
    finally:
        stop_replica(proc)
    return rows, len(result), len(compress(result, ServiceConfig().compress_level))


def overhead(n: int) -> list[list]:
    """Service solves against in-process solves, interleaved (same machine load)."""
    doc = line_task()
    progress(f"overhead: {n} solves in-process, over Zenoh and over HTTP, interleaved")

    def inproc() -> None:
        json_io.dumps(solve_task(copy.deepcopy(doc)).document())

    zport = free_port()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(f"tcp/127.0.0.1:{zport}",),
                        workers=1, store=None, memory_cache_bytes=0)
    task = json_io.dumps(doc)
    t_in, t_z, t_h = [], [], []
    with Service(cfg) as svc, ZenohClient([f"tcp/127.0.0.1:{zport}"], timeout=120) as zc, \
            HttpClient(svc.http_url, timeout=120) as hc:
        for k in range(n + 3):
            for fn, out in ((inproc, t_in), (lambda: zc.submit(task), t_z),
                            (lambda: hc.submit(task), t_h)):
                t0 = time.perf_counter()
                fn()
                if k >= 3:  # warm-up
                    out.append(time.perf_counter() - t0)
    base = statistics.median(t_in)
    return [["in-process solve_task + encode", base * 1e3, "-"],
            ["service over Zenoh (solved each time)", statistics.median(t_z) * 1e3,
             f"{(statistics.median(t_z) / base - 1) * 100:.1f} %"],
            ["service over HTTP (solved each time)", statistics.median(t_h) * 1e3,
             f"{(statistics.median(t_h) / base - 1) * 100:.1f} %"]]


def start_replica(tmp: Path, name: str, workers: int = 1, store: Path | None = None,
                  extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen, int, int]:
    """A ``flexinv serve`` on free loopback ports (``extra``: more arguments), once its
    /healthz answers: (process, Zenoh port, HTTP port)."""
    zport, hport = free_port(), free_port()
    log = open(tmp / f"{name}.log", "wb")  # noqa: SIM115 (closed after the process)
    store_args = ["--store", str(store)] if store else ["--no-store"]
    proc = subprocess.Popen([sys.executable, "-m", "flexinv.client.cli", "serve",
                             "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--http",
                             f"127.0.0.1:{hport}", "--workers", str(workers), *store_args,
                             "--replica-id", name, *extra], stdout=subprocess.DEVNULL,
                            stderr=log)
    proc.log = log  # type: ignore[attr-defined]
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{hport}/healthz", timeout=2):
                return proc, zport, hport
        except OSError:
            time.sleep(0.2)
    stop_replica(proc)
    raise RuntimeError(f"replica {name} did not start")


def stop_replica(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
    proc.log.close()  # type: ignore[attr-defined]


def batch_tasks(n: int, salt: int) -> list[Item]:
    items = []
    for k in range(n):
        task = line_task()
        task["trajectory"]["end"] = [0.15 + 0.002 * k, -0.35]
        task["name"] = f"bench-{salt}-{k}"
        items.append(Item(f"t{k}", json_io.dumps(task)))
    prepare_items(items)
    return items


def batch_throughput(n: int, tmp: Path) -> list[list]:
    procs = [start_replica(tmp, f"bench{k}") for k in range(2)]
    rows = []
    try:
        for count in (1, 2):
            endpoints = [f"tcp/127.0.0.1:{z}" for _, z, _ in procs[:count]]
            out = tmp / f"out{count}"
            out.mkdir()
            with ZenohClient(endpoints, timeout=300) as zc:
                warm = batch_tasks(2 * count, salt=100 + count)
                BatchRunner(zc, warm, out, Progress(len(warm), False), 300, 10).run()
                items = batch_tasks(n, salt=count)
                progress(f"batch: {n} tasks on {count} replica(s)")
                cpu0 = sum(cpu_seconds(p.pid) for p, _, _ in procs)
                t0 = time.perf_counter()
                BatchRunner(zc, items, out, Progress(n, False), 300, 10).run()
                dt = time.perf_counter() - t0
                cpu = sum(cpu_seconds(p.pid) for p, _, _ in procs) - cpu0
            done = sum(i.status == "done" for i in items)
            rows.append([count, done, dt, cpu, cpu / dt, done / dt])
    finally:
        for proc, _, _ in procs:
            stop_replica(proc)
    rows[1].append(f"{rows[1][5] / rows[0][5]:.2f}x")
    rows[0].append("1.00x")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--solves", type=int, default=20)
    parser.add_argument("--batch", type=int, default=24)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rt, size, stored = round_trips(args.requests, tmp)
        ov = overhead(args.solves)
        bt = batch_throughput(args.batch, tmp)
    print("## Service\n")
    print("Reference line task (robot, exact, 4001 samples), service on loopback with 2 "
          "worker processes.\n")
    print(table(["stored-result round trip", "p50 [ms]", "p99 [ms]"], rt))
    print("\nTarget: Zenoh p50 under 10 ms.\n")
    print(table(["solve of the line task", "median [ms]", "overhead"], ov))
    print("\nTarget: overhead under 20 %.\n")
    print(table(["replicas", "tasks", "wall [s]", "replica CPU [s]", "cores used",
                 "tasks/s", "speed-up"], bt))
    print(f"\nTarget: two replicas at least 1.6x one (2 cores). Load average during the run: "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; 'cores used' is the CPU time "
          "of the replicas (serve + workers) over the wall time.\n")
    print(table(["line task result", "bytes"],
                [["JSON", size], ["stored (zlib)", stored],
                 ["ratio", f"{stored / size:.2f}"]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
