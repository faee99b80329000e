"""The one result type of every inversion method, and its result document (Sect. 6).

Every method returns an :class:`InversionResult`: the feedforward sampled on the rig's
time grid, whether it converged, and diagnostics. Its document form
(``schemas/result.schema.json``, ``flexinv.result/1``) is written and read here
(:func:`encode_result`, :func:`decode_result`) with the array and JSON helpers of
:mod:`flexinv.schemas`.
"""

from __future__ import annotations

import csv
import io
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from flexinv.schemas.errors import field_error, short_repr
from flexinv.schemas.json_io import copy_json, decode_array, encode_array, json_safe
from flexinv.schemas.validation import (
    OPTIONAL_SIGNAL_NAMES,
    RESULT_SCHEMA,
    SIGNAL_NAMES,
    normalize_task,
    validate,
)
from flexinv.solvers.result_plot import plot_result, singular_counts

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["RESULT_ID", "SIGNALS", "InversionResult", "decode_result", "encode_result"]

#: signal name -> (attribute, documented unit). ``t`` has shape (N,), every other (N, k).
SIGNALS: dict[str, str] = {
    "t": "s",
    "q": "chain coordinates [m or rad] (qe in m)",
    "qd": "chain velocities [m/s or rad/s]",
    "qdd": "chain accelerations [m/s^2 or rad/s^2]",
    "u": "motor currents [A]",
    "lambda": "Lagrange multipliers of the geometric constraints [N]",
    "r": "predicted exact end-effector position [m]",
    "r_desired": "desired output r_d [m]",
    "voltage": "voltage demand of each drive, R i + L di/dt + kF s' [V] (solvers/limits.py)",
}

#: a result id: the SHA-256 of its normalized task, 64 lowercase hex digits
RESULT_ID = re.compile(r"^[0-9a-f]{64}$")


