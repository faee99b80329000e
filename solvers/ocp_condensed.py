"""The OCP of method ``optimal`` in condensed (reduced-space) form, for IPOPT and fatrop.

In the interval form (``solvers/ocp_transcription.py``) interval k's collocation equations
and position constraints R_k(y_k; w_k) = 0 (d (n_x + n_z) rows) are square in its
collocation states and dependent coordinates

    y_k = [X_k1..X_kd, Z_k1..Z_kd],

given the interval's start state X_k0 and currents U_k. This form eliminates y_k: its
unknowns are the stages of ``solvers/ocp_stagewise.py`` without y,

    s_k = [X_k0, u_{k-1,d}]   (stage state: start state, the previous last current)
    c_k = U_k                  (stage controls)
    v   = [s_0, c_0, s_1, c_1, .., s_{N-1}, c_{N-1}, s_N],

and its rows per stage are the dynamics s_{k+1} = [sum_l D_l X_kl, U_kd] (the collocation
polynomial's end state: multiple shooting with the collocation integrator), the stage's
limit rows (``ocp_stagewise.stage_function``'s path rows after the residuals) and the
bounds of y_k as rows (the last collocation point's are left out where it is the interval's
end, tau_d = 1: the next stage state carries them as bounds).

Each evaluation at a point v solves R_k(y_k) = 0 for every interval by Newton, batched
over the intervals (warm-started from the last solution); a point where it does not
converge to :data:`NEWTON_TOL` (or to its rounding floor below :data:`NEWTON_FLOOR`) within
:data:`NEWTON_MAX_ITER` steps gives NaN values, which IPOPT answers by cutting its step
back. Derivatives by the implicit-function theorem: with S_k = dy_k/dr_k = -R_y^-1 R_r
(r_k = [s_k, c_k]) the rows' Jacobian is g_r + g_y S_k, the objective's gradient
f_r + S_k' f_y, and the Lagrangian's Hessian

    Z_k' grad^2_zz (lam_f f + lam' g + lam_R' R) Z_k,   Z_k = dz_k/dr_k = [I; S_k],

with the adjoint lam_R from R_y' lam_R = -grad_y (lam_f f + lam' g), all per stage from
three compiled stage functions (``solvers/codegen.py``) ``map``-ped over the stages, and
numpy's batched solves. The derivatives reach IPOPT and fatrop as ``casadi.Callback``
functions working on CasADi's buffers; one evaluation serves f, g, their derivatives and
the Hessian at the same point.

At points where y_k solves R_k = 0 the rows and the objective are the interval form's, so
the optimum is the same (``tests/test_optimal_condensed.py``). Measured in
``benchmarks/optimal_fast.py`` against the interval form; not a route of method
``optimal``.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse

from flexinv.solvers import codegen
from flexinv.solvers.codegen import evaluate
from flexinv.solvers.ocp_stagewise import (
    check_stage_form,
    stage_function,
    stage_parameters,
    stage_path_rows,
)
from flexinv.solvers.ocp_transcription import IpoptProgress, OcpTranscription

#: NLP solvers of the condensed NLP
CONDENSED_SOLVERS = ("ipopt", "fatrop")
#: the inner Newton's tolerance on max |R_k| over the intervals [the residuals' units]
NEWTON_TOL = 1e-12
#: the inner Newton's iteration limit per evaluation point
NEWTON_MAX_ITER = 20
#: max |R_k| up to which a Newton step that no longer halves it counts as converged (the
#: rounding floor of the residuals of a large interval state) [the residuals' units]
NEWTON_FLOOR = 1e-9


def _condensed_functions(stage: ca.Function, n_res: int, ny: int
                         ) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The compiled-to-be stage functions of z = [s, c] = [s, y, U]:
    Newton (R, dR/dy), evaluation (path, obj, dpath/dz, dobj/dz) and the Hessian in z of
    lam_f obj + lam' path, all dense."""
    s, c, h, rd, wt, rho, sigma = stage.sx_in()
    z = ca.vertcat(s, c)
    path, obj = stage(s, c, h, rd, wt, rho, sigma)
    res = path[:n_res]
    ns = s.numel()
    ins = [z, h, rd, wt, rho, sigma]
    newton = ca.Function("ocp_condensed_newton", ins,
                         [res, ca.densify(ca.jacobian(res, z[ns:ns + ny]))])
    evalf = ca.Function("ocp_condensed_eval", ins,
                        [path, obj, ca.densify(ca.jacobian(path, z)),
                         ca.densify(ca.gradient(obj, z))])
    lam, lam_f = ca.SX.sym("lam", path.numel()), ca.SX.sym("lam_f")
    hess = ca.Function("ocp_condensed_hess", [*ins, lam, lam_f],
                       [ca.densify(ca.hessian(lam_f * obj + ca.dot(lam, path), z)[0])])
    return newton, evalf, hess


