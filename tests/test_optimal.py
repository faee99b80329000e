"""Optimal inversion under actuator limits and time scaling to the minimal duration.

Every test compares against an independent answer:

* the exact stable inversion (``solvers/stable_inversion.py``, a different transcription:
  inverse model, servo constraints, T_s / T_u boundary conditions) for a feasible task;
* the Lagrange equations M q'' = f + B u + C^T lambda evaluated directly from the model
  for the consistency of the returned signals;
* the simulated rig (``plant_sim``: its own RK4 integration with drives following the
  position setpoints) for the tracking error of the optimal currents against clipping;
* a separately built line of the scaled duration for the time-scaled trajectory, and fresh
  exact solves through ``solve_task`` at T* and 0.95 T* for the minimal duration.

The methods are called directly (``solve_optimal_inversion``, ``minimal_duration``); the
task-level path (``flexinv solve``, the service) is tested in test_cli_solve.py and
tests/service/test_service_api.py.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from flexinv.client.examples import example_task
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.model import load_model
from flexinv.solvers.ocp_sqp import QP_MAX_ITER
from flexinv.solvers.optimal_inversion import solve_optimal_inversion
from flexinv.solvers.options import (
    ExactOptions,
    InversionTask,
    OptimalOptions,
    options_from_document,
)
from flexinv.solvers.stable_inversion import solve_stable_inversion
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.time_scaling import TimeScaledTrajectory, minimal_duration
from flexinv.solvers.trajectories import LineTrajectory, trajectory_from_document

FAST = 0.15  # s: the reference line this fast needs about 12 A for exact tracking


@pytest.fixture(scope="module")
def model():
    return load_model("flexible_parallel_robot")


def _task(duration: float) -> tuple[dict, InversionTask]:
    doc = copy.deepcopy(example_task("line_exact"))
    doc["trajectory"]["duration"] = duration
    traj = trajectory_from_document(doc["trajectory"], 2)
    return doc, InversionTask(traj, horizon=tuple(doc["horizon"]))


@pytest.fixture(scope="module")
def feasible(model):
    _, task = _task(0.5)
    return (solve_optimal_inversion(model, task, OptimalOptions()),
            solve_stable_inversion(model, task, ExactOptions()))


@pytest.fixture(scope="module")
def too_fast(model):
    _, task = _task(FAST)
    return solve_optimal_inversion(model, task, OptimalOptions())


def _lagrange_residual(model, res) -> float:
    """max |M q'' - f - B u - C^T lambda| over the samples [N], from the model directly."""
    worst = 0.0
    for k in range(0, len(res.t), 37):
        q, qd, qdd = res.q[k], res.qd[k], res.qdd[k]
        M = np.array(model.M(q))
        f = np.array(model.f(q, qd)).ravel()
        C = np.array(model.C(q))
        lhs = M @ qdd - f - model.B_const @ res.u[k] - C.T @ res.lam[k]
        worst = max(worst, float(np.abs(lhs).max()))
    return worst


def simulate_rig(model, res, clip: float | None = None) -> float:
    """e_max [m] of the simulated rig (drives on, ideal plant) fed with ``res``'s setpoints;
    the feedforward currents clipped to +-``clip`` when given."""
    from flexinv.plant_sim.effects import PlantEffects
    from flexinv.plant_sim.plant import Plant

    plant = Plant(model, PlantEffects.ideal(), cascade=True)
    plant.reset(res.q[0])
    act = model.actuated
    err = [np.linalg.norm(plant.sample.r_true - res.r_desired[0])]
    for k in range(len(res.t) - 1):
        u = res.u[k] if clip is None else np.clip(res.u[k], -clip, clip)
        s = plant.step(res.q[k, act], res.qd[k, act], u)
        err.append(np.linalg.norm(s.r_true - res.r_desired[k + 1]))
    return float(np.max(err))


# ------------------------------------------------------------------------ options, units

def test_options_are_validated():
    with pytest.raises(FlexinvError) as exc:
        OptimalOptions(solver="snopt")
    assert exc.value.code == "invalid_task"
    with pytest.raises(FlexinvError):
        OptimalOptions(tube=-1.0)
    with pytest.raises(FlexinvError):
        OptimalOptions(weight_current=float("nan"))
    with pytest.raises(FlexinvError) as exc:
        OptimalOptions(solver="sqp", tube=0.01)
    assert exc.value.path == "/options/tube"
    # generic options left at the exact method's defaults take the NLP defaults
    o = options_from_document("optimal", {})
    assert o.tol == OptimalOptions().tol and o.max_iter == OptimalOptions().max_iter
    assert o.degree == OptimalOptions().degree
    o = options_from_document("optimal", {"tol": 1e-6, "max_iter": 7})
    assert (o.tol, o.max_iter) == (1e-6, 7)


def test_optimal_options_equal_to_the_exact_defaults_are_kept():
    # degree 7 and tol 1e-10 are the exact method's defaults; given for method optimal they
    # must be used, not replaced by optimal's own defaults (degree 3, tol 1e-9)
    doc = copy.deepcopy(example_task("cart_line_exact"))
    doc["method"] = "optimal"
    # a current weight above the exact route's threshold: the NLP is built with them
    doc["options"] = {"degree": 7, "tol": 1e-10, "intervals": 40, "weight_current": 1e-3}
    o = options_from_document("optimal", doc["options"])
    assert (o.degree, o.tol, o.intervals) == (7, 1e-10, 40)
    res = solve_task(doc, enforce_limits=False).result
    assert res.success
    assert (res.diagnostics["degree"], res.diagnostics["intervals"]) == (7, 40)


def test_time_scaled_line_is_the_line_of_scaled_duration():
    base = LineTrajectory([0.0, -0.55], [0.2, -0.35], 1.0, 0.5)
    ref = LineTrajectory([0.0, -0.55], [0.2, -0.35], 1.0, 0.5 * 0.37)
    t = np.linspace(0.8, 1.7, 901)
    got = TimeScaledTrajectory(base, 0.37).evaluate(t, order=3)
    np.testing.assert_allclose(got, ref.evaluate(t, order=3), rtol=1e-12, atol=1e-12)
    assert TimeScaledTrajectory(base, 0.37).to_document()["duration"] == pytest.approx(0.185)


# ------------------------------------------------------------------------ feasible task

def test_feasible_optimal_equals_exact(model, feasible):
    opt, ex = feasible
    assert opt.success, opt.message
    d = opt.diagnostics
    # the independent answer: exact stable inversion of the same task
    np.testing.assert_array_equal(opt.t, ex.t)
    assert np.abs(opt.r - ex.r).max() < 1e-6
    assert np.abs(opt.r - opt.r_desired).max() < 1e-6
    assert np.abs(opt.q - ex.q).max() < 1e-5
    assert np.abs(opt.u - ex.u).max() < 0.02  # u piecewise linear between control points
    # the objective reaches the floor: tracking term negligible, no limit binds
    assert d["objective"]["tracking"]["value"] < 1e-8
    assert d["active_constraints"] == []
    assert d["warm_start"] == "exact"


def test_returned_signals_satisfy_the_equations_of_motion(model, feasible):
    opt, _ = feasible
    assert _lagrange_residual(model, opt) < 1e-8
    assert opt.diagnostics["constraint_residual_max"] < 1e-10


# ------------------------------------------------------------------------ too fast

def test_too_fast_line_is_refused_by_exact():
    doc, _ = _task(FAST)
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "limit_exceeded"
    assert exc.value.details["limit"] == "current"
    assert 1.0 <= exc.value.details["time"] <= 1.0 + FAST
    assert "current" in str(exc.value) and "t = " in str(exc.value)


def test_too_fast_optimal_stays_within_limits(model, too_fast):
    res = too_fast
    assert res.success, res.message
    i_max = model.limits["current"]
    assert np.abs(res.u).max() <= i_max + 1e-6
    for name, m in res.diagnostics["limit_margins"].items():
        assert m["margin"] >= 0, name
    active = res.diagnostics["active_constraints"]
    assert any(a["limit"] == "current" for a in active)
    for a in active:
        assert set(a) >= {"limit", "time_start", "time_end", "value"}
        assert a["time_start"] <= a["time_end"]
    # reported tracking error = recomputed from q by the model
    r = np.array(model.r.map(len(res.t))(res.q.T, 1.0)).T
    e = np.linalg.norm(r - res.r_desired, axis=1)
    assert res.diagnostics["tracking_error_max"] == pytest.approx(e.max(), rel=1e-9)
    assert 1e-4 < e.max()  # exact tracking is impossible (it needs about 5 m/s and 12 A)
    # ... but it stays close: at least as close, in the integral the NLP minimizes, as the
    # best time-scaled motion within every limit (a feasible point of the same NLP)
    cand = _best_time_scaled_motion(model, res.diagnostics["limit_backoff"])
    assert np.trapezoid(e ** 2, res.t) <= cand["integral"]
    # its largest error, which the NLP does not minimize, within 10 % of that motion's
    assert e.max() <= 1.1 * cand["e_max"]
    assert _lagrange_residual(model, res) < 1e-8


def _best_time_scaled_motion(model, backoff: dict[str, float]) -> dict[str, float]:
    """The reference line slowed down to keep every limit with the NLP's ``backoff`` (its
    minimal duration, stretched for the speed's backoff), shifted in time to best follow
    the fast line: integral of |r - r_d|^2 [m^2 s] and max |r - r_d| [m] against the fast
    line. Its exact inversion tracks the slow line, so r is the slow line itself; that it
    keeps every limit is checked by a fresh exact solve."""
    doc, task = _task(0.5)
    T_min = minimal_duration(model, task, ExactOptions()).diagnostics["time_scaling"][
        "duration"]
    v_max = model.limits["velocity"]
    T = T_min * v_max / (v_max - 2.0 * backoff["velocity"])
    _, fast = _task(FAST)
    t = np.arange(doc["horizon"][0], doc["horizon"][1] + 1e-9, doc["sample_time"])
    rd = fast.trajectory.evaluate(t, order=0)[0]
    best = None
    for t_start in np.linspace(1.0 + FAST - T, 1.0, 41):
        slow = trajectory_from_document({**doc["trajectory"], "duration": T,
                                         "t_start": float(t_start)}, 2)
        e = np.linalg.norm(slow.evaluate(t, order=0)[0] - rd, axis=1)
        cand = {"integral": float(np.trapezoid(e ** 2, t)), "e_max": float(e.max()),
                "t_start": float(t_start)}
        if best is None or cand["integral"] < best["integral"]:
            best = cand
    doc["trajectory"].update(duration=T, t_start=best["t_start"])
    margins = solve_task(doc).result.diagnostics["limit_margins"]
    assert all(m["margin"] >= backoff[k] for k, m in margins.items()), margins
    return best


@pytest.mark.slow
def test_too_fast_optimal_beats_clipping_in_the_rig(model, too_fast):
    _, task = _task(FAST)
    exact = solve_stable_inversion(model, task, ExactOptions())
    assert np.abs(exact.u).max() > 1.5 * model.limits["current"]
    e_opt = simulate_rig(model, too_fast)
    e_clip = simulate_rig(model, exact, clip=model.limits["current"])
    print(f"rig e_max: optimal {e_opt:.4g} m, clipped exact {e_clip:.4g} m")
    assert e_opt < 0.5 * e_clip
    # the rig with the optimal setpoints reproduces the predicted error
    assert e_opt == pytest.approx(too_fast.diagnostics["tracking_error_max"], rel=0.2)


def test_failed_nlp_reports_without_exception(model):
    _, task = _task(FAST)
    res = solve_optimal_inversion(model, task, OptimalOptions(max_iter=1))
    assert not res.success
    assert res.status == 1
    assert "did not converge" in res.message
    assert np.isnan(res.u).all()


# ------------------------------------------------------------------------ SQP / OSQP

def test_sqp_osqp_agrees_with_ipopt(model, feasible):
    opt, exact = feasible
    _, task = _task(0.5)
    sqp = solve_optimal_inversion(model, task, OptimalOptions(solver="sqp"), route="nlp")
    assert sqp.success, sqp.message
    assert sqp.diagnostics["qpsol"] == "osqp"
    assert np.abs(sqp.r - opt.r).max() < 1e-6
    assert np.abs(sqp.r - exact.r).max() < 1e-6
    assert np.abs(sqp.u - opt.u).max() < 1e-2  # A, of a 1 A peak: u is not tracked itself


def _sqp_on_the_fast_line(model, **options):
    """The fast line by the SQP, the NLP forced: (result, its diagnostics)."""
    _, task = _task(FAST)
    res = solve_optimal_inversion(model, task, OptimalOptions(solver="sqp", **options),
                                  route="nlp")
    return res, res.diagnostics


def test_sqp_on_a_limited_task_fails_within_its_qp_budget(model):
    """The fast line (bang-bang at the current limit) on a coarse mesh: OSQP's ADMM solves
    its QP subproblems only slowly (and the Gauss-Newton SQP does not converge there, see
    the xfailed test below), so the SQP ends after at most QP_MAX_ITER OSQP iterations per
    subproblem, every one counted, with success False and a message naming what failed."""
    res, d = _sqp_on_the_fast_line(model, intervals=50)
    assert not res.success and res.status == 2
    assert d["nlp_status"] == "QP_Failed"
    assert len(d["qp_iterations"]) == d["iterations"] >= 1
    assert max(d["qp_iterations"]) == d["qp_iterations"][-1] == QP_MAX_ITER
    assert f"OSQP did not solve QP subproblem {d['iterations']} " in res.message
    assert f"within {QP_MAX_ITER} ADMM iterations" in res.message
    assert "solver ipopt" in res.message


def test_sqp_timeout_holds_inside_a_qp_subproblem(model):
    """options.timeout bounds the SQP inside OSQP too (OSQP gets the time left): on the
    fast line's default mesh one subproblem takes longer than the timeout, and the solve
    ends inside it, before its ADMM iteration budget."""
    res, d = _sqp_on_the_fast_line(model, timeout=1.0)
    assert not res.success and res.status == 1
    assert d["nlp_status"] == "Maximum_WallTime_Exceeded"
    assert d["iterations"] == 1 and d["qp_iterations"][0] < QP_MAX_ITER
    assert "the time limit (1 s) ran out in OSQP's QP subproblem 1" in res.message


@pytest.mark.xfail(run=False, strict=True, reason=(
    "known defect, left open: with the voltage, speed and safe-hold rows of the revised rig "
    "the Gauss-Newton SQP stalls on the bang-bang optimum (collocation violation stays near "
    "0.4, full steps of the currents between the bounds); IPOPT and the interior point "
    "(the default) converge. "
    "The optimum's residuals are large (objective 357, e_max 65 mm, against 11 and 13 mm "
    "with the current limit alone), so the curvature Gauss-Newton leaves out (the "
    "constraints' and the residuals') matters, and OSQP does not polish the first QPs "
    "(35000 to 53000 ADMM iterations): needs an exact or regularised Lagrangian Hessian. "
    "Measured: CasADi's sqpmethod with the exact Hessian and qrqp takes about 5 minutes per "
    "iteration here (an active-set QP of 14000 unknowns); the routes' optima are compared "
    "by test_derivative_routes_reach_the_same_limited_optimum (IPOPT) and "
    "tests/test_optimal_interior.py"))
@pytest.mark.parametrize("intervals", [100])
def test_sqp_and_ipopt_reach_the_same_limited_optimum(model, intervals):
    """One NLP (the fast line on a coarse mesh, bang-bang at the current limit), two
    solvers: the interior point method and the SQP with condensed OSQP subproblems."""
    _, task = _task(FAST)
    res = {s: solve_optimal_inversion(model, task, OptimalOptions(solver=s,
                                                                  intervals=intervals))
           for s in ("ipopt", "sqp")}
    for s, r in res.items():
        assert r.success, (s, r.message)
        assert np.abs(r.u).max() <= model.limits["current"] + 1e-9
    ip, sq = res["ipopt"].diagnostics, res["sqp"].diagnostics
    assert any(a["limit"] == "current" for a in sq["active_constraints"])
    assert sq["objective"]["total"] == pytest.approx(ip["objective"]["total"], rel=1e-5)
    assert sq["tracking_error_max"] == pytest.approx(ip["tracking_error_max"], rel=1e-4)
    assert np.abs(res["sqp"].r - res["ipopt"].r).max() < 1e-5
    assert sq["equality_residual_max"] < 1e-7
    assert sq["qp_polished"] >= 1 and len(sq["qp_iterations"]) == sq["iterations"]
    assert _lagrange_residual(model, res["sqp"]) < 1e-8


#: the tube's radius in the tube test, as a fraction of the free optimum's e_max (the fast
#: line, 100 intervals). The smallest radius the limits allow there is 0.949 of it (61.80
#: against 65.15 mm, measured by ``tube_floor`` and asserted below), so 0.97 is feasible
#: with a margin of 2.2 % of the radius; the old input 0.9 is not.
TUBE_FRACTION = 0.97


@pytest.mark.slow
def test_tube_bounds_the_tracking_error(model, too_fast_coarse):
    """The fast line with a tube of 97 % of the free optimum's largest error: the tube
    binds, the error stays within it (at the collocation points exactly; between them, on
    this 20 ms mesh, within 2 %), and the tracking integral can only grow."""
    _, task = _task(FAST)
    free = too_fast_coarse
    eps = TUBE_FRACTION * free.diagnostics["tracking_error_max"]
    res = solve_optimal_inversion(model, task, OptimalOptions(intervals=100, tube=eps))
    assert free.success and res.success, res.message
    d = res.diagnostics
    assert any(a["limit"] == "tube" and a["value"] == eps for a in d["active_constraints"])
    assert d["tracking_error_max"] <= 1.02 * eps
    assert d["tracking_error_max"] < free.diagnostics["tracking_error_max"]
    assert d["objective"]["tracking"]["integral"] >= \
        free.diagnostics["objective"]["tracking"]["integral"]
    assert np.abs(res.u).max() <= model.limits["current"] + 1e-9


@pytest.mark.slow
def test_an_infeasible_tube_fails_with_its_smallest_feasible_radius(model, too_fast_coarse):
    """A tube of 90 % of the free optimum's e_max on the fast line is narrower than the
    limits allow: the result is success=False (status 2, no exception) within the
    iteration limit, and its message and diagnostics give the smallest radius, found by
    minimizing the tube's violation on its own (above the tube, below the free e_max)."""
    _, task = _task(FAST)
    e_free = too_fast_coarse.diagnostics["tracking_error_max"]
    eps = 0.9 * e_free
    res = solve_optimal_inversion(model, task,
                                  OptimalOptions(intervals=100, tube=eps, max_iter=80))
    assert not res.success
    assert res.status == 2
    fl = res.diagnostics["tube_floor"]
    assert fl["success"] and not fl["feasible"]
    assert eps < fl["radius"] < e_free
    assert TUBE_FRACTION * e_free > fl["radius"]  # the tube test's input is feasible
    assert "infeasible" in res.message and f"{fl['radius']:.4g} m" in res.message
    assert res.diagnostics["iterations"] <= 80
    assert np.isnan(res.u).all()


