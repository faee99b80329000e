"""Typed options of the inversion methods and the task they act on.

One frozen dataclass per method of Table 1 (:class:`RigidOptions`, :class:`RedefinedOptions`,
:class:`ExactOptions`, :class:`AdaptedOptions`, :class:`OptimalOptions`), the fields a
method reads and nothing else. Each field's range is stated once, in its ``metadata``
(:func:`_spec`), and checked by ``__post_init__``; the task schema's ``options`` (``minimum``,
``maximum``, ``exclusiveMinimum``, ``enum``) states the same ranges, which a test compares.
A document's options go through :func:`options_from_document`, which only refuses names the
method does not read and leaves the values to the class.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from flexinv.schemas.errors import FlexinvError


def _spec(default: Any, kind: str, *, minimum: float | None = None,
          maximum: float | None = None, exclusive_minimum: float | None = None,
          choices: tuple | None = None, nullable: bool = False) -> Any:
    """A dataclass field with its range: ``kind`` is ``number``, ``integer`` or ``choice``."""
    return field(default=default, metadata={
        "kind": kind, "minimum": minimum, "maximum": maximum,
        "exclusive_minimum": exclusive_minimum, "choices": choices, "nullable": nullable})


def _describe(meta: dict) -> str:
    if meta["kind"] == "choice":
        return f"one of {list(meta['choices'])}"
    what = "an integer" if meta["kind"] == "integer" else "a finite number"
    bounds = []
    if meta["exclusive_minimum"] is not None:
        bounds.append(f"> {meta['exclusive_minimum']:g}")
    if meta["minimum"] is not None:
        bounds.append(f">= {meta['minimum']:g}")
    if meta["maximum"] is not None:
        bounds.append(f"<= {meta['maximum']:g}")
    text = what + (" " + " and ".join(bounds) if bounds else "")
    return text + (" or null" if meta["nullable"] else "")


def _valid(value: Any, meta: dict) -> bool:
    if value is None:
        return meta["nullable"]
    if meta["kind"] == "choice":
        return value in meta["choices"]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    if meta["kind"] == "integer" and not isinstance(value, int):
        return False
    if not math.isfinite(value):
        return False
    lo, hi, ex = meta["minimum"], meta["maximum"], meta["exclusive_minimum"]
    return ((lo is None or value >= lo) and (hi is None or value <= hi)
            and (ex is None or value > ex))


def check_fields(obj: Any, prefix: str = "/options") -> None:
    """Check every field of a dataclass declared with :func:`_spec` against its range.

    Raises
    ------
    FlexinvError
        ``invalid_task`` "<field> must be <range>, got <value>" at ``<prefix>/<field>``.
    """
    for f in dataclasses.fields(obj):
        meta = f.metadata
        if "kind" not in meta:
            continue
        value = getattr(obj, f.name)
        if not _valid(value, meta):
            raise FlexinvError("invalid_task", f"{f.name} must be {_describe(meta)}, got "
                               f"{value!r}", f"{prefix}/{f.name}")


_POSITIVE = {"exclusive_minimum": 0.0}


@dataclass(frozen=True)
class MethodOptions:
    """Options every method reads."""

    timeout: float | None = _spec(None, "number", nullable=True, **_POSITIVE)
    """Wall-time limit of one solve [s] (enforced by the service's worker pool; in this
    process, IPOPT's ``max_wall_time`` and the SQP's for ``optimal``, and the collocation
    Newton's for ``adapted`` with ``backend: casadi``, which stop unconverged past it);
    None: no limit. A task of method ``exact`` may not give it (:data:`REFUSED_OPTIONS`)."""

    smoothing: float | None = _spec(None, "number", nullable=True, **_POSITIVE)
    """``samples`` trajectories only: the RMS deviation [m] per output coordinate that the
    desired path may take from the samples. The path is then the smoothest clamped quintic
    spline within it (least integral of the squared jerk,
    :func:`flexinv.solvers.trajectories.splines.smoothing_spline`), which keeps measurement
    noise and rounding out of r_d'' and so out of the currents; None: the samples are
    interpolated."""

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class DurationOptions(MethodOptions):
    """Options of the methods that can search the minimal duration (``solvers/time_scaling.py``)."""

    duration: str | None = _spec(None, "choice", choices=("minimal",), nullable=True)
    """``minimal`` replaces the trajectory's duration by the shortest one of the same path
    profile whose solution stays within the model's limits; None keeps the given one."""

    duration_tol: float = _spec(1e-5, "number", **_POSITIVE)
    """Relative tolerance of the minimal duration [-] (``duration: minimal`` only)."""


@dataclass(frozen=True)
class RigidOptions(DurationOptions):
    """Options of method ``rigid`` (Table 1, first row)."""


@dataclass(frozen=True)
class RedefinedOptions(DurationOptions):
    """Options of method ``redefined``: the causal IVP of the redefined output (Eq. 21)."""

    integrator: str = _spec("rk4", "choice", choices=("rk4", "dop853"))
    """``rk4`` (classical Runge-Kutta in CasADi, steps aligned to the samples, r_d
    evaluated exactly at every stage) or ``dop853`` (scipy, adaptive, step bounded by
    ``max_step``)."""

    rtol: float = _spec(1e-10, "number", **_POSITIVE)
    """Relative tolerance of ``dop853`` [-]."""

    atol: float = _spec(1e-12, "number", **_POSITIVE)
    """Absolute tolerance of ``dop853`` [m, m/s]."""

    max_step: float | None = _spec(None, "number", nullable=True, **_POSITIVE)
    """Largest integration step [s]; None is the sample time, so that no step can pass
    over the start of a motion after a rest phase."""

    tail_tol: float = _spec(1e-9, "number", **_POSITIVE)
    """Neglected tail of the internal dynamics after the motion with ``horizon: auto`` [m];
    sizes the postactuation window."""


@dataclass(frozen=True)
class ExactOptions(DurationOptions):
    """Options of method ``exact``: stable inversion as a two-point BVP (Sect. 3.2.5)."""

    backend: str = _spec("casadi", "choice", choices=("casadi", "scipy_bvp"))
    """``casadi`` (direct collocation, Newton) or ``scipy_bvp`` (the peer,
    ``scipy.integrate.solve_bvp``)."""

    scheme: str = _spec("radau", "choice", choices=("radau", "legendre"))
    """Collocation points, ``radau`` (Radau IIA) or ``legendre`` (Gauss-Legendre)."""

    degree: int = _spec(7, "integer", minimum=1, maximum=9)
    """Collocation polynomial degree (points per interval) [-]."""

    intervals: int | None = _spec(None, "integer", minimum=10, maximum=200000, nullable=True)
    """Number of collocation intervals (``adapted`` mesh: in the active window, the coarse
    ones on top); None sizes them at 10 ms (``uniform``: over the horizon, at least 10)."""

    mesh: str = _spec("adapted", "choice", choices=("adapted", "uniform"))
    """``adapted`` (uniform intervals over the motion and its pre- and postactuation
    windows, growing geometrically in the rest phases outside them, where the internal
    dynamics has decayed below ``tail_tol``) or ``uniform``."""

    tol: float | None = _spec(None, "number", nullable=True, **_POSITIVE)
    """Solver tolerance; None is the backend's default: 1e-10 (inf-norm of the collocation
    residual, ``casadi``) or 1e-8 (``solve_bvp``'s tol, ``scipy_bvp``)."""

    max_iter: int = _spec(50, "integer", minimum=1, maximum=1000)
    """Newton iteration limit [-] (``casadi``)."""

    tail_tol: float = _spec(1e-9, "number", **_POSITIVE)
    """Neglected tail of the internal dynamics before and after the motion with
    ``horizon: auto`` [m]; sizes the pre- and postactuation windows."""

    rootfinder: str = _spec("newton", "choice", choices=("newton", "fast_newton"))
    """``newton`` (backtracking line search) or ``fast_newton`` (full steps); both solve each
    step by static condensation of the intervals and a banded LU."""


@dataclass(frozen=True)
class AdaptedOptions(ExactOptions, RedefinedOptions):
    """Options of method ``adapted`` (end of Sect. 4.2): the exact inversion, then the
    redefined one of the adapted trajectory, so the options of both."""

    def exact(self) -> ExactOptions:
        """The options of the exact inversion step."""
        return _subset(ExactOptions, self)

    def redefined(self) -> RedefinedOptions:
        """The options of the redefined inversion step."""
        return _subset(RedefinedOptions, self)


def _subset(cls: type, options: Any) -> Any:
    return cls(**{f.name: getattr(options, f.name) for f in dataclasses.fields(cls)})


#: default NLP tolerance and iteration limit of method ``optimal``
DEFAULT_NLP_TOL = 1e-9
DEFAULT_NLP_MAX_ITER = 500


@dataclass(frozen=True)
class OptimalOptions(MethodOptions):
    """Options of method ``optimal``: the OCP under the model's limits."""

    degree: int = _spec(3, "integer", minimum=1, maximum=9)
    """Radau collocation degree of the OCP [-]."""

    intervals: int | None = _spec(None, "integer", minimum=10, maximum=200000, nullable=True)
    """Collocation intervals; None: 5 ms each."""

    tol: float = _spec(DEFAULT_NLP_TOL, "number", **_POSITIVE)
    """NLP tolerance (IPOPT ``tol``; SQP: relative decrease of the objective in the last
    step, at least 1e-8, with the constraint violation below 1e-7) [-]."""

    max_iter: int = _spec(DEFAULT_NLP_MAX_ITER, "integer", minimum=1, maximum=1000)
    """NLP iteration limit [-]."""

    tail_tol: float = _spec(1e-9, "number", **_POSITIVE)
    """Neglected tail for the auto horizon [m] (as for ``exact``)."""

    solver: str = _spec("auto", "choice", choices=("auto", "interior", "ipopt", "sqp"))
    """``interior`` (our primal-dual interior point on the stage-wise NLP, exact Hessian,
    a Riccati recursion per step: ``solvers/ocp_interior.py``), ``ipopt`` (IPOPT on the
    interval form, exact Hessian), ``sqp`` (Gauss-Newton SQP, QP subproblems condensed per
    collocation interval and solved by OSQP) or ``auto``: ``interior``, and IPOPT with a
    tube or where the interior point does not apply or does not converge (see
    :attr:`nlp_solver`)."""

    linear_solver: str = _spec("mumps", "choice", choices=("mumps", "spral"))
    """IPOPT's sparse linear solver, ``mumps`` (run with mumps_scaling = 0) or ``spral``."""

    weight_tracking: float = _spec(1e6, "number", **_POSITIVE)
    """W of the tracking term W |r - r_d|^2 [1/(m^2 s)] (1 mm held 1 s costs 1)."""

    weight_current: float = _spec(1e-6, "number", minimum=0.0)
    """rho of the effort term rho |u|^2 [1/(A^2 s)] (a regularization)."""

    weight_current_rate: float = _spec(1e-9, "number", minimum=0.0)
    """sigma of the rate term sigma |u'|^2 [s/A^2] (against chattering between control
    points)."""

    tube: float | None = _spec(None, "number", nullable=True, **_POSITIVE)
    """Radius [m] of the path constraint |r(q) - r_d| <= tube at every collocation point;
    None: no tube. Solver ``ipopt`` only."""

    warm_start: str = _spec("auto", "choice", choices=("auto", "exact", "rigid"))
    """Initial guess: ``exact`` (the exact inversion at the collocation points), ``rigid``,
    or ``auto`` (exact, falling back to rigid when exact inversion fails)."""

    route: str = _spec("auto", "choice", choices=("auto", "nlp"))
    """``auto``: the exact inversion is the answer when it keeps every limit and the
    current weights are negligible (``flexinv.solvers.optimal_inversion``), else the NLP;
    ``nlp``: always build and solve the NLP."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.tube is not None and self.solver == "sqp":
            raise FlexinvError("invalid_task", "tube must be null with solver sqp (the SQP "
                               "does not converge with the tube's rows), got "
                               f"{self.tube!r}", "/options/tube")
        if self.tube is not None and self.solver == "interior":
            raise FlexinvError("invalid_task", "tube must be null with solver interior (its "
                               "stage-wise NLP has no tube rows), got "
                               f"{self.tube!r}", "/options/tube")

    @property
    def nlp_solver(self) -> str:
        """The solver ``solver`` names: ``auto`` is ``interior``, or ``ipopt`` with a
        tube (the interior point's stage-wise NLP has no tube rows)."""
        if self.solver != "auto":
            return self.solver
        return "ipopt" if self.tube is not None else "interior"

    @property
    def duration(self) -> None:
        """No duration search for ``optimal``: the limits are its constraints."""
        return None


#: the options class of each method
METHOD_OPTIONS: dict[str, type[MethodOptions]] = {
    "rigid": RigidOptions,
    "redefined": RedefinedOptions,
    "exact": ExactOptions,
    "adapted": AdaptedOptions,
    "optimal": OptimalOptions,
}


#: the methods that read the output weight ``w`` (the paper, Eq. 32); the task schema
#: requires it for exactly these
WEIGHTED_METHODS = frozenset({"redefined", "adapted"})

#: options a method reads only when another option has one of some values: (option, the
#: option it depends on, those values)
CONDITIONAL_OPTIONS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("duration_tol", "duration", ("minimal",)),
    ("rtol", "integrator", ("dop853",)),
    ("atol", "integrator", ("dop853",)),
    ("max_iter", "backend", ("casadi",)),
    ("rootfinder", "backend", ("casadi",)),
    ("linear_solver", "solver", ("ipopt",)),
)


#: options a method's class carries for internal use but a task of that method may not
#: give: method -> option -> what to do instead. The exact inversion is one Newton solve
#: whose work the task fixes (its mesh and iteration limit); a service's time limit bounds
#: it as it bounds every task.
REFUSED_OPTIONS: dict[str, dict[str, str]] = {
    "exact": {"timeout": "bound the exact inversion's work with options.max_iter (Newton "
                         "iterations) and options.intervals (the mesh) instead; a service's "
                         "time limit (flexinv serve --task-timeout) bounds every task"},
}


def option_names(method: str) -> frozenset[str]:
    """The options a task of ``method`` may give (those it reads)."""
    return frozenset(f.name for f in dataclasses.fields(METHOD_OPTIONS[method])
                     if f.name not in REFUSED_OPTIONS.get(method, {}))


def options_from_document(method: str, doc: dict[str, Any] | None) -> MethodOptions:
    """The options of ``method`` from a task's ``options``.

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``/method`` for an unknown method; at ``/options/<name>`` for
        an option the method does not read (naming it and the ones it reads), one it may
        not give (:data:`REFUSED_OPTIONS`, saying what to do instead), one it
        ignores under the other options given (:data:`CONDITIONAL_OPTIONS`) or a value
        out of range.
    """
    if method not in METHOD_OPTIONS:
        raise FlexinvError("invalid_task", f"unknown method {method!r}; known: "
                           f"{sorted(METHOD_OPTIONS)}", "/method")
    doc = dict(doc or {})
    allowed = option_names(method)
    for key in doc:
        instead = REFUSED_OPTIONS.get(method, {}).get(key)
        if instead is not None:
            raise FlexinvError("invalid_task", f"option {key!r} is not accepted by method "
                               f"{method!r}: remove it; {instead}", f"/options/{key}")
        if key not in allowed:
            raise FlexinvError("invalid_task", f"option {key!r} does not apply to method "
                               f"{method!r} (it reads {sorted(allowed)})", f"/options/{key}")
    options = METHOD_OPTIONS[method](**doc)
    for key, dependency, values in CONDITIONAL_OPTIONS:
        if key in doc and dependency in allowed and getattr(options, dependency) not in values:
            raise FlexinvError(
                "invalid_task", f"option {key!r} is ignored by method {method!r} with "
                f"{dependency} {getattr(options, dependency)!r} (it is read with {dependency} "
                f"{' or '.join(map(repr, values))})", f"/options/{key}")
    return options


@dataclass(frozen=True)
class InversionTask:
    """What to invert: the desired trajectory on a time grid, and the output weight.

    Checks itself with the task schema's ranges (``invalid_task`` at ``/sample_time``,
    ``/horizon``, ``/w``), except the schema's largest sample time (0.1 s), a limit of task
    documents only; a finite pair ``horizon`` is stored as a tuple of floats.

    Attributes
    ----------
    trajectory : DesiredTrajectory
        r_d(t) with its derivatives (``flexinv.solvers.trajectories``).
    horizon : tuple of float or "auto"
        [t0, tF] of the result [s], t0 < tF; ``auto`` adds pre- and postactuation windows.
    sample_time : float
        Output sample time [s], finite and > 0 (the rig's 0.5 ms by default).
    w : float
        Output weight in [0, 1] for ``redefined`` (Eq. 32); 1 for ``exact``, ignored by
        ``rigid``.
    """

    trajectory: Any
    horizon: tuple[float, float] | str = "auto"
    sample_time: float = 5e-4
    w: float = 1.0
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        dt = self.sample_time
        if (isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt)
                or not dt > 0):
            raise FlexinvError("invalid_task", f"sample_time must be a finite number > 0 [s], "
                               f"got {dt!r}", "/sample_time")
        w = self.w
        if (isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w)
                or not 0 <= w <= 1):
            raise FlexinvError("invalid_task", f"w must be a number >= 0 and <= 1, got {w!r}",
                               "/w")
        horizon = self.horizon
        if isinstance(horizon, str):
            if horizon != "auto":
                raise FlexinvError("invalid_task", f"horizon must be 'auto' or [t0, tF], got "
                                   f"{horizon!r}", "/horizon")
            return
        try:
            t0, tF = (float(x) for x in horizon)
        except (TypeError, ValueError) as exc:
            raise FlexinvError("invalid_task", f"horizon must be 'auto' or [t0, tF], got "
                               f"{horizon!r}", "/horizon") from exc
        if not (math.isfinite(t0) and math.isfinite(tF) and tF > t0):
            raise FlexinvError("invalid_task", f"horizon must be [t0, tF] with finite "
                               f"t0 < tF, got {list(horizon)}", "/horizon")
        object.__setattr__(self, "horizon", (t0, tF))
