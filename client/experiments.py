"""The paper's Fig. 5 in simulation: rigid, redefined (w = 0.9625) and exact feedforward with
actuator feedback only, streamed over Zenoh to a ``flexinv sim`` subprocess.

:func:`run_fig5` is what ``flexinv demo`` and ``benchmarks/plant.py`` call.
"""

from __future__ import annotations

import json
import logging
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from flexinv.client.rig_report import aligned, plot_run, report
from flexinv.client.rig_stream import spawned_sim, stream
from flexinv.solvers.tasks import solve_task
from flexinv.zenoh_config import zenoh_config

log = logging.getLogger(__name__)

METHODS = ("rigid", "redefined", "exact")


def line_task(method: str, horizon: tuple[float, float] | None = None) -> dict[str, Any]:
    """The reference line task (``client/examples/line_<method>.json``), optionally on a
    shorter horizon [s]."""
    text = resources.files("flexinv.client.examples").joinpath(
        f"line_{method}.json").read_text(encoding="utf-8")
    doc = json.loads(text)
    if horizon is not None:
        doc["horizon"] = [float(horizon[0]), float(horizon[1])]
    return doc


def run_fig5(seeds=(0, 1, 2), payload: float = 0.0, horizon=None, clock: str = "lockstep",
             *, effects: dict[str, Any] | None = None, plot_dir: str | Path | None = None,
             delay: int | None = None, rig: str = "fig5") -> dict[str, Any]:
    """Run the Fig. 5 comparison end to end over Zenoh on loopback.

    Parameters
    ----------
    seeds : sensor-noise seeds, one run per method and seed.
    payload : unmodelled end-effector payload of the plant [kg].
    horizon : (t0, t1) [s] to shorten the task's horizon (tests), None for [0, 2] s.
    clock : the plant's clock, ``lockstep`` or ``realtime``.
    effects : PlantEffects changes (``{"v_max": 60.0}``), default: the defaults.
    plot_dir : write the path plot (all methods) and the per-run plots of seed 0 there.

    Returns
    -------
    dict
        ``runs``: one report per (method, seed); ``table``: per method the mean over the
        seeds of e_rms and e_max [m] (and the per-seed values); ``ratio_rigid_exact``:
        e_max(rigid) / e_max(exact); ``markdown``: the table as Markdown; ``payload``,
        ``effects``, ``clock``.
    """
    import zenoh

    solved = {m: solve_task(line_task(m, horizon)) for m in METHODS}
    runs, records = [], {}
    with spawned_sim(rig, clock, payload, int(seeds[0]) if seeds else 0, effects) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            for m in METHODS:
                st = solved[m]
                for seed in seeds:
                    rec = stream(st.result, st.model, rig, session=session, clock=clock,
                                 delay=delay, reset=True, seed=int(seed), timeout=20.0)
                    rep = report(rec, st.result, st.model)
                    rep["seed"] = int(seed)
                    runs.append(rep)
                    records.setdefault(m, rec)
                    log.info("%s seed %d: e_rms %.4g mm e_max %.4g mm", m, seed,
                             rep["e_rms"] * 1e3, rep["e_max"] * 1e3)
    table = {}
    for m in METHODS:
        rs = [r for r in runs if r["method"] == m]
        table[m] = {"e_rms": float(np.mean([r["e_rms"] for r in rs])),
                    "e_max": float(np.mean([r["e_max"] for r in rs])),
                    "e_rms_seeds": [r["e_rms"] for r in rs],
                    "e_max_seeds": [r["e_max"] for r in rs],
                    "actuator_e_max": np.max([r["actuators"]["e_max"] for r in rs],
                                             axis=0).tolist(),
                    "underruns": int(sum(r["underruns"] for r in rs))}
    ratio = table["rigid"]["e_max"] / max(table["exact"]["e_max"], 1e-300)
    out = {"payload": payload, "clock": clock, "effects": dict(effects or {}),
           "seeds": list(seeds), "runs": runs, "table": table, "ratio_rigid_exact": ratio}
    out["markdown"] = markdown_table(out)
    if plot_dir is not None:
        plot_fig5(solved, records, plot_dir)
    return out


def markdown_table(fig5: dict[str, Any]) -> str:
    """The Fig. 5 table (means over the seeds, mm) as Markdown."""
    eff = ", ".join(f"{k}={v}" for k, v in fig5["effects"].items()) or "default effects"
    lines = [f"payload {fig5['payload']} kg, {eff}, {fig5['clock']}, seeds "
             f"{fig5['seeds']}", "",
             "| feedforward | e_rms [mm] | e_max [mm] | e_max per seed [mm] |",
             "|---|---|---|---|"]
    names = {"rigid": "rigid", "redefined": "redefined (w = 0.9625)", "exact": "exact"}
    for m, row in fig5["table"].items():
        seeds = ", ".join(f"{x * 1e3:.3f}" for x in row["e_max_seeds"])
        lines.append(f"| {names[m]} | {row['e_rms'] * 1e3:.3f} | {row['e_max'] * 1e3:.3f} "
                     f"| {seeds} |")
    lines.append("")
    lines.append(f"e_max rigid / exact = {fig5['ratio_rigid_exact']:.1f}")
    return "\n".join(lines)


def plot_fig5(solved, records, directory: str | Path) -> Path:
    """The path plot of Fig. 5 b (desired and measured exact end-effector, all methods)."""
    from flexinv.client.plots import pyplot

    plt = pyplot()
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
    styles = {"rigid": ":", "redefined": "-.", "exact": "-"}
    rd = None
    for m, rec in records.items():
        res = solved[m].result
        j, k = aligned(rec, res)
        r = rec.r_true[k]
        rd = res.r_desired[j]
        e = np.linalg.norm(r - rd, axis=1)
        ax[0].plot(r[:, 0] * 1e3, r[:, 1] * 1e3, styles[m], label=m)
        ax[1].plot(res.t[j], e * 1e3, styles[m], label=m)
        plot_run(rec, res, d / m, solved[m].model)
    if rd is not None:
        ax[0].plot(rd[:, 0] * 1e3, rd[:, 1] * 1e3, "k--", lw=0.8, label="desired")
    ax[0].set_xlabel("x [mm]")
    ax[0].set_ylabel("y [mm]")
    ax[0].axis("equal")
    ax[0].set_title("exact end-effector path")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel("|r - r_d| [mm]")
    ax[1].set_yscale("log")
    ax[1].set_title("end-effector error")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(fontsize=8)
    p = d / "fig5_path.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
