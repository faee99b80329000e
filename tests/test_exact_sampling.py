"""The fast pieces of method ``exact`` against the slower ways they replace: the samples
restored and post-processed in one mapped call against continuation plus a separate
post-processing, the collocation polynomials at the samples by one mapped call against
numpy's basis products and polynomials they reproduce, the banded LU of the condensed
Newton system against a dense solve, and the residual-only evaluation against the full
one."""

from __future__ import annotations

import numpy as np
import pytest

from flexinv.client.examples import example_task
from flexinv.solvers.collocation import collocation
from flexinv.solvers.inverse_model import continuation_poses, inverse_model
from flexinv.solvers.model import load_model
from flexinv.solvers.newton import banded_solve, newton, reduced_pattern
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.post_processing import post_process
from flexinv.solvers.sample_grid import sample
from flexinv.solvers.stable_inversion import (
    boundary_value_problem,
    interpolate,
    quasi_static_guess,
    rest_phases,
    restore_and_post_process,
    restore_samples,
    transcription,
)
from flexinv.solvers.trajectories import trajectory_from_document


@pytest.fixture(scope="module")
def line():
    doc = example_task("line_exact")
    model = load_model(doc["model"]["name"])
    task = InversionTask(trajectory_from_document(doc["trajectory"], model.n_r),
                         horizon=tuple(doc["horizon"]))
    return model, task


def _sampled_states(model, task, n: int = 400):
    """x_i and an approximate q_d at ``n`` samples of the line: the rigid pose's
    coordinates with a smooth small deformation, perturbed q_d as the guess."""
    inv = inverse_model(model, 1.0)
    bvp = boundary_value_problem(model, task, ExactOptions())
    t = np.linspace(bvp.t[0], bvp.t[-1], n)
    s = sample(task, t)
    ni = inv.n_i
    xi = np.zeros((n, 2 * ni))
    xi[:, :ni] = 1e-4 * np.sin(2 * np.pi * t)[:, None]
    xi[:, ni:] = 2e-4 * np.pi * np.cos(2 * np.pi * t)[:, None]
    q_rigid = restore_samples(model, inv, s, np.zeros_like(xi),
                              np.tile(inv.pose(s.rd[0])[list(inv.partition.dependent)], (n, 1)))
    z_guess = q_rigid[:, list(inv.partition.dependent)] + 1e-6
    return inv, s, xi, z_guess


def test_one_mapped_call_equals_continuation_and_post_processing(line):
    model, task = line
    inv, s, xi, z_guess = _sampled_states(model, task)
    q, sig = restore_and_post_process(model, inv, s, xi, z_guess)
    q_ref = restore_samples(model, inv, s, xi, z_guess)
    sig_ref = post_process(model, inv, s, q_ref, xi[:, inv.n_i:], "minimal")
    assert np.abs(q - q_ref).max() < 1e-12
    assert sig["residual"].max() < 1e-12
    for key in ("qd", "qdd", "lam", "u", "r"):
        scale = np.abs(sig_ref[key]).max()
        assert np.abs(sig[key] - sig_ref[key]).max() <= 1e-10 * scale, key
    assert np.allclose(sig["cond"], sig_ref["cond"], rtol=1e-9)


def test_a_guess_too_far_falls_back_to_continuation(line):
    model, task = line
    inv, s, xi, z_guess = _sampled_states(model, task)
    bad = z_guess.copy()
    bad[5] = np.nan  # the fixed Newton steps cannot restore this sample
    q, sig = restore_and_post_process(model, inv, s, xi, bad)
    q_ref = restore_samples(model, inv, s, xi, z_guess)
    assert np.all(np.isfinite(q))
    assert np.abs(q - q_ref).max() < 1e-12
    assert sig["residual"].max() < 1e-10


@pytest.mark.parametrize("n_s,n_u,nx", [(1, 1, 2), (2, 2, 4), (1, 3, 4)])
def test_banded_lu_equals_a_dense_solve(n_s, n_u, nx):
    rng = np.random.default_rng(n_s + 10 * n_u + 100 * nx)
    N = 30
    Ts, Tu = rng.normal(size=(n_s, nx)), rng.normal(size=(n_u, nx))
    A = rng.normal(size=(N, nx, nx))
    # [T_s; -A_0 I; -A_1 I; ...; T_u] written out densely
    dense = np.zeros(((N + 1) * nx, (N + 1) * nx))
    dense[:n_s, :nx] = Ts
    for k in range(N):
        r = n_s + k * nx
        dense[r:r + nx, k * nx:(k + 1) * nx] = -A[k]
        dense[r:r + nx, (k + 1) * nx:(k + 2) * nx] = np.eye(nx)
    dense[n_s + N * nx:, N * nx:] = Tu
    # the entries in the order condensed_step hands them over
    pattern = reduced_pattern(N, nx, n_s, n_u)
    data = np.concatenate([Ts.ravel(), (-A).ravel(), np.ones(N * nx), Tu.ravel()])
    rhs = rng.normal(size=(N + 1) * nx)
    x = banded_solve(pattern, data, rhs)
    assert np.allclose(x, np.linalg.solve(dense, rhs), rtol=1e-9, atol=1e-12)


