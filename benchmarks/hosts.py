"""Replicas beyond one host: the router's overhead, namespaced hosts, one result space.

    python benchmarks/hosts.py [--batch 24]

* Batch throughput of two replicas (``flexinv serve``, one worker each) on one host, as
  direct Zenoh peers on loopback against the same through a ``flexinv router`` (replicas
  and client in client mode): the router's overhead.
* The same batch with 1, 2 and 3 replicas, each on a host of its own (network namespaces
  on a bridge), through a router on a fourth and the client on a fifth. The hosts share
  this machine's cores, so the figure is the efficiency per core used (tasks per CPU
  second of the replicas), not a speed-up beyond the cores. Needs root (skipped if not).
* One result space: the batch solved on one replica, then asked of another (every task a
  miss there): the hit rate and the latency of a remote hit, against a local one; and the
  same new tasks sent to both replicas at once: solves per task (1.0: coalesced).

Prints a Markdown section on stdout; progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _common import cpu_seconds, free_port, progress, table

from flexinv.client.commands.batch import BatchRunner, Progress
from flexinv.client.remote import ZenohClient
from service import batch_tasks, percentile, start_replica, stop_replica

HERE = Path(__file__).resolve().parent
# the namespaced hosts of the service tests (one implementation for the test and this)
sys.path.insert(0, str(HERE.parent / "tests" / "service"))
from netns_hosts import FLEXINV, Hosts, unavailable  # noqa: E402

MODEL = "flexible_parallel_robot"


def timed_batch(zc: ZenohClient, n: int, salt: int, out: Path,
                pids: list[int]) -> tuple[float, int, float]:
    """(wall [s], tasks done, CPU [s] of the processes ``pids`` and their children) of one
    batch of ``n`` new tasks, after a warm-up batch."""
    out.mkdir(parents=True, exist_ok=True)
    warm = batch_tasks(4, salt=1000 + salt)
    BatchRunner(zc, warm, out, Progress(len(warm), False), 300, 30).run()
    items = batch_tasks(n, salt=salt)
    cpu0 = sum(cpu_seconds(pid) for pid in pids)
    t0 = time.perf_counter()
    BatchRunner(zc, items, out, Progress(n, False), 300, 30).run()
    wall = time.perf_counter() - t0
    cpu = sum(cpu_seconds(pid) for pid in pids) - cpu0
    return wall, sum(i.status == "done" for i in items), cpu


def router_overhead(n: int, tmp: Path) -> list[list]:
    rows = []
    for label in ("direct peers", "through a router"):
        progress(f"one host, 2 replicas, {label}: {n} tasks")
        router = None
        if label == "direct peers":
            procs = [start_replica(tmp, f"d{k}") for k in range(2)]
            endpoints, mode = [f"tcp/127.0.0.1:{z}" for _, z, _ in procs], None
        else:
            rport = free_port()
            router = subprocess.Popen([FLEXINV, "router", "--listen",
                                       f"tcp/127.0.0.1:{rport}"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            endpoints, mode = [f"tcp/127.0.0.1:{rport}"], "client"
            procs = [start_replica(tmp, f"r{k}", extra=("--zenoh-mode", "client",
                                                         "--zenoh-connect", endpoints[0]))
                     for k in range(2)]
        try:
            with ZenohClient(endpoints, timeout=300, mode=mode) as zc:
                _wait_count(zc, 2)
                pids = [p.pid for p, _, _ in procs] + ([router.pid] if router else [])
                wall, done, cpu = timed_batch(zc, n, len(rows) + 1, tmp / f"o{len(rows)}",
                                              pids)
        finally:
            for proc, _, _ in procs:
                stop_replica(proc)
            if router is not None:
                router.terminate()
                router.wait(30)
        rows.append([label, done, wall, done / wall, cpu / wall])
    rows[0].append("-")
    rows[1].append(f"{(1 - rows[1][3] / rows[0][3]) * 100:.1f} %")
    return rows


def _wait_count(zc: ZenohClient, count: int, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while len(zc.replicas(timeout=2)) < count:
        if time.monotonic() > deadline:
            raise RuntimeError(f"fewer than {count} replicas live")
        time.sleep(0.2)


#: the batch driver run on the client host (the replicas' processes are seen there too:
#: only the network is namespaced): prints {"wall": s, "done": n, "cpu": s}
DRIVE = """
import json, sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from hosts import timed_batch
from flexinv.client.remote import ZenohClient
with ZenohClient([sys.argv[2]], timeout=300, mode="client") as zc:
    wall, done, cpu = timed_batch(zc, int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5]),
                                  [int(p) for p in sys.argv[6:]])
