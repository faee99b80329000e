"""Inversion (solvers/inversion.py, stable_inversion.py) against independent answers:

* every result: constraints c(q) and the tracked output recomputed from q with the model's
  functions; the dynamics M q'' = f + B u + C^T lambda at every sample; q, q', q''
  mutually consistent (Hermite quadrature between samples);
* rigid: inverse dynamics of the rigid model by a dense numpy solve;
* redefined, cart: the linear zero dynamics driven by r_d'' integrated by scipy, with r_d''
  written out here from the poly7 profile;
* exact, cart: the bounded solution of the linear saddle ODE by the Green's-function
  convolution (exact exponentials, Gauss-Legendre per sample interval);
* exact, robot: decay rates of the pre- and postactuation = the spec's eigenvalues;
* time grids and auto horizons from the spec's eigenvalues and the formula N = T/dt + 1.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.inversion import solve_inversion
from flexinv.solvers.options import InversionTask, RigidOptions
from flexinv.solvers.sample_grid import (
    MAX_WINDOW,
    REST_MARGIN,
    time_grid,
    window_from_eigenvalues,
)
from flexinv.solvers.tasks import solve_task
from flexinv.solvers.trajectories import trajectory_from_document

LAMBDA_U, LAMBDA_S = 143.172, -126.664  # the specification's Sect. 5, w = 1
EXAMPLES = ("line_rigid", "line_redefined", "line_exact", "cart_line_exact", "circle_exact")
CART_LINE = {"kind": "line", "start": [0.0], "end": [0.1], "t_start": 0.2, "duration": 0.4,
             "profile": "poly7"}


def cart_task(method="redefined", w=0.5, horizon=(0.0, 1.2), trajectory=None, **extra):
    doc = {"schema": "flexinv.task/1", "model": {"name": "cart_flexible_beam"},
           "method": method, "w": w, "trajectory": copy.deepcopy(trajectory or CART_LINE),
           "horizon": list(horizon) if horizon != "auto" else "auto"}
    doc.update(extra)
    return doc


def poly7_rd2(t, start, end, t_start, duration):
    """r_d'' of a poly7 line, written out: sigma'' / T^2 (end - start)."""
    tau = np.clip((np.asarray(t) - t_start) / duration, 0.0, 1.0)
    s2 = 420 * tau**2 - 1680 * tau**3 + 2100 * tau**4 - 840 * tau**5
    inside = (np.asarray(t) > t_start) & (np.asarray(t) < t_start + duration)
    return np.where(inside, s2, 0.0)[:, None] / duration**2 * (np.asarray(end)
                                                               - np.asarray(start))[None, :]


def _stack(fun, n, rows, cols, *args):
    """(N, rows, cols) values of a matrix-valued CasADi function at N samples."""
    out = np.array(fun.map(n)(*[a.T for a in args]))  # (rows, N cols), blocks side by side
    return out.reshape(rows, n, cols).transpose(1, 0, 2)


def dynamics_residual(model, q, qd, qdd, u, lam):
    """max_k |M q'' - f - B u - C^T lambda| / max|f + B u| over the samples."""
    n, nq = q.shape
    M = _stack(model.M, n, nq, nq, q)
    f = np.array(model.f.map(n)(q.T, qd.T)).T
    lhs = np.einsum("nij,nj->ni", M, qdd)
    rhs = f + u @ model.B_const.T
    if model.n_c:
        C = _stack(model.C, n, model.n_c, nq, q)
        rhs = rhs + np.einsum("nji,nj->ni", C, lam)
    return np.abs(lhs - rhs).max() / max(1.0, np.abs(f + u @ model.B_const.T).max())


def acceleration_residual(model, q, qd, qdd, w, rd2, h=1e-6):
    """max |Gamma q'' + Gamma' q' - [0; r_d'']| / max(1, |r_d''|): the second derivatives of
    the geometric and servo constraints, with Gamma' q' by central differences along q'."""
    n, nq = q.shape
    ww = np.full((n, 1), w)

    def gamma(qq):
        H = _stack(model.H, n, model.n_r, nq, qq, ww)
        if model.n_c:
            return np.concatenate([_stack(model.C, n, model.n_c, nq, qq), H], axis=1)
        return H

    G = gamma(q)
    Gdot = (gamma(q + h * qd) - gamma(q - h * qd)) / (2 * h)
    target = np.hstack([np.zeros((n, model.n_c)), rd2])
    res = np.einsum("nij,nj->ni", G, qdd) + np.einsum("nij,nj->ni", Gdot, qd) - target
    return np.abs(res).max() / max(1.0, np.abs(rd2).max())


