"""Typed options of the inversion methods (style rule 4) and the task they act on."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from flexinv.schemas.errors import FlexinvError


@dataclass(frozen=True)
class InversionOptions:
    """Numerical options of the inversion methods; each field names the methods using it."""

    timeout: float | None = None
    """Wall-time limit of one solve [s] (enforced by the service's worker pool); all methods."""

    backend: str = "casadi"
    """exact: ``casadi`` (direct collocation, Newton) or ``scipy_bvp`` (the peer)."""

    scheme: str = "radau"
    """exact: collocation points, ``radau`` or ``legendre``."""

    degree: int = 7
    """exact: collocation polynomial degree (points per interval), 1 to 9. Degree 7 on 10 ms
    intervals matches the scipy peer's accuracy at tol 1e-8 at the lowest cost measured
    (benchmarks/RESULTS.md)."""

    intervals: int | None = None
    """exact: number of collocation intervals (``adapted`` mesh: in the active window); None
    sizes them at 10 ms (``uniform``: over the horizon, at least 10)."""

    mesh: str = "adapted"
    """exact: ``adapted`` (uniform intervals over the motion and its pre- and postactuation
    windows, growing geometrically in the rest phases outside them, where the internal
    dynamics has decayed below ``tail_tol``) or ``uniform``. With ``intervals`` given, the
    adapted mesh has that many in the active window, and the coarse ones on top
    (diagnostics ``intervals`` is the total)."""

    tol: float = 1e-10
    """exact: Newton tolerance on the collocation residual (inf-norm); scipy_bvp: its tol
    (default 1e-8 for that backend when left at this value)."""

    max_iter: int = 50
    """exact: Newton iteration limit."""

    tail_tol: float = 1e-9
    """exact, redefined with ``horizon: auto``: neglected tail of the internal dynamics
    before and after the motion [m]; sizes the pre- and postactuation windows."""

    rootfinder: str = "newton"
    """exact: ``newton`` (backtracking line search) or ``fast_newton`` (full steps); both
    solve each step by block elimination of the intervals and a sparse LU."""

    integrator: str = "rk4"
    """redefined: ``rk4`` (classical Runge-Kutta in CasADi, steps aligned to the samples,
    r_d evaluated exactly at every stage) or ``dop853`` (scipy, adaptive, step bounded by
    ``max_step``)."""

    rtol: float = 1e-10
    """redefined with ``dop853``: relative tolerance."""

    atol: float = 1e-12
    """redefined with ``dop853``: absolute tolerance."""

    max_step: float | None = None
    """redefined: largest integration step [s]; None is the sample time, so that no step
    can pass over the start of a motion after a rest phase (NUMERICS.md, Integrators)."""

    solver: str = "ipopt"
    """optimal: NLP solver, ``ipopt`` (interior point, exact Hessian) or ``sqp`` (Gauss-Newton
    SQP, QP subproblems condensed per collocation interval and solved by OSQP)."""

    linear_solver: str = "mumps"
    """optimal with ``ipopt``: sparse linear solver, ``mumps`` (run with mumps_scaling = 0)
    or ``spral``."""

    weight_tracking: float = 1e6
    """optimal: W of the tracking term W |r - r_d|^2 [1/(m^2 s)] (1 mm held 1 s costs 1)."""

    weight_current: float = 1e-6
    """optimal: rho of the effort term rho |u|^2 [1/(A^2 s)] (a regularization)."""

    weight_current_rate: float = 1e-9
    """optimal: sigma of the rate term sigma |u'|^2 [s/A^2] (against chattering)."""

    tube: float | None = None
    """optimal: radius [m] of the path constraint |r(q) - r_d| <= tube at every collocation
    point; None: no tube."""

    warm_start: str = "auto"
    """optimal: initial guess, ``exact`` (the exact inversion at the collocation points),
    ``rigid``, or ``auto`` (exact, falling back to rigid when exact inversion fails)."""

    duration: str | None = None
    """rigid, redefined, exact: ``minimal`` replaces the trajectory's duration by the
    shortest one of the same path profile whose solution stays within the model's limits
    (``solvers/time_scaling.py``); None keeps the given duration."""

    duration_tol: float = 1e-5
    """rigid, redefined, exact with ``duration: minimal``: relative tolerance on it."""


#: options each method reads; passing another is an error that names it
METHOD_OPTIONS: dict[str, frozenset[str]] = {
    "rigid": frozenset({"timeout", "duration", "duration_tol"}),
    "redefined": frozenset({"timeout", "integrator", "rtol", "atol", "max_step", "tail_tol",
                            "duration", "duration_tol"}),
    "exact": frozenset({"timeout", "backend", "scheme", "degree", "intervals", "mesh", "tol",
                        "max_iter", "tail_tol", "rootfinder", "duration", "duration_tol"}),
    "optimal": frozenset({"timeout", "degree", "intervals", "tol", "max_iter", "tail_tol",
                          "solver", "linear_solver", "weight_tracking", "weight_current",
                          "weight_current_rate", "tube", "warm_start"}),
}
# adapted (end of Sect. 4.2): the exact inversion, then the redefined one of the adapted
# trajectory, so it reads the options of both
METHOD_OPTIONS["adapted"] = METHOD_OPTIONS["exact"] | METHOD_OPTIONS["redefined"]

_CHOICES = {
    "backend": ("casadi", "scipy_bvp"),
    "scheme": ("radau", "legendre"),
    "mesh": ("adapted", "uniform"),
    "rootfinder": ("newton", "fast_newton"),
    "integrator": ("rk4", "dop853"),
    "solver": ("ipopt", "sqp"),
    "linear_solver": ("mumps", "spral"),
    "warm_start": ("auto", "exact", "rigid"),
    "duration": ("minimal", None),
}


def options_from_document(method: str, doc: dict[str, Any] | None) -> InversionOptions:
    """Build :class:`InversionOptions` from a task's ``options`` for ``method``.

    Raises
    ------
    FlexinvError
        ``invalid_task`` naming an unknown option, one the method does not use, or a value
        out of range.
    """
    doc = dict(doc or {})
    known = {f.name for f in dataclasses.fields(InversionOptions)}
    allowed = METHOD_OPTIONS.get(method, frozenset(known))
    for key, value in doc.items():
        where = f"/options/{key}"
        if key not in known:
            raise FlexinvError("invalid_task", f"unknown option {key!r}; known: {sorted(known)}",
                               where)
        if key not in allowed:
            raise FlexinvError("invalid_task", f"option {key!r} does not apply to method "
                               f"{method!r} (it uses {sorted(allowed)})", where)
        if key in _CHOICES and value not in _CHOICES[key]:
            raise FlexinvError("invalid_task", f"option {key} = {value!r} is not one of "
                               f"{list(_CHOICES[key])}", where)
        if key in ("degree", "intervals", "max_iter"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise FlexinvError("invalid_task", f"option {key} must be an integer, got "
                                   f"{value!r}", where)
            lo, hi = {"degree": (1, 9), "intervals": (10, 200000), "max_iter": (1, 1000)}[key]
            if not lo <= value <= hi:
                raise FlexinvError("invalid_task", f"option {key} = {value} must lie in "
                                   f"[{lo}, {hi}]", where)
        if key in ("weight_tracking", "weight_current", "weight_current_rate"):
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value < 0
                    or (key == "weight_tracking" and value == 0)):
                raise FlexinvError("invalid_task", f"option {key} must be a finite number "
                                   f"{'> 0' if key == 'weight_tracking' else '>= 0'}, got "
                                   f"{value!r}", where)
        if key in ("timeout", "tol", "tail_tol", "rtol", "atol", "max_step", "tube",
                   "duration_tol") and value is not None:
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value <= 0):
                raise FlexinvError("invalid_task", f"option {key} must be a positive number, "
                                   f"got {value!r}", where)
    return InversionOptions(**doc)


@dataclass(frozen=True)
class InversionTask:
    """What to invert: the desired trajectory on a time grid, and the output weight.

    Attributes
    ----------
    trajectory : DesiredTrajectory
        r_d(t) with its derivatives (``flexinv.solvers.trajectories``).
    horizon : tuple of float or "auto"
        [t0, tF] of the result [s]; ``auto`` adds pre- and postactuation windows.
    sample_time : float
        Output sample time [s] (the rig's 0.5 ms by default).
    w : float
        Output weight for ``redefined`` (Eq. 32); 1 for ``exact``, ignored by ``rigid``.
    """

    trajectory: Any
    horizon: tuple[float, float] | str = "auto"
    sample_time: float = 5e-4
    w: float = 1.0
    extras: dict[str, Any] = field(default_factory=dict)
