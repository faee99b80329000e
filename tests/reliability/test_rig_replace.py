"""Replacing the running result (``flexinv rig replace``, ``client/rig_replace.py``) with
real processes on loopback: the simulated rig node (``flexinv sim``), the streaming client
and a second client that asks for the replacement over its own Zenoh session.

The streamed run starts at a stamped time a few seconds ahead: the lockstep rig holds its
start pose until then, so the replacement arrives before its sample is streamed whatever
the machine's load."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from plant_helpers import SHORT, from_sample, padded, replacement_pair, solved

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments import line_task
from flexinv.client.rig_replace import (
    REPLACE_NEEDS,
    ReplaceTolerance,
    replace_stream,
    start_state_mismatch,
)
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import spawned_sim, stream
from flexinv.plant_sim.drives import POSITION_JUMP_TOL
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.tasks import solve_task
from flexinv.zenoh_config import zenoh_config

TS = 5e-4
SEC = "Rig link"
RIG = "rel_replace"
#: the replacement time on the running result's axis [s]: at rest after its line
AT = 1.9
#: how far ahead the stream's stamped start is [s] (the replacement comes before it)
AHEAD = "+2.5"
SEED = 3


@pytest.fixture(scope="module")
def rig_pair():
    """The rig node and two client sessions: the streaming one and the replacing one."""
    with spawned_sim(RIG, "lockstep", effects={"v_max": 60.0}) as ep, \
            zenoh.open(zenoh_config(connect=(ep,))) as streaming, \
            zenoh.open(zenoh_config(connect=(ep,))) as other:
        yield ep, streaming, other


@pytest.fixture(scope="module")
def running():
    """The reference line (0.0, -0.55) -> (0.2, -0.35), then 1 s at rest at its end."""
    st = solved("exact", SHORT)
    return padded(st.result, 1.0), st.model


def _line(start, end, t_start=0.15, horizon=(0.0, 0.8)):
    """An exact line of 0.5 s from ``start`` to ``end``, beginning at rest, its motion
    ``t_start`` after the horizon begins (the preactuation lies inside it)."""
    task = line_task("exact", horizon)
    task["trajectory"].update(start=list(start), end=list(end), t_start=t_start)
    return solve_task(task)


def _stream_in_thread(out: dict, res, model, session, rig: str = RIG, **kw
                      ) -> threading.Thread:
    def run():
        try:
            out["rec"] = stream(res, model, rig, session=session, reset=True, seed=SEED,
                                start_at=AHEAD, timeout=20.0, **kw)
        except FlexinvError as exc:  # reported by the test
            out["error"] = exc

    worker = threading.Thread(target=run)
    worker.start()
    return worker


def _when_streaming(other, worker, out=None, rig: str = RIG) -> None:
    """Until the streaming client, asked through the rig, says its run has begun (it
    answers ``rig/<rig>/stream`` from before the run's start: that alone is not enough)."""
    t_end = time.monotonic() + 60
    while not _running(other, rig):
        assert worker.is_alive() and time.monotonic() < t_end, f"the stream never began {out}"
        time.sleep(0.05)


def _running(other, rig: str = RIG) -> bool:
    """Whether the streaming client, asked through the rig, has a run to replace."""
    replies = [json.loads(r.ok.payload.to_bytes()) for r in other.get(
        f"rig/{rig}/replace", payload=b'{"cmd": "status"}', timeout=2.0) if r.ok is not None]
    return any(r.get("running") is True for r in replies)


def test_an_accepted_replacement_continues_without_a_step_and_tracks_the_new_result(
        rig_pair, running, figures):
    """A line back from where the running one rests replaces it at t = 1.9 s: the rig runs
    the running result up to there and the new one after, the setpoints join without a
    step, and the end effector follows the new result's path to its end pose."""
    _, streaming, other = rig_pair
    r1, model = running
    back = _line((0.2, -0.35), (0.0, -0.55))
    r2 = back.result
    out: dict = {}
    worker = _stream_in_thread(out, r1, model, streaming)
    _when_streaming(other, worker, out)
    reply = replace_stream(back.document(), RIG, AT, session=other)
    worker.join(timeout=120)
    assert "error" not in out, out.get("error")
    rec = out["rec"]
    k = int(round((AT - r1.t[0]) / TS))
    assert reply["accepted"] and reply["at_sample"] == k and reply["id"] == back.id
    assert reply["n_samples"] == k + r2.t.size
    assert max(reply["differences"].values()) < 1e-9  # both at rest at the same pose
    res = rec.result
    assert res.t.size == k + r2.t.size and rec.replaced == [reply]
    rep = report(rec, res, model)
    assert rep["complete"] and rep["rig_reason"] == "stream complete", rep["rig_reason"]
    assert rep["underruns"] == 0 and rep["fault"] is None
    assert rep["replaced"][0]["at_sample"] == k
    act = model.actuated
    # the setpoints: the running result's before the sample, the new one's from it on
    assert np.array_equal(rec.setpoints["position"][:k], r1.q[:k, act])
    assert np.array_equal(rec.setpoints["position"][k:], r2.q[:, act])
    assert np.array_equal(rec.setpoints["current"][k:], r2.u)
    # no step at the join: the position step beyond the trapezoid of the velocities
    pos, vel = rec.setpoints["position"], rec.setpoints["velocity"]
    join = np.abs(pos[k] - pos[k - 1] - 0.5 * TS * (vel[k] + vel[k - 1])).max()
    assert join < 1e-9
    step_max = rec.status["command_step_max"]
    assert step_max < POSITION_JUMP_TOL / 100
    # the end effector follows the new result's path, measured by the plant
    d = rec.delay
    e_new = np.linalg.norm(rec.r_true[k + d:k + d + r2.t.size] - r2.r_desired, axis=1)
    assert e_new.max() < 0.2e-3
    moved = np.linalg.norm(r2.r_desired[-1] - r2.r_desired[0])
    assert moved > 0.25  # the new line did move the end effector back
    end = rec.q_true[-1, act]
    assert np.abs(end - r2.q[-1, act]).max() < 0.1e-3
    figures.record(SEC, "replacement at rest (lockstep): accepted, setpoint step at the "
                   "join", join * 1e3, "mm", target="0 (no jump)")
    figures.record(SEC, "replacement at rest (lockstep): largest command step of the run",
                   step_max * 1e3, "mm", target=f"<= {POSITION_JUMP_TOL * 1e3:g} mm")
    figures.record(SEC, "replacement at rest (lockstep): e_max on the new result",
                   e_new.max() * 1e3, "mm")


def test_a_mismatched_replacement_is_refused_and_the_running_one_goes_on(rig_pair, running,
                                                                          figures):
    """Three replacements the running run refuses while it goes on: one starting at another
    pose (state_mismatch, the signal, coordinate, values and tolerance named, and what a
    replacement needs), one whose elastic deflection differs, and one at a time already
    streamed. The run then ends exactly as the same run without them (lockstep, the same
    seed: every measurement equal)."""
    _, streaming, other = rig_pair
    r1, model = running
    elsewhere = _line((0.05, -0.5), (0.0, -0.55))
    solved_back = _line((0.2, -0.35), (0.0, -0.55))
    back = solved_back.result
    q = back.q.copy()
    q[:, model.elastic] += 3e-5  # the deflection off by 30 um over the whole result
    bent = dataclasses.replace(back, q=q)
    k = int(round((AT - r1.t[0]) / TS))
    out: dict = {}
    worker = _stream_in_thread(out, r1, model, streaming)
    _when_streaming(other, worker, out)
    with pytest.raises(FlexinvError) as pose:
        replace_stream(elsewhere.document(), RIG, AT, session=other)
    with pytest.raises(FlexinvError) as deflection:
        replace_stream(bent.to_document(solved_back.task, solved_back.id), RIG, AT, session=other)
    with pytest.raises(FlexinvError) as late:
        replace_stream(elsewhere.document(), RIG, 0.9, session=other)
    worker.join(timeout=120)
    assert "error" not in out, out.get("error")
    # the refusal names the mismatch, compared here with the two results' own samples
    err = pose.value
    assert err.code == "state_mismatch" and REPLACE_NEEDS in err.message
    m = err.details
    assert m["signal"] == "position" and m["unit"] == "m"
    j = model.q_names.index(m["coordinate"])
    assert m["running"] == pytest.approx(r1.q[k, j], abs=1e-12)
    assert m["new"] == pytest.approx(elsewhere.result.q[0, j], abs=1e-12)
    assert m["tolerance"] == ReplaceTolerance().position
    expected, _ = start_state_mismatch(r1, elsewhere.result, model, k, ReplaceTolerance())
    assert abs(m["value"]) == pytest.approx(abs(expected["value"]), rel=1e-12)
    assert abs(m["value"]) > 0.01  # centimetres away
    d = deflection.value
    assert d.code == "state_mismatch" and d.details["signal"] == "deflection"
    assert d.details["value"] == pytest.approx(3e-5, rel=1e-6)
    assert d.details["coordinate"] == model.q_names[model.elastic[0]]
    assert late.value.code == "invalid_task" and "too late" in late.value.message
    # the running run went on unharmed: equal to the same run without the requests
    rec = out["rec"]
    assert rec.result is None and rec.replaced == []
    again: dict = {}
    _stream_in_thread(again, r1, model, streaming).join(timeout=120)
    base = again["rec"]
    for name in ("k", "setpoint_k", "encoders", "currents", "r_true", "q_true"):
        assert np.array_equal(getattr(rec, name), getattr(base, name)), name
    rep = report(rec, r1, model)
    assert rep["complete"] and rep["e_max"] == report(base, r1, model)["e_max"]
    figures.record(SEC, "mismatched replacements (pose, deflection 30 um, too late): "
                   "refused, the running run unchanged", True, "",
                   target="refused naming the signal; measurements equal to a run "
                          "without them")


def test_flexinv_rig_replace_without_a_stream_is_not_found(rig_pair, running, tmp_path):
    """``flexinv rig replace`` (its own process) on a rig that streams nothing: exit 2,
    the message says no stream runs there."""
    ep, _, _ = rig_pair
    path = tmp_path / "new.json"
    path.write_text(json.dumps(_line((0.2, -0.35), (0.0, -0.55)).document()))
    cli = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "rig", "replace",
                          str(path), "--rig", RIG, "--at", "1.9", "--zenoh-connect", ep,
                          "--timeout", "3"], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 2, cli.stderr[-2000:]
    assert f"no stream runs on rig {RIG!r}" in cli.stderr


