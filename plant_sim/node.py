"""The simulated rig as a Zenoh node (``flexinv sim --rig NAME``), its own process.

Keys (``NAME`` is the rig name):

* ``rig/NAME/setpoint`` (subscribed): binary setpoints (``schemas/setpoint.schema.json``);
* ``rig/NAME/measurement`` (published): binary measurements, one per sample
  (``schemas/measurement.schema.json``): on the realtime clock ``realtime_batch``
  consecutive records per message (default 8: a message every 4 ms); in lockstep up to
  ``MEASUREMENT_BATCH`` records per message, published whenever the node would wait for a
  setpoint (so a closed-loop client gets each measurement at once, and an open-loop stream
  pays one Zenoh message per batch instead of per sample);
* ``rig/NAME/status`` (published): JSON status on every state change;
* ``rig/NAME/control`` (queryable): JSON commands, each answered with the JSON status:

  - ``{"cmd": "status"}``;
  - ``{"cmd": "reset", "q0": [...], "model": {"name": ..., "parameters": {...}},
    "seed": N}``: place the simulated rig at chain coordinates q0 at rest (a simulator-only
    command; a real rig refuses it); ``model`` (default: the node's) is the nominal model of
    the task, the node adds its payload;
  - ``{"cmd": "start", "delay": d, "stream_timeout": s}``: run. Measurement 0 is published
    at once. Setpoint j is applied over plant sample j + d (the pipeline depth d >= 0 lets
    the client respond to measurement m while the plant works on later samples; before
    setpoint 0 applies the drives hold the reset pose). The run ends after the setpoint
    flagged LAST;
  - ``{"cmd": "stop"}``: safe hold now; ``{"cmd": "shutdown"}``: leave the process.

Clocks: ``lockstep`` steps as soon as the setpoint of the next sample is in the buffer;
``realtime`` steps at absolute 0.5 ms deadlines (``time.perf_counter_ns``, sleep until
0.2 ms before the deadline, then spin) and takes setpoints from the buffer by index. Its
clock starts with setpoint 0 (the trigger; until then the rig rests at the reset pose and
does not step, so a client's first batch cannot come late; no setpoint within
``stream_timeout`` is a lost stream). During the run the clock thread is scheduled
``SCHED_FIFO`` (``rt_priority``, where permitted), and setpoints reach it through a Zenoh
channel that Zenoh's threads fill without the GIL.
A sample without its setpoint is an UNDERRUN: the drives get a hold setpoint (the last
velocity ramped to zero in a coordinated stop, the fastest actuator at
``HOLD_DECELERATION`` = 20 m/s^2, position integrated, no feedforward current; done after
``HOLD_SETTLE`` = 0.1 s at rest); after ``max_gap`` consecutive underruns in realtime (default 40,
20 ms), or ``stream_timeout`` without a setpoint in lockstep (default 5 s), the stream
counts as lost and the hold latches until the rig is at rest (state ``hold``, then
``done``). A stream that resumes after underruns is taken up again only where the hold
setpoint still is (within ``RESUME_POSITION_TOL`` and ``RESUME_VELOCITY_TOL``); further
away the hold latches ("stream resumed too far from the hold"): nothing jumps.
A sample whose computation ends after the next deadline is a MISSED deadline.
Both are counted in every measurement and in the final status, with the period jitter
(start minus deadline) p50/p99/max, the one-way setpoint latency (to the node's loop) and
how the clock thread was scheduled (``timing.scheduling``).

Zenoh: peer mode, multicast scouting off, listening on the given loopback endpoint; the
callbacks only enqueue (bytes or the query object; realtime setpoints go to a channel
instead); all work is on the main thread.
"""

from __future__ import annotations

import gc
import json
import logging
import os
import queue
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flexinv.plant_sim.drives import (
    HOLD_DECELERATION,
    HOLD_SETTLE,
    RESUME_POSITION_TOL,
    RESUME_VELOCITY_TOL,
)
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.plant import Plant
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model, load_model
from flexinv.zenoh_config import zenoh_config

log = logging.getLogger(__name__)

_SP, _CTL = 0, 1


