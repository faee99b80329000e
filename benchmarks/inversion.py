"""Rigid and redefined inversion of the reference line task in a warm process.

Figure: a multiple of real time, horizon length / wall time (target >= 50x for both).
"""

from __future__ import annotations

from _common import machine, progress, table, timed

from flexinv.client.examples import example_task
from flexinv.solvers.tasks import solve_task


def main() -> None:
    rows = []
    for name in ("line_rigid", "line_redefined"):
        doc = example_task(name)
        progress(f"{name}: warming up (first call compiles and caches)")
        st = solve_task(doc)
        horizon = float(st.result.t[-1] - st.result.t[0])
        med, best = timed(lambda d=doc: solve_task(d), repeat=10)
        rows.append([st.result.method, f"{horizon:.3f}", st.result.n_samples,
                     f"{med * 1e3:.1f}", f"{best * 1e3:.1f}", f"{horizon / med:.0f}x",
                     f"{st.result.diagnostics['constraint_residual_max']:.1e}"])
    print("## Rigid and redefined inversion\n")
    print(f"Machine: {machine()}. Reference line task, output every 0.5 ms, warm process "
          "(models built, functions compiled and cached); median of 10 runs of the full "
          "task path (`solve_task`: validation, inversion, Eq. 24, checks).\n")
    print(table(["method", "horizon [s]", "samples", "median [ms]", "best [ms]",
                 "real-time multiple (median)", "max constraint residual [m]"], rows))
    print("\nTarget: at least 50x real time for both.\n")


if __name__ == "__main__":
    main()
