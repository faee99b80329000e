"""The rig-side streaming client: checks, streaming over Zenoh, the run report and plots.

``stream`` sends a result's actuator setpoints (position, velocity, feedforward current per
sample) to a rig (``rig/<rig>/setpoint``) and records its measurements
(``rig/<rig>/measurement``); the controller (``client/controller.py``) is called once per
sample with the Measurement the rig published. With a pipeline depth ``delay`` = d the rig
applies setpoint j over its sample j + d, so rig sample m corresponds to result sample
m - d (the report aligns them); d = 0 is strict sample-by-sample feedback, d > 0 hides the
network round trip (lockstep throughput, realtime buffering).

Before streaming (:func:`check_result`, :func:`check_start_pose`): the result's shape and
names against the model, finite values, the rig's sample time, rest at the first and the
last sample, the model's limits (stroke, slider gap, current, joint windows), a velocity
limit (the safe hold must stop inside the stroke), its continuity (position and velocity
steps), and the rig's model and pose against the trajectory's start (a clear
``invalid_task`` / ``limit_exceeded`` error, never a jump; a simulated rig can be placed
with ``reset=True``). There is no approach move. A rig that falls silent mid-stream is a
lost link (``unavailable``); a run the rig ended in a safe hold is reported incomplete.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexinv.client.controller import Controller, FeedforwardController, Measurement
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

log = logging.getLogger(__name__)

#: default pipeline depth per clock [samples]
DEFAULT_DELAY = {"lockstep": 8, "realtime": 8}
#: most setpoint records per message of an open-loop (lookahead) stream: a Zenoh put costs
#: about 60 us in Python, more than simulating the sample
SETPOINT_BATCH = 64


@dataclass
class RunRecord:
    """What a run recorded. Arrays over the rig samples m = 0..M-1 unless noted.

    Attributes
    ----------
    k, setpoint_k, state, flags : (M,) int
    t : (M,) rig time [s]
    encoders, currents, voltage : (M, f_a) [m], [A], [V]
    curvatures : (M, n_g) [1/m]
    r_true : (M, f_o) [m]; q_true : (M, f) true chain coordinates (simulator only)
    setpoints : dict of (N, f_a) arrays ``position``, ``velocity``, ``current`` sent
    delay : int, pipeline depth d; rig sample m corresponds to result sample m - d
    underruns, missed : int, final counters of the rig
    status : dict, the rig's final status (timing of the rig side included)
    rtt_us : list, setpoint publication to the measurement of the sample it produced [us]
    meas_latency_us : list, measurement publication to reception [us]
    wall_time : float [s]
    """

    rig: str
    clock: str
    method: str
    delay: int
    k: np.ndarray
    setpoint_k: np.ndarray
    state: np.ndarray
    flags: np.ndarray
    t: np.ndarray
    encoders: np.ndarray
    curvatures: np.ndarray
    currents: np.ndarray
    r_true: np.ndarray
    q_true: np.ndarray
    voltage: np.ndarray
    setpoints: dict[str, np.ndarray]
    underruns: int
    missed: int
    status: dict[str, Any] = field(default_factory=dict)
    rtt_us: list[float] = field(default_factory=list)
    meas_latency_us: list[float] = field(default_factory=list)
    wall_time: float = 0.0


# ------------------------------------------------------------------------------- checks
#: The drives' reaction sets these tolerances: a position step ds in the setpoint gives a
#: current-command step of about Kpp Kpv ds (2.9 kA/m on the reference rig), a velocity
#: step dv one of Kpv dv (38 A s/m). The solvers' results stay far below them (trapezoid
#: residuals ~2e-9 m and ~3e-6 m/s on the reference tasks; 2.2e-5 m and 0.045 m/s for the
#: current-saturated ``optimal`` line in 0.15 s, whose current jumps -6 A to 6 A).
#: position step per sample beyond the trapezoid of its velocities [m] (about 0.3 A)
POSITION_JUMP_TOL = 1e-4
#: velocity step per sample beyond the trapezoid of its accelerations [m/s] (about 3.8 A
#: for one sample: no larger than the current steps of that ``optimal`` result itself)
VELOCITY_JUMP_TOL = 0.1
#: actuator speed [m/s] at the first and the last sample: the rig is at rest before the
#: stream and holds the last setpoint after it, so the result must start and end at rest
REST_VELOCITY_TOL = 1e-2
#: default tolerance of the rig's pose against the start [m]: the first setpoint must not
#: be a jump either
POSE_TOLERANCE = POSITION_JUMP_TOL


def _shapes(result: InversionResult, model: Model) -> None:
    arrays = {name: np.asarray(getattr(result, name)) for name in ("t", "q", "qd", "qdd", "u")}
    t = arrays["t"]
    if t.ndim != 1 or t.size < 2:
        raise FlexinvError("invalid_task", f"the result's time grid has shape {t.shape}: "
                           f"expected (N,) with N >= 2")
    want = {"q": model.n_q, "qd": model.n_q, "qdd": model.n_q, "u": model.n_u}
    for name, width in want.items():
        a = arrays[name]
        if a.shape != (t.size, width):
            raise FlexinvError("invalid_task", f"the result's {name} has shape {a.shape}, "
                               f"model {model.name} needs ({t.size}, {width}): the result "
                               f"does not fit the model")
    for name, a in arrays.items():
        if not np.issubdtype(a.dtype, np.number) or not np.all(np.isfinite(a)):
            raise FlexinvError("invalid_task", f"the result's {name} has non-finite values")
    names = result.names or {}
    for key, expected in (("q", model.q_names), ("u", model.u_names)):
        got = names.get(key)
        if got is not None and list(got) != list(expected):
            raise FlexinvError("invalid_task", f"the result's {key} are {list(got)}, model "
                               f"{model.name} has {list(expected)}: the result does not fit "
                               f"the model")


def hold_stop_positions(model: Model, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where the rig's safe hold would stop if the stream were lost at each sample.

    The hold is a coordinated stop (``plant_sim/node.py``): the fastest actuator decelerates
    at ``HOLD_DECELERATION``, the others proportionally, so all stop after
    T = max_j |v_j| / a and actuator j travels v_j T / 2.

    Parameters
    ----------
    model : Model
    s, v : ndarray, shape (N, f_a)
        Actuator positions [m] and velocities [m/s].

    Returns
    -------
    ndarray, shape (N, f_a)
        The stop positions [m].
    """
    from flexinv.plant_sim.drives import HOLD_DECELERATION

    t_stop = np.abs(v).max(axis=1, keepdims=True) / HOLD_DECELERATION
    return s + 0.5 * v * t_stop