@dataclass(frozen=True)
class NodeConfig:
    """Configuration of a plant node.

    Attributes
    ----------
    rig : str
        Rig name (key prefix ``rig/<rig>/``).
    clock : str
        ``"lockstep"`` or ``"realtime"``.
    model : str
        Default model name (a ``reset`` may name another).
    effects : PlantEffects
        Plant-only effects (payload included).
    seed : int
        Noise seed (a ``reset`` may override it).
    listen : tuple of str
        Zenoh endpoints to listen on (e.g. ``tcp/127.0.0.1:7450``).
    connect : tuple of str
        Zenoh endpoints to connect to.
    duration_limit : float or None
        Leave the process after this many wall-clock seconds [s].
    max_gap : int
        Consecutive realtime underruns before the stream counts as lost.
    spin_ns : int
        Realtime: spin this long before each deadline instead of sleeping [ns].
    realtime_batch : int
        Realtime: measurement records per Zenoh message (1 = every sample at once). A
        Python Zenoh put and the receiver's callback cost about 60 us each, an eighth of
        the 0.5 ms period, on cores the node shares with the client and both Zenoh
        runtimes; measured in 5 s runs: 18 % missed deadlines publishing every sample,
        2.8 % every 4th, 0.7 % every 8th (p99 jitter 2.4 ms, 0.8 ms, 0.28 ms). The
        records of a batch reach the client up to 3.5 ms later than one by one.
    rt_priority : int
        Realtime: ``SCHED_FIFO`` priority (1..99) of the clock thread while a run lasts, so
        that no thread of normal priority on this machine (the client, the Zenoh
        runtimes) preempts it; 0 keeps normal scheduling. It needs CAP_SYS_NICE (root, or
        an ``rtprio`` limit); without it the node logs a warning and runs at normal
        priority. The loop sleeps for most of each period, so it takes about half of one
        core (the kernel's real-time throttling caps it at 95 %).
    fe_elements : int or None
        Simulate the finite-element rig (``plant_sim/fe_plant.py``) with this many
        elements of link 2 instead of the reduced model's plant (None).
    """

    rig: str = "sim"
    clock: str = "lockstep"
    model: str = "flexible_parallel_robot"
    effects: PlantEffects = field(default_factory=PlantEffects)
    seed: int = 0
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    duration_limit: float | None = None
    max_gap: int = 40
    spin_ns: int = 200_000
    realtime_batch: int = 8
    rt_priority: int = 50
    fe_elements: int | None = None

    def __post_init__(self) -> None:
        if self.fe_elements is not None and self.fe_elements < 2:
            raise ValueError(f"fe_elements = {self.fe_elements} must be >= 2")
        if not 0 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority = {self.rt_priority} must lie in [0, 99]")
        if not 1 <= self.realtime_batch <= PlantNode.MEASUREMENT_BATCH:
            raise ValueError(f"realtime_batch = {self.realtime_batch} must lie in "
                             f"[1, {PlantNode.MEASUREMENT_BATCH}]")


def _pcts(x: list[float]) -> dict[str, float | None]:
    if not x:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(x, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}