@pytest.mark.slow
def test_flexinv_rig_replace_command_replaces_the_running_result(rig_pair, running,
                                                                  tmp_path):
    """``flexinv rig replace NEW.json --rig NAME --at T`` (its own process): exit 0, the
    JSON of the accepted splice; the stream runs the new result to its end."""
    ep, streaming, other = rig_pair
    r1, model = running
    back = _line((0.2, -0.35), (0.0, -0.55))
    path = tmp_path / "new.json"
    path.write_text(json.dumps(back.document()))
    out: dict = {}
    worker = threading.Thread(target=lambda: out.update(rec=stream(
        r1, model, RIG, session=streaming, reset=True, seed=SEED, start_at="+12",
        timeout=40.0)))
    worker.start()
    _when_streaming(other, worker, out)
    cli = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "rig", "replace",
                          str(path), "--rig", RIG, "--at", str(AT), "--zenoh-connect", ep],
                         capture_output=True, text=True, timeout=120)
    worker.join(timeout=120)
    assert cli.returncode == 0, cli.stderr[-2000:]
    reply = json.loads(cli.stdout)
    assert reply["accepted"] and reply["id"] == back.id
    rec = out["rec"]
    rep = report(rec, rec.result, model)
    assert rep["complete"] and rep["n_samples"] == reply["n_samples"]