def hermite_mismatch(t, x, xd, xdd):
    """How far x, x', x'' on the grid are from one smooth trajectory: the error of the
    fourth-order Hermite rule x_{k+1} - x_k = h/2 (x'_k + x'_{k+1}) + h^2/12 (x''_k - x''_{k+1}),
    relative to max |x'| h."""
    h = np.diff(t)[:, None]
    lhs = x[1:] - x[:-1]
    rhs = h / 2 * (xd[:-1] + xd[1:]) + h**2 / 12 * (xdd[:-1] - xdd[1:])
    scale = np.maximum(np.abs(xd).max(axis=0), 1e-12) * h.max()
    return (np.abs(lhs - rhs).max(axis=0) / scale).max()


def constraints_of(model, q):
    n = q.shape[0]
    if not model.n_c:
        return np.zeros(n)
    return np.abs(np.array(model.c.map(n)(q.T))).max(axis=0)


def outputs_of(model, q, w):
    n = q.shape[0]
    return np.array(model.r.map(n)(q.T, w)).T


# --------------------------------------------------------------------------------------
# every example: generic consistency against the model
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", EXAMPLES)
def test_example_result_is_consistent_with_the_model(solve_example, name):
    solved = solve_example(name)
    res, model = solved.result, solved.model
    assert res.success and res.status == 0
    for sig in res.signals().values():
        assert np.all(np.isfinite(sig))
    dt = solved.task["sample_time"]
    np.testing.assert_allclose(np.diff(res.t), dt, rtol=1e-9)
    # r_desired is the trajectory, r the exact end-effector of q
    traj = trajectory_from_document(solved.task["trajectory"], model.n_r)
    np.testing.assert_allclose(res.r_desired, traj.evaluate(res.t, order=0)[0], atol=1e-15)
    np.testing.assert_allclose(res.r, outputs_of(model, res.q, 1.0), atol=1e-15)
    assert constraints_of(model, res.q).max() < 1e-10
    if res.method == "rigid":  # qe = 0: the rigid model's dynamics, on its coordinates
        keep = [k for k in range(model.n_q) if k not in model.elastic]
        rigid = model.rigid()
        assert dynamics_residual(rigid, res.q[:, keep], res.qd[:, keep], res.qdd[:, keep],
                                 res.u, res.lam) < 1e-9
    else:
        assert dynamics_residual(model, res.q, res.qd, res.qdd, res.u, res.lam) < 1e-9
    # the tracked output and the constraints on acceleration level, with r_d'' at the
    # same sample (catches post-processing rows shifted against the states)
    rd2 = traj.evaluate(res.t, order=2)[2]
    w = {"rigid": 0.0, "redefined": solved.task.get("w", 1.0), "exact": 1.0}[res.method]
    if res.method == "rigid":
        assert acceleration_residual(rigid, res.q[:, keep], res.qd[:, keep], res.qdd[:, keep],
                                     w, rd2) < 1e-7
    else:
        assert acceleration_residual(model, res.q, res.qd, res.qdd, w, rd2) < 1e-7
    tol = 1e-3 if res.method == "exact" else 1e-6  # collocation: O(h^4) between nodes
    assert hermite_mismatch(res.t, res.q, res.qd, res.qdd) < tol
    d = res.diagnostics
    assert d["n_samples"] == res.n_samples == len(res.t)
    assert d["constraint_residual_max"] < 1e-10
    assert d["tracking_error_exact_max"] == pytest.approx(np.abs(res.r - res.r_desired).max(),
                                                          rel=1e-9, abs=1e-15)
    assert res.names["q"] == model.q_names and res.names["u"] == model.u_names


# --------------------------------------------------------------------------------------
# rigid
# --------------------------------------------------------------------------------------

def test_rigid_inverse_kinematics_and_zero_deformation(solve_example):
    solved = solve_example("line_rigid")
    res, model = solved.result, solved.model
    np.testing.assert_array_equal(res.q[:, 0], 0.0)
    np.testing.assert_array_equal(res.qd[:, 0], 0.0)
    np.testing.assert_array_equal(res.qdd[:, 0], 0.0)
    assert np.abs(res.r - res.r_desired).max() < 1e-10
    assert constraints_of(model, res.q).max() < 1e-10
    assert res.t[0] == 0.0 and res.t[-1] == pytest.approx(2.0) and res.n_samples == 4001