class PlantNode:
    """The plant behind the Zenoh keys of one rig (see the module docstring)."""

    #: most measurement records per lockstep message
    MEASUREMENT_BATCH = 64
    #: realtime clock: setpoint messages the Zenoh channel holds before it pushes back on
    #: the sender (the node drains it every period)
    SETPOINT_CHANNEL = 4096

    def __init__(self, config: NodeConfig):
        if config.clock not in ("lockstep", "realtime"):
            raise FlexinvError("invalid_task", f"clock must be lockstep or realtime, got "
                               f"{config.clock!r}")
        self.config = config
        self.ts = config.effects.sample_time
        self._models: dict[str, Model] = {}
        self.plant = self._plant_for({"name": config.model, "parameters": {}})
        self.state = S.STATE_READY
        self.reason = ""
        self._q0: np.ndarray | None = None
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        #: realtime clock: the Zenoh channel of the setpoint subscriber (None: callback)
        self._setpoints = None
        self._running = True
        #: setpoints decoded since the process started (any state): a refused stream
        #: leaves it unchanged
        self.setpoints_received = 0
        #: encoded measurements not yet published (lockstep batching); None: publish each
        self._pending: list[bytes] | None = None
        # records per message while _pending is a list (the clock is fixed per node)
        self._batch = config.realtime_batch if config.clock == "realtime" else \
            self.MEASUREMENT_BATCH
        self._clear_run()

    # ------------------------------------------------------------------ bookkeeping
    def _plant_for(self, spec: dict[str, Any]) -> Plant:
        key = json.dumps(spec, sort_keys=True)
        if key not in self._models:
            self._models[key] = load_model(spec["name"], spec.get("parameters") or None)
        model = self._models[key]
        cur = getattr(self, "plant", None)
        if cur is not None and cur.nominal is model:
            return cur
        if self.config.fe_elements is not None:
            from flexinv.plant_sim.fe_plant import FEOptions, FEPlant

            return FEPlant(model, self.config.effects, seed=self.config.seed,
                           options=FEOptions(elements=self.config.fe_elements))
        return Plant(model, self.config.effects, seed=self.config.seed)

    def _clear_run(self) -> None:
        self.buffer: dict[int, S.SetpointSample] = {}
        self.delay = 0
        self.next_index = 0  # index of the setpoint the next plant sample applies
        self.last_index = None  # index of the LAST setpoint, once seen
        self.underruns = 0
        self.missed = 0
        self.gap = 0
        self.latched = False
        self.hold_rest = 0
        self.jitter_us: list[float] = []
        self.latency_us: list[float] = []
        self.hold_sp: tuple[np.ndarray, np.ndarray] | None = None
        self.last_sp: S.SetpointSample | None = None
        self.stream_timeout = 5.0
        #: how the last realtime run's clock thread was scheduled ("SCHED_FIFO <p>" or
        #: "normal"); None in lockstep
        self.scheduling: str | None = None

    def status(self) -> dict[str, Any]:
        p = self.plant
        st = {
            "rig": self.config.rig, "clock": self.config.clock,
            "state": S.STATE_NAMES[self.state], "reason": self.reason,
            "model": p.nominal.name, "k": p.k, "t": p.t,
            "underruns": self.underruns, "missed": self.missed,
            "setpoints_received": self.setpoints_received, "delay": self.delay,
            "sample_time": self.ts,
            "effects": self.config.effects.to_dict(), "seed": p.seed,
            "timing": {"jitter_us": _pcts(self.jitter_us),
                       "setpoint_latency_us": _pcts(self.latency_us),
                       "scheduling": self.scheduling},
        }
        if p.sample is not None:
            st["pose"] = {"q": p.q.tolist(), "encoders": p.sample.encoders.tolist()}
        return st

    # ------------------------------------------------------------------ control
    def _control(self, query) -> None:
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b"{}"
            cmd = json.loads(raw or b"{}")
            self._command(cmd)
            reply = self.status()
        except (FlexinvError, ValueError, KeyError, TypeError) as exc:
            code = exc.code if isinstance(exc, FlexinvError) else "invalid_task"
            reply = {"error": {"code": code, "message": str(exc)}}
        query.reply(query.key_expr, json.dumps(reply).encode())
        query.drop()

    def _command(self, cmd: dict[str, Any]) -> None:
        name = cmd.get("cmd")
        if name == "status":
            return
        if name == "shutdown":
            self._running = False
            return
        if name == "stop":
            if self.state == S.STATE_RUNNING:
                self._enter_hold("stop requested")
            return
        if name == "reset":
            if self.state in (S.STATE_RUNNING, S.STATE_HOLD):
                raise FlexinvError("busy", "the rig is running; stop it first")
            spec = cmd.get("model") or {"name": self.plant.nominal.name, "parameters": {}}
            self.plant = self._plant_for(spec)
            q0 = np.asarray(cmd["q0"], dtype=float)
            self.plant.reset(q0, seed=cmd.get("seed"))
            self._q0 = self.plant.q
            self.state, self.reason = S.STATE_READY, ""
            self._clear_run()
            self._publish_status()
            return
        if name == "start":
            if self.plant.sample is None:
                raise FlexinvError("invalid_task", "reset the rig before start")
            if self.state != S.STATE_READY:
                raise FlexinvError("busy", f"the rig is {S.STATE_NAMES[self.state]}; "
                                   f"reset it first")
            self._clear_run()
            self.delay = int(cmd.get("delay", 0))
            self.stream_timeout = float(cmd.get("stream_timeout", 5.0))
            if self.delay < 0:
                raise FlexinvError("invalid_task", "delay must be >= 0")
            s0 = self.plant.sample.encoders.copy()
            self.hold_sp = (s0, np.zeros_like(s0))
            self.state = S.STATE_RUNNING
            self._publish_status()
            self._publish(self.plant.sample, -1, 0, 0)
            self._t_start = time.perf_counter_ns()
            return
        raise FlexinvError("invalid_task", f"unknown command {name!r}; known: status, reset, "
                           f"start, stop, shutdown")

    # ------------------------------------------------------------------ stepping
    def _enter_hold(self, reason: str) -> None:
        self.state, self.reason, self.latched = S.STATE_HOLD, reason, True
        log.warning("rig %s: safe hold (%s)", self.config.rig, reason)
        self._publish_status()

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

    def _step_once(self, t_deadline: int | None) -> None:
        """One plant sample with the setpoint due (or a hold setpoint)."""
        flags, spk, echo = 0, -1, 0
        plant = self.plant
        m = plant.k  # plant sample about to be computed (from t_m to t_{m+1})
        idx = m - self.delay
        if self.latched:
            pos, vel, cur = self._hold_setpoint()
        elif idx < 0:
            pos, vel = self.hold_sp
            cur = np.zeros_like(pos)
        else:
            sp = self.buffer.pop(idx, None)
            if sp is None:
                self.underruns += 1
                self.gap += 1
                flags |= S.MS_UNDERRUN
                if self.last_sp is not None and self.gap == 1:
                    self.hold_sp = (self.last_sp.position.copy(), self.last_sp.velocity.copy())
                pos, vel, cur = self._hold_setpoint()
                self.next_index = idx + 1
                if self.gap > self.config.max_gap:
                    self._enter_hold("setpoint stream lost")
            elif self.gap and self._too_far_from_hold(sp):
                # taking the stream up again here would make the drives jump
                self.next_index = idx + 1
                self._enter_hold("stream resumed too far from the hold")
                pos, vel, cur = self._hold_setpoint()
            else:
                self.gap = 0
                self.last_sp = sp
                pos, vel, cur = sp.position, sp.velocity, sp.current
                spk, echo = sp.k, sp.t_send_ns
                self.next_index = idx + 1
                if sp.flags & S.SP_LAST:
                    self.last_index = sp.k
                elif sp.flags & S.SP_HOLD:
                    self.hold_sp = (sp.position.copy(), sp.velocity.copy())
                    self._enter_hold("hold requested")
        sample = plant.step(pos, vel, cur)
        done = False
        if self.last_index is not None and spk == self.last_index:
            done = True
            self.reason = "stream complete"
        elif self.latched and self.hold_rest * self.ts >= HOLD_SETTLE:
            done = True
        if t_deadline is not None and time.perf_counter_ns() > t_deadline + int(self.ts * 1e9):
            self.missed += 1
            flags |= S.MS_MISSED
        if done:
            flags |= S.MS_LAST
            self.state = S.STATE_DONE
        self._publish(sample, spk, echo, flags)
        if done:
            self._publish_status()

    def _publish(self, sample, spk: int, echo: int, flags: int) -> None:
        record = S.encode_measurement(
            state=self.state, flags=flags, k=sample.k, setpoint_k=spk, t=sample.t,
            t_pub_ns=time.perf_counter_ns(), t_echo_ns=echo, underruns=self.underruns,
            missed=self.missed, encoders=sample.encoders, curvatures=sample.curvatures,
            currents=sample.currents, r_true=sample.r_true, q_true=sample.q_true,
            voltage=sample.voltage)
        if self._pending is None:
            self._pub_meas.put(record)
            return
        self._pending.append(record)
        if len(self._pending) >= self._batch or flags & S.MS_LAST:
            self._flush()

    def _flush(self) -> None:
        """Publish the pending measurement records as one message."""
        if self._pending:
            self._pub_meas.put(b"".join(self._pending))
            self._pending.clear()

    def _publish_status(self) -> None:
        self._flush()
        self._pub_status.put(json.dumps(self.status()).encode())

    def _take(self, item) -> None:
        kind, obj, t_rx = item
        if kind == _CTL:
            self._drain_setpoints()  # what arrived before the command goes first
            self._control(obj)
            return
        try:
            sps = S.decode_setpoints(obj)
        except FlexinvError as exc:
            log.warning("dropped a malformed setpoint message: %s", exc)
            return
        for sp in sps:
            self.setpoints_received += 1
            if sp.t_send_ns:
                self.latency_us.append((t_rx - sp.t_send_ns) / 1e3)
            if self.state == S.STATE_RUNNING and sp.k >= self.next_index:
                self.buffer[sp.k] = sp

    def _drain_setpoints(self) -> None:
        """Realtime clock: take the setpoint messages waiting in the Zenoh channel."""
        channel = self._setpoints
        if channel is None:
            return
        while (sample := channel.try_recv()) is not None:
            self._take((_SP, sample.payload.to_bytes(), time.perf_counter_ns()))

    def _drain(self) -> None:
        """Take every waiting command and setpoint without blocking."""
        while True:
            try:
                self._take(self._inbox.get_nowait())
            except queue.Empty:
                break
        self._drain_setpoints()

    # ------------------------------------------------------------------ loops
    def run(self) -> None:
        """Serve until ``shutdown`` or the duration limit."""
        import zenoh

        cfg = self.config
        inbox = self._inbox
        t_end = (time.monotonic() + cfg.duration_limit) if cfg.duration_limit else None
        conf = zenoh_config(listen=cfg.listen, connect=cfg.connect, lease=None)
        with zenoh.open(conf) as session:
            base = f"rig/{cfg.rig}"
            self._pub_meas = session.declare_publisher(
                f"{base}/measurement", congestion_control=zenoh.CongestionControl.BLOCK,
                express=True)
            self._pub_status = session.declare_publisher(f"{base}/status")
            if cfg.clock == "realtime":
                # The channel is filled by Zenoh's own threads without the GIL; a Python
                # callback would take the GIL for every message, and the clock thread
                # would wait for it.
                self._setpoints = session.declare_subscriber(
                    f"{base}/setpoint", zenoh.handlers.FifoChannel(self.SETPOINT_CHANNEL))
            else:
                session.declare_subscriber(
                    f"{base}/setpoint",
                    lambda s: inbox.put((_SP, s.payload.to_bytes(), time.perf_counter_ns())))
            session.declare_queryable(f"{base}/control", lambda q: inbox.put((_CTL, q, 0)))
            log.info("rig %s ready (%s clock) on %s", cfg.rig, cfg.clock, list(cfg.listen))
            self._publish_status()
            while self._running:
                if t_end is not None and time.monotonic() > t_end:
                    log.info("duration limit reached")
                    break
                if self.state == S.STATE_RUNNING or self.state == S.STATE_HOLD:
                    if cfg.clock == "lockstep":
                        self._run_lockstep()
                    else:
                        self._run_realtime()
                    continue
                try:
                    item = inbox.get(timeout=0.1 if self._setpoints is None else 0.01)
                except queue.Empty:
                    self._drain_setpoints()  # not running: counted, then dropped
                    continue
                self._take(item)
            self._publish_status()
            self._setpoints = None

    def _run_lockstep(self) -> None:
        self._pending = []
        try:
            self._lockstep_loop()
        finally:
            self._flush()
            self._pending = None

    def _lockstep_loop(self) -> None:
        inbox = self._inbox
        while self._running and self.state in (S.STATE_RUNNING, S.STATE_HOLD):
            need = self.plant.k - self.delay
            if not self.latched and need >= 0 and need not in self.buffer:
                self._flush()  # about to wait: the client may need these to go on
            while not self.latched and need >= 0 and need not in self.buffer:
                try:
                    item = inbox.get(timeout=self.stream_timeout)
                except queue.Empty:
                    self.underruns += 1
                    if self.last_sp is not None:
                        self.hold_sp = (self.last_sp.position.copy(),
                                        self.last_sp.velocity.copy())
                    self._enter_hold("setpoint stream lost")
                    break
                self._take(item)
                if self.state not in (S.STATE_RUNNING, S.STATE_HOLD) or not self._running:
                    return
            while True:  # drain without blocking (control commands, early setpoints)
                try:
                    self._take(inbox.get_nowait())
                except queue.Empty:
                    break
            if self.state in (S.STATE_RUNNING, S.STATE_HOLD):
                self._step_once(None)

    def _run_realtime(self) -> None:
        # A cyclic collection of the older generations takes milliseconds, many sample
        # periods; the loop allocates only short-lived arrays that reference counting frees,
        # so the collector waits until the run is over.
        self._pending = [] if self._batch > 1 else None
        if not self._await_first_setpoint():
            self._flush()
            self._pending = None
            return
        policy = _enter_fifo(self.config.rt_priority)
        self.scheduling = (f"SCHED_FIFO {self.config.rt_priority}" if policy is not None
                           else "normal")
        gc.disable()
        try:
            self._realtime_loop()
        finally:
            gc.enable()
            if policy is not None:
                os.sched_setscheduler(0, *policy)
            self._flush()
            self._pending = None

    def _await_first_setpoint(self) -> bool:
        """Realtime clock: wait until setpoint 0 is in the buffer (the trigger of the run).

        The rig is at rest until then, so its state does not change; the clock's deadlines
        count from the trigger, and the client's first batch cannot arrive late. Returns
        whether the clock has samples to run: the stream, or a safe hold (a ``stop``, or
        ``stream_timeout`` without a setpoint: the stream is lost). False when a command
        ended the run otherwise.
        """
        t_end = time.monotonic() + self.stream_timeout
        while self._running and self.state == S.STATE_RUNNING:
            self._drain_setpoints()
            if self.next_index in self.buffer:
                return True
            if time.monotonic() > t_end:
                self.underruns += 1
                self._enter_hold("setpoint stream lost")
                return True
            # a command ends the wait at once; setpoints are looked for every period
            try:
                self._take(self._inbox.get(timeout=self.ts))
            except queue.Empty:
                pass
        return self.state in (S.STATE_RUNNING, S.STATE_HOLD)

    def _realtime_loop(self) -> None:
        period = int(round(self.ts * 1e9))
        spin = self.config.spin_ns
        t0 = time.perf_counter_ns() + period
        m0 = self.plant.k
        while self._running and self.state in (S.STATE_RUNNING, S.STATE_HOLD):
            deadline = t0 + (self.plant.k - m0) * period
            self._drain()
            now = time.perf_counter_ns()
            if deadline - now > spin:
                time.sleep((deadline - now - spin) / 1e9)
            while True:
                now = time.perf_counter_ns()
                if now >= deadline:
                    break
            self._drain()
            if self.state not in (S.STATE_RUNNING, S.STATE_HOLD):
                return
            self.jitter_us.append((time.perf_counter_ns() - deadline) / 1e3)
            self._step_once(deadline)


def _enter_fifo(priority: int) -> tuple[int, os.sched_param] | None:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority``; returns the policy to
    restore afterwards, or None (priority 0, or not permitted: a warning)."""
    if priority == 0 or not hasattr(os, "sched_setscheduler"):
        return None
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        log.warning("realtime clock at normal priority: SCHED_FIFO %d not permitted (%s)",
                    priority, exc)
        return None
    return old


def serve(config: NodeConfig) -> None:
    """Run a plant node in this process until shutdown (``flexinv sim``)."""
    if config.clock == "realtime":
        # Zenoh runs the control queryable's callback on its own thread; with the default
        # 5 ms GIL switch interval a command can wait that long behind the clock loop's
        # spinning.
        sys.setswitchinterval(1e-4)
    PlantNode(config).run()
