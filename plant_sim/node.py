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
  - ``{"cmd": "probe"}``: publish a message of no records on ``rig/NAME/measurement``,
    then answer the status. A client that has just declared its measurement subscriber
    probes until that message reaches it: its subscriber is then known on the whole
    route of the measurements (the rig's publisher, routers, a relay), and a ``start``
    loses no measurement (``client/rig_stream.py``, ``_await_measurements``);
  - ``{"cmd": "reset", "q0": [...], "model": {"name": ..., "parameters": {...}},
    "seed": N}``: place the simulated rig at chain coordinates q0 at rest (a simulator-only
    command; a real rig refuses it); ``model`` (default: the node's) is the nominal model of
    the task, the node adds its payload: a task's ``model`` with a name or its model
    document inline (``"document"``), its parameter overrides and kinematics ``options``;
  - ``{"cmd": "start", "delay": d, "stream_timeout": s, "start_at_ns": T,
    "tolerances": {"actuator": a}}``: run. Measurement 0 is published at once. Setpoint j
    is applied over plant sample j + d (the pipeline depth d >= 0 lets the client respond
    to measurement m while the plant works on later samples; before setpoint 0 applies the
    drives hold the reset pose). With ``start_at_ns`` (rig clock, ``time.time_ns``) the
    sample applying setpoint 0 begins at that instant (the status reports ``start``:
    ``at_ns`` and ``started_ns``); a time already past is refused. ``tolerances``: a
    following error past ``actuator`` [m] latches the safe hold (``fault.check``
    "tolerance", with the time, the signal and the value). The run ends after the setpoint
    flagged LAST;
  - ``{"cmd": "stop", "reason": ..., "observe": s}``: the coordinated stop of the safe hold
    from the command applied last, then ``observe`` seconds at rest measured (the link's
    residual vibration); ``{"cmd": "shutdown"}``: leave the process.
  - ``rig/NAME/replace`` (queryable): a replacement of the running result
    (``client/rig_replace.py``), handed to the streaming client's ``rig/NAME/stream``
    and its answer back;
  - every status carries ``clock_ns``, the rig clock when it was made (the client's
    offset and round-trip estimate).

Clocks: ``lockstep`` (here) steps as soon as the setpoint of the next sample is in the
buffer; ``realtime`` (``plant_sim/realtime.py``) steps at absolute 0.5 ms deadlines from the
first setpoint on. The samples themselves (buffer, delay, setpoint checks, safe hold,
fault) are the :class:`flexinv.plant_sim.sequencer.Sequencer`'s.

Every setpoint is checked before it reaches the drives (finite, stroke, slider gap, the
position step per sample, a speed from which the hold still stops inside the stroke, the
feedforward current: ``sequencer.check_setpoint``); the first bad one latches the safe hold
and the status names it (``fault``: setpoint, check, actuator, value, limit; ``reason``). A
simulation that diverges (non-finite state, constraint drift) ends the run in the state
``fault`` with the reason; a ``reset`` clears it.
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

Zenoh: peer mode, multicast scouting off, listening on the given loopback endpoint (or
client mode behind ``flexinv router``, ``NodeConfig.mode``); the
callbacks only enqueue (bytes or the query object; realtime setpoints go to a channel
instead); all work is on the main thread.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from flexinv.plant_sim import realtime
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.sequencer import Sequencer, Tolerances
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.zenoh_config import RECONNECT, open_session, zenoh_config

log = logging.getLogger(__name__)

_SP, _CTL = 0, 1
#: how long a forwarded replacement waits for the streaming client's answer [s]
FORWARD_TIMEOUT = 10.0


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
        Zenoh endpoints to connect to (in client mode: the routers, tried in turn).
    mode : str or None
        Zenoh mode: ``peer`` (None, the default) or ``client``: behind the routers of
        ``connect`` (``flexinv router``), listening on nothing, failing over to the next
        router when it loses one and reconnecting at the pace of ``RECONNECT``.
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
    config_file : str or None
        A Zenoh JSON5 file (the node's user and password for the access rules of
        ``config/zenoh-acl.json5``, TLS); ``listen``, ``connect`` and ``mode`` are applied
        on top of it when given.
    """

    rig: str = "sim"
    clock: str = "lockstep"
    model: str = "flexible_parallel_robot"
    effects: PlantEffects = field(default_factory=PlantEffects)
    seed: int = 0
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    mode: str | None = None
    duration_limit: float | None = None
    max_gap: int = 40
    spin_ns: int = 200_000
    realtime_batch: int = 8
    rt_priority: int = 50
    fe_elements: int | None = None
    config_file: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in (None, "peer", "client"):
            raise ValueError(f"mode = {self.mode!r} must be peer or client")
        if self.mode == "client" and not self.connect and self.config_file is None:
            raise ValueError("client mode needs the routers to connect to")
        if self.fe_elements is not None and self.fe_elements < 2:
            raise ValueError(f"fe_elements = {self.fe_elements} must be >= 2")
        if not 0 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority = {self.rt_priority} must lie in [0, 99]")
        if not 1 <= self.realtime_batch <= PlantNode.MEASUREMENT_BATCH:
            raise ValueError(f"realtime_batch = {self.realtime_batch} must lie in "
                             f"[1, {PlantNode.MEASUREMENT_BATCH}]")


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
        self.rig = Sequencer(config.rig, config.clock, config.model, config.effects,
                             config.seed, config.max_gap, self._publish,
                             self._publish_status, fe_elements=config.fe_elements)
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        #: realtime clock: the Zenoh channel of the setpoint subscriber (None: callback)
        self._setpoints = None
        self._running = True
        #: encoded measurements not yet published (lockstep batching); None: publish each
        self._pending: list[bytes] | None = None
        # records per message while _pending is a list (the clock is fixed per node)
        self._batch = config.realtime_batch if config.clock == "realtime" else \
            self.MEASUREMENT_BATCH

    # the run's state lives in the sequencer
    @property
    def plant(self):
        return self.rig.plant

    @property
    def state(self) -> int:
        return self.rig.state

    @property
    def reason(self) -> str:
        return self.rig.reason

    @property
    def latched(self) -> bool:
        return self.rig.latched

    @property
    def underruns(self) -> int:
        return self.rig.underruns

    @property
    def setpoints_received(self) -> int:
        return self.rig.setpoints_received

    def status(self) -> dict[str, Any]:
        return self.rig.status()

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
        if name == "probe":  # not batched: it holds no sample (the run's order is kept)
            self._pub_meas.put(b"")
            return
        if name == "shutdown":
            self._running = False
            return
        if name == "stop":
            self.rig.stop(str(cmd.get("reason") or "stop requested"),
                          float(cmd.get("observe", 0.0)))
            return
        if name == "reset":
            spec = cmd.get("model") or {"name": self.plant.nominal.name, "parameters": {}}
            self.rig.reset(cmd["q0"], spec, cmd.get("seed"))
            return
        if name == "start":
            at = cmd.get("start_at_ns")
            self.rig.start(int(cmd.get("delay", 0)), float(cmd.get("stream_timeout", 5.0)),
                           None if at is None else int(at),
                           Tolerances.parse(cmd.get("tolerances")))
            return
        raise FlexinvError("invalid_task", f"unknown command {name!r}; known: status, probe, "
                           f"reset, start, stop, shutdown")

    def _forward_replace(self, session, query) -> None:
        """``rig/NAME/replace``: hand a replacement to the streaming client's
        ``rig/NAME/stream`` and its answer back, on a thread of its own (never the sample
        loop's). Zenoh peers do not route between the other peers they meet, so a second
        client connected to this rig reaches the streaming one only through it."""
        def answer() -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b"{}"
                reply = None
                for r in session.get(f"rig/{self.config.rig}/stream", payload=payload,
                                     timeout=FORWARD_TIMEOUT):
                    if r.ok is not None:
                        reply = r.ok.payload.to_bytes()
                        break
                if reply is None:
                    reply = json.dumps({"error": {
                        "code": "not_found", "details": {},
                        "message": f"no stream runs on rig {self.config.rig!r} (no "
                                   f"streaming client answered)"}}).encode()
                query.reply(query.key_expr, reply)
            finally:
                query.drop()

        threading.Thread(target=answer, name="rig-replace", daemon=True).start()

    # ------------------------------------------------------------------ stepping
    def _step_once(self, t_deadline: int | None) -> None:
        """One plant sample with the setpoint due (or a hold setpoint)."""
        self.rig.step(t_deadline)

    def _publish(self, m: S.Measurement) -> None:
        record = S.encode_measurement(m, time.perf_counter_ns())
        if self._pending is None:
            self._pub_meas.put(record)
            return
        self._pending.append(record)
        if len(self._pending) >= self._batch or m.flags & S.MS_LAST:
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
            ks, flags, t_send, rows = S.decode_setpoint_rows(obj)
        except FlexinvError as exc:
            log.warning("dropped a malformed setpoint message: %s", exc)
            return
        rig, latency = self.rig, self.rig.latency_us
        for i, k in enumerate(ks):
            if rig.take_row(k, (flags[i], t_send[i], rows[i])) and t_send[i]:
                latency.append((t_rx - t_send[i]) / 1e3)

    def _drain_setpoints(self) -> None:
        """Realtime clock: take the setpoint messages waiting in the Zenoh channel."""
        realtime.drain_channel(self._setpoints, lambda data, t_rx: self._take((_SP, data,
                                                                                 t_rx)))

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
        client = cfg.mode == "client"
        if cfg.config_file is None:
            conf = zenoh_config(listen=() if client else cfg.listen, connect=cfg.connect,
                                mode=cfg.mode, lease=None, retry=RECONNECT if client else None)
        else:  # the file's endpoints unless given
            conf = zenoh_config(cfg.config_file, listen=None if client or not cfg.listen
                                else cfg.listen, connect=cfg.connect, mode=cfg.mode)
            client = client or json.loads(conf.get_json("mode")) == "client"
        # a rig node behind routers waits for one (started before its router, or during
        # the router's restart) as long as it would serve
        wait = cfg.duration_limit if cfg.duration_limit is not None else 3600.0
        with open_session(conf, wait if client else 0.0) as session:
            base = f"rig/{cfg.rig}"
            self._pub_meas = session.declare_publisher(
                f"{base}/measurement", congestion_control=zenoh.CongestionControl.BLOCK,
                express=True)
            self._pub_status = session.declare_publisher(f"{base}/status")
            if cfg.clock == "realtime":
                self._setpoints = realtime.setpoint_channel(session, f"{base}/setpoint",
                                                            self.SETPOINT_CHANNEL)
            else:
                session.declare_subscriber(
                    f"{base}/setpoint",
                    lambda s: inbox.put((_SP, s.payload.to_bytes(), time.perf_counter_ns())))
            session.declare_queryable(f"{base}/control", lambda q: inbox.put((_CTL, q, 0)))
            session.declare_queryable(f"{base}/replace",
                                      lambda q: self._forward_replace(session, q))
            log.info("rig %s ready (%s clock) %s %s", cfg.rig, cfg.clock,
                     "through the routers" if client else "on",
                     list(cfg.connect if client else cfg.listen))
            self._publish_status()
            while self._running:
                if t_end is not None and time.monotonic() > t_end:
                    log.info("duration limit reached")
                    break
                if self.rig.active:
                    if cfg.clock == "lockstep":
                        self._run_lockstep()
                    else:
                        realtime.run(self)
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

    def _await_start_time(self) -> None:
        """Lockstep with a stamped start: take commands and setpoints (held at the start
        pose) until the stamped time; the lockstep clock then runs the pipeline's first
        samples faster than real time, so the sample applying setpoint 0 begins just
        after it, never before."""
        rig = self.rig
        first = rig.start_at_ns
        if first is None:
            return
        while self._running and rig.state == S.STATE_RUNNING:
            wait = (first - time.time_ns()) / 1e9
            if wait <= 0:
                return
            try:
                self._take(self._inbox.get(timeout=min(wait, 0.01)))
            except queue.Empty:
                pass

    def _lockstep_loop(self) -> None:
        inbox, rig = self._inbox, self.rig
        self._await_start_time()
        while self._running and rig.active:
            if rig.waits():
                self._flush()  # about to wait: the client may need these to go on
            while rig.waits():
                try:
                    item = inbox.get(timeout=rig.stream_timeout)
                except queue.Empty:
                    rig.lose_stream()
                    break
                self._take(item)
                if not rig.active or not self._running:
                    return
            while True:  # drain without blocking (control commands, early setpoints)
                try:
                    self._take(inbox.get_nowait())
                except queue.Empty:
                    break
            if rig.active:
                rig.step()


def serve(config: NodeConfig) -> None:
    """Run a plant node in this process until shutdown (``flexinv sim``)."""
    if config.clock == "realtime":
        # Zenoh runs the control queryable's callback on its own thread; with the default
        # 5 ms GIL switch interval a command can wait that long behind the clock loop's
        # spinning.
        sys.setswitchinterval(1e-4)
    PlantNode(config).run()
