"""A primal-dual interior point for the stage-wise OCP, with a Riccati recursion per step.

The NLP is the stage-wise form of ``solvers/ocp_stagewise.py``: stage k has the state
s_k = [X_k0, u_{k-1,d}] (n_s), the controls c_k = [X_k1..X_kd, Z_k, U_k], the path rows
(the collocation residuals and c(q) = 0, equalities, then the limit rows, inequalities)
and the linear dynamics s_{k+1} = A z_k, z_k = [s_k, c_k]. s_0 and s_N are fixed (the rest
states; u(t0) = u(tF) = 0). Its optimum is the interval form's (the same rows at feasible
points); unlike IPOPT, which relaxes every bound by 1e-8 of its size, it keeps the bounds
exactly.

Each iteration solves the Newton system of the barrier problem (the inequality rows with
slacks; the bounds' and the slacks' dual variables eliminated, as in IPOPT, Waechter and
Biegler 2006, Sect. 3) in three steps:

1. per stage, in batches over the stages (chunks of them on threads,
   ``solvers/stage_threads.py``): the barrier terms fold into the stage Hessian,
   W_k + Sigma_x + J_I' Sigma_I J_I; the collocation rows' linearization is solved for the
   collocation states and dependent coordinates y_k (their Jacobian J_y is the
   collocation's, invertible), dz_k = T_k [ds_k; dv_k] + t_k with the currents v_k;
2. a Riccati recursion over the stages on the condensed stage QPs (n_s states and the
   n_u d currents per stage), the terminal state fixed through its multiplier, in compiled
   code (one C loop per pass);
3. per stage: dz_k, the collocation rows' multipliers from the stage's y rows of the
   stationarity, the costates from the recursion's value functions.

The start is the exact solution, outside the limits where they are active: it keeps its
values, and the gaps of its entries outside a bound are shifted to positive values, the
shift shrinking by the factor 1 - alpha of each primal step (the bound rows' infeasibility
of an infeasible start, as the slacks' rows have it; gone after the first full step).

Near the solution the barrier terms span many decades and the folded system loses
accuracy: there each direction is refined on the unreduced system. The barrier parameter
follows Mehrotra's predictor-corrector rule (the affine step's complementarity,
sigma = (mu_aff / mu)^3, both directions from one factorization), kept from running ahead
of the primal and dual residuals. The steps follow the fraction-to-the-boundary rule; there
is no line search, so a solve that cannot go on (a direction the refinement cannot make
accurate, a vanishing step) ends at its best iterate. A KKT matrix without a minimum's
inertia is regularized by delta I (IPOPT's inertia correction, Sect. 3.1).
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.solvers import codegen, progress
from flexinv.solvers.ocp_stagewise import (
    from_stages,
    stage_dynamics,
    stage_function,
    stage_parameters,
    stage_path_rows,
    to_stages,
)
from flexinv.solvers.ocp_transcription import OcpTranscription
from flexinv.solvers.stage_threads import StageThreads

log = logging.getLogger(__name__)

#: the fraction-to-the-boundary rule's tau_min [-]
TAU_MIN = 0.99
#: IPOPT's gradient-based scaling: rows and the objective with a larger gradient entry are
#: scaled down to it at the starting point [-]
SCALING_MAX_GRADIENT = 100.0
#: the interior push of the starting point (IPOPT's bound_push and bound_frac) [-]
BOUND_PUSH = 1e-2
#: a start entry outside a bound keeps its value; its gap starts at the pushed start's gap
#: plus this fraction of its violation, the shift shrinking with the primal steps as an
#: infeasible start's residual does: the start is the exact solution, whose collocation
#: rows nearly hold, and a start clipped into the bounds (gaps at BOUND_PUSH) took the first
#: five steps at lengths 0.003 to 0.1 [-]
START_SHIFT = 0.5
#: Mehrotra's barrier target is kept above CENTRALITY times the larger of the primal and
#: the (scaled) dual residual, while that is below the barrier parameter: iterates that
#: run ahead of their residuals leave the central path and stall [-]
CENTRALITY = 0.003
#: a solve ends at the KKT error max(tol, TOL_FLOOR): below about 1e-9 the barrier terms
#: span 20 decades and the Newton directions lose accuracy (their relative residuals grow
#: from 1e-14 to 1e-7); the barrier parameter's floor is a tenth of it [-]
TOL_FLOOR = 1e-8
#: a solve that cannot go on ends at its best iterate, successfully when its KKT error is
#: below this (IPOPT's acceptable_tol) [-]
ACCEPTABLE_TOL = 1e-6
#: steps of iterative refinement of a Newton direction on the unreduced system, the
#: relative residual that ends them (a smaller one takes more refinement steps and no
#: fewer iterations on the tasks of benchmarks/optimal_fast.py's part 3), and the barrier
#: parameter above which the directions are accurate without (relative residuals about
#: 1e-13) [-]
REFINEMENTS, REFINE_TOL, REFINE_MU = 3, 1e-8, 1e-6
#: a direction whose relative residual stays above this after refinement is not taken: an
#: inexact Newton step with a relative residual of 1e-4 still converges, and at 1e-5 some
#: solves ended short of the tolerance (benchmarks/optimal_fast.py's part 3) [-]
DIRECTION_TOL = 1e-4
#: below this barrier parameter the inertia count is rounding (the barrier terms span many
#: decades) and the step is taken without a correction [-]
MU_INERTIA = 1e-7
#: the first and the largest regularization delta of the stage Hessians (IPOPT's
#: first_hessian_perturbation and max_hessian_perturbation), its factors of increase and
#: decrease, and the smallest delta tried before none [-]
DELTA_FIRST, DELTA_MAX, DELTA_UP, DELTA_DOWN, DELTA_MIN = 1e-4, 1e40, 8.0, 1.0 / 3.0, 1e-20


@dataclass
class InteriorStats:
    """Counters and diagnostics of one :func:`solve_interior` call."""

    success: bool = False
    status: str = ""
    iterations: int = 0
    objective: float = float("nan")
    primal_infeasibility: float = float("nan")
    dual_infeasibility: float = float("nan")
    complementarity: float = float("nan")
    regularizations: int = 0
    time_evaluations: float = 0.0
    time_linear_algebra: float = 0.0
    time_total: float = 0.0

    def as_dict(self) -> dict:
        return {"success": self.success, "return_status": self.status,
                "iter_count": self.iterations, "objective": self.objective,
                "primal_infeasibility": self.primal_infeasibility,
                "dual_infeasibility": self.dual_infeasibility,
                "complementarity": self.complementarity,
                "regularizations": self.regularizations,
                "t_wall_evaluations": self.time_evaluations,
                "t_wall_linear_algebra": self.time_linear_algebra,
                "t_wall_total": self.time_total}


class StageOcp:
    """The stage-wise OCP of one transcription: its compiled stage functions and layout.

    Parameters
    ----------
    tr : OcpTranscription
        The interval form (no tube).
    """

    def __init__(self, tr: OcpTranscription):
        if tr.tube_rows:
            raise ValueError("the interior point takes no tube rows; use IPOPT")
        self.tr = tr
        L, col = tr.L, tr.col
        self.N, nx, nu, d = L.N, L.nx, L.nu, L.d
        self.ns = nx + nu
        self.nz = L.nw + nu  # [s, c]
        stage, self.n_res = stage_function(tr)
        ins = stage.sx_in()
        s, c = ins[0], ins[1]
        path, obj = stage(*ins)
        self.n_path = path.numel()
        z = ca.vertcat(s, c)
        lam = ca.SX.sym("lam", self.n_path)
        lam_f = ca.SX.sym("lam_f")
        hess = ca.hessian(lam_f * obj + ca.dot(lam, path), z)[0]
        # the unknowns the limit rows depend on (their Jacobian's nonzero columns)
        jac = ca.jacobian(path, z)
        rows, cols = (np.asarray(x) for x in jac.sparsity().get_triplet())
        self.ji_cols = np.unique(cols[rows >= self.n_res])
        self.n_ineq = self.n_path - self.n_res
        # the rows' scaling and the barrier terms of the bounds (diagonal) and of the
        # inequality rows, folded into the Hessian here: the fold's sparse products cost
        # less in the compiled code than its dense ones in numpy
        dc = ca.SX.sym("dc", self.n_path)
        sig_x = ca.SX.sym("sig_x", self.nz)
        sig_i = ca.SX.sym("sig_i", self.n_ineq)
        jac = ca.diag(dc) @ jac
        jac_i = jac[self.n_res:, :]
        fold = hess + ca.diag(sig_x) + jac_i.T @ ca.diag(sig_i) @ jac_i
        self._deriv = ca.Function(
            "ipm_stage_derivatives", ins + [lam, lam_f, dc, sig_x, sig_i],
            [path, obj, ca.densify(ca.gradient(obj, z)), ca.densify(jac[:self.n_res, :]),
             ca.densify(jac_i[:, self.ji_cols.tolist()]), ca.densify(hess),
             ca.densify(fold)])
        codegen.compiled(self._deriv)
        #: the dynamics s_{k+1} = A z_k
        self.A = stage_dynamics(L, col)
        #: the stage's collocation states and dependent coordinates (y) and currents (v)
        self.iy = slice(self.ns, self.ns + d * (nx + L.nz))
        self.iv = slice(self.nz - nu * d, self.nz)
        #: the number of currents per stage
        self.n_v = nu * d
        #: the state and current columns of a stage (T's identity rows)
        self.sv = np.r_[0:self.ns, self.nz - nu * d:self.nz]
        if d * (nx + L.nz) != self.n_res:
            raise ValueError("the collocation rows do not match the collocation unknowns")
        self.path_rows = stage_path_rows(tr, self.n_res)  # (N, n_path)

    # ---- the interval form's vectors --------------------------------------------------
    def stages(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Z (N, nz) = [s_k, c_k] per stage and s_N of the interval form's V."""
        return to_stages(self.tr.L, V)

    def intervals(self, Z: np.ndarray, sN: np.ndarray) -> np.ndarray:
        """V of the interval form from the stages."""
        return from_stages(self.tr.L, Z, sN)

    # ---- evaluations ------------------------------------------------------------------
    def parameters(self, P: np.ndarray) -> tuple:
        """The stage functions' parameters from the transcription's P
        (``ocp_stagewise.stage_parameters``)."""
        return stage_parameters(self.tr.L, P)

    def evaluate(self, Z: np.ndarray, args: tuple, lam: np.ndarray, lam_f: float,
                 dc: np.ndarray, sig_x: np.ndarray, sig_i: np.ndarray,
                 threads: StageThreads | None = None) -> tuple[np.ndarray, ...]:
        """The stage functions at the stages Z (N, nz) with the multipliers lam
        (N, n_path) of the path rows and lam_f of the objective, the path rows scaled by
        dc (N, n_path) and the barrier terms sig_x (N, nz) of the bounds and sig_i
        (N, n_ineq) of the inequality rows; the stages in chunks on ``threads``.

        Returns
        -------
        path : ndarray, shape (N, n_path)
            The path rows (unscaled).
        obj, grad : ndarray, shapes (N,) and (N, nz)
            The stages' objective and its gradient (unscaled).
        JE : ndarray, shape (N, n_res, nz)
            The scaled Jacobian of the collocation rows.
        JIc : ndarray, shape (N, n_ineq, len(ji_cols))
            The scaled Jacobian of the inequality rows on its nonzero columns.
        H, W : ndarray, shape (N, nz, nz)
            The Hessian of the stage Lagrangian lam_f obj + lam' path, and it with the
            barrier terms folded in, H + diag(sig_x) + JI' diag(sig_i) JI.
        """
        N, ns, nz = self.N, self.ns, self.nz
        path, obj, g, JE, JIc, H, W = codegen.evaluate_map(
            codegen.compiled(self._deriv), N, Z[:, :ns].T, Z[:, ns:].T, *args, lam.T,
            lam_f, dc.T, sig_x.T, sig_i.T, threads=threads)
        # the mapped outputs are (rows, N cols) blocks side by side: their transposes are
        # C-ordered (N cols, rows), one stage's block after the other
        JE = JE.T.reshape(N, nz, self.n_res).transpose(0, 2, 1)
        JIc = JIc.T.reshape(N, self.ji_cols.size, self.n_ineq).transpose(0, 2, 1)
        return (path.T, obj.ravel(), g.T, JE, JIc, H.T.reshape(N, nz, nz),
                W.T.reshape(N, nz, nz))


