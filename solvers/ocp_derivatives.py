"""Derivatives of the optimal-inversion NLP assembled from per-interval functions.

The NLP of ``solvers/ocp_transcription.py`` (without a tube) is separable by intervals
except for a few rows that couple neighbours linearly or pointwise (continuity, the gap,
the drives' voltage, the speed checks, the safe hold's stop) and the rate term of the
objective. So its constraint Jacobian and its Lagrangian's Hessian are

    J_g = [blockdiag_k J_k ; J_rest],      H = blockdiag_k H_k + H_rest,

where J_k, H_k are the Jacobian of interval k's collocation residuals and
the Hessian of interval k's part of the Lagrangian in w_k, the interval's unknowns,

    L_k = lam_f (W track_k + rho effort_k) + lam_res,k' res_k,

and J_rest, H_rest come from the remaining rows and the rate term, which are linear or
elementwise in V (expanded to scalar expressions, cheap to differentiate). One interval
function and its derivatives are compiled (``solvers/codegen.py``) and ``map``-ped over
the intervals; the mapped outputs are laid into the block-diagonal matrices without a copy
(their nonzeros are already in the block-diagonal's column-major order). CasADi's own
derivatives of the whole MX graph give the same matrices (``tests/test_optimal.py``), at a
higher cost per evaluation (the figures are in benchmarks/RESULTS.md).

:class:`StructuredDerivatives` holds the ``grad_f``, ``jac_g`` and ``hess_lag`` functions in the
signatures ``nlpsol`` takes as options; until the compiled interval functions are built
(in the background, on first use) they run interpreted, and its ``pending`` and
``rebuild`` let the owner switch its solver to the compiled ones.
"""

from __future__ import annotations

import casadi as ca

from flexinv.solvers import codegen


def _interval_functions(interval: ca.Function) -> tuple[ca.Function, ...]:
    """(w, h, rd) -> [res, J_res], (w, h, rd, lam_res, c_track, c_eff) -> triu(H_k) and
    (w, h, rd, c_track, c_eff) -> the objective's gradient in w, of one interval
    (``interval`` is the transcription's)."""
    w = ca.SX.sym("w", interval.size1_in(0))
    h = ca.SX.sym("h")
    rd = ca.SX.sym("rd", *interval.size_in(2))
    res, track, effort, _, _ = interval(w, h, rd)
    lam_res = ca.SX.sym("lam_res", res.numel())
    c_track, c_eff = ca.SX.sym("c_track"), ca.SX.sym("c_eff")
    lag = c_track * track + c_eff * effort + ca.dot(lam_res, res)
    jac = ca.Function("ocp_interval_jac", [w, h, rd], [res, ca.jacobian(res, w)])
    hess = ca.Function("ocp_interval_hess", [w, h, rd, lam_res, c_track, c_eff],
                       [ca.triu(ca.hessian(lag, w)[0])])
    grad = ca.Function("ocp_interval_grad", [w, h, rd, c_track, c_eff],
                       [ca.gradient(c_track * track + c_eff * effort, w)])
    return jac, hess, grad


def _blockdiag(block: ca.MX, sp_block: ca.Sparsity, n: int, rows: int, cols: int) -> ca.MX:
    """The mapped output ``block`` (n blocks side by side, each of sparsity ``sp_block``)
    as the block-diagonal matrix, padded to (rows, cols)."""
    sp = ca.diagcat(*([sp_block] * n))
    sp = ca.diagcat(sp, ca.Sparsity(rows - sp.size1(), cols - sp.size2()))
    return ca.MX(sp, block.nz[:])


