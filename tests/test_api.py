"""The public Python API (``import flexinv``): solve, load_model, the trajectories, results.

Every answer is compared with the document path (``solve_task`` of the shipped example task),
which the command line and the service take.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import importlib.util
import io
import subprocess
import sys

import numpy as np
import pytest

import flexinv
from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import trajectories

EXAMPLE = "line_exact"


def _line_of(doc: dict) -> flexinv.Line:
    """The example's trajectory, written as a call (the values typed from the document)."""
    traj = doc["trajectory"]
    assert traj["kind"] == "line"
    return flexinv.Line(start=traj["start"], end=traj["end"], t_start=traj["t_start"],
                        duration=traj["duration"], profile=traj["profile"])


def _solve_as_call(doc: dict, **changes):
    kwargs = {"horizon": tuple(doc["horizon"]), "sample_time": doc["sample_time"]}
    kwargs.update(changes)
    model = flexinv.load_model(doc["model"]["name"], doc["model"]["parameters"] or None)
    return flexinv.solve(model, _line_of(doc), doc["method"], **kwargs)


#: diagnostics that are clock readings, different in every solve
TIMINGS = ("time_build", "time_solve", "wall_time")


def _untimed(doc: dict) -> dict:
    doc = copy.deepcopy(doc)
    for key in TIMINGS:
        doc["diagnostics"].pop(key, None)
    return doc


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


@pytest.fixture(scope="module")
def by_document(example_doc):
    return flexinv.solve_task(example_doc(EXAMPLE))


@pytest.fixture(scope="module")
def by_call(example_doc):
    return _solve_as_call(example_doc(EXAMPLE))


# ------------------------------------------------------------------ solve

def test_solve_equals_solve_task_of_the_example(by_call, by_document):
    res = by_call
    assert isinstance(res, flexinv.InversionResult)
    assert res.success and res.status == 0
    assert res.id == by_document.id
    assert res.task == by_document.task
    for key, arr in by_document.result.signals().items():
        assert _bits(res.signals()[key]) == _bits(arr), key
        assert res.signals()[key].shape == arr.shape, key
    assert res.names == by_document.result.names
    assert res.n_samples == round(2.0 / 0.0005) + 1
    # equal documents but for the clock (the task's key order is the call's; ids ignore it)
    assert _untimed(json_io.loads(json_io.dumps(res.to_document()))) == \
        _untimed(by_document.document())


def test_solve_with_parameter_overrides_and_a_model_name(example_doc):
    doc = example_doc("line_rigid")
    doc["model"]["parameters"] = {"m_E": 0.75}
    expected = flexinv.solve_task(doc)
    res = _solve_as_call(doc)
    assert res.task["model"]["parameters"] == {"m_E": 0.75}
    assert res.id == expected.id and _bits(res.u) == _bits(expected.result.u)
    nominal = flexinv.solve_task(example_doc("line_rigid"))
    assert res.id != nominal.id and _bits(res.u) != _bits(nominal.result.u)
    by_name = flexinv.solve(doc["model"]["name"], _line_of(doc), "rigid",
                            horizon=tuple(doc["horizon"]))
    assert by_name.id == nominal.id


def test_solve_does_not_raise_on_non_convergence(example_doc):
    doc = example_doc(EXAMPLE)
    doc["options"] = {"max_iter": 1}
    expected = flexinv.solve_task(doc).result
    res = _solve_as_call(example_doc(EXAMPLE), max_iter=1)
    assert not res.success and not expected.success
    assert (res.status, res.message) == (expected.status, expected.message)
    assert res.status != 0 and res.message


BAD_ARGUMENTS = [
    # (keyword arguments of solve, the same change to the task document, named field)
    ({"sample_time": -0.005}, {"sample_time": -0.005}, "/sample_time"),
    ({"sample_time": "fast"}, {"sample_time": "fast"}, "/sample_time"),
    ({"degree": 99}, {"options": {"degree": 99}}, "/options/degree"),
    ({"degre": 5}, {"options": {"degre": 5}}, "/options/degre"),
    ({"horizon": (2.0, 1.0)}, {"horizon": [2.0, 1.0]}, "/horizon/1"),
    ({"horizon": "long"}, {"horizon": "long"}, "/horizon"),
    ({"w": 3.0}, {"w": 3.0}, "/w"),
]


@pytest.mark.parametrize("kwargs, change, path", BAD_ARGUMENTS,
                         ids=[p for _, _, p in BAD_ARGUMENTS])
def test_bad_arguments_are_named_as_the_document_path_names_them(example_doc, kwargs, change,
                                                                 path):
    doc = example_doc(EXAMPLE)
    doc.update(copy.deepcopy(change))
    with pytest.raises(FlexinvError) as by_doc:
        flexinv.solve_task(doc)
    with pytest.raises(ValueError) as by_call:
        _solve_as_call(example_doc(EXAMPLE), **kwargs)
    err = by_call.value
    assert isinstance(err, FlexinvError)
    assert (err.code, err.path, err.message) == (by_doc.value.code, by_doc.value.path,
                                                 by_doc.value.message)
    assert err.path == path
    assert path.rsplit("/", 1)[-1] in err.message


