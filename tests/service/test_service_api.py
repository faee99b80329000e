"""The service over both transports: results, stored results, every error code, limits,
models, health, metrics, concurrent clients."""

from __future__ import annotations

import copy
import json
import subprocess
import threading
import uuid

import pytest
from service_helpers import (
    CART,
    ROBOT,
    TOKEN,
    cart_rigid,
    check_document,
    comparable,
    error_code,
    example,
    flexinv_cmd,
    http_request,
    slow_robot_task,
    zenoh_request,
)

from flexinv.schemas import json_io
from flexinv.schemas.errors import ERROR_CODES
from flexinv.solvers.result import decode_result

KEY = "flexinv/inversion/{}"


def post(service, task, token=TOKEN, raw: bytes | None = None):
    body = raw if raw is not None else json_io.dumps(task)
    return http_request(service.http_url + "/v1/inversions", "POST", body, token=token)


def zget(zsession, task, model=None, raw: bytes | None = None):
    body = raw if raw is not None else json_io.dumps(task)
    model = model or task["model"]["name"]
    return zenoh_request(zsession, KEY.format(model), body)


# --------------------------------------------------------------------------- results

@pytest.fixture(scope="module")
def reference_line(tmp_path_factory):
    """``flexinv solve`` of the reference line task (robot, exact), in a subprocess."""
    path = tmp_path_factory.mktemp("ref") / "line.json"
    out = path.with_name("result.json")
    path.write_bytes(json_io.dumps(example("line_exact")))
    proc = subprocess.run(flexinv_cmd() + ["solve", str(path), "-o", str(out)],
                          capture_output=True, timeout=300)
    assert proc.returncode == 0, proc.stderr.decode()
    return json.loads(out.read_bytes())


def test_results_over_zenoh_and_http_equal_flexinv_solve(service, zsession, reference_line):
    task = example("line_exact")
    ok, zdata = zget(zsession, task)
    assert ok, zdata[:300]
    status, hdata, headers = post(service, task)
    assert status == 200, hdata[:300]
    zdoc, hdoc = check_document(True, zdata), check_document(True, hdata)
    assert zdoc["id"] == hdoc["id"] == reference_line["id"]
    assert comparable(zdoc) == comparable(reference_line)
    assert comparable(hdoc) == comparable(reference_line)
    assert zdoc["signals"] == reference_line["signals"]  # bit for bit
    assert headers["Location"] == f"/v1/inversions/{zdoc['id']}"


def test_repeated_task_is_answered_from_the_store(service, zsession):
    task = cart_rigid(0.031)
    status, first, h1 = post(service, task)
    assert status == 200 and h1["X-Flexinv-Cache"] == "miss"
    status, second, h2 = post(service, task)
    assert status == 200 and h2["X-Flexinv-Cache"] == "hit"
    assert first == second
    ok, zdata = zget(zsession, task)
    assert ok and zdata == first
    rid = json.loads(first)["id"]
    service.flush()
    assert service.store.contains(rid)


def test_stored_result_by_id_over_both_transports(service, zsession):
    task = cart_rigid(0.032)
    ok, data = zget(zsession, task)
    assert ok
    rid = json.loads(data)["id"]
    status, hdata, _ = http_request(f"{service.http_url}/v1/inversions/{rid}")
    assert status == 200 and hdata == data
    ok, zdata = zenoh_request(zsession, KEY.format(CART) + f"?id={rid}", None)
    assert ok and zdata == data
    replica_key = f"flexinv/replicas/{service.config.replica_id}/inversion/{CART}?id={rid}"
    ok, zdata = zenoh_request(zsession, replica_key, None)
    assert ok and zdata == data


def test_result_of_a_fresh_service_comes_from_the_shared_store_file(service, tmp_path):
    from flexinv.service.store import ResultStore

    task = cart_rigid(0.033)
    status, data, _ = post(service, task)
    assert status == 200
    rid = json.loads(data)["id"]
    service.flush()
    with ResultStore(service.store.path, 1 << 30) as other:  # another process would do this
        from flexinv.service.store import decompress

        assert decompress(other.get(rid)) == data


# --------------------------------------------------------------------------- errors

ROBOT_OUTSIDE = {"schema": "flexinv.task/1", "model": {"name": ROBOT}, "method": "rigid",
                 "trajectory": {"kind": "rest", "position": [0.1, -0.9]}, "horizon": [0, 0.1]}

