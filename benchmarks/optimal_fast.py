"""The limited fast line: candidate routes to its optimum side by side, with the profile.

Task: the reference line in 0.15 s on the revised rig (current, voltage, speed and safe-hold
limits active; exact tracking needs about 12 A and 5 m/s), the default mesh of method
``optimal`` (5 ms intervals, Radau 3).

Part 1, end to end: ``solve_optimal_inversion`` warm in-process (the last three of five
calls: the first builds the NLP and queues the compiled functions, the second switches to
them), each after a host-speed probe,
with IPOPT's constraint Jacobian and Lagrangian Hessian assembled from the compiled
interval functions (``solvers/ocp_derivatives.py``, the default) and with CasADi's of the
whole NLP graph (the reference peer, the default before), and by the interior point on
one thread and on the default threads (one per CPU, ``solvers/stage_threads.py``; IPOPT
and MUMPS run on one): wall and CPU time, iterations, objective, largest tracking error on
the samples, and the differences.

Part 2, one NLP: the transcription with the bounds and the warm start of
``solve_optimal_inversion``, solved by each IPOPT variant from the same point (linear
solver, ordering): wall and CPU time, iterations, where the time goes (the NLP function
evaluations as CasADi reports them, and the rest: IPOPT itself, mostly the sparse
factorization of the KKT system), the objective against the reference peer's (relative),
the largest tracking error on the samples and the largest change of the independent
coordinates at the collocation points. The same NLP in stage-wise form
(``solvers/ocp_stagewise.py``) and in condensed form (``solvers/ocp_condensed.py``) is
solved by fatrop and by IPOPT from the same point, the stage-wise form also by CasADi's
``sqpmethod`` with hpipm (its QPs on the stages; the stage blocks of the Lagrangian
Hessian made positive definite), and the comparison is repeated on a 20 ms mesh (100
intervals).

Part 3, robustness: the first NLP of eight other tasks (coarser meshes, slower lines, a
larger current weight, the NLP forced where no limit is active, the circle, the cart) by
the interior point and by IPOPT from the same point: status, iterations, wall time, the
objective and the tracking error against IPOPT's.

Parts 2 and 3 run the interior point on the default threads. Timings under load are upper
bounds (the load average is printed); CPU time is the process's, all threads.

Run: ``python benchmarks/optimal_fast.py`` (prints Markdown to stdout, progress to stderr).
"""

from __future__ import annotations

import contextlib
import copy
import os
import time

import casadi as ca
import numpy as np

from flexinv.client.examples import example_task
from flexinv.solvers import codegen
from flexinv.solvers import optimal_inversion as oi
from flexinv.solvers import progress as solver_progress
from flexinv.solvers.model import load_model
from flexinv.solvers.ocp_condensed import condensed_transcription
from flexinv.solvers.ocp_interior import solve_interior, stage_ocp
from flexinv.solvers.ocp_stagewise import stagewise_transcription
from flexinv.solvers.optimal_inversion import solve_optimal_inversion
from flexinv.solvers.options import InversionTask, OptimalOptions
from flexinv.solvers.trajectories import trajectory_from_document

try:
    from flexinv.benchmarks._common import host_speed, machine, progress, table
except ImportError:  # run as a script from benchmarks/
    from _common import host_speed, machine, progress, table  # type: ignore[no-redef]

