"""The rig link that rig engineers ask for: a start at a stamped time, a stop (``flexinv rig
stop``, Ctrl-C) with the link's residual vibration, tolerances that hold the rig, and a
lossy link (a fault-injecting relay process, ``flexinv rig-relay``).

Every rig here is ``flexinv sim`` in its own process on loopback; the relay is its own
process between the client and the rig.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from plant_helpers import SHORT, padded, solved

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments import line_task
from flexinv.client.feedback import make_controller
from flexinv.client.rig_loop import PlantRig, run_loop
from flexinv.client.rig_relay import FaultyLink, LinkFaults, relay_stats, spawned_relay
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import control, spawned_sim, stop_rig, stream
from flexinv.plant_sim.drives import HOLD_DECELERATION, POSITION_JUMP_TOL
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.sequencer import (
    DEFAULT_ACTUATOR_TOLERANCE,
    DEFAULT_END_EFFECTOR_TOLERANCE,
    Tolerances,
)
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.result import encode_result
from flexinv.zenoh_config import zenoh_config

TS = 5e-4
SEC = "Rig link"
#: the command-line tests run the lockstep rig only: the client code is the same on both
#: clocks, the stop on the realtime clock is tested above, and a realtime stream from a
#: second Python process on a loaded 2-core machine is lost too often to test a stop in it
REALTIME_CLI = "the same client code as lockstep; the realtime stop is tested with stop_rig"


@pytest.fixture(scope="module", params=["lockstep", "realtime"])
def rig_link(request):
    clock = request.param
    rig = f"rel_link_{clock}"
    with spawned_sim(rig, clock, effects={"v_max": 60.0}) as ep, \
            zenoh.open(zenoh_config(connect=(ep,))) as session:
        yield clock, rig, ep, session


def _view(session, rig) -> dict:
    st = control(session, rig, {"cmd": "status"}, 30.0)
    return {"setpoints": st["setpoints_received"], "k": st["k"], "state": st["state"]}


# ------------------------------------------------------------------ 1. stamped start
def test_start_at_a_stamped_time(rig_link, figures):
    """``start_at="+1.0"``: the rig holds the start pose until the stamped time, the
    sample applying setpoint 0 begins then (never before), and the clock estimate is
    consistent with the true offset, 0 on one machine."""
    clock, rig, _, session = rig_link
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    t_call = time.time_ns()
    rec = stream(res, model, rig, session=session, clock=clock, reset=True,
                 start_at="+1.0", timeout=10.0)
    rep = report(rec, res, model)
    assert rep["complete"] and rep["underruns"] == 0, rep["rig_reason"]
    start = rep["start"]
    at, began = start["at_ns"], start["started_ns"]
    assert at == pytest.approx(t_call + 1e9, abs=start["clock"]["uncertainty_s"] * 1e9 + 1e6)
    assert began >= at  # never early
    est = start["clock"]
    # the client and the rig share this machine's clock: the true offset is 0
    assert abs(est["offset_s"]) <= est["uncertainty_s"] + 1e-4
    assert est["round_trip_s"] > 0 and est["pings"] >= 4
    # the rig held the start pose before setpoint 0: the pipeline rows at rest
    s = rec.q_true[: rec.delay + 1][:, model.actuated]
    assert np.abs(s - res.q[0, model.actuated]).max() < 1e-6
    figures.record(SEC, f"stamped start ({clock}): setpoint 0's sample began after the "
                   f"stamped time by", start["error_s"] * 1e3, "ms", target=">= 0, never early")
    figures.record(SEC, f"stamped start ({clock}): clock offset estimate / round trip",
                   f"{est['offset_s'] * 1e6:+.1f} us / {est['round_trip_s'] * 1e6:.0f} us", "",
                   target="|offset| <= round trip / 2 (true offset 0)")


def test_start_in_the_past_is_refused(rig_link, figures):
    """A start time already past is refused by the client and by the rig itself (a start
    command sent directly), never shifted; the rig received nothing and stays ready."""
    clock, rig, _, session = rig_link
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    control(session, rig, {"cmd": "reset", "q0": res.q[0].tolist()}, 60.0)
    before = _view(session, rig)
    with pytest.raises(FlexinvError) as err:
        stream(res, model, rig, session=session, clock=clock, start_at=time.time() - 0.5)
    assert err.value.code == "invalid_task" and "in the past" in err.value.message
    with pytest.raises(FlexinvError) as err2:
        control(session, rig, {"cmd": "start", "delay": 8,
                               "start_at_ns": time.time_ns() - 10_000_000}, 10.0)
    assert err2.value.code == "invalid_task" and "in the past" in err2.value.message
    assert _view(session, rig) == before and before["state"] == "ready"
    figures.record(SEC, f"start in the past ({clock}): refused by client and rig", True, "",
                   target="refused, 0 setpoints, rig ready")


# ------------------------------------------------------------------ 2. stop
def _stop_checks(rec, model, stop: dict):
    """The stop, measured on the simulator's actuators: no jump, a coordinated deceleration
    within the limits, then rest; returns the figures."""
    act = model.actuated
    st = rec.status
    assert st["stop_k"] is not None and "stop requested" in st["reason"]
    assert st["state"] == "done"
    rows = np.flatnonzero(rec.k >= st["stop_k"])
    s = rec.q_true[rows][:, act]
    v = np.diff(s, axis=0) / TS
    speed = np.abs(v).max(axis=1)
    a = np.abs(np.diff(v, axis=0)).max(axis=1) / TS
    # the drives' command never jumped (a hold from anywhere but the command applied last
    # would: the old stop went back to the run's start pose)
    assert st["command_step_max"] <= POSITION_JUMP_TOL
    assert np.abs(np.diff(s, axis=0)).max() <= speed[0] * TS + 2e-6
    assert a.max() < 2.0 * HOLD_DECELERATION
    assert np.abs(rec.currents[rows]).max() <= model.limits["current"] + 1e-9
    assert speed[-20:].max() < 1e-2
    # the residual vibration, independently: the elastic coordinate after rest
    q_e = rec.q_true[rows][:, model.elastic[0]]
    i_rest = int(np.flatnonzero(rec.t[rows] >= stop["t_rest"])[0])
    assert stop["peak_deflection"] == pytest.approx(np.abs(q_e[i_rest:]).max(), rel=1e-9)
    return {"speed": float(speed[0]), "decel": float(a.max()),
            "peak": stop["peak_deflection"], "decay": stop.get("decay_rate"),
            "f": stop.get("frequency")}


class GatedController(FeedforwardController):
    """Feedforward that waits before setpoint ``at`` until ``release`` is set (a rig
    client busy elsewhere; the lockstep rig waits for it)."""

    def __init__(self, at: int):
        self.at, self.reached, self.release = at, threading.Event(), threading.Event()

    def setpoint(self, k: int):
        if k == self.at:
            self.reached.set()
            self.release.wait(60.0)
        return super().setpoint(k)


def _stream_in_thread(out: dict, *args, **kwargs) -> threading.Thread:
    def run():
        try:
            out["rec"] = stream(*args, **kwargs)
        except FlexinvError as exc:  # reported by the test
            out["error"] = exc

    worker = threading.Thread(target=run)
    worker.start()
    return worker


def _reached(session, rig: str, k: int, worker: threading.Thread, out: dict) -> bool:
    """Whether the streamed run reached sample ``k``; False when it ended before in a
    lost stream (a loaded machine starved the realtime client: the scenario did not
    happen, and the caller tries again)."""
    try:
        _wait_for_sample(session, rig, k, worker.is_alive)
        return True
    except AssertionError:
        worker.join(timeout=120)
        rec = out.get("rec")
        if rec is None or not ("lost" in rec.status["reason"]
                               or "resumed too far" in rec.status["reason"]):
            raise
        return False


def _wait_for_sample(session, rig: str, k: int, alive) -> None:
    """Until the rig runs and has reached sample ``k`` (not the previous run's count)."""
    t_end = time.monotonic() + 120.0
    while True:
        st = control(session, rig, {"cmd": "status"}, 30.0)
        if st["state"] == "running" and st["k"] >= k:
            return
        assert time.monotonic() < t_end and alive(), "the run never reached the sample"
        time.sleep(0.002)


def test_stop_decelerates_within_the_limits_and_reports_the_residual_vibration(rig_link,
                                                                                 figures):
    """``stop_rig`` (what ``flexinv rig stop`` runs) near the peak speed of a stream: the
    rig decelerates along the hold's coordinated stop from the command it applies, within
    the limits, and the residual vibration is reported (peak deflection, decay)."""
    clock, rig, ep, session = rig_link
    st = solved("exact", None)  # motion 1.0 .. 1.5 s
    res, model = st.result, st.model
    out: dict = {}
    # lockstep steps as fast as its setpoints come: a controller that waits at 1.25 s
    # until the stop is sent holds the rig at speed there, whatever the machine's load
    gate = GatedController(int(1.25 / TS)) if clock == "lockstep" else None
    for _ in range(3):
        worker = _stream_in_thread(out, res, model, rig, gate, session=session, clock=clock,
                                   reset=True, timeout=20.0)
        if gate is not None:
            assert gate.reached.wait(120.0), "the stream never reached the gate"
            break
        if _reached(session, rig, int(1.1 / TS), worker, out):
            break
    doc = stop_rig(rig, session=session, timeout=10.0)
    if gate is not None:
        gate.release.set()
    worker.join(timeout=120)
    assert "error" not in out, out.get("error")
    rec = out["rec"]
    assert doc["stopped"] and doc["stop"]["signal"] == "tip deflection"
    rep = report(rec, res, model)
    assert not rep["complete"] and rep["stop"] is not None
    # the stop's own report and the stream's agree (the same measurements)
    assert doc["stop"]["peak_deflection"] == pytest.approx(rep["stop"]["peak_deflection"],
                                                           rel=1e-9)
    f = _stop_checks(rec, model, rep["stop"])
    assert f["speed"] > 0.3  # it was moving
    figures.record(SEC, f"stop at speed ({clock}): speed at the stop / peak deceleration",
                   f"{f['speed']:.3f} m/s / {f['decel']:.1f} m/s^2", "",
                   target=f"< {2 * HOLD_DECELERATION:g} m/s^2, command step <= "
                          f"{POSITION_JUMP_TOL * 1e3:g} mm")
    figures.record(SEC, f"stop at speed ({clock}): residual vibration, peak tip "
                   f"deflection after rest", f["peak"] * 1e3, "mm")
    if f["decay"] is not None:
        figures.record(SEC, f"stop at speed ({clock}): residual vibration, frequency / "
                       f"decay rate", f"{f['f']:.3f} Hz / {f['decay']:.3f} 1/s", "")


def test_flexinv_rig_stop_command(rig_link, figures):
    """``flexinv rig stop --rig NAME`` (its own process) during a long run: exit 0, the
    JSON report with the residual vibration; the streaming client's run ends in the stop;
    on a rig that is not running it stops nothing."""
    clock, rig, ep, session = rig_link
    if clock == "realtime":
        pytest.skip(REALTIME_CLI)
    st = solved("exact", SHORT)
    long = padded(st.result, 10.0 if clock == "realtime" else 80.0)
    cmd = [sys.executable, "-m", "flexinv.client.cli", "rig", "stop", "--rig", rig,
           "--zenoh-connect", ep, "--timeout", "10", "--observe", "0.5"]
    for _ in range(3):
        out: dict = {}
        worker = _stream_in_thread(out, long, st.model, rig, session=session, clock=clock,
                                   reset=True, timeout=20.0)
        if not _reached(session, rig, int(1.0 / TS), worker, out):
            continue
        cli = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        worker.join(timeout=120)
        assert cli.returncode == 0, cli.stderr[-2000:]
        doc = json.loads(cli.stdout)
        if doc["stopped"] or "lost" not in doc["rig_reason"]:
            break
        # the scenario did not happen: on a loaded machine the realtime stream was lost
        # (the rig held on its own) before the stop command came
    assert doc["stopped"] and doc["rig_state"] == "done", doc
    assert doc["stop"]["peak_deflection"] is not None
    assert "stop requested" in out["rec"].status["reason"]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and not json.loads(again.stdout)["stopped"]
    figures.record(SEC, f"flexinv rig stop ({clock}): exit code, rig state", f"0, "
                   f"{doc['rig_state']}", "", target="0, done (the stream's run stopped)")


def test_ctrl_c_on_flexinv_rig_stops_the_rig_and_writes_the_report(rig_link, tmp_path,
                                                                   figures):
    """SIGINT to a streaming ``flexinv rig``: the rig stops (coordinated), the report is
    written with the residual vibration, exit code 130."""
    clock, rig, ep, session = rig_link
    if clock == "realtime":
        pytest.skip(REALTIME_CLI)
    st = solved("exact", SHORT)
    long = padded(st.result, 10.0 if clock == "realtime" else 80.0)
    path = tmp_path / "long.json"
    path.write_text(json.dumps(encode_result(long, line_task("exact", SHORT), st.id)))
    out = tmp_path / "report.json"
    cli = subprocess.Popen(
        [sys.executable, "-m", "flexinv.client.cli", "rig", str(path), "--rig", rig,
         "--zenoh-connect", ep, "--reset", "--clock", clock, "--timeout", "10", "--report",
         str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_sample(session, rig, int(1.0 / TS), lambda: cli.poll() is None)
        cli.send_signal(signal.SIGINT)
        _, err = cli.communicate(timeout=60)
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.wait(timeout=10)
    assert cli.returncode == 130, (cli.returncode, err[-2000:])
    rep = json.loads(out.read_text())
    assert rep["interrupted"] and "client interrupted" in rep["rig_reason"]
    assert rep["rig_state"] == "done" and not rep["complete"]
    assert rep["stop"]["peak_deflection"] is not None
    after = control(session, rig, {"cmd": "status"}, 30.0)
    assert after["command_step_max"] <= POSITION_JUMP_TOL
    figures.record(SEC, f"Ctrl-C on flexinv rig ({clock}): exit code, rig reason",
                   f"{cli.returncode}, {rep['rig_reason']}", "",
                   target="130, the rig stopped, the report written")


# ------------------------------------------------------------------ 3. tolerances
def test_actuator_tolerance_holds_the_rig_and_names_time_signal_value(figures):
    """48 V (the drives saturate, following errors up to 3.8 mm): ``actuator=1e-3`` holds
    the rig at the first sample past 1 mm, the report names the time, the signal and the
    value, which the record confirms; the default (10 mm) lets the same run complete."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    rig = "rel_tol"
    with spawned_sim(rig, "lockstep", effects={"v_max": 48.0}) as ep, \
            zenoh.open(zenoh_config(connect=(ep,))) as s:
        rec = stream(res, model, rig, session=s, reset=True,
                     tolerances=Tolerances.parse("actuator=1e-3"))
        rec_default = stream(res, model, rig, session=s, reset=True)
    rep = report(rec, res, model)
    ab = rep["abort"]
    assert ab["signal"] == "actuator" and ab["value"] > 1e-3 and ab["limit"] == 1e-3
    assert f"{ab['t']:.4f}" in rep["rig_reason"] and "tolerance exceeded" in rep["rig_reason"]
    assert rep["rig_state"] == "done" and not rep["complete"]
    # independently, from the record: the first row whose encoder is 1 mm off its setpoint
    j = np.arange(res.t.size)
    m = j + rec.delay
    ok = m < rec.k.size
    err = np.abs(rec.encoders[m[ok]] - res.q[j[ok]][:, model.actuated]).max(axis=1)
    first = int(np.flatnonzero(err > 1e-3)[0])
    assert rec.t[m[first]] == pytest.approx(ab["t"], abs=1e-9)
    assert err[first] == pytest.approx(ab["value"], rel=1e-9)
    assert rec.setpoint_k.max() == first - 1  # the offending setpoint never applied
    rep_d = report(rec_default, res, model)
    assert rep_d["complete"] and rep_d["abort"] is None
    assert max(rep_d["actuators"]["encoder_e_max"]) < DEFAULT_ACTUATOR_TOLERANCE
    figures.record(SEC, "actuator=1e-3 at 48 V: hold at t, value", f"{ab['t']:.4f} s, "
                   f"{ab['value'] * 1e3:.3f} mm", "", target="the first sample past 1 mm")
    figures.record(SEC, "default actuator tolerance vs the 48 V run's largest following error",
                   f"{DEFAULT_ACTUATOR_TOLERANCE * 1e3:g} mm vs "
                   f"{max(rep_d['actuators']['encoder_e_max']) * 1e3:.2f} mm", "")


def test_default_tolerance_holds_a_jammed_axis(figures):
    """A jammed axis (300 N of Coulomb friction on each slider: more than the drives' 6 A
    can push) under the reference line: the setpoints are sound, the plant cannot follow;
    the default following-error tolerance holds the rig just past 10 mm, and it comes to
    rest inside the stroke."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    rig = PlantRig(model, PlantEffects(v_max=60.0, Fc=300.0))
    rig.reset(res.q[0], model)
    rec = run_loop(rig, FeedforwardController(), model, res, delay=8, name="in-process")
    fault = rec.status["fault"]
    assert rec.status["state"] == "done"
    assert fault["check"] == "tolerance" and fault["signal"] == "actuator"
    assert DEFAULT_ACTUATOR_TOLERANCE < fault["value"] < DEFAULT_ACTUATOR_TOLERANCE + 1e-3
    # independently: the encoder against the setpoint it was following, at that time
    m = int(np.flatnonzero(rec.t >= fault["t"] - 1e-12)[0])
    j = m - rec.delay
    err = np.abs(rec.encoders[m] - res.q[j, model.actuated]).max()
    assert err == pytest.approx(fault["value"], rel=1e-9)
    s = rec.q_true[:, model.actuated]
    lo, hi = model.limits["stroke"]
    assert s.min() >= lo and s.max() <= hi
    figures.record(SEC, "jammed axis (300 N friction), default tolerance: held at following "
                   "error", fault["value"] * 1e3, "mm",
                   target=f"just past {DEFAULT_ACTUATOR_TOLERANCE * 1e3:g} mm")


def test_end_effector_tolerance_stops_a_feedback_run(figures):
    """LQR on the UKF estimate (60 V) with a 0.4 kg payload: ``end_effector=1e-3`` stops
    the rig at the first estimate past 1 mm; the report names time, signal and value; the
    client sent nothing after it."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    rig = PlantRig(model, PlantEffects(payload=0.4, v_max=60.0))
    rig.reset(res.q[0], model)
    rec = run_loop(rig, make_controller("lqr"), model, res, delay=0, name="in-process",
                   tolerances=Tolerances(end_effector=1e-3))
    rep = report(rec, res, model)
    ab = rep["abort"]
    assert ab is not None and ab["signal"] == "end_effector" and ab["value"] > 1e-3
    assert rec.status["reason"] == ab["message"] and rec.status["stop_k"] is not None
    # the setpoint computed from the offending estimate was never sent nor applied
    assert rec.setpoint_k.max() == ab["setpoint"] - 1
    # the default (20 mm) lets the same run complete
    rig.reset(res.q[0], model)
    rep_d = report(run_loop(rig, make_controller("lqr"), model, res, delay=0), res, model)
    assert rep_d["complete"] and rep_d["e_max"] < DEFAULT_END_EFFECTOR_TOLERANCE
    figures.record(SEC, "end_effector=1e-3, LQR, 0.4 kg (60 V): stopped at t, value",
                   f"{ab['t']:.4f} s, {ab['value'] * 1e3:.3f} mm", "",
                   target="the first estimate past 1 mm")


class _FirstMeasurementLost(PlantRig):
    """The in-process rig behind a link that loses the run's first measurement (sent when
    the run starts, before any setpoint)."""

    def receive(self, timeout: float = 0.0):
        return [m for m in super().receive(timeout) if m.k != 0]


def test_a_lost_first_measurement_is_a_lost_row_of_sample_0():
    """The link loses measurement 0: the record still begins at sample 0, that row counted
    lost (k -1, NaN), every other row the same sample as in the run without the loss, and
    the report's errors (from sample d on) are that run's."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model

    def run(rig_class):
        rig = rig_class(model, PlantEffects(v_max=60.0), seed=3)
        rig.reset(res.q[0], model)
        return run_loop(rig, FeedforwardController(), model, res, delay=8)

    full, lossy = run(PlantRig), run(_FirstMeasurementLost)
    assert full.lost == 0 and full.k[0] == 0
    assert lossy.lost == 1 and lossy.k[0] == -1 and np.isnan(lossy.encoders[0]).all()
    assert np.array_equal(lossy.k[1:], full.k[1:])
    assert np.array_equal(lossy.encoders[1:], full.encoders[1:])
    rep, rep_full = report(lossy, res, model), report(full, res, model)
    assert rep["complete"] and rep["measurements_lost"] == 1
    assert rep["e_max"] == rep_full["e_max"] and rep["e_rms"] == rep_full["e_rms"]


# ------------------------------------------------------------------ 4. a lossy link
#: case -> faults (each direction, per message)
LINK_CASES = {
    "loss_0.1%": LinkFaults(drop=0.001, seed=1),
    "loss_1%": LinkFaults(drop=0.01, seed=2),
    "loss_5%": LinkFaults(drop=0.05, seed=3),
    "jitter_10ms": LinkFaults(jitter=0.01, seed=4),
    "reorder_1%": LinkFaults(reorder=0.01, seed=5),
    "duplicate_1%": LinkFaults(duplicate=0.01, seed=6),
}
CI_CASES = ("loss_5%", "jitter_10ms", "reorder_1%")


def _lossy(case: str, clock: str, rig: str, ep: str, res, model):
    faults = LINK_CASES[case]
    with spawned_relay(rig, ep, faults) as relay_ep, \
            zenoh.open(zenoh_config(connect=(relay_ep,))) as s:
        rec = stream(res, model, rig, session=s, clock=clock, reset=True, timeout=10.0)
        stats = relay_stats(s, rig)
    return rec, stats


def test_the_relay_injects_its_faults_as_seeded():
    """The relay's faulty link, alone (the real class, its delivery thread): the rates of
    drop, duplicate and reorder match their probabilities (4 sigma), the jitter delays
    without reordering, and one seed gives one sequence of faults."""
    n = 4000

    def run(faults):
        got: list[bytes] = []
        link = FaultyLink(faults, got.append, 1)
        try:
            for i in range(n):
                link.push(i.to_bytes(4, "little"))
            t_end = time.monotonic() + 30.0
            while link.counts["delivered"] < (link.counts["in"] - link.counts["dropped"]
                                              + link.counts["duplicated"]):
                assert time.monotonic() < t_end
                time.sleep(0.01)
        finally:
            link.close()
        return [int.from_bytes(b, "little") for b in got], dict(link.counts)

    def within(count, p):
        return abs(count - p * n) <= 4 * np.sqrt(n * p * (1 - p)) + 1

    seq, c = run(LinkFaults(drop=0.05, seed=3))
    assert within(c["dropped"], 0.05) and len(seq) == n - c["dropped"]
    assert seq == sorted(seq)  # loss alone keeps the order
    assert run(LinkFaults(drop=0.05, seed=3))[0] == seq  # seeded
    assert run(LinkFaults(drop=0.05, seed=4))[0] != seq
    seq, c = run(LinkFaults(duplicate=0.01, seed=5))
    assert within(c["duplicated"], 0.01) and len(seq) == n + c["duplicated"]
    assert len(set(seq)) == n
    seq, c = run(LinkFaults(reorder=0.01, seed=6))
    out_of_order = sum(a > b for a, b in zip(seq, seq[1:], strict=False))
    assert within(c["reordered"], 0.01) and out_of_order == c["reordered"]
    assert sorted(seq) == list(range(n))
    seq, c = run(LinkFaults(jitter=0.002, delay=0.001, seed=7))
    assert seq == list(range(n)) and c["dropped"] == c["duplicated"] == 0


@pytest.mark.parametrize("case", list(LINK_CASES))
def test_lossy_link_continues_within_tolerance_or_holds(case, rig_link, figures, scale):
    """Through the relay: the run either completes within the tolerance, or the rig holds;
    never a fault, never a jump of the drives' command, never a hang."""
    clock, rig, ep, _ = rig_link
    if scale == "ci" and case not in CI_CASES:
        pytest.skip("full scale only")
    st = solved("exact", SHORT if scale == "ci" else None)
    res = st.result if scale == "ci" else padded(st.result, 8.0)
    rec, stats = _lossy(case, clock, rig, ep, res, st.model)
    rep = report(rec, res, st.model)
    status = rec.status
    why = (status["state"], status["reason"], status["command_step_max"], rep["e_max"],
           rep["underruns"], stats)
    held = status["state"] == "done" and status["reason"] != "stream complete"
    assert status["state"] == "done", why  # never a fault
    assert rep["complete"] or held, why
    if rep["complete"]:
        assert rep["e_max"] < DEFAULT_END_EFFECTOR_TOLERANCE and rep["abort"] is None, why
    else:
        assert "lost" in status["reason"] or "resumed too far" in status["reason"], why
    assert status["command_step_max"] <= POSITION_JUMP_TOL, why
    hit = {d: stats[d]["dropped"] + stats[d]["reordered"] + stats[d]["duplicated"]
           for d in ("setpoint", "measurement")}
    if case == "loss_5%":  # the faults did happen (about 5 % of some hundred messages)
        assert stats["setpoint"]["dropped"] + stats["measurement"]["dropped"] > 0, stats
    name = f"{case} ({clock})"
    figures.record(SEC, f"lossy link {name}: outcome",
                   "complete" if rep["complete"] else f"hold: {status['reason']}", "",
                   target="complete within tolerance, or a hold")
    figures.record(SEC, f"lossy link {name}: underruns / holds / missed deadlines",
                   f"{rep['underruns']} / {int(held)} / {rep['missed_deadlines']}", "")
    figures.record(SEC, f"lossy link {name}: largest command step the drives saw",
                   status["command_step_max"] * 1e3, "mm",
                   target=f"<= {POSITION_JUMP_TOL * 1e3:g} mm (no jump)")
    figures.record(SEC, f"lossy link {name}: e_max", rep["e_max"] * 1e3, "mm")
    figures.record(SEC, f"lossy link {name}: messages faulted setpoint / measurement "
                   f"(of sent)", f"{hit['setpoint']} of {stats['setpoint']['in']} / "
                   f"{hit['measurement']} of {stats['measurement']['in']}", "")
