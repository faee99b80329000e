"""The UKF against the true state of the simulated rig (plant_sim)."""

from __future__ import annotations

import numpy as np
import pytest

from flexinv.client.controller import FeedforwardController
from flexinv.plant_sim.effects import PlantEffects
from flexinv.plant_sim.plant import Plant
from flexinv.solvers.ukf import UKF, NativeFunction, UKFOptions


def _track(exact, effects, q_true0, q_ukf0, n=None, options=None, seed=3):
    """Stream the exact feedforward on the plant; run the UKF beside it (open loop)."""
    m, res = exact.model, exact.result
    plant = Plant(m, effects, seed=seed)
    sample = plant.reset(q_true0)
    ukf = UKF(m, options)
    ukf.reset(q_ukf0)
    ff = FeedforwardController()
    ff.reset(m, res)
    n = n or res.t.size
    err = np.zeros((n, 6))
    cres = np.zeros(n)
    u_prev = None
    from flexinv.client.controller import Measurement

    for k in range(n):
        if k:
            u = sample.currents if u_prev is None else 0.5 * (sample.currents + u_prev)
            ukf.step(np.concatenate([sample.encoders, sample.curvatures]), u)
        u_prev = sample.currents.copy()
        err[k] = ukf.x_i - plant.x_i
        cres[k] = np.abs(np.array(m.c(ukf.q))).max()
        sp = ff.step(Measurement(k, res.t[k], sample.encoders, sample.curvatures,
                                 sample.currents, sample.r_true))
        sample = plant.step(sp.position, sp.velocity, sp.current)
    return err, cres, ukf


def test_noise_free_filter_reproduces_the_plant_state(exact):
    # same model, no friction, electrics, noise: the filter's prediction is the plant's
    q0 = exact.result.q[0]
    err, cres, _ = _track(exact, PlantEffects.ideal(friction=False, electrics=False), q0, q0)
    assert np.abs(err[:, :3]).max() < 1e-6  # m (one RK4 step vs the plant's 3 substeps)
    assert np.abs(err[:, 3:]).max() < 2e-4  # m/s
    assert cres.max() < 1e-10


def test_converges_from_a_wrong_initial_deformation_and_tracks_the_true_state(exact):
    q_true = exact.result.q[0].copy()
    q_true[0] = 2e-3  # the plant starts with a 2 mm tip deflection (free vibration)
    q_ukf = exact.result.q[0].copy()  # the filter believes it is undeformed
    err, cres, ukf = _track(exact, PlantEffects(electrics=False), q_true, q_ukf)
    assert abs(err[0, 0]) == pytest.approx(2e-3)
    # within 50 ms the deformation error falls below a tenth of the initial one, and stays
    assert np.abs(err[100:, 0]).max() < 2e-4
    rms = np.sqrt((err[400:] ** 2).mean(axis=0))
    per_gauge = 1e-4  # plant noise per gauge as tip deflection [m]
    assert rms[0] < per_gauge  # filtered below the single-gauge noise
    assert rms[1] < 2e-6 and rms[2] < 2e-6  # encoders (1 um quantisation)
    assert rms[3] < 0.03  # deflection velocity [m/s] (true peak ~0.1 m/s)
    assert rms[4] < 2e-3 and rms[5] < 2e-3  # slider velocities [m/s] (peak ~1 m/s)
    assert cres.max() < 1e-10  # every estimate lies on the constraint manifold
    # the friction estimate has the sign of the friction at rest (small) and is bounded
    assert np.all(np.abs(ukf.disturbance) < 10)


def test_native_function_matches_the_interpreted_function(exact):
    ukf = UKF(exact.model)
    ukf.reset(exact.result.q[0])
    rng = np.random.default_rng(0)
    z = ukf.z + rng.normal(scale=1e-4, size=ukf.n_z)
    packed = np.concatenate([z, ukf.P.ravel(order="F"), [0.3, -0.2],
                             [0.4331, 0.0619, 1e-3, 2e-3], ukf.q[3:]])
    nf = NativeFunction(ukf.step_function)
    ref = np.array(nf.fn(packed)).ravel()
    np.testing.assert_allclose(nf(packed), ref, rtol=1e-12, atol=1e-14)


