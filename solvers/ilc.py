"""Iterative learning control on top of stable inversion (model-inversion ILC).

A repetitive task runs many times on the same rig; what limits its accuracy is what the
model does not know (an unmodelled payload, a stiffer or softer link). Each run's measured
end-effector error corrects the next run's commanded trajectory, and the exact stable
inversion (the paper, Sect. 3, Eqs. 24 to 30) of the corrected trajectory is the next
feedforward. The inversion is the learning filter: a correction of the commanded output is
turned into actuator motion by the same noncausal inverse that computes the feedforward,
so the learning acts on the output directly, without a separate plant model to invert.

The learning law
----------------
With r_d(t) the desired end-effector trajectory, r_cmd,k(t) the trajectory commanded to the
inversion in run k (r_cmd,0 = r_d) and r_meas,k(t) the end-effector measured on the rig in
that run, sampled on the result's grid t_j:

.. math::

    e_k(t_j) = r_{meas,k}(t_j) - r_d(t_j)

    r_{cmd,k+1}(t_j) = r_{cmd,k}(t_j) - L \\, W(t_j) \\, Q(e_k)(t_j)

with the learning gain L in (0, 1] and Q a zero-phase low-pass filter: a Butterworth filter
of order n and cut-off f_c [Hz] run forward and backward over the run (``sosfiltfilt``),
so Q has the real magnitude |H(f)|^2 in [0, 1] and no phase lag; W(t) in [0, 1] fades the
correction to zero at both ends of the horizon (``taper``), so r_cmd,k+1 is at rest there
and the inversion keeps room for its pre- and postactuation. The next feedforward is
the exact inversion of r_cmd,k+1 (a ``samples`` trajectory through the r_cmd,k+1(t_j), the
horizon of the first run), checked against every limit of the model.

Convergence. Let G = P P^-1 be the map from the commanded to the measured output (the
plant P driven by the inverse of the model P^; G = 1 for a perfect model) and
Delta = G - 1 its relative model error. Linearized about the path, the error obeys
e_k+1 = (1 - L Q G) e_k, so it decreases monotonically (in every frequency component) where

.. math::

    |1 - L \\, Q(f) \\, G(f)| < 1,

which holds, since 0 <= L Q <= 1, wherever |Delta(f)| < 1 and Q(f) > 0; where Q(f) = 0 the
component is left as it is (not learned, not amplified). Two conditions follow: the
cut-off f_c must stay below the frequencies where the model's relative error reaches 1
(the model's and the plant's lightly damped modes disagree there), and a smaller L trades
speed for margin against measurement noise, which enters the correction as L Q(noise): the
filter removes it above f_c, and L < 1 averages it over the iterations. Because the
component between the plant's and the model's first mode can still grow slowly, the
iteration stops when e_rms grows (the stop rules below) and returns its best run.

Learning the model
------------------
The law above cannot learn what the model gets wrong by a relative error above 1: an
unmodelled end-effector mass moves the plant's first bending mode below the model's, and
between the two |Delta| exceeds 1, so f_c must stay below both and the vibration at the
plant's mode stays. With ``estimate_mass`` the learning first corrects the model from run
0's measurement (:mod:`flexinv.solvers.mass_estimation`): the free vibration left after the
commanded actuators come to rest is the locked-slider bending mode omega^2 = k_e / m_e of
the elastic coordinate (the paper, Eq. 1 with the Ritz ansatz of Sect. 2), whose fit gives
the end-effector mass m_E; with a forward prediction of the run (the model's forward
dynamics, Sect. 4.1.2, Eqs. 33 to 36) one Gauss-Newton step of the run's least squares in
m_E removes the bias of the locked-slider relation. Run 1 is the exact inversion (Sect. 3,
Eqs. 24 to 30) of the task on the corrected model (``model.parameters`` with the learned
m_E), and every later run learns by the law above on that model. The convergence
condition is the same, with G = P P^-1 of the corrected model: its relative error is now
the remaining mass error and the plant-only effects (friction, the drives' electrics), of
order 1e-2 near the mode, so |Delta| < 1 holds far above it and f_c can be raised to tens
of hertz, which lets the learning take out the residual vibration itself. The taper then
has to be short (a few hundredths of a second): the correction is zero where the taper
is, and a vibration there is not learned. Its fade-in (``ramp``) must be long against the
periods of the plant's higher modes: a correction faded out within a period or two of
them excites them at the end of the horizon, and that error, where the gain L W(t) is
small, grows from run to run (a zero zone of 5 ms and a 50 ms ramp below a 20 Hz Q).

A plant that differs from the model in more than a mass. A geometrically exact plant (a
finite-element beam) stiffens under the centrifugal and axial loads of the motion, which
the linear elastic model lacks (the second-order shortening of the paper's Ritz ansatz,
the model option ``geometric_stiffening``). Without the option that difference alone
leaves |Delta| near the first mode large enough that after the mass is learned a 20 Hz Q
no longer converges and a 5 Hz one stalls well above a hundredth of the initial error;
with it the corrected model's relative error is again small near the mode and the law
converges as on the model's own plant. The condition is the same: the learner's model
must hold every effect whose relative error near the first mode is of order 1, and f_c
must stay below the plant's higher modes, which the model lacks.

A model whose mass explains run 0 as well as the estimate is kept: without a payload the
free vibration is small and the plant's other differences from the model bias its
frequency, so the estimate is taken only when the model's prediction of run 0 with it
fits the measurement better than with the model's own mass.

Where each run is solved is the caller's (``solve``): in this process, or on a replica of
the service, whose result store then holds every run by its result id; each run after the
first carries in its task's ``meta.learning`` the ids of run 0 and of the previous run and
the previous run's measured e_rms and e_max, so the store holds the learning's history and
a rerun of the same learning is answered from it. Each run's own measurement, the last
run's too, is stored by the caller as the learning's record of that run
(``flexinv.client.learning``), from which a learning resumes and its report is rebuilt.

The region where the law converges monotonically. With the mass learned (``estimate_mass``,
a zero zone of 5 ms and a 50 ms ramp) the corrected model's relative error is small up to
the plant's higher modes, so the condition above holds for every permitted gain and for
cut-offs far above the first mode: on the reduced plant with an unmodelled payload and
seeded noise on the measured end effector and the current, gains from 0.25 to 1 and
cut-offs from 5 to 80 Hz reach the tolerance with e_rms falling in every run, and on the
FE plant (the learner's model with the geometric stiffening) cut-offs from 10 to 160 Hz
(``benchmarks/ilc.py`` sweeps them over three seeds, and the FE plant more sparsely;
``benchmarks/RESULTS.md`` has the table). A smaller gain needs more updates and the noise
sets the floor of e_rms; gain 1 with Q at 20 Hz, in the middle of the region, is the
law's setting. Without the mass learned, the cut-off must stay below the plant's
first mode with the payload, where Delta reaches 1; above it G changes sign there, so
|1 - L Q G| > 1 for every gain L > 0: e_max grows from run to run, and the no-improvement
rule stops the learning once e_rms grows (later for a smaller gain) and keeps its best run.

Stop rules, checked after each run in this order: ``converged`` (e_max <= ``tol``),
``no_improvement`` (e_rms grew over the previous run's), ``limit_exceeded`` (the next
commanded trajectory's inversion leaves a limit, or the rig refuses it for one),
``refused`` (the rig, or the inversion, refuses the next run for another reason, such as
actuators not at rest at the horizon's end), ``iterations`` (the budget of learning
updates is used). The two refusals end the learning with ``success`` False; the best run
so far is kept either way.

The rig is a callable (:data:`RunOnRig`) so the same law runs on the simulated rig in this
process (``flexinv.client.learning``) and on a real one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.mass_estimation import (
    MassFit,
    ModeFit,
    fit_free_vibration,
    refine_tip_mass,
    tip_mass_from_frequency,
)
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

log = logging.getLogger(__name__)

__all__ = ["Iteration", "LearningOptions", "LearningResult", "Predict", "RunOnRig", "Solve",
           "learn_task", "learning_filter"]

#: a run on the rig: (feedforward, run index k) -> the measured end-effector at the
#: feedforward's samples, shape (N, n_r) [m]; a refusal raises FlexinvError
RunOnRig = Callable[[InversionResult, int], np.ndarray]

#: the model's prediction of a run: (feedforward, parameter name, value) -> the end-effector
#: the model's forward dynamics with that parameter give at the feedforward's samples,
#: shape (N, n_r) [m]
Predict = Callable[[InversionResult, str, float], np.ndarray]

#: an inversion of a task document (where it is solved: in this process, or on a replica
#: of the service); a refusal raises FlexinvError
Solve = Callable[[dict[str, Any]], InversionResult]

#: the stop rules that end the learning without a failure (``success`` True)
SUCCESS_STATUSES = frozenset({"converged", "no_improvement", "iterations"})


@dataclass(frozen=True)
class LearningOptions:
    """Options of the learning law (module docstring).

    Attributes
    ----------
    iterations : int
        Most learning updates (runs after the first) [-], >= 0.
    gain : float
        Learning gain L in (0, 1] [-].
    bandwidth : float
        Cut-off frequency f_c of the Q-filter's Butterworth filter [Hz], > 0 and below the
        Nyquist frequency of the result's samples.
    order : int
        Order n of the Butterworth filter (per pass; forward and backward: 2 n) [-], >= 1.
    tol : float
        Tolerance on e_max [m] (the ``converged`` stop rule), >= 0.
    taper : float
        The correction is zero within this time of either end of the horizon and fades
        in over the next (a half-cosine ramp) [s], >= 0: the commanded trajectory is then
        at rest there, which leaves the inversion room for its pre- and postactuation (the
        zero dynamics' windows, Sect. 3) and the rig its rest at the first and the last
        sample.
    ramp : float or None
        Length of the half-cosine fade-in that follows the taper's zero zone [s], > 0;
        None: equal to ``taper``. Within the ramp the learning acts with the reduced gain
        L W(t) and still converges (module docstring); a ramp long against the plant's
        higher modes' periods keeps the fade from exciting them.
    estimate_mass : bool
        Learn the model too (module docstring, "Learning the model"): after run 0, fit the
        end-effector mass to its measured free vibration, and run the exact inversion of
        the task on the corrected model as run 1, then learn on the corrected model.
    knot_spacing : float
        Spacing of the knots of the commanded trajectory given to the inversion [s], >= 0:
        r_cmd,k+1 is passed at every sample of the result whose index is a multiple of
        round(knot_spacing / sample time) (and at the last), so the inversion's quintic
        spline has fewer knots; 0: every sample. The correction is low-pass filtered at
        ``bandwidth``, so knots much closer than 1 / bandwidth add nothing.
    """

    iterations: int = 5
    gain: float = 1.0
    bandwidth: float = 2.0
    order: int = 2
    tol: float = 5e-5
    taper: float = 0.2
    ramp: float | None = None
    estimate_mass: bool = False
    knot_spacing: float = 0.005

    def __post_init__(self) -> None:
        checks = {
            "iterations": (int, lambda v: v >= 0, ">= 0"),
            "gain": (float, lambda v: 0 < v <= 1, "in (0, 1]"),
            "bandwidth": (float, lambda v: v > 0, "> 0"),
            "order": (int, lambda v: v >= 1, ">= 1"),
            "tol": (float, lambda v: v >= 0, ">= 0"),
            "taper": (float, lambda v: v >= 0, ">= 0"),
            "knot_spacing": (float, lambda v: v >= 0, ">= 0"),
            "ramp": (float, lambda v: v > 0, "> 0"),
        }
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "ramp" and v is None:
                continue
            if f.name == "estimate_mass":
                if not isinstance(v, bool):
                    raise FlexinvError("invalid_task", f"learning option {f.name} must be "
                                       f"true or false, got {v!r}", f"/options/{f.name}")
                continue
            kind, ok, text = checks[f.name]
            number = isinstance(v, int) if kind is int else isinstance(v, int | float)
            if isinstance(v, bool) or not number or not np.isfinite(v) or not ok(v):
                raise FlexinvError("invalid_task", f"learning option {f.name} must be "
                                   f"{'an integer' if kind is int else 'a finite number'} "
                                   f"{text}, got {v!r}", f"/options/{f.name}")


@dataclass(frozen=True)
class Iteration:
    """One run of the learning.

    Attributes
    ----------
    k : int
        Run index (0: the exact feedforward of the task itself).
    e_rms, e_max : float
        RMS and largest norm of the 2-D end-effector error e_k over the run's samples [m].
    correction : float
        Largest norm of r_cmd,k - r_d over the samples [m] (0 for run 0).
    solve_time, run_time : float
        Wall time of the inversion and of the run on the rig [s].
    result : InversionResult
        The feedforward of the run (its ``r_desired`` is r_cmd,k).
    error : numpy.ndarray, shape (N, n_r)
        e_k(t_j) [m].
    """

    k: int
    e_rms: float
    e_max: float
    correction: float
    solve_time: float
    run_time: float
    result: InversionResult = field(repr=False)
    error: np.ndarray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The figures of the run (no arrays), for a report."""
        return {"iteration": self.k, "e_rms": self.e_rms, "e_max": self.e_max,
                "correction": self.correction, "solve_time": self.solve_time,
                "run_time": self.run_time, "result_id": self.result.id}


@dataclass(frozen=True)
class LearningResult:
    """The outcome of :func:`learn_task`.

    Attributes
    ----------
    success : bool
        The learning ended by a stop rule (``converged``, ``no_improvement``,
        ``iterations``), not by a failure.
    status : str
        The stop rule (module docstring), or ``solver_failed`` / ``limit_exceeded`` /
        ``refused``.
    message : str
        What ended it, with the figures.
    history : list of Iteration
        Every run, in order (run 0 is the task's exact feedforward).
    best : Iteration
        The run with the smallest e_rms (the feedforward a rig should take).
    options : LearningOptions
    t : numpy.ndarray, shape (N,)
        The result's sample times [s].
    r_desired : numpy.ndarray, shape (N, n_r)
        r_d(t_j) [m].
    error : dict or None
        The error document of the refusal that ended the learning (``limit_exceeded``,
        ``refused``).
    parameters : dict
        The model parameters the learning corrected (``estimate_mass``), {} for none.
    mode_fit : ModeFit or None
        The fit of run 0's free vibration (``estimate_mass``).
    mass_fit : MassFit or None
        The least-squares refinement of the mass (``estimate_mass`` with a prediction).
    learning_id : str or None
        The learning's id where its runs are stored (``flexinv.client.learning``).
    resumed : tuple of int
        The runs whose measurement was taken from the store, not run again (a resumed
        learning).
    """

    success: bool
    status: str
    message: str
    history: list[Iteration]
    best: Iteration
    options: LearningOptions
    t: np.ndarray = field(repr=False)
    r_desired: np.ndarray = field(repr=False)
    error: dict[str, Any] | None = None
    parameters: dict[str, Any] = field(default_factory=dict)
    mode_fit: ModeFit | None = None
    mass_fit: MassFit | None = None
    learning_id: str | None = None
    resumed: tuple[int, ...] = ()

    @property
    def iterations(self) -> int:
        """Learning updates run (runs after the first)."""
        return len(self.history) - 1

    def report(self) -> dict[str, Any]:
        """The report: status, message, options, one entry per run (``to_dict``), the
        learning's id (None when its runs are not stored)."""
        return {"learning_id": self.learning_id, "success": self.success,
                "status": self.status, "message": self.message,
                "options": {f.name: getattr(self.options, f.name) for f in
                            fields(self.options)},
                "best_iteration": self.best.k, "error": self.error,
                "parameters": self.parameters,
                "mode_fit": None if self.mode_fit is None else {
                    f.name: getattr(self.mode_fit, f.name) for f in fields(self.mode_fit)},
                "mass_fit": None if self.mass_fit is None else {
                    f.name: getattr(self.mass_fit, f.name) for f in fields(self.mass_fit)},
                "iterations": [it.to_dict() for it in self.history]}


def learning_filter(e: np.ndarray, sample_time: float, options: LearningOptions
                    ) -> np.ndarray:
    """The zero-phase Q-filter: Butterworth low pass run forward and backward.

    Parameters
    ----------
    e : numpy.ndarray, shape (N, n_r)
        A signal on the uniform grid [m].
    sample_time : float
        Its sample spacing [s].
    options : LearningOptions
        ``bandwidth`` [Hz] and ``order``.

    Returns
    -------
    numpy.ndarray, shape (N, n_r)
        Q(e): magnitude |H(f)|^2 of the Butterworth filter, zero phase.

    Raises
    ------
    FlexinvError
        ``invalid_task`` at ``/options/bandwidth`` for a cut-off at or above Nyquist.
    """
    from scipy.signal import butter, sosfiltfilt

    nyquist = 0.5 / sample_time
    if options.bandwidth >= nyquist:
        raise FlexinvError("invalid_task", f"learning option bandwidth {options.bandwidth} Hz "
                           f"is not below the Nyquist frequency {nyquist:g} Hz of the "
                           f"samples", "/options/bandwidth")
    sos = butter(options.order, options.bandwidth, fs=1.0 / sample_time, output="sos")
    # odd padding keeps the ends' values: the error at rest before and after the motion
    return sosfiltfilt(sos, e, axis=0, padtype="odd")


def taper_window(t: np.ndarray, taper: float, ramp: float | None = None) -> np.ndarray:
    """The fade of the correction, shape (N,): 0 within ``taper`` [s] of either end of
    ``t``, rising as a half cosine over the next ``ramp`` [s] (None: ``taper``) to 1 (all
    ones for a taper and a ramp of 0)."""
    ramp = taper if ramp is None else ramp
    if ramp <= 0:
        return np.where(np.minimum(t - t[0], t[-1] - t) < taper, 0.0, 1.0)
    x = np.clip((np.minimum(t - t[0], t[-1] - t) - taper) / ramp, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def _commanded_task(task: dict[str, Any], t: np.ndarray, r_cmd: np.ndarray,
                    knot_spacing: float) -> dict[str, Any]:
    """The task with the commanded trajectory as samples (every ``knot_spacing`` [s] and
    the last), on the first run's horizon."""
    doc = {key: value for key, value in task.items() if key not in ("trajectory",
                                                                    "horizon")}
    stride = max(1, round(knot_spacing / float(t[1] - t[0])))
    j = np.unique(np.r_[np.arange(0, t.size, stride), t.size - 1])
    doc["trajectory"] = {"kind": "samples", "t": t[j].tolist(), "r": r_cmd[j].tolist()}
    doc["horizon"] = [float(t[0]), float(t[-1])]
    return doc


def learn_task(task: dict[str, Any], run: RunOnRig,
               options: LearningOptions | None = None,
               callback: Callable[[Iteration], None] | None = None,
               predict: Predict | None = None, solve: Solve | None = None
               ) -> LearningResult:
    """Learn the feedforward of a repetitive task from its runs on a rig.

    Parameters
    ----------
    task : dict
        A task document (``schemas/task.schema.json``) of method ``exact``; its result is
        run 0.
    run : RunOnRig
        Runs a feedforward on the rig and returns the measured end-effector at its
        samples, shape (N, n_r) [m].
    options : LearningOptions, optional
    callback : callable, optional
        Called with each run's :class:`Iteration` as it completes.
    predict : Predict, optional
        ``estimate_mass``: the model's forward prediction of a run, for the least-squares
        refinement of the frequency estimate (without it, the frequency estimate is used).
    solve : Solve, optional
        Solves each run's inversion (default: in this process). Every run after the first
        is a task whose ``meta.learning`` records the chain: ``iteration`` k, ``task`` (the
        result id of run 0), ``previous`` (the result id of run k - 1) and that run's
        measured ``previous_e_rms`` and ``previous_e_max`` [m]; so a result store holding
        the runs' results (the service's) holds each run's error with its successor, and a
        rerun of the same learning is answered from it.

    Returns
    -------
    LearningResult
        ``success`` False when a re-solve did not converge or a limit ended it.

    Raises
    ------
    FlexinvError
        For an invalid task, a method other than ``exact``, or a first run the solver or
        the rig refuses (nothing was learned then).
    """
    from flexinv.solvers.tasks import prepare, solve_task

    options = options or LearningOptions()
    solve = solve or (lambda doc: solve_task(doc).result)
    if task.get("method") != "exact":
        raise FlexinvError("invalid_task", f"learning re-solves the exact stable inversion; "
                           f"the task's method is {task.get('method')!r}", "/method")
    history: list[Iteration] = []
    fit: ModeFit | None = None
    mass_fit: MassFit | None = None
    base = task  # the task on the model the learning inverts (corrected by estimate_mass)

    def one(k: int, doc: dict[str, Any], r_d: np.ndarray | None) -> Iteration:
        t0 = time.perf_counter()
        res = solve(doc)
        solve_time = time.perf_counter() - t0
        if not res.success:
            raise _SolverFailed(res)
        ref = res.r_desired if r_d is None else r_d
        t0 = time.perf_counter()
        r_meas = np.asarray(run(res, k), dtype=float)
        run_time = time.perf_counter() - t0
        e = r_meas - ref
        norm = np.linalg.norm(e, axis=1)
        it = Iteration(k, float(np.sqrt(np.mean(norm**2))), float(norm.max()),
                       float(np.linalg.norm(res.r_desired - ref, axis=1).max()),
                       solve_time, run_time, res, e)
        log.info("learning run %d: e_rms %.4g mm, e_max %.4g mm, correction %.4g mm", k,
                 it.e_rms * 1e3, it.e_max * 1e3, it.correction * 1e3)
        history.append(it)
        if callback is not None:
            callback(it)
        return it

    try:
        it = one(0, task, None)
    except _SolverFailed as exc:
        raise FlexinvError("solver_failed", f"the task's exact inversion failed: "
                           f"{exc.result.status}: {exc.result.message}") from None
    t, r_d = it.result.t, it.result.r_desired.copy()
    ts = float(t[1] - t[0])
    fade = taper_window(t, options.taper, options.ramp)

    def done(status: str, message: str, error: dict | None = None) -> LearningResult:
        best = min(history, key=lambda h: h.e_rms)
        learned = {k: v for k, v in base.get("model", {}).get("parameters", {}).items()
                   if task.get("model", {}).get("parameters", {}).get(k) != v}
        return LearningResult(status in SUCCESS_STATUSES, status, message, list(history),
                              best, options, t, r_d, error, learned, fit, mass_fit)

    while True:
        k = it.k
        if it.e_max <= options.tol:
            return done("converged", f"e_max {it.e_max:.4g} m <= tol {options.tol:g} m "
                        f"after {k} learning update(s)")
        if k > 0 and it.e_rms > history[-2].e_rms:
            return done("no_improvement", f"e_rms grew from {history[-2].e_rms:.4g} m to "
                        f"{it.e_rms:.4g} m in run {k}; the best is run "
                        f"{min(history, key=lambda h: h.e_rms).k}")
        if k >= options.iterations:
            return done("iterations", f"{k} learning update(s) run; e_max {it.e_max:.4g} m "
                        f"> tol {options.tol:g} m")
        doc, what = None, f"the inversion of run {k + 1}'s commanded trajectory"
        if k == 0 and options.estimate_mass:
            fit, mass_fit, base = _corrected_model(task, it, prepare(task)[2], predict)
            if base is not task:  # run 1: the task itself on the corrected model
                doc, what = base, "the exact inversion on the corrected model"
        if doc is None:
            r_cmd = it.result.r_desired - options.gain * fade[:, None] * learning_filter(
                it.error, ts, options)
            doc = _commanded_task(base, t, r_cmd, options.knot_spacing)
        doc = {**doc, "meta": {**doc.get("meta", {}), "learning": {
            "iteration": k + 1, "task": history[0].result.id, "previous": it.result.id,
            "previous_e_rms": it.e_rms, "previous_e_max": it.e_max}}}
        try:
            it = one(k + 1, doc, r_d)
        except _SolverFailed as exc:
            return done("solver_failed", f"{what} failed: {exc.result.status}: "
                        f"{exc.result.message}")
        except FlexinvError as exc:
            if exc.code == "limit_exceeded":
                return done("limit_exceeded", f"run {k + 1} would leave a limit: "
                            f"{exc.message}", exc.to_document())
            if exc.code != "invalid_task":
                raise
            return done("refused", f"run {k + 1} was refused: {exc.message}",
                        exc.to_document())


def _corrected_model(task: dict[str, Any], first: Iteration, model: Model,
                     predict: Predict | None
                     ) -> tuple[ModeFit, MassFit | None, dict[str, Any]]:
    """The mode fit of run 0's free vibration, the least-squares refinement (with
    ``predict``) and the task on the corrected model (the task itself when the fit
    failed)."""
    res = first.result
    qa = res.q[:, model.actuated]
    step = np.abs(np.diff(qa, axis=0)).max(axis=1)
    # at rest: steps below 1e-6 of the largest (the inversion's decaying postactuation)
    moving = np.nonzero(step > 1e-6 * step.max(initial=0.0))[0]
    t_rest = float(res.t[moving[-1] + 1]) if moving.size else float(res.t[0])
    fit = fit_free_vibration(res.t, first.error, t_rest, model.constants["f_bend_locked"])
    if not fit.success:
        log.warning("no end-effector mass learned: %s: %s", fit.status, fit.message)
        return fit, None, task
    try:
        name, mass = tip_mass_from_frequency(model, fit.frequency)
    except ValueError as exc:
        log.warning("no end-effector mass learned: %s", exc)
        return ModeFit(False, "poor_fit", str(exc), fit.frequency, fit.damping,
                       fit.amplitude, fit.residual, fit.window), None, task
    refined = None
    if predict is not None:
        refined = refine_tip_mass(lambda m: predict(res, name, m), res.r_desired +
                                  first.error, mass)
        log.info("least squares of run 0: %s %.5g -> %.5g kg (residual %.3g -> %.3g m)",
                 name, mass, refined.mass, refined.residual_start, refined.residual)
        mass = refined.mass
        # a small free vibration (no payload) can give a frequency the plant's other
        # differences from the model bias: keep the model unless the mass explains more
        d = np.asarray(predict(res, name, float(model.parameters[name])), dtype=float) - (
            res.r_desired + first.error)
        refined = replace(refined, residual_model=float(np.sqrt(np.mean(np.sum(d**2, 1)))),
                          predictions=refined.predictions + 1)
        if refined.residual_model <= refined.residual:
            log.warning("no end-effector mass learned: the model's %s = %.5g kg explains "
                        "run 0 as well (residual %.3g m) as the estimate %.5g kg (%.3g m)",
                        name, model.parameters[name], refined.residual_model, mass,
                        refined.residual)
            return fit, refined, task
    log.info("learned the end-effector mass: %s = %.5g kg (model %.5g kg) from the mode "
             "at %.5g Hz", name, mass, model.parameters[name], fit.frequency)
    spec = dict(task.get("model", {}))
    spec["parameters"] = {**spec.get("parameters", {}), name: mass}
    return fit, refined, {**task, "model": spec}


class _SolverFailed(Exception):
    def __init__(self, result: InversionResult):
        super().__init__(result.message)
        self.result = result
