"""The run of a rig: its record (:class:`RunRecord`), the report and the plots."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

__all__ = ["RunRecord", "aligned", "plot_run", "report", "residual_vibration"]


@dataclass
class RunRecord:
    """What a run recorded: the columns of its measurements
    (:class:`flexinv.schemas.samples.Measurement`) and what the client did. Arrays over
    the rig samples m = 0..M-1 unless noted (N: the result's samples).

    Attributes
    ----------
    k, setpoint_k, state, flags : (M,) int
    t : (M,) rig time [s]
    encoders, currents, voltage : (M, f_a) [m], [A], [V]
    curvatures : (M, n_g) [1/m]
    r_true : (M, f_o) [m]; q_true : (M, f) true chain coordinates (simulator only)
    setpoints : dict of (N, f_a) arrays ``position``, ``velocity``, ``current`` computed
        (NaN where none was)
    delay : int, pipeline depth d; rig sample m corresponds to result sample m - d
    underruns, missed : int, final counters of the rig
    status : dict, the rig's final status (timing of the rig side included)
    rtt_us : list, setpoint publication to the measurement of the sample it produced [us]
    meas_latency_us : list, measurement publication to reception [us]
    wall_time : float [s]
    r_desired : (N, f_o) the result's desired trajectory [m]
    x_true : (M, 2 f_i) the simulator's true [q_i, q_i'], or None (a remote rig)
    x_hat : (N, 2 f_i) the controller's estimate after each step, or None (none)
    step_time : (N,) wall time of the controller's call per setpoint [s] (NaN: no call)
    diverged : bool, the run was stopped by the loop's divergence criterion (its rows end
        at the measurement that tripped it)
    lost : int, measurements that never reached the client (their rows are NaN, -1)
    interrupted : bool, the client stopped the rig (Ctrl-C)
    abort : dict or None, the client's tolerance abort (end-effector error: ``t``,
        ``signal``, ``value``, ``limit``); the rig's own is its status' ``fault``
    clock_estimate : dict or None, a stamped start's clock estimate (``offset_s`` rig minus client,
        ``round_trip_s``, ``uncertainty_s``; ``ZenohRig.clock``)
    replaced : list of dict, the replacements accepted during the run (``at_sample``,
        ``at_t``, ``differences``, the new result's ``id`` and ``method``;
        ``client/rig_replace.py``)
    result : InversionResult or None, the result streamed when a replacement changed it
        (the running one up to the replacement, then the new one); None: the one given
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
    r_desired: np.ndarray | None = None
    x_true: np.ndarray | None = None
    x_hat: np.ndarray | None = None
    step_time: np.ndarray | None = None
    diverged: bool = False
    lost: int = 0
    interrupted: bool = False
    abort: dict[str, Any] | None = None
    clock_estimate: dict[str, Any] | None = None
    replaced: list[dict[str, Any]] = field(default_factory=list)
    result: Any = None

    def errors(self) -> dict[str, float]:
        """e_rms and e_max of the 2-D exact end-effector error |r - r_d| [m] over the
        result's samples (Fig. 5's measures); NaN for a diverged run or a sample never
        measured."""
        n = self.r_desired.shape[0]
        e = np.full(n, np.nan)
        if not self.diverged:
            m = np.arange(n) + self.delay
            ok = m < self.k.size
            e[ok] = np.linalg.norm(self.r_true[m[ok]] - self.r_desired[ok], axis=1)
        return {"e_rms": float(np.sqrt(np.mean(e**2))), "e_max": float(e.max())}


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
    """The run report: exact end-effector 2-D error e_rms / e_max [m] over the measured
    samples of the horizon, the same per actuator, underruns, missed deadlines, timing, the
    rig's state, reason and fault (NaN errors when no result sample was measured: a run
    that faulted inside the pipeline delay)."""
    j, m = aligned(record, result)
    if j.size == 0:  # the errors of no sample: NaN, not a failed reduction
        j, m = np.zeros(1, dtype=int), np.zeros(1, dtype=int)
        record = dataclasses.replace(record, r_true=np.full_like(result.r_desired[:1], np.nan),
                                     encoders=np.full((1, record.encoders.shape[1]), np.nan),
                                     q_true=np.full_like(result.q[:1], np.nan))
    # complete: the rig ran every sample of the stream to its LAST setpoint (not a safe
    # hold: a lost stream, a stop); measurements lost on the link are counted apart
    complete = bool(j.size == result.t.size
                    and record.status.get("reason") == "stream complete")
    if record.lost:  # measurements lost on the link: the errors of those that came
        got = record.k[m] >= 0
        j, m = (j[got], m[got]) if got.any() else (j[:1], m[:1])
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
        "complete": complete,
        "measurements_lost": record.lost,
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
        "fault": record.status.get("fault"),
        "abort": _abort(record),
        "interrupted": record.interrupted,
        "start": _start(record),
        "replaced": record.replaced,
        "stop": (residual_vibration(record.status, record.k, record.t, record.encoders,
                                    record.q_true, record.curvatures, model)
                 if _stopped(record) else None),
    }


