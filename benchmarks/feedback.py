"""Per-sample compute of estimator + controller (issue 6, Real time): p50 / p99 over a run.

    python benchmarks/feedback.py [--payload 0.4]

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

import numpy as np

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments_feedback import _plant, _result, run_closed_loop
from flexinv.client.feedback import FLController, LQRController

log = logging.getLogger("bench.feedback")


def measure(payload: float = 0.0, repeats: int = 2) -> dict:
    out = {}
    cases = (("ff", FeedforwardController, "exact", None),
             ("lqr", LQRController, "exact", None),
             ("fl", lambda: FLController(0.75, 10.0, 10.0), "redefined", 0.75))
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--payload", type=float, default=0.0)
    p.add_argument("--repeats", type=int, default=2)
    a = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    res = measure(a.payload, a.repeats)
    sys.stdout.write(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