def test_rigid_velocities_and_accelerations_match_finite_differences(solve_example):
    res = solve_example("line_rigid").result
    dt = res.t[1] - res.t[0]
    fd_v = (res.q[2:] - res.q[:-2]) / (2 * dt)
    fd_a = (res.qd[2:] - res.qd[:-2]) / (2 * dt)
    # central differences are O(dt^2): |q'''| dt^2 / 6 is below 1e-5 of the scale here
    np.testing.assert_allclose(res.qd[1:-1], fd_v, atol=1e-5 * np.abs(res.qd).max())
    np.testing.assert_allclose(res.qdd[1:-1], fd_a, atol=1e-4 * np.abs(res.qdd).max())
    assert np.abs(res.qd[:, 1:]).max() > 0.1  # it does move


def test_rigid_inputs_match_independent_inverse_dynamics(solve_example):
    """M_r q'' - f_r = B_r u + C_r^T lambda, solved for (u, lambda) by numpy at samples."""
    solved = solve_example("line_rigid")
    res, rigid = solved.result, solved.model.rigid()
    keep = [1, 2, 3, 4]
    for k in range(0, res.n_samples, 97):
        q, qd, qdd = res.q[k, keep], res.qd[k, keep], res.qdd[k, keep]
        M, f = np.array(rigid.M(q)), np.array(rigid.f(q, qd)).ravel()
        A = np.hstack([rigid.B_const, np.array(rigid.C(q)).T])
        sol, *_ = np.linalg.lstsq(A, M @ qdd - f, rcond=None)
        np.testing.assert_allclose(res.u[k], sol[:2], atol=1e-9)
        np.testing.assert_allclose(res.lam[k], sol[2:], atol=1e-9)
    # at rest the rig needs no current (no gravity in the plane)
    np.testing.assert_allclose(res.u[res.t < 0.99], 0, atol=1e-12)
    np.testing.assert_allclose(res.u[res.t > 1.51], 0, atol=1e-12)


# --------------------------------------------------------------------------------------
# redefined
# --------------------------------------------------------------------------------------

def test_redefined_tracks_its_output_and_reports_drift(solve_example):
    solved = solve_example("line_redefined")
    res, model = solved.result, solved.model
    w = solved.task["w"]
    r_re = outputs_of(model, res.q, w)
    assert np.abs(r_re - res.r_desired).max() < 1e-10
    drift = np.maximum(constraints_of(model, res.q), np.abs(r_re - res.r_desired).max(axis=1))
    d = res.diagnostics
    assert d["drift_position_max"] == pytest.approx(drift.max(), rel=1e-6, abs=1e-16)
    assert d["drift_position_max"] < 1e-10
    assert d["w"] == w and d["integrator"] == "rk4"
    # the exact end-effector deviates a little, not much (the point of w = 0.9625)
    err = np.abs(res.r - res.r_desired).max()
    assert 1e-6 < err < 1e-3
    # the reported zero dynamics is the spec's
    ev = sorted((complex(*e) for e in d["zero_dynamics"]["start"]["eigenvalues"]),
                key=lambda z: (z.real, z.imag))
    assert ev[0] == pytest.approx(-18.496 - 200.740j, abs=1e-3)
    # a causal solution: nothing happens before the motion starts
    np.testing.assert_allclose(res.q[res.t < 1.0, 0], 0, atol=1e-13)
    np.testing.assert_allclose(res.u[res.t < 1.0], 0, atol=1e-10)
    assert np.abs(res.q[:, 0]).max() > 1e-4  # it bends during the motion


def test_redefined_rk4_agrees_with_dop853(solve_example):
    short = {"horizon": [0.98, 1.1]}
    rk4 = solve_example("line_redefined", short).result
    dop = solve_example("line_redefined", {**short, "options": {"integrator": "dop853"}}
                        ).result
    assert dop.diagnostics["integrator"] == "dop853"
    np.testing.assert_array_equal(rk4.t, dop.t)
    np.testing.assert_allclose(rk4.q, dop.q, atol=1e-8 * max(1.0, np.abs(rk4.q).max()))
    np.testing.assert_allclose(rk4.qd, dop.qd, atol=1e-7 * np.abs(rk4.qd).max())
    np.testing.assert_allclose(rk4.u, dop.u, atol=1e-5 * np.abs(rk4.u).max())