def test_bad_method_is_named(example_doc):
    with pytest.raises(FlexinvError) as info:
        _solve_as_call(example_doc(EXAMPLE) | {"method": "magic"})
    assert info.value.path == "/method" and "magic" in info.value.message


def test_solve_refuses_objects_that_are_not_models_or_trajectories(example_doc):
    doc = example_doc(EXAMPLE)
    model = flexinv.load_model(doc["model"]["name"])
    with pytest.raises(TypeError, match="trajectory"):
        flexinv.solve(model, doc["trajectory"])
    with pytest.raises(TypeError, match="trajectory"):
        flexinv.solve(model, None)
    with pytest.raises(TypeError, match="model"):
        flexinv.solve(42, _line_of(doc))
    with pytest.raises(ValueError, match="model: a payload"):
        flexinv.solve(model.with_payload(0.3), _line_of(doc))


# ------------------------------------------------------------------ result documents

def test_result_document_round_trip_is_bit_exact(by_call):
    doc = by_call.to_document()
    wire = json_io.dumps(doc)
    back = flexinv.InversionResult.from_document(json_io.loads(wire))
    assert json_io.dumps(back.to_document()) == wire
    assert back.id == by_call.id and back.task == by_call.task
    for key, arr in by_call.signals().items():
        assert _bits(back.signals()[key]) == _bits(arr), key
    assert back.diagnostics == doc["diagnostics"]


def test_to_document_of_a_result_without_its_task(by_document, example_doc):
    bare = dataclasses.replace(by_document.result, task=None, id=None)
    with pytest.raises(ValueError, match="task"):
        bare.to_document()
    with pytest.raises(ValueError, match="result_id"):
        bare.to_document(example_doc(EXAMPLE))
    doc = bare.to_document(example_doc(EXAMPLE), by_document.id)
    assert json_io.dumps(doc) == json_io.dumps(by_document.document())


def test_repr_is_one_line_with_the_facts(by_call):
    text = repr(by_call)
    assert "\n" not in text and len(text) < 160
    assert "method='exact'" in text and "success=True" in text
    assert f"samples={by_call.u.shape[0]}" in text
    assert f"max|u|={np.abs(by_call.u).max():.4g} A" in text
    assert "horizon=[0, 2] s" in text


def test_to_csv_to_a_buffer_and_to_a_file(by_call, tmp_path):
    buf = io.StringIO()
    by_call.to_csv(buf)
    by_call.to_csv(tmp_path / "s.csv")
    text = buf.getvalue()
    assert (tmp_path / "s.csv").read_text(encoding="utf-8") == text
    rows = list(csv.reader(io.StringIO(text)))
    header, table = rows[0], np.array(rows[1:], dtype=float)
    assert table.shape[0] == by_call.n_samples
    assert _bits(table[:, header.index("t")]) == _bits(by_call.t)
    for k, name in enumerate(by_call.names["u"]):
        assert _bits(table[:, header.index(f"u_{name}")]) == _bits(by_call.u[:, k])
    for k, name in enumerate(by_call.names["r"]):
        assert _bits(table[:, header.index(f"rd_{name}")]) == _bits(by_call.r_desired[:, k])


def test_plot_writes_a_file_or_returns_the_figure(by_call, tmp_path):
    pytest.importorskip("matplotlib")
    path = by_call.plot(tmp_path / "r.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = by_call.plot()
    try:
        assert len(fig.axes) == 6  # with the speeds and the error over time
        assert [a.get_title() for a in fig.axes][-1] == "motor currents (feedforward)"
        line = fig.axes[-1].get_lines()[0]
        assert _bits(line.get_ydata()) == _bits(by_call.u[:, 0])
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


# ------------------------------------------------------------------ the namespace

def test_short_names_are_the_trajectory_classes():
    pairs = {"Line": "LineTrajectory", "Arc": "ArcTrajectory", "Circle": "CircleTrajectory",
             "Rest": "RestTrajectory", "Sequence": "SequenceTrajectory",
             "Samples": "SampledTrajectory", "Waypoints": "WaypointTrajectory"}
    for short, long in pairs.items():
        assert getattr(flexinv, short) is getattr(trajectories, long)
    assert flexinv.FlexinvError is FlexinvError


def test_every_public_name_resolves():
    have_rig_loop = importlib.util.find_spec("flexinv.client.rig_loop") is not None
    for name in flexinv.__all__:
        if name == "simulate" and not have_rig_loop:
            with pytest.raises(AttributeError, match="rig_loop"):
                getattr(flexinv, name)
            continue
        assert getattr(flexinv, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        flexinv.nope  # noqa: B018
    assert set(flexinv.__all__) <= set(dir(flexinv))


def test_import_flexinv_does_not_import_casadi_nor_matplotlib():
    code = ("import sys, flexinv, flexinv.zenoh_config\n"
            "flexinv.Line, flexinv.Waypoints, flexinv.InversionResult, flexinv.FlexinvError\n"
            "print('casadi' in sys.modules)\n"
            "flexinv.solve\n"
            "print('casadi' in sys.modules, 'matplotlib' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=True)
    assert proc.stdout.split() == ["False", "True", "False"]