@functools.lru_cache(maxsize=8)
def stage_ocp(tr: OcpTranscription) -> StageOcp:
    """The cached :class:`StageOcp` of ``tr``."""
    return StageOcp(tr)


class NotPositiveDefinite(Exception):
    """The KKT matrix of the condensed stage QPs has the wrong inertia."""


class Riccati:
    """The Riccati factorization of the condensed stage QPs (states n_s, controls m),

        min sum_k 1/2 w_k' Q_k w_k + q_k' w_k,   w_k = [ds_k, dv_k],
        ds_{k+1} = F_k ds_k + G_k dv_k + b_k,    ds_0 = e_0,  ds_N = e_N,

    whose solutions for several linear terms (q, b, e_0, e_N) share it. The terminal rows
    are kept through their multiplier nu: the value functions' linear terms are affine in
    nu, and their parts in nu (n_s columns) and the end state's response to nu, M, depend
    on the matrices alone. A stage's R_k + G_k' P_{k+1} G_k may be indefinite where the
    terminal rows remove the direction: by the inertia's additivity over the block
    elimination, the KKT matrix has the inertia of a minimum (n_vars positive, n_rows
    negative eigenvalues) when M has as many positive eigenvalues as the stages' R_k have
    negative ones.

    Parameters
    ----------
    Q : ndarray, shape (N, n_s + m, n_s + m)
    F : ndarray, shape (N, n_s, n_s)
    G : ndarray, shape (N, n_s, m)

    Raises
    ------
    NotPositiveDefinite
        When the inertia is not a minimum's, or a stage's R_k is singular.
    """

    def __init__(self, Q: np.ndarray, F: np.ndarray, G: np.ndarray):
        N, ns, m = F.shape[0], F.shape[1], G.shape[2]
        self.N, self.ns = N, ns
        self.F, self.G = F, G
        P = np.zeros((ns, ns))
        self.P = np.empty((N + 1, ns, ns))
        self.P[N] = P
        self.Rinv = np.empty((N, m, m))
        self.S = np.empty((N, m, ns))
        self.K = np.empty((N, m, ns))
        # the parts in nu of the value functions' linear terms and of the feedforward
        pn = np.eye(ns)
        self.pn = np.empty((N + 1, ns, ns))
        self.pn[N] = pn
        self.kn = np.empty((N, m, ns))
        n_neg = 0
        for k in range(N - 1, -1, -1):
            Fk, Gk, Qk = F[k], G[k], Q[k]
            GP = Gk.T @ P
            R = Qk[ns:, ns:] + GP @ Gk
            S = Qk[ns:, :ns] + GP @ Fk
            lam, vec = np.linalg.eigh(R)
            if np.abs(lam).min() <= 1e-13 * np.abs(lam).max():
                raise NotPositiveDefinite(k)
            n_neg += int((lam < 0).sum())
            Ri = (vec / lam) @ vec.T
            K = Ri @ S
            P = Qk[:ns, :ns] + Fk.T @ P @ Fk - S.T @ K
            P = 0.5 * (P + P.T)
            kn = Ri @ (Gk.T @ pn)
            pn = Fk.T @ pn - S.T @ kn
            self.P[k], self.Rinv[k], self.S[k], self.K[k] = P, Ri, S, K
            self.pn[k], self.kn[k] = pn, kn
        dsn = np.zeros((N + 1, ns, ns))
        for k in range(N):
            dvn = -self.K[k] @ dsn[k] - self.kn[k]
            dsn[k + 1] = F[k] @ dsn[k] + G[k] @ dvn
        self.dsn = dsn
        M = 0.5 * (dsn[N] + dsn[N].T)
        n_pos = int((np.linalg.eigvalsh(M) > 0).sum())
        #: True when the KKT matrix has a minimum's inertia (the class docstring)
        self.inertia_ok = n_pos == n_neg
        self.n_neg = n_neg
        self.M = dsn[N]

    def solve(self, q: np.ndarray, b: np.ndarray, e0: np.ndarray, eN: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """w (N, n_s + m) and the costates pi (N, n_s) of the dynamics rows
        (pi_k = -(P_{k+1} ds_{k+1} + p_{k+1}), the multiplier of
        ds_{k+1} - F ds_k - G dv_k - b_k = 0 in the sign of the Lagrangian's + pi' row)."""
        N, ns = self.N, self.ns
        F, G, P = self.F, self.G, self.P
        p = np.zeros(ns)
        ps = np.empty((N + 1, ns))
        ps[N] = p
        kk = np.empty((N, G.shape[2]))
        for k in range(N - 1, -1, -1):
            pt = p + P[k + 1] @ b[k]
            kk[k] = self.Rinv[k] @ (G[k].T @ pt + q[k, ns:])
            p = F[k].T @ pt + q[k, :ns] - self.S[k].T @ kk[k]
            ps[k] = p
        ds = np.empty((N + 1, ns))
        dv = np.empty((N, G.shape[2]))
        ds[0] = e0
        for k in range(N):
            dv[k] = -self.K[k] @ ds[k] - kk[k]
            ds[k + 1] = F[k] @ ds[k] + G[k] @ dv[k] + b[k]
        nu = np.linalg.solve(self.M, eN - ds[N])
        ds_nu = self.dsn @ nu
        ds = ds + ds_nu
        dv = dv - np.einsum("kij,kj->ki", self.K, ds_nu[:N]) - self.kn @ nu
        w = np.hstack([ds[:N], dv])
        pi = -(np.einsum("kij,kj->ki", P[1:], ds[1:]) + ps[1:] + self.pn[1:] @ nu)
        return w, pi


def _ldl_inverse(R: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
    """R^-1, the number of negative pivots and the smallest |pivot| / largest |pivot| of
    the LDL' factorization of the symmetric R (no pivoting: the stages' R are positive
    definite but for a few, whose inertia the caller checks)."""
    m = R.shape[0]
    Lm = [[ca.SX(0) for _ in range(m)] for _ in range(m)]
    D = []
    for j in range(m):
        dj = R[j, j] - sum((Lm[j][k] ** 2 * D[k] for k in range(j)), ca.SX(0))
        D.append(dj)
        Lm[j][j] = ca.SX(1)
        for i in range(j + 1, m):
            Lm[i][j] = (R[i, j] - sum((Lm[i][k] * Lm[j][k] * D[k] for k in range(j)),
                                      ca.SX(0))) / dj
    # L^-1 by forward substitution, then R^-1 = L^-T D^-1 L^-1
    Li = [[ca.SX(0) for _ in range(m)] for _ in range(m)]
    for c in range(m):
        for i in range(m):
            v = ca.SX(1) if i == c else ca.SX(0)
            Li[i][c] = v - sum((Lm[i][k] * Li[k][c] for k in range(i)), ca.SX(0))
    Lin = ca.vertcat(*[ca.horzcat(*row) for row in Li])
    Dv = ca.vertcat(*D)
    Rinv = Lin.T @ ca.diag(1.0 / Dv) @ Lin
    n_neg = sum((ca.if_else(d < 0, 1, 0) for d in D), ca.SX(0))
    absd = ca.fabs(Dv)
    return Rinv, n_neg, ca.mmin(absd) / ca.mmax(absd)


@functools.lru_cache(maxsize=4)
def _riccati_functions(ns: int, m: int) -> dict[str, ca.Function]:
    """One stage of the Riccati recursion's passes (the ``mapaccum`` steps), compiled."""
    n = ns + m
    P, pn = ca.SX.sym("P", ns, ns), ca.SX.sym("pn", ns, ns)
    Q, F, G = ca.SX.sym("Q", n, n), ca.SX.sym("F", ns, ns), ca.SX.sym("G", ns, m)
    GP = G.T @ P
    R = Q[ns:, ns:] + GP @ G
    S = Q[ns:, :ns] + GP @ F
    Rinv, n_neg, dmin = _ldl_inverse(R)
    K = Rinv @ S
    Pk = Q[:ns, :ns] + F.T @ P @ F - S.T @ K
    Pk = 0.5 * (Pk + Pk.T)
    kn = Rinv @ (G.T @ pn)
    pnk = F.T @ pn - S.T @ kn
    acc = ca.vertcat(ca.vec(P), ca.vec(pn))
    acc_k = ca.vertcat(ca.vec(Pk), ca.vec(pnk))
    factor = ca.Function("ipm_riccati_factor", [acc, Q, F, G],
                         [acc_k, Rinv, S, K, kn, ca.vertcat(n_neg, dmin)])
    dsn, Kf, knf = ca.SX.sym("dsn", ns, ns), ca.SX.sym("K", m, ns), ca.SX.sym("kn", m, ns)
    nu_fwd = ca.Function("ipm_riccati_nu", [dsn, Kf, knf, F, G],
                         [F @ dsn - G @ (Kf @ dsn + knf)])
    p, b, q = ca.SX.sym("p", ns), ca.SX.sym("b", ns), ca.SX.sym("q", n)
    Ri, Ss = ca.SX.sym("Rinv", m, m), ca.SX.sym("S", m, ns)
    pt = p + P @ b
    kk = Ri @ (G.T @ pt + q[ns:])
    back = ca.Function("ipm_riccati_back", [p, P, b, q, F, G, Ri, Ss],
                       [F.T @ pt + q[:ns] - Ss.T @ kk, kk])
    ds, kkf = ca.SX.sym("ds", ns), ca.SX.sym("kk", m)
    dv = -Kf @ ds - kkf
    fwd = ca.Function("ipm_riccati_fwd", [ds, Kf, kkf, F, G, b], [F @ ds + G @ dv + b, dv])
    fns = {"factor": factor, "nu": nu_fwd, "back": back, "fwd": fwd}
    for fn in fns.values():
        codegen.compiled(fn)
    return fns


def _cols(X: np.ndarray) -> np.ndarray:
    """(N, a, b) stage matrices as a mapped function's input: (a, b N), block k at
    columns k b .. (k + 1) b - 1 (Fortran order, no copy when X is C-contiguous in
    (N, b, a))."""
    N, a, b = X.shape
    return np.ascontiguousarray(np.swapaxes(X, 1, 2)).reshape(N * b, a).T


def _blocks(Y: np.ndarray, N: int, cols: int) -> np.ndarray:
    """A mapped function's output (rows, cols N) as (N, rows, cols)."""
    rows = Y.shape[0]
    return Y.T.reshape(N, cols, rows).transpose(0, 2, 1)


class CompiledRiccati(Riccati):
    """:class:`Riccati` with its passes over the stages in compiled code (one C loop per
    pass, ``solvers/codegen.py``); the same algebra, the same interface."""

    def __init__(self, Q: np.ndarray, F: np.ndarray, G: np.ndarray):
        N, ns, m = F.shape[0], F.shape[1], G.shape[2]
        self.N, self.ns, self.m = N, ns, m
        self.F, self.G = F, G
        fns = {k: codegen.compiled(f) for k, f in _riccati_functions(ns, m).items()}
        self._fns = fns
        rev = slice(None, None, -1)
        self._Fc, self._Gc = _cols(F), _cols(G)
        self._Fr, self._Gr = _cols(F[rev]), _cols(G[rev])
        acc0 = np.concatenate([np.zeros(ns * ns), np.eye(ns).ravel()])
        acc, Ri, S, K, kn, info = codegen.evaluate_map(
            fns["factor"], N, acc0, _cols(Q[rev]), self._Fr, self._Gr, accumulate=True)
        info = np.asarray(info)
        if info[1].min() <= 1e-13:
            raise NotPositiveDefinite(int(N - 1 - info[1].argmin()))
        self.n_neg = int(round(info[0].sum()))
        acc = np.asarray(acc).T[rev]  # (N, 2 ns^2): stages 0..N-1
        self.P = np.empty((N + 1, ns, ns))
        self.P[N] = 0.0
        self.P[:N] = acc[:, :ns * ns].reshape(N, ns, ns).transpose(0, 2, 1)
        self.pn = np.empty((N + 1, ns, ns))
        self.pn[N] = np.eye(ns)
        self.pn[:N] = acc[:, ns * ns:].reshape(N, ns, ns).transpose(0, 2, 1)
        self.Rinv = _blocks(np.asarray(Ri), N, m)[rev]
        self.S = _blocks(np.asarray(S), N, ns)[rev]
        self.K = _blocks(np.asarray(K), N, ns)[rev]
        self.kn = _blocks(np.asarray(kn), N, ns)[rev]
        self._Kc, self._knc = _cols(self.K), _cols(self.kn)
        dsn = codegen.evaluate_map(fns["nu"], N, np.zeros((ns, ns)), self._Kc, self._knc,
                                   self._Fc, self._Gc, accumulate=True)[0]
        self.dsn = np.zeros((N + 1, ns, ns))
        self.dsn[1:] = _blocks(np.asarray(dsn), N, ns)
        self.M = self.dsn[N]
        n_pos = int((np.linalg.eigvalsh(0.5 * (self.M + self.M.T)) > 0).sum())
        self.inertia_ok = n_pos == self.n_neg
        self._Pr = _cols(self.P[N:0:-1])  # P_{k+1} for k = N-1 .. 0
        self._Rir, self._Sr = _cols(self.Rinv[rev]), _cols(self.S[rev])

    def solve(self, q: np.ndarray, b: np.ndarray, e0: np.ndarray, eN: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        N, ns = self.N, self.ns
        fns = self._fns
        rev = slice(None, None, -1)
        p, kk = codegen.evaluate_map(fns["back"], N, np.zeros(ns), self._Pr,
                                     np.ascontiguousarray(b[rev]).T,
                                     np.ascontiguousarray(q[rev]).T, self._Fr, self._Gr,
                                     self._Rir, self._Sr, accumulate=True)
        ps = np.empty((N + 1, ns))
        ps[N] = 0.0
        ps[:N] = np.asarray(p).T[rev]
        kk = np.ascontiguousarray(np.asarray(kk).T[rev])
        ds, dv = codegen.evaluate_map(fns["fwd"], N, e0, self._Kc, kk.T, self._Fc, self._Gc,
                                      np.ascontiguousarray(b).T, accumulate=True)
        dsa = np.empty((N + 1, ns))
        dsa[0] = e0
        dsa[1:] = np.asarray(ds).T
        dv = np.asarray(dv).T
        nu = np.linalg.solve(self.M, eN - dsa[N])
        ds_nu = self.dsn @ nu
        dsa = dsa + ds_nu
        dv = dv - np.einsum("kij,kj->ki", self.K, ds_nu[:N]) - self.kn @ nu
        w = np.hstack([dsa[:N], dv])
        pi = -(np.einsum("kij,kj->ki", self.P[1:], dsa[1:]) + ps[1:] + self.pn[1:] @ nu)
        return w, pi


def _push(x: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """x moved inside [lb, ub] by IPOPT's bound_push and bound_frac (where finite)."""
    with np.errstate(invalid="ignore"):
        span = ub - lb
        pl = np.minimum(BOUND_PUSH * np.maximum(1.0, np.abs(lb)), BOUND_PUSH * span)
        pu = np.minimum(BOUND_PUSH * np.maximum(1.0, np.abs(ub)), BOUND_PUSH * span)
    lo = np.where(np.isfinite(lb), lb + np.nan_to_num(pl, nan=0.0, posinf=0.0), -np.inf)
    hi = np.where(np.isfinite(ub), ub - np.nan_to_num(pu, nan=0.0, posinf=0.0), np.inf)
    return np.minimum(np.maximum(x, lo), hi)


def _fraction_to_boundary(v: np.ndarray, dv: np.ndarray, tau: float) -> float:
    """The largest alpha in (0, 1] with v + alpha dv >= (1 - tau) v (v > 0)."""
    with np.errstate(divide="ignore"):
        ratio = np.where(dv < 0, -tau * v / dv, np.inf)
    return float(min(1.0, ratio.min(initial=np.inf)))


class _Bounds:
    """One side's finite bounds (lower or upper) of an array: their flat indices and
    values."""

    def __init__(self, bound: np.ndarray, sign: float):
        self.idx = np.flatnonzero(np.isfinite(bound))
        self.bound = bound.reshape(-1)[self.idx]
        self.sign = sign  # +1: x - lb, -1: ub - x


class _Pairs:
    """The bounds and their duals, compact (one entry per finite bound): the stages'
    unknowns Z (N, nz) at their lower and upper bounds, then the slacks s (N, n_ineq) at
    theirs. A gap is x - lb or ub - x; its dual enters the stationarity of x as -dual or
    +dual."""

    def __init__(self, lbZ: np.ndarray, ubZ: np.ndarray, lbS: np.ndarray, ubS: np.ndarray):
        self.sides = (_Bounds(lbZ, 1.0), _Bounds(ubZ, -1.0), _Bounds(lbS, 1.0),
                      _Bounds(ubS, -1.0))
        self.shapes = (lbZ.shape, lbS.shape)
        self.cuts = np.cumsum([0] + [b.idx.size for b in self.sides])
        #: the number of pairs
        self.n = int(self.cuts[-1])
        self._signed_bounds = np.concatenate([b.sign * b.bound for b in self.sides])

    def gaps(self, Z: np.ndarray, s: np.ndarray) -> np.ndarray:
        """The gaps at (Z, s)."""
        return self.steps(Z, s) - self._signed_bounds

    def steps(self, dZ: np.ndarray, ds: np.ndarray) -> np.ndarray:
        """The gaps' steps for the primal steps (dZ, ds): each side's entries, times its
        sign."""
        return np.concatenate([b.sign * x.reshape(-1)[b.idx] for b, x in
                               zip(self.sides, (dZ, dZ, ds, ds), strict=True)])

    def scatter(self, w: np.ndarray, signed: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Arrays like Z and s of the compact w: each entry at its bound's unknown (times
        the side's sign when ``signed``), summed over the sides."""
        out = (np.zeros(self.shapes[0]), np.zeros(self.shapes[1]))
        for k, b in enumerate(self.sides):
            part = w[self.cuts[k]:self.cuts[k + 1]]
            out[k // 2].reshape(-1)[b.idx] += b.sign * part if signed else part
        return out


def solve_interior(ocp: StageOcp, V0: np.ndarray, P: np.ndarray,
                   bounds: tuple[np.ndarray, ...], tol: float, max_iter: int,
                   timeout: float | None = None, threads: int | None = None
                   ) -> tuple[np.ndarray, InteriorStats]:
    """The interval form's V at the optimum of the NLP (the module docstring), from V0.

    Parameters
    ----------
    ocp : StageOcp
    V0 : ndarray, shape (n_var,)
        The start (the interval form's vector; moved inside the bounds).
    P : ndarray
        The transcription's parameters (``OcpTranscription.parameters``).
    bounds : tuple of ndarray
        (lbx, ubx, lbg, ubg) of the interval form.
    tol : float
        Tolerance of the scaled KKT error (as IPOPT's ``tol``); the solve ends at
        ``max(tol, TOL_FLOOR)`` [-].
    max_iter : int
    timeout : float or None
        Wall-time bound [s].
    threads : int or None
        Threads of the per-stage work (``solvers/stage_threads.py``; None: the process's
        default); the iterates do not depend on it.

    Returns
    -------
    V : ndarray, shape (n_var,)
    stats : InteriorStats
    """
    with StageThreads(threads) as pool:
        return _solve_interior(ocp, V0, P, bounds, tol, max_iter, timeout, pool)


def _solve_interior(ocp: StageOcp, V0: np.ndarray, P: np.ndarray,
                    bounds: tuple[np.ndarray, ...], tol: float, max_iter: int,
                    timeout: float | None, pool: StageThreads
                    ) -> tuple[np.ndarray, InteriorStats]:
    """:func:`solve_interior` with its threads."""
    t_start = time.perf_counter()
    st = InteriorStats()
    tr, N, ns, nz, nr_ = ocp.tr, ocp.N, ocp.ns, ocp.nz, ocp.n_res
    L = tr.L
    lbx, ubx, lbg, ubg = bounds
    A = ocp.A
    args = ocp.parameters(P)
    # ---- bounds in the stage form: the previous current is a state, its bounds are the
    # previous stage's; s_0 and s_N are fixed, and so is the last current (s_N carries it)
    lbZ, sN_lb = ocp.stages(lbx)
    ubZ, sN_ub = ocp.stages(ubx)
    lbZ[1:, L.nx:ns], ubZ[1:, L.nx:ns] = -np.inf, np.inf
    s0 = lbZ[0, :ns].copy()
    if not (np.array_equal(s0, ubZ[0, :ns]) and np.array_equal(sN_lb, sN_ub)):
        raise ValueError("the interior point needs the start and end states fixed")
    sN_fix = sN_lb.copy()
    lbZ[0, :ns], ubZ[0, :ns] = -np.inf, np.inf
    last = nz - L.nu
    lbZ[N - 1, last:], ubZ[N - 1, last:] = -np.inf, np.inf
    if np.any(lbZ == ubZ):
        raise ValueError("the interior point takes fixed unknowns only at the start and end")
    perm = ocp.path_rows
    lbG, ubG = lbg[perm], ubg[perm]
    if not (np.array_equal(lbG[:, :nr_], ubG[:, :nr_]) and np.all(lbG[:, nr_:] < ubG[:, nr_:])):
        raise ValueError("the path rows must be the collocation equalities, then inequalities")
    eq_rhs = lbG[:, :nr_]

    # ---- the start, scaling
    Z, _ = ocp.stages(V0)
    Z[0, :ns] = s0
    Zp = _push(Z, lbZ, ubZ)
    sN = sN_fix
    t0 = time.perf_counter()
    zeros = np.zeros((N, ocp.n_path))
    path, _, grad, JE, JIc, _, _ = ocp.evaluate(Z, args, zeros, 1.0, np.ones_like(zeros),
                                                np.zeros((N, nz)), zeros[:, nr_:], pool)
    st.time_evaluations += time.perf_counter() - t0
    gmax = np.abs(grad).max()
    df = min(1.0, SCALING_MAX_GRADIENT / gmax) if gmax > 0 else 1.0
    jmax = np.hstack([np.abs(JE).max(axis=2), np.abs(JIc).max(axis=2)])
    dc = np.minimum(1.0, SCALING_MAX_GRADIENT / np.maximum(jmax, 1e-300))
    s = path[:, nr_:].copy()
    sp = _push(s, lbG[:, nr_:], ubG[:, nr_:])
    # the slacks' bounds scaled
    dcI = dc[:, nr_:]
    pairs = _Pairs(lbZ, ubZ, lbG[:, nr_:] * dcI, ubG[:, nr_:] * dcI)
    s = s * dcI
    sp = sp * dcI
    # the start keeps its values (the exact solution: the collocation rows nearly hold);
    # the gaps of the entries outside or near a bound are shifted instead
    g_start = pairs.gaps(Z, s)
    shift = (np.maximum(0.0, pairs.gaps(Zp, sp) - g_start)
             + START_SHIFT * np.maximum(0.0, -g_start))
    theta = 1.0  # the part of the shift left: it shrinks with each primal step
    # the bound duals start at 1 (IPOPT's bound_mult_init_val), the multipliers at 0
    v = np.ones(pairs.n)
    lamE = np.zeros((N, nr_))
    yI = np.zeros((N, ocp.n_path - nr_))
    pi = np.zeros((N, ns))
    n_pairs = pairs.n
    delta = 0.0
    step = (0.0, 0.0, 0.0)
    tol_ipm = max(tol, TOL_FLOOR)
    mu_min = 0.1 * tol_ipm
    best = None
    for it in range(max_iter + 1):
        g = pairs.gaps(Z, s) + theta * shift
        vshift = theta * v * shift
        # the barrier terms of the bounds and of the slacks' bounds (IPOPT's Sigma)
        sig_x, sig_i = pairs.scatter(v / g, signed=False)
        # ---- evaluations at the iterate (the scaled NLP)
        t0 = time.perf_counter()
        path, obj, grad, JE, JIc, H, W = ocp.evaluate(Z, args, np.hstack([lamE, yI]) * dc,
                                                      df, dc, sig_x, sig_i, pool)
        st.time_evaluations += time.perf_counter() - t0
        t1 = time.perf_counter()
        grad = grad * df
        gE = (path[:, :nr_] - eq_rhs) * dc[:, :nr_]
        gI = path[:, nr_:] * dcI
        s_next = np.vstack([Z[1:, :ns], sN[None, :]])
        dyn = s_next - Z @ A.T  # (N, ns)
        rc = gI - s
        # dual residual of z (the s rows of stage 0 are fixed)
        vx, vs = pairs.scatter(v)
        rz = _jacobians_tv(pool, JE, lamE, JIc, yI, ocp.ji_cols)
        rz += grad - pi @ A - vx
        rz[1:, :ns] += pi[:-1]
        rz[0, :ns] = 0.0
        rs = -yI - vs
        comp = g * v
        comp_max = float(comp.max(initial=0.0))
        mu = float(comp.sum()) / n_pairs if n_pairs else 0.0
        primal = max(np.abs(gE).max(), np.abs(rc).max(), np.abs(dyn).max(),
                     theta * shift.max(initial=0.0))  # the bounds' part: the shift left
        dual = max(np.abs(rz).max(), np.abs(rs).max())
        v_sum = float(v.sum())  # the duals are positive
        mult = np.abs(lamE).sum() + np.abs(yI).sum() + np.abs(pi).sum() + v_sum
        n_all = lamE.size + yI.size + pi.size + 2 * Z.size + 2 * s.size
        s_d = max(100.0, mult / n_all) / 100.0
        s_c = max(100.0, v_sum / max(n_pairs, 1)) / 100.0
        err = max(dual / s_d, primal, comp_max / s_c)
        log.debug("interior %3d f %.10g inf_pr %.2e inf_du %.2e mu %.2e alpha_pr %.2e "
                  "alpha_du %.2e sigma %.1e delta %.1e", it, obj.sum(), primal, dual, mu,
                  *step, delta)
        if progress.active():
            progress.report("interior", it, primal, float(obj.sum()))
        st.iterations = it
        if best is None or err < best[0]:
            best = (err, Z.copy(), float(obj.sum()), primal, dual, mu)
        if err <= tol_ipm:
            st.success, st.status = True, "Solve_Succeeded"
            break
        if it == max_iter:
            st.status = "Maximum_Iterations_Exceeded"
            break
        if timeout is not None and time.perf_counter() - t_start > timeout:
            st.status = "Maximum_WallTime_Exceeded"
            break
        # ---- the Newton system: barrier terms folded in, condensed, factorized
        delta_last, delta = delta, 0.0
        while True:
            try:
                kkt = _NewtonSystem(ocp, H, W, JE, JIc, pairs, g, v, sig_i, delta, pool)
                # near the solution the barrier terms span many decades and the inertia
                # count is rounding: the step is taken as it is
                if kkt.ric.inertia_ok or mu < MU_INERTIA:
                    break
            except NotPositiveDefinite:
                pass
            st.regularizations += 1
            if delta == 0.0:
                delta = DELTA_FIRST if delta_last == 0.0 else max(DELTA_MIN,
                                                                 DELTA_DOWN * delta_last)
            else:
                delta = DELTA_UP * delta
            if delta > DELTA_MAX:
                st.status = "Error_In_Step_Computation"
                break
        if st.status:
            break
        base = (rz, gE, dyn, rc, rs)
        refine = mu <= REFINE_MU
        # Mehrotra's predictor (the affine direction) and corrector
        aff, q_aff = kkt.direction(base, comp - vshift, refine)
        dg_aff = pairs.steps(aff[0], aff[3]) - theta * shift
        a_p, a_d = _step_lengths(g, v, dg_aff, aff[5], 1.0)
        mu_aff = float(np.sum((g + a_p * dg_aff) * (v + a_d * aff[5]))) / n_pairs
        sigma = min(1.0, (mu_aff / mu) ** 3) if mu > 0 else 0.0
        # the target kept from running ahead of the primal and dual residuals
        mu_t = max(sigma * mu, mu_min, min(mu, CENTRALITY * max(primal, dual / s_d)))
        d, q_cor = kkt.direction(base, comp - (mu_t - dg_aff * aff[5]) - vshift, refine)
        ap, ad = _step_lengths(g, v, pairs.steps(d[0], d[3]) - theta * shift, d[5],
                               max(TAU_MIN, 1.0 - mu))
        st.time_linear_algebra += time.perf_counter() - t1
        if max(q_aff, q_cor) > DIRECTION_TOL or ap < 1e-12:
            st.success = best[0] <= ACCEPTABLE_TOL
            st.status = ("Solved_To_Acceptable_Level" if st.success
                         else "Error_In_Step_Computation")
            break
        step = (ap, ad, sigma)
        dZ, dlam, dpi, ds, dy, dv = d
        Z, s = Z + ap * dZ, s + ap * ds
        lamE, pi, yI = lamE + ap * dlam, pi + ap * dpi, yI + ap * dy
        v = v + ad * dv
        theta *= 1.0 - ap
    err, Z, st.objective, st.primal_infeasibility, st.dual_infeasibility, \
        st.complementarity = best
    st.time_total = time.perf_counter() - t_start
    return ocp.intervals(Z, sN), st


def _step_lengths(g: np.ndarray, v: np.ndarray, dg: np.ndarray, dv: np.ndarray,
                  tau: float) -> tuple[float, float]:
    """The primal and dual step lengths by the fraction-to-the-boundary rule, for the gaps
    g and duals v (compact) and their steps dg and dv."""
    return _fraction_to_boundary(g, dg, tau), _fraction_to_boundary(v, dv, tau)


class _NewtonSystem:
    """The Newton system of one iteration (the module docstring): the barrier terms folded
    into the stage Hessians (plus ``delta`` I), the collocation rows condensed, the
    Riccati factorization. Its per-stage work runs in chunks of the stages on ``pool``.

    Its unknowns d = (dZ, dlamE, dpi, ds, dy, dv) and residuals
    r = (r_z, r_E, r_dyn, r_c, r_s, r_v) are those of the unreduced system K d = -r: the
    stationarity of z, the collocation rows, the dynamics, the inequality rows with their
    slacks, the slacks' stationarity and the complementarity rows of the bounds' pairs
    (:class:`_Pairs`: the gaps g, the duals v, compact).
    """

    def __init__(self, ocp: StageOcp, H, W, JE, JIc, pairs: _Pairs, g: np.ndarray,
                 v: np.ndarray, sig_i: np.ndarray, delta: float, pool: StageThreads):
        N, ns, nz = ocp.N, ocp.ns, ocp.nz
        iy, iv, sv, A = ocp.iy, ocp.iv, ocp.sv, ocp.A
        self.ocp, self.H, self.JE, self.JIc, self.delta = ocp, H, JE, JIc, delta
        self.pairs, self.g, self.v, self.pool = pairs, g, v, pool
        self.SI = sig_i
        n_y, n_w = iy.stop - iy.start, ns + ocp.n_v
        self.Jyinv = np.empty((N, n_y, n_y))
        # T = [I 0; Ty; 0 I] in the order [s, y, v]: dz = T [ds; dv] + t
        self.Ty = np.empty((N, n_y, n_w))
        # t = [0, t_y, 0], t_y = -J_y^-1 r_E, enters the condensed gradient as
        # T' W t = (T' W)_y t_y and the y rows of the stationarity as W_y t
        self.Wy = np.empty((N, n_y, nz))
        self.TWy = np.empty((N, n_w, n_y))
        Q, AT = np.empty((N, n_w, n_w)), np.empty((N, ns, n_w))
        eye = delta * np.eye(nz) if delta else None

        def condense(a: int, b: int) -> None:
            Wk = W[a:b] if eye is None else W[a:b] + eye
            Jyinv = self.Jyinv[a:b] = np.linalg.inv(JE[a:b, :, iy])
            Ty = self.Ty[a:b]
            Ty[:, :, :ns] = -Jyinv @ JE[a:b, :, :ns]
            Ty[:, :, ns:] = -Jyinv @ JE[a:b, :, iv]
            Wy = self.Wy[a:b] = Wk[:, iy, :]
            # T' W and T' W T by T's blocks; A T by A's blocks [A_s, A_y, A_v]
            TW = Wk[:, sv, :] + np.swapaxes(Ty, 1, 2) @ Wy
            TWy = self.TWy[a:b] = TW[:, :, iy]
            Q[a:b] = TW[:, :, sv] + TWy @ Ty
            AT[a:b] = A[:, sv] + A[:, iy] @ Ty

        pool.run(condense, N)
        self.ric = CompiledRiccati(Q, AT[:, :, :ns], AT[:, :, ns:])

    def solve(self, r: tuple) -> tuple:
        """d with K d = -r."""
        ocp, A, N, ns, iy, iv = self.ocp, self.ocp.A, self.ocp.N, self.ocp.ns, self.ocp.iy, \
            self.ocp.iv
        r_z, r_E, r_dyn, r_c, r_s, r_v = r
        SI, cols, sv = self.SI, ocp.ji_cols, ocp.sv
        rx, rs = self.pairs.scatter(r_v / self.g)
        slack = SI * r_c + r_s + rs
        gbar = r_z + rx
        ty, q = np.empty((N, iy.stop - iy.start)), np.empty((N, sv.size))

        def before(a: int, b: int) -> None:  # the stages' parts before the recursion
            ty[a:b] = -_mv(self.Jyinv[a:b], r_E[a:b])
            gbar[a:b, cols] += _mtv(self.JIc[a:b], slack[a:b])
            q[a:b] = (gbar[a:b][:, sv] + _mtv(self.Ty[a:b], gbar[a:b, iy])
                      + _mv(self.TWy[a:b], ty[a:b]))

        self.pool.run(before, N)
        w, dpi = self.ric.solve(q, ty @ A[:, iy].T - r_dyn, np.zeros(ns), np.zeros(ns))
        dZ = np.empty((N, ocp.nz))
        dZ[:, :ns] = w[:, :ns]
        dZ[:, iv] = w[:, ns:]
        stat_y = gbar[:, iy] - dpi @ A[:, iy]
        dlam, ds = np.empty_like(ty), np.empty_like(r_c)

        def after(a: int, b: int) -> None:  # and after it
            dZ[a:b, iy] = _mv(self.Ty[a:b], w[a:b]) + ty[a:b]
            dlam[a:b] = -_mtv(self.Jyinv[a:b], _mv(self.Wy[a:b], dZ[a:b]) + stat_y[a:b])
            ds[a:b] = _mv(self.JIc[a:b], dZ[a:b, cols]) + r_c[a:b]

        self.pool.run(after, N)
        dy = SI * ds + slack - SI * r_c
        return (dZ, dlam, dpi, ds, dy, (-r_v - self.v * self.pairs.steps(dZ, ds)) / self.g)

    def residual(self, d: tuple, r: tuple) -> tuple:
        """K d + r, block by block."""
        ns, A = self.ocp.ns, self.ocp.A
        dZ, dlam, dpi, ds, dy, dv = d
        cols = self.ocp.ji_cols
        dvx, dvs = self.pairs.scatter(dv)
        res_z, res_E, res_c = np.empty_like(dZ), np.empty_like(dlam), np.empty_like(ds)

        def stages(a: int, b: int) -> None:  # the stage matrices' products
            res_z[a:b] = _mv(self.H[a:b], dZ[a:b])
            _add_jacobians_tv(res_z[a:b], self.JE[a:b], dlam[a:b], self.JIc[a:b], dy[a:b], cols)
            res_E[a:b] = _mv(self.JE[a:b], dZ[a:b]) + r[1][a:b]
            res_c[a:b] = _mv(self.JIc[a:b], dZ[a:b, cols]) - ds[a:b] + r[3][a:b]

        self.pool.run(stages, self.ocp.N)
        res_z += self.delta * dZ - dpi @ A - dvx + r[0]
        res_z[1:, :ns] += dpi[:-1]
        res_z[0, :ns] = 0.0
        ds_next = np.vstack([dZ[1:, :ns], np.zeros((1, ns))])
        return (res_z, res_E, ds_next - dZ @ A.T + r[2], res_c, -dy - dvs + r[4],
                self.v * self.pairs.steps(dZ, ds) + self.g * dv + r[5])

    def direction(self, base: tuple, comp: tuple, refine: bool) -> tuple[tuple, float]:
        """The direction for the residuals ``base`` (r_z .. r_s) and ``comp`` (the
        complementarity rows' r_v), with iterative refinement on the unreduced system when
        ``refine``, and its relative residual (0 when not refined)."""
        r = base + (comp,)
        d = self.solve(r)
        if not refine:
            return d, 0.0
        scale = max(1.0, max(np.abs(x).max() for x in r))
        size = max(np.abs(x).max() for x in self.residual(d, r)) / scale
        for _ in range(REFINEMENTS):
            if size <= REFINE_TOL:
                break
            c = self.solve(self.residual(d, r))
            d_new = tuple(x + y for x, y in zip(d, c, strict=True))
            size_new = max(np.abs(x).max() for x in self.residual(d_new, r)) / scale
            if not size_new < size:
                break
            d, size = d_new, size_new
        return d, size


def _add_jacobians_tv(out: np.ndarray, JE: np.ndarray, lamE: np.ndarray, JIc: np.ndarray,
                      yI: np.ndarray, cols: np.ndarray) -> None:
    """out (N, nz) += JE_k' lamE_k, then += JI_k' yI_k per stage, in place; JI_k is
    nonzero on the columns ``cols`` only (JIc)."""
    out += _mtv(JE, lamE)
    out[:, cols] += _mtv(JIc, yI)


def _jacobians_tv(pool: StageThreads, JE: np.ndarray, lamE: np.ndarray, JIc: np.ndarray,
                  yI: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """JE_k' lamE_k + JI_k' yI_k per stage (N, nz) (:func:`_add_jacobians_tv`), the stages
    in chunks on ``pool``."""
    out = np.zeros((JE.shape[0], JE.shape[2]))
    pool.run(lambda a, b: _add_jacobians_tv(out[a:b], JE[a:b], lamE[a:b], JIc[a:b], yI[a:b],
                                            cols), JE.shape[0])
    return out


def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A_k x_k for stacks A (N, a, b), x (N, b)."""
    return (A @ x[:, :, None])[:, :, 0]


def _mtv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A_k' x_k for stacks A (N, a, b), x (N, a)."""
    return (x[:, None, :] @ A)[:, 0, :]
