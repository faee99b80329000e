"""LQR design (Sect. 4.1.2): gains against an analytic answer and the Riccati residual, the
gain schedule's dependence on the slider gap only."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from flexinv.solvers.forward_model import forward_model
from flexinv.solvers.lqr import (
    LQRDesignOptions,
    are_residual,
    design_at,
    design_schedule,
    lqr_gain,
)
from flexinv.solvers.model import load_model


@pytest.mark.parametrize("q1, q2, r", [(1.0, 0.0, 1.0), (4.0, 1.0, 0.5), (1e4, 0.0, 1e-4)])
def test_double_integrator_gain_matches_the_analytic_solution(q1, q2, r):
    # x'' = u, J = int q1 x^2 + q2 x'^2 + r u^2: K = [sqrt(q1/r), sqrt(q2/r + 2 sqrt(q1/r))]
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    K, P = lqr_gain(A, B, np.diag([q1, q2]), np.array([[r]]))
    k1 = np.sqrt(q1 / r)
    np.testing.assert_allclose(K.ravel(), [k1, np.sqrt(q2 / r + 2 * k1)], rtol=1e-9)
    assert are_residual(A, B, np.diag([q1, q2]), np.array([[r]]), P) < 1e-10


@pytest.fixture(scope="module")
def robot():
    return load_model("flexible_parallel_robot")


@pytest.fixture(scope="module")
def schedule(robot):
    return design_schedule(robot, [0.0, -0.55], [0.2, -0.35])


def test_schedule_has_101_stable_poses_over_the_reference_line(schedule):
    assert schedule.K.shape == (101, 2, 6)
    assert np.all(np.diff(schedule.parameter) > 0)
    # the line's own gaps (0.371 m at the start, 0.520 m at the end) lie inside
    assert schedule.parameter[0] < 0.371 < 0.520 < schedule.parameter[-1]
    assert schedule.closed_loop_eigenvalues.real.max() < 0
    np.testing.assert_allclose(schedule.poses[:, 0], 0.0)  # zero deformation


def test_robot_gain_solves_the_riccati_equation(robot, schedule):
    fm = forward_model(robot)
    q = schedule.poses[50]
    A, B, C = fm.linearize(q, 1.0)
    # the sliders give A zero eigenvalues (rigid-body modes); (A, B) is still stabilizable
    assert np.sum(np.abs(np.linalg.eigvals(A)) < 1e-9) == 4
    K, P, ev = design_at(fm, q, LQRDesignOptions())
    assert are_residual(A, B, C.T @ C, LQRDesignOptions().r_weight * np.eye(2), P) < 1e-9
    np.testing.assert_allclose(K, schedule.K[50], rtol=1e-12)
    # Q = C^T C has nonzero entries only in the position block (Sect. 4.1.2)
    assert np.all((C.T @ C)[3:, :] == 0)


def test_common_slider_shift_leaves_the_gain_unchanged(robot, schedule):
    fm = forward_model(robot)
    for j in (10, 60):
        q = schedule.poses[j].copy()
        shifted = q.copy()
        shifted[1:3] += 0.137
        K0, _, _ = design_at(fm, q, LQRDesignOptions())
        K1, _, _ = design_at(fm, shifted, LQRDesignOptions())
        np.testing.assert_allclose(K1, K0, rtol=1e-9, atol=1e-9 * np.abs(K0).max())
        # ... while a change of the gap does change it
        other = q.copy()
        other[1] += 0.02
        other = fm.pose(other[[0, 1, 2]], other)
        K2, _, _ = design_at(fm, other, LQRDesignOptions())
        assert np.abs(K2 - K0).max() > 1e-3 * np.abs(K0).max()


def test_interpolated_gain_is_close_to_the_gain_designed_at_that_gap(robot, schedule):
    fm = forward_model(robot)
    # a pose between two grid poses, built independently (other x position)
    q = 0.5 * (schedule.poses[40] + schedule.poses[41])
    q[1:3] += 0.05
    q = fm.pose(q[[0, 1, 2]], q)
    K, _, _ = design_at(fm, q, LQRDesignOptions())
    Ki = schedule.gain(q[1] - q[2])
    assert np.abs(Ki - K).max() < 1e-3 * np.abs(K).max()


def _riccati_by_hamiltonian_schur(A, B, Q, R):
    """Stabilizing Riccati solution from the stable invariant subspace of the Hamiltonian
    (Laub's Schur method), independent of scipy's extended-pencil solver."""
    n = A.shape[0]
    H = np.block([[A, -B @ np.linalg.solve(R, B.T)], [-Q, -A.T]])
    _, Z, sdim = scipy.linalg.schur(H, sort="lhp")
    assert sdim == n
    P = np.linalg.solve(Z[:n, :n].T, Z[n:, :n].T).T
    return 0.5 * (P + P.T)


def test_five_bar_schedule_is_designed_and_its_lqr_runs_on_the_ideal_rig():
    """The five-bar's LQR (two revolute actuators, a closed loop in minimal coordinates):
    with R = 1e-5 I against input gains of tens of rad/s^2 per A, scipy's Riccati solver
    failed at 21 of the 101 poses of a well-posed problem ((A, B) controllable, (A, C)
    observable); the equation scaled by 1/max|R| solves at all of them. Each gain is checked
    against the unscaled equation and its closed loop recomputed from the linearization;
    the lockstep run on the ideal rig tracks closer than the feedforward alone (measured
    0.12 um against 0.61 um)."""
    from flexinv.client.feedback import LQRController
    from flexinv.client.rig_loop import simulate
    from flexinv.plant_sim.effects import PlantEffects
    from flexinv.solvers.tasks import solve_task

    line = {"kind": "line", "start": [0.25, 0.55], "end": [0.32, 0.48], "t_start": 1.0,
            "duration": 0.5, "profile": "poly7"}
    five = solve_task({"schema": "flexinv.task/1", "model": {"name": "five_bar_flexible"},
                       "method": "exact", "trajectory": line, "horizon": "auto",
                       "sample_time": 0.0005})
    controller = LQRController()
    lqr = simulate(five, plant=PlantEffects.ideal(), seed=1, controller=controller)
    sched = controller.schedule
    assert sched.K.shape == (101, 2, 6)
    fm = forward_model(five.model)
    R = LQRDesignOptions().r_weight * np.eye(2)
    for q, K in zip(sched.poses, sched.K, strict=True):
        A, B, C = fm.linearize(q, 1.0)
        assert np.linalg.eigvals(A - B @ K).real.max() < -1.0  # [1/s]
        P = _riccati_by_hamiltonian_schur(A, B, C.T @ C, R)
        assert are_residual(A, B, C.T @ C, R, P) < 1e-8
        np.testing.assert_allclose(K, np.linalg.solve(R, B.T @ P), rtol=1e-6,
                                   atol=1e-6 * np.abs(K).max())
    ff = simulate(five, plant=PlantEffects.ideal(), seed=1)
    assert ff["complete"] and lqr["complete"] and lqr["rig_state"] == "done"
    assert lqr["e_max"] < 0.5 * ff["e_max"]
