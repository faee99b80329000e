"""One set of limit checks (``solvers/limits.py``): its signals and margins against
independent computations, the refusals of ``exact``, ``optimal`` within every limit, the
rig client accepting every success, and the voltage demand in the result.

The independent answers: the voltage from R i + L di/dt + kF s' written out here with the
model file's raw numbers; the safe hold's stop by integrating the coordinated deceleration
in small steps; the rig's acceptance by the rig client's checks and by a simulated run of
the lockstep rig, whose sequencer checks every setpoint.
"""

from __future__ import annotations

import copy
import io
import json
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from flexinv.client.examples import example_names, example_task
from flexinv.client.rig_checks import check_result
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import limits
from flexinv.solvers.model import load_model
from flexinv.solvers.result import decode_result
from flexinv.solvers.tasks import solve_task

# not imported from conftest: with tests/service on the path (pyproject's pythonpath) the
# name conftest is that folder's in the whole suite
ROBOT = "flexible_parallel_robot"
EXAMPLES = tuple(example_names())
example = example_task  # a fresh parse of the shipped file on every call


def _raw_model_file(name: str = ROBOT) -> dict:
    path = resources.files("flexinv.solvers").joinpath("models", f"{name}.json")
    return json.loads(path.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def robot():
    return load_model(ROBOT)


def _circle_doc(method: str = "exact") -> dict:
    """The 2-turn circle of radius 0.1 m in 1.5 s about (0.1, -0.45) on the revised rig."""
    doc = example("circle_exact")
    doc["trajectory"].update(center=[0.1, -0.45], radius=0.1, duration=1.5, turns=2)
    doc["method"] = method
    return doc


def _line_doc(seconds: float, method: str = "exact", **options) -> dict:
    doc = example("line_exact")
    doc["trajectory"]["duration"] = seconds
    doc["horizon"] = "auto"
    doc["method"] = method
    if options:
        doc["options"] = options
    return doc


# ------------------------------------------------------------------ signals and margins

def _synthetic(robot, n: int = 201):
    """A result-shaped set of arrays with known signals: u linear in t, constant speeds."""
    t = np.linspace(0.0, 0.1, n)
    q = np.zeros((n, robot.n_q))
    qd = np.zeros((n, robot.n_q))
    s1, s2 = robot.actuated
    q[:, s1], q[:, s2] = 0.5 + 1.5 * t, 0.2 - 0.5 * t
    qd[:, s1], qd[:, s2] = 1.5, -0.5
    for name in ("a1", "a2"):
        lo, hi = robot.limits[name]
        q[:, robot.q_names.index(name)] = 0.5 * (lo + hi)
    u = np.column_stack([2.0 + 30.0 * t, -1.0 - 10.0 * t])
    return t, q, qd, u


def test_voltage_is_R_i_plus_L_di_dt_plus_kF_v_of_the_model_file(robot):
    raw = _raw_model_file()
    R, L = np.array(raw["drives"]["R"]), np.array(raw["drives"]["L"])
    kF = np.array([raw["parameters"]["kF1"], raw["parameters"]["kF2"]])
    t, q, qd, u = _synthetic(robot)
    v = limits.drive_voltage(robot, t, qd, u)
    expected = R * u + L * np.array([30.0, -10.0]) + kF * np.array([1.5, -0.5])
    np.testing.assert_allclose(v, expected, rtol=0, atol=1e-10)
    sig = limits.limit_signals(robot, t, q, qd, u)
    np.testing.assert_allclose(sig["voltage"]["margin"], raw["limits"]["voltage"] - np.abs(v))
    m = limits.limit_margins(robot, t, q, qd, u)
    # the largest |v| is motor 1's at the end: 4 * 5 + 0.005 * 30 + 30 * 1.5 = 65.15 V
    assert m["voltage"]["drive"] == "i1" and m["voltage"]["time"] == pytest.approx(0.1)
    assert m["voltage"]["value"] == pytest.approx(65.15, abs=1e-9)
    assert m["voltage"]["margin"] == pytest.approx(72.0 - 65.15, abs=1e-9)
    assert m["velocity"]["drive"] == "s1"
    assert m["velocity"]["margin"] == pytest.approx(raw["limits"]["velocity"] - 1.5)
    assert set(m) == set(limits.LIMIT_NAMES)


def _stop_by_integration(s0: np.ndarray, v0: np.ndarray, a: float, dt: float = 1e-6):
    """The coordinated stop, integrated: every actuator's speed falls in proportion, the
    fastest at ``a``, until all are at rest."""
    s, v = s0.astype(float).copy(), v0.astype(float).copy()
    dec = a * np.abs(v0) / np.abs(v0).max()
    while np.abs(v).max() > 0:
        step = np.minimum(np.abs(v), dec * dt) * np.sign(v)
        s += (v - 0.5 * step) * dt
        v -= step
    return s


def test_position_margins_are_the_pose_limits_of_the_model_file(robot):
    """The margins of a pose to the stroke, the slider gap and the angle windows, written
    out here with the model file's raw limits; the same as limit_margins at rest."""
    raw = _raw_model_file()["limits"]
    rng = np.random.default_rng(5)
    q = rng.uniform(-0.5, 1.2, (40, robot.n_q))
    s1, s2 = robot.actuated
    lo, hi = raw["stroke"]
    want = {"stroke": np.minimum(np.minimum(q[:, s1] - lo, hi - q[:, s1]),
                                 np.minimum(q[:, s2] - lo, hi - q[:, s2])),
            "min_gap": q[:, s1] - q[:, s2] - raw["min_gap"]}
    for name in ("a1", "a2"):
        x = q[:, robot.q_names.index(name)]
        want[name] = np.minimum(x - raw[name][0], raw[name][1] - x)
    got = limits.position_margins(robot, q)
    assert set(got) == set(want) == set(limits.POSITION_LIMITS)
    for name in want:
        np.testing.assert_allclose(got[name], want[name], rtol=0, atol=1e-15, err_msg=name)
    one = limits.position_margins(robot, q[7])
    at_rest = limits.limit_margins(robot, np.zeros(1), q[7:8], np.zeros((1, robot.n_q)),
                                   np.zeros((1, robot.n_u)))
    for name in want:
        assert one[name].shape == (1,) and one[name][0] == at_rest[name]["margin"]


def test_hold_stop_positions_are_the_coordinated_deceleration():
    rng = np.random.default_rng(3)
    for _ in range(5):
        s0, v0 = rng.uniform(0, 0.8, 2), rng.uniform(-2, 2, 2)
        want = _stop_by_integration(s0, v0, limits.HOLD_DECELERATION)
        got = limits.hold_stop_positions(s0, v0)
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_hold_stop_margin_and_its_refusal(robot):
    t, q, qd, u = _synthetic(robot)
    s1 = robot.actuated[0]
    # slider 1 at 0.92 m moving up at 1.9 m/s: the hold needs 1.9^2 / 40 = 90.25 mm, 10.25
    # mm more than the stroke leaves, although the speed and the position are within limits
    q[:, s1], qd[:, s1] = 0.92, 1.9
    u[:] = 0.0  # the voltage (kF s' = 57 V) within its limit too
    m = limits.limit_margins(robot, t, q, qd, u)
    stop = 0.92 + 1.9 ** 2 / (2 * limits.HOLD_DECELERATION)
    assert m["stroke"]["margin"] > 0 and m["velocity"]["margin"] > 0
    assert m["hold_stop"]["margin"] == pytest.approx(1.0 - stop, abs=1e-12)
    assert m["hold_stop"]["drive"] == "s1" and m["hold_stop"]["excess"] > 0
    with pytest.raises(FlexinvError) as exc:
        limits.check_limits(robot, m, "exact")
    e = exc.value
    assert e.code == "limit_exceeded" and e.details["limit"] == "hold_stop"
    assert e.details["drive"] == "s1"
    assert e.details["excess"] == pytest.approx(stop - 1.0, abs=1e-12)
    assert 'method "optimal"' in e.message and "s1" in e.message


def test_the_rig_client_refuses_what_the_module_refuses(robot):
    """check_result runs the same checks: the reference line on a rig with a 40 V supply
    (it needs about 49 V) is refused before any setpoint, naming the voltage, the drive and
    the time."""
    res = solve_task(_line_doc(0.5)).result
    assert res.success
    check_result(res, robot)  # the reference line is within every limit
    low = copy.copy(robot)
    low.limits = {**robot.limits, "voltage": 40.0}
    m = limits.limit_margins(low, res.t, res.q, res.qd, res.u)
    assert m["current"]["margin"] > 0 and m["voltage"]["margin"] < 0
    assert m["voltage"]["value"] == pytest.approx(np.abs(res.voltage).max())
    with pytest.raises(FlexinvError) as exc:
        check_result(res, low)
    assert exc.value.details["limit"] == "voltage"
    assert exc.value.details["drive"] == m["voltage"]["drive"]
    assert exc.value.details["time"] == m["voltage"]["time"]


# ------------------------------------------------------------------ the test case

def test_exact_refuses_the_two_turn_circle_naming_the_voltage():
    doc = _circle_doc("exact")
    res = solve_task(doc, enforce_limits=False).result
    robot = load_model(ROBOT)
    raw = _raw_model_file()
    s = res.qd[:, robot.actuated]
    kF = np.array([raw["parameters"]["kF1"], raw["parameters"]["kF2"]])
    v = (np.array(raw["drives"]["R"]) * res.u
         + np.array(raw["drives"]["L"]) * np.gradient(res.u, res.t, axis=0) + kF * s)
    assert np.abs(v).max() > 75.0 and np.abs(s).max() > 2.4 and np.abs(res.u).max() > 4.4
    np.testing.assert_allclose(res.voltage, v, atol=1e-9)
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    e = exc.value
    assert e.code == "limit_exceeded" and e.details["limit"] == "voltage"
    assert {"voltage", "velocity"} <= set(e.details["exceeded"])
    assert e.details["excess"] == pytest.approx(np.abs(v).max() - 72.0, rel=1e-9)
    k = int(np.argmax(np.abs(v).max(axis=1)))
    assert e.details["time"] == pytest.approx(res.t[k])
    assert e.details["drive"] == robot.u_names[int(np.argmax(np.abs(v[k])))]
    assert 'method "optimal"' in e.message and 'duration "minimal"' in e.message


@pytest.mark.slow
def test_optimal_gives_the_closest_feasible_feedforward_of_the_circle():
    res = solve_task(_circle_doc("optimal")).result
    assert res.success, res.message
    robot = load_model(ROBOT)
    d = res.diagnostics
    assert d["route"] == "nlp"
    assert set(d["limit_margins"]) == set(limits.LIMIT_NAMES)
    assert all(m["margin"] >= 0 for m in d["limit_margins"].values()), d["limit_margins"]
    assert np.abs(res.voltage).max() <= 72.0
    assert np.abs(res.qd[:, robot.actuated]).max() <= 2.0
    assert 0 < d["tracking_error_max"] < 0.05
    assert {a["limit"] for a in d["active_constraints"]} & {"voltage", "velocity"}
    check_result(res, robot)


# ------------------------------------------------------------------ success is accepted

def _accepted(res, model) -> None:
    check_result(res, model)


@pytest.mark.parametrize("name", EXAMPLES)
def test_every_example_success_is_accepted_by_the_rig_client(name):
    solved = solve_task(example(name))
    assert solved.result.success
    _accepted(solved.result, solved.model)


@pytest.mark.slow
@pytest.mark.parametrize("name", EXAMPLES)
@pytest.mark.parametrize("variant", ["minimal", "optimal"])
def test_every_example_minimal_and_optimal_success_is_accepted(name, variant):
    doc = example(name)
    if variant == "minimal":
        doc.setdefault("options", {})["duration"] = "minimal"
    else:
        doc.pop("w", None)
        doc["method"] = "optimal"
        doc["horizon"] = "auto"
    solved = solve_task(doc)
    res = solved.result
    if res.success:
        _accepted(res, solved.model)
    if variant == "minimal":
        assert res.success
        ts = res.diagnostics["time_scaling"]
        assert ts["binding_limit"] in limits.LIMIT_NAMES
        assert res.diagnostics["limit_margins"][ts["binding_limit"]]["margin"] >= 0


@pytest.fixture(scope="module")
def fast_line_results():
    """The reference line at the minimal duration and ``optimal`` in 0.15 s."""
    minimal = solve_task(_line_doc(0.5, duration="minimal")).result
    optimal = solve_task(_line_doc(0.15, "optimal")).result
    return {"minimal": minimal, "optimal": optimal}


@pytest.mark.slow
@pytest.mark.parametrize("which", ["minimal", "optimal"])
def test_fast_line_successes_run_on_the_simulated_rig(fast_line_results, which):
    import flexinv

    res = fast_line_results[which]
    assert res.success, res.message
    robot = load_model(ROBOT)
    margins = res.diagnostics["limit_margins"]
    assert all(m["margin"] >= 0 for m in margins.values()), margins
    _accepted(res, robot)
    if which == "minimal":
        ts = res.diagnostics["time_scaling"]
        g, name = limits.binding_limit(robot, margins)
        assert ts["binding_limit"] == name and 0 <= g < 1e-3
        # a little faster and the binding limit is exceeded (independent: a fresh solve)
        doc = _line_doc(0.995 * ts["duration"])
        with pytest.raises(FlexinvError) as exc:
            solve_task(doc)
        assert name in exc.value.details["exceeded"]
    # the lockstep rig checks every setpoint (stroke, gap, steps, speed and the hold's
    # stop, current) and reports a refused one as a fault
    rep = flexinv.simulate(res, model=robot, seed=1)
    assert rep["fault"] is None and rep["complete"], rep
    assert rep["rig_state"] != "fault"


# ------------------------------------------------------------------ the voltage signal

def test_the_result_carries_the_voltage_demand_in_document_and_csv(robot):
    solved = solve_task(_line_doc(0.5))
    res = solved.result
    assert res.voltage.shape == res.u.shape
    np.testing.assert_array_equal(res.voltage,
                                  limits.drive_voltage(robot, res.t, res.qd, res.u))
    doc = res.to_document()
    assert doc["signals"]["voltage"]["shape"] == list(res.u.shape)
    back = decode_result(json.loads(json.dumps(doc)))
    np.testing.assert_array_equal(back.voltage, res.voltage)
    # a document without the signal (a failed result, or written before it) still reads
    doc2 = copy.deepcopy(doc)
    del doc2["signals"]["voltage"]
    assert decode_result(doc2).voltage is None
    buf = io.StringIO()
    res.to_csv(buf)
    header = buf.getvalue().splitlines()[0].split(",")
    assert header[-2:] == ["voltage_i1", "voltage_i2"]
    row = buf.getvalue().splitlines()[1001].split(",")
    assert [float(x) for x in row[-2:]] == res.voltage[1000].tolist()
    for name, m in res.diagnostics["limit_margins"].items():
        assert {"margin", "time", "drive", "value", "excess", "unit"} <= set(m), name


def test_flexinv_models_prints_the_drives_and_every_limit_check():
    proc = subprocess.run([sys.executable, "-m", "flexinv.client.cli", "models", ROBOT],
                          capture_output=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr.decode()
    doc = json.loads(proc.stdout)
    raw = _raw_model_file()
    assert doc["drives"] == raw["drives"]
    checks = {c["limit"]: c for c in doc["limit_checks"]}
    assert set(checks) == set(limits.LIMIT_NAMES)
    assert checks["voltage"]["value"] == raw["limits"]["voltage"] == 72.0
    assert checks["velocity"]["value"] == raw["limits"]["velocity"]
    assert checks["hold_stop"]["value"] == limits.HOLD_DECELERATION


@pytest.mark.parametrize("grid", ["samples", "integers", "random"])
def test_time_derivative_is_numpy_gradient_bit_for_bit(grid):
    """The drives' du/dt (column by column) against numpy.gradient itself, on a sample grid
    (spacings equal only up to rounding), an exactly uniform one and an irregular one."""
    rng = np.random.default_rng(7)
    t = {"samples": 0.95 + 0.0005 * np.arange(4001), "integers": np.arange(50.0),
         "random": np.cumsum(rng.uniform(0.1, 1.0, 300))}[grid]
    for k in (1, 2, 3):
        u = rng.normal(size=(t.size, k))
        np.testing.assert_array_equal(limits.time_derivative(u, t),
                                      np.gradient(u, t, axis=0))
    assert np.array_equal(limits.time_derivative(u[:2], t[:2]),
                          np.gradient(u[:2], t[:2], axis=0))
