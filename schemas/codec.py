"""Validation and encoding of flexinv documents (DESIGN.md, Interfaces).

The JSON Schema files next to this module (``task``, ``result``, ``error``, ``model``,
draft 2020-12) are the language-neutral contract; this module is the reference codec that
validates against them with :mod:`jsonschema`, adds the few consistency rules a schema
cannot state (equal lengths, increasing times, finite numbers; listed in each schema's
``description``), fills defaults, computes result ids and encodes arrays.

Every failure raises :class:`~flexinv.schemas.errors.FlexinvError` with code
``invalid_task`` (``too_large`` for a payload over the size limit), a message that names the
document, the field and the value, and ``path``, a JSON pointer to the field.
"""

from __future__ import annotations

import base64
import binascii
import copy
import functools
import hashlib
import itertools
import json
import math
import re
from collections.abc import Mapping
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np
from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError, best_match
from referencing import Registry, Resource

from .errors import FlexinvError

if TYPE_CHECKING:  # the solvers package may pull in CasADi; import it only when needed
    from flexinv.solvers.result import InversionResult

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_PROFILE",
    "DEFAULT_T_START",
    "MAX_DEPTH",
    "RESULT_SCHEMA",
    "SCHEMA_NAMES",
    "SIGNAL_NAMES",
    "TASK_DEFAULTS",
    "TASK_SCHEMA",
    "canonical_json",
    "decode_array",
    "decode_result",
    "dumps",
    "dumps_error",
    "encode_array",
    "encode_result",
    "json_safe",
    "load_schema",
    "loads",
    "normalize_task",
    "result_id",
    "validate",
]

#: Names accepted by :func:`load_schema` and :func:`validate`.
SCHEMA_NAMES: tuple[str, ...] = ("task", "result", "error", "model")
#: Value of the ``schema`` field of a task and of a result.
TASK_SCHEMA = "flexinv.task/1"
RESULT_SCHEMA = "flexinv.result/1"
#: Top-level defaults :func:`normalize_task` fills in (also stated in task.schema.json).
TASK_DEFAULTS: dict[str, Any] = {"horizon": "auto", "sample_time": 0.0005, "options": {}}
#: Default time-scaling profile of line, arc and circle primitives and segments.
DEFAULT_PROFILE = "poly7"
#: Default start time [s] of line, arc, circle and sequence trajectories.
DEFAULT_T_START = 0.0
#: Signals of a result document, in document order (``t`` has shape [N], the rest [N, k]).
SIGNAL_NAMES: tuple[str, ...] = ("t", "q", "qd", "qdd", "u", "lambda", "r", "r_desired")
#: Deepest nesting of arrays/objects accepted by :func:`loads` and :func:`validate`.
MAX_DEPTH = 64
#: Default size limit of :func:`loads` (fits a ``samples`` task at its 10^6-point limit).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024

_LABEL = {"task": "task", "result": "result document", "error": "error document",
          "model": "model file"}
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
#: a \\uD800-\\uDFFF escape: JSON text may spell a lone UTF-16 surrogate that way
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F][0-9a-fA-F]{2}")
_SURROGATE = re.compile("[\ud800-\udfff]")
_FLOAT_MAX = float(np.finfo(np.float64).max)
_PLAIN_NUMBERS = {int, float}
_SCALARS = {int, float, str, bool, type(None)}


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


# --------------------------------------------------------------------------- messages

def _pointer(parts) -> str:
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def _short(value: Any, limit: int = 80) -> str:
    """A bounded JSON-like rendering of ``value`` for error messages."""
    if isinstance(value, list | tuple):
        items = [_short(v, 24) for v in value[:5]]
        if len(value) > 5:
            items.append(f"... ({len(value)} items)")
        text = "[" + ", ".join(items) + "]"
    elif isinstance(value, Mapping):
        text = "{" + ", ".join(f"{_short(k, 24)}: ..." for k in list(value)[:4])
        text += (", ..." if len(value) > 4 else "") + "}"
    else:
        try:
            text = json.dumps(value, allow_nan=True)
        except (TypeError, ValueError):
            text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int | float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, Mapping):
        return "object"
    return type(value).__name__


