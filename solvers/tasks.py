"""From a task document to a result: validation, model, trajectory, method, limits.

This is the one path every front end takes (``flexinv solve``, the service's workers, the
rig client, and :func:`solve`, the Python call, which writes its arguments as a task
document first), so a task means the same everywhere.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from flexinv.schemas import ids, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import SOLVER_VERSION, limits
from flexinv.solvers.inversion import METHODS, solve_inversion
from flexinv.solvers.model import Model, load_model
from flexinv.solvers.options import (
    WEIGHTED_METHODS,
    AdaptedOptions,
    ExactOptions,
    InversionTask,
    MethodOptions,
    options_from_document,
)
from flexinv.solvers.result import InversionResult, encode_result
from flexinv.solvers.sample_grid import (
    MAX_HORIZON,
    MAX_SAMPLES,
    REST_MARGIN,
    check_size,
    result_bytes_per_sample,
)
from flexinv.solvers.stable_inversion import boundary_value_problem
from flexinv.solvers.time_scaling import minimal_duration
from flexinv.solvers.trajectories import DesiredTrajectory, trajectory_from_document


@dataclass(frozen=True)
class SolvedTask:
    """A solved task: the normalized task, its result id, the model and the result."""

    task: dict[str, Any]
    id: str
    model: Model
    result: InversionResult

    def document(self) -> dict[str, Any]:
        """The result document (``schemas/result.schema.json``)."""
        return encode_result(self.result, self.task, self.id)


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
    task = validation.normalize_task(doc)
    if task["method"] not in METHODS:
        raise FlexinvError("invalid_task", f"method {task['method']!r} is not available in "
                           f"this version; available: {sorted(METHODS)}", "/method")
    if "w" in task and task["method"] not in WEIGHTED_METHODS:
        raise FlexinvError("invalid_task", f"w does not apply to method {task['method']!r} "
                           f"(it is read by {' and '.join(sorted(WEIGHTED_METHODS))})", "/w")
    model = model_for(task)
    return task, ids.result_id(task, model.parameters, SOLVER_VERSION, normalized=True), model


def check_limits(result: InversionResult, model: Model) -> None:
    """Refuse a result that leaves an operating limit of the model (``limit_exceeded``,
    :func:`flexinv.solvers.limits.check_limits` on its ``limit_margins``)."""
    limits.check_limits(model, result.diagnostics.get("limit_margins", {}), result.method,
                        f"the {result.method} solution")


def check_task_size(task: dict[str, Any], model: Model, trajectory: DesiredTrajectory,
                    max_horizon: float | None = MAX_HORIZON,
                    max_samples: int | None = MAX_SAMPLES) -> None:
    """Refuse a normalized task whose result is too long or too large before any work
    (``too_large``, :func:`~flexinv.solvers.sample_grid.check_size`); None: no cap."""
    check_size(task["horizon"], float(task["sample_time"]), trajectory.t_motion,
               result_bytes_per_sample(model.n_q, model.n_u, model.n_c, model.n_r),
               math.inf if max_horizon is None else max_horizon,
               math.inf if max_samples is None else max_samples)


#: methods whose horizon must hold the whole motion: the stable inversion's BVP (and the
#: adapted and optimal methods built on it) has its boundary conditions at the rest poses
#: around the motion (the paper, Eqs. 26 to 30); rigid and redefined (causal) solve any
#: window of it
WHOLE_MOTION_METHODS = frozenset({"exact", "adapted", "optimal"})


def _windows(model: Model, task: InversionTask, options: MethodOptions
             ) -> tuple[float, float] | None:
    """The pre- and postactuation windows [s] of the exact inversion that the auto horizon
    adds, or None if its zero dynamics is not hyperbolic."""
    exact = options.exact() if isinstance(options, AdaptedOptions) else \
        ExactOptions(tail_tol=options.tail_tol)
    try:
        bvp = boundary_value_problem(model, task, exact)
    except FlexinvError:
        return None
    return bvp.pre, bvp.post


def check_horizon(model: Model, task: InversionTask, method: str,
                  options: MethodOptions) -> None:
    """Refuse an explicit horizon that cuts the motion for a method that needs all of it
    (:data:`WHOLE_MOTION_METHODS`).

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``/horizon``, naming the horizon the motion needs and the pre-
        and postactuation windows of the exact inversion.
    """
    if task.horizon == "auto" or method not in WHOLE_MOTION_METHODS:
        return
    t0, tF = task.horizon
    t_a, t_b = (float(x) for x in task.trajectory.t_motion)
    eps = 1e-9 * max(1.0, abs(t_a), abs(t_b))
    if t0 <= t_a + eps and tF >= t_b - eps:
        return
    text = (f"horizon [{t0:g}, {tF:g}] s cuts the motion ({t_a:g} to {t_b:g} s): method "
            f"{method} needs a horizon from at most {t_a:g} to at least {t_b:g} s")
    details: dict[str, Any] = {"motion": [t_a, t_b]}
    windows = _windows(model, task, options)
    if windows is not None:
        pre, post = windows
        auto = (t_a - max(pre, REST_MARGIN), t_b + max(post, REST_MARGIN))
        text += (f"; horizon \"auto\" gives [{auto[0]:.6g}, {auto[1]:.6g}] s, with the "
                 f"exact inversion's preactuation window of {pre:.4g} s and postactuation "
                 f"window of {post:.4g} s")
        details.update(preactuation_window=pre, postactuation_window=post, auto=list(auto))
    raise FlexinvError("invalid_task", text, "/horizon", details)


def solve_task(doc: dict[str, Any], enforce_limits: bool = True,
               max_horizon: float | None = MAX_HORIZON,
               max_samples: int | None = MAX_SAMPLES) -> SolvedTask:
    """Solve a task document in this process.

    Parameters
    ----------
    doc : dict
        A task (``schemas/task.schema.json``), before or after normalization.
    enforce_limits : bool
        Refuse results outside the model's limits (``limit_exceeded``), as the service does.
    max_horizon, max_samples : float, int or None
        Caps of the result's window [s] and sample count, checked before any work
        (:func:`check_task_size`; the service's defaults); None: no cap.

    Returns
    -------
    SolvedTask
        Its ``result.success`` is False when the solver did not converge.

    Raises
    ------
    FlexinvError
        For invalid tasks and for refusals with a stable error code (``too_large`` past
        the caps).
    """
    task, rid, model = prepare(doc)
    traj = trajectory_from_document(task["trajectory"], model.n_r)
    check_task_size(task, model, traj, max_horizon, max_samples)
    horizon = task["horizon"]
    inv_task = InversionTask(
        trajectory=traj,
        horizon=horizon if horizon == "auto" else (float(horizon[0]), float(horizon[1])),
        sample_time=float(task["sample_time"]),
        w=float(task.get("w", 1.0)))
    options = options_from_document(task["method"], task.get("options"))
    check_horizon(model, inv_task, task["method"], options)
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
    return SolvedTask(task, rid, model, dataclasses.replace(result, task=task, id=rid))


def _plain(value: Any) -> Any:
    """NumPy scalars and arrays as Python numbers and lists, tuples as lists; anything else
    as it is, so the task's validation judges (and names) exactly what was passed."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def task_document(model: Model | str, trajectory: DesiredTrajectory, method: str = "exact", *,
                  horizon: Any = "auto", sample_time: float = 5e-4, w: float | None = None,
                  **options: Any) -> dict[str, Any]:
    """The task document (``schemas/task.schema.json``) of the arguments of :func:`solve`.

    Only the types of ``model`` and ``trajectory`` are checked here; every value is
    checked where a task document's are (:func:`prepare`, :func:`solve_task`).

    Raises
    ------
    TypeError
        If ``model`` is neither a :class:`~flexinv.solvers.model.Model` nor a model name, or
        ``trajectory`` is not a trajectory object.
    ValueError
        If ``model`` carries a payload (a plant-only effect that no task describes).
    """
    if isinstance(model, Model):
        if model.payload:
            raise ValueError(f"model: a payload ({model.payload} kg) acts on the plant only; "
                             "a task's model has none")
        spec = {"name": model.name, "parameters": model.parameter_overrides()}
    elif isinstance(model, str):
        spec = {"name": model, "parameters": {}}
    else:
        raise TypeError(f"model must be a Model (flexinv.load_model) or a model name, got "
                        f"{type(model).__name__}")
    if not isinstance(trajectory, DesiredTrajectory):
        raise TypeError(f"trajectory must be a trajectory object (flexinv.Line, flexinv.Arc, "
                        f"...), got {type(trajectory).__name__}")
    doc: dict[str, Any] = {
        "schema": validation.TASK_SCHEMA, "model": spec, "method": method,
        "trajectory": trajectory.to_document(), "horizon": _plain(horizon),
        "sample_time": _plain(sample_time)}
    if w is not None:
        doc["w"] = _plain(w)
    if options:
        doc["options"] = {key: _plain(value) for key, value in options.items()}
    return doc