@pytest.fixture(scope="module")
def too_fast_coarse(model):
    """The fast line on a 20 ms mesh (100 intervals), IPOPT with MUMPS (the default)."""
    _, task = _task(FAST)
    return solve_optimal_inversion(model, task, OptimalOptions(intervals=100))


@pytest.mark.slow
def test_speed_limit_holds_between_the_collocation_points(model, too_fast_coarse):
    """On a 20 ms mesh the optimum runs at the speed limit for about 0.1 s; the sampled
    output (the collocation polynomials between the points) must keep it from the first
    solve, without re-solving for a larger backoff."""
    res = too_fast_coarse
    assert res.success, res.message
    d = res.diagnostics
    assert any(a["limit"] == "velocity" for a in d["active_constraints"])
    assert d["limit_repairs"] == []
    assert d["limit_backoff"]["velocity"] == pytest.approx(
        5e-3 * model.limits["velocity"])
    # independent: the speeds of the returned samples against the model's limit
    v = np.abs(res.qd[:, list(model.actuated)]).max()
    assert v <= model.limits["velocity"]


@pytest.mark.slow
def test_linear_solvers_reach_the_same_limited_optimum(model, too_fast_coarse):
    """Two routes through IPOPT (MUMPS and SPRAL factorize the same KKT systems): one
    optimum, objective within 1e-6 relative and tracking error within 1e-6 m."""
    _, task = _task(FAST)
    spral = solve_optimal_inversion(model, task, OptimalOptions(intervals=100,
                                                                linear_solver="spral"))
    mumps = too_fast_coarse
    assert spral.success and mumps.success, (spral.message, mumps.message)
    a, b = spral.diagnostics, mumps.diagnostics
    assert a["objective"]["total"] == pytest.approx(b["objective"]["total"], rel=1e-6)
    assert abs(a["tracking_error_max"] - b["tracking_error_max"]) <= 1e-6
    assert np.abs(spral.r - mumps.r).max() <= 1e-6


