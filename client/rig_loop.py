"""The one rig loop: a controller, a feedforward and a rig, sample by sample.

A :class:`Rig` takes setpoints and gives measurements
(:class:`flexinv.schemas.samples.Measurement`); :func:`run_loop` streams a result through a
controller (``client/controller.py``) to any rig and records the run
(:class:`flexinv.client.rig_report.RunRecord`). Two rigs implement it: :class:`PlantRig`,
the simulated plant in this process, and ``flexinv.client.rig_stream.ZenohRig``, the
proxy of a rig behind Zenoh keys (``flexinv rig``, a ``flexinv sim`` node or real
hardware). Both run the same sample logic (``flexinv.plant_sim.sequencer.Sequencer``: the
pipeline delay, the setpoint checks, the safe hold), so on the lockstep clock the same
result, controller, plant and seed give the same measurements in process and over Zenoh,
bit for bit.

With a pipeline depth ``delay`` = d the rig applies setpoint j over its sample j + d, so
rig sample m corresponds to result sample m - d; d = 0 is strict sample-by-sample feedback,
d > 0 hides the network round trip. A controller with ``lookahead`` > 0 (open loop) runs up
to that many samples ahead of the newest measurement, its setpoints sent in batches; a
feedback controller (``lookahead`` 0) answers each measurement with the next setpoint.

:func:`simulate` is the public in-process entry point (``flexinv.simulate``).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from flexinv.client.controller import Controller, Setpoint
from flexinv.client.rig_replace import (
    ReplaceChannel,
    replacement_sample,
    splice,
    start_state_mismatch,
)
from flexinv.client.rig_report import RunRecord, report
from flexinv.plant_sim.sequencer import Tolerances
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

# a child of "flexinv.client.rig", the logger the rig client's callers configure
log = logging.getLogger(__name__)

__all__ = ["SETPOINT_BATCH", "STOP_OBSERVE", "PlantRig", "Rig", "by_index", "run_loop",
           "simulate"]

#: most setpoint records per message of an open-loop (lookahead) stream: a Zenoh put costs
#: about 60 us in Python, more than simulating the sample
SETPOINT_BATCH = 64


class Rig(Protocol):
    """A rig the loop can drive: setpoints in, measurements out.

    ``start`` begins a run with a pipeline depth; ``send`` hands over a batch of setpoints
    (the one flagged LAST is result sample ``n_samples - 1``); ``receive`` returns the
    measurements produced since the last call (None when none came within ``timeout``);
    ``step`` is ``send`` of one setpoint and the measurements it produced.
    """

    #: the rig's sample time [s]
    sample_time: float

    def status(self) -> dict[str, Any]:
        """The rig's status (state, reason, pose, counters, timing, fault)."""

    def reset(self, q0: np.ndarray, model: Model, seed: int | None = None) -> dict[str, Any]:
        """Place a simulated rig at chain coordinates ``q0`` at rest; its status."""

    def start(self, delay: int, stream_timeout: float, start_at_ns: int | None = None,
              tolerances: dict[str, Any] | None = None) -> None:
        """Run with pipeline depth ``delay`` [samples]; no setpoint for ``stream_timeout``
        [s] is a lost stream. Measurement 0 comes at once. ``start_at_ns``: the rig clock
        time at which the sample applying setpoint 0 begins; ``tolerances``: the run's
        thresholds (``flexinv.plant_sim.sequencer.Tolerances``)."""

    def send(self, setpoints: Sequence[Setpoint], n_samples: int) -> None:
        """Hand over consecutive setpoints."""

    def receive(self, timeout: float) -> list[S.Measurement] | None:
        """The measurements produced since the last call, in order."""

    def step(self, setpoint: Setpoint, n_samples: int) -> list[S.Measurement] | None:
        """``send`` one setpoint, then ``receive``."""

    def stop(self, observe: float = 0.0, reason: str | None = None) -> None:
        """Safe hold now (the coordinated stop), then ``observe`` seconds measured at
        rest."""

    def link_timing(self) -> tuple[list[float], list[float]]:
        """Round trips (setpoint to its measurement) and measurement latencies [us]."""

    def true_states(self, ks: Sequence[int]) -> np.ndarray | None:
        """The simulator's true [q_i, q_i'] at rig samples ``ks``, (len, 2 f_i); None when
        the rig cannot tell."""


