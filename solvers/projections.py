"""Projections that turn the inverse (and forward) model DAE into ODEs (paper Sect. 3.2).

Three ways to find the projection matrices J_r (null space of Gamma, Eq. 9) and J_l (null
space of G, Eq. 11), and the accelerations they give:

* ``partitioning``: manual coordinate partitioning (Sect. 3.2.1, Eqs. 9 to 13);
* ``qr``: automatic selection by QR decompositions of Gamma^T and G^T (Sect. 3.2.2, Eqs. 16
  to 21);
* ``mixed``: partitioned J_r with the QR-based J_l (Sect. 3.2.3, Eq. 22).

For the forward model (no servo constraints, Eqs. 33 to 36 and 41 to 44) pass Gamma = G = C.

Numerical versions work on numpy arrays; :func:`householder_qr` is the same QR written with
CasADi operations so that Eq. 21 and 22 can be part of a symbolic graph (the collocation
residual, the integrator's right-hand side).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError

#: Largest condition number of a matrix that is inverted here; beyond it the matrix is
#: treated as singular and reported, never inverted into NaN or garbage.
SINGULAR_COND = 1e10


class SingularProjection(FlexinvError):
    """A matrix of the projection (Gamma_d, G_d, J_l^T M J_r, Delta) is (near) singular."""

    def __init__(self, what: str, cond: float, details: dict | None = None):
        super().__init__("near_singularity",
                         f"{what} is near singular (condition number {cond:.3g})",
                         details={"matrix": what, "cond": float(cond), **(details or {})})
        self.what = what
        self.cond = cond


def _checked_inverse_solve(A: np.ndarray, b: np.ndarray, what: str) -> np.ndarray:
    cond = np.linalg.cond(A) if A.size else 1.0
    if not np.isfinite(cond) or cond > SINGULAR_COND:
        raise SingularProjection(what, cond)
    return np.linalg.solve(A, b)


def _partitioned_null_space(A: np.ndarray, independent: list[int], name: str) -> np.ndarray:
    """[I; -A_d^-1 A_i] in the chain order of q: J_r of Eq. 9 (A = Gamma) or J_l of Eq. 11
    (A = G). Raises :class:`SingularProjection` if A_d (``name``) is near singular."""
    f = A.shape[1]
    dep = [k for k in range(f) if k not in independent]
    J = np.zeros((f, len(independent)))
    J[independent, :] = np.eye(len(independent))
    J[dep, :] = -_checked_inverse_solve(A[:, dep], A[:, independent], name)
    return J


def partitioning_matrices(Gamma: np.ndarray, G: np.ndarray, independent: list[int]
                          ) -> tuple[np.ndarray, np.ndarray]:
    """J_r and J_l of manual coordinate partitioning (Eqs. 9 and 11).

    Parameters
    ----------
    Gamma, G : ndarray, shape (m, f)
        Constraint Jacobian [C; H] and [C; B^T], m = n_c + n_zeta.
    independent : list of int
        Indices of q_i in q (f_i = f - m of them).

    Returns
    -------
    J_r, J_l : ndarray, shape (f, f_i)
        In the chain-coordinate order of q (rows of q_i hold the identity).

    Raises
    ------
    SingularProjection
        If Gamma_d or G_d is near singular.
    """
    return (_partitioned_null_space(Gamma, independent, "Gamma_d"),
            _partitioned_null_space(G, independent, "G_d"))


def qr_matrices(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """QR decomposition A^T = [Q_1 J] [R; 0] (Eq. 16) for A = Gamma or G.

    Returns
    -------
    Q1 : ndarray, shape (f, m)
        Orthonormal basis of the row space of A.
    R : ndarray, shape (m, m)
    J : ndarray, shape (f, f - m)
        Orthonormal basis of the null space of A (J_{r,q} or J_{l,q}).
    """
    m = A.shape[0]
    Q, R = np.linalg.qr(A.T, mode="complete")
    return Q[:, :m], R[:m, :], Q[:, m:]


def accelerations(method: str, M: np.ndarray, f: np.ndarray, Gamma: np.ndarray,
                  G: np.ndarray, gamma_dd: np.ndarray, independent: list[int] | None = None
                  ) -> np.ndarray:
    """Chain-coordinate accelerations q'' of the projected DAE, by one of the three methods.

    Parameters
    ----------
    method : {"partitioning", "qr", "mixed"}
    M : ndarray, shape (f, f)
    f : ndarray, shape (f,)
        Generalized forces (for a forward model: f + B u).
    Gamma, G : ndarray, shape (m, f)
    gamma_dd : ndarray, shape (m,)
        gamma'' of Eq. 10: [c''; h'' - r_d''] (the terms of the constraints' second time
        derivatives that do not contain q'').
    independent : list of int
        q_i for ``partitioning`` and ``mixed``.

    Returns
    -------
    ndarray, shape (f,)
    """
    if method == "qr":
        Q1, R, Jr = qr_matrices(Gamma)
        theta = -Q1 @ _checked_inverse_solve(R.T, gamma_dd, "R_r")
        _, _, Jl = qr_matrices(G)
    elif method in ("partitioning", "mixed"):
        if independent is None:
            raise ValueError("independent: required for the partitioning and mixed methods")
        Jr = _partitioned_null_space(Gamma, independent, "Gamma_d")
        # mixed (Sect. 3.2.3): J_l from the QR decomposition, so a singular G_d never matters
        Jl = (qr_matrices(G)[2] if method == "mixed"
              else _partitioned_null_space(G, independent, "G_d"))
        dep = [k for k in range(Gamma.shape[1]) if k not in independent]
        theta = np.zeros(Gamma.shape[1])
        theta[dep] = -_checked_inverse_solve(Gamma[:, dep], gamma_dd, "Gamma_d")
    else:
        raise ValueError(f"method: unknown projection {method!r}; use partitioning, qr, mixed")
    A = Jl.T @ M @ Jr
    qdd_i = _checked_inverse_solve(A, Jl.T @ (f - M @ theta), "J_l^T M J_r")
    return Jr @ qdd_i + theta


# --------------------------------------------------------------------------------------
# Symbolic QR (CasADi), for graphs
# --------------------------------------------------------------------------------------

class HouseholderQR:
    """QR decomposition A = Q R of a tall matrix by Householder reflections, in CasADi.

    Q is kept as its reflectors and applied to vectors on demand: Eqs. 21 and 22 need Q only
    through the null-space columns and through Q [x; 0], and applying n reflectors to a
    vector is far cheaper than forming Q.

    No pivoting, so that the expression is one smooth graph; the reflector's sign follows
    the diagonal entry (the usual choice that avoids cancellation). The sign of the
    null-space columns may therefore flip where a diagonal entry crosses zero: every use in
    Eqs. 21 and 22 is invariant to that.

    Parameters
    ----------
    A : casadi.SX, shape (n, m), n >= m
    """

    def __init__(self, A: ca.SX):
        n, m = A.shape
        self.n, self.m = n, m
        self.reflectors: list[tuple[int, ca.SX, ca.SX]] = []
        R = A
        for k in range(min(m, n - 1)):  # a 1x1 trailing block needs no reflection
            x = R[k:, k]
            alpha = ca.norm_2(x)
            sign = ca.if_else(x[0] >= 0, 1.0, -1.0)
            v = ca.vertcat(x[0] + sign * alpha, x[1:])
            vv = ca.dot(v, v)
            # A zero column (vv = 0) needs no reflection; the guard keeps the graph finite.
            scale = ca.if_else(vv > 0, 2.0 / ca.fmax(vv, 1e-300), 0.0)
            R = ca.vertcat(R[:k, :], R[k:, :] - scale * v @ (v.T @ R[k:, :]))
            self.reflectors.append((k, v, scale))
        self.R = R[:m, :]

    def apply_q(self, X: ca.SX) -> ca.SX:
        """Q X for X of shape (n, p): the reflectors in reverse order."""
        for k, v, scale in reversed(self.reflectors):
            X = ca.vertcat(X[:k, :], X[k:, :] - scale * v @ (v.T @ X[k:, :]))
        return X

    def null_space(self) -> ca.SX:
        """The last n - m columns of Q: an orthonormal basis of the null space of A^T."""
        E = ca.vertcat(ca.SX(self.m, self.n - self.m), ca.SX.eye(self.n - self.m))
        return self.apply_q(E)

    def range_solve_transposed(self, b: ca.SX) -> ca.SX:
        """Q_1 R^-T b: the minimum-norm solution x of A^T x = b (theta of Eqs. 19 and 20)."""
        y = ca.solve(self.R.T, b)
        return self.apply_q(ca.vertcat(y, ca.SX(self.n - self.m, b.shape[1])))


def householder_qr(A: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Full QR decomposition A = Q R (Q of shape (n, n), R of shape (n, m)) in CasADi."""
    qr = HouseholderQR(A)
    Q = qr.apply_q(ca.SX.eye(qr.n))
    return Q, ca.vertcat(qr.R, ca.SX(qr.n - qr.m, qr.m))
