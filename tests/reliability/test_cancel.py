"""Cancel and progress of long solves, over HTTP and Zenoh, on a real service.

The long solve is the optimal inversion of the reference line in 0.15 s with the NLP
forced (``options.route: "nlp"``, IPOPT, several seconds here); a service with one worker,
so that a cheap task answered after the cancel shows that the slot is free. Progress
documents are followed by the submitting clients (HTTP polling, a Zenoh subscription) and
must show increasing iteration counts; only the submitter may cancel (``forbidden`` for
another client, ``not_found`` for an id that is not in flight).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from service_helpers import cart_rigid, free_port, nlp_robot_task

from flexinv.client.remote import HttpClient, ZenohClient, result_id
from flexinv.schemas.errors import FlexinvError
from flexinv.service import workers
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig

#: generous bound on any wait of these tests [s]: a hang guard, not a timing target
HANG = 120.0
#: the mesh of the followed solves: IPOPT iterations long enough that several progress
#: reports come before it ends, and the worker does not reach its next iteration before a
#: cancel looks (on the default mesh, with the compiled derivatives, IPOPT can finish in
#: two progress periods); no finer, as a fresh worker builds the NLP of this mesh first
#: (its derivatives: seconds, in proportion to the intervals)
LONG_INTERVALS = 1000



@pytest.fixture(scope="module")
def svc():
    zport = free_port()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(f"tcp/127.0.0.1:{zport}",),
                        workers=1, queue_depth=8, warmup=False, store=None,
                        task_timeout=HANG, replica_id="cancel")
    with Service(cfg) as service:
        service.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
        yield service


def submit_async(client, task: dict, out: dict) -> threading.Thread:
    """``client.submit(task)`` in a thread; ``out`` gets ``result`` or ``error`` and the
    monotonic time it ended (``t_end``)."""
    def run() -> None:
        try:
            out["result"] = client.submit(task, timeout=HANG)
        except FlexinvError as exc:
            out["error"] = exc
        out["t_end"] = time.monotonic()
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def wait_for(predicate, what: str) -> None:
    deadline = time.monotonic() + HANG
    while not predicate():
        assert time.monotonic() < deadline, f"no {what} within {HANG} s"
        time.sleep(0.05)


def state(client, rid: str) -> str | None:
    """The task's state on the service, None before its request has arrived."""
    try:
        return client.progress(rid)["state"]
    except FlexinvError as exc:
        assert exc.code == "not_found"
        return None


def increasing_iterations(docs: list[dict], stages: tuple[str, ...] = ("interior", "ipopt")
                          ) -> list[int]:
    """The iteration counts of the running documents of the NLP solver's ``stages`` (the
    default interior point's or IPOPT's; before it, the exact warm start's Newton), a
    repeated one (a poll between two reports) once."""
    its = [d["iteration"] for d in docs if d.get("state") == "running"
           and d.get("stage") in stages]
    return [n for k, n in enumerate(its) if k == 0 or n != its[k - 1]]


def cancel_and_free(svc, submitter, other, task: dict, docs: list[dict], out: dict,
                    thread: threading.Thread, figures, label: str) -> bool:
    """Check the progress seen, cancel (another client first), check that the slot is
    free again; record the times; True if the worker had to be killed."""
    rid = result_id(task)
    wait_for(lambda: len(increasing_iterations(docs)) >= 3, "progress with 3 iterations")
    its = increasing_iterations(docs)
    assert its == sorted(its) and its[-1] > its[0], its
    assert all(d["infeasibility"] is None or d["infeasibility"] >= 0
               for d in docs if "infeasibility" in d)
    with pytest.raises(FlexinvError) as forbidden:
        other.cancel(rid)
    assert forbidden.value.code == "forbidden"
    assert "result" not in out and "error" not in out
    pids, stopped = svc.pool.pids(), svc.pool.cancelled
    t0 = time.monotonic()
    doc = submitter.cancel(rid)
    assert doc == {"id": rid, "cancelled": True, "state": "running"}
    thread.join(HANG)
    assert out["error"].code == "cancelled"
    worker = Path(f"/proc/{pids[0]}")
    wait_for(lambda: svc.pool.cancelled > stopped
             and (svc.pool.running == 0 or not worker.exists()),
             "the cancelled solve to stop (by itself, or its worker killed)")
    t_stop = time.monotonic() - t0
    wait_for(lambda: svc.pool.idle == 1, "the slot to wait for work again")
    t_idle = time.monotonic() - t0
    cheap = cart_rigid(end=0.01 + 0.001 * len(label))
    assert submitter.submit(cheap, timeout=HANG)
    killed = svc.pool.pids() != pids
    section = "Cancel and progress"
    figures.record(section, f"{label}: cancel to the cancelled answer",
                   (out["t_end"] - t0) * 1e3, "ms")
    figures.record(section, f"{label}: cancel to the solve stopped (by itself, or its "
                   "worker killed)", t_stop * 1e3, "ms", "< 1000")
    figures.record(section, f"{label}: cancel to the slot free (a worker waiting; a killed "
                   "one's replacement started)", t_idle * 1e3, "ms")
    figures.record(section, f"{label}: worker killed and replaced", killed)
    with pytest.raises(FlexinvError) as gone:
        submitter.cancel(rid)
    assert gone.value.code == "not_found"
    return killed


