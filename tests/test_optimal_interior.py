"""The interior point of ``solvers/ocp_interior.py`` on the stage-wise OCP.

Its Riccati recursion (the reference in numpy and the compiled one) against a dense solve
of the same KKT system and the dense system's inertia; the solver against IPOPT's optimum
of the limited fast line (the objective within 1e-6 relative, the tracking error within
1e-6 m, the current, voltage and speed limits active) and through
``solve_optimal_inversion``; its progress and cancellation.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from optimal_helpers import Recorder, fast_task, interval_optimum

from flexinv.client.examples import example_task
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers import codegen, progress
from flexinv.solvers.ocp_interior import (
    CompiledRiccati,
    Riccati,
    _NewtonSystem,
    _Pairs,
    solve_interior,
    stage_ocp,
)
from flexinv.solvers.optimal_inversion import (
    _backoffs,
    active_constraints,
    nlp_first_solve,
    solve_optimal_inversion,
    tracking_error_max,
)
from flexinv.solvers.options import InversionTask, OptimalOptions
from flexinv.solvers.stage_threads import StageThreads
from flexinv.solvers.trajectories import trajectory_from_document


def _stage_qp(rng, N: int, ns: int, m: int, negative_stage: int | None = None):
    n = ns + m
    Q = np.empty((N, n, n))
    for k in range(N):
        M = rng.normal(size=(n, n))
        Q[k] = M @ M.T + 0.1 * np.eye(n)
    if negative_stage is not None:  # a stage with strongly negative curvature in dv
        Q[negative_stage, ns:, ns:] -= 50.0 * np.eye(m)
    F = 0.5 * rng.normal(size=(N, ns, ns))
    G = rng.normal(size=(N, ns, m))
    return Q, F, G, rng.normal(size=(N, n)), rng.normal(size=(N, ns)), rng.normal(size=ns), \
        rng.normal(size=ns)


def _dense_kkt(Q, F, G):
    """The KKT matrix over [w_0 .. w_{N-1}, ds_N] and the rows ds_0 = e0, the dynamics,
    ds_N = eN, and its numbers of unknowns and rows."""
    N, ns, m = F.shape[0], F.shape[1], G.shape[2]
    n = ns + m
    nv = N * n + ns
    H = np.zeros((nv, nv))
    for k in range(N):
        H[k * n:(k + 1) * n, k * n:(k + 1) * n] = Q[k]

    def state(k):
        return slice(k * n, k * n + ns) if k < N else slice(N * n, N * n + ns)

    rows = [np.zeros((ns, nv))]
    rows[0][:, state(0)] = np.eye(ns)
    for k in range(N):
        Ak = np.zeros((ns, nv))
        Ak[:, state(k + 1)] = np.eye(ns)
        Ak[:, k * n:k * n + ns] -= F[k]
        Ak[:, k * n + ns:(k + 1) * n] -= G[k]
        rows.append(Ak)
    AN = np.zeros((ns, nv))
    AN[:, state(N)] = np.eye(ns)
    rows.append(AN)
    A = np.vstack(rows)
    return np.block([[H, A.T], [A, np.zeros((len(A), len(A)))]]), nv, len(A)


@pytest.mark.parametrize("cls", [Riccati, CompiledRiccati])
def test_riccati_solves_the_stage_kkt_system(cls):
    """w and the costates of the recursion (the terminal state fixed through its
    multiplier) equal a dense solve of the KKT system (fails with the costates' sign
    flipped or the terminal rows dropped)."""
    rng = np.random.default_rng(3)
    Q, F, G, q, b, e0, eN = _stage_qp(rng, 9, 4, 3)
    cls(Q, F, G)
    codegen.wait_compiled()
    ric = cls(Q, F, G)
    w, pi = ric.solve(q, b, e0, eN)
    K, nv, nrow = _dense_kkt(Q, F, G)
    sol = np.linalg.solve(K, np.concatenate([-q.ravel(), np.zeros(4), e0, b.ravel(), eN]))
    assert np.abs(sol[:9 * 7].reshape(9, 7) - w).max() <= 1e-10 * np.abs(w).max()
    lam_dyn = sol[nv + 4:nv + 4 + 9 * 4].reshape(9, 4)  # after the rows ds_0 = e0
    assert np.abs(lam_dyn - pi).max() <= 1e-10 * np.abs(pi).max()
    ev = np.linalg.eigvalsh(K)
    assert ric.inertia_ok == ((ev > 0).sum() == nv and (ev < 0).sum() == nrow)


@pytest.mark.parametrize("cls", [Riccati, CompiledRiccati])
def test_riccati_inertia_flags_negative_curvature(cls):
    """A stage with strongly negative curvature gives the KKT matrix more negative
    eigenvalues than rows: the recursion says so, as the dense matrix's eigenvalues do."""
    rng = np.random.default_rng(4)
    Q, F, G, *_ = _stage_qp(rng, 9, 4, 3, negative_stage=4)
    cls(Q, F, G)
    codegen.wait_compiled()
    K, nv, nrow = _dense_kkt(Q, F, G)
    ev = np.linalg.eigvalsh(K)
    assert (ev < 0).sum() > nrow
    assert not cls(Q, F, G).inertia_ok


