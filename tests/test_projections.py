"""Projections (solvers/projections.py) and the inverse model's Eqs. 9, 21, 22, 24
(solvers/inverse_model.py) against independent answers:

* the accelerations and (lambda, u) of the index-3 DAE by ONE dense linear solve of
  [M  -G^T; Gamma  0] [q''; (lambda, u)] = [f; -gamma''] (numpy), no projection at all;
* gamma'' by central differences of Gamma along q';
* numpy's QR (projectors, null spaces, least-squares minimum-norm solutions).
"""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.projections import (
    HouseholderQR,
    SingularProjection,
    accelerations,
    householder_qr,
    partitioning_matrices,
    qr_matrices,
)

METHODS = ("partitioning", "qr", "mixed")


def arr(x) -> np.ndarray:
    return np.array(x, dtype=float).ravel()


@functools.cache
def _inv(model, w):
    return InverseModel(model, w)


@pytest.fixture(scope="module")
def inv_for(robot, cart):
    models = {"robot": robot, "cart": cart}
    return lambda name, w: _inv(models[name], w)


def consistent_state(inv, rng):
    """A random state on the servo-constraint manifold: pose with a random qe and output r,
    velocity by Eq. 9 from random q_i' and r_d', random r_d''."""
    model = inv.model
    if model.n_c:
        r = np.array([0.0, -0.55]) + rng.uniform(0, 1) * np.array([0.2, 0.2]) \
            + rng.uniform(-0.02, 0.02, 2)
    else:
        r = rng.uniform(-0.2, 0.2, 1)
    qi = rng.uniform(-0.01, 0.01, inv.n_i)
    q = inv.pose(r, qi)
    rd1 = rng.normal(size=model.n_r) * 0.3
    qd = arr(inv.velocity(q, rng.normal(size=inv.n_i) * 0.5, rd1))
    rd2 = rng.normal(size=model.n_r) * 2.0
    return q, qd, rd1, rd2


def kkt(M, f, Gamma, G, gamma_dd):
    """Independent answer: q'' and [lambda; u] of the full DAE by one dense solve."""
    n, m = M.shape[0], Gamma.shape[0]
    K = np.block([[M, -G.T], [Gamma, np.zeros((m, m))]])
    sol = np.linalg.solve(K, np.concatenate([f, -gamma_dd]))
    return sol[:n], sol[n:]


def numbers(inv, q, qd, rd2):
    model = inv.model
    return (np.array(model.M(q)), arr(model.f(q, qd)), np.array(inv.Gamma(q)),
            np.array(inv.G(q)), arr(inv.gamma_dd(q, qd, rd2)))


CASES = [("robot", 1.0), ("robot", 0.9625), ("robot", 0.0), ("cart", 1.0), ("cart", 0.5)]


# --------------------------------------------------------------------------------------
# building blocks against finite differences
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, w", CASES)
def test_gamma_and_gamma_dd_match_finite_differences(inv_for, name, w):
    inv = inv_for(name, w)
    rng = np.random.default_rng(1)
    q, qd, _, rd2 = consistent_state(inv, rng)
    rd = arr(inv.output(q))
    h = 1e-6
    Gam = np.array(inv.Gamma(q))
    fd = np.stack([(arr(inv.residual(q + h * e, rd)) - arr(inv.residual(q - h * e, rd)))
                   / (2 * h) for e in np.eye(q.size)], axis=1)
    np.testing.assert_allclose(Gam, fd, atol=1e-8)
    # gamma'' = (d/dt Gamma) q' - [0; r_d'']: central difference of Gamma along q'
    h = 1e-5
    Gdot = (np.array(inv.Gamma(q + h * qd)) - np.array(inv.Gamma(q - h * qd))) / (2 * h)
    want = Gdot @ qd - np.concatenate([np.zeros(inv.model.n_c), rd2])
    np.testing.assert_allclose(arr(inv.gamma_dd(q, qd, rd2)), want, atol=1e-7)
    # G = [C; B^T]
    model = inv.model
    np.testing.assert_array_equal(np.array(inv.G(q)),
                                  np.vstack([np.array(model.C(q)), model.B_const.T]))


@pytest.mark.parametrize("name, w", CASES)
def test_velocity_eq9_satisfies_the_velocity_constraints(inv_for, name, w):
    inv = inv_for(name, w)
    rng = np.random.default_rng(2)
    q, _, _, _ = consistent_state(inv, rng)
    qdi, rd1 = rng.normal(size=inv.n_i), rng.normal(size=inv.model.n_r)
    qd = arr(inv.velocity(q, qdi, rd1))
    np.testing.assert_allclose(qd[list(inv.partition.independent)], qdi, rtol=1e-14)
    gamma_d1 = np.concatenate([np.zeros(inv.model.n_c), -rd1])
    np.testing.assert_allclose(np.array(inv.Gamma(q)) @ qd + gamma_d1, 0, atol=1e-12)


