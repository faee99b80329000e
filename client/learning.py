"""Iterative learning control on the simulated rig in this process (``flexinv learn``).

:func:`learn` runs the learning law of :mod:`flexinv.solvers.ilc` with each run streamed
through the one rig loop (:func:`flexinv.client.rig_loop.run_loop`, feedforward with
actuator feedback, the lockstep clock) to the simulated plant: the reduced plant
(``plant_sim/plant.py``) or the finite-element one (``plant_sim/fe_plant.py``). The measured
end-effector is the simulator's true one, plus optional white measurement noise.

With a service (``service=``, ``flexinv learn --zenoh-connect``) every run's inversion is
solved on a replica, which stores its result, and every run's measurement is stored there
too, as the learning's *record* of that run (:func:`run_record`: its measured end effector,
e_rms, e_max, the correction and the ids of run 0 and of the previous run), keyed by the
learning's id (:func:`learning_id`: the task, the learning options and the rig) and the
run's result id; the record of the last run also holds how the learning stopped. A
learning run again with the same id resumes: a run whose result and record are stored is
not run on the rig again (its stored measurement is taken, and its inversion is answered
from the store), so a learning that was interrupted goes on from its last stored run, and
the report of a learning is rebuilt from the store alone (:func:`report_from_records`).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import asdict, fields, replace
from typing import Any

import numpy as np

from flexinv.client.controller import FeedforwardController
from flexinv.client.rig_checks import check_result
from flexinv.client.rig_loop import PlantRig, run_loop
from flexinv.client.rig_report import aligned
from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import SOLVER_VERSION
from flexinv.solvers.ilc import Iteration, LearningOptions, LearningResult, learn_task
from flexinv.solvers.result import InversionResult
from flexinv.solvers.tasks import prepare

log = logging.getLogger(__name__)

__all__ = ["PLANTS", "ideal_prediction", "learn", "learning_id", "learning_id_of",
           "plot_learning", "report_from_records", "run_record", "run_seed"]

#: the simulated plants a learning runs on
PLANTS = ("reduced", "fe")


def run_seed(seed: int, k: int) -> int:
    """The noise seed of run ``k`` of a learning with ``seed``: independent streams, so no
    run repeats another's noise (a repeated noise would be learned as if it were error)."""
    return int(np.random.SeedSequence([seed, k]).generate_state(1)[0])