@pytest.fixture(scope="module")
def coarse_fast(robot):
    """The limited fast line on a 20 ms mesh (100 intervals), IPOPT's optimum."""
    return interval_optimum(robot, 100)


@pytest.mark.parametrize("threads", [1, 2])
def test_newton_solve_is_exact_on_the_unreduced_system(coarse_fast, threads):
    """The condensed Newton solve (the barrier terms folded into the stage Hessians by the
    compiled stage function, the collocation rows eliminated per stage, the Riccati
    recursion) solves the unreduced system that ``residual`` writes from the unfolded
    Hessian and the Jacobians: K d + r vanishes to rounding, for random right-hand sides,
    bounds, gaps, duals and row scaling at the fast line's warm start."""
    nlp, V0 = coarse_fast[2], coarse_fast[3]
    ocp = stage_ocp(nlp.tr)
    rng = np.random.default_rng(7)
    N, nz, ns, ni = ocp.N, ocp.nz, ocp.ns, ocp.n_ineq
    Z, _ = ocp.stages(V0)
    # bounds on about half the unknowns and slacks, each side; gaps and duals at random
    pairs = _Pairs(*(np.where(rng.random((N, n)) < 0.5, 0.0, sign * np.inf)
                     for n, sign in ((nz, -1.0), (nz, 1.0), (ni, -1.0), (ni, 1.0))))
    g, v = rng.uniform(1e-2, 10.0, (2, pairs.n))
    sig_x, sig_i = pairs.scatter(v / g, signed=False)
    dc = rng.uniform(0.5, 1.0, (N, ocp.n_path))
    lam = 0.1 * rng.normal(size=(N, ocp.n_path))
    with StageThreads(threads) as pool:
        assert len(pool.chunks(N)) == threads  # the per-stage work is split
        for _ in range(2):  # interpreted, then compiled
            _, _, _, JE, JIc, H, W = ocp.evaluate(Z, ocp.parameters(nlp.P), lam, 1.0, dc,
                                                  sig_x, sig_i, pool)
            kkt = _NewtonSystem(ocp, H, W, JE, JIc, pairs, g, v, sig_i, 1e-3, pool)
            r = tuple(rng.normal(size=(N, n)) for n in (nz, ocp.n_res, ns, ni, ni)) + (
                rng.normal(size=pairs.n),)
            res = kkt.residual(kkt.solve(r), r)
            # |d| is about 1e6 |r| (the unscaled tracking weight): rounding leaves about
            # 1e-9 |r| in the stationarity rows, a wrong fold 1e4 |r|
            assert max(np.abs(x).max() for x in res) <= 1e-7 * max(np.abs(x).max() for x in r)
            codegen.wait_compiled()