def _velocity_limits(result: InversionResult, model: Model) -> None:
    """Refuse actuator speeds beyond the model's ``velocity`` limit (when it has one) or
    from which the safe hold could not stop inside the stroke and the slider gap."""
    act, lim = model.actuated, model.limits
    s, v, t = result.q[:, act], result.qd[:, act], result.t
    if "velocity" in lim:
        k = int(np.argmax(np.abs(v).max(axis=1)))
        vk = float(np.abs(v[k]).max())
        if vk > float(lim["velocity"]):
            raise FlexinvError(
                "limit_exceeded", f"the result exceeds the velocity limit {lim['velocity']} "
                f"m/s by {vk - lim['velocity']:.4g} at t = {t[k]:.4f} s", "/trajectory",
                {"limit": "velocity", "excess": vk - float(lim["velocity"]),
                 "time": float(t[k])})
    stop = hold_stop_positions(model, s, v)
    margins = []
    if "stroke" in lim:
        lo, hi = lim["stroke"]
        margins.append(np.minimum(stop - lo, hi - stop).min(axis=1))
    if "min_gap" in lim and len(act) == 2:
        margins.append(stop[:, 0] - stop[:, 1] - lim["min_gap"])
    if not margins:
        return
    margin = np.minimum.reduce(margins)
    k = int(np.argmin(margin))
    if margin[k] < 0:
        raise FlexinvError(
            "limit_exceeded", f"the result's actuator speed {np.abs(v[k]).max():.4g} m/s at "
            f"t = {t[k]:.4f} s is beyond the velocity limit: the safe hold would stop at "
            f"{np.round(stop[k], 4).tolist()} m, {-margin[k]:.4g} m beyond the stroke or "
            f"the slider gap", "/trajectory",
            {"limit": "velocity", "excess": float(-margin[k]), "time": float(t[k])})


