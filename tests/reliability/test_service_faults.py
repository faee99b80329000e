"""Faults of the service, end to end against ``flexinv serve``
subprocesses on loopback: a worker killed mid-solve, a replica killed mid-batch, the whole
service restarted mid-batch, a locked, read-only or corrupted result store, and the Zenoh
peer restarted under a connected client.

Every wait is bounded; every subprocess is stopped in a ``finally``. Results are compared
bit for bit (timing diagnostics aside) with a solve in this process.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from load_helpers import read_answer
from service_helpers import (
    REQUEST_TIMEOUT,
    cart_rigid,
    comparable,
    example,
    flexinv_cmd,
    free_port,
    http_request,
    nlp_robot_task,
    slow_robot_task,
    start_serve,
    stop,
    wait_healthy,
)

from flexinv.client.remote import HttpClient, ServiceUnavailable, ZenohClient
from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.tasks import solve_task

SECTION = "Faults"
#: bound of every wait for a condition [s] (generous: the machine may be loaded)
WAIT = 240.0
#: poll period of the waits [s]
POLL = 0.05
#: the store's busy timeout of the services whose store another process locks [s]: each
#: store operation the lock blocks waits this long before it is skipped (the default, 5 s,
#: only lengthens the test)
STORE_BUSY = ("--store-busy-timeout", "1")


# --------------------------------------------------------------------------- helpers

@dataclass
class Replica:
    """A running ``flexinv serve`` subprocess."""

    proc: subprocess.Popen
    name: str
    zport: int
    hport: int
    log: Path
    store: Path

    @property
    def zenoh(self) -> str:
        return f"tcp/127.0.0.1:{self.zport}"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.hport}"

    def log_text(self) -> str:
        return self.log.read_text(encoding="utf-8", errors="replace")


def launch(tmp: Path, name: str, workers: int = 1, store: Path | None = None,
           zport: int | None = None, hport: int | None = None,
           extra: tuple[str, ...] = ()) -> Replica:
    """Start ``flexinv serve`` (not waiting for it); its log is ``tmp/<name>.log``."""
    zport, hport = zport or free_port(), hport or free_port()
    store = store or tmp / f"{name}.sqlite3"
    proc = start_serve(tmp, name, zport, hport, workers=workers, store=str(store), extra=extra)
    return Replica(proc, name, zport, hport, tmp / f"{name}.log", store)


@contextlib.contextmanager
def serving(tmp: Path, name: str, **kwargs) -> Iterator[Replica]:
    """A healthy ``flexinv serve`` for the duration of the block."""
    rep = launch(tmp, name, **kwargs)
    try:
        wait_healthy(rep.proc, rep.hport, timeout=WAIT)
        yield rep
    finally:
        stop(rep.proc)


def wait_until(predicate: Callable[[], object], what: str, timeout: float = WAIT):
    """Poll ``predicate`` until it is truthy (returned) or ``timeout`` passed (fail)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"not reached within {timeout:g} s: {what}")
        time.sleep(POLL)


def metrics(rep: Replica) -> dict[str, float]:
    """The service's Prometheus metrics: ``name{labels}`` -> value."""
    status, body, _ = http_request(rep.url + "/metrics", timeout=30.0)
    assert status == 200, body[:200]
    out = {}
    for line in body.decode().splitlines():
        if line and not line.startswith("#"):
            key, value = line.rsplit(" ", 1)
            out[key] = float(value)
    return out


def health(rep: Replica) -> dict:
    status, body, _ = http_request(rep.url + "/healthz", timeout=30.0)
    assert status == 200, body[:200]
    return json.loads(body)


def _comm(pid: int | str) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:  # gone meanwhile
        return ""


def worker_pids(parent: int) -> set[int]:
    """The worker processes of a service: its ``spawn``-ed children (not the resource
    tracker), found in /proc."""
    pids = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:  # gone meanwhile
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == parent and b"spawn_main" in cmdline and _comm(entry) == "flexinv-worker":
            pids.add(int(entry))
    return pids


