"""Validation of flexinv documents against their JSON Schemas, and task defaults.

The JSON Schema files next to this module (``task``, ``result``, ``error``, ``model``,
draft 2020-12) are the language-neutral contract; :func:`validate` checks a document
against them with :mod:`jsonschema` and adds the few consistency rules a schema cannot
state (equal lengths, increasing times, finite numbers; listed in each schema's
``description``); :func:`normalize_task` fills the defaults in.

Every failure raises :class:`~flexinv.schemas.errors.FlexinvError` with code
``invalid_task``, a message that names the document, the field and the value, and
``path``, a JSON pointer to the field.
"""

from __future__ import annotations

import copy
import functools
import itertools
import json
import math
from collections.abc import Mapping
from importlib import resources
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError, best_match
from referencing import Registry, Resource

from .errors import FlexinvError
from .errors import field_error as _fail
from .errors import json_pointer as _pointer
from .errors import json_type as _json_type
from .errors import short_repr as _short
from .json_io import MAX_DEPTH, copy_json

__all__ = [
    "DEFAULT_PROFILE",
    "DEFAULT_T_START",
    "MODEL_OPTION_DEFAULTS",
    "RESULT_SCHEMA",
    "SCHEMA_NAMES",
    "OPTIONAL_SIGNAL_NAMES",
    "SIGNAL_NAMES",
    "TASK_DEFAULTS",
    "TASK_SCHEMA",
    "load_schema",
    "normalize_task",
    "validate",
]

#: Names accepted by :func:`load_schema` and :func:`validate`.
SCHEMA_NAMES: tuple[str, ...] = ("task", "result", "error", "model")
#: Value of the ``schema`` field of a task and of a result.
TASK_SCHEMA = "flexinv.task/1"
RESULT_SCHEMA = "flexinv.result/1"
#: Top-level defaults :func:`normalize_task` fills in (also stated in task.schema.json).
TASK_DEFAULTS: dict[str, Any] = {"horizon": "auto", "sample_time": 0.0005, "options": {}}
#: the defaults of a task's ``model.options`` (the linear elastic model)
MODEL_OPTION_DEFAULTS: dict[str, Any] = {"geometric_stiffening": False}
#: Default time-scaling profile of line, arc and circle primitives and segments.
DEFAULT_PROFILE = "poly7"
#: Default start time [s] of line, arc, circle and sequence trajectories.
DEFAULT_T_START = 0.0
#: Signals of a result document, in document order (``t`` has shape [N], the rest [N, k]).
SIGNAL_NAMES: tuple[str, ...] = ("t", "q", "qd", "qdd", "u", "lambda", "r", "r_desired")
#: signals a result document may carry besides :data:`SIGNAL_NAMES` (the drives' voltage
#: demand: absent in a failed result and in documents written before it existed)
OPTIONAL_SIGNAL_NAMES: tuple[str, ...] = ("voltage",)

_LABEL = {"task": "task", "result": "result document", "error": "error document",
          "model": "model file"}
_FLOAT_MAX = float(np.finfo(np.float64).max)
_PLAIN_NUMBERS = {int, float}


# --------------------------------------------------------------------------- schemas

def _check_name(name: str) -> None:
    if name not in SCHEMA_NAMES:
        raise ValueError(f"unknown schema {name!r}; expected one of {', '.join(SCHEMA_NAMES)}")


@functools.cache
def _schema(name: str) -> dict:
    text = resources.files(__package__).joinpath(f"{name}.schema.json").read_text("utf-8")
    return json.loads(text)


def load_schema(name: str) -> dict:
    """Return the JSON Schema ``name`` as shipped with the package.

    Parameters
    ----------
    name : str
        One of ``"task"``, ``"result"``, ``"error"``, ``"model"``.

    Returns
    -------
    dict
        A copy of the parsed schema (the file is read once and cached; mutating the copy
        does not affect validation).

    Raises
    ------
    ValueError
        If ``name`` is not a known schema.
    """
    _check_name(name)
    return copy.deepcopy(_schema(name))


