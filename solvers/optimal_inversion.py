"""Optimal inversion under actuator limits: the closest feasible noncausal feedforward.

Exact stable inversion (``solvers/stable_inversion.py``) answers which inputs make the
end-effector follow r_d exactly; on the rig that answer may exceed a limit. Method
``optimal`` relaxes the servo constraints r(q) = r_d into the objective and keeps the
model's limits as inequality constraints:

    min  int_{t0}^{tF} |r(q) - r_d|^2_W + rho |u|^2 + sigma |u'|^2 dt
    s.t. the forward dynamics in minimal form (Eq. 35), c(q) = 0,
         |u_j| <= i_max, stroke_lo <= s_j <= stroke_hi, s1 - s2 >= min_gap,
         a1, a2 in their windows, the drives' voltage, |s_j'| <= the speed limit (at the
         collocation points and between them), the safe hold's stop inside the stroke,
         optionally |r(q) - r_d| <= epsilon (a tube),
         rest at the start pose at t0 and at the end pose at tF.

Transcription (``solvers/ocp_transcription.py``). The same Radau collocation as the exact
case, but of the *forward* model (``solvers/forward_model.py``): states x_i = [q_i, q_i']
with q_i = [q_e, s1, s2], the dependent coordinates q_d = [a1, a2] as algebraic unknowns
with c(q) = 0 at every collocation point, and the inputs u at the collocation points as
free decision variables.

Boundary conditions. With u free, the analogue of the stable-inversion boundary conditions
T_s eta(t0) = 0, T_u eta(tF) = 0 is to fix the *full* rest state: x_i(t0) = rest at the
start pose (q_e = 0, velocities 0, u(t0) = 0: the rig rests before the horizon) and
x_i(tF) = rest at the end pose with u(tF) = 0 (it rests after). The exact solution is not
exactly at rest at t0: its state lies on the unstable manifold of the zero dynamics, whose
distance from the rest pose is the neglected tail, below ``tail_tol`` (1e-9 m with the
auto horizon, which sizes the pre-/postactuation windows for that purpose). So when the
exact solution is within the limits it is feasible for this problem up to the tail, its
tracking term is zero, and the optimum differs from it only by the tail and by the
regularization rho, sigma (which the defaults make negligible against W: see
``tests/test_optimal.py``, agreement to 1e-6 m). When it is not within the limits the
optimum is the closest trajectory, in the W-norm, the rig can do.

Route. The exact solution keeps its servo constraints, so where it also keeps every limit
it is the optimum up to the tail and the regularization. So the exact inversion is solved
first (it is also the warm start) and returned as the result (method ``optimal``,
``route: exact within limits``) when it converged, every limit margin of
``solvers/post_processing.py`` is non-negative, and rho / W <= :data:`EXACT_ROUTE_EFFORT_RATIO`
and sigma / W <= :data:`EXACT_ROUTE_RATE_RATIO`; with weights up to these thresholds the NLP
optimum lies within 1e-6 m (end-effector) of the exact solution on the reference rig
(``tests/test_optimal_route.py``). Otherwise (a limit violated, larger weights, no exact
solution, ``warm_start: rigid``, or ``route="nlp"``) the NLP below is built and solved;
``route_reason`` says why.

Mesh. Intervals of :data:`DEFAULT_INTERVAL` (5 ms, degree 3) unless ``intervals`` is
given: the NLP carries 3 extra states and the inputs, and where the optimum is bang-bang at
the current limit a coarser mesh predicts the rig's tracking error less well.

Output. On the task's sample grid: x_i from the collocation polynomials, q_d restored by
Newton on c = 0 (Fig. 7), u linearly interpolated between the control points (so the
current limit holds at every sample), and q', q'', lambda from the forward model (Eqs.
33, 35) at (q, q_i', u), so the returned accelerations are consistent with the returned
currents. The predicted end-effector r(q) and its error against r_d are reported.

Solvers. ``ipopt`` (exact Hessian, MUMPS with ``mumps_scaling = 0`` and the AMD ordering,
or SPRAL; the Jacobian and the Hessian from ``solvers/ocp_derivatives.py``) or ``sqp``
(``solvers/ocp_sqp.py``: Gauss-Newton SQP whose QP subproblems OSQP solves after the
collocation unknowns inside each interval are condensed out; CasADi's ``sqpmethod`` with
OSQP on the uncondensed QP does not converge, see that module). Both start from the exact
solution evaluated at the collocation points when it exists (``warm_start``), else from
the rigid one.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from typing import Any

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import progress
from flexinv.solvers.codegen import compiled, evaluate
from flexinv.solvers.forward_model import ForwardModel, forward_model
from flexinv.solvers.inverse_model import CONSTRAINT_TOL, inverse_model
from flexinv.solvers.limits import (
    drive_constants,
    hold_stop_positions,
    limit_margins,
    limit_scale,
    limits_of,
)
from flexinv.solvers.model import Model
from flexinv.solvers.ocp_interior import solve_interior, stage_ocp
from flexinv.solvers.ocp_sqp import solve_ocp_sqp
from flexinv.solvers.ocp_transcription import OcpTranscription, ocp_transcription
from flexinv.solvers.options import ExactOptions, InversionTask, OptimalOptions, RigidOptions
from flexinv.solvers.post_processing import make_result
from flexinv.solvers.result import InversionResult
from flexinv.solvers.rigid_inversion import solve_rigid
from flexinv.solvers.sample_grid import (
    SampledTrajectory,
    sample,
    time_grid,
    window_from_eigenvalues,
)
from flexinv.solvers.stable_inversion import interpolate, solve_stable_inversion
from flexinv.solvers.zero_dynamics import zero_dynamics

log = logging.getLogger(__name__)

#: default collocation interval of the OCP [s] when ``intervals`` is not given
DEFAULT_INTERVAL = 5e-3
#: distance kept from each limit inside the NLP (limit units: A, m, rad). The output u is a
#: convex combination of the control points, so |u| <= i_max - backoff at every sample; the
#: positions between collocation points stay within it too (their polynomial error is
#: smaller than the backoff on the default mesh).
LIMIT_BACKOFF = 1e-7
#: distance kept from the voltage and the speed limits inside the NLP, as a fraction of the
#: limit: the sampled output interpolates the states between the collocation points (a
#: speed at a bang-bang acceleration overshoots between them) and differentiates the
#: interpolated currents on the sample grid (the voltage)
RATE_BACKOFF_REL = {"voltage": 2e-3, "velocity": 5e-3}
#: re-solves with a larger backoff when the sampled output still leaves a limit
MAX_BACKOFF_REPAIRS = 3
#: a limit counts as active where its margin is below this fraction of the limit's scale
ACTIVE_REL_TOL = 1e-4
#: largest rho / W (``weight_current / weight_tracking`` [m^2/A^2]) for which the exact
#: solution, when it keeps every limit, is returned as the optimum (the module docstring)
EXACT_ROUTE_EFFORT_RATIO = 1e-10
#: largest sigma / W (``weight_current_rate / weight_tracking`` [m^2 s^2/A^2]) for the same
EXACT_ROUTE_RATE_RATIO = 1e-13
#: the ``route`` argument of :func:`solve_optimal_inversion`
ROUTES = ("auto", "nlp")


# --------------------------------------------------------------------------------------
# output post-processing
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _post_function(fm: ForwardModel) -> ca.Function:
    """(q, q_i', u) -> [q', q'', lambda, cond1(Delta), max|c|, r] at one sample (the callers
    take its :func:`~flexinv.solvers.codegen.compiled` form).

    q', q'' and lambda by the forward model (Eqs. 33, 35); cond1(Delta) of the extended
    decoupling matrix of the exact inverse model (Sect. 3.2.4), as the singularity measure
    the other methods report.
    """
    model = fm.model
    inv = inverse_model(model, 1.0)
    q, qdi, u = model.q_sym, ca.SX.sym("qd_i", fm.n_i), ca.SX.sym("u", model.n_u)
    qd, qdd, lam = fm.dynamics(q, qdi, u, ca.DM.zeros(model.n_q))
    Delta = inv.Gamma(q) @ ca.solve(model.M(q), inv.G(q).T)
    Dinv = ca.solve(Delta, ca.SX.eye(inv.n_gamma))
    cond1 = ca.mmax(ca.sum1(ca.fabs(Delta))) * ca.mmax(ca.sum1(ca.fabs(Dinv)))
    res = ca.mmax(ca.fabs(model.c(q))) if model.n_c else ca.SX(0)
    out = ca.vertcat(qd, qdd, lam, cond1, res, model.r(q, 1.0))
    return ca.Function("post_optimal", [q, qdi, u], [out])


def _control_points(tr: OcpTranscription, mesh: np.ndarray, U: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Times and values of the piecewise-linear input: (t0, 0) and the collocation points."""
    h = np.diff(mesh)
    tc = (mesh[:-1, None] + h[:, None] * tr.col.tau[None, 1:]).ravel()
    return (np.concatenate([[mesh[0]], tc]),
            np.vstack([np.zeros((1, U.shape[-1])), U.reshape(-1, U.shape[-1])]))


