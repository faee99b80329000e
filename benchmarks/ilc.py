"""Iterative learning control on top of stable inversion (``solvers/ilc.py``), printed as
a Markdown section.

The reference line (``client/examples/line_exact.json``) on the simulated rig in process
(lockstep, the plant's default effects, electrics on) with the unmodelled 0.4 kg payload:
e_max and e_rms per run (run 0 is the exact feedforward) for three seeds, on the reduced
plant and on the finite-element plant (8 elements); without the payload on the reduced
plant. Two laws: the model-inversion ILC on the nominal model (gain 1, a 2 Hz second-order
Q-filter run forward and backward, a 0.2 s taper: "nominal model"), and the same law after
learning the end-effector mass from run 0 (``estimate_mass``: run 1 is the exact inversion
on the corrected model; a 20 Hz Q-filter and a 0.02 s taper: "learned mass"), with the
mass it learned; on the FE plant also with a 5 Hz Q-filter and a 0.05 s taper. Then one
learning iteration's solve time (the exact inversion of the commanded trajectory at 5 ms
knots) against a warm exact inversion of the same task on the same model.

Run: ``.venv/bin/python benchmarks/ilc.py [--quick] [--plot DIR]``; ``--quick``: one seed,
no FE plant. Nothing here is asserted (tests/test_ilc.py asserts).
"""

from __future__ import annotations

import argparse
import json
from importlib import resources

from _common import progress, table, timed

from flexinv.client.learning import learn, plot_learning
from flexinv.solvers.ilc import _commanded_task
from flexinv.solvers.model import load_model
from flexinv.solvers.tasks import solve_task

#: the options of the "learned mass" law
LEARNED = {"estimate_mass": True, "bandwidth": 20.0, "taper": 0.02}
#: on the FE plant: its higher modes, which the reduced model lacks, bound Q lower
LEARNED_FE = {"estimate_mass": True, "bandwidth": 5.0, "taper": 0.05}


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
    cases = [("reduced", 0.4, 0, "nominal model", {})]
    cases += [("reduced", 0.4, s, "learned mass", LEARNED) for s in seeds]
    if not a.quick:
        cases += [("fe", 0.4, s, "learned mass", LEARNED) for s in seeds[:1]]
        cases += [("fe", 0.4, s, "learned mass, Q 5 Hz", LEARNED_FE) for s in seeds]
    cases += [("reduced", 0.0, 0, "learned mass", LEARNED)]
    nominal = load_model("flexible_parallel_robot").parameters["m_E"]
    rows, solve, exact, again = [], [], [], []
    for plant, payload, seed, law, extra in cases:
        progress(f"ilc: {plant} payload {payload} seed {seed} {law}")
        out = learn(_task(), plant=plant, payload=payload, seed=seed,
                    iterations=a.iterations, **extra)
        if a.plot and seed == 0:
            tag = f"{plant}_{payload:g}kg_{law.replace(' ', '_')}"
            plot_learning(out, f"{a.plot}/{tag}")
        h = out.history
        first = 2 if extra.get("estimate_mass") else 1  # run 1: the corrected model's
        solve += [it.solve_time for it in h[first:]]
        if len(h) > first:
            # warm: the exact inversion of the task and the last iteration's inversion
            # again, both on the model the iterations inverted
            corrected = {**_task(), "model": {"name": "flexible_parallel_robot",
                                              "parameters": dict(out.parameters)}}
            last = _commanded_task(corrected, out.t, h[-1].result.r_desired,
                                   out.options.knot_spacing)
            exact.append(timed(lambda c=corrected: solve_task(c), repeat=3)[0])
            again.append(timed(lambda d=last: solve_task(d), repeat=3)[0])
        mass = out.parameters.get("m_E")
        rows.append([plant, payload, seed, law, out.status,
                     "-" if mass is None else f"{mass:.4f} ({mass / (nominal + payload) - 1:+.2%})",
                     " / ".join(f"{it.e_max * 1e3:.4f}" for it in h),
                     f"{h[0].e_rms * 1e3:.4f} -> {out.best.e_rms * 1e3:.4f}"])
    print("## Iterative learning control (benchmarks/ilc.py)\n")
    print("The reference line, lockstep in process, default effects. e_max [mm] per run "
          "(run 0: the exact feedforward); e_rms [mm] of run 0 and of the best run; the "
          "learned end-effector mass m_E [kg] and its error against the true nominal "
          f"{nominal:g} kg plus the payload.\n")
    print(table(["plant", "payload [kg]", "seed", "law", "status", "learned m_E [kg]",
                 "e_max per run [mm]", "e_rms [mm]"], rows))
    if solve:
        s = sorted(solve)
        ref = sorted(exact)[len(exact) // 2]
        warm = sorted(again)[len(again) // 2]
        print(f"\nA learning iteration's solve (the exact inversion of the commanded "
              f"trajectory at 5 ms knots), in the loop: median {s[len(s) // 2]:.3f} s, max "
              f"{s[-1]:.3f} s over {len(s)} iterations (the first ones on a newly learned "
              f"model run before its compiled functions exist); warm (the last iteration's "
              f"again, median of the cases): {warm:.3f} s, against {ref:.3f} s for a warm "
              f"exact inversion of the task on the same model: {warm / ref:.2f}x.\n")


if __name__ == "__main__":
    main()
