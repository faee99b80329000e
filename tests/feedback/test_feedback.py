"""The LQR and FL controllers: the static law against the inversion, closed loops on the
simulated rig."""

from __future__ import annotations

import numpy as np
import pytest

from flexinv.client.controller import FeedforwardController
from flexinv.client.experiments_feedback import run_closed_loop
from flexinv.client.feedback import FLController, LQRController, make_controller
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.plant import Plant
from flexinv.solvers.feedback_linearization import error_dynamics_poles, fl_law


def test_fl_law_on_the_planned_state_gives_the_inversion_inputs(redefined_075):
    # Eq. 24 with v = r_d'' at the redefined inversion's own states is that inversion
    m, res = redefined_075.model, redefined_075.result
    traj = __import__("flexinv.solvers.trajectories", fromlist=["x"]).trajectory_from_document(
        redefined_075.task["trajectory"], m.n_r)
    law = fl_law(m, 0.75)
    d = traj.evaluate(res.t, 2)
    for k in (0, 2100, 2600, 3500):
        u, lam, qdd, r_re, r_re1 = (np.array(a).ravel() for a in law(
            res.q[k], res.qd[k], d[0][k], d[1][k], d[2][k], [10.0, 10.0]))
        np.testing.assert_allclose(u, res.u[k], atol=1e-7)
        np.testing.assert_allclose(qdd, res.qdd[k], atol=1e-6)
        np.testing.assert_allclose(r_re, d[0][k], atol=1e-9)


def test_error_dynamics_of_the_paper_gains():
    # s^2 + 10 s + 10: real poles -5 +- sqrt(15) (slowest -1.13 1/s, 0.89 s)
    np.testing.assert_allclose(sorted(error_dynamics_poles(10, 10).real),
                               [-5 - np.sqrt(15), -5 + np.sqrt(15)])
    np.testing.assert_allclose(error_dynamics_poles(400, 40), [-20, -20], atol=1e-6)


def _run(ctl, solved, payload=0.0, effects=None, seed=1):
    m, res = solved.model, solved.result
    eff = effects or PlantEffects(payload=payload, electrics=False)
    return run_closed_loop(ctl, m, res, Plant(m, eff, seed=seed))


def test_lqr_reduces_the_payload_error_of_the_feedforward(exact):
    ff = _run(FeedforwardController(), exact, payload=0.4).errors()
    lqr_run = _run(LQRController(), exact, payload=0.4)
    lqr = lqr_run.errors()
    assert not lqr_run.diverged
    assert lqr["e_rms"] < 0.6 * ff["e_rms"]
    assert lqr["e_max"] < ff["e_max"]


def test_lqr_without_noise_and_payload_reproduces_the_feedforward(exact):
    eff = PlantEffects.ideal(friction=False, electrics=False)
    run = _run(LQRController(), exact, effects=eff)
    ff = _run(FeedforwardController(), exact, effects=eff)
    assert run.errors()["e_max"] < 2e-5
    assert np.abs(run.setpoints["position"] - ff.setpoints["position"]).max() < 2e-5


def test_fl_tracks_the_redefined_output_on_the_nominal_rig(redefined_075):
    ctl = FLController(0.75, 10.0, 10.0)
    run = _run(ctl, redefined_075, effects=PlantEffects.ideal(electrics=False))
    assert not run.diverged
    # exact end-effector error = redefinition error (about 1 mm at w = 0.75) + control
    red_err = redefined_075.result.diagnostics["tracking_error_exact_max"]
    assert run.errors()["e_max"] < red_err + 1e-3


def test_lqr_gain_depends_on_the_estimated_gap_only(exact):
    ctl = LQRController()
    ctl.reset(exact.model, exact.result)
    K0 = ctl.gain()
    ctl.z[1:3] += 0.1  # shift both sliders of the estimate
    np.testing.assert_allclose(ctl.gain(), K0)


def test_make_controller_names():
    assert make_controller("ff").__class__.__name__ == "FeedforwardController"
    assert isinstance(make_controller("lqr"), LQRController)
    fl = make_controller("fl", w=0.3, P=1.0, D=2.0)
    assert (fl.w, fl.P_gain, fl.D_gain) == (0.3, 1.0, 2.0)
    with pytest.raises(Exception, match="unknown controller"):
        make_controller("pid")


def test_lqr_at_rest_on_the_rig_with_friction_keeps_the_beam_still(exact):
    # Coulomb friction changes sign at every slider reversal; a slow disturbance state of
    # the UKF left it in the elastic estimate and the LQR closed a limit cycle through it
    # (1 mm of tip deflection at 10 Hz before the motion started). No noise, no payload:
    # before the motion (t < 0.9 s) the feedforward keeps the beam exactly still; LQR
    # still lets a slow oscillation grow (0.13 mm by 0.9 s), the old code 1.1 mm.
    run = _run(LQRController(), exact, effects=PlantEffects.ideal(friction=True))
    rest = run.t < 0.9
    iq = exact.model.elastic[0]
    assert not run.diverged
    assert np.abs(run.q_true[rest, iq]).max() < 3e-4  # old code: 1.1e-3 m


def test_the_in_process_rig_takes_the_finite_element_plant(exact):
    from flexinv.client.rig_loop import PlantRig
    from flexinv.plant_sim.fe_plant import FEPlant

    plant = FEPlant(exact.model, PlantEffects(), seed=0)
    rig = PlantRig.around(plant, check_setpoints=False)
    assert rig.plant is plant


@pytest.mark.slow
def test_lqr_halves_the_payload_error_on_the_default_rig(exact):
    # the default simulated rig (friction, electrics at the model's supply, noise), the
    # unmodelled 0.4 kg payload, one seed: LQR at most half the feedforward's e_max
    eff = PlantEffects(payload=0.4)
    ff = _run(FeedforwardController(), exact, effects=eff, seed=0)
    lqr = _run(LQRController(), exact, effects=eff, seed=0)
    assert not lqr.diverged
    assert lqr.errors()["e_max"] <= 0.5 * ff.errors()["e_max"]


def test_default_gains_halve_the_payload_error_on_the_default_rig(exact):
    # The plant's default effects (friction, motor electrics at the model's supply, noise)
    # and the unmodelled 0.4 kg payload: LQR and FL, each with its default gains, on the
    # exact feedforward (for FL: the adapted line, reference r_re(q_ff; w)) leave at most
    # half the feedforward's e_max. The paper's FL gains P = D = 10 (the old default) leave
    # about three times the feedforward's error here.
    eff = PlantEffects(payload=0.4)
    ff = _run(FeedforwardController(), exact, effects=eff)
    assert not ff.diverged
    for ctl in (LQRController(), FLController()):
        run = _run(ctl, exact, effects=eff)
        assert not run.diverged, ctl.name
        assert run.errors()["e_max"] <= 0.5 * ff.errors()["e_max"], ctl.name

