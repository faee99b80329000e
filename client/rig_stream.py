"""Streaming to a rig over Zenoh: the proxy of a remote rig, ``stream``, a spawned simulator.

:class:`ZenohRig` is a rig behind the keys ``rig/<rig>/setpoint`` (binary setpoints
published), ``rig/<rig>/measurement`` (binary measurements subscribed) and
``rig/<rig>/control`` (JSON commands) as a :class:`flexinv.client.rig_loop.Rig`, so
``flexinv rig`` runs the loop of the in-process experiments (:func:`rig_loop.run_loop`).
:func:`stream` checks a result (``client/rig_checks.py``), prepares the rig (status,
reset or pose, model, sample time) and runs the loop; :func:`spawned_sim` starts
``flexinv sim`` on a free loopback port.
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
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from flexinv.client.controller import Controller, FeedforwardController, Setpoint
from flexinv.client.rig_checks import (
    POSE_TOLERANCE,
    check_result,
    check_start_pose,
    voltage_margin,
)
from flexinv.client.rig_loop import STOP_OBSERVE, by_index, run_loop
from flexinv.client.rig_replace import ReplaceChannel
from flexinv.client.rig_report import RunRecord, residual_vibration
from flexinv.plant_sim.sequencer import Tolerances
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

# a child of "flexinv.client.rig", the logger the rig client's callers configure
log = logging.getLogger(__name__)

__all__ = ["DEFAULT_DELAY", "ZenohRig", "control", "end_process", "free_port", "open_session",
           "spawned_sim", "stop_rig", "stream"]

#: default pipeline depth per clock [samples]
DEFAULT_DELAY = {"lockstep": 8, "realtime": 8}
#: a rig silent this long while setpoints it has not applied are out is sent them again
#: [s] (a message lost on the link; the rig takes each setpoint once, by its index)
RESEND_AFTER = 0.05
#: ping exchanges of the clock estimate (the one of the shortest round trip counts)
CLOCK_PINGS = 8
#: a control command that a matching rig left unanswered is sent again after this [s]
RETRY_PAUSE = 0.05
#: how long after the rig's answer to a probe its message may still come [s] (behind a
#: relay the measurements are delayed, the answers are not); then it is probed again
PROBE_WAIT = 0.25
#: ``stop_rig`` waits this long at most for its measurement subscriber to be reached [s];
#: then it stops the rig anyway (and reports what it receives)
STOP_PROBE_TIMEOUT = 1.0


def control(session, rig: str, cmd: dict[str, Any], timeout: float = 10.0) -> dict[str, Any]:
    """Send a control command to ``rig/<rig>/control``; the rig's JSON reply.

    An attempt that gets no answer is repeated until ``timeout``: at once when the rig's
    queryable is seen to match (:class:`_Queryable`), or, while it answers nothing,
    after ``RETRY_PAUSE``.

    Raises FlexinvError ``timeout`` when no rig answers, or the rig's error."""
    deadline = time.monotonic() + timeout
    key, payload = f"rig/{rig}/control", json.dumps(cmd).encode()
    watch: _Queryable | None = None  # declared once an attempt got no answer
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise FlexinvError("timeout", f"rig {rig!r} did not answer {cmd.get('cmd')!r} "
                                   f"within {timeout} s")
            if watch is not None:
                watch.changed.clear()
            for reply in session.get(key, payload=payload, timeout=min(remaining, 2.0)):
                if reply.ok is None:
                    continue
                doc = json.loads(reply.ok.payload.to_bytes())
                if "error" in doc:
                    raise FlexinvError(doc["error"].get("code", "invalid_task"),
                                       f"rig {rig}: {doc['error'].get('message')}")
                return doc
            if watch is None:
                watch = _Queryable(session, key)
            watch.wait(deadline - time.monotonic())
    finally:
        if watch is not None:
            watch.close()