def test_the_replacement_sample_is_the_time_given_or_refused_by_name(running):
    """``at`` on the running result's axis or ``+S`` after the rig's newest setpoint; a
    time already streamed names the earliest one possible, one past the end the range."""
    from flexinv.client.rig_replace import replacement_sample

    r1, _ = running
    t0 = float(r1.t[0])
    assert replacement_sample(AT, r1, newest=100, sent=300, sample_time=TS) == \
        round((AT - t0) / TS)
    assert replacement_sample("+0.5", r1, newest=100, sent=300, sample_time=TS) == 1100
    with pytest.raises(FlexinvError) as late:
        replacement_sample(t0 + 0.1, r1, newest=100, sent=300, sample_time=TS)
    assert late.value.code == "invalid_task" and "too late" in late.value.message
    assert f"the earliest replacement now is t = {t0 + 300 * TS:.4f} s" in late.value.message
    with pytest.raises(FlexinvError) as past:
        replacement_sample(float(r1.t[-1]) + 1.0, r1, newest=0, sent=0, sample_time=TS)
    assert "outside the running result" in past.value.message
    with pytest.raises(FlexinvError):
        replacement_sample("soon", r1, newest=0, sent=0, sample_time=TS)


def test_the_splice_joins_the_two_results_on_one_time_axis(running):
    from flexinv.client.rig_replace import splice

    r1, model = running
    r2 = _line((0.2, -0.35), (0.0, -0.55)).result
    k = 2100
    out = splice(r1, r2, k)
    assert out.t.size == k + r2.t.size
    assert np.allclose(np.diff(out.t), TS, rtol=0, atol=1e-12)  # one uniform axis
    assert np.array_equal(out.q[:k], r1.q[:k]) and np.array_equal(out.q[k:], r2.q)
    assert np.array_equal(out.r_desired[k:], r2.r_desired)
    assert out.diagnostics["replaced"]["at_sample"] == k


