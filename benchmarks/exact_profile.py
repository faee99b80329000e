"""Where the time of one warm exact inversion of the reference line goes, phase by phase.

The reference line (``client/examples/line_exact.json``: the 0.5 s line on [0, 2] s, 4001
output samples at 0.5 ms) solved by method ``exact`` in a warm process (libraries compiled
and loaded, transcription cached). Each phase is timed by wrapping the function that does
it (exclusive time: a phase's nested phases are subtracted); the phase figures are the
median over the runs, the totals the median and the best of plain runs without wrappers.
The scipy ``solve_bvp`` peer solves the same BVP in the same run.

``--json FILE`` also writes the figures; ``--before FILE`` adds the figures of an earlier
run (e.g. of the code before a change) as a column.

Run: ``python benchmarks/exact_profile.py``.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

# as the CLI does (client/cli.py), before numpy and CasADi load OpenBLAS, which reads it
# once: idle BLAS threads spin on the other core and inflate this process's CPU time
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
from _common import machine, progress, table

from flexinv.client.examples import example_task
from flexinv.solvers import codegen, collocation, newton, stable_inversion
from flexinv.solvers.model import load_model
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.result import encode_result
from flexinv.solvers.scipy_bvp import solve_stable_inversion_scipy
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.trajectories import trajectory_from_document

HERE = Path(__file__).resolve().parent
#: the figures of main before the exact route was made faster (this script, same machine)
BEFORE = HERE / "figures" / "exact_profile_before.json"

#: the clock of the phase profile: wall time, or this process's CPU time (``--clock cpu``,
#: steadier on a loaded machine)
CLOCK = [time.perf_counter]
RESTORE = "sample restoration (q_d at 4001 samples)"
#: (phase, module or class, attribute): the function whose exclusive time is the phase
PHASES = [
    ("set-up (zero dynamics, mesh, transcription lookup)", stable_inversion,
     "boundary_value_problem"),
    ("trajectory evaluation", None, "evaluate"),  # the trajectory class, bound below
    ("continuation poses (initial guess)", stable_inversion, "continuation_poses"),
    ("quasi-static initial guess", stable_inversion, "quasi_static_guess"),
    ("Newton: interval evaluation", stable_inversion.Transcription, "evaluate"),
    ("Newton: condensed step", stable_inversion.Transcription, "newton_step"),
    ("Newton: banded LU", newton, "banded_solve"),
    ("Newton: line search and norms", stable_inversion, "newton"),
    ("state polynomials at the samples", collocation.Collocation, "basis_values"),
    ("state polynomials at the samples", collocation.Collocation, "interior_basis_values"),
    ("state polynomials at the samples", stable_inversion, "interpolate"),
    (RESTORE, stable_inversion, "restore_samples"),
    ("post-processing (Eq. 24 at 4001 samples)", stable_inversion, "post_process"),
    ("sample restoration and post-processing, one mapped call", stable_inversion,
     "restore_and_post_process"),
    ("result and limit margins", stable_inversion, "make_result"),
]


class PhaseTimer:
    """Exclusive wall time per phase: wrappers push and pop a stack of running phases."""

    def __init__(self):
        self.total: dict[str, float] = defaultdict(float)
        self._stack: list[list] = []  # [phase, start, time of the nested phases]

    def wrap(self, phase: str, fn):
        @functools.wraps(fn)
        def timed_fn(*args, **kwargs):
            if self._stack and self._stack[-1][0] == RESTORE:  # its own continuation
                return fn(*args, **kwargs)
            self._stack.append([phase, CLOCK[0](), 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                name, t0, inner = self._stack.pop()
                dt = CLOCK[0]() - t0
                self.total[name] += dt - inner
                if self._stack:
                    self._stack[-1][2] += dt
        return timed_fn


def profile(model, task, runs: int) -> tuple[dict[str, float], float]:
    """Median exclusive time per phase [s] over ``runs`` solves, and the median total."""
    timer = PhaseTimer()
    saved = []
    for phase, owner, attr in PHASES:
        owner = type(task.trajectory) if owner is None else owner
        if not hasattr(owner, attr):  # a phase the code at hand does not have
            continue
        fn = owner.__dict__.get(attr, getattr(owner, attr))
        saved.append((owner, attr, fn))
        setattr(owner, attr, timer.wrap(phase, fn))
    per_run: dict[str, list[float]] = defaultdict(list)
    totals = []
    try:
        for _ in range(runs):
            timer.total.clear()
            t0 = CLOCK[0]()
            stable_inversion.solve_stable_inversion(model, task, ExactOptions())
            totals.append(CLOCK[0]() - t0)
            for k, v in timer.total.items():
                per_run[k].append(v)
            per_run["other"].append(totals[-1] - sum(timer.total.values()))
    finally:
        for owner, attr, fn in reversed(saved):
            setattr(owner, attr, fn)
    return {k: statistics.median(v) for k, v in per_run.items()}, statistics.median(totals)


def timed(fn, repeat: int = 5, warmup: int = 1) -> tuple[float, float]:
    """(median, min) time of ``fn`` on :data:`CLOCK` over ``repeat`` runs [s]."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = CLOCK[0]()
        fn()
        times.append(CLOCK[0]() - t0)
    return statistics.median(times), min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--clock", choices=("wall", "cpu"),
                    help="clock of every figure (cpu: this process's CPU time, steadier on a "
                         "loaded machine); default: the clock of the --before figures")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--before", type=Path, default=BEFORE,
                    help="figures of an earlier run to show beside (default: %(default)s)")
    args = ap.parse_args()
    before = (json.loads(args.before.read_text(encoding="utf-8"))
              if args.before and args.before.exists() else None)
    clock = args.clock or (before or {}).get("clock", "wall")
    if before and before.get("clock", "wall") != clock:
        before = None  # figures of another clock do not compare
    CLOCK[0] = time.perf_counter if clock == "wall" else time.process_time

    doc = example_task("line_exact")
    task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                         horizon=tuple(doc["horizon"]), sample_time=doc["sample_time"])
    model = load_model(doc["model"]["name"])
    progress("warming up (compiles the functions unless cached)")
    stable_inversion.solve_stable_inversion(model, task, ExactOptions())
    codegen.wait_compiled()
    for _ in range(3):
        res = stable_inversion.solve_stable_inversion(model, task, ExactOptions())
    progress("plain runs")
    med, best = timed(lambda: stable_inversion.solve_stable_inversion(model, task,
                                                                      ExactOptions()),
                      repeat=args.runs, warmup=1)
    clock_now = CLOCK[0]
    CLOCK[0] = time.perf_counter if clock == "cpu" else time.process_time
    med_other, best_other = timed(lambda: stable_inversion.solve_stable_inversion(
        model, task, ExactOptions()), repeat=args.runs, warmup=1)  # the other clock
    CLOCK[0] = clock_now
    med_task, best_task = timed(lambda: solve_task(doc), repeat=args.runs // 2, warmup=1)
    solved = solve_task(doc)
    med_enc, _ = timed(lambda: encode_result(solved.result, solved.task, solved.id),
                       repeat=args.runs // 2)
    progress("phase profile")
    phases, profiled = profile(model, task, args.runs)
    progress("scipy solve_bvp peer")
    peer_opts = ExactOptions(backend="scipy_bvp")
    peer = solve_stable_inversion_scipy(model, task, peer_opts)
    med_peer, best_peer = timed(lambda: solve_stable_inversion_scipy(model, task, peer_opts),
                                repeat=3, warmup=0)
    err_q = float(np.abs(peer.q - res.q).max())
    err_u = float(np.abs(peer.u - res.u).max())

    other = "wall" if clock == "cpu" else "cpu"
    figures = {"machine": machine(), "clock": clock, "median": med, "best": best,
               f"median_{other}": med_other, f"best_{other}": best_other,
               "solve_task": med_task,
               "solve_task_best": best_task, "encode": med_enc, "profiled": profiled,
               "phases": phases, "peer_median": med_peer, "peer_best": best_peer,
               "intervals": res.diagnostics["intervals"],
               "newton_iterations": res.diagnostics["newton_iterations"]}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1), encoding="utf-8")

    def ms(x):
        return "" if x is None else f"{x * 1e3:.2f}"

    print("## Exact inversion of the reference line, phase by phase\n")
    text = (f"Machine: {figures['machine']}. `benchmarks/exact_profile.py`: method `exact` "
            f"on the reference line (0.5 s line on [0, 2] s, 4001 samples at 0.5 ms; Radau 7, "
            f"adapted mesh, N = {figures['intervals']}, {figures['newton_iterations']} Newton "
            f"iterations), warm process, {clock} time. Phases: median exclusive time over "
            f"{args.runs} wrapped runs; totals: median or best of plain runs, on the {clock} "
            f"clock unless marked {other}. Target: `solve_stable_inversion` at most 10 ms "
            f"warm.")
    if before:
        text += (f" The column \"before\" is the same script on the code before the exact "
                 f"route was made faster ({before['machine']}).")
    print(text + "\n")
    names = list(dict.fromkeys([p for p, *_ in PHASES] + ["other"]))
    if before:
        names += [k for k in before["phases"] if k not in names]
    rows = []
    for name in names:
        now = phases.get(name)
        old = before["phases"].get(name) if before else None
        if now is None and old is None:
            continue
        rows.append([name, ms(old), ms(now)] if before else [name, ms(now)])
    tot = [("total under the phase wrappers", "profiled"),
           ("`solve_stable_inversion`, median", "median"),
           ("`solve_stable_inversion`, best", "best"),
           (f"`solve_stable_inversion`, median, {other} time", f"median_{other}"),
           (f"`solve_stable_inversion`, best, {other} time", f"best_{other}"),
           ("`solve_task` (document to result), median", "solve_task"),
           ("encoding the result document, median", "encode"),
           ("peer: scipy `solve_bvp` (default tol), median", "peer_median")]
    for label, key in tot:
        rows.append([f"**{label}**", ms(before.get(key)), ms(figures[key])] if before
                    else [f"**{label}**", ms(figures[key])])
    header = ["phase", "before [ms]", "now [ms]"] if before else ["phase", "[ms]"]
    print(table(header, rows))
    print(f"\nThe peer differs from ours by {err_q:.1e} (q) and {err_u:.1e} A (u), max over "
          f"the samples; ours is {med_peer / med:.0f}x faster at the median.\n")


if __name__ == "__main__":
    sys.exit(main())
