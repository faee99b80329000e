"""Result ids: the SHA-256 of the canonical task, the model parameters and the solver version.

A result is stored and looked up by its id (:func:`result_id`), so equal tasks (up to key
order, omitted defaults, integer-valued floats and NumPy vs. Python numbers) share one id.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import FlexinvError
from .errors import json_pointer as _pointer
from .errors import short_repr as _short
from .json_io import canonical_json
from .validation import normalize_task

__all__ = ["hash_form", "result_id"]

_PLAIN_NUMBERS = {int, float}


def hash_form(obj: Any, path: str) -> Any:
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
        return {str(k): hash_form(v, path + _pointer([k])) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        kinds = set(map(type, obj))
        if obj and (kinds <= _PLAIN_NUMBERS or (
                kinds == {list}
                and set(map(type, itertools.chain.from_iterable(obj))) <= _PLAIN_NUMBERS)):
            block = _hash_block(obj)  # fast path of long sample arrays
            if block is not None:
                return block
        return [hash_form(v, f"{path}/{i}") for i, v in enumerate(obj)]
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



def result_id(task: dict, parameters: dict, solver_version: str,
              normalized: bool = False, model_digest: str | None = None) -> str:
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
    model_digest : str, optional
        The canonical hash of the model document the task's model resolves to
        (:func:`flexinv.schemas.model_source.document_digest`), hashed as ``"model"``: a
        task naming a served document has another id once the document changes. None (the
        hand-written built-ins, whose code the solver version covers): not hashed, so their
        ids are those of earlier versions.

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
        "task": hash_form(task if normalized else normalize_task(task), ""),
        "parameters": hash_form(dict(parameters), "/model/parameters"),
        "solver": str(solver_version),
    }
    if model_digest is not None:
        payload["model"] = str(model_digest)
    return hashlib.sha256(canonical_json(payload)).hexdigest()