def test_replace_tolerances_are_parsed_and_checked():
    tol = ReplaceTolerance.parse("position=2e-5, deflection=3e-5")
    assert (tol.position, tol.velocity, tol.deflection) == (2e-5, 1e-3, 3e-5)
    for bad in ("speed=1", "position=-1", "position=abc"):
        with pytest.raises(ValueError):
            ReplaceTolerance.parse(bad)


#: how far ahead of the realtime rig the stream runs in the realtime replacement [s] (a
#: deep open-loop window: the streaming client may be starved this long by a loaded
#: machine without an underrun; the rig buffers setpoints by index)
RT_LEAD = 2.0
#: the realtime run's stamped start [s from the call]: the rig holds its start pose while
#: the client fills that window, however long a loaded machine makes it wait
RT_START = "+3"


class DeepFeedforward(FeedforwardController):
    """The feedforward, its setpoints sent up to ``lead`` seconds ahead of the rig."""

    def __init__(self, lead: float):
        self.lookahead = int(round(lead / TS))


@pytest.mark.slow
def test_flexinv_rig_replace_on_the_realtime_clock_from_now_on(running, tmp_path, figures):
    """The realtime rig at 1x, the replacement from its own process (``flexinv rig
    replace NEW.json --at +S``) once the running line rests: the new line takes over S
    after the sample the rig applies, without a step, and the run has no underrun and no
    hold. The timing follows from the run's own figures, not from the machine's load: the
    run starts at a stamped time (the rig holds its start pose while the client fills its
    window), the stream runs ``RT_LEAD`` ahead of the rig, and S is that lead plus ten
    times the largest round trip to the rig measured just before (the splice sample must
    not be sent yet when the request comes)."""
    from flexinv.client.rig_stream import ZenohRig, control

    r1, model = running
    long = padded(r1, 10.0)
    back = _line((0.2, -0.35), (0.0, -0.55))
    path = tmp_path / "new.json"
    path.write_text(json.dumps(back.document()))
    rig = "rel_replace_rt"
    with spawned_sim(rig, "realtime", effects={"v_max": 60.0}) as ep, \
            zenoh.open(zenoh_config(connect=(ep,))) as streaming, \
            zenoh.open(zenoh_config(connect=(ep,))) as other:
        with ZenohRig(other, rig) as probe:
            link = probe.clock(16)
        lead = RT_LEAD + max(0.1, 10.0 * link["round_trip_max_s"])
        out: dict = {}

        def run():
            out["rec"] = stream(long, model, rig, DeepFeedforward(RT_LEAD),
                                session=streaming, clock="realtime", reset=True,
                                timeout=20.0, start_at=RT_START)

        worker = threading.Thread(target=run)
        worker.start()
        t_end = time.monotonic() + 120
        while True:  # until the line rests (the rig's sample)
            st = control(other, rig, {"cmd": "status"}, 10.0)
            if st["state"] == "running" and st["k"] >= int(0.9 / TS):
                break
            assert st["state"] in ("ready", "running") and worker.is_alive(), st
            assert time.monotonic() < t_end, "the run never reached the line's rest"
            time.sleep(0.01)
        asked_k = st["k"]
        cli = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "rig",
                              "replace", str(path), "--rig", rig, "--at", f"+{lead:.4f}",
                              "--zenoh-connect", ep], capture_output=True, text=True,
                             timeout=120)
        worker.join(timeout=120)
    rec = out["rec"]
    assert cli.returncode == 0, (cli.stderr[-2000:], rec.status["reason"], asked_k,
                                 rec.status["k"], rec.status["underruns"])
    reply = json.loads(cli.stdout)
    assert reply["accepted"], reply
    k = reply["at_sample"]
    # S after the setpoint the rig applied when asked, or later
    assert k >= asked_k - rec.delay + int(lead / TS)
    rep = report(rec, rec.result, model)
    assert rep["complete"] and rep["fault"] is None, rep["rig_reason"]
    assert rec.status["reason"] == "stream complete"  # no hold
    assert rep["underruns"] == 0, rep["underruns"]
    assert rep["n_samples"] == k + back.result.t.size
    join = _join_step(rec.setpoints, k)
    assert join < 1e-9 and rec.status["command_step_max"] < POSITION_JUMP_TOL / 100
    d = rec.delay
    e_new = np.linalg.norm(rec.r_true[k + d:k + d + back.result.t.size]
                           - back.result.r_desired, axis=1).max()
    assert e_new < 0.2e-3
    what = "flexinv rig replace at rest (realtime, 1x)"
    figures.record(SEC, f"{what}: lead S of --at +S / largest round trip measured",
                   f"{lead * 1e3:.0f} ms / {link['round_trip_max_s'] * 1e3:.2f} ms",
                   target=f"S = {RT_LEAD:g} s streamed ahead + 10 round trips")
    figures.record(SEC, f"{what}: accepted, setpoint step at the join", join * 1e3, "mm",
                   target="0 (no jump)")
    figures.record(SEC, f"{what}: largest command step of the run",
                   rec.status["command_step_max"] * 1e3, "mm",
                   target=f"<= {POSITION_JUMP_TOL * 1e3:g} mm")
    figures.record(SEC, f"{what}: underruns / holds / missed deadlines",
                   f"{rep['underruns']} / 0 / {rep['missed_deadlines']}", "",
                   target="0 / 0 / -")
    figures.record(SEC, f"{what}: e_max on the new result", e_new * 1e3, "mm")


