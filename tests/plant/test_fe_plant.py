"""The finite-element plant (Exudyn ANCF cable) against the reduced model it checks.

References are computed here independently: the reduced model's locked-slider bending
frequency from the linearization of its M and K on the null space of its constraint
Jacobian with the sliders held (not from its ``f_bend_locked`` constant), and the damping
ratio zeta of the model file. The FE side is Exudyn's own eigenvalue solver and its time
integration.
"""

from __future__ import annotations

import gc
import math
import threading

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import zenoh
from plant_helpers import SHORT, solved

from flexinv.client.experiments import line_task
from flexinv.client.rig_report import report
from flexinv.client.rig_stream import spawned_sim, stream
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.fe_plant import (
    FEOptions,
    FEPlant,
    locked_slider_frequencies,
    simulate_prescribed_fe,
)
from flexinv.plant_sim.plant import Plant
from flexinv.solvers.result import InversionResult
from flexinv.solvers.tasks import solve_task
from flexinv.zenoh_config import zenoh_config

START = np.array([0.0, -0.55])


def reduced_locked_frequency(model, q0: np.ndarray) -> float:
    """sqrt(K / M) / 2 pi of the reduced model linearized at q0 with s1, s2 held [Hz]:
    M and K projected on the null space of the constraint Jacobian of the free
    coordinates [qe, a1, a2]."""
    M = np.array(model.M(q0))
    K = np.array(ca.Function("K", [model.q_sym], [ca.hessian(model.V_expr, model.q_sym)[0]])(q0))
    C = np.array(model.C(q0))
    free = model.index(["qe", "a1", "a2"])
    N = scipy.linalg.null_space(C[:, free])
    assert N.shape == (3, 1)
    Mr = N.T @ M[np.ix_(free, free)] @ N
    Kr = N.T @ K[np.ix_(free, free)] @ N
    return math.sqrt(Kr[0, 0] / Mr[0, 0]) / (2 * math.pi)


@pytest.mark.parametrize("payload, nominal", [(0.0, 3.4968), (0.4, 2.764)])
def test_locked_slider_bending_frequency(robot, payload, nominal):
    q0 = robot.ik_guess(START)
    f_reduced = reduced_locked_frequency(robot.with_payload(payload), q0)
    assert f_reduced == pytest.approx(nominal, rel=2e-4)
    f_fe = locked_slider_frequencies(robot, q0, FEOptions(elements=8), payload=payload)
    assert f_fe[0] == pytest.approx(f_reduced, rel=1e-3)
    # the next FE mode lies far above: the reduced model's one mode is the one that matters
    assert f_fe[1] > 10 * f_fe[0]


def test_fe_frequency_converges_from_above_with_the_element_count(robot):
    """A conforming FE model's eigenvalue decreases monotonically under mesh refinement,
    towards a value below the reduced model's (a Rayleigh quotient of one assumed shape,
    an upper bound of the continuous beam's)."""
    q0 = robot.ik_guess(START)
    f = [locked_slider_frequencies(robot, q0, FEOptions(elements=n))[0] for n in (2, 4, 8, 16)]
    assert all(a > b for a, b in zip(f, f[1:], strict=False))
    assert f[-1] < reduced_locked_frequency(robot, q0)


@pytest.fixture(scope="module")
def exact_line():
    return solved("exact", None)


@pytest.fixture(scope="module")
def rigid_line():
    return solved("rigid", None)


@pytest.fixture(scope="module")
def exact_run(exact_line):
    return simulate_prescribed_fe(exact_line.model, exact_line.result)


def test_prescribed_run_holds_sliders_and_loop_closure(exact_line, exact_run):
    run, res = exact_run, exact_line.result
    assert run.success, run.message
    np.testing.assert_array_equal(run.t, res.t)
    act = exact_line.model.actuated
    np.testing.assert_allclose(run.sliders, res.q[:, act], rtol=0, atol=1e-12)
    assert run.closure.max() < 1e-9
    assert run.joint_A.max() < 1e-9
    # the run moved: the closure is checked over a real motion, not at rest
    assert np.ptp(run.r[:, 0]) > 0.19


