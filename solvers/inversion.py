"""Model inversion with servo constraints: the methods of Table 1 behind one entry point.

* ``rigid`` (:func:`solve_rigid`): the equivalent rigid model, inverse kinematics by root
  finding with continuation, velocities by Eq. 7, inputs by Eq. 24 with v = r_d''.
* ``redefined`` (:func:`solve_redefined`): the redefined output r_re(q; w), the causal IVP
  in chain coordinates by QR (Eq. 21), refused when its zero dynamics is unstable.
* ``exact`` (:func:`flexinv.solvers.stable_inversion.solve_stable_inversion`): the exact
  end-effector, stable inversion as a two-point BVP by collocation.
* ``optimal`` (:func:`flexinv.solvers.optimal_inversion.solve_optimal_inversion`): the
  closest feasible feedforward under the model's limits, a CasADi OCP on the collocation
  grid (IPOPT or SQP with OSQP).

All return one :class:`~flexinv.solvers.result.InversionResult` on the sample grid, in the
task model's chain coordinates. :data:`METHODS` is the one lookup table.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import compiled, evaluate
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.model import Model
from flexinv.solvers.options import InversionOptions, InversionTask
from flexinv.solvers.result import InversionResult
from flexinv.solvers.zero_dynamics import zero_dynamics

log = logging.getLogger(__name__)

#: cond(Delta) (1-norm) above which a sample counts as near a singularity (Sect. 3.2.4).
#: On the reference rig it stays below about 450 inside the joint-angle window of the
#: limits (which is what keeps Delta well conditioned) and reaches 4.6e3 at a1 = 89 deg.
NEAR_SINGULAR_COND = 1e4
#: largest constraint residual accepted in a returned sample [m]
CONSTRAINT_TOL = 1e-10
#: auto horizon: rest margin kept before and after the motion by every method [s]
REST_MARGIN = 0.1
#: auto horizon: longest postactuation window added for a slowly decaying internal dynamics [s]
MAX_WINDOW = 5.0


@functools.lru_cache(maxsize=64)
def inverse_model(model: Model, w: float) -> InverseModel:
    """The inverse model of (model, w), built once per process and reused."""
    return InverseModel(model, w)


@functools.lru_cache(maxsize=16)
def rigid_model(model: Model) -> Model:
    return model.rigid()


@dataclass(frozen=True)
class SampledTrajectory:
    """r_d and its first two derivatives on the output grid, shapes (N,) and (N, f_o)."""

    t: np.ndarray
    rd: np.ndarray
    rd1: np.ndarray
    rd2: np.ndarray


def window_from_eigenvalues(re: np.ndarray, tail_tol: float, scale: float = 1.0) -> float:
    """Time for modes with decay rates |re| [1/s] to fall from ``scale`` to ``tail_tol`` [s]."""
    rate = float(np.min(np.abs(re))) if len(re) else math.inf
    return min(math.log(scale / tail_tol) / rate, MAX_WINDOW) if rate > 0 else MAX_WINDOW


def time_grid(task: InversionTask, pre: float = 0.0, post: float = 0.0) -> np.ndarray:
    """Sample times of the result, shape (N,): the task's horizon or the auto horizon."""
    dt = task.sample_time
    if task.horizon == "auto":
        t_a, t_b = task.trajectory.t_motion
        t0, tF = t_a - max(pre, REST_MARGIN), t_b + max(post, REST_MARGIN)
    else:
        t0, tF = (float(x) for x in task.horizon)
        if not tF > t0:
            raise FlexinvError("invalid_task", f"horizon [{t0}, {tF}] must have tF > t0",
                               "/horizon")
    n = int(math.floor((tF - t0) / dt + 1e-9)) + 1
    return t0 + dt * np.arange(n)


def sample(task: InversionTask, t: np.ndarray) -> SampledTrajectory:
    d = task.trajectory.evaluate(t, order=2)
    return SampledTrajectory(t, d[0], d[1], d[2])


def _first_bad(t: np.ndarray, bad: np.ndarray) -> float:
    return float(t[int(np.argmax(bad))])