FAST = 0.15
#: MUMPS's automatic choice of the ordering (ICNTL(7) = 7, IPOPT's default)
MUMPS_ORDERING_AUTO = 7
#: IPOPT variants of part 2: (derivatives, options on top of the transcription's)
ROUTES = {
    "ipopt, MUMPS (automatic ordering), CasADi's derivatives (reference peer, the default "
    "before)": ("casadi", {"ipopt.mumps_pivot_order": MUMPS_ORDERING_AUTO}),
    "ipopt, MUMPS (AMD ordering), CasADi's derivatives": ("casadi", {}),
    "ipopt, MUMPS (automatic ordering), interval derivatives": (
        "intervals", {"ipopt.mumps_pivot_order": MUMPS_ORDERING_AUTO}),
    "ipopt, MUMPS (AMD ordering), interval derivatives (the default before)": (
        "intervals", {}),
    "ipopt, SPRAL, interval derivatives": ("intervals", {"ipopt.linear_solver": "spral"}),
}
#: solvers of the stage-wise NLP in part 2: (solver, its options on top of its own:
#: fatrop's ``tol`` is IPOPT's unless given)
STAGEWISE = {
    "fatrop, stage-wise NLP, stage derivatives": ("fatrop", {}),
    "fatrop, stage-wise NLP, stage derivatives, tol 1e-6": ("fatrop", {"tol": 1e-6}),
    "ipopt, MUMPS (AMD ordering), stage-wise NLP, stage derivatives": ("ipopt", {}),
    "sqpmethod (CasADi), hpipm, stage-wise NLP, stage Hessians clipped to positive "
    "definite": ("sqpmethod-hpipm", {}),
}
#: sqpmethod's iteration limit, tolerance (its tol_pr and tol_du, unscaled) and wall-time
#: cap in part 2 (checked at each iteration: sqpmethod has no time limit of its own)
SQP_MAX_ITER, SQP_TOL, SQP_WALL = 40, 1e-6, 90.0
#: solvers of the condensed NLP in part 2: (solver, tolerance: IPOPT's when None)
CONDENSED = {
    "ipopt, MUMPS (AMD ordering), condensed NLP, implicit derivatives": ("ipopt", None),
    "fatrop, condensed NLP, implicit derivatives, tol 1e-6": ("fatrop", 1e-6),
}
#: our interior point's row in part 2 (``solvers/ocp_interior.py``)
INTERIOR = "interior point (ours), stage-wise NLP, Riccati recursion (default)"
#: fatrop's iteration limit in part 2
FATROP_MAX_ITER = 200
#: the coarser mesh of part 2's second table, and its interval-form routes
COARSE = 100
COARSE_ROUTES = {"ipopt, MUMPS (AMD ordering), interval derivatives (the default before)": (
    "intervals", {})}
COLUMNS = ["route", "status", "iterations", "wall [s]", "CPU [s]",
           "function evaluations [s]", "rest (the solver, linear algebra) [s]",
           "objective", "objective rel. to the reference peer", "tracking error max [m]",
           "e_max change [m]", "max change of the independent coordinates [m or rad]"]
EVALS = ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_fg", "nlp_jac_fg")


class _Deadline(solver_progress.ProgressSink):
    """A progress sink that stops the solve (raises Cancelled) at its first iteration
    report after ``seconds`` from now."""

    def __init__(self, seconds: float):
        self.end = time.perf_counter() + seconds
        self.expired = False

    def update(self, p: solver_progress.Progress) -> None:
        if time.perf_counter() > self.end:
            self.expired = True
            raise solver_progress.Cancelled("wall-time cap")


def _task() -> InversionTask:
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = FAST
    return InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]))


def _nlp(model, opts: OptimalOptions, derivatives: str = "intervals"):
    """The transcription, parameters, bounds and warm start ``solve_optimal_inversion``
    hands its first NLP solve on the fast line (the compiled functions ready)."""
    return _nlp_of(model, _task(), opts, derivatives)


#: part 1's routes: (solver, IPOPT's derivatives, FLEXINV_THREADS or None for the
#: default: one per CPU) by name; the first is the reference peer
END_TO_END = {
    "ipopt, derivatives: casadi (reference peer)": ("ipopt", "casadi", None),
    "ipopt, derivatives: intervals (the default before)": ("ipopt", "intervals", None),
    "interior point, stage-wise NLP, one thread": ("interior", "intervals", 1),
    "interior point, stage-wise NLP (default: a thread per CPU)": ("interior", "intervals",
                                                                   None),
}


@contextlib.contextmanager
def _threads(n: int | None):
    """``FLEXINV_THREADS`` set to n (None: as it was) for the block."""
    before = os.environ.get("FLEXINV_THREADS")
    if n is not None:
        os.environ["FLEXINV_THREADS"] = str(n)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("FLEXINV_THREADS", None)
        else:
            os.environ["FLEXINV_THREADS"] = before


