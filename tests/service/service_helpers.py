"""Helpers of the service tests: free ports, tasks, raw HTTP and Zenoh requests, checks."""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import multiprocessing
import os
import re
import shlex
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from importlib import resources
from pathlib import Path

from flexinv.schemas import validation

ROBOT, CART = "flexible_parallel_robot", "cart_flexible_beam"
TOKEN = "test-token"
#: time limit of every request the tests make [s]
REQUEST_TIMEOUT = 120.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def example(name: str) -> dict:
    path = resources.files("flexinv.client.examples").joinpath(f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))


def cart_rigid(end: float = 0.05, **changes) -> dict:
    """A fast task (~20 ms): the cart's line, rigid method."""
    task = {"schema": "flexinv.task/1", "model": {"name": CART}, "method": "rigid",
            "trajectory": {"kind": "line", "start": [0.0], "end": [end], "t_start": 0.2,
                           "duration": 0.4},
            "horizon": "auto"}
    task.update(copy.deepcopy(changes))
    return task


def slow_robot_task(seconds: float = 20.0, timeout: float | None = None,
                    end: float = 0.2) -> dict:
    """The robot's exact line over a long horizon (a large result, but warm a fraction of
    a second: not what keeps a worker busy for seconds, :func:`nlp_robot_task` is); with
    its own time limit ``timeout`` the adapted line (the exact inversion and then the
    redefined one), since a task of method exact may not give options.timeout."""
    task = example("line_exact")
    task["horizon"] = [0.0, seconds]
    task["trajectory"]["end"] = [end, -0.35]
    if timeout is not None:
        task.update(method="adapted", w=0.5, options={"timeout": timeout})
    return task


def nlp_robot_task(end: float = 0.2, intervals: int | None = None,
                   solver: str | None = None) -> dict:
    """Seconds of the NLP: the reference line in 0.15 s (its limits active), the NLP forced
    (``options.route: "nlp"``); on a finer mesh than the default with ``intervals``,
    longer iterations; ``solver`` (e.g. ``ipopt``, whose iterations are longer than the
    default interior point's) when given."""
    task = copy.deepcopy(example("line_exact"))
    task["method"] = "optimal"
    task["trajectory"]["duration"] = 0.15
    task["trajectory"]["end"] = [end, -0.35]
    task["horizon"] = "auto"
    task["options"] = {"route": "nlp"}
    if intervals is not None:
        task["options"]["intervals"] = intervals
    if solver is not None:
        task["options"]["solver"] = solver
    return task


def wait_for(predicate, timeout: float = 120.0) -> None:
    """Poll ``predicate`` until it is true (AssertionError after ``timeout`` [s]: a hang
    guard, not a timing target)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached")
        time.sleep(0.02)


def http_request(url: str, method: str = "GET", body: bytes | None = None,
                 token: str | None = TOKEN, timeout: float = REQUEST_TIMEOUT,
                 headers: dict | None = None) -> tuple[int, bytes, dict]:
    """(status, body, headers) of one HTTP request, error statuses included."""
    h = dict(headers or {})
    if token is not None:
        h["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=body, method=method, headers=h)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            return resp.status, resp.read(), dict(resp.headers)
    except urllib.error.HTTPError as exc:
        with exc:
            return exc.code, exc.read(), dict(exc.headers)


def zenoh_request(session, key: str, payload: bytes | None,
                  timeout: float = REQUEST_TIMEOUT) -> tuple[bool, bytes]:
    """(ok, payload) of the one reply to a query (AssertionError if not exactly one)."""
    kwargs = {"timeout": timeout}
    if payload is not None:
        kwargs["payload"] = payload
    replies = list(session.get(key, **kwargs))
    assert len(replies) == 1, f"{len(replies)} replies on {key}"
    r = replies[0]
    if r.ok is not None:
        return True, r.ok.payload.to_bytes()
    return False, r.err.payload.to_bytes()


def check_document(ok: bool, data: bytes) -> dict:
    """A reply is a valid result document (ok) or a valid error document; returns it."""
    doc = json.loads(data)
    validation.validate(doc, "result" if ok else "error")
    return doc


def error_code(data: bytes) -> str:
    doc = json.loads(data)
    validation.validate(doc, "error")
    return doc["error"]["code"]


def comparable(doc: dict) -> dict:
    """A result document without its timing diagnostics (they differ run to run)."""
    out = dict(doc)
    out.pop("diagnostics")
    return out


def flexinv_cmd() -> list[str]:
    return [sys.executable, "-m", "flexinv.client.cli"]


def start_serve(tmp: Path, name: str, zport: int, hport: int, workers: int = 1,
                store: str | None = None, extra: tuple[str, ...] = (),
                warmup: bool = False) -> subprocess.Popen:
    """``flexinv serve`` in a subprocess (its stderr in tmp/<name>.log), ``--no-warmup``
    unless ``warmup``."""
    log = open(tmp / f"{name}.log", "wb")  # noqa: SIM115 (closed with the process)
    cmd = flexinv_cmd() + ["-v", "serve", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
                           "--http", f"127.0.0.1:{hport}", "--workers", str(workers),
                           "--replica-id", name, *(() if warmup else ("--no-warmup",)),
                           "--store", store or str(tmp / f"{name}.sqlite3"), *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    proc.log = log  # type: ignore[attr-defined]
    return proc


def wait_healthy(proc: subprocess.Popen, hport: int, timeout: float = 120.0) -> None:
    """Wait until the subprocess service answers /healthz (polling, bounded)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"flexinv serve exited with {proc.returncode}")
        try:
            status, _, _ = http_request(f"http://127.0.0.1:{hport}/healthz", timeout=2.0)
            if status == 200:
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise RuntimeError("flexinv serve did not become healthy")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    proc.log.close()  # type: ignore[attr-defined]


