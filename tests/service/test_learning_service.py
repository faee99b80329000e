"""``flexinv learn`` against the service: every run's inversion solved on a replica of the
real service on loopback (Zenoh), stored under its result id with the learning's record,
and a rerun answered from the store.

The independent answers: the same learning solved in this process (equal errors), the
service's result store read directly (SQLite), its cache counters.

The service is the session's (``conftest.service``): its store holds what every service
test solved before. A test here that counts solves (cache misses) therefore learns a task
of its own, the reference line under a ``name`` of this module (the name is part of the
result id, not of the solve): the reference line itself is solved by other test files,
and a learning's run 0 is its task as given.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import time

import numpy as np
import pytest
from service_helpers import example

from flexinv.client.cli import main
from flexinv.client.learning import learn, report_from_records
from flexinv.client.remote import ZenohClient
from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.service.store import ResultStore, decompress
from flexinv.solvers.result import InversionResult

MODEL = "flexible_parallel_robot"


def _own_line(name: str) -> dict:
    """The reference line under the user label ``name``: its results are stored by no
    other test file (the label is part of the result id)."""
    return dict(example("line_exact"), name=f"test_learning_service: {name}")


def test_learning_over_the_service_stores_every_run_with_its_error(service):
    task = _own_line("learning")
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


def test_every_run_has_its_own_record_and_the_report_is_rebuilt_from_the_store(service):
    """Each run's measured error is stored with its result (a learning record keyed by
    the learning's id and the run's result id), the last run's too, which no later task
    carries: the report rebuilt from the records alone equals the learning's own, the
    stored measurement is the run's (its error is the history's, to the bit), and the
    records are found by a result id as well, over Zenoh and in the SQLite file."""
    task = _own_line("learning")  # the first test's learning task
    with ZenohClient([service.zenoh_endpoint], timeout=120.0) as client:
        out = learn(task, payload=0.4, seed=5, iterations=1, service=client)
        assert out.learning_id is not None and out.resumed == ()
        records = client.learnings(out.learning_id)
        last = out.history[-1]
        by_result = client.learnings(last.result.id)
    assert [r["iteration"] for r in records] == [0, 1]
    assert [r["result"] for r in records] == [it.result.id for it in out.history]
    # the last run's own error, stored with its result
    assert (records[-1]["e_rms"], records[-1]["e_max"]) == (last.e_rms, last.e_max)
    assert records[-1]["stop"]["status"] == out.status == "iterations"
    assert records[-1]["previous"] == out.history[0].result.id
    r_meas = json_io.decode_array(records[-1]["measured"])
    assert np.array_equal(r_meas - out.history[0].result.r_desired, last.error)
    rebuilt = report_from_records(records)
    assert rebuilt.pop("complete") is True
    assert rebuilt == json.loads(json.dumps(out.report()))
    # a result may be a run of several learnings (the first test's, on another seed, has
    # the same run 1: the default effects' noise does not reach it): one record each
    mine = [r for r in by_result if r["learning"] == out.learning_id]
    assert len(mine) == 1 and mine[0]["iteration"] == 1
    assert all(r["result"] == last.result.id for r in by_result)
    service.flush()
    with ResultStore(service.store.path, 1 << 30) as store:
        stored = [json.loads(decompress(b)) for b in store.learnings(out.learning_id)]
    assert [(r["iteration"], r["e_max"]) for r in stored] == [
        (it.k, it.e_max) for it in out.history]


def test_a_learning_given_more_iterations_resumes_from_its_stored_runs(service):
    """The same learning run again with one more update: runs 0 and 1 are taken from the
    store (their inversions answered from it: hits, no solve; their measurements not run
    on the rig again), run 2 is solved and run; its errors equal those of the learning
    run in this process without a store from the start."""
    task = example("line_exact")
    local = learn(task, payload=0.4, seed=6, iterations=2, measurement_noise=5e-6)
    with ZenohClient([service.zenoh_endpoint], timeout=120.0) as client:
        first = learn(task, payload=0.4, seed=6, iterations=1, service=client,
                      measurement_noise=5e-6)
        hits, misses = service.metrics.cache_hits, service.metrics.cache_misses
        out = learn(task, payload=0.4, seed=6, iterations=2, service=client,
                    measurement_noise=5e-6)
        assert service.metrics.cache_misses - misses == 1
        assert service.metrics.cache_hits - hits == 2
        records = client.learnings(out.learning_id)
    assert out.learning_id == first.learning_id and out.resumed == (0, 1)
    assert [it.e_rms for it in out.history] == pytest.approx(
        [it.e_rms for it in local.history], rel=1e-9)
    assert [it.result.id for it in out.history[:2]] == [it.result.id for it in first.history]
    assert [r["iteration"] for r in records] == [0, 1, 2]
    assert records[-1]["stop"]["status"] == "iterations"
    assert report_from_records(records)["iterations"][2]["e_max"] == out.history[2].e_max


@pytest.mark.parametrize("change,path", [({"iteration": -1}, "/iteration"),
                                         ({"e_max": -1e-3}, "/e_max"),
                                         ({"e_rms": "1"}, "/e_rms"),
                                         ({"result": "x"}, "/result"),
                                         ({"learning": "0" * 64}, "/learning")])
def test_a_bad_learning_record_is_refused_by_name(service, change, path):
    """The service checks a record before storing it: a negative iteration, a
    non-finite error, a result that is not an id, a learning id not the key's."""
    good = {"learning": hashlib.sha256(path.encode()).hexdigest(), "result": "b" * 64,
            "iteration": 0, "e_rms": 1e-3, "e_max": 2e-3}

    with ZenohClient([service.zenoh_endpoint], timeout=30.0) as client:
        bad = {**good, **change}
        with pytest.raises(FlexinvError) as exc:
            client.request(f"flexinv/learnings/{good['learning']}", json_io.dumps(bad))
        assert (exc.value.code, exc.value.path) == ("invalid_task", path)
        assert client.learnings(good["learning"]) == []
        assert client.put_learning(good)["stored"] is True
        assert client.learnings(good["learning"]) == [good]


