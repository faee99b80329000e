"""Stable inversion of the exact end-effector against independent answers:
the scipy solve_bvp peer, the cart's closed-form bounded solution, the physics of the
feedforward (prescribed slider motion reproduces the deformation), the zero-dynamics
eigenvalues in the pre- and postactuation tails, and the constraint residuals."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicHermiteSpline

from flexinv.client.examples import example_task
from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.collocation import MESH_GROWTH, collocation, mesh
from flexinv.solvers.forward_model import forward_model
from flexinv.solvers.inversion import solve_inversion
from flexinv.solvers.model import load_model
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.stable_inversion import check_hyperbolic
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.trajectories import trajectory_from_document
from flexinv.solvers.zero_dynamics import ZeroDynamics

ROBOT_LINE = example_task("line_exact")
CART_LINE = {"schema": "flexinv.task/1", "model": {"name": "cart_flexible_beam"},
             "method": "exact", "horizon": [0.0, 1.5],
             "trajectory": {"kind": "line", "start": [0.0], "end": [0.1], "t_start": 0.5,
                            "duration": 0.4}}

ROBOT_TRAJECTORIES = {
    "line": ROBOT_LINE["trajectory"],
    "circle": {"kind": "circle", "center": [0.1, -0.45], "radius": 0.05, "angle_start": 0.0,
               "t_start": 0.5, "duration": 1.0},
    "sequence": {"kind": "sequence", "start": [0.0, -0.55], "t_start": 0.4, "segments": [
        {"kind": "line", "end": [0.1, -0.5], "duration": 0.3},
        {"kind": "rest", "duration": 0.1},
        {"kind": "arc", "center": [0.1, -0.45], "angle_end": 0.0, "duration": 0.4}]},
    "waypoints": {"kind": "waypoints", "times": [0.4, 0.7, 1.1],
                  "positions": [[0.0, -0.55], [0.08, -0.48], [0.15, -0.42]]},
}
CART_TRAJECTORIES = {
    "line": CART_LINE["trajectory"],
    "quintic": {"kind": "line", "start": [0.0], "end": [-0.05], "t_start": 0.4, "duration": 0.3,
                "profile": "quintic"},
    "waypoints": {"kind": "waypoints", "times": [0.3, 0.6, 0.9], "positions": [[0.0], [0.05],
                                                                                [0.02]]},
}


def task_with(base: dict, **changes) -> dict:
    doc = copy.deepcopy(base)
    doc.update(changes)
    return doc


@pytest.fixture(scope="module")
def robot_exact():
    return solve_task(ROBOT_LINE)


@pytest.fixture(scope="module")
def robot_peer():
    return solve_task(task_with(ROBOT_LINE, options={"backend": "scipy_bvp"}))


def test_agrees_with_the_scipy_peer_on_the_line_task(robot_exact, robot_peer):
    a, b = robot_exact.result, robot_peer.result
    assert a.success and b.success, (a.message, b.message)
    assert b.diagnostics["backend"] == "scipy_bvp"
    assert np.array_equal(a.t, b.t)
    assert np.abs(a.q[:, 0] - b.q[:, 0]).max() < 1e-6  # m
    assert np.abs(a.u - b.u).max() < 1e-4  # A
    assert np.abs(a.q - b.q).max() < 1e-6


def test_tracks_the_exact_end_effector_and_the_constraints(robot_exact):
    res, model = robot_exact.result, robot_exact.model
    # recompute the output and the constraints independently of the solver's own checks
    r = np.array([np.array(model.r(q, 1.0)).ravel() for q in res.q[::7]])
    c = np.array([np.array(model.c(q)).ravel() for q in res.q[::7]])
    assert np.abs(r - res.r_desired[::7]).max() < 1e-10
    assert np.abs(c).max() < 1e-10
    # the dynamics hold with the returned u and lambda (Eq. 4a)
    for k in range(0, res.n_samples, 97):
        q, qd, qdd = res.q[k], res.qd[k], res.qdd[k]
        lhs = np.array(model.M(q)) @ qdd
        rhs = (np.array(model.f(q, qd)).ravel() + model.B_const @ res.u[k]
               + np.array(model.C(q)).T @ res.lam[k])
        assert np.abs(lhs - rhs).max() < 1e-9


def test_preactuation_and_postactuation_follow_the_zero_dynamics(robot_exact):
    """Before the motion the solution is the unstable mode (rate +143.172 1/s) run backwards;
    after it, the stable one (-126.664 1/s); the currents rise before r_d moves."""
    res = robot_exact.result
    t, qe = res.t, res.q[:, 0]
    before = (t > 0.90) & (t < 0.98)
    rate = np.polyfit(t[before], np.log(np.abs(qe[before])), 1)[0]
    assert rate == pytest.approx(143.172, rel=1e-3)
    after = (t > 1.52) & (t < 1.60)
    rate = np.polyfit(t[after], np.log(np.abs(qe[after])), 1)[0]
    assert rate == pytest.approx(-126.664, rel=1e-3)
    # r_d is exactly at rest before t = 1 s, the currents are not
    rest = t < 1.0
    assert np.all(res.r_desired[rest] == res.r_desired[0])
    assert np.abs(res.u[(t > 0.98) & rest]).max() > 1e-6
    assert np.abs(res.u[t < 0.5]).max() < 1e-12


def test_prescribed_slider_motion_reproduces_the_deformation(robot_exact):
    """The physical meaning of the feedforward: drive the sliders exactly along s(t); the
    elastic coordinate of the forward dynamics then follows the computed q_e(t)."""
    res, model = robot_exact.result, robot_exact.model
    fm = forward_model(model)
    act = model.actuated
    s = CubicHermiteSpline(res.t, res.q[:, act], res.qd[:, act])
    sd = CubicHermiteSpline(res.t, res.qd[:, act], res.qdd[:, act])
    sdd = sd.derivative()
    zero_f = np.zeros(model.n_q)
    # the currents 0, e_1, ..., e_nu as columns: one call of the dynamics evaluates it at
    # each (CasADi maps a function over the columns of an argument)
    units = np.hstack([np.zeros((model.n_u, 1)), np.eye(model.n_u)])
    q_guess = res.q[0].copy()

    def rhs(t, y):
        nonlocal q_guess
        q = fm.pose(np.array([y[0], *s(t)]), q_guess)
        q_guess = q
        qd_i = np.array([y[1], *sd(t)])
        # q_i'' is affine in u (Eq. 35): pick the currents that give the prescribed s''
        acc = np.array(fm.dynamics(q, qd_i, units, zero_f)[1])
        a0 = acc[:, 0]
        Bmat = acc[:, 1:] - a0[:, None]
        u = np.linalg.solve(Bmat[act], sdd(t) - a0[act])
        return [y[1], a0[0] + Bmat[0] @ u]

    window = (res.t >= 0.8) & (res.t <= 1.8)
    t_eval = res.t[window]
    sol = solve_ivp(rhs, (t_eval[0], t_eval[-1]), [res.q[window][0, 0], res.qd[window][0, 0]],
                    t_eval=t_eval, rtol=1e-10, atol=1e-13, max_step=5e-4)
    assert sol.success
    err = np.abs(sol.y[0] - res.q[window, 0]).max()
    assert err < 1e-6 * max(1.0, np.abs(res.q[:, 0]).max() / 1e-3)


def test_cart_matches_the_closed_form_bounded_solution():
    """Cart: (M_ee - M_es) qe'' + de qe' + ke qe = -M_es r_d'' (the specification's Sect. 6). Its
    bounded solution is qe = (Y_u - Y_s) / (a (lambda_u - lambda_s)) with Y_s the causal
    solution of y' = lambda_s y + F and Y_u the anticausal one of y' = lambda_u y + F."""
    st = solve_task(CART_LINE)
    res, model = st.result, st.model
    M = np.array(model.M(np.zeros(2)))
    Mee, Mes = M[0, 0], M[0, 1]
    ke, de = model.constants["ke"], model.constants["de"]
    a = Mee - Mes
    lu, ls = sorted(np.roots([a, de, ke]).real, reverse=True)
    assert lu == pytest.approx(60.8128, abs=1e-4) and ls == pytest.approx(-56.6682, abs=1e-4)
    traj = trajectory_from_document(CART_LINE["trajectory"], 1)

    def F(t):
        return -Mes * traj.evaluate(np.atleast_1d(t), 2)[2][:, 0]

    t = res.t
    # F = 0 outside the motion [t0, t0 + T] (the line is at rest there): integrated only
    # over the grid points a..b that cover it; outside them each solution is its
    # homogeneous one in closed form (zero, or an exponential from the covered part)
    t0 = CART_LINE["trajectory"]["t_start"]
    t1 = t0 + CART_LINE["trajectory"]["duration"]
    a_ = np.flatnonzero(t <= t0)[-1]
    b_ = np.flatnonzero(t >= t1)[0]
    assert not F(t[:a_ + 1]).any() and not F(t[b_:]).any()
    moving = t[a_:b_ + 1]
    ys, yu = np.zeros_like(t), np.zeros_like(t)
    ys[a_:b_ + 1] = solve_ivp(lambda tt, y: ls * y + F(tt), (moving[0], moving[-1]), [0.0],
                              t_eval=moving, rtol=1e-12, atol=1e-15, max_step=2e-3).y[0]
    ys[b_:] = ys[b_] * np.exp(ls * (t[b_:] - t[b_]))
    yu[a_:b_ + 1] = solve_ivp(lambda tt, y: lu * y + F(tt), (moving[-1], moving[0]), [0.0],
                              t_eval=moving[::-1], rtol=1e-12, atol=1e-15,
                              max_step=2e-3).y[0][::-1]
    yu[:a_ + 1] = yu[a_] * np.exp(lu * (t[:a_ + 1] - t[a_]))
    qe = (yu - ys) / (a * (lu - ls))
    assert np.abs(qe).max() > 1e-3  # a real deflection, not a trivial zero
    assert np.abs(res.q[:, 0] - qe).max() < 1e-7
    # tip output = s + qe tracks r_d
    assert np.abs(res.q[:, 1] + res.q[:, 0] - res.r_desired[:, 0]).max() < 1e-10


@pytest.mark.parametrize("name", sorted(ROBOT_TRAJECTORIES))
def test_robot_trajectories_are_tracked_exactly(name):
    st = solve_task(task_with(ROBOT_LINE, trajectory=ROBOT_TRAJECTORIES[name], horizon="auto"))
    res = st.result
    assert res.success, res.message
    assert np.abs(res.r - res.r_desired).max() < 1e-10
    assert res.diagnostics["constraint_residual_max"] < 1e-10
    # bounded: the tails decay below the documented tolerance at both ends of the horizon
    assert abs(res.q[0, 0]) < 1e-9 and abs(res.q[-1, 0]) < 1e-9
    assert np.abs(res.q[:, 0]).max() > 1e-4  # the motion really bends the link


@pytest.mark.parametrize("name", sorted(CART_TRAJECTORIES))
def test_cart_trajectories_are_tracked_exactly(name):
    st = solve_task(task_with(CART_LINE, trajectory=CART_TRAJECTORIES[name], horizon="auto"))
    res = st.result
    assert res.success, res.message
    assert np.abs(res.r - res.r_desired).max() < 1e-10
    assert abs(res.q[0, 0]) < 1e-9 and abs(res.q[-1, 0]) < 1e-9


@pytest.mark.slow
def test_circle_agrees_with_the_peer():
    doc = task_with(ROBOT_LINE, trajectory=ROBOT_TRAJECTORIES["circle"], horizon="auto")
    a = solve_task(doc).result
    b = solve_task(task_with(doc, options={"backend": "scipy_bvp"})).result
    assert np.abs(a.q[:, 0] - b.q[:, 0]).max() < 1e-6
    assert np.abs(a.u - b.u).max() < 1e-4


def test_auto_horizon_windows_come_from_the_eigenvalues():
    st = solve_task(task_with(ROBOT_LINE, horizon="auto"))
    d = st.result.diagnostics
    assert d["preactuation_window"] == pytest.approx(np.log(1e9) / 143.172, rel=1e-3)
    assert d["postactuation_window"] == pytest.approx(np.log(1e9) / 126.664, rel=1e-3)
    t = st.result.t
    assert t[0] == pytest.approx(1.0 - d["preactuation_window"], abs=5e-4)
    assert t[-1] == pytest.approx(1.5 + d["postactuation_window"], abs=5e-4)


def test_collocation_converges_with_the_mesh():
    """Errors against a fine reference shrink at least 8x per halving of the intervals (the
    scheme is of order >= 4 between nodes): an independent check of the transcription."""
    model = load_model("flexible_parallel_robot")
    traj = trajectory_from_document(ROBOT_LINE["trajectory"], 2)
    task = InversionTask(traj, (0.0, 2.0), 5e-4)
    ref = solve_inversion(model, task, "exact", ExactOptions(intervals=4000, degree=4))
    errs = [np.abs(solve_inversion(model, task, "exact",
                                   ExactOptions(intervals=n, degree=3)).q[:, 0]
                   - ref.q[:, 0]).max() for n in (250, 500, 1000)]
    assert errs[0] / errs[1] > 8 and errs[1] / errs[2] > 8, errs


@pytest.mark.parametrize("scheme,degree", [("legendre", 3), ("radau", 2), ("radau", 5)])
def test_other_collocation_schemes_agree(robot_exact, scheme, degree):
    st = solve_task(task_with(ROBOT_LINE, options={"scheme": scheme, "degree": degree,
                                                    "intervals": 1000}))
    assert np.abs(st.result.q[:, 0] - robot_exact.result.q[:, 0]).max() < 1e-7


def test_collocation_coefficients_differentiate_polynomials_exactly():
    for scheme in ("radau", "legendre"):
        col = collocation(scheme, 4)
        tau = col.tau
        for p in range(5):  # x = tau^p on the d + 1 nodes; derivative p tau^(p-1)
            values = tau**p
            deriv = values @ col.C
            assert np.allclose(deriv, p * tau[1:] ** max(p - 1, 0) if p else 0, atol=1e-12)
            assert values @ col.D == pytest.approx(1.0)


def test_fast_newton_takes_the_same_steps(robot_exact):
    st = solve_task(task_with(ROBOT_LINE, options={"rootfinder": "fast_newton"}))
    assert st.result.diagnostics["newton_iterations"] == \
        robot_exact.result.diagnostics["newton_iterations"]
    assert np.abs(st.result.u - robot_exact.result.u).max() < 1e-12


def test_non_convergence_is_a_result_not_an_exception():
    st = solve_task(task_with(ROBOT_LINE, options={"max_iter": 1}))
    res = st.result
    assert not res.success and res.status == 1
    assert "iteration limit" in res.message and "residual" in res.message
    assert res.diagnostics["newton_iterations"] == 1
    assert res.diagnostics["newton_residual"] > 1e-10


def test_not_hyperbolic_is_refused():
    center = ZeroDynamics(np.zeros(5), np.array([[0, 1], [-4, 0.0]]), np.array([2j, -2j]),
                          np.eye(2), np.eye(2), np.zeros((0, 2)), np.zeros((0, 2)))
    saddle = ZeroDynamics(np.zeros(5), np.diag([1.0, -1.0]), np.array([1.0, -1.0]),
                          np.eye(2), np.eye(2), np.eye(2)[1:], np.eye(2)[:1])
    check_hyperbolic((saddle, saddle))
    with pytest.raises(FlexinvError) as exc:
        check_hyperbolic((saddle, center))
    assert exc.value.code == "not_hyperbolic" and "end" in exc.value.message


def test_not_hyperbolic_is_reached_by_a_real_model():
    """A short overhang (lL = 0.5 of l2 = 0.7, with l1 = 0.6 to close the loop) and no
    damping make the exact zero dynamics a centre: stable inversion has no saddle to use."""
    doc = task_with(ROBOT_LINE, model={"name": "flexible_parallel_robot",
                                       "parameters": {"lL": 0.5, "l1": 0.6, "zeta": 0.0}})
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "not_hyperbolic"
    ev = np.array(exc.value.details["eigenvalues"])
    assert np.allclose(ev[:, 0], 0.0, atol=1e-6) and np.abs(ev[:, 1]).max() > 100


def test_near_singularity_names_the_time():
    doc = task_with(ROBOT_LINE, horizon=[0.0, 1.5], trajectory={
        "kind": "line", "start": [0.0, -0.55], "end": [0.0, -0.69999], "t_start": 0.5,
        "duration": 0.5})
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc, enforce_limits=False)
    assert exc.value.code == "near_singularity"
    assert 0.9 < exc.value.details["time"] <= 1.0


def test_too_fast_a_line_exceeds_the_current_limit():
    traj = dict(ROBOT_LINE["trajectory"], duration=0.1)
    with pytest.raises(FlexinvError) as exc:
        solve_task(task_with(ROBOT_LINE, trajectory=traj))
    assert exc.value.code == "limit_exceeded"
    assert exc.value.details["limit"] == "current"
    assert 1.0 <= exc.value.details["time"] <= 1.1


def test_adapted_mesh_structure():
    """Uniform over the active window with the motion's start and end as mesh points,
    growing by at most MESH_GROWTH outside it, never longer than h_max; n intervals in the
    window if given."""
    window, breaks, h_max = (0.855, 1.664), (1.0, 1.5), 0.028
    for n in (None, 90, 150, 400):
        pts = mesh(0.0, 2.0, n, "adapted", window, h_max, breaks)
        h = np.diff(pts)
        assert pts[0] == 0.0 and pts[-1] == 2.0 and (h > 0).all()
        inside = (pts[:-1] >= window[0] - 1e-12) & (pts[1:] <= window[1] + 1e-12)
        if n is not None:
            assert inside.sum() == n
        for b in (*window, *breaks):
            assert np.abs(pts - b).min() < 1e-12, (n, b)
        if n is None:
            assert h[inside].max() <= 0.01 + 1e-12
        for lo, hi in ((window[0], 1.0), (1.0, 1.5), (1.5, window[1])):
            piece = h[(pts[:-1] >= lo - 1e-12) & (pts[1:] <= hi + 1e-12)]
            assert np.ptp(piece) < 1e-12  # uniform on each piece of the window
        out = h[~inside]
        assert out.max() <= max(h_max, h[inside].max()) + 1e-12
        ratio = h[1:] / h[:-1]
        assert ratio.max() <= MESH_GROWTH + 1e-9 and ratio.min() >= 1 / MESH_GROWTH - 1e-9
    assert np.allclose(mesh(0.0, 2.0, 200), np.linspace(0.0, 2.0, 201))


def test_pole_radius_is_where_the_collocation_equations_turn_singular():
    """Independently: the RK matrix A_ij = integral_0^tau_i of the Lagrange basis l_j on
    the collocation points; the equations of x' = lambda x are singular where
    det(I - z A) = 0, i.e. at z = 1 / eig(A)."""
    for scheme in ("radau", "legendre"):
        for d in (3, 5, 7):
            col = collocation(scheme, d)
            tau = col.tau[1:]
            A = np.zeros((d, d))
            for j in range(d):
                lj = np.poly1d(np.poly(np.delete(tau, j))) / np.prod(tau[j] - np.delete(tau, j))
                P = lj.integ()
                A[:, j] = P(tau) - P(0.0)
            assert col.pole_radius == pytest.approx(np.abs(1 / np.linalg.eigvals(A)).min(),
                                                    rel=1e-9)


def test_adapted_mesh_is_as_accurate_as_uniform_with_fewer_intervals(robot_exact):
    """The default (adapted) mesh against the uniform 10 ms one, both against a uniform
    mesh of twice the density: as accurate, in about two thirds of the intervals."""
    uniform = solve_task(task_with(ROBOT_LINE, options={"mesh": "uniform"})).result
    fine = solve_task(task_with(ROBOT_LINE, options={"mesh": "uniform",
                                                      "intervals": 400})).result
    adapted = robot_exact.result
    assert adapted.diagnostics["mesh"] == "adapted"
    assert adapted.diagnostics["intervals"] < 0.7 * uniform.diagnostics["intervals"]
    e_adapted = np.abs(adapted.q[:, 0] - fine.q[:, 0]).max()
    e_uniform = np.abs(uniform.q[:, 0] - fine.q[:, 0]).max()
    assert e_adapted < 2 * e_uniform + 1e-13 and e_adapted < 5e-12, (e_adapted, e_uniform)
    assert np.abs(adapted.u - fine.u).max() < 5e-9


@pytest.mark.parametrize(("options", "tol"), [
    ({"backend": "scipy_bvp"}, 1e-8), ({"backend": "scipy_bvp", "tol": 1e-10}, 1e-10),
])
def test_scipy_peer_uses_the_given_tol_even_when_it_equals_the_collocation_default(options,
                                                                                   tol):
    # 1e-10 is the casadi backend's default; given explicitly, solve_bvp must use it too
    doc = copy.deepcopy(example_task("cart_line_exact"))
    doc["options"] = options
    res = solve_task(doc).result
    assert res.success and res.diagnostics["tol"] == tol