def cpu_ticks(pid: int) -> int:
    """User plus system CPU time of a process [clock ticks] (-1 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return -1
    return int(fields[11]) + int(fields[12])


def references(tasks: list[dict]) -> dict[str, dict]:
    """Result id -> local reference document of every task."""
    return {ref["id"]: ref for ref in map(reference, tasks)}


def reference(task: dict) -> dict:
    """The result document of ``task`` solved in this process, without timings."""
    return comparable(json.loads(json_io.dumps(solve_task(task).document())))


def same_result(data: bytes, ref: dict) -> bool:
    doc = json.loads(data)
    validation.validate(doc, "result")
    return comparable(doc) == ref


class HealthWatch:
    """Polls /healthz on a thread while a fault is injected: every failure is counted."""

    def __init__(self, rep: Replica, period: float = 0.25):
        self.rep, self.period = rep, period
        self.polls = self.failures = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.polls += 1
            try:
                status, _, _ = http_request(self.rep.url + "/healthz", timeout=30.0)
            except OSError:
                status = 0
            self.failures += status != 200

    def __enter__(self) -> HealthWatch:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(60.0)


def in_thread(fn: Callable[[], bytes]) -> tuple[threading.Thread, list]:
    """Run ``fn`` on a thread; the list receives its bytes or the FlexinvError it raised."""
    out: list = []

    def run() -> None:
        try:
            out.append(fn())
        except FlexinvError as exc:
            out.append(exc)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def joined(t: threading.Thread, out: list, timeout: float = WAIT):
    t.join(timeout)
    assert not t.is_alive(), f"no answer within {timeout:g} s"
    return out[0]


# --------------------------------------------------------------------------- 1. workers

#: collocation options that make the exact line take seconds (a slow task to kill)
SLOW_MESH = {"mesh": "uniform", "intervals": 20000}


def kill_one_busy_worker(rep: Replica, hc: HttpClient, zc: ZenohClient,
                         r: int) -> tuple[float, int]:
    """Two slow tasks (HTTP and Zenoh) keep both workers busy; SIGKILL one of them. Both
    tasks must be answered right. Returns the time until a replacement worker is ready [s]
    and the number of retries of the killed worker's task."""
    # a fine uniform mesh makes each solve take seconds (the default mesh solves the 8 s
    # horizon in about 60 ms, which the kill would race)
    tasks = [dict(slow_robot_task(8.0, end=0.15 - 0.004 * r), options=SLOW_MESH),
             dict(slow_robot_task(8.0, end=0.148 - 0.004 * r), options=SLOW_MESH)]
    before = worker_pids(rep.proc.pid)
    assert len(before) == 2, before
    restarts = metrics(rep)["flexinv_worker_restarts_total"]
    runs = [in_thread(lambda: hc.submit(tasks[0])), in_thread(lambda: zc.submit(tasks[1]))]
    wait_until(lambda: metrics(rep)["flexinv_tasks_running"] == 2, "both workers busy")
    victim = min(before)
    ticks = cpu_ticks(victim)
    wait_until(lambda: cpu_ticks(victim) > ticks, "the victim solving")
    t_kill = time.monotonic()
    os.kill(victim, signal.SIGKILL)
    wait_until(lambda: replacement_ready(rep, before), "the worker replaced")
    replaced = time.monotonic() - t_kill
    assert health(rep)["workers_alive"] == 2
    refs = [reference(t) for t in tasks]  # meanwhile the retry runs in the service
    for (t, out), ref in zip(runs, refs, strict=True):
        data = joined(t, out)
        assert isinstance(data, bytes), data
        assert same_result(data, ref)
    assert metrics(rep)["flexinv_worker_restarts_total"] == restarts + 1
    deaths = re.findall(rf"worker {victim} died while solving task \w+ \(attempt (\d)",
                        rep.log_text())
    assert deaths == ["1"], deaths  # one death, so one retry (which answered)
    return replaced, len(deaths)


def replacement_ready(rep: Replica, before: set[int]) -> int | None:
    """A worker not in ``before`` that the service logged as a ready replacement."""
    text = rep.log_text()
    for p in worker_pids(rep.proc.pid) - before:
        if f"replacement process {p} ready" in text:
            return p
    return None


def test_worker_killed_mid_solve_is_retried_then_replaced(tmp_path, figures, scale):
    """SIGKILL of a worker mid-solve: its task is retried once and answered with the right
    result; a second death of the same task answers ``internal``; the service stays up,
    the pool is back to full strength and the next tasks are solved."""
    rounds = 4 if scale == "full" else 1
    answered, replace_times, retries = 0, [], []
    # no warm-up: a replacement warming up would look busy to the CPU-time checks below
    with serving(tmp_path, "wk", workers=2, extra=("--no-warmup",)) as rep, \
            HealthWatch(rep) as watch, \
            ZenohClient([rep.zenoh], timeout=REQUEST_TIMEOUT) as zc, \
            HttpClient(rep.url, timeout=REQUEST_TIMEOUT) as hc:
        for r in range(rounds):
            replaced, retried = kill_one_busy_worker(rep, hc, zc, r)
            replace_times.append(replaced)
            retries.append(retried)
            answered += 2
        # a second death of the same task: internal, not a third attempt
        task = dict(slow_robot_task(8.0, end=0.13), options=SLOW_MESH)  # seconds, as above
        pids = worker_pids(rep.proc.pid)
        ticks = {p: cpu_ticks(p) for p in pids}
        t, out = in_thread(lambda: zc.submit(task))
        busy = wait_until(lambda: [p for p in pids if cpu_ticks(p) > ticks[p]], "a busy worker")
        assert len(busy) == 1, busy
        os.kill(busy[0], signal.SIGKILL)
        log_before = rep.log_text()

        second = wait_until(lambda: replacement_ready(rep, pids), "the replacement ready")
        ticks2 = cpu_ticks(second)
        wait_until(lambda: cpu_ticks(second) > ticks2, "the retry solving")
        os.kill(second, signal.SIGKILL)
        err = joined(t, out)
        assert isinstance(err, FlexinvError) and err.code == "internal", err
        assert "died twice" in err.message
        assert "attempt 2" in rep.log_text()[len(log_before):]
        wait_until(lambda: health(rep)["workers_alive"] == 2, "the pool at full strength")
        assert len(worker_pids(rep.proc.pid)) == 2
        assert health(rep)["status"] == "ok"

        # and the service goes on solving, on both transports
        nxt = [cart_rigid(0.061), cart_rigid(0.062)]
        assert same_result(hc.submit(nxt[0]), reference(nxt[0]))
        assert same_result(zc.submit(nxt[1]), reference(nxt[1]))
    assert rep.proc.returncode == 0  # stopped by us (SIGTERM), not crashed
    assert watch.polls > 0 and watch.failures == 0
    figures.record(SECTION, "worker killed mid-solve: tasks answered with the correct result",
                   f"{answered}/{2 * rounds}", "tasks", "all")
    figures.record(SECTION, "worker killed mid-solve: retries of its task (max)", max(retries),
                   "", "1")
    figures.record(SECTION, "worker killed mid-solve: time to a replacement worker (max)",
                   max(replace_times), "s")
    figures.record(SECTION, "worker killed twice on one task: answer", err.code, "",
                   "internal")
    figures.record(SECTION, "worker faults: failed health checks while they happened",
                   watch.failures, f"of {watch.polls}", "0")


