"""The command line against real ``flexinv serve`` subprocesses: submit over both
transports (task documents and CSV), exit codes, and a batch over two replicas of which one
is killed midway."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_helpers import (
    CART,
    cart_rigid,
    example,
    flexinv_cmd,
    free_port,
    http_request,
    start_serve,
    stop,
    wait_healthy,
)

from flexinv.schemas import json_io, validation


def flexinv(*args, timeout: float = 300.0, stdin: bytes | None = None):
    return subprocess.run(flexinv_cmd() + list(args), capture_output=True, timeout=timeout,
                          input=stdin)


@pytest.fixture(scope="module")
def replica(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("serve")
    zport, hport = free_port(), free_port()
    proc = start_serve(tmp, "cli", zport, hport, workers=1)
    try:
        wait_healthy(proc, hport)
        yield {"zenoh": f"tcp/127.0.0.1:{zport}", "url": f"http://127.0.0.1:{hport}",
               "tmp": tmp}
    finally:
        stop(proc)


def test_submit_over_zenoh_and_http(replica, tmp_path):
    task = tmp_path / "task.json"
    task.write_bytes(json_io.dumps(example("cart_line_exact")))
    z = flexinv("submit", str(task), "--zenoh-connect", replica["zenoh"], "-o",
                str(tmp_path / "z.json"), "--csv", str(tmp_path / "z.csv"))
    assert z.returncode == 0, z.stderr.decode()
    h = flexinv("submit", str(task), "--via", "http", "--url", replica["url"],
                "--plot", str(tmp_path / "h.png"))
    assert h.returncode == 0, h.stderr.decode()
    zdoc = json.loads((tmp_path / "z.json").read_bytes())
    hdoc = json.loads(h.stdout)
    validation.validate(zdoc, "result")
    assert zdoc == hdoc  # the second answer comes from the store: the same document
    assert (tmp_path / "z.csv").read_text().startswith("t,")
    assert (tmp_path / "h.png").stat().st_size > 1000


def test_submit_fetches_a_stored_result_by_id(replica, tmp_path):
    """``flexinv submit --id ID`` writes the stored result, over Zenoh (with --model) and
    HTTP, equal to the answer that stored it; a malformed id, an id nobody stored and a
    missing --model over Zenoh are refused by name."""
    task = tmp_path / "task.json"
    task.write_bytes(json_io.dumps(example("cart_line_exact")))
    first = flexinv("submit", str(task), "--zenoh-connect", replica["zenoh"])
    assert first.returncode == 0, first.stderr.decode()
    doc = json.loads(first.stdout)
    z = flexinv("submit", "--id", doc["id"], "--model", CART, "--zenoh-connect",
                replica["zenoh"])
    h = flexinv("submit", "--id", doc["id"], "--via", "http", "--url", replica["url"])
    assert z.returncode == 0 and h.returncode == 0, (z.stderr, h.stderr)
    assert json.loads(z.stdout) == doc == json.loads(h.stdout)
    bad = flexinv("submit", "--id", "abc", "--via", "http", "--url", replica["url"])
    assert bad.returncode == 2 and b"--id 'abc'" in bad.stderr
    no_model = flexinv("submit", "--id", doc["id"], "--zenoh-connect", replica["zenoh"])
    assert no_model.returncode == 2 and b"--model" in no_model.stderr
    unknown = flexinv("submit", "--id", "0" * 64, "--via", "http", "--url", replica["url"])
    assert unknown.returncode != 0 and b"not_found" in unknown.stderr
    assert unknown.stdout == b""


def test_submit_csv_samples(replica, tmp_path):
    rows = ["t,x"] + [f"{0.1 * k:.1f},{0.002 * k * k:.6f}" for k in range(8)]
    path = tmp_path / "path.csv"
    path.write_text("\n".join(rows) + "\n")
    p = flexinv("submit", str(path), "--model", CART, "--method", "rigid", "--zenoh-connect",
                replica["zenoh"])
    assert p.returncode == 0, p.stderr.decode()
    doc = json.loads(p.stdout)
    assert doc["task"]["trajectory"]["kind"] == "samples"
    assert doc["task"]["trajectory"]["t"][-1] == pytest.approx(0.7)
    missing = flexinv("submit", str(path), "--zenoh-connect", replica["zenoh"])
    assert missing.returncode == 2


def test_submit_exit_codes(replica, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_bytes(json_io.dumps({"schema": "flexinv.task/1", "model": {"name": CART},
                                 "method": "rigid"}))
    for via in (["--zenoh-connect", replica["zenoh"]], ["--via", "http", "--url",
                                                        replica["url"]]):
        p = flexinv("submit", str(bad), *via)
        assert p.returncode == 2 and b"invalid_task" in p.stderr
        assert p.stdout == b""
    failed = tmp_path / "failed.json"
    failed.write_bytes(json_io.dumps(dict(example("line_exact"), options={"max_iter": 1})))
    p = flexinv("submit", str(failed), "--zenoh-connect", replica["zenoh"])
    assert p.returncode == 3 and b"solver_failed" in p.stderr
    good = tmp_path / "good.json"
    good.write_bytes(json_io.dumps(cart_rigid()))
    p = flexinv("submit", str(good), "--zenoh-connect", f"tcp/127.0.0.1:{free_port()}")
    assert p.returncode == 4
    p = flexinv("submit", str(good), "--via", "http", "--url", f"http://127.0.0.1:{free_port()}")
    assert p.returncode == 4


def _batch_tasks(n: int) -> list[dict]:
    """Tasks of ~0.1 to 0.3 s each (cart, exact), all different."""
    out = []
    for k in range(n):
        task = example("cart_line_exact")
        task["trajectory"]["end"] = [0.02 + 0.003 * k]
        task["name"] = f"batch-{k}"
        out.append(task)
    return out


def test_batch_over_two_replicas_one_killed_midway(tmp_path):
    tasks = _batch_tasks(24)
    src = tmp_path / "tasks.jsonl"
    src.write_text("\n".join(json.dumps(t) for t in tasks) + "\n")
    ports = [(free_port(), free_port()) for _ in range(2)]
    procs = [start_serve(tmp_path, name, z, h, workers=1)
             for name, (z, h) in zip(("ra", "rb"), ports, strict=True)]
    try:
        for proc, (_, h) in zip(procs, ports, strict=True):
            wait_healthy(proc, h)
        out = tmp_path / "out"
        connect = [a for z, _ in ports for a in ("--zenoh-connect", f"tcp/127.0.0.1:{z}")]
        batch = subprocess.Popen(flexinv_cmd() + ["-v", "batch", str(src), "--out", str(out),
                                                  *connect],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 240
        while len(list(out.glob("*.json"))) < 6 and batch.poll() is None:
            assert time.monotonic() < deadline, "batch made no progress"
            time.sleep(0.05)
        procs[0].send_signal(signal.SIGKILL)
        _, err = batch.communicate(timeout=300)
        assert batch.returncode == 0, err.decode()[-3000:]
        results = sorted(p for p in out.glob("*.json") if p.name != "summary.json")
        ids = [json.loads(p.read_bytes())["id"] for p in results]
        assert len(results) == len(tasks) == len(set(ids))
        for p in results:
            doc = json.loads(p.read_bytes())
            validation.validate(doc, "result")
            assert p.name == f"{doc['id']}.json"
        names = sorted(json.loads(p.read_bytes())["task"]["name"] for p in results)
        assert names == sorted(t["name"] for t in tasks)
        summary = json.loads((out / "summary.json").read_bytes())["tasks"]
        assert [s["status"] for s in summary] == ["done"] * len(tasks)
        assert b"tasks/s" in err  # the progress line
        assert b"its tasks go to other replicas" in err  # killed while the batch ran
        # resumable: a second run skips everything (only the live replica is left)
        again = flexinv("batch", str(src), "--out", str(out), "--zenoh-connect",
                        f"tcp/127.0.0.1:{ports[1][0]}")
        assert again.returncode == 0, again.stderr.decode()[-2000:]
        summary = json.loads((out / "summary.json").read_bytes())["tasks"]
        assert [s["status"] for s in summary] == ["skipped"] * len(tasks)
    finally:
        if "batch" in locals() and batch.poll() is None:
            batch.kill()
            batch.communicate(timeout=30)
        for proc in procs:
            stop(proc)


def test_batch_reports_invalid_tasks_and_a_dead_service(tmp_path):
    src = tmp_path / "tasks"
    src.mkdir()
    (src / "bad.json").write_bytes(b'{"schema": "flexinv.task/1"}')
    p = flexinv("batch", str(src), "--out", str(tmp_path / "out"), "--no-progress")
    assert p.returncode == 2
    assert (tmp_path / "out" / "bad.json.error.json").exists()
    (src / "good.json").write_bytes(json_io.dumps(cart_rigid()))
    p = flexinv("batch", str(src), "--out", str(tmp_path / "out"), "--zenoh-connect",
                f"tcp/127.0.0.1:{free_port()}", "--no-progress")
    assert p.returncode == 4


#: the serve process's heavy imports: each comes after its workers have been spawned
_HEAVY = ("numpy", "casadi", "flexinv.solvers.tasks")
#: ``flexinv serve`` in this process, saying on stderr which child processes it had when it
#: first imported each of ``_HEAVY`` (an audit hook: it sees every module's first import)
_ORDER_PROBE = """
import multiprocessing, sys
heavy, seen = {heavy!r}, set()
def hook(event, args):
    if event == "import" and args[0] in heavy and args[0] not in seen:
        seen.add(args[0])
        pids = " ".join(str(p.pid) for p in multiprocessing.active_children())
        sys.stderr.write(f"FIRST-IMPORT {{args[0]}} children: {{pids}}\\n")
