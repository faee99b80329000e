"""Every limit at once: ``duration: "minimal"`` with all limits, and the limit checks.

Measures, warm in one process, the wall time of ``duration: "minimal"`` on the reference
line (given 0.5 s) and on the example circle with every limit of ``solvers/limits.py``
(current, voltage, speed, stroke, gap, angles, the safe hold's stop): the minimal duration,
the limit that binds, the number of exact solves; and the cost of the checks themselves
(:func:`flexinv.solvers.limits.limit_margins` on a 4001-sample result).

Run: ``python benchmarks/limits.py``.
"""

from __future__ import annotations

import copy
import time

from _common import machine, timed

from flexinv.client.examples import example_task
from flexinv.solvers import limits
from flexinv.solvers.tasks import solve_task


def _minimal(name: str, duration: float | None = None) -> dict:
    doc = copy.deepcopy(example_task(name))
    doc["horizon"] = "auto"
    if duration is not None:
        doc["trajectory"]["duration"] = duration
    doc.setdefault("options", {})["duration"] = "minimal"
    solve_task(doc)  # warm: compiled functions, models
    t = time.perf_counter()
    res = solve_task(doc).result
    wall = time.perf_counter() - t
    ts = res.diagnostics["time_scaling"]
    return {"wall": wall, "duration": ts["duration"], "given": ts["duration_given"],
            "binding": ts["binding_limit"],
            "drive": res.diagnostics["limit_margins"][ts["binding_limit"]]["drive"],
            "solves": len(ts["evaluations"])}


def main() -> None:
    print("## Limits: duration \"minimal\" with every limit (benchmarks/limits.py)\n")
    print(f"Machine: {machine()}.\n")
    print("| task | given [s] | minimal [s] | binding limit (drive) | exact solves | "
          "wall time, warm [s] |")
    print("|---|---|---|---|---|---|")
    for label, name in (("reference line", "line_exact"), ("example circle",
                                                           "circle_exact")):
        r = _minimal(name)
        print(f"| {label} | {r['given']:.4g} | {r['duration']:.6g} | {r['binding']} "
              f"({r['drive']}) | {r['solves']} | {r['wall']:.3f} |")
    doc = copy.deepcopy(example_task("line_exact"))
    solved = solve_task(doc)
    res, model = solved.result, solved.model
    med, _ = timed(lambda: limits.limit_margins(model, res.t, res.q, res.qd, res.u),
                   repeat=20)
    print(f"\nEvery limit's margin on a {res.t.size}-sample result: {1e3 * med:.2f} ms "
          f"(median of 20).")


if __name__ == "__main__":
    main()
