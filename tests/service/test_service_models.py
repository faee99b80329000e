"""Model documents on the service, against real ``flexinv serve`` subprocesses (HTTP and
Zenoh on 127.0.0.1, scouting off): ``--models DIR``, tasks with their model inline, the
refusal of model files, the document's hash in the result id, a new document built in the
worker without holding up other tasks, ``flexinv batch`` with a model file, and the
README's walk from the template to a served model."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import threading
import time
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
import zenoh
from service_helpers import (
    CART,
    ROBOT,
    cart_rigid,
    check_document,
    error_code,
    flexinv_cmd,
    free_port,
    http_request,
    start_serve,
    stop,
    wait_healthy,
    zenoh_request,
)

from flexinv.schemas import model_source
from flexinv.solvers.model import load_model
from flexinv.solvers.result import InversionResult
from flexinv.solvers.tasks import prepare, solve_task
from flexinv.zenoh_config import zenoh_config

KEY = "flexinv/inversion/{}"
ARM = "two_link_arm"


def _arm_doc(name: str = "my_arm", **mechanism_changes) -> dict:
    path = resources.files("flexinv.solvers").joinpath("models", f"{ARM}.json")
    doc = json.loads(path.read_text(encoding="utf-8"))
    doc["name"] = name
    for key, value in mechanism_changes.items():
        if key == "modes":
            doc["mechanism"]["bodies"][1]["modes"]["n"] = value
    return doc


def _arm_task(model: dict, method: str = "rigid", **extra) -> dict:
    task = {"schema": "flexinv.task/1", "model": model, "method": method,
            "trajectory": {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06],
                           "t_start": 0.1, "duration": 0.3},
            "horizon": "auto", "sample_time": 0.002}
    task.update(extra)
    return task


def _post(hport: int, task: dict) -> tuple[int, dict]:
    status, data, _ = http_request(f"http://127.0.0.1:{hport}/v1/inversions", "POST",
                                   json.dumps(task).encode())
    return status, json.loads(data)


class Served:
    def __init__(self, proc, zport: int, hport: int, doc: dict, folder: Path, store: Path):
        self.proc, self.zport, self.hport = proc, zport, hport
        self.doc, self.folder, self.store = doc, folder, store


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("served")
    folder = tmp / "models"
    folder.mkdir()
    doc = _arm_doc()
    (folder / "my_arm.json").write_text(json.dumps(doc, indent=2))
    zport, hport = free_port(), free_port()
    store = tmp / "results.sqlite3"
    proc = start_serve(tmp, "models", zport, hport, workers=2, store=str(store),
                       extra=("--models", str(folder)))
    try:
        wait_healthy(proc, hport)
        yield Served(proc, zport, hport, doc, folder, store)
    finally:
        stop(proc)


@pytest.fixture(scope="module")
def zs(served):
    conf = zenoh_config(connect=(f"tcp/127.0.0.1:{served.zport}",), exit_on_failure=True)
    with zenoh.open(conf) as session:
        yield session


def _metric(hport: int, name: str) -> float:
    status, data, _ = http_request(f"http://127.0.0.1:{hport}/metrics")
    assert status == 200
    found = re.search(rf"^flexinv_{name} (\S+)$", data.decode(), re.MULTILINE)
    assert found, name
    return float(found.group(1))


def test_warm_document_builds_what_the_first_request_needs():
    """In process: after :func:`warm_document`, the first request on the served document
    builds no model and no inverse model (the caches' own counters)."""
    from flexinv.service.worker_process import warm_document
    from flexinv.solvers.inverse_model import inverse_model
    from flexinv.solvers.tasks import MODELS

    documents = {"warm_arm": _arm_doc("warm_arm")}
    builds = MODELS.document_builds
    assert warm_document("warm_arm", documents)
    assert MODELS.document_builds == builds + 1
    misses = inverse_model.cache_info().misses
    solved = solve_task(_arm_task({"name": "warm_arm"}, "exact"), documents=documents,
                        files=False)
    assert solved.result.success
    assert (MODELS.document_builds, inverse_model.cache_info().misses) == (builds + 1, misses)
    # the counters do see a first request nobody warmed up
    solve_task(_arm_task({"document": _arm_doc("cold_arm")}, "exact"), files=False)
    assert MODELS.document_builds == builds + 2 and inverse_model.cache_info().misses > misses


@pytest.mark.slow
def test_served_documents_are_warmed_up_in_the_background(tmp_path):
    """``serve --models DIR`` builds each served document's model and solver functions in
    its workers once they are ready (the ready line says so): the first request on it is
    answered from the worker's warm model cache (the workers' count of document builds does
    not move), while a model nobody warmed is built by its first request (it moves)."""
    folder = tmp_path / "models"
    folder.mkdir()
    (folder / "my_arm.json").write_text(json.dumps(_arm_doc(), indent=2))
    zport, hport = free_port(), free_port()
    proc = start_serve(tmp_path, "warm", zport, hport, workers=1, warmup=True,
                       extra=("--models", str(folder)))
    try:
        wait_healthy(proc, hport)
        deadline = time.monotonic() + 300.0  # hang guard, not a timing target
        while _metric(hport, "models_warmed_total") < 1:
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.2)
        builds = _metric(hport, "document_builds_total")
        assert builds >= 1  # the warm-up built it
        status, doc = _post(hport, _arm_task({"name": "my_arm"}, "exact"))
        assert status == 200 and doc["success"] and doc["task"]["model"]["name"] == "my_arm"
        assert _metric(hport, "document_builds_total") == builds
        status, doc = _post(hport, _arm_task({"document": _arm_doc("cold_arm")}))
        assert status == 200, doc
        assert _metric(hport, "document_builds_total") == builds + 1
        assert _metric(hport, "models_warmed_total") == 1
        text = (tmp_path / "warm.log").read_text()
        assert "; served models my_arm (warming up in the background)" in text, text
    finally:
        stop(proc)