def _fresh_line() -> dict:
    """The reference line to another end point: results no other test has stored."""
    task = example("line_exact")
    task["trajectory"]["end"] = [0.19, -0.36]
    return task


def test_a_batch_of_learnings_killed_midway_resumes_from_the_store(service, tmp_path):
    """``flexinv batch --learn`` over the service: two learnings (the second with its own
    options). The batch process is killed once the first learning has stored two runs;
    run again, it takes those runs from the store (their inversions are hits, their
    measurements are not run again), so that over both runs every inversion was solved
    once; its errors equal the same learning's in this process, uninterrupted; the rig
    takes the learned result by id from the service and tracks it as the learning
    measured; a third run skips both learnings."""
    from service_helpers import flexinv_cmd

    from flexinv import simulate
    from flexinv.client.learning import learning_id_of, run_seed

    task = _fresh_line()
    src = tmp_path / "learn.jsonl"
    src.write_text(json.dumps(task) + "\n" + json.dumps(
        {"task": task, "learn": {"payload": 0.0, "iterations": 0}}) + "\n")
    out = tmp_path / "out"
    cli = ["batch", str(src), "--learn", "--out", str(out), "--zenoh-connect",
           service.zenoh_endpoint, "--no-progress", "--payload", "0.4", "--iterations",
           "2", "--tol", "0"]
    lid = learning_id_of(task, payload=0.4, iterations=2, tol=0.0)
    misses = service.metrics.cache_misses
    with ZenohClient([service.zenoh_endpoint], timeout=120.0) as client:
        batch = subprocess.Popen(flexinv_cmd() + ["-q", *cli], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 300
            while len(client.learnings(lid)) < 2:
                assert batch.poll() is None, batch.stderr.read().decode()[-3000:]
                assert time.monotonic() < deadline, "the batch stored no run"
                time.sleep(0.2)
        finally:
            batch.kill()
            batch.communicate(timeout=60)
        assert not (out / f"{lid}.learning.json").exists()
        hits = service.metrics.cache_hits
        assert main(["-q", *cli]) == 0
        assert service.metrics.cache_hits - hits >= 2
        summary = json.loads((out / "summary.json").read_text())["learnings"]
        assert [s["status"] for s in summary] == ["iterations", "iterations"]
        assert summary[0]["learning_id"] == lid and summary[0]["runs"] == 3
        assert summary[1]["runs"] == 1 and summary[1]["learning_id"] != lid
        assert summary[0]["resumed"][:2] == [0, 1] and summary[1]["resumed"] == []
        reports = [json.loads((out / s["report"]).read_text()) for s in summary]
        ids = {r["result_id"] for rep in reports for r in rep["iterations"]}
        assert service.metrics.cache_misses - misses == len(ids)  # each solved once
        local = learn(task, payload=0.4, iterations=2, tol=0.0)
        assert [r["e_rms"] for r in reports[0]["iterations"]] == pytest.approx(
            [it.e_rms for it in local.history], rel=1e-9)
        # the rig takes the learned result by id: the one learned in this process
        best, k = summary[0]["best_result_id"], reports[0]["best_iteration"]
        fetched = InversionResult.from_document(json_io.loads(client.fetch(best, MODEL)))
        assert np.array_equal(fetched.u, local.history[k].result.u)
        assert simulate(fetched, payload=0.4, seed=run_seed(0, k))["complete"]
        assert json_io.loads((out / f"{best}.json").read_bytes())["id"] == best
        # the stored records alone give the same report (the times are those of the
        # process that ran each run)
        rebuilt = report_from_records(client.learnings(lid))
        assert rebuilt["status"] == "iterations" and rebuilt["complete"]
        assert rebuilt["best_iteration"] == k

        def figures(runs):
            return [{key: r[key] for key in ("iteration", "e_rms", "e_max", "correction",
                                             "result_id")} for r in runs]

        assert figures(rebuilt["iterations"]) == figures(reports[0]["iterations"])
        hits, misses = service.metrics.cache_hits, service.metrics.cache_misses
        assert main(["-q", *cli]) == 0
        assert (service.metrics.cache_hits, service.metrics.cache_misses) == (hits, misses)
        again = json.loads((out / "summary.json").read_text())["learnings"]
        assert [s["status"] for s in again] == ["skipped", "skipped"]


def test_learning_records_over_http(service):
    """The same over HTTP (``POST``/``GET /v1/learnings/<id>``): a learning solved through
    the HTTP client stores its run's record; both transports read it from the one store;
    a record refused over HTTP says why by name; no record is ``[]``."""
    from service_helpers import TOKEN

    from flexinv.client.remote import HttpClient

    # not the batch test's task, whose solves that test counts
    task = dict(_fresh_line(), name="test_learning_service: over http")
    with HttpClient(service.http_url, timeout=120.0, token=TOKEN) as http:
        out = learn(task, payload=0.4, seed=7, iterations=0, service=http)
        records = http.learnings(out.learning_id)
        assert http.learnings("c" * 64) == []
        with pytest.raises(FlexinvError) as exc:
            http.put_learning({**records[0], "iteration": 1.5})
        assert (exc.value.code, exc.value.path) == ("invalid_task", "/iteration")
    assert [(r["iteration"], r["e_max"]) for r in records] == [(0, out.history[0].e_max)]
    assert records[0]["stop"]["status"] == "iterations"
    with ZenohClient([service.zenoh_endpoint], timeout=30.0) as client:
        assert client.learnings(out.learning_id) == records


def test_a_learning_entry_changes_the_command_lines_options_by_name():
    """A batch line ``{"task", "learn"}`` changes the command line's learning options
    (its ``effects`` merged into theirs); a task document alone takes them as they are; an
    unknown option or key is refused by its path."""
    from flexinv.client.commands.batch import learning_entry

    task = example("line_exact")
    defaults = {"iterations": 5, "payload": 0.4, "effects": {"friction": False}}
    assert learning_entry(json.dumps(task).encode(), defaults) == (task, defaults)
    doc, kwargs = learning_entry(json.dumps({"task": task, "learn": {
        "payload": 0.0, "effects": {"current_noise": 0.01}}}).encode(), defaults)
    assert doc == task and kwargs == {"iterations": 5, "payload": 0.0, "effects": {
        "friction": False, "current_noise": 0.01}}
    for bad, path in (({"task": task, "learn": {"gian": 1}}, "/learn/gian"),
                      ({"task": task, "learn": {}, "extra": 1}, "/extra")):
        with pytest.raises(FlexinvError) as exc:
            learning_entry(json.dumps(bad).encode(), defaults)
        assert (exc.value.code, exc.value.path) == ("invalid_task", path)
