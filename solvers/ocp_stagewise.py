"""The OCP of method ``optimal`` in stage-wise form, for fatrop (and IPOPT and CasADi's
``sqpmethod`` with a QP solver on the same NLP; benchmark routes).

The transcription of ``solvers/ocp_transcription.py`` couples neighbouring intervals
beyond continuity: the rate term sum |du|^2 / dt and the drives' voltage rows take the
previous interval's last control point (and its velocity) into interval k's first
segment. A structure-exploiting interior-point method for optimal control (fatrop, a
Riccati recursion over the stages) needs every row to depend on one stage and the
dynamics to link a stage only with the next. So each interval k becomes a stage with

    state    s_k = [X_k0, u_{k-1,d}]   (the interval's start state and the previous
                                        interval's last current; u_{-1,d} = u(t0) = 0)
    controls c_k = [X_k1..X_kd, Z_k, U_k]
    dynamics s_{k+1} = [sum_l D_l X_kl, U_kd]

and the final stage holds s_N = [X_N, u_{N-1,d}]. Radau's last collocation point is the
interval's end, so the previous point's velocity in the voltage rows is X_k0's. At
feasible points every row and the objective equal the transcription's (the NLPs are
equivalent; ``tests/test_optimal_stagewise.py`` compares the optima).

The decision vector is Y = [s_0, c_0, s_1, c_1, .., s_{N-1}, c_{N-1}, s_N] and the rows
are [dyn_0, path_0, dyn_1, path_1, ..]: the order fatrop's ``structure_detection: auto``
reads the stages from (each stage's dynamics rows first, then its path rows: the
collocation residuals, c(q) = 0 and the limit rows). The NLP's derivatives are assembled
from one compiled stage function ``map``-ped over the stages (the dynamics are linear,
so they add a constant Jacobian and nothing to the Hessian), as
``solvers/ocp_derivatives.py`` does for the interval form.

``sqpmethod`` takes the same stage derivatives with the stage blocks of the Lagrangian
Hessian made positive definite (:class:`StageConvexHessian`); the order of Y and of the
rows is also hpipm's OCP form (:meth:`StagewiseTranscription.qp_options`).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import casadi as ca
import numpy as np

from flexinv.solvers import codegen
from flexinv.solvers.ocp_transcription import IpoptProgress, OcpTranscription

#: QP solvers of CasADi's ``sqpmethod`` (the stage derivatives' Lagrangian Hessian, by
#: default made convex per stage) on the stage-wise NLP, a benchmark route
#: (``benchmarks/optimal_fast.py``): solver ``"sqpmethod-<qp>"``
SQP_QP_SOLVERS = ("hpipm", "proxqp", "highs", "qpoases", "daqp", "osqp", "qrqp")
#: NLP solvers of the stage-wise NLP
STAGEWISE_SOLVERS = ("fatrop", "ipopt") + tuple(f"sqpmethod-{qp}" for qp in SQP_QP_SOLVERS)


def _embed(block: ca.MX, sp_block: ca.Sparsity, n: int, row0: int, row_step: int,
           col_step: int, rows: int, cols: int) -> ca.MX:
    """The mapped output ``block`` (n blocks side by side, each of sparsity ``sp_block``) as
    a (rows, cols) matrix with block k at rows row0 + k row_step, columns k col_step.
    The blocks occupy increasing disjoint columns, so their nonzeros, block after block,
    are already in the matrix's column-major order."""
    r, c = sp_block.get_triplet()
    r, c = np.asarray(r), np.asarray(c)
    k = np.repeat(np.arange(n), len(r))
    sp = ca.Sparsity.triplet(rows, cols, (np.tile(r, n) + row0 + k * row_step).tolist(),
                             (np.tile(c, n) + k * col_step).tolist())
    return ca.MX(sp, block.nz[:])


def check_stage_form(tr: OcpTranscription, solver: str, solvers: tuple[str, ...], form: str
                     ) -> None:
    """Raise ValueError when ``solver`` is not one of ``solvers`` or ``tr`` has a tube (its
    rows are not in the stage form); ``form`` names the NLP in the message."""
    if solver not in solvers:
        raise ValueError(f"solver must be one of {solvers}, got {solver!r}")
    if tr.tube_rows:
        raise ValueError(f"the {form} NLP has no tube rows; use the interval form")