class _Queryable:
    """Whether a queryable on ``key`` is known to ``session`` (a Zenoh querier's matching
    status, the declarations that reach the session directly or through its router),
    for :func:`control`'s next attempt.

    A query that no queryable matches ends at once with no reply: without a rig (not
    started yet, behind a router that lost it) the attempts would spin. They wait for the
    matching listener instead, which fires as soon as the rig's queryable is declared. A
    queryable that matches and still gives no answer (a relay whose rig is not up yet, a
    rig that dropped the query) is asked again after ``RETRY_PAUSE``, sooner when the
    matching status changes."""

    def __init__(self, session, key: str):
        self.changed = threading.Event()
        self._querier = session.declare_querier(key)
        self._listener = self._querier.declare_matching_listener(
            lambda _status: self.changed.set())

    def wait(self, remaining: float) -> None:
        """Until the next attempt is worth it, at most ``remaining`` [s]; ``changed`` is
        cleared before each attempt, so a change during it ends this wait at once."""
        from flexinv.zenoh_config import backoff

        if self._querier.matching_status.matching:
            backoff(min(remaining, RETRY_PAUSE), self.changed)
        else:
            self.changed.wait(max(0.0, remaining))

    def close(self) -> None:
        self._listener.undeclare()
        self._querier.undeclare()


def _measurement_subscriber(session, rig: str, deliver: Callable[[bytes], None]):
    """The subscriber of ``rig/<rig>/measurement``: ``deliver`` gets every message that
    holds records; the event returned is set by the first message of any kind (the
    probe's empty one included: :func:`_await_measurements`)."""
    seen = threading.Event()

    def on_message(smp) -> None:
        data = smp.payload.to_bytes()
        seen.set()
        if data:
            deliver(data)

    return session.declare_subscriber(f"rig/{rig}/measurement", on_message), seen


def _await_measurements(session, rig: str, seen: threading.Event, timeout: float) -> None:
    """Until a message of the rig's measurement publisher has reached this session (``seen``
    is set by the subscriber just declared on ``rig/<rig>/measurement``).

    A subscriber's declaration travels to the rig (through its routers, a relay) on its
    own; a ``start`` sent before the rig's publisher knows it would lose measurement 0,
    which the rig publishes at once. The rig's ``probe`` command publishes a message of
    no records on the measurement key, through the same publisher and route as the
    measurements, before it answers: once one has arrived, every later measurement
    does. A probe whose message has not come within ``PROBE_WAIT`` of its answer is
    sent again; a measurement that arrives first (a run in progress) ends the wait too.
    Zenoh's matching status would not do: it says that some subscriber matches the
    publisher (another client, a relay, a monitor), not that this one does.

    Raises
    ------
    FlexinvError
        ``timeout`` after ``timeout`` [s], naming the rig.
    """
    deadline = time.monotonic() + timeout
    while not seen.is_set():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise FlexinvError("timeout", f"rig {rig!r}: no measurement message reached "
                               f"this client within {timeout:g} s of subscribing (its "
                               f"probe was answered, its message never came)")
        control(session, rig, {"cmd": "probe"}, remaining)
        seen.wait(max(0.0, min(PROBE_WAIT, deadline - time.monotonic())))


def open_session(connect: Sequence[str], mode: str | None = None, wait: float = 10.0,
                 config_file: str | None = None):
    """A Zenoh session that reaches a rig: a peer connected to ``connect`` (the rig or a
    relay), or with ``mode="client"`` a client of the routers ``connect`` (``flexinv
    router``), failing over to the next and reconnecting at the pace of ``RECONNECT``;
    a router not yet reachable is tried again for ``wait`` seconds (FlexinvError
    ``unavailable`` after). ``config_file``: a Zenoh JSON5 file (user and password for
    the access rules of ``config/zenoh-acl.json5``, TLS), ``connect`` and ``mode`` applied
    on top of it."""
    from flexinv.zenoh_config import RECONNECT, zenoh_config
    from flexinv.zenoh_config import open_session as open_with_retry

    conf = zenoh_config(config_file, connect=tuple(connect), mode=mode,
                        retry=RECONNECT if mode == "client" and config_file is None else None)
    client = (mode or json.loads(conf.get_json("mode")) or "peer") == "client"
    if client and not connect and config_file is None:
        raise FlexinvError("invalid_task", "--zenoh-mode client needs the routers "
                           "(--zenoh-connect)")
    return open_with_retry(conf, wait if client else 0.0,
                           "the routers " + ", ".join(connect or ("of " + str(config_file),)))


