"""Tasks (solvers/tasks.py) and ``flexinv solve`` (client/commands/solve.py): every example
solves, its result document validates against result.schema.json (jsonschema directly) and
decodes back bit-identical, ids are recomputable and change with the task; the command line
runs as a subprocess with the documented exit codes, streams and CSV columns.
"""

from __future__ import annotations

import copy
import csv
import json
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from flexinv.schemas import json_io, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.schemas.ids import result_id
from flexinv.solvers import SOLVER_VERSION
from flexinv.solvers.result import decode_result
from flexinv.solvers.tasks import prepare, solve_task

EXAMPLES = ("line_rigid", "line_redefined", "line_exact", "cart_line_exact", "circle_exact")
CLI = [sys.executable, "-m", "flexinv.client.cli"]


def example_path(name: str) -> str:
    return str(resources.files("flexinv.client.examples").joinpath(f"{name}.json"))


def run_cli(*args, stdin: bytes | None = None, timeout: float = 120):
    return subprocess.run([*CLI, *args], input=stdin, capture_output=True, timeout=timeout)


def raw_result_schema_errors(doc: dict) -> list:
    """Validate with jsonschema directly against the shipped files (not through the codec),
    the other schema files registered under their $id for the $refs."""
    from referencing import Registry, Resource

    files = resources.files("flexinv.schemas")
    schemas = [json.loads(p.read_text(encoding="utf-8")) for p in files.iterdir()
               if p.name.endswith(".schema.json")]
    registry = Registry().with_resources(
        (s["$id"], Resource.from_contents(s)) for s in schemas if "$id" in s)
    schema = json.loads(files.joinpath("result.schema.json").read_text(encoding="utf-8"))
    return list(Draft202012Validator(schema, registry=registry).iter_errors(doc))


def assert_results_identical(a, b):
    for key, x in a.signals().items():
        y = b.signals()[key]
        assert x.dtype == y.dtype == np.float64, key
        assert x.shape == y.shape, key
        assert x.tobytes() == y.tobytes(), key  # bit-identical, signed zeros included
    assert (a.success, a.status, a.message, a.method) == (b.success, b.status, b.message,
                                                          b.method)
    assert a.names == b.names


# --------------------------------------------------------------------------------------
# solve_task and result documents
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", EXAMPLES)
def test_example_result_document_validates_and_round_trips(solve_example, name):
    solved = solve_example(name)
    doc = solved.document()
    assert doc["schema"] == validation.RESULT_SCHEMA and doc["id"] == solved.id
    assert doc["method"] == json.loads(open(example_path(name)).read())["method"]
    validation.validate(doc, "result")
    errs = raw_result_schema_errors(doc)
    assert not errs, errs[:1]
    assert_results_identical(decode_result(doc), solved.result)
    # through bytes, as the CLI and the service send it
    again = decode_result(json_io.loads(json_io.dumps(doc)))
    assert_results_identical(again, solved.result)
    assert again.diagnostics["method"] == solved.result.method
    # the document's task is the normalized task and its id is recomputable from it
    assert result_id(doc["task"], solved.model.parameters, SOLVER_VERSION) == doc["id"]


def test_result_id_is_stable(example_doc):
    a = example_doc("line_exact")
    b = json.loads(json.dumps(a, sort_keys=True))  # other key order
    del b["sample_time"]  # an omitted default
    b["horizon"] = [0, 2]  # integers for floats
    ids = {prepare(d)[1] for d in (a, b, copy.deepcopy(a))}
    assert len(ids) == 1
    task, rid, model = prepare(a)
    assert rid == result_id(a, model.parameters, SOLVER_VERSION)
    assert len(rid) == 64 and int(rid, 16) >= 0


@pytest.mark.parametrize("change", [
    {"model": {"name": "flexible_parallel_robot", "parameters": {"EI": 12.5}}},
    {"model": {"name": "flexible_parallel_robot", "parameters": {"m_E": 0.61}}},
    {"sample_time": 0.001},
    {"horizon": [0.0, 2.5]},
    {"method": "redefined", "w": 0.9625},
])
def test_result_id_changes_with_the_task(example_doc, change):
    base = example_doc("line_exact")
    other = {**copy.deepcopy(base), **change}
    _, id_a, model_a = prepare(base)
    _, id_b, model_b = prepare(other)
    assert id_a != id_b
    if "model" in change:  # the override reaches the model
        key, value = next(iter(change["model"]["parameters"].items()))
        assert model_b.parameters[key] == value != model_a.parameters[key]


