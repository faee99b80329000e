"""Iterative learning control on the simulated rig in this process (``flexinv learn``).

:func:`learn` runs the learning law of :mod:`flexinv.solvers.ilc` with each run streamed
through the one rig loop (:func:`flexinv.client.rig_loop.run_loop`, feedforward with
actuator feedback, the lockstep clock) to the simulated plant: the reduced plant
(``plant_sim/plant.py``) or the finite-element one (``plant_sim/fe_plant.py``). The measured
end-effector is the simulator's true one, plus optional white measurement noise.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flexinv.client.controller import FeedforwardController
from flexinv.client.rig_checks import check_result
from flexinv.client.rig_loop import PlantRig, run_loop
from flexinv.client.rig_report import aligned
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.ilc import LearningOptions, LearningResult, learn_task
from flexinv.solvers.result import InversionResult
from flexinv.solvers.tasks import prepare

__all__ = ["PLANTS", "ideal_prediction", "learn", "plot_learning", "run_seed"]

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
        record (:func:`flexinv.solvers.ilc.learn_task`, ``solve``); None: in this process.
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
    _, _, model = prepare(task, documents, base=base)
    # the re-solves and the rig get the model as built: a document's inline
    task = {**task, "model": model.task_model()}
    if isinstance(effects, PlantEffects):
        eff = effects.replace(payload=payload) if payload else effects
    else:
        eff = PlantEffects(**{**dict(effects or {}), "payload": payload})
    if plant == "fe":
        from flexinv.plant_sim.fe_plant import FEOptions, FEPlant

        sim = FEPlant(model, eff, seed=seed, options=FEOptions(elements=elements))
    else:
        from flexinv.plant_sim.plant import Plant

        sim = Plant(model, eff, seed=seed)
    rig = PlantRig.around(sim)

    def run(result: InversionResult, k: int) -> np.ndarray:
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
        from flexinv.schemas import json_io

        def solve(doc: dict[str, Any]) -> InversionResult:
            return InversionResult.from_document(json_io.loads(service.submit(doc)))

    try:
        return learn_task(task, run, options, callback, predict, solve)
    finally:
        close = getattr(sim, "close", None)
        if close is not None:
            close()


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