def _fail(label: str, path: str, text: str) -> FlexinvError:
    where = f"{label} field {path}" if path else label
    return FlexinvError("invalid_task", f"{where}: {text}", path)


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
    for key in SIGNAL_NAMES[1:]:
        if sig[key]["shape"][0] != n:
            raise _fail(label, f"/signals/{key}/shape/0",
                        f"{sig[key]['shape'][0]} samples, t has {n}")
    widths = {"q": ("q", "qd", "qdd"), "u": ("u",), "r": ("r", "r_desired"),
              "lambda": ("lambda",)}
    for group, keys in widths.items():
        if group not in names:
            continue
        for key in keys:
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
    """Check ``doc`` against the schema ``name`` and the codec's consistency rules.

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
    segments, ``turns`` 1 for a circle.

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
    task = _copy_json(doc)
    task["model"].setdefault("parameters", {})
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


# --------------------------------------------------------------------------- JSON

def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def canonical_json(obj: Any) -> bytes:
    """Canonical JSON of ``obj``: sorted keys, no whitespace, floats by ``repr``.

    ``json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)`` encoded
    as UTF-8 (non-ASCII characters are ``\\u`` escapes, so the bytes are ASCII). NumPy
    arrays and scalars are converted to lists and Python numbers.

    Parameters
    ----------
    obj : object
        A JSON-like value.

    Returns
    -------
    bytes

    Raises
    ------
    FlexinvError
        ``invalid_task`` if ``obj`` holds NaN, infinity or a non-JSON value.
    """
    try:
        text = json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False,
                          default=_json_default)
    except (TypeError, ValueError) as exc:
        raise FlexinvError("invalid_task", f"value is not canonical JSON: {exc}") from exc
    return text.encode("utf-8")


def _hash_form(obj: Any, path: str) -> Any:
    """Numbers as floats (so 1 and 1.0, -0.0 and 0.0 hash alike), NumPy unwrapped."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int | float):
        try:
            value = float(obj)
        except OverflowError:
            value = math.inf
        if not math.isfinite(value):
            raise FlexinvError("invalid_task", f"{path}: {_short(obj)} is not a finite number",
                               path)
        return value + 0.0
    if isinstance(obj, Mapping):
        return {str(k): _hash_form(v, path + _pointer([k])) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        kinds = set(map(type, obj))
        if obj and (kinds <= _PLAIN_NUMBERS or (
                kinds == {list}
                and set(map(type, itertools.chain.from_iterable(obj))) <= _PLAIN_NUMBERS)):
            block = _hash_block(obj)  # fast path of long sample arrays
            if block is not None:
                return block
        return [_hash_form(v, f"{path}/{i}") for i, v in enumerate(obj)]
    raise FlexinvError("invalid_task", f"{path}: {type(obj).__name__} is not a JSON value", path)


def _hash_block(seq: list) -> list | None:
    """A regular block of plain numbers as finite floats (-0.0 as 0.0), else None."""
    try:
        arr = np.asarray(seq, dtype=float)
    except (ValueError, OverflowError):  # ragged rows or a huge integer
        return None
    if not np.isfinite(arr).all():
        return None
    return (arr + 0.0).tolist()


def _copy_json(obj: Any) -> Any:
    """Deep copy of a JSON value, much faster than copy.deepcopy on long numeric arrays."""
    if type(obj) is dict:
        return {k: _copy_json(v) for k, v in obj.items()}
    if type(obj) is list:
        kinds = set(map(type, obj))
        if kinds <= _SCALARS:
            return list(obj)
        if kinds == {list} and set(map(type, itertools.chain.from_iterable(obj))) <= _SCALARS:
            return [list(row) for row in obj]
        return [_copy_json(v) for v in obj]
    if type(obj) in _SCALARS:
        return obj
    return copy.deepcopy(obj)


def result_id(task: dict, parameters: dict, solver_version: str,
              normalized: bool = False) -> str:
    """The id of the result of ``task``: a hex sha256.

    The hash is over :func:`canonical_json` of ``{"task": normalize_task(task),
    "parameters": parameters, "solver": solver_version}`` with every number written as a
    float (an integer-valued ``1`` and ``1.0`` are the same task). Key order, omitted
    defaults and NumPy vs. Python numbers do not change the id; any value does, including
    the user label ``name`` and ``meta`` (the id is recomputable from the result document's
    own ``task``).

    Parameters
    ----------
    task : dict
        A task document (validated here).
    parameters : dict
        The model's full resolved parameter dict (defaults merged with the task's
        overrides), numbers or arrays of numbers.
    solver_version : str
        Version of the solver code; a new version invalidates stored results.
    normalized : bool
        ``task`` is the output of :func:`normalize_task` (validated, defaults filled): it
        is not validated again.

    Returns
    -------
    str
        64 lowercase hex characters.

    Raises
    ------
    FlexinvError
        ``invalid_task`` if the task is invalid or a parameter is not a finite number.
    """
    payload = {
        "task": _hash_form(task if normalized else normalize_task(task), ""),
        "parameters": _hash_form(dict(parameters), "/model/parameters"),
        "solver": str(solver_version),
    }
    return hashlib.sha256(canonical_json(payload)).hexdigest()


def _max_depth(text: str) -> int:
    """Deepest array/object nesting of JSON text, ignoring brackets inside strings."""
    brackets = _NOT_BRACKET.sub("", _JSON_STRING.sub("", text))
    if not brackets:
        return 0
    codes = np.frombuffer(brackets.encode("ascii"), dtype=np.uint8)
    steps = np.where((codes == ord("[")) | (codes == ord("{")), 1, -1)
    return int(np.cumsum(steps).max())


def _reject_constant(name: str) -> Any:
    raise FlexinvError("invalid_task", f"malformed JSON: {name} is not a JSON number")


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise FlexinvError("invalid_task", f"malformed JSON: {text} overflows a float64")
    return value


def _pairs(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise FlexinvError("invalid_task", f"malformed JSON: duplicate key {key!r}")
        out[key] = value
    return out


def _check_surrogates(doc: Any) -> None:
    """Refuse strings (values or keys) holding a lone UTF-16 surrogate, iteratively.

    ``json`` turns an escaped surrogate pair into one character but keeps a lone ``\\ud800``
    as is: such a string cannot be encoded as UTF-8, so no reply could ever quote it.
    """
    stack = [doc]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            for key, val in node.items():
                if _SURROGATE.search(key):
                    raise FlexinvError("invalid_task", f"malformed JSON: key {key!r} holds a "
                                                       "lone UTF-16 surrogate")
                stack.append(val)
        elif isinstance(node, list):
            stack.extend(node)
        elif isinstance(node, str) and _SURROGATE.search(node):
            raise FlexinvError("invalid_task", f"malformed JSON: string {_short(node)} holds "
                                               "a lone UTF-16 surrogate")


def loads(data: bytes | bytearray | memoryview | str, *, max_bytes: int = DEFAULT_MAX_BYTES,
          max_depth: int = MAX_DEPTH) -> dict:
    """Parse a JSON document defensively.

    Parameters
    ----------
    data : bytes or str
        UTF-8 JSON text (a leading byte-order mark is ignored).
    max_bytes : int, optional
        Size limit in bytes (characters for ``str``), checked before anything else.
    max_depth : int, optional
        Deepest nesting of arrays and objects, checked before parsing, so deeply nested
        input never reaches the recursive parser.

    Returns
    -------
    dict
        The parsed top-level object.

    Raises
    ------
    FlexinvError
        ``too_large`` over ``max_bytes``; ``invalid_task`` for malformed UTF-8 or JSON,
        ``NaN``/``Infinity`` literals or numbers overflowing a float64, duplicate keys,
        strings with a lone UTF-16 surrogate (``"\\ud800"``), nesting deeper than
        ``max_depth``, or a top level that is not an object.
    """
    if isinstance(data, bytearray | memoryview):
        data = bytes(data)
    if not isinstance(data, bytes | str):
        raise FlexinvError("invalid_task",
                           f"document must be bytes or str, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise FlexinvError("too_large", f"document has {len(data)} bytes, the limit is "
                                        f"{max_bytes}", "", {"limit": max_bytes})
    if isinstance(data, bytes):
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FlexinvError("invalid_task", f"document is not valid UTF-8 (byte "
                                               f"{exc.start}: {exc.reason})") from exc
    else:
        text = data
    text = text.removeprefix("\ufeff")
    depth = _max_depth(text)
    if depth > max_depth:
        raise FlexinvError("invalid_task",
                           f"document nests {depth} levels deep, the limit is {max_depth}")
    try:
        doc = json.loads(text, parse_constant=_reject_constant, parse_float=_parse_float,
                         object_pairs_hook=_pairs)
    except FlexinvError:
        raise
    except json.JSONDecodeError as exc:
        raise FlexinvError("invalid_task", f"malformed JSON at line {exc.lineno} column "
                                           f"{exc.colno}: {exc.msg}") from exc
    except (ValueError, RecursionError) as exc:  # e.g. an integer over 4300 digits
        raise FlexinvError("invalid_task", f"malformed JSON: {exc}") from exc
    if _SURROGATE_ESCAPE.search(text) or _SURROGATE.search(text):
        _check_surrogates(doc)  # rare: only text that spells a surrogate is walked
    if not isinstance(doc, dict):
        raise FlexinvError("invalid_task",
                           f"document must be a JSON object, got {_json_type(doc)}")
    return doc


def dumps(doc: Any) -> bytes:
    """Serialize a document as compact UTF-8 JSON (key order kept, no NaN).

    Parameters
    ----------
    doc : object
        A JSON-like value; NumPy arrays and scalars are converted.

    Returns
    -------
    bytes

    Raises
    ------
    FlexinvError
        ``invalid_task`` if ``doc`` holds NaN, infinity or a value JSON cannot represent.
    """
    try:
        text = json.dumps(doc, ensure_ascii=False, separators=(",", ":"), allow_nan=False,
                          default=_json_default)
        return text.encode("utf-8")
    except (TypeError, ValueError, RecursionError) as exc:
        raise FlexinvError("invalid_task", f"document is not serialisable as JSON: {exc}") \
            from exc


def _printable(obj: Any) -> Any:
    if isinstance(obj, str):
        return obj.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(obj, dict):
        return {_printable(k): _printable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_printable(v) for v in obj]
    return obj


def dumps_error(doc: dict) -> bytes:
    """Serialize an error document, whatever it holds (it must always reach the client).

    Parameters
    ----------
    doc : dict
        An error document (``FlexinvError.to_document()``).

    Returns
    -------
    bytes
        :func:`dumps` of ``doc``; if that fails, of ``doc`` with every value JSON cannot
        hold made safe: NaN and infinities (a ``cond`` of NaN in ``details``) become null,
        strings with lone surrogates are backslash-escaped.
    """
    try:
        return dumps(doc)
    except FlexinvError:
        return dumps(_printable(json_safe(doc)))


def json_safe(obj: Any, _depth: int = 0) -> Any:
    """Convert ``obj`` to plain JSON values.

    NumPy scalars and arrays become Python numbers and lists, complex numbers
    ``[re, im]``, NaN and infinities ``None``, tuples and sets lists, mapping keys strings,
    anything else its ``str``; nesting beyond :data:`MAX_DEPTH` becomes a string too.

    Parameters
    ----------
    obj : object

    Returns
    -------
    object
        A value :func:`dumps` accepts.
    """
    if obj is None or isinstance(obj, bool | str):
        return obj
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, complex | np.complexfloating):
        value = complex(obj)
        return [json_safe(value.real), json_safe(value.imag)]
    if _depth >= MAX_DEPTH:
        return str(obj)
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist(), _depth)
    if isinstance(obj, np.generic):
        return json_safe(obj.item(), _depth)
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v, _depth + 1) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [json_safe(v, _depth + 1) for v in obj]
    return str(obj)