class ZenohRig:
    """A rig behind Zenoh keys as a :class:`flexinv.client.rig_loop.Rig` (the proxy).

    Parameters
    ----------
    session : zenoh.Session
        An open session that reaches the rig.
    rig : str
        The rig's name (key prefix ``rig/<rig>/``).
    timeout : float
        Bound of every control command [s].

    Use it in a ``with`` block: the subscriber and publisher of a run are declared by
    :meth:`start` and undeclared on exit.
    """

    def __init__(self, session, rig: str, timeout: float = 10.0,
                 replace: ReplaceChannel | None = None):
        self.session, self.name, self.timeout = session, rig, timeout
        self.sample_time = 5e-4
        self.replace = replace
        self._sub = self._pub = self._stream_q = None
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._sent_ns: dict[int, int] = {}
        self._rtt: list[float] = []
        self._mlat: list[float] = []
        #: encoded setpoints by index (for a resend), the records of the previous message
        #: (each message repeats them: one lost message loses no setpoint), the newest
        #: setpoint index the rig reported applied
        self._records: dict[int, bytes] = {}
        self._previous: list[bytes] = []
        self._applied = -1

    def __enter__(self) -> ZenohRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for handle in (self._sub, self._pub, self._stream_q):
            if handle is not None:
                handle.undeclare()
        self._sub = self._pub = self._stream_q = None

    def _on_stream_query(self, query) -> None:
        """``rig/<rig>/stream``: a replacement, answered on its own thread (decoding and
        checking a result takes longer than a Zenoh callback should)."""
        def answer() -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b"{}"
                reply = self.replace.request(payload)
                query.reply(query.key_expr, json.dumps(reply).encode())
            finally:
                query.drop()

        threading.Thread(target=answer, name="rig-replace", daemon=True).start()

    def status(self) -> dict[str, Any]:
        st = control(self.session, self.name, {"cmd": "status"}, self.timeout)
        self.sample_time = float(st.get("sample_time", self.sample_time))
        return st

    def reset(self, q0: np.ndarray, model: Model, seed: int | None = None) -> dict[str, Any]:
        cmd = {"cmd": "reset", "q0": np.asarray(q0).tolist(), "model": model.task_model()}
        if seed is not None:
            cmd["seed"] = int(seed)
        return control(self.session, self.name, cmd, max(self.timeout, 60.0))

    def clock(self, pings: int = CLOCK_PINGS) -> dict[str, float]:
        """The rig clock against this client's (``time.time_ns``), from ``pings`` status
        exchanges: ``offset_s`` (rig minus client, at the middle of the exchange of the
        shortest round trip), ``round_trip_s`` (that shortest one), ``round_trip_max_s``
        and, as the uncertainty of the offset, half the shortest round trip."""
        best = None
        rtts = []
        for _ in range(max(1, int(pings))):
            t0 = time.time_ns()
            st = control(self.session, self.name, {"cmd": "status"}, self.timeout)
            t1 = time.time_ns()
            if "clock_ns" not in st:
                raise FlexinvError("invalid_task", f"rig {self.name} reports no clock "
                                   f"(clock_ns): it cannot start at a stamped time")
            rtts.append(t1 - t0)
            if best is None or t1 - t0 < best[0]:
                best = (t1 - t0, int(st["clock_ns"]) - (t0 + t1) // 2)
        return {"offset_s": best[1] / 1e9, "round_trip_s": best[0] / 1e9,
                "round_trip_max_s": max(rtts) / 1e9, "uncertainty_s": best[0] / 2e9,
                "pings": len(rtts)}

    def start(self, delay: int, stream_timeout: float, start_at_ns: int | None = None,
              tolerances: dict[str, Any] | None = None) -> None:
        import zenoh

        inbox = self._inbox
        self._sub, seen = _measurement_subscriber(
            self.session, self.name, lambda data: inbox.put((data, time.perf_counter_ns())))
        self._pub = self.session.declare_publisher(
            f"rig/{self.name}/setpoint", congestion_control=zenoh.CongestionControl.BLOCK,
            express=True)
        if self.replace is not None:
            self._stream_q = self.session.declare_queryable(f"rig/{self.name}/stream",
                                                            self._on_stream_query)
        _await_measurements(self.session, self.name, seen, self.timeout)
        cmd: dict[str, Any] = {"cmd": "start", "delay": int(delay),
                               "stream_timeout": stream_timeout}
        if start_at_ns is not None:
            cmd["start_at_ns"] = int(start_at_ns)
        if tolerances is not None:
            cmd["tolerances"] = tolerances
        control(self.session, self.name, cmd, self.timeout)

    def send(self, setpoints: Sequence[Setpoint], n_samples: int) -> None:
        t_send = time.perf_counter_ns()
        records = []
        for sp in setpoints:
            flags = S.SP_LAST if sp.k == n_samples - 1 else 0
            records.append(S.encode_setpoint(sp.k, sp.position, sp.velocity, sp.current,
                                             flags, t_send))
            self._sent_ns[sp.k] = t_send
            self._records[sp.k] = records[-1]
        self._pub.put(b"".join(self._previous + records))
        self._previous = records

    def _resend(self) -> None:
        """Send again the setpoints the rig has not reported applied (lost messages)."""
        ks = [k for k in sorted(self._records) if k > self._applied]
        for i in range(0, len(ks), 64):
            self._pub.put(b"".join(self._records[k] for k in ks[i:i + 64]))

    def receive(self, timeout: float) -> list[S.Measurement] | None:
        t_end = time.monotonic() + timeout
        while True:
            try:
                data, t_rx = self._inbox.get(timeout=max(0.0, min(RESEND_AFTER,
                                                                  t_end - time.monotonic())))
                break
            except queue.Empty:
                if time.monotonic() >= t_end:
                    return None
                if self._pub is not None:
                    self._resend()
        ms = S.decode_measurements(data)
        for m in ms:
            self._mlat.append((t_rx - m.t_pub_ns) / 1e3)
            if m.setpoint_k in self._sent_ns:
                self._rtt.append((t_rx - self._sent_ns[m.setpoint_k]) / 1e3)
            self._applied = max(self._applied, m.setpoint_k)
        for k in [k for k in self._records if k <= self._applied]:
            del self._records[k]
        return ms

    def run_over(self) -> dict[str, Any] | None:
        """The rig's status when its run is over (its last measurement may have been lost
        on the link), else None; a rig that does not answer within 1 s: None."""
        try:
            st = control(self.session, self.name, {"cmd": "status"}, min(self.timeout, 1.0))
        except FlexinvError:
            return None
        return st if st.get("state") in ("done", "fault", "ready") else None

    def step(self, setpoint: Setpoint, n_samples: int) -> list[S.Measurement] | None:
        self.send([setpoint], n_samples)
        return self.receive(self.timeout)

    def stop(self, observe: float = 0.0, reason: str | None = None) -> None:
        cmd: dict[str, Any] = {"cmd": "stop", "observe": float(observe)}
        if reason:
            cmd["reason"] = reason
        control(self.session, self.name, cmd, self.timeout)

    def link_timing(self) -> tuple[list[float], list[float]]:
        return self._rtt, self._mlat

    def true_states(self, ks: Sequence[int]) -> None:
        return None


def _prepare(rig: ZenohRig, result: InversionResult, model: Model, *, reset: bool,
             seed: int | None, pose_tolerance: float) -> None:
    """The rig's side of the checks: not busy, placed or at the start pose, its model and
    sample time; a warning when the drives will saturate."""
    status = rig.status()
    if status.get("state") in ("running", "hold"):
        raise FlexinvError("busy", f"rig {rig.name} is {status['state']}")
    if reset:
        status = rig.reset(result.q[0], model, seed)
    if "pose" not in status:
        raise FlexinvError("invalid_task", f"rig {rig.name} reports no pose; reset it first")
    # the rig's own sample time and model, not the result's claim: a result sampled at
    # 0.5 ms on a 1 ms rig would run at half speed
    check_result(result, model, float(status.get("sample_time", 5e-4)))
    if status.get("model", model.name) != model.name:
        raise FlexinvError("invalid_task", f"rig {rig.name} runs model {status['model']!r}, "
                           f"the result is for {model.name!r}")
    check_start_pose(result, model, np.array(status["pose"]["encoders"]), pose_tolerance)
    vm = voltage_margin(result, model, status.get("effects", {}))
    if vm["margin"] < 0:
        over = ", ".join(f"motor {j + 1} {1e3 * t_over:.1f} ms"
                         for j, t_over in enumerate(vm["time_over_s"]) if t_over > 0)
        log.warning("the %s result needs up to %.1f V, beyond the rig's %.1f V supply (%s; "
                    "friction not included): the drives will saturate", result.method,
                    max(vm["peak_V"]), vm["v_max"], over)


def stream(result: InversionResult, model: Model, rig: str,
           controller: Controller | None = None, *, session=None,
           connect: tuple[str, ...] = (), clock: str = "lockstep", delay: int | None = None,
           reset: bool = False, seed: int | None = None, timeout: float = 10.0,
           pose_tolerance: float = POSE_TOLERANCE, stop_after: int | None = None,
           start_at: float | str | None = None, tolerances: Tolerances | None = None,
           mode: str | None = None, replaceable: bool = True) -> RunRecord:
    """Stream ``result`` to rig ``rig`` over Zenoh and record the run.

    Parameters
    ----------
    result, model : the feedforward and the (nominal) model it was computed for.
    controller : the per-sample controller (default :class:`FeedforwardController`).
    session : an open Zenoh session; default: one opened here on ``connect``
        (:func:`open_session`; ``mode="client"``: through the routers ``connect``).
    clock : the rig's clock, only for the default ``delay`` and the record.
    delay : pipeline depth d [samples] (default ``DEFAULT_DELAY[clock]``).
    reset : place a simulated rig at the result's start pose (and reseed its noise with
        ``seed``) instead of checking its pose.
    timeout : every network wait is bounded by it [s]; a rig silent that long mid-stream
        is a lost link (``unavailable``; the rig holds safely on its own).
    pose_tolerance : the rig's actuators must be this close to the start [m].
    stop_after : stop sending after this many setpoints (tests of the underrun hold).
    start_at : a stamped start: the rig clock time [s since the epoch] at which the sample
        applying setpoint 0 begins, or ``"+2.5"``: that many seconds after this call. The
        clock offset and round trip to the rig are estimated (``ZenohRig.clock``) and
        recorded; a time already past is refused, never shifted.
    tolerances : the run's thresholds (default: ``Tolerances()``, the protective ones).
    replaceable : while the run lasts, answer ``rig/<rig>/stream``: another client may
        replace the result from a sample not yet sent on, when the new result starts in the
        running one's state there (``client/rig_replace.py``; ``flexinv rig replace``).

    Returns
    -------
    RunRecord
        Also when the rig ended the run in a safe hold or a fault (``status["reason"]``
        says why; :func:`flexinv.client.rig_report.report` has ``complete`` False).

    Raises
    ------
    FlexinvError
        Before any setpoint is sent: ``invalid_task`` / ``limit_exceeded`` for a result the
        rig must not run (``check_result``, ``check_start_pose``, a rig of another model or
        sample time), ``busy`` for a rig already running; ``timeout`` when the rig does not
        answer; ``unavailable`` when it falls silent mid-stream; ``invalid_task`` for a
        start time in the past.
    """
    t_call = time.time_ns()
    # the result's own step first (uniform, everything else), the rig's once it answers
    t = np.asarray(result.t)
    check_result(result, model, float(t[1] - t[0]) if t.ndim == 1 and t.size > 1 else 5e-4)
    if session is None:
        with open_session(connect, mode, timeout) as s:
            return stream(result, model, rig, controller, session=s, clock=clock,
                          delay=delay, reset=reset, seed=seed, timeout=timeout,
                          pose_tolerance=pose_tolerance, stop_after=stop_after,
                          start_at=_absolute(start_at, t_call), tolerances=tolerances,
                          replaceable=replaceable)
    d = DEFAULT_DELAY.get(clock, 8) if delay is None else int(delay)
    start_at = _absolute(start_at, t_call)
    with ZenohRig(session, rig, timeout) as proxy:
        _prepare(proxy, result, model, reset=reset, seed=seed, pose_tolerance=pose_tolerance)
        proxy.replace = ReplaceChannel(model, proxy.sample_time) if replaceable else None
        at_ns, wait, est = None, 0.0, None
        if start_at is not None:
            at_ns, wait, est = _stamped_start(proxy, start_at)
        rec = run_loop(proxy, controller or FeedforwardController(), model, result,
                       delay=d, timeout=timeout, stop_after=stop_after, name=rig,
                       clock=clock, start_at_ns=at_ns, start_wait=wait,
                       tolerances=tolerances, replace=proxy.replace)
        rec.clock_estimate = est
        return rec


def _absolute(start_at: float | str | None, t_call_ns: int) -> tuple[str, int] | None:
    """A start time as ("rig", rig clock [ns]) or ("client", client clock [ns]) for
    ``"+S"`` (S seconds after the call, converted once the offset is known)."""
    if start_at is None or isinstance(start_at, tuple):
        return start_at
    text = str(start_at).strip()
    try:
        value = float(text)
    except ValueError as exc:
        raise FlexinvError("invalid_task", f"start time {start_at!r}: expected seconds of "
                           f"the rig clock, or +S seconds from now") from exc
    if not np.isfinite(value):
        raise FlexinvError("invalid_task", f"start time {start_at!r} is not finite")
    if text.startswith("+"):
        return ("client", t_call_ns + int(round(value * 1e9)))
    return ("rig", int(round(value * 1e9)))


def _stamped_start(proxy: ZenohRig, start_at: tuple[str, int]
                   ) -> tuple[int, float, dict[str, float]]:
    """The stamped start on the rig clock [ns], how long from now that is [s] and the clock
    estimate; a start that cannot reach the rig in time is refused here (the rig refuses
    one already past on its own)."""
    est = proxy.clock()
    offset_ns = int(round(est["offset_s"] * 1e9))
    kind, t_ns = start_at
    at_ns = t_ns + offset_ns if kind == "client" else t_ns
    rig_now = time.time_ns() + offset_ns
    ahead = (at_ns - rig_now) / 1e9
    # the start command still has to reach the rig: the probe of the measurement
    # subscriber first (a round trip, _await_measurements), half a round trip, the rig's
    # start-up
    need = 1.5 * est["round_trip_max_s"] + 0.1
    if ahead < need:
        when = (f"{-ahead:.3f} s in the past" if ahead <= 0 else
                f"only {ahead:.3f} s ahead, the start needs at least {need:.3f} s")
        raise FlexinvError("invalid_task", f"start time {at_ns / 1e9:.6f} s (rig clock) is "
                           f"{when} (clock offset {est['offset_s'] * 1e3:+.3f} ms, round "
                           f"trip {est['round_trip_s'] * 1e3:.3f} ms): a start is never "
                           f"shifted")
    log.info("rig %s: start at %.6f s rig clock, in %.3f s (clock offset %+.3f ms, round "
             "trip %.3f ms)", proxy.name, at_ns / 1e9, ahead, est["offset_s"] * 1e3,
             est["round_trip_s"] * 1e3)
    return at_ns, ahead, est


def stop_rig(rig: str, *, session=None, connect: tuple[str, ...] = (),
             observe: float = STOP_OBSERVE, timeout: float = 10.0,
             mode: str | None = None) -> dict[str, Any]:
    """Stop rig ``rig`` (``flexinv rig stop``): the coordinated stop of its safe hold from
    the command it applies, then ``observe`` seconds at rest; the measurements of the stop
    are recorded here and reported.

    Returns
    -------
    dict
        ``rig_state``, ``rig_reason``, ``stopped`` (whether a run was stopped: a rig at
        rest is left as it is), ``stop`` (:func:`~flexinv.client.rig_report.residual_vibration`
        of the stop: peak deflection and decay; None without a run) and ``status``.

    Raises
    ------
    FlexinvError
        ``timeout`` when the rig does not answer, or does not come to rest within
        ``timeout`` + ``observe`` + 2 s.
    """
    if session is None:
        with open_session(connect, mode, timeout) as s:
            return stop_rig(rig, session=s, observe=observe, timeout=timeout)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    sub, seen = _measurement_subscriber(session, rig, inbox.put)
    try:
        before = control(session, rig, {"cmd": "status"}, timeout)
        if before.get("state") != "running":
            return {"rig_state": before.get("state"), "rig_reason": before.get("reason"),
                    "stopped": False, "stop": None, "status": before}
        try:  # the stop's measurements are recorded from its first sample on ...
            _await_measurements(session, rig, seen, min(timeout, STOP_PROBE_TIMEOUT))
        except FlexinvError as exc:  # ... but a broken record never delays the stop
            if exc.code != "timeout":
                raise
            log.warning("rig %s: stopping it without its measurements: %s", rig, exc)
        control(session, rig, {"cmd": "stop", "observe": float(observe)}, timeout)
        rows: list[S.Measurement] = []
        t_end = time.monotonic() + timeout + observe + 2.0
        while not rows or not (rows[-1].flags & S.MS_LAST
                               or rows[-1].state in (S.STATE_DONE, S.STATE_FAULT)):
            try:
                rows += S.decode_measurements(inbox.get(timeout=0.2))
            except queue.Empty:
                st = control(session, rig, {"cmd": "status"}, timeout)
                if st.get("state") in ("done", "fault", "ready"):
                    break
            if time.monotonic() > t_end:
                raise FlexinvError("timeout", f"rig {rig!r} did not come to rest within "
                                   f"{timeout + observe + 2.0:g} s of the stop")
    finally:
        sub.undeclare()
    final = control(session, rig, {"cmd": "status"}, timeout)
    out = {"rig_state": final.get("state"), "rig_reason": final.get("reason"),
           "stopped": True, "stop": None, "status": final}
    rows = [r for r in by_index(rows) if r is not None]
    if len(rows) > 3 and final.get("stop_k") is not None:
        from flexinv.solvers.model import load_model

        try:
            model = load_model(final.get("model", ""))
        except (FlexinvError, ValueError, OSError):
            model = None  # the deflection from the strain gauges alone
        col = {key: np.array([getattr(r, key) for r in rows])
               for key in ("k", "t", "encoders", "q_true", "curvatures")}
        out["stop"] = residual_vibration(final, col["k"], col["t"], col["encoders"],
                                         col["q_true"], col["curvatures"], model)
    return out


# ---------------------------------------------------------------------- simulator process
def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for a spawned plant node)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def end_process(proc: subprocess.Popen, grace: float) -> None:
    """End a child process: SIGTERM, ``grace`` seconds for it to leave, then SIGKILL."""
    proc.terminate()
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