# ---------------------------------------------------------------------------- the loop
#: how long a stop requested from the client (Ctrl-C, a tolerance) keeps measuring the
#: rig at rest [s]: a few periods of the link's first mode, for its residual vibration
STOP_OBSERVE = 1.0


def run_loop(rig: Rig, controller: Controller, model: Model, result: InversionResult, *,
             delay: int = 0, timeout: float = 10.0, stop_after: int | None = None,
             divergence: float | None = None, name: str = "", clock: str = "lockstep",
             start_at_ns: int | None = None, start_wait: float = 0.0,
             tolerances: Tolerances | None = None,
             replace: ReplaceChannel | None = None) -> RunRecord:
    """Stream ``result`` through ``controller`` to ``rig`` (started here) and record the run.

    Parameters
    ----------
    rig : Rig
        Reset (placed at the start pose) by the caller.
    controller : Controller
        Reset here with (model, result).
    model, result : Model, InversionResult
        The feedforward (N samples) and its (nominal) model.
    delay : int
        Pipeline depth d [samples].
    timeout : float
        A rig silent that long mid-stream is a lost link (``unavailable``) [s].
    stop_after : int, optional
        Stop sending after this many setpoints (tests of the rig's hold).
    divergence : float, optional
        End-effector error [m] beyond which (or at a non-finite setpoint) the run stops,
        the rig holds, and the record counts as diverged.
    name, clock : str
        The rig's name and clock, for the record.
    start_at_ns : int, optional
        Stamped start: the rig clock time [ns] at which the sample applying setpoint 0
        begins (the rig holds the start pose until then).
    start_wait : float
        How long from now that is, on this client's clock [s] (added to the wait for the
        first samples).
    tolerances : Tolerances, optional
        The run's thresholds (default: the protective defaults). The rig checks the
        actuator following error itself; the end-effector error of a controller that
        estimates its state is checked here, and past it the rig is stopped.
    replace : ReplaceChannel, optional
        Accept replacements of the result while the run lasts (``client/rig_replace.py``;
        a controller with ``prepare`` and ``splice``: ff, lqr, fl): a new result whose
        start state matches the running one's at a sample not yet sent takes over from
        that sample on; a feedback controller's estimator and setpoint integrator keep
        their states, its references (and the LQR's gain schedule) switch at that
        sample.

    Ctrl-C (KeyboardInterrupt) stops the rig (the coordinated stop, then ``STOP_OBSERVE``
    at rest measured) and the run is recorded up to its rest, ``interrupted`` True; a
    second Ctrl-C leaves at once.

    Returns
    -------
    RunRecord
        Also when the rig ended the run in a safe hold or a fault (``status["reason"]``).

    Raises
    ------
    FlexinvError
        ``unavailable`` when the rig falls silent mid-stream.
    """
    controller.reset(model, result)
    tol = tolerances or Tolerances()
    N = result.t.size
    n_send = N if stop_after is None else min(N, int(stop_after))
    lookahead = int(getattr(controller, "lookahead", 0))
    sp = {key: np.full((n_send, model.n_u), np.nan) for key in ("position", "velocity",
                                                                "current")}
    step_time = np.full(N, np.nan)
    x_hat = None
    rows: list[S.Measurement] = []
    run = {"sent": 0, "newest": -1, "diverged": False, "finished": False, "stopping": False,
           "abort": None, "final": None, "closed": False}

    def call(k: int, fn, *args) -> Setpoint:
        t = time.perf_counter()
        out = fn(*args)
        step_time[k] = time.perf_counter() - t
        for key in sp:
            sp[key][k] = getattr(out, key)
        return out

    def halted() -> bool:
        return run["diverged"] or run["stopping"]

    lock = replace.lock if replace is not None else contextlib.nullcontext()
    replaced: list[dict[str, Any]] = []

    def acceptable(new: InversionResult, at, tol) -> tuple[int, dict[str, float]]:
        """The sample a replacement applies from and the state differences there; refused
        (FlexinvError) when the run is over, the sample sent or the states differ."""
        if halted() or run["finished"] or run["closed"]:
            raise FlexinvError("not_found", f"no run to replace on rig {name}: it is "
                               f"stopping")
        k = replacement_sample(at, result, run["newest"] - delay, run["sent"],
                               rig.sample_time)
        mismatch, diffs = start_state_mismatch(result, new, model, k, tol)
        if mismatch is not None:
            log.warning("rig %s: %s", name, mismatch["message"])
            raise FlexinvError("state_mismatch", mismatch["message"], "",
                               {key: v for key, v in mismatch.items() if key != "message"})
        return k, diffs

    def on_replace(new: InversionResult, at, tol) -> dict[str, Any]:
        """A replacement: the controller prepares its reference first (without the lock:
        the LQR designs a gain schedule), then, with the lock held (between two
        setpoints), the sample is chosen, the states compared and the result spliced."""
        nonlocal result, N, n_send, sp, step_time, x_hat
        if stop_after is not None or not hasattr(controller, "splice"):
            raise FlexinvError("invalid_task", f"the run on rig {name} cannot be replaced: "
                               f"its controller {getattr(controller, 'name', controller)!r} "
                               f"cannot follow a replacement (ff, lqr and fl can)")
        with lock:  # refused now, before the preparation, if it would be refused anyway
            acceptable(new, at, tol)
        prepared = controller.prepare(new)
        with lock:
            k, diffs = acceptable(new, at, tol)
            result = splice(result, new, k)
            controller.splice(prepared, k)
            n_old, N = N, result.t.size
            n_send = N
            sp = {key: np.vstack([a[:k], np.full((N - k, model.n_u), np.nan)])
                  for key, a in sp.items()}
            step_time = np.concatenate([step_time[:k], np.full(N - k, np.nan)])
            if x_hat is not None:
                x_hat = np.vstack([x_hat[:k], np.full((N - k, x_hat.shape[1]), np.nan)])
            info = {"accepted": True, "at_sample": k, "at_t": float(result.t[k]),
                    "differences": diffs, "id": new.id, "method": new.method,
                    "n_samples": N, "t_end": float(result.t[-1]),
                    "replaced_samples": n_old - k}
            replaced.append(info)
        log.info("rig %s: replaced from t = %.4f s on by the %s result %s (%d samples, now "
                 "ending at t = %.4f s)", name, info["at_t"], new.method, new.id or "",
                 new.t.size, info["t_end"])
        return info

    def iteration() -> None:
        # an open-loop controller runs ahead of the measurements (bounded window), so the
        # rig and this client work concurrently instead of one round trip a sample
        while (lookahead and not halted() and run["sent"] < n_send
               and run["sent"] <= run["newest"] + lookahead):
            with lock:  # a replacement comes between two batches, never within one
                stop = min(n_send, run["newest"] + lookahead + 1,
                           run["sent"] + SETPOINT_BATCH)
                rig.send([call(k, controller.setpoint, k) for k in range(run["sent"],
                                                                           stop)], N)
                run["sent"] = stop
        wait = timeout + (start_wait if run["newest"] < delay + 1 else 0.0)
        ms = rig.receive(wait)
        if ms is None:
            over = getattr(rig, "run_over", lambda: None)()
            if over is None:
                raise _silent(name, timeout, len(rows), run["sent"], N)
            run["finished"], run["final"] = True, over
            return
        for m in ms:
            if not run["diverged"]:
                rows.append(m)
            with lock:  # a replacement comes between two feedback setpoints
                run["newest"] = max(run["newest"], m.k)
                if m.flags & S.MS_LAST or m.state in (S.STATE_DONE, S.STATE_FAULT):
                    run["finished"] = True
                    break
                feedback(m)

    def feedback(m: S.Measurement) -> None:
        """The feedback controller's answer to measurement ``m`` (with the lock held)."""
        nonlocal x_hat
        k = run["sent"]
        if lookahead or halted() or k >= n_send or m.k != k:
            return
        out = call(k, controller.step, m)
        if hasattr(controller, "estimate"):
            if x_hat is None:
                x_hat = np.full((N, controller.estimate().size), np.nan)
            x_hat[k] = controller.estimate()
        if divergence is not None and _diverges(out, m, result, delay, divergence):
            run["diverged"] = True
            rig.stop()
            return
        over = _end_effector_exceeded(controller, model, result, m, delay, tol)
        if over is not None:
            run["abort"], run["stopping"] = over, True
            log.error("rig %s: %s; stopping the rig", name, over["message"])
            rig.stop(STOP_OBSERVE, over["message"])
            return
        rig.send([out], N)
        run["sent"] += 1

    t0 = time.perf_counter()
    interrupted = False
    rig.start(delay, max(0.2, min(2.0, timeout / 4)), start_at_ns, tol.to_dict())
    if replace is not None:
        replace.bind(on_replace)
    try:
        while not run["finished"]:
            try:
                iteration()
            except KeyboardInterrupt:
                if run["stopping"]:
                    raise
                interrupted = run["stopping"] = True
                log.warning("rig %s: interrupted; stopping the rig (coordinated stop, then "
                            "%g s at rest measured)", name, STOP_OBSERVE)
                rig.stop(STOP_OBSERVE, "stop requested (client interrupted)")
    finally:
        if replace is not None:
            replace.bind(None)
        with lock:  # a replacement prepared meanwhile finds the run over
            run["closed"] = True
    final = run["final"] or rig.status()
    diverged = run["diverged"]
    if final.get("reason") != "stream complete" and not diverged:
        log.warning("rig %s aborted the run after %d of %d setpoints: %s (%s)", name,
                    run["sent"], N, final.get("state"), final.get("reason"))
    rtt, mlat = rig.link_timing()
    rows = by_index(rows)
    return _record(rows, result, sp, final, rtt=rtt, mlat=mlat, name=name, clock=clock,
                   delay=delay, wall=time.perf_counter() - t0, step_time=step_time,
                   x_true=rig.true_states([m.k for m in rows if m is not None]),
                   x_hat=x_hat, diverged=diverged, interrupted=interrupted,
                   abort=run["abort"], replaced=replaced,
                   streamed=result if replaced else None)