# --------------------------------------------------------------------------------------
# null spaces and the three methods
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, w", CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_projection_matrices_annihilate_gamma_and_G(inv_for, name, w, seed):
    inv = inv_for(name, w)
    q, *_ = consistent_state(inv, np.random.default_rng(seed))
    Gam, G = np.array(inv.Gamma(q)), np.array(inv.G(q))
    ind = list(inv.partition.independent)
    Jr, Jl = partitioning_matrices(Gam, G, ind)
    fi = q.size - Gam.shape[0]
    assert Jr.shape == Jl.shape == (q.size, fi)
    np.testing.assert_allclose(Gam @ Jr, 0, atol=1e-12)
    np.testing.assert_allclose(G @ Jl, 0, atol=1e-12)
    np.testing.assert_array_equal(Jr[ind], np.eye(fi))
    np.testing.assert_array_equal(Jl[ind], np.eye(fi))
    for A in (Gam, G):
        Q1, R, J = qr_matrices(A)
        np.testing.assert_allclose(A @ J, 0, atol=1e-12)
        np.testing.assert_allclose(J.T @ J, np.eye(fi), atol=1e-13)
        np.testing.assert_allclose(Q1 @ R, A.T, atol=1e-12)
        # the two null-space bases span the same space
        Jp = Jr if A is Gam else Jl
        P = J @ J.T
        np.testing.assert_allclose(P @ Jp, Jp, atol=1e-11)


@pytest.mark.parametrize("name, w", CASES)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_three_methods_agree_with_the_full_dae_solve(inv_for, name, w, seed):
    inv = inv_for(name, w)
    q, qd, rd1, rd2 = consistent_state(inv, np.random.default_rng(seed))
    M, f, Gam, G, gdd = numbers(inv, q, qd, rd2)
    qdd_ref, lam_u = kkt(M, f, Gam, G, gdd)
    scale = max(1.0, np.abs(qdd_ref).max())
    ind = list(inv.partition.independent)
    for method in METHODS:
        qdd = accelerations(method, M, f, Gam, G, gdd, ind)
        np.testing.assert_allclose(qdd, qdd_ref, atol=1e-10 * scale, err_msg=method)
    # the symbolic versions of Eq. 22 (minimal form) and Eq. 21 (chain, QR)
    np.testing.assert_allclose(arr(inv.accel_minimal(q, qd, rd2)), qdd_ref, atol=1e-10 * scale)
    qdot, qddot = inv.rhs_chain(q, qd, rd1, rd2)
    np.testing.assert_allclose(arr(qddot), qdd_ref, atol=1e-10 * scale)
    # Eq. 21's velocity projection leaves a consistent q' unchanged
    np.testing.assert_allclose(arr(qdot), qd, atol=1e-12)
    # Eq. 24 gives the same multipliers and inputs
    lam, u, cond = inv.inputs_and_multipliers(q, qd, rd2)
    np.testing.assert_allclose(np.concatenate([lam, u]), lam_u,
                               atol=1e-9 * max(1.0, np.abs(lam_u).max()))
    assert np.isfinite(cond) and cond >= 1.0


@pytest.mark.parametrize("name, w", CASES)
def test_rhs_chain_projects_an_inconsistent_velocity(inv_for, name, w):
    """Eq. 21: q' on the left-hand side satisfies Gamma q' + gamma' = 0 for any input q'."""
    inv = inv_for(name, w)
    rng = np.random.default_rng(5)
    q, qd, rd1, rd2 = consistent_state(inv, rng)
    bad = qd + rng.normal(size=qd.size) * 0.1
    qdot = arr(inv.rhs_chain(q, bad, rd1, rd2)[0])
    gamma_d1 = np.concatenate([np.zeros(inv.model.n_c), -rd1])
    np.testing.assert_allclose(np.array(inv.Gamma(q)) @ qdot + gamma_d1, 0, atol=1e-12)
    # and it is the orthogonal projection: the correction lies in the row space of Gamma
    Q1, _, _ = qr_matrices(np.array(inv.Gamma(q)))
    d = qdot - bad
    np.testing.assert_allclose(Q1 @ (Q1.T @ d), d, atol=1e-12)