def test_interval_derivatives_equal_casadis_of_the_whole_nlp(model):
    """The constraint Jacobian and the Lagrangian's Hessian assembled from the interval
    functions (``solvers/ocp_derivatives.py``) against CasADi's of the whole NLP graph, at
    a random point with random multipliers, on the revised rig's rows (voltage, speed,
    safe hold, gap)."""
    import casadi as ca

    from flexinv.solvers.forward_model import forward_model
    from flexinv.solvers.ocp_transcription import ocp_transcription

    fm = forward_model(model)
    args = (fm, 3, 12, False, "ipopt", "mumps", 1e-8, 50, None)
    ours = ocp_transcription(*args, "intervals")
    ref = ocp_transcription(*args, "casadi")
    assert ours.structured is not None and ref.structured is None
    assert ours.voltage_rows and ours.velocity_rows and ours.hold_stroke_rows
    rng = np.random.default_rng(3)
    n_v, n_g = ours.L.n_var, ours.problem["g"].numel()
    V = rng.uniform(-0.3, 0.3, n_v)
    h = np.full(12, 0.01)
    P = ours.parameters(h, rng.uniform(-0.1, 0.1, (12 * 3, 2)), (1e4, 1e-3, 1e-5))
    lam_g = rng.standard_normal(n_g)
    g1, J1 = ours.structured.jac_g(V, P)
    g2, J2 = ref.nlp.get_function("nlp_jac_g")(V, P)
    H1 = ours.structured.hess_lag(V, P, 0.7, lam_g)
    H2 = ref.nlp.get_function("nlp_hess_l")(V, P, 0.7, lam_g)
    assert float(ca.norm_inf(g1 - g2)) <= 1e-12 * max(1.0, float(ca.norm_inf(g2)))
    J1, J2, H1, H2 = (np.array(ca.densify(x)) for x in (J1, J2, H1, H2))
    assert np.abs(J2).max() > 0 and np.abs(H2).max() > 0
    # rounding only: at this point CasADi's own MX and scalar (expanded) Hessians differ by
    # 4e-8 of the largest entry, a wrong or missing block by its size
    assert np.abs(J1 - J2).max() <= 1e-9 * np.abs(J2).max()
    assert np.abs(H1 - H2).max() <= 1e-7 * np.abs(H2).max()