def test_redefined_with_horizon_starting_in_the_motion(solve_example):
    """A horizon that starts during the motion starts from the pose with q_e = 0 and the
    velocities of Eq. 9 (an IVP needs an initial state); the output is still tracked."""
    res = solve_example("line_redefined", {"horizon": [1.2, 1.3]}).result
    model = load_robot()
    assert res.q[0, 0] == 0.0
    assert np.abs(outputs_of(model, res.q, 0.9625) - res.r_desired).max() < 1e-10


def load_robot():
    from flexinv.solvers.model import load_model

    return load_model("flexible_parallel_robot")


@pytest.mark.parametrize("w", [1.0, 0.975])
def test_redefined_refuses_a_non_minimum_phase_output(example_doc, w):
    doc = example_doc("line_redefined")
    doc["w"] = w
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "not_minimum_phase"
    assert exc.value.path == "/w"
    assert len(exc.value.details["eigenvalues"]) == 2


@pytest.mark.parametrize("w", [1.5, -0.1])
def test_invalid_w_is_refused(example_doc, robot, w):
    doc = example_doc("line_redefined")
    doc["w"] = w
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/w")
    with pytest.raises(FlexinvError) as exc:
        InverseModel(robot, w)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/w")


def _cart_redefined_reference(res, w, cart_ref, traj_doc, n_gl=8):
    """(M_ee - w M_es) qe'' + de qe' + ke qe = -M_es r_d'' with s = r_d - w qe, from rest,
    by variation of constants on the (uniform) sample grid: x_{k+1} = e^{A h} x_k +
    int e^{A (t_{k+1} - tau)} b g(tau) dtau, the integral by Gauss-Legendre (scipy expm)."""
    from scipy.linalg import expm

    m = cart_ref.M_ee - w * cart_ref.M_es
    args = (traj_doc["start"], traj_doc["end"], traj_doc["t_start"], traj_doc["duration"])
    A = np.array([[0.0, 1.0], [-cart_ref.ke / m, -cart_ref.de / m]])
    b = np.array([0.0, 1.0 / m])
    t = res.t
    h = t[1] - t[0]
    np.testing.assert_allclose(np.diff(t), h, rtol=1e-9)
    x, wq = np.polynomial.legendre.leggauss(n_gl)
    offsets = 0.5 * h * (x + 1)  # node - t_k
    E = expm(A * h)
    K = np.stack([0.5 * h * wq[j] * expm(A * (h - offsets[j])) @ b for j in range(n_gl)])
    tau = t[:-1, None] + offsets[None, :]
    g = -cart_ref.M_es * poly7_rd2(tau.ravel(), *args)[:, 0].reshape(tau.shape)
    forcing = g @ K  # (N - 1, 2)
    X = np.zeros((len(t), 2))
    for k in range(len(t) - 1):
        X[k + 1] = E @ X[k] + forcing[k]
    qe, qed = X[:, 0], X[:, 1]
    rd2 = poly7_rd2(t, *args)[:, 0]
    qedd = (-cart_ref.M_es * rd2 - cart_ref.de * qed - cart_ref.ke * qe) / m
    sdd = rd2 - w * qedd
    u = (cart_ref.M_es * qedd + cart_ref.M_ss * sdd) / cart_ref.kF
    return qe, qed, qedd, u


def test_variation_of_constants_reference_matches_solve_ivp(cart_ref):
    """The reference above against scipy's solve_ivp on the same ODE (validates it)."""
    res = solve_task(cart_task(w=0.5, horizon=(0.15, 0.45))).result
    qe, qed, *_ = _cart_redefined_reference(res, 0.5, cart_ref, CART_LINE)
    m = cart_ref.M_ee - 0.5 * cart_ref.M_es
    args = (CART_LINE["start"], CART_LINE["end"], CART_LINE["t_start"], CART_LINE["duration"])

    def rhs(t, x):
        g = -cart_ref.M_es * poly7_rd2(np.array([t]), *args)[0, 0]
        return [x[1], (g - cart_ref.de * x[1] - cart_ref.ke * x[0]) / m]

    sol = solve_ivp(rhs, (res.t[0], res.t[-1]), [0.0, 0.0], method="DOP853", rtol=1e-12,
                    atol=1e-15, t_eval=res.t, max_step=2e-3)
    np.testing.assert_allclose(sol.y[0], qe, atol=1e-11 * max(1.0, np.abs(qe).max()))
    np.testing.assert_allclose(sol.y[1], qed, atol=1e-10)


