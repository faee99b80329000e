"""Zero dynamics (solvers/zero_dynamics.py) against the reference rig's specification (Sects. 5
and 6), the cart's closed form (M_ee - w M_es) qe'' + de qe' + ke qe = 0 (quadratic
formula), the locked-slider bending mode m_e l^2 + de l + ke = 0 for w = 0, a finite-
difference linearization of the minimal-form ODE, and numpy's eigen-decomposition for the
real block-diagonal form."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import InverseModel
from flexinv.solvers.zero_dynamics import (
    equilibrium,
    real_block_diagonal,
    zero_dynamics,
)

LINE_START, LINE_END = np.array([0.0, -0.55]), np.array([0.2, -0.35])

# the specification's check values, Sect. 5 (3 decimals)
SPEC_EIGENVALUES = {
    1.0: [-126.664, 143.172],
    0.9625: [-18.496 - 200.740j, -18.496 + 200.740j],
    0.75: [-0.955 - 45.800j, -0.955 + 45.800j],
    0.3: [-0.317 - 26.410j, -0.317 + 26.410j],
    0.0: [-0.220 - 21.970j, -0.220 + 21.970j],
}


@functools.cache
def _inv(model, w):
    return InverseModel(model, w)


def _sorted(z) -> np.ndarray:
    return np.sort_complex(np.asarray(z, dtype=complex))


def assert_eigenvalues(got, want, tol):
    got, want = _sorted(got), _sorted(want)
    np.testing.assert_allclose(got.real, want.real, atol=tol)
    np.testing.assert_allclose(got.imag, want.imag, atol=tol)


# --------------------------------------------------------------------------------------
# the robot
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("w", sorted(SPEC_EIGENVALUES))
def test_robot_eigenvalues_match_spec(robot, w):
    zd = zero_dynamics(_inv(robot, w), LINE_START)
    assert_eigenvalues(zd.eigenvalues, SPEC_EIGENVALUES[w], 5.0001e-4)
    assert zd.hyperbolic
    assert zd.asymptotically_stable == (w != 1.0)


@pytest.mark.parametrize("s", [0.0, 0.2, 0.5, 0.8, 1.0])
@pytest.mark.parametrize("w", [1.0, 0.9625, 0.0])
def test_robot_eigenvalues_equal_at_every_rest_pose_of_the_line(robot, robot_ref, w, s):
    r = LINE_START + s * (LINE_END - LINE_START)
    zd = zero_dynamics(_inv(robot, w), r)
    assert_eigenvalues(zd.eigenvalues, SPEC_EIGENVALUES[w], 5.0001e-4)
    # the rest pose has zero deformation and is the closed-form rigid IK
    np.testing.assert_allclose(zd.q_eq, robot_ref.rest_pose(r), atol=1e-12)


@pytest.mark.parametrize("s", [0.0, 0.5, 1.0])
def test_robot_stability_boundary_between_0970_and_0975(robot, s):
    r = LINE_START + s * (LINE_END - LINE_START)
    stable = zero_dynamics(_inv(robot, 0.970), r)
    unstable = zero_dynamics(_inv(robot, 0.975), r)
    assert stable.asymptotically_stable and stable.hyperbolic
    assert not unstable.asymptotically_stable and unstable.hyperbolic
    assert (unstable.eigenvalues.real > 0).sum() == 1


def test_robot_stable_for_every_w_below_the_boundary(robot):
    for w in np.linspace(0.0, 0.97, 8):
        assert zero_dynamics(_inv(robot, float(w)), LINE_START).asymptotically_stable, w
    for w in (0.975, 0.99, 1.0):
        assert not zero_dynamics(_inv(robot, w), LINE_START).asymptotically_stable, w


def test_w0_is_the_locked_slider_bending_mode(robot, robot_ref):
    """w = 0 holds the rigid end-effector, hence the sliders and the chord: the zero dynamics
    is m_e qe'' + de qe' + ke qe = 0 in the chord frame (quadratic formula)."""
    roots = np.roots([robot_ref.m_e, robot_ref.de, robot_ref.ke])
    zd = zero_dynamics(_inv(robot, 0.0), LINE_START)
    assert_eigenvalues(zd.eigenvalues, roots, 1e-9)