# --------------------------------------------------------------------------- arrays

def encode_array(a: np.ndarray) -> dict:
    """Encode a real array as an array document.

    Parameters
    ----------
    a : array_like
        Boolean, integer or floating values of any shape.

    Returns
    -------
    dict
        ``{"dtype": "float64", "shape": [...], "base64": "..."}``: the values as float64,
        little-endian, row-major, in standard padded base64.

    Raises
    ------
    FlexinvError
        ``invalid_task`` for complex or non-numeric arrays.
    """
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise FlexinvError("invalid_task", f"cannot encode an array of dtype {arr.dtype} "
                                           "(only real numbers)")
    raw = np.ascontiguousarray(arr, dtype="<f8").tobytes(order="C")
    return {"dtype": "float64", "shape": [int(s) for s in arr.shape],
            "base64": base64.b64encode(raw).decode("ascii")}


def decode_array(doc: dict, *, path: str = "") -> np.ndarray:
    """Decode an array document.

    Parameters
    ----------
    doc : dict
        ``{"dtype": "float64", "shape": [...], "base64": "..."}``.
    path : str, optional
        JSON pointer of ``doc`` in its document, used in error paths.

    Returns
    -------
    ndarray
        A new, writable float64 array of the given shape.

    Raises
    ------
    FlexinvError
        ``invalid_task`` for another dtype, unknown or missing keys, a malformed shape,
        invalid base64, or a byte length that does not match the shape.
    """
    label = "array document"
    if not isinstance(doc, Mapping):
        raise _fail(label, path, f"must be an object, got {_json_type(doc)}")
    keys = {"dtype", "shape", "base64"}
    if set(doc) != keys:
        odd = sorted(set(doc) ^ keys)
        raise _fail(label, path, f"must have exactly the fields base64, dtype, shape "
                                 f"(missing or unknown: {', '.join(odd)})")
    if doc["dtype"] != "float64":
        raise _fail(label, path + "/dtype", f"{_short(doc['dtype'])} is not \"float64\"")
    shape = doc["shape"]
    if (not isinstance(shape, list) or len(shape) > 32
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                       for s in shape)):
        raise _fail(label, path + "/shape",
                    f"{_short(shape)} is not a list of non-negative integers")
    text = doc["base64"]
    if not isinstance(text, str):
        raise _fail(label, path + "/base64", f"must be a string, got {_json_type(text)}")
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise _fail(label, path + "/base64", f"is not valid base64 ({exc})") from exc
    expected = 8 * math.prod(shape)
    if len(raw) != expected:
        raise _fail(label, path + "/base64",
                    f"holds {len(raw)} bytes but shape {shape} of float64 needs {expected}")
    return np.frombuffer(raw, dtype="<f8").reshape(shape).astype(np.float64)


