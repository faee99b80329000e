"""Optimal inversion under actuator limits: the closest feasible noncausal feedforward.

Exact stable inversion (``solvers/stable_inversion.py``) answers which inputs make the
end-effector follow r_d exactly; on the rig that answer may exceed a limit. Method
``optimal`` relaxes the servo constraints r(q) = r_d into the objective and keeps the
model's limits as inequality constraints:

    min  int_{t0}^{tF} |r(q) - r_d|^2_W + rho |u|^2 + sigma |u'|^2 dt
    s.t. the forward dynamics in minimal form (Eq. 35), c(q) = 0,
         |u_j| <= i_max, stroke_lo <= s_j <= stroke_hi, s1 - s2 >= min_gap,
         a1, a2 in their windows, optionally |r(q) - r_d| <= epsilon (a tube),
         rest at the start pose at t0 and at the end pose at tF.

Transcription. The same Radau collocation as the exact case, but of the *forward* model
(``solvers/forward_model.py``): states x_i = [q_i, q_i'] with q_i = [q_e, s1, s2] (6 on the
robot, 4 on the cart), the dependent coordinates q_d = [a1, a2] as algebraic unknowns with
c(q) = 0 at every collocation point, and the inputs u at the collocation points as free
decision variables. Per interval k the unknowns are

    w_k = [X_k0, X_k1..X_kd, Z_k1..Z_kd, U_k1..U_kd],

and the equations are  sum_l C_lj X_kl = h_k f(X_kj, Z_kj, U_kj),  c(X_kj, Z_kj) = 0  and
continuity X_{k+1,0} = sum_l D_l X_kl. One CasADi SX function of one interval (residuals,
the interval's quadrature of |r - r_d|^2 and |u|^2, the tube terms) is ``map``-ped over
the intervals inside an MX graph, so neither building the NLP nor its exact Hessian loops
over intervals in Python. The integrals use the Radau quadrature of the collocation
points; u is piecewise linear through (t0, 0) and the collocation points (Radau's last
point is the interval end, so the control points are shared between intervals), and the
rate term is the exact integral of |u'|^2 of that interpolant, sum |du|^2 / dt.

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

Mesh. Intervals of :data:`DEFAULT_INTERVAL` (5 ms, degree 3) unless ``intervals`` is
given: coarser than the exact method's 4 ms (the NLP carries 3 extra states and the
inputs). Measured on the line task: 10 ms already agrees with the exact solution to 3e-8 m
when the limits are inactive, but on the 0.15 s line, whose optimum is bang-bang at the
current limit, the 10 ms prediction (12.9 mm) and the simulated rig (31 mm) disagree,
while at 5 ms they agree (12.9 mm predicted, 11.8 mm in the rig).

Output. On the task's sample grid: x_i from the collocation polynomials, q_d restored by
Newton on c = 0 (Fig. 7), u linearly interpolated between the control points (so the
current limit holds at every sample), and q', q'', lambda from the forward model (Eqs.
33, 35) at (q, q_i', u), so the returned accelerations are consistent with the returned
currents. The predicted end-effector r(q) and its error against r_d are reported.

Solvers. ``ipopt`` (exact Hessian, MUMPS or SPRAL; NUMERICS.md: MUMPS with
``mumps_scaling = 0``) or ``sqp`` (``solvers/ocp_sqp.py``: Gauss-Newton SQP whose QP
subproblems OSQP solves after the collocation unknowns inside each interval are condensed
out; CasADi's ``sqpmethod`` with OSQP on the uncondensed QP does not converge, see that
module). Both start from the exact solution evaluated at the collocation points when it
exists (``warm_start``), else from the rigid one.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import compiled, evaluate
from flexinv.solvers.forward_model import ForwardModel, forward_model
from flexinv.solvers.inverse_model import _assemble
from flexinv.solvers.inversion import (
    CONSTRAINT_TOL,
    SampledTrajectory,
    inverse_model,
    make_result,
    sample,
    solve_rigid,
    time_grid,
    window_from_eigenvalues,
)
from flexinv.solvers.model import Model
from flexinv.solvers.ocp_sqp import solve_ocp_sqp
from flexinv.solvers.options import InversionOptions, InversionTask
from flexinv.solvers.result import InversionResult
from flexinv.solvers.stable_inversion import Collocation, collocation
from flexinv.solvers.zero_dynamics import zero_dynamics

log = logging.getLogger(__name__)

#: default collocation interval of the OCP [s] when ``intervals`` is not given
DEFAULT_INTERVAL = 5e-3
#: distance kept from each limit inside the NLP (limit units: A, m, rad). The output u is a
#: convex combination of the control points, so |u| <= i_max - backoff at every sample; the
#: positions between collocation points stay within it too (their polynomial error is
#: below 1e-8 on the rig at 5 ms).
LIMIT_BACKOFF = 1e-7
#: a limit counts as active where its margin is below this fraction of the limit's scale
ACTIVE_REL_TOL = 1e-4
#: IPOPT / SQP defaults where the generic options were left at their exact-method values
DEFAULT_NLP_TOL = 1e-9
DEFAULT_NLP_MAX_ITER = 500

_SOLVERS = ("ipopt", "sqp")
_WARM_STARTS = ("auto", "exact", "rigid")
_LINEAR_SOLVERS = ("mumps", "spral")


@dataclass(frozen=True)
class OptimalOptions:
    """Options of method ``optimal`` (typed; read from :class:`InversionOptions`).

    Attributes
    ----------
    solver : str
        ``ipopt`` (interior point, exact Hessian) or ``sqp`` (Gauss-Newton SQP, condensed
        QPs by OSQP; ``solvers/ocp_sqp.py``). Default ``ipopt``.
    linear_solver : str
        IPOPT's sparse linear solver, ``mumps`` (default, run with mumps_scaling = 0) or
        ``spral``.
    weight_tracking : float
        W of the tracking term, W |r - r_d|^2 [1/(m^2 s)]; default 1e6 (1 mm of error held
        for 1 s costs 1).
    weight_current : float
        rho of the effort term, rho |u|^2 [1/(A^2 s)]; default 1e-6 (a regularization: it
        moves the feasible optimum by far less than 1e-9 m).
    weight_current_rate : float
        sigma of the rate term, sigma |u'|^2 [s/A^2]; default 1e-9 (keeps the bang-bang
        parts of a limited solution free of chattering between control points).
    tube : float or None
        Radius epsilon [m] of a path constraint |r(q) - r_d| <= epsilon at every collocation
        point; None (default): no tube. Solver ``ipopt`` only.
    warm_start : str
        ``auto`` (the exact solution, falling back to the rigid one if exact inversion
        fails), ``exact`` or ``rigid``.
    intervals : int or None
        Collocation intervals; None: :data:`DEFAULT_INTERVAL` each.
    degree : int
        Radau collocation degree (default 3).
    tol : float
        NLP tolerance (IPOPT ``tol``; SQP: relative decrease of the objective in the last
        step, at least 1e-8, with the constraint violation below 1e-7).
    max_iter : int
        NLP iteration limit.
    tail_tol : float
        Neglected tail for the auto horizon [m] (as for ``exact``).
    timeout : float or None
        Wall-time limit [s] (IPOPT ``max_wall_time``; the service enforces it too).
    """

    solver: str = "ipopt"
    linear_solver: str = "mumps"
    weight_tracking: float = 1e6
    weight_current: float = 1e-6
    weight_current_rate: float = 1e-9
    tube: float | None = None
    warm_start: str = "auto"
    intervals: int | None = None
    degree: int = 3
    tol: float = DEFAULT_NLP_TOL
    max_iter: int = DEFAULT_NLP_MAX_ITER
    tail_tol: float = 1e-9
    timeout: float | None = None

    def __post_init__(self) -> None:
        for name, choices in (("solver", _SOLVERS), ("warm_start", _WARM_STARTS),
                              ("linear_solver", _LINEAR_SOLVERS)):
            if getattr(self, name) not in choices:
                raise FlexinvError("invalid_task", f"option {name} = {getattr(self, name)!r} "
                                   f"is not one of {list(choices)}", f"/options/{name}")
        for name in ("weight_tracking", "weight_current", "weight_current_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise FlexinvError("invalid_task", f"option {name} = {v!r} must be a finite "
                                   "number >= 0", f"/options/{name}")
        if self.weight_tracking <= 0:
            raise FlexinvError("invalid_task", "option weight_tracking must be > 0",
                               "/options/weight_tracking")
        if self.tube is not None and not (math.isfinite(self.tube) and self.tube > 0):
            raise FlexinvError("invalid_task", f"option tube = {self.tube!r} must be a "
                               "positive number of metres", "/options/tube")
        if self.tube is not None and self.solver == "sqp":
            raise FlexinvError("invalid_task", "option tube is taken by solver ipopt only "
                               "(the SQP does not converge with the tube's rows)",
                               "/options/tube")

    @classmethod
    def from_options(cls, options: Any) -> OptimalOptions:
        """Read the fields from any options object (missing attributes: defaults).

        The generic ``tol``, ``max_iter`` and ``degree`` of :class:`InversionOptions`
        default to the exact method's values; left at those, this method's defaults apply
        (:data:`DEFAULT_NLP_TOL`, :data:`DEFAULT_NLP_MAX_ITER`, degree 3), as ``scipy_bvp``
        does with ``tol``.
        """
        generic = InversionOptions()
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if not hasattr(options, f.name):
                continue
            v = getattr(options, f.name)
            if f.name in ("tol", "max_iter", "degree") and v == getattr(generic, f.name):
                continue
            values[f.name] = v
        return cls(**values)


# --------------------------------------------------------------------------------------
# the transcription
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Layout:
    """Index bookkeeping of the decision vector V = [w_0 .. w_{N-1}, X_N]."""

    N: int
    d: int
    nx: int
    nz: int
    nu: int
    nr: int

    @property
    def nw(self) -> int:
        return (self.d + 1) * self.nx + self.d * (self.nz + self.nu)

    @property
    def n_var(self) -> int:
        return self.N * self.nw + self.nx

    def split(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """X (N, d+1, nx), Z (N, d, nz), U (N, d, nu), X_N (nx,)."""
        N, d, nx, nz, nu = self.N, self.d, self.nx, self.nz, self.nu
        W = V[:N * self.nw].reshape(N, self.nw)
        a, b = (d + 1) * nx, (d + 1) * nx + d * nz
        return (W[:, :a].reshape(N, d + 1, nx), W[:, a:b].reshape(N, d, nz),
                W[:, b:].reshape(N, d, nu), V[N * self.nw:])

    def join(self, X: np.ndarray, Z: np.ndarray, U: np.ndarray, XN: np.ndarray) -> np.ndarray:
        N = self.N
        W = np.hstack([X.reshape(N, -1), Z.reshape(N, -1), U.reshape(N, -1)])
        return np.concatenate([W.ravel(), XN])


class OcpTranscription:
    """The NLP of one (model, mesh size, degree, tube flag, solver): built once, cached.

    The mesh (interval lengths), r_d at the collocation points and the weights are NLP
    parameters, so one build serves every task with the same number of intervals.
    """

    def __init__(self, fm: ForwardModel, col: Collocation, n_intervals: int, tube: bool,
                 solver: str, linear_solver: str, tol: float, max_iter: int,
                 timeout: float | None):
        t_build = time.perf_counter()
        model = fm.model
        self.fm, self.col, self.N, self.tube = fm, col, n_intervals, tube
        ni, nz, nu, nr = fm.n_i, fm.n_d, model.n_u, model.n_r
        nx, d, N = 2 * ni, col.degree, n_intervals
        self.L = L = _Layout(N, d, nx, nz, nu, nr)
        ind = list(fm.partition.independent)
        self.ind = ind
        #: quadrature weights of the collocation points on [0, 1]
        self.b = _quadrature_weights(col)
        self.dtau = np.diff(col.tau)  # (d,)

        x, z, u = ca.SX.sym("x", nx), ca.SX.sym("z", nz), ca.SX.sym("u", nu)
        q = _assemble(fm.partition, x[:ni], z)
        _, qdd, _ = fm.dynamics(q, x[ni:], u, ca.DM.zeros(model.n_q))
        fx = ca.vertcat(x[ni:], qdd[ind])
        gc = model.c(q) if nz else ca.SX(0, 1)
        r = model.r(q, 1.0)
        point = ca.Function("ocp_point", [x, z, u], [fx, gc, r])

        w, h = ca.SX.sym("w", L.nw), ca.SX.sym("h")
        RD = ca.SX.sym("rd", nr, d)
        a0, a1 = (d + 1) * nx, (d + 1) * nx + d * nz
        X = ca.reshape(w[:a0], nx, d + 1)
        Z = ca.reshape(w[a0:a1], nz, d) if nz else ca.SX(0, d)
        U = ca.reshape(w[a1:], nu, d)
        res, e2, evec = [], [], []
        j_track, j_u = 0, 0
        for j in range(d):
            fj, gj, rj = point(X[:, j + 1], Z[:, j], U[:, j])
            res += [X @ col.C[:, j] - h * fj, gj]
            ej = ca.sumsqr(rj - RD[:, j])
            e2.append(ej)
            evec.append(rj - RD[:, j])
            j_track += self.b[j] * ej
            j_u += self.b[j] * ca.sumsqr(U[:, j])
        interval = ca.Function("ocp_interval", [w, h, RD],
                               [ca.vertcat(*res), h * j_track, h * j_u, ca.vertcat(*e2),
                                ca.vertcat(*evec)],
                               ["w", "h", "rd"], ["res", "track", "effort", "e2", "e"])
        self.interval = interval
        imap = interval.map(N)

        # ---- the NLP in MX
        V = ca.MX.sym("V", L.n_var)
        n_p = N + nr * d * N + 3
        P = ca.MX.sym("P", n_p)
        Wm = ca.reshape(V[:N * L.nw], L.nw, N)
        XN = V[N * L.nw:]
        hrow = ca.reshape(P[:N], 1, N)
        RDm = ca.reshape(P[N:N + nr * d * N], nr, d * N)
        w_track, rho, sigma = P[n_p - 3], P[n_p - 2], P[n_p - 1]
        res_m, track_m, eff_m, e2_m, e_m = imap(Wm, hrow, RDm)
        Xend = 0
        for lidx in range(d + 1):
            Xend = Xend + float(col.D[lidx]) * Wm[lidx * nx:(lidx + 1) * nx, :]
        X0_next = ca.horzcat(Wm[:nx, 1:], XN) if N > 1 else XN
        cont = X0_next - Xend
        Um = ca.reshape(Wm[a1:, :], nu, d * N)  # columns in time order
        dU = ca.horzcat(Um[:, 0], Um[:, 1:] - Um[:, :-1])
        dt = ca.reshape(ca.DM(self.dtau) @ hrow, 1, d * N)
        rate = ca.sum2(ca.sum1(dU ** 2) / dt)
        self.track_fn = ca.Function("track", [V, P], [ca.sum2(track_m)])
        g_parts = [ca.vec(res_m), ca.vec(cont)]
        self.n_eq = int(res_m.numel() + cont.numel())
        # min_gap: s1 - s2 >= gap at every collocation point (rows of x: the actuated q_i)
        self.gap_rows = 0
        act_in_x = [ind.index(k) for k in model.actuated] if all(
            k in ind for k in model.actuated) else []
        if "min_gap" in model.limits and len(act_in_x) == 2:
            Xc = Wm[nx:a0, :]  # X_k1..X_kd
            Xc = ca.reshape(Xc, nx, d * N)
            gap = Xc[act_in_x[0], :] - Xc[act_in_x[1], :]
            g_parts.append(ca.vec(gap))
            self.gap_rows = d * N
        #: rows of x holding s1 and s2 (the gap rows' coordinates)
        self.gap_x = tuple(act_in_x)
        self.tube_rows = 0
        if tube:
            g_parts.append(ca.vec(e2_m))
            self.tube_rows = d * N
        g = ca.vertcat(*g_parts)
        terms = ca.vertcat(ca.sum2(track_m), ca.sum2(eff_m), rate)
        f = w_track * terms[0] + rho * terms[1] + sigma * terms[2]
        self.terms = ca.Function("ocp_terms", [V, P], [terms])
        nlp = {"x": V, "p": P, "f": f, "g": g}
        self.problem = nlp
        self.solver_name = solver
        # f = |R|^2: R stacks the quadrature-weighted tracking errors, currents and current
        # differences (the SQP's line search evaluates it; ``solvers/ocp_sqp.py``)
        sqb = ca.DM(np.sqrt(self.b))
        sqh = ca.sqrt(hrow)
        R_track = ca.sqrt(w_track) * ca.vec(
            ca.reshape(e_m, nr, d * N) * ca.repmat(ca.reshape(sqb @ sqh, 1, d * N), nr, 1))
        R_u = ca.sqrt(rho) * ca.vec(Um * ca.repmat(ca.reshape(sqb @ sqh, 1, d * N), nu, 1))
        R_du = ca.sqrt(sigma) * ca.vec(dU / ca.repmat(ca.sqrt(dt), nu, 1))
        self.residual_fn = ca.Function("ocp_residual", [V, P],
                                       [ca.vertcat(R_track, R_u, R_du)])
        self.g_fn = ca.Function("ocp_g", [V, P], [g])
        if solver == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                    "ipopt.linear_solver": linear_solver,
                    "ipopt.tol": tol, "ipopt.max_iter": max_iter,
                    "ipopt.mu_strategy": "adaptive",
                    "error_on_fail": False}
            if timeout:
                opts["ipopt.max_wall_time"] = float(timeout)
            if linear_solver == "mumps":
                opts["ipopt.mumps_scaling"] = 0
            self.nlp = ca.nlpsol("ocp_ipopt", "ipopt", nlp, opts)
        else:
            self.nlp = None  # solve_ocp_sqp works on the functions above
        self.time_build = time.perf_counter() - t_build

    def parameters(self, h: np.ndarray, rd_c: np.ndarray, weights: tuple[float, float, float]
                   ) -> np.ndarray:
        """P = [h (N), r_d at the collocation points (nr d N, time order), W, rho, sigma]."""
        return np.concatenate([h, rd_c.ravel(), np.asarray(weights, dtype=float)])


def _quadrature_weights(col: Collocation) -> np.ndarray:
    """int_0^1 of the Lagrange basis on the collocation points, shape (d,)."""
    s, wq = np.polynomial.legendre.leggauss(col.degree + 2)
    s, wq = 0.5 * (s + 1.0), 0.5 * wq
    return wq @ col.interior_basis_values(s)


@functools.lru_cache(maxsize=16)
def ocp_transcription(fm: ForwardModel, degree: int, n_intervals: int, tube: bool,
                      solver: str, linear_solver: str, tol: float, max_iter: int,
                      timeout: float | None) -> OcpTranscription:
    """The cached :class:`OcpTranscription` (building the NLP costs about a second)."""
    return OcpTranscription(fm, collocation("radau", degree), n_intervals, tube, solver,
                            linear_solver, tol, max_iter, timeout)


# --------------------------------------------------------------------------------------
# output post-processing
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _post_function(fm: ForwardModel) -> ca.Function:
    """(q, q_i', u) -> [q', q'', lambda, cond1(Delta), max|c|, r] at one sample (compiled).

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
    return compiled(ca.Function("post_optimal", [q, qdi, u], [out]))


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
    xi = np.einsum("nl,nlx->nx", col.basis_values(sloc), X[k])
    ni = fm.n_i
    n = len(t)
    q = np.empty((n, model.n_q))
    q[:, list(fm.partition.independent)] = xi[:, :ni]
    if fm.n_d:
        z_guess = np.einsum("nl,nlz->nz", col.interior_basis_values(sloc), Z[k])
        restore = fm.fast("restore").map(n)
        zq = evaluate(restore, z_guess.T, xi[:, :ni].T)[0].T
        zq = evaluate(restore, zq.T, xi[:, :ni].T)[0].T
        q[:, list(fm.partition.dependent)] = zq
    tu, uu = _control_points(tr, mesh, U)
    u = np.column_stack([np.interp(t, tu, uu[:, j]) for j in range(model.n_u)])
    out = evaluate(_post_function(fm).map(n), q.T, xi[:, ni:].T, u.T)[0].T
    nq, nc, nr = model.n_q, model.n_c, model.n_r
    c = 2 * nq + nc
    return {"q": q, "qd": out[:, :nq], "qdd": out[:, nq:2 * nq], "lam": out[:, 2 * nq:c],
            "u": u, "cond": out[:, c], "residual": out[:, c + 1], "r": out[:, c + 2:c + 2 + nr]}


