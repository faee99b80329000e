"""End to end over Zenoh on loopback: ``flexinv sim`` as a subprocess, the rig client, the
report, the safe hold on a lost stream, the pre-stream checks and the Fig. 5 comparison."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from plant_helpers import SHORT, solved

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments import run_fig5
from flexinv.client.rig_checks import check_result
from flexinv.client.rig_report import plot_run, report
from flexinv.client.rig_stream import control, spawned_sim, stream
from flexinv.schemas.errors import FlexinvError
from flexinv.zenoh_config import zenoh_config


@pytest.fixture(scope="module")
def rig_session():
    with spawned_sim("t_lock", "lockstep", effects={"v_max": 60.0}) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            yield session


@pytest.fixture(scope="module")
def rt_session():
    with spawned_sim("t_rt", "realtime", effects={"v_max": 60.0}) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            yield session


def test_lockstep_stream_report_and_plots(rig_session, robot, tmp_path):
    st = solved("exact")
    rec = stream(st.result, st.model, "t_lock", session=rig_session, reset=True, seed=1)
    rep = report(rec, st.result, st.model)
    assert rep["complete"] and rep["underruns"] == 0 and rep["rig_state"] == "done"
    assert rep["e_max"] < 0.5e-3
    assert max(rep["actuators"]["e_max"]) < 0.2e-3
    assert rep["timing"]["round_trip_us"]["p50"] is not None
    json.dumps(rep)
    paths = plot_run(rec, st.result, tmp_path, st.model)
    assert {p.name for p in paths} >= {"path.png", "y.png", "error.png", "currents.png",
                                       "deflection.png"}


def test_lost_stream_decelerates_to_a_counted_safe_hold(rig_session, robot):
    st = solved("rigid")
    rec = stream(st.result, st.model, "t_lock", session=rig_session, reset=True,
                 stop_after=int(0.5 / 5e-4), timeout=5.0)  # stop mid-motion (t = 1.35 s)
    assert rec.underruns >= 1
    assert rec.status["state"] == "done" and "lost" in rec.status["reason"]
    v_end = (rec.q_true[-1] - rec.q_true[-2])[robot.actuated] / 5e-4
    assert np.abs(v_end).max() < 1e-2  # at rest (within the friction creep)


def test_start_pose_mismatch_is_refused(rig_session, robot):
    st = solved("exact")
    q_other = robot.ik_guess(np.array([0.05, -0.5]))
    control(rig_session, "t_lock", {"cmd": "reset", "q0": q_other.tolist()})
    with pytest.raises(FlexinvError) as err:
        stream(st.result, st.model, "t_lock", session=rig_session, reset=False)
    assert err.value.code == "invalid_task" and "start" in err.value.message


def test_limit_violations_are_refused_before_streaming(robot):
    res = solved("exact").result
    bad = dataclasses.replace(res, u=res.u * 10.0)
    with pytest.raises(FlexinvError) as err:
        check_result(bad, robot)
    assert err.value.code == "limit_exceeded"
    q = res.q.copy()
    q[:, robot.actuated[0]] += 0.9  # beyond the stroke
    with pytest.raises(FlexinvError) as err:
        check_result(dataclasses.replace(res, q=q), robot)
    assert err.value.code == "limit_exceeded"
    q = res.q.copy()
    q[100:, robot.actuated[1]] += 0.01  # a jump
    with pytest.raises(FlexinvError) as err:
        check_result(dataclasses.replace(res, q=q), robot)
    assert err.value.code == "invalid_task"


def test_fig5_comparison_short_horizon():
    out = run_fig5(seeds=(0,), horizon=SHORT, effects={"v_max": 60.0})
    t = out["table"]
    assert t["exact"]["e_max"] < 0.5e-3
    assert t["redefined"]["e_max"] < t["rigid"]["e_max"]
    assert out["ratio_rigid_exact"] > 20
    assert "| exact |" in out["markdown"]


ROBOT_NAME = "flexible_parallel_robot"
#: the plant-only effects off (no friction, ideal drives, no noise): the simulated rig's
#: default effects are sized for the reference rig's sliders, not for a document's robot
IDEAL = {"friction": False, "electrics": False, "encoder_resolution": 0.0,
         "curvature_noise": 0.0, "current_noise": 0.0}


def _arm_solved():
    """The exact line of the shipped two-link arm (2 polynomial modes) under another name,
    its model document inline in the task."""
    from importlib import resources

    from flexinv.solvers.tasks import solve_task

    doc = json.loads(resources.files("flexinv.solvers").joinpath(
        "models", "two_link_arm.json").read_text(encoding="utf-8"))
    doc["name"] = "my_arm"
    st = solve_task({"schema": "flexinv.task/1", "model": {"document": doc},
                     "method": "exact",
                     "trajectory": {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06],
                                    "t_start": 0.1, "duration": 0.3},
                     "horizon": "auto", "sample_time": 0.0005})
    assert st.result.success and st.model.task_model()["document"] == doc
    return st


def test_the_rig_builds_its_plant_from_an_inline_model_document():
    """A reset carrying the task's model with its document inline (what ZenohRig sends,
    Model.task_model) gives the sequencer a plant of that document, with one curvature
    noise per strain gauge although the forearm has 2 modes."""
    from flexinv.plant_sim.effects import PlantEffects
    from flexinv.plant_sim.sequencer import Sequencer

    st = _arm_solved()
    seq = Sequencer("t_seq", "lockstep", ROBOT_NAME, PlantEffects(**IDEAL), 0, 8,
                    lambda m: None, lambda: None)
    seq.reset(st.result.q[0], st.model.task_model(), seed=1)
    nominal = seq.plant.nominal
    assert nominal.name == "my_arm" and nominal.q_names == st.model.q_names
    assert nominal.parameters == st.model.parameters
    sample = seq.plant.sample
    assert np.allclose(sample.q_true, st.result.q[0], atol=1e-9)
    assert sample.curvatures.shape == (1,)  # one strain gauge


@pytest.mark.slow
def test_a_result_on_an_inline_model_document_runs_on_the_rig():
    """The rig is sent the task's model as the task has it: a model document inline, which
    the simulated rig builds its plant from (it once got the name alone, and refused it as
    unknown), and the forearm's tip tracks the line."""
    st = _arm_solved()
    with spawned_sim("t_doc", "lockstep", effects=IDEAL) as ep:  # started on the robot
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            rec = stream(st.result, st.model, "t_doc", session=session, reset=True, seed=1)
    rep = report(rec, st.result, st.model)
    assert rec.status["model"] == "my_arm"
    assert rep["complete"] and rep["rig_state"] == "done" and rep["underruns"] == 0
    assert rep["e_max"] < 0.5e-3  # the flexible forearm's tip tracks the line


