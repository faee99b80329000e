"""Models from mechanism documents (solvers/mechanism.py): build and compile time, and the
exact inversion of the two-link arm's line.

Figures, all measured in this run on this machine:
* a new process that loads a shipped document and solves the arm's line once: with an
  empty compile cache (derivation, code generation; the solvers run interpreted while the
  C compiler builds the library in the background) and with the cache populated; split
  into the model's derivation (``load_model``) and the rest, and their sum, the first
  build from a document (target: at most 5 s);
* the warm exact inversion of the arm's line with 2 modes (4-dimensional internal
  dynamics): wall time, collocation intervals, and the error against a finer mesh.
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

from flexinv.solvers.tasks import solve_task

LINE = {"schema": "flexinv.task/1", "model": {"name": "two_link_arm"},
        "trajectory": {"kind": "line", "start": [0.45, 0.0], "end": [0.35, 0.3],
                       "t_start": 1.0, "duration": 0.5, "profile": "poly7"},
        "horizon": "auto", "method": "exact"}

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from flexinv.solvers.model import load_model
from flexinv.solvers.tasks import solve_task
t1 = time.perf_counter()
doc = json.loads(sys.argv[1])
load_model(doc["model"]["name"])
t2 = time.perf_counter()
st = solve_task(doc)
t3 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "load": t2 - t1, "first_solve": t3 - t2,
                  "ok": st.result.success}))
"""


def child(doc: dict, env: dict | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(doc)], capture_output=True,
                         text=True, check=True, env={**os.environ, **(env or {})})
    return json.loads(out.stdout.strip().splitlines()[-1])


def with_options(**opts) -> dict:
    doc = copy.deepcopy(LINE)
    doc["options"] = opts
    return doc


def main() -> None:
    rows = []
    for name in ("two_link_arm", "five_bar_flexible"):
        doc = copy.deepcopy(LINE)
        doc["model"]["name"] = name
        if name == "five_bar_flexible":
            doc["trajectory"].update(start=[0.25, 0.55], end=[0.32, 0.48])
        with tempfile.TemporaryDirectory() as empty:
            progress(f"{name}: new process, empty compile cache")
            first = child(doc, {"FLEXINV_CACHE_DIR": empty})
            progress(f"{name}: new process, cache populated")
            again = child(doc, {"FLEXINV_CACHE_DIR": empty})
        for label, r in (("empty compile cache", first), ("cache populated", again)):
            rows.append([name, label, f"{r['load'] * 1e3:.0f}",
                         f"{r['first_solve']:.2f}", f"{r['load'] + r['first_solve']:.2f}",
                         f"{r['import']:.2f}", r["ok"]])
    print("## Models from mechanism documents\n")
    print(f"Machine: {machine()}. A new process loads a shipped mechanism document "
          "(`load_model`: resolution, modes, T, V, M by the Hessian of T, f by Lagrange) and "
          "solves its exact line once (`solve_task`: inverse model, code generation, "
          "collocation; with an empty compile cache the per-interval functions run "
          "interpreted while the C compiler builds them in a background thread). The first "
          "build from a document (load_model + first solve, the imports apart) has a target "
          "of at most 5 s.\n")
    print(table(["model", "compile cache", "load_model [ms]", "first solve [s]",
                 "first build [s]", "imports [s]", "success"], rows))

    progress("arm line: reference on a finer mesh")
    ref = solve_task(with_options(intervals=400, degree=7, mesh="uniform")).result
    st = solve_task(LINE)
    res = st.result
    med, best = timed(lambda: solve_task(LINE), repeat=10)
    e_idx = [res.names["q"].index(n) for n in st.model.structure.elastic]
    same = np.allclose(res.t, ref.t)
    err_q = float(np.abs(res.q[:, e_idx] - ref.q[:, e_idx]).max()) if same else float("nan")
    err_u = float(np.abs(res.u - ref.u).max()) if same else float("nan")
    horizon = float(res.t[-1] - res.t[0])
    print("\n### Exact inversion of the two-link arm's line (2 modes)\n")
    print("Line (0.45, 0) m to (0.35, 0.3) m in 0.5 s, `horizon: auto`, output every 0.5 ms; "
          "warm process, median of 10 runs of `solve_task`. Errors against Radau 7 on 400 "
          "uniform intervals over the same horizon, max over the samples.\n")
    d = res.diagnostics
    print(table(["horizon [s]", "samples", "intervals", "median [ms]", "best [ms]",
                 "error elastic q [m]", "error u [A]", "Newton iterations"],
                [[f"{horizon:.3f}", res.n_samples, d["intervals"], f"{med * 1e3:.1f}",
                  f"{best * 1e3:.1f}", f"{err_q:.1e}", f"{err_u:.1e}",
                  d["newton_iterations"]]]))
    print()


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    progress(f"done in {time.perf_counter() - t0:.0f} s")
