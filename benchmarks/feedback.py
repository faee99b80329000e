"""Per-sample compute of estimator + controller (real time): p50 / p99 over a run.

    python benchmarks/feedback.py [--payload 0.4] [--experiments] [--ukf-only]

``--experiments`` adds the feedback experiments (Figs. 5, 9, 12, 13, 15 on the reduced
plant; Figs. 5, 9, 15 on the finite-element plant; the plant's default effects) and the UKF's
error against the simulator's true state (per payload and
seed, RMS and max of the deformation, slider and end-effector errors, convergence from a
wrong initial deformation, NEES; plot ``--figures``/ukf_error.png, linked from the
Markdown); ``--ukf-only`` prints the UKF section alone.

Streams the reference line (exact feedforward, or the redefined w = 0.75 result for FL) on
the simulated rig and times ``controller.step`` (UKF step + control law + setpoint
integration, one compiled C call through ctypes) at every one of the 4001 samples. The
peer in the same run is the feedforward controller (array lookup only). Target: p99 below
the 0.5 ms sample time.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import sys
import time
from pathlib import Path

import numpy as np

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments_feedback import _plant, _result, run_closed_loop
from flexinv.client.feedback import FLController, LQRController

log = logging.getLogger("bench.feedback")
HERE = Path(__file__).resolve().parent


def measure(payload: float = 0.0, repeats: int = 2) -> dict:
    out = {}
    cases = (("ff", FeedforwardController, "exact", None),
             ("lqr", LQRController, "exact", None),
             ("fl", lambda: FLController(0.75), "redefined", 0.75))
    for name, factory, method, w in cases:
        model, result = _result(method, w)
        times = []
        for rep in range(repeats):
            run = run_closed_loop(factory(), model, result,
                                  _plant(model, payload, rep, {"electrics": False}))
            times.append(run.step_time[np.isfinite(run.step_time)][10:])  # first calls: setup
        st = np.concatenate(times) * 1e6
        out[name] = {"p50_us": float(np.percentile(st, 50)),
                     "p99_us": float(np.percentile(st, 99)),
                     "max_us": float(st.max()), "samples": int(st.size)}
        log.info("%s: p50 %.1f us, p99 %.1f us, max %.1f us", name, out[name]["p50_us"],
                 out[name]["p99_us"], out[name]["max_us"])
    out["machine"] = {"python": platform.python_version(), "cpu": platform.processor(),
                      "time": time.strftime("%Y-%m-%d %H:%M")}
    return out


def ukf_section(seeds: int, figures: Path) -> str:
    """Markdown of the UKF error experiment; writes its plot into ``figures``."""
    from flexinv.client.experiments_feedback import ukf_error_experiment, ukf_markdown
    from flexinv.client.plots import plot_ukf_errors

    exp = ukf_error_experiment(seeds=tuple(range(seeds)))
    figures.mkdir(parents=True, exist_ok=True)
    png = plot_ukf_errors(exp["runs"], figures / "ukf_error.png",
                          exp["settings"]["t_eval"], exp["settings"]["fraction"])
    try:  # a link relative to RESULTS.md (benchmarks/) when the plot lies below it
        link = png.resolve().relative_to(HERE).as_posix()
    except ValueError:
        link = png.resolve().as_posix()
    return ukf_markdown(exp, link)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--payload", type=float, default=0.0)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--json", action="store_true", help="JSON instead of Markdown")
    p.add_argument("--experiments", action="store_true",
                   help="also run the four experiments (Figs. 9, 12, 13, 15) and print "
                        "their tables, and the UKF error figures")
    p.add_argument("--ukf-only", action="store_true",
                   help="only the UKF error figures (no timing, no experiments)")
    p.add_argument("--ukf-seeds", type=int, default=3, help="seeds of the UKF figures")
    p.add_argument("--figures", type=Path, default=HERE / "figures",
                   help="directory of the experiments' plots and of the UKF error plot "
                        "(default benchmarks/figures)")
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
    if a.ukf_only:
        print(ukf_section(a.ukf_seeds, a.figures))
        return 0
    res = measure(a.payload, a.repeats)
    if a.json:
        sys.stdout.write(json.dumps(res, indent=1) + "\n")
        return 0
    from _common import machine, table

    print("## Feedback on the rig side: per-sample compute\n")
    print(f"Machine: {machine()}. One `controller.step` per 0.5 ms sample (UKF step, control "
          "law, setpoint integration: one compiled C call through ctypes) over the "
          f"reference line, {a.repeats} runs; the feedforward controller (an array lookup) "
          "is the peer.\n")
    print(table(["controller", "p50 [us]", "p99 [us]", "max [us]", "samples"],
                [[k, f"{v['p50_us']:.1f}", f"{v['p99_us']:.1f}", f"{v['max_us']:.0f}",
                  v["samples"]] for k, v in res.items() if k != "machine"]))
    print("\nTarget: p99 under 0.5 ms (500 us). These timings are upper bounds under the "
          "machine's load (its load average at the start is in the machine line above): "
          "where max or p99 exceed it while the feedforward peer's do too, the OS "
          "preempted the process. The experiments below are accuracies, not timings; the "
          "load does not change them.\n")
    if a.experiments:
        import re

        from flexinv.client.experiments_feedback import main as experiments

        # the reduced plant: every figure; the FE plant (link 2 as finite elements, the
        # same drives and effects): Figs. 5, 9, 14/15, its plots in figures/fe/
        for args, out, title in (
                ([], a.figures, "# Feedback experiments on the reduced plant (simulation)"),
                (["--plant", "fe", "--figures", "fig5,fig9,fig15"], a.figures / "fe",
                 "# Feedback experiments on the finite-element plant (simulation)")):
            experiments(["--out", str(out), *args])
            text = (out / "RESULTS.md").read_text(encoding="utf-8")
            if title:
                text = re.sub(r"^# .*", title, text, count=1)
            try:  # the plots' links, relative to RESULTS.md (benchmarks/) instead of out
                rel = out.resolve().relative_to(HERE).as_posix() + "/"
            except ValueError:
                rel = out.resolve().as_posix() + "/"
            print(re.sub(r"\]\(([\w.-]+\.png)\)", lambda m, r=rel: f"]({r}{m.group(1)})",
                         text))
        print(ukf_section(a.ukf_seeds, a.figures))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