def _end_effector_exceeded(controller, model: Model, result: InversionResult,
                           m: S.Measurement, delay: int, tol: Tolerances
                           ) -> dict[str, Any] | None:
    """The end-effector error of a controller's estimate past ``tol.end_effector``: the
    abort (time, signal, value, limit), else None (no estimate, or within)."""
    if tol.end_effector is None or not hasattr(controller, "estimate_chain"):
        return None
    j = m.k - delay
    if not 0 <= j < result.t.size:
        return None
    q_hat, _ = controller.estimate_chain()
    e = float(np.linalg.norm(np.asarray(model.r(q_hat, 1.0)).ravel() - result.r_desired[j]))
    if not e > tol.end_effector:
        return None
    t = float(m.t)
    return {"check": "tolerance", "signal": "end_effector", "t": t, "value": e,
            "limit": tol.end_effector, "setpoint": int(j),
            "message": f"tolerance exceeded at t = {t:.4f} s: end-effector error (estimated) "
                       f"{e * 1e3:.4g} mm, limit {tol.end_effector * 1e3:.4g} mm"}


def by_index(rows: list[S.Measurement]) -> list[S.Measurement | None]:
    """The measurements by their sample index 0..max (a lossy link may drop, repeat or
    reorder them): the last one of each index (copies are equal; a fault repeats the
    sample it could not complete, with the fault state), None where one never came.

    From 0, not from the first index that came: a run's rows are its samples (the report
    aligns row m with sample m), so a lost measurement 0 is a lost row, not a record
    shifted by one sample with nothing counted lost."""
    if not rows:
        return rows
    by_k: dict[int, S.Measurement] = {}
    for r in rows:
        by_k[int(r.k)] = r
    return [by_k.get(k) for k in range(max(by_k) + 1)]