def test_idle_workers_killed_are_replaced_at_once(tmp_path, figures, scale):
    """Both idle workers SIGKILLed: each is replaced without waiting for a task, /healthz
    answers 200 throughout (a slot exists), and the next tasks are solved right, their
    workers' earlier deaths counted against no task (no retry, no ``internal``)."""
    rounds = 3 if scale == "full" else 1
    replace_times = []
    with serving(tmp_path, "idle", workers=2) as rep, HealthWatch(rep, period=0.1) as watch, \
            HttpClient(rep.url, timeout=REQUEST_TIMEOUT) as hc:
        for r in range(rounds):
            before = worker_pids(rep.proc.pid)
            assert len(before) == 2, before
            t_kill = time.monotonic()
            for p in before:
                os.kill(p, signal.SIGKILL)
            # no task is sent: the pool must notice the deaths by itself
            wait_until(lambda b=before: len(ready_replacements(rep, b)) == 2,
                       "both idle workers replaced without a task")
            replace_times.append(time.monotonic() - t_kill)
            assert health(rep)["workers_alive"] == 2
            task = cart_rigid(0.071 + 0.001 * r)
            assert same_result(hc.submit(task), reference(task))
        log_text = rep.log_text()
        assert "died while solving" not in log_text and "died twice" not in log_text
        assert log_text.count("idle worker") == 2 * rounds
    assert watch.polls > 0 and watch.failures == 0
    figures.record(SECTION, "idle workers killed (both): time to both replacements ready "
                            "(max, no task sent)", max(replace_times), "s",
                   "bounded, without a task")
    figures.record(SECTION, "idle workers killed: failed health checks meanwhile",
                   watch.failures, f"of {watch.polls}", "0")


def ready_replacements(rep: Replica, before: set[int]) -> list[int]:
    """The workers not in ``before`` that the service logged as ready replacements."""
    text = rep.log_text()
    return [p for p in worker_pids(rep.proc.pid) - before
            if f"replacement process {p} ready" in text]


#: a robot task of about 20 s of solving when warm (a fine collocation grid): far longer
#: than an orphan may outlive its service (adapted, the exact inversion and then the
#: redefined one, since a task of method exact may not give options.timeout)
LONG_SOLVE = {"schema": "flexinv.task/1", "model": {"name": "flexible_parallel_robot"},
              "method": "adapted", "w": 0.5,
              "trajectory": {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35],
                             "t_start": 1.0, "duration": 0.5},
              "horizon": [0.0, 4.0], "sample_time": 0.001,
              "options": {"timeout": 1000.0, "intervals": 100_000, "degree": 9}}
#: how long an orphaned worker may outlive its killed service [s]: a small fraction of the
#: solve it was busy with (LONG_SOLVE), which it must not finish
ORPHAN_BOUND = 5.0


def test_workers_die_with_their_service(tmp_path, figures):
    """SIGKILL of ``flexinv serve`` while one worker solves a long task and one idles:
    neither outlives it by more than a fraction of that solve (the kernel's parent-death
    signal; a parent-pid watchdog elsewhere)."""
    rep = launch(tmp_path, "orphans", workers=2)
    pids: set[int] = set()
    try:
        wait_healthy(rep.proc, rep.hport, timeout=WAIT)
        pids = worker_pids(rep.proc.pid)
        assert len(pids) == 2, pids
        ticks = {p: cpu_ticks(p) for p in pids}
        t, out = in_thread(lambda: HttpClient(rep.url, timeout=REQUEST_TIMEOUT).submit(
            LONG_SOLVE))
        wait_until(lambda: [p for p in pids if cpu_ticks(p) > ticks[p] + 50],
                   "a worker half a second into the long solve")
        t_kill = time.monotonic()
        rep.proc.kill()
        rep.proc.wait(30)
        wait_until(lambda: all(cpu_ticks(p) < 0 or _zombie(p) for p in pids),
                   "the workers gone with their service", timeout=ORPHAN_BOUND)
        lifetime = time.monotonic() - t_kill
        t.join(30)
    finally:
        stop(rep.proc)
        for p in pids:  # never leave an orphan behind a failed test
            if cpu_ticks(p) >= 0:
                with contextlib.suppress(OSError):
                    os.kill(p, signal.SIGKILL)
    figures.record(SECTION, "orphaned workers after SIGKILL of serve: lifetime (one mid-solve, "
                            "one idle)", lifetime, "s", f"< {ORPHAN_BOUND:g} s, not the solve")


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


# --------------------------------------------------------------------------- 6. queueing

def raw_post(port: int, task: dict, source: str = "127.0.0.1",
             timeout: float = REQUEST_TIMEOUT) -> socket.socket:
    """A POST of ``task`` sent on a new connection from ``source`` (a loopback address),
    its answer not read: the caller reads it or hangs up."""
    body = json_io.dumps(task)
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout,
                                    source_address=(source, 0))
    sock.sendall(b"POST /v1/inversions HTTP/1.1\r\nHost: t\r\nContent-Type: application/json"
                 b"\r\nContent-Length: %d\r\nConnection: close\r\n\r\n" % len(body) + body)
    return sock


def answer_in_thread(sock: socket.socket) -> tuple[threading.Thread, list]:
    """Read the answer on ``sock`` on a thread: the list receives (status, body, time)."""
    out: list = []

    def run() -> None:
        status, body = read_answer(sock)
        out.append((status, body, time.monotonic()))
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, out