#: code -> a task that the service refuses with it (both transports)
ERROR_TASKS = {
    "invalid_task": {"schema": "flexinv.task/1", "model": {"name": CART}, "method": "rigid"},
    "unknown_model": cart_rigid(model={"name": "no_such_model"}),
    "outside_workspace": ROBOT_OUTSIDE,
    "limit_exceeded": cart_rigid(trajectory={"kind": "line", "start": [0.0], "end": [0.1],
                                             "t_start": 0.5, "duration": 0.02}),
    "not_minimum_phase": cart_rigid(method="redefined", w=1.0),
    # one Newton iteration cannot converge on the robot (it needs three): success false
    "solver_failed": dict(example("line_exact"), options={"max_iter": 1}),
    "too_large": cart_rigid(horizon=[0.0, 31.0]),
    # a line into the pose where a1 -> pi/2 makes Delta singular (Sect. 3.2.4)
    "near_singularity": {"schema": "flexinv.task/1", "model": {"name": ROBOT}, "method": "rigid",
                         "trajectory": {"kind": "line", "start": [0.0, -0.55],
                                        "end": [0.0, -0.69999], "t_start": 0.05,
                                        "duration": 0.2}, "horizon": [0.0, 0.3]},
    # a small overhang without damping: the exact zero dynamics is a centre (+-209.6j 1/s)
    "not_hyperbolic": dict(example("line_exact"), model={
        "name": ROBOT, "parameters": {"lL": 0.5, "l1": 0.6, "zeta": 0.0}}),
}


@pytest.mark.parametrize("code", sorted(ERROR_TASKS))
def test_error_codes_over_both_transports(service, zsession, code):
    task = ERROR_TASKS[code]
    key_model = CART if code == "unknown_model" else task["model"]["name"]
    ok, zdata = zget(zsession, task, model=key_model)
    assert not ok
    assert error_code(zdata) == code
    status, hdata, _ = post(service, task)
    assert error_code(hdata) == code
    assert status == ERROR_CODES[code][0]
    assert json.loads(zdata)["error"]["path"] == json.loads(hdata)["error"]["path"]


#: (task, field, words of the message): a field the task's method may not give, refused at
#: admission on both transports (as an unknown option is), before any worker sees it
NOT_ACCEPTED = [
    (dict(example("line_exact"), options={"timeout": 30.0}), "/options/timeout",
     ("'exact'", "remove it", "options.max_iter", "--task-timeout")),
    (dict(example("line_exact"), w=0.5), "/w", ("'exact'", "remove it", "redefined")),
    (cart_rigid(0.061, options={"degree": 3}), "/options/degree", ("'rigid'", "degree")),
]


@pytest.mark.parametrize(("task", "path", "words"), NOT_ACCEPTED,
                         ids=[p for _, p, _ in NOT_ACCEPTED])
def test_fields_the_method_does_not_accept_are_refused_at_admission(service, zsession, task,
                                                                     path, words):
    misses = service.metrics.cache_misses
    ok, zdata = zget(zsession, task)
    status, hdata, _ = post(service, task)
    assert not ok and status == 400
    for data in (zdata, hdata):
        err = json.loads(data)["error"]
        assert (err["code"], err["path"]) == ("invalid_task", path)
        assert all(w in err["message"] for w in words), err["message"]
    assert service.metrics.cache_misses == misses  # no worker was asked


def test_too_many_samples_and_auto_horizon_are_too_large(service, zsession):
    many = cart_rigid(horizon=[0.0, 20.0], sample_time=0.0001)  # 200001 samples
    long_auto = cart_rigid(trajectory={"kind": "line", "start": [0.0], "end": [0.1],
                                       "t_start": 0.0, "duration": 40.0})
    for task in (many, long_auto):
        ok, zdata = zget(zsession, task)
        assert not ok and error_code(zdata) == "too_large"
        status, hdata, _ = post(service, task)
        assert status == 413 and error_code(hdata) == "too_large"


def test_timeout_ends_the_worker_and_the_service_goes_on(service, zsession):
    restarts = service.pool.restarts
    ok, zdata = zget(zsession, slow_robot_task(20.0, timeout=0.3, end=0.19))
    assert not ok and error_code(zdata) == "timeout"
    status, hdata, _ = post(service, slow_robot_task(20.0, timeout=0.3, end=0.18))
    assert status == 504 and error_code(hdata) == "timeout"
    assert service.pool.restarts >= restarts + 2
    status, _, _ = post(service, cart_rigid(0.034))
    assert status == 200