def cancel_over_http(svc, figures, end_x: float, label: str,
                     intervals: int | None = LONG_INTERVALS, solver: str | None = None
                     ) -> bool:
    """A long solve submitted and followed over HTTP, then cancelled (cancel_and_free)."""
    task = nlp_robot_task(end_x, intervals, solver)
    rid = result_id(task)
    with HttpClient(svc.http_url, timeout=HANG) as a, HttpClient(svc.http_url) as b:
        out: dict = {}
        thread = submit_async(a, task, out)
        docs: list[dict] = []

        def poll() -> bool:
            try:
                docs.append(a.progress(rid))
            except FlexinvError as exc:
                assert exc.code == "not_found"  # before the POST arrived
            return len(increasing_iterations(docs)) >= 3
        wait_for(poll, "progress over HTTP")
        assert {"id", "state", "elapsed", "stage", "iteration"} <= set(docs[-1])
        return cancel_and_free(svc, a, b, task, docs, out, thread, figures, label)


def test_cancel_a_running_solve_over_http(svc, figures):
    # whether the worker stopped by itself (at its next IPOPT iteration) or was killed
    # after the grace depends on the machine's load: recorded, not asserted
    cancel_over_http(svc, figures, 0.2, "IPOPT over HTTP")


def test_cancel_a_running_solve_over_zenoh(svc, figures):
    task = nlp_robot_task(0.21, LONG_INTERVALS)
    rid = result_id(task)
    with ZenohClient([svc.zenoh_endpoint], timeout=HANG) as a, \
            ZenohClient([svc.zenoh_endpoint]) as b:
        docs: list[dict] = []
        sub = a.follow(rid, docs.append)
        out: dict = {}
        thread = submit_async(a, task, out)
        try:
            cancel_and_free(svc, a, b, task, docs, out, thread, figures, "IPOPT over Zenoh")
        finally:
            sub.undeclare()
        assert docs[0]["state"] == "queued" and docs[-1]["state"] == "failed"
        assert docs[-1]["code"] == "cancelled"


def test_a_worker_that_does_not_stop_in_time_is_killed_and_replaced(svc, figures,
                                                                    monkeypatch):
    # no grace at all: the worker is killed at the cancel, as one inside a long step of a
    # C solver would be after the grace (a fine mesh and IPOPT: iterations long enough
    # that the worker does not reach its next one before the slot looks; the default
    # interior point's are not)
    monkeypatch.setattr(workers, "CANCEL_GRACE", 0.0)
    assert cancel_over_http(svc, figures, 0.215, "IPOPT, worker killed at the cancel",
                            solver="ipopt")


def test_a_queued_task_is_taken_out_of_the_queue(svc):
    running, queued = nlp_robot_task(0.22), nlp_robot_task(0.23)
    with HttpClient(svc.http_url, timeout=HANG) as a:
        out_r, out_q = {}, {}
        t_r = submit_async(a, running, out_r)
        rid_r = result_id(running)
        wait_for(lambda: state(a, rid_r) == "running", "the first task running")
        t_q = submit_async(a, queued, out_q)
        rid_q = result_id(queued)
        wait_for(lambda: state(a, rid_q) == "queued", "the second task queued")
        assert a.cancel(rid_q) == {"id": rid_q, "cancelled": True, "state": "queued"}
        t_q.join(HANG)
        assert out_q["error"].code == "cancelled"
        assert "error" not in out_r  # the running one goes on
        assert a.cancel(rid_r)["state"] == "running"
        t_r.join(HANG)
        assert out_r["error"].code == "cancelled"


def test_coalesced_requests_cancel_the_task_only_with_the_last(svc):
    task = nlp_robot_task(0.24)
    rid = result_id(task)
    with HttpClient(svc.http_url, timeout=HANG) as a, HttpClient(svc.http_url) as b:
        out_a, out_b = {}, {}
        t_a = submit_async(a, task, out_a)
        wait_for(lambda: state(a, rid) == "running", "the task running")
        b.timeout = HANG
        t_b = submit_async(b, task, out_b)
        wait_for(lambda: len(svc._inflight.get(rid, (None, []))[1]) == 2, "b coalesced")
        doc = a.cancel(rid)
        assert doc["cancelled"] is False and doc["waiters"] == 1 and doc["state"] == "running"
        t_a.join(HANG)
        assert out_a["error"].code == "cancelled"
        assert "error" not in out_b and "result" not in out_b  # b still waits
        assert b.cancel(rid) == {"id": rid, "cancelled": True, "state": "running"}
        t_b.join(HANG)
        assert out_b["error"].code == "cancelled"


def test_not_found_and_bad_ids_over_both_transports(svc):
    rid = "0" * 64
    with HttpClient(svc.http_url) as h, ZenohClient([svc.zenoh_endpoint]) as z:
        for client in (h, z):
            with pytest.raises(FlexinvError) as nf:
                client.cancel(rid)
            assert nf.value.code == "not_found"
        with pytest.raises(FlexinvError) as bad:
            h.cancel("not-an-id")
        assert bad.value.code == "invalid_task"
        with pytest.raises(FlexinvError) as nf:
            h.progress(rid)
        assert nf.value.code == "not_found"
