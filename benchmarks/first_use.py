"""First use: the exact inversion of the reference line in a fresh process, empty cache.

Runs three fresh processes: with an empty cache directory (the first solve runs
interpreted while the libraries compile in the background; then the wait for the compile
and a second solve with the libraries), with that now filled cache, and with compiling off.
Prints the wall times [s].

Run: ``python -m flexinv.benchmarks.first_use`` or ``python benchmarks/first_use.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

_CHILD = """
import json, time
t0 = time.perf_counter()
from flexinv.client.examples import example_task
from flexinv.solvers import codegen
from flexinv.solvers.model import load_model
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.stable_inversion import solve_stable_inversion
from flexinv.solvers.trajectories import trajectory_from_document
doc = example_task("line_exact")
task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                     horizon=tuple(doc["horizon"]))
model = load_model("flexible_parallel_robot")
t1 = time.perf_counter()
solve_stable_inversion(model, task, ExactOptions())
t2 = time.perf_counter()
codegen.wait_compiled()
t3 = time.perf_counter()
solve_stable_inversion(model, task, ExactOptions())
t4 = time.perf_counter()
print(json.dumps({"import_and_model": t1 - t0, "first_solve": t2 - t1,
                  "compile_wait_after": t3 - t2, "second_solve": t4 - t3,
                  "compiled": codegen.stats["compiled"]}))
"""


def _run(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                         text=True, check=True, timeout=900)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "FLEXINV_CACHE_DIR": cache, "FLEXINV_COMPILE": "1"}
        for name, e in (("empty cache", env), ("filled cache", env),
                        ("FLEXINV_COMPILE=0", {**env, "FLEXINV_COMPILE": "0"})):
            r = _run(e)
            print(f"{name:18s} " + "  ".join(f"{k} {v:.3f}" if isinstance(v, float) else
                                             f"{k} {v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
