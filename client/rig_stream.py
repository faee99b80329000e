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
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from flexinv.client.controller import Controller, FeedforwardController, Setpoint
from flexinv.client.rig_checks import (
    POSE_TOLERANCE,
    check_result,
    check_start_pose,
    voltage_margin,
)
from flexinv.client.rig_loop import run_loop
from flexinv.client.rig_report import RunRecord
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import Model
from flexinv.solvers.result import InversionResult

# a child of "flexinv.client.rig", the logger the rig client's callers configure
log = logging.getLogger(__name__)

__all__ = ["DEFAULT_DELAY", "ZenohRig", "control", "free_port", "spawned_sim", "stream"]

#: default pipeline depth per clock [samples]
DEFAULT_DELAY = {"lockstep": 8, "realtime": 8}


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

    def __init__(self, session, rig: str, timeout: float = 10.0):
        self.session, self.name, self.timeout = session, rig, timeout
        self.sample_time = 5e-4
        self._sub = self._pub = None
        self._inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._sent_ns: dict[int, int] = {}
        self._rtt: list[float] = []
        self._mlat: list[float] = []

    def __enter__(self) -> ZenohRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for handle in (self._sub, self._pub):
            if handle is not None:
                handle.undeclare()
        self._sub = self._pub = None

    def status(self) -> dict[str, Any]:
        st = control(self.session, self.name, {"cmd": "status"}, self.timeout)
        self.sample_time = float(st.get("sample_time", self.sample_time))
        return st

    def reset(self, q0: np.ndarray, model: Model, seed: int | None = None) -> dict[str, Any]:
        cmd = {"cmd": "reset", "q0": np.asarray(q0).tolist(), "model": _model_spec(model)}
        if seed is not None:
            cmd["seed"] = int(seed)
        return control(self.session, self.name, cmd, max(self.timeout, 60.0))

    def start(self, delay: int, stream_timeout: float) -> None:
        import zenoh

        inbox = self._inbox
        self._sub = self.session.declare_subscriber(
            f"rig/{self.name}/measurement",
            lambda smp: inbox.put((smp.payload.to_bytes(), time.perf_counter_ns())))
        self._pub = self.session.declare_publisher(
            f"rig/{self.name}/setpoint", congestion_control=zenoh.CongestionControl.BLOCK,
            express=True)
        time.sleep(0.05)  # let the subscriber's declaration reach the rig
        control(self.session, self.name, {"cmd": "start", "delay": int(delay),
                                          "stream_timeout": stream_timeout}, self.timeout)

    def send(self, setpoints: Sequence[Setpoint], n_samples: int) -> None:
        t_send = time.perf_counter_ns()
        records = []
        for sp in setpoints:
            flags = S.SP_LAST if sp.k == n_samples - 1 else 0
            records.append(S.encode_setpoint(sp.k, sp.position, sp.velocity, sp.current,
                                             flags, t_send))
            self._sent_ns[sp.k] = t_send
        self._pub.put(b"".join(records))

    def receive(self, timeout: float) -> list[S.Measurement] | None:
        try:
            data, t_rx = self._inbox.get(timeout=timeout)
        except queue.Empty:
            return None
        ms = S.decode_measurements(data)
        for m in ms:
            self._mlat.append((t_rx - m.t_pub_ns) / 1e3)
            if m.setpoint_k in self._sent_ns:
                self._rtt.append((t_rx - self._sent_ns[m.setpoint_k]) / 1e3)
        return ms

    def step(self, setpoint: Setpoint, n_samples: int) -> list[S.Measurement] | None:
        self.send([setpoint], n_samples)
        return self.receive(self.timeout)

    def stop(self) -> None:
        control(self.session, self.name, {"cmd": "stop"}, self.timeout)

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
           pose_tolerance: float = POSE_TOLERANCE, stop_after: int | None = None) -> RunRecord:
    """Stream ``result`` to rig ``rig`` over Zenoh and record the run.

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
        Also when the rig ended the run in a safe hold or a fault (``status["reason"]``
        says why; :func:`flexinv.client.rig_report.report` has ``complete`` False).

    Raises
    ------
    FlexinvError
        Before any setpoint is sent: ``invalid_task`` / ``limit_exceeded`` for a result the
        rig must not run (``check_result``, ``check_start_pose``, a rig of another model or
        sample time), ``busy`` for a rig already running; ``timeout`` when the rig does not
        answer; ``unavailable`` when it falls silent mid-stream.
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
    d = DEFAULT_DELAY.get(clock, 8) if delay is None else int(delay)
    with ZenohRig(session, rig, timeout) as proxy:
        _prepare(proxy, result, model, reset=reset, seed=seed, pose_tolerance=pose_tolerance)
        return run_loop(proxy, controller or FeedforwardController(), model, result,
                        delay=d, timeout=timeout, stop_after=stop_after, name=rig,
                        clock=clock)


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
