"""The feedback experiments of paper Sects. 4.1.2 and 4.2 (Figs. 9, 12, 13, 14/15) in
simulation, three seeds each, and the closed-loop runner they share.

    python -m flexinv.client.experiments_feedback [--out DIR] [--seeds 3] [--quick]

writes ``DIR/RESULTS.md`` (tables), ``DIR/*.png`` (plots) and ``DIR/results.json``.

The rig is the simulated plant ``flexinv.plant_sim.Plant`` (forward minimal form with the
plant-only payload, friction, motor electrics, the P-PI-PI cascade at 0.5 ms, quantized
encoders, noisy strain gauges), driven in-process sample by sample by the rig loop of
``flexinv rig`` (``client/rig_loop.py``, pipeline depth 0). The tracking error is evaluated
on the simulator's true end-effector ``r_true`` (the paper needs a second, informed UKF for
that on the real rig).
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexinv.client.controller import Controller, FeedforwardController
from flexinv.client.rig_loop import PlantRig, run_loop
from flexinv.client.rig_report import RunRecord
from flexinv.plant_sim.sequencer import Tolerances
from flexinv.solvers.lqr import LQRDesignOptions
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------
# Closed loop
# --------------------------------------------------------------------------------------

def run_closed_loop(controller: Controller, model: Model, result: InversionResult,
                    plant, q0: np.ndarray | None = None, qd_i0: np.ndarray | None = None,
                    divergence: float = 0.05) -> RunRecord:
    """Stream ``result`` through ``controller`` on ``plant`` in process (the rig loop of
    ``flexinv rig``, pipeline depth 0), one setpoint per result sample.

    Parameters
    ----------
    controller : Controller
        Reset here with (model, result).
    model : Model
        The controller's (nominal) model.
    result : InversionResult
        The feedforward.
    plant : flexinv.plant_sim.plant.Plant
        Reset to ``q0`` (default: the result's first pose) with velocities ``qd_i0``.
    divergence : float
        End-effector error [m] beyond which the run stops and counts as diverged.

    Notes
    -----
    The rig's checks of each setpoint and the run's tolerances are off here: the
    experiments measure the control laws' own behaviour, divergence included (a rig would
    hold a diverging run earlier).
    """
    rig = PlantRig.around(plant, check_setpoints=False)
    rig.reset(result.q[0] if q0 is None else q0, qd_i0=qd_i0)
    return run_loop(rig, controller, model, result, delay=0, divergence=divergence,
                    name="in-process", tolerances=Tolerances(actuator=None,
                                                             end_effector=None))


# --------------------------------------------------------------------------------------
# The experiments
# --------------------------------------------------------------------------------------

LINE_TASK = "line_exact.json"


@dataclass(frozen=True)
class ExperimentOptions:
    """What the feedback experiments run."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """Sensor-noise seeds (three experiments per case, as the paper's bars)."""

    payload: float = 0.4
    """Unmodelled end-effector mass of Figs. 9, 14, 15 [kg]."""

    effects: dict = field(default_factory=dict)
    """PlantEffects overrides; empty (the default): the plant's defaults (friction, motor
    electrics at the model's supply voltage, sensor noise)."""

    plant: str = "reduced"
    """The simulated rig: ``reduced`` (:class:`flexinv.plant_sim.plant.Plant`, the model's
    forward dynamics) or ``fe`` (:class:`flexinv.plant_sim.fe_plant.FEPlant`, link 2 as
    finite elements, with the same drives and effects)."""

    w_values: tuple[float, ...] = (0.3, 0.75)
    """Output weights of Figs. 12 and 13."""

    pd_values: tuple[float, ...] = (0.0, 10.0)
    """P = D values of Figs. 12 to 15 (SI: 1/s^2 and 1/s): without PD and the paper's.
    Fig. 15 adds the controller's default gains (:data:`flexinv.client.feedback.FL_GAINS`)."""

    w_sweep: tuple[float, ...] = (0.75, 0.8, 0.85, 0.9, 0.93, 0.95, 0.96, 0.965)
    """Weights for the search of the FL stability limit (P = D = 10, nominal plant)."""


def _task(method: str, w: float | None = None) -> dict:
    from importlib import resources

    doc = json.loads(resources.files("flexinv.client.examples").joinpath(LINE_TASK)
                     .read_text(encoding="utf-8"))
    doc["method"] = method
    if w is not None:
        doc["w"] = float(w)
    return doc


@functools.lru_cache(maxsize=32)
def _result(method: str, w: float | None = None) -> tuple[Model, InversionResult]:
    from flexinv.solvers.tasks import model_for, prepare, solve_task
    from flexinv.solvers.trajectories import trajectory_from_document

    doc = _task(method if method != "adapted" else "exact", w if method != "adapted" else None)
    if method == "adapted":  # until "adapted" is registered in METHODS
        from flexinv.solvers.adaptation import solve_adapted
        from flexinv.solvers.options import AdaptedOptions, InversionTask

        task, _, model = prepare(doc)
        traj = trajectory_from_document(task["trajectory"], model.n_r)
        it = InversionTask(traj, tuple(task["horizon"]), task["sample_time"], float(w))
        return model_for(task), solve_adapted(model, it, AdaptedOptions())
    st = solve_task(doc)
    return st.model, st.result


def _plant(model: Model, payload: float, seed: int, effects: dict, plant: str = "reduced"):
    from flexinv.plant_sim.effects import PlantEffects
    from flexinv.plant_sim.plant import Plant

    e = PlantEffects(payload=payload, **effects)
    if plant == "fe":
        from flexinv.plant_sim.fe_plant import FEPlant

        return FEPlant(model, e, seed=seed)
    if plant != "reduced":
        raise ValueError(f"plant {plant!r} is not 'reduced' or 'fe'")
    return Plant(model, e, seed=seed)


def run_case(controller_factory: Callable[[], Controller], method: str, w: float | None,
             payload: float, seeds: tuple[int, ...], effects: dict, plant: str = "reduced"
             ) -> list[RunRecord]:
    """One bar of a figure: the same case over the seeds (``plant``: see
    :attr:`ExperimentOptions.plant`)."""
    model, result = _result(method, w)
    runs = []
    for seed in seeds:
        run = run_closed_loop(controller_factory(), model, result,
                              _plant(model, payload, seed, effects, plant))
        log.info("%s %s w=%s payload %.2f seed %d: %s%s", method,
                 getattr(controller_factory(), "name", "?"), w, payload, seed,
                 {k: round(v * 1e3, 4) for k, v in run.errors().items()},
                 " DIVERGED" if run.diverged else "")
        runs.append(run)
    return runs


def summarize(runs: list[RunRecord]) -> dict:
    """Mean e_rms, e_max over the seeds [m], per-seed values, divergence, step timing."""
    errs = [r.errors() for r in runs]
    st = np.concatenate([r.step_time[np.isfinite(r.step_time)] for r in runs])
    return {"e_rms": float(np.mean([e["e_rms"] for e in errs])),
            "e_max": float(np.mean([e["e_max"] for e in errs])),
            "e_rms_seeds": [e["e_rms"] for e in errs], "e_max_seeds": [e["e_max"] for e in errs],
            "diverged": [bool(r.diverged) for r in runs],
            "step_p50_us": float(np.percentile(st, 50) * 1e6),
            "step_p99_us": float(np.percentile(st, 99) * 1e6)}


def run_all(options: ExperimentOptions | None = None, out: Path | None = None,
            figures: tuple[str, ...] = ("fig5", "fig9", "fig12", "fig13", "fig15", "w_sweep")
            ) -> dict:
    """Figs. 5, 9, 12, 13, 14/15 and the w sweep (those named in ``figures``); returns the
    tables (and writes them).

    Fig. 15 has, beside the paper's FL on the redefined line (``redefined`` result, its
    reference r_d), the FL on the adapted line: the exact feedforward streamed, its
    reference r_re(q_ff; w) (Sect. 4.2, end), which removes the redefinition error r - r_re
    that FL cannot see (the paper's Figs. 14, 15 do not adapt)."""
    from flexinv.client.feedback import FL_GAINS, FLController, LQRController

    o = options or ExperimentOptions()
    S, E = o.seeds, o.effects
    tables: dict[str, dict] = {}
    runs: dict[str, list[RunRecord]] = {}

    def case(fig: str, label: str, factory, method, w, payload):
        rs = run_case(factory, method, w, payload, S, E, o.plant)
        tables.setdefault(fig, {})[label] = summarize(rs)
        runs[f"{fig}/{label}"] = rs

    # Fig. 5: the feedforwards on the nominal plant, actuator feedback only
    if "fig5" in figures:
        for method in ("rigid", "exact"):
            case("fig5", method, FeedforwardController, method, None, 0.0)
    # Fig. 9: feedforward (exact) vs feedforward + LQR, 0.4 kg unmodelled payload
    lqr = f"feedforward + LQR (default, R = {LQRDesignOptions().r_weight:g} I)"
    case("fig9", "feedforward", FeedforwardController, "exact", None, o.payload)
    case("fig9", lqr, LQRController, "exact", None, o.payload)
    case("fig9_nominal", "feedforward", FeedforwardController, "exact", None, 0.0)
    case("fig9_nominal", lqr, LQRController, "exact", None, 0.0)
    # Figs. 12 and 13: FL, nominal plant, original and adapted line
    for fig, method in (("fig12", "redefined"), ("fig13", "adapted")):
        if fig not in figures:
            continue
        for w in o.w_values:
            for pd in o.pd_values:
                case(fig, f"w = {w}, P = D = {pd:g}",
                     functools.partial(FLController, w, pd, pd), method, w, 0.0)
    # Figs. 14/15: payload, FL (w = 0.75) vs the feedforward of Fig. 9
    tables["fig15"] = {"feedforward (exact)": tables["fig9"]["feedforward"]}
    runs["fig15/feedforward (exact)"] = runs["fig9/feedforward"]
    P, D = FL_GAINS
    gains = [(pd, pd, f"P = D = {pd:g}") for pd in o.pd_values]
    gains.append((P, D, f"P = {P:g}, D = {D:g} (default)"))
    for line, method, w in (("", "redefined", 0.75), ("adapted line, ", "exact", None)):
        for p_gain, d_gain, text in gains:
            case("fig15", f"FL {line}w = 0.75, {text}",
                 functools.partial(FLController, 0.75, p_gain, d_gain), method, w, o.payload)
    # stability limit in w (P = D = 10, nominal, first seed)
    sweep = {}
    for w in (o.w_sweep if "w_sweep" in figures else ()):
        rs = run_case(functools.partial(FLController, w, 10.0, 10.0), "redefined", w, 0.0,
                      S[:1], E, o.plant)
        n = rs[0].r_desired.shape[0]  # the result's samples (not the final measurement)
        sweep[str(w)] = {**rs[0].errors(), "diverged": rs[0].diverged,
                         "qe_peak_mm": float(np.nanmax(np.abs(rs[0].x_true[:n, 0])) * 1e3)}
    tables["w_sweep"] = sweep
    tables["fl_notes"] = fl_notes(o.payload)
    if out is not None:
        write_report(tables, runs, Path(out), o)
    return tables


def fl_notes(payload: float, w: float = 0.75) -> dict:
    """What explains FL's results: the zero-dynamics eigenvalues at w (nominal and with
    ``payload``; pose-independent on the reference rig) [1/s] and the redefinition error
    max |r(q) - r_d| of the ``redefined`` result on the nominal model [m], which FL, holding
    r_re(q; w), does not see."""
    from flexinv.solvers.inverse_model import InverseModel
    from flexinv.solvers.zero_dynamics import zero_dynamics

    model, res = _result("redefined", w)
    r0 = res.r_desired[0]
    eig = {}
    for label, m in (("nominal", model), ("payload", model.with_payload(payload))):
        ev = np.asarray(zero_dynamics(InverseModel(m, w), r0).eigenvalues)
        top = ev[np.argmax(ev.real)]
        eig[label] = {"real": float(top.real), "imag": float(abs(top.imag)),
                      "damping": float(-top.real / abs(top))}
    return {"w": w, "payload": payload, "zero_dynamics": eig,
            "redefinition_error": float(np.linalg.norm(res.r - res.r_desired, axis=1).max())}


def _ratio_lines(tables: dict) -> list[str]:
    """The targets with the unmodelled payload: each feedback's e_max / the feedforward's."""
    ff = tables["fig9"]["feedforward"]["e_max"]
    rows = [(k, v) for k, v in tables["fig9"].items() if "LQR" in k]
    rows += [(k, v) for k, v in tables.get("fig15", {}).items() if k.startswith("FL")]
    lines = ["| case | e_max [mm] | / feedforward | at most 0.5 | diverged |",
             "|---|---|---|---|---|"]
    for name, r in rows:
        n_div = sum(r["diverged"])
        ratio = r["e_max"] / ff if not n_div else float("nan")
        verdict = "diverged" if n_div else ("holds" if ratio <= 0.5 else "no")
        lines.append(f"| {name} | {r['e_max'] * 1e3:.3f} | {ratio:.3f} | {verdict} | "
                     f"{n_div}/{len(r['diverged'])} |")
    return lines


def _fl_explanation(tables: dict) -> list[str]:
    n = tables["fl_notes"]
    zd = n["zero_dynamics"]
    f15 = tables.get("fig15", {})
    zero = [r for k, r in f15.items() if k.endswith("P = D = 0")]
    n_div = sum(sum(r["diverged"]) for r in zero)
    n_all = sum(len(r["diverged"]) for r in zero)
    nominal = ""
    rows = [(k, r) for k, r in tables.get("fig12", {}).items()
            if k == f"w = {n['w']}, P = D = 0"]
    if rows:  # the same law without the payload (Fig. 12)
        k, r = rows[0]
        nominal = (f" Without the payload (Fig. 12, {k}) it stays bounded: e_max "
                   f"{r['e_max'] * 1e3:.3f} mm, {sum(r['diverged'])} of "
                   f"{len(r['diverged'])} diverged.")
    return [
        f"FL with P = D = 0 diverged in {n_div} of {n_all} runs (both lines, all seeds). "
        "Without PD, Eq. 45 is v = r_ref'', so the output error obeys e'' = 0 plus the "
        "payload's and the estimate's disturbance: a double integrator with no restoring "
        "term, whose error grows without bound, while the zero dynamics at "
        f"w = {n['w']:g} are lightly damped (linearized: {zd['nominal']['real']:.2f} +- "
        f"{zd['nominal']['imag']:.1f}j 1/s nominal, {zd['payload']['real']:.2f} +- "
        f"{zd['payload']['imag']:.1f}j 1/s with {n['payload']:g} kg, damping ratio "
        f"{zd['payload']['damping']:.3f}). So the paper's ordering (FL without PD lowering "
        "the maximum error) is not reproduced here." + nominal,
        "",
        "On the redefined line FL holds r_re(q; w) = r_d, not the end effector: the "
        "redefined result's own redefinition error max |r(q) - r_d| on the nominal model is "
        f"{n['redefinition_error'] * 1e3:.3f} mm, which no gain removes (it bounds the rows "
        "of that line from below); the adapted line "
        "(the exact feedforward streamed, reference r_re(q_ff; w)) has none, and there the "
        "default gains halve the feedforward's error.",
    ]


def _md_table(rows: dict) -> list[str]:
    lines = ["| case | e_rms [mm] | e_max [mm] | e_max per seed [mm] | diverged |",
             "|---|---|---|---|---|"]
    for name, r in rows.items():
        seeds = ", ".join(f"{x * 1e3:.3f}" for x in r["e_max_seeds"])
        lines.append(f"| {name} | {r['e_rms'] * 1e3:.3f} | {r['e_max'] * 1e3:.3f} | {seeds} | "
                     f"{sum(r['diverged'])}/{len(r['diverged'])} |")
    return lines


def write_report(tables: dict, runs: dict, out: Path, o: ExperimentOptions) -> Path:
    """RESULTS.md, results.json and the plots into ``out``."""
    from flexinv.plant_sim.fe_plant import FEOptions

    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(tables, indent=1), encoding="utf-8")
    titles = {
        "fig5": "Fig. 5: rigid vs exact feedforward, nominal plant, actuator feedback only",
        "fig9": f"Fig. 9: exact feedforward vs feedforward + LQR, {o.payload} kg unmodelled "
                "payload",
        "fig9_nominal": "Fig. 9 (reference): the same on the nominal plant",
        "fig12": "Fig. 12: feedback linearization, nominal plant, original line",
        "fig13": "Fig. 13: feedback linearization, nominal plant, adapted line",
        "fig15": f"Figs. 14/15: FL (w = 0.75) vs exact feedforward, {o.payload} kg payload",
    }
    titles = {k: v for k, v in titles.items() if k in tables}
    plant = ("the reduced plant (the model's forward dynamics)" if o.plant == "reduced" else
             "the finite-element plant (FEPlant: link 2 as "
             f"{FEOptions().elements} Exudyn ANCF cable elements, the same drives)")
    lines = ["# Feedback experiments (simulation)", "",
             f"Simulated rig: {plant}, driven sample by sample in process (lockstep, the rig "
             f"loop of `flexinv rig`); seeds {list(o.seeds)}; plant effects "
             f"{o.effects or 'the defaults (friction, motor electrics at the supply, noise)'}; "
             "every controller with its defaults unless a row names its gains; the error is "
             "the exact end-effector error |r_true - r_d| of the simulator (means over the "
             "seeds).", ""]
    for key, title in titles.items():
        lines += [f"## {title}", "", *_md_table(tables[key]), "",
                  f"![{key}]({key}.png)", ""]
    lines += [f"## Targets: feedback with the {o.payload:g} kg unmodelled payload", "",
              "e_max of each feedback (mean over the seeds) against the exact feedforward's "
              "of Fig. 9 on the same plant and seeds; the target is at most half for LQR and "
              "for FL with PD.", "", *_ratio_lines(tables), "", *_fl_explanation(tables), ""]
    if tables["w_sweep"]:
        lines += ["## FL stability limit in w (P = D = 10, nominal plant, seed "
                  f"{o.seeds[0]})", "",
                  "| w | e_rms [mm] | e_max [mm] | peak qe [mm] | diverged |",
                  "|---|---|---|---|---|"]
    for w, r in tables["w_sweep"].items():
        lines.append(f"| {w} | {r['e_rms'] * 1e3:.3f} | {r['e_max'] * 1e3:.3f} | "
                     f"{r['qe_peak_mm']:.3f} | {r['diverged']} |")
    path = out / "RESULTS.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    _plots(tables, runs, out, titles)
    return path