def test_exact_feedforward_beats_rigid_on_the_fe_plant(exact_line, rigid_line, exact_run):
    e_exact = exact_run.tracking_error(exact_line.result.r_desired)["e_max"]
    rigid_run = simulate_prescribed_fe(rigid_line.model, rigid_line.result)
    assert rigid_run.success, rigid_run.message
    e_rigid = rigid_run.tracking_error(rigid_line.result.r_desired)["e_max"]
    assert e_rigid > 5e-3
    assert e_exact < e_rigid / 20
    # on the reduced model itself the exact feedforward is exact: what remains on the FE
    # plant is the reduced model's error, far above the inversion's own
    e_model = np.linalg.norm(exact_line.result.r - exact_line.result.r_desired, axis=1).max()
    assert e_model < 1e-6 < e_exact


def test_time_step_convergence_is_second_order(exact_line):
    runs = [simulate_prescribed_fe(exact_line.model, exact_line.result,
                                   FEOptions(elements=4, steps_per_sample=k))
            for k in (1, 2, 4, 8)]
    assert all(r.success for r in runs)
    d = [np.abs(a.r - b.r).max() for a, b in zip(runs, runs[1:], strict=False)]
    assert d[0] > d[1] > d[2] > 0
    orders = [math.log2(a / b) for a, b in zip(d, d[1:], strict=False)]
    for p in orders:
        assert 1.7 < p < 2.3  # generalized-alpha is second order


def _decay_result(model, q0: np.ndarray, duration: float, ts: float = 5e-4) -> InversionResult:
    """A 'result' that holds the sliders still: the free decay from the pose q0."""
    t = np.arange(int(round(duration / ts)) + 1) * ts
    n = t.size
    q = np.tile(q0, (n, 1))
    z = np.zeros((n, model.n_q))
    return InversionResult(True, 0, "", "rest", t, q, z, z, np.zeros((n, model.n_u)),
                           np.zeros((n, model.n_c)), np.zeros((n, 2)), np.zeros((n, 2)),
                           {"q": model.q_names, "actuated": list(model.structure.actuated)})


def test_free_decay_has_the_models_damping_ratio(robot):
    """Locked sliders, link 2 released from the assumed-mode deflection phi qe: the tip
    oscillates at the first FE frequency with the reduced model's damping ratio zeta."""
    rest = robot.ik_guess(START)
    qe = 1e-3
    # a1r = a1 - phi'(0) qe held: the chord, and so the joint L, stay where they are
    q0 = rest + np.array([qe, 0.0, 0.0, robot.constants["phi_d0"] * qe, 0.0])
    res = _decay_result(robot, q0, 3.0)
    run = simulate_prescribed_fe(robot, res, FEOptions(elements=8))
    assert run.success, run.message
    a1r = q0[3] - robot.constants["phi_d0"] * qe
    normal = np.array([math.sin(a1r), -math.cos(a1r)])  # R(a1r) [0, 1]
    tip_rest = np.array([q0[1], 0.0]) - robot.parameters["l2"] * np.array(
        [math.cos(a1r), math.sin(a1r)])
    v = (run.r - tip_rest) @ normal
    assert v[0] == pytest.approx(qe, rel=1e-9)
    # peaks of the deflection after the higher modes have died out (t > 0.5 s)
    k = np.flatnonzero((v[1:-1] > v[:-2]) & (v[1:-1] >= v[2:])) + 1
    k = k[run.t[k] > 0.5]
    assert k.size >= 8
    period = np.diff(run.t[k]).mean()
    f_fe = locked_slider_frequencies(robot, rest)[0]
    assert 1 / period == pytest.approx(f_fe, rel=2e-3)
    delta = math.log(v[k[0]] / v[k[-1]]) / (k.size - 1)
    zeta = delta / math.sqrt(4 * math.pi**2 + delta**2)
    assert zeta == pytest.approx(robot.parameters["zeta"], rel=0.03)


def test_invalid_input_names_the_field(robot, exact_line):
    with pytest.raises(ValueError, match="elements"):
        FEOptions(elements=1)
    with pytest.raises(ValueError, match="spectral_radius"):
        FEOptions(spectral_radius=1.0)
    res = exact_line.result
    moving = InversionResult(True, 0, "", "exact", res.t, res.q, res.qd + 1.0, res.qdd,
                             res.u, res.lam, res.r, res.r_desired, res.names)
    with pytest.raises(ValueError, match=r"qd\[0\]"):
        simulate_prescribed_fe(robot, moving)
    with pytest.raises(ValueError, match="model"):
        from flexinv.solvers.model import load_model

        simulate_prescribed_fe(load_model("cart_flexible_beam"), res)


