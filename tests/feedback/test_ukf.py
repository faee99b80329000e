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
