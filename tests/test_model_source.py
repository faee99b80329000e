"""A task's model by name, as a file or inline; the model cache and the result id by the
document's hash; the template; installed model classes (entry-point group
``flexinv.models``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from flexinv.client.cli import main
from flexinv.schemas import model_source
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import tasks
from flexinv.solvers.model import load_model
from flexinv.solvers.tasks import ModelCache, identify, prepare, solve_task, task_document

ARM, CART = "two_link_arm", "cart_flexible_beam"


def _doc(name: str) -> dict:
    path = resources.files("flexinv.solvers").joinpath("models", f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))


def _arm_task(model: dict, method: str = "rigid") -> dict:
    return {"schema": "flexinv.task/1", "model": model, "method": method,
            "trajectory": {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06],
                           "t_start": 0.1, "duration": 0.3},
            "horizon": "auto", "sample_time": 0.002}


def _flexinv(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flexinv.client.cli", *args], cwd=cwd,
                          capture_output=True, timeout=600, env=env)


# --------------------------------------------------------------------------- the forms

def test_name_file_and_inline_document_give_the_same_solution(tmp_path):
    doc = _doc(ARM)
    doc["name"] = "my_arm"
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots" / "my_arm.json").write_text(json.dumps(doc, indent=2))
    by_name = solve_task(_arm_task({"name": ARM}))
    inline = solve_task(_arm_task({"document": doc}))
    by_file = solve_task(_arm_task({"file": "robots/my_arm.json"}), base=tmp_path)
    served = solve_task(_arm_task({"name": "my_arm"}), documents={"my_arm": doc})
    for other in (inline, by_file, served):
        assert np.max(np.abs(other.result.u - by_name.result.u)) == 0.0
    # a file is read and carried inline: the result's task is self-contained, same id
    assert by_file.task["model"] == {"document": doc, "parameters": {}}
    assert by_file.id == inline.id
    assert len({by_name.id, inline.id, served.id}) == 3


def test_a_model_file_is_relative_to_the_task_file_in_flexinv_solve(tmp_path):
    doc = _doc(ARM)
    (tmp_path / "tasks" / "robots").mkdir(parents=True)
    (tmp_path / "tasks" / "robots" / "arm.json").write_text(json.dumps(doc))
    (tmp_path / "tasks" / "line.json").write_text(json.dumps(_arm_task({"file":
                                                                        "robots/arm.json"})))
    out = tmp_path / "result.json"
    # run from elsewhere: the path is the task file's, not the working directory's
    proc = _flexinv("solve", "tasks/line.json", "-o", str(out), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    res = json.loads(out.read_text())
    expected = solve_task(_arm_task({"document": doc}))
    assert res["id"] == expected.id and res["task"]["model"]["document"] == doc
    # the same task in a folder without robots/: refused, though the working directory
    # has robots/arm.json
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "line.json").write_text((tmp_path / "tasks" / "line.json")
                                                      .read_text())
    proc = _flexinv("solve", str(tmp_path / "elsewhere" / "line.json"), cwd=tmp_path / "tasks")
    assert proc.returncode == 2 and b"/model/file" in proc.stderr


def test_a_served_task_refuses_a_model_file_and_a_missing_file_is_named(tmp_path):
    with pytest.raises(FlexinvError) as err:
        identify(_arm_task({"file": "/etc/passwd"}))
    assert err.value.code == "invalid_task" and err.value.path == "/model/file"
    with pytest.raises(FlexinvError) as err:
        solve_task(_arm_task({"file": "robot.json"}), files=False)
    assert err.value.path == "/model/file"
    with pytest.raises(FlexinvError) as err:
        solve_task(_arm_task({"file": "absent.json"}), base=tmp_path)
    assert err.value.path == "/model/file" and "absent.json" in str(err.value)
    with pytest.raises(FlexinvError) as err:
        prepare(_arm_task({"name": ARM, "document": _doc(ARM)}))
    assert err.value.path == "/model/document" and "exactly one" in str(err.value)
    with pytest.raises(FlexinvError) as err:
        prepare(_arm_task({"parameters": {}}))
    assert err.value.path == "/model/name"


def test_an_inline_document_is_checked_and_its_errors_point_into_it():
    doc = _doc(ARM)
    doc["mechanism"]["bodies"][1]["modes"]["n"] = 9
    with pytest.raises(FlexinvError) as err:
        prepare(_arm_task({"document": doc}))
    assert err.value.code == "invalid_task"
    assert err.value.path.startswith("/model/document/mechanism/bodies/1/modes")
    bad = _doc(ARM)
    bad["parameters"]["EI"] = -1.0
    with pytest.raises(FlexinvError) as err:
        prepare(_arm_task({"document": bad}))
    assert err.value.code == "invalid_task" and "EI" in err.value.path


def test_the_python_api_sends_a_document_model_inline(tmp_path):
    doc = _doc(ARM)
    doc["name"] = "lab_arm"
    path = tmp_path / "lab_arm.json"
    path.write_text(json.dumps(doc))
    model = load_model(str(path), {"m_tip": 0.3})
    task = task_document(model, tasks.trajectory_from_document(
        _arm_task({})["trajectory"], 2), "rigid")
    assert task["model"] == {"document": doc, "parameters": {"m_tip": 0.3}}
    assert load_model(ARM).task_model() == {"name": ARM, "parameters": {}}


# --------------------------------------------------------------------------- hash, cache

def test_the_result_id_holds_the_documents_hash():
    doc = _doc(ARM)
    task = _arm_task({"name": "my_arm"})
    other = json.loads(json.dumps(doc))
    other["limits"]["current"] = 7.0  # not a parameter: only the hash tells them apart
    a = identify(task, {"my_arm": doc})
    b = identify(task, {"my_arm": other})
    assert a[0] == b[0] and a[1] != b[1]
    # the id without building the model (the service's) is the id of the solved task
    assert a[1] == prepare(task, {"my_arm": doc})[1] and a[3] is None
    # key order and 1 against 1.0 do not change the hash
    reordered = dict(reversed(list(doc.items())))
    reordered["parameters"] = dict(doc["parameters"], zeta=0.01, kT1=2)
    assert model_source.document_digest(reordered) == model_source.document_digest(doc)
    assert model_source.document_digest(other) != model_source.document_digest(doc)
    # the hand-written built-ins keep their ids (no document hash)
    cart = {"schema": "flexinv.task/1", "model": {"name": CART}, "method": "rigid",
            "trajectory": {"kind": "line", "start": [0.0], "end": [0.01], "duration": 0.2}}
    from flexinv.schemas.ids import result_id
    from flexinv.solvers import SOLVER_VERSION
    assert prepare(cart)[1] == result_id(cart, load_model(CART).parameters, SOLVER_VERSION)


def test_models_are_cached_by_document_hash_least_recently_used_out():
    built: list[str] = []
    cache = ModelCache(2)

    def build(name):
        def make():
            built.append(name)
            return load_model(CART)
        return make

    a = cache.get(("a", "{}"), build("a"))
    cache.get(("b", "{}"), build("b"))
    assert cache.get(("a", "{}"), build("a")) is a  # a hit, and now the most recent
    cache.get(("c", "{}"), build("c"))  # drops b, the least recently used
    assert cache.keys() == [("a", "{}"), ("c", "{}")] and built == ["a", "b", "c"]
    cache.get(("b", "{}"), build("b"))
    assert built == ["a", "b", "c", "b"] and len(cache.keys()) == 2
    cache.resize(1)
    assert cache.keys() == [("b", "{}")]
    with pytest.raises(ValueError):
        cache.resize(0)
    # the process's cache keys a document by its hash: another name, same model object
    doc = _doc(ARM)
    renamed = dict(doc, name="copy_of_arm")
    m1 = tasks.model_for(_arm_task({"document": doc}))
    assert tasks.model_for(_arm_task({"name": "x"}), {"x": doc}) is m1
    assert tasks.model_for(_arm_task({"document": renamed})) is not m1


# --------------------------------------------------------------------------- CLI

def test_the_template_is_a_valid_document_that_models_check_accepts(tmp_path, capsys):
    assert main(["models", "template"]) == 0
    text = capsys.readouterr().out
    doc = json.loads(text)
    assert doc["name"] == "my_robot" and set(doc["parameter_doc"]) == set(doc["parameters"])
    path = tmp_path / "my_robot.json"
    path.write_text(text)
    assert main(["models", "check", str(path), "--at", "0.45", "0.0"]) == 0
    report = json.loads(capsys.readouterr().out)
    arm = load_model(ARM)
    assert report["coordinates"] == arm.q_names
    assert report["constants"]["f_bend_locked"] == pytest.approx(
        arm.constants["f_bend_locked"], rel=1e-12)


def test_models_lists_the_documents(tmp_path, capsys, caplog):
    doc = _doc(ARM)
    doc["name"] = "my_arm"
    (tmp_path / "my_arm.json").write_text(json.dumps(doc))
    assert main(["models", "--models", str(tmp_path)]) == 0
    listed = {m["name"]: m for m in json.loads(capsys.readouterr().out)["models"]}
    assert {CART, "flexible_parallel_robot", ARM, "five_bar_flexible", "my_arm"} <= set(listed)
    assert listed["my_arm"]["coordinates"] == load_model(doc).q_names
    assert listed["my_arm"]["limits"] == doc["limits"]
    (tmp_path / "taken.json").write_text(json.dumps(dict(doc, name=ARM)))
    assert main(["models", "--models", str(tmp_path)]) == 2
    assert "taken.json: model name 'two_link_arm' is taken by a built-in" in caplog.text


# --------------------------------------------------------------------------- entry points

PLUGIN = '''
from flexinv.solvers.model import MODEL_KINDS
from flexinv.solvers.model_kind import ModelDefinition

_CART = MODEL_KINDS["cart_flexible_beam"]


class LabCart(ModelDefinition):
    """The built-in cart's equations under another name, with its own document."""

    document = {"name": "lab_cart", "description": "a lab's cart", "units": "SI",
                "parameters": PARAMETERS, "limits": LIMITS}
    structure = _CART.structure
    positive, nonnegative = _CART.positive, _CART.nonnegative
    kinematics = staticmethod(_CART.kinematics)
    ik_guess = staticmethod(_CART.ik_guess)
    check = staticmethod(_CART.check)