def _plots(tables: dict, runs: dict, out: Path, titles: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for key, title in titles.items():
        fig, ax = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
        names = list(tables[key])
        x = np.arange(len(names))
        ax[0].bar(x - 0.2, [tables[key][n]["e_rms"] * 1e3 for n in names], 0.4, label="e_rms")
        ax[0].bar(x + 0.2, [tables[key][n]["e_max"] * 1e3 for n in names], 0.4, label="e_max")
        ax[0].set_xticks(x, names, rotation=20, fontsize=7, ha="right")
        ax[0].set_ylabel("error [mm]")
        for j, n in enumerate(names):
            if any(tables[key][n]["diverged"]):
                ax[0].text(j, 0.0, "diverged", rotation=90, ha="center", va="bottom",
                           fontsize=7)
        ax[0].legend()
        top = 0.0
        for n in names:  # the first seed's error over time (a diverged run: until it stops)
            r = runs[f"{key}/{n}"][0]
            m = min(r.k.size, r.r_desired.shape[0])
            e = np.linalg.norm(r.r_true[:m] - r.r_desired[:m], axis=1) * 1e3
            ax[1].plot(r.t[:m], e, label=n, lw=1)
            if not r.diverged:
                top = max(top, float(np.nanmax(e)))
        ax[1].set_xlim(0.9, 2.0)
        ax[1].set_ylim(0.0, 1.3 * top if top > 0 else None)
        ax[1].set_xlabel("t [s]")
        ax[1].set_ylabel("|r_true - r_d| [mm], first seed")
        ax[1].legend(fontsize=7)
        fig.suptitle(title, fontsize=9)
        fig.savefig(out / f"{key}.png", dpi=110)
        plt.close(fig)


# --------------------------------------------------------------------------------------
# UKF error figures: the estimator against the simulator's true state
# --------------------------------------------------------------------------------------

@dataclass
class UKFRun:
    """The UKF beside the open-loop exact feedforward on the simulated rig: one seed.

    Shapes: N samples, f_i independent coordinates (on the rig q_i = [qe, s1, s2]),
    f chain coordinates, f_o end-effector coordinates.
    """

    t: np.ndarray  # (N,) [s]
    x_true: np.ndarray  # (N, 2 f_i) plant's true [q_i, q_i'] [m, m/s]
    x_hat: np.ndarray  # (N, 2 f_i) the filter's estimate [m, m/s]
    x_std: np.ndarray  # (N, 2 f_i) sqrt(diag P) of the estimate [m, m/s]
    nees: np.ndarray  # (N,) e^T P^-1 e over [q_i, q_i'] (P: its 2 f_i block) [-]
    q_hat: np.ndarray  # (N, f) estimate in chain coordinates [m]
    r_true: np.ndarray  # (N, f_o) plant's exact end-effector [m]
    r_hat: np.ndarray  # (N, f_o) exact end-effector of q_hat (nominal kinematics) [m]
    names: list[str]  # names of the f_i independent coordinates
    elastic: list[int]  # positions of the elastic coordinates inside q_i
    actuated: list[int]  # positions of the actuated coordinates inside q_i
    payload: float  # unmodelled end-effector mass of the plant [kg]
    seed: int
    qe0: float  # the plant's initial deformation the filter does not know [m]


def run_ukf_open_loop(model: Model, result: InversionResult, plant, qe0: float = 2e-3,
                      n: int | None = None, options=None) -> UKFRun:
    """Stream ``result`` unchanged (feedforward) on ``plant``; run the UKF on its sensors.

    The plant starts at the result's first pose plus a deformation ``qe0`` on every elastic
    coordinate (a free vibration the drives do not see); the filter starts at the result's
    first pose, undeformed, with its default initial covariance. At sample k >= 1 the filter
    steps with the encoders and curvatures of t_k and the mean of the measured currents of
    t_{k-1} and t_k (as ``client/feedback.py`` does); at k = 0 it holds its initial estimate.
    The feedforward does not use the estimate, so the true trajectory is the same as without
    the filter.

    Parameters
    ----------
    model : Model
        The filter's (nominal) model.
    result : InversionResult
        The feedforward streamed (sample time = the filter's).
    plant : flexinv.plant_sim.plant.Plant
        The simulated rig (noise seed, payload, effects already chosen).
    qe0 : float
        Initial deformation error [m] (tip deflection; 2 mm, 4x the line's peak 0.5 mm).
    n : int, optional
        Number of samples (default: the whole result).
    options : flexinv.solvers.ukf.UKFOptions, optional
    """
    from flexinv.solvers.ukf import UKF

    ukf = UKF(model, options)
    q_ukf0 = result.q[0].copy()
    q_true0 = q_ukf0.copy()
    q_true0[model.elastic] += qe0
    sample = plant.reset(q_true0)
    ukf.reset(q_ukf0)
    ff = FeedforwardController()
    ff.reset(model, result)
    n = result.t.shape[0] if n is None else int(n)
    ni = ukf.n_i
    ind = list(ukf.fm.partition.independent)
    x_true, x_hat, x_std = (np.zeros((n, 2 * ni)) for _ in range(3))
    nees = np.zeros(n)
    q_hat = np.zeros((n, model.n_q))
    r_true = np.zeros((n, model.n_r))
    u_prev = sample.currents.copy()
    for k in range(n):
        if k:
            ukf.step(np.concatenate([sample.encoders, sample.curvatures]),
                     0.5 * (sample.currents + u_prev))
            u_prev = sample.currents.copy()
        x_true[k], x_hat[k], q_hat[k], r_true[k] = plant.x_i, ukf.x_i, ukf.q, sample.r_true
        P = ukf.P[:2 * ni, :2 * ni]
        x_std[k] = np.sqrt(np.diag(P))
        e = x_hat[k] - x_true[k]
        nees[k] = float(e @ np.linalg.solve(P, e))
        sp = ff.step(sample)
        sample = plant.step(sp.position, sp.velocity, sp.current)
    r_hat = np.array(model.r.map(n)(q_hat.T, 1.0)).T
    return UKFRun(result.t[:n].copy(), x_true, x_hat, x_std, nees, q_hat, r_true, r_hat,
                  [model.q_names[k] for k in ind], [ind.index(k) for k in model.elastic],
                  [ind.index(k) for k in model.actuated], float(plant.effects.payload),
                  int(plant.seed), float(qe0))


def convergence_time(t: np.ndarray, err: np.ndarray, threshold: float) -> float:
    """First time from which |err| stays below ``threshold`` to the end of the run [s].

    Returns nan when the last sample is not below it (never converged).
    """
    above = np.flatnonzero(np.abs(err) >= threshold)
    if above.size == 0:
        return float(t[0])
    if above[-1] == t.size - 1:
        return float("nan")
    return float(t[above[-1] + 1])


def ukf_errors(run: UKFRun, t_eval: float = 0.2, fraction: float = 0.1) -> dict[str, float]:
    """Error figures of one :class:`UKFRun` (SI units: m, m/s, s).

    ``qe_*`` and ``qed_*``: deformation coordinates and their velocities (the max over
    them for several), ``s_*`` and ``sd_*``: slider positions and velocities (over all
    sliders), ``ee_*``: the 2D
    end-effector error |r(q_hat) - r_true|. ``*_rms`` and ``*_max`` are taken over
    t >= ``t_eval`` (after the initial transient; the motion is inside). ``t_conv``: first
    time from which every deformation error stays below ``fraction`` of its initial value;
    ``qe0``, ``qe1``: the deformation error at t_0 and after the first filter step;
    ``nees_mean``: mean NEES over t >= t_eval (2 f_i for a consistent filter).
    """
    sel = run.t >= t_eval
    e = run.x_hat - run.x_true
    ni = run.x_true.shape[1] // 2
    el, act = run.elastic, run.actuated
    vel = [ni + j for j in act]

    def rms(a):
        return float(np.sqrt(np.mean(a[sel] ** 2)))

    def mx(a):
        return float(np.max(np.abs(a[sel])))

    ee = np.linalg.norm(run.r_hat - run.r_true, axis=1)
    t_conv = max(convergence_time(run.t, e[:, j], fraction * abs(e[0, j])) for j in el)
    return {"qe0": float(np.max(np.abs(e[0, el]))),
            "qe1": float(np.max(np.abs(e[1, el]))) if run.t.size > 1 else float("nan"),
            "qe_rms": max(rms(e[:, j]) for j in el), "qe_max": max(mx(e[:, j]) for j in el),
            "qed_rms": max(rms(e[:, ni + j]) for j in el),
            "qed_max": max(mx(e[:, ni + j]) for j in el),
            "s_rms": rms(e[:, act]), "s_max": mx(e[:, act]),
            "sd_rms": rms(e[:, vel]), "sd_max": mx(e[:, vel]),
            "ee_rms": rms(ee), "ee_max": mx(ee), "t_conv": t_conv,
            "nees_mean": float(np.mean(run.nees[sel])), "n_state": 2 * ni}


def ukf_error_experiment(seeds: tuple[int, ...] = (0, 1, 2),
                         payloads: tuple[float, ...] = (0.0, 0.4), qe0: float = 2e-3,
                         effects: dict | None = None, n: int | None = None,
                         t_eval: float = 0.2, fraction: float = 0.1, options=None
                         ) -> dict:
    """The UKF's error against the simulator's true state (the figures of its error).

    The reference line with the exact feedforward, open loop, on the simulated rig with
    sensor noise and encoder quantisation (the plant's defaults: 1 um encoders, strain
    gauges at 1 % of their range), per payload and seed; the filter (nominal model, so the
    payload is unmodelled) starts from a wrong initial deformation (``qe0``).

    Parameters
    ----------
    seeds : tuple of int
        Sensor-noise seeds.
    payloads : tuple of float
        Unmodelled end-effector masses of the plant [kg].
    qe0 : float
        Initial deformation error [m].
    effects : dict, optional
        PlantEffects overrides (default: ``ExperimentOptions().effects``, the plant's
        defaults, as in the other experiments).
    n : int, optional
        Samples per run (default: the whole 2 s line, 4001).
    t_eval, fraction : float
        See :func:`ukf_errors`.

    Returns
    -------
    dict
        ``{"cases": {label: {"payload", "seeds", "per_seed": [figures], "mean": figures}},
        "runs": {label: [UKFRun]}, "settings": {...}}``; figures as in :func:`ukf_errors`.
    """
    eff = ExperimentOptions().effects if effects is None else dict(effects)
    model, result = _result("exact")
    cases: dict[str, dict] = {}
    runs: dict[str, list[UKFRun]] = {}
    for payload in payloads:
        label = f"payload {payload:g} kg"
        rs, figs = [], []
        for seed in seeds:
            run = run_ukf_open_loop(model, result, _plant(model, payload, seed, eff), qe0, n,
                                    options)
            f = ukf_errors(run, t_eval, fraction)
            log.info("UKF %s seed %d: qe rms %.1f um, ee rms %.1f um, t_conv %.1f ms", label,
                     seed, f["qe_rms"] * 1e6, f["ee_rms"] * 1e6, f["t_conv"] * 1e3)
            rs.append(run)
            figs.append(f)
        mean = {k: float(np.mean([f[k] for f in figs])) for k in figs[0]}
        cases[label] = {"payload": payload, "seeds": list(seeds), "per_seed": figs,
                        "mean": mean}
        runs[label] = rs
    return {"cases": cases, "runs": runs,
            "settings": {"seeds": list(seeds), "payloads": list(payloads), "qe0": qe0,
                         "effects": eff, "t_eval": t_eval, "fraction": fraction,
                         "samples": int(runs[next(iter(runs))][0].t.size)}}


def ukf_markdown(exp: dict, figure: str | None = None) -> str:
    """Markdown section of :func:`ukf_error_experiment` (per seed and mean; um, mm/s, ms)."""
    s = exp["settings"]
    lines = [
        "## UKF: estimation error against the simulator's true state", "",
        f"Reference line, exact feedforward (open loop), {s['samples']} samples of 0.5 ms; "
        f"simulated rig with sensor noise and quantisation (1 um encoders, strain gauges at "
        f"1 % of range; effects {s['effects'] or 'defaults'}), seeds {s['seeds']}. The plant "
        f"starts with a {s['qe0'] * 1e3:g} mm tip deflection the filter does not know (it "
        "starts undeformed); its model is the nominal one (the payload is unmodelled). "
        f"RMS and max over t >= {s['t_eval']:g} s; t_conv: time from which the deformation "
        f"error stays below {s['fraction'] * 100:g} % of its initial value; NEES: mean of "
        "e^T P^-1 e over [q_i, q_i'] (its expectation for a consistent filter is "
        f"{exp['cases'][next(iter(exp['cases']))]['mean']['n_state']:.0f}).", "",
        "| case | seed | qe at t_0 / after 1 step [um] | qe rms / max [um] | "
        "qe' rms / max [mm/s] | s rms / max [um] | s' rms / max [mm/s] | "
        "end-effector rms / max [um] | t_conv [ms] | NEES |",
        "|---|---|---|---|---|---|---|---|---|---|"]

    def row(label, seed, f):
        return (f"| {label} | {seed} | {f['qe0'] * 1e6:.0f} / {f['qe1'] * 1e6:.1f} | "
                f"{f['qe_rms'] * 1e6:.1f} / {f['qe_max'] * 1e6:.1f} | "
                f"{f['qed_rms'] * 1e3:.2f} / {f['qed_max'] * 1e3:.2f} | "
                f"{f['s_rms'] * 1e6:.2f} / {f['s_max'] * 1e6:.2f} | "
                f"{f['sd_rms'] * 1e3:.2f} / {f['sd_max'] * 1e3:.2f} | "
                f"{f['ee_rms'] * 1e6:.1f} / {f['ee_max'] * 1e6:.1f} | "
                f"{f['t_conv'] * 1e3:.1f} | {f['nees_mean']:.2f} |")

    for label, c in exp["cases"].items():
        for seed, f in zip(c["seeds"], c["per_seed"], strict=True):
            lines.append(row(label, seed, f))
        lines.append(row(f"**{label}**", "mean", c["mean"]))
    lines += ["", "The strain gauges measure the deformation directly, so the first update "
              "already removes most of the initial error (column 3) and t_conv is one sample "
              "whenever that update lands below the threshold. A mean NEES below its "
              "expectation means a conservative filter (its P overstates the error: the "
              "encoder noise and the process noise are tuned larger than the plant's)."]
    if figure:
        lines += ["", f"![UKF error]({figure})"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/feedback", help="output directory")
    p.add_argument("--seeds", type=int, default=3, help="number of seeds (0, 1, ...)")
    p.add_argument("--plant-defaults", action="store_true",
                   help="the plant's default effects (the default; kept for old scripts)")
    p.add_argument("--no-electrics", action="store_true",
                   help="an ideal current amplifier instead of the motor electrics")
    p.add_argument("--plant", choices=("reduced", "fe"), default="reduced",
                   help="the simulated rig: the reduced model or the finite-element plant")
    p.add_argument("--figures", default="fig5,fig9,fig12,fig13,fig15,w_sweep",
                   help="comma-separated figures to run")
    p.add_argument("--quick", action="store_true", help="one seed, short w sweep")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    o = ExperimentOptions(seeds=tuple(range(1 if a.quick else a.seeds)),
                          effects={"electrics": False} if a.no_electrics else {},
                          plant=a.plant,
                          w_sweep=(0.85, 0.95) if a.quick else ExperimentOptions.w_sweep)
    run_all(o, Path(a.out), tuple(a.figures.split(",")))
    log.info("wrote %s", Path(a.out) / "RESULTS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
