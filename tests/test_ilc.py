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


def test_taper_with_a_ramp_of_its_own():
    """A 5 ms zero zone and a 50 ms half-cosine ramp: zero within 5 ms of either end, one
    from 55 ms on, the half cosine's value halfway; no ramp is a step."""
    t = np.arange(0.0, 2.0 + 1e-12, 5e-4)
    w = taper_window(t, 0.005, 0.05)
    d = np.minimum(t, t[-1] - t)
    assert np.all(w[d <= 0.005 - 1e-9] == 0) and np.all(w[d >= 0.055 + 1e-9] == 1)
    mid = np.isclose(d, 0.03)
    assert np.allclose(w[mid], 0.5)
    step = taper_window(t, 0.005, 0.0)
    assert set(np.unique(step)) == {0.0, 1.0} and np.all(step[d >= 0.005] == 1)
    assert np.array_equal(taper_window(t, 0.2, None), taper_window(t, 0.2))


@pytest.mark.parametrize("name,value", [("gain", 0.0), ("gain", 1.5), ("bandwidth", -1.0),
                                        ("iterations", 1.5), ("tol", float("nan")),
                                        ("ramp", 0.0), ("ramp", -0.1)])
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


def test_a_refused_run_ends_the_learning_and_keeps_the_best_run(line_task):
    """A rig that refuses run 1 for something other than a limit (here: not at rest at
    the end, as the rig's checks say it): the learning ends ``refused`` with the rig's
    error document, and run 0 stays the best; another error still propagates."""
    def rig(res, k):
        if k == 1:
            raise FlexinvError("invalid_task", "the actuators are not at rest at the last "
                               "sample")
        return res.r_desired + 1e-4

    out = learn_task(line_task, rig, LearningOptions(iterations=3))
    assert (out.success, out.status) == (False, "refused")
    assert "not at rest" in out.error["error"]["message"]
    assert [it.k for it in out.history] == [0] and out.best.k == 0

    def broken(res, k):
        if k == 1:
            raise FlexinvError("unavailable", "the rig went away")
        return res.r_desired + 1e-4

    with pytest.raises(FlexinvError) as exc:
        learn_task(line_task, broken, LearningOptions(iterations=3))
    assert exc.value.code == "unavailable"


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


# ---- learning the model too: the end-effector mass from the runs' measurements

def test_tip_mass_from_frequency_inverts_the_locked_slider_mode():
    """The model with 0.4 kg more at the end effector has its locked-slider mode at
    f_bend_locked (the model's own constant); the estimate from that frequency on the
    nominal model is the nominal tip mass plus 0.4 kg."""
    from flexinv.solvers.mass_estimation import tip_mass_from_frequency
    from flexinv.solvers.model import load_model

    nominal = load_model("flexible_parallel_robot")
    f = load_model("flexible_parallel_robot", payload=0.4).constants["f_bend_locked"]
    name, mass = tip_mass_from_frequency(nominal, f)
    assert name == "m_E"
    assert mass == pytest.approx(nominal.parameters["m_E"] + 0.4, rel=1e-12)
    with pytest.raises(ValueError):
        tip_mass_from_frequency(nominal, 100.0)  # a mode no positive tip mass gives


def test_free_vibration_fit_finds_a_known_damped_sinusoid():
    """A damped 2.7 Hz sinusoid along a fixed direction, after a rest time, plus white
    noise: the fit returns its frequency and decay; a window shorter than a period is
    refused."""
    from flexinv.solvers.mass_estimation import fit_free_vibration

    t = np.arange(0.0, 2.0 + 1e-12, 5e-4)
    rng = np.random.default_rng(0)
    y = np.where(t >= 1.5, 4e-3 * np.exp(-0.2 * (t - 1.5)) * np.sin(2 * np.pi * 2.7 *
                                                                     (t - 1.5) + 0.3), 0.0)
    e = np.outer(y, [0.6, -0.8]) + rng.normal(0.0, 1e-6, (t.size, 2))
    fit = fit_free_vibration(t, e, 1.5, 3.5)
    assert fit.success and fit.status == "fitted"
    assert fit.frequency == pytest.approx(2.7, rel=1e-3)
    assert fit.damping == pytest.approx(0.2, abs=0.02)
    assert fit.amplitude == pytest.approx(4e-3, rel=1e-2)
    short = fit_free_vibration(t, e, 1.9, 3.5)
    assert not short.success and short.status == "short_window"