'''


def _site(tmp_path: Path) -> Path:
    """A site folder with an installed package ``lab_models`` whose dist-info registers
    ``lab_cart`` in the entry-point group ``flexinv.models``."""
    site = tmp_path / "site"
    pkg = site / "lab_models"
    pkg.mkdir(parents=True)
    cart = _doc(CART)
    (pkg / "__init__.py").write_text(
        f"PARAMETERS = {cart['parameters']!r}\nLIMITS = {cart['limits']!r}\n" + PLUGIN)
    info = site / "lab_models-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: lab-models\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[flexinv.models]\nlab_cart = lab_models:LabCart\n")
    return site


def test_an_installed_model_class_is_listed_and_solved_like_a_built_in(tmp_path):
    site = _site(tmp_path)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(site)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    proc = _flexinv("models", cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    listed = {m["name"]: m for m in json.loads(proc.stdout)["models"]}
    assert listed["lab_cart"]["coordinates"] == listed[CART]["coordinates"]
    assert listed["lab_cart"]["description"] == "a lab's cart"

    traj = {"kind": "line", "start": [0.0], "end": [0.05], "t_start": 0.2, "duration": 0.4}
    task = {"schema": "flexinv.task/1", "model": {"name": "lab_cart"}, "method": "exact",
            "trajectory": traj, "horizon": "auto", "sample_time": 0.002}
    (tmp_path / "task.json").write_text(json.dumps(task))
    proc = _flexinv("solve", "task.json", "--csv", "signals.csv", "-o", "result.json",
                    cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr.decode()[-2000:]
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["task"]["model"]["name"] == "lab_cart"
    builtin = solve_task(dict(task, model={"name": CART}))
    table = np.loadtxt(tmp_path / "signals.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "signals.csv").read_text().splitlines()[0].split(",")
    u = table[:, header.index("u_i")]
    assert np.max(np.abs(u - builtin.result.u[:, 0])) <= 1e-9
    assert res["id"] != builtin.id  # another model: the class's hash is in the id
    # without the package the name is unknown
    proc = _flexinv("solve", "task.json", cwd=tmp_path)
    assert proc.returncode == 2 and b"unknown_model" in proc.stderr


def test_a_bad_document_stops_the_service_at_start_naming_it(tmp_path):
    from flexinv.service.app import Service
    from flexinv.service.config import ServiceConfig

    doc = _doc(ARM)
    doc["name"] = "bad_arm"
    doc["mechanism"]["bodies"][1]["modes"]["n"] = 7
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(FlexinvError) as err:
        Service(ServiceConfig(models_dir=str(tmp_path), zenoh=False, store=None))
    assert err.value.code == "invalid_task" and "bad.json" in str(err.value)
    assert err.value.path == "/mechanism/bodies/1/modes/n"