@pytest.mark.parametrize("w", [0.0, 0.5, 0.9])
def test_cart_redefined_matches_the_linear_zero_dynamics(cart_ref, w):
    res = solve_task(cart_task(w=w)).result
    qe, qed, qedd, u = _cart_redefined_reference(res, w, cart_ref, CART_LINE)
    scale = max(np.abs(qe).max(), 1e-12)
    assert scale > 1e-4 or w == 0.0
    np.testing.assert_allclose(res.q[:, 0], qe, atol=1e-7 * max(scale, 1e-3))
    np.testing.assert_allclose(res.qd[:, 0], qed, atol=1e-7 * max(np.abs(qed).max(), 1e-2))
    np.testing.assert_allclose(res.qdd[:, 0], qedd, atol=1e-6 * np.abs(qedd).max())
    np.testing.assert_allclose(res.q[:, 1], res.r_desired[:, 0] - w * res.q[:, 0], atol=1e-12)
    np.testing.assert_allclose(res.u[:, 0], u, atol=1e-6 * np.abs(u).max())


def test_cart_redefined_step_bound_does_not_change_the_result(cart_ref):
    """rk4 with a smaller max_step (5 sub-steps per sample) and the adaptive dop853 with a
    small step bound give the default rk4 result (short horizon: dop853 is slow)."""
    horizon = (0.19, 0.27)
    base = solve_task(cart_task(w=0.9, horizon=horizon)).result
    fine = solve_task(cart_task(w=0.9, horizon=horizon, options={"max_step": 1e-4})).result
    assert fine.diagnostics["max_step"] == 1e-4
    assert base.diagnostics["max_step"] == 5e-4
    scale = np.abs(base.q[:, 0]).max()
    np.testing.assert_allclose(fine.q, base.q, atol=1e-8 * scale)
    dop = solve_task(cart_task(w=0.9, horizon=horizon,
                               options={"integrator": "dop853", "max_step": 2.5e-4})).result
    np.testing.assert_allclose(dop.q, base.q, atol=1e-8 * scale)
    qe, *_ = _cart_redefined_reference(dop, 0.9, cart_ref, CART_LINE)
    np.testing.assert_allclose(dop.q[:, 0], qe, atol=1e-8 * scale)


@pytest.mark.slow
def test_robot_redefined_step_bound_does_not_change_the_result(solve_example):
    short = {"horizon": [0.98, 1.1]}
    base = solve_example("line_redefined", short).result
    for opts in ({"max_step": 2.5e-4}, {"integrator": "dop853", "max_step": 1e-4}):
        res = solve_example("line_redefined", {**short, "options": opts}).result
        np.testing.assert_allclose(res.q, base.q, atol=1e-8)
        np.testing.assert_allclose(res.u, base.u, atol=1e-5 * np.abs(base.u).max())


@pytest.mark.slow
def test_robot_redefined_dop853_on_the_whole_line(solve_example):
    rk4 = solve_example("line_redefined").result
    dop = solve_example("line_redefined", {"options": {"integrator": "dop853"}}).result
    np.testing.assert_allclose(rk4.q, dop.q, atol=1e-8)


# --------------------------------------------------------------------------------------
# exact: the cart against the bounded solution of the linear saddle
# --------------------------------------------------------------------------------------

def bounded_solution(t, cart_ref, traj_doc, n_gl=8):
    """qe, qe' of the bounded solution of m qe'' + de qe' + ke qe = g(t), m = M_ee - M_es < 0,
    g = -M_es r_d'': qe = A (I+ + I-) with the Green's function A e^{l+ s} (s < 0),
    A e^{l- s} (s > 0), A = 1 / (m (l- - l+)); I+ and I- by exact exponential recursions
    over the sample intervals with Gauss-Legendre quadrature inside each one."""
    m, de, ke = cart_ref.M_ee - cart_ref.M_es, cart_ref.de, cart_ref.ke
    disc = math.sqrt(de * de - 4 * m * ke)
    lp, lm = (-de - disc) / (2 * m), (-de + disc) / (2 * m)
    assert lp > 0 > lm
    A = 1.0 / (m * (lm - lp))
    args = (traj_doc["start"], traj_doc["end"], traj_doc["t_start"], traj_doc["duration"])
    t = np.asarray(t)
    x, wq = np.polynomial.legendre.leggauss(n_gl)
    a, b = t[:-1], t[1:]
    tau = 0.5 * (b - a)[:, None] * x[None, :] + 0.5 * (a + b)[:, None]
    g = -cart_ref.M_es * poly7_rd2(tau.ravel(), *args)[:, 0].reshape(tau.shape)
    h = 0.5 * (b - a)[:, None] * wq[None, :]
    Jp = (np.exp(lp * (a[:, None] - tau)) * g * h).sum(axis=1)
    Jm = (np.exp(lm * (b[:, None] - tau)) * g * h).sum(axis=1)
    n = len(t)
    Ip, Im = np.zeros(n), np.zeros(n)
    for k in range(n - 2, -1, -1):
        Ip[k] = math.exp(lp * (a[k] - b[k])) * Ip[k + 1] + Jp[k]
    for k in range(1, n):
        Im[k] = math.exp(lm * (b[k - 1] - a[k - 1])) * Im[k - 1] + Jm[k - 1]
    return A * (Ip + Im), A * (lp * Ip + lm * Im), (lp, lm)