#: where the feedback runs are replaced [s]: mid-motion on the running line (k = 700)
AT_MOTION = 1.2


def _join_step(setpoints, k: int) -> float:
    """The position setpoint's step from sample k - 1 to k beyond the trapezoid of the
    velocity setpoints [m] (0 for setpoints that integrate their velocities)."""
    pos, vel = setpoints["position"], setpoints["velocity"]
    return float(np.abs(pos[k] - pos[k - 1] - 0.5 * TS * (vel[k] + vel[k - 1])).max())


@pytest.mark.parametrize("controller, method, w", [
    ("lqr", "exact", None),
    pytest.param("fl", "redefined", 0.75, marks=pytest.mark.slow)])
def test_a_feedback_run_replaced_in_motion_runs_as_the_new_result_would(
        rig_pair, controller, method, w, figures):
    """A run with a feedback controller (LQR on the UKF state, Fig. 8; feedback
    linearization of r_re(w), Fig. 10), delay 0, replaced mid-motion (t = 1.2 s, the
    actuators at speed) by a result that starts in its state there and then goes
    elsewhere. The controller follows the new result from that sample on and keeps its
    estimator and setpoint integrator: the run is the run of the continuation streamed
    from the start without a replacement (the same seed, lockstep), its setpoints and
    measurements equal to it, so the join has the step that run has there and e_max is
    that run's. Before the accepted one, a replacement starting at rest there
    (state_mismatch) and one from sample 0, already answered (too late), are refused and
    change nothing."""
    from flexinv.client.feedback import make_controller

    _, streaming, other = rig_pair
    r1, model, onward = replacement_pair(method, w)
    r2 = onward.result
    k = int(round((AT_MOTION - r1.t[0]) / TS))
    assert np.abs(r1.qd[k, model.actuated]).max() > 0.3  # at speed
    tail = from_sample(r2, k)

    def ctl():
        c = make_controller(controller, **({"w": w} if w is not None else {}))
        c.reset(model, r1)  # the gain schedule and compiled functions made before the run
        return c

    out: dict = {}
    worker = _stream_in_thread(out, r1, model, streaming, controller=ctl(), delay=0)
    _when_streaming(other, worker, out)
    with pytest.raises(FlexinvError) as at_rest:
        replace_stream(_line((0.2, -0.35), (0.0, -0.55)).document(), RIG, AT_MOTION,
                       session=other)
    with pytest.raises(FlexinvError) as late:  # setpoint 0 answered measurement 0 already
        replace_stream(r2.to_document(onward.task, onward.id), RIG, float(r1.t[0]),
                       session=other)
    reply = replace_stream(tail.to_document(onward.task, onward.id), RIG, AT_MOTION,
                           session=other)
    worker.join(timeout=180)
    assert "error" not in out, out.get("error")
    assert at_rest.value.code == "state_mismatch"
    assert at_rest.value.details["signal"] in ("position", "velocity")
    assert late.value.code == "invalid_task" and "too late" in late.value.message
    assert reply["accepted"] and reply["at_sample"] == k
    assert max(reply["differences"].values()) < 1e-12
    rec = out["rec"]
    rep = report(rec, rec.result, model)
    assert rep["complete"] and rep["fault"] is None and rep["underruns"] == 0, rep
    assert np.array_equal(rec.result.r_desired, r2.r_desired)
    # the run of the continuation without a replacement, on the same rig and seed
    again: dict = {}
    _stream_in_thread(again, r2, model, streaming, controller=ctl(), delay=0).join(180)
    base = again["rec"]
    base_rep = report(base, r2, model)
    assert base_rep["complete"], base_rep["rig_reason"]
    assert rec.k.size == base.k.size
    for key in ("position", "velocity", "current"):
        np.testing.assert_allclose(rec.setpoints[key], base.setpoints[key], rtol=0,
                                   atol=1e-9, err_msg=key)
    np.testing.assert_allclose(rec.r_true, base.r_true, rtol=0, atol=1e-9)
    join, join_base = _join_step(rec.setpoints, k), _join_step(base.setpoints, k)
    assert join == pytest.approx(join_base, abs=1e-12)
    assert join < 1e-6
    step, step_base = rec.status["command_step_max"], base.status["command_step_max"]
    assert step == pytest.approx(step_base, abs=1e-12)
    assert step < POSITION_JUMP_TOL / 100
    n = r2.t.size  # measurement j (delay 0) is taken after setpoint j - 1, at t_j
    e_new = np.linalg.norm(rec.r_true[k:n] - r2.r_desired[k:], axis=1).max()
    e_base = np.linalg.norm(base.r_true[k:n] - r2.r_desired[k:], axis=1).max()
    assert e_new == pytest.approx(e_base, abs=1e-9)
    assert rep["e_max"] == pytest.approx(base_rep["e_max"], abs=1e-9)
    # the replacement did change the motion: the running result's path is left
    assert np.linalg.norm(rec.r_true[-800:] - r1.r_desired[-800:], axis=1).max() < 5e-3
    assert np.linalg.norm(rec.r_true[1600:2000] - r1.r_desired[1600:2000], axis=1).max() \
        > 0.05
    what = f"replacement in motion ({controller}, lockstep)"
    figures.record(SEC, f"{what}: accepted at t = {AT_MOTION} s, state differences",
                   max(reply["differences"].values()), "m or m/s", target="<= tolerance")
    figures.record(SEC, f"{what}: setpoint step at the join / without a replacement",
                   f"{join * 1e3:.3g} mm / {join_base * 1e3:.3g} mm",
                   target="equal (the controller keeps its state)")
    figures.record(SEC, f"{what}: largest command step / without a replacement",
                   f"{step * 1e3:.4g} mm / {step_base * 1e3:.4g} mm",
                   target=f"equal, <= {POSITION_JUMP_TOL * 1e3:g} mm")
    figures.record(SEC, f"{what}: e_max on the new result / without a replacement",
                   f"{e_new * 1e3:.4g} mm / {e_base * 1e3:.4g} mm", target="equal")
    figures.record(SEC, f"{what}: a replacement at rest there and one at a sample sent "
                   f"refused, the run unchanged", True, "",
                   target="state_mismatch, too late; measurements equal to the run "
                          "without requests")


