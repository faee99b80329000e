"""From a task document to a result: validation, model, trajectory, method, limits.

This is the one path every front end takes (``flexinv solve``, the service's workers, the
rig client), so a task means the same everywhere.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexinv.schemas import codec
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import SOLVER_VERSION
from flexinv.solvers.inversion import METHODS, solve_inversion
from flexinv.solvers.model import Model, load_model
from flexinv.solvers.options import InversionTask, options_from_document
from flexinv.solvers.result import InversionResult
from flexinv.solvers.time_scaling import minimal_duration
from flexinv.solvers.trajectories import trajectory_from_document


@dataclass(frozen=True)
class SolvedTask:
    """A solved task: the normalized task, its result id, the model and the result."""

    task: dict[str, Any]
    id: str
    model: Model
    result: InversionResult

    def document(self) -> dict[str, Any]:
        """The result document (``schemas/result.schema.json``)."""
        return codec.encode_result(self.result, self.task, self.id)


@functools.lru_cache(maxsize=32)
def _model(name: str, overrides_json: str) -> Model:
    return load_model(name, json.loads(overrides_json) or None)


def model_for(task: dict[str, Any]) -> Model:
    """The (cached) model of a normalized task, with its parameter overrides."""
    spec = task["model"]
    return _model(spec["name"], json.dumps(spec.get("parameters", {}), sort_keys=True))


def prepare(doc: dict[str, Any]) -> tuple[dict[str, Any], str, Model]:
    """Validate and normalize a task, resolve its model, compute its result id.

    Raises
    ------
    FlexinvError
        ``invalid_task`` or ``unknown_model`` naming the field.
    """
    task = codec.normalize_task(doc)
    if task["method"] not in METHODS:
        raise FlexinvError("invalid_task", f"method {task['method']!r} is not available in "
                           f"this version; available: {sorted(METHODS)}", "/method")
    model = model_for(task)
    return task, codec.result_id(task, model.parameters, SOLVER_VERSION, normalized=True), model


def check_limits(result: InversionResult, model: Model) -> None:
    """Refuse a result that leaves an operating limit of the model (``limit_exceeded``)."""
    for name, m in result.diagnostics.get("limit_margins", {}).items():
        if m["margin"] < 0:
            limit = model.limits[name]
            raise FlexinvError(
                "limit_exceeded",
                f"the {result.method} solution exceeds the {name} limit {limit} by "
                f"{-m['margin']:.4g} at t = {m['time']:.4f} s", "/trajectory",
                {"limit": name, "value": limit, "excess": -m["margin"], "time": m["time"]})


def solve_task(doc: dict[str, Any], enforce_limits: bool = True) -> SolvedTask:
    """Solve a task document in this process.

    Parameters
    ----------
    doc : dict
        A task (``schemas/task.schema.json``), before or after normalization.
    enforce_limits : bool
        Refuse results outside the model's limits (``limit_exceeded``), as the service does.

    Returns
    -------
    SolvedTask
        Its ``result.success`` is False when the solver did not converge.

    Raises
    ------
    FlexinvError
        For invalid tasks and for refusals with a stable error code.
    """
    task, rid, model = prepare(doc)
    traj = trajectory_from_document(task["trajectory"], model.n_r)
    horizon = task["horizon"]
    inv_task = InversionTask(
        trajectory=traj,
        horizon=horizon if horizon == "auto" else (float(horizon[0]), float(horizon[1])),
        sample_time=float(task["sample_time"]),
        w=float(task.get("w", 1.0)))
    options = options_from_document(task["method"], task.get("options"))
    if options.duration == "minimal":
        method = METHODS[task["method"]]
        result = minimal_duration(model, inv_task, options, solver=method,
                                  rel_tol=options.duration_tol)
    else:
        result = solve_inversion(model, inv_task, task["method"], options)
    if result.success and enforce_limits:
        check_limits(result, model)
    if result.success and not np.all(np.isfinite(result.u)):
        raise FlexinvError("solver_failed", "the solution contains non-finite values")
    return SolvedTask(task, rid, model, result)
