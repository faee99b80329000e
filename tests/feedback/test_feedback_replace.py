"""Replacing the running result under a feedback controller (LQR, FL) on the in-process
rig: the request arrives while the rig moves, from another thread, as it does over Zenoh
(``client/rig_replace.py``; the runs with real processes are in
``tests/reliability/test_rig_replace.py``)."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from plant_helpers import TS, from_sample, replacement_pair

from flexinv.client.feedback import make_controller
from flexinv.client.rig_loop import PlantRig, run_loop
from flexinv.client.rig_replace import ReplaceChannel
from flexinv.client.rig_report import report
from flexinv.plant_sim.effects import PlantEffects
from flexinv.solvers.tasks import solve_task

SEED = 2
#: the replacement sample (t = 1.2 s, the actuators at speed) and the rig sample at which
#: the request arrives (t = 1.1 s, the line under way)
K_AT, K_ASK = 700, 500


class RequestingRig(PlantRig):
    """The in-process rig; once it has measured sample ``ask`` it has ``requests`` made
    on another thread (as the Zenoh queryable does) before it hands that sample over."""

    def __init__(self, model, seed: int, ask: int, requests):
        super().__init__(model, PlantEffects(), seed)
        self.ask, self.requests, self.replies = ask, list(requests), []
        self.asked_at: int | None = None

    def receive(self, timeout: float = 0.0):
        out = super().receive(timeout)
        if self.requests and out and out[-1].k >= self.ask:
            self.asked_at = int(out[-1].k)
            for request in self.requests:
                worker = threading.Thread(target=lambda r=request: self.replies.append(r()))
                worker.start()
                worker.join(60)
            self.requests = []
        return out


def _request(channel: ReplaceChannel, doc: dict, at: float):
    payload = json.dumps({"cmd": "replace", "at": at, "result": doc}).encode()
    return lambda: channel.request(payload)


def _run(controller: str, w, model, res, requests=(), ask: int = K_ASK):
    ctl = make_controller(controller, **({"w": w} if w is not None else {}))
    channel = ReplaceChannel(model, TS)
    rig = RequestingRig(model, SEED, ask, [r(channel) for r in requests])
    rig.reset(res.q[0], model, SEED)
    rec = run_loop(rig, ctl, model, res, delay=0, replace=channel)
    return rec, rig


@pytest.mark.parametrize("controller, method, w", [("lqr", "exact", None),
                                                   ("fl", "redefined", 0.75)])
def test_a_request_in_motion_makes_the_run_the_new_results_run(controller, method, w):
    """The request comes at t = 1.1 s and applies from t = 1.2 s on: the run equals the
    run of the continuation from the start, setpoint for setpoint and measurement for
    measurement (the same seed). A controller reset at the splice (the UKF started anew,
    the setpoint integrator at zero) or references switched at another sample would make
    them differ."""
    r1, model, onward = replacement_pair(method, w)
    r2 = onward.result
    at = float(r1.t[K_AT])
    doc = from_sample(r2, K_AT).to_document(onward.task, onward.id)
    rec, rig = _run(controller, w, model, r1,
                    [lambda ch: _request(ch, doc, at)])
    assert rig.asked_at == K_ASK
    reply = rig.replies[0]
    assert reply.get("accepted"), reply
    assert reply["at_sample"] == K_AT and max(reply["differences"].values()) < 1e-12
    base, _ = _run(controller, w, model, r2)
    for key in ("position", "velocity", "current"):
        assert np.array_equal(rec.setpoints[key], base.setpoints[key]), key
    for key in ("encoders", "currents", "r_true", "q_true"):
        assert np.array_equal(getattr(rec, key), getattr(base, key)), key
    # and the run left the running result's path after the splice
    act = model.actuated
    assert np.abs(rec.setpoints["position"][K_AT:2000] - r1.q[K_AT:2000, act]).max() > 0.05
    rep = report(rec, rec.result, model)
    assert rep["complete"] and rep["fault"] is None
    assert rep["e_max"] == report(base, r2, model)["e_max"]


def test_refused_requests_leave_a_feedback_run_unchanged():
    """With the LQR, three requests in motion are refused by name: one too late (its
    sample sent already), one that does not start in the running state, and one that does
    but whose run the LQR cannot schedule (it ends where the run began: the gain schedule
    along the path between the ends has no length). The run is then the run without
    them."""
    r1, model, onward = replacement_pair("exact")
    task = json.loads(json.dumps(onward.task))
    task["trajectory"]["segments"][2:] = [{"kind": "line", "end": [0.0, -0.55],
                                           "duration": 0.5}]
    home = solve_task(task)
    at = float(r1.t[K_AT])
    tail = from_sample(onward.result, K_AT).to_document(onward.task, onward.id)
    home_tail = from_sample(home.result, K_AT).to_document(home.task, home.id)
    assert np.array_equal(home.result.q[K_AT], r1.q[K_AT])
    ahead = from_sample(onward.result, K_AT + 100).to_document(onward.task, onward.id)
    requests = [lambda ch: _request(ch, tail, float(r1.t[K_ASK - 100])),
                lambda ch: _request(ch, ahead, at),
                lambda ch: _request(ch, home_tail, at)]
    rec, rig = _run("lqr", None, model, r1, requests)
    late, mismatch, unscheduled = (r["error"] for r in rig.replies)
    assert late["code"] == "invalid_task" and "too late" in late["message"]
    assert mismatch["code"] == "state_mismatch"
    assert mismatch["details"]["signal"] in ("position", "velocity")
    assert unscheduled["code"] == "invalid_task" and "LQR" in unscheduled["message"]
    assert rec.replaced == [] and rec.result is None
    base, _ = _run("lqr", None, model, r1)
    for key in ("position", "velocity", "current"):
        assert np.array_equal(rec.setpoints[key], base.setpoints[key]), key
    assert np.array_equal(rec.r_true, base.r_true)


def test_each_splice_switches_the_lqr_schedule_at_its_own_sample():
    """Two replacements accepted before either applies: the LQR takes the first one's
    gain schedule at its sample and the second's at its own; one whose sample lies
    before a pending one supersedes it (its samples are replaced)."""
    from flexinv.client.feedback import LQRController

    r1, model, onward = replacement_pair("exact")
    ctl = LQRController()
    ctl.reset(model, r1)
    first, second = (ctl.prepare(from_sample(onward.result, k)) for k in (700, 900))
    first["schedule"], second["schedule"] = "first", "second"  # markers
    ctl.splice(first, 700)
    ctl.splice(second, 900)
    assert ctl.n == onward.result.t.size
    assert [ctl._switched(k) for k in (600, 699)] == [None, None]
    assert ctl._switched(700)["schedule"] == "first"
    assert ctl._switched(899) is None and ctl._switched(901)["schedule"] == "second"
    ctl.splice(first, 800)
    ctl.splice(second, 750)  # before the pending splice at 800: that one never applies
    assert ctl._switched(2000)["schedule"] == "second" and ctl._switched(3000) is None