@dataclass(repr=False)
class InversionResult:
    """Outcome of a model inversion, sampled on the rig's time grid.

    Attributes
    ----------
    success : bool
        True when the solver converged and every check passed.
    status : int
        0 converged; 1 iteration limit; 2 numerical failure; 3 refused (see ``message``).
    message : str
        What happened, in words.
    method : str
        ``rigid``, ``redefined``, ``exact``, ``adapted`` or ``optimal``.
    t : ndarray, shape (N,)
        Sample times [s], spaced by the task's sample time.
    q, qd, qdd : ndarray, shape (N, f)
        Chain coordinates of the task's model and their derivatives (qe = 0 for ``rigid``).
    u : ndarray, shape (N, f_a)
        Inputs (motor currents) [A].
    lam : ndarray, shape (N, n_c)
        Lagrange multipliers of the geometric constraints (n_c may be 0).
    r : ndarray, shape (N, f_o)
        Exact end-effector position predicted by the model from ``q`` [m].
    r_desired : ndarray, shape (N, f_o)
        The desired trajectory r_d at the sample times [m].
    names : dict
        ``{"q": [...], "u": [...], "r": [...], "actuated": [...]}``.
    diagnostics : dict
        JSON-serialisable facts: method, w, zero-dynamics eigenvalues, residuals, wall
        time, iteration counts, limit margins, horizon windows.
    task : dict or None
        The normalized task document it answers, when it was solved from one
        (:func:`flexinv.solve`, :func:`flexinv.solve_task`) or read from a result document.
    id : str or None
        The result id of ``task`` (:func:`flexinv.schemas.ids.result_id`), alongside it.
    voltage : ndarray, shape (N, f_a), or None
        The voltage each drive must apply, v_j = R_j u_j + L_j du_j/dt + kF_j s_j' [V]
        (:func:`flexinv.solvers.limits.drive_voltage`); None for a failed solve.
    """

    success: bool
    status: int
    message: str
    method: str
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    u: np.ndarray
    lam: np.ndarray
    r: np.ndarray
    r_desired: np.ndarray
    names: dict[str, list[str]]
    diagnostics: dict[str, Any] = field(default_factory=dict)
    task: dict[str, Any] | None = None
    id: str | None = None
    voltage: np.ndarray | None = None

    def __post_init__(self) -> None:
        # every method writes its counts with a plural noun; "1 iterations" reads wrong
        if isinstance(self.message, str):
            self.message = singular_counts(self.message)

    def signals(self) -> dict[str, np.ndarray]:
        """The sampled signals under their document names (``lambda`` for ``lam``;
        ``voltage`` when the result has it)."""
        out = {
            "t": self.t, "q": self.q, "qd": self.qd, "qdd": self.qdd, "u": self.u,
            "lambda": self.lam, "r": self.r, "r_desired": self.r_desired,
        }
        if self.voltage is not None:
            out["voltage"] = self.voltage
        return out

    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    # ---------------------------------------------------------------- documents
    def to_document(self, task: dict[str, Any] | None = None,
                    result_id: str | None = None) -> dict[str, Any]:
        """The result document (``schemas/result.schema.json``).

        Parameters
        ----------
        task : dict, optional
            The task document this result answers, with ``result_id``. By default the task
            it was solved from (``self.task``, with ``self.id``).
        result_id : str, optional
            The id of ``task`` (:func:`flexinv.schemas.ids.result_id`; the id of a task is
            ``flexinv.solvers.tasks.prepare(task)[1]``).

        Returns
        -------
        dict
            As :func:`encode_result`.

        Raises
        ------
        ValueError
            If the result carries no task and none is given, or ``task`` comes without
            ``result_id``.
        FlexinvError
            ``invalid_task`` for an invalid task, id or inconsistent signals.
        """
        if task is None:
            if self.task is None or self.id is None:
                raise ValueError("task: this result was not solved from a task document and "
                                 "carries none; pass the task it answers and its result_id")
            return encode_result(self, self.task, self.id)
        if result_id is None:
            raise ValueError("result_id: a result document needs the id of its task "
                             "(flexinv.solvers.tasks.prepare(task)[1])")
        return encode_result(self, task, result_id)

    @classmethod
    def from_document(cls, doc: dict[str, Any]) -> InversionResult:
        """Validate a result document and rebuild the result (:func:`decode_result`)."""
        return decode_result(doc)

    # ---------------------------------------------------------------- tables and figures
    def signal_columns(self) -> tuple[list[str], np.ndarray]:
        """Column names and the (N, k) table of every signal, as :meth:`to_csv` writes."""
        names = self.names
        cols, blocks = ["t"], [self.t[:, None]]
        for key in ("q", "qd", "qdd"):
            cols += [f"{key}_{n}" for n in names["q"]]
            blocks.append(getattr(self, key))
        cols += [f"u_{n}" for n in names["u"]]
        blocks.append(self.u)
        cols += [f"lambda_{k + 1}" for k in range(self.lam.shape[1])]
        blocks.append(self.lam)
        cols += [f"r_{n}" for n in names["r"]] + [f"rd_{n}" for n in names["r"]]
        blocks += [self.r, self.r_desired]
        if self.voltage is not None:
            cols += [f"voltage_{n}" for n in names["u"]]
            blocks.append(self.voltage)
        return cols, np.hstack(blocks)

    def to_csv(self, path_or_buffer: str | os.PathLike | TextIO) -> None:
        """Write every signal as CSV: a header row, then one row per sample.

        Parameters
        ----------
        path_or_buffer : str, path-like or text file
            A file name (written as UTF-8) or an open text stream. Columns are ``t`` [s],
            ``q_*``, ``qd_*``, ``qdd_*``, ``u_*`` [A], ``lambda_*`` [N], ``r_*`` and
            ``rd_*`` [m], ``voltage_*`` [V] when the result has the voltage demand
            (:meth:`signal_columns`); values are ``repr`` of the float64,
            so they read back bit-exactly.
        """
        cols, table = self.signal_columns()
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        for row in table:
            w.writerow([repr(float(x)) for x in row])
        if hasattr(path_or_buffer, "write"):
            path_or_buffer.write(buf.getvalue())
        else:
            Path(path_or_buffer).write_text(buf.getvalue(), encoding="utf-8")

    def plot(self, path: str | os.PathLike | None = None,
             title: str | None = None) -> Path | Figure:
        """The four-panel figure of the result: path, deformation, actuators, currents.

        Needs matplotlib (the ``plot`` extra), imported only here.

        Parameters
        ----------
        path : str or path-like, optional
            Image file to write (PNG, SVG or PDF by suffix).
        title : str, optional
            Figure title; by default the method and the message.

        Returns
        -------
        Path or matplotlib.figure.Figure
            The path written, or, without ``path``, the open figure.
        """
        return plot_result(self, path, title)

    def __repr__(self) -> str:
        u_max = float(np.max(np.abs(self.u))) if self.u.size else float("nan")
        span = (f"[{float(self.t[0]):.4g}, {float(self.t[-1]):.4g}] s"
                if self.n_samples else "[]")
        return (f"InversionResult(method={self.method!r}, success={self.success}, "
                f"status={self.status}, samples={self.n_samples}, horizon={span}, "
                f"max|u|={u_max:.4g} A)")