print(json.dumps({"wall": wall, "done": done, "cpu": cpu}))
"""


def namespaced(n: int, tmp: Path) -> list[list] | str:
    reason = unavailable()
    if reason is not None:
        return f"skipped: namespaced hosts cannot be made here ({reason})"
    rows = []
    names = ["router", "client", "h1", "h2", "h3"]
    with Hosts(names, subnet="10.231.8") as hosts:
        ep = f"tcp/{hosts.address['router']}:7447"
        hosts.flexinv("router", ["router", "--listen", ep, "--zenoh-insecure"],
                      tmp / "ns-router.log")
        replicas = []
        for count in (1, 2, 3):
            name = f"h{count}"
            replicas.append(hosts.flexinv(name, [
                "serve", "--zenoh-mode", "client", "--zenoh-connect", ep, "--no-http",
                "--workers", "1", "--no-store", "--replica-id", name], tmp / f"ns-{name}.log"))
            hosts.wait_replicas("client", [ep], {f"h{k}" for k in range(1, count + 1)})
            progress(f"namespaced hosts, {count} replica(s): {n} tasks")
            res = hosts.run("client", [sys.executable, "-c", DRIVE, str(HERE), ep, str(n),
                                       str(10 + count), str(tmp / f"ns-out{count}"),
                                       *[str(p.pid) for p in replicas]], timeout=1800)
            if res.returncode != 0:
                raise RuntimeError(f"batch driver failed: {res.stderr[-2000:]}")
            got = json.loads(res.stdout.strip().splitlines()[-1])
            cores = got["cpu"] / got["wall"]
            rate = got["done"] / got["wall"]
            rows.append([count, got["done"], got["wall"], rate, cores, rate / cores])
    base = rows[0][5]
    for row in rows:
        row.append(f"{row[5] / base:.2f}")
    return rows


def result_space(n: int, tmp: Path) -> tuple[list[list], list[list]]:
    """Remote hits (latency, hit rate) and cross-replica coalescing, two peers on
    loopback with a store each."""
    a = start_replica(tmp, "space-a", store=tmp / "a.sqlite3")
    b = start_replica(tmp, "space-b", store=tmp / "b.sqlite3",
                      extra=("--zenoh-connect", f"tcp/127.0.0.1:{a[1]}"))
    lat: dict[str, list[float]] = {"a, local hit": [], "b, remote hit (a's store)": [],
                                   "b, local hit (kept from a)": []}
    try:
        with ZenohClient([f"tcp/127.0.0.1:{a[1]}", f"tcp/127.0.0.1:{b[1]}"],
                         timeout=300) as zc:
            _wait_count(zc, 2)
            items = batch_tasks(n, salt=77)
            progress(f"result space: {n} tasks solved on a, then asked of b")
            for it in items:
                zc.submit(it.data, MODEL, replica="space-a")
            for label, replica in (("a, local hit", "space-a"),
                                   ("b, remote hit (a's store)", "space-b"),
                                   ("b, local hit (kept from a)", "space-b")):
                for it in items:
                    t0 = time.perf_counter()
                    zc.submit(it.data, MODEL, replica=replica)
                    lat[label].append(time.perf_counter() - t0)
                    if label.startswith("b, remote"):
                        time.sleep(0.05)  # b's store writer keeps the result meanwhile
            metrics_b = _metrics(b[2])
            solves = {}
            for lag, salt in ((0.0, 78), (0.05, 79)):
                progress(f"result space: {n} new tasks sent to a, and {lag:g} s later to b")
                solved0 = _solved(a[2], b[2])
                for it in batch_tasks(n, salt=salt):
                    threads = [threading.Thread(target=zc.submit,
                                                args=(it.data, MODEL, r)) for r in
                               ("space-a", "space-b")]
                    threads[0].start()
                    time.sleep(lag)
                    threads[1].start()
                    for t in threads:
                        t.join()
                solves[lag] = (_solved(a[2], b[2]) - solved0) / n
    finally:
        stop_replica(b[0])
        stop_replica(a[0])
    hits = metrics_b['flexinv_peer_total{outcome="store"}']
    rows = [[label, percentile(ts, 50) * 1e3, percentile(ts, 99) * 1e3]
            for label, ts in lat.items()]
    summary = [["remote hit rate (b's misses found in a's store)", f"{hits / n:.2f}"],
               ["solves per task sent to a and b at once", f"{solves[0.0]:.2f}"],
               ["solves per task sent to b 50 ms after a", f"{solves[0.05]:.2f}"]]
    return rows, summary


def _solved(*ports: int) -> float:
    return sum(_metrics(p)["flexinv_cache_misses_total"] for p in ports)


def _metrics(port: int) -> dict[str, float]:
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as resp:
        text = resp.read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            key, _, value = line.rpartition(" ")
            out[key] = float(value)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=24)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ov = router_overhead(args.batch, tmp)
        ns = namespaced(args.batch, tmp)
        lat, space = result_space(args.batch, tmp)
    print("## Several hosts: router, namespaced hosts, one result space\n")
    print(f"Batches of {args.batch} distinct line tasks (robot, exact, 4001 samples), one "
          "worker per replica, after a warm-up batch of 4.\n")
    print(table(["one host, 2 replicas", "tasks", "wall [s]", "tasks/s", "cores used",
                 "router overhead"], ov))
    print("\n'cores used': CPU time of the replicas (and of the router) over the wall "
          "time.\n")
    if isinstance(ns, str):
        print(f"Namespaced hosts: {ns}.\n")
    else:
        print(table(["replicas (a host each)", "tasks", "wall [s]", "tasks/s",
                     "cores used", "tasks per core-second", "efficiency vs 1"], ns))
        print(f"\nEvery replica on a network namespace of its own, through a router on "
              f"another; the hosts share this machine's {os.cpu_count()} cores, so the "
              "efficiency per core used is the figure (1.00: each core used as well as by "
              "one replica alone).\n")
    print(table(["one result space (2 peers, a store each)", "p50 [ms]", "p99 [ms]"], lat))
    print()
    print(table(["one result space", "value"], space))
    print(f"\nLoad average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} "
          "cores.\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