def test_mass_refinement_step_solves_a_linear_least_squares_exactly():
    """A prediction linear in the mass: one Gauss-Newton step lands on the least-squares
    minimum (closed form); a start at the minimum is kept."""
    from flexinv.solvers.mass_estimation import refine_tip_mass

    t = np.linspace(0.0, 1.0, 200)
    a = np.stack([np.sin(7 * t), np.cos(3 * t)], 1)
    b = np.stack([t, t**2], 1)
    r_meas = b + 1.07 * a + 1e-3 * np.stack([np.cos(11 * t), np.sin(5 * t)], 1)
    best = float(np.sum(a * (r_meas - b)) / np.sum(a * a))
    fit = refine_tip_mass(lambda m: b + m * a, r_meas, 1.2)
    assert fit.mass == pytest.approx(best, rel=1e-9) and fit.residual < fit.residual_start
    assert fit.predictions == 3
    kept = refine_tip_mass(lambda m: b + m * a, r_meas, best)
    assert kept.mass == pytest.approx(best, rel=1e-12)


def test_commanded_trajectory_knots_keep_the_first_and_the_last_sample():
    from flexinv.solvers.ilc import _commanded_task

    t = np.arange(0.0, 2.0 + 1e-12, 5e-4)
    r = np.stack([t, -t], 1)
    doc = _commanded_task({"method": "exact", "trajectory": {}, "horizon": [0, 2]}, t, r,
                          0.005)
    knots = np.array(doc["trajectory"]["t"])
    assert knots.size == 401 and knots[0] == 0.0 and knots[-1] == t[-1]
    assert np.allclose(np.diff(knots), 0.005)
    every = _commanded_task({"method": "exact"}, t, r, 0.0)
    assert len(every["trajectory"]["t"]) == t.size


@pytest.mark.slow
def test_learning_the_mass_with_the_payload_reaches_the_tolerance(line_task):
    """The reduced plant with the unmodelled 0.4 kg payload (lockstep, default effects):
    run 0's free vibration gives the end-effector mass within 1 % of the nominal 0.6 kg
    plus 0.4 kg (the model file's value plus the plant's payload); the exact inversion on
    the corrected model and the learning on it (Q at 20 Hz, now below the model's error
    of 1) reach e_max <= 0.05 mm within 5 updates, e_rms decreasing in every run."""
    from flexinv.solvers.model import load_model

    true_mass = load_model("flexible_parallel_robot").parameters["m_E"] + 0.4
    out = learn(line_task, payload=0.4, seed=1, iterations=5, estimate_mass=True,
                bandwidth=20.0, taper=0.02)
    assert out.parameters["m_E"] == pytest.approx(true_mass, rel=0.01)
    assert out.mass_fit.start == pytest.approx(true_mass, rel=0.01)  # the frequency alone
    assert out.mode_fit.frequency == pytest.approx(
        load_model("flexible_parallel_robot", payload=0.4).constants["f_bend_locked"],
        rel=0.01)
    e = [it.e_rms for it in out.history]
    assert out.status == "converged" and out.success
    assert out.history[-1].e_max <= 5e-5 and len(e) <= 6
    assert all(b < a for a, b in zip(e, e[1:], strict=False))
    assert out.report()["parameters"] == out.parameters


@pytest.mark.slow
def test_flexinv_learn_estimate_mass_without_payload_is_not_worse(line_task, tmp_path):
    """``flexinv learn --estimate-mass`` without the payload: the learned mass stays the
    model's (within 1 %), no run is worse than the exact feedforward in e_rms, and the
    best run's e_max is not above it."""
    from flexinv.solvers.model import load_model

    nominal = load_model("flexible_parallel_robot").parameters["m_E"]
    task = tmp_path / "task.json"
    task.write_text(json.dumps(line_task))
    report = tmp_path / "learn.json"
    assert main(["-q", "learn", str(task), "--iterations", "3", "--estimate-mass",
                 "--bandwidth", "20", "--taper", "0.02", "--tol", "0",
                 "--report", str(report)]) == 0
    rep = json.loads(report.read_text())
    assert rep["parameters"].get("m_E", nominal) == pytest.approx(nominal, rel=0.01)
    assert rep["mode_fit"]["status"] == "fitted"
    runs = rep["iterations"]
    assert all(r["e_rms"] <= runs[0]["e_rms"] for r in runs)
    assert min(r["e_max"] for r in runs) <= runs[0]["e_max"]


def test_mass_estimate_is_not_taken_when_the_model_explains_run_0_as_well(line_task):
    """A measured free vibration after the motion at the mode of the model plus 0.1 kg,
    but a prediction that matches the measurement best at the model's own mass (its
    misfit grows with the square of the mass error): the least-squares step lands halfway
    and the model's mass explains run 0 better, so no mass is learned and run 1 is a
    learning update on the model itself (its commanded trajectory differs from r_d)."""
    from flexinv.solvers.model import load_model

    model = load_model("flexible_parallel_robot")
    m0 = model.parameters["m_E"]
    f = load_model("flexible_parallel_robot", payload=0.1).constants["f_bend_locked"]
    seen = {}

    def measured(res, k):
        r_d = seen.setdefault("r_d", res.r_desired.copy())
        t = res.t
        s = np.clip(t - 1.0, 0.0, None)  # from the motion's start, through the rest
        y = 1e-4 * np.exp(-0.1 * s) * np.sin(2 * np.pi * f * s)
        return r_d + np.outer(y, [0.6, -0.8])

    def predict(res, name, m):
        return measured(res, 0) + 1e-2 * (m - m0) ** 2

    out = learn_task(line_task, measured, LearningOptions(iterations=1,
                                                          estimate_mass=True), None,
                     predict)
    assert out.mode_fit.success
    assert out.mass_fit.start == pytest.approx(m0 + 0.1, rel=0.02)
    assert out.mass_fit.residual_model == 0.0 < out.mass_fit.residual
    assert out.parameters == {}
    assert [it.k for it in out.history] == [0, 1] and out.history[1].correction > 0