def test_banded_lu_refuses_a_singular_system():
    pattern = reduced_pattern(5, 2, 1, 1)
    data = np.zeros(pattern.slots.size)
    with pytest.raises(np.linalg.LinAlgError):
        banded_solve(pattern, data, np.ones(pattern.n))


def test_residual_only_evaluation_equals_the_full_one(line):
    model, task = line
    inv = inverse_model(model, 1.0)
    bvp = boundary_value_problem(model, task, ExactOptions())
    col = collocation("radau", 7)
    tr = transcription(inv, "radau", 7, 40, bvp.zds[0].T_s.shape[0], bvp.zds[1].T_u.shape[0])
    grid = np.linspace(bvp.t[0], bvp.t[-1], 41)
    h = np.diff(grid)
    tc = grid[:-1, None] + h[:, None] * col.tau[None, 1:]
    dr = task.trajectory.evaluate(tc.ravel(), order=2)
    tr.h[...] = h
    tr.P[...] = np.hstack([dr[0], dr[1], dr[2]])
    V = np.random.default_rng(0).normal(scale=1e-3, size=tr.n_unknowns)
    full = tr.evaluate(V, bvp.boundary)
    quick = tr.evaluate(V, bvp.boundary, jacobian=False)
    assert np.abs(full).max() > 1e-6  # a point off the solution
    np.testing.assert_allclose(quick, full, rtol=1e-13, atol=1e-15)


def _line_transcription(model, task, n_intervals: int):
    """The line's transcription on a uniform mesh of ``n_intervals``, with its parameters
    set, and r_d at the collocation points."""
    inv = inverse_model(model, 1.0)
    bvp = boundary_value_problem(model, task, ExactOptions())
    col = collocation("radau", 7)
    tr = transcription(inv, "radau", 7, n_intervals, bvp.zds[0].T_s.shape[0],
                       bvp.zds[1].T_u.shape[0])
    grid = np.linspace(bvp.t[0], bvp.t[-1], n_intervals + 1)
    h = np.diff(grid)
    tc = grid[:-1, None] + h[:, None] * col.tau[None, 1:]
    dr = task.trajectory.evaluate(tc.ravel(), order=2)
    tr.h[...] = h
    tr.P[...] = np.hstack([dr[0], dr[1], dr[2]])
    return inv, bvp, tr, dr


def test_quasi_static_guess_is_closer_and_reaches_the_same_solution(line):
    model, task = line
    inv, bvp, tr, dr = _line_transcription(model, task, 200)
    bc = bvp.boundary
    N, d, nx, nz = tr.N, tr.col.degree, tr.nx, tr.nz
    Z0 = continuation_poses(inv, bvp.zds[0].q_eq.copy(),
                            np.hstack([np.zeros((N * d, inv.n_i)), dr[0]]))
    W0 = np.zeros((N, tr.nw))
    W0[:, (d + 1) * nx:] = Z0.reshape(N, d * nz)
    V_rigid = np.concatenate([W0.ravel(), np.zeros(nx)])
    V_guess = quasi_static_guess(tr, bc, V_rigid, bvp.zds, dr[0])
    r_rigid = np.abs(tr.evaluate(V_rigid, bc, jacobian=False)).max()
    r_guess = np.abs(tr.evaluate(V_guess, bc, jacobian=False)).max()
    assert r_guess < 0.1 * r_rigid
    V1, rep1 = newton(tr, bc, V_rigid, 1e-10, 20, line_search=True)
    V2, rep2 = newton(tr, bc, V_guess, 1e-10, 20, line_search=True)
    assert rep1.success and rep2.success
    assert rep2.iterations < rep1.iterations
    X1 = tr.split(V1)[0][:, :(d + 1) * nx]
    X2 = tr.split(V2)[0][:, :(d + 1) * nx]
    assert np.abs(X2 - X1).max() <= 1e-10 * np.abs(X1).max()