def learn(task: dict[str, Any], *, iterations: int = 5, gain: float = 1.0,
          bandwidth: float = 2.0, order: int = 2, tol: float = 5e-5, taper: float = 0.2,
          ramp: float | None = None, estimate_mass: bool = False,
          knot_spacing: float = 0.005, payload: float = 0.0, seed: int = 0, plant: str = "reduced",
          effects=None, elements: int = 8, measurement_noise: float = 0.0,
          callback=None, service=None, documents=None, base=None) -> LearningResult:
    """Learn a repetitive task's feedforward on the simulated rig in this process.

    Parameters
    ----------
    task : dict
        A task document of method ``exact``; its model a name, a model document inline, a
        ``"file"`` (relative to ``base``) or a name of ``documents``.
    iterations, gain, bandwidth, order, tol, taper, ramp, estimate_mass, knot_spacing
        The learning options (:class:`flexinv.solvers.ilc.LearningOptions`): most learning
        updates, gain L in (0, 1], Q-filter cut-off [Hz] and order, e_max tolerance [m],
        the correction's zero zone at the ends and its fade-in after it [s], learn the
        end-effector mass from run 0, knot spacing of the commanded trajectory [s].
    payload : float
        Unmodelled end-effector payload of the plant [kg].
    seed : int
        Noise seed; run k uses :func:`run_seed` (seed, k).
    plant : {"reduced", "fe"}
        The simulated plant: the reduced model's or the finite-element rig.
    effects : PlantEffects or dict, optional
        Plant-only effects (a dict: changes of the defaults); default: the defaults.
    elements : int
        ``plant="fe"``: elements of the flexible link.
    measurement_noise : float
        Std of white noise added to the measured end-effector [m] (an external
        measurement's noise; the simulator's own end-effector is exact).
    callback : callable, optional
        Called with each :class:`flexinv.solvers.ilc.Iteration` as it completes.
    service : ZenohClient or HttpClient, optional
        An open client of the service (``flexinv.client.remote``): every run's inversion
        is solved on a replica, which stores it under its result id with the learning's
        record (:func:`flexinv.solvers.ilc.learn_task`, ``solve``), and every run's
        measurement as the learning's record of it (:func:`run_record`); the runs already
        recorded under this learning's id are taken from there, not run again (the
        result's ``resumed``); None: in this process.
    documents : mapping, optional
        Model documents by name (``flexinv learn --models DIR``).
    base : str or Path, optional
        The folder a ``model.file`` is relative to (the task file's).

    Returns
    -------
    LearningResult

    Raises
    ------
    FlexinvError
        ``invalid_task`` for a bad option or plant; ``limit_exceeded`` / ``invalid_task``
        when the rig refuses the first run.
    """
    options, task, task_id, model, eff, described = _plan(
        task, iterations=iterations, gain=gain, bandwidth=bandwidth, order=order, tol=tol,
        taper=taper, ramp=ramp, estimate_mass=estimate_mass, knot_spacing=knot_spacing,
        payload=payload, seed=seed, plant=plant, effects=effects, elements=elements,
        measurement_noise=measurement_noise, documents=documents, base=base)
    if plant == "fe":
        from flexinv.plant_sim.fe_plant import FEOptions, FEPlant

        sim = FEPlant(model, eff, seed=seed, options=FEOptions(elements=elements))
    else:
        from flexinv.plant_sim.plant import Plant

        sim = Plant(model, eff, seed=seed)
    rig = PlantRig.around(sim)
    lid = learning_id(task_id, options, described)
    store = service if hasattr(service, "put_learning") else None
    stored = {} if store is None else {
        (rec["iteration"], rec["result"]): rec for rec in store.learnings(lid)
        if rec.get("learning") == lid and isinstance(rec.get("measured"), dict)}
    measured: dict[int, np.ndarray] = {}
    resumed: list[int] = []

    def run(result: InversionResult, k: int) -> np.ndarray:
        rec = stored.get((k, result.id))
        if rec is not None:
            r = json_io.decode_array(rec["measured"], path="/measured")
            if r.shape == result.r_desired.shape:
                resumed.append(k)
                measured[k] = r
                return r
        measured[k] = r = run_on_rig(result, k)
        return r

    def run_on_rig(result: InversionResult, k: int) -> np.ndarray:
        check_result(result, model, eff.sample_time)
        rig.reset(result.q[0], model, run_seed(seed, k))
        rec = run_loop(rig, FeedforwardController(), model, result, name="in-process")
        j, m = aligned(rec, result)
        if j.size != result.t.size or rec.status.get("reason") != "stream complete":
            raise FlexinvError("unavailable", f"the simulated rig ended run {k} early: "
                               f"{rec.status.get('state')} ({rec.status.get('reason')})")
        r = rec.r_true[m]
        if not measurement_noise:
            return r
        # a stream per run (not a run's plant seed): a run taken from the store does not
        # shift the noise of the runs after it
        noise = np.random.default_rng([seed, 2**31, k])
        return r + noise.normal(0.0, measurement_noise, r.shape)

    def predict(result: InversionResult, name: str, value: float) -> np.ndarray:
        return ideal_prediction(model, result, name, value)

    solve = None
    if service is not None:
        def solve(doc: dict[str, Any]) -> InversionResult:
            return InversionResult.from_document(json_io.loads(service.submit(doc)))

    history: list[Iteration] = []

    def keep(doc: dict[str, Any]) -> None:
        try:
            store.put_learning(doc)
        except FlexinvError as exc:  # the learning goes on; a rerun runs this run again
            log.error("the record of learning run %d was not stored: %s: %s",
                      doc["iteration"], exc.code, exc.message)

    def record(it: Iteration) -> None:
        history.append(it)
        if store is not None and it.k not in resumed:
            keep(run_record(lid, it, history, measured[it.k], options, described))
        if callback is not None:
            callback(it)

    try:
        out = learn_task(task, run, options, record, predict, solve)
    finally:
        close = getattr(sim, "close", None)
        if close is not None:
            close()
    out = replace(out, learning_id=lid, resumed=tuple(resumed))
    if store is not None:  # the last run's record says how the learning stopped
        last = out.history[-1]
        keep(run_record(lid, last, out.history, measured[last.k], options, described, out))
    return out


