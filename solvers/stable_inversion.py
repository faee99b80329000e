"""Stable inversion of the exact end-effector: a two-point BVP by direct collocation.

Paper Sect. 3.2.5 ("Boundary value problem") and Table 1, third row. For the exact
end-effector the internal dynamics is a saddle, so the bounded (noncausal) inverse is the
solution of the minimal-form ODE

    x_i' = f_i^iv(x_i, t),   x_i = [q_i, q_i'],   q_i = [q_e],

(Fig. 3a, mixed coordinate partitioning, Eq. 22) with the dependent coordinates q_d as
algebraic unknowns constrained by c(q) = 0 and r(q) = r_d(t), and with the boundary
conditions T_s eta(t0) = 0 and T_u eta(tF) = 0 (Eqs. 29, 30) from the zero dynamics at the
start and end rest poses.

Transcription. Collocation of degree d (Radau IIA or Gauss-Legendre points) on N intervals;
per interval the unknowns w_k = [X_k0, X_k1..X_kd, Z_k1..Z_kd] (state at the interval start
and at the collocation points, q_d at the collocation points), and the equations

    sum_l C_lj X_kl = h_k f(X_kj, Z_kj, t_kj),   g(X_kj, Z_kj, t_kj) = 0,   j = 1..d,
    X_{k+1,0} = sum_l D_l X_kl   (continuity),

plus the two boundary conditions: a square sparse nonlinear system. The residual of one
interval and its Jacobian block are one compiled CasADi function mapped over the
intervals; Newton's method (with a backtracking line search) condenses the Jacobian to a
banded system with a precomputed pattern and factorizes it by a banded LU. The
trajectory enters as parameters, so one build serves every task with the same mesh size.
This module is the casadi backend of method ``exact``; ``solvers/scipy_bvp.py`` solves the
same BVP (:func:`boundary_value_problem`) by scipy.

Mesh (:func:`flexinv.solvers.collocation.mesh`). Adapted by default: uniform over the
motion and its pre- and postactuation windows, with the motion's start and end as mesh
points, and intervals growing geometrically in the rest phases beyond, where the solution
has decayed below the tail tolerance (|h lambda| <= 4 there, far from the scheme's singular
h lambda). The Newton solver with static condensation is ``solvers/newton.py``.

Output. The collocation polynomials of x_i are evaluated at the sample times; q_d is
restored at every sample by Newton's method on the position constraints (to 1e-10 m);
velocities by Eq. 9, accelerations by Eqs. 22 and 10, u and lambda by Eq. 24.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from flexinv.schemas.errors import FlexinvError
from flexinv.solvers.codegen import bind_map, compiled, evaluate_map, pending
from flexinv.solvers.collocation import (
    MESH_MAX_HLAMBDA,
    MESH_POLE_FRACTION,
    Collocation,
    collocation,
    mesh,
    polynomial_function,
    trajectory_breaks,
)
from flexinv.solvers.inverse_model import (
    CONSTRAINT_TOL,
    InverseModel,
    assemble_coordinates,
    continuation_poses,
    inverse_model,
)
from flexinv.solvers.model import Model
from flexinv.solvers.newton import (
    NewtonReport,
    condensed_step,
    flush_tiny,
    newton,
    reduced_pattern,
)
from flexinv.solvers.options import ExactOptions, InversionTask
from flexinv.solvers.post_processing import make_result, post_process
from flexinv.solvers.result import InversionResult
from flexinv.solvers.sample_grid import (
    SampledTrajectory,
    sample,
    time_grid,
    window_from_eigenvalues,
)
from flexinv.solvers.zero_dynamics import ZeroDynamics, zero_dynamics

#: Newton tolerance on the collocation residual (inf-norm) when ``tol`` is not given
NEWTON_TOL = 1e-10


# --------------------------------------------------------------------------------------
# the transcription
# --------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=32)
def interval_functions(inv: InverseModel, scheme: str, degree: int
                       ) -> tuple[ca.Function, ca.Function]:
    """The residual of one collocation interval with its condensed Newton system, and the
    residual alone (CasADi functions of (w, h, P), see :class:`Transcription`).

    Outputs of the first: the collocation and algebraic residuals (d (nx + nz),), the
    continuity sum sum_l D_l X_kl (nx,), and the interval's part of the condensed step
    (:func:`flexinv.solvers.newton.condensed_step`): A_k (nx, nx), S y_k (nx,), y_k
    (d nx,), M_k (d nx, nx), Zx (d blocks (nx, nz)) and z0 (d nz,); the second returns the
    first two.

    The same for every mesh: built (and their libraries looked up or compiled) once per
    inverse model and collocation, whatever the number of intervals."""
    col = collocation(scheme, degree)
    model = inv.model
    ni, nr = inv.n_i, model.n_r
    nx, nz, d = 2 * ni, len(inv.partition.dependent), col.degree
    nw = (d + 1) * nx + d * nz
    ind = list(inv.partition.independent)

    # f_i^iv and g at one collocation point
    x, z = ca.SX.sym("x", nx), ca.SX.sym("z", nz)
    rd, rd1, rd2 = (ca.SX.sym(n, nr) for n in ("rd", "rd1", "rd2"))
    q = assemble_coordinates(inv.partition, x[:ni], z)
    qd = inv.velocity(q, x[ni:], rd1)
    acc = inv.accel_minimal(q, qd, rd2)[ind]
    fx = ca.vertcat(x[ni:], acc)
    g = inv.residual(q, rd)
    # f's Jacobian in [x, z]: the velocity rows are [0 I 0]; the acceleration rows by
    # reverse mode (one adjoint sweep per row), which costs a few times less than the
    # forward mode that ``jacobian`` takes for these f_i rows and 2 f_i + f_d inputs
    J_acc = ca.jtimes(acc, ca.vertcat(x, z), ca.SX.eye(ni), True).T
    J_f = ca.vertcat(ca.horzcat(ca.SX(ni, ni), ca.SX.eye(ni), ca.SX(ni, nz)), J_acc)
    point = ca.Function("colloc_point", [x, z, rd, rd1, rd2], [fx, g, J_f])

    w = ca.SX.sym("w", nw)
    h = ca.SX.sym("h")
    P = ca.SX.sym("P", 3 * nr, d)  # rd, rd1, rd2 at the d collocation points
    X = ca.reshape(w[:(d + 1) * nx], nx, d + 1)
    Z = ca.reshape(w[(d + 1) * nx:], nz, d)
    res, A_red, b_red, Zx, z0 = [], [], [], [], []
    for j in range(d):
        xj, zj = X[:, j + 1], Z[:, j]
        fj, gj, J_fj = point(xj, zj, P[:nr, j], P[nr:2 * nr, j], P[2 * nr:, j])
        cj = X @ col.C[:, j] - h * fj
        res += [cj, gj]
        # Eliminate this point's algebraic unknowns from the Newton step:
        # g_x dX_j + g_z dZ_j = -g  gives  dZ_j = z0_j + Zx_j dX_j, so that the
        # collocation rows become (c_X + c_z Zx_j E_j) dX = -(c + c_z z0_j).
        S = ca.solve(ca.jacobian(gj, zj), ca.horzcat(gj, ca.jacobian(gj, xj)))
        z0.append(-S[:, 0])
        Zx.append(-S[:, 1:])
        cz = -h * J_fj[:, nx:]
        # c_X: the constant weights C_lj of the points' states, and -h f_x at point j
        Aj = ca.SX(ca.kron(ca.DM(col.C[:, j]).T, ca.DM.eye(nx)))
        Aj[:, (j + 1) * nx:(j + 2) * nx] += -h * J_fj[:, :nx] + cz @ (-S[:, 1:])
        A_red.append(Aj)
        b_red.append(-(cj + cz @ (-S[:, 0])))
    res = ca.vertcat(*res)
    # The second stage of the condensation (solvers/newton.py) inside the interval too: the
    # collocation rows A0 da + A1 dX = b give dX = y + M da, and the continuity
    # da_{k+1} = D_0 da + S dX = A da + S y (S: the continuity weights of X_k1..X_kd).
    A_red, b_red = ca.vertcat(*A_red), ca.vertcat(*b_red)
    sol = _collocation_solve(A_red[:, nx:], ca.horzcat(b_red, -A_red[:, :nx]), col, ni, h)
    S_cont = ca.DM(np.kron(col.D[1:][None, :], np.eye(nx)))
    A = float(col.D[0]) * ca.DM.eye(nx) + S_cont @ sol[:, 1:]
    x_end = X @ ca.DM(col.D)  # the continuity's sum_l D_l X_kl
    # Matrices are returned transposed: a column-major (c, r) matrix is the row-major
    # (r, c) block, so every block lands contiguous and row-major in numpy.
    interval = ca.Function("colloc_condensed", [w, h, P], [
        res, x_end, ca.densify(A.T), ca.densify(S_cont @ sol[:, 0]), ca.densify(sol[:, 0]),
        ca.densify(sol[:, 1:].T), ca.densify(ca.horzcat(*Zx)), ca.densify(ca.vertcat(*z0))])
    # the residuals alone, for an iterate expected to be the last (Newton's final check)
    return interval, ca.Function("colloc_residual", [w, h, P], [res, x_end])


def _collocation_solve(A1: ca.SX, B: ca.SX, col: Collocation, ni: int, h: ca.SX) -> ca.SX:
    """A1^-1 B for the collocation rows of one interval in its points' states dX_1..dX_d,
    by their second-order structure: with x = [q_i, q_i'] and x' = [q_i', q_i''], the
    position rows are sum_l C_lj dp_l - h dv_j (constant coefficients), so the positions
    dP = K^-1 (B_p + h dV), K = C_1^T (x) I, follow from the velocities, which solve the
    velocity rows' Schur complement (A_vv + h A_vp K^-1) dV = B_v - A_vp K^-1 B_p: a system
    of d f_i unknowns instead of 2 d f_i.

    Parameters
    ----------
    A1 : SX, shape (d nx, d nx)
        The collocation rows' Jacobian in dX_1..dX_d (the algebraic unknowns eliminated).
    B : SX, shape (d nx, m)
        Right-hand sides.

    Raises
    ------
    RuntimeError
        When the position rows do not have that structure.
    """
    d, nx = col.degree, 2 * ni
    pos = [j * nx + r for j in range(d) for r in range(ni)]
    vel = [k + ni for k in pos]
    K = np.kron(col.C[1:, :].T, np.eye(ni))
    App, Apv = A1[pos, pos], A1[pos, vel]
    structured = (not ca.depends_on(ca.vec(App), h) and App.is_constant()
                  and np.array_equal(np.array(ca.DM(App)), K)
                  and ca.is_equal(ca.simplify(ca.densify(Apv + h * ca.SX.eye(d * ni))),
                                  ca.SX.zeros(d * ni, d * ni), 1))
    if not structured:
        raise RuntimeError("the collocation rows of the positions are not sum_l C_lj p_l - "
                           "h v_j")
    K_inv = ca.DM(np.linalg.inv(K))
    G = A1[vel, pos] @ K_inv
    V = ca.solve(A1[vel, vel] + h * G, B[vel, :] - G @ B[pos, :])
    P = K_inv @ (B[pos, :] + h * V)
    rows = []
    for j in range(d):
        rows += [P[j * ni:(j + 1) * ni, :], V[j * ni:(j + 1) * ni, :]]
    return ca.vertcat(*rows)


class Transcription:
    """Compiled per-interval functions and the sparsity pattern for one (inv, d, scheme, N)."""

    def __init__(self, inv: InverseModel, col: Collocation, n_intervals: int,
                 n_s: int, n_u: int):
        self.inv, self.col, self.N = inv, col, n_intervals
        model = inv.model
        self.ni = inv.n_i
        self.nx = 2 * self.ni
        self.nz = len(inv.partition.dependent)
        self.nr = model.n_r
        self.n_s, self.n_u = n_s, n_u
        d, nx, nz, nr = col.degree, self.nx, self.nz, self.nr
        self.nw = (d + 1) * nx + d * nz  # unknowns per interval
        self.ne = d * (nx + nz)  # collocation + algebraic equations per interval
        self._interval_fn, self._residual_fn = interval_functions(inv, col.scheme,
                                                                   col.degree)
        N = n_intervals
        self.W = np.zeros((N, self.nw))
        self.h = np.zeros(N)
        self.P = np.zeros((N * d, 3 * nr))
        self.res = np.zeros((N, self.ne))
        self.x_end = np.zeros((N, nx))  # sum_l D_l X_kl
        # the condensed step's blocks: da_{k+1} = A_k da_k + Sy_k, dX_k = y_k + M_k da_k
        self.A = np.zeros((N, nx, nx))
        self.Sy = np.zeros((N, nx))
        self.y = np.zeros((N, d * nx))
        self.M = np.zeros((N, d * nx, nx))
        self.Zx = np.zeros((N, d, nx, nz))  # dZ_j = z0_j + Zx_j dX_j (Zx_j transposed)
        self.z0 = np.zeros((N, d, nz))
        self._bind()
        self.n_unknowns = N * self.nw + nx
        self.n_equations = self.n_s + N * (self.ne + nx) + self.n_u
        if self.n_unknowns != self.n_equations:
            raise FlexinvError("not_hyperbolic", f"boundary conditions ({n_s} + {n_u}) do not "
                               f"match the {nx} states of the zero dynamics")
        # the reduced (condensed) system in a_k = X_k0
        self._reduced = reduced_pattern(N, nx, n_s, n_u)

    # ---------------------------------------------------------------- evaluation
    def _bind(self) -> None:
        """Bind the (compiled, or interpreted while it compiles) interval functions over
        the N intervals to the buffers (:func:`flexinv.solvers.codegen.bind_map`).
        Zero-copy evaluation: the functions write into these numpy arrays; column-major
        (k, N) outputs are C-order (N, k) arrays."""
        # its library is generated from its common subexpressions eliminated: each point's
        # Jacobians and its elimination share the point's kinematics and factorizations,
        # which separate jacobian calls repeat
        interval = compiled(self._interval_fn, cse=True)
        residual = compiled(self._residual_fn, cse=True)
        self._compiling = pending(self._interval_fn) or pending(self._residual_fn)
        args = [self.W, self.h, self.P]
        self._eval = bind_map(interval, self.N, args, [
            self.res, self.x_end, self.A, self.Sy, self.y, self.M, self.Zx, self.z0])
        self._eval_residual = bind_map(residual, self.N, args, [self.res, self.x_end])

    def split(self, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Interval unknowns (N, nw) and the final state X_N (nx,)."""
        N = self.N
        return V[:N * self.nw].reshape(N, self.nw), V[N * self.nw:]

    def evaluate(self, V: np.ndarray, bc, jacobian: bool = True) -> np.ndarray:
        """All residuals at V; with ``jacobian`` the blocks of the condensed step are left
        in ``self.A``, ``self.Sy``, ``self.y``, ``self.M``, ``self.Zx``, ``self.z0`` for
        :meth:`newton_step`."""
        N, nx, ne, ns = self.N, self.nx, self.ne, self.n_s
        W, XN = self.split(V)
        self.W[...] = W
        if self._compiling and not (pending(self._interval_fn) or pending(self._residual_fn)):
            self._bind()  # the libraries are ready: switch to them
        if jacobian:
            self._eval()
        else:
            self._eval_residual()
        Ts, xs0, Tu, xsF = bc
        F = np.empty(self.n_equations)
        F[:ns] = Ts @ (W[0, :nx] - xs0)
        rows = F[ns:ns + N * (ne + nx)].reshape(N, ne + nx)
        rows[:, :ne] = self.res
        np.subtract(W[1:, :nx], self.x_end[:-1], out=rows[:-1, ne:])  # continuity
        np.subtract(XN, self.x_end[-1], out=rows[-1, ne:])
        F[ns + N * (ne + nx):] = Tu @ (XN - xsF)
        return F

    def newton_step(self, F: np.ndarray, bc) -> np.ndarray:
        """The Newton step of the full system at the last :meth:`evaluate`, by static
        condensation (:func:`flexinv.solvers.newton.condensed_step`)."""
        Ts, _, Tu, _ = bc
        return condensed_step(F, Ts, Tu, self.A, self.Sy, self.y, self.M, self.Zx, self.z0,
                              self._reduced)


@functools.lru_cache(maxsize=16)
def transcription(inv: InverseModel, scheme: str, degree: int, n_intervals: int, n_s: int,
                  n_u: int) -> Transcription:
    """The cached :class:`Transcription` (building and compiling it is the costly part)."""
    return Transcription(inv, collocation(scheme, degree), n_intervals, n_s, n_u)


# --------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------

def _boundary(zds: tuple[ZeroDynamics, ZeroDynamics], inv: InverseModel):
    ind = list(inv.partition.independent)
    x0 = np.concatenate([zds[0].q_eq[ind], np.zeros(inv.n_i)])
    xF = np.concatenate([zds[1].q_eq[ind], np.zeros(inv.n_i)])
    return zds[0].T_s, x0, zds[1].T_u, xF


def check_hyperbolic(zds: tuple[ZeroDynamics, ZeroDynamics]) -> None:
    """Refuse (``not_hyperbolic``) a zero dynamics with eigenvalues on the imaginary axis at
    the start or end rest pose: the BVP's boundary conditions (Eqs. 29, 30) need a saddle."""
    for where, zd in zip(("start", "end"), zds, strict=True):
        if not zd.hyperbolic:
            raise FlexinvError("not_hyperbolic",
                               f"the zero dynamics at the {where} rest pose has eigenvalues on "
                               f"the imaginary axis ({zd.eigenvalue_text()} 1/s): stable "
                               "inversion needs a hyperbolic equilibrium", "/trajectory",
                               {"eigenvalues": zd.to_document()["eigenvalues"]})


def restore_samples(model: Model, inv: InverseModel, s: SampledTrajectory, xi: np.ndarray,
                    z_guess: np.ndarray) -> np.ndarray:
    """Chain coordinates at the samples from x_i: q_d by Newton on c = 0, r = r_d."""
    ni = inv.n_i
    p = np.hstack([xi[:, :ni], s.rd])
    q0 = inv.assemble(xi[0, :ni], z_guess[0])
    qdep = continuation_poses(inv, q0, p)
    q = np.empty((len(s.t), model.n_q))
    q[:, list(inv.partition.independent)] = xi[:, :ni]
    q[:, list(inv.partition.dependent)] = qdep
    return q


@dataclass(frozen=True)
class RestPhase:
    """Samples of a rest phase, where the internal dynamics has decayed below the tail
    tolerance: their indices (a slice: the samples before or after the active window), the
    rest state x_eq (2 f_i,) and the linearization of ``InverseModel.restored_post`` there
    (``InverseModel.rest_linearization``)."""

    index: slice
    x_eq: np.ndarray
    out: np.ndarray
    jacobian: np.ndarray

    def rows(self, xi: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The output rows of the samples' states ``xi`` (len(index), 2 f_i), in ``out``
        (len(index), len(self.out)) when given."""
        rows = np.matmul(xi - self.x_eq, self.jacobian.T, out=out)
        rows += self.out
        return rows


@functools.lru_cache(maxsize=64)
def _rest_linearization(inv: InverseModel, q_eq: tuple[float, ...], r: tuple[float, ...]
                        ) -> tuple[np.ndarray, np.ndarray]:
    q = np.array(q_eq)
    out, J = inv.rest_linearization(q[list(inv.partition.dependent)],
                                    q[list(inv.partition.independent)], np.array(r))
    out, J = np.array(out).ravel(), np.array(J)
    out.setflags(write=False)
    J.setflags(write=False)
    return out, J


def rest_phases(bvp: BoundaryValueProblem, traj) -> list[RestPhase]:
    """The samples of ``bvp.t`` before and after the active window ``bvp.window`` (where
    the solution has decayed from the motion below the tail tolerance, ``bvp.pre`` and
    ``bvp.post``), each with the linearization at its rest pose (start, end)."""
    inv, t = bvp.inv, bvp.t
    ind = list(inv.partition.independent)
    out = []
    i0, i1 = np.searchsorted(t, bvp.window[0]), np.searchsorted(t, bvp.window[1], "right")
    for zd, pose, index in ((bvp.zds[0], traj.start_pose, slice(0, i0)),
                            (bvp.zds[1], traj.end_pose, slice(i1, t.size))):
        if index.stop > index.start:
            rows, J = _rest_linearization(inv, tuple(zd.q_eq), tuple(np.ravel(pose)))
            x_eq = np.concatenate([zd.q_eq[ind], np.zeros(inv.n_i)])
            out.append(RestPhase(index, x_eq, rows, J))
    return out


def active_span(rest: list[RestPhase] | tuple, n: int) -> tuple[int, int]:
    """The samples a:b between the ``rest`` phases (a prefix and a suffix of n samples)."""
    a = max([p.index.stop for p in rest if p.index.start == 0], default=0)
    b = min([p.index.start for p in rest if p.index.stop == n], default=n)
    return a, b


def restore_and_post_process(model: Model, inv: InverseModel, s: SampledTrajectory,
                             xi: np.ndarray, z_guess: np.ndarray,
                             rest: list[RestPhase] | tuple = ()) -> tuple[np.ndarray, dict]:
    """Chain coordinates at the samples and :func:`post_process`'s signals from x_i.

    One mapped call restores q_d at every sample by Newton's method on c = 0, r = r_d
    from the collocation's own algebraic unknowns ``z_guess`` (N, f_d), and evaluates
    Eqs. 9, 22 and 24 and the checks there (``InverseModel.restored_post``). Where a
    residual stays above CONSTRAINT_TOL, the samples are restored by continuation instead
    (:func:`restore_samples`, with its root-finder fallback) and post-processed after.
    The samples of the ``rest`` phases (:func:`rest_phases`) take the linearization at
    their rest pose instead of the call: their distance d from it is below the tail
    tolerance, and the linearization's error O(d^2) far below the rounding error.

    Returns
    -------
    q : ndarray, shape (N, f)
    sig : dict
        :func:`post_process`'s signals.
    """
    n, ni, nz = len(s.t), inv.n_i, z_guess.shape[1]
    nq, nc, nu = model.n_q, model.n_c, model.n_u
    a, b = active_span(rest, n)
    if (a, b) == (0, n):
        out = evaluate_map(inv.fast("restored_post"), n, z_guess.T, xi[:, :ni].T,
                       xi[:, ni:].T, s.rd.T, s.rd1.T, s.rd2.T)[0].T
    else:
        out = np.empty((n, rest[0].out.size))
        for phase in rest:
            phase.rows(xi[phase.index], out=out[phase.index])
        if b > a:  # written in place: a block of rows of ``out`` is C-contiguous
            evaluate_map(inv.fast("restored_post"), b - a, z_guess[a:b].T, xi[a:b, :ni].T,
                         xi[a:b, ni:].T, s.rd[a:b].T, s.rd1[a:b].T, s.rd2[a:b].T,
                         out=[out[a:b]])
    rows = out[:, nz:]
    residual = rows[:, 2 * nq + nc + nu + 1]  # post_minimal: qd, qdd, lam, u, cond, residual
    if not np.all(residual <= CONSTRAINT_TOL):  # NaN included
        q = restore_samples(model, inv, s, xi, z_guess)
        return q, post_process(model, inv, s, q, xi[:, ni:], "minimal")
    q = np.empty((n, nq))
    q[:, list(inv.partition.independent)] = xi[:, :ni]
    q[:, list(inv.partition.dependent)] = out[:, :nz]
    return q, post_process(model, inv, s, q, xi[:, ni:], "minimal", rows=rows)


def quasi_static_guess(tr: Transcription, bc, V_rigid: np.ndarray,
                       zds: tuple[ZeroDynamics, ZeroDynamics], rd: np.ndarray) -> np.ndarray:
    """Newton's initial guess: the quasi-static deformation along the rigid solution.

    With the internal dynamics linearized at the rest poses (A_eta of Eq. 26),
    x_i' = f(x_i, t) ~ f_0(t) + A x_i, where f_0 is f at zero deformation along the rigid
    motion (one residual evaluation at ``V_rigid``). Its slowly varying solution is
    x_i = A^-1 (x_i' - f_0): first x_i = -A^-1 f_0, then once more with x_i' of that
    guess from the collocation polynomials. The motion is slow against the zero dynamics'
    eigenvalues, so this is close to the bounded solution, and Newton's method needs one
    iteration less than from the rigid solution. A of the start pose is used before the
    middle of the horizon, that of the end pose after. q_d follows from fixed Newton steps
    on the position constraints from the rigid solution's q_d.

    Returns
    -------
    ndarray
        The unknowns [w_0 .. w_{N-1}, X_N]; ``V_rigid`` itself where the guess is not
        finite.
    """
    N, nx, nz, ni, col = tr.N, tr.nx, tr.nz, tr.inv.n_i, tr.col
    d = col.degree
    tr.evaluate(V_rigid, bc, jacobian=False)
    f0 = tr.res.reshape(N, d, nx + nz)[:, :, :nx] / -tr.h[:, None, None]  # X = 0: -h f_0
    A_inv = np.linalg.inv(np.stack([zd.A for zd in zds]))  # (2, nx, nx)
    late = np.arange(N) >= N // 2
    A_inv = A_inv[late.astype(int)]  # (N, nx, nx)
    A_inv_T = A_inv.transpose(0, 2, 1)
    x = -(f0 @ A_inv_T)  # (N, d, nx)
    X0 = np.concatenate([x[:1, 0], x[:-1, -1]])  # interval starts: the previous end point
    xd = (col.C.T @ np.concatenate([X0[:, None], x], axis=1)) / tr.h[:, None, None]
    x = (xd - f0) @ A_inv_T
    X0 = np.concatenate([x[:1, 0], x[:-1, -1]])
    W_rigid, _ = tr.split(V_rigid)
    Z_rigid = W_rigid[:, (d + 1) * nx:].reshape(N * d, nz)
    Z = evaluate_map(tr.inv.fast("newton_steps"), N * d, Z_rigid.T,
                 np.hstack([x[:, :, :ni].reshape(N * d, ni), rd]).T)[0].T
    W = np.hstack([X0, x.reshape(N, d * nx), Z.reshape(N, d * nz)])
    V = np.concatenate([W.ravel(), x[-1, -1]])
    return V if np.all(np.isfinite(V)) else V_rigid


@dataclass(frozen=True)
class BoundaryValueProblem:
    """What both backends solve: the inverse model, the zero dynamics at both rest poses
    (Eqs. 26 to 30), the pre- and postactuation windows [s] and the output grid (N,)."""

    inv: InverseModel
    zds: tuple[ZeroDynamics, ZeroDynamics]
    pre: float
    post: float
    t: np.ndarray

    window: tuple[float, float]

    @property
    def boundary(self):
        """T_s, x_eq(t0), T_u, x_eq(tF) of the boundary conditions (Eqs. 29, 30)."""
        return _boundary(self.zds, self.inv)

    def coarse_interval(self, col: Collocation) -> float:
        """Longest interval outside the active window [s]: |h lambda| at most
        MESH_MAX_HLAMBDA and MESH_POLE_FRACTION of the scheme's pole radius."""
        lam = max(float(np.abs(zd.eigenvalues).max(initial=0.0)) for zd in self.zds)
        z = min(MESH_MAX_HLAMBDA, MESH_POLE_FRACTION * col.pole_radius)
        return z / lam if lam > 0 else math.inf


def boundary_value_problem(model: Model, task: InversionTask, options: ExactOptions
                           ) -> BoundaryValueProblem:
    """Set up the stable-inversion BVP of ``task``; raises ``not_hyperbolic``.

    The pre- and postactuation windows are where the unstable (stable) part of the zero
    dynamics at the start (end) pose decays from 1 to ``options.tail_tol``."""
    inv = inverse_model(model, 1.0)
    traj = task.trajectory
    zds = (zero_dynamics(inv, traj.start_pose), zero_dynamics(inv, traj.end_pose))
    check_hyperbolic(zds)
    pre = window_from_eigenvalues(zds[0].eigenvalues.real[zds[0].eigenvalues.real > 0],
                                  options.tail_tol)
    post = window_from_eigenvalues(zds[1].eigenvalues.real[zds[1].eigenvalues.real < 0],
                                   options.tail_tol)
    t_a, t_b = traj.t_motion
    return BoundaryValueProblem(inv, zds, pre, post, time_grid(task, pre=pre, post=post),
                                (float(t_a) - pre, float(t_b) + post))


def solve_stable_inversion(model: Model, task: InversionTask,
                           options: ExactOptions | None = None) -> InversionResult:
    """Bounded noncausal inverse for the exact end-effector by collocation (Table 1, exact).

    Parameters
    ----------
    model : Model
    task : InversionTask
        ``w`` is ignored: the exact end-effector (w = 1) is tracked.
    options : ExactOptions, optional
        ``scheme``, ``degree``, ``intervals``, ``mesh``, ``tol``, ``max_iter``,
        ``tail_tol``, ``rootfinder``; ``backend`` must be ``casadi`` (method ``exact``
        chooses the backend: ``solvers/exact_inversion.py``).

    Returns
    -------
    InversionResult
        ``success=False`` (status 1 or 2) with the residual norm and iteration count when
        Newton does not converge.

    Raises
    ------
    FlexinvError
        ``not_hyperbolic``, ``outside_workspace``, ``near_singularity``.
    ValueError
        For a backend other than ``casadi``.
    """
    options = options or ExactOptions()
    if options.backend != "casadi":
        raise ValueError(f"solve_stable_inversion is the casadi backend, got backend "
                         f"{options.backend!r}")
    t_wall = time.perf_counter()
    bvp = boundary_value_problem(model, task, options)
    inv, zds, pre, post, t = bvp.inv, bvp.zds, bvp.pre, bvp.post, bvp.t
    traj = task.trajectory
    t0, tF = float(t[0]), float(t[-1])
    col = collocation(options.scheme, options.degree)
    grid = mesh(t0, tF, options.intervals, options.mesh, bvp.window,
                bvp.coarse_interval(col), trajectory_breaks(traj))
    N = len(grid) - 1
    tr = transcription(inv, options.scheme, options.degree, N, zds[0].T_s.shape[0],
                       zds[1].T_u.shape[0])
    t_build = time.perf_counter() - t_wall
    d, nx, nz = col.degree, tr.nx, tr.nz
    h = np.diff(grid)
    tc = grid[:-1, None] + h[:, None] * col.tau[None, 1:]  # (N, d) collocation times
    dr = traj.evaluate(tc.ravel(), order=2)  # (3, N d, nr)
    # P columns: interval-major, collocation point inside; rows rd, rd1, rd2 stacked
    tr.h[...] = h
    tr.P[...] = np.hstack([dr[0], dr[1], dr[2]])
    bc = bvp.boundary

    # Initial guess: the rigid solution (zero deformation), q_d by continuation, and from
    # it the quasi-static deformation (:func:`quasi_static_guess`).
    zeros_i = np.zeros((N * d, inv.n_i))
    q_start = zds[0].q_eq.copy()
    Z0 = continuation_poses(inv, q_start, np.hstack([zeros_i, dr[0]]))  # (N d, nz)
    W0 = np.zeros((N, tr.nw))
    W0[:, (d + 1) * nx:] = Z0.reshape(N, d * nz)
    V_rigid = np.concatenate([W0.ravel(), np.zeros(nx)])
    V0 = quasi_static_guess(tr, bc, V_rigid, zds, dr[0])

    t_solve = time.perf_counter()
    tol = NEWTON_TOL if options.tol is None else options.tol
    deadline = None if options.timeout is None else t_wall + options.timeout
    line_search = options.rootfinder == "newton"
    V, report = newton(tr, bc, V0, tol, options.max_iter, line_search=line_search,
                       deadline=deadline, time_limit=options.timeout)
    guess = "quasi_static"
    if not report.success and V0 is not V_rigid and "time limit" not in report.message:
        guess = "rigid"  # the guess was worse than no guess: start again from the rigid one
        V, report = newton(tr, bc, V_rigid, tol, options.max_iter, line_search=line_search,
                           deadline=deadline, time_limit=options.timeout)
    t_solve = time.perf_counter() - t_solve
    diag = {
        "w": 1.0,
        "backend": "casadi",
        "scheme": options.scheme, "degree": d, "intervals": N, "mesh": options.mesh,
        "interval_min": float(h.min()), "interval_max": float(h.max()),
        "rootfinder": options.rootfinder,
        "initial_guess": guess,
        "newton_iterations": report.iterations,
        "newton_residual": report.residual_norm,
        "newton_history": report.history,
        "unknowns": tr.n_unknowns,
        "zero_dynamics": {"start": zds[0].to_document(), "end": zds[1].to_document()},
        "preactuation_window": pre, "postactuation_window": post,
        "horizon": [t0, tF],
        "time_build": t_build, "time_solve": t_solve,
    }
    s = sample(task, t)
    if not report.success:
        diag["wall_time"] = time.perf_counter() - t_wall
        return failed_result(model, s, report, diag)

    # Evaluate the state polynomials at the samples.
    W, XN = tr.split(V)
    k = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, N - 1)
    sloc = np.clip((t - grid[k]) / h[k], 0.0, 1.0)
    xi = flush_tiny(interpolate(col, W[:, :(d + 1) * nx], nx, sloc, k))
    # q_d's guess: the collocation's own q_d, interpolated where the mapped call restores
    # it; the rest pose's in the rest phases (which take their linearization there)
    rest = rest_phases(bvp, traj)
    a, b = active_span(rest, len(t))
    z_guess = np.empty((len(t), nz))
    for phase in rest:
        z_guess[phase.index] = phase.out[:nz]
    if b > a:
        interpolate(col, W[:, (d + 1) * nx:], nz, sloc[a:b], k[a:b], interior=True,
                    out=z_guess[a:b])
    q, sig = restore_and_post_process(model, inv, s, xi, z_guess, rest)
    bad = sig["residual"] > CONSTRAINT_TOL
    if bad.any():
        kb = int(np.argmax(bad))
        raise FlexinvError("outside_workspace", f"no pose satisfies the servo constraints at "
                           f"t = {t[kb]:.4f} s (residual {sig['residual'][kb]:.3g} m)",
                           "/trajectory", {"time": float(t[kb])})
    diag["wall_time"] = time.perf_counter() - t_wall
    msg = (f"converged in {report.iterations} Newton iterations "
           f"(residual {report.residual_norm:.2e})")
    return make_result("exact", model, s, q, sig["qd"], sig["qdd"], sig, diag, message=msg)


def interpolate(col: Collocation, values: np.ndarray, width: int, s: np.ndarray,
                k: np.ndarray, interior: bool = False, out: np.ndarray | None = None
                ) -> np.ndarray:
    """The collocation polynomials of the intervals ``k`` at the samples: per sample n,
    sum_l l_l(s[n]) values[k[n], l] by one mapped call of
    :func:`flexinv.solvers.collocation.polynomial_function` (the Lagrange basis of the
    interval's start and collocation points, or with ``interior`` of the collocation points
    only).

    Parameters
    ----------
    col : Collocation
    values : ndarray, shape (N, L width)
        Per interval the L points' values, ``width`` each, point after point.
    width : int
    s : ndarray, shape (n,)
        The samples' places in their intervals, in [0, 1].
    k : ndarray of int, shape (n,)
        The samples' intervals.
    out : ndarray, shape (n, width), optional
        Where to write the result (C-contiguous).

    Returns
    -------
    ndarray, shape (n, width)
    """
    fn = compiled(polynomial_function(col.scheme, col.degree, width, interior))
    rows = np.take(values, k, axis=0)  # (n, L width): one sample's (width, L) column-major
    return evaluate_map(fn, s.size, rows.ravel(), s, out=None if out is None else [out])[0].T


def failed_result(model: Model, s: SampledTrajectory, report: NewtonReport, diag: dict
                  ) -> InversionResult:
    """The unsuccessful result of method ``exact`` (NaN signals): status 1 at the iteration
    limit, 2 otherwise."""
    n = len(s.t)
    nan = np.full((n, model.n_q), np.nan)
    status = 1 if "iteration limit" in report.message else 2
    return InversionResult(success=False, status=status,
             message=f"stable inversion did not converge: {report.message} after "
                     f"{report.iterations} iterations (residual {report.residual_norm:.3e})",
             method="exact", t=s.t, q=nan, qd=nan, qdd=nan,
             u=np.full((n, model.n_u), np.nan), lam=np.full((n, model.n_c), np.nan),
             r=np.full((n, model.n_r), np.nan), r_desired=s.rd,
             names={"q": model.q_names, "u": model.u_names, "r": model.r_names,
                    "actuated": [model.q_names[k] for k in model.actuated],
                    "lambda": [f"lambda{k + 1}" for k in range(model.n_c)]},
             diagnostics={"method": "exact", **diag})