def _silent(name: str, timeout: float, received: int, sent: int, n: int) -> FlexinvError:
    return FlexinvError(
        "unavailable", f"rig {name} fell silent mid-stream: no measurement for {timeout} s "
        f"after {received} measurements and {sent} of {n} setpoints; the link is lost (the "
        f"rig holds safely on its own)", "",
        {"measurements": received, "setpoints_sent": sent, "n_samples": n})


def _diverges(out: Setpoint, m: S.Measurement, result: InversionResult, delay: int,
              limit: float) -> bool:
    j = min(max(m.k - delay, 0), result.t.size - 1)
    return bool(not np.all(np.isfinite(out.position)) or not np.all(np.isfinite(out.current))
                or np.linalg.norm(m.r_true - result.r_desired[j]) > limit)


def _record(rows: list[S.Measurement | None], result: InversionResult, setpoints, status, *,
            rtt, mlat, name, clock, delay, wall, streamed=None, **extra) -> RunRecord:
    """The record of the rows (None: a measurement lost on the link, NaN in its row; -1
    in its integer columns)."""
    some = next(r for r in rows if r is not None)
    last = next(r for r in reversed(rows) if r is not None)

    def col(key: str) -> np.ndarray:
        like = np.asarray(getattr(some, key))
        if np.issubdtype(like.dtype, np.integer):
            blank = np.full_like(like, -1)
        else:
            blank = np.full(like.shape, np.nan)
        return np.array([getattr(r, key) if r is not None else blank for r in rows])

    return RunRecord(
        rig=name, clock=clock, method=result.method, delay=delay, k=col("k"),
        setpoint_k=col("setpoint_k"), state=col("state"), flags=col("flags"), t=col("t"),
        encoders=col("encoders"), curvatures=col("curvatures"), currents=col("currents"),
        r_true=col("r_true"), q_true=col("q_true"), voltage=col("voltage"),
        setpoints=setpoints, underruns=int(last.underruns), missed=int(last.missed),
        lost=sum(r is None for r in rows),
        status=status, rtt_us=rtt, meas_latency_us=mlat, wall_time=wall,
        r_desired=result.r_desired, result=streamed, **extra)