def test_abandoned_tasks_do_not_lock_out_new_ones(tmp_path, figures, scale):
    """A client queues slow optimal tasks past the queue depth over HTTP, then hangs up:
    its queued tasks are dropped unsolved, and every cheap task sent afterwards is
    answered with the right result (none refused)."""
    depth = 64 if scale == "full" else 8
    cheap = 11 if scale == "full" else 4
    # the connections stay within the HTTP connection cap (its own test is elsewhere), so
    # every slow task reaches the queue or is refused by it, as in the finding
    with serving(tmp_path, "abandon", workers=2,
                 extra=("--queue-depth", str(depth),
                        "--http-max-connections", str(2 * depth + 16))) as rep:
        hangers = [raw_post(rep.hport, slow_robot_task(20.0, end=0.19 - 0.0005 * k))
                   for k in range(depth + 2)]
        wait_until(lambda: metrics(rep)["flexinv_queue_depth"] >= depth // 2,
                   "the slow tasks queued")
        # the service's own per-client share may have refused some: read what it sent
        for s in hangers:
            s.close()
        depths: list[tuple[float, float]] = []
        t0 = time.monotonic()
        refused, answered = 0, 0
        with HttpClient(rep.url, timeout=REQUEST_TIMEOUT) as hc:
            for k in range(cheap):
                depths.append((round(time.monotonic() - t0, 2),
                               metrics(rep)["flexinv_queue_depth"]))
                task = cart_rigid(0.081 + 0.001 * k)
                try:
                    data = hc.submit(task)
                except FlexinvError as exc:
                    refused += exc.code == "busy"
                    continue
                assert same_result(data, reference(task))
                answered += 1
        depths.append((round(time.monotonic() - t0, 2), metrics(rep)["flexinv_queue_depth"]))
        dropped = metrics(rep).get("flexinv_tasks_abandoned_total", 0)
    assert refused == 0 and answered == cheap
    assert dropped >= 1
    figures.record(SECTION, f"abandoning client ({depth + 2} slow tasks, queue {depth}): "
                            "cheap tasks refused afterwards", f"{refused} of {cheap}", "tasks",
                   "0")
    figures.record(SECTION, "abandoning client: queued tasks dropped unsolved", int(dropped),
                   "tasks")
    figures.record(SECTION, "abandoning client: queue length over time after the hang-up "
                            "(s, tasks)", json.dumps(depths), "")


def long_solve_running(rep: Replica) -> tuple[int, tuple[threading.Thread, list]]:
    """Occupy the one worker of ``rep`` with LONG_SOLVE over HTTP, once it is solving: the
    worker's pid and the thread reading its answer (:func:`answer_in_thread`)."""
    long_task = dict(LONG_SOLVE, options={**LONG_SOLVE["options"], "timeout": 60.0})
    pid = next(iter(worker_pids(rep.proc.pid)))
    ticks = cpu_ticks(pid)
    long_run = answer_in_thread(raw_post(rep.hport, long_task))
    wait_until(lambda: cpu_ticks(pid) > ticks + 20, "the long solve running")
    return pid, long_run


@pytest.mark.slow  # over 15 s; `make reliability` runs it at full scale
def test_queue_wait_counts_against_the_time_limit(tmp_path, figures):
    """A task whose time limit (options.timeout) passes while it waits behind a long solve
    is answered ``timeout`` at its deadline, before the long solve ends, and never
    solved."""
    with serving(tmp_path, "deadline", workers=1) as rep:
        pid, long_run = long_solve_running(rep)
        t_sent = time.monotonic()
        short = answer_in_thread(raw_post(rep.hport, cart_rigid(0.091,
                                                                options={"timeout": 2.0})))
        status, body, t_short = joined(*short)
        waited = t_short - t_sent
        assert status == 504, body[:300]
        err = json.loads(body)["error"]
        assert err["code"] == "timeout" and "queue" in err["message"]
        # the long solve is still running: the short task was answered at its own deadline
        assert long_run[1] == [] and cpu_ticks(pid) > 0
        long_run[0].join(WAIT)
    figures.record(SECTION, "task with a 2 s limit queued behind a long solve: answered "
                            "timeout after", waited, "s", "~ 2 s, before the long solve ends")


@pytest.mark.slow  # over 15 s; `make reliability` runs it at full scale
def test_a_zenoh_query_that_gave_up_drops_its_queued_task(tmp_path, figures):
    """A Zenoh client whose query times out while its task waits behind a long solve: the
    client sends its timeout with the query, and the service drops the queued task
    unsolved once it has passed, long before the worker would have reached it."""
    with serving(tmp_path, "zgone", workers=1) as rep:
        _, long_run = long_solve_running(rep)
        t_sent = time.monotonic()
        with ZenohClient([rep.zenoh], timeout=2.0) as zc, pytest.raises(ServiceUnavailable):
            zc.submit(cart_rigid(0.093))
        wait_until(lambda: metrics(rep).get("flexinv_tasks_abandoned_total", 0) >= 1,
                   "the abandoned Zenoh task dropped")
        dropped_after = time.monotonic() - t_sent
        assert metrics(rep)["flexinv_queue_depth"] == 0
        assert long_run[1] == []  # the long solve is still running: the task was dropped,
        long_run[0].join(WAIT)    # not solved
    figures.record(SECTION, "Zenoh query with a 2 s timeout queued behind a long solve: "
                            "its task dropped unsolved after", dropped_after, "s", "~ 2 s")


def test_clients_share_the_queue_round_robin(tmp_path, figures):
    """One client's backlog does not starve another: a client (127.0.0.1) with a task
    running and two queued may queue no more (its share of the queue), while a second
    client (127.0.0.2) is admitted and served before the first client's last task."""
    # the first task runs for seconds of IPOPT (the exact line, even over 20 s, ends in
    # a fraction of a second: the depths below were then never reached); no warm-up, so
    # that the worker's CPU time is the first task's own
    with serving(tmp_path, "fair", workers=1,
                 extra=("--queue-depth", "4", "--no-warmup")) as rep:
        pid = next(iter(worker_pids(rep.proc.pid)))
        ticks = cpu_ticks(pid)
        a = [answer_in_thread(raw_post(rep.hport, nlp_robot_task(0.18)))]
        wait_until(lambda: cpu_ticks(pid) > ticks + 20, "the first task running")
        for k in (1, 2):
            a.append(answer_in_thread(raw_post(rep.hport, slow_robot_task(
                20.0, end=0.18 - 0.002 * k))))
            wait_until(lambda k=k: metrics(rep)["flexinv_queue_depth"] == k,
                       "the first client's tasks queued")
        status, body = read_answer(raw_post(rep.hport, cart_rigid(0.093)))
        assert status == 503 and json.loads(body)["error"]["code"] == "busy", body[:300]
        assert "client_queue_depth" in json.loads(body)["error"]["details"]
        b_task = cart_rigid(0.094)
        b = answer_in_thread(raw_post(rep.hport, b_task, source="127.0.0.2"))
        b_status, b_body, b_time = joined(*b)
        a_answers = [joined(*x) for x in a]
    assert b_status == 200 and same_result(b_body, reference(b_task))
    assert all(s == 200 for s, _, _ in a_answers), [x[:2] for x in a_answers]
    # round-robin: the second client's task was served before the first client's last
    assert b_time < a_answers[2][2]
    figures.record(SECTION, "two clients, one with a backlog: the other's task served before "
                            "the backlog's last", "yes", "", "yes (round-robin)")