def post_process(model: Model, inv: InverseModel, s: SampledTrajectory, q: np.ndarray,
                 qd_or_qdi: np.ndarray, formulation: str, rows: np.ndarray | None = None
                 ) -> dict:
    """Velocities (minimal form), accelerations, Eq. 24 and checks at every sample.

    Parameters
    ----------
    model : Model
        The task's model.
    inv : InverseModel
        The inverse model whose output was tracked (its model may be the rigid one).
    s : SampledTrajectory
    q : ndarray, shape (N, f_inv)
        Positions in the coordinates of ``inv.model``, on the constraint manifold.
    qd_or_qdi : ndarray, shape (N, f_inv) or (N, f_i)
        Chain velocities (``chain``: Eq. 21) or independent velocities (``minimal``:
        Eqs. 9, 22).
    rows : ndarray, optional
        The post-processing rows of the first samples, already computed (by the
        integrator's step); the rest are computed here.

    Returns
    -------
    dict with qd, qdd, u, lam (arrays (N, .)), cond (N,), residual (N,), r (N, f_o).

    Raises
    ------
    FlexinvError
        ``near_singularity`` naming the first time where cond(Delta) exceeds
        :data:`NEAR_SINGULAR_COND`.
    """
    n = q.shape[0]
    nq, nc, nu, nr = inv.model.n_q, inv.model.n_c, inv.model.n_u, inv.model.n_r
    name = "post_chain" if formulation == "chain" else "post_minimal"
    k0 = 0 if rows is None else rows.shape[0]
    rest = evaluate(inv.mapped(name, n - k0), q[k0:].T, qd_or_qdi[k0:].T, s.rd[k0:].T,
                    s.rd1[k0:].T, s.rd2[k0:].T)[0].T
    out = rest if rows is None else np.vstack([rows, rest])
    k = 0
    sig: dict[str, np.ndarray] = {}
    if formulation == "chain":
        sig["qd"] = qd_or_qdi
    else:
        sig["qd"], k = out[:, :nq], nq
    for key, width in (("qdd", nq), ("lam", nc), ("u", nu), ("cond", 1), ("residual", 1),
                       ("r", nr)):
        sig[key] = out[:, k:k + width]
        k += width
    sig["cond"] = sig["cond"][:, 0]
    sig["residual"] = sig["residual"][:, 0]
    cond = sig["cond"]
    bad = ~np.isfinite(cond) | (cond > NEAR_SINGULAR_COND)
    if bad.any():
        kb = int(np.argmax(bad))
        raise FlexinvError("near_singularity",
                           f"extended decoupling matrix Delta is near singular at t = "
                           f"{s.t[kb]:.4f} s (cond {cond[kb]:.3g}), q = "
                           f"{np.round(q[kb], 6).tolist()}",
                           "/trajectory", {"time": float(s.t[kb]), "cond": float(cond[kb])})
    return sig


def condition_number(A: np.ndarray) -> np.ndarray:
    """1-norm condition numbers of a stack of square matrices, shape (N, m, m) -> (N,).

    Inf where a matrix is singular. Cheaper than the 2-norm (SVD) by a factor of about ten
    and within a factor m of it, which is all a singularity threshold needs.
    """
    with np.errstate(all="ignore"):
        try:
            inv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return np.array([np.linalg.cond(a, 1) for a in A])
    return np.abs(A).sum(axis=1).max(axis=1) * np.abs(inv).sum(axis=1).max(axis=1)


def limit_margins(model: Model, q: np.ndarray, u: np.ndarray, t: np.ndarray) -> dict:
    """Smallest distance to each operating limit over the result (negative: violated).

    Returns a dict limit -> {"margin": value, "time": t at the closest approach}.
    """
    lim = model.limits
    out: dict[str, dict] = {}

    def note(name: str, margins: np.ndarray) -> None:
        k = int(np.argmin(margins))
        out[name] = {"margin": float(margins[k]), "time": float(t[k])}

    if "current" in lim:
        note("current", lim["current"] - np.abs(u).max(axis=1))
    act = q[:, model.actuated]
    if "stroke" in lim:
        lo, hi = lim["stroke"]
        note("stroke", np.minimum(act - lo, hi - act).min(axis=1))
    if "min_gap" in lim and len(model.actuated) == 2:
        note("min_gap", act[:, 0] - act[:, 1] - lim["min_gap"])
    for name in ("a1", "a2"):
        if name in lim and name in model.q_names:
            lo, hi = lim[name]
            x = q[:, model.q_names.index(name)]
            note(name, np.minimum(x - lo, hi - x))
    return out


