"""Replicas on several hosts through a Zenoh router (network namespaces on this machine).

Four hosts on one bridge: a router (``flexinv router``), two replicas (``flexinv serve
--zenoh-mode client``) and a batch client (``flexinv batch --zenoh-mode client``), every
process a real one in its own network namespace. Checked: the client discovers both
replicas by liveliness through the router; a batch of 24 tasks is spread over both and
solved once each; a replica killed, and the router restarted, in the middle of a batch,
each with every result there exactly once and equal to an in-process solve. Skipped, with
the reason, where namespaces cannot be made (not root, no iproute2).
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from netns_hosts import Hosts, unavailable
from service_helpers import example

from flexinv.client.commands.batch import Item, prepare_items
from flexinv.schemas import json_io, validation
from flexinv.solvers.result import InversionResult
from flexinv.solvers.tasks import solve_task

PORT = 7447
N_TASKS = 24
#: longest wait for a replica to start, a batch to end, a router to come back [s]
START_TIMEOUT, BATCH_TIMEOUT = 120.0, 300.0

READ_METRICS = ("import urllib.request\n"
                "print(urllib.request.urlopen('http://127.0.0.1:8080/metrics', timeout=10)"
                ".read().decode())")


class Cluster:
    """The router, the replicas and the client host, and their processes."""

    def __init__(self, hosts: Hosts, tmp: Path):
        self.hosts, self.tmp = hosts, tmp
        self.router_ep = f"tcp/{hosts.address['router']}:{PORT}"
        self.router = None
        self.replicas: dict[str, object] = {}

    def start_router(self) -> None:
        self.router = self.hosts.flexinv("router", [
            "router", "--listen", self.router_ep, "--zenoh-insecure"], self.tmp / "router.log")

    def start_replica(self, name: str) -> None:
        self.replicas[name] = self.hosts.flexinv(name, [
            "-v", "serve", "--zenoh-mode", "client", "--zenoh-connect", self.router_ep,
            "--http", "127.0.0.1:8080", "--workers", "1", "--no-warmup",
            "--store", str(self.tmp / f"{name}.sqlite3"), "--replica-id", name],
            self.tmp / f"{name}.log")

    def wait_live(self, names: set[str]) -> None:
        for name in names:
            assert self.replicas[name].poll() is None, self.log(name)
        self.hosts.wait_replicas("client", [self.router_ep], names, START_TIMEOUT)

    def metric(self, name: str, metric: str) -> float:
        res = self.hosts.run(name, [sys.executable, "-c", READ_METRICS], timeout=60)
        assert res.returncode == 0, res.stderr
        for line in res.stdout.splitlines():
            if line.startswith(metric + " "):
                return float(line.split()[1])
        raise AssertionError(f"no {metric} in the metrics of {name}")

    def batch(self, tasks: Path, out: Path):
        return self.hosts.flexinv("client", [
            "batch", str(tasks), "--out", str(out), "--zenoh-mode", "client",
            "--zenoh-connect", self.router_ep, "--wait", "60", "--timeout", "120",
            "--no-progress"], self.tmp / f"{out.name}.log")

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = unavailable()
    if reason is not None:
        pytest.skip(f"namespaced hosts cannot be made here: {reason}")
    tmp = tmp_path_factory.mktemp("hosts")
    with Hosts(["router", "rep1", "rep2", "client"]) as hosts:
        c = Cluster(hosts, tmp)
        c.start_router()
        c.start_replica("rep1")
        c.start_replica("rep2")
        yield c


def write_tasks(path: Path, salt: int) -> dict[str, dict]:
    """24 distinct tasks (the robot's exact line, ends apart); their ids -> tasks."""
    tasks = []
    for k in range(N_TASKS):
        task = example("line_exact")
        task["trajectory"]["end"] = [0.15 + 0.002 * k + 0.0005 * salt, -0.35]
        tasks.append(task)
    path.write_text("".join(json.dumps(t) + "\n" for t in tasks))
    items = [Item(f"t{k}", json_io.dumps(t)) for k, t in enumerate(tasks)]
    prepare_items(items)
    ids = {i.rid: t for i, t in zip(items, tasks, strict=True)}
    assert len(ids) == N_TASKS
    return ids


def results_after(out: Path) -> set[str]:
    return {p.stem for p in out.glob("*.json") if len(p.stem) == 64}


def wait_results(out: Path, n: int, proc) -> None:
    deadline = time.monotonic() + BATCH_TIMEOUT
    while len(results_after(out)) < n:
        assert proc.poll() is None, "the batch ended early"
        assert time.monotonic() < deadline, "the batch does not progress"
        time.sleep(0.05)


def check_batch(out: Path, proc, ids: dict[str, dict], cluster: Cluster) -> None:
    """The batch ended with every result there exactly once, each a result document of
    its task; one of them equal to the in-process solve."""
    try:
        assert proc.wait(BATCH_TIMEOUT) == 0, cluster.log(out.name)
    finally:
        Hosts.stop(proc)
    summary = json.loads((out / "summary.json").read_text())["tasks"]
    assert sorted(t["id"] for t in summary) == sorted(ids)
    assert {t["status"] for t in summary} == {"done"}, summary
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([f"{rid}.json" for rid in ids] + ["summary.json"])
    for rid in ids:
        doc = json.loads((out / f"{rid}.json").read_text())
        assert doc["schema"] == validation.RESULT_SCHEMA and doc["id"] == rid
    rid = sorted(ids)[N_TASKS // 2]
    got = InversionResult.from_document(json.loads((out / f"{rid}.json").read_text()))
    want = solve_task(ids[rid]).result
    np.testing.assert_allclose(got.u, want.u, rtol=1e-9, atol=1e-12)


def test_replicas_discovered_and_a_batch_spread_over_both(cluster, tmp_path):
    cluster.wait_live({"rep1", "rep2"})
    ids = write_tasks(tmp_path / "tasks.jsonl", salt=0)
    out = tmp_path / "spread"
    check_batch(out, cluster.batch(tmp_path / "tasks.jsonl", out), ids, cluster)
    solved = {n: cluster.metric(n, "flexinv_cache_misses_total") for n in ("rep1", "rep2")}
    # each task solved once, on one of the two, and both took part
    assert sum(solved.values()) == N_TASKS and min(solved.values()) >= 1, solved


def test_a_replica_killed_mid_batch(cluster, tmp_path):
    cluster.wait_live({"rep1", "rep2"})
    ids = write_tasks(tmp_path / "tasks.jsonl", salt=1)
    out = tmp_path / "kill"
    proc = cluster.batch(tmp_path / "tasks.jsonl", out)
    wait_results(out, 4, proc)
    Hosts.stop(cluster.replicas["rep2"], signal.SIGKILL)
    assert len(results_after(out)) < N_TASKS, "the batch ended before the kill"
    check_batch(out, proc, ids, cluster)
    cluster.start_replica("rep2")  # for the next test: the same id and store


def test_the_router_restarted_mid_batch(cluster, tmp_path):
    cluster.wait_live({"rep1", "rep2"})
    ids = write_tasks(tmp_path / "tasks.jsonl", salt=2)
    out = tmp_path / "restart"
    proc = cluster.batch(tmp_path / "tasks.jsonl", out)
    wait_results(out, 4, proc)
    Hosts.stop(cluster.router, signal.SIGKILL)
    assert len(results_after(out)) < N_TASKS, "the batch ended before the restart"
    cluster.start_router()
    check_batch(out, proc, ids, cluster)
    cluster.wait_live({"rep1", "rep2"})  # both came back through the new router