# --------------------------------------------------------------------------------------
# the FE rig with the drives (the reduced plant's step interface)
# --------------------------------------------------------------------------------------

def test_fe_plant_readings_at_a_deflected_pose(robot):
    """Reset in the assumed-mode deflection: the chain coordinates read back from the FE
    state are the pose, and the gauges read the reduced model's phi''(x_k) qe (the cubic
    elements hold the piecewise-cubic static shape exactly)."""
    rest = robot.ik_guess(START)
    qe = 2e-3
    q0 = rest + np.array([qe, 0.0, 0.0, robot.constants["phi_d0"] * qe, 0.0])
    plant = FEPlant(robot, PlantEffects(curvature_noise=0.0, encoder_resolution=0.0))
    s = plant.reset(q0)
    np.testing.assert_allclose(s.q_true, q0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.curvatures, np.array(robot.constants["kappa_coeff"]) * qe,
                               rtol=1e-4)
    # the FE rig starts in the linear deflection A + R(a1r) [x, phi(x) qe] (no
    # foreshortening: the model's output subtracts gamma qe^2 along the chord)
    a1r = rest[3]
    tip = np.array([q0[1], 0.0]) + np.array([[-math.cos(a1r), math.sin(a1r)],
                                             [-math.sin(a1r), -math.cos(a1r)]]) @ np.array(
        [robot.parameters["l2"], qe])
    np.testing.assert_allclose(s.r_true, tip, rtol=0, atol=1e-12)
    r_model = np.array(robot.r(q0, 1.0)).ravel()
    assert np.linalg.norm(s.r_true - r_model) == pytest.approx(
        robot.constants["gamma"] * qe**2, rel=1e-6)


def _run(plant, res):
    act = [res.names["q"].index(n) for n in res.names["actuated"]]
    plant.reset(res.q[0])
    out, closure = [], 0.0
    for k in range(res.t.size - 1):
        out.append(plant.step(res.q[k, act], res.qd[k, act], res.u[k]))
        if k % 100 == 0:
            closure = max(closure, plant.constraint_residual())
    return out, closure


def test_fe_plant_with_the_drives_against_the_reduced_plant():
    """The same drives and effects on both plants: the actuators follow alike (the drives
    see nearly the same loads), and the FE end-effector departs from the FE rig with
    ideal actuators by no more than the drives' own error on the reduced plant."""
    st = solved("exact", SHORT)
    res, model = st.result, st.model
    effects = PlantEffects(v_max=60.0)
    fe, closure = _run(FEPlant(model, effects, seed=0), res)
    red, _ = _run(Plant(model, effects, seed=0), res)
    assert closure < 1e-9
    act = model.actuated
    q_fe = np.array([s.q_true for s in fe])
    q_red = np.array([s.q_true for s in red])
    e_act_fe = np.abs(q_fe[:, act] - res.q[1:, act]).max(axis=0)
    e_act_red = np.abs(q_red[:, act] - res.q[1:, act]).max(axis=0)
    np.testing.assert_allclose(e_act_fe, e_act_red, rtol=0.15)
    r_fe = np.array([s.r_true for s in fe])
    r_red = np.array([s.r_true for s in red])
    e_red = np.linalg.norm(r_red - res.r_desired[1:], axis=1).max()
    ideal = simulate_prescribed_fe(model, res)
    assert np.linalg.norm(r_fe - ideal.r[1:], axis=1).max() < 2 * e_red
    # and the FE plant is not the reduced model: its end-effector error is the larger
    assert np.linalg.norm(r_fe - res.r_desired[1:], axis=1).max() > 2 * e_red


def test_fe_plant_friction_opposes_the_motion(robot):
    """Open loop, a constant current on motor 1: friction (in the implicit step) must slow
    the slider, not speed it up."""
    q0 = robot.ik_guess(START)
    travel = {}
    for friction in (False, True):
        plant = FEPlant(robot, PlantEffects(electrics=False, friction=friction,
                                            encoder_resolution=0.0), cascade=False)
        plant.reset(q0)
        for _ in range(200):
            s = plant.step(np.zeros(2), np.zeros(2), np.array([0.2, 0.0]))
        travel[friction] = s.q_true[1] - q0[1]
    assert travel[False] > travel[True] > 0


