"""Worker pool behaviour on a real one-worker service: busy past the queue depth, a crashed
worker replaced and its task retried once, internal after a second crash."""

from __future__ import annotations

import json
import os
import signal
import threading

import pytest
import zenoh
from service_helpers import (
    ROBOT,
    TOKEN,
    cart_rigid,
    error_code,
    free_port,
    http_request,
    slow_robot_task,
    spawned_worker,
    wait_for,
    zenoh_request,
)

from flexinv.schemas import json_io
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig
from flexinv.zenoh_config import zenoh_config


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    zport = free_port()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(f"tcp/127.0.0.1:{zport}",),
                        workers=1, queue_depth=1, warmup=False, store=None,
                        http_token=TOKEN, replica_id="small")
    with Service(cfg) as svc:
        with zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{zport}",),
                                     exit_on_failure=True)) as session:
            svc.session = session
            yield svc


def post_async(svc, task, results: list) -> threading.Thread:
    def run() -> None:
        results.append(http_request(svc.http_url + "/v1/inversions", "POST",
                                    json_io.dumps(task)))
    t = threading.Thread(target=run)
    t.start()
    return t


def test_busy_past_the_queue_depth(small):
    results: list = []
    first = post_async(small, slow_robot_task(20.0, timeout=4.0, end=0.17), results)
    wait_for(lambda: small.pool.running == 1)
    second = post_async(small, slow_robot_task(20.0, timeout=4.0, end=0.16), results)
    wait_for(lambda: small.pool.depth == 1)
    status, data, _ = http_request(small.http_url + "/v1/inversions", "POST",
                                   json_io.dumps(cart_rigid(0.051)))
    assert status == 503 and error_code(data) == "busy"
    ok, zdata = zenoh_request(small.session, "flexinv/inversion/cart_flexible_beam",
                              json_io.dumps(cart_rigid(0.052)))
    assert not ok and error_code(zdata) == "busy"
    first.join(300)
    second.join(300)
    assert sorted(r[0] for r in results) and all(r[0] in (200, 504) for r in results)
    status, _, _ = http_request(small.http_url + "/v1/inversions", "POST",
                                json_io.dumps(cart_rigid(0.051)))
    assert status == 200


def test_crashed_worker_is_replaced_and_the_task_retried(small):
    results: list = []
    (old,) = small.pool.pids()
    t = post_async(small, slow_robot_task(8.0, end=0.15), results)
    wait_for(lambda: small.pool.running == 1)
    os.kill(old, signal.SIGKILL)
    t.join(300)
    status, data, _ = results[0]
    assert status == 200, data[:300]
    assert json.loads(data)["task"]["model"]["name"] == ROBOT
    assert small.pool.pids() and small.pool.pids() != [old]


def test_second_crash_answers_internal(small):
    results: list = []
    (old,) = small.pool.pids()
    t = post_async(small, slow_robot_task(20.0, end=0.14), results)
    wait_for(lambda: small.pool.running == 1)
    os.kill(old, signal.SIGKILL)
    wait_for(lambda: small.pool.pids() not in ([], [old]))
    os.kill(small.pool.pids()[0], signal.SIGKILL)
    t.join(300)
    status, data, _ = results[0]
    assert status == 500 and error_code(data) == "internal"
    wait_for(lambda: small.pool.alive() == 1)
    status, _, _ = http_request(small.http_url + "/v1/inversions", "POST",
                                json_io.dumps(cart_rigid(0.053)))
    assert status == 200


def test_a_worker_answers_a_waiting_task_before_it_warms_up(monkeypatch):
    """A task already waiting when a worker is ready is answered before any warm-up task;
    the warm-up tasks run after it, while no request waits (each one reported, then that
    the worker is warm)."""
    from flexinv.service.worker_process import WARMUP_TASKS
    from flexinv.solvers.tasks import prepare

    monkeypatch.setenv("FLEXINV_COMPILE", "0")  # the spawned worker's: no compiler runs
    norm, _, _ = prepare(cart_rigid(end=0.031))
    with spawned_worker(warmup=True) as (_, parent):
        parent.send_bytes(json.dumps({"task": norm}).encode())  # waits in the pipe for READY
        assert parent.poll(120.0), "worker did not start"
        assert parent.recv_bytes() == b"READY"
        before = []
        while True:
            assert parent.poll(120.0), "no reply"
            msg = parent.recv_bytes()
            if msg[:1] in (b"R", b"E", b"S"):
                break
            before.append(msg)
        assert msg[:1] == b"R", msg[:200]
        assert not [m for m in before if b"warmup_task" in m]
        warmed = []
        while len(warmed) < len(WARMUP_TASKS):
            assert parent.poll(120.0), f"warm-up tasks reported: {warmed}"
            msg = parent.recv_bytes()
            if msg[:1] == b"C":
                warmed.append(json.loads(msg[1:])["warmup_task"])
        assert warmed == [f"{t['model']['name']}/{t['method']}" for t in WARMUP_TASKS]
        # then, once, that it is warm (the serve process starts its admission process then)
        assert parent.poll(120.0), "no warm report"
        msg = parent.recv_bytes()
        assert msg[:1] == b"C" and json.loads(msg[1:]).get("warm") is True, msg[:80]
        assert not parent.poll(0.5), "a second message after the warm report"
