"""``flexinv demo``: the main job end to end on the embedded defaults.

Solves the reference line (``client/examples/line_exact.json``) with the three methods of
Table 1, prints a comparison and writes plots to ``out/demo``. Where the simulated rig and the
service are installed it also streams the three feedforwards to the plant over Zenoh on
loopback (the paper's Fig. 5) and answers the exact task through the service.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from flexinv.client import io
from flexinv.client.examples import example_task

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the main job end to end on the embedded defaults",
                       description="Solve the reference line with rigid, redefined and "
                                   "exact inversion, compare, plot; stream to the simulated "
                                   "rig over Zenoh where available.")
    p.add_argument("--out", default="out/demo", help="directory for plots and results")
    p.add_argument("--quick", action="store_true", help="skip the rig and service steps")
    p.set_defaults(func=run)


def say(msg: str) -> None:
    """Progress for a person: demo output is the human-facing product, on stdout."""
    print(msg, flush=True)


def inversion_table(out: Path) -> dict:
    from flexinv.solvers.tasks import solve_task

    say("== 1. Model inversion of the reference line (0, -0.55) -> (0.2, -0.35) m in 0.5 s ==")
    say("   (the first run on a machine compiles the solver functions into ~/.cache/flexinv)")
    solved = {}
    for name in ("line_rigid", "line_redefined", "line_exact"):
        t0 = time.perf_counter()
        st = solve_task(example_task(name))
        solved[st.result.method] = (st, time.perf_counter() - t0)
    rows = []
    for method, (st, wall) in solved.items():
        res = st.result
        t = res.t
        t_start = 1.0
        pre = (t > t_start - 0.05) & (t < t_start)
        rows.append((method, wall, np.abs(res.u).max(), np.abs(res.q[:, 0]).max() * 1e3,
                     np.abs(res.u[pre]).max(), res.diagnostics.get("w", "-")))
    say(f"   {'method':10s} {'solve [s]':>9s} {'peak |u| [A]':>12s} {'peak |qe| [mm]':>14s} "
        f"{'max |u| in the 50 ms before r_d moves [A]':>42s}")
    for method, wall, umax, qmax, upre, _ in rows:
        say(f"   {method:10s} {wall:9.3f} {umax:12.3f} {qmax:14.3f} {upre:42.2e}")
    say("   exact: the currents rise before the end-effector moves (preactuation) and the "
        "link bends by several mm; rigid knows no deformation.")
    out.mkdir(parents=True, exist_ok=True)
    try:
        from flexinv.client.plots import plot_comparison, plot_result

        plot_result(solved["exact"][0].result, out / "exact.png")
        plot_comparison({m: st.result for m, (st, _) in solved.items()},
                        out / "comparison.png")
        say(f"   plots: {out / 'exact.png'}, {out / 'comparison.png'}")
    except ImportError:
        say("   (install the plot extra for pictures: pip install 'flexinv[plot]')")
    return {m: st for m, (st, _) in solved.items()}


def run(args: argparse.Namespace) -> int:
    io.check_outputs(args, dirs=("out",))
    out = Path(args.out)
    inversion_table(out)
    if args.quick:
        return 0
    through_the_service(out)
    fig5(out)
    return 0


def through_the_service(out: Path) -> None:
    """Start the service on loopback, solve the exact line over Zenoh and over HTTP, and
    answer the repeat from the store."""
    import json

    from flexinv.client.remote import HttpClient, ZenohClient
    from flexinv.client.rig_stream import free_port
    from flexinv.schemas import json_io
    from flexinv.service.app import Service
    from flexinv.service.config import ServiceConfig

    say("\n== 2. The trajectory service: Zenoh queryable and HTTP on loopback, 2 worker "
        "processes, SQLite result store ==")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    store = out / "results.sqlite3"
    for old in out.glob("results.sqlite3*"):  # a fresh store: the first answer is a solve
        old.unlink()
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh_listen=(endpoint,), workers=2,
                        store=str(store))
    task = example_task("line_exact")
    with Service(cfg) as svc, ZenohClient(connect=(endpoint,), timeout=120) as zc, \
            HttpClient(svc.http_url, timeout=120) as hc:
        say(f"   serving on {endpoint} (Zenoh) and {svc.http_url} (HTTP)")
        rows = []
        for label, call in (("Zenoh get flexinv/inversion/flexible_parallel_robot",
                             lambda: zc.submit(task)),
                            ("HTTP POST /v1/inversions", lambda: hc.submit(task)),
                            ("Zenoh, the same task again", lambda: zc.submit(task))):
            t0 = time.perf_counter()
            data = call()
            rows.append((label, time.perf_counter() - t0, json_io.loads(data)))
        for label, wall, doc in rows:
            say(f"   {label:52s} {wall * 1e3:8.1f} ms  id {doc['id'][:12]}  "
                f"{doc['message']}")
        ids = {doc["id"] for _, _, doc in rows}
        say(f"   one result (ids equal: {len(ids) == 1}): the first request solved it in a "
            "worker, the next two were answered from the store")
        (out / "exact_via_service.json").write_text(json.dumps(rows[0][2]), encoding="utf-8")


def fig5(out: Path) -> None:
    """The paper's Fig. 5 in simulation: each feedforward streamed to the simulated rig."""
    from flexinv.client.experiments import run_fig5

    say("\n== 3. The paper's Fig. 5 in simulation: feedforward with actuator feedback only, "
        "streamed sample by sample over Zenoh (peer mode, loopback, lockstep) to the simulated "
        "rig (cascade control, friction, motor electrics, sensor noise) ==")
    say("   default plant effects: the model's drives (R, L) at its 72 V supply, friction, "
        "sensor noise")
    default = run_fig5(plot_dir=out / "fig5")
    say(indent(default["markdown"]))
    say("   The reference line needs up to 49.3 V on motor 1 (back-EMF kF s1' = 48.9 V at its "
        "peak speed of 1.63 m/s), well within the supply.")
    say(f"   plots: {out / 'fig5'}/")


def indent(text: str) -> str:
    return "\n".join("   " + line for line in text.splitlines())
