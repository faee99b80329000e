"""``flexinv serve`` says when it is ready, and ``flexinv submit`` shows the progress of a
long solve and cancels it on Ctrl-C, over HTTP and Zenoh (real processes on loopback)."""

from __future__ import annotations

import copy
import json
import os
import queue
import re
import signal
import subprocess
import threading
import time

import pytest
from service_helpers import cart_rigid, example, flexinv_cmd, free_port, stop

#: hang guard of every wait here [s] (not a timing target)
HANG = 180.0
READY = re.compile(r"^flexinv serve: replica (\S+) ready with 1 workers; zenoh (\S+) "
                   r"\(keys flexinv/inversion/<model>\), http (http://127\.0\.0\.1:\d+), "
                   r"store off$")


def long_task() -> dict:
    """Many seconds of IPOPT: the reference line in 0.15 s, the NLP forced, a fine mesh
    (IPOPT named: the default interior point can end before a progress line shows)."""
    task = copy.deepcopy(example("line_exact"))
    task["method"] = "optimal"
    task["trajectory"]["duration"] = 0.15
    task["trajectory"]["end"] = [0.19, -0.35]
    task["horizon"] = "auto"
    task["options"] = {"route": "nlp", "intervals": 500, "solver": "ipopt"}
    return task


def lines_of(stream) -> queue.Queue:
    """The lines of a text stream, read by a thread."""
    q: queue.Queue = queue.Queue()

    def read() -> None:
        for line in stream:
            q.put(line.rstrip("\n"))
        q.put(None)
    threading.Thread(target=read, daemon=True).start()
    return q


def wait_line(q: queue.Queue, pattern: str, seen: list[str]) -> re.Match:
    deadline = time.monotonic() + HANG
    while time.monotonic() < deadline:
        try:
            line = q.get(timeout=1.0)
        except queue.Empty:
            continue
        assert line is not None, f"stream ended without {pattern!r}: {seen}"
        seen.append(line)
        m = re.search(pattern, line)
        if m:
            return m
    raise AssertionError(f"no line {pattern!r} within {HANG} s: {seen}")


@pytest.fixture(scope="module")
def serve():
    zport = free_port()
    cmd = flexinv_cmd() + ["serve", "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--http",
                           "127.0.0.1:0", "--workers", "1", "--no-warmup", "--no-store",
                           "--replica-id", "progress-cli"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        seen: list[str] = []
        q = lines_of(proc.stderr)
        wait_line(q, r"^flexinv serve: starting 1 workers \.\.\.$", seen)
        m = READY.match(wait_line(q, " ready ", seen).string)
        assert m, seen
        yield {"zenoh": m.group(2), "http": m.group(3), "replica": m.group(1),
               "lines": seen, "zport": zport}
    finally:
        proc.log = proc.stderr  # what stop() closes
        stop(proc)


def test_serve_prints_one_ready_line_without_v(serve):
    from flexinv.client.remote import HttpClient

    assert serve["replica"] == "progress-cli"
    assert serve["zenoh"] == f"tcp/127.0.0.1:{serve['zport']}"
    assert len(serve["lines"]) == 2, serve["lines"]  # starting, ready: nothing else
    with HttpClient(serve["http"], timeout=30) as hc:  # the URL it printed answers
        assert hc.health()["status"] == "ok"


@pytest.mark.parametrize("via", ["http", "zenoh"])
def test_submit_shows_progress_and_ctrl_c_cancels(serve, via, tmp_path):
    path = tmp_path / "task.json"
    task = long_task()
    if via == "zenoh":
        task["trajectory"]["end"] = [0.185, -0.35]
    path.write_text(json.dumps(task), encoding="utf-8")
    transport = (["--via", "http", "--url", serve["http"]] if via == "http"
                 else ["--zenoh-connect", serve["zenoh"]])
    proc = subprocess.Popen(flexinv_cmd() + ["submit", str(path), "-o",
                                             str(tmp_path / "r.json"), *transport],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        seen: list[str] = []
        q = lines_of(proc.stderr)
        first = wait_line(q, r"running on the service: (\w+) iteration (\d+)", seen)
        assert first.group(1) in ("newton", "ipopt")
        proc.send_signal(signal.SIGINT)
        assert proc.wait(HANG) == 130
        while (line := q.get(timeout=HANG)) is not None:
            seen.append(line)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert any(re.search(r"task [0-9a-f]{12} cancelled on the service \(it was running\)$",
                         ln) for ln in seen), seen
    # the slot is free again: a cheap task is answered
    cheap = tmp_path / "cheap.json"
    cheap.write_text(json.dumps(cart_rigid(end=0.02 if via == "http" else 0.03)),
                     encoding="utf-8")
    done = subprocess.run(flexinv_cmd() + ["submit", str(cheap), *transport],
                          capture_output=True, timeout=HANG)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["method"] == "rigid"