def _plan(task: dict[str, Any], *, iterations: int = 5, gain: float = 1.0,
          bandwidth: float = 2.0, order: int = 2, tol: float = 5e-5, taper: float = 0.2,
          ramp: float | None = None, estimate_mass: bool = False,
          knot_spacing: float = 0.005, payload: float = 0.0, seed: int = 0,
          plant: str = "reduced", effects=None, elements: int = 8,
          measurement_noise: float = 0.0, documents=None, base=None) -> tuple:
    """The checked options of :func:`learn`: (learning options, the task with its model
    as built, run 0's result id, the model, the plant's effects, the rig's
    description)."""
    from flexinv.plant_sim.effects import PlantEffects

    options = LearningOptions(iterations=iterations, gain=gain, bandwidth=bandwidth,
                              order=order, tol=tol, taper=taper, ramp=ramp,
                              estimate_mass=estimate_mass, knot_spacing=knot_spacing)
    if plant not in PLANTS:
        raise FlexinvError("invalid_task", f"plant must be one of {list(PLANTS)}, got "
                           f"{plant!r}", "/plant")
    if not (isinstance(measurement_noise, int | float) and measurement_noise >= 0):
        raise FlexinvError("invalid_task", f"measurement_noise must be >= 0 m, got "
                           f"{measurement_noise!r}", "/measurement_noise")
    _, task_id, model = prepare(task, documents, base=base)
    # the re-solves and the rig get the model as built: a document's inline
    task = {**task, "model": model.task_model()}
    if isinstance(effects, PlantEffects):
        eff = effects.replace(payload=payload) if payload else effects
    else:
        eff = PlantEffects(**{**dict(effects or {}), "payload": payload})
    described = {"plant": plant, "payload": payload, "seed": seed,
                 "effects": eff.to_dict(), "measurement_noise": measurement_noise,
                 **({"elements": elements} if plant == "fe" else {})}
    return options, task, task_id, model, eff, described


def learning_id_of(task: dict[str, Any], **options: Any) -> str:
    """The id :func:`learn` gives the learning of ``task`` with ``options`` (its keyword
    arguments but ``callback`` and ``service``), without running it."""
    lo, _, task_id, _, _, described = _plan(task, **options)
    return learning_id(task_id, lo, described)


def learning_id(task_id: str, options: LearningOptions, rig: dict[str, Any]) -> str:
    """The id of a learning: a hex sha256 of its task's result id (run 0's), its
    learning options but for when it stops (``iterations``, ``tol``: they do not change
    a run) and the description of the rig it runs on (for the simulated rig: plant,
    payload, seed, effects, noise). The same learning run again has the same id, so it
    finds its stored runs; so does one given more iterations."""
    law = {k: v for k, v in asdict(options).items() if k not in ("iterations", "tol")}
    doc = {"task": task_id, "options": law, "rig": rig, "solver": SOLVER_VERSION}
    return hashlib.sha256(json_io.canonical_json(doc)).hexdigest()


def run_record(lid: str, it: Iteration, history: list[Iteration], r_meas: np.ndarray,
               options: LearningOptions, rig: dict[str, Any],
               out: LearningResult | None = None) -> dict[str, Any]:
    """The learning's record of run ``it`` (stored by the service under the learning's
    id and the run's result id).

    Parameters
    ----------
    lid : str
        The learning's id (:func:`learning_id`).
    it : Iteration
        The run.
    history : list of Iteration
        The runs so far (run 0 first; the previous run is the one before ``it``).
    r_meas : numpy.ndarray, shape (N, n_r)
        The measured end effector of the run at its result's samples [m].
    options : LearningOptions
    rig : dict
        The rig's description.
    out : LearningResult, optional
        The learning's outcome, for the last run: its ``stop`` entry (status, message,
        best run, the error of a refusal, the learned parameters and fits).

    Returns
    -------
    dict
        ``learning``, ``result``, ``iteration``, ``task`` (run 0's result id),
        ``previous`` (run k - 1's, None for run 0), the run's figures of
        :meth:`~flexinv.solvers.ilc.Iteration.to_dict` [m, s], ``options``, ``rig``,
        ``measured`` (the encoded array, ``schemas/result.schema.json`` ``$defs/array``)
        and, with ``out``, ``stop``.
    """
    previous = [h for h in history if h.k == it.k - 1]
    doc = {"schema": "flexinv.learning/1", "learning": lid, "result": it.result.id,
           "iteration": it.k, "task": history[0].result.id,
           "previous": previous[-1].result.id if previous else None,
           **{k: v for k, v in it.to_dict().items() if k not in ("iteration", "result_id")},
           "options": asdict(options), "rig": rig,
           "measured": json_io.encode_array(np.asarray(r_meas, dtype=float))}
    if out is not None:
        rep = out.report()
        doc["stop"] = {key: rep[key] for key in ("success", "status", "message",
                                                 "best_iteration", "error", "parameters",
                                                 "mode_fit", "mass_fit")}
    return doc