# --------------------------------------------------------------------------------------
# bounds, warm start, active constraints
# --------------------------------------------------------------------------------------

def _limit_scale(model: Model, name: str) -> float:
    lim = model.limits[name]
    if isinstance(lim, (list, tuple)):
        return float(lim[1] - lim[0])
    return float(lim)


def _bounds(model: Model, tr: OcpTranscription, x_start: np.ndarray, x_end: np.ndarray,
            tube: float | None) -> tuple[np.ndarray, ...]:
    """lbx, ubx, lbg, ubg: limits with :data:`LIMIT_BACKOFF`, rest at both ends."""
    L, fm = tr.L, tr.fm
    lim = model.limits
    ind, dep = list(fm.partition.independent), list(fm.partition.dependent)
    xlo, xhi = np.full(L.nx, -np.inf), np.full(L.nx, np.inf)
    zlo, zhi = np.full(L.nz, -np.inf), np.full(L.nz, np.inf)
    ulo, uhi = np.full(L.nu, -np.inf), np.full(L.nu, np.inf)
    bo = LIMIT_BACKOFF
    if "current" in lim:
        ulo[:], uhi[:] = -lim["current"] + bo, lim["current"] - bo
    if "stroke" in lim:
        lo, hi = lim["stroke"]
        for k in model.actuated:
            if k in ind:
                xlo[ind.index(k)], xhi[ind.index(k)] = lo + bo, hi - bo
            else:
                zlo[dep.index(k)], zhi[dep.index(k)] = lo + bo, hi - bo
    for name in ("a1", "a2"):
        if name in lim and name in model.q_names:
            lo, hi = lim[name]
            k = model.q_names.index(name)
            if k in ind:
                xlo[ind.index(k)], xhi[ind.index(k)] = lo + bo, hi - bo
            else:
                zlo[dep.index(k)], zhi[dep.index(k)] = lo + bo, hi - bo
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
        lbg.append(np.full(tr.gap_rows, lim["min_gap"] + bo))
        ubg.append(np.full(tr.gap_rows, np.inf))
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
                       tube: float | None, rd_c: np.ndarray) -> list[dict[str, Any]]:
    """Where and which limit binds at the solution, from the collocation points.

    Returns
    -------
    list of dict
        ``{"limit", "coordinate", "bound", "time_start", "time_end", "value"}``: the limit's
        name (``current``, ``stroke``, ``min_gap``, ``a1``, ``a2``, ``tube``), the input or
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
        tol = ACTIVE_REL_TOL * _limit_scale(model, name) if name != "tube" else \
            ACTIVE_REL_TOL * float(value)
        for a, b in _runs(margin <= tol + 2 * LIMIT_BACKOFF):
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
        from flexinv.solvers.stable_inversion import solve_stable_inversion

        exact_opts = InversionOptions(tail_tol=opts.tail_tol)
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
    return solve_rigid(model, rigid_task, InversionOptions()), "rigid"


def solve_optimal_inversion(model: Model, task: InversionTask, options: Any = None
                            ) -> InversionResult:
    """The closest feasible noncausal feedforward (method ``optimal``).

    Parameters
    ----------
    model : Model
        Its ``limits`` (current, stroke, min_gap, a1, a2) become inequality constraints.
    task : InversionTask
        The exact end-effector is tracked (``w`` is ignored). ``horizon: auto`` gives the
        exact method's horizon (pre-/postactuation windows from the zero dynamics).
    options : InversionOptions or any object with the fields of :class:`OptimalOptions`
        Missing fields take the defaults of :class:`OptimalOptions`.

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
        never an exception for a failed NLP.

    Raises
    ------
    FlexinvError
        ``invalid_task`` for bad options; ``outside_workspace`` / ``near_singularity``
        from the warm start when neither exact nor rigid inversion has a solution.
    """
    t_wall = time.perf_counter()
    opts = options if isinstance(options, OptimalOptions) else \
        OptimalOptions.from_options(options if options is not None else InversionOptions())
    fm = forward_model(model)
    t, zds = _horizon(model, task, opts.tail_tol)
    t0, tF = float(t[0]), float(t[-1])
    N = opts.intervals or max(10, int(math.ceil((tF - t0) / DEFAULT_INTERVAL - 1e-9)))
    tr = ocp_transcription(fm, opts.degree, N, opts.tube is not None, opts.solver,
                           opts.linear_solver, opts.tol, opts.max_iter, opts.timeout)
    L = tr.L
    mesh = np.linspace(t0, tF, N + 1)
    h = np.diff(mesh)
    tc = (mesh[:-1, None] + h[:, None] * tr.col.tau[None, 1:]).ravel()
    rd_c = task.trajectory.evaluate(tc, order=0)[0]  # (N d, nr)
    ind = list(fm.partition.independent)
    x_start = np.concatenate([zds[0].q_eq[ind], np.zeros(fm.n_i)])
    x_end = np.concatenate([zds[1].q_eq[ind], np.zeros(fm.n_i)])
    lbx, ubx, lbg, ubg = _bounds(model, tr, x_start, x_end, opts.tube)
    weights = (opts.weight_tracking, opts.weight_current, opts.weight_current_rate)
    P = tr.parameters(h, rd_c, weights)

    t_ws = time.perf_counter()
    ref, ws_name = _reference(model, task, opts, t)
    V0 = _warm_start(model, tr, mesh, ref, x_start, x_end)
    t_ws = time.perf_counter() - t_ws

    t_solve = time.perf_counter()
    if opts.solver == "sqp":
        V, g, f_opt, sqp_stats = solve_ocp_sqp(tr, V0, P, h, rd_c, weights, lbx, ubx, lbg,
                                               ubg, opts.tol, opts.max_iter, opts.timeout)
        stats = sqp_stats.as_dict()
    else:
        sol = tr.nlp(x0=V0, p=P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = tr.nlp.stats()
        V = np.array(sol["x"]).ravel()
        f_opt = float(sol["f"])
        g = np.array(sol["g"]).ravel()
    t_solve = time.perf_counter() - t_solve
    status = str(stats.get("return_status", ""))
    ok = bool(stats.get("success", False))
    iters = int(stats.get("iter_count", -1))
    terms = np.array(tr.terms(V, P)).ravel()
    eq_res = float(np.abs(g[:tr.n_eq]).max(initial=0.0))
    s = sample(task, t)
    diag: dict[str, Any] = {
        "w": 1.0,
        "solver": "sqp (Gauss-Newton, condensed)" if opts.solver == "sqp" else
        f"ipopt ({opts.linear_solver})",
        "qpsol": "osqp" if opts.solver == "sqp" else None,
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
        "scheme": "radau", "degree": L.d, "intervals": N, "unknowns": L.n_var,
        "tube": opts.tube,
        "horizon": [t0, tF],
        "time_build": tr.time_build, "time_warm_start": t_ws, "time_solve": t_solve,
    }
    if opts.solver == "sqp":
        diag["qp_iterations"] = stats["qp_iterations"]
        diag["qp_polished"] = stats["qp_polished"]
        diag["time_split"] = {"linearize": stats["t_eval"], "condense": stats["t_condense"],
                              "osqp": stats["t_qp"]}
    if not ok or not np.all(np.isfinite(V)):
        diag["wall_time"] = time.perf_counter() - t_wall
        limit = "Maximum_Iterations" in status or "Maximum_WallTime" in status or \
            "max_iter" in status.lower()
        return _failed(model, s, diag, 1 if limit else 2,
                       f"optimal inversion ({opts.solver}) did not converge: {status} after "
                       f"{iters} iterations (equality residual {eq_res:.3e})")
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
        return _failed(model, s, diag, 2, f"optimal inversion: geometric constraints not "
                       f"restored at t = {t[kb]:.4f} s (residual {sig['residual'][kb]:.3g} m)")
    err = np.linalg.norm(sig["r"] - s.rd, axis=1)
    diag["tracking_error_max"] = float(err.max(initial=0.0))
    diag["tracking_error_rms"] = float(np.sqrt(np.mean(err ** 2)))
    diag["tracking_error_time"] = float(t[int(np.argmax(err))])
    diag["active_constraints"] = active_constraints(model, tr, mesh, V, opts.tube, rd_c)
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
