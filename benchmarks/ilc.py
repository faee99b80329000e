"""Iterative learning control on top of stable inversion (``solvers/ilc.py``), printed as
a Markdown section, with the convergence histories as plots in ``benchmarks/figures/``.

The reference line (``client/examples/line_exact.json``) on the simulated rig in process
(lockstep, the plant's default effects, electrics on), three seeds, on the reduced plant
and on the finite-element plant (8 elements), with the unmodelled 0.4 kg payload and
without it: e_max and e_rms per run (run 0 is the exact feedforward). The law: the
end-effector mass learned from run 0 (``estimate_mass``: run 1 is the exact inversion on
the corrected model), then the model-inversion ILC on that model (gain 1, a 20 Hz
second-order Q-filter run forward and backward, no correction within 5 ms of the ends and
a 50 ms fade-in after it: "learned mass"). On the FE plant the learner's model takes the
geometric stiffening option (``model.options.geometric_stiffening``: the FE beam is
geometrically exact); the same law without it is one row, to show why. With the payload
the learning stops at the default tolerance (e_max <= 0.05 mm); without it every update
runs (tolerance 0), to show it does not make the exact feedforward worse; with the payload
also with seeded measurement and current noise. One row is the
ILC on the nominal model (a 2 Hz Q, a 0.2 s taper), which cannot learn the payload. Then
one learning iteration's solve time (the exact inversion of the commanded trajectory at 5
ms knots) against a warm exact inversion of the same task on the same model. Last, the
law's region: gain L and Q-filter cut-off f_c swept with the seeded noise on the reduced
plant (seeds 0, 1, 2) and, smaller, on the FE plant (seed 0), each learning with the
default tolerance (e_max <= 0.05 mm) and at most 5 updates: whether e_rms fell in every
run until the stop, and the stop rule.

Run: ``.venv/bin/python benchmarks/ilc.py [--quick] [--figures DIR]``; ``--quick``: one
seed, no FE plant. Nothing here is asserted (tests/test_ilc.py asserts).
"""

from __future__ import annotations

import argparse
import json
import os
from importlib import resources
from pathlib import Path

from _common import machine, progress, table, timed

from flexinv.client.learning import learn
from flexinv.solvers.ilc import _commanded_task
from flexinv.solvers.model import load_model
from flexinv.solvers.tasks import solve_task

HERE = Path(__file__).resolve().parent
#: the options of the "learned mass" law
LEARNED = {"estimate_mass": True, "bandwidth": 20.0, "taper": 0.005, "ramp": 0.05}
#: seeded noise that reaches the learning: white noise on the measured end-effector [m]
#: and on the drives' current measurement [A] (the default effects' only seeded noise is the
#: strain gauges', which the feedforward with actuator feedback does not read)
NOISE = {"measurement_noise": 5e-6, "effects": {"current_noise": 0.01}}
#: the learner's model options on the FE plant
STIFFENING = {"geometric_stiffening": True}
#: the sweep of the law (gain L, Q-filter cut-off [Hz]): the reduced plant with three seeds
SWEEP_GAINS = (0.25, 0.5, 1.0)
SWEEP_BANDWIDTHS = (5.0, 10.0, 20.0, 40.0, 80.0)
#: the smaller check on the FE plant (seed 0)
SWEEP_FE = ((0.5, 20.0), (1.0, 10.0), (1.0, 20.0), (1.0, 40.0), (1.0, 80.0), (1.0, 160.0))
#: the law on the nominal model (no mass learned; a 0.2 s taper), seed 0: its cut-off
#: must stay below the plant's first mode with the payload
SWEEP_NOMINAL = ((1.0, 2.0), (1.0, 5.0))


def _task(options: dict | None = None) -> dict:
    text = resources.files("flexinv.client.examples").joinpath("line_exact.json").read_text()
    doc = json.loads(text)
    if options:
        doc["model"]["options"] = dict(options)
    return doc


def _plot(histories: dict, path: Path) -> Path:
    """One panel per (plant, payload): e_max per run of every seed, log scale."""
    from flexinv.client.plots import pyplot

    plt = pyplot()
    keys = list(histories)
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        for seed, out in histories[key]:
            ax.semilogy([it.k for it in out.history],
                        [it.e_max * 1e3 for it in out.history], "o-", label=f"seed {seed}")
        ax.axhline(0.05, color="grey", ls=":", label="0.05 mm")
        ax.set(title=f"{key[0]}, payload {key[1]:g} kg", xlabel="run k",
               ylabel="e_max [mm]")
        ax.legend(fontsize="small")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _monotone(out) -> bool:
    e = [it.e_rms for it in out.history]
    return all(b < a for a, b in zip(e, e[1:], strict=False))


