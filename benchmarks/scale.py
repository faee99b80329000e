"""Cost of methods ``exact`` and ``optimal`` with the length of the task.

Lines of the reference path ((0, -0.55) m to (0.2, -0.35) m, poly7) lasting 1, 2, 4, 8
and 30 s, and a ``sequence`` of 20 such lines there and back with 0.25 s rests between
(a repetitive-task batch, 14.75 s of motion), each with ``horizon: auto`` and output every
0.5 ms. Every case runs in a fresh process: the first solve (which builds the
transcription of its mesh size; the compiled functions come from the cache), then the warm
wall time (median of 3), the peak of the Python and numpy allocations of one warm solve
(tracemalloc) and the growth of the process's peak resident memory over the first solve
(max RSS, which also counts CasADi's own memory). ``optimal`` runs its default route,
which returns the exact inversion when it keeps every limit (as here), and its NLP
(``route: nlp``, the default NLP solver) on every line and the sequence, with the time its
first solve spent building the transcription (``diagnostics.time_build``).

Accuracy: ``exact``: the largest residual of the collocation equations (Newton) and the
largest distance of the exact end-effector from r_d over the samples; ``optimal``: the
largest difference of its currents from exact's.

Run: ``python benchmarks/scale.py`` (a few minutes).
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys

from _common import machine, progress, table

from flexinv.client.examples import example_task

#: line durations [s]
DURATIONS = (1.0, 2.0, 4.0, 8.0, 30.0)
#: durations [s] whose NLP (route nlp) is solved too
NLP_DURATIONS = (1.0, 2.0, 4.0, 8.0, 30.0)
#: whether the sequence's NLP (route nlp) is solved too
SEQUENCE_NLP = True
#: lines of the sequence, their duration and the rests between them [s]
SEQUENCE_LINES, SEQUENCE_LINE, SEQUENCE_REST = 20, 0.5, 0.25

CHILD = r"""
import json, resource, statistics, sys, time, tracemalloc
import numpy as np
from flexinv.solvers import codegen
from flexinv.solvers.tasks import solve_task

def maxrss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB

out = []
exact_u = None
for doc in json.loads(sys.argv[1]):
    rss0 = maxrss()
    t0 = time.perf_counter()
    res = solve_task(doc).result
    first = time.perf_counter() - t0
    codegen.wait_compiled()
    rss1 = maxrss()
    runs = 3 if first < 5 else 1
    times, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.process_time()
        solve_task(doc)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    tracemalloc.start()
    solve_task(doc)
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    d = res.diagnostics
    row = {"method": doc["method"], "route": (doc.get("options") or {}).get("route", "auto"),
           "success": res.success, "first": first, "build": d.get("time_build"),
           "warm": statistics.median(times),
           "warm_cpu": statistics.median(cpu),
           "peak_mib": peak, "rss_growth_mib": rss1 - rss0, "rss_max_mib": rss1,
           "samples": res.n_samples,
           "intervals": d.get("intervals", (d.get("exact") or {}).get("intervals")),
           "horizon": [float(res.t[0]), float(res.t[-1])],
           "newton_residual": d.get("newton_residual"),
           "tracking": float(np.abs(res.r - res.r_desired).max())}
    if doc["method"] == "exact":
        exact_u = res.u
    elif exact_u is not None and exact_u.shape == res.u.shape:
        row["du_vs_exact"] = float(np.abs(res.u - exact_u).max())
    out.append(row)
print(json.dumps(out))
"""


def line(duration: float) -> dict:
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = duration
    doc["trajectory"]["t_start"] = 0.0
    doc["horizon"] = "auto"
    return doc


def sequence() -> dict:
    doc = line(SEQUENCE_LINE)
    a, b = doc["trajectory"]["start"], doc["trajectory"]["end"]
    segments = []
    for k in range(SEQUENCE_LINES):
        if k:
            segments.append({"kind": "rest", "duration": SEQUENCE_REST})
        segments.append({"kind": "line", "end": b if k % 2 == 0 else a,
                         "duration": SEQUENCE_LINE, "profile": "poly7"})
    doc["trajectory"] = {"kind": "sequence", "start": a, "t_start": 0.0,
                         "segments": segments}
    return doc


def with_method(doc: dict, method: str, **options) -> dict:
    doc = copy.deepcopy(doc)
    doc["method"] = method
    if options:
        doc["options"] = options
    return doc


def run_case(docs: list[dict]) -> list[dict]:
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(docs)], capture_output=True,
                         text=True, check=True, timeout=1800)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    cases = [(f"line, {T:g} s", line(T), T in NLP_DURATIONS) for T in DURATIONS]
    motion = SEQUENCE_LINES * SEQUENCE_LINE + (SEQUENCE_LINES - 1) * SEQUENCE_REST
    cases.append((f"sequence of {SEQUENCE_LINES} lines, {motion:g} s", sequence(),
                  SEQUENCE_NLP))
    rows = []
    for label, doc, nlp in cases:
        progress(label)
        docs = [with_method(doc, "exact"), with_method(doc, "optimal")]
        if nlp:
            docs.append(with_method(doc, "optimal", route="nlp"))
        for r in run_case(docs):
            method = r["method"] if r["method"] == "exact" else f"optimal ({r['route']})"
            acc = (f"Newton {r['newton_residual']:.1e}, r {r['tracking']:.1e} m"
                   if r["method"] == "exact" else
                   f"du vs exact {r.get('du_vs_exact', float('nan')):.1e} A, "
                   f"r {r['tracking']:.1e} m")
            rows.append([label, method, r["success"], f"{r['horizon'][1] - r['horizon'][0]:.2f}",
                         r["samples"], r["intervals"], f"{r['first']:.3f}",
                         "-" if r["build"] is None else f"{r['build']:.2f}",
                         f"{r['warm'] * 1e3:.1f}", f"{r['warm_cpu'] * 1e3:.1f}",
                         f"{r['peak_mib']:.1f}",
                         f"{r['rss_growth_mib']:.0f}", f"{r['rss_max_mib']:.0f}", acc])
    print("## Cost with the length of the task\n")
    print(f"Machine: {machine()}. `benchmarks/scale.py`: the reference path as lines of "
          f"{', '.join(f'{T:g}' for T in DURATIONS)} s, and a sequence of {SEQUENCE_LINES} "
          f"{SEQUENCE_LINE:g} s lines there and back with {SEQUENCE_REST:g} s rests; "
          "horizon auto, output every 0.5 ms, each case in a fresh process (compiled "
          "functions from the cache). First: the first solve of the process (builds the "
          "transcription of its mesh size). Build: the first solve's `diagnostics.time_build`, "
          "exact's set-up (zero dynamics, mesh, transcription) or the NLP's transcription "
          "with its derivative functions. "
          "Warm: median of 3 further solves (1 when the first took over 5 s), as wall time "
          "and as the process's CPU time (steadier on a loaded machine). Peak: tracemalloc "
          "peak of one warm solve (Python and numpy allocations). RSS: growth of the "
          "process's max RSS over the first solve (CasADi's memory too); max RSS: the "
          "process's after it. `optimal (auto)` returns the exact inversion when it keeps "
          "every limit, as on all these slow lines and the sequence; `optimal (nlp)` solves "
          "the NLP (the default solver, the interior point).\n")
    print(table(["task", "method", "success", "horizon [s]", "samples", "intervals",
                 "first [s]", "build [s]", "warm [ms]", "warm CPU [ms]", "peak [MiB]",
                 "RSS [MiB]", "max RSS [MiB]", "accuracy"], rows))
    print()


if __name__ == "__main__":
    main()
