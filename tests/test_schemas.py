"""Schemas and codec (flexinv.schemas): validation errors, defaults, ids, arrays, results, JSON."""

from __future__ import annotations

import base64
import copy
import json
import math
import struct
from importlib import resources

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from jsonschema import Draft202012Validator

from flexinv.schemas import ids, json_io, validation
from flexinv.schemas.errors import ERROR_CODES, FlexinvError
from flexinv.solvers.result import InversionResult, decode_result, encode_result

ROBOT, CART = "flexible_parallel_robot", "cart_flexible_beam"

BRIEF_EXAMPLE = {
    "schema": "flexinv.task/1",
    "model": {"name": ROBOT, "parameters": {}},
    "method": "rigid",
    "w": 0.9625,
    "trajectory": {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35],
                   "t_start": 1.0, "duration": 0.5, "profile": "poly7"},
    "horizon": [0.0, 2.0],
    "sample_time": 0.0005,
    "options": {},
}

ROBOT_TRAJECTORIES = {
    "line": {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35], "t_start": 1.0,
             "duration": 0.5},
    "arc": {"kind": "arc", "center": [0.1, -0.45], "radius": 0.1, "angle_start": 0.0,
            "angle_end": 3.14159, "t_start": 0.5, "duration": 1.0, "profile": "quintic"},
    "circle": {"kind": "circle", "center": [0.1, -0.45], "radius": 0.05, "angle_start": -1.0,
               "t_start": 0.5, "duration": 2.0, "turns": 2},
    "rest": {"kind": "rest", "position": [0.1, -0.5]},
    "sequence": {"kind": "sequence", "start": [0.0, -0.55], "t_start": 0.2, "segments": [
        {"kind": "line", "end": [0.2, -0.55], "duration": 0.4},
        {"kind": "rest", "duration": 0.1},
        {"kind": "arc", "center": [0.2, -0.45], "angle_end": 1.57, "duration": 0.5,
         "profile": "quintic"},
    ]},
    "samples": {"kind": "samples", "t": [0.0, 0.001, 0.002, 0.003, 0.004, 0.005],
                "r": [[0.0, -0.55], [0.0001, -0.55], [0.0002, -0.55], [0.0003, -0.55],
                      [0.0004, -0.55], [0.0005, -0.55]]},
    "waypoints": {"kind": "waypoints", "times": [0.0, 0.5, 1.0],
                  "positions": [[0.0, -0.55], [0.1, -0.5], [0.2, -0.35]],
                  "v_max": 1.0, "a_max": [10.0, 8.0]},
}

CART_TRAJECTORIES = {
    "line": {"kind": "line", "start": [0.0], "end": [0.1], "t_start": 0.5, "duration": 0.3},
    "rest": {"kind": "rest", "position": [0.05]},
    "sequence": {"kind": "sequence", "start": [0.0], "t_start": 0.0, "segments": [
        {"kind": "line", "end": [0.1], "duration": 0.3, "profile": "poly7"},
        {"kind": "rest", "duration": 0.2},
        {"kind": "line", "end": [0.0], "duration": 0.3},
    ]},
    "samples": {"kind": "samples", "t": [0, 1, 2, 3, 4, 5],
                "r": [[0.0], [0.02], [0.04], [0.06], [0.08], [0.1]]},
    "waypoints": {"kind": "waypoints", "times": [0.0, 1.0], "positions": [[0.0], [0.1]],
                  "v_max": [0.5], "a_max": 4.0},
}


def task_of(trajectory: dict, model: str = ROBOT, **extra) -> dict:
    doc = {"schema": "flexinv.task/1", "model": {"name": model}, "method": "rigid",
           "trajectory": copy.deepcopy(trajectory)}
    doc.update(extra)
    return doc


def base_task() -> dict:
    return copy.deepcopy(BRIEF_EXAMPLE)


def reject(doc, name: str = "task") -> FlexinvError:
    with pytest.raises(FlexinvError) as info:
        validation.validate(doc, name)
    assert info.value.code == "invalid_task"
    return info.value


# ------------------------------------------------------------------ the schema files

@pytest.mark.parametrize("name", validation.SCHEMA_NAMES)
def test_schema_files_are_draft_2020_12_with_versioned_ids(name):
    schema = validation.load_schema(name)
    Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["$id"] == f"https://flexinv.dev/schemas/{name}/1"