def check_result(result: InversionResult, model: Model, sample_time: float = 5e-4) -> None:
    """Refuse a result the rig must not run (before any setpoint is sent).

    Refused, in this order: a shape or signal names that do not fit ``model``, non-finite
    values, a time grid off the rig's ``sample_time`` [s], actuators not at rest at the
    first or the last sample (``REST_VELOCITY_TOL``), the model's limits (stroke, slider
    gap, current, joint windows: ``limit_exceeded``), actuator speeds from which the safe
    hold could not stop inside the stroke (``limit_exceeded``, limit ``velocity``), and
    discontinuities: position steps not explained by the velocities
    (``POSITION_JUMP_TOL``) or velocity steps not explained by the accelerations
    (``VELOCITY_JUMP_TOL``). Every refusal is a FlexinvError (``invalid_task`` unless
    noted).
    """
    from flexinv.solvers.post_processing import limit_margins

    act = model.actuated
    _shapes(result, model)
    dt = np.diff(result.t)
    if not sample_time > 0 or np.abs(dt - sample_time).max() > 1e-9:
        raise FlexinvError("invalid_task", f"the result is not sampled at the rig's sample "
                           f"time {sample_time} s (steps {dt.min():.6g} .. {dt.max():.6g} s)")
    s, v, a = result.q[:, act], result.qd[:, act], result.qdd[:, act]
    for where, k in (("first", 0), ("last", -1)):
        if np.abs(v[k]).max() > REST_VELOCITY_TOL:
            raise FlexinvError(
                "invalid_task", f"the actuators are not at rest at the {where} sample "
                f"(velocities {np.round(v[k], 6).tolist()} m/s, t = {result.t[k]:.4f} s): "
                f"the rig is at rest before the stream and holds after it; a result must "
                f"start and end at rest (within {REST_VELOCITY_TOL} m/s)")
    for name, m in limit_margins(model, result.q, result.u, result.t).items():
        if m["margin"] < 0:
            raise FlexinvError(
                "limit_exceeded", f"the result exceeds the {name} limit {model.limits[name]} "
                f"by {-m['margin']:.4g} at t = {m['time']:.4f} s", "/trajectory",
                {"limit": name, "excess": -m["margin"], "time": m["time"]})
    _velocity_limits(result, model)
    # a step must agree with the trapezoid of the derivatives (exact for a piecewise
    # linear derivative, dt^3-small for a smooth one)
    for what, x, xd, tol, unit in (("position", s, v, POSITION_JUMP_TOL, "m"),
                                   ("velocity", v, a, VELOCITY_JUMP_TOL, "m/s")):
        res = np.abs(np.diff(x, axis=0) - 0.5 * (xd[1:] + xd[:-1]) * dt[:, None]).max(axis=1)
        k = int(np.argmax(res))
        if res[k] > tol:
            raise FlexinvError(
                "invalid_task", f"the actuator {what} jumps by {res[k]:.4g} {unit} at "
                f"t = {result.t[k]:.4f} s (inconsistent with its derivative; tolerance "
                f"{tol} {unit} per sample)", "",
                {"jump": float(res[k]), "signal": what, "time": float(result.t[k])})


def check_start_pose(result: InversionResult, model: Model, encoders: np.ndarray,
                     tolerance: float = POSE_TOLERANCE) -> None:
    """The rig's actuators must be within ``tolerance`` [m] of the trajectory's start."""
    s0 = result.q[0, model.actuated]
    enc = np.asarray(encoders, dtype=float).ravel()
    if enc.size != s0.size or not np.all(np.isfinite(enc)) or np.abs(enc - s0).max() > tolerance:
        raise FlexinvError(
            "invalid_task", f"the rig's actuators are at {np.round(enc, 6).tolist()} m, "
            f"the trajectory starts at {np.round(s0, 6).tolist()} m (tolerance {tolerance} "
            f"m): move the rig to the start first (no approach move is made)")


def voltage_margin(result: InversionResult, model: Model, effects: dict[str, Any]) -> dict:
    """Peak motor voltage the result needs, R i + L di/dt + kF s' (friction not included),
    against the rig's supply; negative ``margin`` [V] means the drives will saturate."""
    act = model.actuated
    kF = np.array([model.B_const[act[j], j] for j in range(model.n_u)])
    u, sd = result.u, result.qd[:, act]
    L, R, vmax = effects.get("L", 0.0), effects.get("R", 0.0), effects.get("v_max", np.inf)
    v = R * u + L * np.gradient(u, result.t, axis=0) + kF * sd
    peak = np.abs(v).max(axis=0)
    over = (np.abs(v) > vmax).sum(axis=0) * float(result.t[1] - result.t[0])
    return {"peak_V": peak.tolist(), "v_max": vmax, "margin": float(vmax - peak.max()),
            "time_over_s": over.tolist()}