def test_rest_phases_take_the_linearization_of_the_mapped_call(line):
    """Samples outside the active window: the linearization at the rest pose against the
    mapped call itself, at states a small distance from the rest pose (larger than the
    solution's, so that the linear term shows)."""
    model, task = line
    inv = inverse_model(model, 1.0)
    bvp = boundary_value_problem(model, task, ExactOptions())
    s = sample(task, bvp.t)
    phases = rest_phases(bvp, task.trajectory)
    assert [p.index.stop > p.index.start for p in phases] == [True, True]
    n, ni = len(s.t), inv.n_i
    ind, dep = list(inv.partition.independent), list(inv.partition.dependent)
    xi = np.zeros((n, 2 * ni))
    xi[:, :ni] = 1e-4 * np.sin(2 * np.pi * s.t)[:, None]  # inside the window
    xi[:, ni:] = 2e-4 * np.pi * np.cos(2 * np.pi * s.t)[:, None]
    z_guess = np.empty((n, len(dep)))
    for phase, zd in zip(phases, bvp.zds, strict=True):
        k = phase.index
        xi[k] = phase.x_eq + 1e-7 * np.stack([np.sin(30 * s.t[k]), np.cos(30 * s.t[k])],
                                             axis=1)[:, :2 * ni]
        z_guess[k] = zd.q_eq[dep]
    inside = np.ones(n, dtype=bool)
    for phase in phases:
        inside[phase.index] = False
    z_guess[inside] = restore_samples(model, inv, sample(task, s.t[inside]),
                                      np.zeros((inside.sum(), 2 * ni)),
                                      np.tile(bvp.zds[0].q_eq[dep], (inside.sum(), 1))
                                      )[:, dep]
    q_lin, sig_lin = restore_and_post_process(model, inv, s, xi, z_guess, phases)
    q_ref, sig_ref = restore_and_post_process(model, inv, s, xi, z_guess)
    assert np.abs(q_lin - q_ref).max() < 1e-13
    assert sig_lin["residual"].max() < 1e-12
    rest = ~inside
    for key in ("qd", "qdd", "lam", "u", "r"):
        scale = np.abs(sig_ref[key]).max()
        err = np.abs(sig_lin[key] - sig_ref[key]).max()
        assert err <= 1e-10 * scale, key
    # the linear term matters: the rest pose's own output is further off
    for phase in phases:
        const = phase.out[len(dep):][None]
        ref = np.hstack([sig_ref["qd"], sig_ref["qdd"]])[phase.index]
        w = ref.shape[1]
        assert np.abs(const[:, :w] - ref).max() > 1e3 * np.abs(
            np.hstack([sig_lin["qd"], sig_lin["qdd"]])[phase.index] - ref).max()
    assert np.abs(q_lin[rest][:, ind] - xi[rest][:, :ni]).max() == 0.0


def test_condensed_newton_step_solves_the_full_linear_system(line):
    """The step of the compiled per-interval condensation (its positions from its velocities)
    and the banded system against a dense solve with the full Jacobian of all residuals, by
    central differences, on a small mesh away from the solution."""
    model, task = line
    inv, bvp, tr, _ = _line_transcription(model, task, 6)
    bc = bvp.boundary
    rng = np.random.default_rng(3)
    V = rng.normal(scale=1e-3, size=tr.n_unknowns)
    W, _ = tr.split(V)  # q_d near the rigid poses, so that the point is a reasonable one
    d, nx = tr.col.degree, tr.nx
    pose = bvp.zds[0].q_eq[list(inv.partition.dependent)]
    W[:, (d + 1) * nx:] += np.tile(pose, d)
    F = tr.evaluate(V, bc)
    step = tr.newton_step(F, bc)
    J = np.empty((F.size, V.size))
    eps = 1e-6
    for k in range(V.size):
        e = np.zeros(V.size)
        e[k] = eps
        J[:, k] = (tr.evaluate(V + e, bc, jacobian=False)
                   - tr.evaluate(V - e, bc, jacobian=False)) / (2 * eps)
    dense = np.linalg.solve(J, -F)
    assert np.abs(step).max() > 1e-4  # a real step
    np.testing.assert_allclose(step, dense, rtol=0, atol=1e-6 * np.abs(dense).max())


@pytest.mark.parametrize("scheme, degree", [("radau", 7), ("legendre", 5)])
@pytest.mark.parametrize("interior", [False, True])
def test_polynomials_at_the_samples_in_one_mapped_call(scheme, degree, interior):
    """``interpolate`` against numpy: the Lagrange basis (``Collocation.basis_values`` or
    ``interior_basis_values``) times the gathered values; and a polynomial of degree
    L - 1 through the points' values is reproduced between them."""
    col = collocation(scheme, degree)
    nodes = col.tau[1:] if interior else col.tau
    L, width, N = nodes.size, 3, 9
    rng = np.random.default_rng(7)
    values = rng.normal(size=(N, L * width))
    s = np.concatenate([rng.uniform(0, 1, 200), [0.0, 1.0]])
    k = rng.integers(0, N, s.size)
    got = interpolate(col, values, width, s, k, interior=interior)
    basis = col.interior_basis_values(s) if interior else col.basis_values(s)
    want = np.einsum("nl,nlx->nx", basis, values.reshape(N, L, width)[k])
    assert got.shape == (s.size, width)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
    # a polynomial of degree L - 1 per interval and output, through its values at the nodes
    coef = rng.normal(size=(N, width, L))
    at = np.stack([np.polynomial.polynomial.polyval(x, coef.transpose(2, 0, 1))
                   for x in nodes], axis=1)  # (N, L, width)
    exact = np.polynomial.polynomial.polyval(s, coef.transpose(2, 0, 1))  # (N, width, n)
    got = np.empty((s.size, width))
    out = interpolate(col, at.reshape(N, L * width), width, s, k, interior=interior, out=got)
    assert np.shares_memory(out, got)  # written in place
    np.testing.assert_allclose(got, exact[k, :, np.arange(s.size)], rtol=0, atol=1e-11)