def solve(model: Model | str, trajectory: DesiredTrajectory, method: str = "exact", *,
          horizon: Any = "auto", sample_time: float = 5e-4, w: float | None = None,
          **options: Any) -> InversionResult:
    """Compute the feedforward that makes the model's end-effector follow ``trajectory``.

    The arguments are written as a task document (:func:`task_document`) and solved by
    :func:`solve_task`: the checks, the limits and the result id are those of the same
    task sent to ``flexinv solve`` or to the service.

    Parameters
    ----------
    model : Model or str
        The model (:func:`flexinv.load_model`, its parameter overrides go into the task), or
        a built-in model name.
    trajectory : DesiredTrajectory
        The desired end-effector trajectory r_d(t) (``flexinv.Line``, ``Arc``, ``Circle``,
        ``Rest``, ``Sequence``, ``Samples``, ``Waypoints``) [m, s].
    method : str
        ``rigid``, ``redefined`` (needs ``w``), ``exact`` (stable inversion), ``adapted``
        (needs ``w``) or ``optimal``.
    horizon : "auto" or (float, float)
        The time window [t0, tF] [s] of the result; ``"auto"`` sizes the pre- and
        postactuation windows from the zero-dynamics eigenvalues.
    sample_time : float
        Spacing of the result's samples [s] (the rig's 0.5 ms by default).
    w : float, optional
        Output redefinition weight in [0, 1] (the paper, Eq. 32), for ``redefined`` and
        ``adapted``.
    **options
        Numerical options of the method (the task's ``options``: ``degree``,
        ``intervals``, ``tol``, ``duration="minimal"``, ...).

    Returns
    -------
    InversionResult
        ``success`` False (with ``status`` and ``message``) when the solver did not
        converge; it carries its ``task`` and ``id``.

    Raises
    ------
    TypeError
        If ``model`` or ``trajectory`` is not of a type above.
    FlexinvError
        A ``ValueError`` whose ``path`` names the argument (``/sample_time``,
        ``/options/degree``, ``/trajectory/duration``) for an invalid value, exactly as
        :func:`solve_task` names the field of the task document; or a refusal with a stable
        code (``limit_exceeded``, ``outside_workspace``, ...).
    """
    doc = task_document(model, trajectory, method, horizon=horizon, sample_time=sample_time,
                        w=w, **options)
    return solve_task(doc).result