# ----------------------------------------------------------------------------- zenoh io
def control(session, rig: str, cmd: dict[str, Any], timeout: float = 10.0) -> dict[str, Any]:
    """Send a control command to ``rig/<rig>/control``; the rig's JSON reply.

    Raises FlexinvError ``timeout`` when no rig answers, or the rig's error."""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise FlexinvError("timeout", f"rig {rig!r} did not answer {cmd.get('cmd')!r} "
                               f"within {timeout} s")
        replies = session.get(f"rig/{rig}/control", payload=json.dumps(cmd).encode(),
                              timeout=min(remaining, 2.0))
        for reply in replies:
            if reply.ok is None:
                continue
            doc = json.loads(reply.ok.payload.to_bytes())
            if "error" in doc:
                raise FlexinvError(doc["error"].get("code", "invalid_task"),
                                   f"rig {rig}: {doc['error'].get('message')}")
            return doc
        time.sleep(0.05)


def _model_spec(model: Model) -> dict[str, Any]:
    return {"name": model.name, "parameters": model.parameter_overrides()}


def stream(result: InversionResult, model: Model, rig: str,
           controller: Controller | None = None, *, session=None,
           connect: tuple[str, ...] = (), clock: str = "lockstep", delay: int | None = None,
           reset: bool = False, seed: int | None = None, timeout: float = 10.0,
           pose_tolerance: float = POSE_TOLERANCE, stop_after: int | None = None) -> RunRecord:
    """Stream ``result`` to rig ``rig`` and record the run.

    Parameters
    ----------
    result, model : the feedforward and the (nominal) model it was computed for.
    controller : the per-sample controller (default :class:`FeedforwardController`).
    session : an open Zenoh session; default: one opened here on ``connect``.
    clock : the rig's clock, only for the default ``delay`` and the record.
    delay : pipeline depth d [samples] (default ``DEFAULT_DELAY[clock]``).
    reset : place a simulated rig at the result's start pose (and reseed its noise with
        ``seed``) instead of checking its pose.
    timeout : every network wait is bounded by it [s]; a rig silent that long mid-stream
        is a lost link (``unavailable``; the rig holds safely on its own).
    pose_tolerance : the rig's actuators must be this close to the start [m].
    stop_after : stop sending after this many setpoints (tests of the underrun hold).

    Returns
    -------
    RunRecord
        Also when the rig ended the run in a safe hold (``status["reason"]`` says why;
        :func:`report` has ``complete`` False).

    Raises
    ------
    FlexinvError
        Before any setpoint is sent: ``invalid_task`` / ``limit_exceeded`` for a result the
        rig must not run (:func:`check_result`, :func:`check_start_pose`, a rig of another
        model or sample time), ``busy`` for a rig already running; ``timeout`` when the rig
        does not answer; ``unavailable`` when it falls silent mid-stream.
    """
    # the result's own step first (uniform, everything else), the rig's once it answers
    t = np.asarray(result.t)
    check_result(result, model, float(t[1] - t[0]) if t.ndim == 1 and t.size > 1 else 5e-4)
    if session is None:
        import zenoh

        from flexinv.zenoh_config import zenoh_config

        with zenoh.open(zenoh_config(connect=connect)) as s:
            return stream(result, model, rig, controller, session=s, clock=clock,
                          delay=delay, reset=reset, seed=seed, timeout=timeout,
                          pose_tolerance=pose_tolerance, stop_after=stop_after)
    import zenoh

    controller = controller or FeedforwardController()
    controller.reset(model, result)
    d = DEFAULT_DELAY.get(clock, 8) if delay is None else int(delay)
    status = control(session, rig, {"cmd": "status"}, timeout)
    if status.get("state") in ("running", "hold"):
        raise FlexinvError("busy", f"rig {rig} is {status['state']}")
    if reset:
        cmd = {"cmd": "reset", "q0": result.q[0].tolist(), "model": _model_spec(model)}
        if seed is not None:
            cmd["seed"] = int(seed)
        status = control(session, rig, cmd, max(timeout, 60.0))
    if "pose" not in status:
        raise FlexinvError("invalid_task", f"rig {rig} reports no pose; reset it first")
    # the rig's own sample time and model, not the result's claim: a result sampled at
    # 0.5 ms on a 1 ms rig would run at half speed
    check_result(result, model, float(status.get("sample_time", 5e-4)))
    if status.get("model", model.name) != model.name:
        raise FlexinvError("invalid_task", f"rig {rig} runs model {status['model']!r}, the "
                           f"result is for {model.name!r}")
    check_start_pose(result, model, np.array(status["pose"]["encoders"]), pose_tolerance)
    vm = voltage_margin(result, model, status.get("effects", {}))
    if vm["margin"] < 0:
        over = ", ".join(f"motor {j + 1} {1e3 * t_over:.1f} ms"
                         for j, t_over in enumerate(vm["time_over_s"]) if t_over > 0)
        log.warning("the %s result needs up to %.1f V, beyond the rig's %.1f V supply (%s; "
                    "friction not included): the drives will saturate", result.method,
                    max(vm["peak_V"]), vm["v_max"], over)

    N = result.t.size
    n_send = N if stop_after is None else min(N, int(stop_after))
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.declare_subscriber(
        f"rig/{rig}/measurement",
        lambda smp: inbox.put((smp.payload.to_bytes(), time.perf_counter_ns())))
    pub = session.declare_publisher(f"rig/{rig}/setpoint",
                                    congestion_control=zenoh.CongestionControl.BLOCK,
                                    express=True)
    rows: list[S.MeasurementSample] = []
    sp_pos, sp_vel, sp_cur = (np.zeros((n_send, model.n_u)) for _ in range(3))
    sent_ns = np.zeros(n_send, dtype=np.int64)
    rtt, mlat = [], []
    t0 = time.perf_counter()
    try:
        time.sleep(0.05)  # let the subscriber's declaration reach the rig
        control(session, rig, {"cmd": "start", "delay": d,
                               "stream_timeout": max(0.2, min(2.0, timeout / 4))}, timeout)
        sent = 0
        lookahead = int(getattr(controller, "lookahead", 0))

        def record(sp, t_send: int) -> bytes:
            nonlocal sent
            flags = S.SP_LAST if sent == N - 1 else 0
            out = S.encode_setpoint(sent, sp.position, sp.velocity, sp.current, flags, t_send)
            sp_pos[sent], sp_vel[sent], sp_cur[sent] = sp.position, sp.velocity, sp.current
            sent_ns[sent] = t_send
            sent += 1
            return out

        newest = -1  # the newest measured sample
        while True:
            # An open-loop controller runs ahead of the measurements (bounded window), so
            # the rig and this client work concurrently instead of one round trip a sample;
            # what it may send is batched, SETPOINT_BATCH records a message.
            while lookahead and sent < n_send and sent <= newest + lookahead:
                t_send = time.perf_counter_ns()
                batch = []
                while (sent < n_send and sent <= newest + lookahead
                       and len(batch) < SETPOINT_BATCH):
                    batch.append(record(controller.setpoint(sent), t_send))
                pub.put(b"".join(batch))
            try:
                data, t_rx = inbox.get(timeout=timeout)
            except queue.Empty as exc:
                raise FlexinvError(
                    "unavailable", f"rig {rig} fell silent mid-stream: no measurement for "
                    f"{timeout} s after {len(rows)} measurements and {sent} of {N} setpoints; "
                    f"the link is lost (the rig holds safely on its own)", "",
                    {"measurements": len(rows), "setpoints_sent": sent,
                     "n_samples": N}) from exc
            finished = False
            for m in S.decode_measurements(data):
                rows.append(m)
                newest = max(newest, m.k)
                mlat.append((t_rx - m.t_pub_ns) / 1e3)
                if 0 <= m.setpoint_k < n_send:
                    rtt.append((t_rx - sent_ns[m.setpoint_k]) / 1e3)
                if m.flags & S.MS_LAST or m.state == S.STATE_DONE:
                    finished = True
                    break
                if not lookahead and sent < n_send and m.k == sent:
                    sp = controller.step(Measurement(m.k, m.t, m.encoders, m.curvatures,
                                                     m.currents, m.r_true, m.state))
                    pub.put(record(sp, time.perf_counter_ns()))
            if finished:
                break
        final = control(session, rig, {"cmd": "status"}, timeout)
        if final.get("reason") != "stream complete":
            log.warning("rig %s aborted the run after %d of %d setpoints: safe hold (%s)",
                        rig, sent, N, final.get("reason") or final.get("state"))
    finally:
        sub.undeclare()
        pub.undeclare()
    wall = time.perf_counter() - t0

    def col(name: str) -> np.ndarray:
        return np.array([getattr(r, name) for r in rows])

    rec = RunRecord(
        rig=rig, clock=clock, method=result.method, delay=d, k=col("k"),
        setpoint_k=col("setpoint_k"), state=col("state"), flags=col("flags"), t=col("t"),
        encoders=col("encoders"), curvatures=col("curvatures"), currents=col("currents"),
        r_true=col("r_true"), q_true=col("q_true"), voltage=col("voltage"),
        setpoints={"position": sp_pos, "velocity": sp_vel, "current": sp_cur},
        underruns=int(rows[-1].underruns), missed=int(rows[-1].missed), status=final,
        rtt_us=rtt, meas_latency_us=mlat, wall_time=wall)
    return rec