def test_parameter_override_changes_the_solution(solve_example):
    base = solve_example("cart_line_exact")
    stiff = solve_example("cart_line_exact",
                          {"model/parameters": {"EI": 8.0}})
    assert stiff.id != base.id
    assert stiff.model.constants["ke"] == pytest.approx(2 * base.model.constants["ke"])
    assert np.abs(stiff.result.q[:, 0]).max() < 0.8 * np.abs(base.result.q[:, 0]).max()


def test_limit_exceeded_when_the_line_is_five_times_faster(example_doc):
    doc = example_doc("line_rigid")
    doc["trajectory"]["duration"] = 0.1
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    e = exc.value
    assert e.code == "limit_exceeded" and e.details["limit"] == "current"
    assert e.details["value"] == 6.0 and e.details["excess"] > 0
    assert 1.0 <= e.details["time"] <= 1.1
    # without enforcement the same task returns its result, with the margin reported
    res = solve_task(doc, enforce_limits=False).result
    assert np.abs(res.u).max() > 6.0
    margin = res.diagnostics["limit_margins"]["current"]
    assert margin["margin"] == pytest.approx(6.0 - np.abs(res.u).max(), abs=1e-12)
    assert margin["margin"] == pytest.approx(-e.details["excess"], abs=1e-12)


# --------------------------------------------------------------------------------------
# the command line
# --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cli_rigid(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    proc = run_cli("solve", example_path("line_rigid"), "-o", str(out / "r.json"),
                   "--csv", str(out / "r.csv"))
    return proc, out


def test_cli_solve_writes_a_valid_result(cli_rigid, solve_example):
    proc, out = cli_rigid
    assert proc.returncode == 0, proc.stderr.decode()
    assert proc.stdout == b""  # data goes to the file, logs to stderr
    doc = json_io.loads((out / "r.json").read_bytes())
    validation.validate(doc, "result")
    assert doc["success"] and doc["method"] == "rigid"
    solved = solve_example("line_rigid")
    assert doc["id"] == solved.id
    assert_results_identical(decode_result(doc), solved.result)


