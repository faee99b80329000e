"""Time scaling: the shortest duration of a path profile whose exact inversion stays within
the model's limits (task option ``"duration": "minimal"``).

The path and its profile are kept; only time is stretched about the start of the motion,

    r_kappa(t) = r_d(t_a + (t - t_a) / kappa),   r_kappa^(n)(t) = kappa^-n r_d^(n)(...),

so for a line the scaled trajectory is the same line with duration kappa T. The feasibility
of the exact solution is the smallest normalized limit margin

    g(kappa) = min over limits of margin / scale     (scale: the current, voltage or
                                                      velocity limit, the stroke range,
                                                      the gap, the angle window)

over every limit of ``solvers/limits.py`` (current, voltage, velocity, stroke, gap, angle
windows, the safe hold's stop); it is continuous in kappa (the maximum over the fixed
sample grid of continuous signals) and, for the rest-to-rest primitives, increasing (the
inputs scale like kappa^-2, the speeds like kappa^-1 to first order). The root g = 0 is bracketed by
halving or doubling kappa from 1 and then found by the Illinois variant of regula falsi,
keeping [infeasible, feasible] brackets; the feasible end is returned, so the returned
solution is always within the limits and touches the binding one to within ``rel_tol``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import progress
from flexinv.solvers.exact_inversion import solve_exact
from flexinv.solvers.limits import binding_limit, limit_margins
from flexinv.solvers.model import Model
from flexinv.solvers.options import ExactOptions, InversionTask, MethodOptions
from flexinv.solvers.result import InversionResult
from flexinv.solvers.sample_grid import REST_MARGIN
from flexinv.solvers.trajectories import DesiredTrajectory

log = logging.getLogger(__name__)

#: default relative tolerance on the duration
DEFAULT_REL_TOL = 1e-5
#: bracketing steps (factor 2 each) before giving up
MAX_BRACKET_STEPS = 12
#: regula falsi iterations before giving up
MAX_ITERATIONS = 60


class TimeScaledTrajectory(DesiredTrajectory):
    """``base`` with its motion stretched by ``factor`` about its start ``t_motion[0]``.

    Parameters
    ----------
    base : DesiredTrajectory
    factor : float
        kappa > 0: the new duration over the old one.
    """

    def __init__(self, base: DesiredTrajectory, factor: float):
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"time-scaling factor must be > 0, got {factor}")
        self.base, self.factor = base, float(factor)
        self.kind = base.kind
        self.n_out = base.n_out
        ta, tb = base.t_motion
        self.t_motion = (ta, ta + self.factor * (tb - ta))
        self.start_pose = np.asarray(base.start_pose, dtype=float).copy()
        self.end_pose = np.asarray(base.end_pose, dtype=float).copy()

    def _evaluate(self, t: np.ndarray, order: int) -> np.ndarray:
        ta = self.base.t_motion[0]
        out = np.array(self.base.evaluate(ta + (t - ta) / self.factor, order))
        for k in range(1, order + 1):
            out[k] /= self.factor ** k
        return out

    def to_document(self) -> dict:
        """The base document with ``duration`` (and the durations of segments) scaled."""
        doc = dict(self.base.to_document())
        if "duration" in doc:
            doc["duration"] = doc["duration"] * self.factor
        if "segments" in doc:
            doc["segments"] = [dict(s, duration=s["duration"] * self.factor)
                               for s in doc["segments"]]
        if "t" in doc and "r" in doc:  # samples
            ta = self.base.t_motion[0]
            doc["t"] = [ta + (x - ta) * self.factor for x in doc["t"]]
        if "times" in doc:  # waypoints
            ta = self.base.t_motion[0]
            doc["times"] = [ta + (x - ta) * self.factor for x in doc["times"]]
        return doc


def feasibility(model: Model, result: InversionResult) -> tuple[float, str]:
    """(g, binding limit): the smallest normalized limit margin of a result, >= 0 inside
    (:func:`flexinv.solvers.limits.binding_limit` of its ``limit_margins``)."""
    margins = result.diagnostics.get("limit_margins")
    if margins is None:
        margins = limit_margins(model, result.t, result.q, result.qd, result.u)
    return binding_limit(model, margins)


def minimal_duration(model: Model, task: InversionTask, options: MethodOptions | None = None,
                     solver: Callable[..., InversionResult] | None = None,
                     rel_tol: float = DEFAULT_REL_TOL) -> InversionResult:
    """The solution at the shortest duration of ``task``'s profile within the limits.

    Parameters
    ----------
    model : Model
    task : InversionTask
        Its trajectory must move (``t_motion`` of positive length). With an explicit
        horizon the stretched motion must end ``REST_MARGIN`` before the horizon's end.
    options : MethodOptions, optional
        Passed to ``solver``; default: ``ExactOptions()``.
    solver : callable, optional
        ``solver(model, task, options) -> InversionResult``; default: method ``exact``
        (:func:`~flexinv.solvers.exact_inversion.solve_exact`).
    rel_tol : float
        Relative tolerance on the duration.

    Returns
    -------
    InversionResult
        The solver's result at the minimal duration (on the feasible side). Its
        ``diagnostics["time_scaling"]``: ``duration`` (minimal) and ``duration_given`` [s],
        ``factor``, ``binding_limit``, ``margin`` (normalized), ``evaluations`` (list of
        ``{duration, margin, limit}``), ``wall_time`` [s]; ``trajectory``: the scaled
        trajectory document.

    Raises
    ------
    FlexinvError
        ``invalid_task`` when the trajectory does not move or the search leaves the
        horizon; ``limit_exceeded`` when no duration up to 2^12 times the given one is
        within the limits; errors of the solver at the given duration.
    """
    solver = solver or solve_exact
    options = options if options is not None else ExactOptions()
    t_wall = time.perf_counter()
    base = task.trajectory
    ta, tb = base.t_motion
    T0 = tb - ta
    if not T0 > 0:
        raise FlexinvError("invalid_task", "duration 'minimal' needs a trajectory that moves "
                           f"(t_motion = {base.t_motion})", "/options/duration")
    kappa_max = math.inf
    if task.horizon != "auto":
        kappa_max = (float(task.horizon[1]) - REST_MARGIN - ta) / T0
    evaluations: list[dict[str, Any]] = []
    cache: dict[float, tuple[float, InversionResult | None]] = {}

    def g(kappa: float) -> tuple[float, InversionResult | None]:
        if kappa in cache:
            return cache[kappa]
        scaled = dataclasses.replace(task, trajectory=TimeScaledTrajectory(base, kappa))
        try:
            res = solver(model, scaled, options)
        except FlexinvError as exc:
            if kappa == 1.0:
                raise
            log.info("time scaling: duration %.6g s refused (%s)", kappa * T0, exc.code)
            out: tuple[float, InversionResult | None] = (-math.inf, None)
            evaluations.append({"duration": kappa * T0, "margin": None, "limit": exc.code})
        else:
            if not res.success:
                if kappa == 1.0:
                    raise FlexinvError("solver_failed", f"time scaling: the solver failed at "
                                       f"the given duration: {res.message}")
                out = (-math.inf, None)
                evaluations.append({"duration": kappa * T0, "margin": None,
                                    "limit": "not converged"})
            else:
                m, name = feasibility(model, res)
                out = (m, res)
                evaluations.append({"duration": kappa * T0, "margin": m, "limit": name})
        log.debug("time scaling: kappa %.8g -> %s", kappa, out[0])
        cache[kappa] = out
        progress.report("duration", len(evaluations),
                        max(0.0, -out[0]) if math.isfinite(out[0]) else None)
        return out

    g1, _ = g(1.0)
    if g1 >= 0:  # bracket below: shrink until infeasible
        hi, g_hi = 1.0, g1
        lo = 0.5
        for _ in range(MAX_BRACKET_STEPS):
            g_lo, _ = g(lo)
            if g_lo < 0:
                break
            hi, g_hi, lo = lo, g_lo, lo / 2
        else:
            raise FlexinvError("invalid_task", f"time scaling: still within the limits at "
                               f"duration {lo * T0:.4g} s; no binding limit", "/trajectory")
    else:  # bracket above: stretch until feasible
        lo, g_lo = 1.0, g1
        hi = 2.0
        for _ in range(MAX_BRACKET_STEPS):
            if hi > kappa_max:
                raise FlexinvError("invalid_task", f"time scaling: a feasible duration needs "
                                   f"more than {kappa_max * T0:.4g} s, which does not fit "
                                   f"the horizon {list(task.horizon)}", "/horizon")
            g_hi, _ = g(hi)
            if g_hi >= 0:
                break
            lo, g_lo, hi = hi, g_hi, hi * 2
        else:
            raise FlexinvError("limit_exceeded", f"time scaling: no duration up to "
                               f"{hi * T0:.4g} s stays within the limits", "/trajectory")
    # Illinois regula falsi on [lo (g < 0), hi (g >= 0)]
    side = 0
    for _ in range(MAX_ITERATIONS):
        if hi - lo <= rel_tol * hi:
            break
        if math.isfinite(g_lo):
            k = hi - g_hi * (hi - lo) / (g_hi - g_lo)
            k = min(max(k, lo + 0.01 * (hi - lo)), hi - 0.01 * (hi - lo))
        else:
            k = 0.5 * (lo + hi)
        gk, _ = g(k)
        if gk >= 0:
            hi, g_hi = k, gk
            if side == 1 and math.isfinite(g_lo):
                g_lo *= 0.5
            side = 1
        else:
            lo, g_lo = k, gk
            if side == -1:
                g_hi *= 0.5
            side = -1
    m_hi, res = cache[hi]
    assert res is not None
    margin, name = feasibility(model, res)
    res.diagnostics["time_scaling"] = {
        "duration": hi * T0, "duration_given": T0, "factor": hi,
        "binding_limit": name, "margin": margin, "rel_tol": rel_tol,
        "evaluations": evaluations, "wall_time": time.perf_counter() - t_wall,
        "trajectory": TimeScaledTrajectory(base, hi).to_document(),
    }
    res.message = (f"minimal duration {hi * T0:.6g} s (given {T0:.6g} s, binding limit "
                   f"{name}); {res.message}")
    log.info("time scaling: minimal duration %.6g s after %d solves", hi * T0,
             len(evaluations))
    return res