class _Oracle(ca.Callback):
    """One of the NLP's functions (``kind``) as a CasADi function on the owner's
    evaluation cache; works on CasADi's buffers (no DM conversions)."""

    _NAMES = {"f": (["x", "p"], ["f"]), "g": (["x", "p"], ["g"]),
              "grad_ipopt": (["x", "p"], ["f", "grad_f_x"]),
              "grad_fatrop": (["x", "p"], ["grad_f_x"]),
              "jac": (["x", "p"], ["g", "jac_g_x"]),
              "hess_ipopt": (["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
              "hess_fatrop": (["x", "p", "lam_f", "lam_g"],
                              ["grad_gamma_x", "hess_gamma_x_x"]),
              "grad_lag": (["x", "p", "lam_f", "lam_g"],
                           ["f", "g", "grad_gamma_x", "grad_gamma_p"])}

    def __init__(self, name: str, kind: str, owner: CondensedTranscription):
        ca.Callback.__init__(self)
        self.kind, self.owner = kind, owner
        self.construct(name, {})

    def get_n_in(self) -> int:
        return len(self._NAMES[self.kind][0])

    def get_n_out(self) -> int:
        return len(self._NAMES[self.kind][1])

    def get_name_in(self, i: int) -> str:
        return self._NAMES[self.kind][0][i]

    def get_name_out(self, i: int) -> str:
        return self._NAMES[self.kind][1][i]

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        o = self.owner
        return ca.Sparsity.dense((o.n_var, o.n_p, 1, o.n_g)[i])

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        o = self.owner
        name = self._NAMES[self.kind][1][i]
        return {"f": ca.Sparsity.dense(1), "g": ca.Sparsity.dense(o.n_g),
                "grad_f_x": ca.Sparsity.dense(o.n_var),
                "grad_gamma_x": ca.Sparsity.dense(o.n_var),
                "grad_gamma_p": ca.Sparsity.dense(o.n_p), "jac_g_x": o.sp_jac,
                "triu_hess_gamma_x_x": o.sp_hess_triu,
                "hess_gamma_x_x": o.sp_hess}[name]

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg, res) -> int:
        o = self.owner
        x = np.frombuffer(arg[0], dtype=np.float64)
        p = np.frombuffer(arg[1], dtype=np.float64).copy()  # the cache keeps its slices
        outs = [None if r is None else np.frombuffer(r, dtype=np.float64) for r in res]
        pt = o.point(x, p)
        names = self._NAMES[self.kind][1]
        if pt is None:  # the inner Newton failed: an evaluation error for the solver
            for out in outs:
                if out is not None:
                    out[:] = np.nan
            return 0
        vals: dict[str, Any] = {"f": pt["f"], "g": pt["g"], "grad_f_x": pt["grad"],
                                "jac_g_x": pt["jac_nz"], "grad_gamma_p": 0.0}
        if len(arg) > 2:
            lam_f = float(np.frombuffer(arg[2], dtype=np.float64)[0])
            lam_g = np.frombuffer(arg[3], dtype=np.float64)
            if "grad_gamma_x" in names:
                vals["grad_gamma_x"] = lam_f * pt["grad"] + pt["jac"].T @ lam_g
            if self.kind.startswith("hess"):
                H = o.hessian(pt, lam_f, lam_g)
                vals["hess_gamma_x_x"] = H
                vals["triu_hess_gamma_x_x"] = H
        for name, out in zip(names, outs, strict=True):
            if out is not None:
                out[:] = vals[name]
        return 0


class CondensedTranscription:
    """The condensed NLP of one :class:`~flexinv.solvers.ocp_transcription.OcpTranscription`
    (see the module docstring), with its solver.

    Parameters
    ----------
    tr : OcpTranscription
        The interval form (no tube).
    solver : {"ipopt", "fatrop"}
    tol, max_iter
        fatrop's tolerance and iteration limit; IPOPT takes the interval form's options
        (``tr``'s).

    Raises
    ------
    ValueError
        With a tube (its rows are not in the stage form) or when the interval's residual
        rows are not square in y (the elimination needs them to be).
    """

    def __init__(self, tr: OcpTranscription, solver: str, tol: float, max_iter: int):
        check_stage_form(tr, solver, CONDENSED_SOLVERS, "condensed")
        t_build = time.perf_counter()
        self.tr, self.solver_name = tr, solver
        L = tr.L
        N, d, nx, nz, nu = L.N, L.d, L.nx, L.nz, L.nu
        self.stage, n_res = stage_function(tr)
        ny = d * (nx + nz)
        if n_res != ny:
            raise ValueError(f"the interval's residual rows ({n_res}) are not square in "
                             f"its collocation unknowns ({ny}); use the interval form")
        self.N, self.ny, self.n_res = N, ny, n_res
        self.ns = ns = nx + nu
        self.n_path = self.stage.size1_out(0)
        self.n_lim = self.n_path - n_res
        self.nvk = ns + d * nu  # unknowns per stage
        self.n_var = N * self.nvk + ns
        self.n_p = tr.problem["p"].numel()
        # z = [s, y, U]; r = [s, U] (the stage's unknowns of the condensed NLP)
        self.iy = ns + np.arange(ny)
        self.ir = np.concatenate([np.arange(ns), ns + ny + np.arange(d * nu)])
        self.nr = self.ir.size
        self._path_rows = stage_path_rows(tr, n_res)[:, n_res:]
        self._fns = _condensed_functions(self.stage, n_res, ny)
        self._maps: tuple | None = None
        self._mapped_from: tuple | None = None
        self.D = np.asarray(tr.col.D, dtype=float)
        #: the y rows bounded as rows (set by :meth:`bounds` from the interval form's)
        self.y_rows = np.zeros(0, dtype=int)
        self._last_tau_is_end = bool(abs(float(tr.col.tau[-1]) - 1.0) < 1e-14)
        self.stats = self._new_stats()
        self._tol, self._max_iter = tol, max_iter
        self._y = np.zeros((N, ny))
        self._key: bytes | None = None
        self._cache: dict | None = None
        self.nlp = None
        self._layout_built = False
        self.time_build = time.perf_counter() - t_build

    # ---- layout (depends on which y rows are bounded: set on the first solve) --------
    def _build_layout(self, y_rows: np.ndarray) -> None:
        N, ns, nvk, nr = self.N, self.ns, self.nvk, self.nr
        self.y_rows = y_rows
        self.ngk = ns + self.n_lim + y_rows.size
        self.n_g = N * self.ngk
        n_v, n_g = self.n_var, self.n_g
        colr = np.arange(N)[:, None] * nvk + np.arange(nr)[None, :]  # (N, nr)
        # Jacobian: each stage's rows dense in its r, the next stage state's identity
        R = np.broadcast_to((np.arange(N)[:, None] * self.ngk + np.arange(self.ngk))[:, :, None],
                            (N, self.ngk, nr))
        C = np.broadcast_to(colr[:, None, :], (N, self.ngk, nr))
        rows = np.concatenate([R.ravel(), (np.arange(N)[:, None] * self.ngk
                                           + np.arange(ns)).ravel()])
        cols = np.concatenate([C.ravel(), ((np.arange(N)[:, None] + 1) * nvk
                                           + np.arange(ns)).ravel()])
        order = np.lexsort((rows, cols))
        colind = np.searchsorted(cols[order], np.arange(n_v + 1))
        self._jac_order = order
        self._jac_csc = (rows[order], colind)
        self.sp_jac = ca.Sparsity(n_g, n_v, colind.tolist(), rows[order].tolist())
        # Hessian: dense blocks per stage (full, and its upper triangle for IPOPT)
        Hr = np.broadcast_to(colr[:, :, None], (N, nr, nr))
        Hc = np.broadcast_to(colr[:, None, :], (N, nr, nr))
        self._triu = Hr <= Hc
        for name, mask in (("sp_hess", np.ones_like(self._triu)), ("sp_hess_triu", self._triu)):
            r, c = Hr[mask], Hc[mask]
            o = np.lexsort((r, c))
            ci = np.searchsorted(c[o], np.arange(n_v + 1))
            setattr(self, name, ca.Sparsity(n_v, n_v, ci.tolist(), r[o].tolist()))
            setattr(self, name + "_order", o)
        self._make_nlp()
        self._layout_built = True

    def _make_nlp(self, extra: dict[str, Any] | None = None) -> None:
        kinds = ("f", "g", "jac", "grad_lag") + (
            ("grad_ipopt", "hess_ipopt") if self.solver_name == "ipopt" else
            ("grad_fatrop", "hess_fatrop"))
        names = {"f": "ocp_condensed_f", "g": "ocp_condensed_g", "jac": "nlp_jac_g",
                 "grad_lag": "nlp_grad", "grad_ipopt": "nlp_grad_f",
                 "grad_fatrop": "nlp_grad_f", "hess_ipopt": "nlp_hess_l",
                 "hess_fatrop": "nlp_hess_l"}
        self._oracles = {k: _Oracle(names[k], k, self) for k in kinds}
        x, p = ca.MX.sym("v", self.n_var), ca.MX.sym("p", self.n_p)
        problem = {"x": x, "p": p, "f": self._oracles["f"](x, p),
                   "g": self._oracles["g"](x, p)}
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": False,
                                "calc_lam_p": False}
        if self.solver_name == "ipopt":
            self.ipopt_progress = IpoptProgress(self.n_var, self.n_g, self.n_p)
            opts.update(self.tr._ipopt_options)
            opts.update(grad_f=self._oracles["grad_ipopt"], jac_g=self._oracles["jac"],
                        hess_lag=self._oracles["hess_ipopt"], no_nlp_grad=True,
                        iteration_callback=self.ipopt_progress, **(extra or {}))
            self.nlp = ca.nlpsol("ocp_condensed_ipopt", "ipopt", problem, opts)
            return
        # fatrop takes no derivative options: its oracle's function cache, prepopulated
        # under the names it looks the functions up by, serves them
        eq = np.zeros((self.N, self.ngk), dtype=bool)
        eq[:, :self.ns] = True
        cached = [self._oracles[k] for k in ("jac", "grad_lag", "grad_fatrop", "hess_fatrop")]
        opts.update(cache={fn.name(): fn for fn in cached}, structure_detection="auto",
                    equality=eq.ravel().tolist(),
                    fatrop={"print_level": 0, "tol": self._tol, "max_iter": self._max_iter,
                            **(extra or {})})
        self.nlp = ca.nlpsol("ocp_condensed_fatrop", "fatrop", problem, opts)

    # ---- evaluation -------------------------------------------------------------------
    @staticmethod
    def _new_stats() -> dict[str, Any]:
        return {"points": 0, "newton_iterations": 0, "newton_failures": 0,
                "t_newton": 0.0, "t_derivatives": 0.0, "t_hessian": 0.0}

    def pending(self) -> bool:
        """True while the compiled stage functions are being built."""
        return any(codegen.pending(f) for f in self._fns)

    def _mapped(self) -> tuple:
        fns = tuple(codegen.compiled(f, cse=True) for f in self._fns)
        if self._mapped_from is None or any(a is not b for a, b in
                                            zip(fns, self._mapped_from, strict=True)):
            self._maps = tuple(f.map(self.N) for f in fns)
            self._mapped_from = fns
        return self._maps

    def _z(self, v: np.ndarray, y: np.ndarray) -> np.ndarray:
        W = v[:self.N * self.nvk].reshape(self.N, self.nvk)
        return np.hstack([W[:, :self.ns], y, W[:, self.ns:]])


    def _newton(self, v: np.ndarray, pars: tuple) -> np.ndarray | None:
        """y of every interval at v (None when Newton does not converge)."""
        newton = self._mapped()[0]
        y = self._y.copy()
        N, ny = self.N, self.ny
        last = np.inf
        for _ in range(NEWTON_MAX_ITER + 1):
            res, Ry = evaluate(newton, self._z(v, y).T, *pars)
            err = float(np.abs(res).max())
            if not np.isfinite(err):
                return None
            if err <= NEWTON_TOL or (err <= NEWTON_FLOOR and err > 0.5 * last):
                return y
            last = err
            Ry = Ry.T.reshape(N, ny, ny).transpose(0, 2, 1)
            try:
                y = y - np.linalg.solve(Ry, res.T[:, :, None])[:, :, 0]
            except np.linalg.LinAlgError:
                return None
            self.stats["newton_iterations"] += 1
        return None

    def point(self, v: np.ndarray, p: np.ndarray) -> dict | None:
        """The condensed NLP's values and derivatives at v (cached: the solvers ask for
        f, g and their derivatives at the same point); None where the inner Newton fails."""
        key = v.tobytes() + p.tobytes()
        if key == self._key:
            return self._cache
        t0 = time.perf_counter()
        pars = stage_parameters(self.tr.L, p)
        y = self._newton(v, pars)
        t1 = time.perf_counter()
        self.stats["t_newton"] += t1 - t0
        self._key, self._cache = key, None
        if y is None:
            self.stats["newton_failures"] += 1
            return None
        self._y = y
        N, ns, n_res, nr, nx = self.N, self.ns, self.n_res, self.nr, self.tr.L.nx
        iy, ir, D = self.iy, self.ir, self.D
        z = self._z(v, y)
        path, obj, J, gz = evaluate(self._mapped()[1], z.T, *pars)
        nzz = z.shape[1]
        path, gz = path.T, gz.T
        J = J.T.reshape(N, nzz, self.n_path).transpose(0, 2, 1)
        Ry = J[:, :n_res][:, :, iy]
        S = -np.linalg.solve(Ry, J[:, :n_res][:, :, ir])  # dy/dr (N, ny, nr)
        G = J[:, n_res:]
        J_lim = G[:, :, ir] + G[:, :, iy] @ S
        # dynamics: s_{k+1} - [sum_l D_l X_kl, U_kd]
        X0 = z[:, :nx]
        x_end = D[0] * X0 + sum(D[j] * y[:, (j - 1) * nx:j * nx] for j in range(1, len(D)))
        dx_end = np.zeros((N, ns, nr))
        dx_end[:, :nx, :nx] = D[0] * np.eye(nx)
        for j in range(1, len(D)):
            dx_end[:, :nx] += D[j] * S[:, (j - 1) * nx:j * nx]
        nu = ns - nx
        dx_end[:, nx:, nr - nu:] = np.eye(nu)
        s_next = np.vstack([v[self.nvk:N * self.nvk].reshape(N - 1, self.nvk)[:, :ns],
                            v[N * self.nvk:][None]])
        dyn = s_next - np.hstack([x_end, z[:, -nu:]])
        g = np.hstack([dyn, path[:, n_res:], y[:, self.y_rows]]).ravel()
        Jst = np.concatenate([-dx_end, J_lim, S[:, self.y_rows]], axis=1)
        vals = np.concatenate([Jst.ravel(), np.ones(N * ns)])[self._jac_order]
        rows, colind = self._jac_csc
        grad = np.zeros(self.n_var)
        grad[:N * self.nvk] = (gz[:, ir] + np.einsum("kyr,ky->kr", S, gz[:, iy])).ravel()
        self._cache = {"f": float(obj.sum()), "g": g, "jac_nz": vals, "grad": grad,
                       "jac": scipy.sparse.csc_matrix((vals, rows, colind),
                                                      shape=(self.n_g, self.n_var)),
                       "z": z, "J": J, "S": S, "gz": gz, "pars": pars}
        self.stats["points"] += 1
        self.stats["t_derivatives"] += time.perf_counter() - t1
        return self._cache

    def hessian(self, pt: dict, lam_f: float, lam_g: np.ndarray) -> np.ndarray:
        """The reduced Lagrangian's Hessian's nonzeros (full or upper triangle, the
        solver's) at the point ``pt`` of :meth:`point` (the module docstring)."""
        t0 = time.perf_counter()
        N, ns, n_res, nx = self.N, self.ns, self.n_res, self.tr.L.nx
        iy, ir, D = self.iy, self.ir, self.D
        lam = lam_g.reshape(N, self.ngk)
        l_dyn, l_lim, l_y = lam[:, :nx], lam[:, ns:ns + self.n_lim], lam[:, ns + self.n_lim:]
        J, S, gz = pt["J"], pt["S"], pt["gz"]
        gy = lam_f * gz[:, iy] + np.einsum("kiy,ki->ky", J[:, n_res:][:, :, iy], l_lim)
        for j in range(1, len(D)):
            gy[:, (j - 1) * nx:j * nx] -= D[j] * l_dyn
        gy[:, self.y_rows] += l_y
        Ry = J[:, :n_res][:, :, iy]
        lam_R = -np.linalg.solve(Ry.transpose(0, 2, 1), gy[:, :, None])[:, :, 0]
        nzz = pt["z"].shape[1]
        Hz = evaluate(self._mapped()[2], pt["z"].T, *pt["pars"],
                      np.hstack([lam_R, l_lim]).T, lam_f)[0]
        Hz = Hz.T.reshape(N, nzz, nzz)
        Zm = np.zeros((N, nzz, self.nr))
        Zm[:, ir, np.arange(self.nr)] = 1.0
        Zm[:, iy, :] = S
        Hr = Zm.transpose(0, 2, 1) @ Hz @ Zm
        if self.solver_name == "ipopt":
            out = Hr[self._triu][self.sp_hess_triu_order]
        else:
            out = Hr.ravel()[self.sp_hess_order]
        self.stats["t_hessian"] += time.perf_counter() - t0
        return out

    # ---- the interval form's vectors and bounds ---------------------------------------
    def from_intervals(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(v, y) of the interval form's V."""
        L, N = self.tr.L, self.N
        X, Z, U, XN = L.split(V)
        u_last = U[:, -1, :]
        up = np.vstack([np.zeros((1, L.nu)), u_last[:-1]])
        v = np.concatenate([np.hstack([X[:, 0], up, U.reshape(N, -1)]).ravel(), XN,
                            u_last[-1]])
        return v, self._y_of(X, Z)

    def _y_of(self, X: np.ndarray, Z: np.ndarray) -> np.ndarray:
        return np.hstack([X[:, 1:].reshape(self.N, -1), Z.reshape(self.N, -1)])

    def to_intervals(self, v: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The interval form's V of (v, y)."""
        L, N, ns, nx = self.tr.L, self.N, self.ns, self.tr.L.nx
        W = v[:N * self.nvk].reshape(N, self.nvk)
        X = np.concatenate([W[:, None, :nx], y[:, :L.d * nx].reshape(N, L.d, nx)], axis=1)
        Z = y[:, L.d * nx:].reshape(N, L.d, L.nz)
        U = W[:, ns:].reshape(N, L.d, L.nu)
        return L.join(X, Z, U, v[N * self.nvk:N * self.nvk + nx])

    def bounds(self, bounds: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
        """lbv, ubv, lbg, ubg of the condensed NLP from the interval form's (the same
        limits and rest conditions; u_{-1,d} = u(t0) is fixed in stage 0, u_{N-1,d} by
        the last stage state)."""
        lbx, ubx, lbg, ubg = bounds
        L, N, nu = self.tr.L, self.N, self.tr.L.nu
        out_v = []
        ylo, yhi = (self._y_of(*L.split(b)[:2]) for b in (lbx, ubx))
        bounded = np.isfinite(ylo).any(axis=0) | np.isfinite(yhi).any(axis=0)
        if self._last_tau_is_end:  # the end point's bounds are the next start's
            bounded[(L.d - 1) * L.nx:L.d * L.nx] = False
        y_rows = np.flatnonzero(bounded)
        for b, free in ((lbx, -np.inf), (ubx, np.inf)):
            v, _ = self.from_intervals(b)
            S = v[:N * self.nvk].reshape(N, self.nvk)
            S[1:, L.nx:self.ns] = free
            S[0, L.nx:self.ns] = 0.0
            v[N * self.nvk + L.nx:] = L.split(b)[2][-1, -1]  # u_{N-1,d}'s bound
            S[-1, -nu:] = free
            out_v.append(v)
        if not self._layout_built or not np.array_equal(y_rows, self.y_rows):
            self._build_layout(y_rows)
        out_g = []
        for b, yb in ((lbg, ylo), (ubg, yhi)):
            out_g.append(np.hstack([np.zeros((N, self.ns)), b[self._path_rows],
                                    yb[:, y_rows]]).ravel())
        return (*out_v, *out_g)

    def solve(self, V0: np.ndarray, P: np.ndarray, bounds: tuple[np.ndarray, ...],
              extra: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """V (the interval form's vector) and the solver's stats of one solve from V0
        (``extra``: options on top of the solver's, for the benchmarks). The stats add
        ``condensed``: evaluation points, inner Newton iterations and failures, and the
        time of the inner Newton, the derivatives and the Hessians [s]."""
        lbv, ubv, lbg, ubg = self.bounds(bounds)
        if extra:
            self._make_nlp(extra)
        v0, y0 = self.from_intervals(V0)
        self._y, self._key, self._cache = y0, None, None
        self.stats = self._new_stats()
        if self.solver_name == "ipopt":
            self.ipopt_progress.start(lbg, ubg)
        sol = self.nlp(x0=np.clip(v0, lbv, ubv), p=P, lbx=lbv, ubx=ubv, lbg=lbg, ubg=ubg)
        stats = dict(self.nlp.stats())
        v = np.array(sol["x"]).ravel()
        pt = self.point(v, np.asarray(P, dtype=float))
        y = self._y if pt is not None else np.full_like(y0, np.nan)
        stats["condensed"] = dict(self.stats)
        if extra:
            self._make_nlp()
        return self.to_intervals(v, y), stats


@functools.lru_cache(maxsize=8)
def condensed_transcription(tr: OcpTranscription, solver: str, tol: float, max_iter: int
                            ) -> CondensedTranscription:
    """The cached :class:`CondensedTranscription` of ``tr``."""
    return CondensedTranscription(tr, solver, tol, max_iter)