def sweep(iterations: int) -> tuple[list, dict]:
    """The law's region: one learning per (plant, gain, cut-off, seed) with the seeded
    noise and the default tolerance. Returns the table's rows and, per (plant, gain,
    cut-off), whether every seed converged monotonically."""
    cases = [("reduced", g, b, s) for g in SWEEP_GAINS for b in SWEEP_BANDWIDTHS
             for s in (0, 1, 2)]
    cases += [("fe", g, b, 0) for g, b in SWEEP_FE]
    cases += [("reduced, nominal model", g, b, 0) for g, b in SWEEP_NOMINAL]
    groups: dict = {}
    for plant, gain, bw, seed in cases:
        progress(f"ilc sweep: {plant} gain {gain} Q {bw} Hz seed {seed}")
        opts = STIFFENING if plant == "fe" else None
        law = {} if "nominal" in plant else LEARNED
        out = learn(_task(opts), plant=plant.split(",")[0], payload=0.4, seed=seed,
                    iterations=iterations, **{**law, **NOISE, "gain": gain, "bandwidth": bw})
        groups.setdefault((plant, gain, bw), []).append((seed, out))
    rows, region = [], {}
    for (plant, gain, bw), outs in groups.items():
        ok = all(o.status == "converged" and _monotone(o) for _, o in outs)
        region[(plant, gain, bw)] = ok
        rows.append([plant, gain, bw, ", ".join(str(s) for s, _ in outs),
                     " / ".join(f"{o.status} ({o.iterations})" for _, o in outs),
                     " / ".join("yes" if _monotone(o) else "no" for _, o in outs),
                     " / ".join(f"{o.best.e_max * 1e3:.4f}" for _, o in outs),
                     " / ".join(f"{o.best.e_rms * 1e3:.4f}" for _, o in outs),
                     "yes" if ok else "no"])
    return rows, region


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--quick", action="store_true")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--no-sweep", action="store_true", help="without the law's sweep")
    p.add_argument("--figures", type=Path, default=HERE / "figures",
                   help="where the convergence plot goes (default benchmarks/figures)")
    a = p.parse_args()
    started = machine()
    seeds = (0,) if a.quick else (0, 1, 2)
    plants = ("reduced",) if a.quick else ("reduced", "fe")
    # (plant, payload, seed, law, learning options, model options, tolerance or None)
    cases = [("reduced", 0.4, 0, "nominal model", {}, None, None)]
    for payload in (0.4, 0.0):
        for plant in plants:
            opts = STIFFENING if plant == "fe" else None
            law = "learned mass" + (", stiffening" if opts else "")
            cases += [(plant, payload, s, law, LEARNED, opts, None if payload else 0.0)
                      for s in seeds]
    for plant in plants:  # the seeds matter here: the default effects' noise is the gauges'
        opts = STIFFENING if plant == "fe" else None
        cases += [(plant, 0.4, s, "learned mass, noise" + (", stiffening" if opts else ""),
                   {**LEARNED, **NOISE}, opts, None) for s in seeds]
    if not a.quick:
        cases.insert(1, ("fe", 0.4, 0, "learned mass, linear model", LEARNED, None, None))
    nominal = load_model("flexible_parallel_robot").parameters["m_E"]
    rows, solve, exact, again, histories = [], [], [], [], {}
    for plant, payload, seed, law, extra, mopts, tol in cases:
        progress(f"ilc: {plant} payload {payload} seed {seed} {law}")
        more = {} if tol is None else {"tol": tol}
        out = learn(_task(mopts), plant=plant, payload=payload, seed=seed,
                    iterations=a.iterations, **extra, **more)
        if law.startswith("learned mass") and "linear" not in law and "noise" not in law:
            histories.setdefault((plant, payload), []).append((seed, out))
        h = out.history
        first = 2 if out.parameters else 1  # run 1: the corrected model's
        solve += [it.solve_time for it in h[first:]]
        if len(h) > first:
            # warm: the exact inversion of the task and the last iteration's inversion
            # again, both on the model the iterations inverted
            corrected = _task(mopts)
            corrected["model"]["parameters"] = dict(out.parameters)
            last = _commanded_task(corrected, out.t, h[-1].result.r_desired,
                                   out.options.knot_spacing)
            exact.append(timed(lambda c=corrected: solve_task(c), repeat=3)[0])
            again.append(timed(lambda d=last: solve_task(d), repeat=3)[0])
        mass = out.parameters.get("m_E")
        rows.append([plant, payload, seed, law, out.status,
                     "-" if mass is None else f"{mass:.4f} ({mass / (nominal + payload) - 1:+.2%})",
                     " / ".join(f"{it.e_max * 1e3:.4f}" for it in h),
                     " / ".join(f"{it.e_rms * 1e3:.4f}" for it in h)])
    png = _plot(histories, a.figures / "ilc_convergence.png")
    print("## Iterative learning control (benchmarks/ilc.py)\n")
    print("The reference line, lockstep in process, default effects. e_max and e_rms [mm] "
          "per run (run 0: the exact feedforward; with the payload the learning stops at "
          "e_max <= 0.05 mm, without it every update runs); the learned end-effector mass "
          f"m_E [kg] and its error against the true nominal {nominal:g} kg plus the payload "
          "(\"-\": none learned, the model's mass explains run 0 as well). \"learned mass\": "
          "Q 20 Hz, gain 1, taper 5 ms, ramp 50 ms; on the FE plant the learner's model has "
          "the geometric stiffening option; \"noise\": 5 um white noise on the measured "
          "end-effector and 10 mA on the drives' current measurement, seeded (the default "
          "effects' only seeded noise is the strain gauges', which the feedforward with "
          "actuator feedback does not read, so the other rows are the same for every "
          "seed). The convergence histories: "
          f"[figures/{png.name}](figures/{png.name}).\n")
    print(table(["plant", "payload [kg]", "seed", "law", "status", "learned m_E [kg]",
                 "e_max per run [mm]", "e_rms per run [mm]"], rows))
    if solve:
        s = sorted(solve)
        ref = sorted(exact)[len(exact) // 2]
        warm = sorted(again)[len(again) // 2]
        print(f"\nA learning iteration's solve (the exact inversion of the commanded "
              f"trajectory at 5 ms knots), in the loop: median {s[len(s) // 2]:.3f} s, max "
              f"{s[-1]:.3f} s over {len(s)} iterations (the first ones on a newly learned "
              f"model run before its compiled functions exist); warm (the last iteration's "
              f"again, median of the cases): {warm:.3f} s, against {ref:.3f} s for a warm "
              f"exact inversion of the task on the same model: {warm / ref:.2f}x (the "
              f"target: one iteration's solve at most 2x an exact inversion; both timings "
              f"under the same load).\n")
    if not (a.quick or a.no_sweep):
        _print_sweep(a.iterations)
    print(f"This section is one run of `benchmarks/ilc.py` alone: {started}; load average "
          f"{os.getloadavg()[0]:.2f} at its end. The timings are upper bounds on the shared "
          "machine; the errors are not affected by the load.\n")


def _print_sweep(iterations: int) -> None:
    rows, region = sweep(iterations)
    print("### The law's region: gain and Q-filter cut-off, three seeds\n")
    print("The reduced plant with the 0.4 kg payload and the seeded noise (5 um on the "
          "measured end effector, 10 mA on the current), seeds 0, 1, 2; on the FE plant "
          "(learner's model with the geometric stiffening) seed 0 only. The law as above "
          "(mass learned from run 0, zero zone 5 ms, ramp 50 ms) with the gain L and the "
          "cut-off f_c of each row; \"nominal model\": no mass learned, a 0.2 s taper; "
          "the default tolerance (e_max <= 0.05 mm), at most "
          f"{iterations} updates. Per seed: the stop rule (updates run), whether e_rms "
          "fell in every run, the best run's e_max and e_rms [mm]; \"converged, "
          "monotone\": every "
          "seed converged with e_rms falling in every run.\n")
    print(table(["plant", "gain L", "f_c [Hz]", "seeds", "status (updates)",
                 "e_rms falling", "best e_max [mm]", "best e_rms [mm]",
                 "converged, monotone"], rows))
    inside = sorted(k for k, ok in region.items() if ok)
    outside = sorted(k for k, ok in region.items() if not ok)
    print(f"\nMonotone convergence: {len(inside)} of {len(region)} settings"
          + (f"; not: {', '.join(f'{p} L {g:g} f_c {b:g} Hz' for p, g, b in outside)}"
             if outside else "") + ".\n")


if __name__ == "__main__":
    main()