def test_served_documents_are_listed_with_their_summary(served, zs):
    status, data, _ = http_request(f"http://127.0.0.1:{served.hport}/v1/models")
    assert status == 200
    models = {m["name"]: m for m in json.loads(data)["models"]}
    assert set(models) == {CART, ROBOT, "my_arm"}
    expected = load_model(served.doc).describe()
    for key in ("coordinates", "inputs", "outputs", "limits", "parameters", "constants"):
        assert models["my_arm"][key] == expected[key], key
    info = json.loads(zenoh_request(zs, "flexinv/replicas/models/info", None)[1])
    assert set(info["models"]) == {CART, ROBOT, "my_arm"}
    assert set(info["keys"]) == {CART, ROBOT, "my_arm", model_source.INLINE_KEY}


def test_a_served_document_by_name_over_zenoh_and_http(served, zs):
    task = _arm_task({"name": "my_arm"})
    ok, data = zenoh_request(zs, KEY.format("my_arm"), json.dumps(task).encode())
    doc = check_document(ok, data)
    expected = solve_task(task, documents={"my_arm": served.doc})
    assert doc["id"] == expected.id
    u = InversionResult.from_document(doc).u
    assert np.max(np.abs(u - expected.result.u)) <= 1e-9
    status, again = _post(served.hport, task)
    assert status == 200 and again["id"] == doc["id"]
    # a task for the document on another model's key is refused
    ok, data = zenoh_request(zs, KEY.format(CART), json.dumps(task).encode())
    assert not ok and error_code(data) == "invalid_task"


def test_a_task_with_its_model_inline_and_the_refused_file(served, zs):
    doc = _arm_doc("visiting_arm")
    task = _arm_task({"document": doc})
    ok, data = zenoh_request(zs, KEY.format(model_source.INLINE_KEY), json.dumps(task).encode())
    res = check_document(ok, data)
    assert res["id"] == prepare(task)[1]
    assert res["task"]["model"]["document"] == doc
    status, again = _post(served.hport, task)
    assert status == 200 and again["id"] == res["id"]
    ok, data = zenoh_request(zs, KEY.format("my_arm"), json.dumps(task).encode())
    assert not ok and error_code(data) == "invalid_task"
    # the service never reads a file a task names, over either transport
    leak = _arm_task({"file": str(served.folder / "my_arm.json")})
    status, err = _post(served.hport, leak)
    assert status == 400 and err["error"]["code"] == "invalid_task"
    assert err["error"]["path"] == "/model/file"
    for key in (model_source.INLINE_KEY, "my_arm"):
        ok, data = zenoh_request(zs, KEY.format(key), json.dumps(leak).encode())
        assert not ok and json.loads(data)["error"]["path"] == "/model/file"


def test_an_edited_document_never_gets_the_stored_result_of_the_old_one(served, zs, tmp_path):
    task = _arm_task({"name": "my_arm"})
    ok, data = zenoh_request(zs, KEY.format("my_arm"), json.dumps(task).encode())
    old = check_document(ok, data)
    # the same name, a third mode (not a parameter: only the document's hash differs), and
    # the same store
    folder = tmp_path / "models"
    folder.mkdir()
    edited = _arm_doc(modes=3)
    (folder / "my_arm.json").write_text(json.dumps(edited))
    zport, hport = free_port(), free_port()
    proc = start_serve(tmp_path, "edited", zport, hport, workers=1, store=str(served.store),
                       extra=("--models", str(folder)))
    try:
        wait_healthy(proc, hport)
        status, new = _post(hport, task)
        assert status == 200
        assert new["id"] != old["id"] and new["id"] == prepare(task, {"my_arm": edited})[1]
        assert "forearm_q3" in new["names"]["q"] and "forearm_q3" not in old["names"]["q"]
        status, back = _post(served.hport, task)  # the first replica keeps its answer
        assert status == 200 and back["id"] == old["id"]
    finally:
        stop(proc)