# --------------------------------------------------------------------------- results

def encode_result(result: InversionResult, task: dict, result_id: str) -> dict:
    """Build the result document of ``result`` (``flexinv.result/1``).

    Parameters
    ----------
    result : InversionResult
        The solver's outcome; ``t`` of shape (N,), every other signal (N, k).
    task : dict
        The task it answers; stored normalized.
    result_id : str
        Its id (:func:`result_id`).

    Returns
    -------
    dict
        A document that validates against result.schema.json; diagnostics are made
        JSON-safe (:func:`json_safe`).

    Raises
    ------
    FlexinvError
        ``invalid_task`` if the task is invalid, the id is not 64 hex characters, or the
        signals' shapes disagree with each other or with ``result.names`` (the message
        says "result document").
    """
    label = "result document"
    if not isinstance(result_id, str) or not _HEX64.match(result_id):
        raise _fail(label, "/id", f"{_short(result_id)} is not 64 lowercase hex characters")
    signals = {}
    for key, arr in result.signals().items():
        arr = np.asarray(arr)
        want = 1 if key == "t" else 2
        if arr.ndim != want:
            raise _fail(label, f"/signals/{key}",
                        f"has shape {list(arr.shape)}, needs {want} dimension(s)")
        signals[key] = encode_array(arr)
    names = {str(k): [str(x) for x in v] for k, v in result.names.items()}
    doc = {
        "schema": RESULT_SCHEMA,
        "id": result_id,
        "task": normalize_task(task),
        "success": bool(result.success),
        "status": int(result.status),
        "message": str(result.message),
        "method": str(result.method),
        "names": names,
        "diagnostics": json_safe(dict(result.diagnostics)),
        "signals": {key: signals[key] for key in SIGNAL_NAMES},
    }
    validate(doc, "result")
    return doc


def decode_result(doc: dict) -> InversionResult:
    """Validate a result document and rebuild the :class:`InversionResult`.

    Parameters
    ----------
    doc : dict
        A ``flexinv.result/1`` document.

    Returns
    -------
    InversionResult
        With ``lam`` from the ``lambda`` signal; ``names`` and ``diagnostics`` copied.

    Raises
    ------
    FlexinvError
        ``invalid_task`` (message "result document ...") if the document is invalid or an
        array does not decode.
    """
    from flexinv.solvers.result import InversionResult

    validate(doc, "result")
    arr = {key: decode_array(doc["signals"][key], path=f"/signals/{key}")
           for key in SIGNAL_NAMES}
    return InversionResult(
        success=doc["success"], status=doc["status"], message=doc["message"],
        method=doc["method"], t=arr["t"], q=arr["q"], qd=arr["qd"], qdd=arr["qdd"],
        u=arr["u"], lam=arr["lambda"], r=arr["r"], r_desired=arr["r_desired"],
        names={k: list(v) for k, v in doc["names"].items()},
        diagnostics=copy.deepcopy(doc["diagnostics"]),
    )
