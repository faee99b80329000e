"""Trajectory adaptation (end of Sect. 4.2): the adapted result reproduces the exact motion."""

from __future__ import annotations

import numpy as np
import pytest

from flexinv.solvers.adaptation import HermiteSampledTrajectory, solve_adapted
from flexinv.solvers.feedback_linearization import output_derivatives
from flexinv.solvers.options import AdaptedOptions, InversionTask
from flexinv.solvers.trajectories import trajectory_from_document


def test_hermite_trajectory_is_exact_on_a_quintic():
    t = np.linspace(0.0, 1.0, 11)
    c = np.array([0.3, -1.0, 2.0, 0.5, -0.7, 1.1])  # r = sum c_k t^k, degree 5
    p = np.polynomial.Polynomial(c)
    r, r1, r2 = p(t), p.deriv(1)(t), p.deriv(2)(t)
    traj = HermiteSampledTrajectory(t, r, r1, r2)
    tt = np.linspace(0.0, 1.0, 97)
    d = traj.evaluate(tt, order=3)
    for k in range(4):
        np.testing.assert_allclose(d[k][:, 0], p.deriv(k)(tt), atol=1e-9)
    assert np.all(traj.evaluate([-1.0, 2.0], 1)[1] == 0)


@pytest.fixture(scope="module")
def adapted(exact):
    traj = trajectory_from_document(exact.task["trajectory"], exact.model.n_r)
    task = InversionTask(traj, (0.0, 2.0), 5e-4, 0.75)
    return solve_adapted(exact.model, task, AdaptedOptions())


def test_adapted_result_is_the_exact_motion(exact, adapted):
    ex = exact.result
    assert adapted.method == "adapted" and adapted.success
    np.testing.assert_allclose(adapted.t, ex.t)
    # same physical motion as the stable inversion of the exact end-effector
    assert np.abs(adapted.q - ex.q).max() < 1e-6
    assert np.abs(adapted.u - ex.u).max() < 1e-4
    # so the exact end-effector tracks the ORIGINAL line ...
    np.testing.assert_allclose(adapted.r_desired, ex.r_desired)
    assert np.abs(adapted.r - ex.r_desired).max() < 1e-6
    # ... while the redefined output follows the adapted line, not the original one
    r_re, _, _ = output_derivatives(exact.model, 0.75, adapted.q, adapted.qd, adapted.qdd)
    assert np.linalg.norm(r_re - ex.r_desired, axis=1).max() > 5e-4
    assert adapted.diagnostics["adapted_offset_max"] == pytest.approx(
        np.linalg.norm(r_re - ex.r_desired, axis=1).max(), rel=1e-3)


def test_adapted_refuses_w_one(exact):
    from flexinv.schemas.errors import FlexinvError

    traj = trajectory_from_document(exact.task["trajectory"], exact.model.n_r)
    with pytest.raises(FlexinvError):
        solve_adapted(exact.model, InversionTask(traj, (0.0, 2.0), 5e-4, 1.0),
                      AdaptedOptions())