def test_measurement_noise_follows_the_gauge_coefficients(exact):
    from flexinv.solvers.forward_model import forward_model
    from flexinv.solvers.ukf import noise_matrices

    m = exact.model
    _, R = noise_matrices(m, forward_model(m), UKFOptions())
    coeff = np.array(m.constants["kappa_coeff"])
    np.testing.assert_allclose(np.sqrt(np.diag(R))[2:], coeff * 1e-4)


# ----------------------------------------------------------- a document's robot: 2 modes
ARM_LINE = {"kind": "line", "start": [0.45, 0.0], "end": [0.42, 0.06], "t_start": 0.1,
            "duration": 0.3}


@pytest.fixture(scope="module")
def arm_exact():
    from flexinv.solvers.tasks import solve_task

    return solve_task({"schema": "flexinv.task/1", "model": {"name": "two_link_arm"},
                       "method": "exact", "trajectory": ARM_LINE, "horizon": "auto",
                       "sample_time": 0.0005})


def test_measurement_noise_of_gauges_reading_several_modes(arm_exact):
    """A gauge on a link with several modes reads kappa = sum_m phi_m''(x) q_m: its noise
    scales with sum_m |phi_m''(x)|, computed here from the forearm's Ritz modes."""
    from flexinv.solvers.forward_model import forward_model
    from flexinv.solvers.ukf import noise_matrices

    m = arm_exact.model
    _, R = noise_matrices(m, forward_model(m), UKFOptions())
    phi2 = np.array(m.constants["kappa_coeff"]).reshape(1, 2)  # 1 gauge, 2 modes
    assert np.all(phi2 != 0)
    np.testing.assert_allclose(np.sqrt(np.diag(R))[2:], np.abs(phi2).sum(axis=1) * 1e-4,
                               rtol=1e-14)
    # the sensor map is the model's own: curvature = G q on random poses
    G = m.strain_map()
    q = np.random.default_rng(0).normal(scale=0.05, size=m.n_q)
    np.testing.assert_allclose(G @ q, np.array(m.sensors(q)[1]).ravel(), rtol=1e-12)


def test_the_filter_tracks_the_arms_two_modes_with_a_consistent_covariance(arm_exact):
    """The arm (a flexible forearm of 2 polynomial modes, 1 strain gauge, 2 rotary joints)
    on the simulated rig with its default effects (joint friction, 22-bit encoders, 1 %
    gauge noise): the UKF beside the feedforward follows the true state of the plant, and
    its normalized estimation error squared (NEES, e^T P^-1 e over [q_i, q_i'], expected
    value 8) is at most its expectation: the covariance is consistent or conservative."""
    from flexinv.client.controller import FeedforwardController, Measurement

    m, res = arm_exact.model, arm_exact.result
    plant = Plant(m, PlantEffects(), seed=3)
    q_true = res.q[0].copy()
    q_true[m.elastic[0]] = 2e-3  # a 2 mm deflection of the first mode, not in the filter
    sample = plant.reset(q_true)
    ukf = UKF(m)
    ukf.reset(res.q[0])
    ff = FeedforwardController()
    ff.reset(m, res)
    n, ni = res.t.size, ukf.n_i
    err, nees, x_true = np.zeros((n, 2 * ni)), np.zeros(n), np.zeros((n, 2 * ni))
    u_prev = None
    for k in range(n):
        if k:
            ukf.step(np.concatenate([sample.encoders, sample.curvatures]),
                     0.5 * (sample.currents + u_prev))
        u_prev = sample.currents.copy()
        x_true[k] = plant.x_i
        err[k] = ukf.x_i - plant.x_i
        nees[k] = err[k] @ np.linalg.solve(ukf.P[:2 * ni, :2 * ni], err[k])
        sp = ff.step(Measurement(k, res.t[k], sample.encoders, sample.curvatures,
                                 sample.currents, sample.r_true))
        sample = plant.step(sp.position, sp.velocity, sp.current)
    names = [m.q_names[i] for i in ukf.fm.partition.independent]
    assert names == ["forearm_q1", "forearm_q2", "a1", "a2"]
    assert abs(err[0, 0]) == pytest.approx(2e-3)
    late = slice(100, None)  # after 50 ms
    e_max, rms = np.abs(err[late]).max(axis=0), np.sqrt((err[late] ** 2).mean(axis=0))
    assert e_max[0] < 1e-3 and rms[0] < 2e-4  # first mode [m]: true peak below
    assert np.abs(x_true[:, 0]).max() > 5 * rms[0]  # ... which is well above the error
    assert e_max[1] < 1e-4 and rms[1] < 3e-5  # second mode [m]
    assert e_max[2] < 3e-6 and e_max[3] < 3e-6  # joints [rad] (1.5 urad encoders)
    assert rms[4] < 0.02 and rms[5] < 0.01  # modal velocities [m/s]
    assert rms[6] < 5e-3 and rms[7] < 0.03  # joint velocities [rad/s]
    assert nees[late].mean() < 2 * ni  # consistent or conservative (expected 8)
    assert np.percentile(nees[late], 95) < 15.5  # chi^2(8) 95 %: 15.5