def test_cart_exact_matches_the_bounded_solution(solve_example, cart_ref):
    solved = solve_example("cart_line_exact")
    res = solved.result
    traj = solved.task["trajectory"]
    qe, qed, (lp, lm) = bounded_solution(res.t, cart_ref, traj)
    assert lp == pytest.approx(60.8128, abs=5e-5) and lm == pytest.approx(-56.6682, abs=5e-5)
    assert np.abs(qe).max() > 1e-3
    np.testing.assert_allclose(res.q[:, 0], qe, atol=1e-7)
    np.testing.assert_allclose(res.qd[:, 0], qed, atol=1e-4 * np.abs(qed).max())
    np.testing.assert_allclose(res.q[:, 1], res.r_desired[:, 0] - res.q[:, 0], atol=1e-12)
    rd2 = poly7_rd2(res.t, traj["start"], traj["end"], traj["t_start"], traj["duration"])[:, 0]
    m = cart_ref.M_ee - cart_ref.M_es
    qedd = (-cart_ref.M_es * rd2 - cart_ref.de * qed - cart_ref.ke * qe) / m
    u = (cart_ref.M_es * qedd + cart_ref.M_ss * (rd2 - qedd)) / cart_ref.kF
    np.testing.assert_allclose(res.u[:, 0], u, atol=1e-4 * np.abs(u).max())


def test_cart_exact_converges_to_the_bounded_solution_with_the_mesh(solve_example, cart_ref):
    solved = solve_example("cart_line_exact", {"options": {"intervals": 2000}})
    res = solved.result
    qe, qed, _ = bounded_solution(res.t, cart_ref, solved.task["trajectory"])
    np.testing.assert_allclose(res.q[:, 0], qe, atol=1e-9)
    np.testing.assert_allclose(res.qd[:, 0], qed, atol=1e-7)


# --------------------------------------------------------------------------------------
# exact: the robot
# --------------------------------------------------------------------------------------

def test_robot_exact_tracks_the_exact_end_effector(solve_example):
    solved = solve_example("line_exact")
    res, model = solved.result, solved.model
    assert np.abs(outputs_of(model, res.q, 1.0) - res.r_desired).max() < 1e-10
    assert constraints_of(model, res.q).max() < 1e-10
    assert res.diagnostics["newton_residual"] <= 1e-10
    assert np.abs(res.q[:, 0]).max() > 1e-3


def _decay_rate(t, x, lo, hi):
    k = (t >= lo) & (t <= hi)
    assert np.all(np.sign(x[k]) == np.sign(x[k][0])), "not a single exponential"
    return np.polyfit(t[k], np.log(np.abs(x[k])), 1)[0]


def test_robot_exact_preactuation_grows_with_the_unstable_eigenvalue(solve_example):
    res = solve_example("line_exact").result
    t, qe = res.t, res.q[:, 0]
    before = t < 1.0
    assert np.ptp(res.r_desired[before], axis=0).max() == 0.0  # at rest
    # the inputs act before the output moves (noncausal inverse)
    assert np.abs(res.u[(t > 0.95) & before]).max() > 1e-3
    assert _decay_rate(t, qe, 0.9, 0.98) == pytest.approx(LAMBDA_U, rel=2e-3)
    assert _decay_rate(t, res.u[:, 0], 0.9, 0.98) == pytest.approx(LAMBDA_U, rel=2e-3)
    assert abs(qe[0]) < 1e-12 and np.abs(res.u[0]).max() < 1e-9