def stage_function(tr: OcpTranscription) -> tuple[ca.Function, int]:
    """Stage k of the stage-wise NLP (the module docstring) in SX and the number of its
    collocation residual rows (the first rows of its path rows).

    Returns
    -------
    stage : casadi.Function
        (s (n_x + n_u,), c (n_w - n_x,), h [s], r_d at the collocation points (n_r, d) [m],
        W, rho, sigma) -> [path rows (collocation residuals, c(q) = 0, the gap, the limit
        rows), the stage's objective W track + rho effort + sigma rate].
    n_res : int
    """
    L, model = tr.L, tr.fm.model
    nx, nu, nr, d = L.nx, L.nu, L.nr, L.d
    a0, a1 = (d + 1) * nx, (d + 1) * nx + d * L.nz
    s, c = ca.SX.sym("s", nx + nu), ca.SX.sym("c", L.nw - nx)
    h, rd = ca.SX.sym("h"), ca.SX.sym("rd", nr, d)
    wt, rho, sigma = ca.SX.sym("W"), ca.SX.sym("rho"), ca.SX.sym("sigma")
    w = ca.vertcat(s[:nx], c)
    up = s[nx:]
    res, track, effort, _, _ = tr.interval(w, h, rd)
    U = ca.reshape(w[a1:], nu, d)
    dU = ca.horzcat(U[:, 0] - up, U[:, 1:] - U[:, :-1])
    dt = h * ca.DM(tr.dtau).T
    rate = ca.sum2(ca.sum1(dU ** 2) / dt)
    parts = [res]
    if tr.gap_rows:
        Xc = ca.reshape(w[nx:a0], nx, d)
        parts.append(ca.vec(Xc[tr.gap_x[0], :] - Xc[tr.gap_x[1], :]))
    if tr.gap_x:
        lim = tr._limit_rows(model, w, U, dU, dt, list(tr.gap_x), u_first=up)
        parts += [ca.vec(x) for x in lim]
    obj = wt * track + rho * effort + sigma * rate
    stage = ca.Function("ocp_stage", [s, c, h, rd, wt, rho, sigma],
                        [ca.vertcat(*parts), obj])
    return stage, int(res.numel())


def stage_parameters(L, P: np.ndarray) -> tuple:
    """The parameters of :func:`stage_function` mapped over the N stages, from the
    transcription's P (``OcpTranscription.parameters``; layout ``L``): the interval
    lengths h (1, N), r_d at the collocation points (n_r, d N) and the weights W, rho,
    sigma."""
    N = L.N
    rd = P[N:N + L.nr * L.d * N].reshape(L.d * N, L.nr).T
    return (P[:N].reshape(1, N), rd) + tuple(float(x) for x in P[-3:])


def stage_path_rows(tr: OcpTranscription, n_res: int) -> np.ndarray:
    """(N, rows per stage): for each stage's path row (``stage_function``'s, with ``n_res``
    residual rows) its row in the interval form's g (the same constraint)."""
    N = tr.N
    blocks = [(0, n_res * N, 1)]  # (offset in the interval form's g, rows, parts)
    off = tr.n_eq
    for rows, parts in ((tr.gap_rows, 1), (tr.voltage_rows, 2), (tr.hold_stroke_rows, 1),
                        (tr.hold_gap_rows, 1), (tr.velocity_rows, 1)):
        blocks.append((off, rows, parts))
        off += rows
    per_stage = []
    for off, rows, parts in blocks:
        if not rows:
            continue
        m = rows // (parts * N)
        idx = off + np.arange(rows).reshape(parts, N, m).transpose(1, 0, 2)
        per_stage.append(idx.reshape(N, parts * m))
    return np.hstack(per_stage)