#: part 1's calls per route: the first builds the NLP and queues the compiled functions,
#: the second switches to them, the rest are timed
CALLS, TIMED = 5, 3


def _end_to_end(model) -> list[list]:
    """Part 1: the warm calls of ``solve_optimal_inversion`` per route (the last
    :data:`TIMED` of :data:`CALLS`), each after a host-speed probe."""
    task = _task()
    rows, results = [], {}
    for name, (solver, der, threads) in END_TO_END.items():
        walls, cpus, hosts = [], [], []
        for call in range(CALLS):
            progress(f"end to end, {name}: call {call + 1}")
            timed = call >= CALLS - TIMED
            if timed:
                hosts.append(host_speed())
            t0, c0 = time.perf_counter(), time.process_time()
            with _threads(threads):
                res = solve_optimal_inversion(model, task, OptimalOptions(solver=solver),
                                              derivatives=der)
            if timed:
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            codegen.wait_compiled()
        d = res.diagnostics
        results[name] = res
        ref = results[next(iter(END_TO_END))]
        rd = ref.diagnostics
        rows.append([name,
                     res.success, d["iterations"], float(np.median(walls)), min(walls),
                     float(np.median(cpus)), d["time_solve"], float(np.median(hosts)),
                     d["objective"]["total"],
                     abs(d["objective"]["total"] - rd["objective"]["total"])
                     / abs(rd["objective"]["total"]),
                     d["tracking_error_max"],
                     abs(d["tracking_error_max"] - rd["tracking_error_max"]),
                     float(np.abs(res.r - ref.r).max())])
        progress(f"  {rows[-1]}")
    return rows


def _row(model, opts: OptimalOptions, nlp, name: str, V: np.ndarray, f: float, status,
         st: dict, wall: float, cpu: float, ref: tuple | None) -> tuple[list, tuple]:
    """One row of part 2 and the reference peer's (f, X, e_max) (this row's when ``ref``
    is None: the first row is the peer)."""
    tr = nlp.tr
    t_eval = sum(st.get(f"t_wall_{k}", 0.0) for k in EVALS)
    X, _, _, _ = tr.L.split(V)
    e_max = oi.tracking_error_max(model, _task(), opts, nlp, V)
    ref = ref or (f, X, e_max)
    dX = float(np.abs(X[:, 1:, :tr.fm.n_i] - ref[1][:, 1:, :tr.fm.n_i]).max())
    return [name, status, st["iter_count"], wall, cpu, t_eval, wall - t_eval, f,
            abs(f - ref[0]) / abs(ref[0]), e_max, abs(e_max - ref[2]), dX], ref