sys.addaudithook(hook)
from flexinv.client.cli import main
sys.exit(main({argv!r}))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/comm")
def test_serve_spawns_its_workers_before_it_imports_numpy_casadi_and_the_solvers(tmp_path):
    """``flexinv serve`` spawns its workers first, so that they import the solvers while
    the serve process imports its own modules (``docs/architecture.md``): when the serve
    process first imports numpy, CasADi and the solvers' task module, its worker exists
    already, and the replica answers a task; the serve process never loads SciPy (the
    solvers), only the worker does."""
    zport, hport = free_port(), free_port()
    argv = ["-v", "serve", "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--http",
            f"127.0.0.1:{hport}", "--workers", "1", "--no-store", "--replica-id", "order"]
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115 (closed by stop)
    proc = subprocess.Popen([sys.executable, "-c",
                             _ORDER_PROBE.format(heavy=_HEAVY, argv=argv)],
                            stdout=subprocess.DEVNULL, stderr=log)
    proc.log = log  # type: ignore[attr-defined]
    try:
        wait_healthy(proc, hport)
        status, data, _ = http_request(f"http://127.0.0.1:{hport}/v1/inversions", "POST",
                                       json_io.dumps(cart_rigid()), token=None)
        assert status == 200, data[:300]
        lines = [line.split() for line in (tmp_path / "serve.log").read_text().splitlines()
                 if line.startswith("FIRST-IMPORT ")]
        children = {words[1]: [int(p) for p in words[3:]] for words in lines}
        assert sorted(children) == sorted(_HEAVY), lines
        for name, pids in children.items():
            assert pids, f"{name} was imported before any worker was spawned"
            for pid in pids:  # the workers, not some other child
                comm = Path(f"/proc/{pid}/comm").read_text().strip()
                assert comm == "flexinv-worker", (name, pid, comm)
        # the admission needs no solver: SciPy's libraries are mapped in the worker that
        # solved the task, not in the serve process that admitted it
        worker = children["numpy"][0]
        assert "/scipy/" in Path(f"/proc/{worker}/maps").read_text()
        assert "/scipy/" not in Path(f"/proc/{proc.pid}/maps").read_text()
    finally:
        stop(proc)


def test_serve_help_imports_neither_numpy_nor_casadi_nor_the_service():
    """The command line registers only the command it runs: ``flexinv serve --help`` (and
    ``serve`` until it spawns its workers) imports no numpy, CasADi, jsonschema or service
    core, while the top-level help still lists every command."""
    probe = ("import sys\nfrom flexinv.client.cli import main\ntry:\n    main(['serve', "
             "'--help'])\nexcept SystemExit:\n    pass\nprint(sorted(m for m in ('numpy', "
             "'casadi', 'jsonschema', 'flexinv.service.app') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=60)
    lines = out.stdout.decode().splitlines()
    assert "--zenoh-listen ENDPOINT" in "\n".join(lines)
    assert lines[-1] == "[]", lines[-1]
    top = flexinv("--help", timeout=60).stdout.decode()
    assert all(name in top for name in ("solve", "serve", "rig-relay", "learn"))