# ------------------------------------------------------------------------------- report
def _pct(x) -> dict[str, float | None]:
    if len(x) == 0:
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(x, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def aligned(record: RunRecord, result: InversionResult) -> tuple[np.ndarray, np.ndarray]:
    """Indices (result samples j, record rows m) that correspond: m = j + delay."""
    j = np.arange(result.t.size)
    m = j + record.delay
    ok = m < record.k.size
    return j[ok], m[ok]


def report(record: RunRecord, result: InversionResult, model: Model | None = None
           ) -> dict[str, Any]:
    """The run report: exact end-effector 2-D error e_rms / e_max [m] over the horizon,
    the same per actuator, underruns, missed deadlines, timing."""
    j, m = aligned(record, result)
    e = np.linalg.norm(record.r_true[m] - result.r_desired[j], axis=1)
    act = (model.actuated if model is not None else
           [result.names["q"].index(n) for n in result.names["actuated"]])
    ea = np.abs(record.encoders[m] - result.q[j][:, act])
    ea_true = np.abs(record.q_true[m][:, act] - result.q[j][:, act])
    wall = record.wall_time
    horizon = float(result.t[-1] - result.t[0])
    return {
        "rig": record.rig, "clock": record.clock, "method": result.method,
        "n_samples": int(result.t.size), "delay": record.delay,
        # complete: every sample measured and the rig ran the stream to its LAST setpoint
        # (not a safe hold: a lost stream, a stop)
        "complete": bool(j.size == result.t.size
                         and record.status.get("reason") == "stream complete"),
        "e_rms": float(np.sqrt(np.mean(e**2))), "e_max": float(e.max()),
        "t_e_max": float(result.t[j[int(np.argmax(e))]]),
        "actuators": {"names": result.names["actuated"],
                      "e_rms": np.sqrt(np.mean(ea_true**2, axis=0)).tolist(),
                      "e_max": ea_true.max(axis=0).tolist(),
                      "encoder_e_max": ea.max(axis=0).tolist()},
        "underruns": record.underruns, "missed_deadlines": record.missed,
        "timing": {
            "wall_time_s": wall, "speed_vs_realtime": horizon / wall if wall > 0 else None,
            "round_trip_us": _pct(record.rtt_us),
            "measurement_latency_us": _pct(record.meas_latency_us),
            "rig": record.status.get("timing", {}),
        },
        "rig_state": record.status.get("state"), "rig_reason": record.status.get("reason"),
        "effects": record.status.get("effects", {}), "seed": record.status.get("seed"),
    }


def plot_run(record: RunRecord, result: InversionResult, directory: str | Path,
             model: Model | None = None) -> list[Path]:
    """Pictures of a run (PNG) in ``directory``: path, y(t), error, currents, deflection."""
    from flexinv.client.plots import pyplot

    plt = pyplot()
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    j, m = aligned(record, result)
    t = result.t[j]
    r, rd = record.r_true[m], result.r_desired[j]
    e = np.linalg.norm(r - rd, axis=1)
    label = result.method
    paths: list[Path] = []

    def save(fig, name: str) -> None:
        for a in fig.axes:
            a.grid(True, alpha=0.3)
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, a = plt.subplots(figsize=(6, 5), constrained_layout=True)
    if rd.shape[1] >= 2:
        a.plot(rd[:, 0] * 1e3, rd[:, 1] * 1e3, "k--", label="desired")
        a.plot(r[:, 0] * 1e3, r[:, 1] * 1e3, label=f"measured ({label})")
        a.set_xlabel("x [mm]")
        a.set_ylabel("y [mm]")
        a.axis("equal")
    else:
        a.plot(t, rd[:, 0] * 1e3, "k--", label="desired")
        a.plot(t, r[:, 0] * 1e3, label=f"measured ({label})")
        a.set_xlabel("t [s]")
    a.set_title("exact end-effector path")
    a.legend(fontsize=8)
    save(fig, "path.png")

    fig, a = plt.subplots(figsize=(7, 4), constrained_layout=True)
    c = 1 if rd.shape[1] >= 2 else 0
    a.plot(t, rd[:, c] * 1e3, "k--", label="desired")
    a.plot(t, r[:, c] * 1e3, label="measured")
    a.set_xlabel("t [s]")
    a.set_ylabel(f"{result.names['r'][c]} [mm]")
    a.legend(fontsize=8)
    save(fig, "y.png" if c == 1 else "x.png")

    fig, a = plt.subplots(figsize=(7, 4), constrained_layout=True)
    a.plot(t, e * 1e3)
    a.set_xlabel("t [s]")
    a.set_ylabel("|r - r_d| [mm]")
    a.set_title(f"end-effector error: e_rms {np.sqrt(np.mean(e**2)) * 1e3:.3f} mm, "
                f"e_max {e.max() * 1e3:.3f} mm")
    save(fig, "error.png")

    fig, a = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for k, n in enumerate(result.names["u"]):
        a.plot(t, result.u[j, k], "--", label=f"{n} feedforward")
        a.plot(t, record.currents[m, k], label=f"{n} measured")
    a.set_xlabel("t [s]")
    a.set_ylabel("current [A]")
    a.legend(fontsize=8)
    save(fig, "currents.png")

    fig, a = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for k, n in enumerate(result.names["q"]):
        if n.startswith("qe"):
            a.plot(t, result.q[j, k] * 1e3, "--", label=f"{n} planned")
            a.plot(t, record.q_true[m, k] * 1e3, label=f"{n} simulated")
    a.set_xlabel("t [s]")
    a.set_ylabel("tip deflection [mm]")
    a.set_title("link deflection")
    a.legend(fontsize=8)
    save(fig, "deflection.png")
    return paths


# ---------------------------------------------------------------------- simulator process
def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for a spawned plant node)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def spawned_sim(rig: str = "sim", clock: str = "lockstep", payload: float = 0.0,
                seed: int = 0, effects: dict[str, Any] | None = None,
                duration_limit: float = 3600.0, ready_timeout: float = 120.0,
                sim_args: tuple[str, ...] = ()) -> Iterator[str]:
    """Run ``flexinv sim`` as a subprocess on a free loopback port; yields the endpoint to
    connect to. ``sim_args`` are further options of ``flexinv sim`` (e.g.
    ``("--rt-priority", "0")``). The process is always stopped afterwards (shutdown, then
    terminate/kill)."""
    import zenoh

    from flexinv.zenoh_config import zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "flexinv.client.cli", "-q", "sim", "--rig", rig,
           "--clock", clock, "--payload", str(payload), "--seed", str(seed),
           "--zenoh-listen", endpoint, "--duration-limit", str(duration_limit)]
    for k, v in (effects or {}).items():
        cmd += ["--effect", f"{k}={v}"]
    cmd += list(sim_args)
    proc = subprocess.Popen(cmd, env=dict(os.environ))
    try:
        with zenoh.open(zenoh_config(connect=(endpoint,))) as s:
            t_end = time.monotonic() + ready_timeout
            while True:
                if proc.poll() is not None:
                    raise FlexinvError("timeout", f"flexinv sim exited with code "
                                       f"{proc.returncode} before it was ready")
                try:
                    control(s, rig, {"cmd": "status"}, timeout=2.0)
                    break
                except FlexinvError:
                    if time.monotonic() > t_end:
                        raise
        yield endpoint
    finally:
        try:
            with zenoh.open(zenoh_config(connect=(endpoint,))) as s:
                with contextlib.suppress(FlexinvError):
                    control(s, rig, {"cmd": "shutdown"}, timeout=2.0)
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