def stage_dynamics(L, col) -> np.ndarray:
    """A (n_s, n_s + n_c) of the stage dynamics s_{k+1} = A [s_k; c_k] (layout ``L``,
    collocation ``col``): the end state sum_l D_l X_kl of the collocation polynomial and
    the stage's last current."""
    nx, nu, d = L.nx, L.nu, L.d
    ns, nz = nx + nu, L.nw + nu
    A = np.zeros((ns, nz))
    for lidx in range(d + 1):
        col0 = 0 if lidx == 0 else ns + (lidx - 1) * nx
        A[:nx, col0:col0 + nx] += float(col.D[lidx]) * np.eye(nx)
    A[nx:, nz - nu:] = np.eye(nu)
    return A


def to_stages(L, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stages [s_k, c_k] (N, n_w + n_u) and s_N of the interval form's V (layout
    ``L``; the previous interval's last current as state, u_{-1,d} = 0)."""
    N, nx, nu, nw = L.N, L.nx, L.nu, L.nw
    W = V[:N * nw].reshape(N, nw)
    up = np.vstack([np.zeros((1, nu)), W[:, nw - nu:]])
    return np.hstack([W[:, :nx], up[:N], W[:, nx:]]), np.concatenate([V[N * nw:], up[N]])


def from_stages(L, St: np.ndarray, sN: np.ndarray) -> np.ndarray:
    """The interval form's V of the stages St (N, n_w + n_u) and s_N (``to_stages``)."""
    nx = L.nx
    W = np.hstack([St[:, :nx], St[:, nx + L.nu:]])
    return np.concatenate([W.ravel(), sN[:nx]])


class StageConvexHessian(ca.Callback):
    """sqpmethod's Lagrangian Hessian of the stage-wise NLP with each stage's block made
    positive definite: its eigenvalues below ``margin`` clipped to ``margin``
    (``"eigen-clip"``) or reflected (``"eigen-reflect"``: |lambda|, at least ``margin``).

    The Hessian is indefinite on this NLP: at IPOPT's optimum on 20 intervals, with its
    multipliers, every stage block has negative eigenvalues (down to -1.2e3; the largest
    are 3e5), also on the null space of the stage's equality rows, and the QP solvers
    here (hpipm, proxqp, HiGHS, DAQP) assume convex QPs. CasADi's own
    ``convexify_strategy`` does the same per block of the Hessian's sparsity, but its
    eigenvalue iteration fails on these blocks (at the warm start: rows that are
    structurally but not numerically nonzero), so numpy's batched ``eigh`` does it. The
    output's sparsity is one dense block per stage (hpipm's Q, S, R), none for s_N.

    Parameters
    ----------
    sw : StagewiseTranscription
        Its ``hess_blocks`` (the stage Hessians side by side).
    strategy : {"eigen-clip", "eigen-reflect"}
    margin : float
        The least eigenvalue of each block.
    """

    def __init__(self, sw: StagewiseTranscription, strategy: str, margin: float):
        ca.Callback.__init__(self)
        if strategy not in ("eigen-clip", "eigen-reflect"):
            raise ValueError(f"strategy must be 'eigen-clip' or 'eigen-reflect', got "
                             f"{strategy!r}")
        self._blocks, self._n, self._N = sw.hess_blocks, sw.nst, sw.N
        self._reflect, self._margin = strategy == "eigen-reflect", float(margin)
        self._sp_in = [sw.hess_blocks.sparsity_in(i) for i in range(4)]
        self._sp_out = ca.diagcat(*([ca.Sparsity.dense(sw.nst, sw.nst)] * sw.N
                                    + [ca.Sparsity(sw.ns, sw.ns)]))
        self.construct("nlp_hess_l_convex", {})

    def get_n_in(self) -> int:
        return 4

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ("x", "p", "lam_f", "lam_g")[i]

    def get_name_out(self, i: int) -> str:
        return "hess_gamma_x_x"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self._sp_in[i]

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return self._sp_out

    def eval(self, arg: list) -> list:
        n, N = self._n, self._N
        B = np.array(self._blocks(*arg)).reshape(n, N, n).transpose(1, 0, 2)
        lam, V = np.linalg.eigh(B)
        lam = np.maximum(np.abs(lam) if self._reflect else lam, self._margin)
        Bc = np.einsum("kij,kj,klj->kil", V, lam, V)
        # each block column-major (symmetric: its rows are its columns), block after block
        return [ca.DM(self._sp_out, Bc.ravel())]


class StagewiseTranscription:
    """The stage-wise NLP of one :class:`~flexinv.solvers.ocp_transcription.OcpTranscription`
    (see the module docstring), with its solver.

    Parameters
    ----------
    tr : OcpTranscription
        The interval form (no tube): its interval function, limit rows and layout.
    solver : str
        One of :data:`STAGEWISE_SOLVERS`: "fatrop", "ipopt" or "sqpmethod-<qp>" (CasADi's
        sqpmethod with QP solver <qp> of :data:`SQP_QP_SOLVERS`).
    tol, max_iter
        fatrop's tolerance and iteration limit (``OptimalOptions``'), sqpmethod's (its
        ``tol_pr`` and ``tol_du``: unscaled, the largest violation of a bound and the
        largest entry of the Lagrangian's gradient); IPOPT takes the interval form's
        options (``tr``'s).
    """

    def __init__(self, tr: OcpTranscription, solver: str, tol: float, max_iter: int):
        check_stage_form(tr, solver, STAGEWISE_SOLVERS, "stage-wise")
        t_build = time.perf_counter()
        self.tr, self.solver_name = tr, solver
        L, col = tr.L, tr.col
        N, d, nx, nu, nr = L.N, L.d, L.nx, L.nu, L.nr
        self.N = N
        ns, nc = nx + nu, L.nw - nx  # stage state, stage controls
        self.ns, self.nc, self.nst = ns, nc, ns + nc
        self.n_var = N * self.nst + ns

        # ---- one stage in SX: its path rows and its part of the objective
        self.stage, self.n_res = stage_function(tr)
        ins = self.stage.sx_in()
        s, c = ins[0], ins[1]
        path, obj = self.stage(*ins)
        self.n_path = npath = path.numel()
        z = ca.vertcat(s, c)
        lam = ca.SX.sym("lam", npath)
        lam_f = ca.SX.sym("lam_f")
        lag = lam_f * obj + ca.dot(lam, path)
        hess = ca.hessian(lag, z)[0]
        # fatrop and sqpmethod take the full Hessian, IPOPT its upper triangle
        full = solver != "ipopt"
        self._fns = (
            ca.Function("ocp_stage_jac", ins, [ca.jacobian(path, z)]),
            ca.Function("ocp_stage_grad", ins, [ca.gradient(obj, z)]),
            ca.Function("ocp_stage_hess", ins + [lam, lam_f], [hess if full else ca.triu(hess)]),
        )

        # ---- the NLP in MX
        Y = ca.MX.sym("Y", self.n_var)
        n_p = N + nr * d * N + 3
        P = ca.MX.sym("P", n_p)
        S = ca.reshape(Y[:N * self.nst], self.nst, N)
        Ss, Sc, sN = S[:ns, :], S[ns:, :], Y[N * self.nst:]
        hrow = ca.reshape(P[:N], 1, N)
        RDm = ca.reshape(P[N:N + nr * d * N], nr, d * N)
        wts = [P[n_p - 3], P[n_p - 2], P[n_p - 1]]
        self._sym = (Y, P, Ss, Sc, hrow, RDm, wts)
        path_m, obj_m = self.stage.map(N)(Ss, Sc, hrow, RDm, *wts)
        s_next = ca.horzcat(Ss[:, 1:], sN) if N > 1 else sN
        dyn = s_next - ca.sparsify(ca.DM(stage_dynamics(L, col))) @ S
        g = ca.vec(ca.vertcat(dyn, path_m))
        f = ca.sum2(obj_m)
        self.problem = {"x": Y, "p": P, "f": f, "g": g}
        self.n_g = g.numel()
        eq = np.zeros((N, ns + npath), dtype=bool)
        eq[:, :ns + self.n_res] = True
        #: per row of g: an equality (the dynamics, the collocation residuals, c(q) = 0)
        self.equality = eq.ravel()
        self.g_fn = ca.Function("ocp_stagewise_g", [Y, P], [g])
        self.f_fn = ca.Function("ocp_stagewise_f", [Y, P], [f])
        self._dyn = dyn
        self.jac_g, self.grad_f, self.hess_lag = self._build(*self._fns)
        self.compiled = not self.pending()
        self.tol, self.max_iter = tol, max_iter
        self._convex_hessians: dict[tuple, StageConvexHessian] = {}
        if solver != "fatrop":  # fatrop calls no iteration callback
            self.ipopt_progress = IpoptProgress(self.n_var, self.n_g, n_p)
        self.nlp = self.make_nlp()
        self.time_build = time.perf_counter() - t_build

    # ---- derivatives ----------------------------------------------------------------
    def pending(self) -> bool:
        """True while the compiled stage functions are being built."""
        return any(codegen.pending(f) for f in self._fns)

    def refresh(self) -> None:
        """Rebuild the solver once the compiled stage functions are ready."""
        if not self.compiled and not self.pending():
            self.jac_g, self.grad_f, self.hess_lag = self._build(*self._fns)
            self.compiled = True
            self.nlp = self.make_nlp()

    def _build(self, jac_k: ca.Function, grad_k: ca.Function, hess_k: ca.Function
               ) -> tuple[ca.Function, ...]:
        Y, P, Ss, Sc, hrow, RDm, wts = self._sym
        N, ns, nst, npath = self.N, self.ns, self.nst, self.n_path
        n_g, n_v = self.n_g, self.n_var
        jk, gk, hk = (codegen.compiled(fn) for fn in (jac_k, grad_k, hess_k))
        args = (Ss, Sc, hrow, RDm, *wts)
        # ---- Jacobian: the dynamics' (linear in Y) plus the stages' path rows
        g = self.problem["g"]
        J_dyn = ca.jacobian(ca.vec(ca.vertcat(self._dyn, ca.MX(npath, N))), Y)
        J_dyn = ca.evalf(ca.substitute(J_dyn, Y, ca.DM.zeros(n_v)))
        Jk = jk.map(N)(*args)
        J = _embed(Jk, jk.sparsity_out(0), N, ns, ns + npath, nst, n_g, n_v) + J_dyn
        jac_g = ca.Function("nlp_jac_g", [Y, P], [g, J], ["x", "p"], ["g", "jac_g_x"])
        # ---- gradient of the objective
        G = ca.vertcat(ca.vec(gk.map(N)(*args)), ca.MX.zeros(ns, 1))
        # ---- Hessian of the Lagrangian (the dynamics are linear: the stages' alone)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_g)
        lam_path = ca.reshape(lam_g, ns + npath, N)[ns:, :]
        Hk = hk.map(N)(*args, lam_path, lam_f)
        H = _embed(Hk, hk.sparsity_out(0), N, 0, nst, nst, n_v, n_v)
        if self.solver_name.startswith("sqpmethod-"):
            #: the stage Hessians side by side, dense (nst, N nst): StageConvexHessian's
            self.hess_blocks = ca.Function("nlp_hess_blocks", [Y, P, lam_f, lam_g],
                                           [ca.densify(Hk)])
        if self.solver_name == "fatrop":
            # fatrop's signatures: grad_f -> grad f; hess_lag -> [grad of the Lagrangian,
            # its Hessian]
            grad_f = ca.Function("nlp_grad_f", [Y, P], [G], ["x", "p"], ["grad_f_x"])
            hess_lag = ca.Function("nlp_hess_l", [Y, P, lam_f, lam_g],
                                   [lam_f * G + ca.mtimes(J.T, lam_g), H],
                                   ["x", "p", "lam_f", "lam_g"],
                                   ["grad_gamma_x", "hess_gamma_x_x"])
        else:  # IPOPT's signatures (sqpmethod's jac_fg joins grad_f and jac_g: make_nlp)
            grad_f = ca.Function("nlp_grad_f", [Y, P], [self.problem["f"], G], ["x", "p"],
                                 ["f", "grad_f_x"])
            hess_lag = ca.Function("nlp_hess_l", [Y, P, lam_f, lam_g], [H],
                                   ["x", "p", "lam_f", "lam_g"],
                                   ["triu_hess_gamma_x_x" if self.solver_name == "ipopt"
                                    else "hess_gamma_x_x"])
        return jac_g, grad_f, hess_lag

    def make_nlp(self, extra: dict[str, Any] | None = None) -> ca.Function:
        """The solver (``nlpsol``) with the stage derivatives; ``extra``: fatrop's options
        (its ``fatrop`` dictionary), IPOPT's (``ipopt.*``) or sqpmethod's (:meth:`_make_sqp`)
        on top of the defaults."""
        extra = dict(extra or {})
        fns = {"grad_f": self.grad_f, "jac_g": self.jac_g, "hess_lag": self.hess_lag}
        opts: dict[str, Any] = {"print_time": False, "error_on_fail": False}
        if self.solver_name == "fatrop":
            # fatrop takes no derivative options: its oracle's function cache, prepopulated
            # under the names it looks the functions up by, serves them
            opts.update(cache={fn.name(): fn for fn in fns.values()},
                        structure_detection="auto", equality=self.equality.tolist(),
                        fatrop={"print_level": 0, "tol": self.tol,
                                "max_iter": self.max_iter, **extra})
            return ca.nlpsol("ocp_fatrop", "fatrop", self.problem, opts)
        if self.solver_name.startswith("sqpmethod-"):
            return self._make_sqp(extra)
        # the interval form's IPOPT options (linear solver, ordering, tolerances), with
        # this NLP's derivatives and an iteration callback of its sizes
        opts = {**self.tr._ipopt_options, **fns,
                "iteration_callback": self.ipopt_progress, **extra}
        return ca.nlpsol("ocp_stagewise_ipopt", "ipopt", self.problem, opts)

    def qp_options(self, qp: str) -> dict[str, Any]:
        """sqpmethod's options of its QP solver ``qp`` on this NLP, no printing.

        hpipm: the stage dimensions (the order of Y and of the rows is its OCP form: each
        stage's dynamics rows, then its path rows; the last stage has none) and infinite
        bounds as 1e4 (its default 1e8 on the free unknowns stalls its interior point: on
        20 intervals a clipped QP stops unsolved at its least step after 876 iterations,
        with 1e4 it is solved in 11).
        proxqp: its sparse backend. qpOASES: its sparse matrices (its Schur-complement
        mode needs HSL's MA27, which this CasADi lacks; its factorizations stay dense).
        """
        N, ns, nc = self.N, self.ns, self.nc
        return {
            "hpipm": {"N": N, "nx": [ns] * (N + 1), "nu": [nc] * N + [0],
                      "ng": [self.n_path] * N + [0], "inf": 1e4},
            "proxqp": {"proxqp": {"backend": "sparse"}},
            "highs": {"highs": {"output_flag": False}},
            "qpoases": {"sparse": True, "printLevel": "none"},
            "osqp": {"osqp": {"verbose": False}},
            "qrqp": {"print_iter": False, "print_header": False},
        }.get(qp, {})

    def _make_sqp(self, extra: dict[str, Any]) -> ca.Function:
        """CasADi's sqpmethod with the Hessian of the stage derivatives; ``extra`` on top of
        its defaults here (``qpsol_options`` on top of :meth:`qp_options`;
        ``convexify_strategy`` "eigen-clip" (the default), "eigen-reflect" or "none" (the
        exact Hessian) and ``convexify_margin`` (1e-7) are :class:`StageConvexHessian`'s,
        not CasADi's)."""
        qp = self.solver_name.split("-", 1)[1]
        strategy = extra.pop("convexify_strategy", "eigen-clip")
        margin = float(extra.pop("convexify_margin", 1e-7))
        if strategy == "none":
            hess_lag = self.hess_lag
        else:
            # CasADi does not keep a Python callback alive: this object does, one per form
            # (the compiled or not) of the derivatives
            key = (strategy, margin, self.compiled)
            if key not in self._convex_hessians:
                self._convex_hessians[key] = StageConvexHessian(self, strategy, margin)
            hess_lag = self._convex_hessians[key]
        Y, P = self.problem["x"], self.problem["p"]
        f, G = self.grad_f(Y, P)
        g, J = self.jac_g(Y, P)
        jac_fg = ca.Function("nlp_jac_fg", [Y, P], [f, G, g, J], ["x", "p"],
                             ["f", "grad_f_x", "g", "jac_g_x"])
        opts: dict[str, Any] = {
            "print_time": False, "error_on_fail": False, "hessian_approximation": "exact",
            "jac_fg": jac_fg, "hess_lag": hess_lag,
            "iteration_callback": self.ipopt_progress, "max_iter": self.max_iter,
            "tol_pr": self.tol, "tol_du": self.tol, "print_header": False,
            "print_iteration": False, "print_status": False, "qpsol": qp}
        qp_opts = {**self.qp_options(qp), **extra.pop("qpsol_options", {})}
        opts.update(qpsol_options={"error_on_fail": False, **qp_opts}, **extra)
        return ca.nlpsol("ocp_sqpmethod", "sqpmethod", self.problem, opts)

    # ---- the interval form's vectors in the stage-wise order ---------------------------
    def from_intervals(self, V: np.ndarray) -> np.ndarray:
        """Y of the interval form's V (the previous interval's last current as state)."""
        St, sN = to_stages(self.tr.L, V)
        return np.concatenate([St.ravel(), sN])

    def to_intervals(self, Y: np.ndarray) -> np.ndarray:
        """V of the interval form from Y."""
        N = self.N
        return from_stages(self.tr.L, Y[:N * self.nst].reshape(N, self.nst),
                           Y[N * self.nst:])

    def bounds(self, bounds: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
        """lbx, ubx, lbg, ubg of the stage-wise NLP from the interval form's (the same
        limits and rest conditions; the previous current is fixed at 0 in stage 0 and
        free elsewhere, the dynamics carry it)."""
        lbx, ubx, lbg, ubg = bounds
        tr, N, ns = self.tr, self.N, self.ns
        out = []
        for v, fill in ((lbx, -np.inf), (ubx, np.inf)):
            y = self.from_intervals(v)
            St = y[:N * self.nst].reshape(N, self.nst)
            St[1:, tr.L.nx:ns] = fill
            St[0, tr.L.nx:ns] = 0.0
            y[N * self.nst + tr.L.nx:] = fill
            out.append(y)
        perm = self.path_rows()
        for v in (lbg, ubg):
            G = np.zeros((N, ns + self.n_path))
            G[:, ns:] = v[perm].reshape(N, self.n_path)
            out.append(G.ravel())
        return tuple(out)

    @functools.cached_property
    def _path_perm(self) -> np.ndarray:
        return stage_path_rows(self.tr, self.n_res)

    def path_rows(self) -> np.ndarray:
        """For each stage's path row (stage after stage), its row in the interval form's g
        (the same constraint: equal at feasible points)."""
        return self._path_perm.ravel()

    def solve(self, V0: np.ndarray, P: np.ndarray, bounds: tuple[np.ndarray, ...]
              ) -> tuple[np.ndarray, dict]:
        """V (the interval form's vector) and the solver's stats of one solve from V0."""
        self.refresh()
        lbx, ubx, lbg, ubg = self.bounds(bounds)
        y0 = np.clip(self.from_intervals(V0), lbx, ubx)
        if self.solver_name != "fatrop":
            self.ipopt_progress.start(lbg, ubg)
        sol = self.nlp(x0=y0, p=P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        return self.to_intervals(np.array(sol["x"]).ravel()), self.nlp.stats()


@functools.lru_cache(maxsize=8)
def stagewise_transcription(tr: OcpTranscription, solver: str, tol: float, max_iter: int
                            ) -> StagewiseTranscription:
    """The cached :class:`StagewiseTranscription` of ``tr``."""
    return StagewiseTranscription(tr, solver, tol, max_iter)