def make_result(method: str, model: Model, s: SampledTrajectory, q: np.ndarray,
                qd: np.ndarray, qdd: np.ndarray, sig: dict, diagnostics: dict,
                success: bool = True, status: int = 0, message: str = "converged"
                ) -> InversionResult:
    n = q.shape[0]
    r = sig["r"]
    margins = limit_margins(model, q, sig["u"], s.t)
    diagnostics = {
        "method": method,
        "cond_delta_max": float(sig["cond"].max()),
        "constraint_residual_max": float(sig["residual"].max(initial=0.0)),
        "tracking_error_exact_max": float(np.abs(r - s.rd).max(initial=0.0)),
        "limit_margins": margins,
        "n_samples": int(n),
        **diagnostics,
    }
    lam_names = [f"lambda{k + 1}" for k in range(model.n_c)]
    return InversionResult(
        success=success, status=status, message=message, method=method, t=s.t, q=q, qd=qd,
        qdd=qdd, u=sig["u"], lam=sig["lam"], r=r, r_desired=s.rd,
        names={"q": model.q_names, "u": model.u_names, "r": model.r_names,
               "actuated": [model.q_names[k] for k in model.actuated], "lambda": lam_names},
        diagnostics=diagnostics)


@functools.lru_cache(maxsize=64)
def _continuation(inv: InverseModel, n: int) -> ca.Function:
    return inv.fast("newton_steps").mapaccum("continuation", n)