def test_flexinv_sim_runs_the_fe_plant_over_zenoh():
    st = solved("exact", SHORT)
    with spawned_sim("t_fe", "lockstep", effects={"v_max": 60.0},
                     sim_args=("--plant", "fe", "--elements", "6")) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            rec = stream(st.result, st.model, "t_fe", session=session, reset=True, seed=1)
    rep = report(rec, st.result, st.model)
    assert rep["complete"] and rep["underruns"] == 0
    # the FE rig's error (about 0.26 mm), not the reduced plant's (about 0.06 mm)
    assert 0.15e-3 < rep["e_max"] < 0.5e-3


def _fe_threads() -> int:
    return sum(t.name == "fe-plant" for t in threading.enumerate())


def test_fe_plant_reset_reproduces_and_close_stops_the_integration(robot):
    st = solved("exact", SHORT)
    res = st.result
    before = _fe_threads()
    plant = FEPlant(robot, PlantEffects(v_max=60.0), seed=3)
    runs = []
    for _ in range(2):
        plant.reset(res.q[0])
        runs.append(np.array([plant.step(res.q[k, 1:3], res.qd[k, 1:3], res.u[k]).curvatures
                              for k in range(50)]))
    np.testing.assert_array_equal(runs[0], runs[1])  # same seed, same noise, same physics
    assert _fe_threads() == before + 1  # a reset replaces the integration
    plant.close()
    assert _fe_threads() == before
    plant.reset(res.q[0])
    del plant
    gc.collect()  # __del__ closes: it joins the thread
    assert _fe_threads() == before


def test_geometric_stiffening_option_removes_the_fe_residual(exact_line, exact_run):
    """With the model option the exact feedforward accounts for the axial inertial load
    that stiffens the FE beam: the FE rig with the sliders prescribed follows it to within
    0.02 mm, where the linear model's feedforward leaves more than 0.2 mm."""
    doc = line_task("exact")
    doc["model"]["options"] = {"geometric_stiffening": True}
    stiff = solve_task(doc)
    assert stiff.result.success and stiff.id != exact_line.id
    run = simulate_prescribed_fe(stiff.model, stiff.result)
    assert run.success, run.message
    e_stiff = run.tracking_error(stiff.result.r_desired)["e_max"]
    e_linear = exact_run.tracking_error(exact_line.result.r_desired)["e_max"]
    assert e_linear > 2e-4
    assert e_stiff < 2e-5


def test_flexinv_sim_runs_the_fe_plant_on_the_realtime_clock():
    """``flexinv sim --plant fe --clock realtime``: the FE plant stepped at absolute 0.5 ms
    ticks delivers every sample once and in order, and the run is the FE rig's."""
    st = solved("exact", SHORT)
    with spawned_sim("t_fe_rt", "realtime", effects={"v_max": 60.0},
                     sim_args=("--plant", "fe", "--elements", "6")) as ep:
        with zenoh.open(zenoh_config(connect=(ep,))) as session:
            rec = stream(st.result, st.model, "t_fe_rt", session=session, clock="realtime",
                         reset=True, timeout=20.0)
    rep = report(rec, st.result, st.model)
    assert rep["complete"] and rep["rig_state"] == "done"
    assert np.array_equal(rec.k, np.arange(rec.k[0], rec.k[0] + rec.k.size))
    assert rec.k.size >= st.result.t.size - 1
    assert 0.15e-3 < rep["e_max"] < 0.5e-3


def test_cli_rig_passes_the_plant_to_the_spawned_sim(tmp_path):
    """``flexinv rig --sim lockstep --plant fe --elements 6`` runs the FE rig (its error,
    about 0.26 mm, not the reduced plant's, about 0.06 mm); ``--elements`` alone is
    refused."""
    import json
    import subprocess
    import sys

    res_path, rep_path = tmp_path / "res.json", tmp_path / "rep.json"
    res_path.write_text(json.dumps(solved("exact", SHORT).document()))
    cli = [sys.executable, "-m", "flexinv.client.cli", "-q", "rig", str(res_path), "--rig",
           "t_cli_fe", "--sim", "lockstep", "--effect", "v_max=60"]
    subprocess.run(cli + ["--plant", "fe", "--elements", "6", "--report", str(rep_path)],
                   check=True, timeout=300)
    rep = json.loads(rep_path.read_text())
    assert rep["complete"] and 0.15e-3 < rep["e_max"] < 0.5e-3
    bad = subprocess.run(cli + ["--elements", "6"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode != 0 and "--elements needs --plant fe" in bad.stderr
