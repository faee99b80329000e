"""Iterative learning control on top of stable inversion (``solvers/ilc.py``), printed as
a Markdown section.

The reference line (``client/examples/line_exact.json``) on the simulated rig in process
(lockstep, the plant's default effects, electrics on) with the unmodelled 0.4 kg payload:
e_max and e_rms per run (run 0 is the exact feedforward) for three seeds, on the reduced
plant and on the finite-element plant (8 elements); without the payload on the reduced
plant; and one learning iteration's solve time against the exact inversion of the task.
The learning options are the defaults (gain 1, a 2 Hz second-order Q-filter run forward
and backward, a 0.2 s taper) unless the row says otherwise.

Run: ``.venv/bin/python benchmarks/ilc.py [--quick] [--plot DIR]``; ``--quick``: one seed,
no FE plant. Nothing here is asserted (tests/test_ilc.py asserts).
"""

from __future__ import annotations

import argparse
import json
from importlib import resources

from _common import progress, table, timed

from flexinv.client.learning import learn, plot_learning
from flexinv.solvers.tasks import solve_task


def _task() -> dict:
    text = resources.files("flexinv.client.examples").joinpath("line_exact.json").read_text()
    return json.loads(text)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--plot", metavar="DIR", help="the plots of the seed-0 runs")
    a = p.parse_args()
    seeds = (0,) if a.quick else (0, 1, 2)
    cases = [("reduced", 0.4, s, {}) for s in seeds]
    if not a.quick:
        cases += [("fe", 0.4, s, {}) for s in seeds]
    cases += [("reduced", 0.0, 0, {}), ("reduced", 0.4, 0, {"bandwidth": 10.0})]
    rows, solve = [], []
    for plant, payload, seed, extra in cases:
        progress(f"ilc: {plant} payload {payload} seed {seed} {extra}")
        out = learn(_task(), plant=plant, payload=payload, seed=seed,
                    iterations=a.iterations, **extra)
        if a.plot and seed == 0:
            tag = f"{plant}_{payload:g}kg" + "".join(f"_{k}{v:g}" for k, v in extra.items())
            plot_learning(out, f"{a.plot}/{tag}")
        h = out.history
        solve += [it.solve_time for it in h[1:]]
        rows.append([plant, payload, seed, ", ".join(f"{k}={v:g}" for k, v in extra.items())
                     or "default", out.status,
                     " / ".join(f"{it.e_max * 1e3:.3f}" for it in h),
                     f"{h[0].e_rms * 1e3:.3f} -> {out.best.e_rms * 1e3:.3f}"])
    print("## Iterative learning control (benchmarks/ilc.py)\n")
    print("The reference line, lockstep in process, default effects. e_max [mm] per run "
          "(run 0: the exact feedforward); e_rms [mm] of run 0 and of the best run.\n")
    print(table(["plant", "payload [kg]", "seed", "options", "status", "e_max per run [mm]",
                 "e_rms [mm]"], rows))
    if solve:
        exact, _ = timed(lambda: solve_task(_task()), repeat=3)
        print(f"\nA learning iteration's solve (the exact inversion of a samples trajectory, "
              f"warm): median {sorted(solve)[len(solve) // 2]:.3f} s, max {max(solve):.3f} s, "
              f"against {exact:.3f} s for the task's own exact inversion (warm): "
              f"{max(solve) / exact:.2f}x at most.\n")


if __name__ == "__main__":
    main()