def test_the_iterates_do_not_depend_on_the_threads(coarse_fast):
    """The per-stage work on one, two or three threads (chunks of the stages): the same
    iterates, bit for bit."""
    nlp, V0, bounds, opts = coarse_fast[2], coarse_fast[3], coarse_fast[4], coarse_fast[1]
    ocp = stage_ocp(nlp.tr)
    solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)  # compiles
    codegen.wait_compiled()
    runs = [solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter, threads=k)
            for k in (1, 2, 3)]
    assert runs[0][1].success and runs[0][1].iterations > 5
    for V, st in runs[1:]:
        np.testing.assert_array_equal(V, runs[0][0])
        assert st.iterations == runs[0][1].iterations
        assert st.objective == runs[0][1].objective


def _objective(tr, V, P) -> float:
    """W track + rho effort + sigma rate of the interval form at V."""
    return float(np.dot(np.array(tr.terms(V, P)).ravel(), P[-3:]))


def test_interior_reaches_the_limited_optimum_and_reports_progress(robot, coarse_fast):
    """The interior point reaches IPOPT's optimum of the limited fast line (objective
    within 1e-6 relative, tracking error max within 1e-6 m, the current, voltage and speed
    limits active), reports each iteration, and a sink that raises Cancelled stops it."""
    task, opts, nlp, V0, bounds, f_ref, e_ref = coarse_fast
    ocp = stage_ocp(nlp.tr)
    solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)  # compiles
    codegen.wait_compiled()
    rec = Recorder()
    with progress.reporting(rec):
        V, st = solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)
    assert st.success, st.status
    assert _objective(nlp.tr, V, nlp.P) == pytest.approx(f_ref, rel=1e-6)
    assert st.objective == pytest.approx(f_ref, rel=1e-6)
    assert abs(tracking_error_max(robot, task, opts, nlp, V) - e_ref) <= 1e-6
    active = {a["limit"] for a in active_constraints(robot, nlp.tr, nlp.mesh, V, None,
                                                     nlp.rd_c, _backoffs(robot))}
    assert {"current", "voltage", "velocity"} <= active
    g = np.array(nlp.tr.g_fn(V, nlp.P)).ravel()
    lbx, ubx, lbg, ubg = bounds
    # the start (the exact solution) is outside the bounds, and it is not clipped: the
    # shift of its gaps must be gone at the solution
    assert np.any(V0 > ubx + 1e-2) or np.any(V0 < lbx - 1e-2)
    assert np.all(V >= lbx - 1e-9) and np.all(V <= ubx + 1e-9)  # no relaxation
    assert np.all(g >= lbg - 1e-7) and np.all(g <= ubg + 1e-7)
    assert [p.iteration for p in rec.seen] == list(range(st.iterations + 1))
    assert {p.stage for p in rec.seen} == {"interior"}
    with progress.reporting(Recorder(stop_at=3)), pytest.raises(progress.Cancelled):
        solve_interior(ocp, V0, nlp.P, bounds, opts.tol, opts.max_iter)


def test_solver_interior_through_solve_optimal_inversion(robot):
    """``solver: interior`` gives the same feedforward as IPOPT's route (the output
    within 1e-6 m, the tracking error max within 1e-6 m) on the limited fast line."""
    task = fast_task()
    res = {s: solve_optimal_inversion(robot, task, OptimalOptions(intervals=100, solver=s))
           for s in ("ipopt", "interior")}
    a, b = res["ipopt"], res["interior"]
    assert a.success and b.success, b.message
    assert b.diagnostics["solver"].startswith("interior")
    assert np.abs(a.r - b.r).max() <= 1e-6
    assert abs(a.diagnostics["tracking_error_max"] - b.diagnostics["tracking_error_max"]) \
        <= 1e-6
    assert np.abs(b.u).max() <= robot.limits["current"] + 1e-9


