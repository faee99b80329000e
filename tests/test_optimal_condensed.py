"""The condensed (reduced-space) form of the optimal-inversion NLP
(``solvers/ocp_condensed.py``).

Independent answers:

* the interval form of ``solvers/ocp_transcription.py``: at a condensed point, the interval
  form's rows at the reconstructed collocation unknowns (its residuals vanish, its limit
  rows are the condensed limit rows) and its objective;
* central finite differences of the condensed rows and objective (each evaluation solving
  the intervals anew) for the implicit-function derivatives, and of the Lagrangian's
  gradient for its Hessian;
* IPOPT on the interval form (method ``optimal``'s route) for the optimum of the condensed
  NLP, by IPOPT and by fatrop, on the limited fast line: objective, tracking error max and
  the active limits.
"""

from __future__ import annotations

import copy

import casadi as ca
import numpy as np
import pytest
from optimal_helpers import Recorder, fast_task, interval_optimum

from flexinv.client.examples import example_task
from flexinv.solvers import progress
from flexinv.solvers.ocp_condensed import CondensedTranscription
from flexinv.solvers.optimal_inversion import (
    _backoffs,
    active_constraints,
    nlp_first_solve,
    tracking_error_max,
)
from flexinv.solvers.options import InversionTask, OptimalOptions
from flexinv.solvers.trajectories import trajectory_from_document


def _objective(tr, V, P) -> float:
    x, p = tr.problem["x"], tr.problem["p"]
    return float(ca.Function("f", [x, p], [tr.problem["f"]])(V, P))


@pytest.fixture(scope="module")
def small_fast(robot):
    """The limited fast line on 12 intervals: the interval form's first NLP, its warm
    start and bounds (a coarse mesh: the limits are not all active)."""
    return nlp_first_solve(robot, fast_task(), OptimalOptions(intervals=12))


def test_condensed_rows_and_derivatives(small_fast):
    """At IPOPT's solution (its intervals start where the previous ones end): the
    condensed rows are the interval form's at the reconstructed unknowns; the Jacobian,
    the gradient and the Hessian of the Lagrangian (IPOPT's upper triangle and fatrop's
    full matrix with the Lagrangian's gradient) equal central finite differences (fails
    when the adjoint or the sensitivities are wrong)."""
    nlp, V0, bounds = small_fast
    tr, P = nlp.tr, nlp.P
    rng = np.random.default_rng(3)
    V_opt = None
    for solver in ("ipopt", "fatrop"):
        cd = CondensedTranscription(tr, solver, 1e-6, 50)
        cd.bounds(bounds)
        v, y = cd.from_intervals(V0)
        assert np.array_equal(cd.to_intervals(v, y), V0)
        if V_opt is None:
            V_opt, stats = cd.solve(V0, P, bounds)
            assert stats["success"]
        v, y = cd.from_intervals(V_opt)
        cd._y = y
        pt = cd.point(v, P)
        assert np.abs(pt["g"].reshape(cd.N, cd.ngk)[:, :cd.ns]).max() <= 1e-10
        y = cd._y.copy()
        V = cd.to_intervals(v, y)
        g_int = np.array(tr.g_fn(V, P)).ravel()
        assert np.abs(g_int[:tr.N * cd.n_res]).max() <= 1e-11  # the residuals vanish
        G = pt["g"].reshape(cd.N, cd.ngk)
        lim = G[:, cd.ns:cd.ns + cd.n_lim]
        assert np.abs(lim - g_int[cd._path_rows]).max() <= 1e-12 * np.abs(g_int).max()
        assert pt["f"] == pytest.approx(_objective(tr, V, P), rel=1e-12)
        # derivatives by central differences, each point solved anew from the same y
        lam_f, lam_g = 0.7, rng.standard_normal(cd.n_g)
        J = pt["jac"].toarray()
        grad, Hnz = pt["grad"].copy(), cd.hessian(pt, lam_f, lam_g)
        sp = cd.sp_hess_triu if solver == "ipopt" else cd.sp_hess
        H = np.array(ca.DM(sp, Hnz))
        cols = rng.choice(cd.n_var, 25, replace=False)
        eps = 1e-6
        for j in cols:
            vals = []
            for sgn in (1, -1):
                vj = v.copy()
                vj[j] += sgn * eps
                cd._y = y.copy()
                q = cd.point(vj, P)
                vals.append((q["g"], q["f"], lam_f * q["grad"] + q["jac"].T @ lam_g))
            dg = (vals[0][0] - vals[1][0]) / (2 * eps)
            df = (vals[0][1] - vals[1][1]) / (2 * eps)
            dgl = (vals[0][2] - vals[1][2]) / (2 * eps)
            assert np.abs(J[:, j] - dg).max() <= 1e-6 * (1 + np.abs(dg).max())
            assert grad[j] == pytest.approx(df, rel=1e-6, abs=1e-6)
            col = H[:j + 1, j] if solver == "ipopt" else H[:, j]
            ref = dgl[:j + 1] if solver == "ipopt" else dgl
            assert np.abs(col - ref).max() <= 1e-5 * (1 + np.abs(ref).max())