def _sample_solution(model: Model, tr: OcpTranscription, s: SampledTrajectory,
                     mesh: np.ndarray, V: np.ndarray) -> dict[str, np.ndarray]:
    """The NLP solution on the output grid: q, qd, qdd, u, lam, r, cond, residual."""
    fm, col, L = tr.fm, tr.col, tr.L
    t = s.t
    N = L.N
    h = np.diff(mesh)
    X, Z, U, _ = L.split(V)
    k = np.clip(np.searchsorted(mesh, t, side="right") - 1, 0, N - 1)
    sloc = np.clip((t - mesh[k]) / h[k], 0.0, 1.0)
    xi = interpolate(col, X.reshape(N, -1), L.nx, sloc, k)
    ni = fm.n_i
    n = len(t)
    q = np.empty((n, model.n_q))
    q[:, list(fm.partition.independent)] = xi[:, :ni]
    if fm.n_d:
        z_guess = interpolate(col, Z.reshape(N, -1), L.nz, sloc, k, interior=True)
        restore = fm.fast("restore").map(n)
        zq = evaluate(restore, z_guess.T, xi[:, :ni].T)[0].T
        zq = evaluate(restore, zq.T, xi[:, :ni].T)[0].T
        q[:, list(fm.partition.dependent)] = zq
    tu, uu = _control_points(tr, mesh, U)
    u = np.column_stack([np.interp(t, tu, uu[:, j]) for j in range(model.n_u)])
    out = evaluate(compiled(_post_function(fm)).map(n), q.T, xi[:, ni:].T, u.T)[0].T
    nq, nc, nr = model.n_q, model.n_c, model.n_r
    c = 2 * nq + nc
    return {"q": q, "qd": out[:, :nq], "qdd": out[:, nq:2 * nq], "lam": out[:, 2 * nq:c],
            "u": u, "cond": out[:, c], "residual": out[:, c + 1], "r": out[:, c + 2:c + 2 + nr]}


# --------------------------------------------------------------------------------------
# bounds, warm start, active constraints
# --------------------------------------------------------------------------------------

def _backoffs(model: Model) -> dict[str, float]:
    """The distance kept from each limit inside the NLP (limit units): :data:`LIMIT_BACKOFF`,
    and for the voltage and the speed :data:`RATE_BACKOFF_REL` of the limit."""
    out = {name: LIMIT_BACKOFF for name in limits_of(model)}
    for name, rel in RATE_BACKOFF_REL.items():
        if name in out:
            out[name] = rel * float(model.limits[name])
    return out