def test_a_replacement_in_motion_by_a_result_that_starts_there(rig_pair, running):
    """Mid-motion (t = 1.2 s, the actuators at speed), a result that starts in the running
    one's state there is accepted, velocity included (here: the running line's own rest of
    the way, with a shorter rest after it): the run is the running one's sample for
    sample, only shorter. A result starting at rest is refused there (state_mismatch)."""
    _, streaming, other = rig_pair
    r1, model = running
    st = solved("exact", SHORT)
    k = int(round((1.2 - r1.t[0]) / TS))
    assert np.abs(r1.qd[k, model.actuated]).max() > 0.3  # at speed
    end = r1.t.size - int(round(0.8 / TS))  # 0.2 s of the rest kept
    tail = from_sample(r1, k, end)
    back = _line((0.2, -0.35), (0.0, -0.55))
    out: dict = {}
    worker = _stream_in_thread(out, r1, model, streaming)
    _when_streaming(other, worker, out)
    with pytest.raises(FlexinvError) as at_rest:
        replace_stream(back.document(), RIG, 1.2, session=other)
    reply = replace_stream(tail.to_document(st.task, st.id), RIG, 1.2, session=other)
    worker.join(timeout=120)
    assert at_rest.value.code == "state_mismatch"
    assert reply["accepted"] and reply["at_sample"] == k
    assert max(reply["differences"].values()) == 0.0
    rec = out["rec"]
    rep = report(rec, rec.result, model)
    assert rep["complete"] and rep["n_samples"] == end
    assert np.array_equal(rec.setpoints["position"], r1.q[:end, model.actuated])
    assert rep["e_max"] < 0.2e-3


@pytest.mark.slow
def test_a_replacement_through_a_router(running):
    """The rig node, the streaming client and the replacing client all in client mode
    behind ``flexinv router``: the replacement reaches the stream and is accepted."""
    from service_helpers import free_port

    from flexinv.client.rig_stream import open_session

    r1, model = running
    back = _line((0.2, -0.35), (0.0, -0.55))
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "flexinv.client.cli", "router",
                               "--listen", ep], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    rig = "rel_replace_router"
    try:
        with spawned_sim(rig, "lockstep", effects={"v_max": 60.0}, routers=(ep,)), \
                open_session((ep,), "client") as streaming, \
                open_session((ep,), "client") as other:
            out: dict = {}
            worker = _stream_in_thread(out, r1, model, streaming, rig)
            _when_streaming(other, worker, out, rig)
            reply = replace_stream(back.document(), rig, AT, session=other)
            worker.join(timeout=120)
    finally:
        router.kill()
        router.wait(30)
    assert reply["accepted"] and reply["id"] == back.id
    rec = out["rec"]
    rep = report(rec, rec.result, model)
    assert rep["complete"] and rep["n_samples"] == reply["n_samples"]