def _abort(record: RunRecord) -> dict[str, Any] | None:
    """The tolerance that ended the run (time, signal, value, limit), the rig's or the
    client's; None."""
    fault = record.status.get("fault") or {}
    if fault.get("check") == "tolerance":
        return {key: fault.get(key) for key in ("t", "signal", "actuator", "value", "limit",
                                                "message")}
    return record.abort


def _start(record: RunRecord) -> dict[str, Any] | None:
    """A stamped start: when it was asked for, when the sample applying setpoint 0 began
    (rig clock [ns]) and the difference [s]; None for a start at once."""
    start = record.status.get("start") or {}
    if start.get("at_ns") is None:
        return None
    began = start.get("started_ns")
    return {"at_ns": start["at_ns"], "started_ns": began,
            "error_s": None if began is None else (began - start["at_ns"]) / 1e9,
            "clock": record.clock_estimate}


def _stopped(record: RunRecord) -> bool:
    return (record.status.get("stop_k") is not None
            and bool((record.k >= record.status["stop_k"]).sum() > 3))


def residual_vibration(status: dict[str, Any], k: np.ndarray, t: np.ndarray,
                       encoders: np.ndarray, q_true: np.ndarray, curvatures: np.ndarray,
                       model: Model | None = None) -> dict[str, Any]:
    """The link after a requested stop: where the stop began (``t_stop`` [s]), when the
    actuators were at rest (``t_rest``: the hold setpoint stopped, [s]), the peak tip
    deflection after rest [m] and its decay: the envelope (largest |deflection| per period
    of the first mode, taken from the zero crossings) at the start and the end of the
    observation, and its rate (``decay_rate`` [1/s], from a log-linear fit of the envelope;
    ``damping_ratio`` = rate / (2 pi f), with ``frequency`` [Hz] from the crossings).

    The deflection is the simulator's elastic coordinate where the record has it (the
    model's ``elastic`` columns of ``q_true``), else the strain gauges' curvature
    (``curvatures``, 1/m: a real rig's own measure). The arrays are the columns of the
    measurements (``RunRecord``'s, (M,) and (M, n)); ``status`` the rig's final one, with
    ``stop_k``, the sample at which the stop began."""
    k_stop = int(status["stop_k"])
    rows = np.flatnonzero(k >= k_stop)
    ok = rows[np.isfinite(t[rows])]
    elastic = model.elastic if model is not None else []
    if elastic and np.isfinite(q_true[ok][:, elastic]).all():
        signal, unit, name = q_true[ok][:, elastic[0]], "m", "tip deflection"
    else:
        signal, unit, name = curvatures[ok][:, 0], "1/m", "curvature"
    t = t[ok]
    # at rest: the actuators' encoders stop changing (1 um steps of quantisation aside)
    enc = encoders[ok]
    speed = np.abs(np.diff(enc, axis=0)).max(axis=1) / np.maximum(np.diff(t), 1e-12)
    moving = np.flatnonzero(speed > 1e-2)
    i_rest = int(moving[-1] + 1) if moving.size else 0
    out: dict[str, Any] = {"signal": name, "unit": unit, "t_stop": float(t[0]),
                           "t_rest": float(t[i_rest]),
                           "speed_at_stop": float(speed[0]) if speed.size else 0.0}
    if signal.size - i_rest < 3:
        return {**out, "peak_deflection": None, "decay_rate": None}
    mean = float(np.mean(signal[i_rest:]))
    rest = signal[i_rest:] - mean
    out["peak_deflection"] = float(np.abs(signal[i_rest:]).max())
    out["peak_oscillation"] = float(np.abs(rest).max())
    out["rest_level"] = mean
    cross = np.flatnonzero(np.diff(np.signbit(rest)))
    if cross.size >= 3:
        env = [float(np.abs(rest[a:b + 1]).max()) for a, b in zip(cross[:-2:2], cross[2::2],
                                                                 strict=True)]
        tc = t[i_rest:][cross]
        f = 0.5 / float(np.mean(np.diff(tc)))
        out.update(frequency=f, envelope_first=env[0], envelope_last=env[-1],
                   periods=len(env))
        if len(env) >= 2 and min(env) > 0:
            tm = t[i_rest:][cross[:-2:2]][:len(env)]
            rate = -float(np.polyfit(tm, np.log(env), 1)[0])
            out.update(decay_rate=rate, damping_ratio=rate / (2 * np.pi * f))
    out.setdefault("decay_rate", None)
    return out