def _bounds(model: Model, tr: OcpTranscription, x_start: np.ndarray, x_end: np.ndarray,
            tube: float | None, backoff: dict[str, float]) -> tuple[np.ndarray, ...]:
    """lbx, ubx, lbg, ubg: limits with their ``backoff``, rest at both ends."""
    L, fm = tr.L, tr.fm
    lim = model.limits
    ind, dep = list(fm.partition.independent), list(fm.partition.dependent)
    xlo, xhi = np.full(L.nx, -np.inf), np.full(L.nx, np.inf)
    zlo, zhi = np.full(L.nz, -np.inf), np.full(L.nz, np.inf)
    ulo, uhi = np.full(L.nu, -np.inf), np.full(L.nu, np.inf)
    if "current" in lim:
        bo = backoff["current"]
        ulo[:], uhi[:] = -lim["current"] + bo, lim["current"] - bo
    for name in ("stroke", "a1", "a2"):
        if name not in backoff:
            continue
        lo, hi = lim[name]
        bo = backoff[name]
        for k in (model.actuated if name == "stroke" else [model.q_names.index(name)]):
            if k in ind:
                xlo[ind.index(k)], xhi[ind.index(k)] = lo + bo, hi - bo
            else:
                zlo[dep.index(k)], zhi[dep.index(k)] = lo + bo, hi - bo
    if "velocity" in lim and tr.gap_x:
        vmax = lim["velocity"] - backoff["velocity"]
        for i in tr.gap_x:
            xlo[fm.n_i + i], xhi[fm.n_i + i] = -vmax, vmax
    N, d = L.N, L.d
    Xlo = np.tile(xlo, (N, d + 1, 1))
    Xhi = np.tile(xhi, (N, d + 1, 1))
    Xlo[0, 0] = Xhi[0, 0] = x_start
    Ulo, Uhi = np.tile(ulo, (N, d, 1)), np.tile(uhi, (N, d, 1))
    Ulo[-1, -1] = Uhi[-1, -1] = 0.0  # u(tF) = 0: at rest after the horizon
    lbx = L.join(Xlo, np.tile(zlo, (N, d, 1)), Ulo, x_end)
    ubx = L.join(Xhi, np.tile(zhi, (N, d, 1)), Uhi, x_end)
    lbg = [np.zeros(tr.n_eq)]
    ubg = [np.zeros(tr.n_eq)]
    if tr.gap_rows:
        lbg.append(np.full(tr.gap_rows, lim["min_gap"] + backoff["min_gap"]))
        ubg.append(np.full(tr.gap_rows, np.inf))
    if tr.voltage_rows:
        vmax = lim["voltage"] - backoff["voltage"]
        lbg.append(np.full(tr.voltage_rows, -vmax))
        ubg.append(np.full(tr.voltage_rows, vmax))
    if tr.hold_stroke_rows:
        lo, hi = lim["stroke"]
        bo = backoff["hold_stop"]
        lbg.append(np.full(tr.hold_stroke_rows, lo + bo))
        ubg.append(np.full(tr.hold_stroke_rows, hi - bo))
    if tr.hold_gap_rows:
        lbg.append(np.full(tr.hold_gap_rows, lim["min_gap"] + backoff["hold_stop"]))
        ubg.append(np.full(tr.hold_gap_rows, np.inf))
    if tr.velocity_rows:
        vmax = lim["velocity"] - backoff["velocity"]
        lbg.append(np.full(tr.velocity_rows, -vmax))
        ubg.append(np.full(tr.velocity_rows, vmax))
    if tr.tube_rows:
        lbg.append(np.full(tr.tube_rows, -np.inf))
        ubg.append(np.full(tr.tube_rows, float(tube) ** 2))
    return lbx, ubx, np.concatenate(lbg), np.concatenate(ubg)


def _interp_columns(t_new: np.ndarray, t: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_new, t, y[:, j]) for j in range(y.shape[1])])


