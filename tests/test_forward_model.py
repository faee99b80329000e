"""The forward model in minimal form (Eqs. 33 to 38, 42 to 44) against independent answers:
the constrained Lagrange equations solved as one augmented linear system, finite
differences for the linearization, and the closed form of the cart."""

from __future__ import annotations

import numpy as np
import pytest

from flexinv.solvers.forward_model import ForwardModel, forward_model
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.model import load_model
from flexinv.solvers.projections import accelerations


@pytest.fixture(scope="module")
def robot():
    return load_model("flexible_parallel_robot")


@pytest.fixture(scope="module")
def cart():
    return load_model("cart_flexible_beam")


def random_state(fm: ForwardModel, rng: np.random.Generator):
    q0 = InverseModel(fm.model, 1.0).pose([rng.uniform(-0.02, 0.15), rng.uniform(-0.55, -0.4)])
    q_i = fm.split(q0)[0] + rng.normal(0, [2e-3, 1e-2, 1e-2][: fm.n_i])
    q = fm.pose(q_i, q0)
    return q, rng.normal(0, 0.3, fm.n_i), rng.normal(0, 1.0, fm.model.n_u), rng.normal(0, 0.5,
                                                                                        fm.model.n_q)


def augmented_solution(model, q, qd, u, F):
    """q'' and lambda of M q'' = f + B u + F + C^T lambda, C q'' + c'' = 0, by one linear
    solve of the augmented (saddle-point) system: independent of any projection."""
    M = np.array(model.M(q))
    f = np.array(model.f(q, qd)).ravel()
    C = np.array(model.C(q)).reshape(model.n_c, model.n_q)
    eps = 1e-6  # c'' = (d/dt C) qd by a central difference along the motion
    Cp = np.array(model.C(q + eps * qd)).reshape(C.shape)
    Cm = np.array(model.C(q - eps * qd)).reshape(C.shape)
    cdd = ((Cp - Cm) / (2 * eps)) @ qd
    nq, nc = model.n_q, model.n_c
    K = np.block([[M, -C.T], [C, np.zeros((nc, nc))]])
    sol = np.linalg.solve(K, np.concatenate([f + model.B_const @ u + F, -cdd]))
    return sol[:nq], sol[nq:]


@pytest.mark.parametrize("seed", range(5))
def test_dynamics_match_the_augmented_lagrange_equations(robot, seed):
    fm = forward_model(robot)
    q, qd_i, u, F = random_state(fm, np.random.default_rng(seed))
    qd, qdd, lam = (np.array(a).ravel() for a in fm.dynamics(q, qd_i, u, F))
    C = np.array(robot.C(q))
    assert np.abs(C @ qd).max() < 1e-12  # Eq. 33: velocities on the constraint manifold
    qdd_ref, lam_ref = augmented_solution(robot, q, qd, u, F)
    assert np.allclose(qdd, qdd_ref, rtol=1e-6, atol=1e-7)
    assert np.allclose(lam, lam_ref, rtol=1e-6, atol=1e-7)
    # Eqs. 42 to 44 (QR in chain coordinates) give the same accelerations
    assert np.allclose(np.array(fm.accel_qr(q, qd, u, F)).ravel(), qdd, atol=1e-10)
    # and so does the numeric projection module with Gamma = G = C (forward model)
    Mn, f = np.array(robot.M(q)), np.array(robot.f(q, qd)).ravel()
    eps = 1e-6
    cdd = ((np.array(robot.C(q + eps * qd)) - np.array(robot.C(q - eps * qd))) / (2 * eps)) @ qd
    for method in ("partitioning", "qr", "mixed"):
        acc = accelerations(method, Mn, f + robot.B_const @ u + F, C, C, cdd,
                            list(fm.partition.independent))
        assert np.allclose(acc, qdd, rtol=1e-6, atol=1e-7), method


def test_restore_solves_the_constraints_from_a_distant_guess(robot):
    fm = forward_model(robot)
    q0 = InverseModel(robot, 1.0).pose([0.1, -0.45])
    guess = q0.copy()
    guess[3:] += 0.02  # 20 mrad off in both angles
    q_i = fm.split(q0)[0] + np.array([1e-3, 5e-3, -5e-3])
    q = fm.pose(q_i, guess)
    assert np.abs(np.array(robot.c(q))).max() < 1e-12


def test_linearization_matches_finite_differences(robot):
    fm = forward_model(robot)
    q_rest = InverseModel(robot, 1.0).pose([0.05, -0.5])
    A, B, Cout = fm.linearize(q_rest, w=1.0)
    ni = fm.n_i
    x0 = np.concatenate([fm.split(q_rest)[0], np.zeros(ni)])
    u0 = np.zeros(robot.n_u)

    def f(x, u):
        return fm.rhs(x, u, q_rest)[0]

    def r(x):
        return np.array(robot.r(fm.pose(x[:ni], q_rest), 1.0)).ravel()

    h = 1e-6
    A_fd = np.column_stack([(f(x0 + h * e, u0) - f(x0 - h * e, u0)) / (2 * h)
                            for e in np.eye(2 * ni)])
    B_fd = np.column_stack([(f(x0, u0 + h * e) - f(x0, u0 - h * e)) / (2 * h)
                            for e in np.eye(robot.n_u)])
    C_fd = np.column_stack([(r(x0 + h * e) - r(x0 - h * e)) / (2 * h) for e in np.eye(2 * ni)])
    assert np.allclose(A, A_fd, rtol=1e-5, atol=1e-5)
    assert np.allclose(B, B_fd, rtol=1e-6, atol=1e-7)
    assert np.allclose(Cout, C_fd, rtol=1e-6, atol=1e-8)


def test_cart_forward_model_is_the_closed_form(cart):
    """Cart: M [qe'', s''] = [-ke qe - de qe', kF i] with the constant mass matrix of
    the reference rig's specification, Sect. 6, so A and B of Eq. 38 are known in closed form."""
    fm = forward_model(cart)
    A, B, Cout = fm.linearize(np.zeros(2), w=1.0)
    M = np.array([[0.347142857143, 0.375], [0.375, 2.0]])
    Minv = np.linalg.inv(M)
    K = np.diag([96.0, 0.0])
    D = np.diag([cart.constants["de"], 0.0])
    A_ref = np.block([[np.zeros((2, 2)), np.eye(2)], [-Minv @ K, -Minv @ D]])
    B_ref = np.vstack([np.zeros((2, 1)), Minv @ np.array([[0.0], [20.0]])])
    assert np.allclose(A, A_ref, atol=1e-9)
    assert np.allclose(B, B_ref, atol=1e-9)
    assert np.allclose(Cout, [[1.0, 1.0, 0.0, 0.0]])


def test_common_slider_shift_leaves_the_linearization_unchanged(robot):
    """The rig's dynamics depend on the slider gap s1 - s2, not on where both sliders are:
    shifting both by the same amount is a symmetry (the basis of the LQR gain schedule)."""
    fm = forward_model(robot)
    q = InverseModel(robot, 1.0).pose([0.05, -0.5])
    shifted = q.copy()
    shifted[1:3] += 0.17
    A1, B1, _ = fm.linearize(q)
    A2, B2, _ = fm.linearize(shifted)
    assert np.allclose(A1, A2, atol=1e-10) and np.allclose(B1, B2, atol=1e-12)