@pytest.mark.slow
def test_derivative_routes_reach_the_same_limited_optimum(model, too_fast_coarse):
    """IPOPT with the interval-assembled derivatives (the default) and with CasADi's of the
    whole graph, on the limited fast line: one optimum, objective within 1e-6 relative,
    tracking error within 1e-6 m."""
    _, task = _task(FAST)
    whole = solve_optimal_inversion(model, task, OptimalOptions(intervals=100),
                                    derivatives="casadi")
    ours = too_fast_coarse
    assert whole.success and ours.success, (whole.message, ours.message)
    a, b = ours.diagnostics, whole.diagnostics
    assert (a["derivatives"], b["derivatives"]) == ("intervals", "casadi")
    assert any(x["limit"] == "voltage" for x in a["active_constraints"])
    assert a["objective"]["total"] == pytest.approx(b["objective"]["total"], rel=1e-6)
    assert abs(a["tracking_error_max"] - b["tracking_error_max"]) <= 1e-6
    assert np.abs(ours.r - whole.r).max() <= 1e-6


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason=(
    "known defect, left open (as test_sqp_and_ipopt_reach_the_same_limited_optimum): the "
    "Gauss-Newton SQP's QP subproblems on this bang-bang optimum need more ADMM iterations "
    "than their budget, so it ends with QP_Failed after 2 iterations"))
