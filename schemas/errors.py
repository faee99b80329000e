"""Stable error codes, the exception that carries them, and the wording of field errors.

Errors are documents (``docs/architecture.md``, Errors): every error that reaches a user,
over any transport, is an error document

    {"error": {"code": "...", "message": "...", "path": "/trajectory/end"}}

with one of the codes of :data:`ERROR_CODES`. Library code raises :class:`FlexinvError`
(a ``ValueError``: invalid input raises ``ValueError`` naming the field); the service and
the CLI turn it into the document and the HTTP status or exit code. The helpers at the end
(:func:`field_error`, :func:`short_repr`, ...) word the messages of every document check
alike.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

#: code -> (HTTP status, CLI exit code, meaning)
ERROR_CODES: dict[str, tuple[int, int, str]] = {
    "invalid_task": (400, 2, "the task document is malformed or violates the schema"),
    "unknown_model": (404, 2, "no model of that name is known"),
    "not_found": (404, 2, "no stored result has that id (to cancel or follow: no queued or "
                          "running task)"),
    "outside_workspace": (422, 2, "a desired pose has no inverse kinematics solution"),
    "near_singularity": (422, 2, "the extended decoupling matrix is near singular"),
    "limit_exceeded": (422, 2, "the solution violates an operating limit of the model"),
    "not_hyperbolic": (422, 2, "the zero dynamics has eigenvalues on the imaginary axis"),
    "not_minimum_phase": (422, 2, "the zero dynamics of the output is not asymptotically stable"),
    "solver_failed": (422, 3, "the numerical solver did not converge"),
    "timeout": (504, 4, "the task exceeded its time limit (service: task_timeout, counted "
                        "from its arrival; http_request_deadline for receiving a request)"),
    "busy": (503, 4, "the service is at a limit (ServiceConfig: queue_depth, "
                     "client_queue_depth, queue_max_bytes, zenoh_pending, "
                     "http_max_connections)"),
    "too_large": (413, 2, "the request exceeds a size limit"),
    "unauthorized": (401, 2, "missing or wrong credentials"),
    "forbidden": (403, 2, "the task belongs to another client: only its submitter may cancel "
                          "it"),
    "cancelled": (409, 4, "the task was cancelled by its submitter before it was solved"),
    "unavailable": (503, 4, "the service or the rig cannot be reached"),
    "state_mismatch": (409, 2, "a replacement's start state differs from the running "
                               "result's state at the replacement time"),
    "internal": (500, 3, "an unexpected error inside the service"),
}


class FlexinvError(ValueError):
    """An error with a stable code, a message naming the offending field and value, and a path.

    Parameters
    ----------
    code : str
        One of :data:`ERROR_CODES`.
    message : str
        Human-readable explanation naming the field and the value.
    path : str, optional
        JSON pointer into the task document (``"/trajectory/end"``), ``""`` for the whole.
    details : dict, optional
        Extra machine-readable facts (time of a singularity, the limit that binds, ...).
    """

    def __init__(self, code: str, message: str, path: str = "", details: dict | None = None):
        if code not in ERROR_CODES:
            raise KeyError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message
        self.path = path
        self.details = dict(details or {})

    @property
    def http_status(self) -> int:
        return ERROR_CODES[self.code][0]

    @property
    def exit_code(self) -> int:
        return ERROR_CODES[self.code][1]

    def to_document(self) -> dict[str, Any]:
        """The error document (``schemas/error.schema.json``)."""
        err: dict[str, Any] = {"code": self.code, "message": self.message, "path": self.path}
        if self.details:
            err["details"] = self.details
        return {"error": err}

    def __repr__(self) -> str:
        return f"FlexinvError({self.code!r}, {self.message!r}, path={self.path!r})"


# --------------------------------------------------------------------------- messages

def json_pointer(parts) -> str:
    """The JSON pointer (RFC 6901) of a sequence of keys and indices."""
    return "".join("/" + str(p).replace("~", "~0").replace("/", "~1") for p in parts)


def short_repr(value: Any, limit: int = 80) -> str:
    """A bounded JSON-like rendering of ``value`` for error messages."""
    if isinstance(value, list | tuple):
        items = [short_repr(v, 24) for v in value[:5]]
        if len(value) > 5:
            items.append(f"... ({len(value)} items)")
        text = "[" + ", ".join(items) + "]"
    elif isinstance(value, Mapping):
        text = "{" + ", ".join(f"{short_repr(k, 24)}: ..." for k in list(value)[:4])
        text += (", ..." if len(value) > 4 else "") + "}"
    else:
        try:
            text = json.dumps(value, allow_nan=True)
        except (TypeError, ValueError):
            text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def json_type(value: Any) -> str:
    """The JSON type name of a parsed value (``"number"``, ``"array"``, ...)."""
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


def field_error(label: str, path: str, text: str) -> FlexinvError:
    """An ``invalid_task`` error: "<label> field <path>: <text>", with ``path`` set."""
    where = f"{label} field {path}" if path else label
    return FlexinvError("invalid_task", f"{where}: {text}", path)