# ------------------------------------------------------------------- the in-process rig
class PlantRig:
    """The simulated plant in this process as a :class:`Rig` (the lockstep clock).

    Parameters
    ----------
    model : Model
        The nominal model (the plant adds the effects' payload).
    effects : PlantEffects, optional
        Plant-only effects (default: the defaults).
    seed : int
        Sensor-noise seed.
    check_setpoints : bool
        Check every setpoint as the Zenoh node does (default). False streams whatever the
        controller computes (the feedback experiments measure the control laws' own
        behaviour, divergence included).
    """

    def __init__(self, model: Model, effects=None, seed: int = 0,
                 check_setpoints: bool = True):
        from flexinv.plant_sim.effects import PlantEffects
        from flexinv.plant_sim.plant import Plant

        self._init(Plant(model, effects or PlantEffects(), seed=seed), check_setpoints)

    @classmethod
    def around(cls, plant, check_setpoints: bool = True) -> PlantRig:
        """The rig of an existing :class:`flexinv.plant_sim.plant.Plant` (its model,
        effects and seed)."""
        rig = cls.__new__(cls)
        rig._init(plant, check_setpoints)
        return rig

    def _init(self, plant, check_setpoints: bool) -> None:
        from flexinv.plant_sim.sequencer import Sequencer

        self.effects = plant.effects
        self.sample_time = self.effects.sample_time
        self._out: list[S.Measurement] = []
        self._x: dict[int, np.ndarray] = {}
        self.seq = Sequencer("in-process", "lockstep", plant, self.effects, plant.seed, 0,
                             self._emit, lambda: None, check_setpoints)

    @property
    def plant(self):
        return self.seq.plant

    def _emit(self, m: S.Measurement) -> None:
        self._out.append(m)
        # the FE plant has no independent coordinates of the reduced model to report
        self._x[m.k] = getattr(self.seq.plant, "x_i", None)

    def status(self) -> dict[str, Any]:
        return self.seq.status()

    def reset(self, q0: np.ndarray, model: Model | None = None, seed: int | None = None,
              qd_i0: np.ndarray | None = None) -> dict[str, Any]:
        """Place the plant at ``q0`` (at rest unless ``qd_i0``, the independent velocities);
        ``model`` must be the plant's own."""
        if model is not None and model is not self.seq.plant.nominal:
            raise FlexinvError("invalid_task", f"PlantRig simulates {self.plant.nominal.name}"
                               f", not the given model {model.name}")
        self.seq.reset(q0, None, seed)
        if qd_i0 is not None:
            self.seq.plant.reset(q0, qd_i0, seed=seed)
        self._x.clear()
        return self.status()

    def start(self, delay: int, stream_timeout: float = 5.0, start_at_ns: int | None = None,
              tolerances: dict[str, Any] | None = None) -> None:
        self._x.clear()
        self.seq.start(delay, stream_timeout, start_at_ns, Tolerances.parse(tolerances))

    def send(self, setpoints: Sequence[Setpoint], n_samples: int) -> None:
        for sp in setpoints:
            flags = S.SP_LAST if sp.k == n_samples - 1 else 0
            self.seq.take(S.SetpointSample(
                sp.k, flags, 0, np.asarray(sp.position, dtype=float),
                np.asarray(sp.velocity, dtype=float), np.asarray(sp.current, dtype=float)))

    def receive(self, timeout: float = 0.0) -> list[S.Measurement]:
        """Step while the next sample's setpoint is buffered (lockstep). A rig with nothing
        to step and nothing to hand over has lost its stream: the client sends no more."""
        seq = self.seq
        while not self._out and seq.active:
            if seq.waits():
                seq.lose_stream()
            while seq.active and not seq.waits():
                seq.step()
        out, self._out = self._out, []
        return out

    def step(self, setpoint: Setpoint, n_samples: int) -> list[S.Measurement]:
        self.send([setpoint], n_samples)
        return self.receive()

    def stop(self, observe: float = 0.0, reason: str | None = None) -> None:
        self.seq.stop(reason or "stop requested", observe)

    def link_timing(self) -> tuple[list[float], list[float]]:
        return [], []

    def true_states(self, ks: Sequence[int]) -> np.ndarray | None:
        x = [self._x[k] for k in ks]
        return None if any(v is None for v in x) else np.array(x)