def test_robot_exact_postactuation_decays_with_the_stable_eigenvalue(solve_example):
    res = solve_example("line_exact").result
    t, qe = res.t, res.q[:, 0]
    after = t > 1.5
    assert np.ptp(res.r_desired[after], axis=0).max() == 0.0
    assert np.abs(res.u[(t > 1.5) & (t < 1.55)]).max() > 1e-3
    assert _decay_rate(t, qe, 1.55, 1.65) == pytest.approx(LAMBDA_S, rel=2e-3)
    assert abs(qe[-1]) < 1e-12


def test_robot_exact_auto_horizon_windows(solve_example):
    res = solve_example("line_exact", {"horizon": "auto"}).result
    pre, post = math.log(1e9) / LAMBDA_U, math.log(1e9) / -LAMBDA_S
    assert res.t[0] == pytest.approx(1.0 - pre, abs=1e-5)
    assert res.t[-1] <= 1.5 + post + 1e-9
    assert res.t[-1] > 1.5 + post - 5e-4
    d = res.diagnostics
    assert d["preactuation_window"] == pytest.approx(pre, rel=1e-5)
    assert d["postactuation_window"] == pytest.approx(post, rel=1e-5)
    # the tails at the ends of the auto horizon are at the neglected level
    assert abs(res.q[0, 0]) < 1e-9 and abs(res.q[-1, 0]) < 1e-9


# --------------------------------------------------------------------------------------
# time grid
# --------------------------------------------------------------------------------------

def _task(horizon, dt=5e-4, traj=None):
    traj = traj or {"kind": "line", "start": [0.0, -0.55], "end": [0.2, -0.35],
                    "t_start": 1.0, "duration": 0.5, "profile": "poly7"}
    return InversionTask(trajectory_from_document(traj, 2), horizon, dt, 1.0)


@pytest.mark.parametrize("horizon, dt, n", [
    ((0.0, 2.0), 5e-4, 4001), ((0.0, 1.0003), 5e-4, 2001), ((0.0, 0.3), 0.1, 4),
    ((0.5, 0.6), 1e-3, 101), ((-1.0, 1.0), 0.25, 9), ((0.0, 1.0), 0.3, 4),
])
def test_time_grid_has_horizon_over_sample_time_plus_one_samples(horizon, dt, n):
    t = time_grid(_task(horizon, dt))
    assert len(t) == n == math.floor((horizon[1] - horizon[0]) / dt + 1e-9) + 1
    assert t[0] == horizon[0]
    assert t[-1] <= horizon[1] + 1e-12
    np.testing.assert_allclose(np.diff(t), dt, rtol=1e-12)


def test_time_grid_auto_keeps_the_windows_and_the_rest_margin():
    task = _task("auto")
    t = time_grid(task, pre=0.05, post=0.3)
    assert t[0] == pytest.approx(1.0 - REST_MARGIN) and t[-1] == pytest.approx(1.8, abs=5e-4)
    t = time_grid(task, pre=0.25, post=0.0)
    assert t[0] == pytest.approx(0.75) and t[-1] == pytest.approx(1.5 + REST_MARGIN, abs=5e-4)


@pytest.mark.parametrize("horizon", [(1.0, 1.0), (2.0, 0.0)])
def test_time_grid_refuses_an_empty_horizon(horizon):
    with pytest.raises(FlexinvError) as exc:
        time_grid(_task(horizon))
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/horizon")


def test_window_from_eigenvalues():
    assert window_from_eigenvalues(np.array([143.172]), 1e-9) == pytest.approx(
        math.log(1e9) / 143.172)
    assert window_from_eigenvalues(np.array([-18.5, -18.5, -300.0]), 1e-9) == pytest.approx(
        math.log(1e9) / 18.5)
    assert window_from_eigenvalues(np.array([-0.22]), 1e-9) == MAX_WINDOW
    assert window_from_eigenvalues(np.array([]), 1e-9) == 0.0  # no mode, no window


def test_auto_horizons_of_rigid_and_redefined(solve_example):
    rigid = solve_example("line_rigid", {"horizon": "auto"}).result
    assert rigid.t[0] == pytest.approx(1.0 - REST_MARGIN)
    assert rigid.t[-1] == pytest.approx(1.5 + REST_MARGIN, abs=5e-4)
    red = solve_example("line_redefined", {"horizon": "auto"}).result
    post = math.log(1e9) / 18.496254
    assert red.t[0] == pytest.approx(1.0 - REST_MARGIN)
    assert red.t[-1] == pytest.approx(1.5 + post, abs=6e-4)
    assert red.diagnostics["postactuation_window"] == pytest.approx(post, rel=1e-5)
    # the oscillation has decayed to the neglected level at the end
    assert abs(red.q[-1, 0]) < 1e-8