def wait_until_ready(proc: subprocess.Popen, endpoint: str | Sequence[str], rig: str,
                     ready_timeout: float, what: str, mode: str | None = None) -> None:
    """Until rig ``rig`` answers a status on ``endpoint`` (a spawned ``flexinv sim``, or a
    relay in front of one; with ``mode="client"`` the routers in front of it);
    FlexinvError ``timeout`` when ``proc`` exits first or after ``ready_timeout`` [s]."""
    with open_session(_endpoints(endpoint), mode, ready_timeout) as s:
        t_end = time.monotonic() + ready_timeout
        while True:
            if proc.poll() is not None:
                raise FlexinvError("timeout", f"{what} exited with code {proc.returncode} "
                                   f"before it was ready")
            try:
                control(s, rig, {"cmd": "status"}, timeout=2.0)
                return
            except FlexinvError:
                if time.monotonic() > t_end:
                    raise


def _endpoints(endpoint: str | Sequence[str]) -> tuple[str, ...]:
    return (endpoint,) if isinstance(endpoint, str) else tuple(endpoint)


@contextlib.contextmanager
def spawned_sim(rig: str = "sim", clock: str = "lockstep", payload: float = 0.0,
                seed: int = 0, effects: dict[str, Any] | None = None,
                duration_limit: float = 3600.0, ready_timeout: float = 120.0,
                sim_args: tuple[str, ...] = (), routers: Sequence[str] = ()
                ) -> Iterator[str]:
    """Run ``flexinv sim`` as a subprocess on a free loopback port; yields the endpoint to
    connect to. With ``routers`` the node runs in client mode behind them (``flexinv
    router``; ``--zenoh-mode client``) and the first router is yielded. ``sim_args`` are
    further options of ``flexinv sim`` (e.g. ``("--rt-priority", "0")``). The process is
    always stopped afterwards (shutdown, then terminate/kill)."""
    mode = "client" if routers else None
    cmd = [sys.executable, "-m", "flexinv.client.cli", "-q", "sim", "--rig", rig,
           "--clock", clock, "--payload", str(payload), "--seed", str(seed),
           "--duration-limit", str(duration_limit)]
    if routers:
        reach: tuple[str, ...] = tuple(routers)
        cmd += ["--zenoh-mode", "client"]
        for r in reach:
            cmd += ["--zenoh-connect", r]
    else:
        reach = (f"tcp/127.0.0.1:{free_port()}",)
        cmd += ["--zenoh-listen", reach[0]]
    for k, v in (effects or {}).items():
        cmd += ["--effect", f"{k}={v}"]
    cmd += list(sim_args)
    proc = subprocess.Popen(cmd, env=dict(os.environ))
    try:
        wait_until_ready(proc, reach, rig, ready_timeout, "flexinv sim", mode)
        yield reach[0]
    finally:
        try:
            with open_session(reach, mode) as s:
                with contextlib.suppress(FlexinvError):
                    control(s, rig, {"cmd": "shutdown"}, timeout=2.0)
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            end_process(proc, 5.0)
