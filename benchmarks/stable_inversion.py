"""Exact stable inversion (CasADi collocation) against its peer, scipy solve_bvp.

Figures, all measured in this run on this machine:
* warm wall time of both on the reference line (horizon [0, 2] s, output every 0.5 ms),
  and the accuracy of each against a fine reference; the speed ratio at equal accuracy;
* cold start in a new process: with an empty compile cache, and with the cache populated;
* scaling with the horizon (1, 2, 4, 8 s) and with the number of intervals;
* peak memory (max RSS of a process that solves once), ours and the peer's.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from _common import machine, progress, table, timed

from flexinv.client.examples import example_task
from flexinv.solvers.tasks import solve_task

LINE = example_task("line_exact")


def with_options(**opts) -> dict:
    doc = copy.deepcopy(LINE)
    doc["options"] = opts
    return doc


def line_on_horizon(T: float) -> dict:
    doc = copy.deepcopy(LINE)
    doc["horizon"] = [0.0, T]
    doc["trajectory"]["t_start"] = T / 2 - 0.25
    return doc


CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from flexinv.solvers.tasks import solve_task
doc = json.loads(sys.argv[1])
st = solve_task(doc)
t1 = time.perf_counter()
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall": t1 - t0, "maxrss_mb": rss, "ok": st.result.success}))
"""


def child(doc: dict, env: dict | None = None) -> dict:
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(doc)], capture_output=True,
                         text=True, check=True, env={**os.environ, **(env or {})})
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["process"] = time.perf_counter() - t0
    return res


def main() -> None:
    progress("reference solution (N = 1000, degree 7: 2 ms intervals)")
    ref = solve_task(with_options(intervals=1000, degree=7, mesh="uniform")).result

    def err(res) -> tuple[float, float]:
        return float(np.abs(res.q[:, 0] - ref.q[:, 0]).max()), float(np.abs(res.u - ref.u).max())

    progress("collocation at several mesh sizes")
    ours = []
    meshes = [("uniform", 3, n) for n in (250, 500, 1000, 2000)]
    meshes += [("uniform", 7, n) for n in (100, 200, 300, 400)]
    meshes += [("adapted", 7, n) for n in (60, 81, 90, 100, 115, 130, 160)]
    for kind, deg, n in meshes:
        doc = with_options(intervals=n, degree=deg, mesh=kind)
        res = solve_task(doc).result
        med, _ = timed(lambda d=doc: solve_task(d), repeat=11)
        total = res.diagnostics["intervals"]
        label = (f"Radau {deg}, uniform N = {n}" if kind == "uniform" else
                 f"Radau {deg}, adapted, {n} in the window, N = {total}")
        ours.append((label, med, *err(res), res.diagnostics["newton_iterations"]))
    default = solve_task(LINE).result
    med_default, best_default = timed(lambda: solve_task(LINE), repeat=10)
    progress("scipy solve_bvp peer")
    peers = []
    for tol in (1e-4, 1e-6, 1e-8):
        doc = with_options(backend="scipy_bvp", tol=tol)
        res = solve_task(doc).result
        med, _ = timed(lambda d=doc: solve_task(d), repeat=3, warmup=0)
        d = res.diagnostics
        peers.append((tol, med, *err(res), d["nodes"], d["iterations"]))

    print("## Exact stable inversion vs scipy solve_bvp\n")
    print(f"Machine: {machine()}. Reference line task on [0, 2] s, 4001 output samples, "
          "warm process. Errors are against a fine collocation reference (Radau degree 7 on "
          "1000 intervals), max over the samples.\n")
    rows = [[f"casadi collocation, {label}", f"{t * 1e3:.1f}", f"{eq:.1e}", f"{eu:.1e}", it]
            for label, t, eq, eu, it in ours]
    rows += [[f"scipy solve_bvp, tol = {tol:g} ({nodes} nodes)", f"{t * 1e3:.1f}", f"{eq:.1e}",
              f"{eu:.1e}", it] for tol, t, eq, eu, nodes, it in peers]
    print(table(["solver", "wall [ms] (median)", "error qe [m]", "error u [A]",
                 "iterations"], rows))
    print()
    ratios = []
    for tol, tp, eq_p, eu_p, *_ in peers:
        fit = [o for o in ours if o[2] <= eq_p and o[3] <= eu_p]
        if fit:
            best = min(fit, key=lambda o: o[1])
            ratios.append([f"{tol:g}", f"{eq_p:.1e}", best[0], f"{best[1] * 1e3:.1f}",
                           f"{tp * 1e3:.0f}", f"{tp / best[1]:.1f}x"])
    print("Speed at equal accuracy (the cheapest collocation mesh at least as accurate as "
          "the peer, in qe and in u):\n")
    print(table(["peer tol", "peer error qe [m]", "collocation", "ours [ms]", "peer [ms]",
                 "ratio"], ratios))
    print(f"\nDefault settings (Radau {default.diagnostics['degree']}, "
          f"{default.diagnostics['mesh']} mesh, N = {default.diagnostics['intervals']}): median "
          f"{med_default * 1e3:.1f} ms, best {best_default * 1e3:.1f} ms; target under 250 ms "
          "and at least 20x faster than the peer at equal accuracy.\n")

    progress("cold start in new processes")
    with tempfile.TemporaryDirectory() as empty:
        first = child(LINE, {"FLEXINV_CACHE_DIR": empty})
        again = child(LINE, {"FLEXINV_CACHE_DIR": empty})
    warm_cache = child(LINE)
    peer_proc = child(with_options(backend="scipy_bvp"))
    print("Cold start (new process: imports, model build, functions, first solve), and "
          "peak memory (max RSS):\n")
    print(table(["case", "in-process [s]", "whole process [s]", "max RSS [MB]"], [
        ["ours, empty compile cache (first use on a machine)", first["wall"],
         first["process"], f"{first['maxrss_mb']:.0f}"],
        ["ours, compile cache populated (every later process)", again["wall"],
         again["process"], f"{again['maxrss_mb']:.0f}"],
        ["ours, the user's default cache", warm_cache["wall"], warm_cache["process"],
         f"{warm_cache['maxrss_mb']:.0f}"],
        ["peer (scipy solve_bvp), cache populated", peer_proc["wall"], peer_proc["process"],
         f"{peer_proc['maxrss_mb']:.0f}"]]))
    print("\nTarget: cold start under 5 s (met once the compiled functions are cached; the "
          "first use on a machine compiles them, see the first row).\n")

    progress("scaling with the horizon")
    rows = []
    base = None
    for T in (1.0, 2.0, 4.0, 8.0):
        doc = line_on_horizon(T)
        res = solve_task(doc).result
        med, _ = timed(lambda d=doc: solve_task(d), repeat=5)
        base = base or med / T
        rows.append([T, res.diagnostics["intervals"], res.n_samples, f"{med * 1e3:.1f}",
                     f"{med / T * 1e3:.1f}", f"{(med / T) / base:.2f}"])
    print("Scaling with the horizon (default mesh: Radau 7, adapted: 10 ms intervals over the "
          "motion and its pre- and postactuation windows, coarser ones in the rest phases; "
          "the line in the middle). The output samples (0.5 ms) grow with the horizon, the "
          "intervals much less:\n")
    print(table(["horizon [s]", "intervals", "samples", "wall [ms]", "wall per horizon "
                 "second [ms]", "relative to 1 s"], rows))
    print()
    print("Scaling with the number of intervals (horizon 2 s): see the first table.\n")


if __name__ == "__main__":
    main()
