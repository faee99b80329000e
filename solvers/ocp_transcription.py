"""The OCP of method ``optimal`` transcribed by Radau collocation of the forward model.

Per interval k the unknowns are

    w_k = [X_k0, X_k1..X_kd, Z_k1..Z_kd, U_k1..U_kd]

(states x_i = [q_i, q_i'] of the forward minimal form, Eq. 35, at the interval start and
the collocation points; the dependent coordinates q_d and the inputs u at the collocation
points), with the collocation equations sum_l C_lj X_kl = h_k f(X_kj, Z_kj, U_kj), the
position constraints c(X_kj, Z_kj) = 0 and continuity X_{k+1,0} = sum_l D_l X_kl. One
CasADi SX function of one interval (residuals, the interval's quadrature of |r - r_d|^2 and
|u|^2, the tube terms) is ``map``-ped over the intervals inside an MX graph, so neither
building the NLP nor its exact Hessian loops over intervals in Python. The integrals use
the Radau quadrature of the collocation points; u is piecewise linear through (t0, 0) and
the collocation points, and the rate term is the exact integral of |u'|^2 of that
interpolant, sum |du|^2 / dt. The mesh, r_d at the collocation points and the weights are
parameters, so one build serves every task with the same number of intervals.

:class:`OcpTranscription` is solved by IPOPT (its ``nlp``; the constraint Jacobian and
the Lagrangian's Hessian assembled from compiled interval functions by
``solvers/ocp_derivatives.py``, or CasADi's of the whole graph) or by the Gauss-Newton SQP
of ``solvers/ocp_sqp.py`` (its residual and constraint functions).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.solvers import progress
from flexinv.solvers.collocation import Collocation, collocation
from flexinv.solvers.forward_model import ForwardModel
from flexinv.solvers.inverse_model import assemble_coordinates
from flexinv.solvers.limits import HOLD_DECELERATION, drive_constants
from flexinv.solvers.ocp_derivatives import StructuredDerivatives

#: the smoothing of |v| in the hold-stop rows [m/s]: sqrt(v^2 + eps^2) overestimates |v| by
#: at most eps, which moves the stop by at most eps |v| / (2 a) (5e-5 m at 2 m/s)
HOLD_ABS_SMOOTHING = 1e-3
#: points per interval, uniform in (0, 1) between the collocation points, at which the
#: slider speed of the collocation polynomial is kept within the limit as well: at the
#: collocation points alone the polynomial overshoots the limit between them where the
#: optimum runs at the speed limit (on a 20 ms mesh by up to 3 % of it), which the sampled
#: output shows and the backoff repairs had to buy back by re-solving the NLP
VELOCITY_CHECKS = 8
#: MUMPS's ``pivot_order`` for the approximate minimum degree ordering (ICNTL(7) = 0)
MUMPS_ORDERING_AMD = 0
#: sources of IPOPT's second-order information (``OcpTranscription.derivatives``)
DERIVATIVES = ("intervals", "casadi")


class IpoptProgress(ca.Callback):
    """IPOPT's iteration callback: reports each iteration to
    :mod:`flexinv.solvers.progress` (stage ``ipopt``, the largest violation of the
    constraint bounds, the objective) and asks IPOPT to stop when the sink raises
    :class:`~flexinv.solvers.progress.Cancelled` (then ``cancelled`` is True and IPOPT
    returns ``User_Requested_Stop``).

    Call :meth:`start` with the bounds of g before each solve; ``iteration`` counts the
    calls (IPOPT's initial point, its iteration 0, is the first).
    """

    def __init__(self, n_x: int, n_g: int, n_p: int):
        ca.Callback.__init__(self)
        self._sizes = {"x": n_x, "lam_x": n_x, "g": n_g, "lam_g": n_g, "lam_p": n_p, "f": 1}
        self.lbg = self.ubg = np.zeros(n_g)
        self.iteration = 0
        self.cancelled = False
        self.construct("ocp_ipopt_progress", {})

    def start(self, lbg: np.ndarray, ubg: np.ndarray) -> None:
        self.lbg, self.ubg = np.asarray(lbg, dtype=float), np.asarray(ubg, dtype=float)
        self.iteration = 0
        self.cancelled = False

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._sizes[ca.nlpsol_out(i)], 1)

    def eval(self, arg: list) -> list:
        self.iteration += 1
        if not progress.active():
            return [0]
        g = np.asarray(arg[2]).ravel()
        excess = np.maximum(self.lbg - g, 0.0) + np.maximum(g - self.ubg, 0.0)
        try:  # IPOPT counts its initial point as iteration 0
            progress.report("ipopt", self.iteration - 1, float(excess.max(initial=0.0)),
                            float(arg[1]))
        except progress.Cancelled:
            self.cancelled = True
            return [1]
        return [0]


@dataclass(frozen=True)
class OcpLayout:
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
                 timeout: float | None, derivatives: str = "intervals"):
        t_build = time.perf_counter()
        model = fm.model
        self.fm, self.col, self.N, self.tube = fm, col, n_intervals, tube
        ni, nz, nu, nr = fm.n_i, fm.n_d, model.n_u, model.n_r
        nx, d, N = 2 * ni, col.degree, n_intervals
        self.L = L = OcpLayout(N, d, nx, nz, nu, nr)
        ind = list(fm.partition.independent)
        self.ind = ind
        #: quadrature weights of the collocation points on [0, 1]
        self.b = col.quadrature_weights()
        self.dtau = np.diff(col.tau)  # (d,)

        x, z, u = ca.SX.sym("x", nx), ca.SX.sym("z", nz), ca.SX.sym("u", nu)
        q = assemble_coordinates(fm.partition, x[:ni], z)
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
        lim_rows = self._limit_rows(model, Wm, Um, dU, dt, act_in_x) if act_in_x else []
        #: rows of the drives' voltage (``solvers/limits.py``): per control segment and
        #: motor, at its two ends with the segment's slope du/dt
        self.voltage_rows = int(lim_rows[0].numel()) if lim_rows else 0
        #: rows of the safe hold's stop inside the stroke (n_a^2 per collocation point)
        #: and the gap (n_a per point)
        self.hold_stroke_rows = int(lim_rows[1].numel()) if lim_rows else 0
        self.hold_gap_rows = int(lim_rows[2].numel()) if lim_rows else 0
        #: rows of the slider speeds between the collocation points
        #: (:data:`VELOCITY_CHECKS` per interval and slider)
        self.velocity_rows = int(lim_rows[3].numel()) if lim_rows else 0
        lim_g = ca.vertcat(*[ca.vec(x) for x in lim_rows]) if lim_rows else ca.MX(0, 1)
        g_parts.append(lim_g)
        self._lim_g = lim_g
        self.tube_rows = 0
        if tube:
            g_parts.append(ca.vec(e2_m))
            self.tube_rows = d * N
        #: what ``solvers/ocp_derivatives.py`` needs to assemble the derivatives from the
        #: intervals': the symbols, the rows after the intervals' residuals (without a
        #: tube) and the rate term
        self.separable = {"V": V, "P": P, "Wm": Wm, "hrow": hrow, "RDm": RDm,
                          "w_track": w_track, "rho": rho, "n_res": int(res_m.numel()),
                          "g_rest": ca.vertcat(*g_parts[1:]), "f_rest": sigma * rate}
        g = ca.vertcat(*g_parts)
        terms = ca.vertcat(ca.sum2(track_m), ca.sum2(eff_m), rate)
        f = w_track * terms[0] + rho * terms[1] + sigma * terms[2]
        self.terms = ca.Function("ocp_terms", [V, P], [terms])
        nlp = {"x": V, "p": P, "f": f, "g": g}
        self.problem = nlp
        self.solver_name = solver
        # f = |R|^2: R stacks the quadrature-weighted tracking errors, currents and current
        # differences (the Gauss-Newton SQP linearizes it; ``solvers/ocp_sqp.py``)
        sqb = ca.DM(np.sqrt(self.b))
        sqh = ca.sqrt(hrow)
        R_track = ca.sqrt(w_track) * ca.vec(
            ca.reshape(e_m, nr, d * N) * ca.repmat(ca.reshape(sqb @ sqh, 1, d * N), nr, 1))
        R_u = ca.sqrt(rho) * ca.vec(Um * ca.repmat(ca.reshape(sqb @ sqh, 1, d * N), nu, 1))
        R_du = ca.sqrt(sigma) * ca.vec(dU / ca.repmat(ca.sqrt(dt), nu, 1))
        self.residual_fn = ca.Function("ocp_residual", [V, P],
                                       [ca.vertcat(R_track, R_u, R_du)])
        self.g_fn = ca.Function("ocp_g", [V, P], [g])
        #: where IPOPT's constraint Jacobian and Lagrangian Hessian come from:
        #: ``intervals`` (assembled from the compiled interval functions,
        #: ``solvers/ocp_derivatives.py``; not with a tube) or ``casadi`` (CasADi's of the
        #: whole graph)
        self.derivatives = "casadi" if tube else derivatives
        self._structured: StructuredDerivatives | None = None
        self._nlp: ca.Function | None = None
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
                # AMD: the fastest ordering measured on the limited fast line, to the same
                # optimum as MUMPS's automatic choice (benchmarks/optimal_fast.py)
                opts["ipopt.mumps_pivot_order"] = MUMPS_ORDERING_AMD
            self.ipopt_progress = IpoptProgress(V.numel(), g.numel(), P.numel())
            opts["iteration_callback"] = self.ipopt_progress
            self._ipopt_options = opts
        self.time_build = time.perf_counter() - t_build

    @functools.cached_property
    def limit_fn(self) -> ca.Function:
        """The limit rows and their Jacobian in V (the SQP linearizes them)."""
        V, P = self.problem["x"], self.problem["p"]
        return ca.Function("ocp_limits", [V, P], [self._lim_g, ca.jacobian(self._lim_g, V)])

    @property
    def structured(self) -> StructuredDerivatives | None:
        """IPOPT's derivatives assembled from the compiled interval functions
        (``derivatives = intervals`` with solver IPOPT), built on first use: the interior
        point does not need them, and they cost most of the build."""
        if (self._structured is None and self.solver_name == "ipopt"
                and self.derivatives == "intervals"):
            t0 = time.perf_counter()
            self._structured = StructuredDerivatives(self)
            self.time_build += time.perf_counter() - t0
        return self._structured

    @property
    def nlp(self) -> ca.Function | None:
        """IPOPT's solver of the NLP, built on first use; None unless the solver is IPOPT
        (``solve_ocp_sqp`` works on the functions above)."""
        if self._nlp is None and self.solver_name == "ipopt":
            t0 = time.perf_counter()
            self._make_nlp()
            self.time_build += time.perf_counter() - t0
        return self._nlp

    def ipopt_options(self) -> dict:
        """The options of ``nlp``: IPOPT's and, with ``derivatives = intervals``, the
        assembled derivative functions."""
        opts = dict(self._ipopt_options)
        if self.structured is not None:
            opts.update(grad_f=self.structured.grad_f, jac_g=self.structured.jac_g,
                        hess_lag=self.structured.hess_lag)
        return opts

    def _make_nlp(self) -> None:
        self._nlp = ca.nlpsol("ocp_ipopt", "ipopt", self.problem, self.ipopt_options())

    def refresh(self) -> None:
        """Rebuild IPOPT's solver once the compiled interval functions are ready (until
        then it runs them interpreted; see ``solvers/codegen.py``)."""
        sd = self._structured
        if sd is not None and not sd.compiled and not sd.pending():
            sd.rebuild()
            self._make_nlp()

    def _limit_rows(self, model, Wm: ca.MX, Um: ca.MX, dU: ca.MX, dt: ca.MX,
                    act_in_x: list[int], u_first: ca.MX | None = None) -> list[ca.MX]:
        """[voltage, hold-stop stroke, hold-stop gap, speed between the collocation
        points] rows (empty where a limit is absent), in the limits' definitions of
        ``solvers/limits.py``, of the intervals that are the columns of ``Wm`` (all of
        them, or one: ``solvers/ocp_stagewise.py`` builds its stages from these rows, in
        MX or SX). ``u_first``: the control point before the first column's (default 0,
        u(t0) = 0).

        Voltage: u is piecewise linear through the control points (t0, 0) and the
        collocation points, so on segment m the slope is (U_m - U_{m-1}) / dt_m and
        R u + L du/dt + kF s' is required within the supply at both ends of the segment.
        Hold stop: with |v| smoothed to sqrt(v^2 + eps^2) >= |v| (never less conservative),
        s_j + v_j |v_k| / (2 a) inside the stroke for every pair j, k bounds the stop
        position s_j + v_j max_k |v_k| / (2 a); likewise the gap with v_1 - v_2.
        """
        lim, L, ni = model.limits, self.L, self.fm.n_i
        nx, d, N = L.nx, L.d, Wm.shape[1]
        a0 = (d + 1) * nx
        sym = type(Wm)
        Xc = ca.reshape(Wm[nx:a0, :], nx, d * N)  # collocation points, time order
        pos = Xc[act_in_x, :]
        vel = Xc[[ni + i for i in act_in_x], :]
        empty = sym(0, 1)
        rows = [empty, empty, empty, empty]
        if "voltage" in lim:
            dc = drive_constants(model)
            R, Lw, kF = (ca.DM(np.diag(x)) for x in (dc.R, dc.L, dc.kF))
            v0 = Wm[[ni + i for i in act_in_x], 0]
            vel_prev = ca.horzcat(v0, vel[:, :-1])
            u0 = sym.zeros(L.nu, 1) if u_first is None else u_first
            u_prev = ca.horzcat(u0, Um[:, :-1])
            slope = dU / ca.repmat(dt, L.nu, 1)
            rows[0] = ca.vertcat(ca.vec(R @ Um + Lw @ slope + kF @ vel),
                                 ca.vec(R @ u_prev + Lw @ slope + kF @ vel_prev))
        two = len(act_in_x) == 2
        if "stroke" in lim or ("min_gap" in lim and two):
            sabs = ca.sqrt(vel ** 2 + HOLD_ABS_SMOOTHING ** 2)
            c = 1.0 / (2.0 * HOLD_DECELERATION)
            na = len(act_in_x)
            if "stroke" in lim:
                rows[1] = ca.vertcat(*[pos[j, :] + c * vel[j, :] * sabs[k, :]
                                       for j in range(na) for k in range(na)])
            if "min_gap" in lim and two:
                rows[2] = ca.vertcat(*[pos[0, :] - pos[1, :]
                                       + c * (vel[0, :] - vel[1, :]) * sabs[k, :]
                                       for k in range(na)])
        if "velocity" in lim:
            tau_c = (np.arange(VELOCITY_CHECKS) + 0.5) / VELOCITY_CHECKS
            basis = ca.DM(self.col.basis_values(tau_c))  # (checks, d + 1)
            rows[3] = ca.vertcat(*[basis @ Wm[[lidx * nx + ni + i for lidx in range(d + 1)], :]
                                   for i in act_in_x])
        return rows

    def parameters(self, h: np.ndarray, rd_c: np.ndarray, weights: tuple[float, float, float]
                   ) -> np.ndarray:
        """P = [h (N), r_d at the collocation points (nr d N, time order), W, rho, sigma]."""
        return np.concatenate([h, rd_c.ravel(), np.asarray(weights, dtype=float)])


@functools.lru_cache(maxsize=16)
def ocp_transcription(fm: ForwardModel, degree: int, n_intervals: int, tube: bool,
                      solver: str, linear_solver: str, tol: float, max_iter: int,
                      timeout: float | None, derivatives: str = "intervals"
                      ) -> OcpTranscription:
    """The cached :class:`OcpTranscription` (IPOPT's solver and its assembled derivatives,
    most of the build, are built on their first use).
    ``derivatives``: one of :data:`DERIVATIVES` (see ``OcpTranscription.derivatives``)."""
    if derivatives not in DERIVATIVES:
        raise ValueError(f"derivatives must be one of {DERIVATIVES}, got {derivatives!r}")
    return OcpTranscription(fm, collocation("radau", degree), n_intervals, tube, solver,
                            linear_solver, tol, max_iter, timeout, derivatives)