def test_cli_solve_csv_columns(cli_rigid, solve_example):
    _, out = cli_rigid
    with open(out / "r.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    q = ["qe", "s1", "s2", "a1", "a2"]
    want = (["t"] + [f"q_{n}" for n in q] + [f"qd_{n}" for n in q] + [f"qdd_{n}" for n in q]
            + ["u_i1", "u_i2", "lambda_1", "lambda_2", "r_x", "r_y", "rd_x", "rd_y",
               "voltage_i1", "voltage_i2"])
    assert rows[0] == want
    res = solve_example("line_rigid").result
    table = np.array(rows[1:], dtype=float)
    assert table.shape == (res.n_samples, len(want))
    expect = np.hstack([res.t[:, None], res.q, res.qd, res.qdd, res.u, res.lam, res.r,
                        res.r_desired, res.voltage])
    np.testing.assert_array_equal(table, expect)  # repr() floats round-trip exactly


def test_cli_solve_to_stdout_from_stdin(example_doc):
    doc = example_doc("cart_line_exact")
    proc = run_cli("-q", "solve", "-", stdin=json.dumps(doc).encode())
    assert proc.returncode == 0, proc.stderr.decode()
    out = json_io.loads(proc.stdout)
    validation.validate(out, "result")
    assert out["method"] == "exact" and out["success"]
    assert proc.stderr == b""  # -q: errors only


BAD_TASKS = [
    (lambda d: d.__setitem__("sample_time", -1.0), "sample_time"),
    (lambda d: d["model"].__setitem__("parameters", {"EJ": 1.0}), "/model/parameters/EJ"),
    (lambda d: d["trajectory"].pop("end"), "end"),
    (lambda d: d.__setitem__("method", "shooting"), "method"),
    (lambda d: d["model"].__setitem__("parameters", {"EI": -1.0}), "/model/parameters/EI"),
]


def test_cli_bad_task_exits_2_naming_the_field(tmp_path, example_doc):
    """As a subprocess: exit code 2, the field on stderr, nothing on stdout, no file."""
    doc = example_doc("line_rigid")
    BAD_TASKS[0][0](doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    proc = run_cli("solve", str(path), "-o", str(tmp_path / "out.json"))
    assert proc.returncode == 2
    assert proc.stdout == b""
    err = proc.stderr.decode()
    assert "invalid_task" in err and "sample_time" in err, err
    assert not (tmp_path / "out.json").exists()


@pytest.mark.parametrize("mutate, field", BAD_TASKS, ids=[f for _, f in BAD_TASKS])
def test_cli_main_bad_task_names_the_field(tmp_path, example_doc, caplog, capsysbinary,
                                           mutate, field):
    """The same in-process through flexinv.client.cli.main (cheaper than a process each)."""
    from flexinv.client.cli import main

    doc = example_doc("line_rigid")
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    rc = main(["solve", str(path)])
    assert rc == 2
    assert capsysbinary.readouterr().out == b""
    assert "invalid_task" in caplog.text and field in caplog.text, caplog.text


def test_cli_unreadable_and_malformed_task(tmp_path, caplog, capsysbinary):
    from flexinv.client.cli import main

    assert main(["solve", str(tmp_path / "missing.json")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["solve", str(bad)]) == 2
    assert capsysbinary.readouterr().out == b""
    assert caplog.text.count("invalid_task") == 2
    assert "missing.json" in caplog.text


def test_cli_limit_exceeded_exits_2(tmp_path, example_doc):
    doc = example_doc("line_rigid")
    doc["trajectory"]["duration"] = 0.1
    path = tmp_path / "fast.json"
    path.write_text(json.dumps(doc))
    proc = run_cli("solve", str(path), "-o", str(tmp_path / "out.json"))
    assert proc.returncode == 2
    assert proc.stdout == b""
    err = proc.stderr.decode()
    assert "limit_exceeded" in err and "current" in err
    assert not (tmp_path / "out.json").exists()
    proc = run_cli("solve", str(path), "-o", str(tmp_path / "out.json"), "--no-limits")
    assert proc.returncode == 0, proc.stderr.decode()
    doc = json_io.loads((tmp_path / "out.json").read_bytes())
    assert doc["diagnostics"]["limit_margins"]["current"]["margin"] < 0


# --------------------------------------------------------------------------------------
# method "optimal" and "duration": "minimal" through the command line
# --------------------------------------------------------------------------------------

def _line(seconds: float, method: str, **options) -> dict:
    with open(example_path("line_exact"), "rb") as f:
        doc = json.loads(f.read())
    doc["trajectory"]["duration"] = seconds
    doc["method"] = method
    if options:
        doc["options"] = options
    return doc


def _model_file_limits(name: str = "flexible_parallel_robot") -> dict:
    path = resources.files("flexinv.solvers").joinpath("models", f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))["limits"]


def test_cli_solve_optimal_and_minimal_duration(tmp_path):
    """``flexinv solve`` runs both; each document validates, decodes to the in-process
    result bit for bit, and answers its question: the optimal feedforward of a feasible
    line is the exact one; the minimal duration of a too fast line touches the rated slider
    speed (on the revised rig the speed binds before the 6 A), within every other limit."""
    # weight_current above the exact route's threshold, so that the SQP runs
    cases = {"optimal": _line(0.5, "optimal", solver="sqp", weight_current=2e-4),
             "minimal": _line(0.15, "exact", duration="minimal")}
    docs = {}
    for name, task in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(task))
        proc = run_cli("solve", str(path), "-o", str(tmp_path / f"{name}_result.json"),
                       timeout=300)
        assert proc.returncode == 0, proc.stderr.decode()
        doc = json_io.loads((tmp_path / f"{name}_result.json").read_bytes())
        assert raw_result_schema_errors(doc) == []
        assert doc["success"], doc["message"]
        local = solve_task(task)
        assert doc["id"] == local.id
        assert_results_identical(decode_result(doc), local.result)
        docs[name] = decode_result(doc)
    opt = docs["optimal"]
    assert opt.method == "optimal" and opt.diagnostics["qpsol"] == "osqp"
    exact = solve_task(_line(0.5, "exact")).result
    assert np.abs(opt.r - exact.r).max() < 1e-6
    mini = docs["minimal"]
    ts = mini.diagnostics["time_scaling"]
    assert mini.method == "exact" and 0.15 < ts["duration"] < 0.5
    assert ts["binding_limit"] == "velocity"
    # independent of the time scaling's own bookkeeping: the decoded signals against the
    # model file's limits
    limits = _model_file_limits()
    speed = np.abs(mini.qd[:, [1, 2]]).max()  # s1, s2
    assert limits["velocity"] * (1 - 1e-3) <= speed <= limits["velocity"]
    assert np.abs(mini.u).max() <= limits["current"]
    assert all(m["margin"] >= 0 for m in mini.diagnostics["limit_margins"].values())