def continuation_poses(inv: InverseModel, q_start: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Dependent coordinates along a path by Newton with continuation, shape (N, f_d).

    Each sample starts from the previous solution (``mapaccum``), the way inverse
    kinematics follows a trajectory; ``p`` holds [q_i; r_d] per sample, shape (N, .).
    Samples whose residual stays above :data:`CONSTRAINT_TOL` after the fixed Newton steps
    are solved again by CasADi's root finder (with line search) from their neighbour.
    """
    dep = list(inv.partition.dependent)
    n = p.shape[0]
    qd_ = evaluate(_continuation(inv, n), q_start[dep], p.T)[0].T.copy()
    ni = inv.n_i
    q = np.empty((n, inv.model.n_q))
    q[:, list(inv.partition.independent)] = p[:, :ni]
    q[:, dep] = qd_
    res = np.abs(evaluate(inv.mapped("residual", n), q.T, p[:, ni:].T)[0]).max(axis=0)
    bad = np.flatnonzero(~np.isfinite(res) | (res > CONSTRAINT_TOL))
    if bad.size:
        log.debug("continuation: %d samples refined by the root finder", bad.size)
        solver = inv.restore_function()
        residual = inv.residual
        for k in bad:
            guess = qd_[k - 1] if k > 0 else q_start[dep]
            qd_[k] = np.array(solver(guess, p[k])).ravel()
            q[k, dep] = qd_[k]
            res_k = np.abs(np.array(residual(q[k], p[k, ni:]))).max()
            if not np.isfinite(res_k) or res_k > CONSTRAINT_TOL:
                # The path has left the reachable set: what follows continues from a
                # non-solution, so stop here; callers report this first failing sample.
                qd_[k:] = np.nan
                break
    return qd_


# --------------------------------------------------------------------------------------
# rigid
# --------------------------------------------------------------------------------------

def solve_rigid(model: Model, task: InversionTask, options: InversionOptions
                ) -> InversionResult:
    """Inverse kinematics and inverse dynamics of the equivalent rigid model (Table 1, rigid).

    Returns the state in the task model's chain coordinates with zero deformation.
    """
    t_wall = time.perf_counter()
    rigid = rigid_model(model)
    inv = inverse_model(rigid, 0.0)
    t = time_grid(task)
    s = sample(task, t)
    n = t.shape[0]
    q0 = inv.pose(s.rd[0])
    qr = continuation_poses(inv, q0, s.rd)
    res = np.abs(evaluate(inv.mapped("residual", n), qr.T, s.rd.T)[0]).max(axis=0)
    bad = ~np.isfinite(res) | (res > CONSTRAINT_TOL)
    if bad.any():
        tb = _first_bad(t, bad)
        raise FlexinvError("outside_workspace", f"inverse kinematics has no solution at t = "
                           f"{tb:.4f} s, r_d = {s.rd[int(np.argmax(bad))].tolist()}",
                           "/trajectory", {"time": tb})
    sig = post_process(model, inv, s, qr, np.zeros((n, 0)), "minimal")
    keep = [k for k in range(model.n_q) if k not in model.elastic]

    def embed(x: np.ndarray) -> np.ndarray:
        out = np.zeros((n, model.n_q))
        out[:, keep] = x
        return out

    diag = {"wall_time": time.perf_counter() - t_wall}
    return make_result("rigid", model, s, embed(qr), embed(sig["qd"]), embed(sig["qdd"]), sig,
                       diag)


# --------------------------------------------------------------------------------------
# redefined
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=32)
def _rk4_sample_step(inv: InverseModel, substeps: int) -> ca.Function:
    """One output sample of classical RK4 on Eq. 21, ``substeps`` steps of dt/substeps, and
    the post-processing of the sample it starts from (``post_chain``: q'', Eq. 24, checks).

    r_d', r_d'' enter at every stage time exactly (2 substeps + 1 values per sample), so
    no interpolation error of the desired trajectory enters the integration. The first
    stage and the post-processing share M(q) and f(q, q') after common-subexpression
    elimination, which makes the post-processing nearly free.
    """
    nq, nr = inv.model.n_q, inv.model.n_r
    x = ca.SX.sym("x", 2 * nq)
    h = ca.SX.sym("h")
    rd = ca.SX.sym("rd", nr)
    R1 = ca.SX.sym("R1", nr, 2 * substeps + 1)
    R2 = ca.SX.sym("R2", nr, 2 * substeps + 1)

    def rhs(xx, j):
        qdot, qddot = inv.rhs_chain(xx[:nq], xx[nq:], R1[:, j], R2[:, j])
        return ca.vertcat(qdot, qddot)

    xk = x
    for k in range(substeps):
        j = 2 * k
        k1 = rhs(xk, j)
        k2 = rhs(xk + 0.5 * h * k1, j + 1)
        k3 = rhs(xk + 0.5 * h * k2, j + 1)
        k4 = rhs(xk + h * k3, j + 2)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    post = inv.post_chain(x[:nq], x[nq:], rd, R1[:, 0], R2[:, 0])
    out = ca.cse(ca.vertcat(xk, post))
    return compiled(ca.Function("rk4_sample", [x, h, rd, R1, R2],
                                [out[:2 * nq], out[2 * nq:]]))


@functools.lru_cache(maxsize=32)
def _rk4_accumulated(inv: InverseModel, substeps: int, n: int) -> ca.Function:
    return _rk4_sample_step(inv, substeps).mapaccum("rk4", n)


def _integrate_rk4(inv: InverseModel, task: InversionTask, t: np.ndarray, x0: np.ndarray,
                   max_step: float) -> tuple[np.ndarray, np.ndarray]:
    """States at the samples, shape (N, 2 f), and the post-processing rows of all but the
    last sample, shape (N - 1, .) (see :func:`post_process`)."""
    dt = task.sample_time
    m = max(1, math.ceil(dt / max_step - 1e-9))
    n = t.shape[0]
    fine = t[0] + (dt / (2 * m)) * np.arange(2 * m * (n - 1) + 1)
    d = task.trajectory.evaluate(fine, order=2)
    nr = inv.model.n_r
    # stage values per sample k: fine indices 2 m k .. 2 m (k + 1), shape (nr, 2m+1) each
    idx = 2 * m * np.arange(n - 1)[:, None] + np.arange(2 * m + 1)[None, :]
    R1 = d[1][idx].transpose(2, 1, 0).reshape(nr, (2 * m + 1) * (n - 1), order="F")
    R2 = d[2][idx].transpose(2, 1, 0).reshape(nr, (2 * m + 1) * (n - 1), order="F")
    rd = d[0][idx[:, 0]].T
    X, post = evaluate(_rk4_accumulated(inv, m, n - 1), x0, dt / m, rd, R1, R2)
    return np.vstack([x0, X.T]), post.T


def _integrate_dop853(inv: InverseModel, task: InversionTask, t: np.ndarray, x0: np.ndarray,
                      options: InversionOptions, max_step: float) -> np.ndarray:
    from scipy.integrate import solve_ivp

    nq = inv.model.n_q
    rhs_f = inv.fast("rhs_chain")

    def rhs(tt, x):
        d = task.trajectory.evaluate(np.array([tt]), order=2)
        qdot, qddot = rhs_f(x[:nq], x[nq:], d[1][0], d[2][0])
        return np.concatenate([np.array(qdot).ravel(), np.array(qddot).ravel()])

    sol = solve_ivp(rhs, (t[0], t[-1]), x0, method="DOP853", t_eval=t, rtol=options.rtol,
                    atol=options.atol, max_step=max_step)
    if not sol.success:
        raise FlexinvError("solver_failed", f"solve_ivp (DOP853) failed: {sol.message}")
    return sol.y.T


def solve_redefined(model: Model, task: InversionTask, options: InversionOptions
                    ) -> InversionResult:
    """Causal inversion of the redefined output r_re(q; w) by forward integration (Eq. 21).

    Raises
    ------
    FlexinvError
        ``not_minimum_phase`` when the zero dynamics at the start or end rest pose is not
        asymptotically stable (the IVP would diverge).
    """
    t_wall = time.perf_counter()
    inv = inverse_model(model, float(task.w))
    traj = task.trajectory
    zds = [zero_dynamics(inv, traj.start_pose), zero_dynamics(inv, traj.end_pose)]
    for where, zd in zip(("start", "end"), zds, strict=True):
        if not zd.asymptotically_stable:
            ev = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" for z in zd.eigenvalues)
            raise FlexinvError("not_minimum_phase",
                               f"w = {task.w}: the zero dynamics at the {where} pose is not "
                               f"asymptotically stable (eigenvalues {ev} 1/s); use method "
                               f"'exact' or a smaller w", "/w",
                               {"eigenvalues": zd.to_document()["eigenvalues"]})
    post = window_from_eigenvalues(zds[1].eigenvalues.real, options.tail_tol)
    t = time_grid(task, post=post)
    s = sample(task, t)
    at_rest = bool(np.allclose(s.rd1[0], 0) and np.allclose(s.rd[0], traj.start_pose))
    q0 = zds[0].q_eq if at_rest else inv.pose(s.rd[0])
    qd0 = np.array(inv.velocity(q0, np.zeros(inv.n_i), s.rd1[0])).ravel()
    x0 = np.concatenate([q0, qd0])
    max_step = options.max_step or task.sample_time
    rows = None
    if options.integrator == "rk4":
        # Until the motion starts, r_d rests at the start pose and the state starts at its
        # equilibrium, so the solution is that constant state (the IVP's solution is
        # unique): integrate from the last sample before the motion only.
        k0 = max(0, int(np.searchsorted(t, traj.t_motion[0], side="right")) - 1) \
            if at_rest else 0
        X, rows = _integrate_rk4(inv, task, t[k0:], x0, max_step)
        if k0:
            X = np.vstack([np.repeat(X[:1], k0, axis=0), X])
            rows = np.vstack([np.repeat(rows[:1], k0, axis=0), rows])
    else:
        X = _integrate_dop853(inv, task, t, x0, options, max_step)
    if not np.all(np.isfinite(X)):
        raise FlexinvError("solver_failed", "the IVP of the redefined output diverged")
    nq = model.n_q
    q, qd = X[:, :nq], X[:, nq:]
    sig = post_process(model, inv, s, q, qd, "chain", rows=rows)
    res = sig["residual"]
    diag = {
        "w": float(task.w),
        "integrator": options.integrator,
        "max_step": max_step,
        "zero_dynamics": {"start": zds[0].to_document(), "end": zds[1].to_document()},
        "drift_position_max": float(res.max()),
        "drift_position_end": float(res[-1]),
        "postactuation_window": post,
        "wall_time": time.perf_counter() - t_wall,
    }
    # Position-level drift of Eq. 21 grows linearly in time; it is reported, not corrected.
    return make_result("redefined", model, s, q, qd, sig["qdd"], sig, diag)


def _solve_exact(model: Model, task: InversionTask, options: InversionOptions
                 ) -> InversionResult:
    from flexinv.solvers.stable_inversion import solve_stable_inversion

    return solve_stable_inversion(model, task, options)


def _solve_adapted(model: Model, task: InversionTask, options: InversionOptions
                   ) -> InversionResult:
    from flexinv.solvers.adaptation import solve_adapted

    return solve_adapted(model, task, options)


def _solve_optimal(model: Model, task: InversionTask, options: InversionOptions
                   ) -> InversionResult:
    from flexinv.solvers.optimal_inversion import solve_optimal_inversion

    return solve_optimal_inversion(model, task, options)


#: the one table of inversion methods: name -> solver(model, task, options)
METHODS: dict[str, Callable[[Model, InversionTask, InversionOptions], InversionResult]] = {
    "rigid": solve_rigid,
    "redefined": solve_redefined,
    "exact": _solve_exact,
    "adapted": _solve_adapted,
    "optimal": _solve_optimal,
}


def solve_inversion(model: Model, task: InversionTask, method: str,
                    options: InversionOptions | None = None) -> InversionResult:
    """Invert ``model`` along ``task`` by the named method (:data:`METHODS`)."""
    if method not in METHODS:
        raise FlexinvError("invalid_task", f"unknown method {method!r}; known: {sorted(METHODS)}",
                           "/method")
    return METHODS[method](model, task, options or InversionOptions())
