"""Faults on the rig link: the plant node dies mid-stream, the stream
underruns, a stream resumes too late, the plant node is restarted under a connected client.

The plant node is ``flexinv sim`` in its own process (started here, so that it can be
killed); the rig client is :func:`flexinv.client.rig_stream.stream` or ``flexinv rig``. The
deceleration is measured on the simulator's true coordinates (``q_true``), not on the
commands.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import zenoh
from plant_helpers import SHORT, padded, solved

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments import line_task
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import control, free_port, stream
from flexinv.plant_sim.drives import HOLD_DECELERATION, HOLD_SETTLE
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.node import NodeConfig, PlantNode
from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.result import encode_result
from flexinv.zenoh_config import zenoh_config

TS = 5e-4
SEC = "Faults"


@contextlib.contextmanager
def sim_process(rig: str, clock: str, endpoint: str | None = None, ready_timeout=120.0):
    """``flexinv sim`` on ``endpoint`` (default: a free loopback port); yields
    (process, endpoint), the process always ended (shutdown, else kill) afterwards."""
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "flexinv.client.cli", "-q", "sim", "--rig", rig, "--clock",
           clock, "--effect", "v_max=60", "--zenoh-listen", endpoint, "--duration-limit",
           "600"]
    proc = subprocess.Popen(cmd)
    try:
        with zenoh.open(zenoh_config(connect=(endpoint,))) as s:
            t_end = time.monotonic() + ready_timeout
            while True:
                assert proc.poll() is None, f"flexinv sim exited with {proc.returncode}"
                try:
                    control(s, rig, {"cmd": "status"}, timeout=2.0)
                    break
                except FlexinvError:
                    assert time.monotonic() < t_end, "flexinv sim not ready in time"
        yield proc, endpoint
    finally:
        if proc.poll() is None:
            with contextlib.suppress(FlexinvError), \
                    zenoh.open(zenoh_config(connect=(endpoint,))) as s:
                control(s, rig, {"cmd": "shutdown"}, timeout=2.0)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


class SignallingController(FeedforwardController):
    """Feedforward that sets ``event`` when setpoint ``at`` is produced."""

    def __init__(self, at: int):
        self.at, self.event = at, threading.Event()

    def setpoint(self, k: int):
        if k >= self.at:
            self.event.set()
        return super().setpoint(k)


class StallingController(FeedforwardController):
    """Feedforward that stalls ``seconds`` before setpoint ``at`` (a hung computation)."""

    def __init__(self, at: int, seconds: float):
        self.at, self.seconds, self.stalled = at, seconds, False

    def setpoint(self, k: int):
        if k == self.at and not self.stalled:
            self.stalled = True
            time.sleep(self.seconds)  # the fault under test
        return super().setpoint(k)


# ----------------------------------------------------------- the plant node dies mid-stream
#: at the ci scale the lockstep node is killed under ``flexinv rig`` (the CLI test below)
KILL_CLOCKS = (["realtime"] if os.environ.get("FLEXINV_RELIABILITY_SCALE", "ci") == "ci"
               else ["lockstep", "realtime"])


def _kill_mid_stream(clock: str, res, model, timeout: float):
    """Stream, kill the node when setpoint 1.2 s is produced; (error or record, seconds
    from the kill to the client's answer, or None when the rig ended the run first)."""
    ctl = SignallingController(at=int(1.2 / TS))  # mid-motion
    with sim_process(f"rel_kill_{clock}", clock) as (proc, ep), \
            zenoh.open(zenoh_config(connect=(ep,))) as session, \
            ThreadPoolExecutor(1) as pool:
        fut = pool.submit(stream, res, model, f"rel_kill_{clock}", ctl, session=session,
                          clock=clock, reset=True, timeout=timeout)
        t_end = time.monotonic() + 120.0
        while not ctl.event.wait(0.05):
            assert time.monotonic() < t_end, "the stream never reached mid-motion"
            if fut.done():  # the rig ended the run before the kill (a loaded machine)
                return fut.result(), None
        proc.kill()
        t_kill = time.monotonic()
        proc.wait(timeout=10)
        try:
            fut.result(timeout=timeout + 60.0)
        except FlexinvError as exc:
            return exc, time.monotonic() - t_kill
        return fut.result(), time.monotonic() - t_kill


@pytest.mark.parametrize("clock", KILL_CLOCKS)
def test_plant_node_killed_mid_stream_is_a_clear_bounded_abort(clock, figures):
    st = solved("exact", None)  # [0, 2] s, motion 1.0 .. 1.5 s
    res, model = st.result, st.model
    timeout = 3.0
    for _ in range(3):
        outcome, waited = _kill_mid_stream(clock, res, model, timeout)
        if waited is not None:
            break
        # the scenario did not happen: the rig held (it reports why) before the kill
        assert not report(outcome, res, model)["complete"], "ended before the kill"
    assert waited is not None, f"the rig always ended the run early: {outcome.status}"
    assert isinstance(outcome, FlexinvError), "no error after the rig was killed"
    err = outcome
    assert err.code == "unavailable" and "mid-stream" in err.message
    assert 0 < err.details["setpoints_sent"] < res.t.size
    assert waited < timeout + 30.0  # bounded by the client's timeout, no hang
    figures.record(SEC, f"plant node killed mid-stream ({clock}): client's clear error after",
                   waited, "s", target=f"~ its timeout ({timeout:g} s), no hang")


def test_cli_rig_exits_nonzero_when_the_plant_node_dies(tmp_path, figures):
    st = solved("exact", SHORT)
    long = padded(st.result, 20.0)
    path = tmp_path / "long.json"
    path.write_text(json.dumps(encode_result(long, line_task("exact", SHORT), st.id)))
    rig = "rel_kill_cli"
    with sim_process(rig, "lockstep") as (proc, ep), \
            zenoh.open(zenoh_config(connect=(ep,))) as session:
        cli = subprocess.Popen(
            [sys.executable, "-m", "flexinv.client.cli", "rig", str(path), "--rig", rig,
             "--zenoh-connect", ep, "--reset", "--timeout", "3"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            t_end = time.monotonic() + 120.0
            while control(session, rig, {"cmd": "status"}, 30.0)["k"] < 2000:
                assert time.monotonic() < t_end and cli.poll() is None
                time.sleep(0.05)
            proc.kill()
            t_kill = time.monotonic()
            out, errtext = cli.communicate(timeout=60)
            waited = time.monotonic() - t_kill
        finally:
            if cli.poll() is None:
                cli.kill()
                cli.wait(timeout=10)
    assert cli.returncode == 4, (cli.returncode, errtext[-2000:])
    assert "unavailable" in errtext and "mid-stream" in errtext
    figures.record(SEC, "flexinv rig when the plant node dies: exit code, seconds",
                   f"{cli.returncode}, {waited:.1f} s", "", target="4 (unavailable), bounded")


# ----------------------------------------------------------- underrun: the safe hold
def first_hold_row(rec) -> int:
    """The first measurement row of the hold that ended the run (after the last row
    produced with a streamed setpoint; a brief early underrun is not that hold)."""
    applied = np.flatnonzero(rec.setpoint_k >= 0)
    assert applied.size and applied[-1] + 1 < rec.k.size, "the rig never held"
    return int(applied[-1] + 1)


def hold_figures(rec, model) -> dict:
    """The hold, measured on the simulator's actuators from the first sample computed
    without a streamed setpoint on."""
    act = model.actuated
    s = rec.q_true[:, act]
    v = np.diff(s, axis=0) / TS  # v[m]: over the step from row m to row m + 1
    m0 = first_hold_row(rec) - 1  # the first hold step
    v_hold = v[m0:]
    speed = np.abs(v_hold).max(axis=1)
    a = np.diff(v, axis=0) / TS
    rest = np.flatnonzero(speed < 1e-3)
    steps = np.abs(np.diff(s[m0:], axis=0))
    return {
        "speed_at_loss": float(np.abs(v[m0 - 1]).max()),
        "peak_deceleration": float(np.abs(a[m0:]).max()),
        "max_step": float(steps.max()),
        "max_step_bound": float(np.abs(v[m0 - 1:]).max() * TS),
        "time_to_rest": float(rest[0] * TS) if rest.size else float("inf"),
        "rise_after_rest": float(speed[rest[0]:].max()) if rest.size else float("inf"),
        # how far the speed ever rises above its lowest value so far (0: monotonic)
        "speed_increase": float(np.max(speed - np.minimum.accumulate(speed))),
        "peak_current": float(np.abs(rec.currents[m0:]).max()),
        "end_speed": float(speed[-5:].max()),
    }


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_stream_underrun_decelerates_smoothly_to_a_counted_hold(clock, figures):
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    k_stop = int(round((1.25 - SHORT[0]) / TS))  # at the peak speed
    rig = f"rel_hold_{clock}"
    with sim_process(rig, clock) as (_, ep), zenoh.open(zenoh_config(connect=(ep,))) as s:
        rec = stream(res, model, rig, session=s, clock=clock, reset=True,
                     stop_after=k_stop, timeout=10.0)
    rep = report(rec, res, model)
    # (a realtime underrun on a loaded machine before k_stop may latch the hold earlier:
    # "resumed too far"; the hold is measured from wherever it began)
    assert rec.status["state"] == "done"
    assert "lost" in rec.status["reason"] or "resumed too far" in rec.status["reason"]
    assert rec.underruns >= 1 and not rep["complete"]
    assert rec.setpoint_k.max() <= k_stop - 1
    h = hold_figures(rec, model)
    i_max = model.limits["current"]
    assert h["speed_at_loss"] > 1.0  # it was moving fast
    # nothing jumps: no position step beyond the speed at the loss, no speed gained back
    assert h["max_step"] <= h["max_step_bound"] + 2e-6
    assert h["speed_increase"] < 0.05
    # the drives' own dynamics add to the ramp of the hold setpoint, within a factor 2
    assert h["peak_deceleration"] < 2.0 * HOLD_DECELERATION
    assert h["peak_current"] <= i_max + 1e-9
    # at rest, and in about the time of the ramp (plus the realtime loss detection)
    ramp = h["speed_at_loss"] / HOLD_DECELERATION
    assert h["time_to_rest"] < ramp + 0.1 and h["end_speed"] < 1e-2
    assert rec.t[-1] - rec.t[first_hold_row(rec)] >= ramp + HOLD_SETTLE * 0.9
    for name, value, unit, target in (
            ("speed at the loss of the stream", h["speed_at_loss"], "m/s", ""),
            ("peak deceleration in the hold", h["peak_deceleration"], "m/s^2",
             f"~ {HOLD_DECELERATION:g} (< {2 * HOLD_DECELERATION:g})"),
            ("largest position step per sample in the hold", h["max_step"] * 1e3, "mm",
             f"<= speed x 0.5 ms = {h['max_step_bound'] * 1e3:.3g} mm"),
            ("time from the first missing setpoint to rest", h["time_to_rest"] * 1e3, "ms",
             f"~ ramp {ramp * 1e3:.0f} ms"),
            ("peak motor current in the hold", h["peak_current"], "A", f"<= {i_max:g}"),
            ("underruns counted by the node", rec.underruns, "", ">= 1")):
        figures.record(SEC, f"stream underrun ({clock}): {name}", value, unit, target=target)


def test_stalled_controller_ends_in_a_reported_hold(figures):
    """Realtime, a controller that hangs 1 s: the rig runs out of buffered setpoints, holds,
    reports the lost stream; the client's late setpoints are not taken up."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    rig = "rel_stall"
    ctl = StallingController(at=int(round((1.2 - SHORT[0]) / TS)), seconds=1.0)
    with sim_process(rig, "realtime") as (_, ep), zenoh.open(zenoh_config(connect=(ep,))) as s:
        rec = stream(res, model, rig, ctl, session=s, clock="realtime", reset=True,
                     timeout=10.0)
        after = control(s, rig, {"cmd": "status"}, 30.0)
    rep = report(rec, res, model)
    assert ctl.stalled and not rep["complete"]
    assert rep["rig_state"] == "done" and "lost" in rep["rig_reason"]
    assert after["state"] == "done"
    applied = rec.setpoint_k[rec.setpoint_k >= 0]
    assert applied.max() < ctl.at  # nothing after the stall was applied
    h = hold_figures(rec, model)
    assert h["max_step"] <= h["max_step_bound"] + 2e-6 and h["end_speed"] < 1e-2
    figures.record(SEC, "stalled controller (realtime, 1 s): run reported incomplete, hold "
                   "reason", rep["rig_reason"], "", target="setpoint stream lost")


# ----------------------------------------------------------- a stream resuming too late
def _node_at_speed(session, gap: int):
    """A PlantNode stepped by hand (real node logic, real Zenoh publishers): the reference
    line streamed to its peak speed, then ``gap`` samples without setpoints, then the
    stream resumes. Returns (node, plant samples, states)."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    act = model.actuated
    node = PlantNode(NodeConfig(rig="rel_resume", effects=PlantEffects(v_max=60.0)))
    node._pub_meas = session.declare_publisher("rig/rel_resume/measurement")
    node._pub_status = session.declare_publisher("rig/rel_resume/status")
    node._command({"cmd": "reset", "q0": res.q[0].tolist()})
    node._command({"cmd": "start", "delay": 0})
    k_gap = int(round((1.25 - SHORT[0]) / TS))
    q_true, states = [], []
    N = res.t.size
    for k in range(N + 800):
        if k < N and not (k_gap <= k < k_gap + gap):
            flags = S.SP_LAST if k == N - 1 else 0
            node._take((0, S.encode_setpoint(k, res.q[k, act], res.qd[k, act], res.u[k],
                                             flags, 0), 0))
        node._step_once(None)
        q_true.append(node.plant.q[act].copy())
        states.append(node.state)
        if node.state == S.STATE_DONE:
            break
    return node, np.array(q_true), states, k_gap


def test_stream_resumed_after_a_long_gap_is_not_taken_up(figures):
    with zenoh.open(zenoh_config()) as session:
        short_node, s_short, _, k_gap = _node_at_speed(session, gap=2)
        long_node, s_long, states, _ = _node_at_speed(session, gap=15)
    # 2 samples missed at speed: taken up again, the run goes on
    assert short_node.underruns == 2 and not short_node.latched
    assert short_node.state == S.STATE_DONE and short_node.reason == "stream complete"
    # 15 samples: the hold has slowed the rig by 0.15 m/s; the stream is not taken up
    assert long_node.latched and "resumed too far" in long_node.reason
    assert long_node.state == S.STATE_DONE
    v = np.diff(s_long, axis=0) / TS
    speed = np.abs(v[k_gap:]).max(axis=1)
    assert speed[-1] < 1e-2
    steps = np.abs(np.diff(s_long[k_gap:], axis=0)).max()
    assert steps <= np.abs(v[k_gap - 1]).max() * TS + 2e-6  # no jump back to the path
    v_s = np.diff(s_short, axis=0) / TS
    jump = np.abs(np.diff(v_s[k_gap - 2:k_gap + 10], axis=0)).max() / TS
    figures.record(SEC, "stream resumed after 15 missed samples at speed: taken up", False,
                   "", target="False (hold latches, nothing jumps)")
    figures.record(SEC, "stream resumed after 2 missed samples: peak acceleration at the "
                   "take-up", jump, "m/s^2", target="no jump")


# ----------------------------------------------------------- the plant node restarted
def test_client_session_reconnects_to_a_restarted_plant_node(figures):
    """The plant node (the listening peer) is killed and started again on the same
    endpoint between two runs; the rig client's Zenoh session, kept open, runs again."""
    st = solved("rigid", SHORT)
    res, model = st.result, st.model
    rig = "rel_restart"
    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(connect=(ep,))) as session:
        with sim_process(rig, "lockstep", ep) as (proc, _):
            rep1 = report(stream(res, model, rig, session=session, reset=True), res, model)
            proc.kill()
            proc.wait(timeout=10)
        with pytest.raises(FlexinvError) as err:
            control(session, rig, {"cmd": "status"}, timeout=2.0)
        assert err.value.code == "timeout"
        t0 = time.monotonic()
        with sim_process(rig, "lockstep", ep) as (proc, _):
            control(session, rig, {"cmd": "status"}, timeout=60.0)
            reconnect = time.monotonic() - t0
            rep2 = report(stream(res, model, rig, session=session, reset=True), res, model)
    assert rep1["complete"] and rep2["complete"]
    assert rep2["e_max"] == pytest.approx(rep1["e_max"], rel=1e-6)  # same seed, same run
    figures.record(SEC, "plant node restarted: the client's open session answered again "
                   "(node start-up included) after", reconnect, "s",
                   target="bounded (< 60 s), no client restart")