def json_slots(doc, out: list | None = None) -> list:
    """Every (container, key) of a JSON document, ``options`` excluded (they keep fuzzed
    tasks quick): the places a fuzzer may replace."""
    out = [] if out is None else out
    if isinstance(doc, dict):
        for k, v in doc.items():
            if k != "options":
                out.append((doc, k))
                json_slots(v, out)
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            out.append((doc, i))
            json_slots(v, out)
    return out


def json_values(scalars=None):
    """A hypothesis strategy of small JSON values (``scalars`` added to the leaves)."""
    from hypothesis import strategies as st

    leaves = (st.none() | st.booleans() | st.integers(-10**6, 10**6)
              | st.floats(allow_nan=False, allow_infinity=False, width=64)
              | st.text(max_size=12))
    if scalars is not None:
        leaves = leaves | scalars
    return st.recursive(
        leaves, lambda inner: st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=8)


def fuzz_base_tasks() -> list[dict]:
    """Quick valid tasks (each solves in well under a second, 5 s time limit) for a fuzzer
    to mutate: the cart's line by rigid, exact and redefined, and a robot rest task (the
    exact one without options.timeout, which exact may not give: the service's own time
    limit bounds it)."""
    return [
        cart_rigid(options={"timeout": 5.0}),
        cart_rigid(method="exact"),
        cart_rigid(method="redefined", w=0.5, options={"timeout": 5.0}),
        {"schema": "flexinv.task/1", "model": {"name": ROBOT}, "method": "rigid",
         "trajectory": {"kind": "rest", "position": [0.1, -0.5]}, "horizon": [0.0, 0.05],
         "options": {"timeout": 5.0}},
    ]


def image_command(role: str) -> list[str]:
    """The command line the image runs in ``role`` (``replica``, ``router``): the
    entrypoint's ``exec flexinv ...`` line for it, with the Dockerfile's ENV values."""
    root = Path(__file__).resolve().parents[2]
    dockerfile = re.sub(r"\\\n", " ", (root / "Dockerfile").read_text(encoding="utf-8"))
    env = dict(re.findall(r"\b(FLEXINV_\w+)=(\S+)", "\n".join(
        line for line in dockerfile.splitlines() if line.startswith("ENV "))))
    script = re.sub(r"\\\n", " ", (root / "docker" / "entrypoint.sh").read_text())
    block = script.split(f"\n  {role})", 1)[1].split(";;", 1)[0]
    line = next(x for x in block.splitlines() if x.strip().startswith("exec flexinv "))
    words = shlex.split(line.replace('"$@"', ""))[2:]  # after "exec flexinv"
    return [re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], w) for w in words]


def worker_reply(conn, timeout: float) -> bytes:
    """The next reply on a worker's pipe, past its counter messages (``C``: a worker sends
    them at any time, e.g. once its warm-ups are done)."""
    while True:
        assert conn.poll(timeout), "no reply from the worker"
        msg = conn.recv_bytes()
        if msg[:1] != b"C":
            return msg


@contextlib.contextmanager
def spawned_worker(warmup: bool = False):
    """A real worker process (``worker_main``, spawned) and the parent's end of its pipe:
    ``(process, connection)``; at exit the end-of-work message, then the process joined."""
    from flexinv.service.workers import worker_main

    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=True)
    settings = json.dumps({"max_horizon": 30.0, "max_samples": 100_001, "warmup": warmup,
                           "log_level": logging.WARNING})
    proc = ctx.Process(target=worker_main, args=(child, settings), daemon=True)
    proc.start()
    child.close()
    try:
        yield proc, parent
    finally:
        parent.send_bytes(b"")  # the end-of-work message
        proc.join(30)
        if proc.is_alive():
            proc.kill()
            proc.join(10)
        parent.close()
