"""One result space: a replica that misses its store asks the others' stores and claims.

Two real services (Zenoh peers on loopback, a store each) and the test's own Zenoh
session: a result stored by one is answered by the other without solving; an identical
task sent to the second while the first solves it is solved once, by the first; a reply
on the result key that is not that result is ignored; with the lookup off each replica
solves for itself. The independent answers: the solving replica's own result bytes, and
the workers' solve counts (``flexinv_cache_misses_total``).
"""

from __future__ import annotations

import json
import time

import pytest
import zenoh
from service_helpers import REQUEST_TIMEOUT, cart_rigid, free_port, slow_robot_task

from flexinv.schemas import json_io
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig
from flexinv.zenoh_config import zenoh_config


def _config(name: str, tmp, listen: int, connect: int | None = None,
            **changes) -> ServiceConfig:
    return ServiceConfig(http=None, zenoh_listen=(f"tcp/127.0.0.1:{listen}",),
                         zenoh_connect=(f"tcp/127.0.0.1:{connect}",) if connect else (),
                         workers=1, warmup=False, replica_id=name,
                         store=str(tmp / f"{name}.sqlite3"), **changes)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("space")
    pa, pb = free_port(), free_port()
    with Service(_config("space-a", tmp, pa)) as a, \
            Service(_config("space-b", tmp, pb, pa)) as b, \
            zenoh.open(zenoh_config(connect=(f"tcp/127.0.0.1:{pa}",
                                             f"tcp/127.0.0.1:{pb}"))) as session:
        _wait_peers(session, {"space-a", "space-b"})
        yield a, b, session


def _wait_peers(session, names: set[str]) -> None:
    deadline = time.monotonic() + 30
    while True:
        seen = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in session.liveliness().get("flexinv/replicas/*", timeout=2)
                if r.ok is not None}
        if names <= seen:
            return
        assert time.monotonic() < deadline, f"replicas seen: {seen}"
        time.sleep(0.1)


def _solve(svc: Service, task: dict):
    return svc.submit(json_io.dumps(task)).result(REQUEST_TIMEOUT)


def _counts(svc: Service) -> tuple[int, dict]:
    return svc.metrics.cache_misses, dict(svc.metrics.peers)


def test_a_result_stored_by_one_replica_is_answered_by_the_other(pair):
    a, b, _ = pair
    task = cart_rigid(0.031)
    first = _solve(a, task)
    assert first.ok and not first.cached
    misses_b, peers_b = _counts(b)
    again = _solve(b, task)
    assert again.ok and again.cached
    assert again.body == first.body  # the very bytes replica a solved and stored
    assert _counts(b) == (misses_b, {**peers_b, "store": peers_b.get("store", 0) + 1})
    assert a.metrics.peers["served"] >= 1
    b.flush()
    assert b.store.get(first.rid) is not None  # kept: the next request is a local hit


def test_an_identical_task_in_flight_elsewhere_is_solved_once(pair):
    a, b, session = pair
    task = slow_robot_task(seconds=12.0, end=0.21)
    solved_before = a.metrics.cache_misses + b.metrics.cache_misses
    fut_a = a.submit(json_io.dumps(task))
    rid = None
    deadline = time.monotonic() + 30
    while rid is None:  # a's claim on the task is visible to the others
        for r in session.liveliness().get("flexinv/claims/*/space-a", timeout=2):
            if r.ok is not None:
                rid = str(r.ok.key_expr).split("/")[2]
        assert time.monotonic() < deadline and not fut_a.done(), "no claim of replica a"
    fut_b = b.submit(json_io.dumps(task))
    ans_a, ans_b = fut_a.result(REQUEST_TIMEOUT), fut_b.result(REQUEST_TIMEOUT)
    assert ans_a.ok and ans_b.ok and ans_a.rid == ans_b.rid == rid
    assert ans_b.body == ans_a.body
    assert a.metrics.cache_misses + b.metrics.cache_misses == solved_before + 1
    assert b.metrics.peers["forwarded"] >= 1
    # the claim is withdrawn once the result is stored
    assert not [r for r in session.liveliness().get(f"flexinv/claims/{rid}/*", timeout=2)
                if r.ok is not None]


def test_a_reply_that_is_not_the_result_is_ignored(pair):
    _, b, session = pair
    task = cart_rigid(0.032)
    forged = json.dumps({"schema": "flexinv.result/1", "id": "0" * 64}).encode()

    def reply(query):
        query.reply(str(query.key_expr), forged)
        query.drop()

    with session.declare_queryable("flexinv/results/*", reply):
        misses = b.metrics.cache_misses
        ans = _solve(b, task)
    assert ans.ok and not ans.cached
    assert json.loads(ans.body)["id"] == ans.rid != "0" * 64
    assert b.metrics.cache_misses == misses + 1  # solved here


def test_without_the_lookup_each_replica_solves_for_itself(pair, tmp_path):
    a, _, _ = pair
    task = cart_rigid(0.033)
    assert _solve(a, task).ok
    port = free_port()
    pa = int(a.config.zenoh_listen[0].rsplit(":", 1)[1])
    with Service(_config("space-c", tmp_path, port, pa, peer_lookup_timeout=0)) as c:
        ans = _solve(c, task)
        assert ans.ok and not ans.cached
        assert c.metrics.cache_misses == 1 and not c.metrics.peers