def _object_schemas(node, where=""):
    if isinstance(node, dict):
        if node.get("type") == "object" and "properties" in node:
            yield where, node
        for key, value in node.items():
            yield from _object_schemas(value, f"{where}/{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _object_schemas(value, f"{where}/{i}")


@pytest.mark.parametrize("name", validation.SCHEMA_NAMES)
def test_every_object_with_fields_rejects_unknown_keys(name):
    for where, node in _object_schemas(validation.load_schema(name)):
        dispatcher = set(node["properties"]) == {"kind"} and "allOf" in node
        if dispatcher or "/if" in where:  # kind dispatchers: each branch is closed
            continue
        assert node.get("additionalProperties") is False, where


def test_schema_files_ship_as_package_data():
    files = {p.name for p in resources.files("flexinv.schemas").iterdir()}
    assert {f"{n}.schema.json" for n in validation.SCHEMA_NAMES} <= files


def test_load_schema_returns_a_copy_and_rejects_unknown_names():
    schema = validation.load_schema("task")
    schema["properties"].clear()
    assert "trajectory" in validation.load_schema("task")["properties"]
    validation.validate(base_task(), "task")
    with pytest.raises(ValueError, match="unknown schema"):
        validation.load_schema("setpoint_v9")
    with pytest.raises(ValueError, match="unknown schema"):
        validation.validate({}, "nope")


def test_schema_defaults_agree_with_the_codec():
    props = validation.load_schema("task")["properties"]
    assert props["horizon"]["default"] == validation.TASK_DEFAULTS["horizon"]
    assert props["sample_time"]["default"] == validation.TASK_DEFAULTS["sample_time"]
    defs = validation.load_schema("task")["$defs"]
    assert defs["options"]["default"] == validation.TASK_DEFAULTS["options"]
    assert defs["profile"]["default"] == validation.DEFAULT_PROFILE
    assert defs["circle"]["properties"]["turns"]["default"] == 1
    assert defs["t_start"]["default"] == validation.DEFAULT_T_START


def test_error_schema_codes_are_the_error_codes():
    enum = validation.load_schema("error")["properties"]["error"]["properties"]["code"]["enum"]
    assert enum == list(ERROR_CODES)


@pytest.mark.parametrize("code", list(ERROR_CODES))
def test_error_documents_validate(code):
    validation.validate(FlexinvError(code, "what happened", "/trajectory/end").to_document(),
                        "error")
    doc = FlexinvError(code, "m", "", {"t": 0.5, "limit": "current"}).to_document()
    validation.validate(doc, "error")


def test_error_document_violations():
    err = reject({"error": {"code": "oops", "message": "m", "path": ""}}, "error")
    assert err.path == "/error/code" and "error document" in err.message and "oops" in err.message
    err = reject({"error": {"code": "busy", "message": "m"}}, "error")
    assert err.path == "/error/path"
    err = reject({"error": {"code": "busy", "message": "m", "path": "", "x": 1}}, "error")
    assert err.path == "/error/x"


# ------------------------------------------------------------------ valid tasks

def test_the_brief_example_is_valid():
    validation.validate(BRIEF_EXAMPLE, "task")


@pytest.mark.parametrize("kind", sorted(ROBOT_TRAJECTORIES))
def test_every_kind_is_valid_for_the_robot(kind):
    validation.validate(task_of(ROBOT_TRAJECTORIES[kind]), "task")


@pytest.mark.parametrize("kind", sorted(CART_TRAJECTORIES))
def test_every_kind_is_valid_for_the_cart(kind):
    validation.validate(task_of(CART_TRAJECTORIES[kind], CART), "task")


@pytest.mark.parametrize("method", ["rigid", "redefined", "exact", "adapted", "optimal"])
def test_every_method_with_w(method):
    validation.validate(task_of(CART_TRAJECTORIES["line"], CART, method=method, w=0.5), "task")


def test_optional_fields_name_meta_parameters_options_horizon():
    doc = task_of(ROBOT_TRAJECTORIES["line"], name="pick 3", meta={"operator": "kl", "run": 7,
                                                                    "nested": {"a": [1, None]}},
                  horizon="auto", sample_time=0.1)
    doc["model"]["parameters"] = {"EI": 11.5, "x_gauges": [0.1, 0.4], "kF1": 30}
    doc["options"] = {"timeout": 30, "backend": "casadi", "scheme": "radau", "degree": 3,
                      "intervals": 2000, "tol": 1e-8, "max_iter": 50, "tail_tol": 1e-6,
                      "rootfinder": "newton", "integrator": "dop853", "rtol": 1e-8,
                      "atol": 1e-10, "max_step": 1e-3}
    validation.validate(doc, "task")
    validation.validate(task_of(ROBOT_TRAJECTORIES["line"], horizon=[-1.0, 3]), "task")


# ------------------------------------------------------------------ violations

def _set(path, value):
    def mutate(doc):
        *parents, last = path
        node = doc
        for p in parents:
            node = node[p]
        node[last] = value
    return mutate


def _drop(path):
    def mutate(doc):
        *parents, last = path
        node = doc
        for p in parents:
            node = node[p]
        del node[last]
    return mutate


# (id, mutation of the brief example, expected path, words the message must contain)
VIOLATIONS = [
    ("unknown top-level key", _set(["id"], "abc"), "/id", ["unknown field", "id"]),
    ("unknown trajectory key", _set(["trajectory", "speed"], 1), "/trajectory/speed",
     ["speed", "allowed"]),
    ("unknown option", _set(["options", "threads"], 4), "/options/threads", ["threads"]),
    ("unknown model key", _set(["model", "version"], 2), "/model/version", ["version"]),
    ("wrong method", _set(["method"], "inverse"), "/method", ["inverse", "rigid"]),
    ("w out of range high", _set(["w"], 1.5), "/w", ["1.5", "<= 1"]),
    ("w out of range low", _set(["w"], -0.1), "/w", ["-0.1", ">= 0"]),
    ("w not a number", _set(["w"], "high"), "/w", ["number", "high"]),
    ("negative duration", _set(["trajectory", "duration"], -0.5), "/trajectory/duration",
     ["-0.5", "> 0"]),
    ("zero duration", _set(["trajectory", "duration"], 0), "/trajectory/duration", ["> 0"]),
    ("sample_time zero", _set(["sample_time"], 0), "/sample_time", ["> 0"]),
    ("sample_time too large", _set(["sample_time"], 0.5), "/sample_time", ["0.5", "<= 0.1"]),
    ("sample_time string", _set(["sample_time"], "0.5ms"), "/sample_time", ["number", "0.5ms"]),
    ("horizon too short", _set(["horizon"], [0.0]), "/horizon", ["1 items", "at least 2"]),
    ("horizon too long", _set(["horizon"], [0.0, 1.0, 2.0]), "/horizon", ["3 items"]),
    ("horizon other string", _set(["horizon"], "later"), "/horizon", ["auto", "later"]),
    ("horizon backwards", _set(["horizon"], [2.0, 1.0]), "/horizon/1", ["greater"]),
    ("horizon entries", _set(["horizon"], [0.0, "end"]), "/horizon/1", ["number", "end"]),
    ("schema version", _set(["schema"], "flexinv.task/2"), "/schema", ["flexinv.task/1"]),
    ("schema missing", _drop(["schema"]), "/schema", ["required"]),
    ("trajectory missing", _drop(["trajectory"]), "/trajectory", ["required"]),
    ("method missing", _drop(["method"]), "/method", ["required"]),
    ("model name missing", _drop(["model", "name"]), "/model/name", ["required"]),
    ("model name pattern", _set(["model", "name"], "Robot-2"), "/model/name", ["Robot-2"]),
    ("parameter string", _set(["model", "parameters", "EI"], "stiff"),
     "/model/parameters/EI", ["number", "stiff"]),
    ("parameter array of strings", _set(["model", "parameters", "x_gauges"], ["a"]),
     "/model/parameters/x_gauges/0", ["number"]),
    ("parameter name", _set(["model", "parameters", "E I"], 1.0),
     "/model/parameters/E I", ["E I"]),
    ("unknown kind", _set(["trajectory", "kind"], "spline"), "/trajectory/kind",
     ["spline", "line"]),
    ("kind missing", _drop(["trajectory", "kind"]), "/trajectory/kind", ["required"]),
    ("kind not a string", _set(["trajectory", "kind"], ["line"]), "/trajectory/kind",
     ["line"]),
    ("kind an object", _set(["trajectory", "kind"], {"samples": 1}), "/trajectory/kind", []),
    ("end missing", _drop(["trajectory", "end"]), "/trajectory/end", ["required", "line"]),
    ("end wrong type", _set(["trajectory", "end"], "there"), "/trajectory/end", ["array"]),
    ("end 3-D", _set(["trajectory", "end"], [0.0, 0.0, 0.0]), "/trajectory/end",
     ["3 items", "at most 2"]),
    ("end width differs", _set(["trajectory", "end"], [0.1]), "/trajectory/end",
     ["1 coordinates", "start has 2"]),
    ("bad profile", _set(["trajectory", "profile"], "cubic"), "/trajectory/profile",
     ["cubic", "poly7"]),
    ("NaN t_start", _set(["trajectory", "t_start"], float("nan")), "/trajectory/t_start",
     ["nan", "finite"]),
    ("infinite end", _set(["trajectory", "end"], [0.0, math.inf]), "/trajectory/end/1",
     ["finite"]),
    ("boolean duration", _set(["trajectory", "duration"], True), "/trajectory/duration",
     ["number", "true"]),
    ("degree too high", _set(["options", "degree"], 10), "/options/degree", ["10", "<= 9"]),
    ("degree not integer", _set(["options", "degree"], 2.5), "/options/degree", ["integer"]),
    ("intervals too few", _set(["options", "intervals"], 5), "/options/intervals", [">= 10"]),
    ("timeout zero", _set(["options", "timeout"], 0), "/options/timeout", ["> 0"]),
    ("backend", _set(["options", "backend"], "acados"), "/options/backend", ["acados"]),
    ("max_iter zero", _set(["options", "max_iter"], 0), "/options/max_iter", [">= 1"]),
    ("options not an object", _set(["options"], []), "/options", ["object"]),
    ("meta too many keys", _set(["meta"], {f"k{i}": i for i in range(65)}), "/meta",
     ["65 fields", "64"]),
    ("name not a string", _set(["name"], 5), "/name", ["string"]),
    ("name too long", _set(["name"], "x" * 300), "/name", ["300 characters"]),
]


@pytest.mark.parametrize("mutate,path,words", [v[1:] for v in VIOLATIONS],
                         ids=[v[0] for v in VIOLATIONS])
def test_violations_name_the_field_and_value(mutate, path, words):
    doc = base_task()
    mutate(doc)
    err = reject(doc)
    assert err.path == path, err.message
    assert err.message.startswith("task field " + path), err.message
    for word in words:
        assert word in err.message, (word, err.message)
    assert err.to_document()["error"]["path"] == path


@pytest.mark.parametrize("method", ["redefined", "adapted"])
def test_w_is_required_for_redefined_and_adapted(method):
    doc = base_task()
    doc["method"] = method
    validation.validate(doc, "task")
    del doc["w"]
    err = reject(doc)
    assert err.path == "/w"
    assert method in err.message and "w" in err.message


@pytest.mark.parametrize("method", ["rigid", "exact", "optimal"])
def test_w_is_optional_for_other_methods(method):
    doc = base_task()
    doc["method"] = method
    del doc["w"]
    validation.validate(doc, "task")


BRANCH_VIOLATIONS = [
    # (trajectory, mutation of it, path under /trajectory, words)
    ("arc", _set(["radius"], 0), "/radius", ["> 0"]),
    ("arc", _set(["center"], [0.1]), "/center", ["at least 2"]),
    ("arc", _drop(["angle_end"]), "/angle_end", ["required", "arc"]),
    ("arc", _set(["end"], [0.0, 0.0]), "/end", ["unknown field", "angle_end"]),
    ("circle", _set(["turns"], 0), "/turns", ["> 0"]),
    ("circle", _set(["angle_end"], 1.0), "/angle_end", ["unknown field"]),
    ("rest", _set(["duration"], 1.0), "/duration", ["unknown field", "position"]),
    ("rest", _set(["position"], []), "/position", ["0 items"]),
    ("sequence", _set(["segments"], []), "/segments", ["0 items", "at least 1"]),
    ("sequence", _set(["segments", 0, "start"], [0, 0]), "/segments/0/start",
     ["unknown field"]),
    ("sequence", _set(["segments", 1, "kind"], "circle"), "/segments/1/kind",
     ["circle", "rest"]),
    ("sequence", _set(["segments", 1, "duration"], -1), "/segments/1/duration", ["> 0"]),
    ("sequence", _drop(["segments", 2, "center"]), "/segments/2/center", ["required"]),
    ("sequence", _set(["segments", 0, "end"], [0.2]), "/segments/0/end", ["1 coordinates"]),
    ("sequence", _set(["segments"], [{"kind": "line", "end": [0, 0], "duration": 1}] * 1001),
     "/segments", ["1001 items", "at most 1000"]),
    ("samples", _set(["t"], [0.0]), "/t", ["at least 6"]),
    ("samples", _set(["t"], [0.0, 0.001, 0.001, 0.003, 0.004, 0.005]), "/t/2",
     ["strictly increasing"]),
    ("samples", _set(["r"], [[0.0, 0.0]] * 7), "/r", ["7 rows", "6 times"]),
    ("samples", _set(["r", 1], [0.0]), "/r/1", ["1 coordinates"]),
    ("samples", _set(["r", 1, 0], "x"), "/r/1/0", ["number"]),
    ("waypoints", _set(["positions"], [[0.0, 0.0], [0.1, 0.1]]), "/positions", ["2 positions"]),
    ("waypoints", _set(["times"], [0.0, 1.0, 0.5]), "/times/2", ["strictly increasing"]),
    ("waypoints", _set(["v_max"], [1.0]), "/v_max", ["1 entries"]),
    ("waypoints", _set(["a_max"], -1.0), "/a_max", ["> 0"]),
    ("waypoints", _set(["a_max"], [1.0, 0.0]), "/a_max/1", ["> 0"]),
]


@pytest.mark.parametrize("kind,mutate,path,words", BRANCH_VIOLATIONS,
                         ids=[f"{v[0]}{v[2]}" for v in BRANCH_VIOLATIONS])
def test_errors_come_from_the_branch_of_the_kind(kind, mutate, path, words):
    doc = task_of(ROBOT_TRAJECTORIES[kind])
    mutate(doc["trajectory"])
    err = reject(doc)
    assert err.path == "/trajectory" + path, err.message
    assert "under any of the given schemas" not in err.message
    for word in words:
        assert word in err.message, (word, err.message)


def test_arc_segment_needs_a_planar_start():
    traj = copy.deepcopy(CART_TRAJECTORIES["sequence"])
    traj["segments"].append({"kind": "arc", "center": [0.0, 0.0], "angle_end": 1.0,
                             "duration": 1.0})
    assert reject(task_of(traj, CART)).path == "/trajectory/segments/3"


@pytest.mark.parametrize("doc", [None, [], "task", 3, [BRIEF_EXAMPLE]])
def test_non_object_task(doc):
    err = reject(doc)
    assert err.path == "" and "object" in err.message


def test_messages_stay_short_for_long_values():
    n = 5000
    doc = task_of({"kind": "samples", "t": [0.001 * i for i in range(n)],
                   "r": [[0.0, 0.0]] * n})
    validation.validate(doc, "task")  # the fast path of long arrays accepts it
    doc["trajectory"]["r"][4321] = [0.0, "x"]
    err = reject(doc)
    assert err.path == "/trajectory/r/4321/1"
    doc["trajectory"]["r"][4321] = [0.0, 0.0, 0.0]
    assert reject(doc).path == "/trajectory/r/4321"
    doc["trajectory"]["r"][4321] = [0.0, 0.0]
    doc["trajectory"]["t"][17] = True
    assert reject(doc).path == "/trajectory/t/17"
    doc["trajectory"]["t"][17] = 0.017
    doc["trajectory"]["t"] = doc["trajectory"]["t"] + [9.0]
    err = reject(doc)
    assert err.path == "/trajectory/r" and len(err.message) < 300
    doc["trajectory"]["t"] = "soon"
    assert len(reject(doc).message) < 300


def test_samples_length_limit():
    n = 1_000_001
    doc = task_of({"kind": "samples", "t": [0.0] * n, "r": [[0.0]] * 3})
    err = reject(doc)
    assert err.path == "/trajectory/t" and "1000001" in err.message


def test_validate_rejects_deep_python_documents_without_recursion_error():
    doc = base_task()
    deep: list = []
    node = deep
    for _ in range(100_000):
        node.append([])
        node = node[0]
    doc["meta"] = {"deep": deep}
    err = reject(doc)
    assert "deeper" in err.message


# ------------------------------------------------------------------ normalize_task

def test_normalize_fills_defaults_and_does_not_mutate():
    doc = task_of(ROBOT_TRAJECTORIES["line"])
    before = copy.deepcopy(doc)
    out = validation.normalize_task(doc)
    assert doc == before
    assert out["horizon"] == "auto"
    assert out["sample_time"] == 0.0005
    assert out["options"] == {}
    assert out["model"]["parameters"] == {}
    assert out["trajectory"]["profile"] == "poly7"
    assert out["trajectory"]["t_start"] == 1.0  # given, kept
    del doc["trajectory"]["t_start"]
    before = copy.deepcopy(doc)
    out = validation.normalize_task(doc)
    assert doc == before and out["trajectory"]["t_start"] == 0.0
    out["trajectory"]["start"][0] = 99.0
    out["options"]["tol"] = 1.0
    assert doc == before
    assert validation.normalize_task(doc)["options"] == {}  # defaults are not shared


def test_normalize_keeps_given_values_and_is_idempotent():
    doc = base_task()
    doc["horizon"] = [0.5, 3.0]
    doc["sample_time"] = 0.001
    doc["trajectory"]["profile"] = "quintic"
    doc["options"] = {"tol": 1e-6}
    out = validation.normalize_task(doc)
    assert out == doc
    assert out is not doc
    assert validation.normalize_task(out) == out


def test_normalize_fills_profiles_of_segments_and_turns():
    seq = validation.normalize_task(task_of(ROBOT_TRAJECTORIES["sequence"]))["trajectory"]
    assert [s.get("profile") for s in seq["segments"]] == ["poly7", None, "quintic"]
    circle = validation.normalize_task(task_of({**ROBOT_TRAJECTORIES["circle"], "turns": 1}))
    assert circle["trajectory"]["turns"] == 1
    circle = dict(ROBOT_TRAJECTORIES["circle"])
    del circle["turns"]
    out = validation.normalize_task(task_of(circle))["trajectory"]
    assert out["turns"] == 1 and out["profile"] == "poly7"
    rest = validation.normalize_task(task_of(ROBOT_TRAJECTORIES["rest"]))["trajectory"]
    assert "profile" not in rest


def test_normalize_rejects_invalid_tasks():
    doc = base_task()
    doc["trajectory"]["duration"] = -1
    with pytest.raises(FlexinvError) as info:
        validation.normalize_task(doc)
    assert info.value.path == "/trajectory/duration"


# ------------------------------------------------------------------ ids and canonical JSON

PARAMS = {"m_s": 1.5, "l": 0.5, "EI": 4.0, "x_gauges": [0.1]}


def _reversed(obj):
    if isinstance(obj, dict):
        return {k: _reversed(obj[k]) for k in reversed(list(obj))}
    if isinstance(obj, list):
        return [_reversed(v) for v in obj]
    return obj


def test_canonical_json_bytes():
    assert json_io.canonical_json({"b": [1, 2.5, "é"], "a": {"d": None, "c": True}}) == \
        b'{"a":{"c":true,"d":null},"b":[1,2.5,"\\u00e9"]}'
    assert json_io.canonical_json({"x": 0.1}) == b'{"x":0.1}'
    assert json_io.canonical_json(np.array([1.0, 2.0])) == b"[1.0,2.0]"
    with pytest.raises(FlexinvError):
        json_io.canonical_json({"x": float("nan")})


def test_result_id_is_hex_sha256_and_stable_under_key_order():
    task = task_of(CART_TRAJECTORIES["sequence"], CART, options={"tol": 1e-8, "degree": 3})
    rid = ids.result_id(task, PARAMS, "0.1.0")
    assert len(rid) == 64 and int(rid, 16) >= 0 and rid == rid.lower()
    assert ids.result_id(_reversed(task), _reversed(PARAMS), "0.1.0") == rid
    assert ids.result_id(validation.normalize_task(task), dict(PARAMS), "0.1.0") == rid


def test_result_id_ignores_number_spelling_and_numpy():
    task = task_of(CART_TRAJECTORIES["line"], CART)
    rid = ids.result_id(task, PARAMS, "1")
    spelled = copy.deepcopy(task)
    spelled["trajectory"]["start"] = [0]  # 0 and 0.0 are the same number
    assert ids.result_id(spelled, PARAMS, "1") == rid
    omitted = copy.deepcopy(task)
    del omitted["trajectory"]["t_start"]
    explicit = copy.deepcopy(task)
    explicit["trajectory"]["t_start"] = 0.0
    assert ids.result_id(omitted, PARAMS, "1") == ids.result_id(explicit, PARAMS, "1")
    zero, minus_zero = copy.deepcopy(task), copy.deepcopy(task)
    zero["trajectory"]["t_start"], minus_zero["trajectory"]["t_start"] = 0.0, -0.0
    assert ids.result_id(zero, PARAMS, "1") == ids.result_id(minus_zero, PARAMS, "1")
    numpy_params = {"m_s": np.float64(1.5), "l": 0.5, "EI": 4, "x_gauges": np.array([0.1])}
    assert ids.result_id(task, numpy_params, "1") == rid


def test_result_id_changes_with_parameters_task_and_solver():
    task = task_of(CART_TRAJECTORIES["line"], CART)
    rid = ids.result_id(task, PARAMS, "1")
    assert ids.result_id(task, {**PARAMS, "EI": 4.000001}, "1") != rid
    assert ids.result_id(task, {**PARAMS, "x_gauges": [0.1, 0.2]}, "1") != rid
    assert ids.result_id(task, {**PARAMS, "m_tip": 0.3}, "1") != rid
    assert ids.result_id(task, PARAMS, "2") != rid
    other = copy.deepcopy(task)
    other["trajectory"]["duration"] = 0.30000000000000004
    assert ids.result_id(other, PARAMS, "1") != rid
    assert ids.result_id({**task, "name": "label"}, PARAMS, "1") != rid
    assert ids.result_id({**task, "sample_time": 0.001}, PARAMS, "1") != rid


def test_result_id_rejects_bad_task_and_non_finite_parameters():
    with pytest.raises(FlexinvError) as info:
        ids.result_id({**base_task(), "method": "magic"}, PARAMS, "1")
    assert info.value.path == "/method"
    with pytest.raises(FlexinvError) as info:
        ids.result_id(base_task(), {"EI": float("inf")}, "1")
    assert info.value.path == "/model/parameters/EI"


@settings(max_examples=50, deadline=None)
@given(start=st.floats(-1, 1), end=st.floats(-1, 1), t0=st.floats(0, 10),
       duration=st.floats(1e-3, 10), sample_time=st.floats(1e-5, 0.1))
def test_result_id_property(start, end, t0, duration, sample_time):
    task = task_of({"kind": "line", "start": [start], "end": [end], "t_start": t0,
                    "duration": duration}, CART, sample_time=sample_time)
    out = validation.normalize_task(task)
    assert validation.normalize_task(out) == out
    rid = ids.result_id(task, PARAMS, "v")
    assert ids.result_id(_reversed(out), PARAMS, "v") == rid
    assert ids.result_id(json.loads(json.dumps(task)), PARAMS, "v") == rid


# ------------------------------------------------------------------ arrays

def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


@settings(max_examples=200, deadline=None)
@given(hnp.arrays(np.float64,
                  st.one_of(st.tuples(st.integers(0, 40)),
                            st.tuples(st.integers(0, 40), st.integers(0, 6))),
                  elements=st.floats(allow_nan=True, allow_infinity=True, width=64)))
def test_array_round_trip_is_bit_exact(a):
    doc = json_io.encode_array(a)
    assert doc["dtype"] == "float64" and doc["shape"] == list(a.shape)
    back = json_io.decode_array(json.loads(json.dumps(doc)))
    assert back.dtype == np.float64 and back.shape == a.shape
    assert _bits(back) == _bits(a)
    back[...] = 0.0  # writable, and not a view of anything shared


def test_array_encoding_is_little_endian_row_major():
    doc = json_io.encode_array(np.array([[1.0, 2.0], [3.0, -0.0]]))
    assert base64.b64decode(doc["base64"]) == struct.pack("<4d", 1.0, 2.0, 3.0, -0.0)
    big = np.array([[1.0, 2.0], [3.0, 4.0]], dtype=">f8")
    transposed = np.array([[1.0, 3.0], [2.0, 4.0]]).T  # Fortran-ordered view
    assert json_io.encode_array(big) == json_io.encode_array(transposed)
    assert json_io.encode_array(np.array([1, 2], dtype=np.int32))["base64"] == \
        json_io.encode_array(np.array([1.0, 2.0]))["base64"]
    assert json_io.encode_array(np.zeros((0, 3))) == {"dtype": "float64", "shape": [0, 3],
                                                     "base64": ""}
    with pytest.raises(FlexinvError):
        json_io.encode_array(np.array([1 + 2j]))


GOOD = json_io.encode_array(np.arange(6.0).reshape(3, 2))

BAD_ARRAYS = [
    ({**GOOD, "dtype": "float32"}, "/dtype", "float32"),
    ({**GOOD, "shape": [3, 3]}, "/base64", "72"),
    ({**GOOD, "shape": [2, 2]}, "/base64", "48 bytes"),
    ({**GOOD, "shape": [3, -2]}, "/shape", "non-negative"),
    ({**GOOD, "shape": [True, 6]}, "/shape", "integers"),
    ({**GOOD, "shape": "3x2"}, "/shape", "3x2"),
    ({**GOOD, "base64": GOOD["base64"][:-1] + "!"}, "/base64", "base64"),
    ({**GOOD, "base64": GOOD["base64"][:-2]}, "/base64", "base64"),
    ({**GOOD, "base64": 17}, "/base64", "string"),
    ({"dtype": "float64", "shape": [3, 2]}, "", "base64"),
    ({**GOOD, "order": "C"}, "", "order"),
    ([1.0, 2.0], "", "object"),
]


@pytest.mark.parametrize("doc,path,word", BAD_ARRAYS)
def test_decode_array_rejects(doc, path, word):
    with pytest.raises(FlexinvError) as info:
        json_io.decode_array(doc, path="/signals/q")
    assert info.value.code == "invalid_task"
    assert info.value.path == "/signals/q" + path
    assert word in info.value.message


# ------------------------------------------------------------------ results

def _result(n: int = 6, n_c: int = 2) -> InversionResult:
    rng = np.random.default_rng(7)
    t = np.arange(n) * 0.0005
    return InversionResult(
        success=True, status=0, message="converged", method="exact", t=t,
        q=rng.normal(size=(n, 5)), qd=rng.normal(size=(n, 5)), qdd=rng.normal(size=(n, 5)),
        u=rng.normal(size=(n, 2)), lam=rng.normal(size=(n, n_c)), r=rng.normal(size=(n, 2)),
        r_desired=rng.normal(size=(n, 2)),
        names={"q": ["s1", "s2", "a1", "a2", "qe"], "u": ["i1", "i2"], "r": ["x", "y"],
               "actuated": ["s1", "s2"], "lambda": [f"lam{i}" for i in range(n_c)]},
        diagnostics={"w": np.float64(0.9625), "iterations": np.int64(4),
                     "eigenvalues": np.array([-3.0 + 40.0j, -3.0 - 40.0j]),
                     "residual": float("nan"), "margin": np.inf, "window": (0.0, 2.0),
                     "converged": np.bool_(True), "nested": {1: [np.float32(0.5)]}},
    )


def _assert_same(a: InversionResult, b: InversionResult) -> None:
    for key in validation.SIGNAL_NAMES:
        assert _bits(a.signals()[key]) == _bits(b.signals()[key]), key
        assert a.signals()[key].shape == b.signals()[key].shape, key
    assert (a.success, a.status, a.message, a.method) == (b.success, b.status, b.message,
                                                          b.method)
    assert a.names == b.names


def test_result_round_trip_and_document_validates():
    res = _result()
    task = base_task()
    rid = ids.result_id(task, {"EI": 12.0}, "0.1.0")
    doc = encode_result(res, task, rid)
    validation.validate(doc, "result")
    Draft202012Validator(validation.load_schema("result"),
                         registry=validation._registry()).validate(doc)
    assert doc["schema"] == "flexinv.result/1" and doc["id"] == rid
    assert doc["task"] == validation.normalize_task(task)
    assert doc["signals"]["t"]["shape"] == [6] and doc["signals"]["lambda"]["shape"] == [6, 2]
    assert list(doc["signals"]) == list(validation.SIGNAL_NAMES)
    diag = doc["diagnostics"]
    assert diag == {"w": 0.9625, "iterations": 4, "eigenvalues": [[-3.0, 40.0], [-3.0, -40.0]],
                    "residual": None, "margin": None, "window": [0.0, 2.0],
                    "converged": True, "nested": {"1": [0.5]}}
    wire = json_io.loads(json_io.dumps(doc))
    back = decode_result(wire)
    _assert_same(res, back)
    assert _bits(back.lam) == _bits(res.lam)
    assert back.diagnostics == diag


def test_result_round_trip_with_no_samples_and_no_multipliers():
    res = _result(n=0, n_c=0)
    doc = encode_result(res, task_of(CART_TRAJECTORIES["rest"], CART), "0" * 64)
    assert doc["signals"]["lambda"] == {"dtype": "float64", "shape": [0, 0], "base64": ""}
    back = decode_result(json_io.loads(json_io.dumps(doc)))
    _assert_same(res, back)
    assert back.n_samples == 0


def test_encode_result_rejects_inconsistent_results():
    res = _result()
    with pytest.raises(FlexinvError) as info:
        encode_result(res, base_task(), "XYZ")
    assert info.value.path == "/id"
    res.u = res.u[:-1]
    with pytest.raises(FlexinvError) as info:
        encode_result(res, base_task(), "a" * 64)
    assert info.value.path == "/signals/u/shape/0" and "result document" in info.value.message
    res = _result()
    res.r = res.r[:, :1]
    with pytest.raises(FlexinvError) as info:
        encode_result(res, base_task(), "a" * 64)
    assert info.value.path == "/signals/r/shape/1"
    res = _result()
    res.t = res.t[:, None]
    with pytest.raises(FlexinvError) as info:
        encode_result(res, base_task(), "a" * 64)
    assert info.value.path == "/signals/t"
    with pytest.raises(FlexinvError) as info:
        encode_result(_result(), {**base_task(), "w": 3}, "a" * 64)
    assert info.value.path == "/w"


def test_result_document_violations():
    doc = encode_result(_result(), base_task(), "b" * 64)
    bad = copy.deepcopy(doc)
    bad["signals"]["q"]["dtype"] = "int32"
    err = reject(bad, "result")
    assert err.path == "/signals/q/dtype" and "result document" in err.message
    bad = copy.deepcopy(doc)
    bad["task"]["trajectory"]["duration"] = -1
    assert reject(bad, "result").path == "/task/trajectory/duration"
    bad = copy.deepcopy(doc)
    bad["signals"]["t"]["shape"] = [6, 1]
    assert reject(bad, "result").path == "/signals/t/shape"
    bad = copy.deepcopy(doc)
    del bad["signals"]["r_desired"]
    assert reject(bad, "result").path == "/signals/r_desired"
    bad = copy.deepcopy(doc)
    bad["names"]["lam"] = []
    assert reject(bad, "result").path == "/names/lam"
    bad = copy.deepcopy(doc)
    bad["id"] = "B" * 64
    assert reject(bad, "result").path == "/id"
    bad = copy.deepcopy(doc)
    bad["signals"]["q"]["base64"] = bad["signals"]["q"]["base64"][8:]  # shape fine, bytes not
    with pytest.raises(FlexinvError) as info:
        decode_result(bad)
    assert info.value.path == "/signals/q/base64"


# ------------------------------------------------------------------ loads / dumps

def test_loads_parses_objects_and_accepts_str_and_bom():
    text = json.dumps(BRIEF_EXAMPLE)
    assert json_io.loads(text.encode()) == BRIEF_EXAMPLE
    assert json_io.loads(text) == BRIEF_EXAMPLE
    assert json_io.loads(b"\xef\xbb\xbf" + text.encode()) == BRIEF_EXAMPLE
    assert json_io.loads(bytearray(b'{"a": "\xc3\xa9"}')) == {"a": "é"}


@pytest.mark.parametrize("data,word", [
    (b'{"name": "\xff\xfe"}', "UTF-8"),
    (b'{"a": NaN}', "NaN"),
    (b'{"a": Infinity}', "Infinity"),
    (b'{"a": [-Infinity]}', "-Infinity"),
    (b'{"a": 1e400}', "1e400"),
    (b'{"a": 1,}', "line 1"),
    (b'{"a": 1} x', "Extra data"),
    (b"", "line 1"),
    (b'{"a": 1, "a": 2}', "duplicate"),
    (b"[1, 2]", "object"),
    (b'"task"', "object"),
    (b'{"n": ' + b"9" * 5000 + b"}", "malformed"),
])
def test_loads_rejects_malformed(data, word):
    with pytest.raises(FlexinvError) as info:
        json_io.loads(data)
    assert info.value.code == "invalid_task"
    assert word in info.value.message, info.value.message


@pytest.mark.parametrize("data", [b"[" * 100_000, b'{"a":' * 100_000,
                                  b'{"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"])
def test_loads_rejects_deep_nesting_without_recursion_error(data):
    with pytest.raises(FlexinvError) as info:
        json_io.loads(data)
    assert info.value.code == "invalid_task" and "deep" in info.value.message


def test_loads_depth_limit_is_exact_and_ignores_strings():
    at_limit = b"[" * 63 + b"{}" + b"]" * 63
    assert json_io.loads(b'{"a": ' + b"[" * 63 + b"]" * 63 + b"}")["a"] == \
        json.loads(b"[" * 63 + b"]" * 63)
    with pytest.raises(FlexinvError):
        json_io.loads(b'{"a": ' + at_limit + b"}")
    assert json_io.loads(b'{"a": "' + b"[{" * 1000 + b'\\" ]"}') == {"a": "[{" * 1000 + '" ]'}
    with pytest.raises(FlexinvError):
        json_io.loads(b'{"a": [[[1]]]}', max_depth=3)
    assert json_io.loads(b'{"a": [[1]]}', max_depth=3) == {"a": [[1]]}


def test_loads_size_limit():
    data = json.dumps({"pad": "x" * 1000}).encode()
    assert json_io.loads(data, max_bytes=len(data))["pad"] == "x" * 1000
    with pytest.raises(FlexinvError) as info:
        json_io.loads(data, max_bytes=len(data) - 1)
    assert info.value.code == "too_large" and info.value.http_status == 413
    with pytest.raises(FlexinvError) as info:
        json_io.loads(b"[" * 10_000_000, max_bytes=1_000_000)
    assert info.value.code == "too_large"


def test_loads_rejects_non_text():
    with pytest.raises(FlexinvError):
        json_io.loads(123)  # type: ignore[arg-type]


def test_dumps():
    doc = {"b": 1, "a": [1.5, None, "é"], "n": np.float64(2.0), "v": np.arange(2.0)}
    data = json_io.dumps(doc)
    assert data == '{"b":1,"a":[1.5,null,"é"],"n":2.0,"v":[0.0,1.0]}'.encode()
    with pytest.raises(FlexinvError):
        json_io.dumps({"x": float("nan")})
    with pytest.raises(FlexinvError):
        json_io.dumps({"x": object()})


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**15, 10**15)
    | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner,
                                                                 max_size=4),
    max_leaves=20)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.text(max_size=5), json_values, max_size=5))