def _one_nlp(model, opts: OptimalOptions, routes: dict, stagewise: dict, condensed: dict
             ) -> tuple[list[list], object, object, object, list[str]]:
    """Part 2: the first NLP of the fast line solved by each IPOPT variant of ``routes``
    on the interval form, by each solver of ``stagewise`` on the stage-wise form and by
    each of ``condensed`` on the condensed form, from the same point; the first route is
    the reference peer. Also returns notes on where the solvers' time goes."""
    rows, ref, notes = [], None, []
    for name, (der, extra) in routes.items():
        progress(f"route: {name}")
        nlp, V0, (lbx, ubx, lbg, ubg) = _nlp(model, opts, der)
        tr = nlp.tr
        solver = tr.nlp if not extra else ca.nlpsol(
            "route", "ipopt", tr.problem, {**tr.ipopt_options(), **extra})
        t0, c0 = time.perf_counter(), time.process_time()
        sol = solver(x0=V0, p=nlp.P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        st = solver.stats()
        row, ref = _row(model, opts, nlp, name, np.array(sol["x"]).ravel(), float(sol["f"]),
                        st["return_status"], st, wall, cpu, ref)
        rows.append(row)
        progress(f"  {rows[-1]}")
    for name, (sw_solver, extra) in stagewise.items():
        progress(f"route: {name}")
        nlp, V0, bounds = _nlp(model, opts)
        t_b = time.perf_counter()
        sqp = sw_solver.startswith("sqpmethod-")
        sw = stagewise_transcription(nlp.tr, sw_solver, SQP_TOL if sqp else opts.tol,
                                     SQP_MAX_ITER if sqp else FATROP_MAX_ITER)
        codegen.wait_compiled()
        sw.refresh()
        progress(f"  built in {time.perf_counter() - t_b:.1f} s")
        solver = sw.nlp if not extra else sw.make_nlp(extra)
        lbx, ubx, lbg, ubg = sw.bounds(bounds)
        y0 = np.clip(sw.from_intervals(V0), lbx, ubx)
        deadline = _Deadline(SQP_WALL)
        if sqp:  # its iteration callback reports to the deadline
            sw.ipopt_progress.start(lbg, ubg)
        t0, c0 = time.perf_counter(), time.process_time()
        with solver_progress.reporting(deadline) if sqp else contextlib.nullcontext():
            sol = solver(x0=y0, p=nlp.P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        st = solver.stats()
        if sw_solver == "ipopt":
            status = st["return_status"]
        elif sqp:
            status = (f"stopped at the {SQP_WALL:.0f} s cap" if deadline.expired
                      else st["return_status"])
        else:
            status = (f"fatrop return flag {st['return_status']}"
                      + (" (converged)" if st["success"] else " (not converged)"))
        V = sw.to_intervals(np.array(sol["x"]).ravel())
        rows.append(_row(model, opts, nlp, name, V, float(sol["f"]), status, st, wall, cpu,
                         ref)[0])
        if sw_solver == "fatrop":
            sd, it = st["fatrop"]["compute_sd_time"], max(1, st["iter_count"])
            notes.append(f"{name}: its search directions (the Riccati recursion over the "
                         f"stages) took {sd:.2f} s, {1e3 * sd / it:.0f} ms per iteration")
        if sqp:
            it = max(1, st["iter_count"])
            notes.append(f"{name}: {1e3 * st['t_wall_QP'] / it:.0f} ms per QP, "
                         f"{1e3 * st['t_wall_nlp_hess_l'] / it:.0f} ms per Hessian (the "
                         "stage Hessians and their eigen-decompositions)")
        progress(f"  {rows[-1]}")
    cd = None
    for name, (cd_solver, tol) in condensed.items():
        progress(f"route: {name}")
        nlp, V0, bounds = _nlp(model, opts)
        t_b = time.perf_counter()
        cd = condensed_transcription(nlp.tr, cd_solver, tol or opts.tol, FATROP_MAX_ITER)
        cd.bounds(bounds)
        cd.point(*cd.from_intervals(V0)[:1], nlp.P)  # queues the compiled stage functions
        codegen.wait_compiled()
        progress(f"  built in {time.perf_counter() - t_b:.1f} s")
        t0, c0 = time.perf_counter(), time.process_time()
        V, st = cd.solve(V0, nlp.P, bounds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        status = st["return_status"] if cd_solver == "ipopt" else (
            f"fatrop return flag {st['return_status']}"
            + (" (converged)" if st["success"] else " (not converged)"))
        f = float(np.dot(np.array(nlp.tr.terms(V, nlp.P)).ravel(), nlp.P[-3:]))
        c = st["condensed"]
        t_eval = c["t_newton"] + c["t_derivatives"] + c["t_hessian"]
        # the oracle's own clock for the evaluations (CasADi's counts the callbacks' calls)
        st = {**{k: v for k, v in st.items() if not k.startswith("t_wall_nlp")},
              "t_wall_nlp_f": t_eval}
        row = _row(model, opts, nlp, name, V, f, status, st, wall, cpu, ref)[0]
        rows.append(row)
        it = max(1, st["iter_count"])
        note = (f"{name}: {cd.n_var} unknowns, {cd.n_g} rows; per iteration "
                f"{1e3 * t_eval / it:.0f} ms of evaluations ({c['points']} points, "
                f"{c['newton_iterations']} inner Newton iterations, "
                f"{c['newton_failures']} failed points; inner Newton "
                f"{1e3 * c['t_newton'] / it:.0f} ms, derivatives "
                f"{1e3 * c['t_derivatives'] / it:.0f} ms, Hessian "
                f"{1e3 * c['t_hessian'] / it:.0f} ms)")
        if cd_solver == "fatrop":
            sd = st["fatrop"]["compute_sd_time"]
            note += f", its search directions {1e3 * sd / it:.0f} ms per iteration"
        notes.append(note)
        progress(f"  {rows[-1]}")
    progress("route: interior point, stage-wise NLP")
    nlp, V0, bounds = _nlp(model, opts)
    ocp = stage_ocp(nlp.tr)
    solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)  # compiles
    codegen.wait_compiled()
    t0, c0 = time.perf_counter(), time.process_time()
    V, ist = solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    st = {"iter_count": ist.iterations, "t_wall_nlp_f": ist.time_evaluations}
    rows.append(_row(model, opts, nlp, INTERIOR, V, ist.objective, ist.status, st, wall,
                     cpu, ref)[0])
    it = max(1, ist.iterations)
    notes.append(f"{INTERIOR}: per iteration {1e3 * ist.time_evaluations / it:.1f} ms of "
                 f"evaluations (the compiled stage functions) and "
                 f"{1e3 * ist.time_linear_algebra / it:.1f} ms of linear algebra (the "
                 "barrier terms folded in, the condensing, the Riccati recursion, two "
                 "directions)")
    progress(f"  {rows[-1]}")
    for row in rows:
        if row[0].startswith("ipopt"):
            notes.append(f"{row[0]}: the rest took {1e3 * row[6] / max(1, row[2]):.0f} ms "
                         "per iteration")
    return rows, nlp, sw, cd, notes


#: part 3's tasks: (name, example task, duration [s] or None for the example's, options)
TASKS = (
    ("line in 0.15 s, 100 intervals", "line_exact", FAST, {"intervals": 100}),
    ("line in 0.15 s, 200 intervals", "line_exact", FAST, {"intervals": 200}),
    ("line in 0.2 s", "line_exact", 0.2, {}),
    ("line in 0.3 s", "line_exact", 0.3, {}),
    ("line in 0.15 s, current weight 1e-2", "line_exact", FAST, {"weight_current": 1e-2}),
    ("line in 0.5 s, NLP forced", "line_exact", 0.5, {"route": "nlp"}),
    ("circle, NLP forced", "circle_exact", None, {"route": "nlp"}),
    ("cart's line, NLP forced", "cart_line_exact", None, {"route": "nlp"}),
)


def _robustness() -> list[list]:
    """Part 3: the first NLP of each task of :data:`TASKS` solved by the interior point and
    by IPOPT on the interval form (the route before) from the same point, warm."""
    from flexinv.solvers.tasks import prepare  # the task document's model and horizon
    rows = []
    for name, example, duration, extra in TASKS:
        progress(f"robustness: {name}")
        doc = copy.deepcopy(example_task(example))
        if duration is not None:
            doc["trajectory"]["duration"] = duration
        doc, _, model = prepare(doc)
        h = doc["horizon"]
        task = InversionTask(trajectory_from_document(doc["trajectory"], model.n_r),
                             horizon=h if h == "auto" else tuple(h),
                             sample_time=float(doc["sample_time"]))
        opts = OptimalOptions(**extra)
        nlp, V0, bounds = _nlp_of(model, task, opts)
        ocp = stage_ocp(nlp.tr)
        out = {}
        for solver in ("interior", "ipopt"):
            for _ in range(2):  # the first compiles and loads
                t0 = time.perf_counter()
                if solver == "interior":
                    V, ist = solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)
                    status, it, f = ist.status, ist.iterations, ist.objective
                else:
                    lbx, ubx, lbg, ubg = bounds
                    sol = nlp.tr.nlp(x0=V0, p=nlp.P, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
                    st = nlp.tr.nlp.stats()
                    V, f = np.array(sol["x"]).ravel(), float(sol["f"])
                    status, it = st["return_status"], st["iter_count"]
                wall = time.perf_counter() - t0
                codegen.wait_compiled()
                nlp.tr.refresh()
            out[solver] = (status, it, wall, f, oi.tracking_error_max(model, task, opts,
                                                                       nlp, V))
        a, b = out["interior"], out["ipopt"]
        rows.append([name, nlp.tr.N, a[0], a[1], a[2], b[0], b[1], b[2], b[2] / a[2], b[3],
                     a[3] - b[3], (a[3] - b[3]) / abs(b[3]), abs(a[4] - b[4])])
        progress(f"  {rows[-1]}")
    return rows


def _nlp_of(model, task: InversionTask, opts: OptimalOptions,
            derivatives: str = "intervals"):
    """As :func:`_nlp` for any task."""
    nlp, V0, bounds = oi.nlp_first_solve(model, task, opts, derivatives)
    codegen.wait_compiled()
    nlp.tr.refresh()
    return nlp, V0, bounds


def main() -> None:
    model = load_model("flexible_parallel_robot")
    opts = OptimalOptions()
    print("## Optimal inversion of the limited fast line: routes side by side\n")
    print(f"{machine()}\n")
    print("### End to end, warm in-process (`solve_optimal_inversion`, method `optimal`)\n")
    print(f"Each route: {CALLS} calls, the last {TIMED} timed (median, and the least wall "
          "time), each after the host-speed probe (the reference loop; its median in the "
          "table).\n")
    print(table(["route", "success", "iterations", "wall [s]", "least wall [s]",
                 "CPU [s]", "of which the NLP solve [s] (last call)",
                 "host speed: the reference loop [s]", "objective",
                 "objective rel. to the reference peer", "tracking error max [m]",
                 "e_max change [m]", "max change of r on the samples [m]"],
                _end_to_end(model)))
    print(f"\nHost speed after these routes: the reference loop took {host_speed():.2f} s.")
    print()
    print("### One NLP, the routes from the same point\n")
    rows, nlp, sw, cd, notes = _one_nlp(model, opts, ROUTES, STAGEWISE, CONDENSED)
    tr = nlp.tr
    print(f"{tr.N} intervals (5 ms), {tr.L.n_var} unknowns, {tr.problem['g'].numel()} "
          "constraint rows; the same NLP, bounds and warm start for every route. The "
          f"stage-wise NLP (`solvers/ocp_stagewise.py`): {sw.n_var} unknowns, {sw.n_g} rows "
          f"({sw.ns} states and {sw.nc} controls per stage), the same optimum at feasible "
          "points; fatrop at most "
          f"{FATROP_MAX_ITER} iterations (its objective changes by less than 4e-5 relative "
          "after about 40). The condensed NLP (`solvers/ocp_condensed.py`: each interval's "
          "collocation states and dependent coordinates eliminated by an inner Newton, "
          f"derivatives by the implicit-function theorem): {cd.n_var} unknowns, {cd.n_g} "
          f"rows ({cd.ns} states and {cd.nvk - cd.ns} controls per stage, {cd.ngk} rows per "
          "stage: the dynamics, the limit rows and the bounds of the eliminated unknowns); "
          "its function evaluations are timed by its own oracle (inner Newton, derivatives, "
          "Hessians).\n")
    print(table(COLUMNS, rows))
    print("\n" + "; ".join(notes) + ".")
    print(f"\nHost speed after these routes: the reference loop took {host_speed():.2f} s.")
    print("\n### The same on a 20 ms mesh (100 intervals)\n")
    rows, nlp, sw, cd, notes = _one_nlp(model, OptimalOptions(intervals=COARSE),
                                        COARSE_ROUTES, STAGEWISE, CONDENSED)
    print(f"{nlp.tr.L.n_var} unknowns ({sw.n_var} stage-wise); reference peer: the "
          "default IPOPT route on this mesh.\n")
    print(table(COLUMNS, rows))
    print("\n" + "; ".join(notes) + ".")
    print("\n### Robustness: the interior point and IPOPT on other tasks\n")
    print("The first NLP of each task (method `optimal`'s mesh and warm start) solved by "
          "the interior point and by IPOPT on the interval form from the same point, warm; "
          "the objective and the tracking error max of the interior point's solution "
          "against IPOPT's.\n")
    print(table(["task", "intervals", "interior: status", "iterations", "wall [s]",
                 "IPOPT: status", "iterations", "wall [s]", "IPOPT / interior (wall)",
                 "IPOPT's objective", "objective difference", "relative",
                 "e_max change [m]"], _robustness()))
    print(f"\nHost speed after these tasks: the reference loop took {host_speed():.2f} s.")
    print("\nWhere no limit is active (the last three) the objective is the small "
          "regularization alone, and its relative difference is IPOPT's tolerance on a "
          "tiny number.")
    print("\nMeasured and left out of the table: CasADi's `sqpmethod` with the exact Hessian "
          "and `qrqp` (1 iteration in about 5 minutes at load 9: each QP's active set is "
          "built up one constraint at a time); the Gauss-Newton SQP (`solver: sqp`, 245 s and "
          "56 iterations in an earlier run: linear convergence at this optimum's large "
          "residuals); limited-memory IPOPT (had not converged after 15 minutes); IPOPT on "
          "the 400 intervals warm-started from the optimum on 100 intervals (interpolated): "
          "21 iterations instead of 26, on top of the coarse solve's 25 (`mu_init` 1e-6 "
          "with `warm_start_init_point` the same).")
    print("\nCasADi's `sqpmethod` on the stage-wise NLP (its stage derivatives, as fatrop "
          f"takes them; at most {SQP_MAX_ITER} iterations and {SQP_WALL:.0f} s, tol_pr and "
          f"tol_du {SQP_TOL:g}): the exact Lagrangian Hessian is indefinite (at IPOPT's "
          "optimum on 20 intervals every stage block has negative eigenvalues, down to "
          "-1.2e3 against 3e5, also on the null space of the stage's equality rows), and "
          "with it the QPs fail: there hpipm does not solve the exact QP at IPOPT's own "
          "optimum and multipliers in 1000 iterations (552 with its primal regularization "
          "1e-6), and "
          "the SQP from the warm start diverges (objective 6e3 after 40 iterations on 20 "
          "intervals; with proxqp it blows up at iteration 7 and the next QP does not end in "
          "5 minutes). So the row's Hessian is regularised: each stage block's eigenvalues "
          "clipped at 1e-7 (numpy's batched eigh; CasADi's `convexify_strategy` fails on "
          "these blocks). hpipm (structure given: N, nx, nu, ng; infinite bounds as 1e4, "
          "with its default 1e8 it stalls) then solves the QPs (one on 20 intervals in 11 of "
          "its iterations), but the clipped curvature makes the SQP converge linearly: it "
          "converges on 12 and 16 intervals (26 and 21 iterations), needs 155 on 20, and "
          "on 100 intervals it is still 2e-4 above IPOPT's objective after 100 iterations; "
          "on 400 intervals each QP takes about as long as our interior point's whole solve "
          "(the notes). Measured and left out: proxqp (sparse backend) with the clipped "
          "Hessian, 0.23 s per QP on 20 intervals but its first QP on 100 intervals did not "
          "end in 6 minutes; qpOASES (hot-started by CasADi's interface from the second QP; "
          "its Schur-complement mode needs HSL's MA27, which this CasADi lacks, so its "
          "factorizations are dense, 1.85 GB per 15208 x 15208 matrix on 400 intervals): "
          "on 20 intervals its first QP took 5.9 s and returned no step (alone, cold, 7096 "
          "working-set changes in 65 s); HiGHS: its QP solver stops with a solve error "
          "after about 2000 iterations on the clipped QP of 20 intervals, and on 100 "
          "intervals the SQP stops after its first QP (2 s) with no step; DAQP (dense: "
          "its A alone would take 4.2 GB on 400 intervals) returns status 0 and no step "
          "on 20 intervals; OSQP (first order, its default tolerances: 6e-4 of violation "
          "of a QP's rows on 20 intervals) on 100 intervals: 0.85 s per QP, 40 iterations "
          "in 36 s to 1.9e-4 above IPOPT's objective, as hpipm's SQP but slower.")
    print("\nThe condensed NLP: each inequality row couples the 14 unknowns of its stage "
          "instead of a few of the interval form, and the rows of the inequalities (with "
          "their slacks) dominate the KKT system of either form, so MUMPS's work does not "
          "shrink: on 100 intervals its statistics (`mumps_print_level`, one run) give "
          "1.07e7 operations and fronts up to 142 for the condensed KKT system against "
          "1.43e7 and 61 for the interval form's. IPOPT takes as many iterations as on the "
          "interval form and more time in its linear algebra per iteration (the notes), and "
          "the inner Newton, the sensitivities and the adjoint (numpy's batched 24 x 24 "
          "solves) make each evaluation dearer than the interval form's compiled "
          "derivatives. fatrop converges on the condensed NLP, unlike on the stage-wise "
          "one (tol 1e-6: its dual infeasibility stalls just below 1e-6, with a primal "
          "regularization added in every late iteration), and its Riccati recursion over 8 "
          "states and 6 controls per stage is cheaper per iteration than over the 30 "
          "controls of the stage-wise form, but it needs about twice IPOPT's iterations "
          "and it does not backtrack from a point where the inner Newton fails (it stops "
          "there: seen on 12 intervals).")
    print("\nfatrop (CasADi's plugin, `structure_detection: auto` on the stage-wise NLP, "
          "its derivatives from the compiled stage functions through the solver's function "
          "cache): on 400 intervals it does not converge; its iterates stall at the "
          "barrier parameter 1e-5.7 with step sizes of 0.03 to 0.1 and the objective about "
          "6e-5 above IPOPT's, after 200 iterations as after 500, with tol 1e-9 or 1e-6. "
          "On 100 intervals it reaches IPOPT's optimum in about 34 iterations, then its "
          "unscaled dual infeasibility stays near 1e-6, so it converges only with tol 1e-6. "
          "Per iteration its Riccati recursion takes about half of IPOPT's own work on the "
          "interval form (the notes under the tables), so even at IPOPT's 26 iterations "
          "it would not come near 1 s on 400 intervals. Of its options, `mu_init` (1e-3, "
          "0.1, 1e3), `bound_push` and `delta_w0` leave the outcome as it is; this build "
          "refuses `acceptable_tol`, `kappa_d`, `warm_start_init_point` and the iterative-"
          "refinement switches. It does not call CasADi's `iteration_callback`, so it would "
          "report no progress. IPOPT on the stage-wise NLP reaches the same optimum "
          "(a banded KKT: each stage's unknowns next to its rows) but needs more "
          "iterations on 400 intervals than on the interval form.")
    print("\nSo the default (`solver: auto`) is our interior point on the stage-wise NLP "
          "(`solvers/ocp_interior.py`): the fastest route in the tables to the same optimum. "
          "It needs about as many iterations as IPOPT, and each costs less: the barrier "
          "terms fold into the 38 x 38 stage Hessians, the collocation rows are condensed "
          "per stage in batches, and the Riccati recursion over 8 states and 6 currents "
          "per stage runs in compiled code, where IPOPT factorizes the whole KKT system "
          "with MUMPS. Its objective lies about 3e-8 (relative) above IPOPT's, because "
          "IPOPT relaxes every bound by 1e-8 of its size (`bound_relax_factor`) and the "
          "interior point keeps them exactly; the tracking errors agree within 1e-9 m. "
          "IPOPT on the interval form is the next route; fatrop's Riccati recursion over "
          "the stages does not converge on 400 intervals, nor does CasADi's `sqpmethod` with "
          "hpipm within its cap, and the condensed NLP is not faster for IPOPT or fatrop.")


if __name__ == "__main__":
    main()