def _arm_folder(tmp_path):
    """models/my_arm.json (the shipped two-link arm under another name) and a task naming
    it, task.json, in tmp_path."""
    from importlib import resources

    doc = json.loads(resources.files("flexinv.solvers").joinpath(
        "models", "two_link_arm.json").read_text(encoding="utf-8"))
    doc["name"] = "my_arm"
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "my_arm.json").write_text(json.dumps(doc))
    task = {"schema": "flexinv.task/1", "model": {"name": "my_arm"}, "method": "exact",
            "trajectory": {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06],
                           "t_start": 0.1, "duration": 0.3},
            "horizon": "auto", "sample_time": 0.0005}
    (tmp_path / "task.json").write_text(json.dumps(task))
    return tmp_path / "models", task


@pytest.mark.slow
def test_cli_rig_and_learn_take_a_served_document_or_a_model_file(tmp_path):
    """``flexinv rig --models DIR`` runs a result whose task names a served document (the
    rig is sent the document); ``flexinv learn`` reads a task's model file relative to the
    task file, from another working directory."""
    models, task = _arm_folder(tmp_path)
    cli = [sys.executable, "-m", "flexinv.client.cli", "-q"]
    effects = [a for k, v in IDEAL.items() for a in ("--effect", f"{k}={str(v).lower()}")]
    res, rep = tmp_path / "res.json", tmp_path / "rep.json"
    subprocess.run(cli + ["solve", str(tmp_path / "task.json"), "--models", str(models), "-o",
                          str(res)], check=True, timeout=300)
    subprocess.run(cli + ["rig", str(res), "--models", str(models), "--rig", "t_arm", "--sim",
                          "lockstep", *effects, "--report", str(rep)], check=True, timeout=300)
    report_doc = json.loads(rep.read_text())
    assert report_doc["complete"] and report_doc["e_max"] < 0.5e-3
    filed = dict(task, model={"file": "models/my_arm.json"})
    (tmp_path / "filed.json").write_text(json.dumps(filed))
    learned = tmp_path / "learn.json"
    subprocess.run(cli + ["learn", str(tmp_path / "filed.json"), "--iterations", "1",
                          *effects, "--report", str(learned)], check=True, timeout=300,
                   cwd=str(tmp_path / "models"))
    out = json.loads(learned.read_text())
    assert out["iterations"][0]["e_max"] < 0.5e-3 and len(out["iterations"]) == 2


