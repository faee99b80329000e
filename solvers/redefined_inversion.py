"""Method ``redefined`` (Table 1, second row): causal inversion of the redefined output.

The redefined output r_re(q; w) (Eq. 32) with w below the stability boundary has an
asymptotically stable zero dynamics, so its inverse is the causal IVP in chain coordinates
by the QR approach (Eq. 21), integrated forward from the rest state at the start pose:
classical RK4 (``solvers/integrators.py``) with steps aligned to the samples, or scipy's
DOP853. An output whose zero dynamics is unstable at a rest pose is refused.
"""

from __future__ import annotations

import functools
import math
import time

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import compiled, evaluate
from flexinv.solvers.integrators import rk4_step
from flexinv.solvers.inverse_model import InverseModel, inverse_model
from flexinv.solvers.model import Model
from flexinv.solvers.options import InversionTask, RedefinedOptions
from flexinv.solvers.post_processing import make_result, post_process
from flexinv.solvers.result import InversionResult
from flexinv.solvers.sample_grid import sample, time_grid, window_from_eigenvalues
from flexinv.solvers.zero_dynamics import zero_dynamics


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
        xk = rk4_step(rhs, xk, h, (2 * k, 2 * k + 1, 2 * k + 2))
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
                      options: RedefinedOptions, max_step: float) -> np.ndarray:
    nq = inv.model.n_q
    rhs_f = inv.fast("rhs_chain")

    def rhs(tt, x):
        d = task.trajectory.evaluate(np.array([tt]), order=2)
        qdot, qddot = rhs_f(x[:nq], x[nq:], d[1][0], d[2][0])
        return np.concatenate([np.array(qdot).ravel(), np.array(qddot).ravel()])

    # imported here: importing it at the top costs every worker's start
    from scipy.integrate import solve_ivp

    sol = solve_ivp(rhs, (t[0], t[-1]), x0, method="DOP853", t_eval=t, rtol=options.rtol,
                    atol=options.atol, max_step=max_step)
    if not sol.success:
        raise FlexinvError("solver_failed", f"solve_ivp (DOP853) failed: {sol.message}")
    return sol.y.T


def solve_redefined(model: Model, task: InversionTask, options: RedefinedOptions | None = None
                    ) -> InversionResult:
    """Causal inversion of the redefined output r_re(q; w) by forward integration (Eq. 21).

    Parameters
    ----------
    model : Model
    task : InversionTask
        ``w`` is the weight of the redefined output (Eq. 32).
    options : RedefinedOptions, optional
        ``integrator``, ``rtol``, ``atol``, ``max_step``, ``tail_tol``.

    Returns
    -------
    InversionResult
        Diagnostics add ``w``, ``integrator``, ``max_step``, ``zero_dynamics``,
        ``drift_position_max`` / ``drift_position_end`` [m] (the position-level drift of
        Eq. 21, reported, not corrected) and ``postactuation_window`` [s].

    Raises
    ------
    FlexinvError
        ``not_minimum_phase`` when the zero dynamics at the start or end rest pose is not
        asymptotically stable (the IVP would diverge).
    """
    options = options or RedefinedOptions()
    t_wall = time.perf_counter()
    inv = inverse_model(model, float(task.w))
    traj = task.trajectory
    zds = [zero_dynamics(inv, traj.start_pose), zero_dynamics(inv, traj.end_pose)]
    for where, zd in zip(("start", "end"), zds, strict=True):
        if not zd.asymptotically_stable:
            raise FlexinvError("not_minimum_phase",
                               f"w = {task.w}: the zero dynamics at the {where} pose is not "
                               f"asymptotically stable (eigenvalues {zd.eigenvalue_text()} "
                               f"1/s); use method "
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
