"""Zero dynamics: linearization at a rest pose, hyperbolicity, and T_s / T_u (Eqs. 26 to 30).

The zero dynamics is the internal dynamics of the inverse model with the output held
constant. In the minimal form x_i = [q_i, q_i'] (Fig. 3a) it is the ODE
x_i' = f_i^iv(x_i), with the dependent coordinates q_d(q_i) defined implicitly by the
position constraints. Its Jacobian at the equilibrium, A_eta (Eq. 26), is computed here by
CasADi with the implicit-function theorem for dq_d/dq_i: no finite differences.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.inverse_model import InverseModel, assemble_coordinates

#: Eigenvalues with |Re| below this [1/s] count as on the imaginary axis.
HYPERBOLIC_TOL = 1e-6


@dataclass(frozen=True)
class ZeroDynamics:
    """Linearized zero dynamics at one rest pose.

    Attributes
    ----------
    q_eq : ndarray, shape (f,)
        Equilibrium chain coordinates (output at the rest pose, q_i' = 0, q_i'' = 0).
    A : ndarray, shape (2 f_i, 2 f_i)
        A_eta of Eq. 26, in the state eta = x_i - x_i,eq = [q_i - q_i,eq, q_i'].
    eigenvalues : ndarray of complex, shape (2 f_i,)
    T, D : ndarray, shape (2 f_i, 2 f_i)
        Real block-diagonal form A = T D T^-1 (Eq. 27; MATLAB's cdf2rdf).
    T_s, T_u : ndarray, shape (n_s, 2 f_i) and (n_u, 2 f_i)
        Rows of T^-1 of the stable and the unstable eigenvalues (Eqs. 29, 30).
    """

    q_eq: np.ndarray
    A: np.ndarray
    eigenvalues: np.ndarray
    T: np.ndarray
    D: np.ndarray
    T_s: np.ndarray
    T_u: np.ndarray

    @property
    def hyperbolic(self) -> bool:
        return bool(np.all(np.abs(self.eigenvalues.real) > HYPERBOLIC_TOL))

    @property
    def asymptotically_stable(self) -> bool:
        return bool(np.all(self.eigenvalues.real < -HYPERBOLIC_TOL))

    @property
    def x_eq(self) -> np.ndarray:
        return self.q_eq

    def eigenvalue_text(self) -> str:
        """The eigenvalues [1/s] for a message, ``re+imj`` to 4 significant digits."""
        return ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" for z in self.eigenvalues)

    def to_document(self) -> dict:
        """JSON-able summary for diagnostics."""
        return {
            "eigenvalues": [[float(z.real), float(z.imag)] for z in self.eigenvalues],
            "hyperbolic": self.hyperbolic,
            "asymptotically_stable": self.asymptotically_stable,
        }


def real_block_diagonal(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Real block-diagonal form A = T D T^-1 (MATLAB's cdf2rdf, Eq. 27).

    A complex pair sigma +- i omega with eigenvector a +- i b becomes the columns [a, b] of T
    and the block [[sigma, omega], [-omega, sigma]] of D.

    Returns
    -------
    T, D : ndarray, shape (n, n)
    eigenvalues : ndarray of complex, shape (n,), in the order of the blocks
    """
    lam, V = np.linalg.eig(A)
    n = A.shape[0]
    T = np.zeros((n, n))
    D = np.zeros((n, n))
    order = []
    k = 0
    used = np.zeros(n, dtype=bool)
    for j in np.argsort(lam.real, kind="stable"):
        if used[j]:
            continue
        if abs(lam[j].imag) <= 1e-12 * max(1.0, abs(lam[j])):
            T[:, k] = V[:, j].real
            D[k, k] = lam[j].real
            order.append(complex(lam[j].real))
            used[j] = True
            k += 1
            continue
        # pair j with its conjugate
        partner = int(np.argmin(np.abs(lam - np.conj(lam[j])) + used * 1e300))
        used[j] = used[partner] = True
        z = lam[j] if lam[j].imag > 0 else lam[partner]
        v = V[:, j] if lam[j].imag > 0 else V[:, partner]
        T[:, k], T[:, k + 1] = v.real, v.imag
        D[k:k + 2, k:k + 2] = [[z.real, z.imag], [-z.imag, z.real]]
        order += [z, np.conj(z)]
        k += 2
    return T, D, np.array(order)


@functools.lru_cache(maxsize=64)
def _functions(inv: InverseModel) -> tuple[ca.Function, ca.Function, ca.Function]:
    """Equilibrium residual, its root finder, and the Jacobians of Eq. 26 (r as input)."""
    model = inv.model
    part = inv.partition
    ind, dep = list(part.independent), list(part.dependent)
    ni = len(ind)
    zeros_r = ca.DM.zeros(model.n_r)
    r = ca.SX.sym("r", model.n_r)
    q = ca.SX.sym("q", model.n_q)
    acc = inv.accel_minimal(q, ca.DM.zeros(model.n_q), zeros_r)[ind]
    g_eq = ca.Function("g_eq", [q, r], [ca.vertcat(inv.residual(q, r), acc)])
    solver = ca.rootfinder("equilibrium", "newton", g_eq,
                           {"abstol": 1e-13, "error_on_fail": False})
    qi, qdep, qdi = (ca.SX.sym(n, k) for n, k in (("qi", ni), ("qdep", len(dep)), ("qdi", ni)))
    qa = assemble_coordinates(part, qi, qdep)
    qd = inv.velocity(qa, qdi, zeros_r)
    F = ca.vertcat(qdi, inv.accel_minimal(qa, qd, zeros_r)[ind])
    g = inv.residual(qa, r)
    xi = ca.vertcat(qi, qdi)
    jac = ca.Function("zd_jacobians", [qi, qdep, qdi, r],
                      [ca.jacobian(F, xi), ca.jacobian(F, qdep),
                       ca.jacobian(g, qi), ca.jacobian(g, qdep)])
    return g_eq, solver, jac


def equilibrium(inv: InverseModel, r: np.ndarray, guess: np.ndarray | None = None) -> np.ndarray:
    """Rest pose with output r: constraints hold and q_i'' = 0 at zero velocity, shape (f,)."""
    g_eq, solver, _ = _functions(inv)
    r = np.asarray(r, dtype=float)
    q0 = inv.model.ik_guess(r) if guess is None else guess
    qs = np.array(solver(q0, r)).ravel()
    res = np.abs(np.array(g_eq(qs, r))).max()
    if not np.all(np.isfinite(qs)) or res > 1e-9:
        raise FlexinvError("outside_workspace", f"no rest pose with output r = "
                           f"{r.tolist()} (residual {res:.3g})")
    return qs


def zero_dynamics(inv: InverseModel, r: np.ndarray) -> ZeroDynamics:
    """Linearized zero dynamics of ``inv`` with the output held at r (Eqs. 26 to 30).

    Cached per (inverse model, pose): repetitive tasks start and end at the same rest
    poses. The arrays of the returned object are read-only, since it is shared.

    Parameters
    ----------
    inv : InverseModel
        The inverse model (its weight w defines the output).
    r : array_like, shape (f_o,)
        The rest pose of the output [m].
    """
    key = tuple(float(x) for x in np.asarray(r, dtype=float).ravel())
    return _zero_dynamics(inv, key)


@functools.lru_cache(maxsize=256)
def _zero_dynamics(inv: InverseModel, key: tuple[float, ...]) -> ZeroDynamics:
    zd = _compute_zero_dynamics(inv, np.array(key))
    for value in vars(zd).values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return zd


def _compute_zero_dynamics(inv: InverseModel, r: np.ndarray) -> ZeroDynamics:
    part = inv.partition
    ind, dep = list(part.independent), list(part.dependent)
    q_eq = equilibrium(inv, r)
    _, _, jac = _functions(inv)
    Fx, Fd, gi, gd = (np.array(m) for m in jac(q_eq[ind], q_eq[dep], np.zeros(len(ind)), r))
    dqd_dxi = np.hstack([-np.linalg.solve(gd, gi), np.zeros((len(dep), len(ind)))])
    A = Fx + Fd @ dqd_dxi
    T, D, lam = real_block_diagonal(A)
    Tinv = np.linalg.inv(T)
    # Rows of T^-1 follow the blocks, whose eigenvalues are in ``lam``.
    return ZeroDynamics(q_eq, A, lam, T, D, Tinv[lam.real < 0], Tinv[lam.real > 0])