def test_sqp_reaches_ipopts_optimum_on_the_default_mesh(model, too_fast):
    _, task = _task(FAST)
    sqp = solve_optimal_inversion(model, task, OptimalOptions(solver="sqp"))
    assert sqp.success, sqp.message
    d, ip = sqp.diagnostics, too_fast.diagnostics
    assert d["objective"]["total"] == pytest.approx(ip["objective"]["total"], rel=1e-5)
    assert d["tracking_error_max"] == pytest.approx(ip["tracking_error_max"], rel=1e-4)
    assert np.abs(sqp.u).max() <= model.limits["current"] + 1e-9


# ------------------------------------------------------------------------ minimal duration

@pytest.mark.slow
@pytest.mark.parametrize("scale, binding", [(1.0, "velocity"), (0.1, "current")])
def test_minimal_duration_touches_the_current_limit(model, scale, binding):
    """The reference line at its minimal duration touches the rated slider speed (on the
    revised rig the speed binds before the current); a line a tenth as long, whose
    speed grows only with the square root of its acceleration, touches the 6 A."""
    doc, task = _task(0.5)
    if scale != 1.0:
        start, end = np.array(doc["trajectory"]["start"]), np.array(doc["trajectory"]["end"])
        doc["trajectory"]["end"] = (start + scale * (end - start)).tolist()
        task = InversionTask(trajectory_from_document(doc["trajectory"], 2),
                             horizon=tuple(doc["horizon"]))
    res = minimal_duration(model, task, ExactOptions())
    ts = res.diagnostics["time_scaling"]
    T = ts["duration"]
    assert ts["binding_limit"] == binding
    assert 0.15 * scale < T < 0.5
    # independent: fresh exact solves of the line with that duration, the signal the
    # binding limit acts on read from the result against the model's limit
    at = copy.deepcopy(doc)
    at["trajectory"]["duration"] = T
    fresh = solve_task(at).result
    peak = {"current": np.abs(fresh.u).max(),
            "velocity": np.abs(fresh.qd[:, list(model.actuated)]).max()}[binding]
    limit = model.limits[binding]
    assert limit * (1 - 1e-3) <= peak <= limit
    assert all(m["margin"] >= 0 for m in fresh.diagnostics["limit_margins"].values())
    below = copy.deepcopy(doc)
    below["trajectory"]["duration"] = 0.95 * T
    with pytest.raises(FlexinvError) as exc:
        solve_task(below)
    assert exc.value.code == "limit_exceeded" and exc.value.details["limit"] == binding
    print(f"minimal duration {T:.6f} s, peak {binding} {peak:.6f}, "
          f"{len(ts['evaluations'])} exact solves")


def test_minimal_duration_stretches_an_infeasible_task(model):
    _, task = _task(FAST)
    res = minimal_duration(model, dataclasses.replace(task), ExactOptions(), rel_tol=1e-3)
    T = res.diagnostics["time_scaling"]["duration"]
    assert T > FAST
    assert np.abs(res.u).max() <= model.limits["current"]