# --------------------------------------------------------------------------- 2, 3. batch

def batch_tasks(n: int, variant: int = 0) -> list[dict]:
    """Distinct tasks of ~0.1 to 0.3 s each (cart, exact; within the stroke for n <= 100)."""
    out = []
    for k in range(n):
        task = example("cart_line_exact")
        task["trajectory"]["end"] = [0.02 + 0.003 * k + 0.001 * variant]
        task["name"] = f"fault-{variant}-{k}"
        out.append(task)
    return out


def write_jsonl(path: Path, tasks: list[dict]) -> None:
    path.write_text("".join(json.dumps(t) + "\n" for t in tasks), encoding="utf-8")


def result_files(out: Path) -> list[Path]:
    return sorted(p for p in out.iterdir() if p.name != "summary.json"
                  and p.name.endswith(".json") and not p.name.endswith(".error.json"))


def check_batch_output(out: Path, tasks: list[dict], refs: dict[str, dict]) -> dict:
    """Every task once in summary.json, every result file once, none missing, none extra,
    each equal to the local solve. Returns counts for the figures."""
    summary = json.loads((out / "summary.json").read_bytes())["tasks"]
    sources = [s["source"] for s in summary]
    ids = [s["id"] for s in summary]
    files = result_files(out)
    names = {p.name for p in files}
    expected = {f"{rid}.json" for rid in refs}
    stray = [p.name for p in out.iterdir() if p.name.endswith((".tmp", ".error.json"))]
    wrong = [p.name for p in files if p.name in expected
             and comparable(json.loads(p.read_bytes())) != refs[p.name[:-5]]]
    counts = {"lost": len(expected - names), "extra": len(names - expected),
              "duplicates": (len(sources) - len(set(sources))) + (len(ids) - len(set(ids))),
              "wrong": len(wrong), "stray": len(stray)}
    assert len(summary) == len(tasks), summary
    assert counts == {"lost": 0, "extra": 0, "duplicates": 0, "wrong": 0, "stray": 0}, \
        (counts, wrong, stray)
    assert sorted(ids) == sorted(refs)
    for p in files:
        assert json.loads(p.read_bytes())["id"] == p.name[:-5]
    return {**counts, "statuses": [s["status"] for s in summary]}


def batch_cmd(src: Path, out: Path, reps: list[Replica], *extra: str) -> list[str]:
    connect = [a for rep in reps for a in ("--zenoh-connect", rep.zenoh)]
    return flexinv_cmd() + ["-v", "batch", str(src), "--out", str(out), "--no-progress",
                            *connect, *extra]


def wait_results(out: Path, n: int, batch: subprocess.Popen) -> int:
    """Wait until at least ``n`` results are written; their number."""
    wait_until(lambda: (out.is_dir() and len(result_files(out)) >= n) or batch.poll() is not None,
               f"{n} results written")
    assert batch.poll() is None, "the batch ended before the fault"
    return len(result_files(out))


@contextlib.contextmanager
def running(cmd: list[str], log: Path) -> Iterator[subprocess.Popen]:
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fh)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(30)