def test_lqr_on_the_arms_estimate_runs_on_the_ideal_rig(arm_exact):
    """The LQR on the UKF estimate (Fig. 8) closes the loop over the arm's 2 modes: on the
    ideal rig (no friction, electrics, quantisation or noise), started from a filter that
    knows the start state, it tracks the line closer than the feedforward alone (measured
    0.057 mm against 0.158 mm). With the rig's electrics or joint friction on it does not
    run: the elbow's effective inertia at rest is small (the flexible forearm clamped to it,
    2.4e-4 kg m^2), so the accelerations Eq. 44 makes of the LQR's current corrections step
    the elbow's setpoint or let it drift off (a following error above 10 mrad)."""
    from flexinv.client.feedback import FeedbackOptions, LQRController
    from flexinv.client.rig_loop import simulate

    std = (1e-5, 1e-5, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4, 1e-4, 0.01, 0.01)
    ff = simulate(arm_exact, plant=PlantEffects.ideal(), seed=1)
    lqr = simulate(arm_exact, plant=PlantEffects.ideal(), seed=1,
                   controller=LQRController(options=FeedbackOptions(initial_std=std)))
    assert ff["complete"] and lqr["complete"] and lqr["rig_state"] == "done"
    assert lqr["e_max"] < 0.5 * ff["e_max"]


def test_lqr_through_the_current_alone_runs_the_arm_with_its_default_effects(arm_exact):
    """With the rig's default effects (joint friction, motor electrics, 22-bit encoders, 1 %
    gauge noise) and the filter's default start, the LQR whose accelerations (Eq. 44) are
    integrated into the setpoints is stopped (the elbow's acceleration per ampere at rest,
    with the forearm's 2 modes free, is 4158 rad/s^2/A, its rigid inertia would give 14):
    the measured run is refused at setpoint 2 (a 0.2 mrad step). With the setpoints the
    feedforward's and the LQR acting through the current alone it runs, and it takes up the
    friction the feedforward leaves (measured 0.45 mm against the feedforward's 4.6 mm)."""
    from flexinv.client.feedback import FeedbackOptions, LQRController
    from flexinv.client.rig_loop import simulate

    ff = simulate(arm_exact, seed=1)
    lqr = simulate(arm_exact, seed=1, controller=LQRController(
        options=FeedbackOptions(integrate="feedforward")))
    assert ff["complete"] and lqr["complete"] and lqr["rig_state"] == "done"
    assert lqr["e_max"] < 0.25 * ff["e_max"]