# --------------------------------------------------------------------------------------
# Eq. 24
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name, w", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_decoupling_satisfies_dynamics_and_constraint_accelerations(inv_for, name, w, seed):
    inv = inv_for(name, w)
    model = inv.model
    q, qd, _, rd2 = consistent_state(inv, np.random.default_rng(10 + seed))
    lam, u, cond = inv.inputs_and_multipliers(q, qd, rd2)
    qdd = arr(inv.accel_minimal(q, qd, rd2))
    M, f, Gam, G, gdd = numbers(inv, q, qd, rd2)
    C = np.array(model.C(q)) if model.n_c else np.zeros((0, q.size))
    res = M @ qdd - f - model.B_const @ u - C.T @ lam
    np.testing.assert_allclose(res, 0, atol=1e-9 * max(1.0, np.abs(f).max()))
    np.testing.assert_allclose(Gam @ qdd + gdd, 0, atol=1e-9 * max(1.0, np.abs(qdd).max()))
    # Delta = Gamma M^-1 G^T (numpy) and the reported condition number is its 2-norm one
    Delta = Gam @ np.linalg.solve(M, G.T)
    np.testing.assert_allclose(np.array(inv.decoupling(q, qd, rd2)[2]), Delta,
                               rtol=1e-10, atol=1e-12)
    assert cond == pytest.approx(np.linalg.cond(Delta), rel=1e-8)


def _pose_near_a1_half_pi(delta):
    """A pose on c = 0 with a1 = pi/2 - delta (so a2 -> -pi/2 as l1 = lL on the rig)."""
    a1, s1, lL, l1 = np.pi / 2 - delta, 0.5, 0.3, 0.3
    Lx, Ly = s1 - lL * np.cos(a1), -lL * np.sin(a1)
    a2 = np.arcsin(Ly / l1)
    return np.array([0.0, s1, Lx - l1 * np.cos(a2), a1, a2])


@pytest.mark.parametrize("delta", [0.0, 1e-6])
def test_pose_near_a1_half_pi_is_near_singularity(robot, delta):
    inv = _inv(robot, 1.0)
    q = _pose_near_a1_half_pi(delta)
    assert np.abs(arr(robot.c(q))).max() < 1e-12
    with pytest.raises(FlexinvError) as exc:
        inv.inputs_and_multipliers(q, np.zeros(5), np.zeros(2))
    assert exc.value.code == "near_singularity"
    assert exc.value.details["cond"] > 1e10


def test_condition_grows_towards_the_singular_pose(robot):
    inv = _inv(robot, 1.0)
    conds = [inv.inputs_and_multipliers(_pose_near_a1_half_pi(d), np.zeros(5), np.zeros(2))[2]
             for d in (1e-2, 1e-3, 1e-4)]
    assert conds[0] < conds[1] < conds[2]
    # Delta degenerates quadratically in the distance to the singular pose (asymptotically)
    assert conds[2] / conds[1] == pytest.approx(100, rel=0.1)


# --------------------------------------------------------------------------------------
# singular dependent blocks
# --------------------------------------------------------------------------------------

def _singular_block_case(rng, which):
    """f = 5, m = 3, q_i = [0, 4]; the dependent block of ``which`` (Gamma or G) is singular
    while the full matrix keeps full row rank."""
    f, ind = 5, [0, 4]
    dep = [1, 2, 3]
    A = rng.normal(size=(3, f))
    A[:, dep[2]] = A[:, dep[0]] - 2 * A[:, dep[1]]  # rank-2 dependent block
    other = rng.normal(size=(3, f))
    Gam, G = (A, other) if which == "Gamma" else (other, A)
    assert np.linalg.matrix_rank(A) == 3
    X = rng.normal(size=(f, f))
    M = X @ X.T + f * np.eye(f)
    return M, rng.normal(size=f), Gam, G, rng.normal(size=3), ind


@pytest.mark.parametrize("which", ["Gamma", "G"])
def test_singular_dependent_block_is_reported_never_nan(which):
    rng = np.random.default_rng(3)
    M, f, Gam, G, gdd, ind = _singular_block_case(rng, which)
    with pytest.raises(FlexinvError) as exc:
        partitioning_matrices(Gam, G, ind)
    assert exc.value.code == "near_singularity"
    assert isinstance(exc.value, SingularProjection)
    assert exc.value.what == f"{which}_d"
    assert exc.value.details["matrix"] == f"{which}_d"
    for method in ("partitioning", "mixed") if which == "Gamma" else ("partitioning",):
        with pytest.raises(FlexinvError) as exc:
            accelerations(method, M, f, Gam, G, gdd, ind)
        assert exc.value.code == "near_singularity"
    # QR selects the coordinates itself: no singularity, same answer as the full solve
    qdd = accelerations("qr", M, f, Gam, G, gdd)
    assert np.all(np.isfinite(qdd))
    np.testing.assert_allclose(qdd, kkt(M, f, Gam, G, gdd)[0], atol=1e-9)


def test_mixed_method_is_immune_to_a_singular_G_d():
    """Sect. 3.2.3 / Fig. 3a: the mixed method takes J_l from the QR of G^T precisely so
    that a singular G_d does not matter; only Gamma_d is inverted."""
    rng = np.random.default_rng(3)
    M, f, Gam, G, gdd, ind = _singular_block_case(rng, "G")
    np.testing.assert_allclose(accelerations("mixed", M, f, Gam, G, gdd, ind),
                               kkt(M, f, Gam, G, gdd)[0], atol=1e-9)


