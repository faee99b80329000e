"""From a task document to a result: validation, model, trajectory, method, limits.

This is the one path every front end takes (``flexinv solve``, the service's workers, the
rig client, and :func:`solve`, the Python call, which writes its arguments as a task
document first), so a task means the same everywhere.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flexinv.schemas import ids, model_source, validation
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import SOLVER_VERSION, limits
from flexinv.solvers.model import (
    MODEL_KINDS,
    Model,
    builtin_document,
    builtin_model_names,
    installed_model_digest,
    installed_model_names,
    load_model,
    mechanism_model_names,
)
from flexinv.solvers.options import (
    METHOD_OPTIONS,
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
from flexinv.solvers.trajectories import (
    DesiredTrajectory,
    SampledTrajectory,
    trajectory_from_document,
)

log = logging.getLogger(__name__)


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


class ModelCache:
    """Models built from tasks, bounded, the least recently used dropped first.

    A key is what the model is (the canonical hash of its model document, or the name of a
    hand-written or installed model) with the task's parameter overrides, so a model built
    once, with the compiled functions the solvers attach to it, serves every later task of
    the same document, and a changed document never finds the model of the old one.

    Parameters
    ----------
    size : int
        Most models kept (the service's ``ServiceConfig.model_cache_size``).
    """

    def __init__(self, size: int = 32):
        self._models: OrderedDict[tuple[str, str], Model] = OrderedDict()
        self._lock = threading.Lock()
        #: models built from a model document (not found in the cache) since this cache
        #: was made
        self.document_builds = 0
        self.size = 0
        self.resize(size)

    def resize(self, size: int) -> None:
        """Keep at most ``size`` (>= 1) models from now on."""
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"model cache size must be an integer >= 1, got {size!r}")
        with self._lock:
            self.size = size
            while len(self._models) > size:
                self._models.popitem(last=False)

    def get(self, key: tuple[str, str], build: Callable[[], Model],
            document: bool = False) -> Model:
        """The model of ``key``, built by ``build()`` (outside the lock) if absent;
        ``document``: it is built from a model document (counted, :attr:`document_builds`)."""
        with self._lock:
            model = self._models.get(key)
            if model is not None:
                self._models.move_to_end(key)
                return model
        model = build()
        with self._lock:
            self.document_builds += document
            self._models[key] = model
            self._models.move_to_end(key)
            while len(self._models) > self.size:
                self._models.popitem(last=False)
        return model

    def keys(self) -> list[tuple[str, str]]:
        """The keys held, least recently used first."""
        with self._lock:
            return list(self._models)


#: the models of this process's tasks
MODELS = ModelCache()


@dataclass(frozen=True)
class ModelRef:
    """What a task's model resolves to, before any model is built."""

    name: str
    document: dict[str, Any] | None
    """The model document to build from; None: a hand-written or installed model, by name."""
    digest: str | None
    """The document's canonical hash (:func:`~flexinv.schemas.model_source.document_digest`),
    part of the result id; None for the hand-written built-ins."""


def model_ref(task: dict[str, Any], documents: Mapping[str, Mapping[str, Any]] | None = None
              ) -> ModelRef:
    """Resolve a normalized task's ``model``: a document inline, a served document
    (``documents``, by name), a built-in, a shipped mechanism document or an installed model
    class (entry-point group ``flexinv.models``).

    Raises
    ------
    FlexinvError
        ``unknown_model`` at ``/model/name``; ``invalid_task`` for a ``model.file`` (read
        by :func:`~flexinv.schemas.model_source.inline_model_file` first).
    """
    spec = task["model"]
    if "document" in spec:
        doc = spec["document"]
        return ModelRef(doc["name"], doc, model_source.document_digest(doc))
    if "file" in spec:
        raise FlexinvError("invalid_task", "task field /model/file: a model file is read by "
                           "the front end (flexinv solve, flexinv batch, solve_task(base=...))"
                           "; here the model must be a name or a document", "/model/file")
    name = spec["name"]
    if documents and name in documents:
        doc = dict(documents[name])
        return ModelRef(name, doc, model_source.document_digest(doc))
    if name in MODEL_KINDS:
        return ModelRef(name, None, None)
    if name in mechanism_model_names():
        doc = builtin_document(name)
        return ModelRef(name, doc, model_source.document_digest(doc))
    installed = installed_model_digest(name)
    if installed is not None:
        return ModelRef(name, None, installed)
    served = sorted(documents or ())
    raise FlexinvError("unknown_model", f"unknown model {name!r}; built-in models: "
                       f"{builtin_model_names()}, mechanism documents: "
                       f"{mechanism_model_names()}, installed: {installed_model_names()}"
                       + (f", served documents: {served}" if served else ""), "/model/name")


def _build(ref: ModelRef, overrides: dict[str, Any], options: dict[str, Any]) -> Model:
    if ref.document is None:
        return load_model(ref.name, overrides or None, options=options or None)
    try:
        return load_model(ref.document, overrides or None, options=options or None)
    except FlexinvError as exc:  # a mechanism's fields are under the task's model.document
        if not exc.path.startswith("/model/mechanism") or ref.name in mechanism_model_names():
            raise
        raise FlexinvError(exc.code, str(exc).replace("/model/mechanism",
                                                      "/model/document/mechanism"),
                           "/model/document" + exc.path[len("/model"):], exc.details) from exc


def model_for(task: dict[str, Any], documents: Mapping[str, Mapping[str, Any]] | None = None
              ) -> Model:
    """The (cached, :data:`MODELS`) model of a normalized task, with its parameter
    overrides and its kinematics options (``model.options``); ``documents``: the model
    documents served by name (:func:`model_ref`)."""
    ref = model_ref(task, documents)
    overrides = task["model"].get("parameters", {})
    options = task["model"].get("options", {})
    key = (ref.digest or f"name:{ref.name}", json.dumps([overrides, options], sort_keys=True))
    return MODELS.get(key, lambda: _build(ref, overrides, options),
                      document=ref.document is not None)


def _normalized(doc: dict[str, Any], base: str | Path | None, files: bool) -> dict[str, Any]:
    """The validated, normalized task, its model file (if any, and if ``files``) inline."""
    if files:
        doc = model_source.inline_model_file(doc, base)
    else:
        model_source.refuse_model_file(doc)
    task = validation.normalize_task(doc)
    # the options' table has the methods' names (the same as the solvers' table,
    # solvers.inversion.METHODS), without importing the solvers: the service admits tasks
    # with this module
    if task["method"] not in METHOD_OPTIONS:
        raise FlexinvError("invalid_task", f"method {task['method']!r} is not available in "
                           f"this version; available: {sorted(METHOD_OPTIONS)}", "/method")
    if "w" in task and task["method"] not in WEIGHTED_METHODS:
        raise FlexinvError("invalid_task", f"w does not apply to method {task['method']!r} "
                           f"(it is read by {' and '.join(sorted(WEIGHTED_METHODS))}): "
                           f"remove it, or choose one of those for the weighted output of "
                           f"Eq. 32", "/w")
    # every option checked here, so that the service refuses a task before queueing it
    options_from_document(task["method"], task.get("options"))
    return task


def prepare(doc: dict[str, Any], documents: Mapping[str, Mapping[str, Any]] | None = None, *,
            base: str | Path | None = None, files: bool = True
            ) -> tuple[dict[str, Any], str, Model]:
    """Validate and normalize a task, resolve its model, compute its result id.

    Parameters
    ----------
    doc : dict
        A task document.
    documents : mapping, optional
        Model documents served by name (``flexinv serve --models DIR``).
    base : str or Path, optional
        The folder a ``model.file`` is relative to (the task file's); None: the working
        directory.
    files : bool
        Read a ``model.file``; False (the service): refuse it with ``invalid_task``.

    Raises
    ------
    FlexinvError
        ``invalid_task`` or ``unknown_model`` naming the field.
    """
    task = _normalized(doc, base, files)
    model = model_for(task, documents)
    digest = model_ref(task, documents).digest
    return task, ids.result_id(task, model.parameters, SOLVER_VERSION, normalized=True,
                               model_digest=digest), model


def identify(doc: dict[str, Any], documents: Mapping[str, Mapping[str, Any]] | None = None
             ) -> tuple[dict[str, Any], str, ModelRef, Model | None]:
    """Validate a task that came over the network and compute its result id, building no
    model from a document: that is the worker's work, under the task's time limit.

    A hand-written or installed model is built (and cached) here as by :func:`prepare`;
    a document's parameters with the task's overrides give the id, and the model's own
    checks of them run in the worker. A ``model.file`` is refused (``invalid_task``).

    Returns
    -------
    (dict, str, ModelRef, Model or None)
        The normalized task, its result id (equal to :func:`prepare`'s), what its model
        is, and the model unless it comes from a document.
    """
    task = _normalized(doc, None, files=False)
    ref = model_ref(task, documents)
    if ref.document is None:
        model = model_for(task, documents)
        params = model.parameters
    else:
        model = None
        params = dict(ref.document["parameters"])
        params.update(task["model"].get("parameters", {}))
    return task, ids.result_id(task, params, SOLVER_VERSION, normalized=True,
                               model_digest=ref.digest), ref, model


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
    from flexinv.solvers.stable_inversion import boundary_value_problem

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


def smoothed_task(task: InversionTask, options: MethodOptions
                  ) -> tuple[InversionTask, str | None]:
    """The task with its sampled path smoothed by ``options.smoothing``; without it, the
    same task, with a warning when the samples are noisy enough to make r_d'' ripple.

    Returns
    -------
    task : InversionTask
    warning : str or None
        The noisy-path warning (also logged), or None.

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``/options/smoothing`` for a trajectory other than samples.
    """
    traj = task.trajectory
    if options.smoothing is not None:
        if not isinstance(traj, SampledTrajectory):
            raise FlexinvError("invalid_task", f"option 'smoothing' applies to samples "
                               f"trajectories only, not to kind {traj.kind!r}",
                               "/options/smoothing")
        return dataclasses.replace(task, trajectory=traj.smoothed(options.smoothing)), None
    noise = traj.noise() if isinstance(traj, SampledTrajectory) else None
    if noise is None:
        return task, None
    text = (f"the sampled path is noisy: about {noise['noise']:.3g} m RMS of noise (rounding "
            f"or measurement) makes its interpolated acceleration ripple by up to "
            f"{noise['ripple']:.3g} m/s^2 (its smooth peak is {noise['peak']:.3g} m/s^2), "
            f"and the currents follow; set options.smoothing to about "
            f"{noise['noise']:.2g} m to smooth the path within that tolerance")
    log.warning("%s", text)
    return task, text


def solve_task(doc: dict[str, Any], enforce_limits: bool = True,
               max_horizon: float | None = MAX_HORIZON,
               max_samples: int | None = MAX_SAMPLES, *,
               documents: Mapping[str, Mapping[str, Any]] | None = None,
               base: str | Path | None = None, files: bool = True) -> SolvedTask:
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
    documents : mapping, optional
        Model documents served by name (``flexinv serve --models DIR``).
    base : str or Path, optional
        The folder a ``model.file`` is relative to (the task file's); None: the working
        directory. The result's task carries the document inline.
    files : bool
        Read a ``model.file``; False (the service's workers): refuse it.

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
    # the solvers are imported here, not with this module (see _normalized)
    from flexinv.solvers.inversion import METHODS, solve_inversion
    from flexinv.solvers.post_processing import coarse_sampling
    from flexinv.solvers.time_scaling import minimal_duration
    from flexinv.solvers.workspace import WORKSPACE_CODES, restate

    task, rid, model = prepare(doc, documents, base=base, files=files)
    traj = trajectory_from_document(task["trajectory"], model.n_r)
    check_task_size(task, model, traj, max_horizon, max_samples)
    horizon = task["horizon"]
    inv_task = InversionTask(
        trajectory=traj,
        horizon=horizon if horizon == "auto" else (float(horizon[0]), float(horizon[1])),
        sample_time=float(task["sample_time"]),
        w=float(task.get("w", 1.0)))
    options = options_from_document(task["method"], task.get("options"))
    inv_task, noisy = smoothed_task(inv_task, options)
    warnings = [noisy] if noisy else []
    check_horizon(model, inv_task, task["method"], options)
    try:
        if options.duration == "minimal":
            method = METHODS[task["method"]]
            result = minimal_duration(model, inv_task, options, solver=method,
                                      rel_tol=options.duration_tol)
        else:
            result = solve_inversion(model, inv_task, task["method"], options)
    except FlexinvError as exc:
        if exc.code not in WORKSPACE_CODES:
            raise
        fields = {k: v for k, v in task["trajectory"].items()
                  if isinstance(v, list) and len(v) == model.n_r
                  and all(isinstance(x, int | float) for x in v)}
        raise restate(exc, model, inv_task.trajectory, fields) from None
    if result.success and enforce_limits:
        check_limits(result, model)
    if result.success and not np.all(np.isfinite(result.u)):
        raise FlexinvError("solver_failed", "the solution contains non-finite values")
    if result.success:
        coarse = coarse_sampling(result, model)
        if coarse is not None:
            log.warning("%s; solve with a smaller sample_time to run it", coarse)
            warnings.append(coarse)
    if warnings:
        result.diagnostics.setdefault("warnings", []).extend(warnings)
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
        spec = model.task_model()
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
        The model (:func:`flexinv.load_model`, its parameter overrides and options go into
        the task), or a built-in model name.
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