def test_a_new_documents_first_solve_does_not_hold_up_other_tasks(served):
    # a document no worker has built, on a fine uniform mesh: its build, the first
    # (interpreted) solve and the compile run in one worker, for seconds
    doc = _arm_doc("slow_arm")
    doc["parameters"]["m_tip"] = 0.21
    slow = _arm_task({"document": doc}, "exact",
                     options={"mesh": "uniform", "intervals": 20000})
    answer: dict = {}

    def solve_slow() -> None:
        answer["status"], answer["doc"] = _post(served.hport, slow)

    thread = threading.Thread(target=solve_slow, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while True:  # until a worker is solving it
        _, data, _ = http_request(f"http://127.0.0.1:{served.hport}/healthz")
        if json.loads(data)["running"] >= 1:
            break
        assert time.monotonic() < deadline and thread.is_alive(), answer
        time.sleep(0.02)
    cheap = []
    for k in range(3):
        status, res = _post(served.hport, cart_rigid(0.011 + 0.001 * k))
        cheap.append(status)
        assert status == 200 and res["task"]["model"]["name"] == CART
    # every cheap task was answered while the new document's solve was still running
    assert thread.is_alive(), "the slow solve ended before the cheap tasks"
    thread.join(300)
    assert answer["status"] == 200, answer
    assert answer["doc"]["task"]["model"]["document"]["name"] == "slow_arm"


def test_batch_reads_a_model_file_and_sends_it_inline(served, tmp_path):
    src = tmp_path / "tasks"
    (src / "robots").mkdir(parents=True)
    doc = _arm_doc("batch_arm")
    (src / "robots" / "arm.json").write_text(json.dumps(doc))
    (src / "a.json").write_text(json.dumps(_arm_task({"file": "robots/arm.json"})))
    (src / "b.json").write_text(json.dumps(_arm_task({"name": "my_arm"})))
    out = tmp_path / "out"
    proc = subprocess.run(flexinv_cmd() + ["batch", str(src), "--out", str(out),
                                           "--models", str(served.folder), "--zenoh-connect",
                                           f"tcp/127.0.0.1:{served.zport}", "--no-progress"],
                          cwd=tmp_path, capture_output=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    summary = json.loads((out / "summary.json").read_bytes())["tasks"]
    assert [s["status"] for s in summary] == ["done", "done"]
    ids = {s["source"]: s["id"] for s in summary}
    assert ids["a.json"] == prepare(_arm_task({"document": doc}))[1]
    assert ids["b.json"] == prepare(_arm_task({"name": "my_arm"}),
                                    {"my_arm": served.doc})[1]
    res = json.loads((out / f"{ids['a.json']}.json").read_bytes())
    assert res["task"]["model"]["document"] == doc


# --------------------------------------------------------------------------- the README

README = Path(__file__).resolve().parents[2] / "README.md"


def _your_own_robot() -> tuple[str, list[str]]:
    text = README.read_text(encoding="utf-8")
    start = text.index("### Your own robot\n")
    section = text[start:text.index("\n### ", start + 1)]
    task = re.findall(r"^```json\n(.*?)^```", section, flags=re.M | re.S)[-1]
    (block,) = [b for b in re.findall(r"^```sh\n(.*?)^```", section, flags=re.M | re.S)
                if "models template" in b]
    return task, [line.split("#")[0].strip() for line in block.splitlines() if line.strip()]


def test_the_readme_walks_from_the_template_to_a_served_model(tmp_path):
    task_text, commands = _your_own_robot()
    assert any("models template" in c for c in commands)
    assert any(" serve " in f" {c} " for c in commands)
    (tmp_path / "my_robot_line.json").write_text(task_text)
    flexinv = " ".join(shlex.quote(c) for c in flexinv_cmd())
    zport, hport = free_port(), free_port()
    serve = None
    try:
        for command in commands:
            line = command.replace(".venv/bin/flexinv", flexinv)
            if " serve " in f" {command} ":
                log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115 (closed below)
                serve = subprocess.Popen(
                    shlex.split(line) + ["--zenoh-listen", f"tcp/127.0.0.1:{zport}",
                                         "--http", f"127.0.0.1:{hport}", "--no-store"],
                    cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=log)
                serve.log = log  # type: ignore[attr-defined]
                wait_healthy(serve, hport)
                continue
            if " submit " in f" {command} ":
                line += f" --zenoh-connect tcp/127.0.0.1:{zport}"
            proc = subprocess.run(line, shell=True, cwd=tmp_path, capture_output=True,
                                  timeout=600)
            assert proc.returncode == 0, (command, proc.stderr.decode()[-3000:])
        assert serve is not None
    finally:
        if serve is not None:
            stop(serve)
    local = json.loads((tmp_path / "result.json").read_bytes())
    remote = json.loads((tmp_path / "served.json").read_bytes())
    template = json.loads((tmp_path / "models" / "my_robot.json").read_bytes())
    task = json.loads(task_text)
    assert local["id"] == remote["id"] == prepare(task, {template["name"]: template})[1]
    a, b = InversionResult.from_document(local), InversionResult.from_document(remote)
    assert a.success and a.u.shape == b.u.shape == (len(a.t), 2)
    assert np.max(np.abs(a.u - b.u)) <= 1e-9 and np.max(np.abs(a.q - b.q)) <= 1e-9
