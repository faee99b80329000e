"""Optimal inversion's exact route: how far the NLP optimum lies from the exact solution.

On the reference line (limits inactive) the exact solution is returned as the optimum when
rho / W and sigma / W are below the thresholds of ``solvers/optimal_inversion.py``. This
measures max |r_nlp - r_exact| [m], max |q_nlp - q_exact| and max |u_nlp - u_exact| [A]
for the NLP forced (IPOPT) at the default weights and at the thresholds, and the wall time
of both routes.

Run: ``python -m flexinv.benchmarks.optimal_route`` or ``python benchmarks/optimal_route.py``.
"""

from __future__ import annotations

import copy
import time

import numpy as np

from flexinv.client.examples import example_task
from flexinv.solvers.model import load_model
from flexinv.solvers.optimal_inversion import (
    EXACT_ROUTE_EFFORT_RATIO,
    EXACT_ROUTE_RATE_RATIO,
    solve_optimal_inversion,
)
from flexinv.solvers.options import InversionTask, OptimalOptions
from flexinv.solvers.trajectories import trajectory_from_document


def main() -> None:
    model = load_model("flexible_parallel_robot")
    doc = copy.deepcopy(example_task("line_exact"))
    task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]))
    solve_optimal_inversion(model, task)  # warm caches
    t = time.perf_counter()
    ex = solve_optimal_inversion(model, task)
    print(f"route {ex.diagnostics['route']}: {1e3 * (time.perf_counter() - t):.1f} ms")
    W = OptimalOptions().weight_tracking
    cases = {"defaults": OptimalOptions(),
             "at thresholds": OptimalOptions(weight_current=EXACT_ROUTE_EFFORT_RATIO * W,
                                             weight_current_rate=EXACT_ROUTE_RATE_RATIO * W)}
    for name, opts in cases.items():
        for solver in ("ipopt", "sqp"):
            o = OptimalOptions(**{**opts.__dict__, "solver": solver})
            t = time.perf_counter()
            nlp = solve_optimal_inversion(model, task, o, route="nlp")
            dt = time.perf_counter() - t
            print(f"{name:14s} {solver:5s}: ok {nlp.success} {dt:.2f} s  "
                  f"|dr| {np.abs(nlp.r - ex.r).max():.3g} m  "
                  f"|dq| {np.abs(nlp.q - ex.q).max():.3g}  "
                  f"|du| {np.abs(nlp.u - ex.u).max():.3g} A  "
                  f"tracking err max {nlp.diagnostics['tracking_error_max']:.3g} m")


if __name__ == "__main__":
    main()
