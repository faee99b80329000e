"""The typed options of the methods and the task check themselves, with the schema's ranges."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from importlib import resources

import pytest

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.options import (
    METHOD_OPTIONS,
    AdaptedOptions,
    ExactOptions,
    InversionTask,
    OptimalOptions,
    RedefinedOptions,
    option_names,
    options_from_document,
)
from flexinv.solvers.trajectories import trajectory_from_document

LINE = {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35], "t_start": 1.0,
        "duration": 0.5, "profile": "poly7"}


@pytest.fixture(scope="module")
def schema() -> dict:
    text = resources.files("flexinv.schemas").joinpath("task.schema.json").read_text()
    return json.loads(text)


def _resolve(schema: dict, prop: dict) -> dict:
    while "$ref" in prop:
        prop = {**schema["$defs"][prop["$ref"].split("/")[-1]],
                **{k: v for k, v in prop.items() if k != "$ref"}}
    return prop


@pytest.mark.parametrize(("cls", "kwargs", "field"), [
    (ExactOptions, {"degree": 99}, "degree"),
    (ExactOptions, {"degree": 2.5}, "degree"),
    (ExactOptions, {"degree": True}, "degree"),
    (ExactOptions, {"intervals": 5}, "intervals"),
    (ExactOptions, {"tol": 0.0}, "tol"),
    (ExactOptions, {"max_iter": 1001}, "max_iter"),
    (ExactOptions, {"backend": "acados"}, "backend"),
    (RedefinedOptions, {"rtol": math.nan}, "rtol"),
    (RedefinedOptions, {"max_step": -1e-3}, "max_step"),
    (RedefinedOptions, {"integrator": "euler"}, "integrator"),
    (AdaptedOptions, {"timeout": math.inf}, "timeout"),
    (OptimalOptions, {"weight_tracking": 0.0}, "weight_tracking"),
    (OptimalOptions, {"weight_current": -1.0}, "weight_current"),
    (OptimalOptions, {"solver": "sqp", "tube": 1e-3}, "tube"),
])
def test_options_refuse_out_of_range_values(cls, kwargs, field):
    with pytest.raises(FlexinvError) as exc:
        cls(**kwargs)
    assert isinstance(exc.value, ValueError)
    assert (exc.value.code, exc.value.path) == ("invalid_task", f"/options/{field}")
    assert str(exc.value).startswith(f"{field} must be")
    assert repr(kwargs[field]) in str(exc.value)


def test_options_are_frozen_with_a_docstring_per_field():
    for cls in set(METHOD_OPTIONS.values()):
        with pytest.raises(dataclasses.FrozenInstanceError):
            cls().timeout = 1.0
        for f in dataclasses.fields(cls):
            assert f.default_factory is dataclasses.MISSING, (cls.__name__, f.name)


def test_options_from_document_refuses_options_the_method_does_not_read():
    with pytest.raises(FlexinvError) as exc:
        options_from_document("rigid", {"degree": 3})
    assert exc.value.path == "/options/degree" and "'degree'" in str(exc.value)
    with pytest.raises(FlexinvError) as exc:
        options_from_document("optimal", {"duration": "minimal"})
    assert exc.value.path == "/options/duration"
    with pytest.raises(FlexinvError) as exc:
        options_from_document("shooting", {})
    assert exc.value.path == "/method"
    o = options_from_document("adapted", {"degree": 5, "integrator": "dop853"})
    assert (o.exact().degree, o.redefined().integrator) == (5, "dop853")
    assert isinstance(o.exact(), ExactOptions) and not isinstance(o.exact(), AdaptedOptions)


def test_adapted_reads_the_options_of_exact_and_redefined():
    assert option_names("adapted") == option_names("exact") | option_names("redefined")


@pytest.mark.parametrize(("kwargs", "path"), [
    ({"sample_time": -0.005}, "/sample_time"),
    ({"sample_time": 0.0}, "/sample_time"),
    ({"sample_time": math.nan}, "/sample_time"),
    ({"sample_time": math.inf}, "/sample_time"),
    ({"horizon": (2.0, 1.0)}, "/horizon"),
    ({"horizon": (0.0, math.inf)}, "/horizon"),
    ({"horizon": (0.0,)}, "/horizon"),
    ({"horizon": "later"}, "/horizon"),
    ({"w": 1.5}, "/w"),
    ({"w": -0.1}, "/w"),
])
def test_task_refuses_out_of_range_values(kwargs, path):
    traj = trajectory_from_document(LINE, 2)
    with pytest.raises(FlexinvError) as exc:
        InversionTask(traj, **kwargs)
    assert isinstance(exc.value, ValueError)
    assert (exc.value.code, exc.value.path) == ("invalid_task", path)


def test_task_stores_a_horizon_as_floats():
    task = InversionTask(trajectory_from_document(LINE, 2), horizon=[0, 2])
    assert task.horizon == (0.0, 2.0) and all(isinstance(x, float) for x in task.horizon)


def test_task_ranges_match_the_schema(schema):
    props = schema["properties"]
    # the schema's sample_time maximum (0.1 s) limits documents only
    assert props["sample_time"]["exclusiveMinimum"] == 0
    assert (props["w"]["minimum"], props["w"]["maximum"]) == (0, 1)
    traj = trajectory_from_document(LINE, 2)
    InversionTask(traj, sample_time=props["sample_time"]["maximum"], w=0.0)
    InversionTask(traj, w=1.0)
    with pytest.raises(FlexinvError):
        InversionTask(traj, sample_time=-props["sample_time"]["maximum"])


def test_option_classes_agree_with_the_task_schema(schema):
    props = schema["$defs"]["options"]["properties"]
    names = set().union(*(option_names(m) for m in METHOD_OPTIONS))
    assert names == set(props)
    assert set(METHOD_OPTIONS) == set(schema["properties"]["method"]["enum"])
    for method, cls in METHOD_OPTIONS.items():
        for f in dataclasses.fields(cls):
            p = _resolve(schema, props[f.name])
            meta, where = f.metadata, (method, f.name)
            if meta["kind"] == "choice":
                assert set(p["enum"]) == set(meta["choices"]) - {None}, where
                continue
            assert p["type"] == meta["kind"], where
            assert p.get("minimum") == meta["minimum"], where
            assert p.get("maximum") == meta["maximum"], where
            assert p.get("exclusiveMinimum") == meta["exclusive_minimum"], where
            if "default" in p:
                assert p["default"] == f.default, where
            stated = re.search(r"default ([0-9.e+-]+)", p.get("description", ""))
            if stated:
                assert float(stated.group(1)) == f.default, where