class StructuredDerivatives:
    """``jac_g`` and ``hess_lag`` of one transcription (see the module docstring).

    Parameters
    ----------
    tr : OcpTranscription
        Supplies the interval function, the symbols of the NLP, the rows that are not the
        intervals' and the rate term (``tr.separable``).
    """

    def __init__(self, tr):
        sep = tr.separable
        L = tr.L
        N = L.N
        if tr.tube_rows:
            raise ValueError("the tube rows are not separated; use CasADi's derivatives")
        self.jac_k, self.hess_k, self.grad_k = _interval_functions(tr.interval)
        self._fns = (self.jac_k, self.hess_k, self.grad_k)
        V, P = sep["V"], sep["P"]
        n_v, n_g = V.numel(), tr.problem["g"].numel()
        n_res = sep["n_res"]
        n_rest = n_g - n_res
        # the rows and the objective term that are not separable, in scalar expressions
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", n_g)
        rest_mx = ca.Function("ocp_rest", [V, P], [sep["g_rest"], sep["f_rest"]]).expand()
        Vs, Ps = ca.SX.sym("V", n_v), ca.SX.sym("P", P.numel())
        lfs, lgs = ca.SX.sym("lam_f"), ca.SX.sym("lam_rest", n_rest)
        g_r, f_r = rest_mx(Vs, Ps)
        self.rest_jac = ca.Function("ocp_rest_jac", [Vs, Ps], [g_r, ca.jacobian(g_r, Vs)])
        self.rest_grad = ca.Function("ocp_rest_grad", [Vs, Ps], [ca.gradient(f_r, Vs)])
        self.f = tr.problem["f"]
        self.rest_hess = ca.Function(
            "ocp_rest_hess", [Vs, Ps, lfs, lgs],
            [ca.triu(ca.hessian(lfs * f_r + ca.dot(lgs, g_r), Vs)[0])])
        self._n = (N, n_v, n_res, n_rest)
        self._sep = sep
        self._lam = (lam_f, lam_g)
        self.jac_g, self.hess_lag, self.grad_f = self._build(*self._fns)
        #: True once the functions are built from the compiled interval functions
        self.compiled = not self.pending()

    def pending(self) -> bool:
        """True while the compiled interval functions are being built."""
        return any(codegen.pending(f) for f in self._fns)

    def rebuild(self) -> None:
        """Use the compiled interval functions (once :meth:`pending` is False)."""
        self.jac_g, self.hess_lag, self.grad_f = self._build(*self._fns)
        self.compiled = True

    def _build(self, jac_k: ca.Function, hess_k: ca.Function, grad_k: ca.Function
               ) -> tuple[ca.Function, ...]:
        N, n_v, n_res, n_rest = self._n
        sep = self._sep
        V, P, Wm, hrow, RDm = sep["V"], sep["P"], sep["Wm"], sep["hrow"], sep["RDm"]
        lam_f, lam_g = self._lam
        w_track, rho = sep["w_track"], sep["rho"]
        jk, hk = codegen.compiled(jac_k), codegen.compiled(hess_k)
        n_rk = n_res // N
        # ---- Jacobian: [interval residuals; the rest]
        gk, Jk = jk.map(N)(Wm, hrow, RDm)
        sp_J = jk.sparsity_out(1)
        Jblk = _blockdiag(Jk, sp_J, N, N * sp_J.size1(), n_v)
        g_rest, J_rest = self.rest_jac(V, P)
        g = ca.vertcat(ca.vec(gk), g_rest)
        J = ca.vertcat(Jblk, J_rest)
        jac_g = ca.Function("nlp_jac_g", [V, P], [g, J], ["x", "p"], ["g", "jac_g_x"])
        # ---- Hessian of the Lagrangian
        lam_res = ca.reshape(lam_g[:n_res], n_rk, N)
        lam_rest = lam_g[n_res:n_res + n_rest]
        Hk = hk.map(N)(Wm, hrow, RDm, lam_res, lam_f * w_track, lam_f * rho)
        Hblk = _blockdiag(Hk, hk.sparsity_out(0), N, n_v, n_v)
        H = Hblk + self.rest_hess(V, P, lam_f, lam_rest)
        hess_lag = ca.Function("nlp_hess_l", [V, P, lam_f, lam_g], [H],
                               ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
        # ---- gradient of the objective
        Gk = codegen.compiled(grad_k).map(N)(Wm, hrow, RDm, w_track, rho)
        grad = ca.vertcat(ca.vec(Gk), ca.MX.zeros(n_v - Gk.numel(), 1)) + \
            self.rest_grad(V, P)
        grad_f = ca.Function("nlp_grad_f", [V, P], [self.f, grad], ["x", "p"],
                             ["f", "grad_f_x"])
        return jac_g, hess_lag, grad_f
