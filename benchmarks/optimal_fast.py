"""The limited fast line: candidate routes to its optimum side by side, with the profile.

Task: the reference line in 0.15 s on the revised rig (current, voltage, speed and safe-hold
limits active; exact tracking needs about 12 A and 5 m/s), the default mesh of method
``optimal`` (5 ms intervals, Radau 3). One NLP is built (``solvers/ocp_transcription.py``)
with the bounds and the warm start of ``solve_optimal_inversion``; each route solves that
same NLP from that same point, so their optima are comparable: the objective against the
default route's (relative) and the largest change of the end-effector position at the
collocation points [m].

Routes: IPOPT (exact Hessian) with MUMPS and the adaptive mu strategy (the default), with
the monotone mu strategy, and with SPRAL (a limited-memory Hessian was tried and left out:
it had not converged after 15 minutes). For each: wall
time, iterations, and where the time goes: the NLP function evaluations (objective,
constraints, their derivatives and the Lagrangian's Hessian, as CasADi reports them) and
the rest (IPOPT itself, mostly the sparse factorization of the KKT system).

Run: ``python benchmarks/optimal_fast.py`` (prints Markdown to stdout, progress to stderr).
"""

from __future__ import annotations

import copy
import math
import time

import casadi as ca
import numpy as np

from flexinv.client.examples import example_task
from flexinv.solvers import optimal_inversion as oi
from flexinv.solvers.forward_model import forward_model
from flexinv.solvers.model import load_model
from flexinv.solvers.ocp_transcription import ocp_transcription
from flexinv.solvers.options import InversionTask, OptimalOptions
from flexinv.solvers.trajectories import trajectory_from_document

try:
    from flexinv.benchmarks._common import machine, progress, table
except ImportError:  # run as a script from benchmarks/
    from _common import machine, progress, table  # type: ignore[no-redef]

FAST = 0.15
#: IPOPT options of each route on top of the default route's
ROUTES = {
    "ipopt, MUMPS, mu adaptive (default)": {},
    "ipopt, MUMPS, mu monotone": {"ipopt.mu_strategy": "monotone"},
    "ipopt, SPRAL, mu adaptive": {"ipopt.linear_solver": "spral"},
}
EVALS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


def _nlp(model, opts: OptimalOptions):
    """The transcription, parameters, bounds and warm start ``solve_optimal_inversion``
    hands its first NLP solve on the fast line."""
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = FAST
    task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]))
    fm = forward_model(model)
    t, zds = oi._horizon(model, task, opts.tail_tol)
    ref, _ = oi._reference(model, task, opts, t)
    t0, tF = float(t[0]), float(t[-1])
    N = max(10, int(math.ceil((tF - t0) / oi.DEFAULT_INTERVAL - 1e-9)))
    tr = ocp_transcription(fm, opts.degree, N, False, "ipopt", opts.linear_solver, opts.tol,
                           opts.max_iter, opts.timeout)
    mesh = np.linspace(t0, tF, N + 1)
    h = np.diff(mesh)
    tc = (mesh[:-1, None] + h[:, None] * tr.col.tau[None, 1:]).ravel()
    rd_c = task.trajectory.evaluate(tc, order=0)[0]
    ind = list(fm.partition.independent)
    x_start = np.concatenate([zds[0].q_eq[ind], np.zeros(fm.n_i)])
    x_end = np.concatenate([zds[1].q_eq[ind], np.zeros(fm.n_i)])
    P = tr.parameters(h, rd_c, (opts.weight_tracking, opts.weight_current,
                                opts.weight_current_rate))
    V0 = oi._warm_start(model, tr, mesh, ref, x_start, x_end)
    bounds = oi._bounds(model, tr, x_start, x_end, None, oi._backoffs(model))
    return tr, P, V0, bounds, N


def main() -> None:
    model = load_model("flexible_parallel_robot")
    opts = OptimalOptions()
    print("## Optimal inversion of the limited fast line: routes side by side\n")
    print(f"{machine()}\n")
    progress("building the NLP")
    tr, P, V0, (lbx, ubx, lbg, ubg), N = _nlp(model, opts)
    base = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.linear_solver": "mumps", "ipopt.mumps_scaling": 0,
            "ipopt.tol": opts.tol, "ipopt.max_iter": opts.max_iter,
            "ipopt.mu_strategy": "adaptive", "error_on_fail": False}
    rows, ref = [], None
    for name, extra in ROUTES.items():
        progress(f"route: {name}")
        solver = ca.nlpsol("route", "ipopt", tr.problem, {**base, **extra})
        t0 = time.perf_counter()
        sol = solver(x0=V0, p=P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        wall = time.perf_counter() - t0
        st = solver.stats()
        V = np.array(sol["x"]).ravel()
        f = float(sol["f"])
        t_eval = sum(st.get(f"t_wall_{k}", 0.0) for k in EVALS)
        X, Z, _, _ = tr.L.split(V)
        if ref is None:
            ref = (f, X, Z)
        dX = float(np.abs(X[:, 1:, :tr.fm.n_i] - ref[1][:, 1:, :tr.fm.n_i]).max())
        rows.append([name, st["return_status"], st["iter_count"], wall, t_eval,
                     wall - t_eval, f, abs(f - ref[0]) / abs(ref[0]), dX])
        progress(f"  {rows[-1]}")
    print(f"{N} intervals (5 ms), {tr.L.n_var} unknowns, {tr.problem['g'].numel()} "
          "constraint rows; the same NLP, bounds and warm start for every route.\n")
    print(table(["route", "status", "iterations", "wall [s]", "function evaluations [s]",
                 "rest (IPOPT, linear algebra) [s]", "objective", "objective rel. to default",
                 "max change of the independent coordinates [m or rad]"], rows))
    print("\nNot measured here: fatrop (CasADi's plugin is in this wheel, but its structure "
          "detection needs the stage-wise form, which the transcription does not have yet: "
          "the voltage rows and the rate term couple each interval's first control point "
          "with the previous interval's last) and the SQP (Gauss-Newton; it does not reach "
          "this optimum, see tests/test_optimal.py).")


if __name__ == "__main__":
    main()