def test_not_found_over_both_transports(service, zsession):
    rid = "0" * 64
    status, data, _ = http_request(f"{service.http_url}/v1/inversions/{rid}")
    assert status == 404 and error_code(data) == "not_found"
    ok, zdata = zenoh_request(zsession, KEY.format(CART) + f"?id={rid}", None)
    assert not ok and error_code(zdata) == "not_found"
    status, data, _ = http_request(f"{service.http_url}/v1/inversions/not-an-id")
    assert status == 400 and error_code(data) == "invalid_task"
    status, data, _ = http_request(f"{service.http_url}/v2/nothing")
    assert status == 404 and error_code(data) == "not_found"


def test_unauthorized_without_the_token(service):
    status, data, _ = post(service, cart_rigid(), token=None)
    assert status == 401 and error_code(data) == "unauthorized"
    status, data, _ = http_request(service.http_url + "/v1/models", token="wrong")
    assert status == 401 and error_code(data) == "unauthorized"
    status, _, _ = http_request(service.http_url + "/healthz", token=None)
    assert status == 200


def test_task_on_the_key_of_another_model_is_invalid(service, zsession):
    ok, zdata = zget(zsession, cart_rigid(), model=ROBOT)
    assert not ok
    doc = json.loads(zdata)
    assert doc["error"]["code"] == "invalid_task" and doc["error"]["path"] == "/model/name"


def test_body_over_the_limit_is_too_large(service, zsession):
    limit = service.config.max_body_bytes
    task = cart_rigid()
    task["meta"] = {"padding": "x" * (limit + 10)}
    body = json_io.dumps(task)
    status, data, headers = post(service, None, raw=body)
    assert status == 413 and error_code(data) == "too_large"
    ok, zdata = zget(zsession, None, model=CART, raw=body)
    assert not ok and error_code(zdata) == "too_large"
    # Expect: 100-continue is refused before the body is sent
    import http.client

    host, port = service.http.address
    conn = http.client.HTTPConnection(host, port, timeout=30)
    try:
        conn.putrequest("POST", "/v1/inversions")
        conn.putheader("Content-Length", str(len(body)))
        conn.putheader("Expect", "100-continue")
        conn.putheader("Authorization", f"Bearer {TOKEN}")
        conn.endheaders()
        resp = conn.getresponse()
        assert resp.status == 413 and error_code(resp.read()) == "too_large"
    finally:
        conn.close()
    assert http_request(service.http_url + "/healthz")[0] == 200


def test_malformed_bodies(service, zsession):
    for raw in (b"", b"{", b"[1, 2]", b"\xff\xfe", b'{"a": NaN}', b"[" * 100000,
                b'{"schema": "flexinv.task/1", "schema": "x"}'):
        status, data, _ = post(service, None, raw=raw)
        assert status == 400 and error_code(data) == "invalid_task", raw[:20]
        ok, zdata = zget(zsession, None, model=CART, raw=raw)
        assert not ok and error_code(zdata) == "invalid_task"
    ok, zdata = zenoh_request(zsession, KEY.format(CART), None)  # no payload at all
    assert not ok and error_code(zdata) == "invalid_task"


# --------------------------------------------------------------------------- other routes

def test_models_health_metrics(service, zsession):
    status, data, _ = http_request(service.http_url + "/v1/models")
    assert status == 200
    names = [m["name"] for m in json.loads(data)["models"]]
    assert set(names) == {CART, ROBOT}
    status, data, _ = http_request(service.http_url + "/healthz")
    health = json.loads(data)
    assert status == 200 and health["status"] == "ok" and health["workers_alive"] == 2
    post(service, cart_rigid(0.035))
    post(service, cart_rigid(0.035))
    post(service, {"schema": "flexinv.task/1"})
    status, data, headers = http_request(service.http_url + "/metrics")
    text = data.decode()
    assert status == 200 and headers["Content-Type"].startswith("text/plain")
    for name in ("flexinv_requests_total", "flexinv_errors_total", "flexinv_solve_seconds_bucket",
                 "flexinv_cache_hits_total", "flexinv_queue_depth"):
        assert name in text
    assert 'flexinv_errors_total{transport="http",code="invalid_task"}' in text
    samples = [line for line in text.splitlines() if line and not line.startswith("#")]
    for line in samples:  # every sample line is `name{labels} value`
        float(line.rsplit(" ", 1)[1])
    info = json.loads(zenoh_request(zsession, f"flexinv/replicas/{service.config.replica_id}"
                                              "/info", None)[1])
    assert info["workers"] == 2 and set(info["models"]) == {CART, ROBOT}
    tokens = list(zsession.liveliness().get("flexinv/replicas/*", timeout=5.0))
    assert any(str(t.ok.key_expr).endswith("/shared") for t in tokens if t.ok)