def test_cli_rig_with_spawned_sim(tmp_path):
    res_path, rep_path = tmp_path / "res.json", tmp_path / "rep.json"
    task = tmp_path / "task.json"
    from flexinv.client.experiments import line_task

    task.write_text(json.dumps(line_task("exact", SHORT)))
    cli = [sys.executable, "-m", "flexinv.client.cli", "-q"]
    subprocess.run(cli + ["solve", str(task), "-o", str(res_path)], check=True, timeout=300)
    subprocess.run(cli + ["rig", str(res_path), "--rig", "t_cli", "--sim", "lockstep",
                          "--seed", "2", "--effect", "v_max=60", "--report", str(rep_path),
                          "--plot", str(tmp_path / "plots")], check=True, timeout=300)
    rep = json.loads(rep_path.read_text())
    assert rep["e_max"] < 0.5e-3 and rep["seed"] == 2
    assert (tmp_path / "plots" / "path.png").exists()


def test_realtime_clock_delivers_every_sample_in_batches(rt_session, robot):
    """The realtime node publishes ``realtime_batch`` (8) consecutive records per message;
    the client still gets every sample once, in order, and the run tracks as in lockstep."""
    from flexinv.schemas.samples import decode_measurements

    st = solved("exact")
    sizes: list[int] = []
    sub = rt_session.declare_subscriber(
        "rig/t_rt/measurement",
        lambda smp: sizes.append(len(decode_measurements(smp.payload.to_bytes()))))
    try:
        rec = stream(st.result, st.model, "t_rt", session=rt_session, clock="realtime",
                     reset=True, timeout=20.0)
    finally:
        sub.undeclare()
    rep = report(rec, st.result, st.model)
    assert rep["complete"] and rep["rig_state"] == "done"
    assert np.array_equal(rec.k, np.arange(rec.k[0], rec.k[0] + rec.k.size))
    assert sum(sizes) >= rec.k.size - 1  # this subscriber joined after measurement 0
    assert max(sizes) == 8 and np.median(sizes) == 8
    assert rep["e_max"] < 0.5e-3


class LateFirstBatch(FeedforwardController):
    """Feedforward whose first setpoints leave 0.2 s after the start: 50 times the
    pipeline delay of 8 samples (4 ms), a client busy elsewhere when the run begins."""

    def setpoint(self, k: int):
        if k == 0:
            time.sleep(0.2)  # the late client under test
        return super().setpoint(k)


def _fifo_permitted() -> bool:
    """Whether this machine lets a process put a thread under SCHED_FIFO."""
    permitted: list[bool] = []

    def probe() -> None:  # a thread of its own: the policy ends with it
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            permitted.append(True)
        except OSError:
            permitted.append(False)

    thread = threading.Thread(target=probe)
    thread.start()
    thread.join()
    return permitted[0]