@pytest.mark.slow
def test_learning_on_the_fe_plant_with_the_payload_reaches_the_tolerance(line_task):
    """The finite-element plant with the unmodelled 0.4 kg payload (lockstep, default
    effects): with the learner's model geometrically stiffened (the FE beam is
    geometrically exact), the learned mass (within 1 % of the true 1.0 kg) and the
    learning on it (Q 20 Hz, taper 5 ms, ramp 50 ms) reach e_max <= 0.05 mm within 5
    updates, e_rms decreasing in every run; every run passed the rig's limit checks (the
    rig refuses a run that leaves a limit, which would end the learning with
    ``limit_exceeded``). The same learning on the linear model stays far above it."""
    from flexinv.solvers.model import load_model

    true_mass = load_model("flexible_parallel_robot").parameters["m_E"] + 0.4
    stiff = {**line_task, "model": {**line_task["model"],
                                    "options": {"geometric_stiffening": True}}}
    law = {"estimate_mass": True, "bandwidth": 20.0, "taper": 0.005, "ramp": 0.05}
    out = learn(stiff, plant="fe", payload=0.4, seed=2, iterations=5, **law)
    assert out.parameters["m_E"] == pytest.approx(true_mass, rel=0.01)
    e = [it.e_rms for it in out.history]
    assert out.status == "converged" and out.success
    assert out.history[-1].e_max <= 5e-5 and len(e) <= 6
    assert all(b < a for a, b in zip(e, e[1:], strict=False))
    linear = learn(line_task, plant="fe", payload=0.4, seed=2, iterations=1, **law)
    assert min(it.e_max for it in linear.history) > 10 * out.history[-1].e_max


# ---- the law's region (swept in benchmarks/ilc.py over gain, cut-off and three seeds)

#: the seeded noise of the sweep: 5 um white on the measured end effector, 10 mA on the
#: drives' current measurement
NOISE = {"measurement_noise": 5e-6, "effects": {"current_noise": 0.01}}
#: the law with the mass learned: zero zone 5 ms, ramp 50 ms
LEARNED = {"estimate_mass": True, "taper": 0.005, "ramp": 0.05}


@pytest.mark.slow
@pytest.mark.parametrize("gain,bandwidth,seed", [(0.5, 20.0, 1), (0.25, 80.0, 2),
                                                 (1.0, 5.0, 0)])
def test_within_the_region_e_rms_falls_in_every_run_to_the_tolerance(
        line_task, gain, bandwidth, seed):
    """With the mass learned, inside the documented region (gain 0.25 to 1, Q 5 to 80
    Hz) and with the seeded noise: the 0.4 kg payload's error (about 4 mm, the rig's own
    report of run 0) falls in e_rms in every run and the learning reaches e_max <= 0.05 mm
    within 5 updates."""
    out = learn(line_task, payload=0.4, seed=seed, iterations=5, gain=gain,
                bandwidth=bandwidth, **LEARNED, **NOISE)
    e = [it.e_rms for it in out.history]
    assert (out.status, out.success) == ("converged", True)
    assert all(b < a for a, b in zip(e, e[1:], strict=False))
    assert out.history[-1].e_max <= 5e-5 < out.history[0].e_max / 50


@pytest.mark.parametrize("gain", [1.0, pytest.param(0.5, marks=pytest.mark.slow)])
def test_beyond_the_region_the_no_improvement_rule_stops_every_gain(line_task, gain):
    """Without the mass learned, a Q above the plant's first mode with the payload (5 Hz
    against its 2.76 Hz; the model's is 3.50 Hz) amplifies the error there whatever the
    gain, |1 - L Q G| > 1 where G changes sign: e_max grows in every update, and the
    no-improvement rule stops the learning as soon as e_rms grows, keeping the best run
    (the exact feedforward's run 0 for gain 1)."""
    out = learn(line_task, payload=0.4, seed=0, iterations=5, gain=gain, bandwidth=5.0,
                **NOISE)
    e = [it.e_rms for it in out.history]
    m = [it.e_max for it in out.history]
    assert (out.status, out.success) == ("no_improvement", True)
    assert e[-1] > e[-2] and len(e) < 6
    assert all(b > a for a, b in zip(m, m[1:], strict=False))
    assert out.best.e_rms == min(e) and out.best.k < out.history[-1].k
