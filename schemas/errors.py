"""Stable error codes and the exception that carries them (DESIGN.md, "Errors are documents").

Every error that reaches a user, over any transport, is an error document

    {"error": {"code": "...", "message": "...", "path": "/trajectory/end"}}

with one of the codes of :data:`ERROR_CODES`. Library code raises :class:`FlexinvError`
(a ``ValueError``, so style rule 1 holds: invalid input raises ``ValueError`` naming the
field); the service and the CLI turn it into the document and the HTTP status or exit code.
"""

from __future__ import annotations

from typing import Any

#: code -> (HTTP status, CLI exit code, meaning)
ERROR_CODES: dict[str, tuple[int, int, str]] = {
    "invalid_task": (400, 2, "the task document is malformed or violates the schema"),
    "unknown_model": (404, 2, "no model of that name is known"),
    "not_found": (404, 2, "no stored result has that id"),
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
    "unavailable": (503, 4, "the service or the rig cannot be reached"),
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
        """The error document of DESIGN.md (``schemas/error.schema.json``)."""
        err: dict[str, Any] = {"code": self.code, "message": self.message, "path": self.path}
        if self.details:
            err["details"] = self.details
        return {"error": err}

    def __repr__(self) -> str:
        return f"FlexinvError({self.code!r}, {self.message!r}, path={self.path!r})"