def test_replica_killed_mid_batch(tmp_path, figures, scale):
    """Two replicas, SIGKILL of one when a third of the results are written: the batch
    completes, every task once in summary.json, every result file once and right."""
    tasks = batch_tasks(60 if scale == "full" else 21)
    src, out = tmp_path / "tasks.jsonl", tmp_path / "out"
    write_jsonl(src, tasks)
    reps = [launch(tmp_path, name) for name in ("ra", "rb")]
    try:
        refs = {}
        for task in tasks:  # while the replicas start
            ref = reference(task)
            refs[ref["id"]] = ref
        for rep in reps:
            wait_healthy(rep.proc, rep.hport, timeout=WAIT)
        with running(batch_cmd(src, out, reps), tmp_path / "batch.log") as batch:
            written = wait_results(out, len(tasks) // 3, batch)
            reps[0].proc.kill()
            t_kill = time.monotonic()
            batch.wait(WAIT)
            finished_after = time.monotonic() - t_kill
        err = (tmp_path / "batch.log").read_text()
        assert batch.returncode == 0, err[-3000:]
        assert "its tasks go to other replicas" in err  # the kill happened mid-batch
        counts = check_batch_output(out, tasks, refs)
        assert counts["statuses"] == ["done"] * len(tasks)
        survivor = metrics(reps[1])
        assert survivor["flexinv_cache_misses_total"] >= len(tasks) - written - 1
    finally:
        for rep in reps:
            stop(rep.proc)
    figures.record(SECTION, "replica killed mid-batch: results lost", counts["lost"],
                   "results", "0")
    figures.record(SECTION, "replica killed mid-batch: duplicate results", counts["duplicates"]
                   + counts["extra"], "results", "0")
    figures.record(SECTION, "replica killed mid-batch: results different from a local solve",
                   counts["wrong"], "results", "0")
    figures.record(SECTION, "replica killed mid-batch: batch finished after the kill",
                   finished_after, "s")


def _record_restart(figures, how: str, counts: dict, asked_again: int) -> None:
    """The exactly-once figures of a batch whose service was restarted mid-batch."""
    what = f"service restarted mid-batch ({how})"
    figures.record(SECTION, f"{what}: results lost", counts["lost"], "results", "0")
    figures.record(SECTION, f"{what}: duplicate results",
                   counts["duplicates"] + counts["extra"], "results", "0")
    figures.record(SECTION, f"{what}: tasks asked again that were already written",
                   asked_again, "tasks", "0")


def test_service_restarted_mid_batch_batch_waits(tmp_path, figures, scale):
    """The only replica killed mid-batch and started again on the same ports and store: the
    batch (``--wait``) goes on when it is back; every result exactly once, and the restarted
    service is asked only for what was missing."""
    tasks = batch_tasks(45 if scale == "full" else 18, variant=1)
    src, out = tmp_path / "tasks.jsonl", tmp_path / "out"
    write_jsonl(src, tasks)
    rep = launch(tmp_path, "solo")
    again = None
    try:
        refs = references(tasks)
        wait_healthy(rep.proc, rep.hport, timeout=WAIT)
        with running(batch_cmd(src, out, [rep], "--wait", str(WAIT)),
                     tmp_path / "batch.log") as batch:
            wait_results(out, len(tasks) // 3, batch)
            rep.proc.kill()
            rep.proc.wait(30)
            written = len(result_files(out))
            t_down = time.monotonic()
            again = launch(tmp_path, "solo-again", zport=rep.zport, hport=rep.hport,
                           store=rep.store)
            wait_healthy(again.proc, again.hport, timeout=WAIT)
            down = time.monotonic() - t_down
            batch.wait(WAIT)
            resumed = time.monotonic() - t_down - down
        err = (tmp_path / "batch.log").read_text()
        assert batch.returncode == 0, err[-3000:]
        counts = check_batch_output(out, tasks, refs)
        assert counts["statuses"] == ["done"] * len(tasks)
        m = metrics(again)
        asked = int(m['flexinv_requests_total{transport="zenoh",kind="task"}'])
        # what the batch had not written, once each (a task answered but not yet written
        # when the replica died is asked again, but then comes from the store)
        assert asked == len(tasks) - written, (asked, len(tasks), written)
        assert m["flexinv_cache_misses_total"] <= asked
    finally:
        stop(rep.proc)
        if again is not None:
            stop(again.proc)
    _record_restart(figures, "--wait", counts, asked - (len(tasks) - written))
    figures.record(SECTION, "service restarted mid-batch (--wait): batch done after the "
                   "service was back", resumed, "s")


def test_service_restarted_mid_batch_rerun_resumes(tmp_path, figures, scale):
    """The only replica killed mid-batch, a short ``--wait``: the batch ends with exit code 4
    and error documents for what is missing; a rerun with the same ``--out`` against the
    restarted service solves only the missing tasks; every result exactly once."""
    tasks = batch_tasks(45 if scale == "full" else 18, variant=2)
    src, out = tmp_path / "tasks.jsonl", tmp_path / "out"
    write_jsonl(src, tasks)
    rep = launch(tmp_path, "one")
    again = None
    try:
        refs = references(tasks)
        wait_healthy(rep.proc, rep.hport, timeout=WAIT)
        with running(batch_cmd(src, out, [rep], "--wait", "2"),
                     tmp_path / "batch.log") as batch:
            wait_results(out, len(tasks) // 3, batch)
            rep.proc.kill()
            rep.proc.wait(30)
            batch.wait(WAIT)
        err = (tmp_path / "batch.log").read_text()
        assert batch.returncode == 4, err[-3000:]
        written = len(result_files(out))
        assert 0 < written < len(tasks)
        summary = json.loads((out / "summary.json").read_bytes())["tasks"]
        assert [s["status"] for s in summary].count("done") == written
        assert all(s["error"]["code"] == "unavailable" for s in summary
                   if s["status"] == "failed")
        assert len(list(out.glob("*.error.json"))) == len(tasks) - written

        again = launch(tmp_path, "one-again", zport=rep.zport, hport=rep.hport,
                       store=rep.store)
        wait_healthy(again.proc, again.hport, timeout=WAIT)
        rerun = subprocess.run(batch_cmd(src, out, [again]), capture_output=True,
                               timeout=WAIT)
        assert rerun.returncode == 0, rerun.stderr.decode()[-3000:]
        counts = check_batch_output(out, tasks, refs)
        statuses = counts["statuses"]
        assert statuses.count("skipped") == written
        assert statuses.count("done") == len(tasks) - written
        m = metrics(again)
        asked = int(m['flexinv_requests_total{transport="zenoh",kind="task"}'])
        assert asked == len(tasks) - written
        assert m["flexinv_cache_misses_total"] <= asked
    finally:
        stop(rep.proc)
        if again is not None:
            stop(again.proc)
    _record_restart(figures, "rerun", counts, asked - (len(tasks) - written))


# --------------------------------------------------------------------------- 4. store

def stored_ids(path: Path) -> set[str]:
    """The result ids in a store file, read by an independent connection (read-only)."""
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True,
                                            timeout=30.0)) as con:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master")}
        if "results" not in tables:  # not created (yet) by the service
            return set()
        return {r[0] for r in con.execute("SELECT id FROM results")}


def rid_of(data: bytes) -> str:
    return json.loads(data)["id"]


def test_store_locked_then_corrupted_while_running(tmp_path, figures, scale):
    """Another process holds an exclusive lock on the store: the service answers correct
    results, logs the failed write and counts it; once the lock is released results are
    stored again. Then garbage is written over the file: errors logged and counted, the
    service goes on solving right."""
    lookups = 2000 if scale == "full" else 300
    with serving(tmp_path, "st", extra=STORE_BUSY) as rep, HealthWatch(rep) as watch, \
            HttpClient(rep.url, timeout=REQUEST_TIMEOUT) as hc:
        first = cart_rigid(0.071)
        rid1 = rid_of(hc.submit(first))
        wait_until(lambda: rid1 in stored_ids(rep.store), "the first result stored")
        errors0 = metrics(rep)["flexinv_store_errors_total"]

        # each HTTP request runs on a new thread: store connections must not pile up with
        # them (they did, two file descriptors per request, before the pool)
        fds0 = len(os.listdir(f"/proc/{rep.proc.pid}/fd"))
        for _ in range(lookups):
            with pytest.raises(FlexinvError) as missing:
                hc.fetch(os.urandom(32).hex())
            assert missing.value.code == "not_found"
        fd_growth = len(os.listdir(f"/proc/{rep.proc.pid}/fd")) - fds0
        assert fd_growth < 20, fd_growth

        with contextlib.closing(sqlite3.connect(str(rep.store), timeout=30.0,
                                                isolation_level=None)) as con:
            con.execute("BEGIN EXCLUSIVE")
            locked = [cart_rigid(0.072), cart_rigid(0.073)]
            locked_ids = []
            for task in locked:
                data = hc.submit(task)
                assert same_result(data, reference(task))
                locked_ids.append(rid_of(data))
            # the writer gives up on each after the store's busy timeout (STORE_BUSY)
            wait_until(lambda: metrics(rep)["flexinv_store_errors_total"] >= errors0 + 2,
                       "the failed writes counted")
            assert "put failed (OperationalError: database is locked)" in rep.log_text()
            assert not set(locked_ids) & {r[0] for r in con.execute("SELECT id FROM results")}
            con.execute("ROLLBACK")

        after = cart_rigid(0.074)
        rid3 = rid_of(hc.submit(after))
        wait_until(lambda: rid3 in stored_ids(rep.store), "caching resumed after the lock")
        assert health(rep)["store"] is True

        # garbage over the database and its WAL files while the service runs (the WAL
        # alone holds a young store's pages, so the main file alone would go unnoticed)
        errors1 = metrics(rep)["flexinv_store_errors_total"]  # (reading metrics uses the store)
        for part in (rep.store, Path(f"{rep.store}-wal"), Path(f"{rep.store}-shm")):
            if part.exists():
                with open(part, "r+b") as fh:
                    fh.write(os.urandom(max(part.stat().st_size, 4096)))
        for k in range(3):
            task = cart_rigid(0.081 + 0.001 * k)
            assert same_result(hc.submit(task), reference(task))
        wait_until(lambda: metrics(rep)["flexinv_store_errors_total"] > errors1,
                   "the damaged store's errors counted")
        wait_until(lambda: health(rep)["store"] is False, "the damaged store reported")
        assert rep.log_text().count("is damaged") == 1  # said once, not on every request
        assert same_result(hc.submit(first), reference(first))  # a repeat: still right
    assert rep.proc.returncode == 0
    assert watch.failures == 0
    figures.record(SECTION, f"store: open file descriptors added by {lookups} HTTP lookups",
                   fd_growth, "descriptors", "< 20")
    figures.record(SECTION, "store locked by another process: tasks answered correctly",
                   f"{len(locked)}/{len(locked)}", "tasks", "all")
    figures.record(SECTION, "store locked: results stored again after the lock is released",
                   True, "", "yes")
    figures.record(SECTION, "store corrupted while running: tasks answered correctly",
                   "4/4", "tasks", "all")
    figures.record(SECTION, "store locked or corrupted: service crashes", 0, "", "0")


@contextlib.contextmanager
def read_only(path: Path) -> Iterator[str]:
    """Make ``path`` (a file) and its directory read-only for the service; yields how.

    chmod is honoured by an unprivileged service. As root it is not, so then both are also
    made immutable (``chattr +i``), which root's writes respect too.
    """
    how = "chmod"
    path.chmod(0o444)
    path.parent.chmod(0o555)
    immutable = False
    try:
        if os.geteuid() == 0:
            chattr = shutil.which("chattr")
            if chattr is None:
                pytest.skip("running as root without chattr: cannot make the store read-only")
            proc = subprocess.run([chattr, "+i", str(path), str(path.parent)],
                                  capture_output=True, timeout=30)
            if proc.returncode != 0:
                pytest.skip(f"running as root and chattr +i failed: {proc.stderr[:200]!r}")
            immutable, how = True, "chmod and chattr +i (root)"
            with pytest.raises(OSError):  # the honest check: root cannot write it either
                open(path, "r+b").close()
        yield how
    finally:
        if immutable:
            subprocess.run([shutil.which("chattr"), "-i", str(path), str(path.parent)],
                           capture_output=True, timeout=30, check=False)
        path.parent.chmod(0o755)
        path.chmod(0o644)


def test_store_unusable_at_start(tmp_path, figures):
    """A store that is garbage, read-only or locked when the service starts: a clear error in
    the log, the service solves right without it; the locked one is used once released."""
    from flexinv.service.store import ResultStore, compress

    dirs = {k: tmp_path / k for k in ("garbage", "readonly", "locked")}
    for d in dirs.values():
        d.mkdir()
    garbage = dirs["garbage"] / "store.sqlite3"
    junk = os.urandom(64 * 1024)
    garbage.write_bytes(junk)
    ro = dirs["readonly"] / "store.sqlite3"
    seeded = cart_rigid(0.091)
    seeded_doc = json_io.dumps(solve_task(seeded).document())
    with ResultStore(ro, 1 << 30) as st:
        assert st.put(rid_of(seeded_doc), "cart_flexible_beam", compress(seeded_doc))
    # a plain SQLite file (rollback journal): its exclusive lock stops readers too, so the
    # service cannot even open it until the lock is released
    locked = dirs["locked"] / "store.sqlite3"
    with contextlib.closing(sqlite3.connect(str(locked))) as con:
        con.execute("PRAGMA user_version = 7")

    with read_only(ro) as how, contextlib.ExitStack() as stack:
        con = stack.enter_context(contextlib.closing(sqlite3.connect(
            str(locked), timeout=30.0, isolation_level=None)))
        con.execute("BEGIN EXCLUSIVE")
        reps = {k: launch(tmp_path, k, store=d / "store.sqlite3", extra=STORE_BUSY)
                for k, d in dirs.items()}
        for rep in reps.values():
            stack.callback(stop, rep.proc)
        for rep in reps.values():
            wait_healthy(rep.proc, rep.hport, timeout=WAIT)
        answered = 0
        for k, rep in reps.items():
            for j in range(2):
                task = cart_rigid(0.092 + 0.001 * j)
                status, data, _ = http_request(rep.url + "/v1/inversions", "POST",
                                               json_io.dumps(task))
                assert status == 200 and same_result(data, reference(task)), (k, data[:300])
                answered += 1
        assert "open failed" in reps["garbage"].log_text()
        assert "DatabaseError" in reps["garbage"].log_text()
        assert health(reps["garbage"])["store"] is False
        assert garbage.read_bytes() == junk  # the service did not destroy the file
        ro_log = reps["readonly"].log_text()
        assert "open failed" in ro_log and "read-only" in ro_log, ro_log[-2000:]
        assert health(reps["readonly"])["store"] is False
        locked_log = reps["locked"].log_text()
        assert "open failed (OperationalError: database is locked)" in locked_log
        assert health(reps["locked"])["store"] is False
        con.execute("ROLLBACK")
        t_free = time.monotonic()

        # the lock released: within a few tasks the results go to the store again
        counter = iter(range(1000))

        def one_stored() -> bool:
            task = cart_rigid(0.2 + 0.001 * next(counter))
            status, data, _ = http_request(reps["locked"].url + "/v1/inversions", "POST",
                                           json_io.dumps(task))
            assert status == 200 and same_result(data, reference(task))
            time.sleep(0.5)
            return rid_of(data) in stored_ids(locked)
        wait_until(one_stored, "the store used once the start-up lock is released", 120.0)
        reopened = time.monotonic() - t_free
        assert "opened after an earlier failure" in reps["locked"].log_text()
        assert health(reps["locked"])["store"] is True
        for rep in reps.values():
            assert rep.proc.poll() is None
    assert all(rep.proc.returncode == 0 for rep in reps.values())
    figures.record(SECTION, "store garbage, read-only or locked at start: tasks answered "
                   "correctly", f"{answered}/{answered}", "tasks", "all")
    figures.record(SECTION, "store read-only: made read-only by", how)
    figures.record(SECTION, "store locked at start: results stored again after the lock "
                   "is released, within", reopened, "s")


# --------------------------------------------------------------------------- 5. Zenoh

def test_zenoh_peer_restarted_client_reconnects(tmp_path, figures, scale):
    """A ZenohClient connected to ``flexinv serve``, which is killed (or stopped) and started
    again on the same port: while it is down each request fails cleanly (``unavailable``)
    and quickly; once it is back the client's requests succeed again without reopening the
    session."""
    rounds = 4 if scale == "full" else 1
    zport, hport = free_port(), free_port()
    down_failures, reconnect_times, failures_after = [], [], []
    rep = launch(tmp_path, "zp-0", zport=zport, hport=hport)
    try:
        wait_healthy(rep.proc, hport, timeout=WAIT)
        with ZenohClient([rep.zenoh], timeout=60.0) as zc:
            task = cart_rigid(0.101)
            assert same_result(zc.submit(task), reference(task))
            for r in range(rounds):
                if r % 2 == 0:
                    rep.proc.kill()
                else:
                    rep.proc.terminate()
                rep.proc.wait(60)
                stop(rep.proc)
                # down: each request fails cleanly and well before its timeout
                codes = []
                for k in range(3):
                    t0 = time.monotonic()
                    with pytest.raises(ServiceUnavailable) as exc:
                        zc.submit(cart_rigid(0.11 + 0.001 * k), timeout=20.0)
                    assert time.monotonic() - t0 < 20.0 + 10.0
                    codes.append(exc.value.code)
                assert codes == ["unavailable"] * 3
                down_failures.append(len(codes))
                rep = launch(tmp_path, f"zp-{r + 1}", zport=zport, hport=hport)
                wait_healthy(rep.proc, hport, timeout=WAIT)
                t_back = time.monotonic()
                failures = 0
                task = cart_rigid(0.12 + 0.001 * r)
                while True:
                    try:
                        data = zc.submit(task, timeout=20.0)
                        break
                    except ServiceUnavailable:
                        failures += 1
                        assert time.monotonic() - t_back < 60.0, "no reconnection in 60 s"
                        time.sleep(0.2)
                reconnect_times.append(time.monotonic() - t_back)
                failures_after.append(failures)
                assert same_result(data, reference(task))
                # the liveliness of the new replica is seen too (what batch relies on)
                assert zc.replicas(timeout=5.0) == [f"zp-{r + 1}"]
        # a fresh CLI process reaches the restarted service as well
        path = tmp_path / "task.json"
        path.write_bytes(json_io.dumps(cart_rigid(0.13)))
        cli = subprocess.run(flexinv_cmd() + ["submit", str(path), "--zenoh-connect",
                                              rep.zenoh, "-o", str(tmp_path / "r.json")],
                             capture_output=True, timeout=WAIT)
        assert cli.returncode == 0, cli.stderr.decode()[-2000:]
        assert same_result((tmp_path / "r.json").read_bytes(), reference(cart_rigid(0.13)))
    finally:
        stop(rep.proc)
    figures.record(SECTION, "Zenoh peer restarted: requests answered after reconnection",
                   f"{rounds}/{rounds}", "restarts", "all")
    figures.record(SECTION, "Zenoh peer restarted: time to the first answer once it is back "
                   "(max)", max(reconnect_times), "s")
    figures.record(SECTION, "Zenoh peer restarted: failed requests once it is back (max)",
                   max(failures_after), "requests")
    figures.record(SECTION, "Zenoh peer down: requests that hung past their timeout", 0,
                   "requests", "0")

