"""First use: the exact inversion of the reference line in a fresh process, empty cache,
and a freshly started replica's first answer.

Runs three fresh processes: with an empty cache directory (the first solve runs
interpreted while the libraries compile in the background; then the wait for the compile
and a second solve with the libraries), with that now filled cache, and with compiling off.
Then launches ``flexinv serve`` (one worker, no store, loopback) with an empty and with a
filled cache, and times from the launch to its first ``/healthz`` answer and to the first
exact answer of the reference line over HTTP, and (other launches) over Zenoh; the client
asks as soon as ``/healthz`` answers. Each case is launched :data:`LAUNCHES` times (an
empty cache each time; the compilers an empty-cache replica leaves behind are waited for
before the next launch) and gives the median and the slowest. Prints the wall times [s].

Run: ``python -m flexinv.benchmarks.first_use`` or ``python benchmarks/first_use.py``.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from _common import cpu_seconds, free_port, host_speed, machine, table

_CHILD = """
import json, time
t0 = time.perf_counter()
from flexinv.client.examples import example_task
from flexinv.solvers import codegen
from flexinv.solvers.model import load_model
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.stable_inversion import solve_stable_inversion
from flexinv.solvers.trajectories import trajectory_from_document
doc = example_task("line_exact")
task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                     horizon=tuple(doc["horizon"]))
model = load_model("flexible_parallel_robot")
t1 = time.perf_counter()
solve_stable_inversion(model, task, ExactOptions())
t2 = time.perf_counter()
codegen.wait_compiled()
t3 = time.perf_counter()
solve_stable_inversion(model, task, ExactOptions())
t4 = time.perf_counter()
print(json.dumps({"import_and_model": t1 - t0, "first_solve": t2 - t1,
                  "compile_wait_after": t3 - t2, "second_solve": t4 - t3,
                  "compiled": codegen.stats["compiled"]}))
"""

#: fills the compile cache with what a replica's worker uses: its warm-up tasks and the line
_FILL = """
from flexinv.client.examples import example_task
from flexinv.service.worker_process import WARMUP_TASKS
from flexinv.solvers import codegen
from flexinv.solvers.tasks import solve_task
for task in (*WARMUP_TASKS, example_task("line_exact")):
    solve_task(task)
codegen.wait_compiled()
"""


#: launches of a fresh replica per transport and cache state
LAUNCHES = 3


def _run(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                         text=True, check=True, timeout=900)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _replica(env: dict, transport: str, log: Path) -> dict:
    """Launch ``flexinv serve``, wait for /healthz, send the line task over ``transport``:
    the wall times from the launch [s]."""
    from flexinv.client.examples import example_task
    from flexinv.client.remote import HttpClient, ZenohClient
    from flexinv.schemas import json_io
    from service import stop_replica

    task = json_io.dumps(example_task("line_exact"))
    zport, hport = free_port(), free_port()
    url = f"http://127.0.0.1:{hport}"
    err = open(log, "wb")  # noqa: SIM115 (closed by stop_replica)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "flexinv.client.cli", "serve",
                             "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--http",
                             f"127.0.0.1:{hport}", "--workers", "1", "--no-store",
                             "--peer-lookup-timeout", "0"], env=env,
                            stdout=subprocess.DEVNULL, stderr=err)
    proc.log = err  # type: ignore[attr-defined]
    try:
        while True:
            try:
                with urllib.request.urlopen(f"{url}/healthz", timeout=2):
                    break
            except OSError:
                if proc.poll() is not None or time.perf_counter() - t0 > 300:
                    raise RuntimeError(f"the replica did not start (log {log})") from None
                time.sleep(0.01)
        t_health = time.perf_counter() - t0
        if transport == "http":
            with HttpClient(url, timeout=300) as hc:
                hc.submit(task)
        else:
            with ZenohClient([f"tcp/127.0.0.1:{zport}"], timeout=300) as zc:
                zc.submit(task)
        t_answer = time.perf_counter() - t0
        cpu = cpu_seconds(proc.pid)  # the replica's processes, while they run
    finally:
        stop_replica(proc)
    return {"healthz": t_health, "first_answer": t_answer, "cpu": cpu}


def _compilers_done(cache: Path, timeout: float = 600.0) -> None:
    """Wait until no process compiles into ``cache`` any more: a replica stopped on an
    empty cache leaves its background compiles running, which would load the next launch."""
    deadline = time.monotonic() + timeout
    needle = str(cache).encode()
    while time.monotonic() < deadline:
        busy = False
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit():
                try:
                    busy = needle in (proc / "cmdline").read_bytes()
                except OSError:
                    continue
                if busy:
                    break
        if not busy:
            return
        time.sleep(0.2)


def main() -> None:
    print("## First use\n")
    print(f"Machine: {machine()}. Wall times [s] of fresh processes (timings under load are "
          "upper bounds). Targets: the first solve on an empty cache and a fresh replica's "
          "first answer each within 2 s.\n")
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "FLEXINV_CACHE_DIR": cache, "FLEXINV_COMPILE": "1"}
        for name, e in (("empty cache", env), ("filled cache", env),
                        ("FLEXINV_COMPILE=0", {**env, "FLEXINV_COMPILE": "0"})):
            r = _run(e)
            rows.append([name, *(f"{r[k]:.3f}" for k in ("import_and_model", "first_solve",
                                                         "compile_wait_after",
                                                         "second_solve")), r["compiled"]])
    print("The reference line by `solve_stable_inversion` in a fresh process:\n")
    print(table(["compile cache", "import and model", "first solve", "compile wait after",
                 "second solve", "libraries compiled"], rows))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for transport in ("http", "zenoh"):
            filled = Path(tmp) / f"filled-{transport}"
            for name in ("empty cache", "filled cache"):
                runs = []
                for k in range(LAUNCHES):
                    cache = filled if name == "filled cache" else Path(tmp) / f"{transport}-{k}"
                    env = {**os.environ, "FLEXINV_CACHE_DIR": str(cache),
                           "FLEXINV_COMPILE": "1"}
                    if name == "filled cache" and k == 0:  # as a previous process leaves it
                        subprocess.run([sys.executable, "-c", _FILL], env=env, check=True,
                                       capture_output=True, timeout=900)
                    runs.append(_replica(env, transport, Path(tmp) / f"{transport}.log"))
                    _compilers_done(cache)
                med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
                rows.append([transport, name, f"{med['healthz']:.3f}",
                             f"{med['first_answer']:.3f}",
                             f"{max(r['first_answer'] for r in runs):.3f}",
                             f"{med['cpu']:.2f}"])
    print(f"\nA fresh replica (`flexinv serve`, 1 worker, no store, loopback), from its "
          f"launch; the client sends the reference line as soon as `/healthz` answers; "
          f"{LAUNCHES} launches each, the median and the slowest:\n")
    print(table(["transport", "compile cache", "/healthz [s]", "first exact answer [s]",
                 "slowest first answer [s]", "replica CPU until then [s]"], rows))
    print(f"\nHost speed after these launches: the reference loop took {host_speed():.2f} s.")


if __name__ == "__main__":
    main()