def test_payload_lowers_the_locked_slider_mode(robot, robot_ref):
    heavy = robot.with_payload(0.4)
    roots = np.roots([robot_ref.m_e + 0.4, robot_ref.de, robot_ref.ke])
    zd = zero_dynamics(InverseModel(heavy, 0.0), LINE_START)
    assert_eigenvalues(zd.eigenvalues, roots, 1e-9)
    assert np.abs(zd.eigenvalues).max() / (2 * np.pi) == pytest.approx(2.764, abs=5e-4)


def test_A_matches_finite_difference_linearization(robot):
    """A_eta of Eq. 26 against central differences of the minimal-form ODE x_i' = f(x_i),
    q_d restored by the inverse model's root finder at each perturbed q_i."""
    inv = _inv(robot, 0.9625)
    zd = zero_dynamics(inv, LINE_START)
    ind = list(inv.partition.independent)

    def f(x):
        q = inv.pose(LINE_START, x[:1], guess=zd.q_eq)
        qd = np.array(inv.velocity(q, x[1:], np.zeros(2))).ravel()
        return np.concatenate([x[1:], np.array(inv.accel_minimal(q, qd, np.zeros(2))).ravel()
                               [ind]])

    h = 1e-6
    A = np.stack([(f(h * e) - f(-h * e)) / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(zd.A, A, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(f(np.zeros(2)), 0, atol=1e-9)  # an equilibrium


@pytest.mark.parametrize("which", ["robot", "cart"])
def test_T_s_and_T_u_rows_annihilate_the_other_eigenvectors(robot, cart, which):
    model, r = (robot, LINE_START) if which == "robot" else (cart, np.array([0.1]))
    zd = zero_dynamics(_inv(model, 1.0), r)
    lam, V = np.linalg.eig(zd.A)
    v_s, v_u = V[:, lam.real < 0], V[:, lam.real > 0]
    assert zd.T_s.shape == (1, 2) and zd.T_u.shape == (1, 2)
    np.testing.assert_allclose(zd.T_s @ v_u, 0, atol=1e-12)
    np.testing.assert_allclose(zd.T_u @ v_s, 0, atol=1e-12)
    assert abs((zd.T_s @ v_s).item()) > 1e-3 and abs((zd.T_u @ v_u).item()) > 1e-3
    # T_s, T_u are left eigenvectors: T A = lambda T
    np.testing.assert_allclose(zd.T_s @ zd.A, lam[lam.real < 0].real * zd.T_s, atol=1e-9)
    np.testing.assert_allclose(zd.T_u @ zd.A, lam[lam.real > 0].real * zd.T_u, atol=1e-9)


def test_stable_zero_dynamics_has_no_unstable_rows(robot):
    zd = zero_dynamics(_inv(robot, 0.9625), LINE_START)
    assert zd.T_u.shape == (0, 2) and zd.T_s.shape == (2, 2)
    doc = zd.to_document()
    assert doc["asymptotically_stable"] and doc["hyperbolic"]
    assert sorted(e[1] for e in doc["eigenvalues"]) == pytest.approx([-200.73987, 200.73987],
                                                                     abs=1e-4)


def test_equilibrium_outside_workspace(robot):
    with pytest.raises(FlexinvError) as exc:
        equilibrium(_inv(robot, 1.0), np.array([0.0, -0.75]))
    assert exc.value.code == "outside_workspace"


# --------------------------------------------------------------------------------------
# the cart: closed form
# --------------------------------------------------------------------------------------

CART_W = [0.0, 0.3, 0.5, 0.8, 0.9, 0.92, 0.93, 0.95, 1.0]


@pytest.mark.parametrize("w", CART_W)
def test_cart_eigenvalues_closed_form(cart, cart_ref, w):
    zd = zero_dynamics(_inv(cart, w), np.array([0.05]))
    want = cart_ref.zero_dynamics_roots(w)
    assert_eigenvalues(zd.eigenvalues, want, 1e-9 * max(1.0, np.abs(want).max()))
    m = cart_ref.M_ee - w * cart_ref.M_es
    np.testing.assert_allclose(zd.A, [[0, 1], [-cart_ref.ke / m, -cart_ref.de / m]],
                               rtol=1e-12)
    threshold = cart_ref.M_ee / cart_ref.M_es
    assert threshold == pytest.approx(0.925714, abs=5e-7)
    assert zd.asymptotically_stable == (w < threshold)
    assert zd.hyperbolic
    np.testing.assert_allclose(zd.q_eq, [0.0, 0.05], atol=1e-15)


def test_cart_spec_eigenvalues_at_w1(cart):
    zd = zero_dynamics(_inv(cart, 1.0), np.array([0.0]))
    assert_eigenvalues(zd.eigenvalues, [-56.6682, 60.8128], 5.0001e-5)


# --------------------------------------------------------------------------------------
# real block-diagonal form (cdf2rdf)
# --------------------------------------------------------------------------------------

def _matrix_with(real_eigs, pairs, seed):
    """A = S D S^-1 with chosen real eigenvalues and complex pairs (sigma, omega)."""
    blocks = [np.array([[r]]) for r in real_eigs]
    blocks += [np.array([[s, w], [-w, s]]) for s, w in pairs]
    n = sum(b.shape[0] for b in blocks)
    D = np.zeros((n, n))
    k = 0
    for b in blocks:
        D[k:k + b.shape[0], k:k + b.shape[0]] = b
        k += b.shape[0]
    rng = np.random.default_rng(seed)
    S = rng.normal(size=(n, n)) + n * np.eye(n)
    return S @ D @ np.linalg.inv(S)


def _check_block_form(A):
    T, D, lam = real_block_diagonal(A)
    assert T.dtype == D.dtype == np.float64
    np.testing.assert_allclose(T @ D @ np.linalg.inv(T), A,
                               atol=1e-9 * max(1.0, np.abs(A).max()))
    assert_eigenvalues(lam, np.linalg.eigvals(A), 1e-8 * max(1.0, np.abs(A).max()))
    # block structure: 1x1 for real eigenvalues, [[s, w], [-w, s]] for pairs, in lam's order
    n, k = A.shape[0], 0
    while k < n:
        if abs(lam[k].imag) > 0:
            blk = D[k:k + 2, k:k + 2]
            assert blk[0, 0] == blk[1, 1] == lam[k].real
            assert blk[0, 1] == -blk[1, 0] == abs(lam[k].imag)
            assert lam[k + 1] == np.conj(lam[k])
            np.testing.assert_array_equal(D[k:k + 2, k + 2:], 0)
            np.testing.assert_array_equal(D[k + 2:, k:k + 2], 0)
            k += 2
        else:
            assert D[k, k] == lam[k].real
            np.testing.assert_array_equal(np.delete(D[k], k), 0)
            k += 1
    # eigenvalues are ordered by real part
    assert np.all(np.diff(lam.real) >= -1e-12)


@pytest.mark.parametrize("real_eigs, pairs", [
    ([143.0, -126.0], []),
    ([], [(-18.5, 200.7)]),
    ([2.0, -3.0], [(-1.0, 5.0)]),
    ([0.5], [(1.0, 2.0), (-4.0, 0.3)]),
    ([-1.0, -2.0, 3.0, 4.0], []),
])
def test_real_block_diagonal_of_constructed_matrices(real_eigs, pairs):
    for seed in range(3):
        _check_block_form(_matrix_with(real_eigs, pairs, seed))


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 6), seed=st.integers(0, 2**31 - 1))
def test_real_block_diagonal_of_random_matrices(n, seed):
    A = np.random.default_rng(seed).normal(size=(n, n))
    lam = np.linalg.eigvals(A)
    # skip (measure-zero) near-defective cases where eigenvectors are ill-conditioned
    if n > 1 and np.min(np.abs(lam[:, None] - lam[None, :]) + np.eye(n) * 1e9) < 1e-3:
        return
    _check_block_form(A)