# --------------------------------------------------------------------------- load

def test_16_concurrent_clients_x_20_requests(service, zsession):
    """Both transports at once; a mix of new, repeated and invalid tasks; all correct."""
    salt = uuid.uuid4().int % 1000 / 1e6
    tasks = [cart_rigid(0.04 + 0.001 * k + salt) for k in range(8)]
    bad = {"schema": "flexinv.task/1", "model": {"name": CART}}
    failures: list[str] = []
    ids: dict[int, set] = {k: set() for k in range(len(tasks))}
    lock = threading.Lock()

    def client(c: int) -> None:
        for j in range(20):
            k = (c + j) % len(tasks)
            invalid = j % 7 == 3
            task = bad if invalid else tasks[k]
            if c % 2:
                ok, data = zget(zsession, task, model=CART)
            else:
                status, data, _ = post(service, task)
                ok = status == 200
            try:
                doc = check_document(ok, data)
            except (ValueError, KeyError) as exc:
                with lock:
                    failures.append(f"client {c} request {j}: {exc}")
                continue
            with lock:
                if invalid != (not ok):
                    failures.append(f"client {c} request {j}: ok={ok} for invalid={invalid}")
                elif ok:
                    ids[k].add(doc["id"])
                    if doc["task"]["trajectory"]["end"] != task["trajectory"]["end"]:
                        failures.append(f"client {c} request {j}: answer of another task")

    threads = [threading.Thread(target=client, args=(c,)) for c in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    assert not any(t.is_alive() for t in threads)
    assert not failures, failures[:5]
    assert all(len(v) == 1 for v in ids.values())  # one id (one result) per task


def test_identical_concurrent_tasks_are_solved_once(service):
    task = cart_rigid(0.0777, horizon=[0.0, 6.0])
    before = service.metrics.cache_misses
    results = []

    def one() -> None:
        results.append(post(service, copy.deepcopy(task)))

    threads = [threading.Thread(target=one) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert [r[0] for r in results] == [200] * 6
    assert len({r[1] for r in results}) == 1
    assert service.metrics.cache_misses == before + 1


# ------------------------------------------------ method optimal, duration minimal

def _fast_line(**changes) -> dict:
    task = example("line_exact")
    task["trajectory"]["duration"] = 0.15  # exact tracking needs about 12 A
    task.update(changes)
    return task


def test_optimal_and_minimal_duration_over_both_transports(service, zsession):
    """A line too fast for 6 A: ``exact`` is refused with ``limit_exceeded``; the service
    answers ``duration: minimal`` (the exact solution at the shortest feasible duration)
    and ``optimal`` (sqp, on the feasible line: the exact solution) over both transports,
    each the same document as the in-process solve."""
    from flexinv.solvers.tasks import solve_task

    refused = _fast_line()
    ok, zdata = zget(zsession, refused)
    assert not ok and error_code(zdata) == "limit_exceeded"
    status, hdata, _ = post(service, refused)
    assert status == 422 and error_code(hdata) == "limit_exceeded"

    optimal = example("line_exact")
    # weight_current above the exact route's threshold, so that the SQP runs
    optimal.update(method="optimal", options={"solver": "sqp", "weight_current": 2e-4})
    for task in (_fast_line(options={"duration": "minimal"}), optimal):
        ok, zdata = zget(zsession, task)
        assert ok, zdata[:300]
        status, hdata, _ = post(service, task)
        assert status == 200, hdata[:300]
        zdoc, hdoc = check_document(True, zdata), check_document(True, hdata)
        local = solve_task(task)
        assert zdoc["id"] == hdoc["id"] == local.id
        assert zdoc["signals"] == hdoc["signals"]
        res = decode_result(zdoc)
        assert res.success and res.method == task["method"]
        assert abs(res.u).max() <= 6.0
        if task["method"] == "optimal":
            assert res.diagnostics["qpsol"] == "osqp"
            assert res.diagnostics["tracking_error_max"] < 1e-6
        else:
            assert 0.15 < res.diagnostics["time_scaling"]["duration"] < 0.5