def test_a_point_the_inner_newton_cannot_solve_gives_nan_not_an_error(small_fast):
    """A trial point far outside the model's range: the intervals' Newton fails, the
    condensed functions return NaN (IPOPT then cuts its step back) and count the failure."""
    nlp, V0, bounds = small_fast
    cd = CondensedTranscription(nlp.tr, "ipopt", 1e-6, 50)
    cd.bounds(bounds)
    v, y = cd.from_intervals(V0)
    cd._y = y
    bad = v.copy()
    bad[:] = 1e6
    assert cd.point(bad, nlp.P) is None
    assert cd.stats["newton_failures"] == 1
    f = cd._oracles["f"](bad, nlp.P)
    assert np.isnan(float(f))
    assert cd.point(v, nlp.P) is not None  # and the next point is solved again


@pytest.fixture(scope="module")
def coarse_fast(robot):
    """The limited fast line on a 20 ms mesh (100 intervals), IPOPT's optimum."""
    return interval_optimum(robot, 100)


def _same_optimum(robot, optimum, solver: str, tol: float) -> tuple[np.ndarray, dict]:
    task, opts, nlp, V0, bounds, f_ref, e_ref = optimum
    cd = CondensedTranscription(nlp.tr, solver, tol, opts.max_iter)
    V, stats = cd.solve(V0, nlp.P, bounds)
    assert stats["success"], stats["return_status"]
    assert _objective(nlp.tr, V, nlp.P) == pytest.approx(f_ref, rel=1e-6)
    assert abs(tracking_error_max(robot, task, opts, nlp, V) - e_ref) <= 1e-6
    active = {a["limit"] for a in active_constraints(robot, nlp.tr, nlp.mesh, V, None,
                                                     nlp.rd_c, _backoffs(robot))}
    assert {"current", "voltage", "velocity"} <= active
    return V, stats


def test_condensed_ipopt_reaches_the_limited_optimum_and_reports_progress(robot,
                                                                          coarse_fast):
    """IPOPT on the condensed NLP reaches the interval form's optimum (objective within
    1e-6 relative, tracking error max within 1e-6 m, current, voltage and speed limits
    active), reports each iteration, and a sink that raises Cancelled stops it."""
    rec = Recorder()
    with progress.reporting(rec):
        _, stats = _same_optimum(robot, coarse_fast, "ipopt", 1e-9)
    assert [p.iteration for p in rec.seen] == list(range(stats["iter_count"] + 1))
    assert stats["condensed"]["newton_iterations"] > 0
    _, _, nlp, V0, bounds, _, _ = coarse_fast
    cd = CondensedTranscription(nlp.tr, "ipopt", 1e-9, 500)
    with progress.reporting(Recorder(stop_at=3)):
        _, stats = cd.solve(V0, nlp.P, bounds)
    assert cd.ipopt_progress.cancelled
    assert stats["return_status"] == "User_Requested_Stop"


def test_condensed_fatrop_reaches_the_limited_optimum(robot, coarse_fast):
    """fatrop on the condensed NLP (tol 1e-6: its unscaled dual infeasibility stalls near
    1e-6) reaches the interval form's optimum, with the same active limits."""
    _same_optimum(robot, coarse_fast, "fatrop", 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("solver, tol", [("ipopt", 1e-9), ("fatrop", 1e-6)])
def test_condensed_reaches_the_limited_optimum_on_the_default_mesh(robot, solver, tol):
    """The same on the default 5 ms mesh (400 intervals)."""
    _same_optimum(robot, interval_optimum(robot, None), solver, tol)


def test_condensed_ipopt_on_the_cart_reaches_the_interval_forms_optimum(cart):
    """The cart model (no dependent coordinates, a single drive): IPOPT on the condensed
    NLP reaches the interval form's optimum (objective within 1e-6 relative, the
    independent coordinates within 1e-6)."""
    doc = copy.deepcopy(example_task("cart_line_exact"))
    assert doc["horizon"] == "auto"
    task = InversionTask(trajectory_from_document(doc["trajectory"], cart.n_r),
                         horizon="auto")
    opts = OptimalOptions(intervals=40, weight_current=1e-3)
    nlp, V0, bounds = nlp_first_solve(cart, task, opts)
    tr = nlp.tr
    assert tr.L.nz == 0
    sol = tr.nlp(x0=V0, p=nlp.P, lbx=bounds[0], ubx=bounds[1], lbg=bounds[2], ubg=bounds[3])
    assert tr.nlp.stats()["success"]
    V_ref = np.array(sol["x"]).ravel()
    V, stats = CondensedTranscription(tr, "ipopt", opts.tol, opts.max_iter).solve(
        V0, nlp.P, bounds)
    assert stats["success"], stats["return_status"]
    assert _objective(tr, V, nlp.P) == pytest.approx(float(sol["f"]), rel=1e-6)
    X, _, _, _ = tr.L.split(V)
    X_ref, _, _, _ = tr.L.split(V_ref)
    assert np.abs(X[:, :, :tr.fm.n_i] - X_ref[:, :, :tr.fm.n_i]).max() <= 1e-6