@functools.cache
def _registry() -> Registry:
    resources_ = [(_schema(n)["$id"], Resource.from_contents(_schema(n))) for n in SCHEMA_NAMES]
    return Registry().with_resources(resources_)


@functools.cache
def _validator(name: str) -> Draft202012Validator:
    return Draft202012Validator(_schema(name), registry=_registry())


def _describe(err: ValidationError, label: str, prefix: str) -> FlexinvError:
    """Turn the chosen jsonschema error into a FlexinvError naming field and value."""
    path = prefix + _pointer(err.absolute_path)
    kind, bound, value = err.validator, err.validator_value, err.instance
    if "propertyNames" in err.relative_schema_path:  # value is the offending key
        return _fail(label, path + _pointer([value]),
                     f"name {_short(value)} is not allowed ({err.message})")
    if kind == "required":
        missing = next((p for p in bound if p not in value), bound[0])
        why = ""
        if label == "task" and missing == "w" and not err.absolute_path:
            why = f" (method {_short(value.get('method'))} needs the weight w in [0, 1])"
        elif missing != "kind" and isinstance(value, Mapping) and "kind" in value:
            why = f" (for kind {_short(value['kind'])})"
        return _fail(label, path + _pointer([missing]), f"is required but missing{why}")
    if kind == "additionalProperties":
        allowed = list(err.schema.get("properties", {}))
        extra = sorted(k for k in value if k not in allowed)
        first = extra[0] if extra else ""
        return _fail(label, path + _pointer([first]),
                     f"unknown field {_short(first)}; allowed here: {', '.join(allowed)}")
    if kind == "type":
        want = bound if isinstance(bound, str) else " or ".join(bound)
        return _fail(label, path,
                     f"must be of type {want}, got {_json_type(value)} {_short(value)}")
    if kind == "enum":
        return _fail(label, path, f"{_short(value)} is not one of "
                                  + ", ".join(_short(v) for v in bound))
    if kind == "const":
        return _fail(label, path, f"must be {_short(bound)}, got {_short(value)}")
    ops = {"minimum": ">=", "maximum": "<=", "exclusiveMinimum": ">", "exclusiveMaximum": "<"}
    if kind in ops:
        return _fail(label, path, f"{_short(value)} must be {ops[kind]} {bound}")
    if kind in ("minItems", "maxItems"):
        word = "at least" if kind == "minItems" else "at most"
        return _fail(label, path, f"has {len(value)} items, needs {word} {bound}: {_short(value)}")
    if kind in ("minLength", "maxLength"):
        word = "at least" if kind == "minLength" else "at most"
        return _fail(label, path, f"has {len(value)} characters, needs {word} {bound}")
    if kind in ("minProperties", "maxProperties"):
        word = "at least" if kind == "minProperties" else "at most"
        return _fail(label, path, f"has {len(value)} fields, needs {word} {bound}")
    if kind == "pattern":
        return _fail(label, path, f"{_short(value)} does not match the pattern {bound}")
    if kind == "oneOf" and all(list(b) == ["required"] and len(b["required"]) == 1
                               for b in bound):  # exactly one of these fields
        keys = [b["required"][0] for b in bound]
        given = [k for k in keys if isinstance(value, Mapping) and k in value]
        if not given:
            return _fail(label, path + _pointer([keys[0]]),
                         f"is required but missing (or one of {', '.join(keys[1:])})")
        return _fail(label, path + _pointer([given[1]]),
                     f"cannot go with {given[0]}: give exactly one of {', '.join(keys)}")
    msg = err.message
    return _fail(label, path, msg if len(msg) <= 200 else msg[:197] + "...")


# --------------------------------------------------------------------------- validation