#: a drive's voltage counts as saturated at this fraction of the supply voltage
SATURATED_FRACTION = 0.999


def _shade_runs(ax, t: np.ndarray, mask: np.ndarray, label: str | None) -> None:
    """Shade the time spans where ``mask`` holds (one legend entry)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    for n, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(t[a], t[b - 1], color="r", alpha=0.12, lw=0,
                   label=label if n == 0 else None)


def plot_run(record: RunRecord, result: InversionResult, directory: str | Path,
             model: Model | None = None) -> list[Path]:
    """Pictures of a run (PNG) in ``directory``: path, y(t), error, currents with the motor
    voltages (saturation shaded), deflection."""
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
        a.set_ylabel(f"{result.names['r'][0]} [mm]")
    a.set_title("exact end-effector path")
    a.legend(fontsize=8)
    save(fig, "path.png")

    v_max = (record.status.get("effects") or {}).get("v_max")
    volt = np.asarray(record.voltage, dtype=float)[m] if record.voltage is not None else None
    saturated = (np.zeros(t.shape, dtype=bool) if volt is None or v_max is None
                 else (np.abs(volt) >= SATURATED_FRACTION * v_max).any(axis=1))

    fig, a = plt.subplots(figsize=(7, 4), constrained_layout=True)
    c = 1 if rd.shape[1] >= 2 else 0
    _shade_runs(a, t, saturated, f"voltage saturated ({v_max:g} V supply)" if v_max else None)
    a.plot(t, rd[:, c] * 1e3, "k--", label="desired")
    a.plot(t, r[:, c] * 1e3, label="measured")
    a.set_xlabel("t [s]")
    a.set_ylabel(f"{result.names['r'][c]} [mm]")
    a.set_title(f"end-effector {result.names['r'][c]}: desired and measured ({label})")
    a.legend(fontsize=8)
    save(fig, "y.png" if c == 1 else "x.png")

    fig, a = plt.subplots(figsize=(7, 4), constrained_layout=True)
    a.plot(t, e * 1e3)
    a.set_xlabel("t [s]")
    a.set_ylabel("|r - r_d| [mm]")
    a.set_title(f"end-effector error: e_rms {np.sqrt(np.mean(e**2)) * 1e3:.3f} mm, "
                f"e_max {e.max() * 1e3:.3f} mm")
    save(fig, "error.png")

    fig, (a, av) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True, constrained_layout=True)
    for ax_ in (a, av):
        _shade_runs(ax_, t, saturated, "voltage saturated" if ax_ is av else None)
    for k, n in enumerate(result.names["u"]):
        a.plot(t, result.u[j, k], "--", color=f"C{k}", label=f"{n} feedforward")
        a.plot(t, record.currents[m, k], color=f"C{k}", alpha=0.8, label=f"{n} measured")
    a.set_ylabel("current [A]")
    a.set_title(f"motor currents: feedforward ({label}) and measured")
    a.legend(fontsize=8)
    if volt is not None:
        for k, n in enumerate(result.names["u"]):
            av.plot(t, volt[:, k], color=f"C{k}", label=f"motor {k + 1} ({n})")
    if v_max is not None:
        av.axhline(v_max, color="r", ls=":", lw=1.0, label=f"supply +-{v_max:g} V")
        av.axhline(-v_max, color="r", ls=":", lw=1.0)
    av.set_xlabel("t [s]")
    av.set_ylabel("voltage [V]")
    spell = float(saturated.sum() * np.median(np.diff(t))) if t.size > 1 else 0.0
    av.set_title(f"motor voltages: saturated at the supply for {spell * 1e3:.0f} ms"
                 if saturated.any() else "motor voltages (never saturated)")
    av.legend(fontsize=8)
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