# --------------------------------------------------------------------------------------
# refusals
# --------------------------------------------------------------------------------------

def _first_sample_beyond_reach(dt=5e-4):
    """First sample time of the reference line (y = -0.55 -> -0.75 in 0.5 s from t = 1 s)
    with y < -l2 = -0.7: sigma(tau) > 0.75, sigma written out."""
    t = 1.0 + dt * np.arange(1001)
    tau = (t - 1.0) / 0.5
    sigma = 35 * tau**4 - 84 * tau**5 + 70 * tau**6 - 20 * tau**7
    return float(t[np.argmax(-0.55 - 0.2 * sigma < -0.7)])


@pytest.mark.parametrize("name", ["line_rigid", "line_redefined", "line_exact"])
def test_line_leaving_the_reach_is_outside_workspace(example_doc, name):
    doc = example_doc(name)
    doc["trajectory"]["end"] = [0.0, -0.75]
    if name == "line_rigid":
        # a short horizon past the exit: every unreachable sample costs a root-finder run
        # (see test_unreachable_line_is_refused_quickly)
        doc["horizon"] = [0.0, 1.33]
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "outside_workspace"
    if name == "line_rigid":
        assert exc.value.path == "/trajectory"
        assert exc.value.details["time"] == pytest.approx(_first_sample_beyond_reach(),
                                                          abs=1e-9)
    else:  # the end rest pose is checked before anything is integrated
        assert "0.75" in exc.value.message


def test_unreachable_line_is_refused_without_refining_every_sample(example_doc, monkeypatch):
    """docs/architecture.md: a bad task never stalls the service. Once the continuation
    meets a sample the root finder cannot solve, it stops there: the refusal costs a
    bounded number of root-finder solves (counted through the real function), not one per
    remaining sample."""
    from flexinv.solvers.inverse_model import InverseModel

    calls = {"n": 0}
    real = InverseModel.restore_function

    def counting(self):
        solver = real(self)

        def solve(*args):
            calls["n"] += 1
            return solver(*args)

        return solve

    monkeypatch.setattr(InverseModel, "restore_function", counting)
    doc = example_doc("line_rigid")
    doc["trajectory"]["end"] = [0.0, -0.75]
    doc["horizon"] = [0.0, 1.6]
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert exc.value.code == "outside_workspace"
    # the first time y_d passes below -l2 = -0.7 m: the refusal names the first bad sample
    traj = trajectory_from_document(doc["trajectory"], 2)
    t = np.arange(0.0, 1.6 + 1e-12, 5e-4)
    unreachable = traj.evaluate(t, 0)[0][:, 1] < -0.7
    assert exc.value.details["time"] <= t[np.argmax(unreachable)] + 1e-9
    # the start pose, the few samples at the edge of the reach, the first unsolvable one:
    # a handful of solves, against one per unreachable sample before (hundreds)
    assert unreachable.sum() > 500
    assert calls["n"] <= 5


def test_line_into_the_singular_pose_is_near_singularity(example_doc):
    """y -> -l2 cos(1e-4): a1 -> pi/2 - 1e-4 and a2 -> -pi/2: Delta is singular (Sect. 3.2.4)."""
    doc = example_doc("line_rigid")
    doc["trajectory"]["end"] = [0.0, -0.7 * math.cos(1e-4)]
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc, enforce_limits=False)
    assert exc.value.code == "near_singularity"
    assert 1.0 < exc.value.details["time"] <= 1.5
    assert exc.value.details["cond"] > 1e3


def test_unknown_method(robot):
    with pytest.raises(FlexinvError) as exc:
        solve_inversion(robot, _task((0.0, 1.0)), "shooting")
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/method")


def test_options_for_another_method_are_refused(example_doc):
    doc = example_doc("line_rigid")
    doc["options"] = {"integrator": "dop853"}
    with pytest.raises(FlexinvError) as exc:
        solve_task(doc)
    assert (exc.value.code, exc.value.path) == ("invalid_task", "/options/integrator")


def test_solve_inversion_default_options_match_solve_task(solve_example, robot):
    solved = solve_example("line_rigid")
    res = solve_inversion(robot, _task((0.0, 2.0)), "rigid", RigidOptions())
    np.testing.assert_array_equal(res.q, solved.result.q)
    np.testing.assert_array_equal(res.u, solved.result.u)
