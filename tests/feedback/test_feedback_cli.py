"""``flexinv rig --controller lqr|fl --integrate ...``: the setpoint integration of the
feedback controllers chosen from the command line, on a real ``flexinv sim`` (lockstep)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from flexinv.client.feedback import FeedbackOptions, LQRController
from flexinv.client.rig_loop import simulate
from flexinv.solvers.tasks import solve_task

CLI = [sys.executable, "-m", "flexinv.client.cli", "-q"]
#: the two-link arm's line (a document model: shoulder and elbow, forearm with 2 modes)
ARM_TASK = {"schema": "flexinv.task/1", "model": {"name": "two_link_arm"}, "method": "exact",
            "trajectory": {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06],
                           "t_start": 0.1, "duration": 0.3},
            "horizon": "auto", "sample_time": 0.0005}


def test_integrate_needs_a_feedback_controller(tmp_path):
    """``--integrate`` with the feedforward controller is refused (exit 2), naming the
    option, before any rig is spawned."""
    res = tmp_path / "res.json"
    res.write_text("{}")
    p = subprocess.run(CLI + ["rig", str(res), "--sim", "lockstep", "--integrate",
                              "feedforward"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "--integrate" in p.stderr and "--controller" in p.stderr


@pytest.mark.slow
def test_the_arms_lqr_through_the_current_alone_from_the_command_line(tmp_path):
    """The arm with the rig's default effects: ``flexinv rig --controller lqr --integrate
    feedforward`` runs to the end and equals the in-process run of the same controller to
    1e-9; it takes up most of the error the feedforward leaves."""
    st = solve_task(ARM_TASK)
    ff = simulate(st, seed=1)
    lqr = simulate(st, seed=1, controller=LQRController(
        options=FeedbackOptions(integrate="feedforward")))
    assert lqr["complete"] and lqr["e_max"] < 0.25 * ff["e_max"]

    (tmp_path / "task.json").write_text(json.dumps(ARM_TASK))
    res, out = tmp_path / "res.json", tmp_path / "rep.json"
    subprocess.run(CLI + ["solve", str(tmp_path / "task.json"), "-o", str(res)], check=True,
                   timeout=300)
    subprocess.run(CLI + ["rig", str(res), "--rig", "t_integrate_cli", "--sim", "lockstep",
                          "--seed", "1", "--controller", "lqr", "--integrate", "feedforward",
                          "--report", str(out)], check=True, timeout=600)
    rep = json.loads(out.read_text())
    assert rep["complete"] and rep["rig_state"] == "done"
    assert rep["e_max"] == pytest.approx(lqr["e_max"], rel=1e-9)
