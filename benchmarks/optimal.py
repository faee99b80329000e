"""Optimal inversion: IPOPT and SQP/OSQP side by side, against the exact inversion.

Tasks: the reference line (``line_exact``, 0.5 s, within the limits) and the same line in
0.15 s (exact tracking needs about 12 A against the 6 A limit). For each: wall time of the
exact inversion, of ``optimal`` with its default route (the exact solution when it keeps
the limits), of its NLP forced (``route="nlp"``) with IPOPT (exact Hessian, MUMPS) and
with SQP (Gauss-Newton Hessian, QPs condensed per interval and solved by OSQP), the
iterations (for the SQP also the OSQP iterations), and the tracking error. For the fast line the
rig (``plant_sim``, ideal plant, drives on) is fed with the optimal setpoints and with the
exact ones with clipped currents. Finally the minimal duration of the reference line.

Run: ``python -m flexinv.benchmarks.optimal`` or ``python benchmarks/optimal.py``; prints
Markdown to stdout, progress to stderr.
"""

from __future__ import annotations

import copy
import logging
import time

import numpy as np

from flexinv.client.examples import example_task
from flexinv.solvers.model import load_model
from flexinv.solvers.optimal_inversion import solve_optimal_inversion
from flexinv.solvers.options import ExactOptions, InversionTask, OptimalOptions
from flexinv.solvers.stable_inversion import solve_stable_inversion
from flexinv.solvers.time_scaling import minimal_duration
from flexinv.solvers.trajectories import trajectory_from_document

try:
    from flexinv.benchmarks._common import machine, progress, table
except ImportError:  # run as a script from benchmarks/
    from _common import machine, progress, table  # type: ignore[no-redef]

log = logging.getLogger(__name__)


def _task(duration: float) -> InversionTask:
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = duration
    return InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]))


def rig_error(model, res, clip: float | None = None) -> float:
    """e_max [m] of the simulated rig (ideal plant, drives on) fed with ``res``."""
    from flexinv.plant_sim.effects import PlantEffects
    from flexinv.plant_sim.plant import Plant

    plant = Plant(model, PlantEffects.ideal(), cascade=True)
    plant.reset(res.q[0])
    act = model.actuated
    err = [float(np.linalg.norm(plant.sample.r_true - res.r_desired[0]))]
    for k in range(len(res.t) - 1):
        u = res.u[k] if clip is None else np.clip(res.u[k], -clip, clip)
        s = plant.step(res.q[k, act], res.qd[k, act], u)
        err.append(float(np.linalg.norm(s.r_true - res.r_desired[k + 1])))
    return max(err)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    model = load_model("flexible_parallel_robot")
    print("## Optimal inversion (method `optimal`)\n")
    print(f"{machine()}\n")
    rows, failures = [], []
    fast_results = {}
    for duration in (0.5, 0.15):
        task = _task(duration)
        progress(f"line {duration} s: exact")
        solve_stable_inversion(model, task, ExactOptions())  # build and compile once
        ex, t_ex = _timed(lambda task=task: solve_stable_inversion(model, task,
                                                                   ExactOptions()))
        rows.append([f"{duration}", "exact (Newton, default mesh: Radau 7, adapted)",
                     ex.success, t_ex, "-", ex.diagnostics["newton_iterations"],
                     float(np.abs(ex.u).max()), 0.0, "-"])
        progress(f"line {duration} s: optimal (route auto)")
        solve_optimal_inversion(model, task)
        res, t_auto = _timed(lambda task=task: solve_optimal_inversion(model, task))
        rows.append([f"{duration}", f"optimal, route {res.diagnostics['route']}", res.success,
                     t_auto, "-", "-", float(np.abs(res.u).max()),
                     res.diagnostics.get("tracking_error_max", float("nan")), "-"])
        for solver, linear in (("interior", "mumps"), ("ipopt", "mumps"), ("ipopt", "spral"),
                               ("sqp", "mumps")):
            progress(f"line {duration} s: optimal {solver}" +
                     (f" ({linear})" if solver == "ipopt" else ""))
            opts = OptimalOptions(solver=solver, linear_solver=linear)
            res, t_first = _timed(lambda task=task, opts=opts: solve_optimal_inversion(
                model, task, opts, route="nlp"))
            # the SQP on the limited task fails (QP_Failed, past its QP budget): its
            # first call is its timing
            once = solver == "sqp" and duration < 0.2
            if not once:
                res, t_w = _timed(lambda task=task, opts=opts: solve_optimal_inversion(
                    model, task, opts, route="nlp"))
            else:
                t_w = t_first
            d = res.diagnostics
            its = str(d["iterations"])
            if d.get("qp_iterations"):
                its += f" ({sum(d['qp_iterations'])} OSQP)"
            rows.append([f"{duration}", f"optimal {d['solver']}", res.success, t_w, t_first,
                         its, float(np.abs(res.u).max()),
                         d.get("tracking_error_max", float("nan")),
                         f"{d['time_solve']:.3g} solve + {d['time_warm_start']:.3g} warm"])
            if not res.success:
                failures.append(f"{duration} s, optimal {d['solver']}: status {res.status}, "
                                f"{res.message}")
            if duration == 0.15 and linear == "mumps":
                fast_results[solver] = res
        if duration == 0.15:
            fast_results["exact"] = ex
    print(table(["duration [s]", "method", "success", "wall [s]", "first call [s]",
                 "iterations", "max abs u [A]", "e_max model [m]", "split [s]"], rows))
    print("\nwall: second call (NLP built and cached); first call includes building the "
          "NLP (one per mesh size) and compiling the per-sample functions.\n")
    if failures:
        print("Not converged: " + "; ".join(failures) + ".\n")

    progress("rig simulation of the fast line")
    i_max = model.limits["current"]
    e_clip = rig_error(model, fast_results["exact"], clip=i_max)
    rig_rows = [["exact, currents clipped to 6 A", e_clip]]
    for solver in ("interior", "ipopt", "sqp"):
        if fast_results[solver].success:
            rig_rows.append([f"optimal ({solver})", rig_error(model, fast_results[solver])])
    print("### Fast line (0.15 s) in the simulated rig (ideal plant, drives on)\n")
    print(table(["feedforward", "e_max rig [m]"], rig_rows))

    progress("minimal duration")
    res, t_min = _timed(lambda: minimal_duration(model, _task(0.5), ExactOptions()))
    ts = res.diagnostics["time_scaling"]
    print("\n### Minimal duration of the reference line (exact, default limits)\n")
    print(table(["T* [s]", "binding limit", "max abs u at T* [A]", "exact solves",
                 "wall [s]"],
                [[ts["duration"], ts["binding_limit"], float(np.abs(res.u).max()),
                  len(ts["evaluations"]), t_min]]))


if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    main()