def test_realtime_clock_starts_with_the_first_setpoint(rt_session, robot):
    """The realtime clock's trigger is setpoint 0: a late first batch costs no underrun,
    the rig does not step while it waits, and its clock thread ran SCHED_FIFO where the
    machine permits it."""
    st = solved("exact")
    n = st.result.t.size
    rec = stream(st.result, st.model, "t_rt", LateFirstBatch(), session=rt_session,
                 clock="realtime", reset=True, timeout=20.0)
    rep = report(rec, st.result, st.model)
    assert rep["complete"] and rec.underruns == 0
    # measurement 0 at the start, then one per setpoint and the d samples of the pipeline
    assert rec.k[0] == 0 and rec.k[-1] == n + rec.delay
    assert rep["e_max"] < 0.5e-3
    expected = "SCHED_FIFO 50" if _fifo_permitted() else "normal"
    assert rec.status["timing"]["scheduling"] == expected


def test_realtime_start_without_setpoints_is_a_lost_stream(rt_session, robot):
    st = solved("exact")
    q0 = st.result.q[0]
    control(rt_session, "t_rt", {"cmd": "reset", "q0": q0.tolist()})
    control(rt_session, "t_rt", {"cmd": "start", "delay": 8, "stream_timeout": 0.3})
    t_end = time.monotonic() + 10.0
    while (status := control(rt_session, "t_rt", {"cmd": "status"}))["state"] != "done":
        assert time.monotonic() < t_end, status
        time.sleep(0.05)
    assert status["reason"] == "setpoint stream lost" and status["underruns"] == 1
    # the rig rested at the reset pose all along: the hold of a rig at rest moves nothing
    assert np.abs(np.asarray(status["pose"]["q"]) - q0).max() < 1e-6


def test_realtime_options_are_validated():
    from flexinv.plant_sim.node import NodeConfig

    for bad in (0, 65):
        with pytest.raises(ValueError, match="realtime_batch"):
            NodeConfig(realtime_batch=bad)
    for bad in (-1, 100):
        with pytest.raises(ValueError, match="rt_priority"):
            NodeConfig(rt_priority=bad)
    for flag, value, message in (("--realtime-batch", "0", "realtime_batch = 0"),
                                 ("--rt-priority", "100", "rt_priority = 100")):
        proc = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "sim", flag,
                               value], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr


COLUMNS = ("k", "setpoint_k", "state", "flags", "t", "encoders", "curvatures", "currents",
           "r_true", "q_true", "voltage")


@pytest.mark.parametrize("controller, delay", [("ff", 8), ("lqr", 0)])
def test_in_process_and_zenoh_loops_give_the_same_measurements(rig_session, controller,
                                                               delay):
    """The same result, controller, plant and seed through the one loop: in process
    (PlantRig) and over Zenoh to the ``flexinv sim`` node (lockstep). Bit for bit: both run
    the same sequencer on the same compiled plant, the binary layout carries float64
    exactly, and in lockstep the plant steps on the same setpoints whatever the timing."""
    from flexinv.client.feedback import make_controller
    from flexinv.client.rig_loop import PlantRig, run_loop, simulate
    from flexinv.plant_sim.effects import PlantEffects

    st = solved("exact")
    rec_z = stream(st.result, st.model, "t_lock", make_controller(controller),
                   session=rig_session, reset=True, seed=3, delay=delay)
    rig = PlantRig(st.model, PlantEffects(v_max=60.0), seed=3)
    rig.reset(st.result.q[0], st.model, seed=3)
    rec_p = run_loop(rig, make_controller(controller), st.model, st.result, delay=delay)
    assert rec_z.status["reason"] == rec_p.status["reason"] == "stream complete"
    for name in COLUMNS:
        np.testing.assert_array_equal(getattr(rec_p, name), getattr(rec_z, name), name)
    for name in ("position", "velocity", "current"):
        np.testing.assert_array_equal(rec_p.setpoints[name], rec_z.setpoints[name], name)
    rep = report(rec_z, st.result, st.model)
    sim = simulate(st, plant={"v_max": 60.0}, controller=controller, seed=3, delay=delay)
    assert (sim["e_rms"], sim["e_max"]) == (rep["e_rms"], rep["e_max"])
    assert sim["complete"] and sim["fault"] is None
