"""JSON text and values of flexinv documents: parsing with limits, writing, arrays.

:func:`loads` parses untrusted text defensively (size, depth, duplicate keys, non-finite
numbers, lone surrogates); :func:`dumps` and :func:`canonical_json` write it back (the
latter is what result ids hash); :func:`encode_array` and :func:`decode_array` carry
float64 arrays as base64 inside documents (``schemas/result.schema.json``, ``$defs/array``).
Every failure raises :class:`~flexinv.schemas.errors.FlexinvError` with code
``invalid_task`` (``too_large`` for a payload over the size limit).
"""

from __future__ import annotations

import base64
import binascii
import copy
import itertools
import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import FlexinvError
from .errors import field_error as _fail
from .errors import json_type as _json_type
from .errors import short_repr as _short

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_DEPTH",
    "canonical_json",
    "copy_json",
    "decode_array",
    "dumps",
    "dumps_error",
    "encode_array",
    "json_safe",
    "loads",
]

#: Deepest nesting of arrays/objects accepted by :func:`loads` and
#: :func:`flexinv.schemas.validation.validate`.
MAX_DEPTH = 64
#: Default size limit of :func:`loads` (fits a ``samples`` task at its 10^6-point limit).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024

_JSON_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
#: a \\uD800-\\uDFFF escape: JSON text may spell a lone UTF-16 surrogate that way
_SURROGATE_ESCAPE = re.compile(r"\\u[dD][89a-fA-F][0-9a-fA-F]{2}")
_SURROGATE = re.compile("[\ud800-\udfff]")
_SCALARS = {int, float, str, bool, type(None)}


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



def copy_json(obj: Any) -> Any:
    """Deep copy of a JSON value, much faster than copy.deepcopy on long numeric arrays."""
    if type(obj) is dict:
        return {k: copy_json(v) for k, v in obj.items()}
    if type(obj) is list:
        kinds = set(map(type, obj))
        if kinds <= _SCALARS:
            return list(obj)
        if kinds == {list} and set(map(type, itertools.chain.from_iterable(obj))) <= _SCALARS:
            return [list(row) for row in obj]
        return [copy_json(v) for v in obj]
    if type(obj) in _SCALARS:
        return obj
    return copy.deepcopy(obj)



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
    raw = np.ascontiguousarray(arr, dtype="<f8").reshape(-1).view(np.uint8)  # no copy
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