def test_the_interior_route_builds_no_ipopt_solver(robot):
    """IPOPT's solver and its derivatives assembled from the interval functions (most of
    the transcription's build) are built on first use: not on the interior point's
    route, and when asked for."""
    task = fast_task()
    opts = OptimalOptions(intervals=120, solver="interior")  # a mesh no other test builds
    res = solve_optimal_inversion(robot, task, opts)
    assert res.success, res.message
    tr = nlp_first_solve(robot, task, opts)[0].tr  # the same cached transcription
    assert tr._nlp is None and tr._structured is None
    assert tr.nlp is not None and tr.structured is not None


@pytest.mark.slow
def test_interior_reaches_the_limited_optimum_on_the_default_mesh(robot):
    """The same on the default 5 ms mesh (400 intervals)."""
    task, opts, nlp, V0, bounds, f_ref, e_ref = interval_optimum(robot, None)
    V, st = solve_interior(stage_ocp(nlp.tr), V0, nlp.P, bounds, opts.tol, opts.max_iter)
    assert st.success, st.status
    assert st.objective == pytest.approx(f_ref, rel=1e-6)
    assert abs(tracking_error_max(robot, task, opts, nlp, V) - e_ref) <= 1e-6


def test_interior_on_the_cart_reaches_the_interval_forms_optimum(cart):
    """The cart model (no dependent coordinates, a single drive): the interior point
    reaches IPOPT's optimum (objective within 1e-6 relative, the independent coordinates
    within 1e-6)."""
    doc = copy.deepcopy(example_task("cart_line_exact"))
    task = InversionTask(trajectory_from_document(doc["trajectory"], cart.n_r),
                         horizon="auto")
    opts = OptimalOptions(intervals=40, weight_current=1e-3)
    nlp, V0, bounds = nlp_first_solve(cart, task, opts)
    tr = nlp.tr
    sol = tr.nlp(x0=V0, p=nlp.P, lbx=bounds[0], ubx=bounds[1], lbg=bounds[2], ubg=bounds[3])
    assert tr.nlp.stats()["success"]
    V, st = solve_interior(stage_ocp(tr), V0, nlp.P, bounds, opts.tol, opts.max_iter)
    assert st.success, st.status
    assert st.objective == pytest.approx(float(sol["f"]), rel=1e-6)
    X, _, _, _ = tr.L.split(V)
    X_ref, _, _, _ = tr.L.split(np.array(sol["x"]).ravel())
    assert np.abs(X[:, :, :tr.fm.n_i] - X_ref[:, :, :tr.fm.n_i]).max() <= 1e-6


def test_solver_interior_takes_no_tube():
    """A tube with solver interior is an invalid task naming /options/tube."""
    with pytest.raises(FlexinvError) as err:
        OptimalOptions(solver="interior", tube=0.01)
    assert err.value.path == "/options/tube"


def test_auto_takes_ipopt_with_a_tube_and_where_the_interior_point_stops(robot):
    """solver auto (the default): the interior point; IPOPT with a tube; and IPOPT where
    the interior point does not converge (here: its iteration limit), its status kept."""
    task = fast_task()
    assert OptimalOptions().nlp_solver == "interior"
    assert OptimalOptions(tube=0.05).nlp_solver == "ipopt"
    res = solve_optimal_inversion(robot, task, OptimalOptions(intervals=100))
    assert res.success and res.diagnostics["solver"].startswith("interior")
    assert "interior" not in res.diagnostics  # no hand-over
    res = solve_optimal_inversion(robot, task, OptimalOptions(intervals=100, max_iter=3))
    assert res.diagnostics["interior"]["return_status"] == "Maximum_Iterations_Exceeded"
    assert res.diagnostics["solver"].startswith("ipopt")
    assert not res.success  # IPOPT's three iterations do not converge either
    assert "ipopt" in res.message