def test_dumps_loads_round_trip(doc):
    assert json_io.loads(json_io.dumps(doc)) == doc


def test_json_safe():
    assert json_io.json_safe({"a": (1, np.int8(2)), "b": {3}, "c": np.complex128(1 - 2j),
                            "d": np.array([[np.nan]]), "e": object}) == \
        {"a": [1, 2], "b": [3], "c": [1.0, -2.0], "d": [[None]], "e": str(object)}
    deep: list = []
    node = deep
    for _ in range(200):
        node.append([])
        node = node[0]
    json_io.dumps(json_io.json_safe(deep))


# ------------------------------------------------------------------ model files

MODELS = resources.files("flexinv.solvers") / "models"


def _model(name: str) -> dict:
    return json.loads((MODELS / f"{name}.json").read_text("utf-8"))


@pytest.mark.parametrize("name", [ROBOT, CART])
def test_shipped_model_files_validate(name):
    doc = _model(name)
    validation.validate(doc, "model")
    assert doc["name"] == name


def test_every_shipped_model_file_validates():
    names = sorted(p.name for p in MODELS.iterdir() if p.name.endswith(".json"))
    assert len(names) >= 2
    for name in names:
        validation.validate(json.loads((MODELS / name).read_text("utf-8")), "model")


@pytest.mark.parametrize("mutate,path", [
    (_set(["colour"], "red"), "/colour"),
    (_set(["limits", "torque"], 1.0), "/limits/torque"),
    (_drop(["limits", "current"]), "/limits/current"),
    (_set(["limits", "current"], 0), "/limits/current"),
    (_set(["limits", "stroke"], [1.0, -0.2]), "/limits/stroke"),
    (_set(["limits", "a1"], [0.1]), "/limits/a1"),
    (_set(["parameters", "EI"], "stiff"), "/parameters/EI"),
    (_set(["parameters", "x_gauges"], []), "/parameters/x_gauges"),
    (_set(["parameter_doc", "EI"], 3), "/parameter_doc/EI"),
    (_set(["units"], "imperial"), "/units"),
    (_drop(["name"]), "/name"),
    (_drop(["parameters"]), "/parameters"),
])
def test_model_file_violations(mutate, path):
    doc = _model(ROBOT)
    mutate(doc)
    err = reject(doc, "model")
    assert err.path == path
    assert err.message.startswith("model file field " + path), err.message