def test_nearly_singular_block_is_reported():
    rng = np.random.default_rng(4)
    M, f, Gam, G, gdd, ind = _singular_block_case(rng, "Gamma")
    Gam[:, 3] += 1e-13 * rng.normal(size=3)
    with pytest.raises(FlexinvError) as exc:
        partitioning_matrices(Gam, G, ind)
    assert exc.value.code == "near_singularity" and exc.value.cond > 1e10


def test_unknown_method_and_missing_partition():
    M, f = np.eye(3), np.zeros(3)
    A = np.array([[1.0, 0, 0]])
    with pytest.raises(ValueError, match="method"):
        accelerations("svd", M, f, A, A, np.zeros(1), [1, 2])
    with pytest.raises(ValueError, match="independent"):
        accelerations("partitioning", M, f, A, A, np.zeros(1))


# --------------------------------------------------------------------------------------
# the symbolic Householder QR against numpy
# --------------------------------------------------------------------------------------

@functools.cache
def _qr_function(n: int, m: int) -> ca.Function:
    A = ca.SX.sym("A", n, m)
    b = ca.SX.sym("b", m)
    qr = HouseholderQR(A)
    Q, R = householder_qr(A)
    outs = [Q, R, qr.R, qr.range_solve_transposed(b)]
    if n > m:
        outs.append(qr.null_space())
    return ca.Function("qr_test", [A, b], outs)


SHAPES = [(5, 4), (5, 2), (2, 1), (4, 1), (6, 3), (3, 3)]


def _check_qr(A: np.ndarray, b: np.ndarray) -> None:
    n, m = A.shape
    out = [np.array(x) for x in _qr_function(n, m)(A, b)]
    Q, R, R_small, x = out[:4]
    np.testing.assert_allclose(Q.T @ Q, np.eye(n), atol=1e-12)
    np.testing.assert_allclose(Q @ R, A, atol=1e-12 * max(1, np.abs(A).max()))
    np.testing.assert_allclose(np.tril(R, -1), 0, atol=1e-12 * max(1, np.abs(A).max()))
    np.testing.assert_array_equal(R[:m], R_small)
    Qn, _ = np.linalg.qr(A, mode="complete")
    Q1, Q1n = Q[:, :m], Qn[:, :m]
    np.testing.assert_allclose(Q1 @ Q1.T, Q1n @ Q1n.T, atol=1e-11)  # range projector
    # minimum-norm solution of A^T x = b
    x_ref = np.linalg.lstsq(A.T, b, rcond=None)[0]
    np.testing.assert_allclose(x.ravel(), x_ref, atol=1e-9 * max(1, np.abs(x_ref).max()))
    if n > m:
        N = out[4]
        np.testing.assert_allclose(N.T @ N, np.eye(n - m), atol=1e-12)
        np.testing.assert_allclose(A.T @ N, 0, atol=1e-12 * max(1, np.abs(A).max()))
        np.testing.assert_allclose(N @ N.T, np.eye(n) - Q1n @ Q1n.T, atol=1e-11)
        np.testing.assert_allclose(N, Q[:, m:], atol=1e-14)


@settings(max_examples=40, deadline=None)
@given(data=st.data(), shape=st.sampled_from(SHAPES))
def test_householder_qr_matches_numpy(data, shape):
    n, m = shape
    A = data.draw(hnp.arrays(np.float64, shape, elements=st.floats(-3, 3)))
    b = data.draw(hnp.arrays(np.float64, (m,), elements=st.floats(-3, 3)))
    if np.linalg.svd(A, compute_uv=False).min() < 1e-3:  # a well-posed full-rank matrix
        A = A + 2.0 * np.eye(n, m)
    if np.linalg.svd(A, compute_uv=False).min() < 1e-3:
        return
    _check_qr(A, b)


@pytest.mark.parametrize("A", [
    np.array([[0.0], [30.0]]),  # G^T of the cart: a zero leading entry
    np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]]),
    np.array([[-1.0, 2.0], [0.0, 0.0], [0.0, -3.0], [0.0, 0.0]]),
    np.vstack([np.eye(2), np.zeros((3, 2))]),  # columns already reduced (zero reflectors)
])
def test_householder_qr_edge_cases(A):
    _check_qr(A, np.arange(1.0, A.shape[1] + 1))


def test_householder_qr_is_smooth_and_finite_for_a_zero_column():
    A = np.array([[0.0, 1.0], [0.0, 2.0], [0.0, 0.5]])
    out = _qr_function(3, 2)(A, np.zeros(2))
    assert all(np.all(np.isfinite(np.array(x))) for x in out[:3])
