"""The stage-wise form of the optimal-inversion NLP (``solvers/ocp_stagewise.py``).

Independent answers:

* the interval form of ``solvers/ocp_transcription.py`` (the NLP method ``optimal``
  solves): at points where neighbouring intervals are continuous, every path row and the
  objective of the stage-wise NLP equal its rows and objective;
* CasADi's own derivatives of the stage-wise NLP graph for the assembled stage
  derivatives;
* IPOPT on the interval form (method ``optimal``'s route) for the optimum of the
  stage-wise NLP, by IPOPT, by fatrop and by CasADi's sqpmethod with hpipm, on the
  limited fast line; IPOPT on the stage-wise NLP for sqpmethod's independent coordinates.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from optimal_helpers import interval_optimum

from flexinv.solvers.forward_model import forward_model
from flexinv.solvers.ocp_stagewise import StagewiseTranscription
from flexinv.solvers.ocp_transcription import ocp_transcription
from flexinv.solvers.optimal_inversion import tracking_error_max


def _continuous_point(tr, rng) -> np.ndarray:
    """A random V of the interval form whose intervals start where the previous ends."""
    L = tr.L
    X = rng.uniform(-0.3, 0.3, (L.N, L.d + 1, L.nx))
    Z = rng.uniform(-0.3, 0.3, (L.N, L.d, L.nz))
    U = rng.uniform(-3.0, 3.0, (L.N, L.d, L.nu))
    D = np.asarray(tr.col.D, dtype=float)
    for k in range(1, L.N):
        X[k, 0] = np.einsum("l,lx->x", D, X[k - 1])
    return L.join(X, Z, U, np.einsum("l,lx->x", D, X[-1]))


def test_stagewise_rows_and_derivatives_equal_the_interval_forms(robot):
    """At a continuous random point: the stage-wise path rows are the interval form's rows
    (``path_rows`` says which), the dynamics rows vanish, the objectives agree; the
    assembled stage derivatives equal CasADi's of the stage-wise graph (fatrop's full
    Hessian with the Lagrangian's gradient, IPOPT's upper triangle)."""
    fm = forward_model(robot)
    N = 12
    tr = ocp_transcription(fm, 3, N, False, "ipopt", "mumps", 1e-8, 50, None, "intervals")
    assert tr.voltage_rows and tr.velocity_rows and tr.hold_stroke_rows and tr.gap_rows
    rng = np.random.default_rng(5)
    V = _continuous_point(tr, rng)
    P = tr.parameters(np.full(N, 0.01), rng.uniform(-0.1, 0.1, (N * 3, 2)),
                      (1e4, 1e-3, 1e-5))
    g_int = np.array(tr.g_fn(V, P)).ravel()
    f_int = float(ca.Function("f", [tr.problem["x"], tr.problem["p"]], [tr.problem["f"]])(V, P))
    for solver in ("fatrop", "ipopt"):
        sw = StagewiseTranscription(tr, solver, 1e-8, 50)
        Y = sw.from_intervals(V)
        assert np.array_equal(sw.to_intervals(Y), V)
        g = np.array(sw.g_fn(Y, P)).ravel().reshape(N, sw.ns + sw.n_path)
        perm = sw.path_rows()
        assert sorted(perm) == list(range(tr.n_eq - tr.L.N * tr.L.nx)) + list(
            range(tr.n_eq, g_int.size))  # every row but continuity, once
        scale = np.abs(g_int).max()
        assert np.abs(g[:, sw.ns:].ravel() - g_int[perm]).max() <= 1e-12 * scale
        assert np.abs(g[:, :sw.ns]).max() <= 1e-12
        assert float(sw.f_fn(Y, P)) == pytest.approx(f_int, rel=1e-13)
        # derivatives at a random (not continuous) point with random multipliers
        Yr = Y + rng.uniform(-0.05, 0.05, Y.size)
        lam = rng.standard_normal(sw.n_g)
        x, p = sw.problem["x"], sw.problem["p"]
        lf = ca.MX.sym("lf")
        lg = ca.MX.sym("lg", sw.n_g)
        H, G = ca.hessian(lf * sw.problem["f"] + ca.dot(lg, sw.problem["g"]), x)
        ref = ca.Function("ref", [x, p, lf, lg],
                          [ca.jacobian(sw.problem["g"], x), ca.gradient(sw.problem["f"], x),
                           G, H])
        J0, gf0, gl0, H0 = (np.array(ca.densify(a)) for a in ref(Yr, P, 0.7, lam))
        J1 = np.array(ca.densify(sw.jac_g(Yr, P)[1]))
        assert np.abs(J1 - J0).max() <= 1e-9 * np.abs(J0).max()
        if solver == "fatrop":
            gf1 = np.array(sw.grad_f(Yr, P))
            gl1, H1 = (np.array(ca.densify(a)) for a in sw.hess_lag(Yr, P, 0.7, lam))
            assert np.abs(gl1 - gl0).max() <= 1e-9 * np.abs(gl0).max()
        else:
            gf1 = np.array(sw.grad_f(Yr, P)[1])
            H1 = np.array(ca.densify(sw.hess_lag(Yr, P, 0.7, lam)))
            H0 = np.triu(H0)
        assert np.abs(gf1 - gf0).max() <= 1e-9 * np.abs(gf0).max()
        assert np.abs(H1 - H0).max() <= 1e-7 * np.abs(H0).max()


@pytest.fixture(scope="module")
def coarse_fast(robot):
    """The limited fast line on a 20 ms mesh (100 intervals), IPOPT's optimum."""
    return interval_optimum(robot, 100)


