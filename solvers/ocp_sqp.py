"""Gauss-Newton SQP for the optimal-inversion OCP, QP subproblems by OSQP after condensing.

The NLP is the one of ``solvers/ocp_transcription.py`` (Radau collocation of the forward
model, the tracking objective f = |R(V)|^2, the model's limits): the same problem IPOPT
solves, so both reach the same optimum. Each SQP iteration linearizes it at V and solves

    min_dV  0.5 dV' (2 J_R' J_R + delta I) dV + 2 (J_R' R)' dV
    s.t.    g(V) + J_g dV within [lbg, ubg],   V + dV within [lbx, ubx],

with the Gauss-Newton Hessian 2 J_R' J_R (positive semidefinite, as OSQP needs; the
curvature of the constraints is left out), then takes a step along dV that decreases the
l1 merit function f + mu |constraint violation|_1 (Armijo backtracking).

Why condensing. Handed the QP above directly, OSQP does not converge: its primal residual
stalls far above the tolerance, and neither rho, sigma, alpha, more scaling, a scaled cost
nor a proximal term changes that (nor does CasADi's ``sqpmethod`` with ``qpsol = osqp`` on
the same NLP, which ends in NaN). The collocation equations of one interval are square in
the interval's interior unknowns (the states at the collocation points and q_d): given the
interval's start state X_k0 and its inputs U_k they determine them. So the linearized
collocation equations are solved per interval (a small dense solve),

    d(interior)_k = S_k [dX_k0; dU_k] + s_k,

and the QP keeps only o_k = [dX_k0, dU_k] and dX_N: the continuity conditions, the limits
and the tracking residuals are expressed through S_k. That QP is a multiple-shooting QP,
which ADMM handles, and OSQP's polish step recovers the exact active set. The step is the
same as the full QP's: the elimination is exact.

The entry point is :func:`solve_ocp_sqp`; ``solve_optimal_inversion(..., solver="sqp")``
calls it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from flexinv.solvers import progress
from flexinv.solvers.codegen import compiled, evaluate, pending
from flexinv.solvers.ocp_transcription import OcpTranscription

log = logging.getLogger(__name__)

#: Levenberg-Marquardt term delta I added to the Gauss-Newton Hessian (keeps the QP strictly
#: convex in directions the objective does not see; relative to the Hessian's largest
#: diagonal entry)
HESSIAN_REGULARIZATION = 1e-10
#: Armijo parameter and the smallest step of the backtracking line search
ARMIJO = 1e-4
MIN_STEP = 1e-8
#: iterates whose merit the nonmonotone line search may exceed the newest by
NONMONOTONE_MEMORY = 4
#: OSQP's tolerances (eps_abs = eps_rel) lie between these, 1 % of the NLP's violation
QP_EPS_MAX = 1e-5
QP_EPS_LOW = 1e-9
QP_EPS_MIN = 1e-11
#: OSQP's ADMM iterations per QP subproblem, its tightened retry included; past them the SQP
#: ends with ``QP_Failed``. Measured: the subproblems of the SQP's converging runs take a few
#: hundred iterations and are polished; those of an optimum that is bang-bang at the current
#: limit take from several thousand to more than 50000 (at a tolerance of 1e-5), are not
#: polished, and the Gauss-Newton iterations do not converge there (IPOPT does)
QP_MAX_ITER = 4000
#: OSQP's answers that the SQP takes
QP_SOLVED = ("solved", "solved inaccurate")
#: convergence: constraint violation [m, m/s, rad per collocation equation] and relative
#: decrease of f in the last step (``tol``, but not below OBJ_RTOL_MIN: Gauss-Newton
#: converges only linearly where the optimum is bang-bang at the current limit)
FEAS_TOL = 1e-7
OBJ_RTOL_MIN = 1e-8


@dataclass
class SqpStats:
    """Outcome of :func:`solve_ocp_sqp` (mirrors the fields read from IPOPT's stats).

    Attributes
    ----------
    success : bool
        Converged: constraint violation below :data:`FEAS_TOL` and the last step's
        relative decrease of f below ``tol``.
    return_status : str
        ``Solve_Succeeded``, ``Maximum_Iterations_Exceeded``, ``Maximum_WallTime_Exceeded``
        (also inside a subproblem: OSQP gets the time left), ``QP_Failed`` (OSQP neither
        solved nor nearly solved a subproblem within :data:`QP_MAX_ITER` iterations) or
        ``Line_Search_Failed``.
    message : str
        What failed and why, in words ("" on success and for the iteration limit).
    iter_count : int
        SQP iterations (QP subproblems solved or tried).
    qp_iterations : list of int
        OSQP ADMM iterations of each subproblem (its tightened retry included).
    qp_polished : int
        Subproblems whose solution OSQP's polish step refined to the exact active set.
    t_eval, t_condense, t_qp : float
        Wall time [s] in evaluating the linearization, condensing, and OSQP.
    """

    success: bool = False
    return_status: str = "unknown"
    message: str = ""
    iter_count: int = 0
    qp_iterations: list[int] = field(default_factory=list)
    qp_polished: int = 0
    t_eval: float = 0.0
    t_condense: float = 0.0
    t_qp: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"success": self.success, "return_status": self.return_status,
                "message": self.message, "iter_count": self.iter_count,
                "qp_iterations": list(self.qp_iterations),
                "qp_polished": self.qp_polished, "t_eval": self.t_eval,
                "t_condense": self.t_condense, "t_qp": self.t_qp}


class CondensedSqp:
    """The per-interval linearization and the condensed QP of one transcription.

    Parameters
    ----------
    tr : OcpTranscription
        Supplies the layout, the single-interval function ``interval`` (collocation and
        constraint residuals, tracking errors), the collocation matrices and the gap rows.
    """

    def __init__(self, tr: OcpTranscription):
        L = tr.L
        self.tr, self.L = tr, L
        N, d, nx, nz, nr = L.N, L.d, L.nx, L.nz, L.nr
        nw = L.nw
        a1 = (d + 1) * nx + d * nz
        self.o_idx = np.r_[0:nx, a1:nw]          # X_k0 and U_k: kept in the QP
        self.i_idx = np.r_[nx:a1]                # X_k1..X_kd, Z_k: eliminated
        self.n_o, self.n_i = self.o_idx.size, self.i_idx.size
        w, h = ca.SX.sym("w", nw), ca.SX.sym("h")
        rd = ca.SX.sym("rd", nr, d)
        res, _, _, _, e = tr.interval(w, h, rd)
        if res.numel() != self.n_i:
            raise ValueError(f"interval residuals ({res.numel()}) do not match its interior "
                             f"unknowns ({self.n_i})")
        lin = ca.Function("ocp_interval_lin", [w, h, rd],
                          [res, ca.densify(ca.jacobian(res, w)), e,
                           ca.densify(ca.jacobian(e, w))])
        self._lin_fn = lin
        self.lin = compiled(lin).map(N)
        self._lin_compiling = pending(lin)
        # continuity X_{k+1,0} = sum_l D_l X_kl as a row block on w_k
        Dm = np.zeros((nx, nw))
        for lidx in range(d + 1):
            Dm[:, lidx * nx:(lidx + 1) * nx] = float(tr.col.D[lidx]) * np.eye(nx)
        self.Dm = Dm
        # s1 - s2 at the collocation points X_k1..X_kd, as rows on w_k
        self.G = np.zeros((tr.gap_rows // N if tr.gap_rows else 0, nw))
        if tr.gap_rows:
            ia, ib = tr.gap_x
            for j in range(d):
                self.G[j, (j + 1) * nx + ia] = 1.0
                self.G[j, (j + 1) * nx + ib] = -1.0

    # ------------------------------------------------------------------ evaluation
    def linearize(self, V: np.ndarray, h: np.ndarray, rd_c: np.ndarray
                  ) -> tuple[np.ndarray, ...]:
        """res (N, n_i), J_res (N, n_i, nw), e (N, nr d), J_e (N, nr d, nw) at V."""
        L = self.L
        N, nw = L.N, L.nw
        Wm = V[:N * nw].reshape(N, nw).T
        RD = rd_c.reshape(N, L.d, L.nr).transpose(2, 0, 1).reshape(L.nr, N * L.d)
        if self._lin_compiling and not pending(self._lin_fn):  # the library is ready
            self._lin_compiling = False
            self.lin = compiled(self._lin_fn).map(N)
        res, jres, e, je = evaluate(self.lin, Wm, h.reshape(1, N), RD)
        return (res.T, jres.T.reshape(N, nw, self.n_i).transpose(0, 2, 1),
                e.T, je.T.reshape(N, nw, -1).transpose(0, 2, 1))

    def reduce(self, dV: np.ndarray) -> np.ndarray:
        """The kept components (o_k, dX_N) of a full step."""
        N, nw = self.L.N, self.L.nw
        W = dV[:N * nw].reshape(N, nw)
        return np.concatenate([W[:, self.o_idx].ravel(), dV[N * nw:]])


def _objective(tr: OcpTranscription, V: np.ndarray, P: np.ndarray) -> float:
    """f(V) = |R(V)|^2, the NLP objective."""
    R = np.array(tr.residual_fn(V, P)).ravel()
    return float(R @ R)


def solve_ocp_sqp(tr: OcpTranscription, V0: np.ndarray, P: np.ndarray, h: np.ndarray,
                  rd_c: np.ndarray, weights: tuple[float, float, float], lbx: np.ndarray,
                  ubx: np.ndarray, lbg: np.ndarray, ubg: np.ndarray, tol: float, max_iter: int,
                  timeout: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float, SqpStats]:
    """Gauss-Newton SQP with condensed OSQP subproblems (see the module docstring).

    Parameters
    ----------
    tr : OcpTranscription
    V0 : ndarray, shape (n_var,)
        Initial guess (clipped into the bounds).
    P : ndarray
        NLP parameters, ``tr.parameters(h, rd_c, weights)``.
    h : ndarray, shape (N,)
        Interval lengths [s].
    rd_c : ndarray, shape (N d, nr)
        r_d at the collocation points [m].
    weights : (W, rho, sigma)
        Objective weights (as in ``P``).
    lbx, ubx, lbg, ubg : ndarray
        Bounds of V and of g (the layout of ``tr``: equalities, gap rows, tube rows).
    tol : float
        Relative decrease of f in the last step at convergence (at least
        :data:`OBJ_RTOL_MIN`); the constraint violation must be below :data:`FEAS_TOL`.
    max_iter : int
    timeout : float or None
        Wall-time limit [s].

    Returns
    -------
    V : ndarray, shape (n_var,)
    g : ndarray
        The constraint functions at V.
    f : float
        The objective at V.
    stats : SqpStats

    Each iteration is reported to :mod:`flexinv.solvers.progress` (stage ``sqp``, the
    largest constraint violation, f), which may stop the solve (``Cancelled``) there and
    between the linearization, the condensing and OSQP.
    """
    if tr.tube_rows:
        # measured: with the tube's linearized rows the SQP had not converged after 10 min
        # on a task IPOPT solves in 7 s; OptimalOptions refuses the combination
        raise ValueError("the SQP does not take the tube constraint; use solver ipopt")
    # here, not at import: a service worker imports the solvers before its first task
    import osqp
    import scipy.sparse as sp

    t_start = time.perf_counter()
    cs = _condensed(tr)
    L = tr.L
    N, d, nx, nu, nr, nw = L.N, L.d, L.nx, L.nu, L.nr, L.nw
    n_o = cs.n_o
    o_idx, i_idx = cs.o_idx, cs.i_idx
    n_eq = tr.n_eq
    n_red = N * n_o + nx
    stats = SqpStats()
    V = np.clip(np.asarray(V0, dtype=float), lbx, ubx)
    w_track, rho, sigma = weights
    # quadrature scaling of the residuals: sqrt(W b_j h_k) per tracking error
    sq_t = np.sqrt(w_track * h[:, None] * tr.b[None, :])  # (N, d)
    sq_u = np.sqrt(rho * h[:, None] * tr.b[None, :])      # (N, d)
    dt = (tr.dtau[None, :] * h[:, None]).ravel()          # (N d,) spacing of the controls
    sq_du = np.sqrt(sigma / dt)
    lbg_x, ubg_x = lbg[n_eq:], ubg[n_eq:]
    mu = 0.0
    y_warm = None
    history: list[tuple[float, float]] = []  # (f, violation) of the iterates
    obj_tol = max(tol, OBJ_RTOL_MIN)
    # g and f at the iterate; each accepted trial point hands its values on
    g = np.array(tr.g_fn(V, P)).ravel()
    f0 = _objective(tr, V, P)
    c0, feas = _violation(g, lbg, ubg)  # l1 norm and largest entry

    # index maps of the reduced vector y = [o_0 .. o_{N-1}, dX_N]
    col_o = (np.arange(N)[:, None] * n_o + np.arange(n_o)[None, :])  # (N, n_o)
    col_xn = N * n_o + np.arange(nx)
    u_pos = np.arange(nx, n_o)  # positions of U within o_k (d*nu, time order j, then input)

    for it in range(max_iter):
        if timeout is not None and time.perf_counter() - t_start > timeout:
            stats.return_status = "Maximum_WallTime_Exceeded"
            stats.message = f"the time limit ({timeout:g} s) ran out after {it} iterations"
            break
        te = time.perf_counter()
        res, jres, e, je = cs.linearize(V, h, rd_c)
        stats.t_eval += time.perf_counter() - te
        progress.checkpoint()

        tc = time.perf_counter()
        K = jres[:, :, i_idx]                      # (N, n_i, n_i)
        B = jres[:, :, o_idx]                      # (N, n_i, n_o)
        rhs = np.concatenate([-B, -res[:, :, None]], axis=2)
        sol = np.linalg.solve(K, rhs)
        S, s = sol[:, :, :n_o], sol[:, :, n_o]     # d(interior) = S o + s
        M = np.zeros((N, nw, n_o))
        M[:, o_idx, np.arange(n_o)] = 1.0
        M[:, i_idx, :] = S
        m = np.zeros((N, nw))
        m[:, i_idx] = s
        W = V[:N * nw].reshape(N, nw)
        XN = V[N * nw:]

        # ---- objective residuals, linearized in y
        Dt = np.repeat(sq_t, nr, axis=1)           # (N, nr d): e is stacked point by point
        At = Dt[:, :, None] * np.einsum("kaw,kwo->kao", je, M)   # (N, nr d, n_o)
        ct = Dt * (e + np.einsum("kaw,kw->ka", je, m))
        rows_t = np.arange(N * nr * d).reshape(N, nr * d)
        J_blocks = [sp.coo_matrix((At.ravel(), (np.repeat(rows_t, n_o, axis=1).ravel(),
                                                  np.tile(col_o, (1, nr * d)).ravel())),
                                  shape=(N * nr * d, n_red))]
        r0 = [ct.ravel()]
        U = W[:, cs.o_idx[nx:]]                    # (N, d nu)
        su = np.repeat(sq_u, nu, axis=1)           # (N, d nu)
        J_blocks.append(sp.coo_matrix((su.ravel(), (np.arange(N * d * nu),
                                                     col_o[:, u_pos].ravel())),
                                      shape=(N * d * nu, n_red)))
        r0.append((su * U).ravel())
        # rate: (u_i - u_{i-1}) / sqrt(dt_i), u_{-1} = 0 (rest before the horizon)
        uc = col_o[:, u_pos].reshape(N * d, nu)    # y-columns of the controls, time order
        Ut = U.reshape(N * d, nu)
        wdu = np.repeat(sq_du, nu).reshape(N * d, nu)
        rows = np.arange(N * d * nu).reshape(N * d, nu)
        ri = [rows.ravel(), rows[1:].ravel()]
        ci = [uc.ravel(), uc[:-1].ravel()]
        vi = [wdu.ravel(), -wdu[1:].ravel()]
        J_blocks.append(sp.coo_matrix((np.concatenate(vi), (np.concatenate(ri),
                                                            np.concatenate(ci))),
                                      shape=(N * d * nu, n_red)))
        dU = np.vstack([Ut[:1], Ut[1:] - Ut[:-1]])
        r0.append((wdu * dU).ravel())
        JR = sp.vstack(J_blocks).tocsr()
        r0 = np.concatenate(r0)
        H = (2.0 * (JR.T @ JR)).tocsc()
        reg = HESSIAN_REGULARIZATION * max(float(np.abs(H.diagonal()).max()), 1.0)
        H = (H + reg * sp.eye(n_red)).tocsc()
        qv = 2.0 * (JR.T @ r0)

        # ---- constraints in y
        A_rows, lo, hi = [], [], []
        # continuity: dX_{k+1,0} - Dm M_k o_k = Dm (w_k + m_k) - X_{k+1,0}
        DM = np.einsum("aw,kwo->kao", cs.Dm, M)    # (N, nx, n_o)
        rows = np.arange(N * nx).reshape(N, nx)
        nxt = np.vstack([col_o[1:, :nx], col_xn[None, :]]) if N > 1 else col_xn[None, :]
        Ac = sp.coo_matrix((np.concatenate([-DM.ravel(), np.ones(N * nx)]),
                            (np.concatenate([np.repeat(rows, n_o, axis=1).ravel(),
                                             rows.ravel()]),
                             np.concatenate([np.tile(col_o, (1, nx)).ravel(),
                                             nxt.ravel()]))), shape=(N * nx, n_red))
        Xnext = np.vstack([W[1:, :nx], XN[None, :]])
        bc = (np.einsum("aw,kw->ka", cs.Dm, W + m) - Xnext).ravel()
        A_rows.append(Ac)
        lo.append(bc)
        hi.append(bc)
        # gap rows: the first g rows after the equalities (no tube: see above)
        if tr.gap_rows:
            GM = np.einsum("jw,kwo->kjo", cs.G, M)  # (N, d, n_o)
            nrow = GM.shape[1]
            rows = np.arange(N * nrow).reshape(N, nrow)
            A_rows.append(sp.coo_matrix((GM.ravel(), (np.repeat(rows, n_o, axis=1).ravel(),
                                                      np.tile(col_o, (1, nrow)).ravel())),
                                        shape=(N * nrow, n_red)))
            base = g[n_eq:n_eq + tr.gap_rows] + np.einsum("jw,kw->kj", cs.G, m).ravel()
            lo.append(lbg_x[:tr.gap_rows] - base)
            hi.append(ubg_x[:tr.gap_rows] - base)
        # the other limit rows (voltage, the safe hold's stop, the speed between the
        # collocation points): their Jacobian in V through
        # the condensing dW_k = M_k o_k + m_k
        n_lim = (tr.voltage_rows + tr.hold_stroke_rows + tr.hold_gap_rows +
                 tr.velocity_rows)
        if n_lim:
            gl, Jl = tr.limit_fn(V, P)
            Jl = Jl.sparse().tocsr()
            T = sp.coo_matrix((np.concatenate([M.ravel(), np.ones(nx)]),
                               (np.concatenate([np.repeat(np.arange(N * nw), n_o),
                                                N * nw + np.arange(nx)]),
                                np.concatenate([np.repeat(col_o[:, None, :], nw,
                                                          axis=1).ravel(), col_xn]))),
                              shape=(L.n_var, n_red)).tocsc()
            A_rows.append((Jl @ T).tocoo())
            base = np.array(gl).ravel() + Jl @ np.concatenate([m.ravel(), np.zeros(nx)])
            sl = slice(tr.gap_rows, tr.gap_rows + n_lim)
            lo.append(lbg_x[sl] - base)
            hi.append(ubg_x[sl] - base)
        # bounds of the kept unknowns: identity rows
        lbW, ubW = lbx[:N * nw].reshape(N, nw), ubx[:N * nw].reshape(N, nw)
        A_rows.append(sp.eye(n_red, format="coo"))
        lo.append(np.concatenate([(lbW[:, o_idx] - W[:, o_idx]).ravel(), lbx[N * nw:] - XN]))
        hi.append(np.concatenate([(ubW[:, o_idx] - W[:, o_idx]).ravel(), ubx[N * nw:] - XN]))
        # bounds of the eliminated unknowns that have any: rows of S
        fin = np.isfinite(lbW[0, i_idx]) | np.isfinite(ubW[0, i_idx])
        if fin.any():
            fi = np.flatnonzero(fin)
            Sb = S[:, fi, :]                               # (N, nf, n_o)
            nf = fi.size
            rows = np.arange(N * nf).reshape(N, nf)
            A_rows.append(sp.coo_matrix((Sb.ravel(), (np.repeat(rows, n_o, axis=1).ravel(),
                                                      np.tile(col_o, (1, nf)).ravel())),
                                        shape=(N * nf, n_red)))
            base = W[:, i_idx[fi]] + s[:, fi]
            lo.append((lbW[:, i_idx[fi]] - base).ravel())
            hi.append((ubW[:, i_idx[fi]] - base).ravel())
        A = sp.vstack(A_rows).tocsc()
        inf = osqp.constant("OSQP_INFTY")
        lo_v = np.maximum(np.concatenate(lo), -inf)
        hi_v = np.minimum(np.concatenate(hi), inf)
        stats.t_condense += time.perf_counter() - tc
        progress.checkpoint()

        tq = time.perf_counter()
        # the QP needs to be solved only as accurately as the NLP is already satisfied;
        # near the solution that is tight, and OSQP's polish (the exact active set) decides
        eps = float(np.clip(0.1 * feas, QP_EPS_LOW, QP_EPS_MAX))
        qp = osqp.OSQP()
        qp.setup(sp.triu(H, format="csc"), qv, A, lo_v, hi_v, verbose=False,
                 eps_abs=eps, eps_rel=eps, max_iter=QP_MAX_ITER, polishing=True,
                 polish_refine_iter=5, **_time_limit(t_start, timeout))
        if y_warm is not None:  # the same rows every iteration
            qp.warm_start(x=np.zeros(n_red), y=y_warm)
        qr = qp.solve(raise_error=False)
        n_admm = int(qr.info.iter)
        timed_out = qr.info.status == "run time limit reached"
        if (qr.info.status_polish != 1 and eps > QP_EPS_MIN and n_admm < QP_MAX_ITER
                and not timed_out):
            # the active set is not clear yet at this accuracy: go on from here, tighter,
            # within what is left of the subproblem's iterations
            qp.update_settings(eps_abs=QP_EPS_MIN, eps_rel=QP_EPS_MIN,
                               max_iter=QP_MAX_ITER - n_admm,
                               **_time_limit(t_start, timeout))
            qp.warm_start(x=qr.x, y=qr.y)
            qr2 = qp.solve(raise_error=False)
            n_admm += int(qr2.info.iter)
            if qr2.info.status in QP_SOLVED:
                qr = qr2
        stats.t_qp += time.perf_counter() - tq
        stats.iter_count = it + 1
        stats.qp_iterations.append(n_admm)
        stats.qp_polished += int(qr.info.status_polish == 1)
        if qr.info.status not in QP_SOLVED or not np.all(np.isfinite(qr.x)):
            if timed_out:
                stats.return_status = "Maximum_WallTime_Exceeded"
                stats.message = (f"the time limit ({timeout:g} s) ran out in OSQP's QP "
                                 f"subproblem {it + 1}")
            else:
                stats.return_status = "QP_Failed"
                stats.message = (
                    f"OSQP did not solve QP subproblem {it + 1} ({n_red} unknowns, "
                    f"{A.shape[0]} rows) within {n_admm} ADMM iterations "
                    f"(status '{qr.info.status}', primal residual {qr.info.prim_res:.2e}, "
                    f"dual residual {qr.info.dual_res:.2e}, tolerance {eps:.0e}): ADMM "
                    "converges this slowly where the optimum is bang-bang at a limit, and "
                    "there the Gauss-Newton SQP does not converge either; solver ipopt "
                    "solves such tasks")
            log.warning("sqp: %s", stats.message)
            break
        y_warm = qr.y
        yv = qr.x
        # ---- full step
        Y = yv[:N * n_o].reshape(N, n_o)
        dW = np.einsum("kwo,ko->kw", M, Y) + m
        dV = np.concatenate([dW.ravel(), yv[N * n_o:]])
        dV = np.clip(V + dV, lbx, ubx) - V  # bounds exactly, OSQP meets them to its tolerance

        # ---- line search on the l1 merit f + mu |violation|_1
        # directional derivative of f = |R|^2 along dV: R(V) + J_R dV is the linearized
        # residual r0 + JR y (exact by construction: r0 carries the interior offsets m_k)
        R_V = np.concatenate([(Dt * e).ravel(), r0[N * nr * d:]])
        slope = float(2.0 * R_V @ (r0 + JR @ cs.reduce(dV) - R_V))
        curv = float(yv @ (H @ yv))
        if c0 > 0:
            mu = max(mu, (slope + 0.5 * curv) / (0.5 * c0) if slope + 0.5 * curv > 0 else 0.0,
                     1.5 * float(np.abs(qr.y[:N * nx]).max(initial=0.0)))
        D = slope - mu * c0
        alpha, accepted = 1.0, False
        history.append((f0, c0))
        # nonmonotone reference (the largest merit of the last few iterates): a full SQP
        # step can raise the merit by its second-order constraint violation although it
        # converges (the Maratos effect; measured: halved steps for 100 iterations)
        m_ref = max(fh + mu * ch for fh, ch in history[-NONMONOTONE_MEMORY:])
        while alpha >= MIN_STEP:
            Vt = V + alpha * dV
            gt = np.array(tr.g_fn(Vt, P)).ravel()
            ft = _objective(tr, Vt, P)
            ct, feas_t = _violation(gt, lbg, ubg)
            if ft + mu * ct <= m_ref + ARMIJO * alpha * min(D, 0.0):
                accepted = True
                break
            alpha *= 0.5
        log.debug("sqp %d: f %.9e viol %.2e |dV| %.2e qp %s/%d eps %.0e polish %d alpha %.3g "
                  "mu %.3g", it, f0, feas, float(np.abs(dV).max()), qr.info.status,
                  qr.info.iter, eps, qr.info.status_polish, alpha, mu)
        if not accepted:
            if feas <= FEAS_TOL and abs(D) <= obj_tol * max(1.0, f0):
                stats.success, stats.return_status = True, "Solve_Succeeded"
            else:
                stats.return_status = "Line_Search_Failed"
                stats.message = (f"no step along QP subproblem {it + 1}'s direction down to "
                                 f"{MIN_STEP:g} of it decreased the l1 merit function")
            break
        V, g, f_prev, f0, c0, feas = Vt, gt, f0, ft, ct, feas_t
        progress.report("sqp", it + 1, feas, f0)
        if feas <= FEAS_TOL and abs(f_prev - f0) <= obj_tol * max(1.0, f0):
            stats.success, stats.return_status = True, "Solve_Succeeded"
            break
    else:
        stats.return_status = "Maximum_Iterations_Exceeded"
    return V, g, f0, stats


def _time_limit(t_start: float, timeout: float | None) -> dict[str, float]:
    """OSQP's ``time_limit`` setting [s]: what is left of ``timeout`` since ``t_start``
    (none without a timeout)."""
    if timeout is None:
        return {}
    return {"time_limit": max(timeout - (time.perf_counter() - t_start), 1e-3)}


def _violation(g: np.ndarray, lbg: np.ndarray, ubg: np.ndarray) -> tuple[float, float]:
    """Constraint violation of g: its l1 norm and its largest entry."""
    excess = np.maximum(lbg - g, 0.0) + np.maximum(g - ubg, 0.0)
    return float(excess.sum()), float(excess.max(initial=0.0))


def _condensed(tr: OcpTranscription) -> CondensedSqp:
    """The :class:`CondensedSqp` of a transcription, built on first use and kept with it
    (the transcriptions are cached)."""
    cs = getattr(tr, "condensed_sqp", None)
    if cs is None:
        cs = tr.condensed_sqp = CondensedSqp(tr)
    return cs