# -------------------------------------------------------------------------- public entry
def _controller(controller: str | Controller, options: dict[str, Any]) -> Controller:
    if not isinstance(controller, str):
        return controller
    from flexinv.client.feedback import make_controller

    return make_controller(controller, **options)


def _result_and_model(result, model) -> tuple[InversionResult, Model]:
    from flexinv.solvers.model import load_model
    from flexinv.solvers.tasks import model_for

    if isinstance(result, dict):
        result = InversionResult.from_document(result)
    elif hasattr(result, "result") and hasattr(result, "model"):  # a solved task
        return result.result, model or result.model
    if model is None:
        if result.task is None:
            raise TypeError("model: a result that carries no task needs model=")
        return result, model_for(result.task)
    return result, load_model(model) if isinstance(model, str) else model


def simulate(result, *, plant=None, controller: str | Controller = "ff",
             payload: float = 0.0, seed: int = 0, model: Model | str | None = None,
             delay: int = 0, check: bool = True, **controller_options) -> dict[str, Any]:
    """Run a result on the simulated rig in this process and report the run.

    The same run as ``flexinv rig RESULT --sim lockstep`` (the rig's checks of the result
    and of every setpoint, its drives, plant and safe hold), without Zenoh and processes.

    Parameters
    ----------
    result : InversionResult, result document (dict) or solved task
        The feedforward, sampled at the rig's sample time; a document or a solved task
        brings its model.
    plant : PlantEffects or dict, optional
        The plant-only effects (a dict: changes of the defaults, e.g. ``{"v_max": 60.0}``);
        default: the defaults (the model's drives at its 72 V supply, friction, noise).
    controller : {"ff", "lqr", "fl"} or Controller
        ``ff``: feedforward with actuator feedback only (Fig. 4); ``lqr``: plus the LQR on
        the UKF state (Fig. 8); ``fl``: feedback linearization of r_re (Fig. 10; options
        ``w``, ``P`` [1/s^2], ``D`` [1/s] in ``controller_options``).
    payload : float
        Unmodelled end-effector payload of the plant [kg].
    seed : int
        Sensor-noise seed.
    model : Model or str, optional
        The result's model (needed with a bare InversionResult).
    delay : int
        Pipeline depth [samples] (0: every setpoint answers the newest measurement).
    check : bool
        Refuse a result the rig must not run (``flexinv.client.rig_checks.check_result``)
        before the run; the rig checks every setpoint regardless.

    Returns
    -------
    dict
        The run report (``flexinv.client.rig_report.report``): ``e_rms``, ``e_max`` [m]
        of the exact end-effector's 2-D error, ``t_e_max`` [s], ``actuators`` (errors per
        actuator [m]), ``complete``, ``rig_state``, ``rig_reason``, ``underruns``,
        ``timing``, ``effects``, ``seed``, ``fault`` (the rig's refused setpoint or
        simulation fault, None).

    Raises
    ------
    FlexinvError
        ``invalid_task`` / ``limit_exceeded`` for a result the rig must not run.
    """
    from flexinv.client.rig_checks import check_result
    from flexinv.plant_sim.effects import PlantEffects

    res, mdl = _result_and_model(result, model)
    if isinstance(plant, PlantEffects):
        effects = plant.replace(payload=payload) if payload else plant
    else:
        effects = PlantEffects(**{**dict(plant or {}), "payload": payload})
    if check:
        check_result(res, mdl, effects.sample_time)
    ctl = _controller(controller, controller_options)
    rig = PlantRig(mdl, effects, seed)
    rig.reset(res.q[0], mdl, seed)
    rec = run_loop(rig, ctl, mdl, res, delay=delay,
                   name="in-process")
    return report(rec, res, mdl)