def _same_optimum(robot, interval_optimum, solver: str, tol: float | None) -> None:
    task, opts, nlp, V0, bounds, f_ref, e_ref = interval_optimum
    sw = StagewiseTranscription(nlp.tr, solver, tol or opts.tol, opts.max_iter)
    V, stats = sw.solve(V0, nlp.P, bounds)
    assert stats["success"], stats["return_status"]
    f = float(ca.Function("f", [nlp.tr.problem["x"], nlp.tr.problem["p"]],
                          [nlp.tr.problem["f"]])(V, nlp.P))
    assert f == pytest.approx(f_ref, rel=1e-6)
    assert abs(tracking_error_max(robot, task, opts, nlp, V) - e_ref) <= 1e-6


@pytest.mark.parametrize("solver, tol", [("ipopt", None), ("fatrop", 1e-6)])
def test_stagewise_nlp_reaches_the_interval_forms_limited_optimum(robot, coarse_fast,
                                                                   solver, tol):
    """IPOPT (its tolerance 1e-9) and fatrop (1e-6: without IPOPT's scaling its dual
    infeasibility stalls near 1e-6 here) on the stage-wise NLP reach the interval form's
    optimum: objective within 1e-6 relative, tracking error max within 1e-6 m."""
    _same_optimum(robot, coarse_fast, solver, tol)


@pytest.mark.slow
def test_stagewise_ipopt_reaches_the_limited_optimum_on_the_default_mesh(robot):
    """The same on the default 5 ms mesh (400 intervals) with IPOPT (fatrop does not
    converge there: benchmarks/optimal_fast.py)."""
    _same_optimum(robot, interval_optimum(robot, None), "ipopt", None)


def test_sqpmethod_with_hpipm_reaches_the_limited_optimum(robot):
    """CasADi's sqpmethod with hpipm (its QPs on the stages; the stage blocks of the
    Lagrangian Hessian made positive definite) on the stage-wise NLP of the limited fast
    line on 16 intervals converges to IPOPT's optimum: the objective within 1e-6 relative
    of IPOPT's on the interval form, the tracking error max within 1e-6 m, and the
    independent coordinates at the collocation points within 1e-6 of IPOPT's on the same
    stage-wise NLP."""
    task, opts, nlp, V0, bounds, f_ref, e_ref = interval_optimum(robot, 16)
    tr = nlp.tr
    ip = StagewiseTranscription(tr, "ipopt", opts.tol, opts.max_iter)
    V_ip, st_ip = ip.solve(V0, nlp.P, bounds)
    assert st_ip["success"], st_ip["return_status"]
    sqp = StagewiseTranscription(tr, "sqpmethod-hpipm", 1e-6, 200)
    V, stats = sqp.solve(V0, nlp.P, bounds)
    assert stats["success"], stats["return_status"]
    f = float(ca.Function("f", [tr.problem["x"], tr.problem["p"]], [tr.problem["f"]])(
        V, nlp.P))
    assert f == pytest.approx(f_ref, rel=1e-6)
    assert abs(tracking_error_max(robot, task, opts, nlp, V) - e_ref) <= 1e-6
    n_i = tr.fm.n_i
    X, X_ip = tr.L.split(V)[0], tr.L.split(V_ip)[0]
    assert np.abs(X[:, 1:, :n_i] - X_ip[:, 1:, :n_i]).max() <= 1e-6


def test_stagewise_solver_names_are_checked(robot):
    """An sqpmethod with a QP solver outside the table is refused by name."""
    fm = forward_model(robot)
    tr = ocp_transcription(fm, 3, 4, False, "ipopt", "mumps", 1e-8, 50, None, "intervals")
    with pytest.raises(ValueError, match="sqpmethod-gurobi"):
        StagewiseTranscription(tr, "sqpmethod-gurobi", 1e-8, 50)