def encode_result(result: InversionResult, task: dict, result_id: str) -> dict:
    """Build the result document of ``result`` (``flexinv.result/1``).

    Parameters
    ----------
    result : InversionResult
        The solver's outcome; ``t`` of shape (N,), every other signal (N, k).
    task : dict
        The task it answers; stored normalized.
    result_id : str
        Its id (:func:`flexinv.schemas.ids.result_id`).

    Returns
    -------
    dict
        A document that validates against result.schema.json; diagnostics are made
        JSON-safe (:func:`flexinv.schemas.json_io.json_safe`).

    Raises
    ------
    FlexinvError
        ``invalid_task`` if the task is invalid, the id is not 64 hex characters, or the
        signals' shapes disagree with each other or with ``result.names`` (the message
        says "result document").
    """
    label = "result document"
    if not isinstance(result_id, str) or not RESULT_ID.match(result_id):
        raise field_error(label, "/id",
                          f"{short_repr(result_id)} is not 64 lowercase hex characters")
    signals = {}
    for key, arr in result.signals().items():
        arr = np.asarray(arr)
        want = 1 if key == "t" else 2
        if arr.ndim != want:
            raise field_error(label, f"/signals/{key}",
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
        "signals": {key: signals[key] for key in SIGNAL_NAMES + OPTIONAL_SIGNAL_NAMES
                    if key in signals},
    }
    # The base64 strings are b64encode's own output, which the schema's pattern (a regular
    # expression run over every character, most of the validation's time) accepts by
    # construction: the document is validated with them empty.
    validate(dict(doc, signals={key: dict(arr, base64="") for key, arr in
                                doc["signals"].items()}), "result")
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
        With ``lam`` from the ``lambda`` signal; ``names``, ``diagnostics`` and ``task``
        copied, ``id`` the document's.

    Raises
    ------
    FlexinvError
        ``invalid_task`` (message "result document ...") if the document is invalid or an
        array does not decode.
    """
    validate(doc, "result")
    arr = {key: decode_array(doc["signals"][key], path=f"/signals/{key}")
           for key in SIGNAL_NAMES + OPTIONAL_SIGNAL_NAMES if key in doc["signals"]}
    return InversionResult(
        success=doc["success"], status=doc["status"], message=doc["message"],
        method=doc["method"], t=arr["t"], q=arr["q"], qd=arr["qd"], qdd=arr["qdd"],
        u=arr["u"], lam=arr["lambda"], r=arr["r"], r_desired=arr["r_desired"],
        names={k: list(v) for k, v in doc["names"].items()},
        diagnostics=copy_json(doc["diagnostics"]),
        task=copy_json(doc["task"]), id=doc["id"], voltage=arr.get("voltage"),
    )