# ------------------------------------------------------------------ a full-size task

@pytest.mark.slow
def test_samples_at_the_size_limit_round_trip():
    n = 1_000_000
    t = (np.arange(n) * 0.0005).tolist()
    doc = task_of({"kind": "samples", "t": t, "r": np.zeros((n, 2)).tolist()})
    data = json_io.dumps(doc)
    assert len(data) < json_io.DEFAULT_MAX_BYTES
    back = json_io.loads(data)
    validation.validate(back, "task")
    assert ids.result_id(back, PARAMS, "1") == ids.result_id(doc, PARAMS, "1")


# ------------------------------------------------------------------ layout

def test_no_module_of_schemas_imports_the_solvers():
    """The documents layer sits below the numerics: not even a deferred or a type-checking
    import of flexinv.solvers (the result document lives with the result type)."""
    import ast
    from importlib import resources

    names = []
    for entry in resources.files("flexinv.schemas").iterdir():
        if not entry.name.endswith(".py"):
            continue
        for node in ast.walk(ast.parse(entry.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names += [(entry.name, a.name) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names.append((entry.name, "." * node.level + (node.module or "")))
    assert len({f for f, _ in names}) >= 5  # errors, ids, json_io, samples, validation
    assert not [(f, n) for f, n in names if n.startswith(("flexinv.solvers", ".."))]
    assert not [(f, n) for f, n in names if "codec" in n]