def _check_json_values(doc: Any, label: str, prefix: str) -> None:
    """Finite numbers, string keys and bounded depth, iteratively (no recursion)."""
    stack: list[tuple[Any, str, int]] = [(doc, prefix, 0)]
    while stack:
        node, path, depth = stack.pop()
        if isinstance(node, bool) or node is None or isinstance(node, str):
            continue
        if isinstance(node, float):
            if not math.isfinite(node):
                raise _fail(label, path, f"{node!r} is not a finite number")
            continue
        if isinstance(node, int):
            if abs(node) > _FLOAT_MAX:
                raise _fail(label, path, "integer is too large for a float64")
            continue
        if isinstance(node, Mapping | list):
            if depth >= MAX_DEPTH:
                raise _fail(label, path, f"nests deeper than {MAX_DEPTH} levels")
            if isinstance(node, list) and len(node) > 32 and _finite_block(node, depth):
                continue
            if isinstance(node, Mapping):
                for key, val in node.items():
                    if not isinstance(key, str):
                        raise _fail(label, path, f"key {key!r} is not a string")
                    stack.append((val, path + _pointer([key]), depth + 1))
            else:
                stack.extend((v, f"{path}/{i}", depth + 1) for i, v in enumerate(node))


def _finite_block(node: list, depth: int) -> bool:
    """True if ``node`` is a regular block of numbers, all finite, within the depth limit.

    False means "not decided here": the caller then walks the elements one by one.
    """
    try:
        arr = np.asarray(node, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return False
    return depth + arr.ndim <= MAX_DEPTH and bool(np.isfinite(arr).all())


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _fast_items(seq: list, item: str, label: str, path: str) -> None:
    """What the schema says of the items of a long numeric array, in plain Python."""
    point = _schema("task")["$defs"]["point"]
    lo, hi = point["minItems"], point["maxItems"]
    if item == "number" and set(map(type, seq)) <= _PLAIN_NUMBERS:
        return
    if (item == "point" and set(map(type, seq)) == {list}
            and all(lo <= n <= hi for n in set(map(len, seq)))
            and set(map(type, itertools.chain.from_iterable(seq))) <= _PLAIN_NUMBERS):
        return
    for i, x in enumerate(seq):  # something is off: find the first offending item
        if item == "number":
            if not _is_number(x):
                raise _fail(label, f"{path}/{i}",
                            f"must be of type number, got {_json_type(x)} {_short(x)}")
            continue
        if not isinstance(x, list):
            raise _fail(label, f"{path}/{i}",
                        f"must be of type array, got {_json_type(x)} {_short(x)}")
        if not lo <= len(x) <= hi:
            word = f"at least {lo}" if len(x) < lo else f"at most {hi}"
            raise _fail(label, f"{path}/{i}", f"has {len(x)} items, needs {word}: {_short(x)}")
        for j, v in enumerate(x):
            if not _is_number(v):
                raise _fail(label, f"{path}/{i}/{j}",
                            f"must be of type number, got {_json_type(v)} {_short(v)}")


#: Long arrays of trajectories checked by :func:`_fast_items` instead of jsonschema
#: (jsonschema needs minutes for the 10^6 points a samples trajectory may have).
_LONG_ARRAYS = {"samples": {"t": "number", "r": "point"},
                "waypoints": {"times": "number", "positions": "point"}}


def _schema_view(task: Any, label: str, prefix: str) -> Any:
    """``task`` with its long trajectory arrays checked here and shortened for jsonschema."""
    if not isinstance(task, Mapping):
        return task
    traj = task.get("trajectory")
    kind = traj.get("kind") if isinstance(traj, Mapping) else None
    spec = _LONG_ARRAYS.get(kind) if isinstance(kind, str) else None
    if not spec:
        return task
    props = _schema("task")["$defs"][kind]["properties"]
    short = dict(traj)
    for key, item in spec.items():
        seq = traj.get(key)
        if not isinstance(seq, list) or len(seq) <= 16:
            continue
        if len(seq) > props[key]["maxItems"]:
            raise _fail(label, f"{prefix}/trajectory/{key}", f"has {len(seq)} items, needs at "
                                                             f"most {props[key]['maxItems']}")
        _fast_items(seq, item, label, f"{prefix}/trajectory/{key}")
        short[key] = seq[:max(2, props[key].get("minItems", 0))]
    view = dict(task)
    view["trajectory"] = short
    return view


def _increasing(values: list, label: str, path: str) -> None:
    t = np.asarray(values, dtype=float)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise _fail(label, f"{path}/{i}",
                    f"{values[i]!r} does not exceed the previous time {values[i - 1]!r} "
                    "(times must be strictly increasing)")


def _rows(rows: list, width: int, label: str, path: str, what: str) -> None:
    for i, row in enumerate(rows):
        if len(row) != width:
            raise _fail(label, f"{path}/{i}",
                        f"{_short(row)} has {len(row)} coordinates, {what} has {width}")


def _check_task(task: dict, label: str, prefix: str) -> None:
    """Consistency rules of task.schema.json's description (schema already satisfied)."""
    traj, tp = task["trajectory"], prefix + "/trajectory"
    kind = traj["kind"]
    if kind == "line" and len(traj["end"]) != len(traj["start"]):
        raise _fail(label, tp + "/end", f"{_short(traj['end'])} has {len(traj['end'])} "
                                        f"coordinates, start has {len(traj['start'])}")
    elif kind == "sequence":
        width = len(traj["start"])
        for i, seg in enumerate(traj["segments"]):
            sp = f"{tp}/segments/{i}"
            if seg["kind"] == "line" and len(seg["end"]) != width:
                raise _fail(label, sp + "/end", f"{_short(seg['end'])} has {len(seg['end'])} "
                                                f"coordinates, the sequence start has {width}")
            if seg["kind"] == "arc" and width != 2:
                raise _fail(label, sp, "an arc segment needs a planar (2-coordinate) start")
    elif kind == "samples":
        if len(traj["r"]) != len(traj["t"]):
            raise _fail(label, tp + "/r",
                        f"has {len(traj['r'])} rows but t has {len(traj['t'])} times")
        _rows(traj["r"], len(traj["r"][0]), label, tp + "/r", "r/0")
        _increasing(traj["t"], label, tp + "/t")
    elif kind == "waypoints":
        pos = traj["positions"]
        if len(pos) != len(traj["times"]):
            raise _fail(label, tp + "/positions",
                        f"has {len(pos)} positions but times has {len(traj['times'])}")
        _rows(pos, len(pos[0]), label, tp + "/positions", "positions/0")
        _increasing(traj["times"], label, tp + "/times")
        for key in ("v_max", "a_max"):
            val = traj.get(key)
            if isinstance(val, list) and len(val) != len(pos[0]):
                raise _fail(label, f"{tp}/{key}", f"{_short(val)} has {len(val)} entries, "
                                                  f"a position has {len(pos[0])}")
    horizon = task.get("horizon", "auto")
    if isinstance(horizon, list) and not horizon[0] < horizon[1]:
        raise _fail(label, prefix + "/horizon/1",
                    f"{horizon[1]!r} must be greater than the start {horizon[0]!r}")


def _check_result(doc: dict, label: str) -> None:
    _check_task(doc["task"], label, "/task")
    sig, names = doc["signals"], doc["names"]
    n = sig["t"]["shape"][0]
    for key in SIGNAL_NAMES[1:] + OPTIONAL_SIGNAL_NAMES:
        if key in sig and sig[key]["shape"][0] != n:
            raise _fail(label, f"/signals/{key}/shape/0",
                        f"{sig[key]['shape'][0]} samples, t has {n}")
    widths = {"q": ("q", "qd", "qdd"), "u": ("u", "voltage"), "r": ("r", "r_desired"),
              "lambda": ("lambda",)}
    for group, keys in widths.items():
        if group not in names:
            continue
        for key in keys:
            if key not in sig:
                continue
            k = sig[key]["shape"][1]
            if k != len(names[group]):
                raise _fail(label, f"/signals/{key}/shape/1",
                            f"width {k} does not match the {len(names[group])} names of "
                            f"names/{group}")


def _check_model(doc: dict, label: str) -> None:
    for key in ("stroke", "a1", "a2"):
        iv = doc["limits"].get(key)
        if iv is not None and not iv[0] < iv[1]:
            raise _fail(label, f"/limits/{key}", f"{_short(iv)} must be [lo, hi] with lo < hi")


def validate(doc: Any, name: str) -> None:
    """Check ``doc`` against the schema ``name`` and the consistency rules.

    Parameters
    ----------
    doc : object
        A parsed JSON document (dicts, lists, str, int, float, bool, None).
    name : str
        ``"task"``, ``"result"``, ``"error"`` or ``"model"``.

    Raises
    ------
    FlexinvError
        Code ``invalid_task`` for every document kind; the message says which document
        (``task``, ``result document``, ``error document``, ``model file``), the field and
        the offending value, and ``path`` is the JSON pointer of the field
        (``"/trajectory/end"``; ``""`` for the document itself). Of several violations the
        one reported is jsonschema's best match; a trajectory or segment is checked only
        against the branch its ``kind`` selects, so the error is the branch's.
    ValueError
        If ``name`` is not a known schema.
    """
    _check_name(name)
    label = _LABEL[name]
    _check_json_values(doc, label, "")
    view = doc
    if name == "task":
        view = _schema_view(doc, label, "")
    elif name == "result" and isinstance(doc, Mapping) and "task" in doc:
        view = dict(doc)
        view["task"] = _schema_view(doc["task"], label, "/task")
    error = best_match(_validator(name).iter_errors(view))
    if error is not None:
        raise _describe(error, label, "")
    if name == "task":
        _check_task(doc, label, "")
    elif name == "result":
        _check_result(doc, label)
    elif name == "model":
        _check_model(doc, label)


def normalize_task(doc: dict) -> dict:
    """Validate a task and return a new task with every default filled in.

    Defaults: ``horizon`` ``"auto"``, ``sample_time`` 0.0005, ``options`` ``{}``,
    ``model.parameters`` ``{}``, ``t_start`` 0.0 for line, arc, circle and sequence
    trajectories, ``profile`` ``"poly7"`` for line, arc and circle trajectories and line/arc
    segments, ``turns`` 1 for a circle. ``model.options`` entries at their defaults
    (:data:`MODEL_OPTION_DEFAULTS`) are dropped, and an empty ``model.options`` with them:
    they describe the default model.

    Parameters
    ----------
    doc : dict
        A task document (``flexinv.task/1``).

    Returns
    -------
    dict
        A deep copy of ``doc`` with the defaults; ``doc`` is not modified. Normalizing a
        normalized task returns an equal task.

    Raises
    ------
    FlexinvError
        ``invalid_task``, as :func:`validate`.
    """
    validate(doc, "task")
    task = copy_json(doc)
    task["model"].setdefault("parameters", {})
    # model options at their defaults describe the default model: dropped, so that the
    # task (and its result id) is the one without them
    options = {k: v for k, v in task["model"].get("options", {}).items()
               if v != MODEL_OPTION_DEFAULTS.get(k)}
    task["model"].pop("options", None)
    if options:
        task["model"]["options"] = options
    for key, value in TASK_DEFAULTS.items():
        task.setdefault(key, copy.deepcopy(value))
    traj = task["trajectory"]
    if traj["kind"] in ("line", "arc", "circle", "sequence"):
        traj.setdefault("t_start", DEFAULT_T_START)
    if traj["kind"] in ("line", "arc", "circle"):
        traj.setdefault("profile", DEFAULT_PROFILE)
    if traj["kind"] == "circle":
        traj.setdefault("turns", 1)
    if traj["kind"] == "sequence":
        for seg in traj["segments"]:
            if seg["kind"] in ("line", "arc"):
                seg.setdefault("profile", DEFAULT_PROFILE)
    return task
