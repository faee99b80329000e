"""The simulated rig's sample sequencing, shared by its clocks and by the in-process rig.

One :class:`Sequencer` owns the plant of one rig and turns setpoints into samples: it
buffers setpoints by sample index, applies the pipeline delay (setpoint j over plant sample
j + d; before setpoint 0 applies the drives hold the reset pose), checks every setpoint
against the model's limits before it reaches the drives (:func:`check_setpoint`), falls back
to the safe hold (a coordinated stop, then rest) on a missing setpoint, a lost or stopped
stream or the first bad setpoint, and ends in the FAULT state a run whose simulation
diverged or whose actuators the hold does not bring to rest (a hold is done only when the
actuators are). Every sample produces one :class:`flexinv.schemas.samples.Measurement`,
handed to the ``emit`` callback; every state change calls ``emit_status``.

The Zenoh node (``plant_sim/node.py``) and its realtime clock (``plant_sim/realtime.py``)
drive a sequencer from the network; ``flexinv.client.rig_loop.PlantRig`` drives one in
process, so both run the same rig logic sample for sample.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from flexinv.plant_sim.drives import (
    HOLD_DECELERATION,
    HOLD_REST_LIMIT,
    HOLD_SETTLE,
    POSITION_JUMP_TOL,
    RESUME_POSITION_TOL,
    RESUME_VELOCITY_TOL,
    hold_stop_positions,
)
from flexinv.plant_sim.effects import PlantEffects, describe_actuators
from flexinv.plant_sim.fe_plant import FEOptions, FEPlant
from flexinv.plant_sim.plant import Plant
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model, load_model

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------ setpoint checks
@dataclass(frozen=True)
class SetpointLimits:
    """What the rig accepts as a setpoint (the model's ``limits``, the drives' tolerances).

    Attributes
    ----------
    stroke : tuple of float or None
        Actuator stroke [lo, hi] [m].
    min_gap : float or None
        Smallest slider gap s1 - s2 [m] (two actuators).
    current : float or None
        Largest feedforward current |i| [A].
    velocity : float or None
        Largest actuator speed [m/s] (the model's ``velocity`` limit, where it has one).
    position_step : float
        Largest position step per sample beyond the trapezoid of the velocities [m]
        (``POSITION_JUMP_TOL``, the rig client's tolerance on a result).
    """

    stroke: tuple[float, float] | None = None
    min_gap: float | None = None
    current: float | None = None
    velocity: float | None = None
    position_step: float = POSITION_JUMP_TOL

    @classmethod
    def of(cls, model: Model) -> SetpointLimits:
        lim = model.limits
        gap = lim.get("min_gap") if model.n_u == 2 else None
        return cls(tuple(map(float, lim["stroke"])) if "stroke" in lim else None,
                   None if gap is None else float(gap),
                   float(lim["current"]) if "current" in lim else None,
                   float(lim["velocity"]) if "velocity" in lim else None)


def _fault(sp: S.SetpointSample, check: str, value: Any, limit: Any, actuator: int | None,
           text: str) -> dict[str, Any]:
    return {"setpoint": int(sp.k), "check": check, "actuator": actuator, "value": value,
            "limit": limit, "message": f"setpoint {sp.k} refused ({check}): {text}"}


def _hold_stop_speed(s: np.ndarray, v: np.ndarray, lim: SetpointLimits) -> float:
    """The largest speed along the direction of ``v`` from which the safe hold still stops
    inside the stroke and the slider gap (the stop travel grows with the speed squared)."""
    vmax = float(np.abs(v).max())
    travel = hold_stop_positions(s, v) - s  # at speed vmax
    room = [np.inf]
    if lim.stroke is not None:
        lo, hi = lim.stroke
        room += [(hi - sj) / tj for sj, tj in zip(s, travel, strict=True) if tj > 0]
        room += [(lo - sj) / tj for sj, tj in zip(s, travel, strict=True) if tj < 0]
    if lim.min_gap is not None and travel[0] - travel[1] < 0:
        room.append((s[0] - s[1] - lim.min_gap) / (travel[1] - travel[0]))
    return vmax * math.sqrt(max(min(room), 0.0))


#: margin of the fast path of :func:`check_setpoint` [m]: a setpoint this close to a limit
#: takes the detailed checks, so that rounding never decides between the two
_FAST_MARGIN = 1e-12


def _passes(sp: S.SetpointSample, prev: tuple[np.ndarray, np.ndarray], lim: SetpointLimits,
            ts: float) -> bool:
    """Whether ``sp`` clearly passes every check of :func:`check_setpoint` (in plain floats:
    a handful of numpy calls on arrays of two cost more than the plant's sample on the
    realtime clock). False means only: look in detail."""
    s, v, i = sp.position.tolist(), sp.velocity.tolist(), sp.current.tolist()
    if not all(map(math.isfinite, s + v + i)):
        return False
    p0, v0 = prev[0].tolist(), prev[1].tolist()
    m = _FAST_MARGIN
    half = 0.5 * ts
    for sj, vj, pj, wj in zip(s, v, p0, v0, strict=True):
        if abs(sj - pj - half * (vj + wj)) > lim.position_step - m:
            return False
    vmax = max(map(abs, v))
    if lim.velocity is not None and vmax > lim.velocity - m:
        return False
    if lim.current is not None and max(map(abs, i)) > lim.current - m:
        return False
    t_stop = vmax / HOLD_DECELERATION  # the hold's stop (``hold_stop_positions``)
    stop = [sj + 0.5 * vj * t_stop for sj, vj in zip(s, v, strict=True)]
    if lim.stroke is not None:
        lo, hi = lim.stroke
        if min(s + stop) < lo + m or max(s + stop) > hi - m:
            return False
    if lim.min_gap is not None and min(s[0] - s[1], stop[0] - stop[1]) < lim.min_gap + m:
        return False
    return True


def check_setpoint(sp: S.SetpointSample, prev: tuple[np.ndarray, np.ndarray],
                   lim: SetpointLimits, ts: float) -> dict[str, Any] | None:
    """The first check a setpoint fails, or None.

    In this order: ``finite`` values; ``stroke``; slider ``gap``; ``step``: the position
    step from the command applied over the previous sample, ``prev`` = (positions [m],
    velocities [m/s]), beyond the trapezoid of the velocities (``lim.position_step``);
    ``speed``: the model's velocity limit, and a speed from which the safe hold would stop
    beyond the stroke or the gap; ``current``: the feedforward current.

    Returns
    -------
    dict or None
        ``setpoint`` (its index), ``check``, ``actuator`` (index or None), ``value`` and
        ``limit`` (SI units; non-finite values as strings), ``message``.
    """
    if _passes(sp, prev, lim, ts):
        return None
    s, v, i = sp.position, sp.velocity, sp.current
    for name, a in (("position", s), ("velocity", v), ("current", i)):
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            j = int(bad[0])
            return _fault(sp, "finite", str(a[j]), "finite", j,
                          f"{name} of actuator {j + 1} is {a[j]}")
    if lim.stroke is not None:
        lo, hi = lim.stroke
        out = np.flatnonzero((s < lo) | (s > hi))
        if out.size:
            j = int(out[0])
            return _fault(sp, "stroke", float(s[j]), [lo, hi], j,
                          f"actuator {j + 1} at {s[j]:.6g} m, stroke [{lo:g}, {hi:g}] m")
    if lim.min_gap is not None and s[0] - s[1] < lim.min_gap:
        gap = float(s[0] - s[1])
        return _fault(sp, "gap", gap, lim.min_gap, None,
                      f"slider gap {gap:.6g} m below its minimum {lim.min_gap:g} m")
    p0, v0 = prev
    res = np.abs(s - p0 - 0.5 * (v + v0) * ts)
    j = int(np.argmax(res))
    if res[j] > lim.position_step:
        return _fault(sp, "step", float(res[j]), lim.position_step, j,
                      f"actuator {j + 1} steps {res[j]:.6g} m beyond the trapezoid of its "
                      f"velocities (tolerance {lim.position_step:g} m per sample)")
    j = int(np.argmax(np.abs(v)))
    if lim.velocity is not None and abs(v[j]) > lim.velocity:
        return _fault(sp, "speed", float(abs(v[j])), lim.velocity, j,
                      f"actuator {j + 1} at {abs(v[j]):.6g} m/s, limit {lim.velocity:g} m/s")
    if abs(v[j]) > 0:
        v_stop = _hold_stop_speed(s, v, lim)
        if abs(v[j]) > v_stop:
            return _fault(sp, "speed", float(abs(v[j])), v_stop, j,
                          f"actuator {j + 1} at {abs(v[j]):.6g} m/s: the safe hold would "
                          f"stop at {np.round(hold_stop_positions(s, v), 4).tolist()} m, "
                          f"beyond the stroke or the slider gap (largest speed here "
                          f"{v_stop:.4g} m/s)")
    if lim.current is not None:
        j = int(np.argmax(np.abs(i)))
        if abs(i[j]) > lim.current:
            return _fault(sp, "current", float(i[j]), lim.current, j,
                          f"motor {j + 1} feedforward current {i[j]:.6g} A, limit "
                          f"{lim.current:g} A")
    return None


#: default thresholds of a run [m]: a drive this far behind its setpoint is not following
#: (the reference line at 48 V, saturated drives, stays below 4 mm; a stalled or blocked
#: axis crosses it within milliseconds), and an end effector this far off its path is
#: about to hit something
DEFAULT_ACTUATOR_TOLERANCE = 1e-2
DEFAULT_END_EFFECTOR_TOLERANCE = 2e-2


@dataclass(frozen=True)
class Tolerances:
    """Per-run thresholds past which the rig goes to its safe hold
    (``--abort-on actuator=1e-3,end_effector=2e-3``).

    Attributes
    ----------
    actuator : float or None
        Largest actuator following error |encoder - setpoint position| [m], checked by the
        rig on every sample that applies a streamed setpoint (None: not checked).
    end_effector : float or None
        Largest end-effector error |r^ - r_d| [m] of a controller that estimates it
        (checked by the client, which then stops the rig; None: not checked).
    """

    actuator: float | None = DEFAULT_ACTUATOR_TOLERANCE
    end_effector: float | None = DEFAULT_END_EFFECTOR_TOLERANCE

    def __post_init__(self) -> None:
        for name in ("actuator", "end_effector"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v)
                                      and v > 0):
                raise ValueError(f"tolerance {name} = {v!r} must be a positive number [m]")

    @classmethod
    def parse(cls, text: str | dict[str, Any] | None) -> Tolerances:
        """From ``"actuator=1e-3,end_effector=2e-3"`` or a dict; names not given keep their
        defaults, ``NAME=off`` disables one."""
        if text is None:
            return cls()
        return cls(**named_values(text, cls, off=True, unit="m"))

    def to_dict(self) -> dict[str, float | None]:
        return dataclasses.asdict(self)

    def actuator_exceeded(self, encoders: np.ndarray, position: np.ndarray, t: float,
                          k: int) -> dict[str, Any] | None:
        """The fault of a following error past ``actuator`` at rig time ``t`` [s] (the
        setpoint ``k`` about to be applied), or None."""
        if self.actuator is None:
            return None
        # plain floats: this runs on every sample of the realtime clock
        err = [abs(p - e) for p, e in zip(position.tolist(), encoders.tolist(), strict=True)]
        j = max(range(len(err)), key=err.__getitem__)
        if not err[j] > self.actuator:
            return None
        return {"setpoint": int(k), "check": "tolerance", "signal": "actuator", "actuator": j,
                "t": float(t), "value": float(err[j]), "limit": self.actuator,
                "message": f"tolerance exceeded at t = {t:.4f} s: actuator {j + 1} following "
                           f"error {err[j] * 1e3:.4g} mm, limit {self.actuator * 1e3:.4g} mm"}


def named_values(text: str | dict[str, Any], cls, *, off: bool, unit: str
                 ) -> dict[str, float | None]:
    """The fields of dataclass ``cls`` given as ``"name=value,..."`` or a dict, as floats
    (``off``: ``NAME=off`` gives None); ValueError naming an unknown name or a bad value."""
    items = dict(text) if isinstance(text, dict) else dict(
        part.split("=", 1) if "=" in part else (part, "") for part in
        str(text).split(",") if part.strip())
    known = {f.name for f in dataclasses.fields(cls)}
    values: dict[str, float | None] = {}
    for name, raw in items.items():
        name = name.strip()
        if name not in known:
            raise ValueError(f"unknown tolerance {name!r}; known: {sorted(known)}")
        if off and (raw is None or str(raw).strip().lower() == "off"):
            values[name] = None
            continue
        try:
            values[name] = float(raw)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"tolerance {name}: {raw!r} is not a number [{unit}]") from exc
    return values


def _pcts(x: list[float]) -> dict[str, float | None]:
    if not x:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(x, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}


# ------------------------------------------------------------------------------ the rig
class Sequencer:
    """The samples of one simulated rig (see the module docstring).

    Parameters
    ----------
    rig, clock : str
        Rig name and clock (for the status).
    model : str or Plant
        Default model name (a ``reset`` may name another), or the plant itself.
    effects : PlantEffects
        Plant-only effects (payload included).
    seed : int
        Noise seed (a ``reset`` may override it).
    max_gap : int
        Consecutive underruns before the stream counts as lost.
    emit : callable
        Called with each sample's Measurement.
    emit_status : callable
        Called on every state change.
    check_setpoints : bool
        Check every setpoint (default; False: an in-process experiment's choice).
    fe_elements : int or None
        None: the reduced plant (:class:`~flexinv.plant_sim.plant.Plant`); N: the
        finite-element plant with N elements on the flexible link
        (:class:`~flexinv.plant_sim.fe_plant.FEPlant`).
    """

    def __init__(self, rig: str, clock: str, model: str | Plant | FEPlant,
                 effects: PlantEffects, seed: int, max_gap: int,
                 emit: Callable[[S.Measurement], None], emit_status: Callable[[], None],
                 check_setpoints: bool = True, fe_elements: int | None = None):
        self.rig, self.clock, self.effects, self.seed = rig, clock, effects, seed
        self.fe_elements = fe_elements
        self.max_gap, self.check_setpoints = max_gap, check_setpoints
        self.emit, self.emit_status = emit, emit_status
        self.ts = effects.sample_time
        self._models: dict[str, Model] = {}
        # a plant object as it is (the reduced Plant or an FEPlant), a name loads its model
        self.plant = (self._plant_for({"name": model, "parameters": {}})
                      if isinstance(model, str) else model)
        self.state = S.STATE_READY
        self.reason = ""
        #: the setpoint limits of the plant's model, built once per model
        self._limits: tuple[Model, SetpointLimits] | None = None
        #: setpoints decoded since the process started (any state): a refused stream
        #: leaves it unchanged
        self.setpoints_received = 0
        self.clear_run()

    # ------------------------------------------------------------------ bookkeeping
    def _plant_for(self, spec: dict[str, Any]) -> Plant:
        """The plant of a task's ``model`` (:meth:`~flexinv.solvers.model.Model.task_model`):
        a name, or a model document inline (a document, never code, travels)."""
        key = json.dumps(spec, sort_keys=True)
        if key not in self._models:
            source = spec["document"] if "document" in spec else spec["name"]
            self._models[key] = load_model(source, spec.get("parameters") or None,
                                           options=spec.get("options") or None)
        model = self._models[key]
        cur = getattr(self, "plant", None)
        if cur is not None and cur.nominal is model:
            return cur
        if self.fe_elements is not None:
            return FEPlant(model, self.effects, seed=self.seed,
                           options=FEOptions(elements=self.fe_elements))
        return Plant(model, self.effects, seed=self.seed)

    def clear_run(self) -> None:
        #: setpoints by index: SetpointSample, or (flags, t_send_ns, row) (``take_row``)
        self.buffer: dict[int, Any] = {}
        self.delay = 0
        self.next_index = 0  # index of the setpoint the next plant sample applies
        self.last_index = None  # index of the LAST setpoint, once seen
        self.underruns = 0
        self.missed = 0
        self.gap = 0
        self.latched = False
        self.hold_rest = 0
        self.jitter_us: list[float] = []
        #: realtime: the computation of each sample, from its start to its measurement [us]
        self.work_us: list[float] = []
        self.latency_us: list[float] = []
        self.hold_sp: tuple[np.ndarray, np.ndarray] | None = None
        #: the command (positions, velocities) applied over the last sample
        self.applied: tuple[np.ndarray, np.ndarray] | None = None
        self.last_sp: S.SetpointSample | None = None
        self.stream_timeout = 5.0
        #: the first refused setpoint of the run (check_setpoint's dict) or the diverged
        #: simulation's reason; None while nothing failed
        self.fault: dict[str, Any] | None = None
        #: how the last realtime run's clock thread was scheduled ("SCHED_FIFO <p>" or
        #: "normal"); None in lockstep
        self.scheduling: str | None = None
        #: the stamped start (rig clock, ``time.time_ns``) of the sample applying setpoint 0,
        #: and when it began; None: the run started at once (lockstep) or on setpoint 0
        self.start_at_ns: int | None = None
        self.started_ns: int | None = None
        #: the run's tolerances (``Tolerances.actuator`` checked here) and how long a
        #: requested stop keeps measuring at rest [s]
        self.tolerances = Tolerances()
        self.hold_settle = HOLD_SETTLE
        #: plant sample at which a requested stop began (None: no stop)
        self.stop_k: int | None = None
        #: the largest step of the drives' command from one sample to the next beyond the
        #: trapezoid of its velocities [m] (streamed and hold setpoints alike: a jump the
        #: drives saw would show here)
        self.command_step_max = 0.0

    @property
    def first_sample_ns(self) -> int | None:
        """With a stamped start: when the run's first plant sample begins (rig clock [ns]),
        ``delay`` samples before the one applying setpoint 0."""
        if self.start_at_ns is None:
            return None
        return self.start_at_ns - int(round(self.delay * self.ts * 1e9))

    @property
    def limits(self) -> SetpointLimits:
        model = self.plant.nominal
        if self._limits is None or self._limits[0] is not model:
            self._limits = (model, SetpointLimits.of(model))
        return self._limits[1]

    @property
    def active(self) -> bool:
        """Whether the rig steps (a run or its hold)."""
        return self.state in (S.STATE_RUNNING, S.STATE_HOLD)

    def status(self) -> dict[str, Any]:
        p = self.plant
        st = {
            "rig": self.rig, "clock": self.clock,
            "state": S.STATE_NAMES[self.state], "reason": self.reason,
            "model": p.nominal.name, "k": p.k, "t": p.t,
            "underruns": self.underruns, "missed": self.missed,
            "setpoints_received": self.setpoints_received, "delay": self.delay,
            "sample_time": self.ts,
            "effects": self.effects.to_dict(), "seed": p.seed,
            "actuator_effects": self._actuator_effects(),
            "fault": self.fault,
            "start": {"at_ns": self.start_at_ns, "started_ns": self.started_ns},
            "stop_k": self.stop_k, "tolerances": self.tolerances.to_dict(),
            "command_step_max": self.command_step_max,
            "clock_ns": time.time_ns(),
            "timing": {"jitter_us": _pcts(self.jitter_us), "work_us": _pcts(self.work_us),
                       "setpoint_latency_us": _pcts(self.latency_us),
                       "scheduling": self.scheduling},
        }
        if p.sample is not None:
            st["pose"] = {"q": p.q.tolist(), "encoders": p.sample.encoders.tolist()}
        return st

    def _actuator_effects(self) -> list[dict[str, Any]]:
        """Each actuator's effects as the plant applies them (the smoothing velocity the
        plant derived at its reset where the effects left it open)."""
        p = self.plant
        out = describe_actuators(p.nominal, p.effects)
        in_use = getattr(p, "coulomb_velocity", None)
        if in_use is not None and p.sample is not None:
            for a, v in zip(out, in_use, strict=True):
                a["coulomb_velocity"] = float(v)
        return out

    # ------------------------------------------------------------------ commands
    def reset(self, q0, model: dict[str, Any] | None = None, seed: int | None = None) -> None:
        """Place the rig at chain coordinates ``q0`` at rest (simulator only); ``model``
        (a task's ``model``: ``name`` or ``document``, ``parameters``, ``options``; default:
        the plant's as it is) is the task's nominal model, the plant adds its payload."""
        if self.active:
            raise FlexinvError("busy", "the rig is running; stop it first")
        if model is not None:
            self.plant = self._plant_for(model)
        self.plant.reset(np.asarray(q0, dtype=float), seed=seed)
        self.state, self.reason = S.STATE_READY, ""
        self.clear_run()
        self.emit_status()

    def start(self, delay: int = 0, stream_timeout: float = 5.0, start_at_ns: int | None = None,
              tolerances: Tolerances | None = None) -> None:
        """Run: measurement 0 at once, setpoint j over plant sample j + ``delay``.

        ``start_at_ns`` (rig clock, ``time.time_ns``): the plant sample applying setpoint 0
        begins then; until then the rig holds the start pose. A time already past is
        refused (``invalid_task``), never shifted. ``tolerances``: the run's thresholds
        (the actuator following error is checked on every sample here)."""
        if start_at_ns is not None:
            ahead = (int(start_at_ns) - time.time_ns()) / 1e9
            if ahead <= 0:
                raise FlexinvError("invalid_task", f"start time {int(start_at_ns) / 1e9:.6f} "
                                   f"(rig clock) is {-ahead:.6f} s in the past; a start is "
                                   f"never shifted: give a later time")
        if self.plant.sample is None:
            raise FlexinvError("invalid_task", "reset the rig before start")
        if self.state != S.STATE_READY:
            raise FlexinvError("busy", f"the rig is {S.STATE_NAMES[self.state]}; "
                               f"reset it first")
        if int(delay) < 0:
            raise FlexinvError("invalid_task", "delay must be >= 0")
        self.clear_run()
        self.delay = int(delay)
        self.stream_timeout = float(stream_timeout)
        self.start_at_ns = None if start_at_ns is None else int(start_at_ns)
        self.tolerances = tolerances or Tolerances()
        s0 = self.plant.sample.encoders.copy()
        self.hold_sp = (s0, np.zeros_like(s0))
        self.applied = self.hold_sp
        self.state = S.STATE_RUNNING
        self.emit_status()
        self.emit(replace(self.plant.sample, state=self.state))

    def stop(self, reason: str = "stop requested", observe: float = 0.0) -> None:
        """A requested stop: the coordinated deceleration of the safe hold from the command
        applied last (where the drives are being led, at its speed), then rest, measured
        ``observe`` seconds at rest (at least ``HOLD_SETTLE``) so that the link's residual
        vibration is seen."""
        if self.state == S.STATE_RUNNING:
            if not self.latched and self.applied is not None:
                self.hold_sp = (np.array(self.applied[0], dtype=float),
                                np.array(self.applied[1], dtype=float))
            self.hold_settle = max(HOLD_SETTLE, float(observe))
            self.stop_k = self.plant.k
            self.enter_hold(reason)

    def take(self, sp: S.SetpointSample) -> bool:
        """Buffer a decoded setpoint (dropped when not running or already due); whether it
        was new. A copy of one already taken in this run (the link repeats setpoints) is
        neither buffered again nor counted."""
        return self.take_row(sp.k, sp)

    def take_row(self, k: int, row) -> bool:
        """:meth:`take` of setpoint ``k`` given as a SetpointSample or as its raw record
        (flags, t_send_ns, row [position | velocity | current] of a decoded message,
        ``samples.decode_setpoint_rows``), turned into a SetpointSample only when it is
        applied: a message of many setpoints costs one numpy view, not an object each."""
        if self.state == S.STATE_RUNNING and (k < self.next_index or k in self.buffer):
            return False
        self.setpoints_received += 1
        if self.state == S.STATE_RUNNING:
            self.buffer[k] = row
            return True
        return False

    def waits(self) -> bool:
        """Lockstep: whether the next sample needs a setpoint that is not buffered yet."""
        need = self.plant.k - self.delay
        return not self.latched and need >= 0 and need not in self.buffer

    def lose_stream(self) -> None:
        """No setpoint within the stream timeout: the hold from the last setpoint."""
        self.underruns += 1
        if self.last_sp is not None:
            self.hold_sp = (self.last_sp.position.copy(), self.last_sp.velocity.copy())
        self.enter_hold("setpoint stream lost")

    # ------------------------------------------------------------------ stepping
    def enter_hold(self, reason: str) -> None:
        self.state, self.reason, self.latched = S.STATE_HOLD, reason, True
        log.warning("rig %s: safe hold (%s)", self.rig, reason)
        self.emit_status()

    def _hold_setpoint(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The next hold setpoint: a coordinated stop (every actuator's velocity scaled by
        the same factor, the fastest decelerating at HOLD_DECELERATION), then rest."""
        pos, vel = self.hold_sp
        vmax = float(np.abs(vel).max(initial=0.0))
        scale = max(vmax - HOLD_DECELERATION * self.ts, 0.0) / vmax if vmax > 0 else 0.0
        v_new = vel * scale
        pos = pos + 0.5 * (vel + v_new) * self.ts
        self.hold_sp = (pos, v_new)
        if vmax == 0.0:
            self.hold_rest += 1
        return pos, v_new, np.zeros_like(pos)

    def _too_far_from_hold(self, sp: S.SetpointSample) -> bool:
        """Would taking up ``sp`` after the last hold setpoint be a step?"""
        pos, vel = self.hold_sp
        expected = pos + 0.5 * (vel + sp.velocity) * self.ts  # where the hold leads next
        return bool(np.abs(sp.position - expected).max() > RESUME_POSITION_TOL
                    or np.abs(sp.velocity - vel).max() > RESUME_VELOCITY_TOL)

    def _refuse(self, fault: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The first bad setpoint: the hold from where the drives estimate the actuators
        are, at their speed. Not from the last command: a stream may have run ahead of a
        plant that could not follow it (saturated drives), and a hold from there would
        carry the plant past the stop the speed check allowed."""
        self.fault = fault
        self.hold_sp = self.plant.drive_estimate
        self.enter_hold(fault["message"])
        return self._hold_setpoint()

    def _command(self, idx: int
                 ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], int, int, int]:
        """The command of the plant sample applying setpoint ``idx``, with the index and
        echo time of the streamed setpoint applied (-1, 0 for none), and the flags."""
        if self.latched:
            return self._hold_setpoint(), -1, 0, 0
        if idx < 0:
            pos, vel = self.hold_sp
            return (pos, vel, np.zeros_like(pos)), -1, 0, 0
        sp = self.buffer.pop(idx, None)
        if isinstance(sp, tuple):
            flags, t_send, row = sp
            n = row.size // 3
            sp = S.SetpointSample(idx, flags, t_send, row[:n], row[n:2 * n], row[2 * n:])
        self.next_index = idx + 1
        if sp is None:
            self.underruns += 1
            self.gap += 1
            if self.last_sp is not None and self.gap == 1:
                self.hold_sp = (self.last_sp.position.copy(), self.last_sp.velocity.copy())
            cmd = self._hold_setpoint()
            if self.gap > self.max_gap:
                self.enter_hold("setpoint stream lost")
            return cmd, -1, 0, S.MS_UNDERRUN
        if self.gap and self._too_far_from_hold(sp):
            # taking the stream up again here would make the drives jump
            self.enter_hold("stream resumed too far from the hold")
            return self._hold_setpoint(), -1, 0, 0
        fault = (check_setpoint(sp, self.applied, self.limits, self.ts)
                 if self.check_setpoints else None)
        if fault is not None:
            return self._refuse(fault), -1, 0, 0
        self.gap = 0
        self.last_sp = sp
        if sp.flags & S.SP_LAST:
            self.last_index = sp.k
        elif sp.flags & S.SP_HOLD:
            self.hold_sp = (sp.position.copy(), sp.velocity.copy())
            self.enter_hold("hold requested")
        return (sp.position, sp.velocity, sp.current), sp.k, sp.t_send_ns, 0

    def step(self, t_deadline: int | None = None) -> None:
        """One plant sample with the setpoint due (or a hold setpoint).

        ``t_deadline`` [ns] (realtime clock, ``time.perf_counter_ns``): the sample counts as
        MISSED when it ends after the next deadline. A diverged simulation ends the run in
        FAULT.
        """
        t_begin = time.perf_counter_ns() if t_deadline is not None else 0
        m = self.plant.k  # plant sample about to be computed (from t_m to t_{m+1})
        if m == self.delay and self.started_ns is None:
            self.started_ns = time.time_ns()
        (pos, vel, cur), spk, echo, flags = self._command(m - self.delay)
        before = self.plant.sample.encoders
        if spk >= 0 and self.check_setpoints:
            over = self.tolerances.actuator_exceeded(before, pos, self.plant.t, spk)
            if over is not None:
                (pos, vel, cur), spk, echo = self._refuse(over), -1, 0
        half = 0.5 * self.ts
        jump = max(abs(p - p0 - half * (v + v0)) for p, v, p0, v0 in zip(
            np.asarray(pos).tolist(), np.asarray(vel).tolist(), self.applied[0].tolist(),
            self.applied[1].tolist(), strict=True))
        if jump > self.command_step_max:
            self.command_step_max = jump
        try:
            sample = self.plant.step(pos, vel, cur)
        except FlexinvError as exc:
            self._fail(f"plant fault: {exc.message}", "simulation")
            return
        self.applied = (np.asarray(pos), np.asarray(vel))
        done = False
        if self.last_index is not None and spk == self.last_index:
            done = True
            self.reason = "stream complete"
        elif self.latched and self.hold_rest * self.ts >= self.hold_settle:
            speeds = np.abs(sample.encoders - before) / self.ts
            if bool((speeds < self.plant.rest_speeds).all()):
                done = True
            elif self.hold_rest * self.ts >= HOLD_REST_LIMIT:
                j = int(np.argmax(speeds / self.plant.rest_speeds))
                self._fail(f"plant fault: the actuators did not come to rest in the safe hold "
                           f"(actuator {j + 1} at {speeds[j]:.3g} {self.plant.speed_units[j]}, "
                           f"rest below {self.plant.rest_speeds[j]:g}, "
                           f"{self.hold_rest * self.ts:g} s after the hold setpoint stopped)",
                           "hold")
                return
        if t_deadline is not None:
            t_end = time.perf_counter_ns()
            self.work_us.append((t_end - t_begin) / 1e3)
            if t_end > t_deadline + int(self.ts * 1e9):
                self.missed += 1
                flags |= S.MS_MISSED
        if done:
            flags |= S.MS_LAST
            self.state = S.STATE_DONE
        # the record built directly: ``dataclasses.replace`` costs as much as the checks
        self.emit(S.Measurement(sample.k, sample.t, sample.encoders, sample.curvatures,
                                sample.currents, sample.r_true, sample.q_true, sample.voltage,
                                self.state, flags, spk, sample.t_pub_ns, echo, self.underruns,
                                self.missed))
        if done:
            self.emit_status()

    def _fail(self, reason: str, check: str) -> None:
        """The simulation failed (``check`` "simulation") or the hold did not bring the
        plant to rest ("hold"): FAULT, reported; the last sample is the final one."""
        self.state = S.STATE_FAULT
        self.reason = reason
        self.fault = {"setpoint": None, "check": check, "actuator": None,
                      "value": None, "limit": None, "message": reason}
        log.error("rig %s: %s", self.rig, self.reason)
        self.emit(replace(self.plant.sample, state=self.state, flags=S.MS_LAST,
                          underruns=self.underruns, missed=self.missed))
        self.emit_status()