def report_from_records(records: list[dict[str, Any]], lid: str | None = None
                        ) -> dict[str, Any]:
    """The report of a learning (:meth:`~flexinv.solvers.ilc.LearningResult.report`)
    rebuilt from its stored records alone (``ZenohClient.learnings``).

    Parameters
    ----------
    records : list of dict
        Records of :func:`run_record`, of one learning or of several.
    lid : str, optional
        The learning's id; None: the records' only learning.

    Returns
    -------
    dict
        The report, with ``learning_id`` and ``complete`` (False while the learning's
        last run has no ``stop``: it was interrupted, or it is still running; the
        status is then ``"interrupted"``).

    Raises
    ------
    ValueError
        No record of the learning, or several learnings and no ``lid``.
    """
    lids = sorted({r["learning"] for r in records})
    if lid is None:
        if len(lids) != 1:
            raise ValueError(f"the records are of {len(lids)} learnings; name one")
        lid = lids[0]
    runs = sorted((r for r in records if r["learning"] == lid), key=lambda r: r["iteration"])
    if not runs:
        raise ValueError(f"no record of learning {lid}")
    names = [f.name for f in fields(Iteration) if f.name not in ("k", "result", "error")]
    stop = runs[-1].get("stop") or {
        "success": False, "status": "interrupted", "message": f"no record says how the "
        f"learning stopped; its last stored run is run {runs[-1]['iteration']}",
        "best_iteration": min(runs, key=lambda r: r["e_rms"])["iteration"], "error": None,
        "parameters": {}, "mode_fit": None, "mass_fit": None}
    return {"success": stop["success"], "status": stop["status"], "message": stop["message"],
            "options": runs[-1]["options"], "best_iteration": stop["best_iteration"],
            "error": stop["error"], "parameters": stop["parameters"],
            "mode_fit": stop["mode_fit"], "mass_fit": stop["mass_fit"],
            "iterations": [{"iteration": r["iteration"], **{n: r[n] for n in names},
                            "result_id": r["result"]} for r in runs],
            "learning_id": lid, "complete": "stop" in runs[-1]}


def ideal_prediction(model, result: InversionResult, name: str, value: float
                     ) -> np.ndarray:
    """The model's prediction of a run: ``result`` on the reduced plant of ``model`` with
    the tip mass ``name`` = ``value`` [kg] and every plant-only effect off (the learner
    does not know the rig's friction, electrics or noise), through the same rig loop.

    A mass above the model's is simulated as the model plus the difference at the end
    effector, with the drives designed on the model, as on the rig; a smaller one as the
    model with that parameter (the drives then designed on it).

    Returns
    -------
    numpy.ndarray, shape (N, n_r)
        The predicted end-effector at the result's samples [m].
    """
    from flexinv.plant_sim.effects import PlantEffects
    from flexinv.solvers.model import load_model

    extra = value - float(model.parameters[name])
    if extra >= 0:
        mdl, eff = model, PlantEffects.ideal(payload=extra)
    else:
        source = model.document if model.origin == "document" else model.name
        mdl = load_model(source, {**model.parameter_overrides(), name: value})
        eff = PlantEffects.ideal()
    rig = PlantRig(mdl, eff, seed=0)
    rig.reset(result.q[0], mdl, 0)
    rec = run_loop(rig, FeedforwardController(), mdl, result, name="prediction")
    _, m = aligned(rec, result)
    return rec.r_true[m]


def plot_learning(out: LearningResult, directory) -> list:
    """Pictures of a learning (PNG) in ``directory``: the convergence history (e_rms and
    e_max per run, log scale) and the error norm |e_k(t)| over time of every run.

    Returns
    -------
    list of pathlib.Path
    """
    from pathlib import Path

    from flexinv.client.plots import pyplot

    plt = pyplot()
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ks = [it.k for it in out.history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(ks, [it.e_rms * 1e3 for it in out.history], "o-", label="e_rms")
    ax.semilogy(ks, [it.e_max * 1e3 for it in out.history], "s-", label="e_max")
    ax.axhline(out.options.tol * 1e3, color="grey", ls=":", label="tol")
    ax.set(xlabel="run k", ylabel="end-effector error [mm]",
           title=f"learning: {out.status} (gain {out.options.gain:g}, Q "
                 f"{out.options.bandwidth:g} Hz)")
    ax.set_xticks(ks)
    ax.legend()
    paths = [d / "learning_convergence.png"]
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    for it in out.history:
        ax.plot(out.t, np.linalg.norm(it.error, axis=1) * 1e3, lw=0.8, label=f"run {it.k}")
    ax.set(xlabel="t [s]", ylabel="|e_k(t)| [mm]", title="end-effector error per run")
    ax.legend(fontsize="small")
    paths.append(d / "learning_error.png")
    fig.savefig(paths[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)
    return paths
