"""``flexinv learn`` against the service: every run's inversion solved on a replica of the
real service on loopback (Zenoh), stored under its result id with the learning's record,
and a rerun answered from the store.

The independent answers: the same learning solved in this process (equal errors), the
service's result store read directly (SQLite), its cache counters.
"""

from __future__ import annotations

import json

import pytest
from service_helpers import example

from flexinv.client.cli import main
from flexinv.client.learning import learn
from flexinv.client.remote import ZenohClient
from flexinv.schemas import json_io
from flexinv.service.store import ResultStore, decompress
from flexinv.solvers.result import InversionResult

MODEL = "flexible_parallel_robot"


def test_learning_over_the_service_stores_every_run_with_its_error(service):
    task = example("line_exact")
    local = learn(task, payload=0.4, seed=0, iterations=1)
    with ZenohClient([service.zenoh_endpoint], timeout=120.0) as client:
        misses = service.metrics.cache_misses
        out = learn(task, payload=0.4, seed=0, iterations=1, service=client)
        assert service.metrics.cache_misses - misses == 2  # every run solved there
        # the same inversions as in this process: the same errors on the same rig
        assert [it.e_max for it in out.history] == pytest.approx(
            [it.e_max for it in local.history], rel=1e-9)
        ids = [it.result.id for it in out.history]
        assert len(set(ids)) == 2
        # a rig takes the learned (best) result by id from any replica
        best = InversionResult.from_document(
            json_io.loads(client.fetch(out.best.result.id, MODEL)))
        assert (best.u == out.best.result.u).all()
        # a rerun of the same learning: every run answered from the store, none solved
        hits, misses = service.metrics.cache_hits, service.metrics.cache_misses
        again = learn(task, payload=0.4, seed=0, iterations=1, service=client)
        assert service.metrics.cache_misses == misses
        assert service.metrics.cache_hits - hits == 2
        assert [it.result.id for it in again.history] == ids
    service.flush()
    with ResultStore(service.store.path, 1 << 30) as store:
        docs = [json.loads(decompress(store.get(rid, touch=False))) for rid in ids]
    assert "learning" not in docs[0]["task"].get("meta", {})
    for k in (1,):
        record = docs[k]["task"]["meta"]["learning"]
        assert record["iteration"] == k and record["task"] == ids[0]
        assert record["previous"] == ids[k - 1]
        assert record["previous_e_max"] == out.history[k - 1].e_max
        assert record["previous_e_rms"] == out.history[k - 1].e_rms


def test_flexinv_learn_zenoh_connect_reports_the_replicas_result_ids(service, tmp_path):
    """``flexinv learn --zenoh-connect``: the report's result ids are results the service
    has stored (fetched by id), the run-1 result's record names run 0's error."""
    task = tmp_path / "task.json"
    task.write_text(json.dumps(example("line_exact")))
    report = tmp_path / "learn.json"
    assert main(["-q", "learn", str(task), "--iterations", "1", "--zenoh-connect",
                 service.zenoh_endpoint, "--report", str(report)]) == 0
    runs = json.loads(report.read_text())["iterations"]
    assert [r["iteration"] for r in runs] == [0, 1]
    with ZenohClient([service.zenoh_endpoint], timeout=60.0) as client:
        doc = json_io.loads(client.fetch(runs[1]["result_id"], MODEL))
    record = doc["task"]["meta"]["learning"]
    assert record["previous"] == runs[0]["result_id"]
    assert record["previous_e_max"] == runs[0]["e_max"]
