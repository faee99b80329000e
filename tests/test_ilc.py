"""Iterative learning control on top of stable inversion (``solvers/ilc.py``,
``client/learning.py``, ``flexinv learn``) on the simulated rig in this process.

The independent answers: the rig's own report of the same run (``flexinv.simulate``) for
the errors the learning measures, the Butterworth magnitude formula for the Q-filter, the
model's current limit for the limit rule.
"""

from __future__ import annotations

import json
from importlib import resources

import numpy as np
import pytest

import flexinv
from flexinv.client.cli import main
from flexinv.client.learning import learn, run_seed
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.ilc import LearningOptions, learn_task, learning_filter, taper_window
from flexinv.solvers.tasks import solve_task


@pytest.fixture(scope="module")
def line_task() -> dict:
    text = resources.files("flexinv.client.examples").joinpath("line_exact.json").read_text()
    return json.loads(text)


def test_q_filter_is_zero_phase_with_the_butterworth_magnitude_squared():
    ts, fc, n = 5e-4, 2.0, 2
    t = np.arange(0.0, 20.0, ts)
    opts = LearningOptions(bandwidth=fc, order=n)
    for f in (0.5, 2.0, 6.0):
        x = np.sin(2 * np.pi * f * t)
        y = learning_filter(x[:, None], ts, opts)[:, 0]
        mid = slice(t.size // 4, 3 * t.size // 4)  # away from the ends' transients
        # least-squares fit of y = a sin + b cos: b is the phase lag, a the gain
        basis = np.stack([np.sin(2 * np.pi * f * t[mid]), np.cos(2 * np.pi * f * t[mid])], 1)
        (a, b), *_ = np.linalg.lstsq(basis, y[mid], rcond=None)
        assert a == pytest.approx(1.0 / (1.0 + (f / fc) ** (2 * n)), rel=1e-3)
        assert abs(b) < 1e-4


def test_taper_is_zero_at_the_ends_and_one_inside():
    t = np.arange(0.0, 2.0 + 1e-12, 5e-4)
    w = taper_window(t, 0.2)
    assert np.all(w[t <= 0.2] == 0) and np.all(w[t >= 1.8] == 0)
    assert np.all(w[(t >= 0.4) & (t <= 1.6)] == 1)
    assert np.all(np.diff(w[t <= 1.0]) >= 0)


@pytest.mark.parametrize("name,value", [("gain", 0.0), ("gain", 1.5), ("bandwidth", -1.0),
                                        ("iterations", 1.5), ("tol", float("nan"))])
def test_learning_options_are_checked(name, value):
    with pytest.raises(FlexinvError) as exc:
        LearningOptions(**{name: value})
    assert exc.value.path == f"/options/{name}"


def test_unknown_learning_option_is_an_error(line_task):
    with pytest.raises(TypeError):
        learn(line_task, gian=0.5)


def test_learning_needs_the_exact_method(line_task):
    with pytest.raises(FlexinvError) as exc:
        learn_task({**line_task, "method": "rigid"}, lambda res, k: res.r_desired)
    assert exc.value.path == "/method"


def test_a_limit_ends_the_learning_and_keeps_the_last_feasible_run(line_task):
    """A measured error (an external measurement, given as samples) whose correction
    would need more current than the drives have: the next run is refused, the learning
    ends with ``limit_exceeded`` naming the current limit, run 0 stays the best."""
    first = {}

    def measured(res, k):
        first.setdefault("r_d", res.r_desired.copy())
        t = res.t
        bump = np.where((t > 0.6) & (t < 1.4), 0.1 * np.sin(2 * np.pi * 5 * (t - 0.6)), 0.0)
        return first["r_d"] + bump[:, None]

    out = learn_task(line_task, measured, LearningOptions(bandwidth=10.0, iterations=3))
    assert (out.success, out.status) == (False, "limit_exceeded")
    assert out.error["error"]["details"]["limit"] == "current"
    model = solve_task(line_task).model
    assert out.error["error"]["details"]["value"] == model.limits["current"]
    assert [it.k for it in out.history] == [0] and out.best.k == 0


def test_no_improvement_stops_and_returns_the_best_run(line_task):
    """With the 0.4 kg payload, a Q-filter above the plant's first mode (2.76 Hz with the
    payload against the model's 3.50 Hz) amplifies the error there: e_rms grows in run 1,
    the learning stops and keeps run 0, whose errors are the rig's own report of it."""
    out = learn(line_task, payload=0.4, seed=0, bandwidth=10.0, iterations=4)
    assert out.status == "no_improvement" and out.success
    assert len(out.history) == 2 and out.history[1].e_rms > out.history[0].e_rms
    assert out.best.k == 0
    rep = flexinv.simulate(solve_task(line_task), payload=0.4, seed=run_seed(0, 0))
    assert out.history[0].e_max == pytest.approx(rep["e_max"], rel=1e-12)
    assert out.history[0].e_rms == pytest.approx(rep["e_rms"], rel=1e-12)


def test_learning_with_noise_decreases_e_rms(line_task):
    """Seeded measurement noise of 0.1 mm (white) and a gain of 0.5 below the mode: e_rms
    still decreases in every run."""
    out = learn(line_task, payload=0.4, seed=3, gain=0.5, bandwidth=2.0, iterations=2,
                measurement_noise=1e-4)
    e = [it.e_rms for it in out.history]
    assert out.status == "iterations" and len(e) == 3
    assert e[2] < e[1] < e[0]


def test_flexinv_learn_without_payload_is_not_worse_and_converges_at_a_tolerance(
        line_task, tmp_path):
    """Without the payload the exact feedforward is already good: learning keeps its
    accuracy (no run worse than run 0), and a tolerance above its e_max ends it at once."""
    task = tmp_path / "task.json"
    task.write_text(json.dumps(line_task))
    report, plots = tmp_path / "learn.json", tmp_path / "plots"
    assert main(["-q", "learn", str(task), "--iterations", "2", "--report", str(report),
                 "--plot", str(plots)]) == 0
    rep = json.loads(report.read_text())
    runs = rep["iterations"]
    assert [r["iteration"] for r in runs] == [0, 1, 2] and rep["status"] == "iterations"
    assert all(r["e_rms"] <= runs[0]["e_rms"] for r in runs)
    assert min(r["e_max"] for r in runs[1:]) <= 1.02 * runs[0]["e_max"]
    assert sorted(p.name for p in plots.iterdir()) == ["learning_convergence.png",
                                                       "learning_error.png"]
    out = learn(line_task, tol=2 * runs[0]["e_max"], iterations=3)
    assert out.status == "converged" and out.iterations == 0


@pytest.mark.slow
def test_learning_with_the_payload_decreases_e_rms_monotonically(line_task):
    """The reduced plant with the unmodelled 0.4 kg payload, electrics on: e_rms decreases
    in every one of 5 learning updates and e_max ends below the exact feedforward's."""
    out = learn(line_task, payload=0.4, seed=1, iterations=5)
    e = [it.e_rms for it in out.history]
    assert out.status == "iterations" and len(e) == 6
    assert all(b < a for a, b in zip(e, e[1:], strict=False))
    assert out.history[-1].e_max < 0.9 * out.history[0].e_max
    assert e[-1] < 0.8 * e[0]