def _warm_start(model: Model, tr: OcpTranscription, mesh: np.ndarray, ref: InversionResult,
                x_start: np.ndarray, x_end: np.ndarray) -> np.ndarray:
    """V0 from a sampled result (exact or rigid): states, q_d and u at the collocation
    points by linear interpolation of its samples (rest outside its time range)."""
    fm, L = tr.fm, tr.L
    N, d = L.N, L.d
    h = np.diff(mesh)
    tau = tr.col.tau
    tall = (mesh[:-1, None] + h[:, None] * tau[None, :]).ravel()  # (N (d+1),)
    ind, dep = list(fm.partition.independent), list(fm.partition.dependent)
    qi = _interp_columns(tall, ref.t, ref.q[:, ind])
    qdi = _interp_columns(tall, ref.t, ref.qd[:, ind])
    X = np.hstack([qi, qdi]).reshape(N, d + 1, L.nx)
    tc = (mesh[:-1, None] + h[:, None] * tau[None, 1:]).ravel()
    Z = _interp_columns(tc, ref.t, ref.q[:, dep]).reshape(N, d, L.nz) if L.nz else \
        np.zeros((N, d, 0))
    U = _interp_columns(tc, ref.t, ref.u).reshape(N, d, L.nu)
    X[0, 0] = x_start
    U[-1, -1] = 0.0
    return L.join(X, Z, U, x_end)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in a boolean array."""
    out = []
    k, n = 0, len(mask)
    while k < n:
        if mask[k]:
            j = k
            while j + 1 < n and mask[j + 1]:
                j += 1
            out.append((k, j))
            k = j + 1
        else:
            k += 1
    return out


def active_constraints(model: Model, tr: OcpTranscription, mesh: np.ndarray, V: np.ndarray,
                       tube: float | None, rd_c: np.ndarray,
                       backoff: dict[str, float] | None = None) -> list[dict[str, Any]]:
    """Where and which limit binds at the solution, from the collocation points.

    Returns
    -------
    list of dict
        ``{"limit", "coordinate", "bound", "time_start", "time_end", "value"}``: the limit's
        name (``current``, ``voltage``, ``velocity``, ``stroke``, ``min_gap``, ``a1``,
        ``a2``, ``hold_stop``, ``tube``), the input or
        coordinate it acts on, ``upper``/``lower``, the first and last collocation time of
        the run of points within :data:`ACTIVE_REL_TOL` of it [s], and the limit value.
    """
    fm, L = tr.fm, tr.L
    lim = model.limits
    X, Z, U, _ = L.split(V)
    N, d = L.N, L.d
    h = np.diff(mesh)
    tc = (mesh[:-1, None] + h[:, None] * tr.col.tau[None, 1:]).ravel()
    Xc = X[:, 1:, :].reshape(N * d, L.nx)
    Zc = Z.reshape(N * d, L.nz)
    Uc = U.reshape(N * d, L.nu)
    ind, dep = list(fm.partition.independent), list(fm.partition.dependent)

    def coord(k: int) -> np.ndarray:
        return Xc[:, ind.index(k)] if k in ind else Zc[:, dep.index(k)]

    out: list[dict[str, Any]] = []

    def note(name: str, who: str, bound: str, margin: np.ndarray, value: Any) -> None:
        tol = ACTIVE_REL_TOL * limit_scale(model, name) if name != "tube" else \
            ACTIVE_REL_TOL * float(value)
        bo = (backoff or {}).get(name, LIMIT_BACKOFF)
        for a, b in _runs(margin <= tol + 2 * bo):
            out.append({"limit": name, "coordinate": who, "bound": bound,
                        "time_start": float(tc[a]), "time_end": float(tc[b]),
                        "value": value})

    if "current" in lim:
        for j, nm in enumerate(model.u_names):
            note("current", nm, "upper", lim["current"] - Uc[:, j], lim["current"])
            note("current", nm, "lower", Uc[:, j] + lim["current"], -lim["current"])
    if "stroke" in lim:
        lo, hi = lim["stroke"]
        for k in model.actuated:
            nm = model.q_names[k]
            note("stroke", nm, "upper", hi - coord(k), hi)
            note("stroke", nm, "lower", coord(k) - lo, lo)
    if "min_gap" in lim and len(model.actuated) == 2:
        a, b = model.actuated
        note("min_gap", f"{model.q_names[a]}-{model.q_names[b]}", "lower",
             coord(a) - coord(b) - lim["min_gap"], lim["min_gap"])
    for name in ("a1", "a2"):
        if name in lim and name in model.q_names:
            lo, hi = lim[name]
            k = model.q_names.index(name)
            note(name, name, "upper", hi - coord(k), hi)
            note(name, name, "lower", coord(k) - lo, lo)
    act = [k for k in model.actuated if k in ind]
    if len(act) == len(model.actuated):
        s_c = np.column_stack([Xc[:, ind.index(k)] for k in act])
        v_c = np.column_stack([Xc[:, fm.n_i + ind.index(k)] for k in act])
        act_names = [model.q_names[k] for k in act]
        if "velocity" in lim:
            for j, nm in enumerate(act_names):
                note("velocity", nm, "upper", lim["velocity"] - v_c[:, j], lim["velocity"])
                note("velocity", nm, "lower", v_c[:, j] + lim["velocity"], -lim["velocity"])
        if "voltage" in lim:
            dc = drive_constants(model)
            # R u + L du/dt + kF s' at the collocation points, with the slope of the segment
            # ending there (the NLP's rows, ``solvers/ocp_transcription.py``)
            slope = np.diff(np.vstack([np.zeros((1, L.nu)), Uc]), axis=0) / \
                np.diff(np.concatenate([[mesh[0]], tc]))[:, None]
            v = dc.R * Uc + dc.L * slope + dc.kF * v_c
            for j, nm in enumerate(model.u_names):
                note("voltage", nm, "upper", lim["voltage"] - v[:, j], lim["voltage"])
                note("voltage", nm, "lower", v[:, j] + lim["voltage"], -lim["voltage"])
        if "stroke" in lim:
            lo, hi = lim["stroke"]
            stop = hold_stop_positions(s_c, v_c)
            for j, nm in enumerate(act_names):
                note("hold_stop", nm, "upper", hi - stop[:, j], hi)
                note("hold_stop", nm, "lower", stop[:, j] - lo, lo)
    if tube is not None:
        r = evaluate(model.r.map(N * d), _full_q(fm, Xc, Zc).T, 1.0)[0].T
        e = np.linalg.norm(r - rd_c, axis=1)
        note("tube", "r", "upper", tube - e, tube)
    out.sort(key=lambda a: a["time_start"])
    return out


def _full_q(fm: ForwardModel, Xc: np.ndarray, Zc: np.ndarray) -> np.ndarray:
    q = np.empty((Xc.shape[0], fm.model.n_q))
    q[:, list(fm.partition.independent)] = Xc[:, :fm.n_i]
    q[:, list(fm.partition.dependent)] = Zc
    return q


# --------------------------------------------------------------------------------------
# one NLP solve
# --------------------------------------------------------------------------------------

def _solve_nlp(tr: OcpTranscription, opts: OptimalOptions, V0: np.ndarray, P: np.ndarray,
               h: np.ndarray, rd_c: np.ndarray, weights: tuple[float, float, float],
               bounds: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray, float, dict]:
    """V, g, f and the solver's stats of one solve by ``opts.nlp_solver`` from ``V0``
    (with ``solver: auto``, IPOPT's where the interior point does not converge)."""
    lbx, ubx, lbg, ubg = bounds
    if opts.nlp_solver == "interior":
        try:
            V, ist = solve_interior(stage_ocp(tr), V0, P, bounds, opts.tol, opts.max_iter,
                                    opts.timeout)
        except ValueError as exc:  # a stage structure it does not take
            if opts.solver != "auto":
                raise
            log.info("the interior point does not apply (%s): IPOPT solves the NLP", exc)
            return _solve_nlp(tr, dataclasses.replace(opts, solver="ipopt"), V0, P, h, rd_c,
                              weights, bounds)
        stats = ist.as_dict()
        if ist.success or opts.solver != "auto":
            return V, np.array(tr.g_fn(V, P)).ravel(), ist.objective, stats
        log.info("the interior point did not converge (%s after %d iterations): IPOPT "
                 "solves the NLP", ist.status, ist.iterations)
        V, g, f, ip_stats = _solve_nlp(tr, dataclasses.replace(opts, solver="ipopt"), V0, P,
                                       h, rd_c, weights, bounds)
        ip_stats = dict(ip_stats)
        ip_stats["interior"] = stats
        return V, g, f, ip_stats
    if opts.nlp_solver == "sqp":
        V, g, f_opt, sqp_stats = solve_ocp_sqp(tr, V0, P, h, rd_c, weights, lbx, ubx, lbg,
                                               ubg, opts.tol, opts.max_iter, opts.timeout)
        return V, g, f_opt, sqp_stats.as_dict()
    tr.refresh()
    tr.ipopt_progress.start(lbg, ubg)
    sol = tr.nlp(x0=V0, p=P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    if tr.ipopt_progress.cancelled:
        raise progress.Cancelled(f"optimal inversion (ipopt) stopped after "
                                 f"{tr.ipopt_progress.iteration - 1} iterations")
    return (np.array(sol["x"]).ravel(), np.array(sol["g"]).ravel(), float(sol["f"]),
            tr.nlp.stats())


@functools.lru_cache(maxsize=8)
def _tube_floor_nlp(tr: OcpTranscription, linear_solver: str, tol: float, max_iter: int
                    ) -> ca.Function:
    """IPOPT on the tube's own violation: min s over [V, s] subject to the NLP's rows with
    its tube rows replaced by c |r(q) - r_d|^2 <= s (parameters [P, c])."""
    nlp = tr.problem
    V, P, g = nlp["x"], nlp["p"], nlp["g"]
    s, c = ca.MX.sym("s"), ca.MX.sym("c")
    k = g.numel() - tr.tube_rows
    g2 = ca.vertcat(g[:k], c * g[k:] - s)
    opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.linear_solver": linear_solver, "ipopt.tol": tol,
            "ipopt.max_iter": max_iter, "ipopt.mu_strategy": "adaptive",
            "error_on_fail": False}
    if linear_solver == "mumps":
        opts["ipopt.mumps_scaling"] = 0
    return ca.nlpsol("ocp_tube_floor", "ipopt",
                     {"x": ca.vertcat(V, s), "p": ca.vertcat(P, c), "f": s, "g": g2}, opts)


def tube_floor(tr: OcpTranscription, opts: OptimalOptions, V0: np.ndarray, P: np.ndarray,
               bounds: tuple[np.ndarray, ...]) -> dict[str, Any]:
    """The smallest tube radius the NLP's other constraints allow, from ``V0``.

    Solves min_V max_j |r(q_j) - r_d,j| over the collocation points j under every other
    row and bound of the tube's NLP (the limits, the dynamics, rest at both ends), as
    min s subject to |r(q_j) - r_d,j|^2 / tube^2 <= s. A minimum above 1 means the tube
    of radius ``opts.tube`` has no feasible point near the solver's path (the NLP is not
    convex, so this is a local answer). IPOPT with ``opts``' linear solver, tol and
    max_iter.

    Returns
    -------
    dict
        ``radius`` [m] (sqrt(s) tube at the minimum), ``feasible`` (radius <= tube),
        ``success``, ``status`` and ``iterations`` of its IPOPT solve.
    """
    lbx, ubx, lbg, ubg = bounds
    tube = float(opts.tube)
    k = lbg.size - tr.tube_rows
    c = 1.0 / tube ** 2
    e2 = np.array(tr.g_fn(V0, P)).ravel()[k:]
    solver = _tube_floor_nlp(tr, opts.linear_solver, opts.tol, opts.max_iter)
    sol = solver(x0=np.append(V0, c * e2.max(initial=0.0)), p=np.append(P, c),
                 lbx=np.append(lbx, 0.0), ubx=np.append(ubx, np.inf),
                 lbg=np.concatenate([lbg[:k], np.full(tr.tube_rows, -np.inf)]),
                 ubg=np.concatenate([ubg[:k], np.zeros(tr.tube_rows)]))
    stats = solver.stats()
    radius = float(np.sqrt(max(float(sol["f"]), 0.0))) * tube
    return {"radius": radius, "feasible": radius <= tube,
            "success": bool(stats.get("success", False)),
            "status": str(stats.get("return_status", "")),
            "iterations": int(stats.get("iter_count", -1))}


def _nlp_diagnostics(opts: OptimalOptions, tr: OcpTranscription, stats: dict, status: str,
                     iters: int, f_opt: float, terms: np.ndarray,
                     weights: tuple[float, float, float], eq_res: float, ws_name: str,
                     why_nlp: str, N: int, t0: float, tF: float, t_ws: float,
                     t_solve: float) -> dict[str, Any]:
    """The NLP route's diagnostics (:func:`solve_optimal_inversion`)."""
    L = tr.L
    # the solver that gave the result (auto's interior point may have handed over to IPOPT)
    solver = "ipopt" if "interior" in stats else opts.nlp_solver
    diag: dict[str, Any] = {
        "w": 1.0,
        "solver": "sqp (Gauss-Newton, condensed)" if solver == "sqp" else
        "interior (stage-wise, Riccati)" if solver == "interior" else
        f"ipopt ({opts.linear_solver})",
        "qpsol": "osqp" if solver == "sqp" else None,
        "derivatives": tr.derivatives if solver == "ipopt" else None,
        "nlp_status": status, "iterations": iters,
        "objective": {
            "total": f_opt,
            "tracking": {"integral": float(terms[0]), "weight": weights[0],
                         "value": weights[0] * float(terms[0]), "unit": "m^2 s"},
            "effort": {"integral": float(terms[1]), "weight": weights[1],
                       "value": weights[1] * float(terms[1]), "unit": "A^2 s"},
            "rate": {"integral": float(terms[2]), "weight": weights[2],
                     "value": weights[2] * float(terms[2]), "unit": "A^2/s"},
        },
        "equality_residual_max": eq_res,
        "warm_start": ws_name,
        "route": "nlp", "route_reason": why_nlp,
        "scheme": "radau", "degree": L.d, "intervals": N, "unknowns": L.n_var,
        "tube": opts.tube,
        "horizon": [t0, tF],
        "time_build": tr.time_build, "time_warm_start": t_ws, "time_solve": t_solve,
    }
    if "interior" in stats:
        diag["interior"] = {k: stats["interior"][k] for k in
                            ("return_status", "iter_count")}
    if solver == "sqp":
        diag["qp_iterations"] = stats["qp_iterations"]
        diag["qp_polished"] = stats["qp_polished"]
        diag["time_split"] = {"linearize": stats["t_eval"], "condense": stats["t_condense"],
                              "osqp": stats["t_qp"]}
    return diag


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------

def _horizon(model: Model, task: InversionTask, tail_tol: float) -> tuple[np.ndarray, tuple]:
    """The sample grid of the exact method (same pre-/postactuation windows) and the zero
    dynamics at both rest poses (for the boundary states)."""
    inv = inverse_model(model, 1.0)
    traj = task.trajectory
    zds = (zero_dynamics(inv, traj.start_pose), zero_dynamics(inv, traj.end_pose))
    ev0, ev1 = zds[0].eigenvalues.real, zds[1].eigenvalues.real
    pre = window_from_eigenvalues(ev0[ev0 > 0], tail_tol)
    post = window_from_eigenvalues(ev1[ev1 < 0], tail_tol)
    return time_grid(task, pre=pre, post=post), zds


def _reference(model: Model, task: InversionTask, opts: OptimalOptions, t: np.ndarray
               ) -> tuple[InversionResult | None, str]:
    """The warm-start trajectory and its name: the exact solution or the rigid one."""
    if opts.warm_start in ("auto", "exact"):
        exact_opts = ExactOptions(tail_tol=opts.tail_tol)
        exact_task = dataclasses.replace(task, horizon=(float(t[0]), float(t[-1])))
        try:
            res = solve_stable_inversion(model, exact_task, exact_opts)
            if res.success:
                return res, "exact"
            log.info("optimal: exact warm start did not converge (%s)", res.message)
        except FlexinvError as exc:
            if opts.warm_start == "exact":
                raise
            log.info("optimal: no exact warm start (%s: %s)", exc.code, exc)
        if opts.warm_start == "exact":
            raise FlexinvError("solver_failed", "exact inversion for the warm start failed")
    rigid_task = dataclasses.replace(task, horizon=(float(t[0]), float(t[-1])))
    return solve_rigid(model, rigid_task, RigidOptions()), "rigid"


@dataclasses.dataclass(frozen=True)
class NlpSetup:
    """The NLP of one task as :func:`solve_optimal_inversion` hands it to its solver."""

    tr: OcpTranscription
    #: the collocation mesh (N + 1,) [s] and its interval lengths (N,) [s]
    mesh: np.ndarray
    h: np.ndarray
    #: r_d at the collocation points (N d, n_r), time order [m]
    rd_c: np.ndarray
    #: the NLP parameters (``OcpTranscription.parameters``)
    P: np.ndarray
    #: the rest states x_i = [q_i, q_i'] at t0 and tF
    x_start: np.ndarray
    x_end: np.ndarray
    #: (W, rho, sigma)
    weights: tuple[float, float, float]


def nlp_setup(model: Model, task: InversionTask, opts: OptimalOptions, t: np.ndarray,
              zds: tuple, derivatives: str = "intervals") -> NlpSetup:
    """The transcription (cached), mesh, parameters and rest states of the NLP of ``task``
    on the horizon ``t`` with the zero dynamics ``zds`` of ``_horizon``."""
    fm = forward_model(model)
    t0, tF = float(t[0]), float(t[-1])
    N = opts.intervals or max(10, int(math.ceil((tF - t0) / DEFAULT_INTERVAL - 1e-9)))
    # IPOPT's solver is built for the interior point too (auto hands over to it)
    tr = ocp_transcription(fm, opts.degree, N, opts.tube is not None,
                           "sqp" if opts.nlp_solver == "sqp" else "ipopt",
                           opts.linear_solver, opts.tol, opts.max_iter, opts.timeout,
                           derivatives)
    mesh = np.linspace(t0, tF, N + 1)
    h = np.diff(mesh)
    tc = (mesh[:-1, None] + h[:, None] * tr.col.tau[None, 1:]).ravel()
    rd_c = task.trajectory.evaluate(tc, order=0)[0]  # (N d, nr)
    ind = list(fm.partition.independent)
    x_start = np.concatenate([zds[0].q_eq[ind], np.zeros(fm.n_i)])
    x_end = np.concatenate([zds[1].q_eq[ind], np.zeros(fm.n_i)])
    weights = (opts.weight_tracking, opts.weight_current, opts.weight_current_rate)
    return NlpSetup(tr, mesh, h, rd_c, tr.parameters(h, rd_c, weights), x_start, x_end,
                    weights)


def nlp_first_solve(model: Model, task: InversionTask, opts: OptimalOptions,
                    derivatives: str = "intervals"
                    ) -> tuple[NlpSetup, np.ndarray, tuple[np.ndarray, ...]]:
    """The NLP, warm start V0 and bounds (lbx, ubx, lbg, ubg) of the first NLP solve of
    :func:`solve_optimal_inversion` (before any backoff repair), for the benchmarks and
    the tests that solve it by other routes."""
    t, zds = _horizon(model, task, opts.tail_tol)
    ref, _ = _reference(model, task, opts, t)
    nlp = nlp_setup(model, task, opts, t, zds, derivatives)
    V0 = _warm_start(model, nlp.tr, nlp.mesh, ref, nlp.x_start, nlp.x_end)
    bounds = _bounds(model, nlp.tr, nlp.x_start, nlp.x_end, opts.tube, _backoffs(model))
    return nlp, V0, bounds


def tracking_error_max(model: Model, task: InversionTask, opts: OptimalOptions,
                       nlp: NlpSetup, V: np.ndarray) -> float:
    """max |r - r_d| [m] on the task's samples of the NLP solution ``V`` (the output of
    :func:`solve_optimal_inversion`'s ``tracking_error_max`` before its limit checks)."""
    t, _ = _horizon(model, task, opts.tail_tol)
    s = sample(task, t)
    sig = _sample_solution(model, nlp.tr, s, nlp.mesh, V)
    return float(np.linalg.norm(sig["r"] - s.rd, axis=1).max(initial=0.0))


def solve_optimal_inversion(model: Model, task: InversionTask,
                            options: OptimalOptions | None = None, *,
                            route: str | None = None,
                            derivatives: str = "intervals") -> InversionResult:
    """The closest feasible noncausal feedforward (method ``optimal``).

    Parameters
    ----------
    model : Model
        Its ``limits`` (current, stroke, min_gap, a1, a2) become inequality constraints.
    task : InversionTask
        The exact end-effector is tracked (``w`` is ignored). ``horizon: auto`` gives the
        exact method's horizon (pre-/postactuation windows from the zero dynamics).
    options : OptimalOptions, optional
        Default: ``OptimalOptions()``.
    route : {"auto", "nlp"}, optional
        ``auto``: the exact solution when it keeps every limit and the current weights are
        negligible (see the module docstring), else the NLP; ``nlp``: always the NLP.
        Default: ``options.route``.
    derivatives : {"intervals", "casadi"}, optional
        Where IPOPT's constraint Jacobian and Lagrangian Hessian come from: assembled from
        the compiled per-interval functions (``solvers/ocp_derivatives.py``, the default;
        CasADi's with a tube) or CasADi's of the whole NLP graph. The same NLP, so the
        same optimum (``tests/test_optimal.py``); the first is several times cheaper.

    Returns
    -------
    InversionResult
        Method ``optimal``, on the task's sample grid: q (f,), qd, qdd (Eq. 35 at the
        returned u), u [A] (piecewise linear between the control points), lambda, r.
        ``diagnostics`` adds ``solver``, ``nlp_status``, ``iterations``, ``objective``
        (total and the terms ``tracking`` = int |r - r_d|^2 [m^2 s], ``effort`` =
        int |u|^2 [A^2 s], ``rate`` = int |u'|^2 [A^2/s], each with its weighted value),
        ``tracking_error_max`` / ``tracking_error_rms`` [m] at the samples,
        ``active_constraints`` (see :func:`active_constraints`), ``warm_start``,
        ``intervals``, ``degree``, ``unknowns``, ``time_build``, ``time_warm_start``,
        ``time_solve``, ``wall_time`` [s]; for ``sqp`` also ``qp_iterations`` (OSQP's, per
        subproblem), ``qp_polished`` and ``time_split``. ``success=False`` (status 1:
        iteration or time limit, 2: infeasible or failed) when the NLP does not converge;
        never an exception for a failed NLP. ``route`` (``exact within limits`` or
        ``nlp``) and ``route_reason`` say which route was taken and why; on the exact
        route the NLP fields are absent, ``objective`` holds the same terms evaluated on
        the samples (trapezoidal rule, u' by finite differences) and ``exact`` the exact
        solver's diagnostics.

    Raises
    ------
    FlexinvError
        ``invalid_task`` for bad options; ``outside_workspace`` / ``near_singularity``
        from the warm start when neither exact nor rigid inversion has a solution.
    """
    t_wall = time.perf_counter()
    opts = options or OptimalOptions()
    route = opts.route if route is None else route
    if route not in ROUTES:
        raise ValueError(f"route must be one of {ROUTES}, got {route!r}")
    t, zds = _horizon(model, task, opts.tail_tol)
    t_ws = time.perf_counter()
    ref, ws_name = _reference(model, task, opts, t)
    t_ws = time.perf_counter() - t_ws
    why_nlp = "forced" if route == "nlp" else _why_nlp(model, opts, ref, ws_name)
    if why_nlp is None:
        return _exact_as_optimal(model, task, opts, ref, t_ws, t_wall)
    nlp = nlp_setup(model, task, opts, t, zds, derivatives)
    tr, mesh, h, rd_c, P = nlp.tr, nlp.mesh, nlp.h, nlp.rd_c, nlp.P
    x_start, x_end, weights = nlp.x_start, nlp.x_end, nlp.weights
    N, t0, tF = tr.N, float(t[0]), float(t[-1])

    t_v0 = time.perf_counter()
    V = V_start = _warm_start(model, tr, mesh, ref, x_start, x_end)
    t_ws += time.perf_counter() - t_v0
    s = sample(task, t)
    backoff = _backoffs(model)
    repairs: list[dict[str, Any]] = []
    t_solve, iters = 0.0, 0
    # the NLP keeps its limits at the collocation points; the output is sampled between
    # them, so where it still leaves a limit the backoff grows (by a quarter and twice the
    # excess) and the NLP is solved again from its own solution
    for attempt in range(MAX_BACKOFF_REPAIRS + 1):
        lbx, ubx, lbg, ubg = _bounds(model, tr, x_start, x_end, opts.tube, backoff)
        t_s = time.perf_counter()
        V, g, f_opt, stats = _solve_nlp(tr, opts, V, P, h, rd_c, weights,
                                        (lbx, ubx, lbg, ubg))
        t_solve += time.perf_counter() - t_s
        status = str(stats.get("return_status", ""))
        ok = bool(stats.get("success", False))
        iters += int(stats.get("iter_count", -1))
        terms = np.array(tr.terms(V, P)).ravel()
        eq_res = float(np.abs(g[:tr.n_eq]).max(initial=0.0))
        diag = _nlp_diagnostics(opts, tr, stats, status, iters, f_opt, terms, weights,
                                eq_res, ws_name, why_nlp, N, t0, tF, t_ws, t_solve)
        diag["limit_backoff"] = dict(backoff)
        diag["limit_repairs"] = repairs
        if not ok or not np.all(np.isfinite(V)):
            limit = "Maximum_Iterations" in status or "Maximum_WallTime" in status or \
                "max_iter" in status.lower()
            msg = (f"optimal inversion ({diag['solver'].split()[0]}) did not converge: "
                   f"{status} after "
                   f"{iters} iterations (equality residual {eq_res:.3e})")
            if stats.get("message"):  # the SQP says what failed and why
                msg += f": {stats['message']}"
            if opts.tube is not None and opts.nlp_solver == "ipopt":
                # was the tube itself infeasible? (its violation minimized on its own)
                fl = tube_floor(tr, opts, V_start, P, (lbx, ubx, lbg, ubg))
                diag["tube_floor"] = fl
                if fl["success"] and not fl["feasible"]:
                    limit = False
                    msg = (f"optimal inversion: the tube of radius {opts.tube:.4g} m is "
                           f"infeasible under the limits: the smallest radius they allow "
                           f"at the collocation points is {fl['radius']:.4g} m (the tube's "
                           f"violation minimized on its own from the warm start; {status} "
                           f"after {iters} iterations)")
                elif fl["success"]:
                    msg += (f"; a tube of {fl['radius']:.4g} m is feasible, so the tube is "
                            "not the cause")
            diag["wall_time"] = time.perf_counter() - t_wall
            return _failed(model, s, diag, 1 if limit else 2, msg)
        try:
            sig = _sample_solution(model, tr, s, mesh, V)
        except FlexinvError as exc:
            diag["wall_time"] = time.perf_counter() - t_wall
            return _failed(model, s, diag, 2, f"optimal inversion: output failed: {exc}")
        if "current" in model.limits:  # IPOPT honours bounds; OSQP only to its tolerance
            imax = model.limits["current"]
            diag["current_clipped_max"] = float(max(0.0, np.abs(sig["u"]).max() - imax))
            sig["u"] = np.clip(sig["u"], -imax, imax)
        bad = sig["residual"] > CONSTRAINT_TOL
        if bad.any():
            kb = int(np.argmax(bad))
            diag["wall_time"] = time.perf_counter() - t_wall
            return _failed(model, s, diag, 2, f"optimal inversion: geometric constraints "
                           f"not restored at t = {t[kb]:.4f} s (residual "
                           f"{sig['residual'][kb]:.3g} m)")
        margins = limit_margins(model, s.t, sig["q"], sig["qd"], sig["u"])
        violated = {k: m for k, m in margins.items() if m["margin"] < 0}
        if not violated:
            break
        repairs.append({k: m["excess"] for k, m in violated.items()})
        if attempt == MAX_BACKOFF_REPAIRS:
            name, m = next(iter(violated.items()))
            diag["wall_time"] = time.perf_counter() - t_wall
            return _failed(model, s, diag, 2, f"optimal inversion: the sampled output "
                           f"exceeds the {name} limit at drive {m['drive']} by "
                           f"{m['excess']:.3g} {m['unit']} at t = {m['time']:.4f} s after "
                           f"{attempt} re-solves with a larger backoff")
        for k, m in violated.items():
            backoff[k] = 1.25 * backoff[k] + 2.0 * m["excess"]
        log.info("optimal: sampled output exceeds %s; re-solving with backoff %s",
                 sorted(violated), backoff)
    err = np.linalg.norm(sig["r"] - s.rd, axis=1)
    diag["tracking_error_max"] = float(err.max(initial=0.0))
    diag["tracking_error_rms"] = float(np.sqrt(np.mean(err ** 2)))
    diag["tracking_error_time"] = float(t[int(np.argmax(err))])
    diag["active_constraints"] = active_constraints(model, tr, mesh, V, opts.tube, rd_c,
                                                    backoff)
    diag["wall_time"] = time.perf_counter() - t_wall
    msg = (f"{diag['solver']}: {status} in {iters} iterations, tracking error max "
           f"{diag['tracking_error_max']:.3g} m, {len(diag['active_constraints'])} active "
           f"constraint runs")
    log.info("optimal: %s (%.2f s)", msg, diag["wall_time"])
    res = make_result("optimal", model, s, sig["q"], sig["qd"], sig["qdd"], sig, diag,
                      message=msg)
    # make_result's constraint_residual_max is the geometric residual here (the servo
    # constraints are relaxed); tracking_error_exact_max is max |r - r_d| per component.
    return res


# --------------------------------------------------------------------------------------
# the exact route: limits inactive, regularization negligible
# --------------------------------------------------------------------------------------

def _why_nlp(model: Model, opts: OptimalOptions, ref: InversionResult, ws_name: str
             ) -> str | None:
    """None when the exact solution ``ref`` is the optimum (module docstring), else why the
    NLP is needed."""
    W = opts.weight_tracking
    if opts.weight_current > EXACT_ROUTE_EFFORT_RATIO * W:
        return (f"weight_current / weight_tracking = {opts.weight_current / W:.3g} > "
                f"{EXACT_ROUTE_EFFORT_RATIO:g}")
    if opts.weight_current_rate > EXACT_ROUTE_RATE_RATIO * W:
        return (f"weight_current_rate / weight_tracking = {opts.weight_current_rate / W:.3g}"
                f" > {EXACT_ROUTE_RATE_RATIO:g}")
    if ws_name != "exact":
        return "no exact solution (warm start from the rigid one)"
    violated = {k: m for k, m in ref.diagnostics["limit_margins"].items() if m["margin"] < 0}
    if violated:
        name, m = min(violated.items(), key=lambda kv: kv[1]["margin"])
        return (f"the exact solution violates {', '.join(sorted(violated))} (worst: {name} "
                f"by {-m['margin']:.3g} at t = {m['time']:.4f} s)")
    return None


def _exact_as_optimal(model: Model, task: InversionTask, opts: OptimalOptions,
                      ref: InversionResult, t_ws: float, t_wall: float) -> InversionResult:
    """The exact solution ``ref`` as method ``optimal``'s result, with the objective terms
    on its samples and the limits within :data:`ACTIVE_REL_TOL` of their scale."""
    t, u = ref.t, ref.u
    err2 = np.sum((ref.r - ref.r_desired) ** 2, axis=1)
    udot = np.gradient(u, t, axis=0)
    integrals = (float(np.trapezoid(err2, t)), float(np.trapezoid(np.sum(u ** 2, axis=1), t)),
                 float(np.trapezoid(np.sum(udot ** 2, axis=1), t)))
    weights = (opts.weight_tracking, opts.weight_current, opts.weight_current_rate)
    objective: dict[str, Any] = {"total": float(np.dot(weights, integrals))}
    for name, unit, w, i in zip(("tracking", "effort", "rate"), ("m^2 s", "A^2 s", "A^2/s"),
                                weights, integrals, strict=True):
        objective[name] = {"integral": i, "weight": w, "value": w * i, "unit": unit}
    margins = ref.diagnostics["limit_margins"]
    active = [{"limit": k, "coordinate": m.get("drive"), "bound": None,
               "time_start": m["time"], "time_end": m["time"], "value": m.get("limit")}
              for k, m in margins.items()
              if m["margin"] <= ACTIVE_REL_TOL * limit_scale(model, k)]
    err = np.sqrt(err2)
    exact_diag = {k: v for k, v in ref.diagnostics.items() if k != "limit_margins"}
    common = ("cond_delta_max", "constraint_residual_max", "tracking_error_exact_max",
              "n_samples")
    diag: dict[str, Any] = {
        "method": "optimal",
        **{k: ref.diagnostics[k] for k in common},
        "limit_margins": margins,
        "w": 1.0,
        "route": "exact within limits",
        "route_reason": (f"the exact solution keeps every limit and rho / W, sigma / W are "
                         f"at most {EXACT_ROUTE_EFFORT_RATIO:g}, {EXACT_ROUTE_RATE_RATIO:g}"),
        "solver": "exact stable inversion", "objective": objective,
        "warm_start": "exact", "tube": opts.tube,
        "horizon": [float(t[0]), float(t[-1])],
        "tracking_error_max": float(err.max(initial=0.0)),
        "tracking_error_rms": float(np.sqrt(np.mean(err2))),
        "tracking_error_time": float(t[int(np.argmax(err))]),
        "active_constraints": active,
        "time_warm_start": t_ws, "exact": exact_diag,
        "wall_time": time.perf_counter() - t_wall,
    }
    msg = (f"exact within limits: the exact inversion keeps every limit (tracking error max "
           f"{diag['tracking_error_max']:.3g} m)")
    log.info("optimal: %s (%.3f s)", msg, diag["wall_time"])
    return dataclasses.replace(ref, method="optimal", message=msg, diagnostics=diag)


def _failed(model: Model, s: SampledTrajectory, diag: dict, status: int, message: str
            ) -> InversionResult:
    n = len(s.t)
    log.warning("%s", message)
    return InversionResult(
        success=False, status=status, message=message, method="optimal", t=s.t,
        q=np.full((n, model.n_q), np.nan), qd=np.full((n, model.n_q), np.nan),
        qdd=np.full((n, model.n_q), np.nan), u=np.full((n, model.n_u), np.nan),
        lam=np.full((n, model.n_c), np.nan), r=np.full((n, model.n_r), np.nan),
        r_desired=s.rd,
        names={"q": model.q_names, "u": model.u_names, "r": model.r_names,
               "actuated": [model.q_names[k] for k in model.actuated],
               "lambda": [f"lambda{k + 1}" for k in range(model.n_c)]},
        diagnostics={"method": "optimal", **diag})
